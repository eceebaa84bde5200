"""Network stages of cosim: the plant imitator and the controller trained through it.

Importing the package is cheap; its modules import torch. ``cosim.training.structure`` holds the
structure rule (paper eq. 7) and the exact ReLU construction, ``cosim.training.imitator`` the imitator
model, its training and checkpoints, ``cosim.training.initial_weights`` its starting weights,
``cosim.training.fidelity`` its evaluation against the plant and the structure search.
"""

from __future__ import annotations

__all__: list[str] = []
