"""Piecewise-affine networks, the closed loop controller -> imitator, and their exact
mixed-integer encoding (numpy; scipy's ``milp`` only when a program is solved).

``PwaNetwork`` is an MLP with ReLU or leaky-ReLU hidden layers and an affine output (plus an
optional residual path); ``ClosedLoop`` the loop ``x+ = clip(f(x, phi(s(x))), lower, upper)`` that
cosim/certificate.py certifies; ``loop_from_models`` reads it from a trained controller and imitator
(duck-typed, no torch import). The ``_Milp`` builder and the ``_encode_*`` helpers write the loop as
big-M constraints (one binary per neuron whose sign is not fixed on the given bounds), clips
exactly, and chord interpolants through a logarithmic SOS2 formulation.

Shapes: states (n_x,) or (batch, n_x) in physical units; weights ``W`` (n_out, n_in).
"""

from __future__ import annotations

import itertools
import math
from typing import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.errors import CosimError

__all__ = [
    "CertificateError",
    "PwaNetwork",
    "ClosedLoop",
    "loop_from_models",
    "inscribed_box",
]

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

    def solve(self, node_limit: int, time_limit: float):
        """HiGHS's branch and bound within ``node_limit`` nodes (a work limit: the same outcome on
        any machine at any load) and ``time_limit`` s (a safety only, reported where it binds)."""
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
                    options={"node_limit": int(node_limit), "time_limit": time_limit,
                             "mip_rel_gap": 1e-6, "presolve": True})


def _stopped(res) -> str:
    """"", "node limit" (the work limit: the same everywhere) or "time limit" (the safety: the
    outcome then depends on the machine's speed and load)."""
    if res.status == 1:
        return "time limit"
    if res.status == 4 and "Solution limit" in (res.message or ""):
        return "node limit"
    return ""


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


# one level's MILP, step by step (cosim.certificate.check_level) ---------------------------------


@dataclass(frozen=True)
class _Ellipsoid:
    """{x' P x <= c}: ``L`` with P = L L' (V = |L' x|^2), ``half`` its half-widths (n_x,)."""

    P: np.ndarray
    c: float
    L: np.ndarray
    Pinv: np.ndarray
    half: np.ndarray

    @classmethod
    def of(cls, P: np.ndarray, c: float) -> "_Ellipsoid":
        Pinv = np.linalg.inv(P)
        return cls(P, c, np.linalg.cholesky(P), Pinv, np.sqrt(c * np.diag(Pinv)))

    def reach(self, W: np.ndarray) -> np.ndarray:
        """How far each row's affine function W x moves on the ellipsoid: exactly
        +-sqrt(c w' P^-1 w), much tighter than over its bounding box when P is far from diagonal."""
        return np.sqrt(self.c * np.einsum("ij,jk,ik->i", W, self.Pinv, W))


def _encode_control(m: _Milp, loop: ClosedLoop, x: list, ell: _Ellipsoid, grid: int):
    """u = phi(s(x)): the controller network exactly, then the clip exactly or tanh between its
    chord interpolant (8 grid segments) +- the largest chord error. Returns (u, u_lo, u_hi)."""
    net = loop.controller
    W1, b1 = net.weights[0], net.biases[0]
    first = (b1 - ell.reach(W1), b1 + ell.reach(W1)) if len(net.weights) > 1 else None
    s, s_lo, s_hi, _ = _encode_network(m, net, x, -ell.half, ell.half, first)
    if len(net.weights) == 1:
        s_lo, s_hi = np.maximum(s_lo, b1 - ell.reach(W1)), np.minimum(s_hi, b1 + ell.reach(W1))
        for j in range(loop.n_u):
            m.lb[s[j]], m.ub[s[j]] = float(s_lo[j]), float(s_hi[j])
    u, u_lo, u_hi = [], [], []
    for j in range(loop.n_u):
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
    return u, np.array(u_lo), np.array(u_hi)


def _encode_successor(m: _Milp, loop: ClosedLoop, x: list, u: list, u_lo, u_hi,
                      ell: _Ellipsoid):
    """x+ = clip(f(x, u), lower, upper): the imitator exactly, its first layer bounded on the
    ellipsoid, the clamp exactly. Returns (x+, its bounds, the imitator output's bounds, the last
    hidden layer's bounds)."""
    n_x, im = loop.n_x, loop.imitator
    first = None
    if len(im.weights) > 1:
        W1, b1 = im.weights[0], im.biases[0]
        u_part = _interval_affine(W1[:, n_x:], np.zeros(len(b1)), u_lo, u_hi)
        r1 = ell.reach(W1[:, :n_x])
        first = (b1 - r1 + u_part[0], b1 + r1 + u_part[1])
    v_lo, v_hi = np.concatenate([-ell.half, u_lo]), np.concatenate([ell.half, u_hi])
    o, o_lo, o_hi, (_, a_lo, a_hi) = _encode_network(m, im, x + u, v_lo, v_hi, first)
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
    return xp, np.array(xp_lo), np.array(xp_hi), (o_lo, o_hi), (a_lo, a_hi)


