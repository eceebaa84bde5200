"""A quadratic Lyapunov certificate for the closed loop controller -> imitator (numpy and scipy).

Both networks are piecewise affine (ReLU or leaky-ReLU hidden layers, affine output layers), so
the loop ``x+ = F(x) = clip(f(x, phi(s(x))), lower, upper)`` is piecewise affine except for the
controller's output bound ``phi``: a hard clip (``"clip"``, piecewise affine) or the trained
network's ``u = side * tanh(s)`` (``"tanh"``), which is handled exactly by sector and chord bounds
(below). ``s(x)`` is the controller's raw output, zero at the origin; ``f`` the imitator with its
offset ``f(0, 0)`` removed, so that the origin, the plant's equilibrium, is the loop's (the offset is
imitator error: it goes into the plant's error budget, docs/design.md).

What is computed (``certify_loop``):

1. The activation patterns of both networks at the origin and the linearization there,
   ``A0 = A + B diag(phi'(0)) k``, and its spectral radius. ``rho >= 1``: not certifiable.
2. The required decrease: ``V(F(x)) <= lam^2 V(x)`` with ``lam^2 = 1 - margin (1 - rho^2)``
   (``rho^2`` is the best rate any quadratic V can approach for the linear loop); ``margin`` in
   (0, 1), default 0.5. ``lam < 1`` is what the plant's error bound is measured against.
3. ``P`` from the discrete Lyapunov equation of the loop scaled by 1/lam, ``(A0/lam)' P (A0/lam) -
   P = -Q``, so that ``A0' P A0 - lam^2 P = -lam^2 Q < 0`` for every ``Q > 0``; ``Q =
   diag(exp(theta)) / scale^2`` with ``theta`` (n_x numbers) chosen by Nelder-Mead to maximize the
   volume of the closed-form certified ellipsoid (``log det(c0 P^-1)``), unless ``q`` is given.
4. The closed form ``c0``: the largest ellipsoid ``{x' P x <= c0}`` inside the region ``R0`` where
   both networks keep the origin's pattern, the state clamp is inactive and (clip) the output is
   unsaturated or (tanh) ``|s| <= s_bar``. In ``R0`` the loop is ``x+ = (A + B diag(g) k) x`` with
   the gain ``g = phi(s)/s`` in ``[theta_a side, side]`` (tanh: ``tanh(s)/s >= theta_a`` for
   ``|s| <= s_bar``; clip: ``g = 1``); ``V(x+) - lam^2 V(x)`` is convex in ``g``, so the decrease
   holds on R0 iff ``A_g' P A_g <= lam^2 P`` at the vertices of the gain box. ``theta_a`` is the
   smallest sector slope for which that holds (bisection, 1e-12), ``s_bar`` solves
   ``tanh(s)/s = theta_a``. R0 is a polytope ``{a_j' x <= b_j}`` (the imitator's constraints hold
   at both gain vertices, being linear in u), and ``c0 = min_j b_j^2 / (a_j' P^-1 a_j)``.
5. The verified extension ``c >= c0``: a mixed-integer linear program (scipy ``milp``, HiGHS)
   maximizes an upper bound of ``V(F(x)) - lam^2 V(x)`` over ``{x' P x <= c}`` outside R0, the
   networks encoded exactly with one binary per neuron whose sign is not fixed on the box around
   the ellipsoid (big-M from interval bounds), the clips exactly, ``tanh`` between its chord
   interpolant and that plus/minus its exact largest chord error, ``V(x) = |L' x|^2`` under-estimated
   by tangents and ``V(x+) = |L' x+|^2`` over-estimated by chords (SOS2). Bound ``< -tol``:
   certified at c. Otherwise the maximizer is evaluated on the exact loop: a decrease failure there is
   a counterexample. Bisection on ``log c`` between certified and refuted levels; the result is the
   largest certified level, never a sampled one.

Shapes: states (n_x,) or (batch, n_x) in physical units; weights ``W`` (n_out, n_in).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from cosim.errors import CosimError

__all__ = [
    "CertificateError",
    "PwaNetwork",
    "ClosedLoop",
    "Certificate",
    "LevelCheck",
    "loop_from_models",
    "linearize_loop",
    "closed_form_level",
    "check_level",
    "certify_loop",
    "inscribed_box",
    "bound_plant_error",
]

# HiGHS's own tolerances (scipy does not expose them): primal feasibility 1e-7, integrality 1e-6;
# a level counts as certified only when the MILP's upper bound on max (V(x+) - lam^2 V(x)) is below
# -_BOUND_TOL * c, which keeps those tolerances from deciding the outcome.
_BOUND_TOL = 1e-6


class CertificateError(CosimError):
    """The loop cannot be certified as given (no equilibrium at the origin, bad shapes)."""


@dataclass(frozen=True)
class PwaNetwork:
    """An MLP ``y = W_L a_{L-1} + b_L``, ``a_l = act(W_l a_{l-1} + b_l)``, ``act(h) = max(h,
    slope h)`` (slope 0: ReLU, 0.01: leaky ReLU); plus ``skip @ v`` (a residual path, or None).
    ``weights[l]`` (n_out, n_in), ``biases[l]`` (n_out,); no hidden layer: affine."""

    weights: tuple
    biases: tuple
    slope: float = 0.0
    skip: np.ndarray | None = None

    @property
    def n_in(self) -> int:
        return self.weights[0].shape[1]

    @property
    def n_out(self) -> int:
        return self.weights[-1].shape[0]

    def forward(self, v: np.ndarray) -> np.ndarray:
        """(batch, n_in) -> (batch, n_out)."""
        v = np.atleast_2d(np.asarray(v, dtype=float))
        a = v
        for W, b in zip(self.weights[:-1], self.biases[:-1]):
            h = a @ W.T + b
            a = np.maximum(h, self.slope * h)
        y = a @ self.weights[-1].T + self.biases[-1]
        return y if self.skip is None else y + v @ self.skip.T

    def pattern(self, v: np.ndarray) -> list[np.ndarray]:
        """Sign pattern (pre-activation > 0) of each hidden layer at the single input ``v``."""
        a = np.asarray(v, dtype=float).reshape(1, -1)
        out = []
        for W, b in zip(self.weights[:-1], self.biases[:-1]):
            h = a @ W.T + b
            out.append(h[0] > 0)
            a = np.maximum(h, self.slope * h)
        return out

    def affine_at(self, pattern: list[np.ndarray]):
        """With the hidden patterns fixed: ``(M, m, pre)``, y = M v + m, and per hidden layer the
        pre-activations as (C, d), h = C v + d."""
        M = np.eye(self.n_in)
        m = np.zeros(self.n_in)
        pre = []
        for (W, b), p in zip(zip(self.weights[:-1], self.biases[:-1]), pattern):
            C, d = W @ M, W @ m + b
            pre.append((C, d))
            gain = np.where(p, 1.0, self.slope)
            M, m = gain[:, None] * C, gain * d
        M, m = self.weights[-1] @ M, self.weights[-1] @ m + self.biases[-1]
        if self.skip is not None:
            M = M + self.skip
        return M, m, pre

    def shifted(self, offset: np.ndarray) -> "PwaNetwork":
        """The same network minus the constant ``offset`` (n_out,) on its output."""
        biases = list(self.biases)
        biases[-1] = biases[-1] - np.asarray(offset, dtype=float)
        return PwaNetwork(tuple(self.weights), tuple(biases), self.slope, self.skip)


@dataclass(frozen=True)
class ClosedLoop:
    """``x+ = clip(imitator([x, u]), lower, upper)``, ``u = phi(controller(x))``.

    ``output``: ``"clip"`` (u = clip(s, u_min, u_max)) or ``"tanh"`` (u = u_max tanh(s) for s >= 0,
    -u_min tanh(s) below). ``lower``/``upper`` (n_x,), +-inf for the free states. ``offset`` is the
    imitator's f(0, 0) that was removed (reported, not used)."""

    controller: PwaNetwork
    imitator: PwaNetwork
    u_min: np.ndarray
    u_max: np.ndarray
    output: str = "tanh"
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    offset: np.ndarray | None = None
    state_names: tuple = ()

    @property
    def n_x(self) -> int:
        return self.controller.n_in

    @property
    def n_u(self) -> int:
        return self.controller.n_out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.n_x
        lo = np.full(n, -np.inf) if self.lower is None else np.asarray(self.lower, dtype=float)
        hi = np.full(n, np.inf) if self.upper is None else np.asarray(self.upper, dtype=float)
        return lo, hi

    def phi(self, s: np.ndarray) -> np.ndarray:
        if self.output == "clip":
            return np.clip(s, self.u_min, self.u_max)
        if self.output == "tanh":
            return np.where(s >= 0, self.u_max, -self.u_min) * np.tanh(s)
        raise CertificateError(f"unknown controller output {self.output!r}; 'clip' or 'tanh'")

    def control(self, x: np.ndarray) -> np.ndarray:
        """(batch, n_x) -> u (batch, n_u)."""
        return self.phi(self.controller.forward(x))

    def step(self, x: np.ndarray) -> np.ndarray:
        """(batch, n_x) -> x+ (batch, n_x)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        nxt = self.imitator.forward(np.hstack([x, self.control(x)]))
        lo, hi = self.bounds()
        return np.clip(nxt, lo, hi)

    def sides(self) -> tuple[np.ndarray, np.ndarray]:
        """Output slope at 0 on each side (n_u each): phi'(0-) and phi'(0+)."""
        if self.output == "clip":
            one = np.ones(self.n_u)
            return one, one
        return -np.asarray(self.u_min, dtype=float), np.asarray(self.u_max, dtype=float)


def _numpy(t) -> np.ndarray:
    return np.asarray(t.detach().cpu().numpy() if hasattr(t, "detach") else t, dtype=float)


def loop_from_models(controller, imitator, *, lower=None, upper=None,
                     state_names: Sequence[str] = ()) -> ClosedLoop:
    """The closed loop of a ``cosim.training`` controller and state-mode imitator (duck-typed:
    their ``net`` layers and buffers are read as arrays; torch is not imported here).

    The controller's input scaling is folded into its first layer and its value at the origin
    subtracted (``zero_at_origin``); the imitator's normalization and its linear layer are folded
    into its first hidden layer, the residual path becomes ``skip``, and ``f(0, 0)`` is removed.
    ``lower``/``upper``: the limiter clamp of the predicted states (as the training rollouts)."""
    layers = [m for m in controller.net if hasattr(m, "weight")]
    acts = [m for m in controller.net if not hasattr(m, "weight")]
    slope = float(getattr(acts[0], "negative_slope", 0.0)) if acts else 0.0
    if controller.activation not in ("leaky_relu", "relu"):
        raise CertificateError(f"a {controller.activation} controller is not piecewise affine")
    if getattr(controller, "n_ref", 0):
        raise CertificateError("certify a regulation controller (a tracking one: fix the reference)")
    Ws = [_numpy(m.weight) for m in layers]
    bs = [_numpy(m.bias) for m in layers]
    Ws[0] = Ws[0] / _numpy(controller.state_scale)[None, :]
    ctl = PwaNetwork(tuple(Ws), tuple(bs), slope)
    if getattr(controller, "zero_at_origin", True):
        ctl = ctl.shifted(ctl.forward(np.zeros(ctl.n_in))[0])
        output = "tanh"
    else:
        raise CertificateError("the certificate needs a controller with zero_at_origin")

    s = imitator.structure
    if s.mode != "state":
        raise CertificateError("certify a state-mode imitator")
    shift = np.concatenate([_numpy(imitator.state_shift), _numpy(imitator.input_shift)])
    scale = np.concatenate([_numpy(imitator.state_scale), _numpy(imitator.input_scale)])
    lin = [m for m in imitator.net if hasattr(m, "weight")]
    Ws = [_numpy(m.weight) for m in lin]
    bs = [np.zeros(Ws[0].shape[0]) if m.bias is None else _numpy(m.bias) for m in lin]
    # v -> (v - shift) / scale, then the bias-free linear layer: one affine map into the first ReLUs
    W0 = Ws[0] / scale[None, :]
    b0 = bs[0] - W0 @ shift
    if s.linear:
        W1, b1 = Ws[1] @ W0, Ws[1] @ b0 + bs[1]
        Ws, bs = [W1] + Ws[2:], [b1] + bs[2:]
    else:
        Ws, bs = [W0] + Ws[1:], [b0] + bs[1:]
    out_scale, out_shift = _numpy(imitator.output_scale), _numpy(imitator.output_shift)
    Ws[-1] = out_scale[:, None] * Ws[-1]
    bs[-1] = out_scale * bs[-1] + out_shift
    n_x, n_u = s.n_state, s.n_input
    skip = np.hstack([np.eye(n_x), np.zeros((n_x, n_u))]) if s.residual else None
    im = PwaNetwork(tuple(Ws), tuple(bs), 0.0, skip)
    offset = im.forward(np.zeros(n_x + n_u))[0]
    return ClosedLoop(ctl, im.shifted(offset), _numpy(controller.u_min), _numpy(controller.u_max),
                      output=output, lower=lower, upper=upper, offset=offset,
                      state_names=tuple(state_names))


# linearization and the closed form -------------------------------------------------------------


@dataclass(frozen=True)
class Linearization:
    """The loop at the origin: ``A`` (n_x, n_x), ``B`` (n_x, n_u) of the imitator with its pattern,
    ``k`` (n_u, n_x) the controller's raw-output Jacobian, ``A0`` the loop matrix, ``rho`` its
    spectral radius, the patterns and the smallest |pre-activation| at 0 (0: the origin lies on a
    region boundary)."""

    A: np.ndarray
    B: np.ndarray
    k: np.ndarray
    A0: np.ndarray
    rho: float
    controller_pattern: list
    imitator_pattern: list
    tie: float


def linearize_loop(loop: ClosedLoop) -> Linearization:
    """Linearization of ``loop`` at the origin (an equilibrium: raises otherwise)."""
    n_x, n_u = loop.n_x, loop.n_u
    x0 = np.zeros(n_x)
    f0 = loop.step(x0)[0]
    if np.abs(f0).max() > 1e-9 * max(1.0, np.abs(loop.imitator.biases[-1]).max()):
        raise CertificateError(f"the origin is not an equilibrium of the loop: F(0) = {f0.tolist()}")
    lo, hi = loop.bounds()
    if np.any(lo >= 0) or np.any(hi <= 0):
        raise CertificateError("the state clamp must contain the origin strictly")
    pc = loop.controller.pattern(x0)
    k, _, pre_c = loop.controller.affine_at(pc)
    v0 = np.zeros(n_x + n_u)
    pi = loop.imitator.pattern(v0)
    M, _, pre_i = loop.imitator.affine_at(pi)
    A, B = M[:, :n_x], M[:, n_x:]
    lo_side, hi_side = loop.sides()
    # a kink of phi at 0 (unequal sides): both one-sided slopes are vertices of the gain box
    g0 = hi_side
    A0 = A + B @ np.diag(g0) @ k
    rho = float(np.abs(np.linalg.eigvals(A0)).max())
    if not np.allclose(lo_side, hi_side):
        rho = max(rho, float(np.abs(np.linalg.eigvals(A + B @ np.diag(lo_side) @ k)).max()))
    ties = [np.abs(d).min() for _, d in pre_c + pre_i if d.size]
    return Linearization(A, B, k, A0, rho, pc, pi, float(min(ties)) if ties else math.inf)


def _gain_vertices(loop: ClosedLoop, theta: float) -> list[np.ndarray]:
    """Vertices of the gain box diag(g), u = g s, on the region |s| <= s_bar(theta)."""
    lo_side, hi_side = loop.sides()
    ranges = []
    for j in range(loop.n_u):
        lo = theta * min(lo_side[j], hi_side[j])
        hi = max(lo_side[j], hi_side[j])
        ranges.append(sorted({lo, hi}))
    return [np.array(v) for v in itertools.product(*ranges)]


def _decreases(lin: Linearization, P: np.ndarray, lam2: float, gains) -> bool:
    for g in gains:
        Ag = lin.A + lin.B @ np.diag(g) @ lin.k
        if np.linalg.eigvalsh(Ag.T @ P @ Ag - lam2 * P).max() > 0:
            return False
    return True


def _sector_slope(loop: ClosedLoop, lin: Linearization, P: np.ndarray, lam2: float) -> float:
    """The smallest theta in [0, 1] such that the decrease holds for every gain in the box:
    the feasible theta form an interval ending at 1 (the condition is convex in the gain). NaN
    when it fails at the linearization's own gain (theta = 1)."""
    if not _decreases(lin, P, lam2, _gain_vertices(loop, 1.0)):
        return math.nan
    if loop.output == "clip":
        return 1.0
    if _decreases(lin, P, lam2, _gain_vertices(loop, 0.0)):
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if _decreases(lin, P, lam2, _gain_vertices(loop, mid)):
            hi = mid
        else:
            lo = mid
    return hi


