"""Initial weights of the imitator and the controller, and keeping the ReLUs alive in training.

The minimal structure of eq. 7 has no neuron to spare: from PyTorch's default start, Adam often
parks a kink outside the data or kills a ReLU, and the network settles in a basin well above what
the structure can represent (measured on the SaturationLink with 4 ReLUs: four of six seeds stuck
at a one-step error of 1.3-1.7 % of the range at the limit, where an exact answer exists). So:

- ``sample_initial_states``, ``fit_linear_gain``: the controller's start states and its warm start
  on a linear gain (the LQR's);
- ``fit_normalization``, ``fit_skip``: the scaling of the pairs and the fixed linear part;
- ``draw_default_weights``: PyTorch's default init from our own seeded generator, every kink put
  through a training point;
- ``build_structured_start``: the exact construction of ``cosim.training.structure`` for the linear law
  fitted by least squares off the limits, clipped at the limiter bounds: for a limited linear
  plant the answer itself, for others a start in the right basin;
- ``revive_dead_relus``: re-aim a ReLU that is off on every training pair;
- ``polish_lbfgs``: the full-batch L-BFGS polish after Adam, judged by ``normalized_mse`` on
  the test part.

``model`` is a ``cosim.training.imitator.Imitator`` (its ``structure``, normalization buffers,
``features`` and ``layers``).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import nn

from cosim.training.rollout_kernel import build_fit

__all__ = ["sample_initial_states", "fit_linear_gain", "fit_normalization", "fit_skip",
           "draw_default_weights", "find_limited_states", "build_structured_start", "revive_dead_relus", "normalized_mse", "polish_lbfgs"]


def _scale(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    shift, scale = a.mean(axis=0), a.std(axis=0)
    # a constant column (a state that never moved) keeps unit scale instead of dividing by zero
    scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(shift)), scale, 1.0)
    return shift, scale


def fit_skip(model, s: np.ndarray, u: np.ndarray, y: np.ndarray, free) -> None:
    """The linear part: least squares of the target on the physical features over the pairs
    ``free`` (bool (n,), those of runs that reach no limiter; all when too few)."""
    feat = np.hstack([model.state_features(torch.as_tensor(s)).numpy(), u])
    target = y - s[:, : y.shape[1]] if model.structure.residual else y
    if free.sum() <= 2 * (feat.shape[1] + 1):
        free = np.ones(len(y), dtype=bool)
    design = np.hstack([feat[free], np.ones((free.sum(), 1))])
    coef, *_ = np.linalg.lstsq(design, target[free], rcond=None)
    with torch.no_grad():
        model.skip_weight.copy_(torch.as_tensor(coef[:-1].T))
        model.skip_bias.copy_(torch.as_tensor(coef[-1]))


def fit_normalization(model, s: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
    """The input and target scaling (mean, std; the target after ``model.base``) and the data
    range of the pairs' physical ``s``, ``u``, ``y``, into the model's buffers."""
    with torch.no_grad():
        target = y - np.asarray(model.base(torch.as_tensor(s), torch.as_tensor(u)))
        feat = model.state_features(torch.as_tensor(s)).numpy()
        for name, a in (("state", feat), ("input", u), ("output", target)):
            shift, scale = _scale(a)
            getattr(model, f"{name}_shift").copy_(torch.as_tensor(shift))
            getattr(model, f"{name}_scale").copy_(torch.as_tensor(scale))
        for name, a in (("state", s), ("input", u)):
            getattr(model, f"{name}_low").copy_(torch.as_tensor(a.min(axis=0)))
            getattr(model, f"{name}_high").copy_(torch.as_tensor(a.max(axis=0)))


def _aim_kinks(layer: nn.Linear, h: torch.Tensor, rows: torch.Tensor, g: torch.Generator) -> None:
    """Put the kink of each ReLU in ``rows`` through a random point of its input ``h``."""
    pick = torch.randint(len(h), (len(rows),), generator=g)
    layer.bias[rows] = -(layer.weight[rows] * h[pick]).sum(dim=1)


def draw_default_weights(model, seed: int, s: torch.Tensor, u: torch.Tensor) -> None:
    """PyTorch's default Linear init, drawn from a generator of our own so the seed alone decides,
    except that each ReLU's kink is put through a random training point: with a dozen neurons a
    kink outside the data is a neuron lost, and the limiter's corner is where the kinks must go."""
    g = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        h = model.features(s, u)
        modules = list(model.net)
        for i, layer in enumerate(modules):
            if isinstance(layer, nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=g, dtype=torch.float64)
                                   .mul(2 * bound).sub(bound))
                if layer.bias is not None:
                    layer.bias.copy_(torch.rand(layer.bias.shape, generator=g, dtype=torch.float64)
                                     .mul(2 * bound).sub(bound))
                    if i + 1 < len(modules) and isinstance(modules[i + 1], nn.ReLU):
                        _aim_kinks(layer, h, torch.arange(layer.out_features), g)
            h = layer(h)


