"""Can a HydraulicDrive controller meet J + 30 % overshoot <= 10 % and keep the nominal test case
at <= 1.00 s (issue 18)? Specialised trainings through exactly the imitators that matter.

    python bench/robust_j30.py [--controller static|history] [--weights 1,3,10] [--epochs 60]
                               [--test-case-weight 0] [--variant-time-weight 0]
                               [--extra-j 0.8] [--random 32] [--soft-band-relative 0.005]
                               [--output DIR] [--name NAME]

Needs the trained run of ``cosim run scenarios/hydraulic_drive.toml`` (its imitator, controller
and LQR in ``<output>/hydraulic_drive``). Steps:
1. The J + 30 % variant (J = 1.3, the FMU parameter) recorded and the nominal imitator
   fine-tuned on it, as training/robust.py makes its variants (``fit_variant_imitators``; cached
   in ``<run>/robust-bench/j30/J<J>``, reused when there); ``--extra-j`` adds variants of
   further J values (history controller: members that teach it more than two inertias).
2. For each overshoot weight w of ``--weights``: a controller trained on from the nominal one
   for ``--epochs`` with the loss  time(nominal) + ``--variant-time-weight`` x time(variants)
   + w x overshoot(J + 30 %)  plus the scenario's local-radius hinge on every member. time() is the
   robust bench's time loss (itae, soft_band_relative ``--soft-band-relative``: default 0.005,
   that of the rows below to 'No configuration'; the main scenario's 0.02 since 986602e, the
   2 % settling band, in the rows after it), overshoot() the metric's (the
   largest excursion of phi past 0 over |phi0|, capped at 1, ``rollout_loss``'s definition).
   ``--test-case-weight`` a > 0 adds a times both terms from the test case's initial state
   (a diagnostic: the test case then is a training state). The epoch of lowest held-out loss is
   kept.
   ``--controller static``: u = nn(x), the nominal controller's network (24-8 leaky ReLU); the
   nominal time loss runs through the compiled rollout kernel, the variant through
   ``fused_rollout``.
   ``--controller history``: u = nn(x_k, x_k - x_{k-1}, u_{k-1}) (the increment of the state and
   the last input, from which the acceleration, hence J, can be read; at k = 0 the increment and
   the input are 0), the nominal network with zero weights on the new inputs to start from (so
   it starts as the nominal controller); every member rolled out in one stacked torch rollout.
3. Each controller run on the FMU (python loop, the network in torch): the test case on the
   nominal plant (2 % and 5 % settling) and with J = 1.3 (overshoot), and ``--random`` random
   initial states of the training box on the nominal plant (share settling faster than the LQR at
   2 %) and with J = 1.3 (median and largest overshoot).
Timings are wall and CPU seconds under the machine's load (printed).

Measured (seed 0; the nominal controller's run of ``cosim run``: test case 0.98 s, J + 30 %
overshoot 142.1 % in this loop; load 6-9 on 2 shared cores, so the CPU seconds are the figure
to compare), test case 2 % settling / J + 30 % overshoot:
  static,  w 0.01, 200 epochs: 0.99 s / 110.1 %   (455 s wall, 112 s CPU)
  static,  w 0.02, 200 epochs: 1.03 s /  17.5 %   (426 s, 118 s CPU)
  static,  w 0.03, 100 epochs: 1.04 s /  12.9 %   (136 s, 67 s CPU)
  static,  w 0.1,  100 epochs: 1.12 s /   0.1 %   (123 s, 64 s CPU)
  static,  w 0.3,  100 epochs: 1.15 s /   0.1 %   (111 s, 66 s CPU)
  static, test case in training (--test-case-weight 1), w 0.02, 150 epochs: 1.01 s / 12.0 %;
          w 0.05: 1.04 s / 3.6 %   (251 and 411 s, 86 and 100 s CPU)
  history, w 0.01, 120 epochs: 1.01 s /  35.8 %   (629 s, 190 s CPU)
  history, w 0.02, 120 epochs: 1.02 s /  14.5 %   (791 s, 196 s CPU)
  history, w 0.03,  60 epochs: 1.04 s /   0.2 %   (395 s, 92 s CPU)
  history, w 0.03, 120 epochs: 1.08 s /   0.2 %   (750 s, 182 s CPU; lower held-out loss than
           at 60 epochs, 0.0618 against 0.0655, yet the test case's 2 % settling later)
  history, test case in training, w 0.02, 100 epochs: 1.02 s / 0.1 %; w 0.03: 1.02 s / 0.2 %
           (502 and 498 s, 147 and 146 s CPU)
  history, test case in training, w 0.01, 100 epochs: 1.01 s / 18.6 %; w 0.005: 1.00 s / 41.8 %
           (265 and 267 s, 130 and 131 s CPU, load 4)
  history, test case in training, 200 epochs: w 0.02 1.02 s / 0.5 %; w 0.015 1.02 s / 5.9 %
           (676 and 683 s, 336 and 339 s CPU, load 5)
No configuration meets both (<= 1.00 s, <= 10 %). The best epoch was the last or within 3 of
it in every training but static w 0.3 (59 of 100): none had converged. Against the static
network's front the history network's is lower (at 1.04 s 0.2 % against 12.9 %; with the test
case in training at 1.02 s 0.1 % against 12.0 % at 1.01 s), but not at 1.00 s, and the test
case's 2 % settling is one crossing time: it moved from 1.04 to 1.08 s between 60 and 120
epochs while the held-out loss fell. On the 32 random states every controller above settles faster than
the LQR on the nominal plant, none unsettled.

Measured after 986602e (seed 0 run of that scenario: its controller trained with
soft_band_relative 0.02; test case 0.99 s, J + 30 % overshoot 111.1 % in this loop), the time
loss here ``--soft-band-relative 0.02``; load 1-4 on 2 shared cores:
  static,  w 0.01,   200 epochs: 0.99 s / 105.2 %   (153 s wall, 95 s CPU; best epoch 130)
  static,  w 0.015,  200 epochs: 1.03 s /  20.6 %   (179 s, 102 s CPU)
  static,  w 0.02,   200 epochs: 1.03 s /  15.4 %   (98 s, 87 s CPU)
  static,  w 0.03,   100 epochs: 1.15 s /   3.4 %   (5 % settling 1.05 s; 109 s, 50 s CPU)
  history, w 0.005,  120 epochs: 0.98 s / 126.4 %   (194 s, 154 s CPU)
  history, w 0.01,   120 epochs: 1.01 s /  35.7 %   (285 s, 166 s CPU)
  history, w 0.015,  120 epochs: 1.02 s /  16.6 %   (159 s, 141 s CPU)
  history, w 0.015,  200 epochs: 1.04 s /   1.4 %   (238 s, 237 s CPU)
  history, w 0.0175, 120 epochs: 1.03 s /   4.8 %   (140 s, 140 s CPU; best epoch 87; on the
           random states faster than the LQR in 91 %, the only row below 100 %)
  history, w 0.02,   120 epochs: 1.03 s /   0.2 %   (219 s, 163 s CPU; best epoch 62)
  history, test case in training, w 0.01, 100 epochs: 1.01 s / 12.1 %; w 0.0075: 1.01 s /
           18.5 %   (116 and 142 s, 115 and 142 s CPU)
Controls on the same run with the old ``--soft-band-relative 0.005``: static w 0.02, 200 epochs
1.04 s / 20.1 % (106 s, 96 s CPU); history w 0.02, 120 epochs 1.04 s / 9.1 % (137 s, 136 s CPU).
Still no configuration meets both: the 2 % band loss lowers the overshoot at a given w and
settling time (static w 0.02: 15.4 against 20.1 %; history w 0.02: 0.2 against 9.1 %, and
1.03 against 1.04 s), but the front has not reached 1.00 s: at <= 1.01 s the overshoot stays
>= 35.7 % (12.1 % with the test case in training), at <= 10 % the test case takes 1.03 s.
On the 32 random states none of these is unsettled on the nominal plant.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "hydraulic_drive.toml"
J_HEAVY = 1.3  # J + 30 % of the nominal 1.0 kg m^2


def _arguments():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", choices=("static", "history"), default="static")
    parser.add_argument("--weights", default="1,3,10", help="overshoot weights, comma-separated")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--test-case-weight", type=float, default=0.0)
    parser.add_argument("--variant-time-weight", type=float, default=0.0)
    parser.add_argument("--extra-j", type=float, action="append", default=[],
                        help="a further J variant (kg m^2) among the members")
    parser.add_argument("--random", type=int, default=32)
    parser.add_argument("--soft-band-relative", type=float, default=0.005)
    parser.add_argument("--output", default=None, help="parent of the run folder")
    parser.add_argument("--name", default=None, help="folder under <run>/robust-bench/j30")
    return parser.parse_args()


class HistoryController(torch.nn.Module):
    """u = nn(x_k / s, (x_k - x_{k-1}) / d, u_{k-1} / u_s) bounded to the actuator limits as the
    nominal ``Controller`` is (zero at the origin, tanh per side). Built from a ``Controller``:
    its layers copied, the first widened by zero columns for the new inputs."""

    def __init__(self, base, increment_scale):
        super().__init__()
        layers = [copy.deepcopy(m) for m in base.net]
        first = layers[0]
        n_x, n_u = base.n_x, base.n_u
        wide = torch.nn.Linear(2 * n_x + n_u, first.out_features, dtype=first.weight.dtype)
        with torch.no_grad():
            wide.weight.zero_()
            wide.weight[:, :n_x] = first.weight
            wide.bias.copy_(first.bias)
        layers[0] = wide
        self.net = torch.nn.Sequential(*layers)
        self.n_x, self.n_u = n_x, n_u
        self.register_buffer("state_scale", base.state_scale.clone())
        self.register_buffer("increment_scale", torch.as_tensor(increment_scale,
                                                                dtype=first.weight.dtype))
        self.register_buffer("u_min", base.u_min.clone())
        self.register_buffer("u_max", base.u_max.clone())
        self.register_buffer("u_scale", torch.maximum(base.u_max.abs(), base.u_min.abs()))

    def forward(self, x, x_prev, u_prev):
        z = torch.cat([x / self.state_scale, (x - x_prev) / self.increment_scale,
                       u_prev / self.u_scale], dim=-1)
        z = self.net(z) - self.net(torch.zeros_like(z[..., :1, :]))
        return torch.where(z >= 0, self.u_max, -self.u_min) * torch.tanh(z)


def _imitator_step(stacked, x, u):
    """One step of the stacked fused imitators (K, batch, n_x), as ``fused_rollout``'s."""
    g = torch.relu(torch.baddbmm(torch.baddbmm(stacked.c, x, stacked.a_x), u, stacked.a_u))
    for w, b in stacked.hidden:
        g = torch.relu(torch.baddbmm(b, g, w))
    d = torch.baddbmm(stacked.b_out, g, stacked.w_out)
    return x + d if stacked.residual else d


