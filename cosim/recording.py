"""Excitation recordings of a plant FMU and the training pairs cut from them (paper section 4).

Time grid (docs/design.md): ``t[k] = k ts``; ``x`` (N+1, n_x) and ``y`` (N+1, n_y) at t[k];
``u`` (N, n_u) with ``u[k]`` held over [t[k], t[k+1]).

Each run is labelled by the set of limiters it reached (``none``, a limiter's name, names joined
by ``+``, ``all``). Unless the scenario fixes the amplitudes, the recorder chooses them: for each
signal kind, frequency, offset and input it bisects, on simulated runs, the amplitude at which each
limiter is first reached, and places the runs of every category inside that category's amplitude
interval, so that the categories get about equal sample counts (paper section 4, item 1).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import itertools
import json
import multiprocessing
import os
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from cosim.artifacts import collect_versions, write_npz
from cosim.categories import (THRESHOLD_RTOL, BalanceWarning, balance_report, category_counts,
                              format_balance, name_category, plan_amplitudes,
                              plot_coverage)
from cosim.errors import DatasetError, ScenarioError
from cosim.excitation_runs import (Job, detect_activity, gather, probe_group, raise_failure,
                                   record_chunk)
from cosim.progress import progress_bar
from cosim.scenario import ExcitationConfig, PlantConfig
from cosim.signals import ZERO_MEAN_KINDS, SignalSpec, make_ladder

__all__ = [
    "Run",
    "Recording",
    "Pairs",
    "BalanceWarning",
    "record_excitation",
    "record_closed_loop",
    "save_recording",
    "load_recording",
    "split_runs",
    "make_pairs",
    "category_counts",
    "balance_report",
    "format_balance",
    "plot_coverage",
]

FORMAT = "cosim.recording/1"
# More chunks than workers keep the progress bar moving and balance uneven runs; each chunk opens
# the FMU once and resets it between its runs, so a chunk costs one instantiation.
_CHUNKS_PER_WORKER = 4


@dataclass(frozen=True)
class Run:
    """One excitation run.

    ``t`` (N+1,) s; ``u`` (N, n_u); ``x`` (N+1, n_x); ``y`` (N+1, n_y); ``active`` (N+1, n_lim) bool,
    limiter j active at t[k]; ``category`` as in docs/design.md; ``signal`` the signal's
    parameters (kind, amplitude, frequency, offset).
    """

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    y: np.ndarray
    active: np.ndarray
    category: str
    signal: dict


@dataclass(frozen=True)
class Recording:
    """All runs of one recording, with names and metadata (FMU hash, ts, scenario hash, seed...)."""

    runs: tuple[Run, ...]
    input_names: tuple[str, ...]
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    limiter_names: tuple[str, ...]
    ts: float
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Pairs:
    """Training pairs, split by run into a training and a test part.

    State mode: inputs ``[x[k], u[k]]`` (columns: states then inputs), targets ``x[k+1]``.
    Delay mode (n delays): inputs ``[u[k], .., u[k-n+1], y[k], .., y[k-n+1]]``, target ``y[k+1]``.
    ``x_*`` (M, n_in), ``y_*`` (M, n_out) float64; ``category_*`` (M,) the run category of each pair;
    ``train_runs``/``test_runs`` the run indices in the recording (disjoint).
    """

    mode: str
    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray
    category_train: np.ndarray
    category_test: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    train_runs: tuple[int, ...]
    test_runs: tuple[int, ...]


# ---------------------------------------------------------------------------------------------
# Recording


def _require(model, names: Sequence[str], key: str) -> None:
    from cosim.fmu import require_variables

    try:
        require_variables(model, list(names), key)
    except ScenarioError as err:
        raise ScenarioError(f"{err.reason}; the FMU's variables: {', '.join(model.variables)}",
                            key=err.key) from None


def _reuse_key(fmu_sha256: str, plant: PlantConfig, excitation: ExcitationConfig, interface: str,
               seed: int) -> str:
    # The FMU enters by content, not path; workers and the test split do not change the data.
    table = {"format": FORMAT, "fmu_sha256": fmu_sha256, "interface": interface, "seed": seed,
             "plant": {k: v for k, v in dataclasses.asdict(plant).items() if k != "fmu"},
             "excitation": {k: v for k, v in dataclasses.asdict(excitation).items()
                            if k not in ("workers", "test_fraction")}}
    text = json.dumps(table, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _group_bases(plant: PlantConfig, excitation: ExcitationConfig,
                 kinds: Sequence[str]) -> list[tuple[SignalSpec, float]]:
    """(spec with amplitude 0, largest admissible amplitude) per kind x frequency x offset x input
    x start state."""
    out = []
    starts = [tuple(st) for st in excitation.start_states] or [()]
    for kind, f, (io, offset), j, st in itertools.product(kinds, excitation.frequencies,
                                                          enumerate(excitation.offsets),
                                                          range(len(plant.inputs)), starts):
        a_max = min(plant.input_max[j] - offset, offset - plant.input_min[j])
        if a_max <= 0:
            raise ScenarioError(f"offset {offset} leaves no room inside the actuator limits "
                                f"[{plant.input_min[j]}, {plant.input_max[j]}] of {plant.inputs[j]}",
                                f"excitation.offsets[{io}]")
        out.append((SignalSpec(kind, 0.0, float(f), float(offset), j, st), float(a_max)))
    return out


def _fixed_specs(plant: PlantConfig, excitation: ExcitationConfig, seed: int) -> list[SignalSpec]:
    specs = make_ladder(_kinds(excitation, always=True), excitation.amplitudes,
                        excitation.frequencies, excitation.offsets, inputs=range(len(plant.inputs)),
                        seed=seed)
    specs = [dataclasses.replace(spec, start=tuple(st)) for spec in specs
             for st in (excitation.start_states or [()])]
    for spec in specs:
        lo, hi = plant.input_min[spec.input], plant.input_max[spec.input]
        if spec.offset - spec.amplitude < lo - 1e-12 or spec.offset + spec.amplitude > hi + 1e-12:
            i = list(excitation.amplitudes).index(spec.amplitude)
            raise ScenarioError(
                f"amplitude {spec.amplitude} about offset {spec.offset} leaves the actuator limits "
                f"[{lo}, {hi}] of {plant.inputs[spec.input]}", f"excitation.amplitudes[{i}]")
    return specs


def _kinds(excitation: ExcitationConfig, always: bool) -> list[str]:
    """The signal kinds of the ladder; with ``always`` the zero-mean designs only where
    ``excitation.zero_mean`` is ``"always"``, else (the top-up of ``"auto"``) those not listed."""
    extra = [k for k in ZERO_MEAN_KINDS if k not in excitation.signals]
    if always:
        return list(excitation.signals) + (extra if excitation.zero_mean == "always" else [])
    return extra if excitation.zero_mean == "auto" else []


def _probe(executor, job: Job, bases: list, progress: bool, what: str) -> list[dict]:
    """Groups (spec, a_max, thresholds) of ``bases`` and the probe runs they took."""
    with progress_bar(total=len(bases), desc=what, unit="group", progress=progress) as bar:
        results, failure = gather(executor, probe_group,
                                   [(job, b.to_dict(), a, THRESHOLD_RTOL) for b, a in bases],
                                   [1] * len(bases), bar)
    if failure is not None:
        raise_failure(failure, f"probing {_describe(failure['signal'])}")
    return [{"spec": b, "a_max": a, "thresholds": r[0], "probes": r[1]}
            for (b, a), r in zip(bases, results)]


def _describe(spec: dict) -> str:
    return (f"{spec['kind']} amplitude {spec['amplitude']:.6g} frequency {spec['frequency']:g} Hz "
            f"offset {spec['offset']:g} on input {spec['input']}")


def _check_names(model, plant: PlantConfig, excitation: ExcitationConfig) -> None:
    """Every name the recording reads or sets exists in the FMU; one value per input."""
    for key, names in (("plant.inputs", plant.inputs), ("plant.states", plant.states),
                       ("plant.outputs", plant.outputs)):
        _require(model, names, key)
    for i, lim in enumerate(plant.limiters):
        _require(model, [lim.activity] if lim.activity else [lim.variable],
                 f"plant.limiters[{i}].{'activity' if lim.activity else 'variable'}")
    for key, vec in (("plant.input_min", plant.input_min), ("plant.input_max", plant.input_max)):
        if len(vec) != len(plant.inputs):
            raise ScenarioError(f"expected {len(plant.inputs)} values (one per input), got {len(vec)}", key)
    if not excitation.amplitudes and excitation.runs_per_category < 1:
        raise ScenarioError("must be at least 1 to choose amplitudes", "excitation.runs_per_category")


def _make_job(path: str, model, plant: PlantConfig, excitation: ExcitationConfig,
              interface: str) -> Job:
    """The worker's job: the variables read each sample (states, outputs, limiter variables or
    activity outputs), the parameters, the rest input and where each limiter is read."""
    from cosim.fmu import plant_parameters

    read = list(dict.fromkeys([*plant.states, *plant.outputs,
                               *[lim.variable for lim in plant.limiters if not lim.activity],
                               *[lim.activity for lim in plant.limiters if lim.activity]]))
    # solver_step is the Co-Simulation internal step: Model Exchange runs take CVode's own.
    parameters = plant_parameters(plant, model) if interface == "cs" else dict(plant.parameters)
    limiters = tuple((read.index(lim.variable) if not lim.activity else -1, lim.lower, lim.upper,
                      read.index(lim.activity) if lim.activity else -1) for lim in plant.limiters)
    rest = tuple(float(np.clip(0.0, lo, hi)) for lo, hi in zip(plant.input_min, plant.input_max))
    return Job(path=path, interface=interface, inputs=tuple(plant.inputs), read=tuple(read),
                ts=plant.ts, duration=excitation.duration,
                parameters=tuple(sorted(parameters.items())), rest=rest, limiters=limiters,
                plant=plant)


def _plan_specs(executor, job: Job, plant: PlantConfig, excitation: ExcitationConfig,
                names: tuple[str, ...], seed: int, progress: bool) -> tuple[list, list, dict]:
    """The runs to record (specs), the category each is meant for and the selection report:
    the fixed ladder, or amplitudes chosen per category from probed thresholds (zero-mean
    designs probed too when a category stays empty and ``zero_mean`` is ``"auto"``)."""
    if excitation.amplitudes:
        specs = _fixed_specs(plant, excitation, seed)
        return specs, [None] * len(specs), {}
    groups = _probe(executor, job, _group_bases(plant, excitation, _kinds(excitation, True)),
                    progress, "choosing amplitudes")
    specs, planned, selection = plan_amplitudes(groups, names, excitation.runs_per_category, seed)
    extra = _kinds(excitation, always=False)
    if selection["unreachable"] and extra:
        # A category the ladder leaves empty may still be reachable by a design that keeps an
        # integrating plant about its start: probe those too and plan over all groups.
        empty = sorted(selection["unreachable"])
        groups += _probe(executor, job, _group_bases(plant, excitation, extra), progress,
                         "zero-mean designs")
        specs, planned, selection = plan_amplitudes(groups, names, excitation.runs_per_category, seed)
        selection["zero_mean_added"] = {
            "kinds": extra, "for": empty,
            "filled": [c for c in empty if c not in selection["unreachable"]]}
        for c in selection["unreachable"]:
            selection["unreachable"][c] += f" (the zero-mean designs {', '.join(extra)} too)"
    selection["probe_runs"] = int(sum(g["probes"] for g in groups))
    order = np.random.default_rng(seed).permutation(len(specs))
    return [specs[i] for i in order], [planned[i] for i in order], selection


def _simulate_specs(executor, job: Job, specs: list, workers: int, progress: bool
                    ) -> tuple[dict, dict | None]:
    """Run index -> (U, Y) of every run done, in chunks of one FMU instance each, and the first
    failure (or None)."""
    n_chunks = min(len(specs), _CHUNKS_PER_WORKER * workers)
    chunks = [[(i, specs[i].to_dict()) for i in range(c, len(specs), n_chunks)]
              for c in range(n_chunks)]
    with progress_bar(total=len(specs), desc="recording", unit="run", progress=progress) as bar:
        results, failure = gather(executor, record_chunk, [(job, ch) for ch in chunks],
                                   [len(ch) for ch in chunks], bar)
    done = {index: (u, y) for res in results if res is not None for index, u, y in res[0]}
    return done, failure


def _labelled_run(job: Job, plant: PlantConfig, u: np.ndarray, y: np.ndarray,
                  signal: dict) -> Run:
    """A ``Run`` of the raw read variables ``y`` (N+1, n_read): states, outputs, the limiters'
    activity by the one rule and the category of the limiters it reached."""
    read = list(job.read)
    active = detect_activity(job, y)
    names = tuple(lim.name for lim in plant.limiters)
    return Run(t=np.arange(len(y)) * plant.ts, u=u, x=y[:, [read.index(v) for v in plant.states]],
               y=y[:, [read.index(v) for v in plant.outputs]], active=active,
               category=name_category(active.any(axis=0), names), signal=signal)


def _recording_of(runs: list[Run], plant: PlantConfig, meta: dict) -> Recording:
    return Recording(runs=tuple(runs), input_names=tuple(plant.inputs),
                     state_names=tuple(plant.states), output_names=tuple(plant.outputs),
                     limiter_names=tuple(lim.name for lim in plant.limiters), ts=plant.ts,
                     meta=meta)


def _keep_partial(recording: Recording, failure: dict, out_path: Path) -> None:
    """Write the runs done before ``failure`` to ``<name>.partial.npz`` and raise the failure."""
    partial = out_path.with_name(out_path.name.removesuffix(".npz") + ".partial.npz")
    recording.meta["partial"] = True
    save_recording(recording, partial)
    index = failure["index"]
    what = f"run {index} ({_describe(failure['signal'])})" if index is not None else "closing the FMU"
    failure["message"] += f"; the {len(recording.runs)} runs done are kept in {partial}"
    raise_failure(failure, what)


def record_excitation(
    plant: PlantConfig,
    excitation: ExcitationConfig,
    out_path: str | Path,
    *,
    seed: int = 0,
    scenario_hash: str = "",
    executor: cf.Executor | None = None,
    progress: bool = True,
    reuse: bool = True,
) -> Recording:
    """Record the plant's response to the excitation ladder into ``out_path`` (.npz) and return it.

    Every run starts from the FMU's start values (zero state), or from each of
    ``excitation.start_states`` (set through ``plant.initial_parameters`` where named, read back
    and checked), and lasts ``excitation.duration`` s at ``plant.ts``. When a category stays empty
    and ``excitation.zero_mean`` is ``"auto"``, the zero-mean designs are probed too. Amplitudes
    are ``excitation.amplitudes`` or, when empty, chosen per category (see the module docstring);
    they never take the input beyond ``plant.input_min/input_max``. Runs go to ``executor``
    (default: a process pool of ``excitation.workers``) in chunks, each chunk on one FMU instance.
    With ``reuse``, an existing file recorded from the same FMU content, plant and excitation
    configuration and seed is loaded instead of recording again.

    Warns ``BalanceWarning`` naming each category that is empty or off by more than 20 %.
    Raises ``ScenarioError`` (key path and the FMU's variables) for a name the FMU lacks, and
    ``FMUError`` (run index, signal, FMU log) when a run fails; the runs done by then are written
    to ``<name>.partial.npz`` next to ``out_path``.
    """
    from cosim.fmu import read_model
    from cosim.plants import resolve_fmu

    out_path = Path(out_path)
    path = str(resolve_fmu(plant.fmu, plant.fmi_version))
    model = read_model(path)
    _check_names(model, plant, excitation)
    interface = excitation.interface or plant.interface
    key = _reuse_key(model.sha256, plant, excitation, interface, seed)
    if reuse and out_path.is_file():
        try:
            old = load_recording(out_path)
        except DatasetError:
            old = None
        if old is not None and old.meta.get("reuse_key") == key:
            return old
    job = _make_job(path, model, plant, excitation, interface)
    names = tuple(lim.name for lim in plant.limiters)
    own_executor = executor is None
    if own_executor:
        context = multiprocessing.get_context("forkserver" if os.name == "posix" else "spawn")
        executor = cf.ProcessPoolExecutor(max_workers=excitation.workers, mp_context=context)
    try:
        specs, planned, selection = _plan_specs(executor, job, plant, excitation, names, seed,
                                                progress)
        if not specs:
            raise ScenarioError("no runs to record: give signals and frequencies", "excitation")
        done, failure = _simulate_specs(executor, job, specs, excitation.workers, progress)
    finally:
        if own_executor:
            executor.shutdown(wait=True, cancel_futures=True)
    kept = sorted(done)
    meta = {
        # the FMU by name and content only: no absolute path goes into the dataset
        "format": FORMAT, "reuse_key": key, "fmu": Path(path).name, "fmu_sha256": model.sha256,
        "fmi_version": model.fmi_version, "interface": interface, "ts": plant.ts,
        "duration": excitation.duration, "seed": seed, "scenario_hash": scenario_hash,
        "versions": collect_versions(),
        "plant": {**dataclasses.asdict(plant), "fmu": Path(plant.fmu).name},
        "excitation": dataclasses.asdict(excitation),
        "limiters": [dataclasses.asdict(lim) for lim in plant.limiters], "selection": selection,
        "target_runs_per_category": None if excitation.amplitudes else excitation.runs_per_category,
        "planned_categories": [planned[i] for i in kept],
    }
    recording = _recording_of([_labelled_run(job, plant, *done[i], specs[i].to_dict())
                               for i in kept], plant, meta)
    if failure is not None:
        _keep_partial(recording, failure, out_path)
    report = balance_report(recording)
    meta["balance"] = report
    for category, message in report["problems"].items():
        warnings.warn(f"category '{category}': {message}", BalanceWarning, stacklevel=2)
    save_recording(recording, out_path)
    return recording


def _dither_levels(n_runs: int, steps: int, plant: PlantConfig, dither: float, hold: float,
                   seed) -> np.ndarray:
    """(n_runs, steps, n_u): per run a random level, uniform in +-``dither`` times each input's
    half range, held ``hold`` s (at least one sample)."""
    n_hold = max(1, int(round(hold / plant.ts)))
    half = 0.5 * (np.asarray(plant.input_max, float) - np.asarray(plant.input_min, float))
    rng = np.random.default_rng(seed)
    levels = rng.uniform(-1.0, 1.0, (n_runs, -(-steps // n_hold), len(plant.inputs)))
    return dither * half * np.repeat(levels, n_hold, axis=1)[:, :steps]


class _Dithered:
    """``controller(x) + d[:, k]`` at the k-th call: the lockstep loop of ``run_closed_loop``
    (engine ``"python"``) calls its controller once per sample with every run of its chunk."""

    def __init__(self, controller, d: np.ndarray):
        self.controller, self.d, self.k = controller, d, 0
        # what the loop reads off a controller: an output-feedback window's inputs, a contract
        for name in ("inputs", "contract"):
            if hasattr(controller, name):
                setattr(self, name, getattr(controller, name))

    def start(self, n: int) -> None:
        """A new chunk: the controller's own start (an observer forgets its estimates)."""
        if hasattr(self.controller, "start"):
            self.controller.start(n)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if len(x) != len(self.d):
            raise DatasetError(f"a closed-loop run of {len(self.d)} stopped early ({len(x)} left)")
        u = np.asarray(self.controller(x), dtype=float).reshape(self.d[:, self.k].shape)
        self.k += 1
        return u + self.d[:, self.k - 1]


def record_closed_loop(fmu_path, plant: PlantConfig, controller, x0s, duration: float, *,
                       dither: float = 0.0, dither_hold: float = 0.05, seed=0,
                       chunk: int = 16, on_error: str = "raise") -> list[Run]:
    """Closed-loop runs of ``controller`` (numpy (b, n_x) -> (b, n_u)) on the FMU from each row of
    ``x0s`` (n, n_x), ``duration`` s, with a random dither (``_dither_levels`` of ``dither``,
    ``dither_hold`` and ``seed``) added to u before the actuator clip; ``u`` of a run is the
    input the FMU got. Each run is labelled by the category rule of the excitation runs (the
    limiters it reached, the activity rule of ``cosim.metrics.limiter_active``); ``signal`` says
    ``kind = "closed_loop"``, the initial state and the dither. Runs in lockstep chunks of
    ``chunk`` FMU instances (``cosim.closed_loop.run_closed_loop``, engine ``"python"``). An FMU
    failure, or a start state the FMU did not take (a hard stop that zeroes an outward velocity at
    initialization), raises ``FMUError``; with ``on_error="record"`` that run is left out."""
    from cosim.closed_loop import run_closed_loop

    x0s = np.atleast_2d(np.asarray(x0s, dtype=float))
    steps = int(round(duration / plant.ts))
    d = _dither_levels(len(x0s), steps, plant, dither, dither_hold, seed)
    names = tuple(lim.name for lim in plant.limiters)
    runs = []
    for first in range(0, len(x0s), chunk):
        rows = slice(first, min(len(x0s), first + chunk))
        r = run_closed_loop(fmu_path, plant, _Dithered(controller, d[rows]), x0s[rows], duration,
                            engine="python", max_sessions=chunk, on_error=on_error)
        for i in (i for i in range(len(r.x)) if i not in r.errors):
            runs.append(Run(t=r.t, u=r.u[i], x=r.x[i], y=r.y[i], active=r.active[i],
                            category=name_category(r.active[i].any(axis=0), names),
                            signal={"kind": "closed_loop", "x0": r.x0[i].tolist(),
                                    "dither": float(dither), "dither_hold": float(dither_hold)}))
    return runs


# ---------------------------------------------------------------------------------------------
# Dataset file


def save_recording(recording: Recording, path: str | Path) -> Path:
    """Write ``recording`` to ``path`` (.npz, per-run arrays and a JSON ``meta`` entry) atomically."""
    path = Path(path)
    meta = dict(recording.meta)
    meta.update(format=FORMAT, input_names=list(recording.input_names),
                state_names=list(recording.state_names), output_names=list(recording.output_names),
                limiter_names=list(recording.limiter_names), ts=recording.ts,
                runs=[{"category": r.category, "signal": r.signal} for r in recording.runs])
    arrays = {"meta": np.array(json.dumps(meta, default=_json_default))}
    for i, run in enumerate(recording.runs):
        for name in ("t", "u", "x", "y", "active"):
            arrays[f"run{i:05d}_{name}"] = np.asarray(getattr(run, name))
    write_npz(path, arrays)
    return path


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def load_recording(path: str | Path) -> Recording:
    """Read a recording written by ``record_excitation``/``save_recording``; ``DatasetError`` if
    the file is missing, not a recording or damaged."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"recording not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != FORMAT:
                raise DatasetError(f"{path}: not a cosim recording (format {meta.get('format')!r}, "
                                   f"expected {FORMAT!r})")
            runs = tuple(
                Run(t=data[f"run{i:05d}_t"], u=data[f"run{i:05d}_u"], x=data[f"run{i:05d}_x"],
                    y=data[f"run{i:05d}_y"], active=data[f"run{i:05d}_active"],
                    category=info["category"], signal=info["signal"])
                for i, info in enumerate(meta["runs"]))
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: damaged or incomplete recording ({type(err).__name__}: {err})") from None
    meta = {k: v for k, v in meta.items() if k != "runs"}
    return Recording(runs=runs, input_names=tuple(meta["input_names"]), state_names=tuple(meta["state_names"]),
                     output_names=tuple(meta["output_names"]), limiter_names=tuple(meta["limiter_names"]),
                     ts=float(meta["ts"]), meta=meta)


# ---------------------------------------------------------------------------------------------
# Training pairs


def split_runs(categories: Sequence[str], test_fraction: float = 0.1, seed: int = 0
               ) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Split run indices into training and test parts, stratified by category.

    Each category with at least 2 runs gives ``round(test_fraction * n)`` of them (at least 1, at
    most n - 1) to the test part, drawn with ``numpy.random.default_rng(seed)``.
    """
    if not 0 < test_fraction < 1:
        raise DatasetError(f"test_fraction must lie strictly between 0 and 1, got {test_fraction}")
    rng = np.random.default_rng(seed)
    train, test = [], []
    for category in sorted(set(categories)):
        members = [i for i, c in enumerate(categories) if c == category]
        n_test = min(len(members) - 1, max(1, round(test_fraction * len(members)))) if len(members) > 1 else 0
        shuffled = rng.permutation(members)
        test += shuffled[:n_test].tolist()
        train += shuffled[n_test:].tolist()
    return tuple(sorted(train)), tuple(sorted(test))


def _lagged(a: np.ndarray, n: int) -> np.ndarray:
    """Rows ``[a[k], a[k-1], .., a[k-n+1]]`` (flattened) for k = n-1 .. len(a)-1."""
    windows = np.lib.stride_tricks.sliding_window_view(a, n, axis=0)  # (len-n+1, n_cols, n)
    return windows[:, :, ::-1].transpose(0, 2, 1).reshape(len(windows), -1)


def _cut(run: Run, mode: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    if mode == "state":
        return np.hstack([run.x[:-1], run.u]), run.x[1:]
    steps = len(run.u)
    if steps < n:
        return np.zeros((0, n * (run.u.shape[1] + run.y.shape[1]))), np.zeros((0, run.y.shape[1]))
    return np.hstack([_lagged(run.u, n), _lagged(run.y[:-1], n)]), run.y[n:]


def make_pairs(recording: Recording, mode: str = "state", n_delay: int | None = None,
               test_fraction: float = 0.1, seed: int = 0,
               split: tuple[Sequence[int], Sequence[int]] | None = None) -> Pairs:
    """Cut training pairs from every run and split them by run (see ``split_runs``; ``split``:
    the (train, test) run indices instead).

    State mode: ``[x[k], u[k]] -> x[k+1]``, k = 0..N-1. Delay mode: ``[u[k..k-n+1], y[k..k-n+1]]
    -> y[k+1]`` for k = n-1..N-1, n = ``n_delay`` (default n_x). Pairs never straddle two runs.
    """
    if mode not in ("state", "delay"):
        raise DatasetError(f"unknown pair mode {mode!r}; one of state, delay")
    if not recording.runs:
        raise DatasetError("the recording has no runs")
    n = len(recording.state_names) if n_delay is None else int(n_delay)
    if mode == "delay" and n < 1:
        raise DatasetError(f"n_delay must be at least 1, got {n_delay}")
    if mode == "state":
        in_names = (*recording.state_names, *recording.input_names)
        out_names = tuple(recording.state_names)
    else:
        lag = lambda name, j: f"{name}[k]" if j == 0 else f"{name}[k-{j}]"  # noqa: E731
        in_names = tuple(lag(v, j) for names in (recording.input_names, recording.output_names)
                         for j in range(n) for v in names)
        out_names = tuple(recording.output_names)
    if split is None:
        train_runs, test_runs = split_runs([r.category for r in recording.runs], test_fraction, seed)
    else:
        train_runs, test_runs = (tuple(int(i) for i in part) for part in split)

    def stack(indices):
        parts = [(*_cut(recording.runs[i], mode, n), recording.runs[i].category) for i in indices]
        x = np.vstack([p[0] for p in parts]) if parts else np.zeros((0, len(in_names)))
        y = np.vstack([p[1] for p in parts]) if parts else np.zeros((0, len(out_names)))
        cat = np.array([c for p in parts for c in [p[2]] * len(p[0])], dtype=str)
        return x.astype(np.float64), y.astype(np.float64), cat

    x_train, y_train, c_train = stack(train_runs)
    x_test, y_test, c_test = stack(test_runs)
    return Pairs(mode=mode, x_train=x_train, y_train=y_train, x_test=x_test, y_test=y_test,
                 category_train=c_train, category_test=c_test, input_names=in_names,
                 output_names=out_names, train_runs=train_runs, test_runs=test_runs)
