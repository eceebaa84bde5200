"""The exact networks of paper Fig. 5 as imitators: the weights of ``training/structure.py``
(``exact_weights``, eq. 7's neuron count) in an ``Imitator`` with identity normalization, so that
they run, export and check like a trained one (the references of the imitator, export and
contract tests). Kept apart from ``training/structure.py``, which the imitator imports: building
an ``Imitator`` there would make the two import each other.
"""

from __future__ import annotations

import math

import torch

from cosim.training.imitator import Imitator
from cosim.training.structure import Structure, exact_weights

__all__ = ["exact_network", "exact_first_order", "exact_second_order"]


def exact_network(a, b, lower, upper, *, dtype: str = "float64"):
    """An ``Imitator`` (identity normalization, no increment) that computes the limited difference
    equation of ``exact_weights`` in physical units: (batch, n_x), (batch, n_u) -> (batch, n_x)."""
    w = exact_weights(a, b, lower, upper)
    n_x, n_in = w.w2.shape[0], w.w1.shape[1]
    structure = Structure(mode="state", n_state=n_x, n_input=n_in - n_x, n_output=n_x,
                          hidden=(w.w1.shape[0],), linear=0, residual=False)
    model = Imitator(structure, dtype=dtype)
    layers = model.layers()
    with torch.no_grad():
        for layer, weight, bias in zip(layers, (w.w1, w.w2), (w.b1, w.b2)):
            layer.weight.copy_(torch.as_tensor(weight))
            layer.bias.copy_(torch.as_tensor(bias))
    return model


def exact_first_order(a1: float, b1: float, lower: float, upper: float, *, dtype: str = "float64"):
    """Exact imitator of ``y[k+1] = clip(-a1 y[k] + b1 u[k], lower, upper)``: 2 inputs, 4 ReLU, 1
    output. For the SaturationLink at sample period ts: ``a1 = -exp(-ts/T)``,
    ``b1 = k (1 - exp(-ts/T))`` (the limited ZOH solution is exactly this clip)."""
    return exact_network([[-a1]], [[b1]], [lower], [upper], dtype=dtype)


def exact_second_order(a1: float, a2: float, b1: float, b2: float, lower: float, upper: float, *,
                       dtype: str = "float64"):
    """Exact imitator of ``y[k+1] = clip(-a1 y[k] - a2 y[k-1] + b1 u[k] + b2 u[k-1], lower, upper)``
    (paper Fig. 5): 3 inputs, 6 ReLU, 2 outputs.

    State in observer canonical form: ``s1[k] = y[k]``, ``s2[k] = -a2 y[k-1] + b2 u[k-1]``; the
    network maps ``([s1, s2], u)`` to ``[s1, s2]`` at k+1, so ``s1`` carries the limited output.
    """
    return exact_network([[-a1, 1.0], [-a2, 0.0]], [[b1], [b2]], [lower, -math.inf],
                         [upper, math.inf], dtype=dtype)