def find_limited_states(names: Sequence[str], y: np.ndarray, n_sat: int,
                        meta: dict) -> dict[int, tuple[float, float]]:
    """{output index: (lower, upper)} of the limited states: from ``meta["limiters"]`` (the
    recording's list of {variable, lower, upper}) when it names them, else the ``n_sat`` outputs
    that sit longest on their extreme values (a limited state rests on its bound)."""
    found = {}
    for lim in meta.get("limiters", []) or []:
        if isinstance(lim, dict) and lim.get("variable") in names:
            found[list(names).index(lim["variable"])] = (float(lim["lower"]), float(lim["upper"]))
    if found or n_sat == 0:
        return found
    lo, hi = y.min(axis=0), y.max(axis=0)
    tol = 1e-9 * np.maximum(hi - lo, 1e-300)
    resting = ((y <= lo + tol) | (y >= hi - tol)).mean(axis=0)
    order = [j for j in np.argsort(-resting, kind="stable") if resting[j] > 0.01][:n_sat]
    return {int(j): (float(lo[j]), float(hi[j])) for j in order}


def build_structured_start(model, s: np.ndarray, u: np.ndarray, y: np.ndarray,
                     limited: dict[int, tuple[float, float]], g: torch.Generator) -> bool:
    """Start from the exact construction (training/structure.py) of the linear law fitted by
    least squares to the pairs off the limits, with the limits at their bounds: 2 ReLUs per free
    state, 4 per limited one (eq. 7), the rest of the neurons aimed at the data with zero output
    weight, a linear layer spanning the directions the ReLUs need, further layers passing through.
    For a limited linear plant this is already the answer; otherwise a start in the right basin.
    Returns False (nothing changed) where the structure has fewer neurons than eq. 7 needs."""
    st = model.structure
    if st.mode != "state" or min(st.hidden) < 2 * st.n_output + 2 * len(limited):
        return False
    with torch.no_grad():
        f = model.features(torch.as_tensor(s, dtype=model.state_shift.dtype),
                      torch.as_tensor(u, dtype=model.state_shift.dtype)).double().numpy()
    s_shift, s_scale = model.state_shift.double().numpy(), model.state_scale.double().numpy()
    o_shift, o_scale = model.output_shift.double().numpy(), model.output_scale.double().numpy()
    inside = np.ones(len(y), dtype=bool)
    for j, (lo, hi) in limited.items():
        margin = 1e-6 * (hi - lo)
        inside &= (y[:, j] > lo + margin) & (y[:, j] < hi - margin)
        inside &= (s[:, j] > lo + margin) & (s[:, j] < hi - margin)
    if inside.sum() <= f.shape[1] + 1:
        inside[:] = True
    design = np.hstack([f[inside], np.ones((inside.sum(), 1))])
    coef, *_ = np.linalg.lstsq(design, y[inside], rcond=None)
    neurons = []  # (q (n_f,), r, output index, output weight): relu(q.f + r) * weight
    for j in range(st.n_output):
        alpha, beta = coef[:-1, j].copy(), coef[-1, j]
        lin_q, lin_r = alpha.copy(), beta - o_shift[j]
        if st.residual:  # the increment: Z_j - x_j with x_j = s_shift + s_scale f_j
            lin_q[j] -= s_scale[j]
            lin_r -= s_shift[j]
        lin_q, lin_r = lin_q / o_scale[j], lin_r / o_scale[j]
        neurons += [(lin_q, lin_r, j, 1.0), (-lin_q, -lin_r, j, -1.0)]
        if j in limited:
            lo, hi = limited[j]
            c = s_scale[j]
            neurons += [(alpha / c, (beta - hi) / c, j, -c / o_scale[j]),
                        (-alpha / c, (lo - beta) / c, j, c / o_scale[j])]
    q = np.array([n[0] for n in neurons])
    r = np.array([n[1] for n in neurons])
    k_used = len(neurons)
    layers = model.layers()
    with torch.no_grad():
        h = torch.as_tensor(f)
        first = 0
        if st.linear:
            # the leading right singular vectors of the ReLU directions: with as many linear
            # neurons as those directions' rank, the projection loses nothing
            _, _, vt = np.linalg.svd(q, full_matrices=True)
            m = min(st.linear, vt.shape[0])
            basis = np.vstack([vt[:m], np.zeros((st.linear - m, vt.shape[1]))])
            if st.linear > m:
                extra = torch.rand((st.linear - m, vt.shape[1]), generator=g, dtype=torch.float64)
                basis[m:] = (extra.numpy() * 2 - 1) / math.sqrt(vt.shape[1])
            layers[0].weight.copy_(torch.as_tensor(basis))
            q = np.hstack([q @ vt[:m].T, np.zeros((len(q), st.linear - m))])
            h = h @ torch.as_tensor(basis).T
            first = 1
        for li, width in enumerate(st.hidden):
            layer = layers[first + li]
            w = (torch.rand((width, layer.in_features), generator=g, dtype=torch.float64) * 2 - 1) \
                / math.sqrt(layer.in_features)
            b = torch.zeros(width, dtype=torch.float64)
            if li == 0:
                w[:k_used] = torch.as_tensor(q)
                b[:k_used] = torch.as_tensor(r)
            else:
                # the eq. 7 neurons pass through (they are >= 0); only the extra ones read the rest
                w[:k_used] = 0.0
                w[:k_used, :k_used] = torch.eye(k_used, dtype=torch.float64)
            layer.weight.copy_(w)
            layer.bias.copy_(b)
            if width > k_used:
                _aim_kinks(layer, h.to(layer.weight.dtype), torch.arange(k_used, width), g)
            h = torch.relu(layer(h.to(layer.weight.dtype))).double()
        out = layers[-1]
        w_out = torch.zeros_like(out.weight, dtype=torch.float64)
        for k, (_, _, j, v) in enumerate(neurons):
            w_out[j, k] = v
        out.weight.copy_(w_out)
        out.bias.zero_()
    return True


