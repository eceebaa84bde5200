import math

import numpy as np
import pytest

from cosim.metrics import (LIMITER_BOUND_RTOL, band_label, compute_metrics, limiter_active,
                           settling_time)

TS = 0.01


def _grid(n):
    return np.arange(n + 1) * TS


def test_settling_of_exponential_decay_matches_analytic_crossing():
    # y = exp(-t/tau) leaves |y| > b for good at t* = tau ln(1/b); on the grid the settling time is
    # the first sample at or after t*.
    tau = 0.2
    t = _grid(300)
    y = np.exp(-t / tau)
    m = compute_metrics(t, y, np.zeros(300), np.zeros((301, 0), bool))
    for b in (0.02, 0.05):
        t_star = tau * math.log(1 / b)
        expected = math.ceil(t_star / TS - 1e-9) * TS
        # exact up to float rounding of the grid
        assert m["settling_time"][band_label(b)] == pytest.approx(expected, abs=1e-12)
    assert m["overshoot"] == 0.0
    assert m["peak"] == 1.0
    # IAE of exp(-t/tau) on [0, 3]: tau (1 - exp(-3/tau)); trapezoid error ~ TS^2/12 * tau^-1
    assert m["iae"] == pytest.approx(tau * (1 - math.exp(-3 / tau)), rel=1e-3)
    # ITAE: tau^2 (1 - (1 + T/tau) exp(-T/tau)), same quadrature tolerance
    assert m["itae"] == pytest.approx(tau**2 * (1 - (1 + 3 / tau) * math.exp(-3 / tau)), rel=1e-3)


def test_settling_is_last_exit_not_first_entry():
    t = _grid(10)
    y = np.array([1.0, 0.5, 0.01, 0.01, 0.3, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert settling_time(t, y, 0.02) == pytest.approx(5 * TS)
    assert settling_time(t, np.full(11, 0.01), 0.02) == 0.0
    y_end_out = y.copy()
    y_end_out[-1] = 0.5
    assert settling_time(t, y_end_out, 0.02) == math.inf


def test_overshoot_peak_and_negative_initial_deviation():
    t = _grid(4)
    # phi0 = -2: the peak of the same sign is -3, the excursion of opposite sign is +0.5
    y = np.array([-2.0, -3.0, 0.5, 0.1, 0.0])
    u = np.array([[1.0], [-4.0], [2.0], [0.0]])
    m = compute_metrics(t, y, u, np.zeros((5, 0), bool), bands=(0.1,))
    assert m["overshoot"] == pytest.approx(0.25)
    assert m["peak"] == -3.0
    assert m["max_abs_u"] == 4.0
    # the last exit from |y| <= 0.2 is at the sample with 0.5 (index 2)
    assert m["settling_time"]["10%"] == pytest.approx(3 * TS)
    assert m["settled"]["10%"]


def test_unsettled_run_and_explicit_y0():
    t = _grid(4)
    y = np.array([0.0, 0.5, 0.8, 0.9, 1.0])
    m = compute_metrics(t, y, np.zeros(4), np.zeros((5, 0), bool), y0=1.0)
    assert m["settling_time"]["2%"] == math.inf
    assert not m["settled"]["2%"]
    assert m["overshoot"] == 0.0


def test_limiter_time_and_hits():
    t = _grid(5)
    active = np.array([[0, 0], [1, 0], [1, 0], [0, 0], [0, 0], [0, 1]], bool)
    m = compute_metrics(t, np.linspace(1, 0, 6), np.zeros(5), active,
                        limiter_names=("gamma_limited", "p_limited"))
    # active at t[1] and t[2]: two intervals of TS; p only at the last sample: no interval
    assert m["limiter_time"]["gamma_limited"] == pytest.approx(2 * TS)
    assert m["limiter_time"]["p_limited"] == 0.0
    assert m["limiter_hit"] == {"gamma_limited": True, "p_limited": True}


def test_shape_errors_name_the_argument():
    t = _grid(4)
    with pytest.raises(ValueError, match="u must have"):
        compute_metrics(t, np.zeros(5), np.zeros(5), np.zeros((5, 0), bool))
    with pytest.raises(ValueError, match="limiter names"):
        compute_metrics(t, np.zeros(5), np.zeros(4), np.zeros((5, 1), bool), limiter_names=("a", "b"))


def test_limiter_activity_rule():
    # activity outputs: active when non-zero, whatever the bounds
    np.testing.assert_array_equal(
        limiter_active(np.array([-1, 0, 1, 0]), -5.0, 5.0, activity_output=True),
        [True, False, True, False])
    # a limited variable on [-20, 20] (range 40): active within 40e-6 of a bound, either side
    tol = LIMITER_BOUND_RTOL * 40.0
    x = np.array([[20.0, 20.0 - 0.5 * tol, 20.0 - 2 * tol, 0.0],
                  [-20.0, -20.0 + 0.5 * tol, -20.0 + 2 * tol, 25.0]])
    np.testing.assert_array_equal(limiter_active(x, -20.0, 20.0, activity_output=False),
                                  [[True, True, False, False], [True, True, False, True]])
    # a range below 1 unit keeps a tolerance of LIMITER_BOUND_RTOL units
    assert limiter_active(np.array([0.1 - 0.5 * LIMITER_BOUND_RTOL]), -0.1, 0.1,
                          activity_output=False)[0]


def test_one_activity_rule_in_the_code():
    """No module keeps its own bound tolerance: the rule lives in cosim.metrics alone."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for path in [*root.glob("cosim/*.py"), *root.glob("training/*.py")]:
        text = path.read_text()
        assert "_BOUND_RTOL" not in text.replace("LIMITER_BOUND_RTOL", ""), path.name


def test_batch_metrics_equal_the_single_run_ones():
    """compute_metrics_batch gives every run the value compute_metrics gives it, bit for bit,
    including the edge cases: y0 = 0, a run at zero throughout, one unsettled at the end."""
    from cosim.metrics import compute_metrics_batch

    rng = np.random.default_rng(0)
    m, n = 60, 300
    t = np.arange(n + 1) * 0.01
    y = np.cumsum(rng.normal(size=(m, n + 1)), axis=1) * 0.01 * np.exp(-5 * t * rng.random((m, 1)))
    y[0] = 0.0
    y[1, 0] = 0.0
    y[2, -1] = 5.0
    u = rng.normal(size=(m, n, 1))
    active = rng.random((m, n + 1, 2)) > 0.8
    single = [compute_metrics(t, y[i], u[i], active[i], limiter_names=("a", "b")) for i in range(m)]
    assert compute_metrics_batch(t, y, u, active, limiter_names=("a", "b")) == single
    assert math.isinf(single[2]["settling_time"]["2%"]) and single[0]["overshoot"] == 0.0
