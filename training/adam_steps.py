"""Mini-batch steps of a tiny network without the per-call bookkeeping of ``nn.Module`` and
``torch.optim`` (hooks, profiler records, state look-ups, grad-mode switches): the same ATen
kernels on the same tensors in the same order as ``net(z)`` and ``Adam.step()``, so the same bits.

The imitator's networks have a few hundred weights and train on batches of 512 pairs, so a step
costs little more than that bookkeeping: in the main scenario, with its batches sliced from the
epoch's order gathered once, its Adam epochs take 0.64-0.69 of their CPU time (side by side in one
process; seed 0's 5-4L-24-4, seed 2's 5-4L-24-24-4), and every file of the run folders of seeds
0-2 stays byte-identical.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["plain_forward", "AdamSteps"]


def plain_forward(net: nn.Module) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """``net``'s forward as the kernels its modules call (``F.linear``, ``torch.relu``) when it is
    an ``nn.Sequential`` of ``nn.Linear`` and (not in-place) ``nn.ReLU`` only; None otherwise
    (call ``net`` itself). The parameters are bound as they are now: build it again after
    replacing one (in-place changes, ``load_state_dict`` included, are seen)."""
    if not isinstance(net, nn.Sequential):
        return None
    ops: list[tuple[torch.Tensor, torch.Tensor | None] | None] = []
    for m in net:
        if type(m) is nn.Linear:
            ops.append((m.weight, m.bias))
        elif type(m) is nn.ReLU and not m.inplace:
            ops.append(None)
        else:
            return None

    def forward(h: torch.Tensor) -> torch.Tensor:
        for op in ops:
            h = torch.relu(h) if op is None else F.linear(h, op[0], op[1])
        return h

    return forward


class AdamSteps:
    """``zero_grad(set_to_none=True)`` and ``step()`` of ``opt``, a ``torch.optim.Adam``, for a run
    of steps during which nothing else changes its parameter group (learning rate included).

    With one group, ``fused=True``, a float learning rate, no amsgrad, capturable, differentiable
    or decoupled weight decay, no grad scaling, and the state of every parameter in place (after
    its first step), a step is the two kernels ``Adam.step`` runs then (the step counts, then
    ``torch._fused_adam_``); otherwise, and whenever a parameter has no gradient, it is
    ``opt.step()`` itself. Optimizer hooks are not run on the short path (cosim registers none)."""

    def __init__(self, opt: torch.optim.Adam):
        self.opt = opt
        self.params: list[torch.Tensor] = [p for g in opt.param_groups for p in g["params"]]
        self.state: tuple | None = self._bind()

    def _bind(self) -> tuple | None:
        opt = self.opt
        # a torch build without the fused kernel (see _make_adam in imitator.py) takes opt.step()
        if not hasattr(torch, "_fused_adam_") or len(opt.param_groups) != 1 or getattr(opt, "grad_scale", None) is not None \
                or getattr(opt, "found_inf", None) is not None:
            return None
        g = opt.param_groups[0]
        if not g.get("fused") or any(g.get(k) for k in ("amsgrad", "capturable", "differentiable",
                                                          "decoupled_weight_decay")) \
                or torch.is_tensor(g["lr"]):
            return None
        states = [opt.state.get(p, {}) for p in self.params]
        if not all("step" in s and "exp_avg" in s and "exp_avg_sq" in s for s in states):
            return None
        beta1, beta2 = (float(b) for b in g["betas"])
        return ([s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states],
                [s["step"] for s in states], beta1, beta2, g)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if self.state is None or any(gr is None for gr in grads):
            self.opt.step()
            self.state = self._bind()
            return
        exp_avgs, exp_avg_sqs, steps, beta1, beta2, g = self.state
        with torch.no_grad():
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(self.params, grads, exp_avgs, exp_avg_sqs, [], steps,
                               amsgrad=False, lr=g["lr"], beta1=beta1, beta2=beta2,
                               weight_decay=g["weight_decay"], eps=g["eps"],
                               maximize=g["maximize"], grad_scale=None, found_inf=None)
