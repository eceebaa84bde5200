"""Neural imitator of the plant (paper sections 3 and 5, items 2-3): model, training, checkpoints,
structure search and fidelity.

The model maps ``(state (batch, n_x), input (batch, n_u)) -> next_state (batch, n_x)`` in physical
units (docs/design.md); the input and output scaling fitted on the training pairs are buffers of the
model, so the module, its checkpoint and its ONNX graph carry them. With ``residual`` the network
predicts the normalized increment ``x[k+1] - x[k]``.

Training is deterministic for a given seed: the initial weights come from a generator seeded by
``seed`` and the mini-batch order of epoch e from one seeded by ``(seed, e)``, so a training resumed
from its checkpoint reproduces the uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from cosim.errors import DatasetError, TrainingError
from training.structure import Structure, grow_structure, resolve_structure

__all__ = [
    "Imitator",
    "ImitatorResult",
    "SearchResult",
    "train_imitator",
    "load_imitator",
    "search_structure",
    "simulate_imitator",
    "evaluate_imitator",
    "plot_fidelity",
]

FORMAT = "cosim.imitator/1"
FINAL_NAME = "imitator.pt"
CHECKPOINT_NAME = "imitator-checkpoint.pt"
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
# dead ReLUs are revived during the first part of the epoch budget only, so that the end of the
# training settles on the structure it has
REVIVE_UNTIL = 0.7


@contextlib.contextmanager
def _threads(n: int):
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

    def normalized(self, state: torch.Tensor, input: torch.Tensor) -> torch.Tensor:
        """The network's raw output (batch, n_output): the normalized target."""
        zs = (state - self.state_shift) / self.state_scale
        zu = (input - self.input_shift) / self.input_scale
        z = torch.cat([zs, zu], dim=-1) if self.structure.mode == "state" else torch.cat([zu, zs], dim=-1)
        return self.net(z)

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


@dataclass
class SearchResult:
    """Structure search: one row per structure tried, the chosen result, whether it met the target."""

    table: list[dict]
    result: ImitatorResult
    met: bool
    criterion: str


def _split_columns(pairs) -> tuple[int, int]:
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


def _features(model: Imitator, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    zs = (s - model.state_shift) / model.state_scale
    zu = (u - model.input_shift) / model.input_scale
    return torch.cat([zs, zu], dim=-1) if model.structure.mode == "state" else torch.cat([zu, zs], dim=-1)


def _aim_kinks(layer: nn.Linear, h: torch.Tensor, rows: torch.Tensor, g: torch.Generator) -> None:
    """Put the kink of each ReLU in ``rows`` through a random point of its input ``h``."""
    pick = torch.randint(len(h), (len(rows),), generator=g)
    layer.bias[rows] = -(layer.weight[rows] * h[pick]).sum(dim=1)


def _init_weights(model: Imitator, seed: int, s: torch.Tensor, u: torch.Tensor) -> None:
    """PyTorch's default Linear init, drawn from a generator of our own so the seed alone decides,
    except that each ReLU's kink is put through a random training point: with a dozen neurons a
    kink outside the data is a neuron lost, and the limiter's corner is where the kinks must go."""
    g = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        h = _features(model, s, u)
        modules = list(model.net)
        for i, layer in enumerate(modules):
            if isinstance(layer, nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=g, dtype=torch.float64)
                                   .mul(2 * bound).sub(bound))
                if layer.bias is not None:
                    layer.bias.copy_(torch.rand(layer.bias.shape, generator=g, dtype=torch.float64)
                                     .mul(2 * bound).sub(bound))
                    if i + 1 < len(modules) and isinstance(modules[i + 1], nn.ReLU):
                        _aim_kinks(layer, h, torch.arange(layer.out_features), g)
            h = layer(h)


def _limited_states(names: Sequence[str], y: np.ndarray, n_sat: int, meta: dict) -> dict[int, tuple[float, float]]:
    """{output index: (lower, upper)} of the limited states: from ``meta["limiters"]`` (the
    recording's list of {variable, lower, upper}) when it names them, else the ``n_sat`` outputs
    that sit longest on their extreme values (a limited state rests on its bound)."""
    found = {}
    for lim in meta.get("limiters", []) or []:
        if isinstance(lim, dict) and lim.get("variable") in names:
            found[list(names).index(lim["variable"])] = (float(lim["lower"]), float(lim["upper"]))
    if found or n_sat == 0:
        return found
    lo, hi = y.min(axis=0), y.max(axis=0)
    tol = 1e-9 * np.maximum(hi - lo, 1e-300)
    resting = ((y <= lo + tol) | (y >= hi - tol)).mean(axis=0)
    order = [j for j in np.argsort(-resting, kind="stable") if resting[j] > 0.01][:n_sat]
    return {int(j): (float(lo[j]), float(hi[j])) for j in order}


