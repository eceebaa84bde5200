"""Plant variations: drawing them (seeded) and running a controller on each, in closed loop with the
FMU.

A variation is an initial state and a set of plant parameter values, each a spread in percent
around its nominal value or a range. ``run_variations`` runs a batch of them through the one
closed loop, ``cosim.closed_loop.run_closed_loop``, each run with its own parameters (set as start
values before initialization), and computes their metrics. An FMU failure ends only its own run.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from cosim.closed_loop import close_sessions, run_closed_loop
from cosim.errors import ScenarioError
from cosim.metrics import compute_metrics_batch
from cosim.scenario import PlantConfig

__all__ = ["nominal_parameters", "sample_variations", "run_variations", "close_sessions"]

_STREAM = 0x5EE9  # the variations' own stream of the scenario seed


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


def run_variations(path: str, plant: PlantConfig, controller: Callable, x0: np.ndarray,
                   parameters: np.ndarray, parameter_names: Sequence[str], duration: float, *,
                   bands: tuple[float, ...] = (0.02, 0.05),
                   engine: str = "auto") -> tuple[list[dict | None], dict[int, str]]:
    """Closed loops of ``controller`` ((b, n_x) -> (b, n_u), clipped to the actuator limits) on
    the FMU at ``path`` in Co-Simulation at ``plant.ts``, one per variation: initial state
    ``x0[j]`` (m, n_x) and parameters ``parameters[j]`` (m, n_p, named ``parameter_names``, on top
    of ``plant.parameters``), ``duration`` s each; ``cosim.closed_loop.run_closed_loop`` with
    ``engine``.

    Returns (metrics per variation: ``compute_metrics`` of the first output with ``bands``, plus
    ``final_state`` (n_x,); None where the FMU failed) and the failures (j -> message).
    """
    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    parameters = np.asarray(parameters, dtype=float).reshape(len(x0), len(parameter_names))
    result = run_closed_loop(path, plant, controller, x0, duration,
                             variations=(tuple(parameter_names), parameters), engine=engine,
                             on_error="record")
    ok = [j for j in range(len(x0)) if j not in result.errors]
    out: list[dict | None] = [None] * len(x0)
    metrics = compute_metrics_batch(result.t, result.y[ok, :, 0], result.u[ok], result.active[ok],
                                    bands=tuple(bands), limiter_names=result.limiter_names)
    for j, m in zip(ok, metrics):
        m["final_state"] = result.x[j, -1].tolist()
        out[j] = m
    return out, result.errors
