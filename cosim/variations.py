"""Plant variations: drawing them (seeded) and running a controller on each, in closed loop with the
FMU.

A variation is an initial state and a set of plant parameter values, each a spread in percent
around its nominal value or a range. ``run_variations`` runs a batch of them in lockstep: one FMU
instance per variation, stepped together, the controller called once per sample for the whole
batch (as ``cosim.closed_loop.run_closed_loop``, but each run with its own parameters, set as start
values before initialization). The instances stay open in their thread between calls and are
reset between runs, since opening one costs about half a closed-loop run of the HydraulicDrive.
An FMU failure ends only its own run.
"""

from __future__ import annotations

import threading
from typing import Callable, Mapping, Sequence

import numpy as np

from cosim.errors import FMUError, ScenarioError
from cosim.metrics import compute_metrics, limiter_active
from cosim.scenario import PlantConfig

__all__ = ["nominal_parameters", "sample_variations", "run_variations", "close_sessions"]

_STREAM = 0x5EE9  # the variations' own stream of the scenario seed
_LOCAL = threading.local()


def nominal_parameters(model, plant: PlantConfig, names: Sequence[str]) -> dict[str, float]:
    """The nominal value of each parameter in ``names``: the plant's override, else the FMU's
    start value (``model`` a ``ModelInfo``). Raises ``ScenarioError`` for a name that is not a
    parameter with a start value."""
    from cosim.fmu import require_variables

    out = {}
    for name in names:
        (var,) = require_variables(model, [name], f"sweep.spread_percent.{name}")
        if var.causality != "parameter":
            raise ScenarioError(f"{name!r} has causality {var.causality!r}, expected 'parameter'",
                                f"sweep.spread_percent.{name}")
        value = plant.parameters.get(name, var.start)
        if value is None:
            raise ScenarioError(f"parameter {name!r} has no start value: give it in "
                                "plant.parameters", f"sweep.spread_percent.{name}")
        out[name] = float(value)
    return out


