"""Export stages of cosim: networks to ONNX (``cosim.export.network``) and on to FMUs.

Importing the package is cheap. The metadata an exported network carries is read back by
``cosim.contract.read_network_metadata`` with ``onnx`` alone, so validation and reporting read an
exported network without torch.
"""

from __future__ import annotations

__all__: list[str] = []
