"""Scenario files: TOML parsed into frozen dataclasses at load time.

Every key is checked when the file is loaded: an unknown key, a wrong type or a missing file is a
``ScenarioError`` that names the key path (and the nearest valid key), so nothing runs on a bad
scenario. Units: seconds, hertz and the plant's own units (those of its model description).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cosim.errors import ScenarioError
from cosim.schema import (SIGNALS, build_table, check_meaning, check_measured, check_reference,
                          nearest_state, section_hash)

__all__ = ["Limiter", "PlantConfig", "ExcitationConfig", "ImitatorConfig", "ControllerConfig",
           "BaselineConfig", "ReferenceConfig", "ValidationConfig", "CertificateConfig",
           "SweepConfig", "ExportConfig", "AggregationConfig", "Scenario", "load_scenario",
           "parse_scenario", "nearest_state", "section_hash"]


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
    scenario file; after loading, a path is absolute. ``states``: the full state vector read back
    (n_x); empty: only ``outputs`` are measured (output feedback, docs/design.md). ``inputs`` are
    set (n_u), ``outputs`` the controlled outputs (n_y; the metrics speak of the first).
    ``initial_parameters`` maps a state to the parameter that sets its initial value, for an FMU
    whose state variable cannot be set before initialization (``initial="calculated"``).
    """

    fmu: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    input_min: tuple[float, ...]
    input_max: tuple[float, ...]
    ts: float
    states: tuple[str, ...] = ()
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
    ``closed_loop_runs`` (output feedback only: ``plant.states`` empty) adds that many closed-loop
    runs of the LQR with its deadbeat window observer of the imitator's largest order, from start
    states uniform in ``controller.initial_min/max``, ``duration`` s each, with a random dither of
    up to ``closed_loop_dither`` (units of the input) held 0.05 s: where a controller's runs go
    (moving starts, braking on the limits), which excitation from rest does not reach.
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
    closed_loop_runs: int = 0
    closed_loop_dither: float = 2.0


