"""Opening FMUs (FMI 2.0 and 3.0, ours or a user's), the Co-Simulation stepping session and Model
Exchange runs through FMPy's CVode.

``ModelExchangeInstance`` holds a Model Exchange instance in continuous-time mode to evaluate
the right-hand side (the linearization in ``cosim.baseline``).

``CoSimSession`` instantiates once and resets between runs (``fmi2Reset`` / ``fmi3Reset``):
re-instantiating thousands of times is slow and known to crash FMPy. Its hot path calls the FMU's
C functions directly with value references and buffers prepared once.
"""

from __future__ import annotations

import ctypes
import difflib
import functools
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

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
    "CoSimSession",
    "ModelExchangeInstance",
    "simulate_me",
]

_STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")

# FMI type name -> (ctypes element type, getter suffix, setter suffix)
_TYPES_FMI2 = {
    "Real": (ctypes.c_double, "Real"),
    "Integer": (ctypes.c_int, "Integer"),
    "Enumeration": (ctypes.c_int, "Integer"),
    "Boolean": (ctypes.c_int, "Boolean"),
}
_TYPES_FMI3 = {
    "Float64": (ctypes.c_double, "Float64"),
    "Float32": (ctypes.c_float, "Float32"),
    "Int8": (ctypes.c_int8, "Int8"),
    "UInt8": (ctypes.c_uint8, "UInt8"),
    "Int16": (ctypes.c_int16, "Int16"),
    "UInt16": (ctypes.c_uint16, "UInt16"),
    "Int32": (ctypes.c_int32, "Int32"),
    "UInt32": (ctypes.c_uint32, "UInt32"),
    "Int64": (ctypes.c_int64, "Int64"),
    "UInt64": (ctypes.c_uint64, "UInt64"),
    "Enumeration": (ctypes.c_int64, "Int64"),
    "Boolean": (ctypes.c_bool, "Boolean"),
}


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
        f"named after it: check its documentation)"


def start_values(plant: PlantConfig, x0: Sequence[float]) -> dict[str, float]:
    """name -> value that starts ``plant`` from the state ``x0`` (n_x, order of ``plant.states``):
    each state's own variable, or the parameter ``plant.initial_parameters`` names for it."""
    names = [plant.initial_parameters.get(n, n) for n in plant.states]
    return {name: float(v) for name, v in zip(names, x0)}


def check_start(plant: PlantConfig, x0: Sequence[float], x_read: Sequence[float],
                fmu: str = "") -> None:
    """FMUError naming the first state the FMU did not take: ``x_read`` (n_x), read back after
    initialization, must equal the ``x0`` asked for within 1e-6 relative (1e-6 absolute below 1),
    which leaves room for float32 variables only."""
    for name, want, got in zip(plant.states, x0, x_read):
        if not abs(float(got) - float(want)) <= 1e-6 * max(1.0, abs(float(want))):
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


class _Logger:
    """Collects the FMU's log messages so an FMUError can carry them."""

    def __init__(self, limit: int = 200):
        self.limit = limit
        self.messages: list[str] = []

    def add(self, status: int, category: bytes | None, message: bytes | None) -> None:
        status_name = _STATUS_NAMES[status] if 0 <= status < len(_STATUS_NAMES) else str(status)
        text = (message or b"").decode("utf-8", "replace")
        cat = (category or b"").decode("utf-8", "replace")
        self.messages.append(f"[{status_name}] {cat}: {text}")
        del self.messages[: -self.limit]

    def text(self) -> str:
        return "\n".join(self.messages)


def _checked_call(model: ModelInfo, logger: _Logger, function: str, method, *args, **kwargs):
    """``method(*args, **kwargs)`` of an FMPy FMU object; a failure becomes an FMUError naming the
    FMI function and status, with the FMU's log."""
    from fmpy.fmi1 import FMICallException

    try:
        return method(*args, **kwargs)
    except FMICallException as exc:
        status = _STATUS_NAMES[exc.status] if 0 <= exc.status < 6 else str(exc.status)
        raise FMUError("call failed", function=exc.function, status=status,
                       log=logger.text(), fmu=model.path.name) from None
    except Exception as exc:
        raise FMUError(str(exc), function=function, log=logger.text(),
                       fmu=model.path.name) from None


