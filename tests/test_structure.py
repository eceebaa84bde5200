"""Structure rule (paper eq. 7) and the exact ReLU construction (paper Fig. 5).

References are outside the code under test: the limited difference equations are iterated here in
plain numpy, the ZOH coefficients come from scipy, and below the limit the SaturationLink's
analytic step response x(t) = k u (1 - exp(-t/T)) is used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import signal

from cosim.scenario import ImitatorConfig
from cosim.training.exact import exact_first_order, exact_network, exact_second_order
from cosim.training.structure import (
    Structure,
    exact_weights,
    grow_structure,
    hidden_size,
    resolve_structure,
)

# float64 rounding of a few multiply-adds per step on values of order 1, accumulated over a few
# hundred contracting steps, stays near 1e-15; the bound is 1e-12
EXACT_ATOL = 1e-12


def free_run(model, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The network fed only its own outputs: x0 (n_x,), u (N,) -> (N+1, n_x)."""
    with torch.no_grad():
        x = torch.as_tensor(x0[None], dtype=torch.float64)
        out = [x]
        for uk in u:
            x = model(x, torch.tensor([[uk]], dtype=torch.float64))
            out.append(x)
    return torch.cat(out).numpy()


def excitation(n: int, seed: int) -> np.ndarray:
    """Meander and sine pieces large enough to drive the links into both bounds."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    square = 1.6 * np.sign(np.sin(2 * np.pi * k / 120.0) + 1e-9)
    sine = 1.3 * np.sin(2 * np.pi * k / 70.0)
    return np.where(k < n // 2, square, sine) + 0.1 * rng.standard_normal(n)


def test_hidden_size_is_eq7():
    assert hidden_size(1, 0) == 4
    assert hidden_size(1, 1) == 6      # the hard stop link of Fig. 5
    assert hidden_size(2, 2) == 12     # the hydraulic drive (two limiters, four states)
    with pytest.raises(ValueError):
        hidden_size(0, 0)


def test_resolve_structure_state_delay_and_paper_variant():
    s = resolve_structure(ImitatorConfig(), n_state=2, n_input=1, n_output=2, n_sat=1, n_lin=1)
    assert (s.n_state + s.n_input, s.hidden, s.n_output) == (3, (6,), 2)
    d = resolve_structure(ImitatorConfig(mode="delay"), n_state=2, n_input=2, n_output=1,
                          n_sat=1, n_lin=1)
    assert (d.n_state + d.n_input, d.hidden, d.n_output) == (4, (6,), 1)
    hd = resolve_structure(ImitatorConfig(linear=4), n_state=4, n_input=1, n_output=4,
                           n_sat=2, n_lin=2)
    assert hd.describe() == "5-4L-12-4"
    assert Structure.from_dict(hd.to_dict()) == hd


def test_grow_structure_adds_neurons_then_layers():
    assert [grow_structure((12,), i) for i in range(5)] == [
        (12,), (24,), (24, 24), (48, 48), (48, 48, 48)]


def test_exact_weights_count_follows_eq7():
    w = exact_weights(np.eye(3) * 0.5, np.ones(3), [-1, -np.inf, -2], [1, np.inf, 2])
    assert w.w1.shape == (hidden_size(2, 1), 4)


def test_first_order_saturation_link_is_exact():
    k_gain, T, D, ts = 2.0, 0.1, 1.0, 0.01
    a = math.exp(-ts / T)
    model = exact_first_order(-a, k_gain * (1 - a), -D, D)
    assert [layer.weight.shape for layer in model.layers()] == [(4, 2), (1, 4)]
    u = excitation(600, seed=1)
    ref = np.zeros(len(u) + 1)
    for i, uk in enumerate(u):
        ref[i + 1] = min(max(a * ref[i] + k_gain * (1 - a) * uk, -D), D)
    assert (ref == D).sum() > 10 and (ref == -D).sum() > 10, "the run must sit on both bounds"
    got = free_run(model, np.zeros(1), u)[:, 0]
    assert np.max(np.abs(got - ref)) <= EXACT_ATOL

    # below the limit, the analytic step response of T x' = k u - x
    step = free_run(model, np.zeros(1), np.full(100, 0.3))[:, 0]
    t = np.arange(101) * ts
    assert np.max(np.abs(step - k_gain * 0.3 * (1 - np.exp(-t / T)))) <= EXACT_ATOL


# cont2discrete leaves a ~1e-17 leading numerator coefficient that scipy flags; it is checked below
@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_second_order_limited_link_is_exact():
    # the hard stop link's linear part k / (T^2 s^2 + 2 xi T s + 1), ZOH at ts
    k_gain, T, xi, D, ts = 1.0, 0.05, 0.3, 0.5, 0.01
    num, den, _ = signal.cont2discrete(([k_gain], [T * T, 2 * xi * T, 1.0]), ts, method="zoh")
    num = np.ravel(num)
    a1, a2, b1, b2 = den[1], den[2], num[1], num[2]
    assert abs(num[0]) < 1e-14  # strictly proper: u[k] acts from y[k+1] on
    model = exact_second_order(a1, a2, b1, b2, -D, D)
    assert [layer.weight.shape for layer in model.layers()] == [(6, 3), (2, 6)]

    for seed in (2, 3, 4):
        u = excitation(800, seed)
        y = np.zeros(len(u) + 1)
        u_prev, y_prev = 0.0, 0.0
        for i, uk in enumerate(u):
            y[i + 1] = min(max(-a1 * y[i] - a2 * y_prev + b1 * uk + b2 * u_prev, -D), D)
            y_prev, u_prev = y[i], uk
        assert (y == D).sum() > 5 and (y == -D).sum() > 5, "the run must sit on both bounds"
        got = free_run(model, np.zeros(2), u)[:, 0]
        assert np.max(np.abs(got - y)) <= EXACT_ATOL

    # below the limit it is the plain linear link: scipy's own discrete simulation
    u = 0.2 * np.sin(np.arange(300) * 0.05)
    _, y_lin = signal.dlsim((num, den, ts), u)
    got = free_run(model, np.zeros(2), u)[:-1, 0]
    assert np.max(np.abs(got - y_lin[:, 0])) <= EXACT_ATOL


def test_general_exact_network_two_limited_states():
    rng = np.random.default_rng(5)
    a = np.array([[0.9, 0.05, 0.0], [-0.1, 0.95, 0.02], [0.0, 0.01, 1.0]])
    b = np.array([[0.1], [0.2], [0.0]])
    lo, hi = np.array([-0.3, -0.5, -np.inf]), np.array([0.3, 0.4, np.inf])
    model = exact_network(a, b, lo, hi)
    u = 3 * rng.standard_normal(400)
    x = np.zeros((len(u) + 1, 3))
    for i, uk in enumerate(u):
        x[i + 1] = np.minimum(np.maximum(a @ x[i] + b[:, 0] * uk, lo), hi)
    assert (x[:, 0] == hi[0]).any() and (x[:, 1] == lo[1]).any()
    got = free_run(model, np.zeros(3), u)
    # the free third component integrates: its values grow to a few units, rounding with them
    assert np.max(np.abs(got - x)) <= EXACT_ATOL * 10


def test_exact_network_in_float32_is_close():
    a = math.exp(-0.1)
    model = exact_first_order(-a, 2 * (1 - a), -1.0, 1.0, dtype="float32")
    with torch.no_grad():
        y = model(torch.tensor([[0.5], [0.99]]), torch.tensor([[1.0], [1.0]]))
    ref = np.minimum(a * np.array([0.5, 0.99]) + 2 * (1 - a), 1.0)
    # float32 has a 6e-8 unit roundoff; a handful of operations on values of order 1
    assert np.max(np.abs(y.numpy()[:, 0] - ref)) <= 1e-6
