import math

import numpy as np
import pytest
import torch

from cosim.scenario import ControllerConfig, Limiter, PlantConfig
from cosim.training.controller import Controller, _draw_training_states, _Training
from cosim.training.rollout import draw_spread, fuse_imitator, rollout, rollout_loss
from cosim.training.rollout_kernel import build_kernel
from test_rollout import _random_imitator

torch.set_num_threads(1)

# the HydraulicDrive's shape: gamma and p limited (tighter than the plant's, so that the random
# loop reaches them), omega and phi free
LOWER = torch.tensor([-0.05, -3.0, -math.inf, -math.inf], dtype=torch.float64)
UPPER = -LOWER
SCALE = [0.3, 20.0, 60.0, 1.5]


def _loop(linear, hidden, residual, origin, activation, u_max, seed=2):
    """An imitator with random weights and a controller whose weights are scaled up so that its
    output sits on the actuator bound for a large part of the horizon."""
    imitator = _random_imitator(linear, hidden, residual, seed=1)
    torch.manual_seed(seed)
    ctl = Controller(4, 1, u_min=[-10.0], u_max=[u_max], state_scale=SCALE, hidden=(24, 8),
                     activation=activation, zero_at_origin=origin)
    with torch.no_grad():
        ctl.net[0].weight.mul_(6.0)
        ctl.net[-1].weight.mul_(20.0)
    return imitator, ctl


def _starts(n, spread, seed=3):
    g = torch.Generator().manual_seed(seed)
    x0 = (torch.rand(n, 4, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.6, 40.0, 120.0, 3.0], dtype=torch.float64)
    return x0, draw_spread(n, 4, spread, g)


def _loss_kw(ctl, **kw):
    return dict(output_index=3, y_scale=1.5, state_scale=ctl.state_scale,
                u_scale=torch.tensor([10.0], dtype=torch.float64), ts=0.01, **kw)


@pytest.mark.parametrize("linear, hidden, residual, origin, activation, u_max, spread, loss_kw", [
    # the main scenario's shapes and loss (itae, soft band 0.1)
    (4, (24,), True, True, "leaky_relu", 10.0, 0.0, dict(loss="itae", soft_band=0.1)),
    # asymmetric limits, spread, every additive term
    (4, (24,), True, True, "leaky_relu", 8.0, 0.1,
     dict(loss="iae", soft_band=0.1, effort_weight=0.3, terminal_weight=0.5)),
    (0, (12, 8), False, False, "tanh", 10.0, 0.2, dict(loss="itae", soft_band_relative=0.02)),
    (0, (12, 8), True, True, "relu", 10.0, 0.0,
     dict(loss="mse", terminal_weight=1.0, effort_weight=0.1)),
    # the overshoot term, alone with the robust bench's loss and with every other term
    (4, (24,), True, True, "leaky_relu", 10.0, 0.0,
     dict(loss="itae", soft_band=0.1, soft_band_relative=0.005, overshoot_weight=0.3)),
    (4, (24,), True, True, "leaky_relu", 8.0, 0.1,
     dict(loss="iae", soft_band=0.1, effort_weight=0.3, terminal_weight=0.5,
          overshoot_weight=2.0)),
])
def test_kernel_equals_the_module_path(linear, hidden, residual, origin, activation, u_max,
                                       spread, loss_kw):
    """Loss and gradient in every controller weight equal to the module path's (rollout through
    the Controller and Imitator modules, rollout_loss, autograd) to 1e-12 (float64): the kernel
    only reorders sums, so the bound is rounding over 100 steps of a loop that saturates its
    input and runs into the limiters (both checked to happen). With an overshoot term, some
    trajectories overshoot below the cap of 1 (their gradient through the largest excursion's
    step) and some past it (none)."""
    imitator, ctl = _loop(linear, hidden, residual, origin, activation, u_max)
    x0, s = _starts(16, spread)
    if loss_kw.get("overshoot_weight"):
        # phi near 0 at the start, so that the random loop's slow drift of phi crosses 0
        x0[:, 3] *= 0.01
    kw = _loss_kw(ctl, **loss_kw)
    xs, us = rollout(ctl, imitator, x0, 100, lower=LOWER, upper=UPPER, spread=s)
    assert (us.abs() >= 0.99 * 8.0).double().mean() > 0.2  # the input saturates
    assert (xs[..., :2].abs() == UPPER[:2]).any()  # the limiters clamp
    if kw.get("overshoot_weight"):
        e0 = xs[:, 0, 3]
        excursion = torch.relu(-torch.sign(e0)[:, None] * xs[:, 1:, 3]).amax(1) / e0.abs()
        assert ((excursion > 0.01) & (excursion < 1)).sum() >= 2 and (excursion > 1).any()
    reference = rollout_loss(xs, us, **kw)
    reference.backward()
    expected = [p.grad.clone() for p in ctl.parameters()]
    ctl.zero_grad()
    kernel = build_kernel(ctl, [fuse_imitator(imitator)], kw, LOWER, UPPER, 100)
    assert kernel is not None
    loss = kernel.losses(0, x0, s).mean()
    loss.backward()
    assert abs(loss.item() - reference.item()) <= 1e-12 * abs(reference.item())
    for a, p in zip(expected, ctl.parameters()):
        assert torch.allclose(p.grad, a, rtol=1e-12, atol=1e-12 * a.abs().max().item())
    # per trajectory too (the held-out loss takes them unreduced)
    with torch.no_grad():
        each = kernel.losses(0, x0, s)
    assert torch.allclose(each, rollout_loss(xs, us, reduce=False, **kw), rtol=1e-12, atol=0)


