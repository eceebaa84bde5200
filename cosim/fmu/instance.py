"""One FMU instance driven through FMPy, as the Co-Simulation session and the Model Exchange
instance share it: the FMU extracted into a private folder with its platform binary checked, the
instance created with the FMU's log collected, calls whose failure becomes an FMUError naming the
FMI function and status, and the release of all of it (also after a failure half-way through
opening). ``extract_fmu`` and ``platform_binary`` serve the native loop too.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from cosim.errors import FMUError
from cosim.fmu.description import ModelInfo, read_model

__all__ = ["STATUS_NAMES", "FMULogger", "Closable", "FMUInstance", "extract_fmu", "platform_binary"]

_INTERFACE_NAMES = {"cs": "Co-Simulation", "me": "Model Exchange"}

STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")


class FMULogger:
    """Collects the FMU's log messages so an FMUError can carry them."""

    def __init__(self, limit: int = 200):
        self.limit = limit
        self.messages: list[str] = []

    def add(self, status: int, category: bytes | None, message: bytes | None) -> None:
        status_name = STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status)
        text = (message or b"").decode("utf-8", "replace")
        cat = (category or b"").decode("utf-8", "replace")
        self.messages.append(f"[{status_name}] {cat}: {text}")
        del self.messages[: -self.limit]

    def text(self) -> str:
        return "\n".join(self.messages)


def _checked_call(model: ModelInfo, logger: FMULogger, function: str, method, *args, **kwargs):
    """``method(*args, **kwargs)`` of an FMPy FMU object; a failure becomes an FMUError naming the
    FMI function and status, with the FMU's log."""
    from fmpy.fmi1 import FMICallException

    try:
        return method(*args, **kwargs)
    except FMICallException as exc:
        status = STATUS_NAMES[exc.status] if 0 <= exc.status < 6 else str(exc.status)
        raise FMUError("call failed", function=exc.function, status=status,
                       log=logger.text(), fmu=model.path.name) from None
    except Exception as exc:
        raise FMUError(str(exc), function=function, log=logger.text(),
                       fmu=model.path.name) from None


def extract_fmu(model: ModelInfo, prefix: str = "cosim-fmu-") -> str:
    """Extract ``model``'s FMU into a new private temporary folder; returns the folder (the
    caller removes it)."""
    from fmpy import extract

    folder = tempfile.mkdtemp(prefix=prefix)
    try:
        return extract(str(model.path), unzipdir=folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def platform_binary(model: ModelInfo, interface: str, unzipdir: str | os.PathLike) -> Path:
    """The shared library of ``interface`` ("cs" or "me") for this platform in the extracted FMU;
    FMUError when the FMU has none."""
    from cosim.packaging import platform_dir, shared_library_suffix

    library = Path(unzipdir, "binaries", platform_dir(model.fmi_version),
                   model.model_identifiers[interface] + shared_library_suffix())
    if not library.is_file():
        raise FMUError(f"{model.path.name} has no binary for this platform ({library.name})",
                       fmu=model.path.name)
    return library


class Closable:
    """A holder of native resources released by ``close()`` (idempotent): as a context manager,
    and when garbage collected without it."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass  # half-constructed, or at interpreter exit: nothing left to release safely


class FMUInstance(Closable):
    """An FMU of ``path`` opened for ``interface`` ("cs" or "me") through FMPy.

    ``__init__`` reads the model description and checks the interface; ``_instantiate`` extracts
    the FMU and creates the instance (``fmi2Instantiate``, ``fmi3InstantiateCoSimulation`` or
    ``fmi3InstantiateModelExchange``) with the FMU's log collected for the errors; ``_call`` makes
    a checked FMI call. ``close()`` terminates (if initialized), frees the instance, unloads the
    library and removes the extracted files; the instance is a context manager.
    """

    def __init__(self, path: str | os.PathLike, interface: str):
        self.model = read_model(path)
        if interface not in self.model.interfaces:
            raise FMUError(f"{self.model.path.name} does not support {_INTERFACE_NAMES[interface]}")
        self.interface = interface
        self._prefix = f"fmi{self.model.fmi_version}"
        self._logger = FMULogger()
        self._unzipdir: str | None = None
        self._fmu = None
        self._instantiated = False
        self._initialized = False

    def _load(self, cls, instance_name: str):
        """FMPy's ``cls`` (it loads the library): a library that does not load is an FMUError,
        and the working directory, which FMPy changes while loading and does not restore when
        that fails, is restored."""
        cwd = os.getcwd()
        try:
            return cls(guid=self.model.guid, unzipDirectory=self._unzipdir,
                       modelIdentifier=self.model.model_identifiers[self.interface],
                       instanceName=instance_name)
        except Exception as exc:
            raise FMUError(f"cannot load its binary for this platform: {exc}",
                           fmu=self.model.path.name) from None
        finally:
            os.chdir(cwd)

    def _instantiate(self, instance_name: str, debug_logging: bool = False) -> None:
        model, cs = self.model, self.interface == "cs"
        self._unzipdir = extract_fmu(model)
        platform_binary(model, self.interface, self._unzipdir)
        if model.fmi_version == 3:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            self._fmu = self._load(FMU3Slave if cs else FMU3Model, instance_name)

            def log3(env, status, category, message):
                self._logger.add(status, category, message)

            self._call("fmi3InstantiateCoSimulation" if cs else "fmi3InstantiateModelExchange",
                       self._fmu.instantiate, loggingOn=debug_logging, logMessage=log3)
        else:
            from fmpy.fmi2 import (FMU2Model, FMU2Slave, defaultCallbacks, fmi2CallbackFunctions,
                                   fmi2CallbackLoggerTYPE)

            self._fmu = self._load(FMU2Slave if cs else FMU2Model, instance_name)

            def log2(env, name, status, category, message):
                self._logger.add(status, category, message)

            # kept on self: the C side calls them until the instance is freed
            self._callbacks = cb = fmi2CallbackFunctions()
            self._log_callback = fmi2CallbackLoggerTYPE(log2)
            cb.logger = self._log_callback
            cb.allocateMemory = defaultCallbacks.allocateMemory
            cb.freeMemory = defaultCallbacks.freeMemory
            self._call("fmi2Instantiate", self._fmu.instantiate, callbacks=cb,
                       loggingOn=debug_logging)
        self._instantiated = True

    def _call(self, function: str, method, *args, **kwargs):
        return _checked_call(self.model, self._logger, function, method, *args, **kwargs)

    @property
    def log(self) -> str:
        """The FMU's log messages so far."""
        return self._logger.text()

    def close(self) -> None:
        """Terminate (if initialized), free the instance, unload the library, remove the files."""
        fmu, self._fmu = self._fmu, None
        unzipdir, self._unzipdir = self._unzipdir, None
        instantiated, initialized = self._instantiated, self._initialized
        self._instantiated = self._initialized = False
        try:
            if fmu is not None and instantiated:
                try:
                    if initialized:
                        fmu.terminate()
                except Exception:
                    pass  # the FMU already failed; freeing it is all that is left to do
                finally:
                    fmu.freeInstance()
            if fmu is not None:
                fmu.freeLibrary()
        finally:
            if unzipdir:
                shutil.rmtree(unzipdir, ignore_errors=True)
