"""Monte-Carlo robustness sweeps on Dask: the network and the LQR on many plant variations.

Each variation is an initial state and a set of plant parameters (each a spread in percent around
its nominal value, or a range), drawn from the scenario's seed (``cosim.variations``). Variations
run in chunks, one Dask task per chunk (``cosim.cluster.run_tasks``); a task runs the network and
then the LQR on its variations in lockstep on FMU instances of its worker.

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

from cosim.artifacts import atomic_path, collect_versions, jsonable, write_json, write_npz
from cosim.cluster import ShippedFile, run_tasks
from cosim.errors import CosimError, ScenarioError
from cosim.metrics import band_label
from cosim.scenario import PlantConfig, Scenario
from cosim.variations import nominal_parameters, run_variations, sample_variations

__all__ = [
    "SweepResult",
    "run_sweep",
    "summarize_sweep",
    "plot_sweep",
    "format_sweep",
    "load_lqr_gain",
]

FORMAT = "cosim.sweep/1"
_LABELS = ("network", "lqr")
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


def _network(spec) -> Callable:
    """The network of a task: a shipped ONNX file (loaded once per process) or a callable."""
    if not isinstance(spec, ShippedFile):
        return spec
    from cosim.closed_loop import OnnxController

    if spec.sha256 not in _NETWORKS:
        _NETWORKS[spec.sha256] = OnnxController(spec.materialize())
    return _NETWORKS[spec.sha256]


def _run_chunk(setup: _Setup, fmu: ShippedFile, network, chunk: _Chunk) -> dict:
    """One task: the network and the LQR on every variation of ``chunk``."""
    from cosim.closed_loop import LinearController

    path = str(fmu.materialize())
    lqr = LinearController(setup.lqr_gain, setup.plant.input_min, setup.plant.input_max)
    result: dict = {"index": chunk.index, "rows": list(chunk.rows), "errors": {}}
    for label, ctl in (("network", _network(network)), ("lqr", lqr)):
        metrics, errors = run_variations(path, setup.plant, ctl, chunk.x0, chunk.params,
                                         setup.parameter_names, setup.duration, bands=setup.bands,
                                         engine=setup.engine)
        result[label] = metrics
        result["errors"].update({chunk.rows[j]: f"{label}: {msg}" for j, msg in errors.items()})
    return result


# ---------------------------------------------------------------------------------------------
# Sweep


@dataclass
class SweepResult:
    """A robustness sweep: variation i started from ``x0[i]`` (n, n_x) with parameters
    ``parameters[i]`` (n, n_p, named ``parameter_names``). ``metrics[label][i]`` (label
    ``"network"`` or ``"lqr"``) is the run's ``compute_metrics`` dict, or None when its task failed
    for good (``failures``: chunk index, rows, attempts, error) or its FMU failed (``errors``: row
    -> message). ``summary`` as written to ``json_path``; ``wall_s`` the time the runs took and
    ``runs_per_s`` closed-loop runs (two per variation) per second of it."""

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
    lost_workers: list[dict] = dataclasses.field(default_factory=list)
    retried_chunks: list[int] = dataclasses.field(default_factory=list)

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


def summarize_sweep(result: SweepResult) -> dict:
    """Distributions per controller: settling per band, overshoot, IAE, ITAE (median, 95th
    percentile, worst, share unsettled; quantiles are sample values, so an infinite settling time
    counts as the slowest) and, per band, the share of variations where the network settles
    faster than the LQR (an unsettled LQR run counts as slower than any settled one)."""
    out: dict = {"n_variations": int(result.x0.shape[0]), "failed_tasks": len(result.failures),
                 "failed_runs": len(result.errors)}
    for label in _LABELS:
        entry = {band_label(b): _distribution(result.settling(label, b)) for b in result.bands}
        for name in ("overshoot", "iae", "itae", "max_abs_u"):
            d = _distribution(result.values(label, name))
            entry[name] = {k: d[k] for k in ("n", "median", "p95", "worst")}
        out[label] = entry
    comparison = {}
    for b in result.bands:
        sn, sl = result.settling("network", b), result.settling("lqr", b)
        both = ~np.isnan(sn) & ~np.isnan(sl)
        sn, sl = sn[both], sl[both]
        finite = np.isfinite(sn) & np.isfinite(sl) & (sl > 0)
        comparison[band_label(b)] = {
            "n": int(both.sum()),
            "share_network_faster": float(np.mean(sn < sl)) if both.any() else math.nan,
            "share_network_slower": float(np.mean(sn > sl)) if both.any() else math.nan,
            "median_ratio": float(np.median(sn[finite] / sl[finite])) if finite.any() else math.nan,
        }
    out["comparison"] = comparison
    return out


def plot_sweep(result: SweepResult, path: str | os.PathLike) -> Path:
    """Histograms and CDFs of the settling times, network vs LQR, and the overshoot histogram;
    a PNG (matplotlib Agg) written atomically."""
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(10, 7), layout="tight")
    axes = fig.subplots(2, 2)
    band = result.bands[0]
    colors = {"network": "C0", "lqr": "C1"}
    finite_all = np.concatenate([s[np.isfinite(s)] for s in
                                 (result.settling(lb, band) for lb in _LABELS)] or [np.zeros(0)])
    bins = np.linspace(0.0, finite_all.max() if finite_all.size else 1.0, 41)
    # overshoot is relative to |y0|: a variation starting next to zero can have an enormous one,
    # so the axis stops at the 99th percentile
    o_all = 100.0 * np.concatenate([result.values(lb, "overshoot") for lb in _LABELS])
    o_all = o_all[np.isfinite(o_all)]
    o_top = float(np.quantile(o_all, 0.99)) if o_all.size and np.quantile(o_all, 0.99) > 0 else 1.0
    for label in _LABELS:
        s = result.settling(label, band)
        s = s[~np.isnan(s)]
        unsettled = np.mean(~np.isfinite(s)) if s.size else 0.0
        axes[0, 0].hist(s[np.isfinite(s)], bins=bins, alpha=0.55, color=colors[label],
                        label=f"{label} ({100 * unsettled:.1f} % unsettled)")
        for b, style in zip(result.bands, ("-", "--", ":")):
            sb = np.sort(result.settling(label, b))
            sb = sb[~np.isnan(sb)]
            if sb.size:
                cdf = np.arange(1, sb.size + 1) / sb.size
                keep = np.isfinite(sb)
                axes[0, 1].step(sb[keep], cdf[keep], where="post", ls=style, color=colors[label],
                                label=f"{label}, {band_label(b)}")
        o = 100.0 * result.values(label, "overshoot")
        o = o[np.isfinite(o)]
        beyond = int(np.sum(o > o_top))
        axes[1, 0].hist(np.minimum(o, o_top), bins=40, range=(0.0, o_top), alpha=0.55,
                        color=colors[label],
                        label=f"{label} ({beyond} beyond, in the last bin)" if beyond else label)
    axes[0, 0].set_xlabel(f"settling time {band_label(band)} (s)")
    axes[0, 0].set_ylabel("variations")
    axes[0, 0].legend()
    axes[0, 1].set_xlabel("settling time (s)")
    axes[0, 1].set_ylabel("share settled")
    axes[0, 1].set_ylim(0.0, 1.02)
    axes[0, 1].legend(fontsize="small")
    axes[1, 0].set_xlabel("overshoot (% of the initial deviation)")
    axes[1, 0].set_ylabel("variations")
    axes[1, 0].legend()
    sn, sl = result.settling("network", band), result.settling("lqr", band)
    ok = np.isfinite(sn) & np.isfinite(sl)
    axes[1, 1].scatter(sl[ok], sn[ok], s=4, alpha=0.5)
    if ok.any():
        top = float(max(sl[ok].max(), sn[ok].max()))
        axes[1, 1].plot([0, top], [0, top], "k", lw=0.7)
    axes[1, 1].set_xlabel(f"LQR settling {band_label(band)} (s)")
    axes[1, 1].set_ylabel(f"network settling {band_label(band)} (s)")
    fig.suptitle(f"{result.x0.shape[0]} variations of {', '.join(result.parameter_names) or 'the initial state'}")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    return path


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


def run_sweep(
    scenario: Scenario,
    controller_onnx: str | os.PathLike | Callable,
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
    """Run the network and the LQR on ``n_variations`` variations of the scenario's plant.

    ``controller_onnx``: the controller's ONNX file (input ``state``, output ``u``), or any
    picklable controller callable ``(batch, n_x) -> (batch, n_u)``. ``lqr_gain`` K (n_u, n_x):
    u = clip(-K x). Unset keywords take the scenario's ``[sweep]`` section (``ranges`` its
    ``range_min``/``range_max``; ``seed`` the scenario's). Tasks of ``chunk_size`` variations go to
    ``client`` (a ``distributed.Client``, retried by Dask) or ``executor`` (any
    ``concurrent.futures.Executor``, resubmitted), else run here; ``retries`` per task.

    Writes ``sweep.json`` (summary, failures, per-variation inputs and metrics, infinities as
    null, scenario hash, versions and seed), ``sweep.npz`` (x0, parameters, settling times) and,
    with ``plot``, ``sweep.png`` into ``out_dir`` (default ``<run_dir>/sweep``). Only regulation.
    Lost workers and the chunks run again go to ``notify`` (one line each) and into
    ``sweep.json``; with no worker left for ``lost_after`` s the finished chunks are written and
    ``CosimError`` (one line) is raised.
    ``engine``: the closed loop's (``cosim.closed_loop.run_closed_loop``): the compiled loop
    where the controllers have a C form (``"auto"``), else the Python loop.
    """
    from cosim.fmu import read_model
    from cosim.plants import resolve_fmu

    cfg = scenario.sweep
    plant = scenario.plant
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
    seed = int(scenario.seed if seed is None else seed)
    duration = float(duration or cfg.duration or scenario.validation.duration)
    chunk_size = int(chunk_size or cfg.chunk_size)
    retries = int(cfg.retries if retries is None else retries)
    if chunk_size < 1 or retries < 0:
        raise ScenarioError("chunk_size must be >= 1 and retries >= 0", "sweep.chunk_size")

    fmu_path = resolve_fmu(plant.fmu, plant.fmi_version)
    model = read_model(fmu_path)
    nominal = nominal_parameters(model, plant, [*spread, *ranges])
    x_low, x_high = _initial_box(scenario, initial or cfg.initial)
    if x_low.size != len(plant.states):
        raise ScenarioError(f"initial states have {x_low.size} values, the plant "
                            f"{len(plant.states)} states", "validation.initial_state")
    x0, params, names = sample_variations(n, seed, x_low=x_low, x_high=x_high, nominal=nominal,
                                          spread_percent=spread, ranges=ranges)
    gain = np.atleast_2d(np.asarray(lqr_gain, dtype=float))
    if gain.shape != (len(plant.inputs), len(plant.states)):
        raise ScenarioError(f"the LQR gain is {gain.shape}, expected "
                            f"({len(plant.inputs)}, {len(plant.states)})", "baseline")
    setup = _Setup(plant=dataclasses.replace(plant, fmu=str(fmu_path)), parameter_names=names,
                   lqr_gain=gain, duration=duration, bands=tuple(scenario.validation.bands),
                   engine=engine)
    network = controller_onnx if callable(controller_onnx) else ShippedFile.read(controller_onnx)
    chunks = [_Chunk(index=i, rows=tuple(range(a, min(n, a + chunk_size))),
                     x0=x0[a:a + chunk_size], params=params[a:a + chunk_size])
              for i, a in enumerate(range(0, n, chunk_size))]

    t0 = time.perf_counter()
    report: dict = {}
    results, failed = run_tasks(_run_chunk, chunks,
                                shared=(setup, ShippedFile.read(fmu_path), network),
                                client=client, executor=executor, retries=retries,
                                weights=[len(c.rows) for c in chunks], progress=progress,
                                desc="sweep", unit="variation", report=report, notify=notify,
                                lost_after=lost_after)
    wall = time.perf_counter() - t0
    failures = [{"chunk": f["task"], "rows": list(chunks[f["task"]].rows),
                 "attempts": f["attempts"], "error": f["error"]} for f in failed]
    metrics: dict[str, list] = {label: [None] * n for label in _LABELS}
    errors: dict[int, str] = {}
    for res in (r for r in results if r is not None):
        for label in _LABELS:
            for row, m in zip(res["rows"], res[label]):
                metrics[label][row] = m
        errors.update({int(k): v for k, v in res["errors"].items()})
    n_runs = sum(m is not None for label in _LABELS for m in metrics[label])
    result = SweepResult(x0=x0, parameters=params, parameter_names=names,
                         state_names=tuple(plant.states), bands=setup.bands, metrics=metrics,
                         failures=failures, errors=errors,
                         summary={}, wall_s=wall, runs_per_s=n_runs / wall if wall > 0 else math.nan,
                         lost_workers=report.get("lost_workers", []),
                         retried_chunks=report.get("retried", []))
    result.summary = summarize_sweep(result)

    out = Path(out_dir) if out_dir is not None else scenario.run_dir / "sweep"
    doc = {"format": FORMAT, "scenario": scenario.name, "scenario_hash": scenario.hash,
           "seed": seed, "versions": collect_versions("dask", "distributed"), "fmu_sha256": model.sha256,
           "network": (Path(controller_onnx).name if not callable(controller_onnx)
                       else type(controller_onnx).__name__),
           "network_sha256": network.sha256 if isinstance(network, ShippedFile) else None,
           "lqr_gain": gain.tolist(), "duration": duration, "ts": plant.ts,
           "bands": list(setup.bands), "initial": initial or cfg.initial,
           "initial_low": x_low.tolist(), "initial_high": x_high.tolist(),
           "spread_percent": spread, "ranges": {k: list(v) for k, v in ranges.items()},
           "nominal": nominal, "chunk_size": chunk_size, "retries": retries,
           "wall_s": wall, "runs_per_s": result.runs_per_s, "summary": result.summary,
           "failures": result.failures, "errors": errors,
           "lost_workers": result.lost_workers, "retried_chunks": result.retried_chunks,
           "cluster_lost": report.get("cluster_lost"),
           "state_names": list(plant.states), "parameter_names": list(names),
           "variations": [{"x0": x0[i].tolist(), "parameters": params[i].tolist(),
                           "network": metrics["network"][i], "lqr": metrics["lqr"][i]}
                          for i in range(n)]}
    result.json_path = out / "sweep.json"
    write_json(result.json_path, jsonable(doc), indent=1, sort_keys=True)
    arrays = {"x0": x0, "parameters": params}
    for label in _LABELS:
        for b in setup.bands:
            arrays[f"{label}_settling_{band_label(b).rstrip('%')}"] = result.settling(label, b)
        arrays[f"{label}_overshoot"] = result.values(label, "overshoot")
    write_npz(out / "sweep.npz", arrays, compress=True)
    if plot:
        result.plot_path = plot_sweep(result, out / "sweep.png")
    if report.get("cluster_lost"):
        done = sum(r is not None for r in results)
        raise CosimError(f"sweep stopped, {report['cluster_lost']}: the {done} of {len(chunks)} "
                         f"chunks that finished are written to {result.json_path}")
    return result


# ---------------------------------------------------------------------------------------------
# Command line (registered by cosim.cli through ``add_cli_commands``)


def format_sweep(summary: dict) -> str:
    """The summary of a sweep as a text table: settling per band (median, 95th percentile, worst
    settled, share unsettled) of the network and the LQR, and the share where the network is faster."""
    def fmt(v: float) -> str:
        return "inf" if v == math.inf else ("-" if v is None or math.isnan(v) else f"{v:.3g}")

    lines = [f"{summary['n_variations']} variations, {summary['failed_tasks']} failed tasks, "
             f"{summary['failed_runs']} failed runs",
             f"{'':8}{'band':>5} {'median':>8} {'p95':>8} {'worst':>8} {'unsettled':>10}"]
    for label in _LABELS:
        for band, d in summary[label].items():
            if "share_unsettled" in d:
                lines.append(f"{label:8}{band:>5} {fmt(d['median']):>8} {fmt(d['p95']):>8} "
                             f"{fmt(d['worst_settled']):>8} {100 * d['share_unsettled']:>9.1f}%")
    for band, c in summary["comparison"].items():
        lines.append(f"network settles faster than the LQR ({band}): "
                     f"{100 * c['share_network_faster']:.1f} % of {c['n']}")
    return "\n".join(lines)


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
