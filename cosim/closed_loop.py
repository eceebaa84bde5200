"""Closed loop of the real plant FMU (Co-Simulation at ts) with a controller: the network from its
ONNX file, or the clipped LQR; validation of the two side by side. The one closed loop of the
package: validation, sweeps and variations (``cosim.variations``) all run ``run_closed_loop``.

Two engines run it. The native one (``cosim.native_loop``) steps the FMU through its C API and the
controller as generated C in one compiled loop, every run of a batch after the other. The Python
one is the reference: one FMU instance per run of a chunk, stepped in lockstep through FMPy's
ctypes, so the controller (onnxruntime, or any callable) is called once per sample for the whole
chunk. Torch is never imported here.

What the controller reads each sample follows its contract's inputs (``ControllerInputs``): the
plant's states, the reference r[k] (held or one value per sample: regulation and tracking run the
same loop) and the output-feedback window of the last n measured outputs and inputs. An
output-feedback controller starts after a pre-roll: u = 0 for the first n - 1 samples (and before
t = 0), so that its first window holds measured values only; the controller FMU does the same.

Time grid (docs/design.md): ``t[k] = k ts``; ``x`` and ``y`` at t[k], ``u[k]`` held over
[t[k], t[k+1]).
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cosim.artifacts import atomic_path, jsonable, write_json, write_npz
from cosim.controllers import (ControllerInputs, LinearController, OnnxController,
                               controller_inputs, history_window)
from cosim.errors import ExportError, FMUError, ScenarioError
from cosim.metrics import band_label, compute_metrics_batch, limiter_active
from cosim.progress import progress_bar
from cosim.scenario import ControllerConfig, PlantConfig, ValidationConfig

__all__ = [
    "ControllerInputs",
    "controller_inputs",
    "history_window",
    "LinearController",
    "OnnxController",
    "ClosedLoopResult",
    "run_closed_loop",
    "limiter_activity",
    "close_sessions",
    "native_controller",
    "draw_initial_states",
    "validate_closed_loop",
    "plot_closed_loop",
]

# 200 HydraulicDrive runs of 4 s with an onnxruntime controller on the 2-core machine: 2.2 s with
# one session run state after state, 0.7 s with 8 to 32 sessions in lockstep, 1.0 s with 64 and
# 1.3 s with 200 (opening an instance and its cache footprint outweigh the saved calls)
_MAX_SESSIONS = 16
_LOCAL = threading.local()


@dataclass
class ClosedLoopResult:
    """Closed-loop runs from ``x0`` (batch, n_x): ``t`` (N+1,) s, ``x`` (batch, N+1, n_x),
    ``y`` (batch, N+1, n_y), ``u`` (batch, N, n_u), ``active`` (batch, N+1, n_lim) bool;
    ``reference`` (batch, n_y) held or (batch, N+1, n_y) per sample, or None; ``errors`` run -> message of an FMU failure (its rows NaN
    from the failure on)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    active: np.ndarray
    x0: np.ndarray
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    limiter_names: tuple[str, ...]
    reference: np.ndarray | None = None
    errors: dict[int, str] = field(default_factory=dict)

    def metrics(self, bands: Sequence[float] = (0.02, 0.05)) -> list[dict]:
        """docs/plants.md metrics of every run (of y - r in tracking mode)."""
        r = 0.0 if self.reference is None else self.reference[..., 0]
        e = self.y[:, :, 0] - (r[:, None] if np.ndim(r) == 1 else r)
        return compute_metrics_batch(self.t, e, self.u, self.active, bands=tuple(bands),
                                     limiter_names=self.limiter_names)


