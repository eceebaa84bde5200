"""StackAdam: the hand-written gradient and Adam step against torch's autograd and torch.optim.Adam
(the reference: the same mathematics through another implementation)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from cosim.training.stack_adam import StackAdam, stack_layers


def make_net(seed: int = 0) -> nn.Sequential:
    # the imitator's shape: a linear layer without bias, two ReLU layers, the output layer
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(5, 4, bias=False), nn.Linear(4, 24), nn.ReLU(),
                         nn.Linear(24, 8), nn.ReLU(), nn.Linear(8, 3)).double()


def data(n: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 5, generator=g, dtype=torch.float64),
            torch.randn(n, 3, generator=g, dtype=torch.float64))


def autograd_gradient(net: nn.Sequential, z, t) -> torch.Tensor:
    net.zero_grad()
    ((net(z) - t) ** 2).mean().backward()
    return torch.cat([p.grad.reshape(-1) for p in net.parameters()])


@pytest.mark.parametrize("n", [300, 1000])  # within one batch, and longer (the polish's path)
def test_the_gradient_is_autograds(n):
    z, t = data(n)
    net = make_net()
    reference = autograd_gradient(copy.deepcopy(net), z, t)
    stack = StackAdam(net, batch=512)
    sse = stack.gradient(z, t)
    # the same operations in the same order as autograd's backward of Linear/ReLU/mean: a few
    # ulps at most (summation inside BLAS may be blocked differently for another shape)
    torch.testing.assert_close(stack.grad, reference, rtol=1e-13, atol=1e-16)
    with torch.no_grad():
        assert float(sse) == pytest.approx(float(((net(z) - t) ** 2).sum()), rel=1e-13)


def test_adam_steps_follow_torch_adam():
    z, t = data(2000)
    ref, net = make_net(), make_net()
    opt = torch.optim.Adam(ref.parameters(), lr=3e-3, foreach=False)
    stack = StackAdam(net, batch=256)
    for k in range(30):
        lr = 3e-3 * (1 - k / 60)  # a schedule set per step, as the imitator's cosine is
        for group in opt.param_groups:
            group["lr"] = lr
        idx = torch.arange(k * 64 % 1744, k * 64 % 1744 + 256)
        autograd_gradient(ref, z[idx], t[idx])
        opt.step()
        stack.step(z[idx], t[idx], lr)
    # 30 steps of rounding-level differences in the update (Adam divides by sqrt(v) + eps)
    for a, b in zip(ref.parameters(), net.parameters()):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-13)


def test_state_and_parameters_are_views_until_released():
    net = make_net()
    stack = StackAdam(net, batch=64)
    w = net[1].weight
    with torch.no_grad():
        w[0, 0] = 7.0  # an in-place edit (the dead-ReLU revival's) reaches the flat vector
    stack.state[w]["exp_avg"][0] = 1.5
    assert 7.0 in stack.flat.tolist() and 1.5 in stack.exp_avg.tolist()
    saved = stack.state_dict()
    stack.step(*data(64), lr=1e-3)
    stack.load_state_dict(saved)
    assert stack.step_count == 0 and torch.equal(stack.exp_avg, saved["exp_avg"])
    stack.release()
    with torch.no_grad():
        w[0, 0] = -1.0
    assert -1.0 not in stack.flat.tolist() and w.grad is None


def test_only_linear_relu_stacks():
    with pytest.raises(TypeError, match="Tanh"):
        stack_layers(nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.Linear(3, 1)))
