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

import numpy as np

from cosim.pwa import (CertificateError, ClosedLoop, PwaNetwork, _Ellipsoid, _encode_control,
                       _encode_level, _encode_next_level, _encode_outside, _encode_successor,
                       _Milp, _stopped, inscribed_box, loop_from_models)

__all__ = [
    "CertificateError",
    "PwaNetwork",
    "ClosedLoop",
    "Certificate",
    "LevelCheck",
    "Linearization",
    "loop_from_models",
    "linearize_loop",
    "region_facets",
    "closed_form_level",
    "check_level",
    "certify_loop",
    "inscribed_box",
]

# HiGHS's own tolerances (scipy does not expose them): primal feasibility 1e-7, integrality 1e-6;
# a level counts as certified only when the MILP's upper bound on max (V(x+) - lam^2 V(x)) is below
# -_BOUND_TOL * c, which keeps those tolerances from deciding the outcome.
_BOUND_TOL = 1e-6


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
    top = _gain_vertices(loop, 1.0)
    if not _decreases(lin, P, lam2, top):
        return math.nan
    if loop.output == "clip":
        return 1.0
    # a box's vertices that are vertices at theta = 1 too hold (just checked): not checked again
    passed = {tuple(g) for g in top}
    holds = lambda t: _decreases(lin, P, lam2, [g for g in _gain_vertices(loop, t)  # noqa: E731
                                                if tuple(g) not in passed])
    if holds(0.0):
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if holds(mid):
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
    a, b = np.array(rows).reshape(-1, n_x), np.array(rhs)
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
    nodes: int = 0
    stopped: str = ""


def _judge_level(m: _Milp, res, loop: ClosedLoop, x: list, P, c, lam2, t0) -> LevelCheck:
    """The MILP's outcome: certified (bound below -tol c, also from a stopped solve: its dual bound
    holds), a counterexample (its maximizer fails on the exact loop) or inconclusive."""
    extra = {"binaries": int(sum(m.integer)), "wall_s": time.perf_counter() - t0,
             "nodes": int(getattr(res, "mip_node_count", 0) or 0), "stopped": _stopped(res)}
    if res.status == 2:
        # infeasible: no point of the ellipsoid outside R0 (or none inside the clamp bounds)
        return LevelCheck(c, "certified", -math.inf, message="no point outside R0", **extra)
    bound = -float(res.mip_dual_bound) if getattr(res, "mip_dual_bound", None) is not None \
        else math.inf
    if res.x is None:
        return LevelCheck(c, "inconclusive", bound, message=res.message, **extra)
    xs = np.asarray(res.x)[x]
    V = lambda y: float(y @ P @ y)  # noqa: E731
    delta = V(loop.step(xs)[0]) - lam2 * V(xs)
    if bound < -_BOUND_TOL * c and res.status in (0, 1, 4):
        return LevelCheck(c, "certified", bound, xs, delta, V(xs), **extra)
    status = "counterexample" if delta >= 0 else "inconclusive"
    return LevelCheck(c, status, bound, xs, delta, V(xs), message=res.message, **extra)