def limiter_activity(plant: PlantConfig, raw: np.ndarray, read: Sequence[str]) -> np.ndarray:
    """(..., n_lim) bool: each limiter's activity by the one rule ``cosim.metrics.limiter_active``.
    ``raw`` (..., n_read) holds the variables ``read``."""
    active = np.zeros(raw.shape[:-1] + (len(plant.limiters),), dtype=bool)
    for j, lim in enumerate(plant.limiters):
        active[..., j] = limiter_active(raw[..., list(read).index(lim.activity or lim.variable)],
                                        lim.lower, lim.upper, activity_output=bool(lim.activity))
    return active


@dataclass(frozen=True)
class _Loop:
    """What every run of a call shares: the variables read each sample (states, outputs, limiter
    activity), the names set before initialization (parameters, then the initial states) and one
    row of their values per run."""

    read: tuple[str, ...]
    cols_x: tuple[int, ...]
    cols_y: tuple[int, ...]
    cols_w: tuple[int, ...]
    start_names: tuple[str, ...]
    starts: np.ndarray
    steps: int
    u_min: np.ndarray
    u_max: np.ndarray


def _prepare(fmu_path, plant: PlantConfig, x0s: np.ndarray, duration: float, parameters,
             variations, inputs: ControllerInputs) -> _Loop:
    from cosim.fmu import plant_parameters, read_model, require_variables

    batch, n_x = x0s.shape
    if n_x != len(plant.states):
        raise ScenarioError(f"initial states have {n_x} columns, the plant {len(plant.states)} states",
                            "plant.states")
    model = read_model(fmu_path)
    require_variables(model, plant.states, "plant.states")
    require_variables(model, plant.outputs, "plant.outputs")
    for i, lim in enumerate(plant.limiters):
        require_variables(model, [lim.activity or lim.variable],
                          f"plant.limiters[{i}].{'activity' if lim.activity else 'variable'}")
    require_variables(model, inputs.outputs, "plant.outputs")
    read = tuple(dict.fromkeys([*plant.states, *plant.outputs, *inputs.outputs,
                                *[lim.activity or lim.variable for lim in plant.limiters]]))
    steps = int(round(duration / plant.ts))
    if steps < 1:
        raise ScenarioError(f"duration {duration} s is shorter than one sample", "validation.duration")
    base = {**plant_parameters(plant, model), **(parameters or {})}
    names, values = variations if variations is not None else ((), np.zeros((batch, 0)))
    names = tuple(names)
    values = np.asarray(values, dtype=float).reshape(batch, len(names))
    # each state starts through its own variable or the parameter plant.initial_parameters names
    state_starts = tuple(plant.initial_parameters.get(n, n) for n in plant.states)
    fixed = [n for n in base if n not in names and n not in state_starts]
    starts = np.hstack([np.tile([float(base[n]) for n in fixed], (batch, 1)).reshape(batch, len(fixed)),
                        values, x0s])
    return _Loop(read=read, cols_x=tuple(read.index(v) for v in plant.states),
                 cols_y=tuple(read.index(v) for v in plant.outputs),
                 cols_w=tuple(read.index(v) for v in inputs.outputs),
                 start_names=(*fixed, *names, *state_starts), starts=starts, steps=steps,
                 u_min=np.asarray(plant.input_min, dtype=float),
                 u_max=np.asarray(plant.input_max, dtype=float))


def _pooled(kind: str, key: tuple, n: int, make: Callable[[int], object]) -> list:
    """``n`` open FMU instances of this thread for ``key``, kept between calls (opening one costs
    about half a closed-loop run of the HydraulicDrive); another key closes the old ones."""
    pools = _LOCAL.__dict__.setdefault("pools", {})
    pool = pools.get(kind)
    if pool is None or pool[0] != key:
        for s in pool[1] if pool else ():
            s.close()
        pool = pools[kind] = (key, [])
    while len(pool[1]) < n:
        pool[1].append(make(len(pool[1])))
    return pool[1][:n]


def _drop(kind: str, session) -> None:
    pool = _LOCAL.__dict__.get("pools", {}).get(kind)
    if pool is not None and session in pool[1]:
        pool[1].remove(session)
    session.close()


