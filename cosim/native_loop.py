"""The closed loop in one native C loop: a Co-Simulation FMU through its FMI C API (the FMU's own
shared library, loaded with dlopen from the extracted FMU: ours or a third party's, FMI 2.0 or 3.0)
and the controller as C (the ONNX graph translated by ``cosim.export.network_c``, or the gain of
the clipped LQR), many runs per call.

``cosim/native_loop.c`` is compiled with the system's C compiler at first use into the cache
(``$COSIM_CACHE/native/<sha256>/``, keyed by the source, the flags and the compiler's path), and
so is each controller (keyed by its generated C). Nothing here imports torch; a controller that is
only a Python callable has no C form and stays on the Python loop (``cosim.closed_loop``), which is
also the reference this loop is tested against.

Shapes: ``starts`` (batch, n_start) the values set before each initialization (parameters, then
initial states); the result rows (batch, N+1, n_read) at t[k] = k ts and ``u`` (batch, N, n_u).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from cosim.errors import BuildError, FMUError
from cosim.fmu.instance import Closable, extract_fmu, platform_binary

__all__ = [
    "NativeController",
    "NativeRun",
    "NativePlant",
    "compile_onnx_controller",
    "compile_c_controller",
    "load_loop_library",
    "load_library",
]

_SOURCE = Path(__file__).with_name("native_loop.c")
_FLAGS = ("-O2", "-std=c99", "-Wall", "-shared", "-fPIC")
_MESSAGE = 512
# FMI type name -> element code of native_loop.c, per FMI version
_CODES = {
    2: {"Real": 0, "Integer": 6, "Enumeration": 6, "Boolean": 10},
    3: {"Float64": 0, "Float32": 1, "Int8": 2, "UInt8": 3, "Int16": 4, "UInt16": 5, "Int32": 6,
        "UInt32": 7, "Int64": 8, "UInt64": 9, "Enumeration": 8, "Boolean": 11},
}
_SUFFIX = {"Enumeration": {2: "Integer", 3: "Int64"}}
_LIBRARIES: dict[str, ctypes.CDLL] = {}


def _compiler() -> str:
    found = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if found is None:
        raise BuildError("no C compiler found for the native closed loop (install gcc or set CC)")
    return found


def _compile_cached(source: str, stem: str, extra: Sequence[str] = ()) -> Path:
    """The shared library of C ``source``, compiled once into the cache (atomic rename, so two
    processes compiling at once both end with a whole file)."""
    from cosim.plants import cache_dir

    compiler = _compiler()
    flags = (*_FLAGS, *extra)
    key = hashlib.sha256("\0".join([source, compiler, *flags]).encode()).hexdigest()[:16]
    folder = cache_dir() / "native" / key
    library = folder / f"{stem}.so"
    if library.is_file():
        return library
    folder.mkdir(parents=True, exist_ok=True)
    # private source and library names until the rename: another process may be compiling too
    fd, c_file = tempfile.mkstemp(suffix=".c", dir=folder)
    with os.fdopen(fd, "w") as f:
        f.write(source)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    cmd = [compiler, *flags, "-o", tmp, c_file, "-lm", "-ldl"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        os.unlink(c_file)
        raise BuildError(f"compiling {stem} failed:\n{' '.join(cmd)}\n{proc.stderr}")
    os.replace(c_file, folder / f"{stem}.c")
    os.replace(tmp, library)
    return library


def _load(library: Path) -> ctypes.CDLL:
    key = str(library)
    if key not in _LIBRARIES:
        _LIBRARIES[key] = ctypes.CDLL(key)
    return _LIBRARIES[key]


def load_library(source: str, stem: str, extra: Sequence[str] = ()) -> ctypes.CDLL:
    """C ``source`` compiled once into the cache (with ``extra`` flags) and loaded: the one way
    this package builds its helper libraries (also ``cosim.training.rollout_kernel``)."""
    return _load(_compile_cached(source, stem, extra))


def load_loop_library() -> ctypes.CDLL:
    """The compiled ``native_loop.c`` with its functions' ctypes signatures."""
    if sys.platform == "win32":
        raise BuildError("the native closed loop needs dlopen (Linux or macOS)")
    lib = _load(_compile_cached(_SOURCE.read_text(), "cosim_loop"))
    p, i, d, s = ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_char_p
    lib.cl_open.restype, lib.cl_open.argtypes = p, [s, i, s, s, s]
    lib.cl_ok.restype, lib.cl_ok.argtypes = i, [p]
    lib.cl_message.restype, lib.cl_message.argtypes = s, [p]
    lib.cl_close.restype, lib.cl_close.argtypes = None, [p]
    lib.cl_add_group.restype, lib.cl_add_group.argtypes = i, [p, i, s, i, i, p, p]
    lib.cl_run.restype = i
    lib.cl_run.argtypes = [p, i, i, d, i, p, i, p, i, p, i, p, i, p, p, p, p, p, p, p, i]
    return lib


