"""Neural imitator of the plant (paper sections 3 and 5, items 2-3): model, training, checkpoints.

The model maps ``(state (batch, n_x), input (batch, n_u)) -> next_state (batch, n_x)`` in physical
units (docs/design.md); the input and output scaling fitted on the training pairs are buffers of the
model, so the module, its checkpoint and its ONNX graph carry them. With ``residual`` the network
predicts the normalized increment ``x[k+1] - x[k]``.

Training is deterministic for a given seed: the initial weights come from a generator seeded by
``seed`` and the mini-batch order of epoch e from one seeded by ``(seed, e)``, so a training resumed
from its checkpoint reproduces the uninterrupted one. Starting weights: training/initial_weights.py;
fidelity, plots and the structure search: training/fidelity.py (which imports this module, never
the other way round); the exact networks of paper Fig. 5 as imitators: training/exact.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from cosim.artifacts import collect_versions
from cosim.errors import DatasetError, TrainingError
from cosim.progress import progress_bar
from cosim.training.adam_steps import AdamSteps, plain_forward
from cosim.training.checkpoint import (hash_pairs, hash_state, read_checkpoint,
                                       read_training_state, restore_network, save_checkpoint)
from cosim.training.initial_weights import (build_structured_start, draw_default_weights,
                                            find_limited_states, fit_normalization, fit_skip,
                                            revive_dead_relus)
from cosim.training.initial_weights import normalized_mse as _mse, polish_lbfgs as _polish_lbfgs
from cosim.training.structure import Structure, resolve_structure

__all__ = [
    "Imitator",
    "ImitatorResult",
    "train_imitator",
    "load_imitator",
    "split_columns",
    "limit_threads",
]

FORMAT = "cosim.imitator/1"
FINAL_NAME = "imitator.pt"
CHECKPOINT_NAME = "imitator-checkpoint.pt"
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
# dead ReLUs are revived during the first part of the epoch budget only, so that the end of the
# training settles on the structure it has, and only every REVIVE_EVERY epochs: a pass over all
# pairs to find them costs a forward pass of an epoch, a neuron dead for a few epochs loses
# nothing but those epochs, and in the main scenario's trainings no epoch revived any (seeds 0-2)
REVIVE_UNTIL = 0.7
REVIVE_EVERY = 5
# seconds of training between two checkpoints (an interruption writes one at once)
CHECKPOINT_INTERVAL_S = 30.0


@contextlib.contextmanager
def limit_threads(n: int):
    """Run torch on ``n`` intra-op threads, then restore. These networks are tiny: on a loaded
    machine a second thread waiting for a core makes each step tens of times slower, not faster."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