def close_sessions() -> None:
    """Close the FMU instances this thread keeps open between closed-loop calls."""
    pools = _LOCAL.__dict__.pop("pools", {})
    for _, sessions in pools.values():
        for s in sessions:
            s.close()


def _run_native(fmu_path, plant: PlantConfig, loop: _Loop, controller, reference):
    from cosim.native_loop import NativePlant

    key = (str(fmu_path), plant.inputs, loop.read, loop.start_names)
    (native,) = _pooled("native", key, 1, lambda j: NativePlant(
        fmu_path, plant.inputs, loop.read, loop.start_names, instance_name=f"closed_loop_{j}"))
    # a failed instance is freed and replaced inside the C loop
    run = native.run(controller, loop.starts, loop.steps, plant.ts, loop.cols_x, loop.u_min,
                     loop.u_max, reference)
    return run.raw, run.u, run.errors


def _controller_step(controller, inputs: ControllerInputs, loop: _Loop, raw, u_all, reference,
                     rows: list[int], k: int) -> np.ndarray:
    """u[k] (len(rows), n_u) before clipping: 0 during an output-feedback pre-roll, else the
    controller on its inputs at sample k (``reference`` (batch, N+1, n_y) or None)."""
    if k < inputs.preroll:
        return np.zeros((len(rows), loop.u_min.size))
    args = []
    for tensor in inputs.tensors:
        if tensor == "state":
            args.append(raw[rows, k][:, list(loop.cols_x)])
        elif tensor == "reference":
            if reference is None:
                raise ExportError("a tracking controller needs a reference")
            args.append(reference[rows, k])
        else:
            # only the samples the window reads are copied (not the whole run so far): from
            # ``base`` on, sample k is ``k - base`` of the slice
            base = max(0, k - inputs.order)
            args.append(history_window(raw[rows, base:k + 1][:, :, list(loop.cols_w)],
                                       u_all[rows, base:k], k - base, inputs.order))
    return np.asarray(controller(*args), dtype=float).reshape(len(rows), loop.u_min.size)


def _run_python(fmu_path, plant: PlantConfig, loop: _Loop, controller: Callable,
                inputs: ControllerInputs, reference, max_sessions: int, progress: bool):
    """The lockstep loop: one CoSimSession per run of a chunk, the controller called once per
    sample for the whole chunk (one onnxruntime call instead of one per run; a failed run's rows
    are NaN, so a controller with memory, ``start(n)`` called per chunk, keeps its rows)."""
    from cosim.fmu import CoSimSession

    batch, n_u = loop.starts.shape[0], loop.u_min.size
    raw = np.full((batch, loop.steps + 1, len(loop.read)), np.nan)
    u_all = np.full((batch, loop.steps, n_u), np.nan)
    errors: dict[int, str] = {}
    n_sessions = max(1, min(max_sessions, batch))
    key = (str(fmu_path), plant.inputs, loop.read, plant.ts)
    start = getattr(controller, "start", None)
    bar = progress_bar(total=batch, desc="closed loop", unit="run", progress=progress, leave=False)
    for first in range(0, batch, n_sessions):
        rows = list(range(first, min(batch, first + n_sessions)))
        sessions = dict(zip(rows, _pooled("python", key, len(rows), lambda j: CoSimSession(
            fmu_path, plant.inputs, loop.read, plant.ts, instance_name=f"closed_loop_{j}"))))
        alive = set()
        for i in rows:
            try:
                raw[i, 0] = sessions[i].reset(dict(zip(loop.start_names, map(float, loop.starts[i]))))
                alive.add(i)
            except FMUError as err:
                errors[i] = f"reset: {err}"
                _drop("python", sessions[i])
        if callable(start):
            start(len(rows))
        for k in range(loop.steps):
            if not alive:
                break
            u = _controller_step(controller, inputs, loop, raw, u_all, reference, rows, k)
            u = np.clip(u, loop.u_min, loop.u_max)
            for i, u_i in zip(rows, u):
                if i not in alive:
                    continue
                u_all[i, k] = u_i
                try:
                    raw[i, k + 1] = sessions[i].step(u_i)
                except FMUError as err:
                    errors[i] = f"step {k} (t = {k * plant.ts:g} s): {err}"
                    _drop("python", sessions[i])
                    alive.discard(i)
        bar.update(len(rows))
    bar.close()
    return raw, u_all, errors