def revive_dead_relus(model, opt: torch.optim.Adam, s: torch.Tensor, u: torch.Tensor,
                 g: torch.Generator, features: torch.Tensor | None = None) -> int:
    """Re-aim the ReLUs that are off on every training pair (Adam kills a few of a small layer,
    and a dead one never comes back, leaving the structure below eq. 7): fresh input weights, the
    kink through a data point, zero output weights, so the network's function does not change and
    the neuron learns again. Their Adam moments are cleared. ``features``: ``model.features(s,
    u)`` when the caller has it already. Returns how many were revived."""
    revived = 0
    with torch.no_grad():
        h = model.features(s, u) if features is None else features
        modules = list(model.net)
        i = 0
        while i < len(modules):
            layer = modules[i]
            if not (isinstance(layer, nn.Linear) and i + 1 < len(modules)
                    and isinstance(modules[i + 1], nn.ReLU)):
                h = layer(h)
                i += 1
                continue
            dead = torch.nonzero((layer(h) > 0).sum(dim=0) == 0).flatten()
            if len(dead):
                nxt = next(m for m in modules[i + 1:] if isinstance(m, nn.Linear))
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight[dead] = (torch.rand((len(dead), layer.in_features), generator=g,
                                                 dtype=torch.float64) * 2 * bound - bound).to(layer.weight.dtype)
                _aim_kinks(layer, h, dead, g)
                nxt.weight[:, dead] = 0.0
                for p, index in ((layer.weight, (dead,)), (layer.bias, (dead,)),
                                 (nxt.weight, (slice(None), dead))):
                    state = opt.state.get(p, {})
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in state:
                            state[key][index] = 0.0
                revived += len(dead)
            h = torch.relu(layer(h))
            i += 2
    return revived


