"""Closed-loop quality figures of docs/plants.md "Metrics", on the sample grid.

Every figure speaks of the first controlled output (phi for the HydraulicDrive). Bands are fractions
of the initial deviation ``|y0|``; a run that ends outside a band never settled in it (infinite
settling time).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LIMITER_BOUND_RTOL", "band_label", "compute_metrics", "compute_metrics_batch",
           "limiter_active", "settling_time"]

# A limiter watched through its limited variable (no activity output) is active within this
# fraction of its range (at least 1 unit) from a bound. Our plants clamp exactly onto the bound in
# Co-Simulation, but a Model Exchange integration may leave the state a few ulps off it and an
# importer's root finder stops a relative 1e-9 short (fmus/runtime/README.md), so the rule must
# be looser than 1e-9; 1e-6 stays far below any free excursion the loop resolves.
LIMITER_BOUND_RTOL = 1e-6


def limiter_active(values: np.ndarray, lower: float, upper: float, *,
                   activity_output: bool) -> np.ndarray:
    """The one limiter activity rule: bool array of ``values``' shape (any, e.g. (N+1,) or
    (batch, N+1)). ``values`` of the limiter's activity output (``activity_output=True``; Integer
    -1/0/+1, active when non-zero) or of its limited variable (active within
    ``LIMITER_BOUND_RTOL * max(upper - lower, 1)`` of ``lower`` or ``upper``, plant units)."""
    values = np.asarray(values)
    if activity_output:
        return values != 0
    tol = LIMITER_BOUND_RTOL * max(upper - lower, 1.0)
    return (values >= upper - tol) | (values <= lower + tol)


def band_label(band: float) -> str:
    """The key a band goes by in the metrics: ``0.02 -> "2%"``."""
    return f"{100.0 * band:g}%"


def settling_time(t: np.ndarray, y: np.ndarray, bound: float) -> float:
    """First sample time after which ``|y| <= bound`` for the rest of the run.

    ``t``, ``y`` (N+1,). The time of the sample after the last exit from the band; 0 when the run
    never leaves it, ``inf`` when its last sample lies outside.
    """
    outside = np.flatnonzero(np.abs(y) > bound)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == len(y) - 1:
        return math.inf
    return float(t[last + 1])


def _trapezoid(f: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t)))


def compute_metrics(
    t: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    active: np.ndarray,
    *,
    y0: float | None = None,
    bands: tuple[float, ...] = (0.02, 0.05),
    limiter_names: tuple[str, ...] = (),
) -> dict:
    """Metrics of one closed-loop run.

    ``t`` (N+1,) s; ``y`` (N+1,) or (N+1, n_y), only the first column counts; ``u`` (N,) or
    (N, n_u); ``active`` (N+1, n_lim) bool, limiter j active at t[k] (may have 0 columns).
    ``y0`` is the initial deviation the bands and the overshoot refer to (default ``y[0]``).

    Returns a JSON-ready dict (infinite settling times as ``math.inf``):
    ``settling_time`` {band label: s}, ``settled`` {band label: bool}, ``overshoot`` (largest
    excursion of opposite sign to y0, fraction of |y0|; 0 if none), ``iae`` and ``itae``
    (trapezoidal on the grid, units of y times s and s^2), ``peak`` (the value of y of largest
    magnitude, signed), ``max_abs_u``, ``limiter_time`` {name: s, a limiter counted active over
    [t[k], t[k+1]) when active at t[k]} and ``limiter_hit`` {name: bool}.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if y.ndim == 2:
        y = y[:, 0]
    u = np.asarray(u, dtype=float)
    active = np.asarray(active, dtype=bool)
    if active.ndim == 1:
        active = active[:, None]
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(f"t and y must have the same length, got {t.shape} and {y.shape}")
    if u.shape[0] != t.size - 1:
        raise ValueError(f"u must have one row fewer than t ({t.size - 1}), got {u.shape[0]}")
    if active.shape[0] != t.size:
        raise ValueError(f"active must have one row per sample ({t.size}), got {active.shape[0]}")
    names = tuple(limiter_names) or tuple(f"limiter{j}" for j in range(active.shape[1]))
    if len(names) != active.shape[1]:
        raise ValueError(f"{len(names)} limiter names for {active.shape[1]} activity columns")

    y0 = float(y[0] if y0 is None else y0)
    scale = abs(y0)
    settling = {band_label(b): settling_time(t, y, b * scale) for b in bands}
    if y0 != 0.0:
        opposite = -math.copysign(1.0, y0) * y
        overshoot = max(0.0, float(opposite.max())) / scale
    else:
        overshoot = math.inf if np.any(y != 0.0) else 0.0
    abs_y = np.abs(y)
    dt = np.diff(t)
    return {
        "settling_time": settling,
        "settled": {k: math.isfinite(v) for k, v in settling.items()},
        "overshoot": overshoot,
        "iae": _trapezoid(abs_y, t),
        "itae": _trapezoid(t * abs_y, t),
        "peak": float(y[int(np.argmax(abs_y))]),
        "max_abs_u": float(np.max(np.abs(u))) if u.size else 0.0,
        "limiter_time": {n: float(np.sum(dt[active[:-1, j]])) for j, n in enumerate(names)},
        "limiter_hit": {n: bool(np.any(active[:, j])) for j, n in enumerate(names)},
    }