@dataclass
class NativeController:
    """A controller the native loop can evaluate: ``function`` the address of a generated
    ``void f(const double *in, double *out)`` (in = [state, reference]), or ``gain`` K (n_u, n_x)
    of u = -K x; ``n_ref`` reference values after the state. ``keep`` holds the library."""

    n_x: int
    n_u: int
    n_ref: int = 0
    function: int | None = None
    gain: np.ndarray | None = None
    keep: object = None


def compile_onnx_controller(path: Path) -> NativeController:
    """The C form of the controller ONNX graph at ``path``: translated to C, compiled, cached by
    the C's hash."""
    from cosim.export.network_c import generate_network_c

    network = generate_network_c(path, prefix="cosim_controller")
    sizes = dict(network.inputs)
    lib = _load(_compile_cached(network.source, "cosim_controller"))
    address = ctypes.cast(getattr(lib, network.function), ctypes.c_void_p).value
    return NativeController(n_x=sizes["state"], n_u=network.n_out, n_ref=sizes.get("reference", 0),
                            function=address, keep=lib)


def compile_c_controller(source: str, function: str, n_x: int, n_u: int, n_ref: int = 0
                         ) -> NativeController:
    """The C form of a controller given as C ``source`` defining ``void function(const double
    *in, double *out)`` (in: n_x states, then n_ref references; out: n_u): compiled, cached by the
    source's hash."""
    lib = _load(_compile_cached(source, function))
    address = ctypes.cast(getattr(lib, function), ctypes.c_void_p).value
    return NativeController(n_x=n_x, n_u=n_u, n_ref=n_ref, function=address, keep=lib)


@dataclass
class NativeRun:
    """What ``NativePlant.run`` returns: ``raw`` (batch, N+1, n_read), ``u`` (batch, N, n_u),
    ``errors`` (run -> message, NaN in its rows from the failure on)."""

    raw: np.ndarray
    u: np.ndarray
    errors: dict[int, str]