def _structured_init(model: Imitator, s: np.ndarray, u: np.ndarray, y: np.ndarray,
                     limited: dict[int, tuple[float, float]], g: torch.Generator) -> bool:
    """Start from the exact construction (training/structure.py) of the linear law fitted by
    least squares to the pairs off the limits, with the limits at their bounds: 2 ReLUs per free
    state, 4 per limited one (eq. 7), the rest of the neurons aimed at the data with zero output
    weight, a linear layer spanning the directions the ReLUs need, further layers passing through.
    For a limited linear plant this is already the answer; otherwise a start in the right basin.
    Returns False (nothing changed) where the structure has fewer neurons than eq. 7 needs."""
    st = model.structure
    if st.mode != "state" or min(st.hidden) < 2 * st.n_output + 2 * len(limited):
        return False
    with torch.no_grad():
        f = _features(model, torch.as_tensor(s, dtype=model.state_shift.dtype),
                      torch.as_tensor(u, dtype=model.state_shift.dtype)).double().numpy()
    s_shift, s_scale = model.state_shift.double().numpy(), model.state_scale.double().numpy()
    o_shift, o_scale = model.output_shift.double().numpy(), model.output_scale.double().numpy()
    inside = np.ones(len(y), dtype=bool)
    for j, (lo, hi) in limited.items():
        margin = 1e-6 * (hi - lo)
        inside &= (y[:, j] > lo + margin) & (y[:, j] < hi - margin)
        inside &= (s[:, j] > lo + margin) & (s[:, j] < hi - margin)
    if inside.sum() <= f.shape[1] + 1:
        inside[:] = True
    design = np.hstack([f[inside], np.ones((inside.sum(), 1))])
    coef, *_ = np.linalg.lstsq(design, y[inside], rcond=None)
    neurons = []  # (q (n_f,), r, output index, output weight): relu(q.f + r) * weight
    for j in range(st.n_output):
        alpha, beta = coef[:-1, j].copy(), coef[-1, j]
        lin_q, lin_r = alpha.copy(), beta - o_shift[j]
        if st.residual:  # the increment: Z_j - x_j with x_j = s_shift + s_scale f_j
            lin_q[j] -= s_scale[j]
            lin_r -= s_shift[j]
        lin_q, lin_r = lin_q / o_scale[j], lin_r / o_scale[j]
        neurons += [(lin_q, lin_r, j, 1.0), (-lin_q, -lin_r, j, -1.0)]
        if j in limited:
            lo, hi = limited[j]
            c = s_scale[j]
            neurons += [(alpha / c, (beta - hi) / c, j, -c / o_scale[j]),
                        (-alpha / c, (lo - beta) / c, j, c / o_scale[j])]
    q = np.array([n[0] for n in neurons])
    r = np.array([n[1] for n in neurons])
    k_used = len(neurons)
    layers = model.layers()
    with torch.no_grad():
        h = torch.as_tensor(f)
        first = 0
        if st.linear:
            # the leading right singular vectors of the ReLU directions: with as many linear
            # neurons as those directions' rank, the projection loses nothing
            _, _, vt = np.linalg.svd(q, full_matrices=True)
            m = min(st.linear, vt.shape[0])
            basis = np.vstack([vt[:m], np.zeros((st.linear - m, vt.shape[1]))])
            if st.linear > m:
                extra = torch.rand((st.linear - m, vt.shape[1]), generator=g, dtype=torch.float64)
                basis[m:] = (extra.numpy() * 2 - 1) / math.sqrt(vt.shape[1])
            layers[0].weight.copy_(torch.as_tensor(basis))
            q = np.hstack([q @ vt[:m].T, np.zeros((len(q), st.linear - m))])
            h = h @ torch.as_tensor(basis).T
            first = 1
        for li, width in enumerate(st.hidden):
            layer = layers[first + li]
            w = (torch.rand((width, layer.in_features), generator=g, dtype=torch.float64) * 2 - 1) \
                / math.sqrt(layer.in_features)
            b = torch.zeros(width, dtype=torch.float64)
            if li == 0:
                w[:k_used] = torch.as_tensor(q)
                b[:k_used] = torch.as_tensor(r)
            else:
                # the eq. 7 neurons pass through (they are >= 0); only the extra ones read the rest
                w[:k_used] = 0.0
                w[:k_used, :k_used] = torch.eye(k_used, dtype=torch.float64)
            layer.weight.copy_(w)
            layer.bias.copy_(b)
            if width > k_used:
                _aim_kinks(layer, h.to(layer.weight.dtype), torch.arange(k_used, width), g)
            h = torch.relu(layer(h.to(layer.weight.dtype))).double()
        out = layers[-1]
        w_out = torch.zeros_like(out.weight, dtype=torch.float64)
        for k, (_, _, j, v) in enumerate(neurons):
            w_out[j, k] = v
        out.weight.copy_(w_out)
        out.bias.zero_()
    return True