def normalized_mse(model, z, t, chunk: int = 65536) -> float:
    """Mean squared error of the network on normalized inputs ``z`` against targets ``t``."""
    with torch.no_grad():
        total = 0.0
        for i in range(0, len(z), chunk):
            total += float(((model.net(z[i:i + chunk]) - t[i:i + chunk]) ** 2).sum())
        return total / (len(z) * t.shape[1])


def polish_lbfgs(model, z, t, z_te, t_te, rounds: int = 8,
                  max_iter: int = 40) -> tuple[float, int]:
    """Full-batch L-BFGS from the Adam result on the normalized pairs; keeps the best state on the
    test part. Returns (test loss, rounds that improved it)."""
    best = normalized_mse(model, z_te, t_te)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=max_iter, history_size=50,
                            tolerance_grad=1e-14, tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((model.net(z) - t) ** 2).mean()
        loss.backward()
        return loss

    improved, worse = 0, 0
    for _ in range(rounds):
        loss = opt.step(closure)
        if not torch.isfinite(loss):
            break
        test = normalized_mse(model, z_te, t_te)
        if test < best:
            best, improved, worse = test, improved + 1, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            worse += 1
            if worse >= 2:  # two rounds without a better test loss: it is fitting the training part
                break
    model.load_state_dict(best_state)
    return best, improved


def sample_initial_states(low, high, n: int, generator: torch.Generator,
                          dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``n`` states (n, n_x) uniform in the box [low, high]."""
    low = torch.as_tensor(low, dtype=dtype)
    high = torch.as_tensor(high, dtype=dtype)
    return low + (high - low) * torch.rand(n, low.numel(), generator=generator, dtype=dtype)


def fit_linear_gain(controller: nn.Module, gain, low, high, *, steps: int = 1500,
                    batch: int = 256, lr: float = 3e-3, generator: torch.Generator) -> float:
    """Warm start: fit the controller (a ``cosim.training.controller.Controller``) to
    u = clip(-gain x) on states uniform in [low, high].

    ``gain`` (n_u, n_x). Returns the final RMS error divided by the actuator range."""
    dtype = controller.u_min.dtype
    k = torch.as_tensor(np.asarray(gain, dtype=float), dtype=dtype).reshape(controller.n_u, controller.n_x)
    span = controller.u_max - controller.u_min
    opt = torch.optim.Adam(controller.parameters(), lr=lr)
    err = math.nan
    fit = build_fit(controller, span)  # the loss and its gradient in C where it applies
    for _ in range(steps):
        x = sample_initial_states(low, high, batch, generator, dtype)
        target = torch.clamp(-(x @ k.T), controller.u_min, controller.u_max)
        ref = torch.zeros(batch, controller.n_ref, dtype=dtype) if controller.n_ref else None
        loss = fit.loss(x, target) if fit else (((controller(x, ref) - target) / span) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        err = math.sqrt(loss.item())
    return err
