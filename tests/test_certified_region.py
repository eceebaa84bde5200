"""The loss term's surrogate of the certified set against the numpy closed form."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def _pair():
    from cosim.training.controller import Controller
    from cosim.training.imitator import Imitator
    from cosim.training.structure import Structure

    torch.manual_seed(3)
    ctl = Controller(3, 1, u_min=[-2.0], u_max=[2.0], state_scale=[1.0, 2.0, 0.5], hidden=(6, 4))
    # no residual path and small outputs: a contracting imitator, so that the loop is stable
    im = Imitator(Structure("state", 3, 1, 3, (8,), linear=3, residual=False))
    with torch.no_grad():
        for layer in ctl.net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(0.3)
        im.output_scale.fill_(0.2)
    return ctl, im


def test_surrogate_matches_the_closed_form_level_of_the_neuron_facets():
    from cosim.certificate import loop_from_models, linearize_loop
    from cosim.training.certified_region import certified_radius_penalty
    from cosim.training.rollout import linearize_imitator

    ctl, im = _pair()
    a, b = linearize_imitator(im, 3, 1)
    penalty = certified_radius_penalty(ctl, im, a, b)
    loop = loop_from_models(ctl, im)
    lin = linearize_loop(loop)
    assert lin.rho < 1
    scale = ctl.state_scale.numpy()
    from scipy.linalg import solve_discrete_lyapunov

    P = solve_discrete_lyapunov(lin.A0.T, np.diag(1 / scale**2))
    # facets of the neurons at the origin from the folded arrays (no autograd): controller
    # pre-activations, and the imitator's with u = side k x
    _, _, pre_c = loop.controller.affine_at(lin.controller_pattern)
    _, _, pre_i = loop.imitator.affine_at(lin.imitator_pattern)
    rows = [(C, d) for C, d in pre_c]
    rows += [(C[:, :3] + C[:, 3:] @ (2.0 * lin.k), d) for C, d in pre_i]
    levels = np.concatenate([d**2 / np.einsum("ij,jk,ik->i", C, np.linalg.inv(P), C)
                             for C, d in rows])
    r = 0.5 * (math.log(levels.min()) - np.linalg.slogdet(P * np.outer(scale, scale))[1] / 3)
    # the soft minimum lies below the minimum by at most log(m) / 10 in log c0 (m facets)
    soft_gap = 0.5 * math.log(len(levels)) / 10.0
    value = float(penalty.detach())
    assert max(-r, 0.0) <= value + 1e-9 <= max(-r + soft_gap, 0.0) + 1e-9
    assert value > 0


def test_surrogate_has_a_gradient_in_the_controller_weights():
    from cosim.training.certified_region import certified_radius_penalty
    from cosim.training.rollout import linearize_imitator

    ctl, im = _pair()
    a, b = linearize_imitator(im, 3, 1)
    certified_radius_penalty(ctl, im, a, b).backward()
    grads = [p.grad for p in ctl.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
