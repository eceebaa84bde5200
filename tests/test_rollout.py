import math

import pytest
import torch

from cosim.scenario import Limiter, PlantConfig
from cosim.training.controller import Controller
from cosim.training.rollout import draw_spread, limiter_bounds, rollout, rollout_loss

torch.set_num_threads(1)

SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))


def test_loss_values_on_known_errors():
    # one trajectory with a constant error e over n steps: itae = iae = |e|, mse = e^2
    xs = torch.full((1, 11, 1), 0.5, dtype=torch.float64)
    us = torch.zeros(1, 10, 1, dtype=torch.float64)
    kw = dict(output_index=0, y_scale=1.0, state_scale=torch.ones(1, dtype=torch.float64),
              u_scale=torch.ones(1, dtype=torch.float64), ts=0.01)
    assert rollout_loss(xs, us, loss="itae", **kw).item() == pytest.approx(0.5, rel=1e-12)
    assert rollout_loss(xs, us, loss="mse", **kw).item() == pytest.approx(0.25, rel=1e-12)
    # soft band b: b log(1 + |e| / b)
    soft = rollout_loss(xs, us, loss="iae", soft_band=0.1, **kw).item()
    assert soft == pytest.approx(0.1 * math.log(1 + 5.0), rel=1e-12)
    # relative band: a fraction 0.02 of each trajectory's own |y(0)| (2 and 0.2 here, errors 1
    # and 0.1 held): b0 log(1 + |e| / b) with b0 = soft_band / y_scale, equal for both scales
    rel = torch.cat([torch.full((1, 11, 1), 1.0), torch.full((1, 11, 1), 0.1)]).double()
    rel[:, 0] *= 2.0
    both = rollout_loss(rel, us.expand(2, -1, -1), loss="iae", soft_band=0.1,
                        soft_band_relative=0.02, **kw).item()
    assert both == pytest.approx(0.1 * math.log(1 + 1.0 / 0.04), rel=1e-12)
    plain = rollout_loss(rel[:1], us, loss="iae", soft_band_relative=0.02, **kw).item()
    assert plain == pytest.approx(math.log(1 + 25.0), rel=1e-12)
    # effort and terminal terms add their means: (u/u_scale)^2 = 1, |x_end| = 0.5
    us1 = torch.ones(1, 10, 1, dtype=torch.float64)
    full = rollout_loss(xs, us1, loss="iae", effort_weight=2.0, terminal_weight=3.0, **kw).item()
    assert full == pytest.approx(0.5 + 2.0 + 1.5, rel=1e-12)
    # the time weighting counts a late error more than an early one
    early, late = xs.clone(), xs.clone()
    early[:, 6:] = 0.0
    late[:, 1:6] = 0.0
    assert rollout_loss(late, us, **kw) > rollout_loss(early, us, **kw)



def test_overshoot_term_is_the_metric_capped_at_one():
    # y(0) = 0.5 then 0.2, -0.1, -0.3, 0 ...: overshoot 0.3 / 0.5 = 0.6 of the metric; a start at
    # y(0) = 0.01 swinging to -0.5 (50 |y(0)|) counts 1; one that never crosses 0 counts 0
    xs = torch.zeros(3, 6, 1, dtype=torch.float64)
    xs[0, :4, 0] = torch.tensor([0.5, 0.2, -0.1, -0.3], dtype=torch.float64)
    xs[1, :3, 0] = torch.tensor([0.01, -0.2, -0.5], dtype=torch.float64)
    xs[2, :3, 0] = torch.tensor([-0.4, -0.2, -0.1], dtype=torch.float64)
    us = torch.zeros(3, 5, 1, dtype=torch.float64)
    kw = dict(output_index=0, y_scale=1.0, state_scale=torch.ones(1, dtype=torch.float64),
              u_scale=torch.ones(1, dtype=torch.float64), ts=0.01, loss="iae", reduce=False)
    base = rollout_loss(xs, us, **kw)
    extra = rollout_loss(xs, us, overshoot_weight=2.0, **kw) - base
    torch.testing.assert_close(extra, torch.tensor([1.2, 2.0, 0.0], dtype=torch.float64),
                               rtol=0, atol=1e-12)


def test_rollout_clamps_to_limiter_bounds_and_spreads():
    class Overshooting(torch.nn.Module):
        def forward(self, state, input):
            return state + 0.5

    c = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0])
    lower, upper = limiter_bounds(SAT)
    assert lower.tolist() == [-1.0] and upper.tolist() == [1.0]
    xs, _ = rollout(c, Overshooting(), torch.zeros(2, 1, dtype=torch.float64), 5,
                    lower=lower, upper=upper)
    assert xs.max().item() == 1.0
    spread = torch.tensor([[0.5], [2.0]], dtype=torch.float64)
    xs, _ = rollout(c, Overshooting(), torch.zeros(2, 1, dtype=torch.float64), 1, spread=spread)
    assert xs[:, 1, 0].tolist() == [0.25, 1.0]
    g = torch.Generator().manual_seed(0)
    f = draw_spread(1000, 3, 0.1, g)
    assert f.shape == (1000, 3) and f.min() >= 0.9 and f.max() <= 1.1
    assert draw_spread(4, 3, 0.0, g) is None


