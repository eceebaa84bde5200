"""The stability certificate: closed form against an independent computation, an unstable loop,
the MILP's counterexample, the folding of the trained networks into arrays."""

import math

import numpy as np
import pytest

from cosim.certificate import (ClosedLoop, PwaNetwork, certify_loop, check_level, inscribed_box,
                               linearize_loop)


def _linear_loop(A, B, K, u_max, lower=None, upper=None):
    A, B, K = np.atleast_2d(A), np.atleast_2d(B), np.atleast_2d(K)
    ctl = PwaNetwork((-K,), (np.zeros(K.shape[0]),))
    im = PwaNetwork((np.hstack([A, B]),), (np.zeros(A.shape[0]),))
    u = np.full(K.shape[0], float(u_max))
    return ClosedLoop(ctl, im, -u, u, output="clip", lower=lower, upper=upper)


def _lyapunov_kron(A0, Q):
    # P = Q + A0' P A0 by vec(A0' P A0) = (A0' kron A0') vec(P), column-major vec
    n = A0.shape[0]
    vec = np.linalg.solve(np.eye(n * n) - np.kron(A0.T, A0.T), Q.reshape(-1, order="F"))
    return vec.reshape(n, n, order="F")


def test_closed_form_matches_the_largest_ellipsoid_in_the_unsaturated_region():
    from scipy.optimize import minimize_scalar

    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    K = np.array([[4.0, 2.5]])
    loop = _linear_loop(A, B, K, u_max=2.0)
    q = np.array([1.0, 0.3])
    cert = certify_loop(loop, q=q, extend=False)
    # P solves the Lyapunov equation of the loop scaled by 1/lam, lam^2 = 1 - margin (1 - rho^2)
    rho = np.abs(np.linalg.eigvals(A - B @ K)).max()
    lam = math.sqrt(1 - 0.5 * (1 - rho**2))
    P_ref = _lyapunov_kron((A - B @ K) / lam, np.diag(q))
    # the ellipsoid touches the hyperplane K x = u_max first: minimize V on that line
    k = K[0]
    x_p = 2.0 * k / (k @ k)
    d = np.array([-k[1], k[0]])
    res = minimize_scalar(lambda t: (x_p + t * d) @ P_ref @ (x_p + t * d), bracket=(-1, 1),
                          tol=1e-12)
    assert cert.certified
    np.testing.assert_allclose(cert.P, P_ref, rtol=1e-9)   # two Lyapunov solvers, rounding only
    # 1e-6 is the acceptance figure; the line search converges far below it
    assert abs(cert.c0 - res.fun) <= 1e-6 * res.fun
    assert cert.rho == pytest.approx(np.abs(np.linalg.eigvals(A - B @ K)).max(), rel=1e-12)


def test_unstable_controller_is_not_certifiable():
    loop = _linear_loop([[1.2]], [[1.0]], [[0.1]], u_max=1.0)
    cert = certify_loop(loop)
    assert not cert.certified
    assert cert.rho == pytest.approx(1.1, rel=1e-12)
    assert "not stable" in cert.reason
    assert cert.to_dict()["inscribed_box"] is None


def _planted():
    # x+ = 1.2 x + clip(-0.7 x, -1, 1): linear inside |x| <= 1/0.7, then x+ = 1.2 x - 1, which
    # meets |x+| <= lam |x| up to x = 1 / (1.2 - lam): the largest certifiable level is known
    loop = _linear_loop([[1.2]], [[1.0]], [[0.7]], u_max=1.0)
    cert = certify_loop(loop, q=[1.0], margin=0.5, extend=False)
    p, lam = cert.P[0, 0], math.sqrt(cert.lam2)
    return loop, cert, p * (1.0 / (1.2 - lam)) ** 2, lam


def test_milp_finds_the_planted_counterexample_when_c_is_too_large():
    loop, cert, c_true, lam = _planted()
    from cosim.certificate import region_facets

    a, b, _ = region_facets(loop, linearize_loop(loop), math.inf)
    bad = check_level(loop, cert.P, 2.0 * c_true, cert.lam2, exclude=(a, b))
    assert bad.status == "counterexample"
    x = float(bad.x[0])
    # beyond the known boundary, and the decrease fails on the exact loop there
    assert abs(x) > 1.0 / (1.2 - lam)
    assert bad.delta >= 0
    assert float(loop.step([[x]])[0, 0]) ** 2 > cert.lam2 * x * x
    good = check_level(loop, cert.P, 0.8 * c_true, cert.lam2, exclude=(a, b))
    assert good.status == "certified" and good.bound < 0


def test_extension_converges_to_the_known_level_from_below():
    loop, cert0, c_true, _ = _planted()
    cert = certify_loop(loop, q=[1.0], margin=0.5, bisections=10)
    assert cert.c0 == pytest.approx(cert0.P[0, 0] / 0.49, rel=1e-12)
    # sound: never above the true level; the chord and tangent bounds (grid 24) cost a few %
    assert 0.95 * c_true <= cert.c <= c_true
    assert cert.counterexample is not None
    assert cert.counterexample["level"] >= c_true * (1 - 1e-9)


@pytest.mark.slow
def test_parallel_search_examines_the_same_levels_as_the_serial_one():
    loop, _, c_true, _ = _planted()
    serial = certify_loop(loop, q=[1.0], margin=0.5, bisections=3)
    parallel = certify_loop(loop, q=[1.0], margin=0.5, bisections=3, workers=2)
    assert [ch.c for ch in parallel.checks] == [ch.c for ch in serial.checks]
    assert [ch.status for ch in parallel.checks] == [ch.status for ch in serial.checks]
    assert parallel.c == serial.c and 0.9 * c_true <= parallel.c <= c_true


