"""Neural controller trained by backpropagation through the frozen imitator (paper section 5, item 4).

The controller maps ``state`` (batch, n_x) (and, in tracking mode, ``reference`` (batch, n_y)) to
``u`` (batch, n_u) in physical units; the input normalization and the bound to the actuator limits
live inside the network, so its checkpoint and its ONNX graph are the whole controller.

Training rolls the closed loop controller -> imitator forward over the horizon from a batch of
initial states and backpropagates the loss through time; the imitator is frozen (no gradient
flows into its weights, it is never stepped). The checkpoint kept is the one with the lowest loss on
held-out initial states, drawn from the same ranges with another stream of the seed, never the test
case.
"""

from __future__ import annotations

import copy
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
from cosim.progress import progress_bar
from cosim.scenario import ControllerConfig, PlantConfig, ValidationConfig
from cosim.training.checkpoint import (controller_fingerprint, load_controller_network,
                                       read_training_state, save_checkpoint)
from cosim.training.initial_weights import fit_linear_gain, sample_initial_states
from cosim.training.rollout import (draw_spread, fuse_imitator, fused_rollout, limiter_bounds,
                                   linear_policy_losses, linear_policy_radii, linearize_imitator,
                                   local_spectral_radius, radius_excess, rollout, rollout_loss,
                                   spread_loss, stack_imitators)
from cosim.training.rollout_kernel import build_kernel

__all__ = ["Controller", "ControllerResult", "build_controller", "initial_ranges",
           "sample_initial_states", "fit_linear_gain", "build_optimizer", "train_controller",
           "load_controller"]

FORMAT = "cosim.controller/1"
FINAL_NAME = "controller.pt"
CHECKPOINT_NAME = "controller-checkpoint.pt"
# seconds of training between two checkpoints (an interruption writes one at once)
CHECKPOINT_INTERVAL_S = 30.0
_ACTIVATIONS = {"leaky_relu": lambda: nn.LeakyReLU(0.01), "relu": nn.ReLU, "tanh": nn.Tanh}


