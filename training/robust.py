"""Robust controllers: trained through imitators of the plant's spread (``controller.robust``).

The spread is the scenario's ``[sweep]`` one (``spread_percent`` around the nominal values,
``range_min``/``range_max``): the variations a sweep judges the controller on. Training draws
``controller.robust_variants`` FMU variants from it as a Latin hypercube (each parameter's interval
cut into that many equal strata, one value at random inside each, the strata paired at random),
with a stream of the seed of its own: the variants reach from end to end of every parameter's
interval, and they are not the sweep's variations. ``controller.robust_corners`` adds that many
vertices of the spread's box after them, those where the nominal controller is most often not
faster than the LQR (``rank_vertices``): a few Latin-hypercube variants miss the corners, and a
corner (low J and E on the HydraulicDrive) is where the network loses. Each variant is recorded
with the scenario's excitation, its parameters set as FMU start values, and the nominal imitator
fine-tuned on it
(``cosim.training.adaptation.record_variant`` and ``fine_tune_imitator``, the mechanism of
adaptation: a fifth of the imitator's epochs at 0.3 its learning rate). Every variant's imitator
has the nominal's structure, so the controller rolls out through all of them, and the nominal
imitator, in one batched step (``cosim.training.rollout.stack_imitators``): the training
continues from the nominal controller for ``robust_epochs`` with the loss over the members their
mean or their ``robust_quantile`` (``robust_loss``), every batch through every member.

Why an ensemble of imitators and not one imitator that takes the parameters as inputs: each
member is an imitator of the existing contract, trained by the existing trainer from the nominal
one in a fifth of its epochs, and the batched ensemble step costs about one rollout, while a
parameter-input imitator would be a new network kind (contract, certificate loop, export) to be
trained on the recordings of all variants at once. The two were not measured against each other.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from cosim.errors import ScenarioError
from cosim.scenario import Scenario
from cosim.training.controller import ControllerResult, load_controller, train_controller

__all__ = ["RobustResult", "spread_box", "draw_variants", "spread_vertices", "rank_vertices",
           "fit_variant_imitators", "train_robust_controller", "run_robust_stage"]

_STREAM = 0x2B05  # the variants' own stream of the scenario seed


@dataclass
class RobustResult:
    """A robust training: the controller (``result``, saved as ``out_dir/controller.pt``), the
    variants (``parameter_names``, ``variants`` (K, n_p)), ``spread`` (as recorded in the
    controller's ``meta["robust"]``, the contract's ``cosim.robust``) and the time (s) of each
    step: ``times["rank"]``, ``["record"]``, ``["imitators"]``, ``["controller"]``; ``imitators``
    per variant (fine-tuning figures); ``vertices``: the ranking of the spread's vertices
    (``rank_vertices``' figures; empty without ``controller.robust_corners``)."""

    result: ControllerResult
    parameter_names: tuple[str, ...]
    variants: np.ndarray
    spread: dict
    imitators: list[dict]
    times: dict
    vertices: list[dict] = dataclasses.field(default_factory=list)


def spread_box(scenario: Scenario, model) -> tuple[tuple[str, ...], dict, np.ndarray, np.ndarray]:
    """The ``[sweep]`` spread of ``scenario`` on the FMU ``model`` (a ``ModelInfo``): (names, the
    nominal values by name, low (n_p,), high (n_p,)), names sorted as ``sample_variations``'s."""
    from cosim.variations import nominal_parameters

    w = scenario.sweep
    spread, ranges = dict(w.spread_percent), {k: (w.range_min[k], w.range_max[k]) for k in w.range_min}
    if not spread and not ranges:
        raise ScenarioError("a robust controller needs a spread: give sweep.spread_percent or "
                            "sweep.range_min/range_max", "controller.robust")
    nominal = nominal_parameters(model, scenario.plant, [*spread, *ranges])
    names = tuple(sorted(spread)) + tuple(sorted(ranges))
    low = [min(nominal[n] * (1 - spread[n] / 100), nominal[n] * (1 + spread[n] / 100))
           if n in spread else ranges[n][0] for n in names]
    high = [max(nominal[n] * (1 - spread[n] / 100), nominal[n] * (1 + spread[n] / 100))
            if n in spread else ranges[n][1] for n in names]
    return names, nominal, np.asarray(low, dtype=float), np.asarray(high, dtype=float)


def draw_variants(n: int, seed: int, low, high) -> np.ndarray:
    """``n`` parameter sets (n, n_p), a Latin hypercube in the box [low, high]: for each parameter
    one value uniform inside each of the n equal strata of its interval, the strata of different
    parameters paired by independent random permutations."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    rng = np.random.default_rng([int(seed), _STREAM])
    n = int(n)
    strata = np.stack([rng.permutation(n) for _ in range(low.size)], axis=1)
    u = (strata + rng.random((n, low.size))) / n
    return low + (high - low) * u


def spread_vertices(low, high) -> np.ndarray:
    """The 2^n_p vertices (2^n_p, n_p) of the box [low, high], vertex i taking parameter j at its
    high end where bit j of i is set."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    bits = (np.arange(2 ** low.size)[:, None] >> np.arange(low.size)) & 1
    return np.where(bits == 1, high, low)


def rank_vertices(scenario: Scenario, fmu_path, controller, lqr_gain, names, vertices, *,
                  n_states: int = 16) -> tuple[np.ndarray, list[dict]]:
    """The ``vertices`` (V, n_p; parameters ``names``) ordered worst first for ``controller``
    (the nominal one): at each, the controller and the LQR ``lqr_gain`` run on the FMU from the
    same ``n_states`` random initial states of the training box (the sweep's criterion: the
    first band's settling time), scored by the share where the controller is not faster than
    the LQR, ties by the median ratio of their settling times. Returns (the order (V,), per
    vertex ``{"parameters", "share_not_faster", "median_ratio"}``)."""
    import torch

    from cosim.closed_loop import draw_initial_states
    from cosim.controllers import LinearController
    from cosim.training.controller import initial_ranges
    from cosim.variations import run_variations

    s = scenario
    low, high = initial_ranges(s.plant, s.controller, s.validation)
    x0 = draw_initial_states(low, high, n_states, s.seed + _STREAM)
    vertices = np.atleast_2d(vertices)
    xs, ps = np.tile(x0, (len(vertices), 1)), np.repeat(vertices, len(x0), axis=0)
    band = s.validation.bands[0]

    def network(x):
        with torch.no_grad():
            return controller(torch.as_tensor(x, dtype=controller.u_min.dtype)).numpy()

    settling = []
    for ctl in (network, LinearController(np.asarray(lqr_gain, dtype=float), s.plant.input_min,
                                          s.plant.input_max)):
        runs, _ = run_variations(str(fmu_path), s.plant, ctl, xs, ps, names,
                                 s.validation.duration, bands=(band,))
        label = next(iter(next(r for r in runs if r)["settling_time"]))
        settling.append(np.asarray([r["settling_time"][label] if r else np.inf for r in runs])
                        .reshape(len(vertices), len(x0)))
    net, lqr = settling
    not_faster = (net >= lqr).mean(axis=1)
    with np.errstate(invalid="ignore"):
        ratio = np.nanmedian(np.where(np.isinf(net) & np.isinf(lqr), 1.0,
                                      net / np.maximum(lqr, s.plant.ts)), axis=1)
    order = np.lexsort((-ratio, -not_faster))
    return order, [{"parameters": dict(zip(names, v.tolist())), "share_not_faster": float(a),
                    "median_ratio": float(r)} for v, a, r in zip(vertices, not_faster, ratio)]


def fit_variant_imitators(scenario: Scenario, fmu_path, imitator_path, names, variants, out_dir,
                          *, client=None, progress: bool = False) -> tuple[list, list[dict], dict]:
    """One imitator per row of ``variants`` (K, n_p; parameters ``names``): the variant recorded
    into ``out_dir/variant-<i>/recording.npz`` and the nominal imitator at ``imitator_path``
    fine-tuned on it (checkpoint in the same folder). Returns (imitators, per variant
    ``{"parameters", "test_loss_before", "test_loss_after", "epochs", "time_s"}``, the seconds
    spent recording and fine-tuning: ``{"record": s, "imitators": s}``)."""
    from cosim.training.adaptation import fine_tune_imitator, record_variant
    from cosim.training.checkpoint import read_checkpoint
    from cosim.training.imitator import FORMAT, load_imitator

    s = scenario
    source = read_checkpoint(imitator_path, FORMAT, "imitator")
    config = dataclasses.replace(s.imitator, epochs=max(1, s.imitator.epochs // 5),
                                 learning_rate=0.3 * s.imitator.learning_rate)
    members, figures, times = [], [], {"record": 0.0, "imitators": 0.0}
    for i, row in enumerate(np.atleast_2d(variants)):
        overrides = {name: float(v) for name, v in zip(names, row)}
        d = Path(out_dir) / f"variant-{i}"
        t0 = time.perf_counter()
        _, _, pairs = record_variant(s, fmu_path, overrides, d / "recording.npz", client=client,
                                     progress=progress)
        t1 = time.perf_counter()
        model, m = fine_tune_imitator(
            load_imitator(imitator_path), pairs, config, out_dir=d, n_sat=source["n_sat"],
            n_lin=source["n_lin"], seed=s.seed, progress=progress,
            meta={**source.get("meta", {}), "robust_variant": overrides})
        times["record"] += t1 - t0
        times["imitators"] += time.perf_counter() - t1
        members.append(model)
        figures.append({"parameters": overrides, **{k: m[k] for k in (
            "test_loss_before", "test_loss_after", "epochs")}, "time_s": time.perf_counter() - t1})
    return members, figures, times


def train_robust_controller(scenario: Scenario, fmu_path, imitator_path, controller_path, out_dir,
                            *, n_variants: int | None = None, epochs: int | None = None,
                            client=None, meta: Mapping | None = None, variants_dir=None,
                            lqr_gain=None, progress: bool = False) -> RobustResult:
    """The robust controller of ``scenario`` (regulation), trained on from the nominal controller
    at ``controller_path`` through the nominal imitator at ``imitator_path`` and those of
    ``n_variants`` (default ``controller.robust_variants``) FMU variants of the ``[sweep]``
    spread (``fit_variant_imitators``, into ``variants_dir``, default ``out_dir/variants``: a
    finished recording or imitator there is reused), for ``epochs`` (default
    ``controller.robust_epochs``, 0: a third of ``controller.epochs``) at the configured rate, the
    loss over the members as ``controller.robust_loss`` says. Saved as ``out_dir/controller.pt``
    with ``meta`` and ``meta["robust"]`` (the spread: parameters, nominal, variants, loss,
    quantile), which the exporter writes as the contract's ``cosim.robust``."""
    from cosim.fmu import read_model
    from cosim.training.imitator import load_imitator, limit_threads

    s, c = scenario, scenario.controller
    if c.mode != "regulation":
        raise ScenarioError("robust training is for regulation controllers", "controller.mode")
    names, nominal, low, high = spread_box(s, read_model(fmu_path))
    variants = draw_variants(n_variants or c.robust_variants, s.seed, low, high)
    nominal_controller = load_controller(controller_path)
    t0 = time.perf_counter()
    ranking = []
    if c.robust_corners:
        if lqr_gain is None:
            raise ScenarioError("robust_corners ranks the spread's vertices against the LQR: "
                                "give the LQR gain", "controller.robust_corners")
        vertices = spread_vertices(low, high)
        order, ranking = rank_vertices(s, fmu_path, nominal_controller, lqr_gain, names, vertices)
        variants = np.vstack([variants, vertices[order[:c.robust_corners]]])
    t_rank = time.perf_counter() - t0
    out_dir = Path(out_dir)
    members, figures, times = fit_variant_imitators(s, fmu_path, imitator_path, names, variants,
                                                    variants_dir or out_dir / "variants",
                                                    client=client,
                                                    progress=progress)
    quantile = c.robust_quantile if c.robust_loss == "quantile" else None
    spread = {"parameters": list(names), "nominal": {n: nominal[n] for n in names},
              "variants": variants.tolist(), "loss": c.robust_loss, "quantile": quantile}
    config = dataclasses.replace(c, robust=True, epochs=int(epochs or c.robust_epochs
                                                            or max(1, c.epochs // 3)))
    times["rank"] = t_rank
    t0 = time.perf_counter()
    with limit_threads(1):
        result = train_controller([load_imitator(imitator_path), *members], s.plant, config,
                                  s.validation, initial=nominal_controller, out_dir=out_dir,
                                  lqr_gain=lqr_gain,
                                  seed=s.seed, progress=progress,
                                  meta={**(nominal_controller.info.get("meta") or {}),
                                        **dict(meta or {}), "robust": spread})
    times["controller"] = time.perf_counter() - t0
    return RobustResult(result=result, parameter_names=names, variants=variants, spread=spread,
                        imitators=figures, times=times, vertices=ranking)


def run_robust_stage(scenario: Scenario, fmu_path, imitator_path, nominal_path, out_dir, *,
                     meta: Mapping | None = None, lqr_gain=None, progress: bool = False) -> dict:
    """The controller stage's robust part (``controller.robust``): ``train_robust_controller``
    from the nominal controller at ``nominal_path`` into ``out_dir``; returns the stage summary's
    ``robust`` entry (spread, training figures, times) and its table of variants."""
    r = train_robust_controller(scenario, fmu_path, imitator_path, nominal_path, out_dir,
                                meta=meta, lqr_gain=lqr_gain, progress=progress)
    res = r.result
    rows = [[i, *[f"{v:.4g}" for v in f["parameters"].values()], f"{f['test_loss_before']:.3g}",
             f"{f['test_loss_after']:.3g}", f"{f['time_s']:.1f}"] for i, f in enumerate(r.imitators)]
    return {
        "robust": {**r.spread, "best_epoch": res.best_epoch,
                   "holdout_loss_start": res.history[0]["holdout_loss"],
                   "best_holdout_loss": res.best_holdout_loss, "times_s": r.times,
                   "imitators": r.imitators, "nominal_controller": str(Path(nominal_path).name)},
        "table": {"title": f"Robust training: {len(r.imitators)} FMU variants of the [sweep] spread "
                           f"(loss {r.spread['loss']} over them and the nominal plant), held-out "
                           f"loss {res.history[0]['holdout_loss']:.4g} (nominal controller) -> "
                           f"{res.best_holdout_loss:.4g}",
                  "columns": ["variant", *r.parameter_names, "imitator test MSE before",
                              "after fine-tuning", "time (s)"], "rows": rows},
    }