def check_level(loop: ClosedLoop, P: np.ndarray, c: float, lam2: float, *,
                exclude: tuple[np.ndarray, np.ndarray] | None = None, grid: int = 24,
                node_limit: int = 1000, time_limit: float = 300.0) -> LevelCheck:
    """Is V(F(x)) <= lam2 V(x) on {x' P x <= c}, outside the polytope ``exclude`` = (a, b)
    (R0, certified in closed form)? One MILP (module docstring) that maximizes an upper bound of
    V(x+) - lam2 V(x), built step by step (``cosim.pwa``): the control, the successor state, an
    under-estimate of V(x), an over-estimate of V(x+), outside R0. ``grid`` sets the chord and
    tangent grids: geometric with ratio 1 + 2/grid for the squares, 8 grid uniform segments for
    tanh."""
    t0 = time.perf_counter()
    ell = _Ellipsoid.of(P, c)
    m = _Milp()
    x = m.vars(-ell.half, ell.half)
    u, u_lo, u_hi = _encode_control(m, loop, x, ell, grid)
    xp, xp_lo, xp_hi, out_bounds, hidden_bounds = _encode_successor(m, loop, x, u, u_lo, u_hi, ell)
    # the grids: spacing ratio 1 + 2 / grid (each square off by at most 1/grid^2 of its value)
    # down to p_min, where the absolute error is negligible next to the smallest level examined
    ratio = 1.0 + 2.0 / grid
    c_in = c
    if exclude is not None and len(exclude[1]):
        c_in = min(c, closed_form_level(exclude[0], exclude[1], P)[0])
    p_min = math.sqrt(max(c_in, 1e-300)) / grid
    t = _encode_level(m, x, ell, p_min, ratio)
    squares = _encode_next_level(m, loop, xp, xp_lo, xp_hi, out_bounds, hidden_bounds, u_lo, u_hi,
                                 ell, p_min, ratio)
    if exclude is not None and _encode_outside(m, x, exclude, ell) == 0:
        return LevelCheck(c, "certified", -math.inf, message="the ellipsoid lies in R0",
                          wall_s=time.perf_counter() - t0)
    for k in squares:
        m.cost[k] = m.cost.get(k, 0.0) - 1.0
    for k in t:
        m.cost[k] = m.cost.get(k, 0.0) + lam2
    return _judge_level(m, m.solve(node_limit, time_limit), loop, x, P, c, lam2, t0)


# the search over levels --------------------------------------------------------------------------


def _next_level(state, c_top: float, bisections: int) -> float | None:
    """The level the search examines next from ``state`` = (c_ok, c_bad, bisections done): grow
    by factors of 4 from c0 (small ellipsoids make small MILPs) until a level fails, then bisect on
    log c between the last certified and the first failed one. None: the search is over."""
    c_ok, c_bad, done = state
    if c_bad is None:
        return min(4.0 * c_ok, c_top) if c_ok < c_top else None
    if done >= bisections or c_bad <= c_ok * (1 + 1e-3):
        return None
    return math.sqrt(c_ok * c_bad)


def _after(state, level: float, status: str, found: float):
    """The search's state once ``level`` came out ``status`` (a counterexample at V = ``found``)."""
    c_ok, c_bad, done = state
    done += c_bad is not None
    if status == "certified":
        return level, c_bad, done
    return c_ok, min(level, found) if status == "counterexample" else level, done


def _check_in_process(connection, args, level: float) -> None:
    loop, P, lam2, exclude, grid, node_limit, time_limit = args
    connection.send(check_level(loop, P, level, lam2, exclude=exclude, grid=grid,
                                node_limit=node_limit, time_limit=time_limit))
    connection.close()


class _Checks:
    """``check_level`` of the search's levels, here (``workers`` 1) or one process per level, so
    that a speculative level the search turned away from is stopped at once."""

    def __init__(self, args, workers: int):
        self.args, self.workers, self.running = args, int(workers), {}
        if self.workers > 1:
            import multiprocessing
            import os

            self.context = multiprocessing.get_context("forkserver" if os.name == "posix"
                                                       else "spawn")

    def start(self, level: float) -> None:
        if self.workers < 2 or level in self.running or len(self.running) >= self.workers:
            return
        receive, send = self.context.Pipe(duplex=False)
        process = self.context.Process(target=_check_in_process, args=(send, self.args, level),
                                       daemon=True)
        process.start()
        send.close()
        self.running[level] = (process, receive)

    def result(self, level: float) -> LevelCheck:
        if self.workers < 2:
            loop, P, lam2, exclude, grid, node_limit, time_limit = self.args
            return check_level(loop, P, level, lam2, exclude=exclude, grid=grid,
                               node_limit=node_limit, time_limit=time_limit)
        self.start(level)
        process, receive = self.running.pop(level)
        try:
            check = receive.recv()
        except EOFError:
            raise CertificateError(f"the MILP process of level {level:.6g} ended without a "
                                   f"result (exit code {process.exitcode})") from None
        process.join()
        return check

    def stop(self, keep=()) -> None:
        for level in [lv for lv in self.running if lv not in keep]:
            process, receive = self.running.pop(level)
            process.terminate()
            process.join()
            receive.close()


