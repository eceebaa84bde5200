"""Scenario files: TOML parsed into frozen dataclasses at load time.

Every key is checked when the file is loaded: an unknown key, a wrong type or a missing file is a
``ScenarioError`` that names the key path (and the nearest valid key), so nothing runs on a bad
scenario. Units: seconds, hertz and the plant's own units (those of its model description).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.errors import ScenarioError

__all__ = [
    "Limiter",
    "PlantConfig",
    "ExcitationConfig",
    "ImitatorConfig",
    "ControllerConfig",
    "BaselineConfig",
    "ReferenceConfig",
    "ValidationConfig",
    "SweepConfig",
    "ExportConfig",
    "Scenario",
    "load_scenario",
    "parse_scenario",
    "check_scenario",
    "section_hash",
]


@dataclass(frozen=True)
class Limiter:
    """One limiter of the plant: a state variable clamped to [lower, upper].

    ``activity`` optionally names an FMU output that is 1 while the limiter is active; without it
    the recorder detects the limiter from the state reaching its bound.
    """

    name: str
    variable: str
    lower: float
    upper: float
    activity: str = ""


@dataclass(frozen=True)
class PlantConfig:
    """The plant FMU and how it is used.

    ``fmu`` is the name of one of our plants (``"HydraulicDrive"``) or a path, relative to the
    scenario file; after loading, a path is absolute. ``states`` are read back as the full state
    vector (n_x), ``inputs`` are set (n_u), ``outputs`` are the controlled outputs (n_y; the first
    is the one the metrics speak of). ``input_min``/``input_max`` are the actuator limits (n_u).
    ``initial_parameters`` maps a state to the parameter that sets its initial value, for an FMU
    whose state variable cannot be set before initialization (``initial="calculated"``).
    """

    fmu: str
    inputs: tuple[str, ...]
    states: tuple[str, ...]
    outputs: tuple[str, ...]
    input_min: tuple[float, ...]
    input_max: tuple[float, ...]
    ts: float
    fmi_version: int = 2
    interface: str = "cs"
    step_size: float = 0.0
    limiters: tuple[Limiter, ...] = ()
    parameters: dict[str, float] = field(default_factory=dict)
    initial_parameters: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ExcitationConfig:
    """Excitation runs (paper section 4): sines and meanders over amplitude x frequency ladders.

    ``amplitudes`` empty lets the recorder choose them per category; ``frequencies`` in Hz,
    ``duration`` in s per run; ``interface`` empty takes the plant's. ``start_states`` (n_x each)
    start every signal group from each of these states (empty: the FMU's start values, rest).
    ``zero_mean`` adds the zero-mean designs (``centered_meander``: a meander about the run's
    start, ``doublets``: short +-pulses) to the signals ``"always"``, ``"never"``, or (``"auto"``)
    only when a category stays empty without them (an integrating plant drifting into a stop).
    """

    signals: tuple[str, ...] = ("sine", "meander")
    frequencies: tuple[float, ...] = (0.2, 0.5, 1.0, 2.0, 5.0)
    amplitudes: tuple[float, ...] = ()
    offsets: tuple[float, ...] = (0.0,)
    duration: float = 5.0
    runs_per_category: int = 10
    interface: str = ""
    workers: int = 2
    test_fraction: float = 0.1
    start_states: tuple[tuple[float, ...], ...] = ()
    zero_mean: str = "auto"


@dataclass(frozen=True)
class ImitatorConfig:
    """Neural imitator of the plant (paper section 3, eq. 7, and section 5 items 2-3).

    ``hidden`` empty takes eq. 7: 4 n_sat + 2 n_lin ReLU neurons in one layer. ``linear`` > 0 puts
    a first hidden layer of that many neurons without activation ahead of them (the paper's
    HydraulicDrive variant). ``mode`` is ``"state"`` or ``"delay"``. With ``search`` the structure
    grows from eq. 7 for up to ``search_steps`` steps until the worst free-run NRMSE on held-out
    runs is at most ``search_target``. ``residual`` predicts the increment x[k+1] - x[k].
    A search that misses its target is a warning (console and report), an error with
    ``require_target``.
    """

    mode: str = "state"
    hidden: tuple[int, ...] = ()
    linear: int = 0
    epochs: int = 400
    batch_size: int = 512
    learning_rate: float = 3e-3
    target_loss: float = 0.0
    patience: int = 40
    lbfgs: bool = True
    dtype: str = "float64"
    search: bool = False
    search_steps: int = 4
    search_target: float = 0.01
    residual: bool = True
    require_target: bool = False


@dataclass(frozen=True)
class ControllerConfig:
    """Neural controller trained through the frozen imitator (paper section 5 item 4).

    ``initial_min``/``initial_max`` bound the initial states drawn for training (n_x each; empty
    takes the validation ranges). ``loss``: ``"itae"`` (time-weighted absolute error, the default
    for regulation), ``"mse"`` (tracking). ``horizon`` in s. ``warm_start`` is ``"lqr"`` or
    ``"none"``. ``terminal_weight`` adds the mean normalized |state| over the last tenth of the
    horizon to the loss; ``grad_clip`` bounds the gradient norm (0: off). ``clamp_limiters``
    clamps the imitator's predicted states to the limiter bounds in the rollouts;
    ``model_spread`` (fraction) scales each training trajectory's predicted increments by a factor
    drawn uniform in [1 - spread, 1 + spread], for robustness to the imitator's errors.
    ``soft_band`` (units of the output) > 0 makes the error term b log(1 + |e| / b): linear in the
    band, logarithmic beyond, so the loss counts time outside the band more than excursion size.
    ``local_radius`` in (0, 1) adds a hinge on the spectral radius of the imitator loop linearized
    at the origin above that value (regulation only; 0: off).
    """

    mode: str = "regulation"
    hidden: tuple[int, ...] = (24, 8)
    activation: str = "leaky_relu"
    zero_at_origin: bool = True
    loss: str = "itae"
    effort_weight: float = 0.0
    horizon: float = 3.0
    initial_min: tuple[float, ...] = ()
    initial_max: tuple[float, ...] = ()
    reference_min: float = 0.0
    reference_max: float = 0.0
    n_train: int = 256
    n_holdout: int = 64
    epochs: int = 300
    batch_size: int = 64
    learning_rate: float = 3e-3
    warm_start: str = "lqr"
    terminal_weight: float = 0.0
    grad_clip: float = 1.0
    clamp_limiters: bool = True
    model_spread: float = 0.0
    soft_band: float = 0.0
    local_radius: float = 0.0


@dataclass(frozen=True)
class BaselineConfig:
    """LQR baseline on the linear model without limiters.

    ``linear_model``: ``"linearize"`` (Model Exchange derivatives of the FMU at the origin, limiters
    inactive), ``"identify"`` (discrete-time Ad, Bd at ts by least squares on the recorded steps
    where no limiter is active), ``"given"`` (continuous-time ``a`` (n_x x n_x) and ``b``
    (n_x x n_u) below, ZOH-discretized) or ``"auto"``: linearize when the FMU has Model Exchange,
    identify otherwise.
    ``q``/``r`` are diagonals; empty takes Bryson's rule from ``state_max``/``input_max`` (empty:
    the limiter bounds, the validation initial deviations and the actuator limits).
    """

    linear_model: str = "auto"
    a: tuple[tuple[float, ...], ...] = ()
    b: tuple[tuple[float, ...], ...] = ()
    q: tuple[float, ...] = ()
    r: tuple[float, ...] = ()
    state_max: tuple[float, ...] = ()
    input_max: tuple[float, ...] = ()


@dataclass(frozen=True)
class ReferenceConfig:
    """The reference profile of a tracking validation (``[validation.reference]``, units of the
    controlled output, times in s).

    Steps at given times: r = ``values[i]`` from ``times[i]`` on (0 before ``times[0]``). A sine
    of ``sine_amplitude`` at ``sine_frequency`` Hz starting at ``sine_start`` (0: none) rides on
    the level held then. Or ``csv`` (relative to the scenario file): columns ``t`` and one per
    controlled output, each row held until the next. The profile runs ``duration`` s (0: the
    validation's). Random step sequences: ``n_sequences`` runs of ``sequence_steps`` steps,
    ``step_interval`` s apart, sizes uniform in [``step_min``, ``step_max``] with a random sign,
    levels kept in the controller's [reference_min, reference_max].
    """

    times: tuple[float, ...] = ()
    values: tuple[float, ...] = ()
    sine_amplitude: float = 0.0
    sine_frequency: float = 0.0
    sine_start: float = 0.0
    csv: str = ""
    duration: float = 0.0
    n_sequences: int = 200
    sequence_steps: int = 3
    step_interval: float = 2.0
    step_min: float = 0.5
    step_max: float = 0.0


@dataclass(frozen=True)
class ValidationConfig:
    """Closed-loop validation on the real FMU.

    ``initial_state`` is the test case (n_x); ``n_random`` further initial states are drawn from
    ``random_min``/``random_max`` (n_x each; empty takes the controller's training ranges).
    ``duration`` in s, ``bands`` as fractions of the initial deviation.
    """

    initial_state: tuple[float, ...] = ()
    duration: float = 5.0
    bands: tuple[float, ...] = (0.02, 0.05)
    n_random: int = 200
    random_min: tuple[float, ...] = ()
    random_max: tuple[float, ...] = ()
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)


@dataclass(frozen=True)
class SweepConfig:
    """Monte-Carlo robustness sweep: parameter spreads in percent, by FMU parameter name.

    A parameter varies uniformly within +-``spread_percent`` of its nominal value (the plant's
    override, else the FMU's start value), or within [``range_min``, ``range_max``] (both given,
    plant units). ``initial``: ``"random"`` draws each variation's initial state from the
    validation's random ranges (else the controller's), ``"test_case"`` starts every variation from
    ``validation.initial_state``. ``duration`` 0 takes the validation's; ``scheduler`` empty runs a
    local Dask cluster of ``workers`` processes; ``chunk_size`` variations per task; a failed task
    is retried ``retries`` times.
    """

    n_variations: int = 100
    spread_percent: dict[str, float] = field(default_factory=dict)
    scheduler: str = ""
    range_min: dict[str, float] = field(default_factory=dict)
    range_max: dict[str, float] = field(default_factory=dict)
    initial: str = "random"
    duration: float = 0.0
    workers: int = 2
    chunk_size: int = 32
    retries: int = 2


@dataclass(frozen=True)
class ExportConfig:
    """The export stage's controller FMU: ``fmi_version`` 2 or 3 (FMI 2.0 or 3.0 Co-Simulation;
    ``cosim export-fmu --fmi-version`` overrides it)."""

    fmi_version: int = 2


@dataclass(frozen=True)
class Scenario:
    """A whole scenario. ``path`` is the file it came from, ``hash`` the sha256 of its content."""

    name: str
    plant: PlantConfig
    seed: int = 0
    output: str = "runs"
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)
    imitator: ImitatorConfig = field(default_factory=ImitatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    path: str = ""
    hash: str = ""

    @property
    def run_dir(self) -> Path:
        """The run folder ``<output>/<name>``."""
        return Path(self.output) / self.name


_INTERNAL = {"path", "hash"}
_CHOICES = {
    "plant.interface": ("cs", "me"),
    "plant.fmi_version": (2, 3),
    "excitation.interface": ("", "cs", "me"),
    "imitator.mode": ("state", "delay"),
    "imitator.dtype": ("float32", "float64"),
    "controller.mode": ("regulation", "tracking"),
    "controller.activation": ("leaky_relu", "relu", "tanh"),
    "controller.loss": ("itae", "iae", "mse"),
    "controller.warm_start": ("lqr", "none"),
    "baseline.linear_model": ("auto", "linearize", "identify", "given"),
    "excitation.zero_mean": ("auto", "always", "never"),
    "sweep.initial": ("random", "test_case"),
    "export.fmi_version": (2, 3),
}
_SIGNALS = ("sine", "meander", "centered_meander", "doublets")


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        return f"list of {_type_name(args[0])}"
    if origin is dict:
        return f"table of {_type_name(typing.get_args(tp)[1])}s"
    if dataclasses.is_dataclass(tp):
        return "table"
    return {float: "number", int: "integer", str: "string", bool: "boolean"}.get(tp, str(tp))


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in the dataclass's form."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        raise TypeError("unions are not used in the schema")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(f"expected a table, got {type(value).__name__}", key)
        return _build(tp, value, key)
    if origin is tuple:
        (item,) = typing.get_args(tp)[:1]
        if not isinstance(value, list):
            raise ScenarioError(f"expected a {_type_name(tp)}, got {type(value).__name__}", key)
        return tuple(_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ScenarioError(f"expected a table, got {type(value).__name__}", key)
        return {str(k): _convert(v, typing.get_args(tp)[1], f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"expected true or false, got {value!r}", key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"expected an integer, got {value!r}", key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"expected a number, got {value!r}", key)
        if not math.isfinite(value):
            raise ScenarioError(f"expected a finite number, got {value!r}", key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"expected a string, got {value!r}", key)
        return value
    raise TypeError(f"unsupported schema type {tp!r}")


def _build(cls: type, table: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _INTERNAL}
    for key in table:
        if key not in fields:
            path = f"{prefix}.{key}" if prefix else key
            near = difflib.get_close_matches(key, list(fields), n=1)
            hint = f"; did you mean '{near[0]}'?" if near else f"; valid keys: {', '.join(fields)}"
            raise ScenarioError(f"unknown key '{key}'{hint}", path)
    kwargs = {}
    for name, f in fields.items():
        path = f"{prefix}.{name}" if prefix else name
        if name in table:
            kwargs[name] = _convert(table[name], hints[name], path)
            choices = _CHOICES.get(path)
            if choices is not None and kwargs[name] not in choices:
                raise ScenarioError(
                    f"{kwargs[name]!r} is not one of {', '.join(map(repr, choices))}", path
                )
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"missing required key '{name}'", path)
    return cls(**kwargs)


def _check(s: Scenario) -> None:
    """Cross-field checks that the types alone do not catch."""
    p = s.plant
    n_x, n_u = len(p.states), len(p.inputs)
    if n_x == 0:
        raise ScenarioError("at least one state is needed", "plant.states")
    if n_u == 0:
        raise ScenarioError("at least one input is needed", "plant.inputs")
    if not p.outputs:
        raise ScenarioError("at least one controlled output is needed", "plant.outputs")
    if p.ts <= 0:
        raise ScenarioError(f"the sample period must be positive, got {p.ts}", "plant.ts")
    if p.step_size < 0 or p.step_size > p.ts:
        raise ScenarioError("step_size must lie in [0, ts] (0 takes the FMU's default)",
                            "plant.step_size")
    for key, vec, n in (("plant.input_min", p.input_min, n_u), ("plant.input_max", p.input_max, n_u)):
        if len(vec) != n:
            raise ScenarioError(f"expected {n} values (one per input), got {len(vec)}", key)
    for i, (lo, hi) in enumerate(zip(p.input_min, p.input_max)):
        if not lo < hi:
            raise ScenarioError(f"input_min {lo} is not below input_max {hi}", f"plant.input_max[{i}]")
    for i, lim in enumerate(p.limiters):
        if not lim.lower < lim.upper:
            raise ScenarioError(f"lower {lim.lower} is not below upper {lim.upper}",
                                f"plant.limiters[{i}].upper")
        # A near miss may be a misspelt state, not a wrong limiter: check_scenario, which knows the
        # FMU's names, says which one (plant.states are checked before the limiters).
        if lim.variable not in p.states and not _near(lim.variable, p.states):
            raise ScenarioError(f"limited variable '{lim.variable}' is not among plant.states "
                                f"({', '.join(p.states)})", f"plant.limiters[{i}].variable")
    names = [lim.name for lim in p.limiters]
    if len(set(names)) != len(names):
        raise ScenarioError("limiter names must be unique", "plant.limiters")
    for name in p.initial_parameters:
        if name not in p.states and not _near(name, p.states):
            raise ScenarioError(f"{name!r} is not among plant.states ({', '.join(p.states)})",
                                f"plant.initial_parameters.{name}")
    e = s.excitation
    for i, vec in enumerate(e.start_states):
        if len(vec) != n_x:
            raise ScenarioError(f"expected {n_x} values (one per state), got {len(vec)}",
                                f"excitation.start_states[{i}]")
    for i, sig in enumerate(e.signals):
        if sig not in _SIGNALS:
            raise ScenarioError(f"unknown signal {sig!r}; one of {', '.join(_SIGNALS)}",
                                f"excitation.signals[{i}]")
    if e.duration <= 0:
        raise ScenarioError("must be positive", "excitation.duration")
    if not 0 < e.test_fraction < 1:
        raise ScenarioError("must lie strictly between 0 and 1", "excitation.test_fraction")
    if e.workers < 1:
        raise ScenarioError("must be at least 1", "excitation.workers")
    if any(f <= 0 for f in e.frequencies):
        raise ScenarioError("frequencies must be positive", "excitation.frequencies")
    for key, vec in (("controller.initial_min", s.controller.initial_min),
                     ("controller.initial_max", s.controller.initial_max),
                     ("validation.initial_state", s.validation.initial_state),
                     ("validation.random_min", s.validation.random_min),
                     ("validation.random_max", s.validation.random_max),
                     ("baseline.q", s.baseline.q),
                     ("baseline.state_max", s.baseline.state_max)):
        if vec and len(vec) != n_x:
            raise ScenarioError(f"expected {n_x} values (one per state), got {len(vec)}", key)
    for key, vec in (("baseline.r", s.baseline.r), ("baseline.input_max", s.baseline.input_max)):
        if vec and len(vec) != n_u:
            raise ScenarioError(f"expected {n_u} values (one per input), got {len(vec)}", key)
    if s.baseline.linear_model == "given":
        b = s.baseline
        if len(b.a) != n_x or any(len(row) != n_x for row in b.a):
            raise ScenarioError(f"expected a {n_x} x {n_x} matrix", "baseline.a")
        if len(b.b) != n_x or any(len(row) != n_u for row in b.b):
            raise ScenarioError(f"expected a {n_x} x {n_u} matrix", "baseline.b")
    if s.validation.duration <= 0:
        raise ScenarioError("must be positive", "validation.duration")
    if s.controller.horizon <= 0:
        raise ScenarioError("must be positive", "controller.horizon")
    _check_reference(s)


def _check_reference(s: Scenario) -> None:
    """The tracking keys: a reference range, and a ``[validation.reference]`` that fits it."""
    ref, c = s.validation.reference, s.controller
    if c.mode == "tracking" and not c.reference_min < c.reference_max:
        raise ScenarioError("tracking needs reference_min < reference_max",
                            "controller.reference_max")
    if len(ref.times) != len(ref.values):
        raise ScenarioError(f"{len(ref.times)} times for {len(ref.values)} values",
                            "validation.reference.values")
    if any(b <= a for a, b in zip(ref.times, ref.times[1:])) or any(t < 0 for t in ref.times):
        raise ScenarioError("times must be >= 0 and increasing", "validation.reference.times")
    if ref.csv and ref.times:
        raise ScenarioError("give steps (times, values) or a csv, not both", "validation.reference.csv")
    for key in ("sine_amplitude", "sine_frequency", "sine_start", "duration", "step_min",
                "step_max"):
        if getattr(ref, key) < 0:
            raise ScenarioError("must be >= 0", f"validation.reference.{key}")
    if ref.sine_amplitude > 0 and ref.sine_frequency <= 0:
        raise ScenarioError("a sine needs a positive frequency", "validation.reference.sine_frequency")
    if ref.n_sequences < 0 or ref.sequence_steps < 1:
        raise ScenarioError("n_sequences must be >= 0 and sequence_steps >= 1",
                            "validation.reference.sequence_steps")
    if ref.step_interval <= 0:
        raise ScenarioError("must be positive", "validation.reference.step_interval")
    if ref.step_max and ref.step_max < ref.step_min:
        raise ScenarioError("step_max must be 0 (the reference span) or >= step_min",
                            "validation.reference.step_max")
    if c.mode == "tracking":
        levels = [v for v in ref.values]
        for i, v in enumerate(levels):
            if not c.reference_min <= v <= c.reference_max:
                raise ScenarioError(f"{v} lies outside controller.reference_min/max "
                                    f"[{c.reference_min}, {c.reference_max}]",
                                    f"validation.reference.values[{i}]")


def _near(name: str, names) -> list[str]:
    """The names close to ``name``, ignoring case (nearest first)."""
    lower = {n.lower(): n for n in names}
    return [lower[n] for n in difflib.get_close_matches(name.lower(), list(lower), n=3)]


def section_hash(obj: Any) -> str:
    """sha256 of a dataclass (or plain value) in canonical JSON: stable across runs and comments."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def parse_scenario(table: dict, path: str | Path = "", base_dir: str | Path | None = None) -> Scenario:
    """Build a ``Scenario`` from a parsed TOML table.

    A plant ``fmu`` that contains a path separator or ends in ``.fmu`` is taken as a file relative
    to ``base_dir`` (default: the scenario file's folder) and must exist.
    """
    path = str(path)
    try:
        scenario = _build(Scenario, table, "")
        if base_dir is None:
            base_dir = Path(path).parent if path else Path.cwd()
        fmu = scenario.plant.fmu
        if fmu.endswith(".fmu") or "/" in fmu or "\\" in fmu:
            resolved = (Path(base_dir) / fmu).resolve()
            if not resolved.is_file():
                raise ScenarioError(f"FMU file not found: {resolved}", "plant.fmu")
            scenario = dataclasses.replace(
                scenario, plant=dataclasses.replace(scenario.plant, fmu=str(resolved)))
        ref = scenario.validation.reference
        if ref.csv:
            csv = (Path(base_dir) / ref.csv).resolve()
            if not csv.is_file():
                raise ScenarioError(f"reference CSV not found: {csv}", "validation.reference.csv")
            scenario = dataclasses.replace(scenario, validation=dataclasses.replace(
                scenario.validation, reference=dataclasses.replace(ref, csv=str(csv))))
        _check(scenario)
    except ScenarioError as err:
        if path and err.path is None:
            raise ScenarioError(err.reason, key=err.key, path=path) from None
        raise
    canonical = dataclasses.replace(scenario, path="", hash="")
    return dataclasses.replace(scenario, path=path, hash=section_hash(canonical))


