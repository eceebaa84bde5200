"""Excitation recordings of a plant FMU and the training pairs cut from them (paper section 4).

Time grid (docs/design.md): ``t[k] = k ts``; ``x`` (N+1, n_x) and ``y`` (N+1, n_y) at t[k];
``u`` (N, n_u) with ``u[k]`` held over [t[k], t[k+1]).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Run", "Recording", "Pairs"]


@dataclass(frozen=True)
class Run:
    """One excitation run.

    ``t`` (N+1,) s; ``u`` (N, n_u); ``x`` (N+1, n_x); ``y`` (N+1, n_y); ``active`` (N+1, n_lim) bool,
    limiter j active at t[k]; ``category`` as in docs/design.md; ``signal`` the signal's
    parameters (kind, amplitude, frequency, offset).
    """

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    y: np.ndarray
    active: np.ndarray
    category: str
    signal: dict


@dataclass(frozen=True)
class Recording:
    """All runs of one recording, with names and metadata (FMU hash, ts, scenario hash, seed...)."""

    runs: tuple[Run, ...]
    input_names: tuple[str, ...]
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    limiter_names: tuple[str, ...]
    ts: float
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Pairs:
    """Training pairs, split by run into a training and a test part.

    State mode: inputs ``[x[k], u[k]]`` (columns: states then inputs), targets ``x[k+1]``.
    Delay mode (n delays): inputs ``[u[k], .., u[k-n+1], y[k], .., y[k-n+1]]``, target ``y[k+1]``.
    ``x_*`` (M, n_in), ``y_*`` (M, n_out) float64; ``category_*`` (M,) the run category of each pair;
    ``train_runs``/``test_runs`` the run indices in the recording (disjoint).
    """

    mode: str
    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray
    category_train: np.ndarray
    category_test: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    train_runs: tuple[int, ...]
    test_runs: tuple[int, ...]