@dataclass(frozen=True)
class ImitatorConfig:
    """Neural imitator of the plant (paper section 3, eq. 7, and section 5 items 2-3).

    ``hidden`` empty takes eq. 7: 4 n_sat + 2 n_lin ReLU neurons in one layer. ``linear`` > 0 puts
    a first hidden layer of that many neurons without activation ahead of them (the paper's
    HydraulicDrive variant). ``mode`` is ``"state"`` or ``"delay"``; ``order`` the delays n of
    delay mode (0: the FMU's number of continuous states). With ``search`` the structure grows
    from eq. 7 for up to ``search_steps`` steps (delay mode without states: the order grows from
    1) until the worst free-run NRMSE on held-out runs is at most ``search_target``;
    ``search_from`` > 0 skips training the first growth steps (known to miss: the structures
    tried are those of the growth from eq. 7 either way). The order search's
    ``search_criterion``: ``"free_run"`` (the imitator's, as above) or ``"linear_free_run"`` (the
    linear part's free run on the held-out runs without limits, in units of each run's range:
    ``cosim.linear_order``). ``residual`` predicts the increment;
    ``difference`` (delay mode) reads the output history as its differences, for a plant whose
    dynamics do not depend on the output's level; ``skip`` adds the least-squares linear fit of
    the runs without limits to the network. A missed target is a warning, an error with
    ``require_target``. ``free_run_steps`` > 0 (delay mode) fine-tunes the one-step fit on its
    own free runs of that many samples for ``free_run_iterations`` batches, then for
    ``free_run_whole_iterations`` batches of free runs over whole training runs
    (training/free_run.py).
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
    search_from: int = 0
    search_target: float = 0.01
    search_criterion: str = "free_run"
    residual: bool = True
    require_target: bool = False
    order: int = 0
    difference: bool = False
    skip: bool = False
    free_run_steps: int = 0
    free_run_iterations: int = 1500
    free_run_whole_iterations: int = 0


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
    ``soft_band_relative`` > 0 (regulation) makes that band this fraction of each trajectory's own
    initial |y - r|, as the settling bands are (training/rollout.py ``rollout_loss``).
    ``overshoot_weight`` > 0 (regulation) adds that weight times each trajectory's overshoot (the
    metric's, as a fraction of its initial |y - r|, capped at 1) to the loss.
    ``local_radius`` in (0, 1) adds a hinge on the spectral radius of the imitator loop linearized
    at the origin above that value (regulation only; 0: off). ``certificate_weight`` >= 0 adds
    that weight times a surrogate of how far the closed-form certified set falls short of the
    state scales (training/certified_region.py; regulation only; 0: off), to enlarge the certificate.
    ``robust``: go on training through imitators of ``robust_variants`` FMU variants of [sweep]
    for ``robust_epochs`` (0: epochs/3), ``robust_loss`` over them (mean or ``robust_quantile``).
    ``robust_corners`` adds that many vertices of the spread's box as variants: those where the
    nominal controller loses most often to the LQR (FMU runs from random initial states).
    ``robust_lqr_weight`` > 0 adds that weight times each rollout's excess loss over the LQR's
    from the same state through the same member (the sweep's criterion, in the loss's terms).
    ``rest_radius`` > 0 (output feedback, an imitator with ``skip``): the controller trains
    through the imitator with its network's slope at rest removed within about that many
    spreads of the imitator's features (``LinearAtRest`` of training/output_feedback.py), so the
    loop near rest is the linear fit's; 0: the imitator as it is.
    ``robust_radius_weight`` > 0 adds that weight times the mean over the members of the excess
    of the loop's spectral radius at the origin over the LQR loop's through the same member (both
    linearized through that member's imitator): near the origin, where the settling bands are
    crossed, the network then decays at least as fast as the LQR on every variant.
    ``start`` (output feedback only): ``"reconstruction"`` starts the window controller from a
    full-state controller on the window's reconstruction x = M w, trained from the recorded runs
    alone (their states reconstructed from their windows, a state-mode imitator of them,
    ``start_epochs`` epochs at ``start_learning_rate`` through it from the LQR, in
    ``initial_min/max``; ``train_reconstructed_start`` of training/output_feedback.py), then
    fine-tuned for ``epochs`` at ``learning_rate`` through the delay imitator; ``"warm_start"``:
    the window controller from ``warm_start`` (the LQR with its window observer).
    ``reconstruction``: how that start's recorded states are reconstructed, ``"window"`` x = M w
    of each window, ``"filter"`` the Kalman filter of the limited linear model started from it
    (``reconstruct_recording`` of cosim/output_feedback.py; needs a continuous linear model).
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
    soft_band_relative: float = 0.0
    overshoot_weight: float = 0.0
    local_radius: float = 0.0
    certificate_weight: float = 0.0
    robust: bool = False
    robust_variants: int = 8
    robust_loss: str = "mean"
    robust_quantile: float = 0.9
    robust_epochs: int = 0
    robust_corners: int = 0
    robust_lqr_weight: float = 0.0
    rest_radius: float = 0.0
    robust_radius_weight: float = 0.0
    start: str = "reconstruction"
    start_epochs: int = 150
    start_learning_rate: float = 3e-3
    reconstruction: str = "window"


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
class CertificateConfig:
    """The stability certificate of the controller-imitator loop (the certify stage,
    cosim/certificate.py) and its check on the FMU (cosim/certification.py).

    ``margin`` in (0, 1): the required decrease V(x+) <= (1 - margin (1 - rho^2)) V(x) everywhere on
    the certified set, rho the spectral radius of the loop linearized at the origin. ``grid``: chord segments of the MILP's bounds of the squares (tanh gets 4 x);
    ``bisections`` on log c after growing by factors of 4 up to ``c_max_factor`` times the closed
    form; each MILP within ``node_limit`` branch-and-bound nodes (a work limit, so the certificate
    is the same at any machine load) and ``time_limit`` s (a safety only: a check it stops is
    reported as such in certificate.json, and its outcome depends on the machine). ``n_error`` FMU one-step samples bound the plant's error, with
    the sampled maximum multiplied by ``safety``; ``n_boundary`` FMU closed-loop runs of
    ``duration`` s (0: the validation's) from the boundary of the plant's certified set, converged
    when |x|_P has shrunk by the factor ``tolerance``.
    """

    margin: float = 0.5
    grid: int = 24
    bisections: int = 3
    node_limit: int = 1000
    time_limit: float = 300.0
    c_max_factor: float = 1e4
    n_error: int = 2000
    safety: float = 2.0
    n_boundary: int = 1000
    duration: float = 0.0
    tolerance: float = 1e-3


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
class AggregationConfig:
    """Closed-loop data aggregation (the aggregate stage, training/aggregation.py; off by default).
    A round: ``runs`` FMU closed-loop runs of the controller from random states with ``dither``
    (fraction of the actuator half range, a random level held ``dither_hold`` s) added to u join
    the dataset by category; imitator and controller are fine-tuned (``imitator_epochs``,
    ``controller_epochs``; 0: a fifth, a third of their epochs) at ``rate_factor`` times their
    learning rates. Rounds stop after ``rounds`` or
    when neither the imitator's free-run NRMSE along ``eval_runs`` undithered runs nor the
    FMU-vs-imitator settling gap beats its best by ``tolerance`` (relative); ``duration`` s per
    run (0: validation.duration). docs/design.md, "Closed-loop data aggregation"."""

    enabled: bool = False
    rounds: int = 3
    runs: int = 32
    eval_runs: int = 32
    dither: float = 0.1
    dither_hold: float = 0.05
    duration: float = 0.0
    tolerance: float = 0.02
    imitator_epochs: int = 0
    controller_epochs: int = 0
    rate_factor: float = 0.1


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
    certificate: CertificateConfig = field(default_factory=CertificateConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    aggregation: AggregationConfig = field(default_factory=AggregationConfig)
    path: str = ""
    hash: str = ""

    @property
    def run_dir(self) -> Path:
        """The run folder ``<output>/<name>``."""
        return Path(self.output) / self.name


def _check(s: Scenario) -> None:
    """Cross-field checks that the types alone do not catch."""
    if not s.name.strip() or s.name in (".", "..") or "/" in s.name or "\\" in s.name:
        raise ScenarioError(f"{s.name!r} is not a folder name (the run folder is output/name)",
                            "name")
    p = s.plant
    n_x, n_u = len(p.states), len(p.inputs)
    check_measured(s)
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
        if n_x and lim.variable not in p.states and not nearest_state(lim.variable, p.states):
            raise ScenarioError(f"limited variable '{lim.variable}' is not among plant.states "
                                f"({', '.join(p.states)})", f"plant.limiters[{i}].variable")
    names = [lim.name for lim in p.limiters]
    if len(set(names)) != len(names):
        raise ScenarioError("limiter names must be unique", "plant.limiters")
    for name in p.initial_parameters:
        if n_x and name not in p.states and not nearest_state(name, p.states):
            raise ScenarioError(f"{name!r} is not among plant.states ({', '.join(p.states)})",
                                f"plant.initial_parameters.{name}")
    e = s.excitation
    for i, vec in enumerate(e.start_states):
        if n_x and len(vec) != n_x:
            raise ScenarioError(f"expected {n_x} values (one per state), got {len(vec)}",
                                f"excitation.start_states[{i}]")
    for i, sig in enumerate(e.signals):
        if sig not in SIGNALS:
            raise ScenarioError(f"unknown signal {sig!r}; one of {', '.join(SIGNALS)}",
                                f"excitation.signals[{i}]")
    if any(f <= 0 for f in e.frequencies):
        raise ScenarioError("frequencies must be positive", "excitation.frequencies")
    if e.closed_loop_runs and (n_x or not s.controller.initial_min):
        raise ScenarioError("closed-loop runs are recorded for output feedback (plant.states "
                            "empty), from the start states in controller.initial_min/max",
                            "excitation.closed_loop_runs")
    for key, vec in (("controller.initial_min", s.controller.initial_min),
                     ("controller.initial_max", s.controller.initial_max),
                     ("validation.initial_state", s.validation.initial_state),
                     ("validation.random_min", s.validation.random_min),
                     ("validation.random_max", s.validation.random_max),
                     ("baseline.q", s.baseline.q),
                     ("baseline.state_max", s.baseline.state_max)):
        if vec and n_x and len(vec) != n_x:
            raise ScenarioError(f"expected {n_x} values (one per state), got {len(vec)}", key)
    for key, vec in (("baseline.r", s.baseline.r), ("baseline.input_max", s.baseline.input_max)):
        if vec and len(vec) != n_u:
            raise ScenarioError(f"expected {n_u} values (one per input), got {len(vec)}", key)
    if s.baseline.linear_model == "given" and n_x:
        b = s.baseline
        if len(b.a) != n_x or any(len(row) != n_x for row in b.a):
            raise ScenarioError(f"expected a {n_x} x {n_x} matrix", "baseline.a")
        if len(b.b) != n_x or any(len(row) != n_u for row in b.b):
            raise ScenarioError(f"expected a {n_x} x {n_u} matrix", "baseline.b")
    check_meaning(s)
    check_reference(s)


def parse_scenario(table: dict, path: str | Path = "", base_dir: str | Path | None = None) -> Scenario:
    """Build a ``Scenario`` from a parsed TOML table.

    A plant ``fmu`` that contains a path separator or ends in ``.fmu`` is taken as a file relative
    to ``base_dir`` (default: the scenario file's folder) and must exist.
    """
    path = str(path)
    try:
        scenario = build_table(Scenario, table, "")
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
    if path.is_dir():
        raise ScenarioError("is a folder, not a scenario file", path=str(path))
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ScenarioError(f"cannot read the scenario file: {err.strerror or err}",
                            path=str(path)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise ScenarioError(f"not UTF-8 text (byte 0x{data[err.start]:02x} on line {line}); TOML "
                            "files are UTF-8", path=str(path)) from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"not valid TOML: {err}", path=str(path)) from None
    return parse_scenario(table, path=str(path))