class NativePlant(Closable):
    """A Co-Simulation FMU instance driven by the native loop.

    ``inputs`` (n_u names) are set each sample, ``read`` (n_read names, any type, as float64)
    recorded after it, ``start_names`` set before every initialization from the run's start row.
    The FMU is extracted into a temporary folder that ``close()`` removes.
    """

    def __init__(self, path: str | os.PathLike, inputs: Sequence[str], read: Sequence[str],
                 start_names: Sequence[str], *, instance_name: str = "cosim_native"):
        from cosim.fmu import read_model, require_variables

        self.model = model = read_model(path)
        if "cs" not in model.interfaces:
            raise FMUError(f"{model.path.name} does not support Co-Simulation")
        self.inputs, self.read, self.start_names = tuple(inputs), tuple(read), tuple(start_names)
        self._lib = load_loop_library()
        self._handle = None
        self._dir = extract_fmu(model, prefix="cosim-native-")
        try:
            library = platform_binary(model, "cs", self._dir)
            resources = Path(self._dir, "resources")
            where = resources.as_uri() if model.fmi_version == 2 else str(resources) + os.sep
            self._handle = self._lib.cl_open(str(library).encode(), model.fmi_version,
                                             model.guid.encode(), where.encode(),
                                             instance_name.encode())
            if not self._lib.cl_ok(self._handle):
                raise FMUError(self._lib.cl_message(self._handle).decode(errors="replace"),
                               function="instantiate", fmu=model.path.name)
            self._add(0, require_variables(model, self.read, "plant.outputs"), "Get")
            self._add(1, require_variables(model, self.inputs, "plant.inputs"), "Set")
            self._add(2, require_variables(model, self.start_names, "start"), "Set")
        except BaseException:
            self.close()
            raise

    def _add(self, kind: int, variables, verb: str) -> None:
        version = self.model.fmi_version
        groups: dict[str, list[int]] = {}
        for i, var in enumerate(variables):
            if var.type not in _CODES[version]:
                raise FMUError(f"{self.model.path.name}: variable {var.name} of type {var.type} "
                               "cannot be exchanged")
            groups.setdefault(var.type, []).append(i)
        for type_name, idx in groups.items():
            suffix = _SUFFIX.get(type_name, {}).get(version, type_name)
            function = f"fmi{version}{verb}{suffix}"
            vr = np.array([variables[i].vr for i in idx], dtype=np.uint32)
            pos = np.array(idx, dtype=np.intc)
            if self._lib.cl_add_group(self._handle, kind, function.encode(), _CODES[version][type_name],
                                      len(idx), vr.ctypes.data, pos.ctypes.data) != 0:
                raise FMUError(self._lib.cl_message(self._handle).decode(errors="replace"),
                               function=function, fmu=self.model.path.name)

    def run(self, controller: NativeController, starts: np.ndarray, steps: int, ts: float,
            cols_x: Sequence[int], u_min, u_max, reference: np.ndarray | None = None) -> NativeRun:
        """``len(starts)`` closed loops of ``steps`` samples of ``ts`` s; the controller sees the
        ``cols_x`` columns of the read row (and the run's ``reference`` row)."""
        starts = np.ascontiguousarray(np.atleast_2d(starts), dtype=float)
        batch, n_u = starts.shape[0], len(self.inputs)
        if starts.shape[1] != len(self.start_names):
            raise ValueError(f"start rows have {starts.shape[1]} values, expected {len(self.start_names)}")
        if (controller.n_x, controller.n_u) != (len(cols_x), n_u):
            raise ValueError(f"the controller maps {controller.n_x} states to {controller.n_u} "
                             f"inputs, the loop has {len(cols_x)} and {n_u}")
        n_ref = controller.n_ref
        ref = np.zeros((batch, n_ref)) if reference is None else \
            np.ascontiguousarray(np.broadcast_to(reference, (batch, n_ref)), dtype=float)
        raw = np.empty((batch, steps + 1, len(self.read)))
        u = np.empty((batch, steps, n_u))
        fail = np.empty(batch, dtype=np.intc)
        messages = ctypes.create_string_buffer(batch * _MESSAGE)
        cols = np.ascontiguousarray(cols_x, dtype=np.intc)
        lo = np.ascontiguousarray(np.broadcast_to(u_min, (n_u,)), dtype=float)
        hi = np.ascontiguousarray(np.broadcast_to(u_max, (n_u,)), dtype=float)
        gain = None if controller.gain is None else np.ascontiguousarray(controller.gain, dtype=float)
        status = self._lib.cl_run(
            self._handle, batch, int(steps), float(ts), starts.shape[1], starts.ctypes.data,
            len(self.read), raw.ctypes.data, len(cols), cols.ctypes.data, n_ref, ref.ctypes.data,
            n_u, lo.ctypes.data, hi.ctypes.data, controller.function,
            None if gain is None else gain.ctypes.data, u.ctypes.data, fail.ctypes.data,
            messages, _MESSAGE)
        if status != 0:
            raise FMUError(self._lib.cl_message(self._handle).decode(errors="replace"),
                           function="instantiate", fmu=self.model.path.name)
        errors = {}
        for j in np.flatnonzero(fail != -1):
            text = messages.raw[j * _MESSAGE:(j + 1) * _MESSAGE].split(b"\0", 1)[0].decode(errors="replace")
            where = "reset" if fail[j] == -2 else f"step {fail[j]} (t = {fail[j] * ts:g} s)"
            errors[int(j)] = f"{where}: FMU call failed" + (f" ({text})" if text else "")
        return NativeRun(raw=raw, u=u, errors=errors)

    def close(self) -> None:
        """Free the instance, unload the FMU's library, remove the extracted files."""
        handle, self._handle = self._handle, None
        if handle:
            self._lib.cl_close(handle)
        if self._dir:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None
