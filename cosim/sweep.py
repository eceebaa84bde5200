"""Monte-Carlo robustness sweeps on Dask: the network and the LQR on many plant variations.

Each variation is an initial state and a set of plant parameters (each a spread in percent around
its nominal value, or a range), drawn from the scenario's seed (``cosim.variations``). Variations
run in chunks, one Dask task per chunk (``cosim.cluster.run_tasks``); a task runs each network
(one, or several side by side: a robust and a nominal controller) and then the LQR on its
variations in lockstep on FMU instances of its worker. The summary says where each network loses
to the LQR (``_losses``); ``cosim.sweep_view`` draws it.

Workers need not share a disk with the client: the FMU and the controller's ONNX file travel as
bytes inside every task (so that they survive the loss of any worker), and each worker writes
them once into its own cache, content-addressed by sha256. A task that fails is retried (Dask
``retries``); one that still fails is reported in the result and its variations are missing,
while every other result is kept. A lost worker is reported (console and ``sweep.json``) and its
tasks run again elsewhere; when the whole cluster is lost, the finished chunks are written and
``run_sweep`` then raises a one-line ``CosimError``. An FMU that fails in one variation fails
only that run.

The same tasks run serially in this process when no client or executor is given: that is the
reference the distributed runs are checked against.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from cosim.artifacts import JsonText, collect_versions, jsonable_text, write_atomic, write_npz
from cosim.cluster import ShippedFile, offload, run_tasks
from cosim.errors import CosimError, ScenarioError
from cosim.metrics import band_label
from cosim.scenario import PlantConfig, Scenario
from cosim.variations import nominal_parameters, run_variations, sample_variations
from cosim.sweep_view import (format_sweep, plot_sweep, plot_sweep_map, sweep_map_png, sweep_png,
                               write_sweep_report)

__all__ = [
    "SweepResult",
    "run_sweep",
    "summarize_sweep",
    "plot_sweep",
    "plot_sweep_map",
    "write_sweep_report",
    "format_sweep",
    "load_lqr_gain",
]

FORMAT = "cosim.sweep/1"
_WORST = 20  # variations listed (and marked in the map) as the network's worst
# ---------------------------------------------------------------------------------------------
# Tasks (top level and picklable: they run on the workers)


@dataclass(frozen=True)
class _Chunk:
    """Variations ``rows`` of a sweep: initial states (m, n_x), parameter values (m, n_p)."""

    index: int
    rows: tuple[int, ...]
    x0: np.ndarray
    params: np.ndarray


@dataclass(frozen=True)
class _Setup:
    """What every task of a sweep shares."""

    plant: PlantConfig
    parameter_names: tuple[str, ...]
    lqr_gain: np.ndarray
    duration: float
    bands: tuple[float, ...]
    engine: str = "auto"


_NETWORKS: dict = {}
_JSON = {"indent": 1, "sort_keys": True}  # how sweep.json is written (the workers encode parts)


def _network(spec) -> Callable:
    """The network of a task: a shipped ONNX file (loaded once per process) or a callable."""
    if not isinstance(spec, ShippedFile):
        return spec
    from cosim.closed_loop import OnnxController

    if spec.sha256 not in _NETWORKS:
        _NETWORKS[spec.sha256] = OnnxController(spec.materialize())
    return _NETWORKS[spec.sha256]


def _run_chunk(setup: _Setup, fmu: ShippedFile, networks: dict, chunk: _Chunk) -> dict:
    """One task: each network (label -> spec) and then the LQR on every variation of ``chunk``."""
    from cosim.closed_loop import LinearController

    path = str(fmu.materialize())
    lqr = LinearController(setup.lqr_gain, setup.plant.input_min, setup.plant.input_max)
    result: dict = {"index": chunk.index, "rows": list(chunk.rows), "errors": {}}
    controllers = [(label, _network(spec)) for label, spec in networks.items()] + [("lqr", lqr)]
    for label, ctl in controllers:
        metrics, errors = run_variations(path, setup.plant, ctl, chunk.x0, chunk.params,
                                         setup.parameter_names, setup.duration, bands=setup.bands,
                                         engine=setup.engine)
        result[label] = metrics
        result["errors"].update({chunk.rows[j]: f"{label}: {msg}" for j, msg in errors.items()})
    # each variation's part of sweep.json, encoded here: on the workers, this is done on both
    # cores while the runs go on instead of on one after them
    labels = [label for label, _ in controllers]
    result["text"] = [JsonText(jsonable_text(
        _variation_entry(chunk.x0[j], chunk.params[j], {lb: result[lb][j] for lb in labels}),
        **_JSON)) for j in range(len(chunk.rows))]
    return result


def _variation_entry(x0: np.ndarray, params: np.ndarray, metrics: dict) -> dict:
    """One variation of sweep.json: its inputs and each controller's metrics (label -> dict, or
    None where it did not run)."""
    return {"x0": x0.tolist(), "parameters": params.tolist(), **metrics}


# ---------------------------------------------------------------------------------------------
# Sweep


@dataclass
class SweepResult:
    """A robustness sweep: variation i started from ``x0[i]`` (n, n_x) with parameters
    ``parameters[i]`` (n, n_p, named ``parameter_names``). ``metrics[label][i]`` (label a
    network's, ``"network"`` by default, or ``"lqr"``, the last) is the run's ``compute_metrics`` dict, or None when its task failed
    for good (``failures``: chunk index, rows, attempts, error) or its FMU failed (``errors``: row
    -> message). ``summary`` as written to ``json_path``; ``wall_s`` the time the runs took and
    ``runs_per_s`` closed-loop runs (two per variation) per second of it; ``stage_s`` the wall
    seconds of the call's stages (``runs``; ``summary``: collecting, summary and document;
    ``files``: sweep.json and .npz; ``figures``: waiting for them after the files, and the
    report), for benches: they are not written anywhere."""

    x0: np.ndarray
    parameters: np.ndarray
    parameter_names: tuple[str, ...]
    state_names: tuple[str, ...]
    bands: tuple[float, ...]
    metrics: dict[str, list]
    failures: list[dict]
    errors: dict[int, str]
    summary: dict
    wall_s: float
    runs_per_s: float
    json_path: Path | None = None
    plot_path: Path | None = None
    map_path: Path | None = None
    report_path: Path | None = None
    lost_workers: list[dict] = dataclasses.field(default_factory=list)
    retried_chunks: list[int] = dataclasses.field(default_factory=list)
    stage_s: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def networks(self) -> tuple[str, ...]:
        """The networks' labels, in the order given (every label but ``"lqr"``)."""
        return tuple(label for label in self.metrics if label != "lqr")

    def ratio(self, label: str, band: float) -> np.ndarray:
        """(n,) settling time of network ``label`` over the LQR's in ``band``: inf where the
        network did not settle and the LQR did, 0 where only the LQR did not, nan where either
        did not run (or neither settled)."""
        sn, sl = self.settling(label, band), self.settling("lqr", band)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = sn / np.where(sl > 0, sl, np.nan)
        r[np.isinf(sn) & np.isfinite(sl)] = math.inf
        r[np.isfinite(sn) & np.isinf(sl)] = 0.0
        return r

    def settling(self, label: str, band: float) -> np.ndarray:
        """(n,) settling times (s) of ``label`` in ``band``: inf unsettled, nan where it did not run."""
        key = band_label(band)
        return np.array([m["settling_time"][key] if m is not None else math.nan
                         for m in self.metrics[label]], dtype=float)

    def values(self, label: str, name: str) -> np.ndarray:
        """(n,) one scalar metric (``"overshoot"``, ``"iae"``...), nan where it did not run."""
        return np.array([m[name] if m is not None else math.nan for m in self.metrics[label]],
                        dtype=float)