def _settling_batch(t: np.ndarray, y: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """``settling_time`` of each row of ``y`` (m, N+1) with its own ``bound`` (m,)."""
    outside = np.abs(y) > bound[:, None]
    n = y.shape[1]
    # index of the last sample outside the band, -1 where none is
    last = np.where(outside.any(axis=1), n - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    out = np.where(last == n - 1, math.inf, t[np.minimum(last + 1, n - 1)])
    return np.where(last < 0, 0.0, out)


def compute_metrics_batch(
    t: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    active: np.ndarray,
    *,
    bands: tuple[float, ...] = (0.02, 0.05),
    limiter_names: tuple[str, ...] = (),
) -> list[dict]:
    """``compute_metrics`` of m runs at once, the same values (each row's own y[0] as y0): ``y``
    (m, N+1), ``u`` (m, N, n_u), ``active`` (m, N+1, n_lim). A sweep computes tens of thousands,
    and per run the numpy calls cost as much as the closed loop itself."""
    t = np.asarray(t, dtype=float)
    y = np.ascontiguousarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    u = u[..., None] if u.ndim == 2 else u
    active = np.asarray(active, dtype=bool)
    active = active[..., None] if active.ndim == 2 else active
    m = y.shape[0]
    names = tuple(limiter_names) or tuple(f"limiter{j}" for j in range(active.shape[2]))
    y0 = y[:, 0]
    scale = np.abs(y0)
    settling = {band_label(b): _settling_batch(t, y, b * scale) for b in bands}
    with np.errstate(divide="ignore", invalid="ignore"):
        opposite = -np.copysign(1.0, y0)[:, None] * y
        overshoot = np.maximum(0.0, opposite.max(axis=1)) / scale
    overshoot = np.where(y0 != 0.0, overshoot, np.where(np.any(y != 0.0, axis=1), math.inf, 0.0))
    abs_y = np.abs(y)
    dt = np.diff(t)
    iae = np.sum(0.5 * (abs_y[:, 1:] + abs_y[:, :-1]) * dt, axis=1)
    ty = t * abs_y
    itae = np.sum(0.5 * (ty[:, 1:] + ty[:, :-1]) * dt, axis=1)
    peak = y[np.arange(m), np.argmax(abs_y, axis=1)]
    max_u = np.max(np.abs(u), axis=(1, 2)) if u.size else np.zeros(m)
    # the sum over each run's active samples as compute_metrics forms it (np.sum of dt[mask]: the
    # same pairwise rounding), on contiguous masks, skipped where the limiter never acted (the
    # sum of none is 0.0)
    masks = np.ascontiguousarray(active[:, :-1, :].transpose(0, 2, 1))  # (m, n_lim, N)
    acted = masks.any(axis=2).tolist()
    add = np.add.reduce
    lim_time = [[float(add(dt[mask])) if hit else 0.0 for mask, hit in zip(run, hits)]
                for run, hits in zip(masks, acted)]
    # Python floats and bools through tolist (the same values as float() of each element)
    lim_hit = active.any(axis=1).tolist()
    times = [dict(zip(settling, row)) for row in zip(*(v.tolist() for v in settling.values()))]
    out = []
    for i, (o, a, ta, p, mu) in enumerate(zip(overshoot.tolist(), iae.tolist(), itae.tolist(),
                                                peak.tolist(), max_u.tolist())):
        st = times[i]
        out.append({
            "settling_time": st, "settled": {k: math.isfinite(v) for k, v in st.items()},
            "overshoot": o, "iae": a, "itae": ta, "peak": p, "max_abs_u": mu,
            "limiter_time": dict(zip(names, lim_time[i])),
            "limiter_hit": dict(zip(names, lim_hit[i])),
        })
    return out