def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario TOML file."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"not valid TOML: {err}", path=str(path)) from None
    return parse_scenario(table, path=str(path))



def check_scenario(scenario: Scenario) -> Any:
    """Check every variable name of ``scenario`` against its plant FMU; return the ``ModelInfo``.

    Resolves ``plant.fmu`` (one of our plants by name, built on first use, or a file) and reads its
    model description. Raises ``ScenarioError`` naming the key path (and the nearest valid name)
    for a plant that does not exist, an interface or FMI version the FMU does not have, a variable
    that is not in the FMU, or one of the wrong causality (inputs must be inputs, parameter
    overrides parameters), a state that can be set neither before initialization nor through
    ``plant.initial_parameters``, and ``baseline.linear_model = "linearize"`` without Model
    Exchange.
    """
    # Imported here: parsing a scenario needs no FMU; only this check reads the model description.
    from cosim.fmu import read_model, require_settable_states, require_variables
    from cosim.identification import resolve_linear_model
    from cosim.plants import resolve_fmu

    p = scenario.plant
    try:
        model = read_model(resolve_fmu(p.fmu, fmi_version=p.fmi_version))
        if model.fmi_version != p.fmi_version:
            raise ScenarioError(f"the FMU is FMI {model.fmi_version}.0; set fmi_version = "
                                f"{model.fmi_version}", "plant.fmi_version")
        for key, interface in (("plant.interface", p.interface),
                               ("excitation.interface", scenario.excitation.interface)):
            if interface and interface not in model.interfaces:
                raise ScenarioError(f"the FMU has no {interface!r} interface (it has "
                                    f"{', '.join(model.interfaces)})", key)
        groups = [("plant.inputs", p.inputs, "input"), ("plant.states", p.states, ""),
                  ("plant.outputs", p.outputs, "")]
        for key, names, causality in groups:
            variables = require_variables(model, names, key)
            _check_causality(variables, causality, [f"{key}[{i}]" for i in range(len(names))])
        refs = [(f"plant.limiters[{i}].variable", lim.variable) for i, lim in enumerate(p.limiters)]
        refs += [(f"plant.initial_parameters.{n}", n) for n in p.initial_parameters]
        for key, name in refs:
            if name not in p.states:
                raise ScenarioError(f"'{name}' is not among plant.states ({', '.join(p.states)}); "
                                    f"nearest: {', '.join(_near(name, p.states))}", key)
        require_settable_states(model, p.states, p.initial_parameters)
        resolve_linear_model(scenario.baseline.linear_model, model.interfaces)
        singles = [(f"plant.limiters[{i}].activity", lim.activity, "")
                   for i, lim in enumerate(p.limiters) if lim.activity]
        singles += [(f"plant.parameters.{k}", k, "parameter") for k in p.parameters]
        singles += [(f"sweep.spread_percent.{k}", k, "parameter") for k in scenario.sweep.spread_percent]
        for key, name, causality in singles:
            try:
                variables = require_variables(model, [name], key)
            except ScenarioError as err:
                raise ScenarioError(err.reason, key=key) from None
            _check_causality(variables, causality, [key])
    except ScenarioError as err:
        if scenario.path and err.path is None:
            raise ScenarioError(err.reason, key=err.key, path=scenario.path) from None
        raise
    return model


def _check_causality(variables: list, causality: str, keys: list[str]) -> None:
    if not causality:
        return
    for var, key in zip(variables, keys):
        if var.causality != causality:
            raise ScenarioError(f"variable {var.name!r} has causality {var.causality!r}, "
                                f"expected {causality!r}", key)
