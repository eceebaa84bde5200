"""Export stages of cosim: networks to ONNX (``cosim.export.network``) and on to FMUs.

Importing the package is cheap; ``cosim.export.network.read_onnx_metadata`` needs only ``onnx``, so
validation and reporting can read an exported network without torch.
"""

from __future__ import annotations

__all__: list[str] = []
