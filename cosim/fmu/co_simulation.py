"""The Co-Simulation stepping session of an FMU (FMI 2.0 and 3.0, ours or a user's).

``CoSimSession`` instantiates once and resets between runs (``fmi2Reset`` / ``fmi3Reset``):
re-instantiating thousands of times is slow and known to crash FMPy. Its hot path calls the FMU's
C functions directly with value references and buffers prepared once.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Mapping, Sequence

import numpy as np

from cosim.errors import FMUError, ScenarioError
from cosim.fmu.description import FMUVariable, require_variables
from cosim.fmu.instance import STATUS_NAMES, FMUInstance

__all__ = ["CoSimSession"]

# FMI type name -> (ctypes element type, getter suffix, setter suffix)
_TYPES_FMI2 = {
    "Real": (ctypes.c_double, "Real"),
    "Integer": (ctypes.c_int, "Integer"),
    "Enumeration": (ctypes.c_int, "Integer"),
    "Boolean": (ctypes.c_int, "Boolean"),
}
_TYPES_FMI3 = {
    "Float64": (ctypes.c_double, "Float64"),
    "Float32": (ctypes.c_float, "Float32"),
    "Int8": (ctypes.c_int8, "Int8"),
    "UInt8": (ctypes.c_uint8, "UInt8"),
    "Int16": (ctypes.c_int16, "Int16"),
    "UInt16": (ctypes.c_uint16, "UInt16"),
    "Int32": (ctypes.c_int32, "Int32"),
    "UInt32": (ctypes.c_uint32, "UInt32"),
    "Int64": (ctypes.c_int64, "Int64"),
    "UInt64": (ctypes.c_uint64, "UInt64"),
    "Enumeration": (ctypes.c_int64, "Int64"),
    "Boolean": (ctypes.c_bool, "Boolean"),
}


class CoSimSession(FMUInstance):
    """A Co-Simulation FMU opened once for many runs.

    ``inputs`` (n_in names) are set before each step and held over ``ts`` (s); ``outputs`` (n_out
    names, any type, returned as float64) are read after. ``parameters`` (name -> value) are set
    before every initialization. Use as a context manager; ``close()`` terminates and frees.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        inputs: Sequence[str],
        outputs: Sequence[str],
        ts: float,
        parameters: Mapping[str, float] | None = None,
        *,
        debug_logging: bool = False,
        instance_name: str = "cosim",
    ):
        if not ts > 0:
            raise ScenarioError(f"sample period ts = {ts} must be > 0", key="plant.ts")
        super().__init__(path, "cs")
        self.inputs = tuple(inputs)
        self.outputs = tuple(outputs)
        self.ts = float(ts)
        self.parameters = dict(parameters or {})
        self._in_vars = require_variables(self.model, self.inputs, "plant.inputs")
        self._out_vars = require_variables(self.model, self.outputs, "plant.outputs")
        require_variables(self.model, list(self.parameters), "plant.parameters")
        self._needs_reset = False
        self._warned = False
        self._k = 0
        self._open(debug_logging, instance_name)

    # ---- lifecycle ----------------------------------------------------------------------------

    def _open(self, debug_logging: bool, instance_name: str) -> None:
        self._types = _TYPES_FMI3 if self.model.fmi_version == 3 else _TYPES_FMI2
        try:
            self._instantiate(instance_name, debug_logging)
            self._prepare_buffers()
        except BaseException:
            self.close()
            raise

    def _prepare_buffers(self) -> None:
        """Group the inputs and outputs by type, with buffers reused at every step. The C functions
        are bound anew (not FMPy's objects) with plain pointer arguments, so a call converts only
        integers and floats."""
        c_void = ctypes.c_void_p
        self._component = ctypes.cast(self._fmu.component, c_void).value
        self._set_groups = self._make_groups(self._in_vars, "Set")
        self._get_groups = self._make_groups(self._out_vars, "Get")
        self._y = np.zeros(len(self._out_vars))
        if self.model.fmi_version == 3:
            self._do_step = self._bind("fmi3DoStep", ctypes.c_int, c_void, ctypes.c_double,
                                       ctypes.c_double, ctypes.c_bool, c_void, c_void, c_void, c_void)
            self._flags = (ctypes.c_bool * 3)()
            self._last_time = ctypes.c_double()
            base = ctypes.addressof(self._flags)
            self._flag_refs = (base, base + 1, base + 2, ctypes.addressof(self._last_time))
        else:
            self._do_step = self._bind("fmi2DoStep", ctypes.c_int, c_void, ctypes.c_double,
                                       ctypes.c_double, ctypes.c_int)
            self._flag_refs = ()

    def _bind(self, name: str, restype, *argtypes):
        try:
            return ctypes.CFUNCTYPE(restype, *argtypes)((name, self._fmu.dll))
        except AttributeError:
            raise FMUError(f"the library does not export {name}", fmu=self.model.path.name) from None

    def _make_groups(self, variables: Sequence[FMUVariable], verb: str) -> list[tuple]:
        groups: dict[str, list[int]] = {}
        for i, var in enumerate(variables):
            if var.type not in self._types:
                raise FMUError(f"{self.model.path.name}: variable {var.name} of type {var.type} "
                               "cannot be exchanged")
            groups.setdefault(var.type, []).append(i)
        result = []
        v3 = self.model.fmi_version == 3
        c_void, c_size = ctypes.c_void_p, ctypes.c_size_t
        for type_name, idx in groups.items():
            ctype, suffix = self._types[type_name]
            name = f"{self._prefix}{verb}{suffix}"
            n = len(idx)
            func = self._bind(name, ctypes.c_int, c_void, c_void, c_size, c_void,
                              *((c_size,) if v3 else ()))
            vr_array = (ctypes.c_uint * n)(*[variables[i].vr for i in idx])
            values = (ctype * n)()
            self._keep = getattr(self, "_keep", []) + [vr_array, values]
            args = (self._component, ctypes.addressof(vr_array), n, ctypes.addressof(values))
            args += (n,) if v3 else ()
            view = np.ctypeslib.as_array(values) if ctype is ctypes.c_double else None
            where = slice(idx[0], idx[-1] + 1) if idx == list(range(idx[0], idx[-1] + 1)) else np.asarray(idx)
            result.append((name, func, args, where, values, view))
        return result

    def _fail(self, function: str, status: int, time: float) -> None:
        name = STATUS_NAMES[status] if 0 <= status < 6 else str(status)
        self._initialized = False
        raise FMUError(f"at t = {time:.6g} s", function=function, status=name,
                       log=self._logger.text(), fmu=self.model.path.name)

    # ---- runs ---------------------------------------------------------------------------------

    def _set_values(self, values: Mapping[str, float], what: str) -> None:
        fmu = self._fmu
        for name, value in values.items():
            var = self.model.variables.get(name)
            if var is None:
                require_variables(self.model, [name], what)
            if var.type not in self._types:
                raise FMUError(f"{self.model.path.name}: cannot set {name} of type {var.type}")
            suffix = self._types[var.type][1]
            setter = getattr(fmu, f"set{suffix}")
            if suffix == "Boolean":
                value = bool(value)
            elif suffix not in ("Real", "Float64", "Float32"):
                if float(value) != int(value):
                    raise ScenarioError(f"{name} is an integer variable, got {value}", key=what)
                value = int(value)
            else:
                value = float(value)
            self._call(f"{self._prefix}Set{suffix}", setter, [var.vr], [value])

    def reset(self, start: Mapping[str, float] | None = None) -> np.ndarray:
        """Re-initialize at t = 0 with ``parameters`` and ``start`` (name -> value, e.g. initial
        states); returns the outputs at t = 0, shape (n_out,). Never re-instantiates."""
        if self._fmu is None:
            raise FMUError("session is closed", fmu=self.model.path.name)
        fmu = self._fmu
        self._logger.messages.clear()
        if self._needs_reset:
            self._call(f"{self._prefix}Reset", fmu.reset)
        self._needs_reset = True
        self._initialized = False
        self._set_values(self.parameters, "plant.parameters")
        if start:
            self._set_values(start, "start")
        if self.model.fmi_version == 3:
            self._call("fmi3EnterInitializationMode", fmu.enterInitializationMode, startTime=0.0)
            self._call("fmi3ExitInitializationMode", fmu.exitInitializationMode)
        else:
            self._call("fmi2SetupExperiment", fmu.setupExperiment, startTime=0.0)
            self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
            self._call("fmi2ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True
        self._warned = False
        self._k = 0
        return self._read_outputs(0.0)

    def _read_outputs(self, time: float) -> np.ndarray:
        y = self._y
        for name, func, args, idx, values, view in self._get_groups:
            status = func(*args)
            if status > 1:
                self._fail(name, status, time)
            y[idx] = view if view is not None else [float(x) for x in values]
        return y.copy()

    def _set_inputs(self, u: Sequence[float] | np.ndarray, caller: str) -> None:
        if not self._initialized:
            raise FMUError(f"{caller}() before reset() or after a failure", fmu=self.model.path.name)
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape[0] != len(self._in_vars):
            raise ValueError(f"u has {u.shape[0]} values, the session has {len(self._in_vars)} inputs")
        t = self._k * self.ts
        for name, func, args, idx, values, view in self._set_groups:
            if view is not None:
                view[:] = u[idx]
            else:
                for j, x in enumerate(u[idx]):
                    values[j] = _to_c(values, x)
            status = func(*args)
            if status > 1:
                self._fail(name, status, t)

    def step(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Hold ``u`` (n_in,) over one ts; returns the outputs (n_out,) at the end of the step."""
        self._set_inputs(u, "step")
        self.advance()
        return self._read_outputs(self._k * self.ts)

    def exchange(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Set ``u`` (n_in,) and return the outputs (n_out,) at the same communication point,
        without stepping: the read of an FMU with direct feedthrough (a controller FMU) in a
        master that steps it afterwards with ``advance``."""
        self._set_inputs(u, "exchange")
        return self._read_outputs(self._k * self.ts)

    def advance(self) -> None:
        """doStep over one ts with the inputs last set."""
        if not self._initialized:
            raise FMUError("advance() before reset() or after a failure", fmu=self.model.path.name)
        t = self._k * self.ts
        status = self._do_step(self._component, t, self.ts, True, *self._flag_refs)
        if status > 1:
            self._fail(f"{self._prefix}DoStep", status, t)
        if status == 1 and not self._warned:
            self._warn(f"{self._prefix}DoStep", t)
        self._k += 1

    def _warn(self, function: str, time: float) -> None:
        """Once per run: the FMU said its result is not quite right (loss of accuracy)."""
        import warnings

        from cosim.errors import FMUWarning

        self._warned = True
        last = self._logger.messages[-1] if self._logger.messages else "no message logged"
        warnings.warn(f"{self.model.path.name}: {function} returned Warning at t = {time:.6g} s: "
                      f"{last}", FMUWarning, stacklevel=3)

    def simulate(self, U: np.ndarray, start: Mapping[str, float] | None = None) -> np.ndarray:
        """Run from reset(start) with inputs ``U`` (N, n_in); returns outputs (N+1, n_out)."""
        U = np.asarray(U, dtype=float)
        if U.ndim == 1:
            U = U[:, None]
        Y = np.empty((U.shape[0] + 1, len(self._out_vars)))
        Y[0] = self.reset(start)
        for k in range(U.shape[0]):
            Y[k + 1] = self.step(U[k])
        return Y

    @property
    def time(self) -> float:
        """The FMU's time (s): k * ts after k steps."""
        return self._k * self.ts


def _to_c(values, x: float):
    element = values._type_
    if element is ctypes.c_bool:
        return bool(x)
    if element in (ctypes.c_float, ctypes.c_double):
        return float(x)
    return int(round(x))