class Imitator(nn.Module):
    """ReLU network of a given ``Structure`` with its normalization held as buffers.

    ``forward(state, input)``: state mode ``(batch, n_x), (batch, n_u) -> (batch, n_x)``; delay
    mode ``(batch, n n_y) output history [y[k], .., y[k-n+1]], (batch, n n_u) control history ->
    (batch, n_y)``, all in physical units. ``info`` holds names, ts and metrics (not tensors).
    """

    def __init__(self, structure: Structure, dtype: str = "float64"):
        super().__init__()
        if dtype not in _DTYPES:
            raise TrainingError(f"dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
        td = _DTYPES[dtype]
        s = structure
        self.structure = s
        self.dtype_name = dtype
        self.info: dict = {}
        # a difference imitator normalizes the n - 1 differences of its output history
        n_feat = s.n_state - (s.n_output if s.difference else 0)
        for name, n in (("state", n_feat), ("input", s.n_input), ("output", s.n_output)):
            self.register_buffer(f"{name}_shift", torch.zeros(n, dtype=td))
            self.register_buffer(f"{name}_scale", torch.ones(n, dtype=td))
        # the training data range, for drawing export checks and judging extrapolation
        for name, n in (("state", s.n_state), ("input", s.n_input)):
            self.register_buffer(f"{name}_low", -torch.ones(n, dtype=td))
            self.register_buffer(f"{name}_high", torch.ones(n, dtype=td))
        if s.skip:  # the fixed linear part (physical units), fitted before the network
            self.register_buffer("skip_weight", torch.zeros(s.n_output, s.n_features(), dtype=td))
            self.register_buffer("skip_bias", torch.zeros(s.n_output, dtype=td))
        layers: list[nn.Module] = []
        width = s.n_features()
        if s.linear:
            layers.append(nn.Linear(width, s.linear, bias=False, dtype=td))
            width = s.linear
        for h in s.hidden:
            layers += [nn.Linear(width, h, dtype=td), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, s.n_output, dtype=td))
        self.net = nn.Sequential(*layers)

    def layers(self) -> list[nn.Linear]:
        """The affine layers in order (the linear one first when there is one)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def state_features(self, state: torch.Tensor) -> torch.Tensor:
        """The state part of the network input before its normalization: ``state`` itself, or
        with ``structure.difference`` the differences of consecutive output samples
        (batch, n_state - n_output)."""
        if not self.structure.difference:
            return state
        n_y = self.structure.n_output
        return state[..., :-n_y] - state[..., n_y:]

    def features(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        """The normalized network input (batch, ``structure.n_features()``), in the pairs' column
        order."""
        zs = (self.state_features(state) - self.state_shift) / self.state_scale
        zu = (input - self.input_shift) / self.input_scale
        return torch.cat([zs, zu], dim=-1) if self.structure.mode == "state" else torch.cat([zu, zs], dim=-1)

    def normalized(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        """The network's raw output (batch, n_output): the normalized target."""
        return self.net(self.features(state, input))

    def base(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor | float:
        """What the prediction adds to the network's scaled output: the current output with
        ``residual``, plus the linear part with ``skip`` (batch, n_output), physical units."""
        out = state[..., : self.structure.n_output] if self.structure.residual else 0.0
        if self.structure.skip:
            v = torch.cat([self.state_features(state), input], dim=-1)
            out = out + v @ self.skip_weight.T + self.skip_bias
        return out

    def pin_rest(self) -> None:
        """With ``skip``: shift the last bias so that the prediction at rest (zero output
        differences, zero inputs) is no change at all, the plant's equilibrium, which a fit leaves
        a few 1e-5 off (a controller trained through the imitator then holds a false offset)."""
        s = self.structure
        with torch.no_grad():
            zs = torch.zeros(1, s.n_state, dtype=self.state_shift.dtype)
            zu = torch.zeros(1, s.n_input, dtype=self.state_shift.dtype)
            error = self(zs, zu)[0] - zs[0, :s.n_output]
            self.layers()[-1].bias.sub_(error / self.output_scale)

    def forward(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        return self.normalized(state, input) * self.output_scale + self.output_shift + \
            self.base(state, input)

    def input_ranges(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(low, high) of ``state`` and ``input`` over the training data, for export checks."""
        return [(self.state_low.detach().cpu().numpy(), self.state_high.detach().cpu().numpy()),
                (self.input_low.detach().cpu().numpy(), self.input_high.detach().cpu().numpy())]

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


@dataclass
class ImitatorResult:
    """A trained imitator: the model (best test epoch), its checkpoint file, metrics and the
    per-epoch history (``epoch``, ``train_loss``, ``test_loss``, ``lr``, ``time_s``)."""

    model: Imitator
    path: Path
    metrics: dict
    history: list[dict] = field(default_factory=list)


def split_columns(pairs) -> tuple[int, int]:
    """(n_state, n_input) of the pairs' input columns (state mode: states then inputs; delay mode:
    control history then output history)."""
    n_in, n_out = pairs.x_train.shape[1], pairs.y_train.shape[1]
    if pairs.mode == "state":
        return n_out, n_in - n_out
    if pairs.mode != "delay":
        raise DatasetError(f"unknown pairs mode {pairs.mode!r}; expected 'state' or 'delay'")
    outputs = set(pairs.output_names)
    n_state = sum(1 for name in pairs.input_names if name.split("[")[0] in outputs)
    if not 0 < n_state < n_in or n_state % n_out:
        raise DatasetError(f"cannot tell the output history among the delay-mode columns "
                           f"{list(pairs.input_names)} (outputs {list(pairs.output_names)})")
    return n_state, n_in - n_state


def _columns(pairs, x: np.ndarray, n_state: int) -> tuple[np.ndarray, np.ndarray]:
    if pairs.mode == "state":
        return x[:, :n_state], x[:, n_state:]
    n_input = x.shape[1] - n_state
    return x[:, n_input:], x[:, :n_input]


def _untimed(history: list[dict]) -> list[dict]:
    """``history`` without its wall times, as checkpoints keep it (same seed, same bytes)."""
    return [{k: v for k, v in rec.items() if k != "time_s"} for rec in history]


def _save_atomic(obj: dict, path: Path) -> None:
    save_checkpoint(obj, path)


def _load(path: Path) -> dict:
    return read_checkpoint(path, FORMAT, "imitator")


def _build(ckpt: dict, key: str = "model", path: Path | str = "imitator checkpoint") -> Imitator:
    model = restore_network(path, "imitator", lambda: Imitator(
        Structure.from_dict(ckpt["structure"]), dtype=ckpt["dtype"]), ckpt.get(key, {}))
    model.info = {k: ckpt[k] for k in ("names", "meta", "metrics", "config", "seed", "scenario_hash",
                                       "versions") if k in ckpt}
    model.info["ts"] = ckpt.get("meta", {}).get("ts")
    return model


def load_imitator(path: str | Path) -> Imitator:
    """Rebuild the imitator a checkpoint describes (structure, normalization, weights); ``info``
    carries its names, ts, metrics and scenario hash. A folder means its ``imitator.pt``. Raises
    ``TrainingError`` naming the file when it is missing, unreadable or not an imitator's."""
    path = Path(path)
    if path.is_dir():
        path = path / FINAL_NAME
    model = _build(_load(path), path=path)
    model.eval()
    return model


def _lr_at(config, epoch: int) -> float:
    # cosine decay to 1 % of the rate over the epoch budget: a pure function of the epoch, so a
    # resumed run follows the same schedule
    return config.learning_rate * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * epoch / max(1, config.epochs))))


