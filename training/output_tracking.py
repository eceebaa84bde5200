"""Tracking with output feedback: u = nn(history, r), the window of the last n measured outputs
and inputs (training/output_feedback.py) and the reference (training/tracking.py), trained by
backpropagation through time through the frozen delay-mode imitator (one window step is
``WindowStep``) on the reference profiles and with the tracking loss of state tracking.

The equilibrium of reference r is the window at rest there, w_r = W r
(``cosim.output_feedback.window_equilibrium``: y = r in every output sample, u = u_r in every
input sample, from the linear model's ``tracking_equilibrium``); the controller is the
``TrackingController`` with the window as its state and W as its equilibrium map, so that
u(w_r, r) = u_r exactly as the state tracking controller's. Its training starts are windows of
real runs: at rest at the profile's start level (W r0), or (a quarter) that plus a window of an
FMU run from a start state after its pre-roll (``cosim.output_feedback.draw_windows``), which is
again a window of a run for the linear model (superposition) and for a plant whose dynamics do
not depend on the output's level (the HydraulicDrive's angle, u_r = 0).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from cosim.artifacts import collect_versions
from cosim.errors import TrainingError
from cosim.scenario import ControllerConfig, PlantConfig, ValidationConfig
from cosim.training.output_feedback import LinearAtRest, WindowStep, WindowCoordinates, window_plant
from cosim.training.tracking import (TrackingController, TrackingResult, TrackingRun,
                                     draw_reference_profiles, imitator_equilibrium_table,
                                     reference_step_range, save_tracking_controller)

__all__ = ["train_output_tracking_controller", "fold_tracking_coordinates"]


def train_output_tracking_controller(
        imitator, plant: PlantConfig, config: ControllerConfig, validation: ValidationConfig, *,
        outputs: Sequence[str], order: int, windows: np.ndarray, holdout: np.ndarray,
        window_x_gain, u_gain, window_gain=None, distill: np.ndarray | None = None,
        coordinates=None, out_dir: str | Path, seed: int = 0, meta: dict | None = None,
        progress: bool = False) -> TrackingResult:
    """Train an output-feedback tracking controller through the frozen delay-mode ``imitator``.

    ``windows`` (n_train, width) / ``holdout`` (n_holdout, width): windows that start plant runs
    from rest at r = 0 (``draw_windows``), the deviations of a quarter of the training and
    held-out profiles (module docstring); ``window_x_gain`` W (width, n_y) and ``u_gain`` U
    (n_u, n_y): the equilibrium map on the window; ``window_gain`` (n_u, width): the observer
    LQR on the window (``cosim.output_feedback.window_gain``), which the warm start
    (``config.warm_start = "lqr"``) fits in tracking form u = clip(U r - gain (w - W r)) on the
    windows ``distill`` (else ``windows``) shifted to random equilibria. ``coordinates`` T and
    ``config.rest_radius`` as in ``train_output_controller``; the controller trained on z = T w
    is folded back into one on the window (``fold_tracking_coordinates``). The loss, profiles,
    hinge, epochs and the checkpoint (format ``FORMAT`` of training/tracking.py, info mode
    ``"output_tracking"`` with the window's columns, outputs and order) are state tracking's."""
    t_start = time.perf_counter()
    windows, holdout = np.asarray(windows, dtype=float), np.asarray(holdout, dtype=float)
    wplant = window_plant(plant, outputs, order)
    width, n_y, n_u = len(wplant.states), len(outputs), len(plant.inputs)
    if windows.ndim != 2 or windows.shape[1] != width or holdout.shape[1:] != (width,):
        raise TrainingError(f"the windows must be (n, {width}) for the window "
                            f"{list(wplant.states)}, got {windows.shape} and {holdout.shape}")
    if config.mode != "tracking" or not config.reference_min < config.reference_max:
        raise TrainingError("output-feedback tracking needs controller.mode = 'tracking' and "
                            "reference_min < reference_max")
    w_gain = np.asarray(window_x_gain, dtype=float).reshape(width, -1)
    if w_gain.shape[1] != n_y:
        raise TrainingError(f"the window's equilibrium map must be ({width}, {n_y}), got "
                            f"{w_gain.shape}")
    t = np.eye(width) if coordinates is None else np.asarray(coordinates, dtype=float)
    if t.shape != (width, width) or not np.allclose(t[0], np.eye(width)[0]):
        raise TrainingError(f"the coordinates must be ({width}, {width}) with y[k] first")
    t_inv = np.linalg.inv(t)
    if config.rest_radius > 0:
        imitator = LinearAtRest(imitator, config.rest_radius)
    imitator.eval()
    imitator.requires_grad_(False)
    step = WindowStep(imitator, order, n_y, n_u)
    if coordinates is not None:
        step = WindowCoordinates(step, t, t_inv)
    torch.manual_seed(seed)
    devs = [torch.as_tensor(w @ t.T) for w in (windows, holdout)]
    scale = _scale(torch.cat(devs).numpy(), plant, order, n_y)
    r_abs = max(abs(config.reference_min), abs(config.reference_max))
    controller = TrackingController(
        width, n_u, x_gain=t @ w_gain, u_gain=u_gain, n_ref=n_y, u_min=plant.input_min,
        u_max=plant.input_max, state_scale=scale, reference_scale=[r_abs] * n_y,
        hidden=config.hidden, activation=config.activation, dtype=torch.float64)
    cfg = dataclasses.replace(config, clamp_limiters=False)  # no limiter inside the window
    step_min, step_max = reference_step_range(cfg, validation)
    steps = max(1, int(round(cfg.horizon / plant.ts)))
    g_train = torch.Generator().manual_seed(seed)
    g_hold = torch.Generator().manual_seed(seed + 7_919)
    sets = [_starts(n, steps, plant.ts, cfg, controller, dev, step_min, step_max, g)
            for n, dev, g in ((cfg.n_train, devs[0], g_train), (cfg.n_holdout, devs[1], g_hold))]
    warm_err = None
    if cfg.warm_start == "lqr" and window_gain is not None:
        fit = windows if distill is None else np.asarray(distill, dtype=float)
        warm_err = _fit_window_lqr(controller, np.atleast_2d(window_gain) @ t_inv,
                                   torch.as_tensor(fit @ t.T), cfg, g_train)
    run = TrackingRun(controller, [step], wplant, cfg, step_min, *sets, g_train)
    run.train(progress, None, t_start)
    equilibria, radii = imitator_equilibrium_table(run, t @ w_gain, u_gain)
    # the imitator's fixed points as windows, not in the training coordinates
    equilibria["x"] = (np.asarray(equilibria["x"]) @ t_inv.T).tolist()
    if coordinates is not None:
        controller = fold_tracking_coordinates(
            controller, t, _scale(np.vstack([windows, holdout]), plant, order, n_y))
    train_time = time.perf_counter() - t_start
    controller.info = json.loads(json.dumps({
        "mode": "output_tracking", "history": list(wplant.states), "states": [],
        "inputs": list(plant.inputs), "outputs": list(outputs), "order": int(order),
        "ts": plant.ts, "config": dataclasses.asdict(config), "seed": seed,
        "best_epoch": run.best_epoch, "best_holdout_loss": run.best_loss,
        "warm_start_error": warm_err, "train_time_s": train_time, "n_imitators": 1,
        "local_radius": radii, "step_min": step_min, "step_max": step_max,
        "equilibria": equilibria, "versions": collect_versions(), "meta": dict(meta or {}),
    }, default=str))
    return save_tracking_controller(controller, run, out_dir, warm_err, train_time, equilibria)


def _scale(devs: np.ndarray, plant: PlantConfig, order: int, n_y: int) -> np.ndarray:
    """The controller's scales of the window's deviation from equilibrium: the start windows'
    largest magnitudes, the past inputs' the actuator range (as ``_start_scale`` of the output
    regulation)."""
    scale = np.abs(devs).max(axis=0)
    scale[order * n_y:] = np.tile(np.maximum(np.abs(plant.input_min), np.abs(plant.input_max)),
                                  order)
    return np.where(scale > 0, scale, 1.0)


def _starts(n: int, steps: int, ts: float, config: ControllerConfig, controller, devs, step_min,
            step_max, g: torch.Generator):
    """Profiles and their first windows: at rest at the start level's equilibrium, or (a
    quarter) that plus one of the start windows ``devs`` (m, width), drawn with replacement."""
    profiles, r0 = draw_reference_profiles(
        n, steps, ts, config.reference_min, config.reference_max, step_min=step_min,
        step_max=step_max, generator=g, n_ref=controller.n_ref, dtype=torch.float64)
    rest = r0 @ controller.x_gain.T  # unclamped: the window's u samples are U r0 as recorded
    dev = devs[torch.randint(len(devs), (n,), generator=g)].to(torch.float64)
    at_rest = torch.rand(n, 1, generator=g, dtype=torch.float64) < 0.75
    return profiles, rest + torch.where(at_rest, torch.zeros_like(dev), dev)


def _fit_window_lqr(controller: TrackingController, gain, devs: torch.Tensor,
                    config: ControllerConfig, g: torch.Generator, steps: int = 1500,
                    batch: int = 256, lr: float = 3e-3) -> float:
    """Warm start: fit u = clip(U r - gain (w - W r)) on the deviations ``devs`` (m, width) at
    references uniform in the range. Returns the RMS error / actuator range."""
    k = torch.as_tensor(np.asarray(gain, dtype=float), dtype=torch.float64)
    span = controller.u_max - controller.u_min
    opt = torch.optim.Adam(controller.parameters(), lr=lr)
    err = math.nan
    for _ in range(steps):
        dev = devs[torch.randint(len(devs), (batch,), generator=g)].to(torch.float64)
        r = config.reference_min + (config.reference_max - config.reference_min) * torch.rand(
            batch, controller.n_ref, generator=g, dtype=torch.float64)
        w_r, u_r = controller.equilibrium(r)
        target = torch.clamp(u_r - dev @ k.T, controller.u_min, controller.u_max)
        loss = (((controller(w_r + dev, r) - target) / span) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        err = math.sqrt(loss.item())
    return err


def fold_tracking_coordinates(controller: TrackingController, t: np.ndarray, scale: np.ndarray
                              ) -> TrackingController:
    """The tracking controller on the window w equal to ``controller`` on z = T w: its
    equilibrium map T^-1 W_z, T folded into the first layer's columns of the deviation
    (z - W_z r = T (w - W r)), the window's deviation scales ``scale`` (width,) (zeros become 1);
    the reference's columns and the rest of the network as they are."""
    spec = controller.spec()
    dtype = getattr(torch, spec.pop("dtype"))
    scale = np.where(np.asarray(scale, dtype=float) > 0, scale, 1.0)
    t_inv = np.linalg.inv(np.asarray(t, dtype=float))
    spec.update(state_scale=scale.tolist(),
                x_gain=(t_inv @ np.asarray(spec["x_gain"], dtype=float)).tolist())
    folded = TrackingController(dtype=dtype, **spec)
    folded.load_state_dict({k: v for k, v in controller.state_dict().items()
                            if k not in ("state_scale", "x_gain")}, strict=False)
    first = [m for m in folded.net if isinstance(m, torch.nn.Linear)][0]
    n_ref = controller.n_ref
    with torch.no_grad():
        tt = torch.as_tensor(t, dtype=dtype)
        on_z = first.weight[:, n_ref:] / controller.state_scale  # on the deviation of z itself
        first.weight[:, n_ref:] = on_z @ tt * torch.as_tensor(scale, dtype=dtype)
    return folded
