"""Closed-loop rollouts of a controller through the frozen imitator, their losses, and the local
stability of the loop at the origin (paper section 5, item 4).

Shapes: states (batch, steps+1, n_x), controls (batch, steps, n_u), physical units throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F

from cosim.errors import TrainingError
from cosim.scenario import PlantConfig

__all__ = [
    "rollout",
    "FusedImitator",
    "fuse_imitator",
    "fused_rollout",
    "stack_imitators",
    "spread_loss",
    "linear_policy_radii",
    "radius_excess",
    "limiter_bounds",
    "draw_spread",
    "rollout_loss",
    "error_total",
    "linearize_imitator",
    "local_spectral_radius",
]


def rollout(controller: torch.nn.Module, imitator: Callable, x0: torch.Tensor, steps: int,
            reference: torch.Tensor | None = None, *, lower: torch.Tensor | None = None,
            upper: torch.Tensor | None = None,
            spread: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed loop controller -> imitator: ``x0`` (batch, n_x) -> states (batch, steps+1, n_x)
    and controls (batch, steps, n_u).

    ``lower``/``upper`` (n_x, +-inf where a state has no limiter) clamp each predicted state to
    the plant's declared limiter bounds, so the imitator's small excursions beyond a bound do not
    feed back into states it never saw. ``spread`` (batch, n_x) scales each trajectory's predicted
    increment x[k+1] - x[k]: a model-uncertainty draw that makes the controller robust to the
    imitator's gain errors."""
    x = x0
    xs, us = [x0], []
    for _ in range(steps):
        u = controller(x, reference)
        x_next = imitator(x, u)
        if spread is not None:
            x_next = x + spread * (x_next - x)
        if lower is not None:
            x_next = torch.maximum(torch.minimum(x_next, upper), lower)
        x = x_next
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


@dataclass(frozen=True)
class FusedImitator:
    """A frozen state-mode ReLU imitator as plain tensors, every affine map before its first ReLU
    (the input normalization, the bias-free linear layer, the first hidden layer) folded into one:
    ``h = relu(x @ a_x + u @ a_u + c)``, then ``h = relu(h @ w + b)`` per further hidden layer and
    ``x_next = x + h @ w_out + b_out`` (the output scaling folded into the last layer; without
    ``residual`` the ``x +`` is left out). Shapes: ``a_x`` (n_x, H), ``a_u`` (n_u, H), ``c`` (H,)."""

    a_x: torch.Tensor
    a_u: torch.Tensor
    c: torch.Tensor
    hidden: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    w_out: torch.Tensor
    b_out: torch.Tensor
    residual: bool


def fuse_imitator(imitator) -> FusedImitator | None:
    """The fused form of ``imitator`` (a ``cosim.training.imitator.Imitator`` in state mode that
    predicts every state), None for anything else (the module path then runs it as it is)."""
    structure = getattr(imitator, "structure", None)
    if structure is None or structure.mode != "state" or structure.n_output != structure.n_state \
            or not hasattr(imitator, "layers"):
        return None
    with torch.no_grad():
        layers = imitator.layers()
        n_x = structure.n_state
        # affine maps compose: z = W1 (W0 ((v - shift) / scale)) + b1 = v @ A + c
        a = torch.diag(1.0 / torch.cat([imitator.state_scale, imitator.input_scale]))
        c = -torch.cat([imitator.state_shift, imitator.input_shift]) @ a
        first = 0
        if structure.linear:
            a, c = a @ layers[0].weight.T, c @ layers[0].weight.T
            first = 1
        a, c = a @ layers[first].weight.T, c @ layers[first].weight.T + layers[first].bias
        hidden = tuple((m.weight.T.clone(), m.bias.clone()) for m in layers[first + 1:-1])
        last = layers[-1]
        scale, shift = imitator.output_scale, imitator.output_shift
        w_out = (last.weight * scale[:, None]).T.contiguous()
        b_out = last.bias * scale + shift
    return FusedImitator(a_x=a[:n_x].contiguous(), a_u=a[n_x:].contiguous(), c=c, hidden=hidden,
                         w_out=w_out, b_out=b_out, residual=bool(structure.residual))


_ACTIVATION = {"leaky_relu": lambda z: F.leaky_relu(z, 0.01), "relu": torch.relu, "tanh": torch.tanh}