def _one_step_nrmse(model: Imitator, s, u, y, ranges: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        pred = model(s, u).cpu().numpy()
    return np.sqrt(((pred - y.cpu().numpy()) ** 2).mean(axis=0)) / ranges


def train_imitator(pairs, config, *, n_sat: int, n_lin: int, out_dir: str | Path, seed: int = 0,
                   meta: dict | None = None, progress: bool = True, resume: bool = True,
                   callback: Callable[[int, dict], None] | None = None,
                   residual: bool | None = None, init: str | Imitator = "structured",
                   threads: int = 1) -> ImitatorResult:
    """Train an imitator on ``pairs`` (cosim.recording.Pairs) with ``config`` (ImitatorConfig).

    Mini-batch Adam on the MSE of the normalized targets (the increment with ``config.residual``),
    cosine-decayed learning rate, until ``config.target_loss`` (test MSE, normalized) or
    ``config.epochs``; early stopping after ``config.patience`` epochs without a better test loss;
    then an optional full-batch L-BFGS polish. The structure is ``config.hidden`` or eq. 7 from
    ``n_sat``/``n_lin``. ``meta`` (names, units, ``ts``, ``scenario_hash``...) goes into the
    checkpoint. ``out_dir/imitator-checkpoint.pt`` is written after every epoch and a call with the
    same data, config and seed resumes from it; the result is ``out_dir/imitator.pt`` (a finished
    one is returned as is). ``callback(epoch, record)`` runs after each epoch's checkpoint.
    ``residual`` (default ``config.residual`` where the config has it, else True): predict the
    increment ``x[k+1] - x[k]``; with the paper's 4-neuron linear layer it is needed, since five
    inputs through four linear neurons cannot carry phi to phi[k+1] but its increment needs no phi.
    ``init``: ``"structured"`` starts from the exact construction of a least-squares fit (see
    ``cosim.training.initial_weights.build_structured_start``), ``"random"`` from PyTorch's default; an
    ``Imitator`` continues training a copy of it (fine-tuning): its structure, dtype and
    normalization are kept, not refitted to ``pairs`` (a controller trained through the model
    saw its inputs through that scaling), ``config.hidden``/``linear``/``residual``/``dtype`` are
    ignored, no dead ReLU is revived, and the start counts as epoch 0, so a training that finds
    nothing better on the test part hands back the start's weights; ``metrics["initial_test_loss"]``
    is the start's test loss. ``threads``: torch threads while training (restored after).

    One structure is trained: ``config.search`` (the structure search of
    ``cosim.training.fidelity.fit_imitator``, which calls this function per structure) must be off
    unless ``init`` is an ``Imitator``.
    """
    if config.search and not isinstance(init, Imitator):
        raise TrainingError("imitator.search is set: the structure search is "
                            "cosim.training.fidelity.fit_imitator (or search_structure)")
    with limit_threads(threads):
        return _train(pairs, config, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir, seed=seed,
                      meta=meta, progress=progress, resume=resume, callback=callback,
                      residual=residual, init=init)


def _train(pairs, config, *, n_sat, n_lin, out_dir, seed, meta, progress, resume, callback,
           residual, init) -> ImitatorResult:
    if len(pairs.x_train) == 0 or len(pairs.x_test) == 0:
        raise DatasetError("the pairs have an empty training or test part "
                           f"({len(pairs.x_train)} and {len(pairs.x_test)} pairs)")
    if pairs.mode != config.mode:
        raise TrainingError(f"the pairs are in {pairs.mode!r} mode but imitator.mode is {config.mode!r}")
    out_dir = Path(out_dir)
    # plain JSON types only: the checkpoint is read back with torch.load(weights_only=True)
    meta = json.loads(json.dumps(meta or {}, default=str))
    plan = _plan_training(pairs, config, init, residual, n_sat, n_lin, seed, meta)
    final_path, ckpt_path = out_dir / FINAL_NAME, out_dir / CHECKPOINT_NAME
    if resume and final_path.is_file():
        done = _load(final_path)
        if done.get("fingerprint") == plan.fingerprint:
            model = _build(done, path=final_path)
            model.eval()
            # reused, not trained: this call took no training time (the checkpoint keeps none)
            return ImitatorResult(model, final_path, {**done["metrics"], "train_time_s": 0.0},
                                  done["history"])
    model, data, structured = _start_model(pairs, config, plan, seed, meta)
    run = _AdamRun(model, config, plan, data, seed, structured)
    ckpt = read_training_state(ckpt_path, plan.fingerprint, "imitator", fmt=FORMAT) if resume else None
    if ckpt is not None:
        run.restore(ckpt)
    if run.phase == "adam":
        run.train(lambda extra: _checkpoint_record(plan, pairs, run, meta, extra), ckpt_path,
                  progress, callback)
    metrics = _polish_and_score(run, pairs, config)
    # The run time goes to the caller (and the stage manifest), not into the checkpoint: the same
    # data and seed must give the same bytes.
    saved = {k: v for k, v in metrics.items() if k != "train_time_s"}
    _save_atomic(_checkpoint_record(plan, pairs, run, meta, {
        "phase": "done", "stop_reason": run.stop_reason, "model": model.state_dict(),
        "epoch": len(run.history), "metrics": saved}), final_path)
    ckpt_path.unlink(missing_ok=True)
    return ImitatorResult(load_imitator(final_path), final_path, metrics, run.history)


@dataclass(frozen=True)
class _Plan:
    """What a training is: its structure, dtype, the given start (fine-tuning) or None, the
    columns of the pairs, and the fingerprint that makes two trainings the same one."""

    structure: Structure
    dtype_name: str
    given: Imitator | None
    init: str
    n_state: int
    n_input: int
    n_sat: int
    n_lin: int
    fingerprint: str
    data_hash: str


def _plan_training(pairs, config, init, residual, n_sat, n_lin, seed, meta) -> _Plan:
    n_state, n_input = split_columns(pairs)
    given = init if isinstance(init, Imitator) else None
    if given is not None:
        structure, dtype_name = given.structure, given.dtype_name
        if (structure.mode, structure.n_state, structure.n_input, structure.n_output) != \
                (pairs.mode, n_state, n_input, pairs.y_train.shape[1]):
            raise TrainingError(f"the initial imitator ({structure.mode} mode, {structure.n_state}"
                                f"+{structure.n_input} -> {structure.n_output}) does not fit the "
                                f"pairs ({pairs.mode} mode, {n_state}+{n_input} -> "
                                f"{pairs.y_train.shape[1]})")
        init_key = ["given", hash_state(given)]
    else:
        if init not in ("structured", "random"):
            raise TrainingError(f"init must be 'structured', 'random' or an Imitator, got {init!r}")
        structure = resolve_structure(config, n_state=n_state, n_input=n_input,
                                      n_output=pairs.y_train.shape[1], n_sat=n_sat, n_lin=n_lin,
                                      residual=config.residual if residual is None else residual)
        dtype_name, init_key = config.dtype, init
    # not this fit: imitator.free_run_* (training/free_run.py) and the order search's criterion,
    # which picks the order to train (training/output_feedback.py)
    data_hash = hash_pairs(pairs)
    keys = {k: v for k, v in dataclasses.asdict(config).items()
            if not k.startswith("free_run_") and k != "search_criterion"}
    fingerprint = hashlib.sha256(json.dumps(
        [FORMAT, structure.to_dict(), keys, int(seed), data_hash, init_key,
         meta.get("limiters")], sort_keys=True, default=str).encode()).hexdigest()
    return _Plan(structure, dtype_name, given, "given" if given is not None else init, n_state,
                 n_input, n_sat, n_lin, fingerprint, data_hash)


@dataclass
class _Data:
    """The pairs as tensors, precomputed once: physical ``s``, ``u``, ``y`` and the network's
    normalized input ``z`` (n, n_state + n_input) and target ``t`` (n, n_output), for the training
    and the test part (``*_te``); ``ranges`` (n_output,) of y, for the NRMSE."""

    s: torch.Tensor
    u: torch.Tensor
    y: torch.Tensor
    z: torch.Tensor
    t: torch.Tensor
    s_te: torch.Tensor
    u_te: torch.Tensor
    y_te: torch.Tensor
    z_te: torch.Tensor
    t_te: torch.Tensor
    ranges: np.ndarray


def _start_model(pairs, config, plan: _Plan, seed, meta) -> tuple[Imitator, _Data, bool]:
    """The model with its normalization and starting weights, the data in its units, and
    whether the structured start was built."""
    s_np, u_np = _columns(pairs, pairs.x_train, plan.n_state)
    s_te_np, u_te_np = _columns(pairs, pairs.x_test, plan.n_state)
    model = Imitator(plan.structure, dtype=plan.dtype_name)
    if plan.given is not None:
        model.load_state_dict(plan.given.state_dict())
    else:
        if plan.structure.skip:
            fit_skip(model, s_np, u_np, pairs.y_train, pairs.category_train == "none")
        fit_normalization(model, s_np, u_np, pairs.y_train)
    td = _DTYPES[plan.dtype_name]

    def tensors(s, u, y):
        s, u, y = (torch.as_tensor(np.ascontiguousarray(a), dtype=td) for a in (s, u, y))
        with torch.no_grad():
            base = model.base(s, u)
            return s, u, y, model.features(s, u), (y - base - model.output_shift) / model.output_scale

    s, u, y, z, t = tensors(s_np, u_np, pairs.y_train)
    s_te, u_te, y_te, z_te, t_te = tensors(s_te_np, u_te_np, pairs.y_test)
    if plan.given is None:
        draw_default_weights(model, seed, s, u)
    structured = False
    if plan.init == "structured":
        limited = find_limited_states(pairs.output_names, pairs.y_train, plan.n_sat, meta)
        structured = build_structured_start(model, s_np, u_np, pairs.y_train, limited,
                                            torch.Generator().manual_seed(int(seed) + 1))
    ranges = np.ptp(np.concatenate([pairs.y_train, pairs.y_test]), axis=0)
    data = _Data(s, u, y, z, t, s_te, u_te, y_te, z_te, t_te, np.where(ranges > 0, ranges, 1.0))
    return model, data, structured


def _make_adam(model: Imitator, lr: float) -> torch.optim.Adam:
    # one fused kernel for all parameters instead of a loop of small ones per tensor
    try:
        return torch.optim.Adam(model.parameters(), lr=lr, fused=True)
    except (RuntimeError, TypeError):  # a build or dtype without the fused CPU kernel
        return torch.optim.Adam(model.parameters(), lr=lr, foreach=True)


class _AdamRun:
    """The mini-batch Adam phase: state (epoch, best, patience count, phase), one epoch, the
    early stopping rule, and the checkpoints."""

    def __init__(self, model: Imitator, config, plan: _Plan, data: _Data, seed: int,
                 structured: bool):
        self.model, self.config, self.plan, self.data, self.seed = model, config, plan, data, int(seed)
        self.structured = structured
        self.opt = _make_adam(model, config.learning_rate)
        # the start counts as epoch 0: a structured start may already beat what Adam finds
        self.initial_loss = _mse(model, data.z_te, data.t_te)
        self.best_loss, self.best_epoch, self.since_best = self.initial_loss, 0, 0
        self.best_state = {k: v.clone() for k, v in model.state_dict().items()}
        self.epoch, self.history = 0, []
        self.phase, self.stop_reason, self.train_time = "adam", "epochs", 0.0
        self.resumed_from = None

    def restore(self, ckpt: dict) -> None:
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.best_state = ckpt["best_model"]
        self.epoch, self.history = ckpt["epoch"], list(ckpt["history"])
        self.best_loss, self.best_epoch = ckpt["best_test_loss"], ckpt["best_epoch"]
        self.since_best, self.phase = ckpt["since_best"], ckpt["phase"]
        self.stop_reason, self.train_time = ckpt["stop_reason"], ckpt["train_time_s"]
        self.resumed_from = self.epoch

    def snapshot(self) -> dict:
        return {"phase": self.phase, "stop_reason": self.stop_reason,
                "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "best_model": self.best_state, "epoch": self.epoch,
                "best_test_loss": self.best_loss, "best_epoch": self.best_epoch,
                "since_best": self.since_best, "train_time_s": self.train_time}

    def run_epoch(self) -> dict:
        """One epoch of mini-batch Adam (and, every ``REVIVE_EVERY`` epochs of the first
        ``REVIVE_UNTIL`` of the budget, the dead-ReLU revival); its history record."""
        cfg, d, model, epoch = self.config, self.data, self.model, self.epoch
        lr = _lr_at(cfg, epoch)
        for group in self.opt.param_groups:
            group["lr"] = lr
        n, batch = len(d.z), max(1, min(cfg.batch_size, len(d.z)))
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(self.seed * 1_000_003 + epoch))
        model.train()
        total = torch.zeros((), dtype=d.z.dtype)
        # net(z), opt.step() as their kernels, batches sliced from z[perm]: same bits, 2/3 the CPU
        net, steps = plain_forward(model.net) or model.net, AdamSteps(self.opt)
        z, t = d.z[perm], d.t[perm]
        for i in range(0, n, batch):
            steps.zero_grad()
            loss = ((net(z[i:i + batch]) - t[i:i + batch]) ** 2).mean()
            loss.backward()
            steps.step()
            total += loss.detach() * min(batch, n - i)
        train_loss = float(total) / n
        if not math.isfinite(train_loss):
            raise TrainingError(f"the training loss diverged at epoch {epoch} (lr {lr:g}); "
                                "lower imitator.learning_rate")
        revived = 0
        # a given model keeps its units: the controller trained through it relies on them
        if self.plan.given is None and epoch < cfg.epochs * REVIVE_UNTIL and epoch % REVIVE_EVERY == 0:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch + 7)
            revived = revive_dead_relus(model, self.opt, d.s, d.u, g, features=d.z)
        test_loss = _mse(model, d.z_te, d.t_te)
        self.epoch += 1
        return {"epoch": self.epoch, "train_loss": train_loss, "test_loss": test_loss, "lr": lr,
                "revived": revived}

    def judge(self, test_loss: float) -> None:
        """Keep the best epoch; end the phase at the target loss, after ``patience`` epochs
        without a better test loss, or at the epoch budget. The default patience of 40 is
        measured: in seven trainings of the main scenario (seeds 0-2, both searched structures)
        the longest stretches without a better test loss that still ended in one were 37, 35
        and 34 epochs (then 0.6-6.8 % lower), so a shorter patience stops before real gains."""
        cfg = self.config
        if test_loss < self.best_loss:
            self.best_loss, self.best_epoch, self.since_best = test_loss, self.epoch, 0
            self.best_state = {k: v.clone() for k, v in self.model.state_dict().items()}
        else:
            self.since_best += 1
        if cfg.target_loss > 0 and test_loss <= cfg.target_loss:
            self.phase, self.stop_reason = "polish", "target_loss"
        elif self.since_best > cfg.patience:
            self.phase, self.stop_reason = "polish", "early_stopping"
        elif self.epoch >= cfg.epochs:
            self.phase = "polish"

    def train(self, record: Callable[[dict], dict], ckpt_path: Path, progress: bool, callback) -> None:
        """Epochs until the phase ends; a checkpoint every ``CHECKPOINT_INTERVAL_S`` s and when
        an exception ends the training."""
        bar = None
        if progress:
            bar = progress_bar(total=self.config.epochs, initial=self.epoch, desc="imitator",
                               unit="epoch", leave=False, progress=True)
        t0, saved, last_save, base = time.perf_counter(), self.epoch, time.perf_counter(), self.train_time
        try:
            while self.phase == "adam" and self.epoch < self.config.epochs:
                rec = self.run_epoch()
                self.train_time = base + time.perf_counter() - t0
                rec["time_s"] = self.train_time
                self.history.append(rec)
                self.judge(rec["test_loss"])
                if self.phase == "adam" and time.perf_counter() - last_save > CHECKPOINT_INTERVAL_S:
                    _save_atomic(record(self.snapshot()), ckpt_path)
                    saved, last_save = self.epoch, time.perf_counter()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(train=f"{rec['train_loss']:.2e}", test=f"{rec['test_loss']:.2e}")
                if callback is not None:
                    callback(self.epoch, rec)
        except BaseException:
            if self.epoch > saved:
                _save_atomic(record(self.snapshot()), ckpt_path)
            raise
        finally:
            if bar is not None:
                bar.close()
        self.phase = "polish"


