"""Free-run fine-tuning of a delay-mode imitator: after the one-step training (teacher forcing:
every pair starts from the recorded history), the imitator is trained on its own predictions,
rolled out ``steps`` samples from recorded windows (backpropagation through the rollout), so that
it learns what the free run of its errors does. The one-step fit's errors compound in a free run
(the HydraulicDrive's phi integrates its increments: a tiny bias in the predicted increment is a
drift), which is what the order search and a controller trained through the imitator meet.

Deterministic for a seed: the segments are drawn from a generator seeded by it. The fine-tuned
imitator is saved beside the one-step one (``FREE_RUN_NAME``) with the key of its inputs (the
one-step checkpoint's bytes, the recording's runs, the settings); a call with the same key loads
it instead of training again.
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from cosim.errors import TrainingError
from cosim.training.checkpoint import read_checkpoint, save_checkpoint

__all__ = ["FREE_RUN_NAME", "fine_tune_free_run"]

FREE_RUN_NAME = "imitator-free-run.pt"
# Adam's step, decayed on a cosine to a tenth; 1e-3 took the HydraulicDrive's order-4 imitator
# from 0.060 to 0.017 worst free-run NRMSE (100 steps, 1500 iterations), the one-step
# training's 3e-3 is meant for a fresh network
LEARNING_RATE = 1e-3
BATCH = 64
GRAD_CLIP = 1.0
# the whole-run stage's step, from the short stage's end (HydraulicDrive order 4, worst held-out
# free run 0.022: 300 batches at 3e-4 gave 0.016, 600 at 1e-3 0.021)
WHOLE_LEARNING_RATE = 3e-4


def _key(source: Path, recording, runs: Sequence[int], steps: int, iterations: int,
         seed: int, whole: int) -> str:
    h = hashlib.sha256(Path(source).read_bytes())
    for i in runs:
        r = recording.runs[i]
        h.update(np.ascontiguousarray(r.y, dtype=float).tobytes())
        h.update(np.ascontiguousarray(r.u, dtype=float).tobytes())
    h.update(repr((int(steps), int(iterations), int(seed), LEARNING_RATE, BATCH,
                   GRAD_CLIP)).encode())
    if whole:  # without the whole-run stage the key is the one of the files saved before it
        h.update(repr(("whole", int(whole), WHOLE_LEARNING_RATE)).encode())
    return h.hexdigest()


def _rollout_loss(model, y: torch.Tensor, u: torch.Tensor, rows, k0, steps: int, n: int,
                  scale: torch.Tensor) -> torch.Tensor:
    """Mean squared free-run error over ``steps`` samples (in units of ``scale``) of the
    segments starting at windows k0 (y[k0] .. y[k0-n+1]) of the runs ``rows``."""
    ys = torch.cat([y[rows, k0 - j] for j in range(n)], dim=1)
    loss = 0.0
    n_y = y.shape[-1]
    for h in range(steps):
        k = k0 + h
        us = torch.cat([u[rows, k - j] for j in range(n)], dim=1)
        y1 = model(ys, us)
        loss = loss + (((y1 - y[rows, k + 1]) / scale) ** 2).mean()
        ys = torch.cat([y1, ys[:, :ys.shape[1] - n_y]], dim=1)
    return loss / steps


def _stage(model, params, y, u, scale, g, iterations: int, lr: float, steps: int, n: int,
           starts: range) -> list[float]:
    """``iterations`` Adam steps at ``lr`` (cosine to a tenth, the gradient norm clipped) on
    batches of free runs of ``steps`` samples from windows k0 in ``starts``; the losses."""
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * i / iterations)))
    losses = []
    for _ in range(int(iterations)):
        rows = torch.randint(y.shape[0], (BATCH,), generator=g)
        k0 = torch.randint(starts.start, starts.stop, (BATCH,), generator=g)
        loss = _rollout_loss(model, y, u, rows, k0, steps, n, scale)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return losses


def _ends(losses: list[float]) -> list[float]:
    """The first batch's loss and the mean of the last twentieth's."""
    return [losses[0], float(np.mean(losses[-max(1, len(losses) // 20):]))]


def fine_tune_free_run(result, recording, train_runs: Sequence[int], *, steps: int,
                       iterations: int, seed: int = 0, whole_iterations: int = 0):
    """Fine-tune the delay-mode imitator of ``result`` (an ``ImitatorResult`` of
    ``train_imitator``) on ``iterations`` batches of free runs of ``steps`` samples from windows
    of the runs ``train_runs`` of ``recording`` (runs of equal length), the error in units of
    each output's range over the recording; then, with ``whole_iterations`` > 0, on that many
    batches of free runs over whole training runs (from each run's first window to its end, the
    free run the order search judges; Adam at ``WHOLE_LEARNING_RATE`` on the same cosine). The one-step fit's normalization, skip and
    structure stay; the prediction at rest is pinned again (``Imitator.pin_rest``). Saved to
    ``FREE_RUN_NAME`` in the result's folder; returns an ``ImitatorResult`` of it (metrics:
    the one-step training's plus ``free_run_steps``, ``free_run_iterations``,
    ``free_run_loss`` (the first batch's, the mean of the last twentieth's), with the whole-run
    stage ``free_run_whole_iterations`` and ``free_run_whole_loss`` (the same two), and
    ``free_run_time_s``)."""
    from cosim.training.imitator import FORMAT, ImitatorResult, load_imitator

    model = result.model
    s = model.structure
    if s.mode != "delay":
        raise TrainingError("free-run fine-tuning is for a delay-mode imitator")
    if steps < 1 or iterations < 1 or whole_iterations < 0:
        raise TrainingError(f"free-run fine-tuning needs steps and iterations >= 1 (and "
                            f"whole_iterations >= 0), got {steps}, {iterations} and "
                            f"{whole_iterations}")
    runs = [recording.runs[i] for i in train_runs]
    lengths = {len(r.u) for r in runs}
    n = s.n_state // s.n_output
    if len(lengths) != 1 or min(lengths) < n + steps:
        raise TrainingError(f"free-run fine-tuning needs training runs of one length of at "
                            f"least {n + steps} samples, got lengths {sorted(lengths)}")
    path = Path(result.path).with_name(FREE_RUN_NAME)
    key = _key(result.path, recording, train_runs, steps, iterations, seed, whole_iterations)
    if path.is_file():
        ckpt = read_checkpoint(path, FORMAT, "imitator")
        if ckpt.get("free_run_key") == key:
            return ImitatorResult(model=load_imitator(path), path=path,
                                  metrics={**result.metrics, **ckpt["metrics"],
                                           "free_run_time_s": 0.0}, history=result.history)
    td = next(model.parameters()).dtype
    tuned = copy.deepcopy(model).train()
    y = torch.as_tensor(np.stack([r.y[:, :s.n_output] for r in runs]), dtype=td)
    u = torch.as_tensor(np.stack([r.u for r in runs]), dtype=td)
    every = np.concatenate([r.y[:, :s.n_output] for r in recording.runs])
    scale = torch.as_tensor(np.where(np.ptp(every, 0) > 0, np.ptp(every, 0), 1.0), dtype=td)
    g = torch.Generator().manual_seed(int(seed) + 0xF4EE)
    params = list(tuned.net.parameters())
    n_steps = u.shape[1]
    t0 = time.perf_counter()
    # the short stage's windows start anywhere in a run; the whole-run stage's at the first
    losses = _stage(tuned, params, y, u, scale, g, iterations, LEARNING_RATE, steps, n,
                    range(n - 1, n_steps - steps + 1))
    whole = _stage(tuned, params, y, u, scale, g, whole_iterations, WHOLE_LEARNING_RATE,
                   n_steps - n + 1, n, range(n - 1, n)) if whole_iterations else []
    tuned.eval()
    if s.skip:
        tuned.pin_rest()
    ckpt = read_checkpoint(result.path, FORMAT, "imitator")
    saved = {**ckpt.get("metrics", {}), "free_run_steps": int(steps),
             "free_run_iterations": int(iterations),
             "free_run_loss": _ends(losses)}
    if whole:
        saved.update(free_run_whole_iterations=int(whole_iterations),
                     free_run_whole_loss=_ends(whole))
    ckpt.update(model=tuned.state_dict(), metrics=saved, free_run_key=key)
    save_checkpoint(ckpt, path)  # no timing in the file: the same inputs give the same bytes
    return ImitatorResult(model=load_imitator(path), path=path,
                          metrics={**result.metrics, **saved,
                                   "free_run_time_s": time.perf_counter() - t0},
                          history=result.history)