def test_tanh_output_closed_form_decreases_on_its_ellipsoid():
    # a plant with a tanh-bounded controller: the sector bound makes c0 finite; samples of the
    # exact loop in the ellipsoid must all decrease at the required rate
    A = np.array([[1.0, 0.1], [0.0, 0.98]])
    B = np.array([[0.0], [0.1]])
    K = np.array([[0.5, 0.8]])
    ctl = PwaNetwork((-K,), (np.zeros(1),))
    im = PwaNetwork((np.hstack([A, B]),), (np.zeros(2),))
    loop = ClosedLoop(ctl, im, np.array([-2.0]), np.array([2.0]), output="tanh")
    cert = certify_loop(loop, extend=False)
    assert cert.certified and 0 < cert.theta < 1 and np.isfinite(cert.s_bar)
    rng = np.random.default_rng(0)
    L = np.linalg.cholesky(np.linalg.inv(cert.P))
    d = rng.normal(size=(4000, 2))
    x = (d / np.linalg.norm(d, axis=1, keepdims=True)) * np.sqrt(rng.random((4000, 1)))
    x = math.sqrt(cert.c0) * x @ L.T
    xp = loop.step(x)
    v = np.einsum("ij,jk,ik->i", x, cert.P, x)
    vp = np.einsum("ij,jk,ik->i", xp, cert.P, xp)
    assert np.all(v <= cert.c0 * (1 + 1e-12))
    assert np.all(vp <= cert.lam2 * v + 1e-12 * cert.c0)


def test_inscribed_box_of_a_diagonal_ellipsoid():
    P = np.diag([4.0, 1.0, 0.25])
    # half-widths 1/sqrt(p_i) scaled by sqrt(c/n): each corner then has V = c exactly
    np.testing.assert_allclose(inscribed_box(P, 3.0), [0.5, 1.0, 2.0], rtol=1e-12)


def test_loop_from_models_matches_the_training_rollout():
    torch = pytest.importorskip("torch")
    from cosim.certificate import loop_from_models
    from cosim.training.controller import Controller
    from cosim.training.imitator import Imitator
    from cosim.training.structure import Structure

    torch.manual_seed(0)
    ctl = Controller(3, 1, u_min=[-2.0], u_max=[3.0], state_scale=[1.0, 2.0, 0.5], hidden=(6, 4))
    im = Imitator(Structure("state", 3, 1, 3, (8,), linear=3, residual=True))
    with torch.no_grad():
        im.state_shift.copy_(torch.tensor([0.1, -0.2, 0.0]))
        im.state_scale.copy_(torch.tensor([1.5, 0.7, 2.0]))
        im.input_scale.copy_(torch.tensor([2.0]))
        im.output_scale.copy_(torch.tensor([0.3, 0.2, 0.1]))
        im.output_shift.copy_(torch.tensor([0.01, 0.0, -0.02]))
    lower, upper = np.array([-0.5, -np.inf, -1.0]), np.array([0.5, np.inf, 1.0])
    loop = loop_from_models(ctl, im, lower=lower, upper=upper)
    x = np.random.default_rng(1).uniform(-1, 1, size=(200, 3))
    with torch.no_grad():
        xt = torch.as_tensor(x)
        u = ctl(xt)
        f0 = im(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))
        ref = torch.clamp(im(xt, u) - f0, torch.as_tensor(lower), torch.as_tensor(upper)).numpy()
    # float64 both ways: the folded arrays reorder sums only
    np.testing.assert_allclose(loop.control(x), u.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(loop.step(x), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(loop.offset, f0.numpy()[0], rtol=1e-12)


def _random_loop(seed: int, hidden: int = 6) -> ClosedLoop:
    # a stable 3-state plant with a small residual network and a random leaky-ReLU controller:
    # MILPs that branch (unlike the 1-state planted loop, solved at the root)
    rng = np.random.default_rng(seed)
    n = 3
    A = 0.85 * np.eye(n) + 0.05 * rng.normal(size=(n, n))
    B = 0.1 * rng.normal(size=(n, 1))
    ctl = PwaNetwork((rng.normal(size=(hidden, n)), 0.2 * rng.normal(size=(1, hidden))),
                     (0.2 * rng.normal(size=hidden), np.zeros(1)), 0.01)
    im = PwaNetwork((rng.normal(size=(hidden, n + 1)), 0.02 * rng.normal(size=(n, hidden))),
                    (0.2 * rng.normal(size=hidden), np.zeros(n)), 0.01, skip=np.hstack([A, B]))
    ctl = ctl.shifted(ctl.forward(np.zeros(n))[0])
    im = im.shifted(im.forward(np.zeros(n + 1))[0])
    return ClosedLoop(ctl, im, -np.ones(1), np.ones(1), output="clip")


def test_node_limit_gives_the_same_outcome_every_time_and_the_time_limit_is_reported():
    loop = _random_loop(3)
    cert = certify_loop(loop, extend=False)
    assert cert.certified
    first, second = (check_level(loop, cert.P, 4.0 * cert.c0, cert.lam2, grid=4, node_limit=3)
                     for _ in range(2))
    # the work limit, not the clock, ends the search: the same nodes, bound and maximizer
    assert first.stopped == second.stopped == "node limit"
    assert first.nodes == second.nodes == 3
    assert (first.status, first.bound) == (second.status, second.bound)
    np.testing.assert_array_equal(first.x, second.x)
    timed = check_level(loop, cert.P, 4.0 * cert.c0, cert.lam2, grid=4, time_limit=1e-6)
    assert timed.stopped == "time limit" and timed.status == "inconclusive"