def test_kernel_gives_the_same_bits_for_any_number_of_threads():
    """Each trajectory is computed alone and the rows are summed in trajectory order, so the
    losses and the gradient do not depend on how the batch is split over threads."""
    imitator, ctl = _loop(4, (24,), True, True, "leaky_relu", 10.0)
    x0, s = _starts(13, 0.1)
    kw = _loss_kw(ctl, loss="itae", soft_band=0.1)
    kernel = build_kernel(ctl, [fuse_imitator(imitator)], kw, LOWER, UPPER, 80)
    runs = []
    for threads in (1, 2, 3, 1):
        kernel.threads = threads
        ctl.zero_grad()
        loss = kernel.losses(0, x0, s).mean()
        loss.backward()
        runs.append((loss.item(), np.concatenate([p.grad.numpy().ravel() for p in ctl.parameters()])))
    for value, grad in runs[1:]:
        assert value == runs[0][0] and np.array_equal(grad, runs[0][1])


SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))


def _training(members, lqr_gain=None, **kw):
    cfg = ControllerConfig(hidden=(8,), horizon=0.3, initial_min=(-1.0,), initial_max=(1.0,),
                           n_train=32, n_holdout=16, epochs=3, batch_size=16, soft_band=0.1,
                           local_radius=0.9, **kw)
    torch.manual_seed(0)
    ctl = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], hidden=(8,))
    data = _draw_training_states(cfg, ctl, np.array([-1.0]), np.array([1.0]), 0, torch.float64)
    return _Training(ctl, members, SAT, cfg, data, lqr_gain)


def _sat_imitator(seed):
    from cosim.training.imitator import Imitator
    from cosim.training.structure import Structure

    torch.manual_seed(seed)
    return Imitator(Structure(mode="state", n_state=1, n_input=1, n_output=1, hidden=(6,),
                              linear=0, residual=True)).eval().requires_grad_(False)


def _train_both(make):
    """Three epochs of two equal trainings, the second forced onto the torch path; both runs."""
    from cosim.training.rollout import stack_imitators

    runs = [make(), make()]
    assert runs[0].kernel is not None
    runs[1].kernel = None
    runs[1].stacked = stack_imitators(runs[1].fused) if runs[1].robust else None
    for run in runs:
        run.begin(None, 0.0)
        for epoch in range(3):
            run.record(epoch, run.train_epoch(epoch), run.holdout_loss(), 0.0)
    return runs


@pytest.mark.parametrize("kw", [dict(robust=True),
                                dict(robust=True, robust_loss="quantile", robust_quantile=0.9,
                                     robust_lqr_weight=5.0),
                                dict(robust=True, overshoot_weight=0.5, robust_lqr_weight=5.0)])
def test_robust_training_takes_the_kernel_with_the_torch_paths_steps(kw):
    """Every batch through every member (mean or quantile over the spread, with the LQR's excess
    term, with an overshoot term): the kernel's per-trajectory losses give the steps of the stacked torch rollout, to
    1e-10 after 3 epochs (the sums run in another order, so not the same bits)."""
    members = [_sat_imitator(1), _sat_imitator(2), _sat_imitator(3)]
    runs = _train_both(lambda: _training(members, lqr_gain=np.array([[0.8]]), **kw))
    assert runs[0].robust and runs[1].stacked is not None
    assert (runs[0].anchor is not None) == ("robust_lqr_weight" in kw)
    for ha, hb in zip(runs[0].history, runs[1].history):
        assert ha["holdout_loss"] == pytest.approx(hb["holdout_loss"], rel=1e-10)
    for pa, pb in zip(runs[0].controller.parameters(), runs[1].controller.parameters()):
        assert torch.allclose(pa, pb, rtol=1e-10, atol=1e-12)


