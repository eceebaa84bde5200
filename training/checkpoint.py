"""Checkpoints of both networks, imitator and controller: one writer, one reader.

A checkpoint is a dict of tensors and plain JSON-like values saved with ``torch.save`` (written
atomically) and read with ``torch.load(weights_only=True)``, so reading one never runs code. Two
kinds exist per network: the final network (``format`` names the network kind, e.g.
``"cosim.imitator/1"``) and the training state written after every epoch, which a training with
the same inputs resumes (its ``fingerprint`` names those inputs).

Every failure to read names the file: a missing, unreadable (truncated, not a checkpoint) or
foreign file (another format, weights that do not fit the network described) is a
``TrainingError``. Only a training state of *another* training (another fingerprint) is passed
over: that training starts afresh and overwrites it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import sys
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
import torch

from cosim.artifacts import write_atomic
from cosim.errors import TrainingError

__all__ = ["save_checkpoint", "read_checkpoint", "read_training_state", "restore_network",
           "load_controller_network", "hash_pairs", "hash_state", "controller_fingerprint"]

T = TypeVar("T")


def _interned(obj):
    """``obj`` with every string interned, dicts, lists and tuples rebuilt (an ordered dict keeps
    its type and torch's ``_metadata``). Pickle writes a string once per object, then refers to
    it: equal strings that are one object in one process and two in another (a worker's
    unpickled arguments) would give the same checkpoint other bytes."""
    if isinstance(obj, str):
        return sys.intern(obj)
    if isinstance(obj, dict):
        out = type(obj)((_interned(k), _interned(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):
            out._metadata = _interned(obj._metadata)
        return out
    if isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        return type(obj)(_interned(v) for v in obj)
    return obj


def save_checkpoint(obj: dict, path: str | Path) -> Path:
    """Write ``obj`` to ``path`` atomically (a reader never sees half a file); the same values
    give the same bytes in any process (``_interned``)."""
    path = Path(path)
    # Through a buffer: torch.save to a file names the archive's root folder after the file, and
    # the temporary's random name would make the same tensors give other bytes.
    buffer = io.BytesIO()
    torch.save(_interned(obj), buffer)
    write_atomic(path, buffer.getvalue())
    return path


def _load(path: Path, what: str) -> dict:
    if not path.is_file():
        raise TrainingError(f"{what} checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises pickle, zip and runtime errors alike
        raise TrainingError(f"{path}: not a readable {what} checkpoint ({err}); delete it to "
                            "start over") from None
    if not isinstance(ckpt, dict):
        raise TrainingError(f"{path}: not a {what} checkpoint (holds a {type(ckpt).__name__})")
    return ckpt


def read_checkpoint(path: str | Path, fmt: str, what: str) -> dict:
    """The checkpoint at ``path`` whose ``format`` is ``fmt``; ``what`` names the network in
    messages ("imitator", "controller"). Raises ``TrainingError`` naming the file."""
    path = Path(path)
    ckpt = _load(path, what)
    if ckpt.get("format") != fmt:
        raise TrainingError(f"{path}: not a {what} checkpoint (format {ckpt.get('format')!r}, "
                            f"expected {fmt!r})")
    return ckpt


def read_training_state(path: str | Path, fingerprint: str, what: str, *,
                        key: str = "fingerprint", fmt: str | None = None) -> dict | None:
    """The training state at ``path`` if the training of ``fingerprint`` (stored under ``key``)
    wrote it; None when there is none or another training wrote it. A file that cannot be read
    (or, given ``fmt``, is of another format) raises ``TrainingError`` naming it, rather than a
    silent restart that would hide a corrupt disk or a wrong folder."""
    path = Path(path)
    if not path.is_file():
        return None
    ckpt = _load(path, f"{what} training")
    if fmt is not None and ckpt.get("format") != fmt:
        raise TrainingError(f"{path}: not a {what} training checkpoint (format "
                            f"{ckpt.get('format')!r}, expected {fmt!r})")
    return ckpt if ckpt.get(key) == fingerprint else None


def restore_network(path: str | Path, what: str, build: Callable[[], T],
                    state_dict: dict) -> T:
    """``build()`` the network a checkpoint at ``path`` describes and load ``state_dict`` into
    it; a description or weights that do not fit raise ``TrainingError`` naming the file."""
    try:
        model = build()
        model.load_state_dict(state_dict)
    except TrainingError as err:
        raise TrainingError(f"{path}: {err}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as err:
        raise TrainingError(f"{path}: the {what} checkpoint does not describe a network it can "
                            f"rebuild ({type(err).__name__}: {err})") from None
    return model


def load_controller_network(path: str | Path, fmt: str, what: str, cls: Callable[..., T],
                            ckpt: dict | None = None) -> T:
    """A controller of class ``cls`` rebuilt from the checkpoint at ``path`` of format ``fmt``
    (its ``spec`` with the dtype by name, ``state_dict``, ``info``); ``ckpt`` when already read.
    Raises ``TrainingError`` naming the file when it is missing, unreadable or of another kind."""
    ckpt = read_checkpoint(path, fmt, what) if ckpt is None else ckpt

    def build() -> T:
        spec = dict(ckpt["spec"])
        return cls(dtype=getattr(torch, spec.pop("dtype")), **spec)

    model = restore_network(path, what, build, ckpt.get("state_dict", {}))
    model.info = dict(ckpt.get("info", {}))
    return model


def hash_pairs(pairs) -> str:
    """sha256 of training pairs: their arrays, mode and column names."""
    h = hashlib.sha256()
    for a in (pairs.x_train, pairs.y_train, pairs.x_test, pairs.y_test):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(json.dumps([pairs.mode, list(pairs.input_names), list(pairs.output_names)]).encode())
    return h.hexdigest()


def hash_state(model) -> str:
    """sha256 of a module's state dict (names and values)."""
    h = hashlib.sha256()
    _update_with_state(h, model)
    return h.hexdigest()


def _update_with_state(h, model) -> None:
    """Feed a module's state dict (names and values, in name order) into the hash ``h``."""
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())


def controller_fingerprint(config, plant, seed, low, high, members, lqr_gain, starts=None) -> str:
    """sha256 of everything that decides a controller's training (its config, the plant, the
    seed, the initial-state box, the LQR gain, given start states and every imitator member's
    weights), so a training state is only resumed by the very training that wrote it."""
    h = hashlib.sha256()
    h.update(json.dumps([dataclasses.asdict(config), dataclasses.asdict(plant), seed,
                         np.asarray(low).tolist(), np.asarray(high).tolist(),
                         None if lqr_gain is None else np.asarray(lqr_gain).tolist()],
                        sort_keys=True, default=str).encode())
    for a in starts or ():
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    for m in members:
        _update_with_state(h, m)
    return h.hexdigest()