def _quantile(a: np.ndarray, q: float) -> float:
    # a sample value, not an interpolation: settling times may be infinite
    return float(np.quantile(a, q, method="inverted_cdf")) if a.size else math.nan


def _distribution(a: np.ndarray) -> dict:
    a = a[~np.isnan(a)]
    finite = a[np.isfinite(a)]
    return {"n": int(a.size), "median": _quantile(a, 0.5), "p95": _quantile(a, 0.95),
            "worst": float(a.max()) if a.size else math.nan,
            "worst_settled": float(finite.max()) if finite.size else math.nan,
            "share_unsettled": float(np.mean(~np.isfinite(a))) if a.size else math.nan}


def _comparison(result: SweepResult, label: str, band: float) -> dict:
    sn, sl = result.settling(label, band), result.settling("lqr", band)
    both = ~np.isnan(sn) & ~np.isnan(sl)
    sn, sl = sn[both], sl[both]
    finite = np.isfinite(sn) & np.isfinite(sl) & (sl > 0)
    return {"n": int(both.sum()),
            "share_network_faster": float(np.mean(sn < sl)) if both.any() else math.nan,
            "share_network_slower": float(np.mean(sn > sl)) if both.any() else math.nan,
            "median_ratio": float(np.median(sn[finite] / sl[finite])) if finite.any() else math.nan}


