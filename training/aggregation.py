"""Closed-loop data aggregation (paper section 5 item 5, done systematically): the imitator learns
where the controller goes.

The controller was trained through an imitator fitted on excitation runs only, so it is optimized
where the imitator may be least right. A round fixes that where it matters: closed-loop runs of
the current controller on the FMU (random initial states from the controller's training ranges,
a dither on u so the runs cover a neighbourhood of the trajectories) join the dataset, the
imitator is fine-tuned from its weights on the whole dataset, and the controller is fine-tuned
from its weights through the refitted imitator.

Mixing (the dataset's categories are kept): the initial states of a round are stratified over
the categories of the excitation recording, in turn: a run meant for a category starts with that
category's limited states on a bound (a random side) and the other states uniform in the
controller's training ranges (``none``: all uniform); a start the FMU refuses (a hard stop that
zeroes an outward velocity) is left out and counted (``refused``). Each run is labelled by the
excitation runs' rule (the limiters it actually reached), and each category admits at most
``ceil(runs / n_categories)`` runs per round (in drawing order; the others are counted as
dropped), so every category grows by about the same number of samples and none by more than its
share of a round. A category the loop still misses (the SaturationLink's limiter under a good
controller, say) keeps its excitation runs only, so the training pairs are balanced again before
each refit (``balance_pairs``): every category's training pairs are repeated (whole copies,
then a seeded subset) up to the count of the largest, i.e. the categories weigh equally in the
imitator's loss as they did in the balanced excitation; the test pairs are left as they are. The
round's ``balance_problems`` give the dataset's raw balance (``cosim.categories`` rule). The excitation runs keep their training / test split; each
round's admitted runs are split by category with the same ``test_fraction`` (seed + round), so
every test run stays held out in every later round.

Each pair (imitator, controller), the trained one (round 0) and each round's, is judged on the
same ``eval_runs`` closed-loop runs without dither from fixed states and the test case (first):
``error`` the imitator's worst free-run NRMSE per state along the FMU's runs (fed the inputs the
FMU got; RMS error / the state's range over the excitation recording, fixed for all rounds), and
``gap`` the mean over the runs of |settling on the FMU - settling in the imitator loop| (first
band; an unsettled run counts the run's duration). A round improves when its error or its gap
beats the best so far by more than ``tolerance`` (relative); the rounds stop at the first that
does not, or after ``rounds``; the final pair is the last that improved (round 0 when none did).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cosim.categories import balance_report, expected_categories
from cosim.errors import TrainingError
from cosim.metrics import band_label, compute_metrics_batch, limiter_active
from cosim.recording import Recording, make_pairs, record_closed_loop, split_runs
from cosim.scenario import (AggregationConfig, ControllerConfig, ImitatorConfig, PlantConfig,
                            ValidationConfig)
from cosim.training.adaptation import fine_tune_controller, fine_tune_imitator
from cosim.training.controller import Controller, initial_ranges
from cosim.training.fidelity import evaluate_imitator, simulate_imitator
from cosim.training.imitator import Imitator, limit_threads
from cosim.training.rollout import limiter_bounds, rollout

__all__ = ["AggregationResult", "aggregate_closed_loop", "measure_pair", "draw_by_category",
           "select_by_category", "balance_pairs"]

# seed streams of the drawn initial states, apart from the trainers' and the validation's
_EVAL_STREAM = 0xA66_0E7A
_DATA_STREAM = 0xA66_DA7A


@dataclass
class AggregationResult:
    """The final pair, the dataset it was trained on with its (train, test) run split, one record per
    pair judged (round 0 the trained pair; times in ``time_s``), the final round, why the rounds
    stopped (``"no_improvement"`` or ``"rounds"``) and the runs each round admitted."""

    imitator: Imitator
    controller: Controller
    recording: Recording
    split: tuple[tuple[int, ...], tuple[int, ...]]
    rounds: list[dict] = field(default_factory=list)
    final_round: int = 0
    stop_reason: str = "rounds"
    added: list[list] = field(default_factory=list)


def _draw(low, high, n: int, seed: int, stream: int, index: int = 0) -> np.ndarray:
    rng = np.random.default_rng([int(seed), stream, int(index)])
    low, high = np.asarray(low, float), np.asarray(high, float)
    return low + (high - low) * rng.random((int(n), low.size))


def draw_by_category(low, high, n: int, plant: PlantConfig, categories: list[str], seed: int,
                     index: int) -> np.ndarray:
    """``n`` initial states (n, n_x) stratified over ``categories`` in turn: uniform in [low,
    high], with the limited states of run i's category (``none``: none, ``all``: every one,
    ``a+b``: a and b) set to a bound of their limiter, the side drawn at random."""
    rng = np.random.default_rng([int(seed), _DATA_STREAM, int(index)])
    low, high = np.asarray(low, float), np.asarray(high, float)
    x0 = low + (high - low) * rng.random((int(n), low.size))
    sides = rng.random((int(n), len(plant.limiters))) < 0.5
    names = [lim.name for lim in plant.limiters]
    for i in range(int(n)):
        c = categories[i % len(categories)] if categories else "none"
        hit = names if c == "all" else [] if c == "none" else c.split("+")
        for j, lim in enumerate(plant.limiters):
            if lim.name in hit and lim.variable in plant.states:
                x0[i, plant.states.index(lim.variable)] = lim.lower if sides[i, j] else lim.upper
    return x0


class _Policy:
    """A torch controller as a numpy callable: (batch, n_x) -> (batch, n_u)."""

    def __init__(self, model: Controller):
        self.model = model

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.model(torch.as_tensor(x, dtype=self.model.u_min.dtype)).numpy()


def select_by_category(categories: list[str], categories_kept: list[str], runs: int
                       ) -> tuple[list[int], dict[str, int]]:
    """The mixing rule: indices of ``categories`` (one per new run, in drawing order) admitted,
    at most ``ceil(runs / len(categories_kept))`` per category of ``categories_kept`` and none of
    another category; and the count dropped per category."""
    quota = -(-int(runs) // max(1, len(categories_kept)))
    taken: dict[str, int] = {}
    kept, dropped = [], {}
    for i, c in enumerate(categories):
        if c in categories_kept and taken.get(c, 0) < quota:
            taken[c] = taken.get(c, 0) + 1
            kept.append(i)
        else:
            dropped[c] = dropped.get(c, 0) + 1
    return kept, dropped


def balance_pairs(pairs, seed) -> object:
    """``pairs`` (cosim.recording.Pairs) with each category's training pairs repeated up to the
    count of the largest category (whole copies, then a subset drawn from ``seed``)."""
    cats, counts = np.unique(pairs.category_train, return_counts=True)
    target = int(counts.max()) if len(counts) else 0
    rng = np.random.default_rng(seed)
    extra = []
    for c, n in zip(cats, counts):
        members = np.flatnonzero(pairs.category_train == c)
        short = target - int(n)
        extra += [np.tile(members, short // n), np.sort(rng.choice(members, short % n, replace=False))]
    idx = np.concatenate([np.arange(len(pairs.x_train))] + extra).astype(int)
    return dataclasses.replace(pairs, x_train=pairs.x_train[idx], y_train=pairs.y_train[idx],
                               category_train=pairs.category_train[idx])


def _free_run_error(imitator: Imitator, runs: dict, ranges: np.ndarray) -> np.ndarray:
    """NRMSE per state (n_x,), pooled over the runs, of the imitator's free run along the FMU runs
    ``runs`` (x (b, N+1, n_x), u (b, N, n_u))."""
    with limit_threads(1):
        pred = simulate_imitator(imitator, runs["x"][:, 0], runs["u"])
    err = np.sqrt(np.mean((pred[:, 1:] - runs["x"][:, 1:]) ** 2, axis=(0, 1)))
    return err / ranges


def _imitator_loop(imitator: Imitator, controller: Controller, plant: PlantConfig, x0s, steps: int,
                   clamp: bool) -> tuple[np.ndarray, np.ndarray]:
    """States (b, N+1, n_x) and controls (b, N, n_u) of the closed loop through the imitator."""
    dtype = controller.u_min.dtype
    lower, upper = limiter_bounds(plant, dtype) if clamp else (None, None)
    with torch.no_grad(), limit_threads(1):
        xs, us = rollout(controller, imitator, torch.as_tensor(x0s, dtype=dtype), steps,
                         lower=lower, upper=upper)
    return xs.numpy(), us.numpy()


def _settling(t, x, u, plant: PlantConfig, band: float, fmu_active=None) -> np.ndarray:
    out = plant.states.index(plant.outputs[0])
    if fmu_active is None:  # the imitator loop: a limiter is active on its (clamped) bound
        fmu_active = np.stack([limiter_active(x[..., plant.states.index(lim.variable)], lim.lower,
                                              lim.upper, activity_output=False)
                               for lim in plant.limiters], axis=-1) if plant.limiters else \
            np.zeros(x.shape[:-1] + (0,), dtype=bool)
    metrics = compute_metrics_batch(t, x[..., out], u, fmu_active, bands=(band,))
    return np.array([m["settling_time"][band_label(band)] for m in metrics])


def measure_pair(fmu_path, plant: PlantConfig, imitator: Imitator, controller: Controller,
                 x0s: np.ndarray, duration: float, ranges: np.ndarray, bands, *,
                 clamp: bool = True) -> tuple[dict, dict]:
    """The pair on the FMU and in the imitator loop from ``x0s`` (the test case first), no dither.

    Returns (measure, runs): ``measure`` has ``error`` (worst free-run NRMSE), ``error_per_state``,
    per band the FMU settling of the test case and the median over the others
    (``settling_fmu``, ``median_settling_fmu``), ``unsettled_fmu``, the test case's settling in
    the imitator loop, and ``gap`` / ``gap_test_case`` (s, first band); ``runs`` the FMU runs."""
    fmu_runs = record_closed_loop(fmu_path, plant, _Policy(controller), x0s, duration)
    runs = {"x": np.stack([r.x for r in fmu_runs]), "u": np.stack([r.u for r in fmu_runs]),
            "active": np.stack([r.active for r in fmu_runs])}
    t = fmu_runs[0].t
    err = _free_run_error(imitator, runs, ranges)
    xi, ui = _imitator_loop(imitator, controller, plant, x0s, len(t) - 1, clamp)
    m = {"error": float(err.max()), "error_per_state": dict(zip(plant.states, map(float, err))),
         "settling_fmu": {}, "median_settling_fmu": {}, "unsettled_fmu": {}, "settling_imitator": {}}
    for i, b in enumerate(bands):
        key = band_label(b)
        s_fmu = _settling(t, runs["x"], runs["u"], plant, b, runs["active"])
        s_im = _settling(t, xi, ui, plant, b)
        m["settling_fmu"][key] = float(s_fmu[0])
        m["median_settling_fmu"][key] = float(np.median(s_fmu[1:])) if len(s_fmu) > 1 else math.nan
        m["unsettled_fmu"][key] = int(np.sum(~np.isfinite(s_fmu)))
        m["settling_imitator"][key] = float(s_im[0])
        if i == 0:
            gap = np.abs(np.minimum(s_fmu, duration) - np.minimum(s_im, duration))
            m["gap"], m["gap_test_case"] = float(gap.mean()), float(gap[0])
    return m, runs


def _extend(recording: Recording, split, new_runs, kept: list[int], test_fraction: float,
            seed: int) -> tuple[Recording, tuple]:
    """The recording with the admitted runs appended and their own stratified split added."""
    admitted = [new_runs[i] for i in kept]
    base = len(recording.runs)
    train, test = list(split[0]), list(split[1])
    if admitted:
        tr, te = split_runs([r.category for r in admitted], test_fraction, seed)
        train += [base + i for i in tr]
        test += [base + i for i in te]
    meta = {**recording.meta, "aggregated_runs": recording.meta.get("aggregated_runs", 0) + len(admitted)}
    return (dataclasses.replace(recording, runs=recording.runs + tuple(admitted), meta=meta),
            (tuple(sorted(train)), tuple(sorted(test))))


def _epochs(config: AggregationConfig, imitator: ImitatorConfig, controller: ControllerConfig):
    return (config.imitator_epochs or max(1, imitator.epochs // 5),
            config.controller_epochs or max(1, controller.epochs // 3))


@dataclass(frozen=True)
class _Setup:
    """What every round shares: the plant and its FMU, the settings, the ranges the initial
    states are drawn from, the categories, the fine-tuning configs and the judging arguments."""

    fmu_path: object
    plant: PlantConfig
    config: AggregationConfig
    validation: ValidationConfig
    recording: Recording
    test_excitation: list
    test_fraction: float
    low: np.ndarray
    high: np.ndarray
    duration: float
    kinds: list
    im_cfg: ImitatorConfig
    ctl_cfg: ControllerConfig
    judge: dict
    out_dir: Path
    seed: int
    meta: dict
    progress: bool


def _setup(fmu_path, plant, config, imitator_config, controller_config, validation, recording,
           test_fraction, out_dir, seed, meta, progress) -> _Setup:
    if len(validation.initial_state) != len(plant.states):
        raise TrainingError("aggregation judges each round from the test case: give "
                            "validation.initial_state")
    low, high = initial_ranges(plant, controller_config, validation)
    duration = config.duration or validation.duration
    x_eval = np.vstack([np.asarray(validation.initial_state, float)[None],
                        _draw(low, high, config.eval_runs, seed, _EVAL_STREAM)])
    ranges = np.ptp(np.concatenate([r.x for r in recording.runs]), axis=0)
    split = split_runs([r.category for r in recording.runs], test_fraction, seed)
    kinds = [c for c in expected_categories(recording.limiter_names)
             if any(r.category == c for r in recording.runs)]
    im_epochs, ctl_epochs = _epochs(config, imitator_config, controller_config)
    im_cfg = dataclasses.replace(imitator_config, epochs=im_epochs, search=False,
                                 learning_rate=config.rate_factor * imitator_config.learning_rate)
    ctl_cfg = dataclasses.replace(controller_config, epochs=ctl_epochs,
                                  learning_rate=config.rate_factor * controller_config.learning_rate)
    judge = dict(fmu_path=fmu_path, plant=plant, x0s=x_eval, duration=duration,
                 ranges=np.where(ranges > 0, ranges, 1.0), bands=validation.bands,
                 clamp=controller_config.clamp_limiters)
    return _Setup(fmu_path, plant, config, validation, recording, list(split[1]), test_fraction,
                  low, high, duration, kinds, im_cfg, ctl_cfg, judge, Path(out_dir), int(seed),
                  dict(meta or {}), progress)


def _round(st: _Setup, r: int, pair, data: Recording, split, runs: dict) -> tuple:
    """Round ``r`` from ``pair`` (imitator, controller), the dataset so far and the FMU runs the
    pair was judged on. Returns (record without ``improved``, new pair, data, split, the new
    pair's FMU runs, the runs admitted)."""
    times = {}
    t0 = time.perf_counter()
    x_data = draw_by_category(st.low, st.high, st.config.runs, st.plant, st.kinds, st.seed, r)
    new = record_closed_loop(st.fmu_path, st.plant, _Policy(pair[1]), x_data, st.duration,
                             dither=st.config.dither, dither_hold=st.config.dither_hold,
                             seed=[st.seed, _DATA_STREAM, r, 1], on_error="record")
    kept, dropped = select_by_category([run.category for run in new], st.kinds, st.config.runs)
    data, split = _extend(data, split, new, kept, st.test_fraction, st.seed + r)
    times["record"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pairs = balance_pairs(make_pairs(data, mode="state", split=split), [st.seed, r])
    round_dir, meta = st.out_dir / f"round-{r}", {**st.meta, "aggregation_round": r}
    n_sat = len(st.plant.limiters)
    imitator, im_metrics = fine_tune_imitator(
        pair[0], pairs, st.im_cfg, out_dir=round_dir / "imitator", n_sat=n_sat,
        n_lin=max(len(st.plant.states) - n_sat, 0), seed=st.seed, meta=meta, progress=st.progress)
    times["imitator"] = time.perf_counter() - t0
    error_refit = float(_free_run_error(imitator, runs, st.judge["ranges"]).max())
    t0 = time.perf_counter()
    with limit_threads(1):
        controller, ctl_metrics = fine_tune_controller(
            pair[1], imitator, st.plant, st.ctl_cfg, st.validation,
            out_dir=round_dir / "controller", seed=st.seed, meta=meta, progress=st.progress)
    times["controller"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    measure, next_runs = measure_pair(imitator=imitator, controller=controller, **st.judge)
    fidelity = evaluate_imitator(imitator, st.recording, st.test_excitation)["worst_free_run"]
    times["judge"] = time.perf_counter() - t0
    counts = {c: 0 for c in st.kinds}
    for i in kept:
        counts[new[i].category] = counts.get(new[i].category, 0) + 1
    record = {
        "round": r, **measure, "error_refit": error_refit, "fidelity_free_run": fidelity,
        "recorded": len(new), "refused": st.config.runs - len(new), "admitted": counts,
        "dropped": dropped, "dataset_runs": len(data.runs),
        "balance_problems": balance_report(data)["problems"],
        "training_pairs": {str(c): int(n) for c, n in zip(*np.unique(pairs.category_train,
                                                                      return_counts=True))},
        "imitator": {k: v for k, v in im_metrics.items() if k != "time_s"},
        "controller": {k: v for k, v in ctl_metrics.items() if k != "time_s"}, "time_s": times}
    return record, (imitator, controller), data, split, next_runs, [new[i] for i in kept]


def aggregate_closed_loop(fmu_path, plant: PlantConfig, config: AggregationConfig,
                          imitator_config: ImitatorConfig, controller_config: ControllerConfig,
                          validation: ValidationConfig, *, recording: Recording, test_fraction: float,
                          imitator: Imitator, controller: Controller, out_dir, seed: int = 0,
                          meta: dict | None = None, progress: bool = False) -> AggregationResult:
    """The aggregation rounds (module docstring) from the trained pair, on the excitation
    ``recording`` (split as the imitator stage split it: ``test_fraction``, ``seed``).

    Round r trains into ``out_dir/round-<r>/imitator`` and ``.../controller`` (the trainers'
    checkpoints and resume). Returns the final pair, the aggregated dataset and its split and one
    record per pair judged: its ``measure_pair`` figures, and for r >= 1 the runs recorded,
    admitted and dropped per category, ``error_before`` (the previous imitator along the previous
    controller's runs) and ``error_refit`` (this imitator along them), the held-out fidelity on
    the excitation test runs (``fidelity_free_run``), the dataset's balance problems, the
    fine-tuning figures, ``improved`` and ``time_s`` per step."""
    st = _setup(fmu_path, plant, config, imitator_config, controller_config, validation, recording,
                test_fraction, out_dir, seed, meta, progress)
    t0 = time.perf_counter()
    measure, runs = measure_pair(imitator=imitator, controller=controller, **st.judge)
    fidelity = evaluate_imitator(imitator, recording, st.test_excitation)["worst_free_run"]
    split = split_runs([r.category for r in recording.runs], test_fraction, seed)
    result = AggregationResult(imitator, controller, recording, split, [
        {"round": 0, **measure, "improved": True, "fidelity_free_run": fidelity,
         "time_s": {"judge": time.perf_counter() - t0}}])
    best_error, best_gap = measure["error"], measure["gap"]
    data, pair = recording, (imitator, controller)
    for r in range(1, config.rounds + 1):
        record, pair, data, split, runs, added = _round(st, r, pair, data, split, runs)
        improved = (record["error"] < best_error * (1 - config.tolerance)
                    or record["gap"] < best_gap * (1 - config.tolerance))
        result.rounds.append({**record, "error_before": result.rounds[-1]["error"],
                              "improved": bool(improved)})
        result.added.append(added)
        if not improved:
            result.stop_reason = "no_improvement"
            break
        best_error, best_gap = min(best_error, record["error"]), min(best_gap, record["gap"])
        result.imitator, result.controller, result.final_round = pair[0], pair[1], r
        result.recording, result.split = data, split
    return result