def _encode_level(m: _Milp, x: list, ell: _Ellipsoid, p_min: float, ratio: float) -> list:
    """V(x) >= sum_i t_i with t_i above the tangents of z_i^2, z = L' x, and sum_i t_i <= c (a
    set containing the ellipsoid). Returns the t variables."""
    n_x, c = len(x), ell.c
    rc = math.sqrt(c)
    z = m.vars(-rc * np.ones(n_x), rc * np.ones(n_x))
    t = m.vars(np.zeros(n_x), c * np.ones(n_x))
    Lt = ell.L.T
    for i in range(n_x):
        m.eq({z[i]: -1.0, **_lin(Lt[i], x)}, 0.0)
        for p in _geometric_grid(-rc, rc, p_min, ratio):
            m.row({t[i]: 1.0, z[i]: -2.0 * p}, lo=-p * p)
    m.row({k: 1.0 for k in t}, hi=c)
    return t


def _encode_next_level(m: _Milp, loop: ClosedLoop, xp: list, xp_lo, xp_hi, out_bounds,
                       hidden_bounds, u_lo, u_hi, ell: _Ellipsoid, p_min: float,
                       ratio: float) -> list:
    """V(x+) <= sum_i of the chord interpolants of w_i^2, w = L' x+ (SOS2). Returns them."""
    n_x, im = loop.n_x, loop.imitator
    Lt = ell.L.T
    w_lo, w_hi = _interval_affine(Lt, np.zeros(n_x), xp_lo, xp_hi)
    lo, hi = loop.bounds()
    (o_lo, o_hi), (a_lo, a_hi) = out_bounds, hidden_bounds
    clamp_idle = all(lo[i] <= o_lo[i] and o_hi[i] <= hi[i] for i in range(n_x))
    if clamp_idle and im.skip is not None and len(im.weights) > 1:
        # x+ = S [x; u] + W a + b: the L' S x part is bounded on the ellipsoid exactly
        S = im.skip
        n_lo, n_hi = _interval_affine(Lt @ im.weights[-1], Lt @ im.biases[-1], a_lo, a_hi)
        su_lo, su_hi = _interval_affine(Lt @ S[:, n_x:], np.zeros(n_x), u_lo, u_hi)
        r = ell.reach(Lt @ S[:, :n_x])
        w_lo, w_hi = np.maximum(w_lo, n_lo + su_lo - r), np.minimum(w_hi, n_hi + su_hi + r)
    squares = []
    for i in range(n_x):
        w = m.var(w_lo[i], w_hi[i])
        m.eq({w: -1.0, **_lin(Lt[i], xp)}, 0.0)
        squares.append(_sos2(m, w, _geometric_grid(w_lo[i], w_hi[i], p_min, ratio),
                             lambda v: v * v))
    return squares


def _encode_outside(m: _Milp, x: list, exclude, ell: _Ellipsoid) -> int:
    """x outside R0 = {a x <= b}: at least one of its facets that reach into the ellipsoid
    crossed (one binary each). Returns their number (0: the ellipsoid lies in R0)."""
    a, b = exclude
    crosses = b**2 < ell.c * np.einsum("ij,jk,ik->i", a, ell.Pinv, a) * (1 + 1e-12)
    nus = []
    for aj, bj in zip(a[crosses], b[crosses]):
        low = float(-np.abs(aj) @ ell.half)
        nu = m.var(0, 1, integer=True)
        m.row({**_lin(aj, x), nu: -(bj - low)}, lo=low)     # a x >= b when nu
        nus.append(nu)
    if nus:
        m.row({k: 1.0 for k in nus}, lo=1.0)
    return len(nus)


def inscribed_box(P: np.ndarray, c: float) -> np.ndarray:
    """Half-widths (n_x,) of the largest box centred at 0 inside {x' P x <= c} with the aspect
    of the ellipsoid's own half-widths sqrt(c P^-1_ii): scaled until its worst corner is on it."""
    P = np.asarray(P, dtype=float)
    h = np.sqrt(np.diag(np.linalg.inv(P)))
    worst = max(float((h * e) @ P @ (h * e)) for e in itertools.product((-1.0, 1.0),
                                                                        repeat=len(h)))
    return h * math.sqrt(c / worst)