def _release(fmu, instantiated: bool, initialized: bool, unzipdir: str | None) -> None:
    """Terminate (if initialized), free the instance, unload the library, remove the files."""
    try:
        if fmu is not None and instantiated:
            try:
                if initialized:
                    fmu.terminate()
            except Exception:
                pass  # the FMU already failed; freeing it is all that is left to do
            finally:
                fmu.freeInstance()
        if fmu is not None:
            fmu.freeLibrary()
    finally:
        if unzipdir:
            shutil.rmtree(unzipdir, ignore_errors=True)


class CoSimSession:
    """A Co-Simulation FMU opened once for many runs.

    ``inputs`` (n_in names) are set before each step and held over ``ts`` (s); ``outputs`` (n_out
    names, any type, returned as float64) are read after. ``parameters`` (name -> value) are set
    before every initialization. Use as a context manager; ``close()`` terminates and frees.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        inputs: Sequence[str],
        outputs: Sequence[str],
        ts: float,
        parameters: Mapping[str, float] | None = None,
        *,
        debug_logging: bool = False,
        instance_name: str = "cosim",
    ):
        if not ts > 0:
            raise ScenarioError(f"sample period ts = {ts} must be > 0", key="plant.ts")
        self.model = read_model(path)
        if "cs" not in self.model.interfaces:
            raise FMUError(f"{self.model.path.name} does not support Co-Simulation")
        self.inputs = tuple(inputs)
        self.outputs = tuple(outputs)
        self.ts = float(ts)
        self.parameters = dict(parameters or {})
        self._in_vars = require_variables(self.model, self.inputs, "plant.inputs")
        self._out_vars = require_variables(self.model, self.outputs, "plant.outputs")
        require_variables(self.model, list(self.parameters), "plant.parameters")
        self._logger = _Logger()
        self._unzipdir: str | None = None
        self._fmu = None
        self._initialized = False
        self._instantiated = False
        self._needs_reset = False
        self._warned = False
        self._k = 0
        self._open(debug_logging, instance_name)

    # ---- lifecycle ----------------------------------------------------------------------------

    def _open(self, debug_logging: bool, instance_name: str) -> None:
        from fmpy import extract

        model = self.model
        v3 = model.fmi_version == 3
        self._types = _TYPES_FMI3 if v3 else _TYPES_FMI2
        self._prefix = "fmi3" if v3 else "fmi2"
        self._unzipdir = extract(str(model.path), unzipdir=tempfile.mkdtemp(prefix="cosim-fmu-"))
        try:
            if v3:
                from fmpy.fmi3 import FMU3Slave

                self._fmu = FMU3Slave(guid=model.guid, unzipDirectory=self._unzipdir,
                                      modelIdentifier=model.model_identifier_cs,
                                      instanceName=instance_name)

                def log3(env, status, category, message):
                    self._logger.add(status, category, message)

                self._call("fmi3InstantiateCoSimulation", self._fmu.instantiate,
                           loggingOn=debug_logging, logMessage=log3)
            else:
                from fmpy.fmi2 import (FMU2Slave, defaultCallbacks, fmi2CallbackFunctions,
                                       fmi2CallbackLoggerTYPE)

                self._fmu = FMU2Slave(guid=model.guid, unzipDirectory=self._unzipdir,
                                      modelIdentifier=model.model_identifier_cs,
                                      instanceName=instance_name)

                def log2(env, name, status, category, message):
                    self._logger.add(status, category, message)

                cb = fmi2CallbackFunctions()
                self._log_callback = fmi2CallbackLoggerTYPE(log2)
                cb.logger = self._log_callback
                cb.allocateMemory = defaultCallbacks.allocateMemory
                cb.freeMemory = defaultCallbacks.freeMemory
                self._callbacks = cb
                self._call("fmi2Instantiate", self._fmu.instantiate, callbacks=cb,
                           loggingOn=debug_logging)
            self._instantiated = True
            self._prepare_buffers()
        except BaseException:
            self.close()
            raise

    def _prepare_buffers(self) -> None:
        """Group the inputs and outputs by type, with buffers reused at every step. The C functions
        are bound anew (not FMPy's objects) with plain pointer arguments, so a call converts only
        integers and floats."""
        c_void = ctypes.c_void_p
        self._component = ctypes.cast(self._fmu.component, c_void).value
        self._set_groups = self._make_groups(self._in_vars, "Set")
        self._get_groups = self._make_groups(self._out_vars, "Get")
        self._y = np.zeros(len(self._out_vars))
        if self.model.fmi_version == 3:
            self._do_step = self._bind("fmi3DoStep", ctypes.c_int, c_void, ctypes.c_double,
                                       ctypes.c_double, ctypes.c_bool, c_void, c_void, c_void, c_void)
            self._flags = (ctypes.c_bool * 3)()
            self._last_time = ctypes.c_double()
            base = ctypes.addressof(self._flags)
            self._flag_refs = (base, base + 1, base + 2, ctypes.addressof(self._last_time))
        else:
            self._do_step = self._bind("fmi2DoStep", ctypes.c_int, c_void, ctypes.c_double,
                                       ctypes.c_double, ctypes.c_int)
            self._flag_refs = ()

    def _bind(self, name: str, restype, *argtypes):
        try:
            return ctypes.CFUNCTYPE(restype, *argtypes)((name, self._fmu.dll))
        except AttributeError:
            raise FMUError(f"the library does not export {name}", fmu=self.model.path.name) from None

    def _make_groups(self, variables: Sequence[FMUVariable], verb: str) -> list[tuple]:
        groups: dict[str, list[int]] = {}
        for i, var in enumerate(variables):
            if var.type not in self._types:
                raise FMUError(f"{self.model.path.name}: variable {var.name} of type {var.type} "
                               "cannot be exchanged")
            groups.setdefault(var.type, []).append(i)
        result = []
        v3 = self.model.fmi_version == 3
        c_void, c_size = ctypes.c_void_p, ctypes.c_size_t
        for type_name, idx in groups.items():
            ctype, suffix = self._types[type_name]
            name = f"{self._prefix}{verb}{suffix}"
            n = len(idx)
            func = self._bind(name, ctypes.c_int, c_void, c_void, c_size, c_void,
                              *((c_size,) if v3 else ()))
            vr_array = (ctypes.c_uint * n)(*[variables[i].vr for i in idx])
            values = (ctype * n)()
            self._keep = getattr(self, "_keep", []) + [vr_array, values]
            args = (self._component, ctypes.addressof(vr_array), n, ctypes.addressof(values))
            args += (n,) if v3 else ()
            view = np.ctypeslib.as_array(values) if ctype is ctypes.c_double else None
            where = slice(idx[0], idx[-1] + 1) if idx == list(range(idx[0], idx[-1] + 1)) else np.asarray(idx)
            result.append((name, func, args, where, values, view))
        return result

    def _call(self, function: str, method, *args, **kwargs):
        return _checked_call(self.model, self._logger, function, method, *args, **kwargs)

    def _fail(self, function: str, status: int, time: float) -> None:
        name = _STATUS_NAMES[status] if 0 <= status < 6 else str(status)
        self._initialized = False
        raise FMUError(f"at t = {time:.6g} s", function=function, status=name,
                       log=self._logger.text(), fmu=self.model.path.name)

    def close(self) -> None:
        """Terminate (if initialized), free the instance, unload the library, remove the files."""
        fmu, self._fmu = self._fmu, None
        unzipdir, self._unzipdir = self._unzipdir, None
        instantiated, initialized = self._instantiated, self._initialized
        self._instantiated = self._initialized = False
        _release(fmu, instantiated, initialized, unzipdir)

    def __enter__(self) -> "CoSimSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @property
    def log(self) -> str:
        """The FMU's log messages so far."""
        return self._logger.text()

    # ---- runs ---------------------------------------------------------------------------------

    def _set_values(self, values: Mapping[str, float], what: str) -> None:
        fmu = self._fmu
        for name, value in values.items():
            var = self.model.variables.get(name)
            if var is None:
                require_variables(self.model, [name], what)
            if var.type not in self._types:
                raise FMUError(f"{self.model.path.name}: cannot set {name} of type {var.type}")
            suffix = self._types[var.type][1]
            setter = getattr(fmu, f"set{suffix}")
            if suffix == "Boolean":
                value = bool(value)
            elif suffix not in ("Real", "Float64", "Float32"):
                if float(value) != int(value):
                    raise ScenarioError(f"{name} is an integer variable, got {value}", key=what)
                value = int(value)
            else:
                value = float(value)
            self._call(f"{self._prefix}Set{suffix}", setter, [var.vr], [value])

    def reset(self, start: Mapping[str, float] | None = None) -> np.ndarray:
        """Re-initialize at t = 0 with ``parameters`` and ``start`` (name -> value, e.g. initial
        states); returns the outputs at t = 0, shape (n_out,). Never re-instantiates."""
        if self._fmu is None:
            raise FMUError("session is closed", fmu=self.model.path.name)
        fmu = self._fmu
        self._logger.messages.clear()
        if self._needs_reset:
            self._call(f"{self._prefix}Reset", fmu.reset)
        self._needs_reset = True
        self._initialized = False
        self._set_values(self.parameters, "plant.parameters")
        if start:
            self._set_values(start, "start")
        if self.model.fmi_version == 3:
            self._call("fmi3EnterInitializationMode", fmu.enterInitializationMode, startTime=0.0)
            self._call("fmi3ExitInitializationMode", fmu.exitInitializationMode)
        else:
            self._call("fmi2SetupExperiment", fmu.setupExperiment, startTime=0.0)
            self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
            self._call("fmi2ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True
        self._warned = False
        self._k = 0
        return self._read_outputs(0.0)

    def _read_outputs(self, time: float) -> np.ndarray:
        y = self._y
        for name, func, args, idx, values, view in self._get_groups:
            status = func(*args)
            if status > 1:
                self._fail(name, status, time)
            y[idx] = view if view is not None else [float(x) for x in values]
        return y.copy()

    def _set_inputs(self, u: Sequence[float] | np.ndarray, caller: str) -> None:
        if not self._initialized:
            raise FMUError(f"{caller}() before reset() or after a failure", fmu=self.model.path.name)
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape[0] != len(self._in_vars):
            raise ValueError(f"u has {u.shape[0]} values, the session has {len(self._in_vars)} inputs")
        t = self._k * self.ts
        for name, func, args, idx, values, view in self._set_groups:
            if view is not None:
                view[:] = u[idx]
            else:
                for j, x in enumerate(u[idx]):
                    values[j] = _to_c(values, x)
            status = func(*args)
            if status > 1:
                self._fail(name, status, t)

    def step(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Hold ``u`` (n_in,) over one ts; returns the outputs (n_out,) at the end of the step."""
        self._set_inputs(u, "step")
        self.advance()
        return self._read_outputs(self._k * self.ts)

    def exchange(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Set ``u`` (n_in,) and return the outputs (n_out,) at the same communication point,
        without stepping: the read of an FMU with direct feedthrough (a controller FMU) in a
        master that steps it afterwards with ``advance``."""
        self._set_inputs(u, "exchange")
        return self._read_outputs(self._k * self.ts)

    def advance(self) -> None:
        """doStep over one ts with the inputs last set."""
        if not self._initialized:
            raise FMUError("advance() before reset() or after a failure", fmu=self.model.path.name)
        t = self._k * self.ts
        status = self._do_step(self._component, t, self.ts, True, *self._flag_refs)
        if status > 1:
            self._fail(f"{self._prefix}DoStep", status, t)
        if status == 1 and not self._warned:
            self._warn(f"{self._prefix}DoStep", t)
        self._k += 1

    def _warn(self, function: str, time: float) -> None:
        """Once per run: the FMU said its result is not quite right (loss of accuracy)."""
        import warnings

        from cosim.errors import FMUWarning

        self._warned = True
        last = self._logger.messages[-1] if self._logger.messages else "no message logged"
        warnings.warn(f"{self.model.path.name}: {function} returned Warning at t = {time:.6g} s: "
                      f"{last}", FMUWarning, stacklevel=3)

    def simulate(self, U: np.ndarray, start: Mapping[str, float] | None = None) -> np.ndarray:
        """Run from reset(start) with inputs ``U`` (N, n_in); returns outputs (N+1, n_out)."""
        U = np.asarray(U, dtype=float)
        if U.ndim == 1:
            U = U[:, None]
        Y = np.empty((U.shape[0] + 1, len(self._out_vars)))
        Y[0] = self.reset(start)
        for k in range(U.shape[0]):
            Y[k + 1] = self.step(U[k])
        return Y

    @property
    def time(self) -> float:
        """The FMU's time (s): k * ts after k steps."""
        return self._k * self.ts


def _to_c(values, x: float):
    element = values._type_
    if element is ctypes.c_bool:
        return bool(x)
    if element in (ctypes.c_float, ctypes.c_double):
        return float(x)
    return int(round(x))


class ModelExchangeInstance:
    """A Model Exchange instance initialized and held in continuous-time mode, to evaluate the
    right-hand side at chosen states and inputs (no integration, no events).

    ``inputs`` (n_in names, real) are set by ``derivatives``; ``parameters`` and ``start`` (name ->
    value) are set before initialization. ``states`` names the n_cont continuous states in the
    order of the FMU's state vector. Use as a context manager; ``close()`` terminates, frees the
    instance and removes the extracted files, also after a failure half-way through opening.
    """

    def __init__(self, path: str | os.PathLike, inputs: Sequence[str],
                 parameters: Mapping[str, float] | None = None,
                 start: Mapping[str, float] | None = None, *, instance_name: str = "cosim-me"):
        self.model = read_model(path)
        if "me" not in self.model.interfaces:
            raise FMUError(f"{self.model.path.name} has no Model Exchange interface")
        self.inputs = tuple(inputs)
        self.states = self.model.states
        self._in_vars = require_variables(self.model, self.inputs, "plant.inputs")
        values = {**(parameters or {}), **(start or {})}
        require_variables(self.model, list(values), "plant.parameters")
        self._logger = _Logger()
        self._unzipdir: str | None = None
        self._fmu = None
        self._instantiated = False
        self._initialized = False
        try:
            self._open(values, instance_name)
        except BaseException:
            self.close()
            raise

    def _open(self, values: Mapping[str, float], instance_name: str) -> None:
        from fmpy import extract

        model = self.model
        v3 = model.fmi_version == 3
        self._unzipdir = extract(str(model.path), unzipdir=tempfile.mkdtemp(prefix="cosim-fmu-"))
        if v3:
            from fmpy.fmi3 import FMU3Model as cls
        else:
            from fmpy.fmi2 import FMU2Model as cls
        self._fmu = fmu = cls(guid=model.guid, unzipDirectory=self._unzipdir,
                              modelIdentifier=model.model_identifiers["me"],
                              instanceName=instance_name)
        prefix = "fmi3" if v3 else "fmi2"

        def call(name, method, *args, **kwargs):
            return _checked_call(model, self._logger, prefix + name, method, *args, **kwargs)

        if v3:
            def log3(env, status, category, message):
                self._logger.add(status, category, message)

            call("InstantiateModelExchange", fmu.instantiate, logMessage=log3)
        else:
            from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

            def log2(env, name, status, category, message):
                self._logger.add(status, category, message)

            cb = fmi2CallbackFunctions()
            self._log_callback = fmi2CallbackLoggerTYPE(log2)
            cb.logger = self._log_callback
            cb.allocateMemory = defaultCallbacks.allocateMemory
            cb.freeMemory = defaultCallbacks.freeMemory
            self._callbacks = cb
            call("Instantiate", fmu.instantiate, callbacks=cb)
            call("SetupExperiment", fmu.setupExperiment, startTime=0.0)
        self._instantiated = True
        set_real = fmu.setFloat64 if v3 else fmu.setReal
        for name, value in values.items():
            call("SetFloat64" if v3 else "SetReal", set_real, [model.variables[name].vr],
                 [float(value)])
        if v3:
            call("EnterInitializationMode", fmu.enterInitializationMode, startTime=0.0)
        else:
            call("EnterInitializationMode", fmu.enterInitializationMode)
        call("ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True
        if v3:
            call("UpdateDiscreteStates", fmu.updateDiscreteStates)
        else:
            call("NewDiscreteStates", fmu.newDiscreteStates)
        call("EnterContinuousTimeMode", fmu.enterContinuousTimeMode)
        n = len(self.states)
        self._x = (ctypes.c_double * n)()
        self._dx = (ctypes.c_double * n)()
        self._set_real, self._call = set_real, call
        self._suffix = "Float64" if v3 else "Real"
        self._get_dx = (fmu.getContinuousStateDerivatives if v3 else fmu.getDerivatives,
                        "GetContinuousStateDerivatives" if v3 else "GetDerivatives")
        self._u_vr = [v.vr for v in self._in_vars]

    def state_vector(self) -> np.ndarray:
        """The continuous states (n_cont,) after initialization (or as last set)."""
        self._call("GetContinuousStates", self._fmu.getContinuousStates, self._x, len(self._x))
        return np.array(self._x[:])

    def nominals(self) -> np.ndarray:
        """The nominal value of each continuous state (n_cont,)."""
        out = (ctypes.c_double * len(self._x))()
        self._call("GetNominalsOfContinuousStates", self._fmu.getNominalsOfContinuousStates,
                   out, len(out))
        return np.array(out[:])

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state derivatives (n_cont,) at states ``x`` (n_cont,) and inputs ``u`` (n_in,), in
        the FMU's units per second; the modes stay as initialized."""
        if self._fmu is None:
            raise FMUError("instance is closed", fmu=self.model.path.name)
        self._x[:] = [float(v) for v in np.asarray(x, dtype=float).reshape(-1)]
        self._call("SetContinuousStates", self._fmu.setContinuousStates, self._x, len(self._x))
        self._call(f"Set{self._suffix}", self._set_real, self._u_vr,
                   [float(v) for v in np.asarray(u, dtype=float).reshape(-1)])
        method, name = self._get_dx
        self._call(name, method, self._dx, len(self._dx))
        return np.array(self._dx[:])

    def close(self) -> None:
        """Terminate (if initialized), free the instance, unload the library, remove the files."""
        fmu, self._fmu = self._fmu, None
        unzipdir, self._unzipdir = self._unzipdir, None
        instantiated, initialized = self._instantiated, self._initialized
        self._instantiated = self._initialized = False
        _release(fmu, instantiated, initialized, unzipdir)

    def __enter__(self) -> "ModelExchangeInstance":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def simulate_me(
    path: str | os.PathLike,
    inputs: Sequence[str],
    outputs: Sequence[str],
    U: np.ndarray,
    ts: float,
    start: Mapping[str, float] | None = None,
    parameters: Mapping[str, float] | None = None,
    *,
    relative_tolerance: float = 1e-8,
) -> np.ndarray:
    """Model Exchange run through FMPy's CVode with event handling; returns Y (N+1, n_out).

    ``U`` (N, n_in) is held (ZOH) over [k ts, (k+1) ts): each jump is an input event. Y[k] is the
    output at t = k ts before the input jump there (as a CoSimSession returns it).
    """
    from fmpy import simulate_fmu

    model = read_model(path)
    if "me" not in model.interfaces:
        raise FMUError(f"{model.path.name} does not support Model Exchange")
    require_variables(model, list(inputs), "plant.inputs")
    require_variables(model, list(outputs), "plant.outputs")
    U = np.asarray(U, dtype=float)
    if U.ndim == 1:
        U = U[:, None]
    n = U.shape[0]
    t = np.arange(n + 1) * ts
    table = np.zeros(2 * n, dtype=[("time", np.float64)] + [(name, np.float64) for name in inputs])
    table["time"][0::2] = t[:-1]
    table["time"][1::2] = t[1:]
    for j, name in enumerate(inputs):
        table[name][0::2] = U[:, j]
        table[name][1::2] = U[:, j]
    values = {**(parameters or {}), **(start or {})}
    logger = _Logger()

    def log(*args):
        status, category, message = args[-3], args[-2], args[-1]
        logger.add(status, category, message)

    try:
        result = simulate_fmu(
            str(model.path), validate=False, fmi_type="ModelExchange", start_time=0.0,
            stop_time=n * ts, solver="CVode", relative_tolerance=relative_tolerance,
            output_interval=ts, start_values=values, input=table, output=list(outputs),
            record_events=True, logger=log,
        )
    except Exception as exc:
        function = getattr(exc, "function", None)
        status = getattr(exc, "status", None)
        raise FMUError(str(exc), function=function,
                       status=_STATUS_NAMES[status] if isinstance(status, int) and 0 <= status < 6 else None,
                       log=logger.text(), fmu=model.path.name) from None
    times = result["time"]
    # first row at or after each grid time (rows at events come in before/after pairs)
    rows = np.searchsorted(times, t - 1e-9 * ts)
    rows = np.minimum(rows, len(times) - 1)
    if not np.allclose(times[rows], t, atol=1e-9 * ts + 1e-12):
        raise FMUError(f"{model.path.name}: ME result misses grid times", fmu=model.path.name)
    return np.column_stack([np.asarray(result[name], dtype=float)[rows] for name in outputs])