def history_rollout(controller, stacked, x0, steps, lower, upper):
    """(states (K, batch, steps+1, n_x), inputs (K, batch, steps, n_u)) of the history
    controller through the stacked members from ``x0`` (K, batch, n_x)."""
    x, x_prev = x0, x0
    u_prev = torch.zeros(*x0.shape[:-1], controller.n_u, dtype=x0.dtype)
    xs, us = [x0], []
    for _ in range(steps):
        u = controller(x, x_prev, u_prev)
        x_next = torch.clamp(_imitator_step(stacked, x, u), lower, upper)
        x_prev, u_prev, x = x, u, x_next
        xs.append(x)
        us.append(u)
    return torch.stack(xs, -2), torch.stack(us, -2)


def overshoot(xs, output_index: int, y_scale: float):
    """Per trajectory (batch,): ``rollout_loss``'s overshoot term (capped at 1) of ``xs``."""
    e = xs[:, 1:, output_index] / y_scale
    e0 = xs[:, :1, output_index] / y_scale
    excursion = torch.relu(-torch.sign(e0) * e).amax(1) / torch.clamp(e0[:, 0].abs(), min=1e-3)
    return torch.clamp(excursion, max=1.0)


class _Loss:
    """The specialised loss of one batch of initial states for either controller kind."""

    def __init__(self, kind, controller, members, loss_kw, lower, upper, steps, weight, args):
        from cosim.training.rollout import fuse_imitator, stack_imitators
        from cosim.training.rollout_kernel import build_kernel

        self.kind, self.controller, self.steps = kind, controller, steps
        self.loss_kw, self.lower, self.upper = loss_kw, lower, upper
        self.weight, self.args = weight, args
        fused = [fuse_imitator(m) for m in members]
        self.fused = fused
        self.heavy = 1  # members: nominal, J + 30 %, then the --extra-j ones
        if kind == "static":
            self.kernel = build_kernel(controller, fused[:1], loss_kw, lower, upper, steps)
        else:
            self.stacked = stack_imitators(fused)

    def __call__(self, x0):
        """(the mean loss of the batch ``x0`` (batch, n_x), its mean overshoot at J + 30 %)."""
        from cosim.training.rollout import fused_rollout, rollout_loss

        kw, a = self.loss_kw, self.args
        k = len(self.fused)
        if self.kind == "static":
            nominal = self.kernel.losses(0, x0)
            runs = [fused_rollout(self.controller, self.fused[i], x0, self.steps,
                                  lower=self.lower, upper=self.upper) for i in range(1, k)]
            times = [nominal] + [rollout_loss(x, u, reduce=False, **kw) for x, u in runs]
            heavy = runs[0][0]
        else:
            xs, us = history_rollout(self.controller, self.stacked, x0.expand(k, -1, -1),
                                     self.steps, self.lower, self.upper)
            times = [rollout_loss(xs[i], us[i], reduce=False, **kw) for i in range(k)]
            heavy = xs[self.heavy]
        os_heavy = overshoot(heavy, kw["output_index"], kw["y_scale"])
        per = times[0] + self.weight * os_heavy
        for t in times[1:]:
            per = per + a.variant_time_weight * t
        if a.test_case_weight > 0:
            # the last row is the test case: weighted a against the batch's mean
            loss = per[:-1].mean() + a.test_case_weight * per[-1]
        else:
            loss = per.mean()
        return loss, float(os_heavy.detach().mean())


