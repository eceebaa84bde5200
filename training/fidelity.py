"""Fidelity of an imitator against the recorded plant, and the structure search it drives.

One-step error: the imitator fed the recorded state at every step. Free run: fed only its own
predictions from a run's recorded initial state, with the recorded inputs (what the controller's
training does through it). NRMSE = RMS error / range of the variable over the whole recording.
Plots follow the paper's Figs. 6-7 (plant solid grey, imitator dashed). The structure search
(paper section 3: step-by-step more neurons and layers until the requirement is met) trains
growing structures and judges each by this fidelity.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from cosim.artifacts import atomic_path
from cosim.errors import DatasetError, TrainingError
from cosim.training.checkpoint import read_checkpoint, save_checkpoint
from cosim.training.imitator import (FINAL_NAME, FORMAT, ImitatorResult, limit_threads,
                                     load_imitator, split_columns, train_imitator)
from cosim.training.structure import grow_structure, resolve_structure

__all__ = ["SearchResult", "simulate_imitator", "evaluate_imitator", "search_structure",
           "fit_imitator", "plot_fidelity"]


@dataclass
class SearchResult:
    """Structure search: one row per structure tried, the chosen result, whether it met the target."""

    table: list[dict]
    result: ImitatorResult
    met: bool
    criterion: str


def simulate_imitator(model, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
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


def _delay_runs(model, runs: Sequence) -> tuple[list[np.ndarray], list[np.ndarray], int]:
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


def evaluate_imitator(model, recording, runs: Sequence[int] | None = None, *,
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
    with limit_threads(1):
        return _evaluate(model, recording, runs, horizon)


def _evaluate(model, recording, runs: list[int], horizon: float | None) -> dict:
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


def _train_structure(args: tuple) -> None:
    """``train_imitator`` of one structure in a worker process (``_Ahead``); its result is the
    checkpoint it leaves in its folder."""
    pairs, cfg, n_sat, n_lin, out_dir, seed, meta = args
    train_imitator(pairs, cfg, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir, seed=seed, meta=meta,
                   progress=False)


class _Ahead:
    """The search's next structure trained in a second process while the current one trains
    here: on a structure that misses, the next is ready when it is judged. Each training runs on
    one thread and depends only on the pairs, the config and the seed, so a worker's checkpoint
    has the same bytes as one trained here (tests/test_imitator.py), and the search calls
    ``train_imitator`` on the worker's finished folder, which returns it as is. A next structure
    not needed (the current one meets the target) is stopped and its folder removed."""

    def __init__(self, workers: int):
        self.workers, self.running = int(workers), {}
        if self.workers > 1:
            import multiprocessing
            import os

            self.context = multiprocessing.get_context("forkserver" if os.name == "posix"
                                                       else "spawn")

    def start(self, step: int, args: tuple) -> None:
        if self.workers < 2 or step in self.running:
            return
        process = self.context.Process(target=_train_structure, args=(args,), daemon=True)
        process.start()
        self.running[step] = (process, Path(args[4]))

    def wait(self, step: int) -> None:
        """Until the worker of ``step`` (if any) has ended; a failed one leaves its checkpoint,
        and the training here takes it up (or raises its error)."""
        if step in self.running:
            process, _ = self.running.pop(step)
            process.join()

    def cancel(self, *, remove: bool) -> None:
        for process, folder in self.running.values():
            process.terminate()
            process.join()
            if remove:
                shutil.rmtree(folder, ignore_errors=True)
        self.running.clear()


def search_structure(pairs, config, *, n_sat: int, n_lin: int, out_dir: str | Path, target: float,
                     recording=None, seed: int = 0, meta: dict | None = None, steps: int | None = None,
                     progress: bool = True, workers: int | None = None) -> SearchResult:
    """Step-by-step growth of the hidden part (paper section 3) until the requirement is met.

    Starts at ``config.hidden`` or eq. 7 and grows as ``grow_structure`` (width doubled, then a
    layer added), ``steps`` (default ``config.search_steps``) times at most; the first
    ``config.search_from`` structures of that growth are not trained (each structure's training
    depends only on the pairs, the config and the seed, so the others are the same). The requirement: with a
    ``recording``, the worst free-run NRMSE over states and categories on ``pairs.test_runs`` is
    <= ``target``; without one, the worst one-step NRMSE on the test pairs. Each structure trains
    into ``out_dir/search-<i>``. Returns the table (structure vs test error) and the first result
    meeting the target, or the best one with ``met`` False. ``workers`` (default: 2 where the
    machine has two cores) > 1: the next structure trains in a second process meanwhile
    (``_Ahead``; the same networks and table as one after the other, in less wall time where a
    structure misses).
    """
    out_dir = Path(out_dir)
    steps = config.search_steps if steps is None else steps
    n_state, n_input = split_columns(pairs)
    base = resolve_structure(config, n_state=n_state, n_input=n_input,
                             n_output=pairs.y_train.shape[1], n_sat=n_sat, n_lin=n_lin).hidden
    criterion = "worst free-run NRMSE on held-out runs" if recording is not None \
        else "worst one-step NRMSE on the test pairs"
    order = list(range(min(config.search_from, steps), steps + 1))
    args = {step: (pairs, dataclasses.replace(config, hidden=grow_structure(base, step), search=False),
                   n_sat, n_lin, out_dir / f"search-{step}", seed, meta) for step in order}
    ahead = _Ahead(min(2, os.cpu_count() or 1) if workers is None else workers)
    try:
        return _search(order, args, ahead, recording, target, criterion, progress)
    except BaseException:
        ahead.cancel(remove=False)  # an interrupted worker's checkpoint is resumed next time
        raise


def _search(order, args, ahead: _Ahead, recording, target, criterion, progress) -> SearchResult:
    table, best = [], None
    for i, step in enumerate(order):
        pairs, cfg, n_sat, n_lin, folder, seed, meta = args[step]
        ahead.wait(step)
        if i + 1 < len(order):
            ahead.start(order[i + 1], args[order[i + 1]])
        res = train_imitator(pairs, cfg, n_sat=n_sat, n_lin=n_lin, out_dir=folder, seed=seed,
                             meta=meta, progress=progress)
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
            ahead.cancel(remove=True)
            return SearchResult(table, res, True, criterion)
    return SearchResult(table, best[1], False, criterion)


def fit_imitator(pairs, config, *, n_sat: int, n_lin: int, out_dir: str | Path, seed: int = 0,
                 meta: dict | None = None, recording=None, progress: bool = True,
                 **kwargs) -> ImitatorResult:
    """The imitator of the scenario's ``config``: ``train_imitator`` (other keywords go there),
    or with ``config.search`` the structure search (``search_structure``, target
    ``config.search_target``, judged on the free run of ``recording``'s held-out runs when it is
    given), the chosen network copied to ``out_dir/imitator.pt`` with the search table in
    ``metrics["search"]`` (and ``search_met``, ``search_criterion``)."""
    if not config.search:
        return train_imitator(pairs, config, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir,
                              seed=seed, meta=meta, progress=progress, **kwargs)
    found = search_structure(pairs, config, n_sat=n_sat, n_lin=n_lin, out_dir=out_dir,
                             target=config.search_target, recording=recording, seed=seed,
                             meta=meta, progress=progress)
    ckpt = read_checkpoint(found.result.path, FORMAT, "imitator")
    # The search table's run times stay out of the checkpoint (the same data and seed must give
    # the same bytes); the returned metrics, which go to the stage manifest, keep them.
    saved = [{k: v for k, v in row.items() if k != "train_time_s"} for row in found.table]
    ckpt["metrics"] = {**ckpt["metrics"], "search": saved, "search_met": found.met,
                       "search_criterion": found.criterion}
    final = save_checkpoint(ckpt, Path(out_dir) / FINAL_NAME)
    metrics = {**ckpt["metrics"], "search": found.table}
    return ImitatorResult(load_imitator(final), final, metrics, found.result.history)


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


def plot_fidelity(model, recording, runs: Sequence[int], out_dir: str | Path) -> list[Path]:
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
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
        written.append(path)
    return written