def _losses(result: SweepResult, label: str, band: float, n_bins: int = 5) -> dict:
    """Where network ``label`` loses to the LQR in ``band``: its ``_WORST`` variations by
    settling ratio (row, parameters, ratio; inf: only the network unsettled) and, per parameter,
    the share of variations where it is slower in each of ``n_bins`` equal parts of the
    parameter's interval (``edges``), the worst part named."""
    ratio = result.ratio(label, band)
    ok = ~np.isnan(ratio)
    order = [int(i) for i in np.argsort(np.where(ok, ratio, -1.0))[::-1][:_WORST] if ok[i]]
    worst = [{"row": i, "ratio": float(ratio[i]),
              "parameters": dict(zip(result.parameter_names, result.parameters[i].tolist()))}
             for i in order]
    by_parameter = {}
    for j, name in enumerate(result.parameter_names):
        v = result.parameters[:, j]
        edges = np.linspace(v.min(), v.max(), n_bins + 1) if v.size else np.zeros(n_bins + 1)
        part = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, n_bins - 1)
        shares = [float(np.mean(ratio[ok & (part == k)] > 1.0)) if np.any(ok & (part == k))
                  else math.nan for k in range(n_bins)]
        k = int(np.nanargmax(shares)) if not np.all(np.isnan(shares)) else 0
        by_parameter[name] = {"edges": edges.tolist(), "share_slower": shares,
                              "worst_part": [float(edges[k]), float(edges[k + 1])],
                              "worst_share_slower": shares[k]}
    return {"worst": worst, "by_parameter": by_parameter}


def summarize_sweep(result: SweepResult) -> dict:
    """Distributions per controller (each network and the LQR): settling per band, overshoot,
    IAE, ITAE (median, 95th percentile, worst, share unsettled; quantiles are sample values, so
    an infinite settling time counts as the slowest); per network and band, the share of
    variations where it settles faster than the LQR (an unsettled LQR run counts as slower than
    any settled one) in ``comparisons[label]`` (the first network's also as ``comparison``),
    and where it loses (``losses[label][band]``, ``_losses``)."""
    out: dict = {"n_variations": int(result.x0.shape[0]), "failed_tasks": len(result.failures),
                 "failed_runs": len(result.errors), "networks": list(result.networks)}
    for label in result.metrics:
        entry = {band_label(b): _distribution(result.settling(label, b)) for b in result.bands}
        for name in ("overshoot", "iae", "itae", "max_abs_u"):
            d = _distribution(result.values(label, name))
            entry[name] = {k: d[k] for k in ("n", "median", "p95", "worst")}
        out[label] = entry
    out["comparisons"] = {label: {band_label(b): _comparison(result, label, b) for b in result.bands}
                          for label in result.networks}
    out["comparison"] = out["comparisons"][result.networks[0]]
    out["losses"] = {label: {band_label(b): _losses(result, label, b) for b in result.bands}
                     for label in result.networks}
    return out


