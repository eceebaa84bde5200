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