def sample_variations(n: int, seed: int, *, x_low, x_high, nominal: Mapping[str, float],
                      spread_percent: Mapping[str, float] | None = None,
                      ranges: Mapping[str, tuple[float, float]] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """``n`` variations: initial states (n, n_x) uniform in [x_low, x_high] and parameters
    (n, n_p) uniform within +-spread percent of ``nominal`` or within ``ranges`` (lo, hi).

    Returns (x0, parameters, parameter names: the spread ones, then the ranged ones, each sorted).
    Variation i is the same whatever the batching or the number of workers.
    """
    spread = dict(spread_percent or {})
    ranges = dict(ranges or {})
    both = sorted(set(spread) & set(ranges))
    if both:
        raise ScenarioError(f"parameter {both[0]!r} has both a spread and a range",
                            f"sweep.spread_percent.{both[0]}")
    low, high = [], []
    names = tuple(sorted(spread)) + tuple(sorted(ranges))
    for name in sorted(spread):
        if not spread[name] >= 0:
            raise ScenarioError(f"a spread must be >= 0 percent, got {spread[name]}",
                                f"sweep.spread_percent.{name}")
        a = nominal[name] * (1.0 - spread[name] / 100.0)
        b = nominal[name] * (1.0 + spread[name] / 100.0)
        low.append(min(a, b))
        high.append(max(a, b))
    for name in sorted(ranges):
        lo, hi = map(float, ranges[name])
        if not hi >= lo:
            raise ScenarioError(f"range_min {lo} is above range_max {hi}", f"sweep.range_min.{name}")
        low.append(lo)
        high.append(hi)
    x_low, x_high = np.asarray(x_low, dtype=float), np.asarray(x_high, dtype=float)
    rng = np.random.default_rng([int(seed), _STREAM])
    x0 = x_low + (x_high - x_low) * rng.random((int(n), x_low.size))
    p_low, p_high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    params = p_low + (p_high - p_low) * rng.random((int(n), len(names)))
    return x0, params, names


def _open_sessions(path: str, plant: PlantConfig, read: list[str], base: tuple, n: int) -> list:
    """``n`` open CoSimSessions of this thread for the FMU at ``path``, kept between calls."""
    from cosim.fmu import CoSimSession

    key = (path, plant.inputs, tuple(read), plant.ts, base)
    pool = getattr(_LOCAL, "sessions", None)
    if pool is None or pool[0] != key:
        close_sessions()
        pool = _LOCAL.sessions = (key, [])
    while len(pool[1]) < n:
        pool[1].append(CoSimSession(path, plant.inputs, read, plant.ts, parameters=dict(base),
                                    instance_name=f"variation_{len(pool[1])}"))
    return pool[1][:n]


def _drop_session(session) -> None:
    pool = getattr(_LOCAL, "sessions", None)
    if pool is not None and session in pool[1]:
        pool[1].remove(session)
    session.close()


def close_sessions() -> None:
    """Close the FMU instances this thread keeps open between ``run_variations`` calls."""
    pool = getattr(_LOCAL, "sessions", None)
    _LOCAL.sessions = None
    for s in (pool[1] if pool else []):
        s.close()


def _base_parameters(path: str, plant: PlantConfig) -> tuple[tuple[str, float], ...]:
    from cosim.fmu import plant_parameters, read_model

    return tuple(sorted(plant_parameters(plant, read_model(path)).items()))


def run_variations(path: str, plant: PlantConfig, controller: Callable, x0: np.ndarray,
                   parameters: np.ndarray, parameter_names: Sequence[str], duration: float, *,
                   bands: tuple[float, ...] = (0.02, 0.05)) -> tuple[list[dict | None], dict[int, str]]:
    """Closed loops of ``controller`` ((b, n_x) -> (b, n_u), clipped to the actuator limits) on
    the FMU at ``path`` in Co-Simulation at ``plant.ts``, one per variation: initial state
    ``x0[j]`` (m, n_x) and parameters ``parameters[j]`` (m, n_p, named ``parameter_names``, on top
    of ``plant.parameters``), ``duration`` s each.

    Returns (metrics per variation: ``compute_metrics`` of the first output with ``bands``, plus
    ``final_state`` (n_x,); None where the FMU failed) and the failures (j -> message).
    """
    from cosim.fmu import check_start, start_values

    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    parameters = np.asarray(parameters, dtype=float).reshape(len(x0), len(parameter_names))
    read = list(dict.fromkeys([*plant.states, *plant.outputs,
                               *[lim.activity or lim.variable for lim in plant.limiters]]))
    cols_x = [read.index(v) for v in plant.states]
    col_y = read.index(plant.outputs[0])
    steps = int(round(duration / plant.ts))
    if steps < 1:
        raise ScenarioError(f"duration {duration} s is shorter than one sample", "sweep.duration")
    u_min = np.asarray(plant.input_min, dtype=float)
    u_max = np.asarray(plant.input_max, dtype=float)
    m, n_u = len(x0), u_min.size
    raw = np.full((m, steps + 1, len(read)), np.nan)
    u_all = np.full((m, steps, n_u), np.nan)
    sessions = _open_sessions(path, plant, read, _base_parameters(path, plant), m)
    errors: dict[int, str] = {}
    alive = []
    for j, s in enumerate(sessions):
        start = dict(zip(parameter_names, map(float, parameters[j])))
        start.update(start_values(plant, x0[j]))
        try:
            raw[j, 0] = s.reset(start)
            check_start(plant, x0[j], raw[j, 0, cols_x], fmu=str(path))
            alive.append(j)
        except FMUError as err:
            errors[j] = f"reset: {err}"
            _drop_session(s)
    for k in range(steps):
        if not alive:
            break
        x = raw[alive, k][:, cols_x]
        u = np.clip(np.asarray(controller(x), dtype=float).reshape(len(alive), n_u), u_min, u_max)
        still = []
        for j, u_j in zip(alive, u):
            u_all[j, k] = u_j
            try:
                raw[j, k + 1] = sessions[j].step(u_j)
                still.append(j)
            except FMUError as err:
                errors[j] = f"step {k} (t = {k * plant.ts:g} s): {err}"
                _drop_session(sessions[j])
        alive = still
    t = np.arange(steps + 1) * plant.ts
    names = tuple(lim.name for lim in plant.limiters)
    out: list[dict | None] = []
    for j in range(m):
        if j in errors:
            out.append(None)
            continue
        active = np.zeros((steps + 1, len(plant.limiters)), dtype=bool)
        for i, lim in enumerate(plant.limiters):
            active[:, i] = limiter_active(raw[j, :, read.index(lim.activity or lim.variable)],
                                          lim.lower, lim.upper, activity_output=bool(lim.activity))
        metrics = compute_metrics(t, raw[j, :, col_y], u_all[j], active, bands=tuple(bands),
                                  limiter_names=names)
        metrics["final_state"] = raw[j, -1, cols_x].tolist()
        out.append(metrics)
    return out, errors