def _revive_dead(model: Imitator, opt: torch.optim.Adam, s: torch.Tensor, u: torch.Tensor,
                 g: torch.Generator) -> int:
    """Re-aim the ReLUs that are off on every training pair (Adam kills a few of a small layer,
    and a dead one never comes back, leaving the structure below eq. 7): fresh input weights, the
    kink through a data point, zero output weights, so the network's function does not change and
    the neuron learns again. Their Adam moments are cleared. Returns how many were revived."""
    revived = 0
    with torch.no_grad():
        h = _features(model, s, u)
        modules = list(model.net)
        i = 0
        while i < len(modules):
            layer = modules[i]
            if not (isinstance(layer, nn.Linear) and i + 1 < len(modules)
                    and isinstance(modules[i + 1], nn.ReLU)):
                h = layer(h)
                i += 1
                continue
            dead = torch.nonzero((layer(h) > 0).sum(dim=0) == 0).flatten()
            if len(dead):
                nxt = next(m for m in modules[i + 1:] if isinstance(m, nn.Linear))
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight[dead] = (torch.rand((len(dead), layer.in_features), generator=g,
                                                 dtype=torch.float64) * 2 * bound - bound).to(layer.weight.dtype)
                _aim_kinks(layer, h, dead, g)
                nxt.weight[:, dead] = 0.0
                for p, index in ((layer.weight, (dead,)), (layer.bias, (dead,)),
                                 (nxt.weight, (slice(None), dead))):
                    state = opt.state.get(p, {})
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in state:
                            state[key][index] = 0.0
                revived += len(dead)
            h = torch.relu(layer(h))
            i += 2
    return revived


def _versions() -> dict:
    import cosim

    return {"python": platform.python_version(), "torch": str(torch.__version__),
            "numpy": str(np.__version__), "cosim": str(cosim.__version__)}


def _hash_data(pairs) -> str:
    h = hashlib.sha256()
    for a in (pairs.x_train, pairs.y_train, pairs.x_test, pairs.y_test):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(json.dumps([pairs.mode, list(pairs.input_names), list(pairs.output_names)]).encode())
    return h.hexdigest()