def _initial_box(scenario: Scenario, initial: str) -> tuple[np.ndarray, np.ndarray]:
    v, c = scenario.validation, scenario.controller
    if initial == "test_case":
        if not v.initial_state:
            raise ScenarioError("the test case is missing", "validation.initial_state")
        x = np.asarray(v.initial_state, dtype=float)
        return x, x
    if initial != "random":
        raise ScenarioError(f"expected 'random' or 'test_case', got {initial!r}", "sweep.initial")
    lo, hi = v.random_min or c.initial_min, v.random_max or c.initial_max
    if not lo or not hi:
        raise ScenarioError("no range for the initial states: give validation.random_min/max or "
                            "controller.initial_min/max", "validation.random_min")
    return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)


@dataclass(frozen=True)
class _Plan:
    """A sweep's resolved settings and its variations: x0 (n, n_x), params (n, n_p)."""

    n: int
    spread: dict
    ranges: dict
    seed: int
    initial: str
    duration: float
    chunk_size: int
    retries: int
    nominal: dict
    x_low: np.ndarray
    x_high: np.ndarray
    x0: np.ndarray
    params: np.ndarray
    names: tuple[str, ...]


def _plan_sweep(scenario: Scenario, model, *, n_variations, spread_percent, ranges, seed, initial,
                duration, chunk_size, retries) -> _Plan:
    """The keywords of ``run_sweep`` resolved against the scenario's ``[sweep]`` and checked,
    and the variations drawn."""
    cfg, plant = scenario.sweep, scenario.plant
    if scenario.controller.mode != "regulation":
        raise ScenarioError("sweeps run regulation controllers only", "controller.mode")
    n = int(cfg.n_variations if n_variations is None else n_variations)
    if n < 1:
        raise ScenarioError(f"need at least one variation, got {n}", "sweep.n_variations")
    spread = dict(cfg.spread_percent if spread_percent is None else spread_percent)
    if ranges is None:
        missing = sorted(set(cfg.range_min) ^ set(cfg.range_max))
        if missing:
            raise ScenarioError(f"{missing[0]!r} needs both range_min and range_max", "sweep.range_min")
        ranges = {k: (cfg.range_min[k], cfg.range_max[k]) for k in cfg.range_min}
    chunk_size = int(chunk_size or cfg.chunk_size)
    retries = int(cfg.retries if retries is None else retries)
    if chunk_size < 1 or retries < 0:
        raise ScenarioError("chunk_size must be >= 1 and retries >= 0", "sweep.chunk_size")
    seed = int(scenario.seed if seed is None else seed)
    nominal = nominal_parameters(model, plant, [*spread, *ranges])
    initial = initial or cfg.initial
    x_low, x_high = _initial_box(scenario, initial)
    if x_low.size != len(plant.states):
        raise ScenarioError(f"initial states have {x_low.size} values, the plant "
                            f"{len(plant.states)} states", "validation.initial_state")
    x0, params, names = sample_variations(n, seed, x_low=x_low, x_high=x_high, nominal=nominal,
                                          spread_percent=spread, ranges=ranges)
    return _Plan(n=n, spread=spread, ranges=dict(ranges), seed=seed, initial=initial,
                 duration=float(duration or cfg.duration or scenario.validation.duration),
                 chunk_size=chunk_size, retries=retries, nominal=nominal, x_low=x_low,
                 x_high=x_high, x0=x0, params=params, names=names)


def _network_specs(controllers) -> dict:
    """label -> what a task runs: a callable as it is, an ONNX file as shipped bytes."""
    if not isinstance(controllers, Mapping):
        controllers = {"network": controllers}
    if not controllers or "lqr" in controllers:
        raise ScenarioError("the sweep's networks need labels other than 'lqr'", "sweep")
    return {str(k): v if callable(v) else ShippedFile.read(v) for k, v in controllers.items()}


