"""An FMU's model description (FMI 2.0 and 3.0) as cosim reads it, and the FMI rules on its
variables: which names exist, which can be set before initialization, how a run's initial state
is set and checked.
"""

from __future__ import annotations

import difflib
import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cosim.artifacts import hash_file
from cosim.errors import FMUError, ScenarioError

if TYPE_CHECKING:
    from cosim.scenario import PlantConfig

__all__ = [
    "FMUVariable",
    "ModelInfo",
    "read_model",
    "require_variables",
    "plant_parameters",
    "nearest_names",
    "default_initial",
    "settable_before_init",
    "require_settable_states",
    "start_values",
    "check_start",
    "starts_taken",
]


@dataclass(frozen=True)
class FMUVariable:
    """One scalar variable of a model description."""

    name: str
    vr: int
    causality: str
    type: str
    variability: str = ""
    initial: str = ""
    unit: str = ""
    start: float | None = None
    nominal: float | None = None
    description: str = ""
    shape: tuple[int, ...] = ()
    dimensions: tuple[str, ...] = ()
    min: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class ModelInfo:
    """What cosim needs from a model description. ``variables`` maps name -> FMUVariable.

    ``interfaces``: ``"cs"``, ``"me"``, ``"se"`` (FMI 3.0 Scheduled Execution) as declared, with
    their model identifiers in ``model_identifiers``; ``states`` the names of the continuous
    states in the order of the FMU's state vector. A variable's ``shape`` is its array shape at
    the start values (FMI 3.0; ``()`` for a scalar), ``dimensions`` each dimension as declared
    (a number, or the name of the structural parameter that holds it).
    """

    path: Path
    sha256: str
    fmi_version: int
    name: str
    description: str
    interfaces: tuple[str, ...]
    n_states: int
    n_event_indicators: int
    variables: dict[str, FMUVariable]
    guid: str
    model_identifier_cs: str | None
    model_identifier_me: str | None
    default_step: float | None = None
    states: tuple[str, ...] = ()
    model_identifiers: dict[str, str] = field(default_factory=dict)
    raw: Any = field(default=None, repr=False, compare=False)


def _float_or_none(value: Any) -> float | None:
    if value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return 1.0 if value.lower() == "true" else 0.0
        return None


@functools.lru_cache(maxsize=64)
def _read_model_cached(path: str, mtime_ns: int, size: int) -> ModelInfo:
    from fmpy import read_model_description

    sha256 = hash_file(path)
    try:
        md = read_model_description(path, validate=False)
    except Exception as exc:
        declared = _declared_version(path)
        if declared is not None and declared.split(".")[0] not in ("2", "3"):
            # FMPy fails on an FMI 1.0 description with a message about something else
            raise FMUError(f"{path}: FMI {declared} is not supported (2.0 and 3.0 are)") from None
        raise FMUError(f"cannot read the model description of {path}: {exc}") from exc
    version = int(md.fmiVersion.split(".")[0])
    if version not in (2, 3):
        raise FMUError(f"{path}: FMI {md.fmiVersion} is not supported (2.0 and 3.0 are)")
    by_vr = {v.valueReference: v for v in md.modelVariables}
    variables = {}
    for v in md.modelVariables:
        dimensions = tuple(
            str(d.start) if d.start is not None
            else (by_vr[d.valueReference].name if d.valueReference in by_vr else f"vr {d.valueReference}")
            for d in getattr(v, "dimensions", ()) or ())
        variables[v.name] = FMUVariable(
            name=v.name,
            vr=int(v.valueReference),
            causality=v.causality or "local",
            type=v.type,
            variability=v.variability or "",
            initial=v.initial or "",
            unit=v.unit or (v.declaredType.unit if v.declaredType is not None else "") or "",
            start=_float_or_none(v.start),
            nominal=_float_or_none(v.nominal),
            description=v.description or "",
            shape=tuple(int(n) for n in (getattr(v, "shape", None) or ())),
            dimensions=dimensions,
            min=_float_or_none(v.min if v.min is not None else getattr(v.declaredType, "min", None)),
            max=_float_or_none(v.max if v.max is not None else getattr(v.declaredType, "max", None)),
        )
    elements = (("cs", md.coSimulation), ("me", md.modelExchange),
                ("se", getattr(md, "scheduledExecution", None)))
    identifiers = {name: element.modelIdentifier for name, element in elements if element}
    states = tuple(u.variable.derivative.name for u in md.derivatives
                   if u.variable.derivative is not None)
    step = md.defaultExperiment.stepSize if md.defaultExperiment else None
    return ModelInfo(
        path=Path(path),
        sha256=sha256,
        fmi_version=version,
        name=md.modelName,
        description=md.description or "",
        interfaces=tuple(identifiers),
        n_states=len(md.derivatives),
        n_event_indicators=int(md.numberOfEventIndicators or 0),
        variables=variables,
        guid=md.guid,
        model_identifier_cs=md.coSimulation.modelIdentifier if md.coSimulation else None,
        model_identifier_me=md.modelExchange.modelIdentifier if md.modelExchange else None,
        default_step=_float_or_none(step),
        states=states,
        model_identifiers=identifiers,
        raw=md,
    )