def _reference_rows(reference, batch: int, steps: int, n_y: int) -> np.ndarray | None:
    """The reference per run and sample (batch, steps+1, n_y) from a held (n_y,) / (batch, n_y)
    value or a signal (batch, steps+1, n_y)."""
    if reference is None:
        return None
    r = np.asarray(reference, dtype=float)
    if r.ndim == 3:
        if r.shape != (batch, steps + 1, n_y):
            raise ScenarioError(f"a reference signal must be (batch={batch}, N+1={steps + 1}, "
                                f"{n_y}), got {r.shape}", "validation.reference")
        return r.copy()
    held = np.broadcast_to(r, (batch, n_y))
    return np.repeat(held[:, None, :], steps + 1, axis=1)


def run_closed_loop(
    fmu_path: str | os.PathLike,
    plant: PlantConfig,
    controller: Callable,
    x0s,
    duration: float,
    *,
    parameters: dict[str, float] | None = None,
    variations: tuple[Sequence[str], np.ndarray] | None = None,
    reference=None,
    engine: str = "auto",
    on_error: str = "raise",
    max_sessions: int = _MAX_SESSIONS,
    progress: bool = False,
) -> ClosedLoopResult:
    """Run ``controller`` on the FMU in Co-Simulation at ``plant.ts`` from each row of ``x0s``.

    ``x0s`` (batch, n_x) in the order of ``plant.states``, set as start values; ``duration`` s;
    ``parameters`` (name -> value) override ``plant.parameters`` for every run, ``variations``
    (names, values (batch, n_p)) per run on top. The controller's inputs follow
    ``controller_inputs``: ``controller(x (b, n_x)[, r (b, n_y)]) -> u (b, n_u)``, or an
    output-feedback controller ``controller(window (b, n (n_y + n_u))) -> u`` after its pre-roll.
    ``reference``: held (n_y,) or (batch, n_y), or a signal (batch, N+1, n_y) with N =
    duration / ts. The control is clipped to the actuator limits before it reaches the FMU.

    ``engine``: ``"native"`` steps FMU and controller in one C loop (``cosim.native_loop``; the
    controller an ``OnnxController``, a ``LinearController`` or a ``NativeController`` on the
    state and a held reference), ``"python"`` the lockstep loop through FMPy's ctypes (any
    callable, any inputs; chunks of up to ``max_sessions`` runs, one FMU instance each, the
    controller called once per sample for the chunk), ``"auto"`` native where it applies, else
    Python (an output-feedback window or a reference signal runs on Python). The two agree to
    rounding (a test holds them to 1e-9 on the states). FMU instances stay open in this thread
    between calls (``close_sessions``). ``on_error="raise"`` raises the first FMU failure;
    ``"record"`` keeps it in ``result.errors`` (run -> message; NaN in its rows from the
    failure on).
    """
    x0s = np.atleast_2d(np.asarray(x0s, dtype=float))
    if x0s.size == 0 and not plant.states:
        x0s = x0s.reshape(max(1, x0s.shape[0]), 0)
    if engine not in ("auto", "native", "python") or on_error not in ("raise", "record"):
        raise ValueError(f"engine must be auto, native or python and on_error raise or record, got "
                         f"{engine!r}, {on_error!r}")
    inputs = controller_inputs(controller, plant, tracking=reference is not None)
    loop = _prepare(fmu_path, plant, x0s, duration, parameters, variations, inputs)
    batch = x0s.shape[0]
    ref = _reference_rows(reference, batch, loop.steps, len(plant.outputs))
    held = ref is None or bool(np.all(ref == ref[:, :1]))
    native = None
    if engine != "python" and inputs.tensors in (("state",), ("state", "reference")) and held:
        try:
            native = native_controller(controller)
        except ExportError:
            # a graph with an operator the C translation lacks runs on onnxruntime
            if engine == "native":
                raise
    if native is None and engine == "native":
        raise ExportError(f"{type(controller).__name__} on {', '.join(inputs.tensors)}"
                          f"{'' if held else ' with a reference signal'} has no C form for the "
                          "native loop (engine='python' runs it)")
    if native is not None:
        raw, u_all, errors = _run_native(fmu_path, plant, loop, native,
                                         None if ref is None else ref[:, 0])
    else:
        raw, u_all, errors = _run_python(fmu_path, plant, loop, controller, inputs, ref,
                                         max_sessions, progress)
    from cosim.fmu import check_start, starts_taken

    # check_start's rule on the whole batch at once; check_start words the runs that fail it
    x_read = raw[:, 0, list(loop.cols_x)]
    name = Path(fmu_path).name
    for i in np.flatnonzero(~starts_taken(x0s, x_read)).tolist():
        if i not in errors:
            try:
                check_start(plant, x0s[i], x_read[i], fmu=name)
            except FMUError as err:
                if on_error == "raise":
                    raise
                errors[i] = str(err)
    if errors and on_error == "raise":
        j = min(errors)
        raise FMUError(f"run {j} from {x0s[j].tolist()}: {errors[j]}", fmu=Path(fmu_path).name)
    if ref is not None and held:
        ref = ref[:, 0]
    return ClosedLoopResult(
        t=np.arange(loop.steps + 1) * plant.ts, x=raw[..., list(loop.cols_x)],
        y=raw[..., list(loop.cols_y)], u=u_all, active=limiter_activity(plant, raw, loop.read),
        x0=x0s, state_names=tuple(plant.states), output_names=tuple(plant.outputs),
        limiter_names=tuple(lim.name for lim in plant.limiters), reference=ref, errors=errors)


