"""cosim: neural-network controllers for FMU plants with limiters.

The package never imports torch; the stages that train networks live in ``training`` and
``export``. Heavy imports (fmpy, onnxruntime) happen inside the functions that need them.
"""

from __future__ import annotations

from cosim.errors import (
    BuildError,
    CosimError,
    DatasetError,
    ExportError,
    ExportMismatchError,
    FMUError,
    ScenarioError,
    TrainingError,
)

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "CosimError",
    "ScenarioError",
    "FMUError",
    "BuildError",
    "DatasetError",
    "TrainingError",
    "ExportError",
    "ExportMismatchError",
]