def _declared_version(path: str) -> str | None:
    """The ``fmiVersion`` attribute of the FMU's model description, None if unreadable."""
    import xml.etree.ElementTree as ET
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            return ET.fromstring(zf.read("modelDescription.xml")).get("fmiVersion")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None


def read_model(path: str | os.PathLike) -> ModelInfo:
    """Read an FMU's model description (cached by path, mtime and size)."""
    p = Path(path)
    if not p.is_file():
        raise FMUError(f"FMU not found: {p}")
    st = p.stat()
    return _read_model_cached(str(p.resolve()), st.st_mtime_ns, st.st_size)


def require_variables(model: ModelInfo, names: Sequence[str], key: str) -> list[FMUVariable]:
    """The variables ``names`` of ``model``; ScenarioError naming ``key`` and the nearest names."""
    found = []
    for i, name in enumerate(names):
        var = model.variables.get(name)
        if var is None:
            near = nearest_names(name, model.variables)
            hint = f"; nearest: {', '.join(near)}" if near else ""
            raise ScenarioError(
                f"{model.path.name} has no variable {name!r}{hint}", key=f"{key}[{i}]"
            )
        found.append(var)
    return found


def nearest_names(name: str, names) -> list[str]:
    """Up to 3 of ``names`` closest to ``name`` ignoring case (a case-only difference first)."""
    lower: dict[str, str] = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    return [lower[n] for n in difflib.get_close_matches(name.lower(), list(lower), n=3)]


# FMI 2.0 section 2.2.7 and FMI 3.0 section 2.4.7.4: the default of ``initial`` by causality and
# variability, where the model description leaves it out ('' = no initial: inputs, independent).
_DEFAULT_INITIAL = {
    "parameter": "exact", "structuralParameter": "exact", "calculatedParameter": "calculated",
    "input": "", "independent": "",
}


def default_initial(var: FMUVariable) -> str:
    """``var.initial`` or, absent, the FMI default for its causality and variability."""
    if var.initial:
        return var.initial
    if var.causality in _DEFAULT_INITIAL:
        return _DEFAULT_INITIAL[var.causality]
    return "exact" if var.variability == "constant" else "calculated"


def settable_before_init(var: FMUVariable) -> bool:
    """Whether fmi2Set*/fmi3Set* may set ``var`` before initialization (the Instantiated state of
    FMI 2.0 and 3.0): a non-constant variable with initial = exact or approx, or an input."""
    if var.variability == "constant":
        return False
    return var.causality == "input" or default_initial(var) in ("exact", "approx")


def _describe_variable(var: FMUVariable) -> str:
    return (f"causality {var.causality!r}, variability {var.variability or 'continuous'!r}, "
            f"initial {default_initial(var) or 'none'!r}")


