"""Run categories (docs/design.md): labels, the amplitudes that fill every category, the balance.

A run's category is the set of limiters it reached: ``none``, a limiter's name, names joined by
``+`` (in the plant's limiter order), ``all`` when every limiter (more than one) was reached. The
paper (section 4, item 1) asks for runs without limiters, with each limiter alone and with all
together, in about equal numbers; ``find_thresholds`` and ``plan_amplitudes`` choose amplitudes to
that end, ``balance_report`` says how far a recording got.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from cosim.artifacts import atomic_path
from cosim.signals import SignalSpec

if TYPE_CHECKING:
    from cosim.recording import Recording

__all__ = [
    "BalanceWarning",
    "THRESHOLD_RTOL",
    "name_category",
    "expected_categories",
    "find_thresholds",
    "plan_amplitudes",
    "category_counts",
    "balance_report",
    "format_balance",
    "plot_coverage",
]

# Bisection resolution, as a fraction of the largest admissible amplitude: 8 halvings per limiter.
THRESHOLD_RTOL = 1.0 / 256
_IMBALANCE = 0.2


class BalanceWarning(UserWarning):
    """A category of the recording is empty or its sample count is off the target by > 20 %."""


def name_category(reached: Sequence[bool], limiter_names: Sequence[str]) -> str:
    """The category of a run that reached the limiters flagged in ``reached`` (n_lim,)."""
    names = [name for name, hit in zip(limiter_names, reached) if hit]
    if not names:
        return "none"
    if len(names) == len(limiter_names) and len(names) > 1:
        return "all"
    return "+".join(names)


def expected_categories(limiter_names: Sequence[str]) -> list[str]:
    """The categories the paper asks for: none, each limiter alone and (several) all together."""
    return ["none", *limiter_names] + (["all"] if len(limiter_names) > 1 else [])


def find_thresholds(
    reach: Callable[[float], Sequence[bool]], a_max: float, n_lim: int, *, rtol: float = THRESHOLD_RTOL
) -> tuple[list[float], int]:
    """Smallest amplitude in (0, a_max] at which each limiter is reached, by bisection.

    ``reach(a)`` simulates a run of amplitude ``a`` and returns which of the n_lim limiters it
    reached. A limiter not reached at ``a_max`` gets ``inf``. Amplitude 0 is taken to reach
    nothing. Bisection assumes a limiter, once reached, stays reached at larger amplitudes; the
    recorder labels every run from its simulation, so where that fails runs land in another
    category, never under a wrong label. Returns the thresholds (n_lim,) (each the smallest probed
    amplitude that reached the limiter, within ``rtol * a_max``) and the number of simulations.
    """
    probes: dict[float, tuple[bool, ...]] = {}

    def probe(a: float) -> tuple[bool, ...]:
        if a not in probes:
            probes[a] = tuple(bool(v) for v in reach(a))
        return probes[a]

    top = probe(a_max)
    thresholds = []
    for j in range(n_lim):
        if not top[j]:
            thresholds.append(math.inf)
            continue
        hi = min(a for a, hit in probes.items() if hit[j])
        lo = max((a for a, hit in probes.items() if not hit[j] and a < hi), default=0.0)
        while hi - lo > rtol * a_max:
            mid = 0.5 * (lo + hi)
            if probe(mid)[j]:
                hi = mid
            else:
                lo = mid
        thresholds.append(hi)
    return thresholds, len(probes)


def _intervals(thresholds: Sequence[float], a_max: float, names: Sequence[str],
               min_width: float) -> dict[str, tuple[float, float]]:
    """Amplitude interval of each category reachable in one group (thresholds sorted upward)."""
    order = sorted(range(len(names)), key=lambda j: thresholds[j])
    out = {}
    for i in range(len(names) + 1):
        lo = 0.0 if i == 0 else thresholds[order[i - 1]]
        if math.isinf(lo):
            break
        hi = a_max if i == len(names) else min(thresholds[order[i]], a_max)
        if hi - lo >= min_width:
            reached = [j in order[:i] for j in range(len(names))]
            out[name_category(reached, names)] = (lo, hi)
    return out


def plan_amplitudes(
    groups: Sequence[dict], limiter_names: Sequence[str], runs_per_category: int, seed: int = 0,
    *, rtol: float = THRESHOLD_RTOL,
) -> tuple[list[SignalSpec], list[str], dict]:
    """Place ``runs_per_category`` runs in every reachable category.

    ``groups``: dicts with ``spec`` (a ``SignalSpec``; its amplitude is ignored), ``a_max`` (the
    largest amplitude the actuator limits admit) and ``thresholds`` (n_lim,) from
    ``find_thresholds``. A category's runs are dealt round-robin over the groups that reach it (in
    a seeded order) and spread evenly inside the group's interval, away from its ends. Returns the
    specs, the category each is meant to reach, and the selection report (intervals, amplitudes,
    and why an expected category is unreachable).
    """
    rng = np.random.default_rng(seed)
    names = list(limiter_names)
    per_group = [_intervals(g["thresholds"], g["a_max"], names, 2 * rtol * g["a_max"]) for g in groups]
    categories = list(dict.fromkeys(
        [c for c in expected_categories(names) if any(c in iv for iv in per_group)]
        + [c for iv in per_group for c in iv]))
    counts = [dict.fromkeys(categories, 0) for _ in groups]
    for c in categories:
        reaching = [i for i, iv in enumerate(per_group) if c in iv]
        for rank, i in enumerate(rng.permutation(reaching)):
            counts[i][c] = runs_per_category // len(reaching) + (rank < runs_per_category % len(reaching))
    specs, planned, report_groups = [], [], []
    for g, iv, n_c in zip(groups, per_group, counts):
        amplitudes = {}
        for c, (lo, hi) in iv.items():
            amplitudes[c] = [lo + (hi - lo) * (m + 0.5) / n_c[c] for m in range(n_c[c])]
            for a in amplitudes[c]:
                specs.append(dataclasses.replace(g["spec"], amplitude=float(a)))
                planned.append(c)
        report_groups.append({
            **{k: v for k, v in g["spec"].to_dict().items() if k != "amplitude"},
            "a_max": g["a_max"],
            "thresholds": {n: (None if math.isinf(t) else t) for n, t in zip(names, g["thresholds"])},
            "intervals": {c: list(v) for c, v in iv.items()},
            "amplitudes": amplitudes,
        })
    unreachable = {}
    for c in expected_categories(names):
        if c not in categories:
            unreachable[c] = _why_unreachable(c, names, groups)
    return specs, planned, {"groups": report_groups, "unreachable": unreachable}


def _why_unreachable(category: str, names: list[str], groups: Sequence[dict]) -> str:
    thr = np.array([g["thresholds"] for g in groups], dtype=float).reshape(len(groups), len(names))
    never = [n for j, n in enumerate(names) if np.all(np.isinf(thr[:, j]))]
    if category == "none":
        return "every signal reaches a limiter even at the smallest amplitude probed"
    if category == "all":
        if never:
            return f"{', '.join(never)} never reached within the actuator limits"
        return "the limiters are never all reached together within the actuator limits"
    j = names.index(category)
    if category in never:
        return f"{category} is not reached within the actuator limits"
    first = sorted({names[i] for row in thr if math.isfinite(row[j])
                    for i in range(len(names)) if i != j and row[i] <= row[j]})
    return (f"{category} cannot be reached alone: {' and '.join(first)} always reached first "
            f"(at a lower or equal amplitude) for every signal, frequency and offset")


def category_counts(recording: Recording) -> dict[str, dict[str, int]]:
    """Runs and samples (steps, i.e. state-mode pairs) per category, expected categories first."""
    order = expected_categories(recording.limiter_names)
    seen = list(dict.fromkeys(order + sorted({r.category for r in recording.runs})))
    counts = {c: {"runs": 0, "samples": 0} for c in seen}
    for run in recording.runs:
        counts[run.category]["runs"] += 1
        counts[run.category]["samples"] += len(run.u)
    return counts


def balance_report(recording: Recording) -> dict:
    """Counts per category, the target, the problems (empty or > 20 % off) and the amplitudes chosen.

    The target is ``runs_per_category`` runs' worth of samples when the recorder chose the
    amplitudes, else the mean over the non-empty categories.
    """
    counts = category_counts(recording)
    meta = recording.meta
    selection = meta.get("selection") or {}
    unreachable = selection.get("unreachable", {})
    target_runs = meta.get("target_runs_per_category")
    nonempty = [v["samples"] for v in counts.values() if v["samples"]]
    if target_runs is not None and recording.runs:
        target = target_runs * len(recording.runs[0].u)
    else:
        target = float(np.mean(nonempty)) if nonempty else 0.0
    problems = {}
    for c, v in counts.items():
        if v["samples"] == 0:
            problems[c] = "empty" + (f": {unreachable[c]}" if c in unreachable else "")
        elif target and abs(v["samples"] - target) > _IMBALANCE * target:
            problems[c] = f"{v['samples']} samples, {100 * (v['samples'] / target - 1):+.0f} % off the target {target:.0f}"
    planned = meta.get("planned_categories") or []
    off_plan = sum(1 for p, r in zip(planned, recording.runs) if p is not None and p != r.category)
    return {"counts": counts, "target_samples": target, "problems": problems, "unreachable": unreachable,
            "groups": selection.get("groups", []), "probe_runs": selection.get("probe_runs", 0),
            "off_plan_runs": off_plan}


def format_balance(report: dict) -> str:
    """The balance report as text: a table of categories, then the amplitudes per signal group."""
    total = sum(v["samples"] for v in report["counts"].values()) or 1
    lines = [f"{'category':<28} {'runs':>5} {'samples':>8} {'share':>6}"]
    for c, v in report["counts"].items():
        note = ("  <- empty: not reachable, see below" if c in report["unreachable"] and not v["runs"]
                else f"  <- {report['problems'][c]}" if c in report["problems"] else "")
        lines.append(f"{c:<28} {v['runs']:>5} {v['samples']:>8} {100 * v['samples'] / total:>5.1f}%{note}")
    lines.append(f"target {report['target_samples']:.0f} samples per category; "
                 f"{report['off_plan_runs']} runs reached another category than planned; "
                 f"{report['probe_runs']} probe runs")
    for c, why in report["unreachable"].items():
        lines.append(f"not reachable: {c}: {why}")
    for g in report["groups"]:
        thr = ", ".join(f"{n} from {t:.4g}" if t is not None else f"{n} never" for n, t in g["thresholds"].items())
        lines.append(f"{g['kind']} {g['frequency']:g} Hz offset {g['offset']:g} input {g['input']} "
                     f"(max {g['a_max']:g}): {thr or 'no limiters'}")
        for c, amps in g["amplitudes"].items():
            if amps:
                lines.append(f"    {c:<24} " + " ".join(f"{a:.4g}" for a in amps))
    return "\n".join(lines)


def plot_coverage(recording: Recording, path: str | Path) -> Path:
    """PNG of each state's range visited per category, with the limiter bounds (of each measured
    output's when the recording has no states: output feedback); written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    counts = category_counts(recording)
    cats = [c for c, v in counts.items() if v["runs"]]
    names = recording.state_names or recording.output_names
    field = "x" if recording.state_names else "y"
    n_x = len(names)
    fig = Figure(figsize=(8, 0.6 + (0.4 * len(cats) + 0.8) * n_x), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_x, 1, squeeze=False)[:, 0]
    limiters = recording.meta.get("limiters", [])
    for j, (ax, name) in enumerate(zip(axes, names)):
        for row, c in enumerate(cats):
            xs = np.concatenate([getattr(r, field)[:, j] for r in recording.runs if r.category == c])
            ax.barh(row, xs.max() - xs.min(), left=xs.min(), height=0.6, color=f"C{row}")
        bounded = [lim for lim in limiters if lim["variable"] == name]
        for lim in bounded:
            for bound in (lim["lower"], lim["upper"]):
                ax.axvline(bound, color="k", linestyle="--", linewidth=1)
        ax.use_sticky_edges = False  # keep a margin around bars that start at a bound
        ax.autoscale_view()
        ax.set_yticks(range(len(cats)), cats)
        ax.set_xlabel(name + "".join(f"  (dashed: {lim['name']} bounds)" for lim in bounded))
    fig.suptitle("state range visited per category (dashed: limiter bounds)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path
