"""Output feedback on the FMU: the windows a run starts from, and the baseline it is judged
against, the LQR with a state observer on the linear model. No torch here.

Start of a run (docs/design.md, "Output feedback"): the FMU starts from a state it accepts (its
continuous states set before initialization); the controller's first window is not full, so the
run begins with a pre-roll of n - 1 samples of u = 0 (u = 0 before t = 0 as well) and the
controller acts from sample n - 1 on. The controller FMU does the same with its delay line.
Settling times count from t = 0, the pre-roll included.

Baseline: u = clip(-K x_hat) with K the LQR of the linear model (x[k+1] = Ad x + Bd u, y = C x)
and x_hat from the same window: ``window_observer`` reconstructs the state from a full window
exactly for the linear model (the observer with every pole at 0, "deadbeat"); ``ObserverLQR``
starts from that reconstruction at the end of the pre-roll and then runs a Kalman filter
(python-control ``dlqe``) or goes on reconstructing (``observer="deadbeat"``).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from cosim.controllers import ControllerInputs, history_window
from cosim.errors import ScenarioError
from cosim.scenario import PlantConfig

# sub-steps per sample of the limited linear model a model-based reconstruction runs on
# (``LimitedModel``): ten keep the HydraulicDrive's pressure within 0.23 % of its range over 40
# samples from the true state, one step per sample 2.2 %
SUBSTEPS = 10

__all__ = [
    "start_plant",
    "draw_windows",
    "trace_windows",
    "record_output_runs",
    "record_lqr_runs",
    "window_observer",
    "window_gain",
    "window_equilibrium",
    "window_coordinates",
    "reconstruct_recording",
    "kalman_gain",
    "LimitedModel",
    "ObserverLQR",
    "TrackingObserverLQR",
]


def start_plant(plant: PlantConfig, model) -> PlantConfig:
    """The plant as an output-feedback run sets it up: without measured states, the FMU's
    continuous states (``model.states``, in its order) are what a start state sets and what the
    run records (the controller still reads only its window)."""
    import dataclasses

    if plant.states:
        return plant
    if not model.states:
        raise ScenarioError(f"{model.path.name} declares no continuous states to start from",
                            "validation.initial_state")
    return dataclasses.replace(plant, states=tuple(model.states))


class _PreRoll:
    """A controller of order n whose window is never read: the pre-roll alone."""

    def __init__(self, outputs: Sequence[str], order: int):
        self.inputs = ControllerInputs(("history",), tuple(outputs), int(order))

    def __call__(self, window):  # order 1 has no pre-roll: its first sample is the window
        return np.zeros((len(window), 1))


def draw_windows(fmu_path: str | os.PathLike, plant: PlantConfig, x0s, outputs: Sequence[str],
                 order: int, *, parameters: dict[str, float] | None = None) -> np.ndarray:
    """The first full window (b, n (n_y + n_u)) of a run from each start state of ``x0s``
    (b, len(plant.states)): the FMU from that state through the pre-roll of n - 1 samples."""
    from cosim.closed_loop import run_closed_loop

    n = int(order)
    steps = max(n - 1, 1)
    res = run_closed_loop(fmu_path, plant, _PreRoll(outputs, n), x0s, steps * plant.ts,
                          parameters=parameters, engine="python")
    cols = [res.output_names.index(v) if v in res.output_names else None for v in outputs]
    if None in cols:
        y = res.x[..., [plant.states.index(v) for v in outputs]]
    else:
        y = res.y[..., cols]
    return history_window(y[:, :n], res.u[:, :n - 1], n - 1, n)


def trace_windows(fmu_path: str | os.PathLike, plant: PlantConfig, controller, x0s,
                  duration: float, *, every: int = 1) -> np.ndarray:
    """The windows (m, n (n_y + n_u)) ``controller`` (an output-feedback controller: its
    ``inputs`` name the outputs and the order n) reads along its closed-loop FMU runs from
    ``x0s`` (b, len(plant.states)) over ``duration`` s, every ``every``-th sample from the first
    full window on: the windows a controller meets in closed loop, not only at its start."""
    from cosim.closed_loop import run_closed_loop

    outputs, n = controller.inputs.outputs, controller.inputs.order
    res = run_closed_loop(fmu_path, plant, controller, x0s, duration, engine="python")
    cols = [res.output_names.index(v) if v in res.output_names else None for v in outputs]
    if None in cols:
        y = res.x[..., [plant.states.index(v) for v in outputs]]
    else:
        y = res.y[..., cols]
    ks = range(n - 1, res.u.shape[1], max(1, int(every)))
    return np.concatenate([history_window(y, res.u, k, n) for k in ks], axis=0)


def record_output_runs(fmu_path: str | os.PathLike, plant: PlantConfig, controller, x0s,
                       duration: float, *, dither: float = 0.0, dither_hold: float = 0.05,
                       seed=0) -> list:
    """Closed-loop runs of an output-feedback ``controller`` (``cosim.recording.Run``, labelled
    and dithered as ``cosim.recording.record_closed_loop`` does) from the start states ``x0s``
    (b, len(plant.states)) as an output-feedback recording keeps them: the outputs, the inputs and
    the limiter activity, the FMU's states only set at the start (``x`` of each run has no
    columns). These are the data where a controller's runs go: moving starts, braking against
    the limits, the pre-roll's windows, which excitation from rest does not reach."""
    import dataclasses

    from cosim.recording import record_closed_loop

    runs = record_closed_loop(fmu_path, plant, controller, x0s, duration, dither=dither,
                              dither_hold=dither_hold, seed=seed)
    return [dataclasses.replace(r, x=np.zeros((len(r.t), 0))) for r in runs]