def _search_levels(args, c0: float, c_top: float, bisections: int, workers: int
                   ) -> tuple[float, list[LevelCheck]]:
    """The largest certified level of the growth-then-bisection search (``_next_level``) and the
    checks it made, in order. With 2 workers, the next level runs beside the level the search
    would need after a failure of it (failures are the common outcome of the larger levels): the
    same levels are examined as one after the other, each with its own time limit."""
    checks, pool = [], _Checks(args, workers)
    state = (c0, None, 0)
    try:
        level = _next_level(state, c_top, bisections)
        while level is not None:
            pool.start(level)
            guess = _next_level(_after(state, level, "inconclusive", math.inf), c_top, bisections)
            if guess is not None:
                pool.start(guess)
            ch = pool.result(level)
            checks.append(ch)
            state = _after(state, level, ch.status, ch.level)
            level = _next_level(state, c_top, bisections)
            pool.stop(keep=(level,))
    finally:
        pool.stop()
    return state[0], checks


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
                        "delta": ch.delta, "binaries": ch.binaries, "nodes": ch.nodes,
                        "stopped": ch.stopped, "wall_s": ch.wall_s}
                       for ch in self.checks],
            "counterexample": self.counterexample, "wall_s": self.wall_s,
            "settings": self.settings, "state_names": list(self.state_names),
            "inscribed_box": arr(inscribed_box(self.P, self.c)) if self.certified else None,
            "half_widths": arr(np.sqrt(self.c * np.diag(np.linalg.inv(self.P))))
            if self.certified else None,
        }


def certify_loop(loop: ClosedLoop, *, q=None, scale=None, margin: float = 0.5,
                 extend: bool = True, c_max=math.inf, c_max_factor: float = 1e4,
                 grid: int = 24,
                 bisections: int = 8, node_limit: int = 1000, time_limit: float = 300.0,
                 optimize_iterations: int = 300,
                 workers: int = 1) -> Certificate:
    """Certify ``loop`` (module docstring). ``q``: the diagonal of Q (n_x,) to use as given (no
    optimization of P); ``scale`` (n_x,): the state scales of Q's parametrization (default 1).
    ``margin`` in (0, 1): lam^2 = 1 - margin (1 - rho^2) is the decrease required. ``extend``
    (a bool, or a function of the closed-form certificate saying whether to go on): run the
    MILP extension beyond c0, up to the smaller of ``c_max_factor`` c0 and ``c_max`` (a level, or
    a function of P giving one, beyond which a certificate is of no use: the limiters' level of
    the plant), with ``bisections`` steps on
    log c after growing by factors of 4, each MILP within ``node_limit`` branch-and-bound nodes
    (the outcome is then the same at any load; ``time_limit`` s is only a safety, and a check it
    stopped says so in ``stopped``) and ``grid`` chord segments. ``workers`` > 1: the MILPs run in that many processes, the level the search needs
    next beside the one it needs if that fails (``_search_levels``: the same levels and results as
    one after the other, in less wall time)."""
    t0 = time.perf_counter()
    if not 0 < margin < 1:
        raise CertificateError(f"margin must be in (0, 1), got {margin}")
    lin = linearize_loop(loop)
    settings = {"margin": margin, "grid": grid, "bisections": bisections,
                "node_limit": node_limit, "time_limit_s": time_limit,
                "bound_tol_relative": _BOUND_TOL,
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
    if cf["c0"] <= 0 or not (extend(cert) if callable(extend) else extend):
        cert.wall_s = time.perf_counter() - t0
        return cert
    exclude = (cf["a"], cf["b"])
    c_top = min(c_max_factor * cf["c0"], c_max(P) if callable(c_max) else c_max)
    cert.settings["c_top"] = c_top
    args = (loop, P, cf["lam2"], exclude, grid, node_limit, time_limit)
    c_ok, cert.checks = _search_levels(args, cf["c0"], c_top, bisections, workers)
    cert.c = c_ok
    refuted = [ch for ch in cert.checks if ch.status == "counterexample"]
    if refuted:
        ch = min(refuted, key=lambda r: r.level)
        cert.counterexample = {"x": ch.x.tolist(), "level": ch.level, "delta": ch.delta}
    cert.wall_s = time.perf_counter() - t0
    return cert