def _collect(results, failed, chunks, labels, n) -> tuple[dict, dict, list, list]:
    """The tasks' results in variation order: metrics per label (None where missing), FMU
    errors by row, failed tasks, each variation's encoded part of sweep.json (None where its
    task failed)."""
    failures = [{"chunk": f["task"], "rows": list(chunks[f["task"]].rows),
                 "attempts": f["attempts"], "error": f["error"]} for f in failed]
    metrics: dict[str, list] = {label: [None] * n for label in labels}
    errors: dict[int, str] = {}
    texts: list = [None] * n
    for res in (r for r in results if r is not None):
        for label in labels:
            for row, m in zip(res["rows"], res[label]):
                metrics[label][row] = m
        for row, text in zip(res["rows"], res["text"]):
            texts[row] = text
        errors.update({int(k): v for k, v in res["errors"].items()})
    return metrics, errors, failures, texts


def _sweep_document(scenario, plan: _Plan, model, specs, controllers, gain, result, report,
                    texts) -> dict:
    """``sweep.json``: settings, summary, failures and every variation's inputs and metrics
    (``texts[i]``, its part as a task encoded it, else from ``result``)."""
    def name(v):
        return Path(v).name if not callable(v) else type(v).__name__

    items = list(controllers.items()) if isinstance(controllers, Mapping) else [("network", controllers)]
    labels = list(result.metrics)
    return {"format": FORMAT, "scenario": scenario.name, "scenario_hash": scenario.hash,
            "seed": plan.seed, "versions": collect_versions("dask", "distributed"),
            "fmu_sha256": model.sha256, "networks": {k: name(v) for k, v in items},
            "network": name(items[0][1]),  # the first network's, as in one-network sweeps
            "network_sha256": {k: v.sha256 if isinstance(v, ShippedFile) else None
                               for k, v in specs.items()},
            "lqr_gain": gain.tolist(), "duration": plan.duration, "ts": scenario.plant.ts,
            "bands": list(result.bands), "initial": plan.initial,
            "initial_low": plan.x_low.tolist(), "initial_high": plan.x_high.tolist(),
            "spread_percent": plan.spread, "ranges": {k: list(v) for k, v in plan.ranges.items()},
            "nominal": plan.nominal, "chunk_size": plan.chunk_size, "retries": plan.retries,
            "wall_s": result.wall_s, "runs_per_s": result.runs_per_s, "summary": result.summary,
            "failures": result.failures, "errors": result.errors,
            "lost_workers": result.lost_workers, "retried_chunks": result.retried_chunks,
            "cluster_lost": report.get("cluster_lost"),
            "state_names": list(scenario.plant.states), "parameter_names": list(plan.names),
            "variations": [texts[i] if texts[i] is not None else _variation_entry(
                plan.x0[i], plan.params[i], {lb: result.metrics[lb][i] for lb in labels})
                for i in range(plan.n)]}


_FIGURES = {"sweep": ("sweep.png", "Settling and overshoot distributions"),
            "map": ("sweep_map.png", "Where the network loses: settling ratio network / LQR over "
                                     "the parameter space")}
_FIGURE_WAIT = 300.0  # s for the workers' figures before this process draws them itself


@dataclass
class _FigureView(SweepResult):
    """What a sweep's figures read, as arrays (``arrays[label, band]`` the settling times,
    ``arrays[label, name]`` a metric): what travels to the worker that draws them, with no
    per-variation dicts to pickle and walk again."""

    arrays: dict = dataclasses.field(default_factory=dict)

    def settling(self, label: str, band: float) -> np.ndarray:
        return self.arrays[label, band].copy()

    def values(self, label: str, name: str) -> np.ndarray:
        return self.arrays[label, name].copy()


def _figure_view(result: SweepResult) -> _FigureView:
    arrays = {(label, b): result.settling(label, b) for label in result.metrics for b in result.bands}
    arrays.update({(label, "overshoot"): result.values(label, "overshoot") for label in result.metrics})
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(SweepResult)}
    fields.update(metrics={label: [] for label in result.metrics}, failures=[], errors={},
                  summary={"losses": result.summary.get("losses", {})})
    return _FigureView(**fields, arrays=arrays)


def _figure_png(result: SweepResult, kind: str) -> bytes:
    """One figure of a sweep as PNG bytes (a task: it may run on a worker)."""
    return sweep_png(result) if kind == "sweep" else sweep_map_png(result)