def _random_imitator(linear: int, hidden, residual: bool, seed: int):
    """A state-mode HydraulicDrive-sized imitator with random weights and a nontrivial
    normalization (shifts and scales of the order of the plant's units)."""
    from cosim.training.imitator import Imitator
    from cosim.training.structure import Structure

    torch.manual_seed(seed)
    model = Imitator(Structure(mode="state", n_state=4, n_input=1, n_output=4, hidden=tuple(hidden),
                               linear=linear, residual=residual))
    with torch.no_grad():
        for layer in model.layers():
            layer.weight.mul_(0.3)
        model.state_shift.copy_(torch.tensor([0.01, -0.5, 2.0, 0.1], dtype=torch.float64))
        model.state_scale.copy_(torch.tensor([0.2, 12.0, 30.0, 0.8], dtype=torch.float64))
        model.input_shift.fill_(0.2)
        model.input_scale.fill_(6.0)
        model.output_shift.copy_(torch.tensor([1e-4, 0.01, 0.02, 1e-3], dtype=torch.float64))
        model.output_scale.copy_(torch.tensor([0.01, 0.5, 0.6, 0.05], dtype=torch.float64))
    return model.eval().requires_grad_(False)


@pytest.mark.parametrize("linear, hidden, residual, n_ref, spread, origin, activation", [
    (4, (24,), True, 0, 0.1, True, "leaky_relu"),    # the main scenario's imitator and controller
    (0, (12, 8), True, 0, 0.0, False, "tanh"),
    (4, (12,), False, 1, 0.2, True, "relu"),         # tracking, no increment
])
def test_fused_rollout_equals_module_rollout(linear, hidden, residual, n_ref, spread, origin,
                                             activation):
    """The fused step has the module path's mathematics: states, controls, the loss and its
    gradient in every controller weight agree to 1e-12 (float64; 100 steps of a loop whose
    states reach 60 rad/s and 20 MPa, so the bound is relative to those magnitudes)."""
    from cosim.training.rollout import fuse_imitator, fused_rollout

    imitator = _random_imitator(linear, hidden, residual, seed=1)
    torch.manual_seed(2)
    ctl = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 60.0, 1.5],
                     n_ref=n_ref, reference_scale=[2.0] * n_ref or None, hidden=(24, 8),
                     activation=activation, zero_at_origin=origin)
    g = torch.Generator().manual_seed(3)
    x0 = (torch.rand(16, 4, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.6, 40.0, 120.0, 3.0], dtype=torch.float64)
    ref = torch.rand(16, n_ref, generator=g, dtype=torch.float64) if n_ref else None
    s = draw_spread(16, 4, spread, g)
    lower = torch.tensor([-0.3, -20.0, -math.inf, -math.inf], dtype=torch.float64)
    upper = -lower
    kw = dict(lower=lower, upper=upper, spread=s)
    fused = fuse_imitator(imitator)
    assert fused is not None
    outs = []
    for run in (lambda: rollout(ctl, imitator, x0, 100, ref, **kw),
                lambda: fused_rollout(ctl, fused, x0, 100, ref, **kw)):
        ctl.zero_grad()
        xs, us = run()
        loss = rollout_loss(xs, us, output_index=3, y_scale=1.5, state_scale=ctl.state_scale,
                            u_scale=torch.tensor([10.0], dtype=torch.float64), ts=0.01,
                            soft_band=0.1, reference=ref)
        loss.backward()
        outs.append((xs, us, loss.detach(), [p.grad.clone() for p in ctl.parameters()]))
    (xa, ua, la, ga), (xb, ub, lb, gb) = outs
    assert xa.abs().max() > 10.0  # the loop does move
    assert torch.allclose(xa, xb, rtol=1e-12, atol=1e-12)
    assert torch.allclose(ua, ub, rtol=1e-12, atol=1e-12)
    assert abs(la.item() - lb.item()) <= 1e-12 * abs(la.item())
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12 * a.abs().max().item())


def test_fuse_imitator_declines_what_it_cannot_fuse():
    from cosim.training.rollout import fuse_imitator

    class StandIn(torch.nn.Module):
        def forward(self, state, input):
            return state

    assert fuse_imitator(StandIn()) is None