def test_training_takes_the_kernel_where_it_applies_and_the_torch_path_otherwise():
    """A regulation training through fused imitators (an ensemble taking the batches in turn)
    runs the kernel, and its epochs (with the spectral-radius hinge added in torch) move the
    weights as the torch path's do; an imitator that is not fused, float32 and a tracking
    controller fall back."""
    members = [_sat_imitator(1), _sat_imitator(2)]
    runs = [_training(members), _training(members)]
    assert runs[0].kernel is not None
    runs[1].kernel = None
    for run in runs:
        run.begin(None, 0.0)
        for epoch in range(3):
            run.record(epoch, run.train_epoch(epoch), run.holdout_loss(), 0.0)
    (a, b) = [r.history for r in runs]
    for ha, hb in zip(a, b):
        assert ha["holdout_loss"] == pytest.approx(hb["holdout_loss"], rel=1e-10)
    for pa, pb in zip(runs[0].controller.parameters(), runs[1].controller.parameters()):
        assert torch.allclose(pa, pb, rtol=1e-10, atol=1e-12)

    class StandIn(torch.nn.Module):
        def forward(self, state, input):
            return torch.clamp(0.9 * state + 0.2 * input, -1.0, 1.0)

    assert _training([StandIn()]).kernel is None
    ctl32 = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], dtype=torch.float32)
    run = _training(members)
    assert build_kernel(ctl32, run.fused, run.loss_kw, None, None, 10) is None
    tracking = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], n_ref=1)
    assert build_kernel(tracking, run.fused, run.loss_kw, None, None, 10) is None


@pytest.mark.parametrize("activation, origin, u_max", [("leaky_relu", True, 10.0),
                                                      ("tanh", False, 10.0), ("relu", True, 6.0)])
def test_warm_start_fit_equals_torch(activation, origin, u_max):
    """The warm start's loss mean(((u - clip(-K x)) / span)^2) and its gradient from the C fit
    equal torch's to 1e-12, on a batch (253) that is no multiple of the 8 lanes and states where
    the clipped target and the controller saturate."""
    from cosim.training.rollout_kernel import build_fit

    torch.manual_seed(0)
    ctl = Controller(4, 1, u_min=[-10.0], u_max=[u_max], state_scale=SCALE, activation=activation,
                     zero_at_origin=origin)
    x, _ = _starts(253, 0.0)
    gain = torch.tensor([[55.74, 0.4566, 0.8879, 6.524]], dtype=torch.float64)  # the Bryson LQR
    target = torch.clamp(-(x @ gain.T), ctl.u_min, ctl.u_max)
    assert (target.abs() == 10.0).any()
    span = ctl.u_max - ctl.u_min
    expected = (((ctl(x) - target) / span) ** 2).mean()
    expected.backward()
    grads = [p.grad.clone() for p in ctl.parameters()]
    ctl.zero_grad()
    fit = build_fit(ctl, span)
    loss = fit.loss(x, target)
    loss.backward()
    assert abs(loss.item() - expected.item()) <= 1e-12 * expected.item()
    for a, p in zip(grads, ctl.parameters()):
        assert torch.allclose(p.grad, a, rtol=1e-12, atol=1e-12 * a.abs().max().item())


def test_kernel_training_writes_the_same_checkpoint_bytes(tmp_path):
    """train_controller through a fused imitator (the kernel) twice with the same inputs:
    byte-identical controller checkpoints (the warm start left out to keep this short)."""
    from cosim.scenario import ValidationConfig
    from cosim.training.controller import train_controller

    cfg = ControllerConfig(hidden=(8,), horizon=0.3, initial_min=(-1.0,), initial_max=(1.0,),
                           n_train=32, n_holdout=16, epochs=3, batch_size=16, soft_band=0.1,
                           local_radius=0.9, model_spread=0.1, warm_start="none")
    paths = [train_controller(_sat_imitator(1), SAT, cfg, ValidationConfig(),
                              out_dir=tmp_path / name, seed=3, progress=False).path
             for name in ("a", "b")]
    assert paths[0].read_bytes() == paths[1].read_bytes()