def require_settable_states(model: ModelInfo, states: Sequence[str],
                            initial_parameters: Mapping[str, str]) -> None:
    """Check that every state can be given an initial value: its variable is settable before
    initialization, or ``initial_parameters[state]`` names a parameter that is. ScenarioError at
    ``plant.states[i]`` (with the candidate parameters) or ``plant.initial_parameters.<state>``."""
    for i, name in enumerate(states):
        var = model.variables[name]
        if name in initial_parameters:
            key = f"plant.initial_parameters.{name}"
            try:
                (param,) = require_variables(model, [initial_parameters[name]], key)
            except ScenarioError as err:
                raise ScenarioError(err.reason, key=key) from None
            if param.causality not in ("parameter", "structuralParameter") or \
                    not settable_before_init(param):
                raise ScenarioError(
                    f"{param.name!r} ({_describe_variable(param)}) cannot set the initial value "
                    f"of {name!r}: it must be a parameter settable before initialization "
                    f"(initial = exact or approx){_settable_hint(model, var)}", key)
            continue
        if settable_before_init(var):
            continue
        raise ScenarioError(
            f"{name!r} ({_describe_variable(var)}) cannot be set before initialization (FMI "
            f"{model.fmi_version}.0 allows that only for initial = exact or approx, or inputs), so "
            f"cosim cannot start runs from a chosen state; name the parameter that sets it in "
            f"[plant.initial_parameters], as {name} = \"<parameter>\"{_settable_hint(model, var)}",
            f"plant.states[{i}]")


def _settable_hint(model: ModelInfo, state: FMUVariable) -> str:
    stem = state.name.lower()
    candidates = [v.name for v in model.variables.values()
                  if v.causality == "parameter" and settable_before_init(v)
                  and v.name.lower() != stem and v.name.lower().startswith(stem)]
    return f" (candidates: {', '.join(candidates)})" if candidates else " (the FMU has no parameter " \
        "named after it: check its documentation)"


def start_values(plant: PlantConfig, x0: Sequence[float]) -> dict[str, float]:
    """name -> value that starts ``plant`` from the state ``x0`` (n_x, order of ``plant.states``):
    each state's own variable, or the parameter ``plant.initial_parameters`` names for it."""
    names = [plant.initial_parameters.get(n, n) for n in plant.states]
    return {name: float(v) for name, v in zip(names, x0)}


def _taken(x0, x_read):
    """(..., n_x) bool: the start rule, each state read back within 1e-6 relative of the value
    asked for (1e-6 absolute below 1; NaN fails), which leaves room for float32 variables only."""
    import numpy as np

    x0, x_read = np.asarray(x0, dtype=float), np.asarray(x_read, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.abs(x_read - x0) <= 1e-6 * np.maximum(1.0, np.abs(x0))


def starts_taken(x0s, x_read):
    """(batch,) bool: whether each run's ``x_read`` (batch, n_x) took its ``x0s`` row, the rule
    ``check_start`` words, on the whole batch at once (a closed loop of thousands of runs words
    only those that fail)."""
    return _taken(x0s, x_read).all(axis=1)


def check_start(plant: PlantConfig, x0: Sequence[float], x_read: Sequence[float],
                fmu: str = "") -> None:
    """FMUError naming the first state the FMU did not take: ``x_read`` (n_x), read back after
    initialization, must equal the ``x0`` asked for within 1e-6 relative (1e-6 absolute below 1),
    which leaves room for float32 variables only."""
    for name, want, got, ok in zip(plant.states, x0, x_read, _taken(x0, x_read).tolist()):
        if not ok:
            via = plant.initial_parameters.get(name)
            how = f"through parameter {via!r}" if via else "as its start value"
            raise FMUError(f"the initial value {float(want):g} of state {name!r}, set {how}, was "
                           f"not taken: after initialization it reads {float(got):g}; if the FMU "
                           f"computes {name!r} from a parameter, name it in "
                           f"[plant.initial_parameters]", fmu=fmu)


def plant_parameters(plant: PlantConfig, model: ModelInfo) -> dict[str, float]:
    """The parameter values a session of ``plant`` sets on ``model``: ``plant.parameters``, and
    ``solver_step`` = ``plant.step_size`` (s, the Co-Simulation internal step) when that is
    positive and the FMU has the parameter (an FMU without it keeps its own step)."""
    values = dict(plant.parameters)
    if plant.step_size > 0 and "solver_step" in model.variables:
        values["solver_step"] = plant.step_size
    return values