@pytest.mark.parametrize("n_ref", [0, 1])
def test_stacked_ensemble_rollout_equals_each_member(n_ref):
    """Three imitators of different weights stacked: the batched rollout gives each member's own
    fused rollout (states, controls) and the gradient of the members' summed loss, to 1e-12."""
    from cosim.training.rollout import fuse_imitator, fused_rollout, stack_imitators

    members = [fuse_imitator(_random_imitator(4, (12,), True, seed=s)) for s in (1, 4, 5)]
    stacked = stack_imitators(members)
    assert stacked is not None and stacked.a_x.shape == (3, 4, members[0].a_x.shape[1])
    torch.manual_seed(2)
    ctl = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 60.0, 1.5],
                     n_ref=n_ref, reference_scale=[2.0] * n_ref or None, hidden=(24, 8))
    g = torch.Generator().manual_seed(3)
    x0 = (torch.rand(8, 4, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.6, 40.0, 120.0, 3.0], dtype=torch.float64)
    ref = torch.rand(8, n_ref, generator=g, dtype=torch.float64) if n_ref else None
    kw = dict(lower=torch.tensor([-0.3, -20.0, -math.inf, -math.inf], dtype=torch.float64),
              upper=torch.tensor([0.3, 20.0, math.inf, math.inf], dtype=torch.float64),
              spread=draw_spread(8, 4, 0.1, g))
    loss_kw = dict(output_index=3, y_scale=1.5, state_scale=ctl.state_scale,
                   u_scale=torch.tensor([10.0], dtype=torch.float64), ts=0.01, reference=ref)
    xs, us = fused_rollout(ctl, stacked, x0.expand(3, -1, -1), 60, ref, **kw)
    sum(rollout_loss(x, u, **loss_kw) for x, u in zip(xs, us)).backward()
    grads = [p.grad.clone() for p in ctl.parameters()]
    ctl.zero_grad()
    total = 0.0
    for k, m in enumerate(members):
        xk, uk = fused_rollout(ctl, m, x0, 60, ref, **kw)
        assert torch.allclose(xs[k], xk, rtol=1e-12, atol=1e-12)
        assert torch.allclose(us[k], uk, rtol=1e-12, atol=1e-12)
        total = total + rollout_loss(xk, uk, **loss_kw)
    total.backward()
    for a, p in zip(grads, ctl.parameters()):
        assert torch.allclose(a, p.grad, rtol=1e-12, atol=1e-12 * a.abs().max().item())
    # members of different shapes cannot stack
    other = fuse_imitator(_random_imitator(4, (8,), True, seed=1))
    assert stack_imitators([members[0], other]) is None and stack_imitators([None]) is None


def test_spread_loss_is_the_mean_or_the_quantile():
    from cosim.training.rollout import spread_loss

    losses = torch.tensor([1.0, 4.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)
    assert spread_loss(losses).item() == pytest.approx(2.5, rel=1e-15)
    assert spread_loss(losses, 1.0).item() == 4.0
    # q = 0.5 of 4 values: halfway between the 2nd and 3rd order statistics (2 and 3)
    q = spread_loss(losses, 0.5)
    assert q.item() == pytest.approx(2.5, rel=1e-15)
    q.backward()
    assert losses.grad.tolist() == [0.0, 0.0, 0.5, 0.5]


class _Linear(torch.nn.Module):
    """x+ = A x + B u, an imitator whose linearization is known exactly."""

    def __init__(self, a, b):
        super().__init__()
        self.a, self.b = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)

    def forward(self, x, u):
        return x @ self.a.T + u @ self.b.T


class _Gain(torch.nn.Module):
    """u = -F x with a trainable F (1, 2)."""

    n_x, n_u, n_ref = 2, 1, 0

    def __init__(self, f):
        super().__init__()
        self.f = torch.nn.Parameter(torch.tensor(f, dtype=torch.float64))

    def forward(self, x, reference=None):
        return -x @ self.f.T


def test_radius_excess_over_the_lqr_loop_per_member():
    import numpy as np

    from cosim.training.rollout import linear_policy_radii, radius_excess

    # a discrete double integrator (ts 0.01) with a light and a heavy load
    a = [[1.0, 0.01], [0.0, 0.98]]
    members = [_Linear(a, [[0.0], [0.01 * g]]) for g in (1.25, 0.8)]
    k, f = [[40.0, 12.0]], [[10.0, 6.0]]
    anchors = linear_policy_radii(k, members, 2, 1)

    def rho(b, gain):
        return np.abs(np.linalg.eigvals(np.asarray(a) - np.asarray(b) @ np.asarray(gain))).max()

    bs = [[[0.0], [0.0125]], [[0.0], [0.008]]]
    for (am, bm, r), b in zip(anchors, bs):
        np.testing.assert_allclose(am.numpy(), a, rtol=0, atol=1e-15)  # exact for a linear step
        np.testing.assert_allclose(bm.numpy(), b, rtol=0, atol=1e-15)
        assert r.item() == pytest.approx(rho(b, k), rel=1e-12)  # numpy's eigenvalues, not torch's
    excess = [max(0.0, rho(b, f) - rho(b, k)) for b in bs]
    assert min(excess) > 0  # the slower gain loses on both members
    gain = _Gain(f)
    value = radius_excess(gain, anchors)
    assert value.item() == pytest.approx(np.mean(excess), rel=1e-12)
    value.backward()
    assert torch.all(gain.f.grad != 0)
    # the LQR gain itself has no excess
    gain = _Gain(k)
    value = radius_excess(gain, anchors)
    assert value.item() == pytest.approx(0.0, abs=1e-12)
