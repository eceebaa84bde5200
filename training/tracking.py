"""Tracking: a controller u = nn(x, r) that follows a setting signal r, trained through the frozen
imitator on reference profiles (the paper's u_i = nn_c(r_i, x_{i-1}); section 5).

The equilibrium moves with r. For a reference r (n_ref) it is the affine map x_r = M_x r,
u_r = M_u r solved on the plant's linear model (``cosim.tracking.tracking_equilibrium``; for the
HydraulicDrive phi = r, the others 0, u = 0). The network sees the deviation x - x_r and r, its
value at the deviation 0 is subtracted (so u = u_r exactly at every equilibrium) and it is bounded
per side to the actuator limits around u_r. The steady input the imitator itself needs for each r
is found by :func:`imitator_equilibria` and reported next to the linear model's.

Profiles (batch, steps + 1, n_ref), one reference per sample, u[k] from (x[k], r[k]) and the loss
on y[k+1] - r[k+1]: steps of several sizes and signs, step sequences, ramps and slow sines inside
[reference_min, reference_max]. The loss is the regulation's (``training.rollout``) with the error
counted in fractions of the step it belongs to (as the settling bands and the overshoot are): the
soft band b log(1 + |e| / b), the time weighting restarted at every jump of r, the hinge on the
spectral radius of the loop linearized at equilibria spread over the reference range. With the
error in absolute units instead, a first HydraulicDrive run overshot the +1 rad step by 12 % while
the +6 rad step stayed at 1 %.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from cosim.artifacts import collect_versions
from cosim.errors import TrainingError
from cosim.scenario import ControllerConfig, PlantConfig, ValidationConfig
from cosim.training.checkpoint import save_checkpoint
from cosim.training.controller import (Controller, _optimizer_step, _state_scale, build_optimizer,
                                       initial_ranges)
from cosim.training.rollout import error_total, limiter_bounds

__all__ = [
    "FORMAT",
    "TrackingController",
    "TrackingResult",
    "draw_reference_profiles",
    "rollout_tracking",
    "tracking_loss",
    "imitator_equilibria",
    "train_tracking_controller",
    "TrackingRun",
    "reference_step_range",
    "imitator_equilibrium_table",
    "save_tracking_controller",
    "load_tracking_controller",
    "load_any_controller",
]

FORMAT = "cosim.tracking_controller/1"
FINAL_NAME = "controller.pt"
# shares of the profile kinds in a training batch: step, two-step sequence, ramp, sine
_KINDS = (0.4, 0.25, 0.15, 0.2)


class TrackingController(Controller):
    """``forward(state (b, n_x), reference (b, n_ref)) -> u (b, n_u)``, physical units.

    ``x_gain`` (n_x, n_ref), ``u_gain`` (n_u, n_ref): the equilibrium x_r = x_gain r,
    u_r = u_gain r (clamped into the actuator range). The network's input is
    [r / reference_scale, (x - x_r) / state_scale]; u = u_r + h tanh(z - z(r, 0)) with h the
    room from u_r to the limit on each side, so u(x_r, r) = u_r and u_min <= u <= u_max.
    """

    def __init__(self, n_x: int, n_u: int, *, x_gain, u_gain, **kwargs):
        kwargs["zero_at_origin"] = False
        kwargs.setdefault("n_ref", np.asarray(x_gain).reshape(n_x, -1).shape[1])
        super().__init__(n_x, n_u, **kwargs)
        dtype = self.u_min.dtype
        self.register_buffer("x_gain", torch.as_tensor(x_gain, dtype=dtype).reshape(n_x, self.n_ref))
        self.register_buffer("u_gain", torch.as_tensor(u_gain, dtype=dtype).reshape(n_u, self.n_ref))

    def equilibrium(self, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_r (b, n_x), u_r (b, n_u)) for ``reference`` (b, n_ref)."""
        # a sum of broadcast products, not a MatMul: the C translation of the ONNX graph takes no
        # matrix product with a one-element operand (n_ref = 1)
        cols = [reference] if self.n_ref == 1 else [reference[:, j:j + 1] for j in range(self.n_ref)]
        x_r = sum(c * self.x_gain[:, j] for j, c in enumerate(cols))
        u_r = sum(c * self.u_gain[:, j] for j, c in enumerate(cols))
        return x_r, torch.minimum(torch.maximum(u_r, self.u_min), self.u_max)

    def forward(self, state: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        if reference is None:
            raise TrainingError("a tracking controller needs the reference input")
        x_r, u_r = self.equilibrium(reference)
        rn = reference / self.reference_scale
        e = (state - x_r) / self.state_scale
        z = self.net(torch.cat([rn, e], dim=-1)) - self.net(torch.cat([rn, torch.zeros_like(e)], -1))
        side = torch.where(z >= 0, self.u_max - u_r, u_r - self.u_min)
        return u_r + side * torch.tanh(z)

    def spec(self) -> dict:
        spec = super().spec()
        spec.pop("zero_at_origin")
        return {**spec, "x_gain": self.x_gain.tolist(), "u_gain": self.u_gain.tolist()}

    def input_ranges(self, factor: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
        """Parity-check ranges: references over +-reference_scale, states their equilibria's
        range plus +-``factor`` state scales."""
        rs = self.reference_scale.numpy()
        reach = np.abs(self.x_gain.numpy()) @ rs
        span = factor * self.state_scale.numpy() + reach
        return [(-span, span), (-rs, rs)]


@dataclass
class TrackingResult:
    """A trained tracking controller (best held-out epoch) with its history and timings."""

    model: TrackingController
    path: Path
    history: list[dict] = field(default_factory=list)
    best_epoch: int = -1
    best_holdout_loss: float = math.inf
    warm_start_error: float | None = None
    train_time_s: float = 0.0
    equilibria: dict = field(default_factory=dict)


def _reflect(v: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Fold values back into [lo, hi] (a step that would leave the range turns around)."""
    span = hi - lo
    w = torch.remainder(v - lo, 2 * span)
    return lo + torch.where(w > span, 2 * span - w, w)


def draw_reference_profiles(n: int, steps: int, ts: float, r_min: float, r_max: float, *,
                            step_min: float, step_max: float, generator: torch.Generator,
                            n_ref: int = 1, dtype: torch.dtype = torch.float64
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` reference profiles (n, steps + 1, n_ref) and their start levels (n, n_ref).

    Kinds in the shares ``_KINDS``: a step at t = 0 from the start level, a second step at a time
    uniform in [0.3, 0.7] of the horizon, a ramp to the new level over [0.2, 0.8] of the horizon,
    a sine of 0.05-0.5 Hz and amplitude up to step_max / 2 around the start level. Step sizes are
    uniform in [step_min, step_max] with a random sign; every value stays in [r_min, r_max]."""
    g = generator

    def u(*shape):
        return torch.rand(*shape, generator=g, dtype=dtype)

    t = torch.arange(steps + 1, dtype=dtype) * ts
    horizon = steps * ts
    r0 = r_min + (r_max - r_min) * u(n, n_ref)

    def step_size():
        sign = torch.where(u(n, n_ref) < 0.5, -1.0, 1.0).to(dtype)
        return sign * (step_min + (step_max - step_min) * u(n, n_ref))

    r1 = _reflect(r0 + step_size(), r_min, r_max)
    r2 = _reflect(r1 + step_size(), r_min, r_max)
    kind = torch.bucketize(u(n), torch.tensor(np.cumsum(_KINDS)[:-1], dtype=dtype))
    tt = t[None, :, None]
    steps_1 = r1[:, None, :].expand(n, steps + 1, n_ref)
    t2 = horizon * (0.3 + 0.4 * u(n, 1, 1))
    steps_2 = torch.where(tt >= t2, r2[:, None, :], r1[:, None, :])
    t_ramp = horizon * (0.2 + 0.6 * u(n, 1, 1))
    ramp = r0[:, None, :] + (r1 - r0)[:, None, :] * torch.clamp(tt / t_ramp, max=1.0)
    freq = 0.05 + 0.45 * u(n, 1, 1)
    # r0 + amp (sin(w t + phase) - sin(phase)) lies within r0 +- 2 amp
    amp = torch.minimum((0.5 + 0.5 * u(n, 1, n_ref)) * step_max / 2,
                        0.5 * torch.minimum(r0 - r_min, r_max - r0)[:, None, :])
    phase = 2 * math.pi * u(n, 1, 1)
    sine = r0[:, None, :] + amp * (torch.sin(2 * math.pi * freq * tt + phase) - torch.sin(phase))
    profiles = torch.stack([steps_1, steps_2, ramp, sine])[kind, torch.arange(n)]
    return profiles, r0


def rollout_tracking(controller: nn.Module, imitator: Callable, x0: torch.Tensor,
                     profile: torch.Tensor, *, lower: torch.Tensor | None = None,
                     upper: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed loop through the imitator along ``profile`` (b, steps + 1, n_ref): u[k] from
    (x[k], r[k]). Returns states (b, steps + 1, n_x) and controls (b, steps, n_u); predicted
    states clamped to the limiter bounds as in ``training.rollout.rollout``."""
    x = x0
    xs, us = [x0], []
    for k in range(profile.shape[1] - 1):
        u = controller(x, profile[:, k])
        x = imitator(x, u)
        if lower is not None:
            x = torch.maximum(torch.minimum(x, upper), lower)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


def _jumps(profile: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(index (b, steps + 1) of the last jump of r at or before each sample, ramp_like (b,)): the
    start counts as a jump; a ramp or sine (r moves at more than a fifth of the samples) has no
    jump but the start."""
    r = profile[..., 0]
    b, n1 = r.shape
    jump = torch.zeros(b, n1, dtype=torch.bool)
    jump[:, 0] = True
    jump[:, 1:] = (r[:, 1:] - r[:, :-1]).abs() > 1e-9 * (1.0 + r.abs().max())
    ramp_like = jump[:, 1:].sum(1) > 0.2 * (n1 - 1)
    jump[ramp_like, 1:] = False
    k = torch.arange(n1).expand(b, n1)
    return torch.cummax(torch.where(jump, k, torch.zeros_like(k)), dim=1).values, ramp_like


def _time_since_jump(profile: torch.Tensor, ts: float) -> torch.Tensor:
    """(b, steps) seconds since the last jump of r at or before each predicted sample k+1, plus
    one sample."""
    last, _ = _jumps(profile)
    k = torch.arange(profile.shape[1]).expand_as(last)
    return ((k - last)[:, 1:] + 1).to(profile.dtype) * ts


def _step_scale(profile: torch.Tensor, y0: torch.Tensor, floor: float) -> torch.Tensor:
    """(b, steps) the size of the step each predicted sample k+1 belongs to, at least ``floor``:
    the jump of r there (the first from the initial output ``y0`` (b,)); for a ramp or sine its
    largest distance from y0."""
    r = profile[..., 0]
    last, ramp_like = _jumps(profile)
    before = torch.cat([y0[:, None], r[:, :-1]], dim=1)
    size = (r - before).abs().gather(1, last)
    size = torch.where(ramp_like[:, None], (r - y0[:, None]).abs().amax(1, keepdim=True), size)
    return torch.clamp(size[:, 1:], min=floor)


def tracking_loss(xs: torch.Tensor, us: torch.Tensor, profile: torch.Tensor, x_ref: torch.Tensor,
                  *, output_index: int, y_scale: float, state_scale: torch.Tensor,
                  u_scale: torch.Tensor, ts: float, loss: str = "itae", effort_weight: float = 0.0,
                  terminal_weight: float = 0.0, soft_band: float = 0.0,
                  step_floor: float = 0.0) -> torch.Tensor:
    """Mean tracking loss of a batch (dimensionless; about 1 for an error of the step held).

    e[k] = (y[k+1] - r[k+1]) / s[k]: with ``step_floor`` > 0, s is the size of the step the
    sample belongs to (at least ``step_floor``, :func:`_step_scale`), so that the error counts
    in fractions of the step as the settling bands and the overshoot do and a small step's
    overshoot weighs as much as a large one's; else s = ``y_scale``. ``itae`` weights |e| by the
    time since the last jump of r (a ramp or sine: since the start), normalized per trajectory;
    ``iae`` plain; ``mse`` e^2. ``soft_band`` (units of y, a fraction soft_band / y_scale of the
    step with ``step_floor``) as in ``training.rollout.rollout_loss``. ``terminal_weight`` adds
    the mean |x - x_r| / state_scale over the last tenth (``x_ref`` (b, steps + 1, n_x))."""
    y = xs[:, 1:, output_index]
    if step_floor > 0:
        scale = _step_scale(profile, xs[:, 0, output_index].detach(), step_floor)
    else:
        scale = y_scale
    e = (y - profile[:, 1:, 0]) / scale
    a = e.abs()
    if soft_band > 0:
        band = soft_band / y_scale
        a = band * torch.log1p(a / band)
    total = error_total(e, a, us, loss=loss,
                        itae_weight=_time_since_jump(profile, ts) if loss == "itae" else None,
                        effort_weight=effort_weight, u_scale=u_scale)
    if terminal_weight:
        tail = max(1, e.shape[1] // 10)
        dev = (xs[:, -tail:] - x_ref[:, -tail:]).abs() / state_scale
        total = total + terminal_weight * dev.mean((1, 2))
    return total.mean()


def imitator_equilibria(imitator: Callable, n_x: int, n_u: int, output_index: int, references,
                        *, x_guess=None, u_guess=None, iterations: int = 30,
                        dtype: torch.dtype = torch.float64) -> dict:
    """Fixed points of the imitator with the controlled output at each reference: x = f(x, u),
    x[output_index] = r, by Gauss-Newton on the n_x equations in the n_x - 1 free states and the
    n_u inputs, started at ``x_guess``/``u_guess`` (n_r, n_x) / (n_r, n_u) (default 0 and r).

    Returns ``{"reference": [...], "x": [[...]], "u": [[...]], "residual": [...]}`` (lists)."""
    refs = torch.as_tensor(np.asarray(references, dtype=float), dtype=dtype).reshape(-1)
    free = [i for i in range(n_x) if i != output_index]
    out = {"reference": [], "x": [], "u": [], "residual": []}
    for j, r in enumerate(refs):
        x = torch.zeros(n_x, dtype=dtype) if x_guess is None else \
            torch.as_tensor(np.asarray(x_guess, dtype=float)[j], dtype=dtype).clone()
        x[output_index] = r
        u = torch.zeros(n_u, dtype=dtype) if u_guess is None else \
            torch.as_tensor(np.asarray(u_guess, dtype=float)[j], dtype=dtype).clone()
        v = torch.cat([x[free], u])

        def residual(v):
            xx = torch.cat([v[:output_index], r.reshape(1), v[output_index:n_x - 1]])
            return imitator(xx[None], v[None, n_x - 1:])[0] - xx

        for _ in range(iterations):
            f = residual(v)
            jac = torch.autograd.functional.jacobian(residual, v)
            step = torch.linalg.lstsq(jac, -f[:, None]).solution[:, 0]
            v = (v + step).detach()
            if float(step.detach().abs().max()) < 1e-12:
                break
        f = residual(v).detach()
        xx = torch.cat([v[:output_index], r.reshape(1), v[output_index:n_x - 1]])
        out["reference"].append(float(r))
        out["x"].append(xx.tolist())
        out["u"].append(v[n_x - 1:].tolist())
        out["residual"].append(float(f.abs().max()))
    return out


def _fit_tracking_lqr(controller: TrackingController, gain, x_dev_low, x_dev_high, r_min, r_max,
                      generator: torch.Generator, steps: int = 1500, batch: int = 256,
                      lr: float = 3e-3) -> float:
    """Warm start: fit u = clip(-K (x - x_r) + u_r) on deviations uniform in the box and
    references uniform in [r_min, r_max]. Returns the RMS error / actuator range."""
    dtype = controller.u_min.dtype
    k = torch.as_tensor(np.asarray(gain, dtype=float), dtype=dtype).reshape(controller.n_u,
                                                                             controller.n_x)
    lo = torch.as_tensor(x_dev_low, dtype=dtype)
    hi = torch.as_tensor(x_dev_high, dtype=dtype)
    span = controller.u_max - controller.u_min
    opt = torch.optim.Adam(controller.parameters(), lr=lr)
    err = math.nan
    for _ in range(steps):
        dev = lo + (hi - lo) * torch.rand(batch, controller.n_x, generator=generator, dtype=dtype)
        r = r_min + (r_max - r_min) * torch.rand(batch, controller.n_ref, generator=generator,
                                                 dtype=dtype)
        x_r, u_r = controller.equilibrium(r)
        target = torch.clamp(u_r - dev @ k.T, controller.u_min, controller.u_max)
        loss = (((controller(x_r + dev, r) - target) / span) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        err = math.sqrt(loss.item())
    return err


def _equilibrium_radius(controller: TrackingController, imitator: Callable, r: torch.Tensor
                        ) -> torch.Tensor:
    """Spectral radius of the imitator loop linearized at the equilibrium of reference ``r``
    (1, n_ref) (differentiable in the controller's weights)."""
    x_r, u_r = controller.equilibrium(r)
    ja, jb = torch.autograd.functional.jacobian(lambda x, u: imitator(x, u), (x_r, u_r))
    a = ja.reshape(controller.n_x, controller.n_x).detach()
    b = jb.reshape(controller.n_x, controller.n_u).detach()
    j = torch.autograd.functional.jacobian(lambda x: controller(x, r), x_r, create_graph=True)
    return torch.linalg.eigvals(a + b @ j.reshape(controller.n_u, controller.n_x)).abs().max()


def _training_set(n: int, steps: int, plant: PlantConfig, config: ControllerConfig, controller,
                  dev_low, dev_high, step_min, step_max, g: torch.Generator, dtype):
    """Profiles and initial states: at rest at the start level's equilibrium, or (a quarter) with
    a deviation uniform in the box of ``controller.initial_min/max``."""
    profiles, r0 = draw_reference_profiles(
        n, steps, plant.ts, config.reference_min, config.reference_max, step_min=step_min,
        step_max=step_max, generator=g, n_ref=controller.n_ref, dtype=dtype)
    x_r0, _ = controller.equilibrium(r0)
    lo, hi = torch.as_tensor(dev_low, dtype=dtype), torch.as_tensor(dev_high, dtype=dtype)
    dev = lo + (hi - lo) * torch.rand(n, controller.n_x, generator=g, dtype=dtype)
    at_rest = torch.rand(n, 1, generator=g, dtype=dtype) < 0.75
    return profiles, x_r0 + torch.where(at_rest, torch.zeros_like(dev), dev)


def train_tracking_controller(
    imitator: nn.Module | Sequence[nn.Module],
    plant: PlantConfig,
    config: ControllerConfig,
    validation: ValidationConfig,
    *,
    lqr_gain,
    x_gain,
    u_gain,
    out_dir: str | Path,
    seed: int = 0,
    meta: dict | None = None,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
) -> TrackingResult:
    """Train a tracking controller by backpropagation through time through the frozen imitator.

    ``x_gain`` (n_x, n_y) / ``u_gain`` (n_u, n_y): the equilibrium map (linear model). Training
    and held-out sets: ``config.n_train`` / ``n_holdout`` profiles of ``config.horizon`` s
    (:func:`draw_reference_profiles`, step sizes from ``validation.reference.step_min/max``, else
    a tenth of the span to the whole span), each from rest at its start level or (a quarter)
    with a deviation in ``controller.initial_min/max``. Warm start fitted to the tracking LQR
    u = clip(-K (x - x_r) + u_r) with ``lqr_gain`` K; Adam with cosine decay, gradient norm
    clipped, the epoch of lowest held-out loss kept and saved to ``out_dir/controller.pt``
    (format ``FORMAT``). The trainer does not resume from a partial run (it starts over)."""
    t_start = time.perf_counter()
    members = _tracking_members(imitator, plant, config)
    torch.manual_seed(seed)
    low, high = initial_ranges(plant, config, validation)
    controller = _new_tracking_controller(plant, config, low, high, x_gain, u_gain)
    step_min, step_max = reference_step_range(config, validation)
    steps = max(1, int(round(config.horizon / plant.ts)))
    g_train = torch.Generator().manual_seed(seed)
    g_hold = torch.Generator().manual_seed(seed + 7_919)
    sets = [_training_set(n, steps, plant, config, controller, low, high, step_min, step_max, g,
                          torch.float64)
            for n, g in ((config.n_train, g_train), (config.n_holdout, g_hold))]
    warm_err = _warm_start(controller, plant, config, lqr_gain, low, high, step_max, g_train)
    run = TrackingRun(controller, members, plant, config, step_min, *sets, g_train)
    run.train(progress, callback, t_start)
    equilibria, radii = imitator_equilibrium_table(run, x_gain, u_gain)
    train_time = time.perf_counter() - t_start
    controller.info = json.loads(json.dumps({
        "states": list(plant.states), "inputs": list(plant.inputs), "outputs": list(plant.outputs),
        "ts": plant.ts, "mode": "tracking", "config": dataclasses.asdict(config),
        "initial_min": list(map(float, low)), "initial_max": list(map(float, high)),
        "seed": seed, "best_epoch": run.best_epoch, "best_holdout_loss": run.best_loss,
        "warm_start_error": warm_err, "train_time_s": train_time, "n_imitators": len(members),
        "local_radius": radii, "step_min": step_min, "step_max": step_max,
        "equilibria": equilibria, "versions": collect_versions(), "meta": dict(meta or {}),
    }, default=str))
    return save_tracking_controller(controller, run, out_dir, warm_err, train_time, equilibria)


def save_tracking_controller(controller: TrackingController, run: TrackingRun, out_dir,
                             warm_err, train_time: float, equilibria: dict) -> TrackingResult:
    """The trained ``controller`` (its ``info`` set) and ``run``'s history as the checkpoint
    ``out_dir/controller.pt`` (``FORMAT``); the result the stage reports."""
    path = Path(out_dir) / FINAL_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint({"format": FORMAT, "spec": controller.spec(), "info": controller.info,
                     "state_dict": controller.state_dict(), "history": run.history}, path)
    return TrackingResult(model=controller, path=path, history=run.history,
                          best_epoch=run.best_epoch, best_holdout_loss=run.best_loss,
                          warm_start_error=warm_err, train_time_s=train_time,
                          equilibria=equilibria)


def _tracking_members(imitator, plant: PlantConfig, config: ControllerConfig) -> list[nn.Module]:
    """The imitators, checked against the tracking setup, frozen."""
    if config.mode != "tracking":
        raise TrainingError(f"train_tracking_controller needs controller.mode = 'tracking', got "
                            f"{config.mode!r}")
    if not config.reference_min < config.reference_max or plant.outputs[0] not in plant.states:
        raise TrainingError("tracking needs controller.reference_min < reference_max and the "
                            f"controlled output {plant.outputs[0]!r} among the states")
    members = list(imitator) if isinstance(imitator, (list, tuple)) else [imitator]
    for m in members:
        m.eval()
        m.requires_grad_(False)
    return members


def _new_tracking_controller(plant: PlantConfig, config: ControllerConfig, low, high, x_gain,
                             u_gain) -> TrackingController:
    n_ref = len(plant.outputs)
    r_abs = max(abs(config.reference_min), abs(config.reference_max))
    return TrackingController(
        len(plant.states), len(plant.inputs), x_gain=x_gain, u_gain=u_gain, n_ref=n_ref,
        u_min=plant.input_min, u_max=plant.input_max, state_scale=_state_scale(plant, low, high),
        reference_scale=[r_abs] * n_ref, hidden=config.hidden, activation=config.activation,
        dtype=torch.float64)


def reference_step_range(config: ControllerConfig, validation: ValidationConfig) -> tuple[float, float]:
    """(step_min, step_max) of the training profiles: the validation's, else a tenth of the
    reference span to the whole span."""
    span = config.reference_max - config.reference_min
    step_max = validation.reference.step_max or span
    return min(validation.reference.step_min or 0.1 * span, step_max), step_max


def _warm_start(controller: TrackingController, plant: PlantConfig, config: ControllerConfig,
                lqr_gain, low, high, step_max: float, g: torch.Generator) -> float | None:
    """The fit to the tracking LQR (``warm_start = "lqr"``), on deviations as large as the steps:
    the fit must cover the start of each step. Its error, or None without a warm start."""
    if config.warm_start != "lqr":
        return None
    out_idx = plant.states.index(plant.outputs[0])
    dev_lo, dev_hi = np.array(low, dtype=float), np.array(high, dtype=float)
    dev_lo[out_idx] = min(dev_lo[out_idx], -step_max)
    dev_hi[out_idx] = max(dev_hi[out_idx], step_max)
    return _fit_tracking_lqr(controller, lqr_gain, dev_lo, dev_hi, config.reference_min,
                             config.reference_max, g)


class TrackingRun:
    """One tracking training: the loss and its equilibrium-radius hinge, Adam with its schedule,
    the epochs, the running best and the history."""

    def __init__(self, controller: TrackingController, members, plant: PlantConfig,
                 config: ControllerConfig, step_min: float, train_set, hold_set,
                 generator: torch.Generator):
        self.controller, self.members, self.config = controller, members, config
        self.train_set, self.hold_set, self.generator = train_set, hold_set, generator
        self.out_idx = plant.states.index(plant.outputs[0])
        r_abs = max(abs(config.reference_min), abs(config.reference_max))
        self.loss_kw = dict(output_index=self.out_idx,
                            y_scale=float(max(r_abs, controller.state_scale[self.out_idx])),
                            state_scale=controller.state_scale,
                            u_scale=torch.maximum(controller.u_max.abs(), controller.u_min.abs()),
                            ts=plant.ts, loss=config.loss, effort_weight=config.effort_weight,
                            terminal_weight=config.terminal_weight, soft_band=config.soft_band,
                            step_floor=step_min)
        self.lower, self.upper = limiter_bounds(plant) if config.clamp_limiters else (None, None)
        self.hinge_refs = torch.linspace(config.reference_min, config.reference_max, 3,
                                         dtype=torch.float64)[:, None].expand(3, controller.n_ref)
        self.batch, self.n_batches, self.opt, self.sched = build_optimizer(controller, config)
        self.best_loss, self.best_epoch, self.best_state = math.inf, -1, None
        self.history: list[dict] = []

    def penalty(self) -> torch.Tensor:
        if self.config.local_radius <= 0:
            return torch.zeros((), dtype=torch.float64)
        rho = torch.stack([_equilibrium_radius(self.controller, m, r[None]) for m in self.members
                           for r in self.hinge_refs]).max()
        return torch.relu(rho - self.config.local_radius)

    def batch_loss(self, profiles, x0, member) -> torch.Tensor:
        xs, us = rollout_tracking(self.controller, member, x0, profiles, lower=self.lower,
                                  upper=self.upper)
        return tracking_loss(xs, us, profiles, profiles @ self.controller.x_gain.T, **self.loss_kw)

    def holdout_loss(self) -> float:
        with torch.no_grad():
            losses = [float(self.batch_loss(*self.hold_set, m)) for m in self.members]
        return sum(losses) / len(losses) + float(self.penalty().detach())

    def train_epoch(self, epoch: int) -> float:
        """One pass over the training profiles in batches; the mean batch loss."""
        cfg = self.config
        perm = torch.randperm(cfg.n_train, generator=self.generator)
        running = 0.0
        for b in range(self.n_batches):
            idx = perm[b * self.batch:(b + 1) * self.batch]
            member = self.members[(epoch * self.n_batches + b) % len(self.members)]
            loss = self.batch_loss(self.train_set[0][idx], self.train_set[1][idx], member) \
                + self.penalty()
            running += _optimizer_step(self, loss, epoch, "tracking")
        return running / self.n_batches

    def record(self, epoch: int, train_loss: float, lr: float, t_start: float) -> float:
        h_loss = self.holdout_loss()
        self.history.append({"epoch": epoch, "train_loss": train_loss, "holdout_loss": h_loss,
                             "lr": lr, "time_s": time.perf_counter() - t_start})
        if h_loss < self.best_loss:
            self.best_loss, self.best_epoch = h_loss, epoch
            self.best_state = {k: v.clone() for k, v in self.controller.state_dict().items()}
        return h_loss

    def train(self, progress: bool, callback, t_start: float) -> None:
        """The start (epoch -1), then every epoch; ends with the best epoch's weights."""
        from tqdm import tqdm

        self.record(-1, math.nan, self.config.learning_rate, t_start)
        for epoch in tqdm(range(self.config.epochs), desc="tracking controller",
                          disable=not progress, leave=False):
            train_loss = self.train_epoch(epoch)
            h_loss = self.record(epoch, train_loss, self.opt.param_groups[0]["lr"], t_start)
            if callback is not None:
                callback(epoch, h_loss)
        self.controller.load_state_dict(self.best_state)


def imitator_equilibrium_table(run: TrackingRun, x_gain, u_gain) -> tuple[dict, list[float]]:
    """The imitator's fixed points at five reference levels next to the linear model's, and the
    spectral radius of the trained loop at the hinge's equilibria."""
    cfg, c = run.config, run.controller
    n_x, n_u, n_ref = c.n_x, c.n_u, c.n_ref
    levels = np.linspace(cfg.reference_min, cfg.reference_max, 5)
    x_lin = levels[:, None] * np.asarray(x_gain, dtype=float).reshape(n_x, n_ref)[:, 0]
    u_lin = levels[:, None] * np.asarray(u_gain, dtype=float).reshape(n_u, n_ref)[:, 0]
    equilibria = imitator_equilibria(run.members[0], n_x, n_u, run.out_idx, levels, x_guess=x_lin,
                                     u_guess=u_lin)
    equilibria["u_linear"] = u_lin.tolist()
    radii = [float(_equilibrium_radius(c, m, r[None]).detach())
             for m in run.members for r in run.hinge_refs]
    return equilibria, radii


def load_tracking_controller(path: str | Path) -> TrackingController:
    """Rebuild a tracking controller from its checkpoint (``FORMAT``); ``TrainingError`` names
    the file when it is missing, unreadable or not a tracking controller's."""
    from cosim.training.checkpoint import load_controller_network

    return load_controller_network(path, FORMAT, "tracking controller", TrackingController)


def load_any_controller(path: str | Path):
    """The controller at ``path``, a tracking one (``FORMAT``) or a regulating one
    (``cosim.training.controller.load_controller``), told apart by the checkpoint's format;
    ``TrainingError`` names the file when it is neither."""
    from cosim.training.checkpoint import load_controller_network, read_checkpoint
    from cosim.training.controller import FORMAT as REGULATION_FORMAT
    from cosim.training.controller import Controller

    try:
        ckpt = read_checkpoint(path, FORMAT, "tracking controller")
    except TrainingError:
        return load_controller_network(path, REGULATION_FORMAT, "controller", Controller)
    return load_controller_network(path, FORMAT, "tracking controller", TrackingController,
                                   ckpt=ckpt)