def _checkpoint_record(plan: _Plan, pairs, run: _AdamRun, meta: dict, extra: dict) -> dict:
    """A checkpoint or final file: what describes the training, and ``extra``."""
    n_state, n_input = plan.n_state, plan.n_input
    state_mode = pairs.mode == "state"
    return {"format": FORMAT, "fingerprint": plan.fingerprint, "structure": plan.structure.to_dict(),
            "dtype": plan.dtype_name, "config": dataclasses.asdict(run.config), "seed": run.seed,
            "n_sat": plan.n_sat, "n_lin": plan.n_lin, "data_hash": plan.data_hash,
            "scenario_hash": meta.get("scenario_hash", ""),
            "names": {"state": list(pairs.input_names[:n_state]) if state_mode
                      else list(pairs.input_names[n_input:]),
                      "input": list(pairs.input_names[n_state:]) if state_mode
                      else list(pairs.input_names[:n_input]),
                      "output": list(pairs.output_names)},
            "meta": meta, "versions": collect_versions(), "history": _untimed(run.history), **extra}


def _polish_and_score(run: _AdamRun, pairs, config) -> dict:
    """The best Adam epoch, polished by L-BFGS unless the target is met; its metrics."""
    model, d = run.model, run.data
    t1 = time.perf_counter()
    model.load_state_dict(run.best_state)
    adam_loss = _mse(model, d.z_te, d.t_te)
    lbfgs_rounds = 0
    if config.lbfgs and not (config.target_loss > 0 and adam_loss <= config.target_loss):
        _, lbfgs_rounds = _polish_lbfgs(model, d.z, d.t, d.z_te, d.t_te)
    if run.plan.structure.skip:
        model.pin_rest()
    train_time = run.train_time + time.perf_counter() - t1
    model.eval()
    nrmse = _one_step_nrmse(model, d.s_te, d.u_te, d.y_te, d.ranges)
    return {"train_loss": _mse(model, d.z, d.t), "test_loss": _mse(model, d.z_te, d.t_te),
            "adam_test_loss": adam_loss, "lbfgs_rounds": lbfgs_rounds,
            "test_one_step_nrmse": dict(zip(pairs.output_names, map(float, nrmse))),
            "epochs": len(run.history), "best_epoch": run.best_epoch,
            "stop_reason": run.stop_reason, "train_time_s": train_time,
            "parameters": model.parameter_count(), "structure": run.plan.structure.describe(),
            "resumed_from": run.resumed_from,
            "init": "given" if run.plan.given is not None else
            "structured" if run.structured else "random",
            "initial_test_loss": run.initial_loss, "n_train": int(len(d.z)),
            "n_test": int(len(d.z_te))}
