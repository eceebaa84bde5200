"""Network stages of cosim: the plant imitator and the controller trained through it.

Importing the package is cheap; ``training.imitator`` and ``training.controller`` import torch.
``training.structure`` holds the structure rule (paper eq. 7) and the exact ReLU construction.
"""

from __future__ import annotations

__all__: list[str] = []