def fused_rollout(controller: torch.nn.Module, imitator: FusedImitator, x0: torch.Tensor,
                  steps: int, reference: torch.Tensor | None = None, *,
                  lower: torch.Tensor | None = None, upper: torch.Tensor | None = None,
                  spread: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``rollout`` with the same mathematics in fewer operations: the controller's input scales
    folded into its first layer (and a tracking reference's share of it computed once), its value
    at the origin computed once per rollout, the imitator fused (``fuse_imitator``). Gradients
    flow into the controller's weights as through ``rollout``; equal to it to rounding (a test
    holds them to 1e-12 in float64). With a stacked ensemble (``stack_imitators``) ``x0`` is
    (K, batch, n_x) and the results (K, batch, steps+1, n_x), (K, batch, steps, n_u)."""
    act = _ACTIVATION[controller.activation]
    layers = [m for m in controller.net if isinstance(m, torch.nn.Linear)]
    n_ref = controller.n_ref
    scale = torch.cat([controller.reference_scale, controller.state_scale]) if n_ref \
        else controller.state_scale
    w_in = (layers[0].weight / scale).T
    b_in = layers[0].bias
    if n_ref:
        b_in = b_in + reference @ w_in[:n_ref]
    w_x = w_in[n_ref:]
    rest = [(m.weight.T, m.bias) for m in layers[1:]]
    if controller.zero_at_origin:
        # the network's value at the origin, subtracted through the last bias: once per rollout
        h = layers[0].bias
        for w, b in rest:
            h = act(h) @ w + b
        if rest:
            rest[-1] = (rest[-1][0], rest[-1][1] - h)
        else:
            b_in = b_in - h
        symmetric = bool(torch.equal(controller.u_max, -controller.u_min))
        gain, pos, neg = controller.u_max, controller.u_max, -controller.u_min
    else:
        center = 0.5 * (controller.u_max + controller.u_min)
        half = 0.5 * (controller.u_max - controller.u_min)
    x = x0
    xs, us = [x0], []
    # a stacked ensemble (stack_imitators): states (K, batch, n_x), the controller shared
    stacked = imitator.a_x.dim() == 3
    for _ in range(steps):
        if stacked:
            z = torch.matmul(x, w_x) + b_in
            for w, b in rest:
                z = torch.matmul(act(z), w) + b
        else:
            z = torch.addmm(b_in, x, w_x)
            for w, b in rest:
                z = torch.addmm(b, act(z), w)
        if not controller.zero_at_origin:
            u = torch.addcmul(center, half, torch.tanh(z))
        elif symmetric:
            u = torch.tanh(z) * gain
        else:
            u = torch.where(z >= 0, pos, neg) * torch.tanh(z)
        if stacked:
            g = torch.relu(torch.baddbmm(torch.baddbmm(imitator.c, x, imitator.a_x), u, imitator.a_u))
            for w, b in imitator.hidden:
                g = torch.relu(torch.baddbmm(b, g, w))
            d = torch.baddbmm(imitator.b_out, g, imitator.w_out)
        else:
            g = torch.relu(torch.addmm(torch.addmm(imitator.c, x, imitator.a_x), u, imitator.a_u))
            for w, b in imitator.hidden:
                g = torch.relu(torch.addmm(b, g, w))
            d = torch.addmm(imitator.b_out, g, imitator.w_out)
        if imitator.residual:
            x_next = x + d if spread is None else torch.addcmul(x, spread, d)
        else:
            x_next = d if spread is None else torch.addcmul(x, spread, d - x)
        if lower is not None:
            x_next = torch.clamp(x_next, lower, upper)
        x = x_next
        xs.append(x)
        us.append(u)
    return torch.stack(xs, -2), torch.stack(us, -2)


def stack_imitators(members: list[FusedImitator]) -> FusedImitator | None:
    """The fused imitators of an ensemble as one, every tensor with a leading member axis K
    (``a_x`` (K, n_x, H), ``c`` (K, 1, H), ...), so that ``fused_rollout`` of states
    (K, batch, n_x) steps every member in one batched product. None when a member is not fused
    or the members differ in shape (they then roll out one by one)."""
    if not members or any(m is None for m in members):
        return None
    first = members[0]
    shapes = [(m.a_x.shape, m.a_u.shape, tuple(w.shape for w, _ in m.hidden), m.w_out.shape,
               m.residual) for m in members]
    if any(sh != shapes[0] for sh in shapes):
        return None

    def stack(get, row: bool = False):
        t = torch.stack([get(m) for m in members])
        return t[:, None, :] if row else t

    hidden = tuple((stack(lambda m, i=i: m.hidden[i][0]), stack(lambda m, i=i: m.hidden[i][1], True))
                   for i in range(len(first.hidden)))
    return FusedImitator(a_x=stack(lambda m: m.a_x), a_u=stack(lambda m: m.a_u),
                         c=stack(lambda m: m.c, True), hidden=hidden, w_out=stack(lambda m: m.w_out),
                         b_out=stack(lambda m: m.b_out, True), residual=first.residual)


def spread_loss(losses: torch.Tensor, quantile: float | None = None) -> torch.Tensor:
    """The loss over a plant's spread from the per-member losses (K,): their mean, or with
    ``quantile`` q in (0, 1] their q-quantile (linear between order statistics, so the gradient
    flows into the one or two members at that level; q = 1 is the worst member)."""
    if quantile is None:
        return losses.mean()
    return torch.quantile(losses, float(quantile))


def limiter_bounds(plant: PlantConfig, dtype: torch.dtype = torch.float64
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(lower, upper) (n_x each) of the plant's limited states, +-inf for the free ones."""
    lower = torch.full((len(plant.states),), -math.inf, dtype=dtype)
    upper = torch.full((len(plant.states),), math.inf, dtype=dtype)
    for lim in plant.limiters:
        if lim.variable in plant.states:
            i = plant.states.index(lim.variable)
            lower[i], upper[i] = lim.lower, lim.upper
    return lower, upper


def draw_spread(n: int, n_x: int, spread: float, generator: torch.Generator,
                dtype: torch.dtype = torch.float64) -> torch.Tensor | None:
    """Per-trajectory increment scales (n, n_x), each uniform in [1 - spread, 1 + spread] and
    drawn for every state on its own: a common factor would only rescale time, which leaves the
    geometry of the trajectories (the braking distance at a given speed) unchanged. None when
    ``spread`` is 0."""
    if spread <= 0:
        return None
    return 1.0 + spread * (2.0 * torch.rand(n, n_x, generator=generator, dtype=dtype) - 1.0)


def error_total(e: torch.Tensor, a: torch.Tensor, us: torch.Tensor, *, loss: str,
                itae_weight: torch.Tensor | None, effort_weight: float,
                u_scale: torch.Tensor) -> torch.Tensor:
    """Per-trajectory loss (batch,) of the scaled error ``e`` (batch, steps) and its (softened)
    magnitude ``a``: ``itae`` sum(a w) / sum(w) with ``itae_weight`` w (steps,) or (batch,
    steps), ``iae`` mean a, ``mse`` mean e^2; plus ``effort_weight`` times the mean
    (u / u_scale)^2 of ``us`` (batch, steps, n_u). The regulation and the tracking loss share it."""
    if loss == "itae":
        total = (a * itae_weight).sum(1) / itae_weight.sum(-1)
    elif loss == "iae":
        total = a.mean(1)
    elif loss == "mse":
        total = (e**2).mean(1)
    else:
        raise TrainingError(f"unknown loss {loss!r}; one of itae, iae, mse")
    if effort_weight:
        total = total + effort_weight * ((us / u_scale) ** 2).mean((1, 2))
    return total


def rollout_loss(xs: torch.Tensor, us: torch.Tensor, *, output_index: int, y_scale: float,
                 state_scale: torch.Tensor, u_scale: torch.Tensor, ts: float, loss: str = "itae",
                 effort_weight: float = 0.0, terminal_weight: float = 0.0,
                 soft_band: float = 0.0, soft_band_relative: float = 0.0,
                 overshoot_weight: float = 0.0, reference: torch.Tensor | None = None,
                 reduce: bool = True) -> torch.Tensor:
    """Mean loss of a batch of rollouts (dimensionless, about 1 for an error of ``y_scale`` held
    over the horizon); without ``reduce`` each rollout's (batch,).

    ``itae``: time-weighted |y - r|, normalized by its value for a constant error; ``iae``: plain
    |y - r|; ``mse``: (y - r)^2. With ``soft_band`` (units of y) > 0, |y - r| is replaced by
    b log(1 + |y - r| / b) for itae and iae. ``effort_weight`` adds the mean (u / u_scale)^2;
    ``terminal_weight`` adds the mean |x_end| / state_scale over the last tenth of the horizon, so
    that the states that settle the output (speed, pressure) are brought to rest, not only y.
    ``soft_band_relative`` > 0 makes each trajectory's band that fraction of its own |y(0) - r|
    (the settling band's measure; at least 1e-3 of ``y_scale``), the error term then
    b0 log(1 + |y - r| / b) with b0 = ``soft_band`` / ``y_scale`` (1 without it): about the
    logarithm of the error in units of the settling band, so a slow creep into a small band
    costs as much as one into a large band. ``overshoot_weight`` adds that weight times each
    trajectory's overshoot (the metric's: the largest excursion of y - r of the sign opposite to
    y(0) - r, over |y(0) - r|, at least 1e-3 of ``y_scale``) capped at 1: past a full |y(0) - r|
    the excursion is the unavoidable swing of a start moving away fast, not a late braking.
    """
    y = xs[:, 1:, output_index]
    r = 0.0 if reference is None else reference[:, :1]
    e = (y - r) / y_scale
    n = e.shape[1]
    a = e.abs()
    if soft_band_relative > 0:
        e0 = (xs[:, :1, output_index] - r) / y_scale
        band = torch.clamp(soft_band_relative * e0.abs(), min=1e-3)
        a = (soft_band / y_scale if soft_band > 0 else 1.0) * torch.log1p(a / band)
    elif soft_band > 0:
        # about |e| inside the band, logarithmic beyond: a large unavoidable excursion no longer
        # drowns the small errors that decide the settling time
        band = soft_band / y_scale
        a = band * torch.log1p(a / band)
    itae_weight = torch.arange(1, n + 1, dtype=e.dtype) * ts if loss == "itae" else None
    total = error_total(e, a, us, loss=loss, itae_weight=itae_weight,
                        effort_weight=effort_weight, u_scale=u_scale)
    if overshoot_weight:
        e0 = (xs[:, :1, output_index] - r) / y_scale
        excursion = torch.relu(-torch.sign(e0) * e).amax(1) / torch.clamp(e0[:, 0].abs(), min=1e-3)
        total = total + overshoot_weight * torch.clamp(excursion, max=1.0)
    if terminal_weight:
        tail = max(1, n // 10)
        total = total + terminal_weight * (xs[:, -tail:, :].abs() / state_scale).mean((1, 2))
    return total.mean() if reduce else total


def linear_policy_losses(gain, members, x0: torch.Tensor, steps: int, *, u_min, u_max,
                         lower=None, upper=None, **loss_kw) -> torch.Tensor:
    """(K, batch) the ``rollout_loss`` of each rollout of u = clip(-gain x) (``gain`` (n_u, n_x),
    the LQR) from ``x0`` (batch, n_x) through each of the K imitators ``members``: what a robust
    controller's own rollouts are held against (``controller.robust_lqr_weight``)."""
    k = torch.as_tensor(gain, dtype=x0.dtype)

    def policy(x, reference=None):
        return torch.maximum(torch.minimum(-x @ k.T, u_max), u_min)

    with torch.no_grad():
        return torch.stack([rollout_loss(*rollout(policy, m, x0, steps, lower=lower, upper=upper),
                                         reduce=False, **loss_kw) for m in members])


def linear_policy_radii(gain, members, n_x: int, n_u: int, dtype: torch.dtype = torch.float64
                        ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Per imitator of ``members``: (A, B) of its step at the origin (``linearize_imitator``) and
    the spectral radius of the loop A - B K of u = -``gain`` x (the LQR, (n_u, n_x)) there, what
    ``controller.robust_radius_weight`` holds the controller's own loop against."""
    k = torch.as_tensor(gain, dtype=dtype).reshape(n_u, n_x)
    out = []
    for m in members:
        a, b = linearize_imitator(m, n_x, n_u, dtype)
        out.append((a, b, torch.linalg.eigvals(a - b @ k).abs().max()))
    return out


def linearize_imitator(imitator: Callable, n_x: int, n_u: int,
                       dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """(A (n_x, n_x), B (n_x, n_u)) of the imitator's step at the origin, x[k+1] ~ A x + B u."""
    x0 = torch.zeros(1, n_x, dtype=dtype)
    u0 = torch.zeros(1, n_u, dtype=dtype)
    ja, jb = torch.autograd.functional.jacobian(lambda x, u: imitator(x, u), (x0, u0))
    return ja.reshape(n_x, n_x).detach(), jb.reshape(n_x, n_u).detach()


def local_spectral_radius(controller: torch.nn.Module, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Spectral radius of the loop x+ = (A + B J) x linearized at the origin, J the controller's
    Jacobian there (differentiable in the controller's weights)."""
    x0 = torch.zeros(1, controller.n_x, dtype=a.dtype)
    ref = torch.zeros(1, controller.n_ref, dtype=a.dtype) if controller.n_ref else None
    j = torch.autograd.functional.jacobian(lambda x: controller(x, ref), x0, create_graph=True)
    j = j.reshape(controller.n_u, controller.n_x)
    return torch.linalg.eigvals(a + b @ j).abs().max()


def radius_excess(controller: torch.nn.Module, anchors) -> torch.Tensor:
    """The mean over ``anchors`` (``linear_policy_radii``: per member A, B and the LQR loop's
    spectral radius) of the excess of the controller loop's spectral radius at the origin over
    the LQR's (``controller.robust_radius_weight``: the settling bands are crossed near the origin,
    where the LQR decays fastest on the light, stiff variants)."""
    return torch.stack([torch.relu(local_spectral_radius(controller, a, b) - rho)
                        for a, b, rho in anchors]).mean()