def _write_sweep(result: SweepResult, doc: dict, out: Path, plot: bool, client=None,
                 executor=None) -> None:
    """``sweep.json``, ``sweep.npz`` and, with ``plot``, the figures and ``sweep.html``. With a
    client or an executor the figures are drawn there, one task each, while this process writes
    the files (the workers are idle once the runs are done); what they do not return in time is
    drawn here."""
    stages = result.stage_s
    t0 = time.perf_counter()
    kinds = ("sweep", "map") if result.parameter_names else ("sweep",)
    if plot:
        collect = offload(_figure_png, kinds, shared=(_figure_view(result),), client=client,
                          executor=executor)
    result.json_path = out / "sweep.json"
    write_atomic(result.json_path, jsonable_text(doc, **_JSON) + "\n")
    arrays = {"x0": result.x0, "parameters": result.parameters}
    for label in result.metrics:
        for b in result.bands:
            arrays[f"{label}_settling_{band_label(b).rstrip('%')}"] = result.settling(label, b)
        arrays[f"{label}_overshoot"] = result.values(label, "overshoot")
    write_npz(out / "sweep.npz", arrays, compress=True)
    t1 = time.perf_counter()
    stages["files"] = t1 - t0
    if plot:
        figures = []
        for kind, png in zip(kinds, collect(_FIGURE_WAIT)):
            name, caption = _FIGURES[kind]
            path = write_atomic(out / name, png if png is not None else _figure_png(result, kind))
            figures.append((path, caption))
        result.plot_path = figures[0][0]
        result.map_path = figures[1][0] if len(figures) > 1 else None
        result.report_path = write_sweep_report(result, out / "sweep.html", figures)
        stages["figures"] = time.perf_counter() - t1


