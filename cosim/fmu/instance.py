"""The FMI calls every FMPy-driven FMU instance shares: the FMU's log, calls whose failure becomes
an FMUError naming the FMI function and status, and freeing an instance with its extracted files.
"""

from __future__ import annotations

import shutil

from cosim.errors import FMUError
from cosim.fmu.description import ModelInfo

__all__ = ["STATUS_NAMES", "FMULogger", "checked_call", "release_instance"]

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


def checked_call(model: ModelInfo, logger: FMULogger, function: str, method, *args, **kwargs):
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


def release_instance(fmu, instantiated: bool, initialized: bool, unzipdir: str | None) -> None:
    """Terminate (if initialized), free the instance, unload the library, remove the files."""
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