def _radius_penalty(controller, kind, linear, bound):
    """The scenario's local-radius hinge, worst member, for either controller kind: the loop at
    the origin (the history controller's through its state and input delay)."""
    from cosim.training.rollout import local_spectral_radius

    if kind == "static":
        rho = torch.stack([local_spectral_radius(controller, a, b) for a, b in linear]).max()
        return torch.relu(rho - bound)
    n_x, n_u = controller.n_x, controller.n_u
    z = torch.zeros(1, n_x, dtype=controller.u_min.dtype)
    zu = torch.zeros(1, n_u, dtype=z.dtype)
    jx, jp, ju = torch.autograd.functional.jacobian(lambda x, p, u: controller(x, p, u),
                                                   (z, z, zu), create_graph=True)
    kx, kp, ku = (j.reshape(n_u, -1) for j in (jx, jp, ju))
    rhos = []
    for a, b in linear:
        # augmented state (x_k, x_{k-1}, u_{k-1}): x_{k+1} = A x + B u, u = Kx x + Kp x_prev + Ku u_prev
        top = torch.cat([a + b @ kx, b @ kp, b @ ku], 1)
        mid = torch.cat([torch.eye(n_x, dtype=a.dtype), torch.zeros(n_x, n_x + n_u, dtype=a.dtype)], 1)
        bot = torch.cat([kx, kp, ku], 1)
        rhos.append(torch.linalg.eigvals(torch.cat([top, mid, bot], 0)).abs().max())
    return torch.relu(torch.stack(rhos).max() - bound)


