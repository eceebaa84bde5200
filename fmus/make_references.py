"""Write the reference results ``fmus/<Name>/reference.csv`` by an independent integration.

The equations are re-implemented here from docs/plants.md (not from the C models) and
integrated with scipy's DOP853 at rtol 1e-11, each limiter a hybrid automaton with located
events: a free state stops at its bound when the push there points outward, a bound state leaves
when the push turns inward, the hard stop resets the velocity at impact. The input is held (ZOH)
over each sample period Ts, as a Co-Simulation master applies it.

Run: python fmus/make_references.py   (the CSVs are committed; tests/test_plants.py reads them)
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

RTOL, ATOL = 1e-11, 1e-13
TS = 0.01


def _integrate(rhs, indicators, update, x, modes, u_of_k, n_steps, ts=TS):
    """Hybrid integration on the grid. ``rhs(x, modes, u)``, ``indicators(x, modes, u)`` (list of
    functions of x, each >= 0 while modes hold) and ``update(x, modes, u) -> (x, modes)``."""
    xs, ms, us = [np.array(x, float)], [tuple(modes)], []
    x = np.array(x, float)
    for k in range(n_steps):
        u = u_of_k(k)
        us.append(u)
        t0, t1 = k * ts, (k + 1) * ts
        x, modes = update(x, modes, u)
        t = t0
        for _ in range(1000):
            events = []
            for i in range(len(indicators(x, modes, u))):
                def ev(tt, y, i=i, modes=modes, u=u):
                    return indicators(y, modes, u)[i]
                ev.terminal = True
                ev.direction = -1
                events.append(ev)
            sol = solve_ivp(lambda tt, y: rhs(y, modes, u), (t, t1), x, method="DOP853",
                            rtol=RTOL, atol=ATOL, events=events)
            x = sol.y[:, -1]
            if sol.status == 1:
                t = sol.t[-1]
                x, modes = update(x, modes, u)
                if t1 - t < 1e-14:
                    break
                continue
            break
        xs.append(x.copy())
        ms.append(tuple(modes))
    us.append(us[-1])
    return np.array(xs), np.array(ms), np.array(us)


def _saturation_update(x, mode, bound, f_upper, f_lower):
    if mode == 0:
        if x >= bound * (1 - 1e-9) and f_upper > 0:
            mode = 1
        elif x <= -bound * (1 - 1e-9) and f_lower < 0:
            mode = -1
    elif mode == 1 and f_upper < 0:
        mode = 0
    elif mode == -1 and f_lower > 0:
        mode = 0
    x = bound * mode if mode else min(max(x, -bound), bound)
    return x, mode


def saturation_link(n_steps=200, u_of_k=None):
    """``u_of_k(k)``: the input held over sample k (default: a 1 Hz sine of amplitude 1)."""
    k, T, D = 2.0, 0.1, 1.0

    def f(x, u):
        return (k * u - x) / T

    def rhs(y, modes, u):
        return [0.0 if modes[0] else f(y[0], u)]

    def indicators(y, modes, u):
        if modes[0] == 1:
            return [f(D, u) + 1e-12]
        if modes[0] == -1:
            return [-f(-D, u) + 1e-12]
        return [D - abs(y[0])]

    def update(y, modes, u):
        x, m = _saturation_update(y[0], modes[0], D, f(D, u), f(-D, u))
        return np.array([x]), [m]

    def sine(i):
        return 1.0 * math.sin(2 * math.pi * 1.0 * i * TS)

    X, M, U = _integrate(rhs, indicators, update, [0.0], [0], u_of_k or sine, n_steps)
    return {"u": U, "x": X[:, 0], "x_limited": M[:, 0]}


def hard_stop_link(n_steps=200, u_of_k=None):
    """``u_of_k(k)``: the input held over sample k (default: a 1 Hz sine of amplitude 0.8)."""
    k, T, xi, D = 1.0, 0.05, 0.3, 0.5

    def force(x, u):
        return (k * u - x) / T**2

    def rhs(y, modes, u):
        if modes[0]:
            return [0.0, 0.0]
        return [y[1], force(y[0], u) - 2 * xi * y[1] / T]

    def indicators(y, modes, u):
        if modes[0] == 1:
            return [force(D, u) + 1e-12]
        if modes[0] == -1:
            return [-force(-D, u) + 1e-12]
        return [D - abs(y[0])]

    def update(y, modes, u):
        x1, x2 = float(y[0]), float(y[1])
        m = modes[0]
        if m == 0:
            if x1 >= D * (1 - 1e-9) and x2 >= 0:
                x1, x2 = D, 0.0
                if force(D, u) > 0:
                    m = 1
            elif x1 <= -D * (1 - 1e-9) and x2 <= 0:
                x1, x2 = -D, 0.0
                if force(-D, u) < 0:
                    m = -1
        elif m == 1 and force(D, u) < 0:
            m = 0
        elif m == -1 and force(-D, u) > 0:
            m = 0
        if m:
            x1, x2 = m * D, 0.0
        return np.array([x1, x2]), [m]

    def sine(i):
        return 0.8 * math.sin(2 * math.pi * 1.0 * i * TS)

    X, M, U = _integrate(rhs, indicators, update, [0.0, 0.0], [0], u_of_k or sine, n_steps)
    return {"u": U, "x1": X[:, 0], "x2": X[:, 1], "at_stop": M[:, 0]}


def hydraulic_drive(n_steps=300):
    E, V, G, q, L, J, b = 1.4e9, 0.8e-3, 3.333e-3, 6.366e-6, 2.0e-12, 1.0, 0.1
    D1, D2, Tg, kk = 0.30, 20.0, 0.05, 0.06
    mpa = 1e6

    def fg(g, u):
        return (kk * u - g) / Tg

    def fp(y, p):  # MPa/s
        return E / V * (G * y[0] - q * y[2] - L * mpa * p) / mpa

    def rhs(y, modes, u):
        g, p, w, _ = y
        return [0.0 if modes[0] else fg(g, u),
                0.0 if modes[1] else fp(y, p),
                (q * mpa * p - b * w) / J,
                w]

    def indicators(y, modes, u):
        out = []
        if modes[0] == 1:
            out.append(fg(D1, u) + 1e-12)
        elif modes[0] == -1:
            out.append(-fg(-D1, u) + 1e-12)
        else:
            out.append(D1 - abs(y[0]))
        if modes[1] == 1:
            out.append(fp(y, D2) + 1e-9)
        elif modes[1] == -1:
            out.append(-fp(y, -D2) + 1e-9)
        else:
            out.append(D2 - abs(y[1]))
        return out

    def update(y, modes, u):
        y = np.array(y, float)
        m = list(modes)
        for _ in range(2):
            y[0], m[0] = _saturation_update(y[0], m[0], D1, fg(D1, u), fg(-D1, u))
            y[1], m[1] = _saturation_update(y[1], m[1], D2, fp(y, D2), fp(y, -D2))
        return y, m

    def u_of_k(i):
        # a meander of +-10 V with a 1.2 s period: drives the cradle and the relief valve
        return 10.0 if (i * TS) % 1.2 < 0.6 else -10.0

    X, M, U = _integrate(rhs, indicators, update, [0.0, 0.0, 0.0, 0.0], [0, 0], u_of_k, n_steps)
    return {"u": U, "gamma": X[:, 0], "p": X[:, 1], "omega": X[:, 2], "phi": X[:, 3],
            "gamma_limited": M[:, 0], "p_limited": M[:, 1]}


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    n = len(next(iter(columns.values())))
    names = ["time"] + list(columns)
    data = np.column_stack([np.arange(n) * TS] + [np.asarray(c, float) for c in columns.values()])
    tmp = path.with_suffix(".csv.tmp")
    header = ("# reference by fmus/make_references.py: scipy DOP853 rtol 1e-11 with located events; "
              "u[k] is held over [t[k], t[k+1])\n")
    with open(tmp, "w") as f:
        f.write(header)
        f.write(",".join(names) + "\n")
        for row in data:
            f.write(",".join(f"{v:.15g}" for v in row) + "\n")
    os.replace(tmp, path)


def main() -> None:
    root = Path(__file__).resolve().parent
    write_csv(root / "SaturationLink" / "reference.csv", saturation_link())
    write_csv(root / "HardStopLink" / "reference.csv", hard_stop_link())
    write_csv(root / "HydraulicDrive" / "reference.csv", hydraulic_drive())


if __name__ == "__main__":
    main()
