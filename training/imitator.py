"""Neural imitator of the plant (paper sections 3 and 5, items 2-3): model, training, checkpoints.

The model maps ``(state (batch, n_x), input (batch, n_u)) -> next_state (batch, n_x)`` in physical
units (docs/design.md); the input and output scaling fitted on the training pairs are buffers of the
model, so the module, its checkpoint and its ONNX graph carry them. With ``residual`` the network
predicts the normalized increment ``x[k+1] - x[k]``.

Training is deterministic for a given seed: the initial weights come from a generator seeded by
``seed`` and the mini-batch order of epoch e from one seeded by ``(seed, e)``, so a training resumed
from its checkpoint reproduces the uninterrupted one. Starting weights: training/initial_weights.py;
fidelity, plots and the structure search: training/fidelity.py (which imports this module, never
the other way round). The exact networks of paper Fig. 5 (``exact_first_order`` ...) are built
here from the weights of training/structure.py.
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
from cosim.training.checkpoint import (read_checkpoint, read_training_state, restore_network,
                                       save_checkpoint)
from cosim.training.initial_weights import (
    build_structured_start,
    draw_default_weights,
    find_limited_states,
    revive_dead_relus,
)
from cosim.training.structure import Structure, exact_weights, resolve_structure

__all__ = [
    "Imitator",
    "ImitatorResult",
    "train_imitator",
    "load_imitator",
    "split_columns",
    "limit_threads",
    "exact_network",
    "exact_first_order",
    "exact_second_order",
]

FORMAT = "cosim.imitator/1"
FINAL_NAME = "imitator.pt"
CHECKPOINT_NAME = "imitator-checkpoint.pt"
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
# dead ReLUs are revived during the first part of the epoch budget only, so that the end of the
# training settles on the structure it has
REVIVE_UNTIL = 0.7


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
        for name, n in (("state", s.n_state), ("input", s.n_input), ("output", s.n_output)):
            self.register_buffer(f"{name}_shift", torch.zeros(n, dtype=td))
            self.register_buffer(f"{name}_scale", torch.ones(n, dtype=td))
        # the training data range, for drawing export checks and judging extrapolation
        for name, n in (("state", s.n_state), ("input", s.n_input)):
            self.register_buffer(f"{name}_low", -torch.ones(n, dtype=td))
            self.register_buffer(f"{name}_high", torch.ones(n, dtype=td))
        layers: list[nn.Module] = []
        width = s.n_state + s.n_input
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

    def features(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        """The normalized network input (batch, n_state + n_input), in the pairs' column order."""
        zs = (state - self.state_shift) / self.state_scale
        zu = (input - self.input_shift) / self.input_scale
        return torch.cat([zs, zu], dim=-1) if self.structure.mode == "state" else torch.cat([zu, zs], dim=-1)

    def normalized(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        """The network's raw output (batch, n_output): the normalized target."""
        return self.net(self.features(state, input))

    def forward(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        out = self.normalized(state, input) * self.output_scale + self.output_shift
        if self.structure.residual:
            out = out + state[..., : self.structure.n_output]
        return out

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


def _scale(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    shift, scale = a.mean(axis=0), a.std(axis=0)
    # a constant column (a state that never moved) keeps unit scale instead of dividing by zero
    scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(shift)), scale, 1.0)
    return shift, scale


def _fit_normalization(model: Imitator, s: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
    target = y - s[:, : y.shape[1]] if model.structure.residual else y
    with torch.no_grad():
        for name, a in (("state", s), ("input", u), ("output", target)):
            shift, scale = _scale(a)
            getattr(model, f"{name}_shift").copy_(torch.as_tensor(shift))
            getattr(model, f"{name}_scale").copy_(torch.as_tensor(scale))
        for name, a in (("state", s), ("input", u)):
            getattr(model, f"{name}_low").copy_(torch.as_tensor(a.min(axis=0)))
            getattr(model, f"{name}_high").copy_(torch.as_tensor(a.max(axis=0)))


def _hash_data(pairs) -> str:
    h = hashlib.sha256()
    for a in (pairs.x_train, pairs.y_train, pairs.x_test, pairs.y_test):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(json.dumps([pairs.mode, list(pairs.input_names), list(pairs.output_names)]).encode())
    return h.hexdigest()


def _hash_state(model: nn.Module) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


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


def _mse(model: Imitator, s, u, t, chunk: int = 65536) -> float:
    with torch.no_grad():
        total = 0.0
        for i in range(0, len(s), chunk):
            total += float(((model.normalized(s[i:i + chunk], u[i:i + chunk]) - t[i:i + chunk]) ** 2).sum())
        return total / (len(s) * t.shape[1])


def _one_step_nrmse(model: Imitator, s, u, y, ranges: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        pred = model(s, u).cpu().numpy()
    return np.sqrt(((pred - y.cpu().numpy()) ** 2).mean(axis=0)) / ranges


def _polish_lbfgs(model: Imitator, s, u, t, s_te, u_te, t_te, rounds: int = 8,
                  max_iter: int = 40) -> tuple[float, int]:
    """Full-batch L-BFGS from the Adam result; keeps the best state on the test part.
    Returns (test loss, rounds that improved it)."""
    best = _mse(model, s_te, u_te, t_te)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=max_iter, history_size=50,
                            tolerance_grad=1e-14, tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((model.normalized(s, u) - t) ** 2).mean()
        loss.backward()
        return loss

    improved, worse = 0, 0
    for _ in range(rounds):
        loss = opt.step(closure)
        if not torch.isfinite(loss):
            break
        test = _mse(model, s_te, u_te, t_te)
        if test < best:
            best, improved, worse = test, improved + 1, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            worse += 1
            if worse >= 2:  # two rounds without a better test loss: it is fitting the training part
                break
    model.load_state_dict(best_state)
    return best, improved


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
        residual = structure.residual
        init_key = ["given", _hash_state(given)]
    else:
        if init not in ("structured", "random"):
            raise TrainingError(f"init must be 'structured', 'random' or an Imitator, got {init!r}")
        if residual is None:
            residual = config.residual
        structure = resolve_structure(config, n_state=n_state, n_input=n_input,
                                      n_output=pairs.y_train.shape[1], n_sat=n_sat, n_lin=n_lin,
                                      residual=residual)
        dtype_name, init_key = config.dtype, init
    td = _DTYPES[dtype_name]
    data_hash = _hash_data(pairs)
    config_dict = dataclasses.asdict(config)
    fingerprint = hashlib.sha256(json.dumps(  # what makes two trainings the same one
        [FORMAT, structure.to_dict(), config_dict, int(seed), data_hash, init_key,
         meta.get("limiters")], sort_keys=True, default=str).encode()).hexdigest()
    final_path, ckpt_path = out_dir / FINAL_NAME, out_dir / CHECKPOINT_NAME

    if resume and final_path.is_file():
        done = _load(final_path)
        if done.get("fingerprint") == fingerprint:
            model = _build(done, path=final_path)
            model.eval()
            # reused, not trained: this call took no training time (the checkpoint keeps none)
            return ImitatorResult(model, final_path, {**done["metrics"], "train_time_s": 0.0},
                                  done["history"])

    s_np, u_np = _columns(pairs, pairs.x_train, n_state)
    s_te_np, u_te_np = _columns(pairs, pairs.x_test, n_state)
    model = Imitator(structure, dtype=dtype_name)
    if given is not None:
        model.load_state_dict(given.state_dict())
    else:
        _fit_normalization(model, s_np, u_np, pairs.y_train)

    def tensors(s, u, y):
        s, u, y = (torch.as_tensor(np.ascontiguousarray(a), dtype=td) for a in (s, u, y))
        base = s[:, : y.shape[1]] if residual else 0.0
        return s, u, y, (y - base - model.output_shift) / model.output_scale

    s, u, y, t = tensors(s_np, u_np, pairs.y_train)
    s_te, u_te, y_te, t_te = tensors(s_te_np, u_te_np, pairs.y_test)
    structured = False
    if given is None:
        draw_default_weights(model, seed, s, u)
    if init == "structured":
        limited = find_limited_states(pairs.output_names, pairs.y_train, n_sat, meta)
        structured = build_structured_start(model, s_np, u_np, pairs.y_train, limited,
                                            torch.Generator().manual_seed(int(seed) + 1))
    all_y = np.concatenate([pairs.y_train, pairs.y_test])
    ranges = np.ptp(all_y, axis=0)
    ranges = np.where(ranges > 0, ranges, 1.0)

    opt = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    start_epoch, history = 0, []
    # the start counts as epoch 0: a structured start may already beat what Adam finds
    initial_loss = _mse(model, s_te, u_te, t_te)
    best_loss, best_epoch, since_best = initial_loss, 0, 0
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    phase, stop_reason, train_time = "adam", "epochs", 0.0
    resumed_from = None
    ckpt = read_training_state(ckpt_path, fingerprint, "imitator", fmt=FORMAT) if resume else None
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        best_state = ckpt["best_model"]
        start_epoch, history = ckpt["epoch"], list(ckpt["history"])
        best_loss, best_epoch, since_best = ckpt["best_test_loss"], ckpt["best_epoch"], ckpt["since_best"]
        phase, stop_reason, train_time = ckpt["phase"], ckpt["stop_reason"], ckpt["train_time_s"]
        resumed_from = start_epoch

    def record(extra: dict) -> dict:
        return {"format": FORMAT, "fingerprint": fingerprint, "structure": structure.to_dict(),
                "dtype": dtype_name, "config": config_dict, "seed": int(seed), "n_sat": n_sat,
                "n_lin": n_lin, "data_hash": data_hash, "scenario_hash": meta.get("scenario_hash", ""),
                "names": {"state": list(pairs.input_names[:n_state]) if pairs.mode == "state"
                          else list(pairs.input_names[n_input:]),
                          "input": list(pairs.input_names[n_state:]) if pairs.mode == "state"
                          else list(pairs.input_names[:n_input]),
                          "output": list(pairs.output_names)},
                "meta": meta, "versions": collect_versions(), "history": _untimed(history), **extra}

    n, batch = len(s), max(1, min(config.batch_size, len(s)))
    bar = None
    if progress and phase == "adam":
        bar = progress_bar(total=config.epochs, initial=start_epoch, desc="imitator", unit="epoch",
                           leave=False, progress=True)
    t0 = time.perf_counter()
    epoch = start_epoch
    while phase == "adam" and epoch < config.epochs:
        lr = _lr_at(config, epoch)
        for group in opt.param_groups:
            group["lr"] = lr
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch))
        model.train()
        total = 0.0
        for i in range(0, n, batch):
            idx = perm[i:i + batch]
            opt.zero_grad(set_to_none=True)
            loss = ((model.normalized(s[idx], u[idx]) - t[idx]) ** 2).mean()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        train_loss = total / n
        if not math.isfinite(train_loss):
            raise TrainingError(f"the training loss diverged at epoch {epoch} (lr {lr:g}); "
                                "lower imitator.learning_rate")
        revived = 0
        # a given model keeps its units: the controller trained through it relies on them
        if given is None and epoch < config.epochs * REVIVE_UNTIL:
            g = torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch + 7)
            revived = revive_dead_relus(model, opt, s, u, g)
        test_loss = _mse(model, s_te, u_te, t_te)
        epoch += 1
        elapsed = train_time + time.perf_counter() - t0
        rec = {"epoch": epoch, "train_loss": train_loss, "test_loss": test_loss, "lr": lr,
               "revived": revived, "time_s": elapsed}
        history.append(rec)
        if test_loss < best_loss:
            best_loss, best_epoch, since_best = test_loss, epoch, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            since_best += 1
        if config.target_loss > 0 and test_loss <= config.target_loss:
            phase, stop_reason = "polish", "target_loss"
        elif since_best > config.patience:
            phase, stop_reason = "polish", "early_stopping"
        elif epoch >= config.epochs:
            phase = "polish"
        _save_atomic(record({"phase": phase, "stop_reason": stop_reason, "model": model.state_dict(),
                             "optimizer": opt.state_dict(), "best_model": best_state, "epoch": epoch,
                             "best_test_loss": best_loss, "best_epoch": best_epoch,
                             "since_best": since_best, "train_time_s": elapsed}), ckpt_path)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.2e}", test=f"{test_loss:.2e}")
        if callback is not None:
            callback(epoch, rec)
    if bar is not None:
        bar.close()
    train_time += time.perf_counter() - t0

    t1 = time.perf_counter()
    model.load_state_dict(best_state)
    adam_loss = _mse(model, s_te, u_te, t_te)
    lbfgs_rounds = 0
    if config.lbfgs and not (config.target_loss > 0 and adam_loss <= config.target_loss):
        _, lbfgs_rounds = _polish_lbfgs(model, s, u, t, s_te, u_te, t_te)
    train_time += time.perf_counter() - t1
    model.eval()
    nrmse = _one_step_nrmse(model, s_te, u_te, y_te, ranges)
    metrics = {"train_loss": _mse(model, s, u, t), "test_loss": _mse(model, s_te, u_te, t_te),
               "adam_test_loss": adam_loss, "lbfgs_rounds": lbfgs_rounds,
               "test_one_step_nrmse": dict(zip(pairs.output_names, map(float, nrmse))),
               "epochs": len(history), "best_epoch": best_epoch, "stop_reason": stop_reason,
               "train_time_s": train_time, "parameters": model.parameter_count(),
               "structure": structure.describe(), "resumed_from": resumed_from,
               "init": "given" if given is not None else "structured" if structured else "random",
               "initial_test_loss": initial_loss,
               "n_train": int(len(s)), "n_test": int(len(s_te))}
    # The run time goes to the caller (and the stage manifest), not into the checkpoint: the same
    # data and seed must give the same bytes.
    saved = {k: v for k, v in metrics.items() if k != "train_time_s"}
    _save_atomic(record({"phase": "done", "stop_reason": stop_reason, "model": model.state_dict(),
                         "epoch": len(history), "metrics": saved}), final_path)
    ckpt_path.unlink(missing_ok=True)
    model = load_imitator(final_path)
    return ImitatorResult(model, final_path, metrics, history)