def _tanh_sector_inverse(theta: float) -> float:
    """s_bar with tanh(s_bar)/s_bar = theta (s_bar = inf for theta = 0); rounded down."""
    if theta <= 0:
        return math.inf
    if theta >= 1:
        return 0.0
    lo, hi = 0.0, 1.0
    while math.tanh(hi) / hi > theta:
        hi *= 2.0
    while hi - lo > 1e-13 * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if math.tanh(mid) / mid > theta:
            lo = mid
        else:
            hi = mid
    return lo


def region_facets(loop: ClosedLoop, lin: Linearization, s_bar: float):
    """R0 as (a (m, n_x), b (m,)), R0 = {x: a x <= b}, with the names of its constraints."""
    rows, rhs, names = [], [], []

    def add(a, b, name):
        rows.append(np.asarray(a, dtype=float))
        rhs.append(float(b))
        names.append(name)

    _, _, pre_c = loop.controller.affine_at(lin.controller_pattern)
    for li, ((C, d), p) in enumerate(zip(pre_c, lin.controller_pattern)):
        for j in range(len(d)):
            sign = -1.0 if p[j] else 1.0
            add(sign * C[j], -sign * d[j], f"controller layer {li} neuron {j}")
    k = lin.k
    for j in range(loop.n_u):
        if loop.output == "clip":
            add(k[j], loop.u_max[j], f"u[{j}] at its upper limit")
            add(-k[j], -loop.u_min[j], f"u[{j}] at its lower limit")
        elif math.isfinite(s_bar):
            add(k[j], s_bar, f"u[{j}] sector")
            add(-k[j], s_bar, f"u[{j}] sector")
    _, _, pre_i = loop.imitator.affine_at(lin.imitator_pattern)
    theta = _sector_theta(s_bar) if loop.output == "tanh" else 1.0
    lo, hi = loop.bounds()
    n_x = loop.n_x
    for g in _gain_vertices(loop, theta):
        Kg = np.diag(g) @ k
        for li, ((C, d), p) in enumerate(zip(pre_i, lin.imitator_pattern)):
            Cx = C[:, :n_x] + C[:, n_x:] @ Kg
            for j in range(len(d)):
                sign = -1.0 if p[j] else 1.0
                add(sign * Cx[j], -sign * d[j], f"imitator layer {li} neuron {j}")
        Ag = lin.A + lin.B @ Kg
        for i in range(n_x):
            if math.isfinite(hi[i]):
                add(Ag[i], hi[i], f"state {i} clamp (upper)")
            if math.isfinite(lo[i]):
                add(-Ag[i], -lo[i], f"state {i} clamp (lower)")
    a = np.array(rows).reshape(-1, n_x)
    b = np.array(rhs)
    # a facet whose normal vanishes is no constraint when b >= 0 (a neuron that does not see x)
    keep = np.linalg.norm(a, axis=1) > 0
    if np.any(~keep & (b < 0)):
        raise CertificateError("the origin lies outside its own activation region")
    return a[keep], b[keep], [n for n, kp in zip(names, keep) if kp]