def run_sweep(
    scenario: Scenario,
    controller_onnx,
    lqr_gain,
    *,
    n_variations: int | None = None,
    spread_percent: Mapping[str, float] | None = None,
    ranges: Mapping[str, tuple[float, float]] | None = None,
    seed: int | None = None,
    initial: str | None = None,
    duration: float | None = None,
    client=None,
    executor=None,
    chunk_size: int | None = None,
    retries: int | None = None,
    out_dir: str | os.PathLike | None = None,
    plot: bool = True,
    progress: bool = False,
    notify: Callable[[str], None] | None = None,
    lost_after: float = 20.0,
    engine: str = "auto",
) -> SweepResult:
    """Run the network(s) and the LQR on ``n_variations`` variations of the scenario's plant.

    ``controller_onnx``: the controller's ONNX file (input ``state``, output ``u``) or any
    picklable controller callable ``(batch, n_x) -> (batch, n_u)``, labelled ``"network"``; or a
    mapping label -> either (``{"robust": ..., "nominal": ...}``: side by side, each compared
    with the LQR). ``lqr_gain`` K (n_u, n_x):
    u = clip(-K x). Unset keywords take the scenario's ``[sweep]`` section (``ranges`` its
    ``range_min``/``range_max``; ``seed`` the scenario's). Tasks of ``chunk_size`` variations go to
    ``client`` (a ``distributed.Client``, retried by Dask) or ``executor`` (any
    ``concurrent.futures.Executor``, resubmitted), else run here; ``retries`` per task.

    Writes ``sweep.json`` (summary, failures, per-variation inputs and metrics, infinities as
    null, scenario hash, versions and seed), ``sweep.npz`` (x0, parameters, settling times) and,
    with ``plot``, ``sweep.png``, ``sweep_map.png`` (``plot_sweep_map``) and ``sweep.html``
    showing them into ``out_dir`` (default ``<run_dir>/sweep``); on a client or an executor the
    figures are drawn there while this process writes the files. Only regulation.
    Lost workers and the chunks run again go to ``notify`` (one line each) and into
    ``sweep.json``; with no worker left for ``lost_after`` s the finished chunks are written and
    ``CosimError`` (one line) is raised.
    ``engine``: the closed loop's (``cosim.closed_loop.run_closed_loop``): the compiled loop
    where the controllers have a C form (``"auto"``), else the Python loop.
    """
    from cosim.fmu import read_model
    from cosim.plants import resolve_fmu

    plant = scenario.plant
    fmu_path = resolve_fmu(plant.fmu, plant.fmi_version)
    model = read_model(fmu_path)
    plan = _plan_sweep(scenario, model, n_variations=n_variations, spread_percent=spread_percent,
                       ranges=ranges, seed=seed, initial=initial, duration=duration,
                       chunk_size=chunk_size, retries=retries)
    gain = np.atleast_2d(np.asarray(lqr_gain, dtype=float))
    if gain.shape != (len(plant.inputs), len(plant.states)):
        raise ScenarioError(f"the LQR gain is {gain.shape}, expected "
                            f"({len(plant.inputs)}, {len(plant.states)})", "baseline")
    specs = _network_specs(controller_onnx)
    labels = (*specs, "lqr")
    setup = _Setup(plant=dataclasses.replace(plant, fmu=str(fmu_path)), parameter_names=plan.names,
                   lqr_gain=gain, duration=plan.duration, bands=tuple(scenario.validation.bands),
                   engine=engine)
    n, size = plan.n, plan.chunk_size
    chunks = [_Chunk(index=i, rows=tuple(range(a, min(n, a + size))), x0=plan.x0[a:a + size],
                     params=plan.params[a:a + size]) for i, a in enumerate(range(0, n, size))]

    t0 = time.perf_counter()
    report: dict = {}
    results, failed = run_tasks(_run_chunk, chunks, shared=(setup, ShippedFile.read(fmu_path), specs),
                                client=client, executor=executor, retries=plan.retries,
                                weights=[len(c.rows) for c in chunks], progress=progress,
                                desc="sweep", unit="variation", report=report, notify=notify,
                                lost_after=lost_after)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    metrics, errors, failures, texts = _collect(results, failed, chunks, labels, n)
    n_runs = sum(m is not None for label in labels for m in metrics[label])
    result = SweepResult(x0=plan.x0, parameters=plan.params, parameter_names=plan.names,
                         state_names=tuple(plant.states), bands=setup.bands, metrics=metrics,
                         failures=failures, errors=errors, summary={}, wall_s=wall,
                         runs_per_s=n_runs / wall if wall > 0 else math.nan,
                         lost_workers=report.get("lost_workers", []),
                         retried_chunks=report.get("retried", []))
    result.summary = summarize_sweep(result)
    out = Path(out_dir) if out_dir is not None else scenario.run_dir / "sweep"
    doc = _sweep_document(scenario, plan, model, specs, controller_onnx, gain, result, report,
                          texts)
    result.stage_s.update(runs=wall, summary=time.perf_counter() - t1)
    # a lost cluster draws nothing more: the figures are drawn here
    alive = not report.get("cluster_lost")
    _write_sweep(result, doc, out, plot, client=client if alive else None,
                 executor=executor if alive else None)
    if report.get("cluster_lost"):
        done = sum(r is not None for r in results)
        raise CosimError(f"sweep stopped, {report['cluster_lost']}: the {done} of {len(chunks)} "
                         f"chunks that finished are written to {result.json_path}")
    return result


# ---------------------------------------------------------------------------------------------
# Command line (registered by cosim.cli through ``add_cli_commands``)


def load_lqr_gain(scenario: Scenario, fmu_path, run=None) -> np.ndarray:
    """K (n_u, n_x) of the LQR of ``run`` (a ``RunContext`` of ``cosim.pipeline.read_run`` whose
    controller stage is up to date: its ``lqr.json``), else of one designed now on the FMU at
    ``fmu_path``."""
    if run is not None:
        return np.asarray(json.loads(run.artifact("controller", "lqr.json").read_text())["K"],
                          dtype=float)
    from cosim.baseline import design_baseline

    return design_baseline(scenario.plant, scenario.baseline, scenario.validation,
                           fmu_path=fmu_path,
                           recording=scenario.run_dir / "record" / "recording.npz").K
