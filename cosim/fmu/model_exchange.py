"""Model Exchange: an instance held in continuous-time mode to evaluate the right-hand side (the
linearization in ``cosim.baseline``), and whole runs through FMPy's CVode.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Mapping, Sequence

import numpy as np

from cosim.errors import FMUError
from cosim.fmu.description import read_model, require_variables
from cosim.fmu.instance import STATUS_NAMES, FMUInstance, FMULogger

__all__ = ["ModelExchangeInstance", "simulate_me"]


class ModelExchangeInstance(FMUInstance):
    """A Model Exchange instance initialized and held in continuous-time mode, to evaluate the
    right-hand side at chosen states and inputs (no integration, no events).

    ``inputs`` (n_in names, real) are set by ``derivatives``; ``parameters`` and ``start`` (name ->
    value) are set before initialization. ``states`` names the n_cont continuous states in the
    order of the FMU's state vector. Use as a context manager; ``close()`` terminates, frees the
    instance and removes the extracted files, also after a failure half-way through opening.
    """

    def __init__(self, path: str | os.PathLike, inputs: Sequence[str],
                 parameters: Mapping[str, float] | None = None,
                 start: Mapping[str, float] | None = None, *, instance_name: str = "cosim-me"):
        super().__init__(path, "me")
        self.inputs = tuple(inputs)
        self.states = self.model.states
        self._in_vars = require_variables(self.model, self.inputs, "plant.inputs")
        values = {**(parameters or {}), **(start or {})}
        require_variables(self.model, list(values), "plant.parameters")
        try:
            self._instantiate(instance_name)
            self._initialize(values)
        except BaseException:
            self.close()
            raise

    def _initialize(self, values: Mapping[str, float]) -> None:
        """Set ``values``, initialize, and enter continuous-time mode."""
        model, fmu, p = self.model, self._fmu, self._prefix
        v3 = model.fmi_version == 3
        if not v3:
            self._call("fmi2SetupExperiment", fmu.setupExperiment, startTime=0.0)
        self._suffix = "Float64" if v3 else "Real"
        self._set_real = fmu.setFloat64 if v3 else fmu.setReal
        for name, value in values.items():
            self._call(f"{p}Set{self._suffix}", self._set_real, [model.variables[name].vr],
                       [float(value)])
        if v3:
            self._call("fmi3EnterInitializationMode", fmu.enterInitializationMode, startTime=0.0)
        else:
            self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        self._call(f"{p}ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True
        if v3:
            self._call("fmi3UpdateDiscreteStates", fmu.updateDiscreteStates)
        else:
            self._call("fmi2NewDiscreteStates", fmu.newDiscreteStates)
        self._call(f"{p}EnterContinuousTimeMode", fmu.enterContinuousTimeMode)
        n = len(self.states)
        self._x = (ctypes.c_double * n)()
        self._dx = (ctypes.c_double * n)()
        self._get_dx = (fmu.getContinuousStateDerivatives if v3 else fmu.getDerivatives,
                        f"{p}GetContinuousStateDerivatives" if v3 else "fmi2GetDerivatives")
        self._u_vr = [v.vr for v in self._in_vars]

    def state_vector(self) -> np.ndarray:
        """The continuous states (n_cont,) after initialization (or as last set)."""
        self._call(f"{self._prefix}GetContinuousStates", self._fmu.getContinuousStates, self._x,
                   len(self._x))
        return np.array(self._x[:])

    def nominals(self) -> np.ndarray:
        """The nominal value of each continuous state (n_cont,)."""
        out = (ctypes.c_double * len(self._x))()
        self._call(f"{self._prefix}GetNominalsOfContinuousStates",
                   self._fmu.getNominalsOfContinuousStates, out, len(out))
        return np.array(out[:])

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state derivatives (n_cont,) at states ``x`` (n_cont,) and inputs ``u`` (n_in,), in
        the FMU's units per second; the modes stay as initialized."""
        if self._fmu is None:
            raise FMUError("instance is closed", fmu=self.model.path.name)
        self._x[:] = [float(v) for v in np.asarray(x, dtype=float).reshape(-1)]
        self._call(f"{self._prefix}SetContinuousStates", self._fmu.setContinuousStates, self._x,
                   len(self._x))
        self._call(f"{self._prefix}Set{self._suffix}", self._set_real, self._u_vr,
                   [float(v) for v in np.asarray(u, dtype=float).reshape(-1)])
        method, name = self._get_dx
        self._call(name, method, self._dx, len(self._dx))
        return np.array(self._dx[:])


def simulate_me(
    path: str | os.PathLike,
    inputs: Sequence[str],
    outputs: Sequence[str],
    U: np.ndarray,
    ts: float,
    start: Mapping[str, float] | None = None,
    parameters: Mapping[str, float] | None = None,
    *,
    relative_tolerance: float = 1e-8,
) -> np.ndarray:
    """Model Exchange run through FMPy's CVode with event handling; returns Y (N+1, n_out).

    ``U`` (N, n_in) is held (ZOH) over [k ts, (k+1) ts): each jump is an input event. Y[k] is the
    output at t = k ts before the input jump there (as a CoSimSession returns it).
    """
    from fmpy import simulate_fmu

    model = read_model(path)
    if "me" not in model.interfaces:
        raise FMUError(f"{model.path.name} does not support Model Exchange")
    require_variables(model, list(inputs), "plant.inputs")
    require_variables(model, list(outputs), "plant.outputs")
    U = np.asarray(U, dtype=float)
    if U.ndim == 1:
        U = U[:, None]
    n = U.shape[0]
    t = np.arange(n + 1) * ts
    table = np.zeros(2 * n, dtype=[("time", np.float64)] + [(name, np.float64) for name in inputs])
    table["time"][0::2] = t[:-1]
    table["time"][1::2] = t[1:]
    for j, name in enumerate(inputs):
        table[name][0::2] = U[:, j]
        table[name][1::2] = U[:, j]
    values = {**(parameters or {}), **(start or {})}
    logger = FMULogger()

    def log(*args):
        status, category, message = args[-3], args[-2], args[-1]
        logger.add(status, category, message)

    try:
        result = simulate_fmu(
            str(model.path), validate=False, fmi_type="ModelExchange", start_time=0.0,
            stop_time=n * ts, solver="CVode", relative_tolerance=relative_tolerance,
            output_interval=ts, start_values=values, input=table, output=list(outputs),
            record_events=True, logger=log,
        )
    except Exception as exc:
        function = getattr(exc, "function", None)
        status = getattr(exc, "status", None)
        raise FMUError(str(exc), function=function,
                       status=STATUS_NAMES[status] if isinstance(status, int) and 0 <= status < 6 else None,
                       log=logger.text(), fmu=model.path.name) from None
    times = result["time"]
    # first row at or after each grid time (rows at events come in before/after pairs)
    rows = np.searchsorted(times, t - 1e-9 * ts)
    rows = np.minimum(rows, len(times) - 1)
    if not np.allclose(times[rows], t, atol=1e-9 * ts + 1e-12):
        raise FMUError(f"{model.path.name}: ME result misses grid times", fmu=model.path.name)
    return np.column_stack([np.asarray(result[name], dtype=float)[rows] for name in outputs])