def native_controller(controller):
    """The C form (``cosim.native_loop.NativeController``) of ``controller``: an
    ``OnnxController`` (its ONNX graph translated to C and compiled, cached by the C's hash), a
    ``LinearController`` (its gain), an object with a ``native()`` method returning one, else None
    (a Python callable: no C form)."""
    from cosim.native_loop import NativeController, compile_onnx_controller

    if isinstance(controller, NativeController):
        return controller
    if isinstance(controller, LinearController):
        return NativeController(n_x=controller.K.shape[1], n_u=controller.K.shape[0],
                                gain=np.ascontiguousarray(controller.K, dtype=float))
    if isinstance(controller, OnnxController):
        cached = getattr(controller, "_native", None)
        if cached is None:
            cached = controller._native = compile_onnx_controller(controller.path)
        return cached
    make = getattr(controller, "native", None)
    return make() if callable(make) else None


def draw_initial_states(low, high, n: int, seed: int) -> np.ndarray:
    """``n`` initial states (n, n_x) uniform in [low, high], from a stream of ``seed`` that the
    controller's training and held-out draws (torch generators) do not share."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    rng = np.random.default_rng([int(seed), 0x5EED_7E57])
    return low + (high - low) * rng.random((int(n), low.size))


def _summarize(net: list[dict], lqr: list[dict], bands: Sequence[float]) -> dict:
    """Per band: median of the per-state settling ratio network / LQR, counts unsettled, share
    of states where the network settles faster; median overshoot of each."""
    out: dict = {"n": len(net)}
    for b in bands:
        key = band_label(b)
        sn = np.array([m["settling_time"][key] for m in net])
        sl = np.array([m["settling_time"][key] for m in lqr])
        both = np.isfinite(sn) & np.isfinite(sl) & (sl > 0)
        ratio = np.where(both, sn / np.where(sl > 0, sl, 1.0), np.nan)
        out[key] = {
            "median_ratio": float(np.nanmedian(ratio)) if both.any() else math.nan,
            "worst_ratio": float(np.nanmax(ratio)) if both.any() else math.nan,
            "fraction_faster": float(np.mean(sn[both] < sl[both])) if both.any() else math.nan,
            "unsettled_network": int(np.sum(~np.isfinite(sn))),
            "unsettled_lqr": int(np.sum(~np.isfinite(sl))),
            "median_network": float(np.median(sn)), "median_lqr": float(np.median(sl)),
        }
    out["median_overshoot_network"] = float(np.median([m["overshoot"] for m in net]))
    out["median_overshoot_lqr"] = float(np.median([m["overshoot"] for m in lqr]))
    return out


def plot_closed_loop(results: dict[str, ClosedLoopResult], path: str | os.PathLike, *,
                     index: int = 0, title: str = "") -> Path:
    """The paper's Fig. 11 for run ``index`` of each result (label -> result): the controlled
    output, the second state that drives it (the speed, when there is one), the control and the
    limiter states, one curve per controller. Written as a PNG (matplotlib Agg), atomically."""
    from matplotlib.figure import Figure

    path = Path(path)
    first = next(iter(results.values()))
    y_name = first.output_names[0]
    x_idx = [i for i, n in enumerate(first.state_names) if n != y_name]
    speed = x_idx[-1] if x_idx else None
    n_lim = len(first.limiter_names)
    rows = 2 + (speed is not None) + (n_lim > 0)
    fig = Figure(figsize=(7.5, 2.0 * rows + 0.6), layout="tight")
    axes = fig.subplots(rows, 1, sharex=True)
    axes = np.atleast_1d(axes)
    for i, (label, r) in enumerate(results.items()):
        axes[0].plot(r.t, r.y[index, :, 0], label=label, color=f"C{i}")
    axes[0].set_ylabel(y_name)
    axes[0].axhline(0.0, color="k", lw=0.5)
    axes[0].legend(loc="upper right")
    row = 1
    if speed is not None:
        for label, r in results.items():
            axes[row].plot(r.t, r.x[index, :, speed], label=label)
        axes[row].set_ylabel(first.state_names[speed])
        row += 1
    for label, r in results.items():
        axes[row].step(r.t[:-1], r.u[index, :, 0], where="post", label=label)
    axes[row].set_ylabel("u")
    row += 1
    if n_lim:
        # one color per controller as above, one line style per limiter, each controller's
        # activity lifted a little so that the curves do not hide each other
        styles = ["-", "--", ":", "-."]
        for i, (label, r) in enumerate(results.items()):
            for j, name in enumerate(r.limiter_names):
                axes[row].step(r.t, r.active[index, :, j] * (1.0 + 0.15 * i), where="post",
                               color=f"C{i}", ls=styles[j % len(styles)], label=f"{label}: {name}")
        axes[row].set_ylabel("limiter active")
        axes[row].set_ylim(-0.1, 1.2 + 0.15 * len(results))
        axes[row].legend(loc="upper right", fontsize="small", ncol=len(results))
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def validate_closed_loop(
    fmu_path: str | os.PathLike,
    plant: PlantConfig,
    validation: ValidationConfig,
    network: Callable | str | os.PathLike,
    lqr: Callable,
    out_dir: str | os.PathLike,
    *,
    controller_config: ControllerConfig | None = None,
    seed: int = 0,
    parameters: dict[str, float] | None = None,
    meta: dict | None = None,
    reference=None,
    plot: bool = True,
    progress: bool = False,
) -> dict:
    """Network against LQR on the real FMU, from the test case and ``validation.n_random`` random
    initial states (uniform in ``validation.random_min/max``, else the controller's training
    ranges, drawn by :func:`draw_initial_states` from ``seed``: held out from training).

    ``network`` is a controller callable or the path of its ONNX file; ``lqr`` a controller
    callable (``LinearController``). Writes ``out_dir/validation.json`` (metrics of every run, a
    summary with per-state settling ratios network / LQR, infinities as null), ``validation.npz``
    (the trajectories) and, with ``plot``, ``closed_loop.png`` (the test case, paper Fig. 11).
    Returns the dict written.
    """
    out_dir = Path(out_dir)
    if not callable(network):
        network = OnnxController(network)
    contract = getattr(network, "contract", None)
    states = None if contract is None else contract.variables.get("state", plant.states)
    if states is not None and states != tuple(plant.states):
        raise ExportError(f"{network.path} reads the states {list(contract.variables['state'])}, "
                          f"the plant has {list(plant.states)}")
    bands = tuple(validation.bands)
    if not validation.initial_state:
        raise ScenarioError("the test case is missing", "validation.initial_state")
    x_test = np.asarray(validation.initial_state, dtype=float)[None, :]
    lo, hi = validation.random_min, validation.random_max
    if (not lo or not hi) and controller_config is not None:
        lo, hi = controller_config.initial_min, controller_config.initial_max
    n_random = int(validation.n_random)
    if n_random > 0 and (not lo or not hi):
        raise ScenarioError("no range for the random initial states: give validation.random_min/max"
                            " or controller.initial_min/max", "validation.random_min")
    x_rand = draw_initial_states(lo, hi, n_random, seed) if n_random > 0 \
        else np.zeros((0, len(plant.states)))
    x0s = np.vstack([x_test, x_rand])
    runs = {}
    for label, ctl in (("network", network), ("lqr", lqr)):
        runs[label] = run_closed_loop(fmu_path, plant, ctl, x0s, validation.duration,
                                      parameters=parameters, reference=reference, progress=progress)
    metrics = {label: r.metrics(bands) for label, r in runs.items()}
    test = {label: m[0] for label, m in metrics.items()}
    ratio = {}
    for b in bands:
        key = band_label(b)
        sn, sl = test["network"]["settling_time"][key], test["lqr"]["settling_time"][key]
        ratio[key] = sn / sl if math.isfinite(sn) and math.isfinite(sl) and sl > 0 else math.nan
    on = test["network"]["overshoot"]
    ol = test["lqr"]["overshoot"]
    result = {
        "test_case": {"x0": x_test[0].tolist(), "network": test["network"], "lqr": test["lqr"],
                      "settling_ratio": ratio,
                      "overshoot_ratio": on / ol if ol > 0 else math.nan},
        "random": {"x0": x_rand.tolist(), "low": list(lo or ()), "high": list(hi or ()),
                   "seed": int(seed), "network": metrics["network"][1:], "lqr": metrics["lqr"][1:],
                   "summary": _summarize(metrics["network"][1:], metrics["lqr"][1:], bands)
                   if n_random > 0 else {}},
        "duration": validation.duration, "bands": list(bands), "ts": plant.ts,
        "state_names": list(plant.states), "limiter_names": [lim.name for lim in plant.limiters],
        "meta": dict(meta or {}),
    }
    if isinstance(network, OnnxController):
        # relative: an artifact names no absolute path (the same run elsewhere gives the same bytes)
        result["network_onnx"] = os.path.relpath(network.path, out_dir)
    write_json(out_dir / "validation.json", jsonable(result), indent=1, sort_keys=True)
    arrays = {"t": runs["network"].t, "x0": x0s}
    for label, r in runs.items():
        arrays.update({f"{label}_x": r.x, f"{label}_y": r.y, f"{label}_u": r.u,
                       f"{label}_active": r.active})
    write_npz(out_dir / "validation.npz", arrays, compress=True)
    if plot:
        plot_closed_loop(runs, out_dir / "closed_loop.png", index=0,
                         title=f"from {x_test[0].tolist()}: network vs LQR")
    return result
