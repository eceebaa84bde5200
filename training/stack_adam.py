"""Mini-batch Adam on a Linear/ReLU stack without autograd: the imitator's training step.

The imitator's network (``Imitator.net``: ``nn.Linear`` layers, each but the last optionally
followed by ``nn.ReLU``) has a few hundred parameters, and a mini-batch of 512 pairs is a few
hundred kilobytes: torch's autograd graph, the module calls and the optimizer's per-step set-up
cost several times the arithmetic (measured on the HydraulicDrive's 5-4L-24-4, bench/imitator.py
``--epoch-cost``). ``StackAdam`` does the same mathematics by hand: the forward pass into
preallocated buffers, the backward pass of the mean squared error written out (the gradient equals
autograd's to the last bit on a batch: tests/test_stack_adam.py), and Adam (torch's update rule,
betas 0.9/0.999, eps 1e-8) on one flat vector that the parameters are views of.

While a ``StackAdam`` lives, the network's parameters share its flat storage (``load_state_dict``
and in-place edits such as the dead-ReLU revival write through); ``release`` gives each parameter
its own storage again, so that saved state dicts hold their own tensors only.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["StackAdam", "stack_layers"]

BETAS = (0.9, 0.999)
EPS = 1e-8


def stack_layers(net: nn.Sequential) -> list[tuple[nn.Linear, bool]]:
    """(layer, followed by a ReLU) for each ``nn.Linear`` of ``net``; anything else but ``nn.ReLU``
    is a ``TypeError``."""
    modules = list(net)
    layers = []
    for i, m in enumerate(modules):
        if isinstance(m, nn.Linear):
            layers.append((m, i + 1 < len(modules) and isinstance(modules[i + 1], nn.ReLU)))
        elif not isinstance(m, nn.ReLU):
            raise TypeError(f"StackAdam trains Linear/ReLU stacks, not {type(m).__name__}")
    return layers


class StackAdam:
    """Adam on the parameters of ``net`` (a Linear/ReLU stack), the loss the mean squared error
    of ``net(z)`` against ``t`` over a batch. ``lr`` is set per step (the caller's schedule);
    ``state`` maps each parameter to its ``exp_avg``/``exp_avg_sq`` (views: writes go through),
    as ``torch.optim.Adam.state`` does."""

    def __init__(self, net: nn.Sequential, batch: int):
        self.layers = stack_layers(net)
        self.params = [p for lin, _ in self.layers for p in (lin.weight, lin.bias) if p is not None]
        dtype = self.params[0].dtype
        n = sum(p.numel() for p in self.params)
        self.flat = torch.empty(n, dtype=dtype)
        self.grad = torch.zeros(n, dtype=dtype)
        self.exp_avg = torch.zeros(n, dtype=dtype)
        self.exp_avg_sq = torch.zeros(n, dtype=dtype)
        self._denom = torch.empty(n, dtype=dtype)
        self.step_count = 0
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        self.grad_of: dict[torch.Tensor, torch.Tensor] = {}
        offset = 0
        with torch.no_grad():
            for p in self.params:
                k = p.numel()
                self.flat[offset:offset + k] = p.detach().reshape(-1)
                p.data = self.flat[offset:offset + k].view_as(p)
                self.grad_of[p] = self.grad[offset:offset + k].view_as(p)
                self.state[p] = {"exp_avg": self.exp_avg[offset:offset + k].view_as(p),
                                 "exp_avg_sq": self.exp_avg_sq[offset:offset + k].view_as(p)}
                offset += k
        self.batch = int(batch)
        self._out = [torch.empty(self.batch, lin.out_features, dtype=dtype) for lin, _ in self.layers]
        self._back = [torch.empty(self.batch, lin.in_features, dtype=dtype) for lin, _ in self.layers]
        self._err = torch.empty(self.batch, self.layers[-1][0].out_features, dtype=dtype)
        self._ones = torch.ones(self.batch, dtype=dtype)
        self._full = None

    @torch.no_grad()
    def step(self, z: torch.Tensor, t: torch.Tensor, lr: float) -> torch.Tensor:
        """One Adam step on the batch ``z`` (b, n_in), ``t`` (b, n_out), b <= ``batch``; returns
        the batch's sum of squared errors (a 0-d tensor: no synchronisation to a float)."""
        sse = self.gradient(z, t)
        self._update(lr)
        return sse

    @torch.no_grad()
    def gradient(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The gradient of mean((net(z) - t)^2) into ``grad`` (and the parameters' views of it,
        ``grad_of``); returns the sum of squared errors. A ``z`` longer than ``batch`` (the
        full-batch polish) gets buffers of its own."""
        nb = len(z)
        if nb <= self.batch:
            outs, backs = [b[:nb] for b in self._out], [b[:nb] for b in self._back]
            err, ones = self._err[:nb], self._ones[:nb]
        else:  # kept for the next call of that length: fresh pages of this size cost a pass
            if self._full is None or len(self._full[2]) != nb:
                self._full = ([torch.empty(nb, b.shape[1], dtype=b.dtype) for b in self._out],
                              [torch.empty(nb, b.shape[1], dtype=b.dtype) for b in self._back],
                              torch.empty(nb, t.shape[1], dtype=t.dtype),
                              torch.ones(nb, dtype=t.dtype))
            outs, backs, err, ones = self._full
        h, inputs = z, []
        for (lin, relu), out in zip(self.layers, outs):
            inputs.append(h)
            if lin.bias is not None:
                torch.addmm(lin.bias, h, lin.weight.T, out=out)
            else:
                torch.mm(h, lin.weight.T, out=out)
            h = out.clamp_min_(0.0) if relu else out
        e = torch.sub(h, t, out=err)
        sse = torch.dot(e.view(-1), e.view(-1))
        g = e.mul_(2.0 / e.numel())  # d mean(e^2) / d output
        for i in range(len(self.layers) - 1, -1, -1):
            lin, relu = self.layers[i]
            if relu:  # the ReLU's output is in outs[i]: its gradient passes where that is > 0
                g = torch.ops.aten.threshold_backward(g, outs[i], 0.0)
            torch.mm(g.T, inputs[i], out=self.grad_of[lin.weight])
            if lin.bias is not None:
                torch.mv(g.T, ones, out=self.grad_of[lin.bias])
            if i > 0:
                g = torch.mm(g, lin.weight, out=backs[i])
        return sse

    def _update(self, lr: float) -> None:
        # torch.optim.Adam's single-tensor rule (no weight decay, no amsgrad) on the flat vector
        b1, b2 = BETAS
        self.step_count += 1
        self.exp_avg.lerp_(self.grad, 1.0 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(self.grad, self.grad, value=1.0 - b2)
        bias1, bias2 = 1.0 - b1 ** self.step_count, 1.0 - b2 ** self.step_count
        torch.sqrt(self.exp_avg_sq, out=self._denom).div_(math.sqrt(bias2)).add_(EPS)
        self.flat.addcdiv_(self.exp_avg, self._denom, value=-lr / bias1)

    def epoch(self, z: torch.Tensor, t: torch.Tensor, perm: torch.Tensor, lr: float) -> float:
        """One pass over ``z``, ``t`` in the order ``perm``, batches of ``batch``; the mean
        squared error per pair summed over outputs, as trained on (before each step)."""
        zp, tp = z.index_select(0, perm), t.index_select(0, perm)
        total = torch.zeros((), dtype=z.dtype)
        for i in range(0, len(zp), self.batch):
            total += self.step(zp[i:i + self.batch], tp[i:i + self.batch], lr)
        return float(total) / (len(zp) * t.shape[1])

    def state_dict(self) -> dict:
        return {"step": self.step_count, "exp_avg": self.exp_avg.clone(),
                "exp_avg_sq": self.exp_avg_sq.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.step_count = int(state["step"])
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])

    def release(self) -> None:
        """Give each parameter its own storage again (the values as they are), no gradient."""
        with torch.no_grad():
            for p in self.params:
                p.data = p.data.clone()
                p.grad = None
        self._full = None