def train(kind, base, members, s, args, weight, out: Path, increment_scale=None):
    """The specialised controller for overshoot weight ``weight``; (controller, figures)."""
    from cosim.training.controller import build_optimizer, initial_ranges
    from cosim.training.initial_weights import sample_initial_states
    from cosim.training.rollout import limiter_bounds, linearize_imitator

    c = s.controller
    torch.manual_seed(s.seed)
    controller = copy.deepcopy(base) if kind == "static" else HistoryController(base, increment_scale)
    controller.requires_grad_(True)
    steps = int(round(c.horizon / s.plant.ts))
    out_idx = s.plant.states.index(s.plant.outputs[0])
    loss_kw = dict(output_index=out_idx, y_scale=float(base.state_scale[out_idx]),
                   state_scale=base.state_scale, u_scale=torch.maximum(base.u_max.abs(),
                                                                       base.u_min.abs()),
                   ts=s.plant.ts, loss=c.loss, effort_weight=c.effort_weight,
                   terminal_weight=c.terminal_weight, soft_band=c.soft_band,
                   soft_band_relative=args.soft_band_relative, overshoot_weight=0.0)
    lower, upper = limiter_bounds(s.plant)
    loss = _Loss(kind, controller, members, loss_kw, lower, upper, steps, weight, args)
    linear = [linearize_imitator(m, base.n_x, base.n_u) for m in members]
    low, high = initial_ranges(s.plant, c, s.validation)
    g_train, g_hold = torch.Generator().manual_seed(s.seed), torch.Generator().manual_seed(s.seed + 7_919)
    x_train = sample_initial_states(low, high, c.n_train, g_train)
    x_hold = sample_initial_states(low, high, c.n_holdout, g_hold)
    test = torch.as_tensor([s.validation.initial_state], dtype=torch.float64)
    config = dataclasses.replace(c, epochs=args.epochs)
    batch, n_batches, opt, sched = build_optimizer(controller, config)

    def batch_loss(x, grad=True):
        if args.test_case_weight > 0:
            x = torch.cat([x, test])
        with torch.set_grad_enabled(grad):
            value, os_mean = loss(x)
        # the penalty differentiates the controller at the origin: autograd on in any case
        return value + _radius_penalty(controller, kind, linear, c.local_radius), os_mean

    best, best_state, history = math.inf, None, []
    t0, c0 = time.perf_counter(), time.process_time()
    for epoch in range(-1, args.epochs):
        if epoch >= 0:
            perm = torch.randperm(c.n_train, generator=g_train)
            for b in range(n_batches):
                value, _ = batch_loss(x_train[perm[b * batch:(b + 1) * batch]])
                opt.zero_grad()
                value.backward()
                torch.nn.utils.clip_grad_norm_(controller.parameters(), c.grad_clip)
                opt.step()
                sched.step()
        value, os_mean = batch_loss(x_hold, grad=False)
        h = float(value.detach())
        history.append((epoch, h, os_mean))
        if h < best:
            best, best_epoch = h, epoch
            best_state = {k: v.clone() for k, v in controller.state_dict().items()}
    controller.load_state_dict(best_state)
    controller.requires_grad_(False)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": kind, "weight": weight, "state_dict": controller.state_dict(),
                "history": history}, out / f"{kind}-w{weight:g}.pt")
    return controller, {"best_epoch": best_epoch, "holdout_start": history[0][1],
                        "holdout_best": best, "holdout_overshoot_start": history[0][2],
                        "holdout_overshoot_best": history[best_epoch + 1][2],
                        "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}


class _Runner:
    """The trained network as a callable for ``run_closed_loop``'s python loop; the history
    controller keeps each run's last state and input (a fresh runner per call)."""

    def __init__(self, kind, controller):
        self.kind, self.controller, self.prev = kind, controller, None

    def __call__(self, x, reference=None):
        x = torch.as_tensor(np.atleast_2d(x), dtype=torch.float64)
        with torch.no_grad():
            if self.kind == "static":
                return self.controller(x).numpy()
            x_prev, u_prev = self.prev or (x, torch.zeros(x.shape[0], self.controller.n_u,
                                                           dtype=x.dtype))
            u = self.controller(x, x_prev, u_prev)
            self.prev = (x, u)
            return u.numpy()


def evaluate(kind, controller, s, fmu, gain, x_random) -> dict:
    """FMU figures: the test case (nominal and J = 1.3) and the random states' shares."""
    from cosim.closed_loop import run_closed_loop
    from cosim.controllers import LinearController

    bands, dur = s.validation.bands, s.validation.duration

    def metrics(ctl, x0s, j):
        plant = dataclasses.replace(s.plant, parameters={**s.plant.parameters, "J": j})
        return run_closed_loop(fmu, plant, ctl, np.atleast_2d(x0s), dur).metrics(bands)

    x0 = np.asarray(s.validation.initial_state, dtype=float)
    nom, = metrics(_Runner(kind, controller), x0, 1.0)
    heavy, = metrics(_Runner(kind, controller), x0, J_HEAVY)
    out = {"test_2": nom["settling_time"]["2%"], "test_5": nom["settling_time"]["5%"],
           "test_overshoot": nom["overshoot"], "heavy_overshoot": heavy["overshoot"],
           "heavy_2": heavy["settling_time"]["2%"]}
    if len(x_random):
        lqr = LinearController(gain, s.plant.input_min, s.plant.input_max)
        net = metrics(_Runner(kind, controller), x_random, 1.0)
        ref = metrics(lqr, x_random, 1.0)
        st = np.asarray([m["settling_time"]["2%"] for m in net])
        st_lqr = np.asarray([m["settling_time"]["2%"] for m in ref])
        ov = np.asarray([m["overshoot"] for m in metrics(_Runner(kind, controller), x_random,
                                                          J_HEAVY)])
        out.update(random_faster=float(np.mean(st < st_lqr)),
                   random_unsettled=float(np.mean(~np.isfinite(st))),
                   heavy_overshoot_median=float(np.median(ov)), heavy_overshoot_max=float(ov.max()))
    return out


def _members(s, args, fmu, run: Path):
    """The imitators: nominal, J + 30 %, the --extra-j variants (fit or reused), and the time."""
    from cosim.recording import BalanceWarning
    from cosim.training.imitator import load_imitator
    from cosim.training.robust import fit_variant_imitators

    js = [J_HEAVY, *args.extra_j]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BalanceWarning)
        variants = []
        for j in js:
            # one folder per J, so that a set of --extra-j reuses what another run fitted
            members, _, _ = fit_variant_imitators(s, fmu, run / "imitator" / "imitator.pt", ("J",),
                                                  [[j]], run / "robust-bench" / "j30" / f"J{j:g}")
            variants += members
    return [load_imitator(run / "imitator" / "imitator.pt"), *variants], time.perf_counter() - t0


