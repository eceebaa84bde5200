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
    # effort and terminal terms add their means: (u/u_scale)^2 = 1, |x_end| = 0.5
    us1 = torch.ones(1, 10, 1, dtype=torch.float64)
    full = rollout_loss(xs, us1, loss="iae", effort_weight=2.0, terminal_weight=3.0, **kw).item()
    assert full == pytest.approx(0.5 + 2.0 + 1.5, rel=1e-12)
    # the time weighting counts a late error more than an early one
    early, late = xs.clone(), xs.clone()
    early[:, 6:] = 0.0
    late[:, 1:6] = 0.0
    assert rollout_loss(late, us, **kw) > rollout_loss(early, us, **kw)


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
