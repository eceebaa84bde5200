"""A differentiable surrogate of the certified set's size, for the optional loss term
``controller.certificate_weight`` (regulation only; cosim/certificate.py computes the real thing).

The closed-form certified level (cosim/certificate.py) is the largest ellipsoid {x' P x <= c0}
inside the origin's activation region: ``c0 = min_j h_j(0)^2 / (g_j' P^-1 g_j)`` over the hidden
neurons j of the controller and of the imitator (fed with u = controller(x)), h_j the neuron's
pre-activation, g_j its gradient in x at the origin, P from ``A0' P A0 - P = -Q`` for the loop
linearized there. Here, with ``Q = diag(1 / scale^2)`` fixed, the minimum is softened
(log-sum-exp over log levels, sharpness 10) and the term is

    relu(-r),  r = log of the geometric mean of the ellipsoid's half-widths in units of ``scale``
               = (log c0 - log det(P diag(scale)^2) / n) / 2,

which pushes the certified ellipsoid out to the scale of the training states (r = 0) and is zero
beyond. The sector of the tanh bound and the state clamp are left out (they bind farther out on
the HydraulicDrive). Differentiable in the controller's weights; the imitator is frozen.
"""

from __future__ import annotations

import torch

__all__ = ["certified_radius_penalty", "imitator_preactivations"]

_SHARPNESS = 10.0


def imitator_preactivations(imitator, state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The pre-activations of every ReLU of a state-mode imitator (batch, n_hidden)."""
    z = imitator.features(state, u)
    out = []
    for m in imitator.net:
        if isinstance(m, torch.nn.ReLU):
            out.append(z)
        z = m(z)
    return torch.cat(out, dim=-1)


def _controller_preactivations(controller, state: torch.Tensor) -> torch.Tensor:
    z = state / controller.state_scale
    out = []
    for m in controller.net:
        if not isinstance(m, torch.nn.Linear):
            out.append(z)
        z = m(z)
    return torch.cat(out, dim=-1)


def _lyapunov(a0: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    # P = Q + A0' P A0 through vec(A0' P A0) = (A0' kron A0') vec(P), column-major vec
    n = a0.shape[0]
    eye = torch.eye(n * n, dtype=a0.dtype)
    vec = torch.linalg.solve(eye - torch.kron(a0.T, a0.T), q.T.reshape(-1))
    p = vec.reshape(n, n).T
    return 0.5 * (p + p.T)


def certified_radius_penalty(controller, imitator, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """relu(-r) (module docstring) for ``controller`` in the loop of ``imitator``, whose
    linearization at the origin is (``a`` (n_x, n_x), ``b`` (n_x, n_u)); a scalar tensor."""
    n_x = controller.n_x
    dtype = a.dtype
    x0 = torch.zeros(1, n_x, dtype=dtype)
    j = torch.autograd.functional.jacobian(lambda x: controller(x), x0, create_graph=True)
    a0 = a + b @ j.reshape(controller.n_u, n_x)
    if torch.linalg.eigvals(a0).abs().max() >= 1:
        # no Lyapunov function to measure: the spectral-radius hinge (local_radius) is the remedy
        return torch.zeros((), dtype=dtype)
    scale = controller.state_scale.to(dtype)
    p = _lyapunov(a0, torch.diag(1.0 / scale**2))

    def hidden(x):
        return torch.cat([_controller_preactivations(controller, x),
                          imitator_preactivations(imitator, x, controller(x))], dim=-1)

    h0 = hidden(x0)[0]
    g = torch.autograd.functional.jacobian(hidden, x0, create_graph=True).reshape(-1, n_x)
    p_inv = torch.linalg.inv(p)
    denom = torch.einsum("ij,jk,ik->i", g, p_inv, g)
    keep = denom > 1e-300
    log_levels = torch.log(h0[keep] ** 2 + 1e-300) - torch.log(denom[keep])
    log_c0 = -torch.logsumexp(-_SHARPNESS * log_levels, dim=0) / _SHARPNESS
    log_det = torch.logdet(p * torch.outer(scale, scale))
    r = 0.5 * (log_c0 - log_det / n_x)
    return torch.relu(-r)