def _increment_scale(base, member, s) -> np.ndarray:
    """Per state the largest |x_{k+1} - x_k| of the nominal controller's rollouts through the
    nominal imitator from the training states: the history input's scale."""
    from cosim.training.controller import initial_ranges
    from cosim.training.initial_weights import sample_initial_states
    from cosim.training.rollout import limiter_bounds, rollout

    low, high = initial_ranges(s.plant, s.controller, s.validation)
    x0 = sample_initial_states(low, high, s.controller.n_train, torch.Generator().manual_seed(s.seed))
    with torch.no_grad():
        xs, _ = rollout(base, member, x0, int(round(s.controller.horizon / s.plant.ts)),
                        **dict(zip(("lower", "upper"), limiter_bounds(s.plant))))
    return np.maximum(xs.diff(dim=1).abs().amax((0, 1)).numpy(), 1e-9)


def main() -> None:
    args = _arguments()
    from cosim.closed_loop import draw_initial_states
    from cosim.plants import resolve_fmu
    from cosim.scenario import load_scenario
    from cosim.training.controller import initial_ranges, load_controller

    torch.set_num_threads(1)
    s = load_scenario(SCENARIO)
    if args.output:
        s = dataclasses.replace(s, output=args.output)
    run = s.run_dir
    fmu = resolve_fmu(s.plant.fmu, s.plant.fmi_version)
    gain = np.asarray(json.loads((run / "controller" / "lqr.json").read_text())["K"])
    out = run / "robust-bench" / "j30" / (args.name or args.controller)
    print(f"run {run}; {args.controller} controller, {args.epochs} epochs, overshoot weights "
          f"{args.weights}, test-case weight {args.test_case_weight:g}, variant time weight "
          f"{args.variant_time_weight:g}, extra J {args.extra_j}, soft_band_relative "
          f"{args.soft_band_relative:g}; load average "
          f"{os.getloadavg()[0]:.1f}")
    members, t_members = _members(s, args, fmu, run)
    print(f"members (nominal, J = {J_HEAVY}, {args.extra_j}): {t_members:.0f} s")
    base = load_controller(run / "controller" / "controller.pt")
    base.requires_grad_(False)
    low, high = initial_ranges(s.plant, s.controller, s.validation)
    x_random = draw_initial_states(low, high, args.random, s.seed)
    inc = _increment_scale(base, members[0], s) if args.controller == "history" else None
    rows = [("nominal controller", evaluate("static", base, s, fmu, gain, x_random), None)]
    for w in (float(v) for v in args.weights.split(",")):
        ctl, fig = train(args.controller, base, members, s, args, w, out, inc)
        rows.append((f"{args.controller} w={w:g}", evaluate(args.controller, ctl, s, fmu, gain,
                                                           x_random), fig))
        _print_row(*rows[-1])
    print("\nconfiguration            test 2 % / 5 %   J+30 % overshoot   random: faster than "
          "LQR, unsettled; J+30 % overshoot median / max   training")
    for row in rows:
        _print_row(*row)
    (out / "summary.json").write_text(json.dumps([
        {"configuration": label, **m, **(f or {})} for label, m, f in rows], indent=1))


def _print_row(label, m, fig) -> None:
    train = "" if fig is None else (
        f"best epoch {fig['best_epoch']}, held-out {fig['holdout_start']:.4g} -> "
        f"{fig['holdout_best']:.4g} (overshoot {fig['holdout_overshoot_start']:.3f} -> "
        f"{fig['holdout_overshoot_best']:.3f}), {fig['wall_s']:.0f} s wall / {fig['cpu_s']:.0f} s "
        f"CPU, load {os.getloadavg()[0]:.1f}")
    rand = "" if "random_faster" not in m else (
        f"{100 * m['random_faster']:.0f} %, {100 * m['random_unsettled']:.0f} %; "
        f"{100 * m['heavy_overshoot_median']:.0f} / {100 * m['heavy_overshoot_max']:.0f} %")
    print(f"  {label:22} {m['test_2']:.2f} / {m['test_5']:.2f} s   {100 * m['heavy_overshoot']:6.1f} %"
          f"   {rand}   {train}", flush=True)


if __name__ == "__main__":
    main()