def record_lqr_runs(fmu_path: str | os.PathLike, plant: PlantConfig, lqr, outputs: Sequence[str],
                    order: int, *, n_runs: int, duration: float, dither: float, low, high,
                    seed: int = 0) -> list:
    """``n_runs`` dithered closed-loop runs (``record_output_runs``) of the LQR ``lqr`` (a
    ``cosim.baseline`` design of the FMU's states ``plant.states``) with its deadbeat window
    observer of ``order``, from start states uniform in [``low``, ``high``] (stream
    ``[seed, 0x1A]``, the dither's ``[seed, 0x1B]``): the closed-loop data the record stage of an
    output-feedback scenario adds to the excitation runs (``excitation.closed_loop_runs``)."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    x0s = low + (high - low) * np.random.default_rng([seed, 0x1A]).random((int(n_runs), low.size))
    c = np.eye(len(plant.states))[[plant.states.index(v) for v in outputs]]
    deadbeat = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, outputs, order, plant.input_min,
                           plant.input_max, observer="deadbeat")
    return record_output_runs(fmu_path, plant, deadbeat, x0s, duration, dither=dither,
                              seed=[seed, 0x1B])


def window_observer(ad, bd, c, order: int) -> np.ndarray:
    """M (n_x, n (n_y + n_u)) with x[k] = M window[k] for every trajectory of the linear model
    x[k+1] = Ad x[k] + Bd u[k], y = C x (least squares when the window cannot tell the state:
    an order below the model's or an unobservable mode). Window layout:
    ``cosim.contract.history_columns``."""
    ad = np.atleast_2d(np.asarray(ad, dtype=float))
    n_x = ad.shape[0]
    bd = np.asarray(bd, dtype=float).reshape(n_x, -1)
    c = np.atleast_2d(np.asarray(c, dtype=float))
    n_y, n_u, n = c.shape[0], bd.shape[1], int(order)
    # y[k-n+1+i] = C Ad^i x0 + sum_{l<i} C Ad^(i-1-l) Bd u[k-n+1+l], x0 = x[k-n+1]
    powers = [np.linalg.matrix_power(ad, i) for i in range(n)]
    obs = np.vstack([c @ powers[i] for i in range(n)])
    width = n * (n_y + n_u)

    def y_col(i):  # window column block of y[k-n+1+i]: delay n-1-i
        return (n - 1 - i) * n_y

    def u_col(l):  # window column block of u[k-n+1+l]: delay n-1-l (>= 1 for l <= n-2)
        return n * n_y + (n - 2 - l) * n_u

    lift = np.zeros((n * n_y, width))  # stacked y minus the inputs' share, from the window
    for i in range(n):
        lift[i * n_y:(i + 1) * n_y, y_col(i):y_col(i) + n_y] = np.eye(n_y)
        for l in range(i):
            lift[i * n_y:(i + 1) * n_y, u_col(l):u_col(l) + n_u] -= c @ powers[i - 1 - l] @ bd
    x_old = np.linalg.pinv(obs) @ lift
    m = powers[n - 1] @ x_old
    for l in range(n - 1):
        m[:, u_col(l):u_col(l) + n_u] += powers[n - 2 - l] @ bd
    return m


def window_gain(K, ad, bd, c, order: int) -> np.ndarray:
    """The LQR on the reconstructed state as a gain on the window: u = -(K M) window."""
    return np.atleast_2d(np.asarray(K, dtype=float)) @ window_observer(ad, bd, c, order)


def window_coordinates(ad, bd, c, order: int) -> np.ndarray:
    """T (width, width) for a controller's training (``train_output_controller``): z = T w is
    y[k], then the states the window implies for the linear model (``window_observer``, those
    rows of x[k] that C does not measure), then the past inputs as they are, when n n_y equals
    n_x (the window holds exactly the state); otherwise y[k] and its backward differences of
    order 1 .. n-1 (the same information, triangular), then the past inputs. C must pick states
    (one 1 per row)."""
    from math import comb

    c = np.atleast_2d(np.asarray(c, dtype=float))
    m = window_observer(ad, bd, c, order)
    n_y, n_x = c.shape
    width = m.shape[1]
    past = np.eye(width)[order * n_y:]
    hidden = [j for j in range(n_x) if not c[:, j].any()]
    if order * n_y == n_x and len(hidden) == n_x - n_y:
        t = np.vstack([np.eye(width)[:n_y], m[hidden], past])
        if np.linalg.matrix_rank(t) == width:
            return t
    diff = np.zeros((order * n_y, width))
    for j in range(order):  # the j-th backward difference of y at k: sum (-1)^i C(j, i) y[k-i]
        for i in range(j + 1):
            diff[j * n_y:(j + 1) * n_y, i * n_y:(i + 1) * n_y] = (-1) ** i * comb(j, i) * np.eye(n_y)
    return np.vstack([diff, past])


def reconstruct_recording(recording, m: np.ndarray, order: int, state_names: Sequence[str],
                          limiters=(), *, model=None, ts: float | None = None,
                          substeps: int = SUBSTEPS):
    """``recording`` (an output-feedback one: y, u, no states) with each run's states
    reconstructed from its measured outputs and inputs from its first full window on (samples
    k = n-1 .. N; the first n - 1 are dropped), named ``state_names``: state-like data from the
    measured outputs alone. Each state a limiter of ``limiters`` (``plant.limiters``) bounds
    stays within its bounds, which the plant's state cannot leave.

    ``model`` None: x[k] = ``m`` w[k] (``window_observer``), exact for the linear model; near the
    limiters, where the plant is not linear, it is badly wrong (on the HydraulicDrive the cradle
    angle's error is 21 % of its range on the samples where a limiter is active, the pressure
    overshoots to 36 MPa where the relief valve holds 20). ``model`` (a, b, c), the continuous
    linear model (x' = a x + b u, y = c x) at the sample period ``ts``: x[n-1] = m w[n-1], then
    the current-form Kalman filter of ``LimitedModel`` (``substeps`` sub-steps per sample, the
    limited states clipped after each), corrected by y each sample (on the HydraulicDrive's
    recording: the cradle angle within 0.65 % of its range where a limiter is active, the
    pressure 0.41 %)."""
    import dataclasses

    n = int(order)
    names = list(state_names)
    bounds = [(names.index(lim.variable), lim.lower, lim.upper) for lim in limiters
              if lim.variable in names]
    filt = None
    if model is not None:
        if ts is None:
            raise ScenarioError("a model-based reconstruction needs the sample period ts")
        filt = LimitedModel(*model, ts, bounds, substeps=substeps)
    runs = []
    for r in recording.runs:
        w = np.concatenate([history_window(r.y[None], r.u[None], k, n)
                            for k in range(n - 1, len(r.u) + 1)])
        x = w @ np.asarray(m).T
        for j, lower, upper in bounds:
            x[:, j] = np.clip(x[:, j], lower, upper)
        if filt is not None:
            x = filt.filter(x[0], r.u[n - 1:], r.y[n - 1:])
        runs.append(dataclasses.replace(r, t=r.t[n - 1:], u=r.u[n - 1:], x=x, y=r.y[n - 1:],
                                        active=r.active[n - 1:]))
    return dataclasses.replace(recording, runs=tuple(runs), state_names=tuple(state_names))


def kalman_gain(ad, c, process_std=None, measurement_std=None) -> np.ndarray:
    """(n_x, n_y) gain of the current-form steady-state Kalman filter of (``ad``, ``c``)
    (python-control ``dlqe``), process noise covariance ``diag(process_std)^2`` (default 1e-2
    per state) and measurement noise ``diag(measurement_std)^2`` (default 1e-4 per output):
    x_hat = pred + gain (y - c pred)."""
    import control

    ad, c = np.atleast_2d(np.asarray(ad, dtype=float)), np.atleast_2d(np.asarray(c, dtype=float))
    n_x, n_y = ad.shape[0], c.shape[0]
    qn = np.diag(np.square(np.broadcast_to(1e-2 if process_std is None else process_std, n_x)))
    rn = np.diag(np.square(np.broadcast_to(1e-4 if measurement_std is None
                                           else measurement_std, n_y)))
    _, p, _ = control.dlqe(ad, np.eye(n_x), c, qn, rn)
    p = np.asarray(p)
    return p @ c.T @ np.linalg.inv(c @ p @ c.T + rn)


class LimitedModel:
    """The linear model x' = a x + b u with saturation limiters: each sample period ``ts`` in
    ``substeps`` exact (ZOH) sub-steps, after each the limited states (``bounds``: (state
    index, lower, upper)) clipped to their bounds. For a first-order state driven by a held
    input (the HydraulicDrive's cradle) the clip is the saturation limiter itself; for a state
    pushed hard against its bound (the relief valve, about 2000 MPa/s) the sub-steps keep the
    others from integrating the state beyond it (one step per sample: the pressure's error over
    40 samples from the true state 2.2 % of its range, ten: 0.23 %). ``filter`` runs the
    current-form Kalman filter of the unlimited discrete model's gain (process and measurement
    noise as ``ObserverLQR``'s defaults) on it, the estimate clipped as well."""

    def __init__(self, a, b, c, ts: float, bounds=(), *, substeps: int = SUBSTEPS):
        from scipy.linalg import expm

        a = np.atleast_2d(np.asarray(a, dtype=float))
        n_x = a.shape[0]
        b = np.asarray(b, dtype=float).reshape(n_x, -1)
        self.c = np.atleast_2d(np.asarray(c, dtype=float))
        n_u = b.shape[1]
        if int(substeps) < 1:
            raise ScenarioError(f"substeps must be >= 1, got {substeps}")
        self.substeps = int(substeps)
        block = np.zeros((n_x + n_u, n_x + n_u))
        block[:n_x, :n_x], block[:n_x, n_x:] = a, b
        e = expm(block * (ts / self.substeps))
        self.a_sub, self.b_sub = e[:n_x, :n_x], e[:n_x, n_x:]
        ad = expm(a * ts)
        self.low, self.high = np.full(n_x, -np.inf), np.full(n_x, np.inf)
        for j, lower, upper in bounds:
            self.low[j], self.high[j] = lower, upper
        self.gain = kalman_gain(ad, self.c)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x[k+1] (b, n_x) from x[k] (b, n_x) and u[k] (b, n_u) held over the sample."""
        for _ in range(self.substeps):
            x = np.clip(x @ self.a_sub.T + u @ self.b_sub.T, self.low, self.high)
        return x

    def filter(self, x0: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The estimates (N+1, n_x) of one run from x0 (n_x,) at its first sample, its inputs
        u (N, n_u) and outputs y (N+1, n_y)."""
        x = np.clip(np.asarray(x0, dtype=float)[None], self.low, self.high)
        out = [x[0]]
        for k in range(len(u)):
            pred = self.step(x, np.asarray(u[k], dtype=float)[None])
            x = np.clip(pred + (y[k + 1][None] - pred @ self.c.T) @ self.gain.T, self.low,
                        self.high)
            out.append(x[0])
        return np.array(out)


class ObserverLQR:
    """u = clip(-K x_hat, u_min, u_max) on the output-feedback window of ``order`` n (same
    inputs as the network: ``inputs``). ``observer="kalman"``: x_hat starts from
    ``window_observer`` at the first call after ``start`` and is then updated each sample by
    the current-form Kalman filter of (Ad, Bd, C) with process noise covariance
    ``diag(process_std)^2`` and measurement noise ``diag(measurement_std)^2``; ``"deadbeat"``:
    x_hat = M window every sample. ``__call__(window (b, width)) -> (b, n_u)``."""

    def __init__(self, K, ad, bd, c, outputs: Sequence[str], order: int, u_min, u_max, *,
                 observer: str = "kalman", process_std=None, measurement_std=None):
        self.K = np.atleast_2d(np.asarray(K, dtype=float))
        self.ad = np.atleast_2d(np.asarray(ad, dtype=float))
        self.bd = np.asarray(bd, dtype=float).reshape(self.ad.shape[0], -1)
        self.c = np.atleast_2d(np.asarray(c, dtype=float))
        self.u_min = np.asarray(u_min, dtype=float).reshape(-1)
        self.u_max = np.asarray(u_max, dtype=float).reshape(-1)
        if observer not in ("kalman", "deadbeat"):
            raise ValueError(f"observer must be kalman or deadbeat, got {observer!r}")
        self.observer, self.order = observer, int(order)
        self.inputs = ControllerInputs(("history",), tuple(outputs), self.order)
        self.m = window_observer(self.ad, self.bd, self.c, self.order)
        self.gain = kalman_gain(self.ad, self.c, process_std, measurement_std)
        self.x_hat = None

    def start(self, n: int) -> None:
        """A new chunk of ``n`` runs: forget the estimates."""
        self.x_hat = None

    def estimate(self, window: np.ndarray) -> np.ndarray:
        """x_hat (b, n_x) at this sample from ``window`` (b, width), the observer updated."""
        w = np.atleast_2d(window)
        n_y, n_u = self.c.shape[0], self.bd.shape[1]
        if self.observer == "deadbeat" or self.x_hat is None or len(self.x_hat) != len(w):
            x_hat = w @ self.m.T
        else:
            y = w[:, :n_y]
            u_prev = w[:, self.order * n_y:self.order * n_y + n_u]
            pred = self.x_hat @ self.ad.T + u_prev @ self.bd.T
            x_hat = pred + (y - pred @ self.c.T) @ self.gain.T
        self.x_hat = x_hat
        return x_hat

    def __call__(self, window: np.ndarray) -> np.ndarray:
        return np.clip(-self.estimate(window) @ self.K.T, self.u_min, self.u_max)


class TrackingObserverLQR(ObserverLQR):
    """The observer LQR in tracking form: u = clip(-K (x_hat - X r) + U r, u_min, u_max) with
    x_hat as ``ObserverLQR``'s and the equilibrium map ``x_gain`` X (n_x, n_y), ``u_gain`` U
    (n_u, n_y) of the linear model (``cosim.tracking.tracking_equilibrium``); the inputs of an
    output-feedback tracking network, ``__call__(window (b, width), r (b, n_y)) -> (b, n_u)``."""

    def __init__(self, K, ad, bd, c, outputs: Sequence[str], order: int, u_min, u_max, *,
                 x_gain, u_gain, **observer):
        super().__init__(K, ad, bd, c, outputs, order, u_min, u_max, **observer)
        self.inputs = ControllerInputs(("history", "reference"), tuple(outputs), self.order)
        n_u, n_x = self.K.shape
        self.x_gain = np.asarray(x_gain, dtype=float).reshape(n_x, -1)
        self.u_gain = np.asarray(u_gain, dtype=float).reshape(n_u, -1)

    def __call__(self, window: np.ndarray, reference: np.ndarray) -> np.ndarray:
        r = np.atleast_2d(reference)
        dev = self.estimate(window) - r @ self.x_gain.T
        return np.clip(-dev @ self.K.T + r @ self.u_gain.T, self.u_min, self.u_max)


def window_equilibrium(x_gain, u_gain, c, order: int) -> np.ndarray:
    """W (n (n_y + n_u), n_ref): the window at rest at the equilibrium of reference r is W r,
    y = C X r in each of its n output samples and u = U r in each input sample
    (``cosim.contract.history_columns``; X, U the tracking equilibrium map, C X = I when C picks
    the outputs)."""
    x_gain = np.atleast_2d(np.asarray(x_gain, dtype=float))
    c = np.atleast_2d(np.asarray(c, dtype=float))
    u_gain = np.asarray(u_gain, dtype=float).reshape(-1, x_gain.shape[1])
    n = int(order)
    return np.vstack([np.tile(c @ x_gain, (n, 1)), np.tile(u_gain, (n, 1))])
