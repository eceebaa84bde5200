"""Output feedback (paper section 3: "delays introduced in the feedback on the controlled
variable"): a controller on the window of the last n measured outputs and inputs, trained by
backpropagation through time through the frozen delay-mode imitator, and the search of the order n.

The window at sample k is ``cosim.contract.history_columns(outputs, inputs, n)``:
``[y[k] .. y[k-n+1], u[k-1] .. u[k-n]]``. The delay-mode imitator maps
``(y[k] .. y[k-n+1], u[k] .. u[k-n+1]) -> y[k+1]`` (``cosim.recording.make_pairs``), so one step
of the window is ``WindowStep``: the controller's u[k] joins the inputs, the prediction y[k+1]
the outputs, the oldest of each drops out. The controller is the ``Controller`` of
``training/controller.py`` with the window as its "state", trained by ``train_controller`` on
windows that start real runs of the plant (``cosim.output_feedback.draw_windows``: the FMU from a
start state through the pre-roll), never on windows drawn from a box.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from cosim.contract import history_columns
from cosim.errors import TrainingError
from cosim.scenario import ControllerConfig, PlantConfig, ValidationConfig
from cosim.training.checkpoint import read_checkpoint, save_checkpoint

__all__ = [
    "WindowStep",
    "WindowCoordinates",
    "LinearAtRest",
    "window_plant",
    "train_output_controller",
    "distill_controller",
    "fold_coordinates",
    "compose_state_controller",
    "train_reconstructed_start",
    "search_order",
]


class WindowStep(nn.Module):
    """One step of the output-feedback window through a delay-mode imitator of order ``order``:
    ``forward(window (b, n (n_y + n_u)), u (b, n_u)) -> next window``, physical units."""

    def __init__(self, imitator: nn.Module, order: int, n_y: int, n_u: int):
        super().__init__()
        s = getattr(imitator, "structure", None)
        if s is None or s.mode != "delay":
            raise TrainingError("the output-feedback controller trains through a delay-mode "
                                "imitator (imitator.mode = 'delay')")
        if (s.n_state, s.n_input, s.n_output) != (order * n_y, order * n_u, n_y):
            raise TrainingError(f"the imitator ({s.describe()}) is not of order {order} for "
                                f"{n_y} output(s) and {n_u} input(s)")
        self.imitator, self.order, self.n_y, self.n_u = imitator, int(order), int(n_y), int(n_u)

    def forward(self, window: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        n_y, n_u = self.order * self.n_y, self.n_u
        ys, us = window[:, :n_y], window[:, n_y:]
        past = torch.cat([u, us[:, :us.shape[1] - n_u]], dim=1)  # u[k] .. u[k-n+1]
        y_next = self.imitator(ys, past)
        return torch.cat([y_next, ys[:, :n_y - self.n_y], u, us[:, :us.shape[1] - n_u]], dim=1)


class LinearAtRest(nn.Module):
    """A delay-mode imitator with ``skip`` whose network adds no slope at rest: ``forward(s, u) =
    imitator(s, u) - (J_s s + J_u u) exp(-|f|^2 / (2 radius^2))``, J the network's Jacobian at
    rest (zero history, zero inputs; the skip's linear fit excluded), f the imitator's features
    at (s, u) in units of their spread, without the shift. At rest the prediction's slope is the
    linear fit of the runs without limits (the linearized plant's to 1e-6 on the HydraulicDrive),
    within about ``radius`` spreads the network's share of it fades in; elsewhere it is the
    imitator. Why: a ReLU network's slope at rest is some 1e-4 of the linear fit's, which a
    near bang-bang controller's loop gain (1e3 per rad on the window) turns into an unstable
    origin in the imitator where the plant's is stable; the controller then learns to keep its
    gain low. ``structure`` is the imitator's."""

    def __init__(self, imitator: nn.Module, radius: float):
        super().__init__()
        s = imitator.structure
        if not s.skip or s.mode != "delay":
            raise TrainingError("LinearAtRest needs a delay-mode imitator with skip")
        self.imitator, self.structure, self.radius = imitator, s, float(radius)
        dtype = imitator.state_scale.dtype
        zs = torch.zeros(1, s.n_state, dtype=dtype, requires_grad=True)
        zu = torch.zeros(1, s.n_input, dtype=dtype, requires_grad=True)
        rows = []
        for j in range(s.n_output):
            share = imitator(zs, zu) - imitator.base(zs, zu)
            rows.append(torch.cat(torch.autograd.grad(share[0, j], (zs, zu)), dim=1)[0])
        self.register_buffer("slope", torch.stack(rows).detach())  # (n_y, n_state + n_input)

    def forward(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        im = self.imitator
        f = torch.cat([im.state_features(state) / im.state_scale, input / im.input_scale], dim=-1)
        fade = torch.exp(-0.5 * (f ** 2).sum(-1, keepdim=True) / self.radius ** 2)
        return im(state, input) - (torch.cat([state, input], dim=-1) @ self.slope.T) * fade


def window_plant(plant: PlantConfig, outputs: Sequence[str], order: int) -> PlantConfig:
    """The plant as the controller's training sees it: its "states" the window's columns, its
    controlled output the newest sample of the first measured output, no limiter inside the
    window (the imitator has learnt them)."""
    columns = history_columns(outputs, plant.inputs, order)
    return dataclasses.replace(plant, states=columns, outputs=(columns[0],), limiters=(),
                               initial_parameters={})


def train_output_controller(imitator: nn.Module, plant: PlantConfig, config: ControllerConfig,
                            validation: ValidationConfig, *, outputs: Sequence[str], order: int,
                            windows: np.ndarray, holdout: np.ndarray, window_gain=None,
                            distill: np.ndarray | None = None, coordinates=None,
                            state_controller=None, observer=None,
                            out_dir: str | Path, seed: int = 0, meta: dict | None = None,
                            progress: bool = False):
    """Train an output-feedback controller by BPTT through the frozen delay-mode ``imitator``.

    ``windows`` (n_train, width) / ``holdout`` (n_holdout, width): windows that start plant runs
    (``cosim.output_feedback.draw_windows``); ``window_gain`` (n_u, width): the warm start's
    linear control on the window (the LQR with its window observer,
    ``cosim.output_feedback.window_gain``) when ``config.warm_start = "lqr"``. Everything else
    as ``train_controller`` (its horizon, loss, epochs, checkpoint and resume). ``distill``
    (m, width): windows met along closed-loop runs of the observer LQR
    (``cosim.output_feedback.trace_windows``); with them and ``warm_start = "lqr"`` the warm
    start fits u = clip(-window_gain w) on those windows, instead of the fit on the box of the
    start windows (whose past inputs are all the pre-roll's zeros, so the fit there never sees
    the gain's share of them); the input scales (and the loss's output scale) are the start
    windows' largest magnitudes, the past inputs' the actuator range. ``config.rest_radius`` > 0
    trains through ``LinearAtRest`` of the imitator. ``state_controller`` (a regulation
    ``Controller`` on the plant's states) with ``observer`` M (n_x, width,
    ``cosim.output_feedback.window_observer``): the training starts from that controller on the
    window's reconstruction x = M w (``compose_state_controller``) instead of the warm start,
    e.g. a full-state controller of a simulation model where the real plant measures less.
    ``coordinates`` T (width, width), invertible, its first row picking y[k]
    (``cosim.output_feedback.window_coordinates``): the training runs in z = T w, where the
    window's phi samples become the states they imply, each on its own scale (on the raw window a
    speed is a difference of two nearly equal inputs, which needs first-layer weights of 1e3 that
    Adam does not reach); the result is folded back into a controller on the window, the same
    function to rounding. The checkpoint's info names the mode ``"output"``, the window columns, the measured outputs and the order,
    which the export writes into the controller contract. Returns the ``ControllerResult``.
    """
    from cosim.training.controller import train_controller

    windows, holdout = np.asarray(windows, dtype=float), np.asarray(holdout, dtype=float)
    wplant = window_plant(plant, outputs, order)
    width = len(wplant.states)
    if windows.ndim != 2 or windows.shape[1] != width or holdout.shape[1:] != (width,):
        raise TrainingError(f"the windows must be (n, {width}) for the window "
                            f"{list(wplant.states)}, got {windows.shape} and {holdout.shape}")
    if config.mode != "regulation":
        raise TrainingError("output feedback trains a regulation controller (controller.mode)")
    both = np.vstack([windows, holdout])
    box = dataclasses.replace(config, initial_min=tuple(both.min(axis=0)),
                              initial_max=tuple(both.max(axis=0)), n_train=len(windows),
                              n_holdout=len(holdout), certificate_weight=0.0)
    if config.rest_radius > 0:
        imitator = LinearAtRest(imitator, config.rest_radius)
    step = WindowStep(imitator, order, len(outputs), len(plant.inputs))
    t = np.eye(width) if coordinates is None else np.asarray(coordinates, dtype=float)
    if t.shape != (width, width) or not np.allclose(t[0], np.eye(width)[0]):
        raise TrainingError(f"the coordinates must be ({width}, {width}) with y[k] first")
    t_inv = np.linalg.inv(t)
    if coordinates is not None:
        step = WindowCoordinates(step, t, t_inv)
        windows, holdout = windows @ t.T, holdout @ t.T
        distill = None if distill is None else np.asarray(distill) @ t.T
        window_gain = None if window_gain is None else np.asarray(window_gain) @ t_inv
        both = np.vstack([windows, holdout])
        box = dataclasses.replace(box, initial_min=tuple(both.min(axis=0)),
                                  initial_max=tuple(both.max(axis=0)))
    initial = None
    if state_controller is not None:
        scale = _start_scale(both, plant, order, len(outputs))
        initial = compose_state_controller(state_controller, np.asarray(observer) @ t_inv, scale)
        initial.info = {"warm_start_error": None}
    elif distill is not None and config.warm_start == "lqr":
        initial = distill_controller(wplant, box, window_gain, distill, seed=seed,
                                     dtype=next(imitator.parameters()).dtype,
                                     scale=_start_scale(both, plant, order, len(outputs)))
    result = train_controller(step, wplant, box, validation, lqr_gain=window_gain,
                              initial=initial, out_dir=out_dir, seed=seed, meta=meta,
                              progress=progress, starts=(windows, holdout))
    if initial is not None:
        result.warm_start_error = initial.info["warm_start_error"]
    info = {**result.model.info, "mode": "output", "history": list(wplant.states),
            "states": [], "outputs": list(outputs), "order": int(order)}
    ckpt = read_checkpoint(result.path, "cosim.controller/1", "controller")
    if coordinates is not None:
        result.model = fold_coordinates(result.model, t, np.abs(windows @ t_inv.T).max(axis=0))
        ckpt["spec"], ckpt["state_dict"] = result.model.spec(), result.model.state_dict()
    result.model.info = info
    ckpt["info"] = info
    save_checkpoint(ckpt, result.path)
    return result


def _start_scale(starts: np.ndarray, plant: PlantConfig, order: int, n_y: int) -> np.ndarray:
    """The controller's input scales: the start windows' largest magnitudes, as a full-state
    controller's are its start box (the LQR's runs swing phi to 17 rad on the HydraulicDrive,
    which would scale the angle that decides the settling down to a sixth), the past inputs'
    the actuator range."""
    scale = np.abs(starts).max(axis=0)
    scale[order * n_y:] = np.tile(np.maximum(np.abs(plant.input_min), np.abs(plant.input_max)),
                                  order)
    return np.where(scale > 0, scale, 1.0)


def compose_state_controller(controller, m: np.ndarray, scale: np.ndarray):
    """The controller on the window (or on coordinates z of it) equal to the state controller
    ``controller`` on the reconstruction x = ``m`` w (``m`` (n_x, width)): its first layer
    composed with m, the input scales ``scale`` (width,); the rest of the network as it is."""
    from cosim.training.controller import Controller

    spec = controller.spec()
    dtype = getattr(torch, spec.pop("dtype"))
    m = torch.as_tensor(np.asarray(m, dtype=float), dtype=dtype)
    spec.update(n_x=m.shape[1], state_scale=np.asarray(scale, dtype=float).tolist())
    composed = Controller(dtype=dtype, **spec)
    first = [i for i, layer in enumerate(composed.net) if isinstance(layer, nn.Linear)][0]
    weight = controller.net[first].weight.detach()  # on x / state_scale
    composed.load_state_dict({k: v for k, v in controller.state_dict().items()
                              if k not in ("state_scale", f"net.{first}.weight")}, strict=False)
    with torch.no_grad():
        composed.net[first].weight.copy_((weight / controller.state_scale) @ m
                                         * composed.state_scale)
    return composed


def train_reconstructed_start(recording, m: np.ndarray, order: int, plant: PlantConfig,
                              imitator_config, config: ControllerConfig,
                              validation: ValidationConfig, *, lqr_gain, out_dir: str | Path,
                              test_fraction: float, model=None, seed: int = 0,
                              meta: dict | None = None, progress: bool = False):
    """A full-state controller from output-feedback data alone (``controller.start =
    "reconstruction"``): the recorded runs' states reconstructed from their windows
    (``cosim.output_feedback.reconstruct_recording``: x = ``m`` w, or with ``model`` (a, b, c),
    the continuous linear model, its Kalman filter on the limited model started from m w; the
    limited states clipped to their limiters' bounds), a state-mode imitator fitted
    on (x[k], u[k]) -> x[k+1] of them (``imitator_config``'s hidden layers, epochs and optimizer,
    ``n_x`` linear coordinates, no search) into ``out_dir/imitator``, and a regulation controller
    trained through it as a full-state scenario's (``train_controller``: ``config`` with
    ``start_epochs`` and ``start_learning_rate``, the LQR warm start ``lqr_gain`` (n_u, n_x), the
    start box ``config.initial_min/max`` on the FMU's states, which ``plant.states`` name) into
    ``out_dir/controller``. Why: through the delay imitator from the LQR's distilled start the
    training ends in a slower local minimum (1.34 s on the HydraulicDrive's test case against
    about 1.0 s from this start). Returns the ``Controller``, to compose with ``m``."""
    from cosim.recording import make_pairs
    from cosim.training.controller import train_controller
    from cosim.training.imitator import train_imitator
    from cosim.output_feedback import reconstruct_recording

    data = reconstruct_recording(recording, m, order, plant.states, plant.limiters, model=model,
                                 ts=plant.ts)
    pairs = make_pairs(data, mode="state", test_fraction=test_fraction, seed=seed)
    n_x, n_sat = len(plant.states), len(plant.limiters)
    icfg = dataclasses.replace(imitator_config, mode="state", search=False, linear=n_x,
                               difference=False, skip=False)
    imitator = train_imitator(pairs, icfg, n_sat=n_sat, n_lin=max(n_x - n_sat, 0),
                              out_dir=Path(out_dir) / "imitator", seed=seed, meta=meta,
                              progress=progress).model
    cfg = dataclasses.replace(config, epochs=config.start_epochs,
                              learning_rate=config.start_learning_rate, warm_start="lqr",
                              rest_radius=0.0)
    return train_controller(imitator, plant, cfg, validation, lqr_gain=lqr_gain,
                            out_dir=Path(out_dir) / "controller", seed=seed, meta=meta,
                            progress=progress).model


class WindowCoordinates(nn.Module):
    """``step`` in the coordinates z = T w: ``forward(z, u) = T step(T^-1 z, u)``."""

    def __init__(self, step: nn.Module, t: np.ndarray, t_inv: np.ndarray):
        super().__init__()
        self.step = step
        dtype = next(step.imitator.parameters()).dtype
        self.register_buffer("t", torch.as_tensor(t, dtype=dtype))
        self.register_buffer("t_inv", torch.as_tensor(t_inv, dtype=dtype))

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(z @ self.t_inv.T, u) @ self.t.T


def fold_coordinates(controller, t: np.ndarray, scale: np.ndarray):
    """The controller on the window w equal to ``controller`` on z = T w: T folded into its
    first layer, the window's input scales ``scale`` (width,) (zeros become 1)."""
    from cosim.training.controller import Controller

    spec = controller.spec()
    dtype = getattr(torch, spec.pop("dtype"))
    scale = np.where(np.asarray(scale, dtype=float) > 0, scale, 1.0)
    spec["state_scale"] = scale.tolist()
    folded = Controller(dtype=dtype, **spec)
    folded.load_state_dict({k: v for k, v in controller.state_dict().items()
                            if k != "state_scale"}, strict=False)
    first = [m for m in folded.net if isinstance(m, nn.Linear)][0]
    with torch.no_grad():
        tt = torch.as_tensor(t, dtype=dtype)
        w_z = first.weight / controller.state_scale  # on z itself
        first.weight.copy_(w_z @ tt * torch.as_tensor(scale, dtype=dtype))
    return folded


def distill_controller(wplant: PlantConfig, config: ControllerConfig, gain, windows: np.ndarray,
                       *, seed: int = 0, steps: int = 3000, batch: int = 256, lr: float = 3e-3,
                       dtype: torch.dtype = torch.float64, scale=None):
    """A fresh controller on the window fitted to u = clip(-gain w) on ``windows`` (m, width),
    its input scales ``scale`` (width,) or else the windows' ranges; ``info["warm_start_error"]``
    the RMS error over all of them divided by the actuator range."""
    from cosim.training.controller import build_controller

    w = torch.as_tensor(np.asarray(windows, dtype=float), dtype=dtype)
    with torch.random.fork_rng(devices=[]):  # the fresh weights from the seed, not the global stream
        torch.manual_seed(int(seed))
        controller = build_controller(wplant, config, w.min(0).values.numpy(),
                                      w.max(0).values.numpy(), dtype=dtype)
    if scale is not None:
        controller.state_scale.copy_(torch.as_tensor(np.asarray(scale, dtype=float), dtype=dtype))
    k = torch.as_tensor(np.atleast_2d(np.asarray(gain, dtype=float)), dtype=dtype)
    target = torch.clamp(-(w @ k.T), controller.u_min, controller.u_max)
    span = controller.u_max - controller.u_min
    g = torch.Generator().manual_seed(int(seed) + 0x0D15)
    opt = torch.optim.Adam(controller.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=0.05 * lr)
    for _ in range(steps):
        idx = torch.randint(len(w), (min(batch, len(w)),), generator=g)
        loss = (((controller(w[idx]) - target[idx]) / span) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        err = float(torch.sqrt((((controller(w) - target) / span) ** 2).mean()))
    controller.info = {"warm_start_error": err}
    return controller


def search_order(recording, config, *, orders: Sequence[int], n_sat: int, out_dir: str | Path,
                 test_fraction: float, target: float, seed: int = 0, meta: dict | None = None,
                 progress: bool = False) -> dict:
    """The smallest order n in ``orders`` that meets ``target`` (paper: the order of the object
    sets the number of delays). ``config.search_criterion`` says what must meet it:
    ``"free_run"``, the worst free-run NRMSE of the order's delay-mode imitator on the held-out
    runs; ``"linear_free_run"``, the worst free-run error of its linear part on the held-out runs
    that reach no limiter, in units of each run's range (``cosim.linear_order``; ``linear_free_run``
    in the table, None under the other criterion), which needs no network: only the order chosen
    is trained. An order trained trains ``config`` (its ``hidden`` or eq. 7 with ``n_sat``
    limited and ``n - n_sat`` free coordinates) into ``out_dir/order-<n>``, then with ``config.free_run_steps`` > 0 fine-tunes it on its free runs
    (``cosim.training.free_run.fine_tune_free_run``, the training runs). Returns ``{"order",
    "met", "table": [{"order", "linear_free_run", "structure", "test_loss", "free_run", "meets",
    "train_time_s"}], "result"}`` (``structure`` .. ``train_time_s`` None for an order not
    trained; ``result`` the chosen ``ImitatorResult``; when none meets the target, the largest
    order tried, the object's order of the paper's rule, which the window observer and the
    training coordinates need to hold the state)."""
    from cosim.linear_order import linear_order_error
    from cosim.recording import make_pairs

    linear = config.search_criterion == "linear_free_run"
    table = []
    for n in orders:
        pairs = make_pairs(recording, mode="delay", n_delay=int(n), test_fraction=test_fraction,
                           seed=seed)
        line = linear_order_error(recording, pairs.train_runs, pairs.test_runs, int(n),
                                  difference=config.difference)["worst"] if linear else None
        row = {"order": int(n), "linear_free_run": line, "structure": None, "test_loss": None,
               "free_run": None, "meets": linear and line <= target, "train_time_s": None}
        table.append(row)
        last = n == orders[-1]
        if linear and not (row["meets"] or last):
            continue
        res = _order_imitator(recording, config, pairs, int(n), n_sat, out_dir, seed, meta,
                              progress)
        row.update(structure=res["structure"], test_loss=res["test_loss"],
                   free_run=res["free_run"], train_time_s=res["train_time_s"])
        if not linear:
            row["meets"] = bool(res["free_run"] <= target)
        if row["meets"] or last:
            return {"order": int(n), "met": row["meets"], "table": table, "result": res["result"]}
    raise TrainingError("the order search needs at least one order")


def _order_imitator(recording, config, pairs, n: int, n_sat: int, out_dir, seed, meta,
                    progress) -> dict:
    """The delay-mode imitator of order ``n`` (one-step fit, then the free-run fine-tuning) and
    its worst free-run NRMSE on the held-out runs."""
    from cosim.training.fidelity import evaluate_imitator
    from cosim.training.free_run import fine_tune_free_run
    from cosim.training.imitator import train_imitator

    cfg = dataclasses.replace(config, mode="delay", search=False)
    res = train_imitator(pairs, cfg, n_sat=min(n_sat, n), n_lin=max(n - n_sat, 0) or 1,
                         out_dir=Path(out_dir) / f"order-{n}", seed=seed, meta=meta,
                         progress=progress)
    if config.free_run_steps:
        res = fine_tune_free_run(res, recording, pairs.train_runs, steps=config.free_run_steps,
                                 iterations=config.free_run_iterations, seed=seed,
                                 whole_iterations=config.free_run_whole_iterations)
    error = evaluate_imitator(res.model, recording, pairs.test_runs)["worst_free_run"]
    return {"result": res, "structure": res.metrics["structure"],
            "test_loss": res.metrics["test_loss"], "free_run": error,
            "train_time_s": res.metrics["train_time_s"]}