def _sector_theta(s_bar: float) -> float:
    if not math.isfinite(s_bar):
        return 0.0
    return 1.0 if s_bar == 0 else math.tanh(s_bar) / s_bar


def closed_form_level(a: np.ndarray, b: np.ndarray, P: np.ndarray) -> tuple[float, int]:
    """Largest c with {x' P x <= c} inside {a x <= b}: min_j b_j^2 / (a_j' P^-1 a_j) over the
    facets (b_j > 0); 0 when the origin is on a facet. Returns (c, index of the binding facet)."""
    if len(b) == 0:
        return math.inf, -1
    Pinv = np.linalg.inv(P)
    denom = np.einsum("ij,jk,ik->i", a, Pinv, a)
    levels = np.where(b > 0, b**2 / denom, 0.0)
    j = int(np.argmin(levels))
    return float(levels[j]), j


def _lyapunov(A0: np.ndarray, Q: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_discrete_lyapunov

    P = solve_discrete_lyapunov(A0.T, Q)
    return 0.5 * (P + P.T)


def _q_min(P: np.ndarray, Q: np.ndarray) -> float:
    from scipy.linalg import eigh

    return float(eigh(Q, P, eigvals_only=True).min())


def _rate(lin: Linearization, margin: float) -> float:
    return 1.0 - margin * (1.0 - lin.rho**2)


def _closed_form(loop, lin, P, Q, margin):
    q_min = _q_min(P, Q)
    lam2 = _rate(lin, margin)
    theta = _sector_slope(loop, lin, P, lam2)
    empty = {"lam2": lam2, "q_min": q_min, "theta": theta, "s_bar": math.nan,
             "a": np.zeros((0, loop.n_x)), "b": np.zeros(0), "names": [], "c0": 0.0,
             "binding": "the linear loop misses the required decrease in this P"}
    if math.isnan(theta):
        return empty
    s_bar = _tanh_sector_inverse(theta) if loop.output == "tanh" else math.inf
    a, b, names = region_facets(loop, lin, s_bar)
    c0, j = closed_form_level(a, b, P)
    return {"lam2": lam2, "q_min": q_min, "theta": theta, "s_bar": s_bar, "a": a, "b": b,
            "names": names, "c0": c0, "binding": names[j] if j >= 0 else ""}


def _optimize_q(loop, lin, scale, margin, iterations):
    """theta (log diagonal of Q in scaled coordinates) maximizing log det(c0 P^-1)."""
    from scipy.optimize import minimize

    n = loop.n_x

    lam = math.sqrt(_rate(lin, margin))

    def objective(t):
        Q = np.diag(np.exp(t) / scale**2)
        try:
            P = _lyapunov(lin.A0 / lam, Q)
            cf = _closed_form(loop, lin, P, Q, margin)
        except (np.linalg.LinAlgError, CertificateError):
            return 1e6
        if not cf["c0"] > 0 or not np.all(np.linalg.eigvalsh(P) > 0):
            return 1e6
        return -(n * math.log(cf["c0"]) - np.linalg.slogdet(P)[1])

    t0 = np.zeros(n)
    res = minimize(objective, t0, method="Nelder-Mead",
                   options={"maxiter": iterations, "xatol": 1e-4, "fatol": 1e-8})
    return res.x if res.fun < objective(t0) else t0


# the mixed-integer check -------------------------------------------------------------------------


class _Milp:
    """Collects variables (bounds, integrality) and sparse rows lb <= a x <= ub for scipy milp."""

    def __init__(self):
        self.lb, self.ub, self.integer = [], [], []
        self.rows, self.rlo, self.rhi = [], [], []
        self.cost = {}

    def var(self, lo, hi, integer=False) -> int:
        self.lb.append(float(lo))
        self.ub.append(float(hi))
        self.integer.append(1 if integer else 0)
        return len(self.lb) - 1

    def vars(self, lo, hi, integer=False) -> list[int]:
        return [self.var(a, b, integer) for a, b in zip(lo, hi)]

    def row(self, coeffs: dict, lo=-np.inf, hi=np.inf) -> None:
        self.rows.append(coeffs)
        self.rlo.append(lo)
        self.rhi.append(hi)

    def eq(self, coeffs: dict, value: float) -> None:
        self.row(coeffs, value, value)

    def solve(self, time_limit: float):
        from scipy.optimize import Bounds, LinearConstraint, milp
        from scipy.sparse import coo_matrix

        n = len(self.lb)
        r, c, v = [], [], []
        for i, coeffs in enumerate(self.rows):
            for j, a in coeffs.items():
                if a != 0:
                    r.append(i)
                    c.append(j)
                    v.append(a)
        A = coo_matrix((v, (r, c)), shape=(len(self.rows), n)).tocsr()
        cost = np.zeros(n)
        for j, a in self.cost.items():
            cost[j] += a
        return milp(cost, constraints=LinearConstraint(A, self.rlo, self.rhi),
                    integrality=np.array(self.integer), bounds=Bounds(self.lb, self.ub),
                    options={"time_limit": time_limit, "mip_rel_gap": 1e-6, "presolve": True})


def _interval_affine(W, b, lo, hi):
    Wp, Wn = np.maximum(W, 0), np.minimum(W, 0)
    return Wp @ lo + Wn @ hi + b, Wp @ hi + Wn @ lo + b


def _encode_network(m: _Milp, net: PwaNetwork, v: list[int], lo, hi, first=None):
    """Exact big-M encoding of ``net`` on inputs ``v`` with bounds [lo, hi]; returns the output
    variables, their bounds and the binaries of each hidden layer (None where the sign is fixed).
    ``first``: (lo, hi) of the first layer's pre-activations when tighter ones are known; also
    returned: the bounds of the last hidden layer's outputs (``hidden``)."""
    a_vars, a_lo, a_hi = v, np.asarray(lo), np.asarray(hi)
    binaries = []
    for li, (W, b) in enumerate(zip(net.weights[:-1], net.biases[:-1])):
        h_lo, h_hi = _interval_affine(W, b, a_lo, a_hi)
        if li == 0 and first is not None:
            h_lo, h_hi = np.maximum(h_lo, first[0]), np.minimum(h_hi, first[1])
        h = m.vars(h_lo, h_hi)
        for j in range(len(b)):
            m.eq({h[j]: -1.0, **_lin(W[j], a_vars)}, -b[j])
        s = net.slope
        out, layer_bins = [], []
        n_lo = np.where(h_lo >= 0, h_lo, s * h_lo)
        n_hi = np.where(h_hi >= 0, h_hi, s * h_hi)
        for j in range(len(b)):
            y = m.var(min(n_lo[j], n_hi[j]), max(n_lo[j], n_hi[j]))
            if h_lo[j] >= 0:
                m.eq({y: 1.0, h[j]: -1.0}, 0.0)
                layer_bins.append(None)
            elif h_hi[j] <= 0:
                m.eq({y: 1.0, h[j]: -s}, 0.0)
                layer_bins.append(None)
            else:
                d = m.var(0, 1, integer=True)
                L, U = h_lo[j], h_hi[j]
                m.row({y: 1.0, h[j]: -1.0}, lo=0.0)
                m.row({y: 1.0, h[j]: -s}, lo=0.0)
                m.row({y: 1.0, h[j]: -1.0, d: -(1 - s) * L}, hi=-(1 - s) * L)
                m.row({y: 1.0, h[j]: -s, d: -(1 - s) * U}, hi=0.0)
                m.row({h[j]: 1.0, d: L}, lo=L)
                m.row({h[j]: 1.0, d: -U}, hi=0.0)
                layer_bins.append(d)
            out.append(y)
        binaries.append(layer_bins)
        a_vars, a_lo, a_hi = out, np.minimum(n_lo, n_hi), np.maximum(n_lo, n_hi)
    W, b = net.weights[-1], net.biases[-1]
    y_lo, y_hi = _interval_affine(W, b, a_lo, a_hi)
    if net.skip is not None:
        s_lo, s_hi = _interval_affine(net.skip, np.zeros(net.skip.shape[0]), np.asarray(lo),
                                      np.asarray(hi))
        y_lo, y_hi = y_lo + s_lo, y_hi + s_hi
    y = m.vars(y_lo, y_hi)
    for j in range(len(b)):
        coeffs = {y[j]: -1.0, **_lin(W[j], a_vars)}
        if net.skip is not None:
            for k, c in _lin(net.skip[j], v).items():
                coeffs[k] = coeffs.get(k, 0.0) + c
        m.eq(coeffs, -b[j])
    return y, y_lo, y_hi, (binaries, a_lo, a_hi)


def _lin(w, variables) -> dict:
    return {var: float(c) for var, c in zip(variables, w) if c != 0}


def _encode_clip(m: _Milp, s: int, s_lo: float, s_hi: float, lo: float, hi: float):
    """y = clip(s, lo, hi) exactly; returns (y, y_lo, y_hi)."""
    if s_lo >= lo and s_hi <= hi:
        return s, s_lo, s_hi
    y_lo, y_hi = min(max(s_lo, lo), hi), max(min(s_hi, hi), lo)
    y = m.var(y_lo, y_hi)
    if s_hi <= lo or s_lo >= hi:
        m.eq({y: 1.0}, lo if s_hi <= lo else hi)
        return y, y_lo, y_hi
    bh = m.var(0, 1, integer=True) if s_hi > hi else None
    bl = m.var(0, 1, integer=True) if s_lo < lo else None
    top = hi if bh is not None else s_hi
    bot = lo if bl is not None else s_lo
    # y = s unless saturated; a saturated side pins y to its bound and s beyond it
    if bh is not None:
        m.row({y: 1.0, s: -1.0, bh: (s_hi - hi)}, lo=0.0)      # s - y <= (s_hi - hi) bh
        m.row({s: 1.0, bh: -(s_hi - hi)}, hi=hi)                 # s <= hi + (s_hi - hi) bh
        m.row({s: 1.0, bh: -(hi - s_lo)}, lo=s_lo)               # s >= hi - (hi - s_lo)(1 - bh)
        m.row({y: 1.0, bh: -(hi - bot)}, lo=bot)                 # y >= hi when bh
    else:
        m.row({y: 1.0, s: -1.0}, lo=0.0)
    if bl is not None:
        m.row({y: 1.0, s: -1.0, bl: -(lo - s_lo)}, hi=0.0)     # y - s <= (lo - s_lo) bl
        m.row({s: 1.0, bl: (lo - s_lo)}, lo=lo)                  # s >= lo - (lo - s_lo) bl
        m.row({s: 1.0, bl: (s_hi - lo)}, hi=s_hi)                # s <= lo + (s_hi - lo)(1 - bl)
        m.row({y: 1.0, bl: (top - lo)}, hi=top)                  # y <= lo when bl
    else:
        m.row({y: 1.0, s: -1.0}, hi=0.0)
    if bh is not None and bl is not None:
        m.row({bh: 1.0, bl: 1.0}, hi=1.0)
    return y, y_lo, y_hi


def _sos2(m: _Milp, x: int, grid: np.ndarray, f) -> int:
    """A variable equal to the chord interpolant of ``f`` on ``grid`` at ``x``: the logarithmic
    SOS2 formulation (Vielma and Nemhauser 2011), log2(segments) binaries through a reflected
    Gray code, the grid padded beyond its top to a power of two segments."""
    grid = np.asarray(grid, dtype=float)
    n_seg = len(grid) - 1
    bits = max(1, math.ceil(math.log2(n_seg)))
    step = grid[-1] - grid[-2]
    grid = np.concatenate([grid, grid[-1] + step * np.arange(1, 2**bits - n_seg + 1)])
    values = np.array([f(g) for g in grid])
    n_seg = 2**bits
    lam = m.vars(np.zeros(len(grid)), np.ones(len(grid)))
    y = m.var(values.min(), values.max())
    m.eq({k: 1.0 for k in lam}, 1.0)
    m.eq({x: -1.0, **{lam[k]: float(g) for k, g in enumerate(grid)}}, 0.0)
    m.eq({y: -1.0, **{lam[k]: float(v) for k, v in enumerate(values)}}, 0.0)
    codes = [i ^ (i >> 1) for i in range(n_seg)]
    for j in range(bits):
        b = m.var(0, 1, integer=True)
        left, right = {}, {}
        for k in range(len(grid)):
            adjacent = [codes[i] >> j & 1 for i in (k - 1, k) if 0 <= i < n_seg]
            if all(adjacent):
                left[lam[k]] = 1.0
            elif not any(adjacent):
                right[lam[k]] = 1.0
        m.row({**left, b: -1.0}, hi=0.0)       # points of segments with bit j set need b = 1
        m.row({**right, b: 1.0}, hi=1.0)       # those of segments with bit j clear need b = 0
    return y


def _tanh_chord_error(a: float, b: float) -> float:
    """Exact largest |tanh - chord| on [a, b]: at the points where sech^2 equals the slope."""
    if b - a <= 0:
        return 0.0
    slope = (math.tanh(b) - math.tanh(a)) / (b - a)
    cands = [a, b]
    if 0 < slope < 1:
        r = math.acosh(1.0 / math.sqrt(slope))
        cands += [p for p in (r, -r) if a < p < b]
    err = 0.0
    for p in cands:
        err = max(err, abs(math.tanh(p) - (math.tanh(a) + slope * (p - a))))
    return err


def _grid(lo: float, hi: float, n: int) -> np.ndarray:
    g = np.linspace(lo, hi, n + 1)
    if lo < 0 < hi:
        g = np.unique(np.concatenate([g, [0.0]]))
    return g


def _geometric_grid(lo: float, hi: float, p_min: float, ratio: float) -> np.ndarray:
    """0, +-p_min ratio^k inside [lo, hi], and lo, hi: a chord or tangent on [p, ratio p] is off
    by at most ((ratio - 1) p / 2)^2, the same fraction of p^2 at every scale."""
    pts = {float(lo), float(hi)}
    if lo < 0 < hi:
        pts.add(0.0)
    p = p_min
    while p < max(hi, -lo):
        if lo < p < hi:
            pts.add(p)
        if lo < -p < hi:
            pts.add(-p)
        p *= ratio
    return np.array(sorted(pts))


@dataclass
class LevelCheck:
    """Outcome of ``check_level`` at level c: ``status`` ``"certified"`` (the MILP's bound on
    max (V(x+) - lam^2 V(x)) over {V <= c} minus R0 is below -tol c), ``"counterexample"`` (its
    maximizer ``x`` fails the decrease on the exact loop: ``delta`` = V(F(x)) - lam^2 V(x) >= 0 at
    ``level`` = V(x)) or ``"inconclusive"``; ``bound`` the MILP bound, ``binaries`` its count."""

    c: float
    status: str
    bound: float
    x: np.ndarray | None = None
    delta: float = math.nan
    level: float = math.nan
    binaries: int = 0
    wall_s: float = 0.0
    message: str = ""


def check_level(loop: ClosedLoop, P: np.ndarray, c: float, lam2: float, *,
                exclude: tuple[np.ndarray, np.ndarray] | None = None, grid: int = 24,
                time_limit: float = 60.0) -> LevelCheck:
    """Is V(F(x)) <= lam2 V(x) on {x' P x <= c}, outside the polytope ``exclude`` = (a, b)
    (R0, certified in closed form)? One MILP (module docstring); ``grid`` sets the chord and
    tangent grids: geometric with ratio 1 + 2/grid for the squares, 8 grid uniform segments for
    tanh."""
    t0 = time.perf_counter()
    n_x, n_u = loop.n_x, loop.n_u
    L = np.linalg.cholesky(P)          # P = L L', V = |L' x|^2
    Pinv = np.linalg.inv(P)
    half = np.sqrt(c * np.diag(Pinv))
    m = _Milp()
    x = m.vars(-half, half)
    # controller
    # an affine function a' x + b ranges over exactly b +- sqrt(c a' P^-1 a) on the ellipsoid:
    # much tighter than over its bounding box when P is far from diagonal
    def reach(W):
        return np.sqrt(c * np.einsum("ij,jk,ik->i", W, Pinv, W))

    first = None
    if len(loop.controller.weights) > 1:
        W1, b1 = loop.controller.weights[0], loop.controller.biases[0]
        first = (b1 - reach(W1), b1 + reach(W1))
    s, s_lo, s_hi, _ = _encode_network(m, loop.controller, x, -half, half, first)
    if len(loop.controller.weights) == 1:
        W1, b1 = loop.controller.weights[0], loop.controller.biases[0]
        s_lo, s_hi = np.maximum(s_lo, b1 - reach(W1)), np.minimum(s_hi, b1 + reach(W1))
        for j in range(n_u):
            m.lb[s[j]], m.ub[s[j]] = float(s_lo[j]), float(s_hi[j])
    u, u_lo, u_hi = [], [], []
    for j in range(n_u):
        if loop.output == "clip":
            y, a, b = _encode_clip(m, s[j], s_lo[j], s_hi[j], loop.u_min[j], loop.u_max[j])
        else:
            g = _grid(s_lo[j], s_hi[j], 8 * grid)
            hi_j, lo_j = float(loop.u_max[j]), float(-loop.u_min[j])
            phi = lambda v, hi_j=hi_j, lo_j=lo_j: (hi_j if v >= 0 else lo_j) * math.tanh(v)  # noqa: E731
            err = max(_tanh_chord_error(g[i], g[i + 1]) * (hi_j if g[i] >= 0 else lo_j)
                      for i in range(len(g) - 1))
            interp = _sos2(m, s[j], g, phi)
            a, b = phi(s_lo[j]) - err, phi(s_hi[j]) + err
            y = m.var(a, b)
            m.row({y: 1.0, interp: -1.0}, -err, err)
        u.append(y)
        u_lo.append(a)
        u_hi.append(b)
    v_lo = np.concatenate([-half, u_lo])
    v_hi = np.concatenate([half, u_hi])
    first = None
    if len(loop.imitator.weights) > 1:
        W1, b1 = loop.imitator.weights[0], loop.imitator.biases[0]
        u_part = _interval_affine(W1[:, n_x:], np.zeros(len(b1)), np.array(u_lo), np.array(u_hi))
        r1 = reach(W1[:, :n_x])
        first = (b1 - r1 + u_part[0], b1 + r1 + u_part[1])
    o, o_lo, o_hi, (_, a_lo, a_hi) = _encode_network(m, loop.imitator, x + u, v_lo, v_hi, first)
    lo, hi = loop.bounds()
    xp, xp_lo, xp_hi = [], [], []
    for i in range(n_x):
        if math.isfinite(lo[i]) or math.isfinite(hi[i]):
            y, a, b = _encode_clip(m, o[i], o_lo[i], o_hi[i], lo[i], hi[i])
        else:
            y, a, b = o[i], o_lo[i], o_hi[i]
        xp.append(y)
        xp_lo.append(a)
        xp_hi.append(b)
    xp_lo, xp_hi = np.array(xp_lo), np.array(xp_hi)
    # the grids: spacing ratio 1 + 2 / grid (each square off by at most 1/grid^2 of its value)
    # down to p_min, where the absolute error is negligible next to the smallest level examined
    ratio = 1.0 + 2.0 / grid
    c_in = c
    if exclude is not None and len(exclude[1]):
        c_in = min(c, closed_form_level(exclude[0], exclude[1], P)[0])
    p_min = math.sqrt(max(c_in, 1e-300)) / grid
    # V(x) >= sum_i t_i, t_i >= tangents of z_i^2; sum t_i <= c contains the ellipsoid
    rc = math.sqrt(c)
    z = m.vars(-rc * np.ones(n_x), rc * np.ones(n_x))
    t = m.vars(np.zeros(n_x), c * np.ones(n_x))
    Lt = L.T
    for i in range(n_x):
        m.eq({z[i]: -1.0, **_lin(Lt[i], x)}, 0.0)
        for p in _geometric_grid(-rc, rc, p_min, ratio):
            m.row({t[i]: 1.0, z[i]: -2.0 * p}, lo=-p * p)
    m.row({k: 1.0 for k in t}, hi=c)
    # V(x+) <= sum_i chord interpolant of w_i^2
    w_lo, w_hi = _interval_affine(Lt, np.zeros(n_x), xp_lo, xp_hi)
    clamp_idle = all(lo[i] <= o_lo[i] and o_hi[i] <= hi[i] for i in range(n_x))
    im = loop.imitator
    if clamp_idle and im.skip is not None and len(im.weights) > 1:
        # x+ = S [x; u] + W a + b: the L' S x part is bounded on the ellipsoid exactly
        S = im.skip
        Wl, bl = Lt @ im.weights[-1], Lt @ im.biases[-1]
        n_lo, n_hi = _interval_affine(Wl, bl, a_lo, a_hi)
        su_lo, su_hi = _interval_affine(Lt @ S[:, n_x:], np.zeros(n_x), np.array(u_lo),
                                        np.array(u_hi))
        r = reach(Lt @ S[:, :n_x])
        w_lo, w_hi = np.maximum(w_lo, n_lo + su_lo - r), np.minimum(w_hi, n_hi + su_hi + r)
    what = []
    for i in range(n_x):
        w = m.var(w_lo[i], w_hi[i])
        m.eq({w: -1.0, **_lin(Lt[i], xp)}, 0.0)
        g = _geometric_grid(w_lo[i], w_hi[i], p_min, ratio)
        what.append(_sos2(m, w, g, lambda v: v * v))
    # outside R0: at least one of its facets crossed (only those that reach into the ellipsoid)
    if exclude is not None:
        a, b = exclude
        denom = np.einsum("ij,jk,ik->i", a, Pinv, a)
        reach = b**2 < c * denom * (1 + 1e-12)
        nus = []
        for aj, bj in zip(a[reach], b[reach]):
            low = float(-np.abs(aj) @ half)
            nu = m.var(0, 1, integer=True)
            m.row({**_lin(aj, x), nu: -(bj - low)}, lo=low)     # a x >= b when nu
            nus.append(nu)
        if not nus:
            return LevelCheck(c, "certified", -math.inf, message="the ellipsoid lies in R0",
                              wall_s=time.perf_counter() - t0)
        m.row({k: 1.0 for k in nus}, lo=1.0)
    for k in what:
        m.cost[k] = m.cost.get(k, 0.0) - 1.0
    for k in t:
        m.cost[k] = m.cost.get(k, 0.0) + lam2
    res = m.solve(time_limit)
    n_bin = int(sum(m.integer))
    wall = time.perf_counter() - t0
    if res.status == 2:
        # infeasible: no point of the ellipsoid outside R0 (or none inside the clamp bounds)
        return LevelCheck(c, "certified", -math.inf, binaries=n_bin, wall_s=wall,
                          message="no point outside R0")
    bound = -float(res.mip_dual_bound) if getattr(res, "mip_dual_bound", None) is not None \
        else math.inf
    if res.x is None:
        return LevelCheck(c, "inconclusive", bound, binaries=n_bin, wall_s=wall,
                          message=res.message)
    xs = np.asarray(res.x)[x]
    V = lambda y: float(y @ P @ y)  # noqa: E731
    delta = V(loop.step(xs)[0]) - lam2 * V(xs)
    # a time-limited solve still has a valid bound
    if bound < -_BOUND_TOL * c and res.status in (0, 1):
        return LevelCheck(c, "certified", bound, xs, delta, V(xs), n_bin, wall)
    status = "counterexample" if delta >= 0 else "inconclusive"
    return LevelCheck(c, status, bound, xs, delta, V(xs), n_bin, wall, res.message)


# the whole certificate ---------------------------------------------------------------------------


@dataclass
class Certificate:
    """The result of ``certify_loop`` (``to_dict`` for certificate.json)."""

    certified: bool
    reason: str
    rho: float
    A0: np.ndarray
    P: np.ndarray | None = None
    Q: np.ndarray | None = None
    c: float = 0.0
    c0: float = 0.0
    lam2: float = math.nan
    margin: float = math.nan
    s_bar: float = math.nan
    theta: float = math.nan
    binding: str = ""
    checks: list = field(default_factory=list)
    counterexample: dict | None = None
    wall_s: float = 0.0
    settings: dict = field(default_factory=dict)
    state_names: tuple = ()

    def to_dict(self) -> dict:
        def arr(a):
            return None if a is None else np.asarray(a).tolist()

        return {
            "certified": self.certified, "reason": self.reason, "spectral_radius": self.rho,
            "A0": arr(self.A0), "P": arr(self.P), "Q": arr(self.Q), "c": self.c,
            "c_closed_form": self.c0, "decrease_factor": self.lam2, "margin": self.margin,
            "sector_s_bar": self.s_bar, "sector_slope": self.theta, "binding_facet": self.binding,
            "checks": [{"c": ch.c, "status": ch.status, "bound": ch.bound, "level": ch.level,
                        "delta": ch.delta, "binaries": ch.binaries, "wall_s": ch.wall_s}
                       for ch in self.checks],
            "counterexample": self.counterexample, "wall_s": self.wall_s,
            "settings": self.settings, "state_names": list(self.state_names),
            "inscribed_box": arr(inscribed_box(self.P, self.c)) if self.certified else None,
            "half_widths": arr(np.sqrt(self.c * np.diag(np.linalg.inv(self.P))))
            if self.certified else None,
        }


def certify_loop(loop: ClosedLoop, *, q=None, scale=None, margin: float = 0.5,
                 extend: bool = True, c_max: float | None = None, c_max_factor: float = 1e4,
                 grid: int = 24,
                 bisections: int = 8, time_limit: float = 60.0, optimize_iterations: int = 300
                 ) -> Certificate:
    """Certify ``loop`` (module docstring). ``q``: the diagonal of Q (n_x,) to use as given (no
    optimization of P); ``scale`` (n_x,): the state scales of Q's parametrization (default 1).
    ``margin`` in (0, 1): lam^2 = 1 - margin (1 - rho^2) is the decrease required. ``extend``: run the
    MILP extension beyond c0, up to ``c_max`` (default ``c_max_factor`` c0), with ``bisections`` steps on
    log c after growing by factors of 4, each MILP within ``time_limit`` s and ``grid`` chord
    segments."""
    t0 = time.perf_counter()
    if not 0 < margin < 1:
        raise CertificateError(f"margin must be in (0, 1), got {margin}")
    lin = linearize_loop(loop)
    settings = {"margin": margin, "grid": grid, "bisections": bisections,
                "time_limit_s": time_limit, "bound_tol_relative": _BOUND_TOL,
                "sector_bisection_tol": 1e-12, "milp": "scipy milp (HiGHS), mip_rel_gap 1e-6; "
                "HiGHS primal feasibility 1e-7, integrality 1e-6",
                "lyapunov": "(A0/lam)' P (A0/lam) - P = -Q",
                "optimized": "log det(c0 P^-1) over Q = diag(exp(theta))/scale^2, Nelder-Mead"
                if q is None else "Q given"}
    if not lin.rho < 1:
        return Certificate(False, f"the loop linearized at the origin is not stable (spectral "
                           f"radius {lin.rho:.6g} >= 1)", lin.rho, lin.A0, settings=settings,
                           wall_s=time.perf_counter() - t0, state_names=loop.state_names)
    scale = np.ones(loop.n_x) if scale is None else np.asarray(scale, dtype=float)
    if q is None:
        theta = _optimize_q(loop, lin, scale, margin, optimize_iterations)
        Q = np.diag(np.exp(theta) / scale**2)
    else:
        Q = np.diag(np.asarray(q, dtype=float))
    P = _lyapunov(lin.A0 / math.sqrt(_rate(lin, margin)), Q)
    cf = _closed_form(loop, lin, P, Q, margin)
    cert = Certificate(cf["c0"] > 0, "" if cf["c0"] > 0 else
                       cf["binding"] if math.isnan(cf["theta"]) else
                       "the origin lies on an activation boundary (R0 is empty around it)",
                       lin.rho, lin.A0, P, Q, cf["c0"], cf["c0"], cf["lam2"], margin, cf["s_bar"],
                       cf["theta"], cf["binding"], settings=settings, state_names=loop.state_names)
    if not extend or cf["c0"] <= 0:
        cert.wall_s = time.perf_counter() - t0
        return cert
    exclude = (cf["a"], cf["b"])
    c_top = c_max if c_max is not None else c_max_factor * cf["c0"]

    def check(level):
        ch = check_level(loop, P, level, cf["lam2"], exclude=exclude, grid=grid,
                         time_limit=time_limit)
        cert.checks.append(ch)
        return ch

    # grow by factors of 4 from c0 (small ellipsoids make small MILPs) until a level fails,
    # then bisect on log c between the last certified and the first failed one
    c_ok, c_bad = cf["c0"], None
    while c_bad is None and c_ok < c_top:
        level = min(4.0 * c_ok, c_top)
        ch = check(level)
        if ch.status == "certified":
            c_ok = level
        else:
            c_bad = min(level, ch.level) if ch.status == "counterexample" else level
    for _ in range(bisections if c_bad is not None else 0):
        if c_bad <= c_ok * (1 + 1e-3):
            break
        mid = math.sqrt(c_ok * c_bad)
        ch = check(mid)
        if ch.status == "certified":
            c_ok = mid
        else:
            c_bad = min(mid, ch.level) if ch.status == "counterexample" else mid
    cert.c = c_ok
    refuted = [ch for ch in cert.checks if ch.status == "counterexample"]
    if refuted:
        ch = min(refuted, key=lambda r: r.level)
        cert.counterexample = {"x": ch.x.tolist(), "level": ch.level, "delta": ch.delta}
    cert.wall_s = time.perf_counter() - t0
    return cert


def inscribed_box(P: np.ndarray, c: float) -> np.ndarray:
    """Half-widths (n_x,) of the largest box centred at 0 inside {x' P x <= c} with the aspect
    of the ellipsoid's own half-widths sqrt(c P^-1_ii): scaled until its worst corner is on it."""
    P = np.asarray(P, dtype=float)
    h = np.sqrt(np.diag(np.linalg.inv(P)))
    worst = max(float((h * e) @ P @ (h * e)) for e in itertools.product((-1.0, 1.0),
                                                                        repeat=len(h)))
    return h * math.sqrt(c / worst)


def bound_plant_error(P: np.ndarray, x: np.ndarray, error: np.ndarray) -> dict:
    """The plant's one-step error against the certified loop in the P norm, by level.

    ``x`` (m, n_x) states, ``error`` (m, n_x) = plant's x+ minus the loop's F(x) there. Returns
    ``levels`` (sorted V(x)), ``ratio`` the running maximum of |e|_P / |x|_P up to each level
    (the relative bound eta(c')) and ``absolute`` the running maximum of |e|_P."""
    x = np.atleast_2d(x)
    e = np.atleast_2d(error)
    v = np.einsum("ij,jk,ik->i", x, P, x)
    ne = np.sqrt(np.einsum("ij,jk,ik->i", e, P, e))
    order = np.argsort(v)
    ratio = ne[order] / np.sqrt(np.maximum(v[order], np.finfo(float).tiny))
    return {"levels": v[order], "ratio": np.maximum.accumulate(ratio),
            "absolute": np.maximum.accumulate(ne[order])}
