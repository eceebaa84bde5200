"""training/adam_steps.py: the short paths give exactly the bits of ``net(z)`` and ``Adam.step()``
(the imitator's checkpoints must stay byte-identical), and fall back where they do not apply."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from cosim.training.adam_steps import AdamSteps, plain_forward

torch.set_num_threads(1)


def _net(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(5, 4, bias=False, dtype=torch.float64),
                         nn.Linear(4, 24, dtype=torch.float64), nn.ReLU(),
                         nn.Linear(24, 4, dtype=torch.float64))


def _train(net, opt, z, t, fast: bool, steps: int = 30):
    forward = plain_forward(net) if fast else net
    for k in range(steps):
        for group in opt.param_groups:
            group["lr"] = 3e-3 * (1 + 0.5 * (k % 3))  # the epochs' cosine schedule changes it
        stepper = AdamSteps(opt) if fast else opt  # built per epoch, as the imitator does
        if fast:
            stepper.zero_grad()
        else:
            opt.zero_grad(set_to_none=True)
        zb, tb = z[16 * (k % 4):16 * (k % 4) + 16], t[16 * (k % 4):16 * (k % 4) + 16]
        loss = ((forward(zb) - tb) ** 2).mean()
        loss.backward()
        stepper.step()


@pytest.mark.parametrize("fused", [True, False])
def test_the_short_paths_give_the_same_bits(fused):
    g = torch.Generator().manual_seed(3)
    z = torch.randn(64, 5, generator=g, dtype=torch.float64)
    t = torch.randn(64, 4, generator=g, dtype=torch.float64)
    a = _net(0)
    b = copy.deepcopy(a)
    opt_a = torch.optim.Adam(a.parameters(), lr=3e-3, fused=fused)
    opt_b = torch.optim.Adam(b.parameters(), lr=3e-3, fused=fused)
    assert torch.equal(plain_forward(a)(z), a(z))
    _train(a, opt_a, z, t, fast=False)
    _train(b, opt_b, z, t, fast=True)
    # exact equality (no tolerance): the same kernels on the same tensors
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    sa, sb = opt_a.state_dict()["state"], opt_b.state_dict()["state"]
    assert all(torch.equal(sa[i][k], sb[i][k]) for i in sa for k in sa[i])
    assert (AdamSteps(opt_b).state is not None) == fused  # not fused: opt.step() itself


def test_other_networks_and_a_parameter_without_gradient_fall_back():
    assert plain_forward(nn.Sequential(nn.Linear(2, 2), nn.Tanh())) is None
    assert plain_forward(nn.Sequential(nn.Linear(2, 2), nn.ReLU(inplace=True))) is None
    assert plain_forward(nn.Linear(2, 2)) is None
    net = _net(1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    steps = AdamSteps(opt)
    assert steps.state is None  # no state before the first step: opt.step() makes it
    (net(torch.ones(3, 5, dtype=torch.float64)) ** 2).sum().backward()
    steps.step()
    assert steps.state is not None
    steps.zero_grad()
    assert all(p.grad is None for p in net.parameters())
    # only the last layer gets a gradient: Adam.step skips the others, so the short path does too
    before = [p.detach().clone() for p in net.parameters()]
    net[-1].bias.grad = torch.ones(4, dtype=torch.float64)
    steps.step()
    after = list(net.parameters())
    assert all(torch.equal(x, y) for x, y in zip(before[:-1], after[:-1]))
    assert not torch.equal(before[-1], after[-1])