def _save_atomic(obj: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load(path: Path) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise TrainingError(f"cannot read imitator checkpoint {path}: {err}") from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise TrainingError(f"{path} is not an imitator checkpoint (format {FORMAT!r})")
    return ckpt


def _build(ckpt: dict, key: str = "model") -> Imitator:
    model = Imitator(Structure.from_dict(ckpt["structure"]), dtype=ckpt["dtype"])
    model.load_state_dict(ckpt[key])
    model.info = {k: ckpt[k] for k in ("names", "meta", "metrics", "config", "seed", "scenario_hash",
                                       "versions") if k in ckpt}
    model.info["ts"] = ckpt.get("meta", {}).get("ts")
    return model


def load_imitator(path: str | Path) -> Imitator:
    """Rebuild the imitator a checkpoint describes (structure, normalization, weights); ``info``
    carries its names, ts, metrics and scenario hash. Raises ``TrainingError`` on a bad file."""
    path = Path(path)
    if path.is_dir():
        path = path / FINAL_NAME
    if not path.is_file():
        raise TrainingError(f"imitator checkpoint not found: {path}")
    model = _build(_load(path))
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


def _polish_lbfgs(model: Imitator, s, u, t, s_te, u_te, t_te, rounds: int = 8, max_iter: int = 40) -> tuple[float, int]:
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
                   residual: bool | None = None, init: str = "structured",
                   threads: int = 1, recording=None) -> ImitatorResult:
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
    ``_structured_init``), ``"random"`` from PyTorch's default. ``threads``: torch threads while
    training (restored after).

    With ``config.search`` the structure is searched instead (``search_structure``, target
    ``config.search_target`` where the config has it, else 0.01, judged on the free run of
    ``recording``'s held-out runs when it is given); the chosen network is copied to
    ``out_dir/imitator.pt`` with the search table in ``metrics["search"]``.
    """
    if getattr(config, "search", False):
        found = search_structure(pairs, config, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir,
                                 target=float(getattr(config, "search_target", 0.01)),
                                 recording=recording, seed=seed, meta=meta, progress=progress)
        ckpt = _load(found.result.path)
        ckpt["metrics"] = {**ckpt["metrics"], "search": found.table, "search_met": found.met,
                           "search_criterion": found.criterion}
        final = Path(out_dir) / FINAL_NAME
        _save_atomic(ckpt, final)
        return ImitatorResult(load_imitator(final), final, ckpt["metrics"], found.result.history)
    with _threads(threads):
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
    n_state, n_input = _split_columns(pairs)
    if residual is None:
        residual = bool(getattr(config, "residual", True))
    structure = resolve_structure(config, n_state=n_state, n_input=n_input,
                                  n_output=pairs.y_train.shape[1], n_sat=n_sat, n_lin=n_lin,
                                  residual=residual)
    td = _DTYPES[config.dtype]
    data_hash = _hash_data(pairs)
    config_dict = dataclasses.asdict(config)
    fingerprint = hashlib.sha256(json.dumps(  # what makes two trainings the same one
        [FORMAT, structure.to_dict(), config_dict, int(seed), data_hash, init,
         meta.get("limiters")], sort_keys=True, default=str).encode()).hexdigest()
    final_path, ckpt_path = out_dir / FINAL_NAME, out_dir / CHECKPOINT_NAME

    if resume and final_path.is_file():
        done = _load(final_path)
        if done.get("fingerprint") == fingerprint:
            model = _build(done)
            model.eval()
            return ImitatorResult(model, final_path, done["metrics"], done["history"])

    s_np, u_np = _columns(pairs, pairs.x_train, n_state)
    s_te_np, u_te_np = _columns(pairs, pairs.x_test, n_state)
    model = Imitator(structure, dtype=config.dtype)
    _fit_normalization(model, s_np, u_np, pairs.y_train)

    def tensors(s, u, y):
        s, u, y = (torch.as_tensor(np.ascontiguousarray(a), dtype=td) for a in (s, u, y))
        base = s[:, : y.shape[1]] if residual else 0.0
        return s, u, y, (y - base - model.output_shift) / model.output_scale

    s, u, y, t = tensors(s_np, u_np, pairs.y_train)
    s_te, u_te, y_te, t_te = tensors(s_te_np, u_te_np, pairs.y_test)
    _init_weights(model, seed, s, u)
    structured = False
    if init == "structured":
        limited = _limited_states(pairs.output_names, pairs.y_train, n_sat, meta)
        structured = _structured_init(model, s_np, u_np, pairs.y_train, limited,
                                      torch.Generator().manual_seed(int(seed) + 1))
    elif init != "random":
        raise TrainingError(f"init must be 'structured' or 'random', got {init!r}")
    all_y = np.concatenate([pairs.y_train, pairs.y_test])
    ranges = np.ptp(all_y, axis=0)
    ranges = np.where(ranges > 0, ranges, 1.0)

    opt = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    start_epoch, history = 0, []
    # the start counts as epoch 0: a structured start may already beat what Adam finds
    best_loss, best_epoch, since_best = _mse(model, s_te, u_te, t_te), 0, 0
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    phase, stop_reason, train_time = "adam", "epochs", 0.0
    resumed_from = None
    if resume and ckpt_path.is_file():
        ckpt = _load(ckpt_path)
        if ckpt.get("fingerprint") == fingerprint:
            model.load_state_dict(ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
            best_state = ckpt["best_model"]
            start_epoch, history = ckpt["epoch"], list(ckpt["history"])
            best_loss, best_epoch, since_best = ckpt["best_test_loss"], ckpt["best_epoch"], ckpt["since_best"]
            phase, stop_reason, train_time = ckpt["phase"], ckpt["stop_reason"], ckpt["train_time_s"]
            resumed_from = start_epoch

    def record(extra: dict) -> dict:
        return {"format": FORMAT, "fingerprint": fingerprint, "structure": structure.to_dict(),
                "dtype": config.dtype, "config": config_dict, "seed": int(seed), "n_sat": n_sat,
                "n_lin": n_lin, "data_hash": data_hash, "scenario_hash": meta.get("scenario_hash", ""),
                "names": {"state": list(pairs.input_names[:n_state]) if pairs.mode == "state"
                          else list(pairs.input_names[n_input:]),
                          "input": list(pairs.input_names[n_state:]) if pairs.mode == "state"
                          else list(pairs.input_names[:n_input]),
                          "output": list(pairs.output_names)},
                "meta": meta, "versions": _versions(), "history": history, **extra}

    n, batch = len(s), max(1, min(config.batch_size, len(s)))
    bar = None
    if progress and phase == "adam":
        from tqdm.auto import tqdm

        bar = tqdm(total=config.epochs, initial=start_epoch, desc="imitator", unit="epoch", leave=False)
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
        revived = 0
        if epoch < config.epochs * REVIVE_UNTIL:
            revived = _revive_dead(model, opt, s, u, torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch + 7))
        if not math.isfinite(train_loss):
            raise TrainingError(f"the training loss diverged at epoch {epoch} (lr {lr:g}); "
                                "lower imitator.learning_rate")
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
               "init": "structured" if structured else "random",
               "n_train": int(len(s)), "n_test": int(len(s_te))}
    _save_atomic(record({"phase": "done", "stop_reason": stop_reason, "model": model.state_dict(),
                         "epoch": len(history), "metrics": metrics}), final_path)
    ckpt_path.unlink(missing_ok=True)
    model = load_imitator(final_path)
    return ImitatorResult(model, final_path, metrics, history)


def simulate_imitator(model: Imitator, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Free run of a state-mode imitator fed only its own predictions.

    ``x0`` (R, n_x) initial states, ``u`` (R, N, n_u) controls -> (R, N+1, n_x) states, numpy.
    """
    if model.structure.mode != "state":
        raise TrainingError("simulate_imitator needs a state-mode imitator")
    td = next(model.parameters()).dtype
    with torch.no_grad():
        x = torch.as_tensor(np.asarray(x0), dtype=td)
        U = torch.as_tensor(np.asarray(u), dtype=td)
        out = [x]
        for k in range(U.shape[1]):
            x = model(x, U[:, k])
            out.append(x)
        return torch.stack(out, dim=1).cpu().numpy()


def _delay_runs(model: Imitator, runs: Sequence) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """One-step and free-run predictions of a delay-mode imitator over each run's y, from k = n-1."""
    s = model.structure
    n_y = s.n_output
    n = s.n_state // n_y
    td = next(model.parameters()).dtype
    one, free = [], []
    with torch.no_grad():
        for run in runs:
            y, u = np.asarray(run.y)[:, :n_y], np.asarray(run.u)
            N = len(u)

            def hist(a, k):
                return np.concatenate([a[k - j] for j in range(n)])

            ks = range(n - 1, N)
            ys = torch.as_tensor(np.array([hist(y, k) for k in ks]), dtype=td)
            us = torch.as_tensor(np.array([hist(u, k) for k in ks]), dtype=td)
            one.append(np.vstack([y[: n], model(ys, us).cpu().numpy()]))
            pred = list(y[:n])
            for k in ks:
                yh = torch.as_tensor(np.concatenate([pred[k - j] for j in range(n)])[None], dtype=td)
                pred.append(model(yh, us[k - n + 1: k - n + 2])[0].cpu().numpy())
            free.append(np.array(pred))
    return one, free, n - 1


def evaluate_imitator(model: Imitator, recording, runs: Sequence[int] | None = None, *,
                      horizon: float | None = None) -> dict:
    """One-step and free-run normalized RMS error per state, per run category.

    ``recording`` is a cosim.recording.Recording, ``runs`` the run indices to judge (default all;
    pass ``pairs.test_runs`` for held-out runs). Free run: from each run's recorded initial state,
    fed the recorded inputs and only its own predictions, over ``horizon`` s (default the whole run).
    NRMSE = RMS error / range of that variable over the whole recording (max - min).
    Returns ``{"ranges", "categories": {cat: {"runs", "one_step": {name: e}, "free_run": {...}}},
    "worst_one_step", "worst_free_run", "worst_free_run_limiters"}`` (limiters: categories other
    than ``none``).
    """
    runs = list(range(len(recording.runs)) if runs is None else runs)
    if not runs:
        raise DatasetError("no runs to evaluate the imitator on")
    with _threads(1):
        return _evaluate(model, recording, runs, horizon)


def _evaluate(model: Imitator, recording, runs: list[int], horizon: float | None) -> dict:
    delay = model.structure.mode == "delay"
    names = tuple(recording.output_names[: model.structure.n_output]) if delay else tuple(recording.state_names)
    field_of = (lambda r: np.asarray(r.y)[:, : model.structure.n_output]) if delay else (lambda r: np.asarray(r.x))
    every = np.concatenate([field_of(r) for r in recording.runs])
    ranges = np.ptp(every, axis=0)
    ranges = np.where(ranges > 0, ranges, 1.0)
    selected = [recording.runs[i] for i in runs]
    steps = None if horizon is None else max(1, int(round(horizon / recording.ts)))
    if steps is not None:
        selected = [dataclasses.replace(r, t=r.t[: steps + 1], x=r.x[: steps + 1], y=r.y[: steps + 1],
                                        u=r.u[:steps], active=r.active[: steps + 1]) for r in selected]
    if delay:
        one, free, k0 = _delay_runs(model, selected)
    else:
        k0 = 0
        one, free = [], []
        td = next(model.parameters()).dtype
        with torch.no_grad():
            for r in selected:
                x = torch.as_tensor(np.asarray(r.x[:-1]), dtype=td)
                uu = torch.as_tensor(np.asarray(r.u), dtype=td)
                one.append(np.vstack([r.x[:1], model(x, uu).cpu().numpy()]))
        by_len: dict[int, list[int]] = {}
        for j, r in enumerate(selected):
            by_len.setdefault(len(r.u), []).append(j)
        free = [None] * len(selected)
        for idx in by_len.values():
            x0 = np.stack([selected[j].x[0] for j in idx])
            U = np.stack([selected[j].u for j in idx])
            for j, xs in zip(idx, simulate_imitator(model, x0, U)):
                free[j] = xs
    cats: dict[str, dict] = {}
    for j, r in enumerate(selected):
        ref = field_of(r)[k0 + 1:]
        c = cats.setdefault(r.category, {"runs": 0, "se1": 0.0, "sef": 0.0, "n": 0})
        c["runs"] += 1
        c["se1"] = c["se1"] + ((one[j][k0 + 1:] - ref) ** 2).sum(axis=0)
        c["sef"] = c["sef"] + ((free[j][k0 + 1:] - ref) ** 2).sum(axis=0)
        c["n"] += len(ref)
    out_cats = {}
    for cat, c in sorted(cats.items()):
        e1 = np.sqrt(c["se1"] / c["n"]) / ranges
        ef = np.sqrt(c["sef"] / c["n"]) / ranges
        out_cats[cat] = {"runs": c["runs"], "one_step": dict(zip(names, map(float, e1))),
                         "free_run": dict(zip(names, map(float, ef)))}
    worst = lambda key, keep: max((max(v[key].values()) for k, v in out_cats.items() if keep(k)), default=0.0)
    return {"ranges": dict(zip(names, map(float, ranges))), "categories": out_cats,
            "worst_one_step": worst("one_step", lambda k: True),
            "worst_free_run": worst("free_run", lambda k: True),
            "worst_free_run_limiters": worst("free_run", lambda k: k != "none"),
            "horizon_s": (steps if steps is not None else max(len(r.u) for r in selected)) * recording.ts}


def search_structure(pairs, config, *, n_sat: int, n_lin: int, out_dir: str | Path, target: float,
                     recording=None, seed: int = 0, meta: dict | None = None, steps: int | None = None,
                     progress: bool = True) -> SearchResult:
    """Step-by-step growth of the hidden part (paper section 3) until the requirement is met.

    Starts at ``config.hidden`` or eq. 7 and grows as ``grow_structure`` (width doubled, then a
    layer added), ``steps`` (default ``config.search_steps``) times at most. The requirement: with a
    ``recording``, the worst free-run NRMSE over states and categories on ``pairs.test_runs`` is
    <= ``target``; without one, the worst one-step NRMSE on the test pairs. Each structure trains
    into ``out_dir/search-<i>``. Returns the table (structure vs test error) and the first result
    meeting the target, or the best one with ``met`` False.
    """
    out_dir = Path(out_dir)
    steps = config.search_steps if steps is None else steps
    n_state, n_input = _split_columns(pairs)
    base = resolve_structure(config, n_state=n_state, n_input=n_input,
                             n_output=pairs.y_train.shape[1], n_sat=n_sat, n_lin=n_lin).hidden
    criterion = "worst free-run NRMSE on held-out runs" if recording is not None \
        else "worst one-step NRMSE on the test pairs"
    table, best = [], None
    for step in range(steps + 1):
        cfg = dataclasses.replace(config, hidden=grow_structure(base, step), search=False)
        res = train_imitator(pairs, cfg, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir / f"search-{step}",
                             seed=seed, meta=meta, progress=progress)
        row = {"step": step, "structure": res.metrics["structure"], "hidden": list(cfg.hidden),
               "parameters": res.metrics["parameters"], "test_loss": res.metrics["test_loss"],
               "one_step_nrmse_max": max(res.metrics["test_one_step_nrmse"].values()),
               "epochs": res.metrics["epochs"], "train_time_s": res.metrics["train_time_s"]}
        if recording is not None:
            ev = evaluate_imitator(res.model, recording, pairs.test_runs)
            row["free_run_nrmse_max"] = ev["worst_free_run"]
            row["free_run_nrmse_limiters"] = ev["worst_free_run_limiters"]
            error = ev["worst_free_run"]
        else:
            error = row["one_step_nrmse_max"]
        row["error"] = error
        row["meets"] = bool(error <= target)
        table.append(row)
        if best is None or error < best[0]:
            best = (error, res)
        if row["meets"]:
            return SearchResult(table, res, True, criterion)
    return SearchResult(table, best[1], False, criterion)


def _pick_runs(recording, runs: Sequence[int]) -> list[tuple[str, int]]:
    """A run in the linear zone and the run with the most limiter activity among ``runs``."""
    chosen = []
    linear = [i for i in runs if recording.runs[i].category == "none"]
    if linear:
        chosen.append(("linear zone", linear[0]))
    limited = [i for i in runs if recording.runs[i].category != "none"]
    if limited:
        i = max(limited, key=lambda i: (np.asarray(recording.runs[i].active).any(axis=1).mean(), -i))
        chosen.append(("at the limiters", i))
    return chosen


def plot_fidelity(model: Imitator, recording, runs: Sequence[int], out_dir: str | Path) -> list[Path]:
    """Paper Figs. 6-7 style: FMU (solid grey) vs imitator free run (dashed) for one run in the
    linear zone and one at the limiters among ``runs``; one PNG per run, every state stacked.
    Returns the files written (``fidelity-linear.png``, ``fidelity-limiters.png``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if model.structure.mode != "state":
        raise TrainingError("plot_fidelity draws state-mode imitators")
    written = []
    for label, i in _pick_runs(recording, list(runs)):
        run = recording.runs[i]
        pred = simulate_imitator(model, np.asarray(run.x[:1]), np.asarray(run.u)[None])[0]
        n_x = run.x.shape[1]
        fig = Figure(figsize=(7.0, 1.8 * (n_x + 1)), constrained_layout=True)
        FigureCanvasAgg(fig)
        axes = fig.subplots(n_x + 1, 1, sharex=True, squeeze=False)[:, 0]
        for j, ax in enumerate(axes[:n_x]):
            ax.plot(run.t, run.x[:, j], color="0.6", lw=2.2, label="FMU")
            ax.plot(run.t, pred[:, j], "k--", lw=1.0, label="imitator")
            ax.set_ylabel(recording.state_names[j])
        axes[0].legend(loc="best", fontsize=8)
        axes[n_x].step(run.t[:-1], np.asarray(run.u), where="post", color="C0", lw=1.0)
        axes[n_x].set_ylabel(", ".join(recording.input_names))
        axes[n_x].set_xlabel("t (s)")
        fig.suptitle(f"{label}: run {i} ({run.category}), free run from x[0]")
        path = out_dir / ("fidelity-linear.png" if label == "linear zone" else "fidelity-limiters.png")
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".png", dir=out_dir)
        os.close(fd)
        try:
            fig.savefig(tmp, dpi=110)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        written.append(path)
    return written
