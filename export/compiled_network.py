"""The generated network C (``cosim.export.network_c``) compiled into a shared library of its own
and called through ctypes, one input vector or row by row: how tests and benches check it against
onnxruntime without an FMU around it."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from cosim.errors import ExportError
from cosim.export.network_c import NetworkC

__all__ = ["CompiledNetwork", "compile_network"]


class CompiledNetwork:
    """The generated C function loaded through ctypes: ``net(x)`` for x (n_in,) -> (n_out,)."""

    def __init__(self, library: Path, network: NetworkC):
        import ctypes

        self.library = Path(library)
        self.network = network
        self._lib = ctypes.CDLL(str(self.library))
        self._fn = getattr(self._lib, network.function)
        self._fn.restype = None
        self._fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        self._out = np.zeros(network.n_out)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (self.network.n_in,):
            raise ExportError(f"expected an input of shape ({self.network.n_in},), got {x.shape}")
        self._fn(x.ctypes.data, self._out.ctypes.data)
        return self._out.copy()

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Row by row: x (N, n_in) -> (N, n_out)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty((x.shape[0], self.network.n_out))
        for i in range(x.shape[0]):
            self._fn(x[i].ctypes.data, out[i].ctypes.data)
        return out


def compile_network(network: NetworkC, directory: str | Path) -> CompiledNetwork:
    """Compile the generated C into a shared library in ``directory`` and load it (tests, bench)."""
    import os
    import shutil
    import subprocess
    import sys

    from cosim.errors import BuildError

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    # The file name carries the source hash: dlopen returns an already loaded library for a path
    # it has seen, so a rebuilt network under the same name would silently stay the old one.
    tag = hashlib.sha256(network.source.encode()).hexdigest()[:12]
    source = directory / f"{network.function}_{tag}.c"
    source.write_text(network.source)
    suffix = {"win32": ".dll", "darwin": ".dylib"}.get(sys.platform, ".so")
    library = directory / f"{network.function}_{tag}{suffix}"
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        raise BuildError("no C compiler found (set CC)")
    cmd = [compiler, "-O2", "-std=c99", "-shared", "-fPIC", "-o", str(library), str(source), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"compiling {source} failed:\n{proc.stderr}")
    return CompiledNetwork(library, network)
