"""The one error family of cosim.

Library code raises these; only the CLI turns them into messages and exit codes.
"""

from __future__ import annotations

__all__ = [
    "CosimError",
    "ScenarioError",
    "FMUError",
    "BuildError",
    "DatasetError",
    "TrainingError",
    "ExportError",
    "ExportMismatchError",
    "FMUWarning",
]


class CosimError(Exception):
    """Base of every error cosim raises on purpose."""


class ScenarioError(CosimError):
    """A scenario file is wrong: an unknown key, a wrong type, a missing file or variable.

    ``key`` is the dotted key path (``"plant.states[2]"``), ``path`` the scenario file.
    """

    def __init__(self, message: str, key: str | None = None, path: str | None = None):
        self.key = key
        self.path = path
        self.reason = message
        where = ""
        if path:
            where += f"{path}: "
        if key:
            where += f"[{key}] "
        super().__init__(where + message)

    def __reduce__(self):
        # Raised in a worker process, it must arrive with its key and file, not as bare text.
        return (type(self), (self.reason, self.key, self.path))


class FMUError(CosimError):
    """An FMU call failed.

    ``function`` is the FMI function (``"fmi2DoStep"``), ``status`` its status name, ``log`` the
    messages the FMU logged before failing.
    """

    def __init__(
        self,
        message: str,
        function: str | None = None,
        status: str | None = None,
        log: str = "",
        fmu: str | None = None,
    ):
        self.function = function
        self.status = status
        self.log = log
        self.fmu = fmu
        text = message
        if function:
            text = f"{function} returned {status or 'an error'}: {message}"
        if fmu:
            text = f"{fmu}: {text}"
        self.message = message
        if log:
            text += "\nFMU log:\n" + log.rstrip()
        super().__init__(text)

    def __reduce__(self):
        return (type(self), (self.message, self.function, self.status, self.log, self.fmu))


class BuildError(CosimError):
    """Compiling or packaging an FMU failed; carries the compiler output."""


class DatasetError(CosimError):
    """A recording is missing, corrupt or does not fit what is asked of it."""


class TrainingError(CosimError):
    """Training cannot proceed (no data, diverged loss, incompatible checkpoint)."""


class ExportError(CosimError):
    """A network cannot be exported (unsupported operator, bad shapes)."""


class ExportMismatchError(ExportError):
    """An exported artifact disagrees with its source beyond the stated tolerance."""

    def __init__(self, message: str, max_error: float | None = None, tolerance: float | None = None):
        self.max_error = max_error
        self.tolerance = tolerance
        super().__init__(message)


class FMUWarning(UserWarning):
    """An FMU call returned Warning (our plants: the solver lost accuracy); the run goes on."""
