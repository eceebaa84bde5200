"""The rollout kernel against the torch path on a robust batch with the overshoot term, side by
side in one process (issue 18: controller.overshoot_weight used to leave the kernel).

    python bench/kernel_overshoot.py [--output DIR] [--weight 0.2] [--repeats 5]

Needs the trained run of ``cosim run scenarios/hydraulic_drive.toml`` and the J + 30 % variant's
imitator that ``bench/robust_j30.py`` fits (``<run>/robust-bench/j30/J1.3/variant-0``). One batch
of 64 training states from the training box, 250 steps, through the nominal and the J + 30 %
imitators, the robust bench's loss (itae, soft_band_relative 0.005) plus ``--weight`` times the
overshoot: the loss and the gradient of both paths compared, then each timed in CPU and wall
seconds per batch (the kernel runs 2 threads; the machine's load is printed).

Measured (the nominal controller, weight 0.2): loss equal to 1.9e-14 relative, the gradient to
1.0e-13 of its largest entry; at load 2.1 the kernel 0.016 CPU s (0.03 s wall) per batch, the
torch path 0.137-0.158 CPU s (0.41-0.48 s wall): about 9x in CPU, 14x in wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default=None, help="parent of the run folder")
    parser.add_argument("--weight", type=float, default=0.2)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    from pathlib import Path

    from cosim.scenario import load_scenario
    from cosim.training.controller import initial_ranges, load_controller
    from cosim.training.imitator import load_imitator
    from cosim.training.initial_weights import sample_initial_states
    from cosim.training.rollout import (fuse_imitator, fused_rollout, limiter_bounds,
                                        rollout_loss, stack_imitators)
    from cosim.training.rollout_kernel import build_kernel

    torch.set_num_threads(1)
    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "hydraulic_drive.toml")
    if args.output:
        s = dataclasses.replace(s, output=args.output)
    run = s.run_dir
    ctl = load_controller(run / "controller" / "controller.pt").requires_grad_(True)
    members = [load_imitator(run / "imitator" / "imitator.pt"),
               load_imitator(run / "robust-bench" / "j30" / "J1.3" / "variant-0" / "imitator.pt")]
    fused = [fuse_imitator(m.requires_grad_(False)) for m in members]
    lower, upper = limiter_bounds(s.plant)
    steps = int(round(s.controller.horizon / s.plant.ts))
    kw = dict(output_index=3, y_scale=float(ctl.state_scale[3]), state_scale=ctl.state_scale,
              u_scale=torch.maximum(ctl.u_max.abs(), ctl.u_min.abs()), ts=s.plant.ts,
              loss=s.controller.loss, soft_band=s.controller.soft_band,
              soft_band_relative=0.005, overshoot_weight=args.weight)
    low, high = initial_ranges(s.plant, s.controller, s.validation)
    x0 = sample_initial_states(low, high, 64, torch.Generator().manual_seed(s.seed))
    kernel = build_kernel(ctl, fused, kw, lower, upper, steps)
    stacked = stack_imitators(fused)

    def gradient(loss):
        loss.backward()
        return loss.item(), torch.cat([p.grad.reshape(-1) for p in ctl.parameters()]).clone()

    def kernel_step():
        ctl.zero_grad()
        return gradient(torch.stack([kernel.losses(i, x0) for i in range(len(fused))]).mean())

    def torch_step():
        ctl.zero_grad()
        xs, us = fused_rollout(ctl, stacked, x0.expand(len(fused), -1, -1), steps, lower=lower,
                               upper=upper)
        return gradient(torch.stack([rollout_loss(xs[i], us[i], reduce=False, **kw)
                                     for i in range(len(fused))]).mean())

    (a, ga), (b, gb) = kernel_step(), torch_step()
    print(f"loss: kernel {a:.15g}, torch {b:.15g} (relative {abs(a - b) / abs(b):.2e}); gradient "
          f"{((ga - gb).abs().max() / gb.abs().max()).item():.2e} of its largest entry")
    for name, step in (("kernel", kernel_step), ("torch", torch_step)) * 2:
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(args.repeats):
            step()
        print(f"{name}: {(time.process_time() - c0) / args.repeats:.3f} CPU s per batch, "
              f"{(time.perf_counter() - w0) / args.repeats:.3f} wall s")
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