class Controller(nn.Module):
    """MLP controller with its normalization and actuator bound inside.

    ``forward(state, reference=None) -> u``: ``state`` (batch, n_x), ``reference`` (batch, n_ref)
    in tracking mode (n_ref > 0), ``u`` (batch, n_u), every value in physical units. The inputs are
    scaled by ``state_scale`` / ``reference_scale`` (buffers); the raw output ``z`` is bounded as
    ``u = c + h tanh(z)`` to [u_min, u_max]. With ``zero_at_origin`` the network's value at the
    origin (state 0, reference 0) is subtracted from z and each side of zero is scaled to its own
    limit, so u(0) = 0 exactly (the origin is an equilibrium of a plant with f(0, 0) = 0).
    """

    def __init__(self, n_x: int, n_u: int, *, u_min, u_max, state_scale, n_ref: int = 0,
                 reference_scale=None, hidden=(24, 8), activation: str = "leaky_relu",
                 zero_at_origin: bool = True, dtype: torch.dtype = torch.float64):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise TrainingError(f"activation must be one of {', '.join(_ACTIVATIONS)}, got {activation!r}")
        u_min = torch.as_tensor(u_min, dtype=dtype).reshape(n_u)
        u_max = torch.as_tensor(u_max, dtype=dtype).reshape(n_u)
        if torch.any(u_max <= u_min):
            raise TrainingError(f"actuator limits must satisfy input_min < input_max, got "
                                f"{u_min.tolist()} and {u_max.tolist()}")
        if zero_at_origin and (torch.any(u_min >= 0) or torch.any(u_max <= 0)):
            raise TrainingError("zero_at_origin needs input_min < 0 < input_max for every input")
        self.n_x, self.n_u, self.n_ref = int(n_x), int(n_u), int(n_ref)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.zero_at_origin = bool(zero_at_origin)
        self.register_buffer("u_min", u_min)
        self.register_buffer("u_max", u_max)
        self.register_buffer("state_scale", torch.as_tensor(state_scale, dtype=dtype).reshape(n_x))
        rs = torch.ones(self.n_ref, dtype=dtype) if reference_scale is None else \
            torch.as_tensor(reference_scale, dtype=dtype).reshape(self.n_ref)
        self.register_buffer("reference_scale", rs)
        layers: list[nn.Module] = []
        width = self.n_x + self.n_ref
        for h in self.hidden:
            layers += [nn.Linear(width, h, dtype=dtype), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, self.n_u, dtype=dtype))
        self.net = nn.Sequential(*layers)
        self.info: dict = {}

    def raw(self, state: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """The unbounded network output z (batch, n_u), before the origin shift."""
        z = state / self.state_scale
        if self.n_ref:
            if reference is None:
                raise TrainingError("a tracking controller needs the reference input")
            z = torch.cat([reference / self.reference_scale, z], dim=-1)
        return self.net(z)

    def forward(self, state: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        z = self.raw(state, reference)
        if self.zero_at_origin:
            origin = torch.zeros(1, self.n_x + self.n_ref, dtype=z.dtype, device=z.device)
            z = z - self.net(origin)
            side = torch.where(z >= 0, self.u_max, -self.u_min)
            return side * torch.tanh(z)
        center = 0.5 * (self.u_max + self.u_min)
        half = 0.5 * (self.u_max - self.u_min)
        return center + half * torch.tanh(z)

    def spec(self) -> dict:
        """Constructor arguments (JSON-ready) that rebuild this network's shape."""
        return {
            "n_x": self.n_x, "n_u": self.n_u, "n_ref": self.n_ref, "hidden": list(self.hidden),
            "activation": self.activation, "zero_at_origin": self.zero_at_origin,
            "u_min": self.u_min.tolist(), "u_max": self.u_max.tolist(),
            "state_scale": self.state_scale.tolist(), "reference_scale": self.reference_scale.tolist(),
            "dtype": str(self.u_min.dtype).replace("torch.", ""),
        }

    def input_ranges(self, factor: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
        """(low, high) per ONNX input for the exporter's parity check: +-``factor`` times the
        input scales, wide enough to cover whole closed-loop trajectories."""
        ranges = [(-factor * self.state_scale.numpy(), factor * self.state_scale.numpy())]
        if self.n_ref:
            ranges.append((-self.reference_scale.numpy(), self.reference_scale.numpy()))
        return ranges


@dataclass
class ControllerResult:
    """A trained controller: the model (best held-out epoch), its checkpoint, the per-epoch history
    (``epoch``, ``train_loss``, ``holdout_loss``, ``lr``, ``time_s``), the best epoch and loss, the
    warm-start fit error and the wall-clock training time (s)."""

    model: Controller
    path: Path
    history: list[dict] = field(default_factory=list)
    best_epoch: int = -1
    best_holdout_loss: float = math.inf
    warm_start_error: float | None = None
    train_time_s: float = 0.0


def initial_ranges(plant: PlantConfig, config: ControllerConfig,
                   validation: ValidationConfig) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) (n_x each) of the training initial states: the controller's ranges, else the
    validation's random ranges."""
    lo, hi = config.initial_min, config.initial_max
    key = "controller.initial_min"
    if not lo or not hi:
        lo, hi = validation.random_min, validation.random_max
        key = "validation.random_min"
    if not lo or not hi:
        raise TrainingError("no range for the initial states: give controller.initial_min/max or "
                            "validation.random_min/max")
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if lo.shape != (len(plant.states),) or np.any(hi < lo):
        raise TrainingError(f"{key}: need {len(plant.states)} values with min <= max")
    return lo, hi


def _state_scale(plant: PlantConfig, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    scale = np.maximum(np.abs(low), np.abs(high))
    for lim in plant.limiters:
        if lim.variable in plant.states:
            i = plant.states.index(lim.variable)
            scale[i] = max(scale[i], abs(lim.lower), abs(lim.upper))
    # a state that starts at zero and has no limiter still needs a finite scale
    return np.where(scale > 0, scale, 1.0)


def build_controller(plant: PlantConfig, config: ControllerConfig, low, high,
                     dtype: torch.dtype = torch.float64, reference_scale=None) -> Controller:
    """A fresh controller for ``plant``: scales from the initial-state box and the limiter bounds."""
    n_ref = len(plant.outputs) if config.mode == "tracking" else 0
    if n_ref and reference_scale is None:
        reference_scale = [max(abs(config.reference_min), abs(config.reference_max), 1e-12)] * n_ref
    return Controller(len(plant.states), len(plant.inputs), u_min=plant.input_min,
                      u_max=plant.input_max, state_scale=_state_scale(plant, low, high),
                      n_ref=n_ref, reference_scale=reference_scale, hidden=config.hidden,
                      activation=config.activation, zero_at_origin=config.zero_at_origin,
                      dtype=dtype)


def load_controller(path: str | Path) -> Controller:
    """Rebuild a controller from its checkpoint; ``model.info`` holds names, ts, config, meta.
    Raises ``TrainingError`` naming the file when it is missing, unreadable or not a
    controller's."""
    return load_controller_network(path, FORMAT, "controller", Controller)


def _imitator_dtype(imitator: nn.Module) -> torch.dtype:
    for p in imitator.parameters():
        return p.dtype
    for b in imitator.buffers():
        return b.dtype
    return torch.float64


def train_controller(
    imitator: nn.Module | Sequence[nn.Module],
    plant: PlantConfig,
    config: ControllerConfig,
    validation: ValidationConfig,
    *,
    lqr_gain=None,
    initial: Controller | None = None,
    out_dir: str | Path,
    seed: int = 0,
    meta: dict | None = None,
    progress: bool = True,
    resume: bool = True,
    callback: Callable[[int, float], None] | None = None,
    starts: tuple[np.ndarray, np.ndarray] | None = None,
) -> ControllerResult:
    """Train a controller by backpropagation through time through the frozen ``imitator``.

    ``imitator(state (batch, n_x), input (batch, n_u)) -> next_state (batch, n_x)`` in physical
    units, a step of ``plant.ts``; its parameters get ``requires_grad`` off and are never changed.
    A sequence of imitators (an ensemble, e.g. trained with different seeds) makes each training
    batch run through one member in turn and the held-out loss the mean over the members, so the
    controller cannot exploit one imitator's particular errors. An ``Imitator`` is rolled out by
    the fused step (``cosim.training.rollout.fused_rollout``), any other module as it is.
    Initial states (``config.n_train`` for training, ``config.n_holdout`` held out) are uniform in
    :func:`initial_ranges`; each epoch runs ``n_train / batch_size`` rollouts of ``horizon`` s,
    Adam with a cosine decay of the learning rate to a tenth and the gradient norm clipped to
    ``config.grad_clip``. With ``warm_start="lqr"`` the controller first fits u = clip(-K x) for
    ``lqr_gain`` K (n_u, n_x). ``initial``: continue training a copy of this controller instead
    (fine-tuning): its shape and scales replace those of ``config`` and no warm start is fitted.
    The epoch of lowest held-out loss is kept, saved to ``out_dir/controller.pt`` (atomic, with
    the config, names, seed, versions and ``meta``).
    The whole training state goes to ``out_dir/controller-checkpoint.pt`` every
    ``CHECKPOINT_INTERVAL_S`` seconds and when the training is interrupted (an exception, e.g.
    KeyboardInterrupt or one raised by ``callback``); with ``resume`` a training with the same
    inputs (config, seed, ranges, imitators, initial weights) continues from there and ends where
    an uninterrupted one would. ``callback(epoch, holdout_loss)`` is called after each epoch.
    ``starts``: (training, held-out) initial states (n, n_x) to use instead of draws from the
    ranges (an output-feedback controller starts from windows of real runs).
    """
    t_start = time.perf_counter()
    members, dtype = _frozen_members(imitator, plant, config)
    torch.manual_seed(seed)
    low, high = initial_ranges(plant, config, validation)
    controller = _starting_controller(plant, config, initial, low, high, dtype)
    data = _draw_training_states(config, controller, low, high, seed, dtype)
    if starts is not None:
        data.x_train, data.x_hold = (torch.as_tensor(np.asarray(a), dtype=dtype) for a in starts)
    out_dir = Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    key = controller_fingerprint(config, plant, seed, low, high,
                        members + ([] if initial is None else [controller]), lqr_gain,
                        starts)
    # the state of the very training that wrote it, else None; an unreadable file raises
    ckpt = read_training_state(ckpt_path, key, "controller", key="key") if resume else None
    if config.warm_start not in ("lqr", "none"):
        raise TrainingError(f"unknown warm_start {config.warm_start!r}; 'lqr' or 'none'")
    if config.warm_start == "lqr" and lqr_gain is None and initial is None:
        raise TrainingError("warm_start = 'lqr' needs the LQR gain (lqr_gain)")
    warm_err = None
    # A resumed training takes the weights the warm start led to from its checkpoint.
    if config.warm_start == "lqr" and ckpt is None and initial is None:
        warm_err = fit_linear_gain(controller, lqr_gain, low, high, generator=data.generator)
    run = _Training(controller, members, plant, config, data, lqr_gain)
    if ckpt is not None:
        start_epoch = run.restore(ckpt)
    else:
        run.begin(warm_err, t_start)
        start_epoch = 0
    _run_epochs(run, start_epoch, key, ckpt_path, t_start, progress, callback)
    return _finish_training(run, plant, config, low, high, seed, meta, out_dir, ckpt_path,
                            time.perf_counter() - t_start)


def _frozen_members(imitator, plant: PlantConfig, config: ControllerConfig
                    ) -> tuple[list[nn.Module], torch.dtype]:
    """The imitators of the ensemble, checked, in eval mode and without gradients, and their dtype."""
    if config.mode not in ("regulation", "tracking"):
        raise TrainingError(f"unknown controller mode {config.mode!r}")
    if plant.outputs[0] not in plant.states:
        raise TrainingError(f"the controlled output {plant.outputs[0]!r} must be one of the states "
                            f"{list(plant.states)}: the imitator predicts states")
    if config.mode == "tracking" and config.reference_max <= config.reference_min:
        raise TrainingError("tracking needs controller.reference_min < reference_max")
    members = list(imitator) if isinstance(imitator, (list, tuple)) else [imitator]
    if not members:
        raise TrainingError("train_controller needs at least one imitator")
    for m in members:
        mode = getattr(getattr(m, "structure", None), "mode", "state")
        if mode != "state":
            raise TrainingError(f"the controller trains through a state-mode imitator "
                                f"(x[k], u[k]) -> x[k+1]; this one is in {mode!r} mode")
        m.eval()
        m.requires_grad_(False)
    return members, _imitator_dtype(members[0])


def _starting_controller(plant: PlantConfig, config: ControllerConfig, initial: Controller | None,
                         low, high, dtype: torch.dtype) -> Controller:
    """A fresh controller, or a trainable copy of ``initial`` checked against plant and mode."""
    if initial is None:
        return build_controller(plant, config, low, high, dtype=dtype)
    n_ref = len(plant.outputs) if config.mode == "tracking" else 0
    if (initial.n_x, initial.n_u) != (len(plant.states), len(plant.inputs)) or initial.n_ref != n_ref:
        raise TrainingError(f"the initial controller ({initial.n_x} states, {initial.n_ref} "
                            f"references -> {initial.n_u} inputs) does not fit the plant and "
                            f"mode {config.mode!r}")
    controller = copy.deepcopy(initial).to(dtype)
    controller.requires_grad_(True)
    controller.train()
    return controller


@dataclass
class _States:
    """Training and held-out initial states (n, n_x) and references (n, n_ref) or None, and the
    training stream (batch order, spread draws) that a checkpoint carries on."""

    x_train: torch.Tensor
    x_hold: torch.Tensor
    r_train: torch.Tensor | None
    r_hold: torch.Tensor | None
    generator: torch.Generator


def _draw_training_states(config: ControllerConfig, controller: Controller, low, high, seed: int,
                          dtype: torch.dtype) -> _States:
    g_train = torch.Generator().manual_seed(seed)
    g_hold = torch.Generator().manual_seed(seed + 7_919)
    x_train = sample_initial_states(low, high, config.n_train, g_train, dtype)
    x_hold = sample_initial_states(low, high, config.n_holdout, g_hold, dtype)
    r_train = r_hold = None
    if controller.n_ref:
        def refs(n, g):
            return config.reference_min + (config.reference_max - config.reference_min) * \
                torch.rand(n, controller.n_ref, generator=g, dtype=dtype)
        r_train, r_hold = refs(config.n_train, g_train), refs(config.n_holdout, g_hold)
    return _States(x_train, x_hold, r_train, r_hold, g_train)


def build_optimizer(controller: nn.Module, config: ControllerConfig):
    """(batch size, batches per epoch, Adam, its scheduler) of a controller's training, shared by
    regulation and tracking: the learning rate follows a cosine from 1 to 0.1 of
    ``config.learning_rate`` over all of ``config.epochs``."""
    batch = max(1, min(config.batch_size, config.n_train))
    n_batches = max(1, config.n_train // batch)
    total = max(1, config.epochs * n_batches)
    opt = torch.optim.Adam(controller.parameters(), lr=config.learning_rate)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.1 + 0.45 * (1.0 + math.cos(math.pi * min(i, total) / total)))
    return batch, n_batches, opt, sched


def _optimizer_step(run, loss: torch.Tensor, epoch: int, what: str) -> float:
    """One step of ``run``'s optimizer and schedule on ``loss`` (gradient clipped at
    ``run.config.grad_clip`` when > 0); a non-finite loss is a TrainingError. Returns the loss.
    The regulation and the tracking trainers share it."""
    if not torch.isfinite(loss):
        raise TrainingError(f"{what} loss diverged at epoch {epoch} ({loss.item()}); "
                            "lower controller.learning_rate or shorten the horizon")
    run.opt.zero_grad()
    loss.backward()
    if run.config.grad_clip > 0:
        nn.utils.clip_grad_norm_(run.controller.parameters(), run.config.grad_clip)
    run.opt.step()
    run.sched.step()
    return loss.item()


class _Training:
    """One controller training: the loss, the rollouts (compiled with their gradient where the
    kernel applies, else fused, robust ones stacked, where the imitator allows), Adam
    with its schedule, the running best and the history."""

    def __init__(self, controller: Controller, members: list[nn.Module], plant: PlantConfig,
                 config: ControllerConfig, data: _States, lqr_gain=None):
        self.controller, self.members, self.config, self.data = controller, members, config, data
        dtype = controller.u_min.dtype
        self.steps = max(1, int(round(config.horizon / plant.ts)))
        out_idx = plant.states.index(plant.outputs[0])
        y_scale = float(controller.state_scale[out_idx])
        if controller.n_ref:
            y_scale = float(max(abs(config.reference_min), abs(config.reference_max), y_scale))
        self.loss_kw = dict(output_index=out_idx, y_scale=y_scale, state_scale=controller.state_scale,
                            u_scale=torch.maximum(controller.u_max.abs(), controller.u_min.abs()),
                            ts=plant.ts, loss=config.loss, effort_weight=config.effort_weight,
                            terminal_weight=config.terminal_weight, soft_band=config.soft_band,
                            soft_band_relative=config.soft_band_relative,
                            overshoot_weight=config.overshoot_weight)
        self.batch, self.n_batches, self.opt, self.sched = build_optimizer(controller, config)
        lower, upper = limiter_bounds(plant, dtype) if config.clamp_limiters else (None, None)
        self.clamp = dict(lower=lower, upper=upper)
        self.fused = [fuse_imitator(m) for m in members]
        # robust: every batch through every member (one batched rollout where they stack), the
        # loss taken over the spread; else the members take the batches in turn
        self.robust = bool(config.robust) and len(members) > 1
        self.kernel = build_kernel(controller, self.fused, self.loss_kw, lower, upper, self.steps)
        self.stacked = stack_imitators(self.fused) if self.robust and self.kernel is None else None
        self.quantile = config.robust_quantile if config.robust_loss == "quantile" else None
        self.anchor = None  # the LQR's losses per member: (training (K, n_train), held-out)
        if self.robust and config.robust_lqr_weight > 0 and lqr_gain is not None:
            kw = dict(u_min=controller.u_min, u_max=controller.u_max, **self.clamp, **self.loss_kw)
            self.anchor = tuple(linear_policy_losses(lqr_gain, members, x, self.steps, **kw)
                                for x in (data.x_train, data.x_hold))
        self.local = []
        if config.local_radius > 0 and not controller.n_ref:
            self.local = [linearize_imitator(m, controller.n_x, controller.n_u, dtype) for m in members]
        self.radius_anchor = []
        if self.robust and config.robust_radius_weight > 0 and lqr_gain is not None:
            self.radius_anchor = linear_policy_radii(lqr_gain, members, controller.n_x, controller.n_u, dtype)
        self.region = []
        if config.certificate_weight > 0 and not controller.n_ref:
            from cosim.training.certified_region import certified_radius_penalty

            self._certified_radius_penalty = certified_radius_penalty
            self.region = [(m, *linearize_imitator(m, controller.n_x, controller.n_u, dtype))
                           for m in members]
        self.best_loss, self.best_epoch, self.best_state = math.inf, -1, None
        self.history: list[dict] = []
        self.warm_err: float | None = None

    def rollout(self, member: int, x0, reference, spread=None):
        fused = self.fused[member]
        if fused is not None:
            return fused_rollout(self.controller, fused, x0, self.steps, reference, spread=spread,
                                 **self.clamp)
        return rollout(self.controller, self.members[member], x0, self.steps, reference,
                       spread=spread, **self.clamp)

    def member_losses(self, x0, reference, spread=None, anchor=None) -> torch.Tensor:
        """(K,) the loss of the batch through each member; with ``anchor`` (K, batch: the LQR's
        own losses) plus ``robust_lqr_weight`` times the mean excess of each rollout over it."""
        if self.kernel is not None:
            losses = torch.stack([self.kernel.losses(i, x0, spread) for i in range(len(self.members))])
        else:
            if self.stacked is None:
                runs = [self.rollout(i, x0, reference, spread) for i in range(len(self.members))]
            else:
                runs = zip(*fused_rollout(self.controller, self.stacked, x0.expand(
                    len(self.members), -1, -1), self.steps, reference, spread=spread, **self.clamp))
            losses = torch.stack([rollout_loss(x, u, reference=reference, reduce=False,
                                               **self.loss_kw) for x, u in runs])
        if anchor is not None:
            losses = losses + self.config.robust_lqr_weight * torch.relu(losses - anchor)
        return losses.mean(1)

    def stability_penalty(self) -> torch.Tensor:
        """Hinge on the origin's local spectral radius in the imitator loop (worst member): a
        controller that is near bang-bang far away can still leave the origin unstable, which
        the loss barely sees (a limit cycle of a few mrad) but the settling bands do."""
        rho = torch.stack([local_spectral_radius(self.controller, a, b) for a, b in self.local]).max()
        return torch.relu(rho - self.config.local_radius)

    def region_penalty(self) -> torch.Tensor:
        """The optional term that enlarges the certified set (worst member)."""
        return self.config.certificate_weight * torch.stack(
            [self._certified_radius_penalty(self.controller, m, a, b) for m, a, b in self.region]).max()

    def holdout_loss(self) -> float:
        d = self.data
        with torch.no_grad():
            losses = self.member_losses(d.x_hold, d.r_hold, anchor=self.anchor and self.anchor[1])
        return float(spread_loss(losses, self.quantile if self.robust else None)
                     + self.penalties().detach())

    def penalties(self) -> torch.Tensor:
        """The sum of the configured penalties on the controller itself (0 without any)."""
        total = torch.zeros((), dtype=self.controller.u_min.dtype)
        if self.local:
            total = total + self.stability_penalty()
        if self.region:
            total = total + self.region_penalty()
        if self.radius_anchor:
            total = total + self.config.robust_radius_weight * radius_excess(self.controller,
                                                                             self.radius_anchor)
        return total

    def train_epoch(self, epoch: int) -> float:
        """One pass over the training states in batches; the mean batch loss."""
        d, c, cfg = self.data, self.controller, self.config
        perm = torch.randperm(cfg.n_train, generator=d.generator)
        running = 0.0
        for b in range(self.n_batches):
            idx = perm[b * self.batch:(b + 1) * self.batch]
            r = d.r_train[idx] if d.r_train is not None else None
            spread = draw_spread(len(idx), c.n_x, cfg.model_spread, d.generator, c.u_min.dtype)
            if self.robust:
                anchor = self.anchor[0][:, idx] if self.anchor else None
                loss = spread_loss(self.member_losses(d.x_train[idx], r, spread, anchor), self.quantile)
            else:
                member = (epoch * self.n_batches + b) % len(self.members)
                x0 = d.x_train[idx]
                loss = self.kernel.losses(member, x0, spread).mean() if self.kernel else \
                    rollout_loss(*self.rollout(member, x0, r, spread), reference=r, **self.loss_kw)
            loss = loss + self.penalties()
            running += _optimizer_step(self, loss, epoch, "controller")
        return running / self.n_batches

    def record(self, epoch: int, train_loss: float, holdout: float, elapsed: float) -> None:
        self.history.append({"epoch": epoch, "train_loss": train_loss, "holdout_loss": holdout,
                             "lr": self.opt.param_groups[0]["lr"], "time_s": elapsed})
        if holdout < self.best_loss:
            self.best_loss, self.best_epoch = holdout, epoch
            self.best_state = {k: v.clone() for k, v in self.controller.state_dict().items()}

    def begin(self, warm_err: float | None, t_start: float) -> None:
        """The start (epoch -1) as the first best, scored on the held-out states."""
        self.warm_err = warm_err
        holdout = self.holdout_loss()
        self.record(-1, math.nan, holdout, time.perf_counter() - t_start)

    def snapshot(self, key: str, epoch: int) -> dict:
        return {"key": key, "epoch": epoch, "controller": self.controller.state_dict(),
                "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                "generator": self.data.generator.get_state(), "best_loss": self.best_loss,
                "best_epoch": self.best_epoch, "best_state": self.best_state,
                "history": self.history, "warm_start_error": self.warm_err}

    def restore(self, ckpt: dict) -> int:
        """Continue from a checkpoint; returns the first epoch still to train."""
        self.controller.load_state_dict(ckpt["controller"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.data.generator.set_state(ckpt["generator"])
        self.best_loss, self.best_epoch = ckpt["best_loss"], ckpt["best_epoch"]
        self.best_state, self.history = ckpt["best_state"], ckpt["history"]
        self.warm_err = ckpt["warm_start_error"]
        return ckpt["epoch"] + 1


def _run_epochs(run: _Training, start_epoch: int, key: str, ckpt_path: Path, t_start: float,
                progress: bool, callback) -> None:
    """The epochs from ``start_epoch``, checkpointed every ``CHECKPOINT_INTERVAL_S`` seconds
    (writing one costs about as much as a rollout batch of the main scenario, so not every
    epoch) and, when an exception ends the training, at the last finished epoch."""
    epochs = run.config.epochs
    bar = progress_bar(range(start_epoch, epochs), desc="controller", progress=progress,
                       leave=False, initial=start_epoch, total=epochs)
    done, saved, last_save = start_epoch - 1, start_epoch - 1, time.perf_counter()
    try:
        for epoch in bar:
            train_loss = run.train_epoch(epoch)
            h_loss = run.holdout_loss()
            run.record(epoch, train_loss, h_loss, time.perf_counter() - t_start)
            done = epoch
            bar.set_postfix(train=f"{train_loss:.4g}", holdout=f"{h_loss:.4g}")
            if time.perf_counter() - last_save > CHECKPOINT_INTERVAL_S and epoch < epochs - 1:
                save_checkpoint(run.snapshot(key, epoch), ckpt_path)
                saved, last_save = epoch, time.perf_counter()
            if callback is not None:
                callback(epoch, h_loss)
    except BaseException:
        if done > saved:
            save_checkpoint(run.snapshot(key, done), ckpt_path)
        raise


def _finish_training(run: _Training, plant: PlantConfig, config: ControllerConfig, low, high,
                     seed: int, meta, out_dir: Path, ckpt_path: Path,
                     train_time: float) -> ControllerResult:
    """The best epoch's controller with its info, saved; the checkpoint removed."""
    controller = run.controller
    controller.load_state_dict(run.best_state)
    dtype = controller.u_min.dtype
    radii = None
    if not controller.n_ref:
        radii = [local_spectral_radius(controller, *linearize_imitator(
            m, controller.n_x, controller.n_u, dtype)).detach().item() for m in run.members]
    # plain JSON types only, so that load_controller can use torch.load(weights_only=True)
    controller.info = json.loads(json.dumps({
        "states": list(plant.states), "inputs": list(plant.inputs), "outputs": list(plant.outputs),
        "ts": plant.ts, "mode": config.mode, "config": dataclasses.asdict(config),
        "initial_min": low.tolist(), "initial_max": high.tolist(), "seed": seed,
        "best_epoch": run.best_epoch, "best_holdout_loss": run.best_loss,
        "warm_start_error": run.warm_err, "n_imitators": len(run.members), "local_radius": radii,
        "versions": collect_versions(),
        "meta": dict(meta or {}),
    }, default=str))
    path = out_dir / FINAL_NAME
    save_checkpoint({"format": FORMAT, "spec": controller.spec(), "state_dict": controller.state_dict(),
                     "info": controller.info,
                     "history": [{k: v for k, v in h.items() if k != "time_s"} for h in run.history]},
                    path)
    ckpt_path.unlink(missing_ok=True)
    return ControllerResult(model=controller, path=path, history=run.history,
                            best_epoch=run.best_epoch, best_holdout_loss=run.best_loss,
                            warm_start_error=run.warm_err, train_time_s=train_time)