# Exact networks (paper Fig. 5): the weights of training/structure.py in an Imitator


def exact_network(a, b, lower, upper, *, dtype: str = "float64"):
    """An ``Imitator`` (identity normalization, no increment) that computes the limited difference
    equation of ``exact_weights`` in physical units: (batch, n_x), (batch, n_u) -> (batch, n_x)."""
    w = exact_weights(a, b, lower, upper)
    n_x, n_in = w.w2.shape[0], w.w1.shape[1]
    structure = Structure(mode="state", n_state=n_x, n_input=n_in - n_x, n_output=n_x,
                          hidden=(w.w1.shape[0],), linear=0, residual=False)
    model = Imitator(structure, dtype=dtype)
    layers = model.layers()
    with torch.no_grad():
        for layer, weight, bias in zip(layers, (w.w1, w.w2), (w.b1, w.b2)):
            layer.weight.copy_(torch.as_tensor(weight))
            layer.bias.copy_(torch.as_tensor(bias))
    return model


def exact_first_order(a1: float, b1: float, lower: float, upper: float, *, dtype: str = "float64"):
    """Exact imitator of ``y[k+1] = clip(-a1 y[k] + b1 u[k], lower, upper)``: 2 inputs, 4 ReLU, 1
    output. For the SaturationLink at sample period ts: ``a1 = -exp(-ts/T)``,
    ``b1 = k (1 - exp(-ts/T))`` (the limited ZOH solution is exactly this clip)."""
    return exact_network([[-a1]], [[b1]], [lower], [upper], dtype=dtype)


def exact_second_order(a1: float, a2: float, b1: float, b2: float, lower: float, upper: float, *,
                       dtype: str = "float64"):
    """Exact imitator of ``y[k+1] = clip(-a1 y[k] - a2 y[k-1] + b1 u[k] + b2 u[k-1], lower, upper)``
    (paper Fig. 5): 3 inputs, 6 ReLU, 2 outputs.

    State in observer canonical form: ``s1[k] = y[k]``, ``s2[k] = -a2 y[k-1] + b2 u[k-1]``; the
    network maps ``([s1, s2], u)`` to ``[s1, s2]`` at k+1, so ``s1`` carries the limited output.
    """
    return exact_network([[-a1, 1.0], [-a2, 0.0]], [[b1], [b2]], [lower, -math.inf],
                         [upper, math.inf], dtype=dtype)
