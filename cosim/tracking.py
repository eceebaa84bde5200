"""Tracking on the real FMU: reference signals, the tracking LQR, the closed loop driven by r(t),
per-step metrics, the validation of network against LQR and its plot. No torch here.

Time grid (docs/design.md): ``t[k] = k ts``; r[k] is the reference at t[k], u[k] is computed from
(x[k], r[k]) and held over [t[k], t[k+1]). A step i jumps at sample k_i to the level l_i and is
judged until the next event (the next step, the start of a sine, the end of the run).

Per-step metrics (the step size s = l_i - l_{i-1}, e = y - l_i): settling time per band b (the time
after k_i of the sample after the last exit from |e| <= b |s| within the segment; ``inf`` when
the segment ends outside), rise time (10 % to 90 % of the step), overshoot (largest excursion
beyond l_i in the step's direction, fraction of |s|), steady-state error (mean |e| over the last
tenth of the segment, at least 0.1 s, fraction of |s|), IAE (trapezoidal, units of y times s) and
the time each limiter is active in the segment.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cosim.artifacts import atomic_path, jsonable, write_json
from cosim.errors import ScenarioError
from cosim.metrics import band_label, settling_time
from cosim.scenario import ControllerConfig, PlantConfig, ReferenceConfig, ValidationConfig

__all__ = [
    "tracking_equilibrium",
    "TrackingLinearController",
    "ReferenceSignal",
    "make_reference",
    "draw_step_sequences",
    "run_reference_loop",
    "step_metrics",
    "summarize_steps",
    "validate_tracking",
    "tracking_summary",
    "plot_tracking",
]


def tracking_equilibrium(a, b, output_indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The equilibrium map of the continuous-time linear model x' = A x + B u with the outputs
    y = x[output_indices]: x_r = X r, u_r = U r with A X + B U = 0, C X = I.

    Returns X (n_x, n_y) and U (n_u, n_y). Raises ``ScenarioError`` when the equilibrium is not
    unique (the bordered matrix [[A, B], [C, 0]] is singular or not square)."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    n_x, n_u = b.shape
    idx = list(output_indices)
    c = np.zeros((len(idx), n_x))
    c[np.arange(len(idx)), idx] = 1.0
    m = np.block([[a, b], [c, np.zeros((len(idx), n_u))]])
    rhs = np.vstack([np.zeros((n_x, len(idx))), np.eye(len(idx))])
    if m.shape[0] != m.shape[1] or np.linalg.matrix_rank(m) < m.shape[0]:
        raise ScenarioError(f"the linear model has no unique tracking equilibrium ({n_x} states, "
                            f"{n_u} inputs, {len(idx)} outputs)", "plant.outputs")
    sol = np.linalg.solve(m, rhs)
    x_gain, u_gain = sol[:n_x], sol[n_x:]
    # exact zeros stay zeros (phi = r, the others 0 for the HydraulicDrive)
    x_gain[np.abs(x_gain) < 1e-12] = 0.0
    u_gain[np.abs(u_gain) < 1e-12] = 0.0
    return x_gain, u_gain


class TrackingLinearController:
    """u = clip(-K (x - x_r) + u_r, u_min, u_max) with x_r = X r, u_r = U r (the tracking LQR).

    ``__call__(x (b, n_x), r (b, n_y)) -> (b, n_u)``."""

    def __init__(self, K, x_gain, u_gain, u_min, u_max):
        self.K = np.atleast_2d(np.asarray(K, dtype=float))
        n_u, n_x = self.K.shape
        self.x_gain = np.asarray(x_gain, dtype=float).reshape(n_x, -1)
        self.u_gain = np.asarray(u_gain, dtype=float).reshape(n_u, -1)
        self.u_min = np.asarray(u_min, dtype=float).reshape(-1)
        self.u_max = np.asarray(u_max, dtype=float).reshape(-1)

    def __call__(self, x: np.ndarray, reference: np.ndarray) -> np.ndarray:
        r = np.atleast_2d(reference)
        dev = np.atleast_2d(x) - r @ self.x_gain.T
        return np.clip(-dev @ self.K.T + r @ self.u_gain.T, self.u_min, self.u_max)


@dataclass
class ReferenceSignal:
    """A reference on the sample grid: ``r`` (N+1, n_y) at ``t`` (N+1,) s; ``steps``: one dict per
    judged step {``k`` (sample of the jump), ``end`` (first sample after its segment), ``size``,
    ``level``}; ``sine`` (k_start, k_end) of a sine segment or None."""

    t: np.ndarray
    r: np.ndarray
    steps: list[dict] = field(default_factory=list)
    sine: tuple[int, int] | None = None


def _segments(t: np.ndarray, r: np.ndarray, jumps: list[int], end_of: Callable[[int], int]
              ) -> list[dict]:
    out = []
    for k in jumps:
        before = r[k - 1, 0] if k > 0 else 0.0
        out.append({"k": int(k), "end": int(end_of(k)), "size": float(r[k, 0] - before),
                    "level": float(r[k, 0])})
    return [s for s in out if s["size"] != 0.0]


def make_reference(config: ReferenceConfig, ts: float, duration: float, n_y: int = 1
                   ) -> ReferenceSignal:
    """The scenario's reference profile on the grid k ts, k = 0..round(duration / ts).

    Steps: r = values[i] from times[i] on, 0 before; a sine rides on the level held at
    ``sine_start``. CSV: columns ``t`` and one per output, each row held until the next; a jump
    counts as a judged step when r then stays constant for at least 0.5 s."""
    steps = int(round((config.duration or duration) / ts))
    if steps < 1:
        raise ScenarioError("the reference profile is shorter than one sample",
                            "validation.reference.duration")
    t = np.arange(steps + 1) * ts
    r = np.zeros((steps + 1, n_y))
    if config.csv:
        data = np.genfromtxt(config.csv, delimiter=",", names=True)
        names = data.dtype.names or ()
        if "t" not in names or len(names) < 1 + n_y:
            raise ScenarioError(f"{config.csv}: needs a column 't' and {n_y} reference column(s)",
                                "validation.reference.csv")
        cols = [n for n in names if n != "t"][:n_y]
        tc = np.atleast_1d(data["t"])
        if np.any(np.diff(tc) <= 0):
            raise ScenarioError(f"{config.csv}: times must increase", "validation.reference.csv")
        idx = np.searchsorted(tc, t + 1e-9 * ts, side="right") - 1
        for j, c in enumerate(cols):
            vals = np.atleast_1d(data[c])
            r[:, j] = np.where(idx >= 0, vals[np.clip(idx, 0, None)], 0.0)
        change = np.flatnonzero(np.abs(np.diff(r[:, 0], prepend=0.0)) > 0)
        hold = int(round(0.5 / ts))
        jumps = [int(k) for i, k in enumerate(change)
                 if (change[i + 1] if i + 1 < len(change) else steps + 1) - k >= hold]
        nxt = list(change) + [steps + 1]
        return ReferenceSignal(t, r, _segments(t, r, jumps, lambda k: min(
            c for c in nxt if c > k)))
    ks = [int(round(tt / ts)) for tt in config.times]
    for k, v in zip(ks, config.values):
        r[k:, :] = v
    k_sine = None
    if config.sine_amplitude > 0 and config.sine_start * (1 + 1e-12) < t[-1]:
        k_sine = int(round(config.sine_start / ts))
        tt = t[k_sine:] - t[k_sine]
        r[k_sine:, :] = r[k_sine, :] + config.sine_amplitude * np.sin(
            2 * math.pi * config.sine_frequency * tt)[:, None]
    events = sorted(set([k for k in ks if k <= steps] + ([k_sine] if k_sine is not None else [])
                        + [steps + 1]))
    jumps = [k for k in ks if k <= steps and k != k_sine]
    return ReferenceSignal(t, r, _segments(t, r, jumps, lambda k: min(e for e in events if e > k)),
                           None if k_sine is None else (k_sine, steps + 1))


def draw_step_sequences(config: ReferenceConfig, r_min: float, r_max: float, ts: float, n: int,
                        seed: int, n_y: int = 1) -> list[ReferenceSignal]:
    """``n`` random step sequences from rest at r = 0: ``sequence_steps`` steps ``step_interval``
    s apart (the first at t = 0), sizes uniform in [step_min, step_max (0: the span)] with a
    random sign, turned around when the level would leave [r_min, r_max] and shortened when it
    would leave it either way. Drawn from a stream of ``seed`` the training does not use."""
    rng = np.random.default_rng([int(seed), 0x7EAC])
    step_max = config.step_max or (r_max - r_min)
    interval = int(round(config.step_interval / ts))
    n_steps = config.sequence_steps
    total = n_steps * interval
    out = []
    for _ in range(int(n)):
        level, r = 0.0, np.zeros((total + 1, n_y))
        for i in range(n_steps):
            size = config.step_min + (step_max - config.step_min) * rng.random()
            size *= 1.0 if rng.random() < 0.5 else -1.0
            if not r_min <= level + size <= r_max:
                size = -size
            level = float(np.clip(level + size, r_min, r_max))
            r[i * interval:, :] = level
        t = np.arange(total + 1) * ts
        jumps = [i * interval for i in range(n_steps)]
        out.append(ReferenceSignal(t, r, _segments(t, r, jumps, lambda k: k + interval)))
    return out


def run_reference_loop(fmu_path: str | os.PathLike, plant: PlantConfig, controller: Callable,
                       x0s, references, *, parameters: dict[str, float] | None = None):
    """The closed loop along ``references`` (batch, N+1, n_y) from each row of ``x0s``: the one
    loop ``cosim.closed_loop.run_closed_loop`` with the reference signal; its result's
    ``reference`` is (batch, N+1, n_y) (a held one (batch, n_y))."""
    from cosim.closed_loop import run_closed_loop

    refs = np.asarray(references, dtype=float)
    if refs.ndim != 3:
        raise ScenarioError(f"references must be (batch, N+1, {len(plant.outputs)}), got "
                            f"{refs.shape}", "validation.reference")
    return run_closed_loop(fmu_path, plant, controller, x0s, (refs.shape[1] - 1) * plant.ts,
                           parameters=parameters, reference=refs)


def step_metrics(t: np.ndarray, y: np.ndarray, active: np.ndarray, signal: ReferenceSignal, *,
                 bands: Sequence[float] = (0.02, 0.05), limiter_names: Sequence[str] = ()
                 ) -> list[dict]:
    """Per-step metrics (module docstring) of one run: ``y`` (N+1,) the first output,
    ``active`` (N+1, n_lim). One dict per step of ``signal.steps``: ``t_step``, ``size``,
    ``level``, ``settling_time`` {band: s}, ``settled`` {band: bool}, ``rise_time`` (s, inf when
    never reached), ``overshoot``, ``steady_state_error`` (fractions of |size|), ``iae``,
    ``limiter_time`` {name: s}."""
    y = np.asarray(y, dtype=float).reshape(-1)
    active = np.asarray(active, dtype=bool).reshape(len(y), -1)
    names = tuple(limiter_names) or tuple(f"limiter{j}" for j in range(active.shape[1]))
    ts = float(t[1] - t[0])
    out = []
    for s in signal.steps:
        k, end = s["k"], min(s["end"], len(y))
        size, level = s["size"], s["level"]
        tt = t[k:end] - t[k]
        e = y[k:end] - level
        mag = abs(size)
        settle = {band_label(b): settling_time(tt, e, b * mag) for b in bands}
        # progress from the old level towards the new one, 0 -> 1
        prog = (y[k:end] - (level - size)) / size
        i10 = np.flatnonzero(prog >= 0.1)
        i90 = np.flatnonzero(prog >= 0.9)
        rise = float(tt[i90[0]] - tt[i10[0]]) if i90.size and i10.size else math.inf
        tail = max(int(round(0.1 / ts)), (end - k) // 10)
        out.append({
            "t_step": float(t[k]), "size": size, "level": level, "settling_time": settle,
            "settled": {b: math.isfinite(v) for b, v in settle.items()}, "rise_time": rise,
            "overshoot": max(0.0, float(np.max(np.sign(size) * e))) / mag,
            "steady_state_error": float(np.mean(np.abs(e[-tail:]))) / mag,
            "iae": float(np.sum(0.5 * (np.abs(e[1:]) + np.abs(e[:-1])) * np.diff(tt))),
            "limiter_time": {n: float(ts * np.sum(active[k:end - 1, j])) for j, n in enumerate(names)},
        })
    return out


def summarize_steps(net: list[dict], lqr: list[dict], bands: Sequence[float]) -> dict:
    """Over matched steps: per band the median and worst settling ratio network / LQR, counts
    unsettled; the largest overshoot and steady-state error of each."""
    out: dict = {"n_steps": len(net)}
    for b in bands:
        key = band_label(b)
        sn = np.array([m["settling_time"][key] for m in net], dtype=float)
        sl = np.array([m["settling_time"][key] for m in lqr], dtype=float)
        both = np.isfinite(sn) & np.isfinite(sl) & (sl > 0)
        ratio = sn[both] / sl[both]
        out[key] = {"median_ratio": float(np.median(ratio)) if ratio.size else math.nan,
                    "worst_ratio": float(np.max(ratio)) if ratio.size else math.nan,
                    "median_network": float(np.median(sn)), "median_lqr": float(np.median(sl)),
                    "unsettled_network": int(np.sum(~np.isfinite(sn))),
                    "unsettled_lqr": int(np.sum(~np.isfinite(sl)))}
    for label, m in (("network", net), ("lqr", lqr)):
        out[f"max_overshoot_{label}"] = max((s["overshoot"] for s in m), default=math.nan)
        out[f"max_steady_state_error_{label}"] = max((s["steady_state_error"] for s in m),
                                                     default=math.nan)
    return out


def _sine_errors(result, signal: ReferenceSignal) -> dict | None:
    if signal.sine is None:
        return None
    k0, k1 = signal.sine
    e = result.y[0, k0:k1, 0] - signal.r[k0:k1, 0]
    return {"rms_error": float(np.sqrt(np.mean(e**2))), "max_error": float(np.max(np.abs(e)))}


def plot_tracking(t: np.ndarray, r: np.ndarray, results: dict, path: str | os.PathLike, *,
                  index: int = 0, title: str = "") -> Path:
    """Reference and output, u, and limiter activity of run ``index`` for each controller
    (label -> ``ClosedLoopResult``), written as a PNG atomically."""
    from matplotlib.figure import Figure

    path = Path(path)
    first = next(iter(results.values()))
    n_lim = len(first.limiter_names)
    rows = 3 + (n_lim > 0)
    fig = Figure(figsize=(8.0, 2.0 * rows + 0.6), layout="tight")
    axes = np.atleast_1d(fig.subplots(rows, 1, sharex=True))
    axes[0].plot(t, r[:, 0], color="k", lw=1.0, ls="--", label="reference")
    for i, (label, res) in enumerate(results.items()):
        axes[0].plot(res.t, res.y[index, :, 0], color=f"C{i}", label=label)
        axes[1].plot(res.t, res.y[index, :, 0] - r[:, 0], color=f"C{i}", label=label)
        axes[2].step(res.t[:-1], res.u[index, :, 0], where="post", color=f"C{i}", label=label)
    axes[0].set_ylabel(first.output_names[0])
    axes[0].legend(loc="upper left", fontsize="small")
    axes[1].set_ylabel("error")
    axes[1].axhline(0.0, color="k", lw=0.5)
    axes[2].set_ylabel("u")
    if n_lim:
        styles = ["-", "--", ":", "-."]
        for i, (label, res) in enumerate(results.items()):
            for j, name in enumerate(res.limiter_names):
                axes[3].step(res.t, res.active[index, :, j] * (1.0 + 0.15 * i), where="post",
                             color=f"C{i}", ls=styles[j % len(styles)], label=f"{label}: {name}")
        axes[3].set_ylabel("limiter active")
        axes[3].set_ylim(-0.1, 1.2 + 0.15 * len(results))
        axes[3].legend(loc="upper right", fontsize="small", ncol=len(results))
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def validate_tracking(fmu_path: str | os.PathLike, plant: PlantConfig,
                      validation: ValidationConfig, controller_config: ControllerConfig,
                      network: Callable | str | os.PathLike, lqr: Callable,
                      out_dir: str | os.PathLike, *, seed: int = 0,
                      parameters: dict[str, float] | None = None, meta: dict | None = None,
                      plot: bool = True, baseline: str = "tracking LQR") -> dict:
    """Network (a callable or its ONNX file, run by onnxruntime) against the tracking LQR on the
    FMU: the scenario's reference profile from ``validation.initial_state`` (default rest) and
    ``validation.reference.n_sequences`` random step sequences from rest.

    Writes the validation's files (the names of the regulation's, so that both modes keep one
    artifact contract): ``out_dir/validation.json`` (``"mode": "tracking"``, per-step metrics of
    both, summaries, the sine's errors), ``validation.npz`` (trajectories) and, with ``plot``,
    ``closed_loop.png`` (:func:`plot_tracking` of the profile, its title naming ``baseline``).
    Returns the dict."""
    from cosim.closed_loop import OnnxController

    out_dir = Path(out_dir)
    if not callable(network):
        network = OnnxController(network)
    bands = tuple(validation.bands)
    ref_cfg = validation.reference
    n_y = len(plant.outputs)
    profile = make_reference(ref_cfg, plant.ts, validation.duration, n_y)
    x0 = np.asarray(validation.initial_state or [0.0] * len(plant.states), dtype=float)
    sequences = draw_step_sequences(ref_cfg, controller_config.reference_min,
                                    controller_config.reference_max, plant.ts,
                                    ref_cfg.n_sequences, seed, n_y)
    limiters = tuple(lim.name for lim in plant.limiters)
    result: dict = {"mode": "tracking", "bands": list(bands), "ts": plant.ts, "meta": dict(meta or {}),
                    "profile": {}, "sequences": {}}
    runs = {}
    for label, ctl in (("network", network), ("lqr", lqr)):
        runs[label] = run_reference_loop(fmu_path, plant, ctl, x0[None], profile.r[None],
                                        parameters=parameters)
        result["profile"][label] = step_metrics(runs[label].t, runs[label].y[0, :, 0],
                                                runs[label].active[0], profile, bands=bands,
                                                limiter_names=limiters)
        result["profile"][f"sine_{label}"] = _sine_errors(runs[label], profile)
    result["profile"]["summary"] = summarize_steps(result["profile"]["network"],
                                                   result["profile"]["lqr"], bands)
    result["profile"]["steps"] = profile.steps
    seq_runs = {}
    if sequences:
        refs = np.stack([s.r for s in sequences])
        x0s = np.zeros((len(sequences), len(plant.states)))
        for label, ctl in (("network", network), ("lqr", lqr)):
            seq_runs[label] = run_reference_loop(fmu_path, plant, ctl, x0s, refs,
                                                parameters=parameters)
            metrics = []
            for i, s in enumerate(sequences):
                metrics += step_metrics(seq_runs[label].t, seq_runs[label].y[i, :, 0],
                                        seq_runs[label].active[i], s, bands=bands,
                                        limiter_names=limiters)
            result["sequences"][label] = metrics
        result["sequences"]["summary"] = summarize_steps(result["sequences"]["network"],
                                                         result["sequences"]["lqr"], bands)
        result["sequences"]["n"] = len(sequences)
        result["sequences"]["seed"] = int(seed)
    if isinstance(network, OnnxController):
        result["network_onnx"] = str(network.path)
    write_json(out_dir / "validation.json", jsonable(result), indent=1, sort_keys=True)
    arrays = {"t": profile.t, "reference": profile.r}
    for label, r in runs.items():
        arrays.update({f"{label}_x": r.x, f"{label}_u": r.u, f"{label}_active": r.active})
    if sequences:
        arrays["sequence_reference"] = np.stack([s.r for s in sequences])
        for label, r in seq_runs.items():
            arrays[f"sequence_{label}_y"] = r.y
    with atomic_path(out_dir / "validation.npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    if plot:
        plot_tracking(profile.t, profile.r, runs, out_dir / "closed_loop.png",
                      title=f"reference profile on the FMU: network vs {baseline}")
    return result


def tracking_summary(result: dict, plant: PlantConfig, bands: Sequence[float]) -> dict:
    """The validate stage's summary of ``validate_tracking``'s ``result``: the profile's steps,
    the sine and the random sequences as report tables, the largest step as the headline
    comparison (what ``cosim run`` prints), the figure and the files."""
    bands = [band_label(b) for b in bands]
    y_name = plant.outputs[0]
    rows = []
    for label, key in (("network", "network"), ("LQR", "lqr")):
        for st in result["profile"][key]:
            rows.append([label, st["t_step"], st["size"], *[st["settling_time"][b] for b in bands],
                         st["rise_time"], 100 * st["overshoot"], 100 * st["steady_state_error"],
                         st["iae"], *st["limiter_time"].values()])
    limiters = [lim.name for lim in plant.limiters]
    tables = [{"title": f"Tracking: each step of the reference profile ({y_name}) on the FMU",
               "columns": ["controller", "t (s)", "step", *[f"settling {b} (s)" for b in bands],
                           "rise 10-90 % (s)", "overshoot (% of step)",
                           "steady-state error (% of step)", "IAE",
                           *[f"at {n} (s)" for n in limiters]],
               "rows": rows}]
    summary_p = result["profile"]["summary"]
    ratio_rows = [[b, summary_p[b]["median_ratio"], summary_p[b]["worst_ratio"]] for b in bands]
    sine = [(label, result["profile"].get(f"sine_{key}")) for label, key in
            (("network", "network"), ("LQR", "lqr"))]
    if all(v for _, v in sine):
        tables.append({"title": "Tracking: the sine segment of the profile",
                       "columns": ["controller", "RMS error", "max |error|"],
                       "rows": [[label, v["rms_error"], v["max_error"]] for label, v in sine]})
    seq = result.get("sequences", {}).get("summary")
    if seq:
        tables.append({
            "title": f"Tracking: {result['sequences']['n']} random step sequences "
                     f"({seq['n_steps']} steps, held out from training)",
            "columns": ["band", "median settling network (s)", "median settling LQR (s)",
                        "median ratio network/LQR", "worst ratio", "unsettled network",
                        "unsettled LQR"],
            "rows": [[b, seq[b]["median_network"], seq[b]["median_lqr"], seq[b]["median_ratio"],
                      seq[b]["worst_ratio"], seq[b]["unsettled_network"],
                      seq[b]["unsettled_lqr"]] for b in bands]})
    # the headline table (what `cosim run` prints): the profile's largest step
    big = max(range(len(result["profile"]["network"])), default=None,
              key=lambda i: abs(result["profile"]["network"][i]["size"]))
    comparison = {} if big is None else {"network": result["profile"]["network"][big],
                                         "LQR": result["profile"]["lqr"][big]}
    step = result["profile"]["network"][big] if big is not None else {}
    return {
        "comparison_title": f"Largest step of the profile ({step.get('size', 0):+g} at "
                            f"{step.get('t_step', 0):g} s): network vs tracking LQR on the FMU",
        "comparison": comparison,
        "section_title": "Tracking on the FMU: network vs tracking LQR",
        "mode": "tracking",
        "settling_ratio": {b: r for b, r, _ in ratio_rows},
        "profile_summary": summary_p, "sequences_summary": seq or {},
        "tables": tables,
        "figures": [{"file": "closed_loop.png",
                     "caption": "Reference profile on the FMU: reference and output, tracking "
                                "error, u and limiter activity, network vs tracking LQR"}],
        "artifacts": {"validation metrics": "validation.json",
                      "closed-loop trajectories": "validation.npz",
                      "closed-loop plot": "closed_loop.png"},
    }
