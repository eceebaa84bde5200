"""Adaptation to a changed plant (paper section 5, item 5): record the changed plant, fine-tune the
imitator and then the controller from their checkpoints, and compare control quality on the
changed FMU before and after.

The changed plant is the scenario's plant with parameter overrides (``{"J": 1.3}``). Fine-tuning
keeps each network's structure and normalization and starts from its trained weights, with fewer
epochs and a lower learning rate than the first training: the plant changed a little, so the
networks need a correction, not a new start. Each fine-tuning keeps the epoch of lowest held-out
loss, the starting weights included, so it never hands back a network worse on its held-out data
than the one it started from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch
from torch import nn

from cosim.artifacts import collect_versions, hash_file, jsonable, write_json
from cosim.errors import ScenarioError, TrainingError
from cosim.metrics import band_label
from cosim.scenario import ControllerConfig, ImitatorConfig, PlantConfig, Scenario, ValidationConfig
from cosim.training.controller import Controller, initial_ranges, load_controller, train_controller
from cosim.training.checkpoint import read_checkpoint
from cosim.training.imitator import FORMAT as IMITATOR_FORMAT
from cosim.training.imitator import Imitator, load_imitator, train_imitator

__all__ = [
    "AdaptationResult",
    "fine_tune_imitator",
    "fine_tune_controller",
    "record_variant",
    "evaluate_controllers",
    "adapt_plant",
    "format_adaptation",
]

FORMAT = "cosim.adaptation/1"


@dataclass
class AdaptationResult:
    """What an adaptation produced: the changed parameters, the fine-tuned checkpoints and ONNX
    file, and ``report`` (the dict written to ``json_path``: fine-tuning losses and closed-loop
    quality on the changed FMU before and after)."""

    overrides: dict[str, float]
    out_dir: Path
    imitator_path: Path
    controller_path: Path
    controller_onnx: Path
    json_path: Path
    report: dict


# ---------------------------------------------------------------------------------------------
# Fine-tuning: the trainers started from the trained networks


def fine_tune_imitator(imitator: Imitator, pairs, config: ImitatorConfig, *, out_dir, n_sat: int,
                       n_lin: int, seed: int = 0, meta: dict | None = None,
                       progress: bool = False) -> tuple[Imitator, dict]:
    """Continue training ``imitator`` on ``pairs`` (cosim.recording.Pairs of the changed plant)
    with ``train_imitator`` (``config`` gives the epochs and rate; the checkpoint and the resume
    are the trainer's, in ``out_dir``). The normalization stays the model's and the state of
    lowest test MSE is kept, the start included.

    Returns (model, metrics): ``test_loss_before``/``test_loss_after`` (normalized MSE on the
    pairs' test part), ``epochs``, ``best_epoch`` (0: the start was best), ``time_s``.
    """
    if pairs.mode != imitator.structure.mode:
        raise TrainingError(f"the pairs are in {pairs.mode!r} mode, the imitator in "
                            f"{imitator.structure.mode!r}")
    t0 = time.perf_counter()
    result = train_imitator(pairs, dataclasses.replace(config, search=False), n_sat=n_sat,
                            n_lin=n_lin, out_dir=out_dir, seed=seed, meta=meta, progress=progress,
                            init=imitator)
    m = result.metrics
    return result.model, {"test_loss_before": m["initial_test_loss"], "test_loss_after": m["test_loss"],
                          "epochs": m["epochs"], "best_epoch": m["best_epoch"],
                          "lbfgs_rounds": m["lbfgs_rounds"], "time_s": time.perf_counter() - t0}


def fine_tune_controller(controller: Controller, imitator: nn.Module, plant: PlantConfig,
                         config: ControllerConfig, validation: ValidationConfig, *, out_dir,
                         seed: int = 0, meta: dict | None = None, progress: bool = False
                         ) -> tuple[Controller, dict]:
    """Continue training ``controller`` through the frozen ``imitator`` of the changed plant with
    ``train_controller`` (``config`` gives the epochs and rate; the loss, horizon, initial-state
    ranges and held-out draws are the trainer's; its checkpoint and resume in ``out_dir``).

    Returns (model, metrics): ``holdout_loss_before``/``holdout_loss_after`` (on the imitator of
    the changed plant), ``epochs``, ``best_epoch`` (-1: the start was best), ``time_s``.
    """
    if config.mode != "regulation":
        raise TrainingError("adaptation fine-tunes regulation controllers only")
    result = train_controller(imitator, plant, config, validation, initial=controller,
                              out_dir=out_dir, seed=seed, meta=meta, progress=progress)
    return result.model, {"holdout_loss_before": result.history[0]["holdout_loss"],
                          "holdout_loss_after": result.best_holdout_loss,
                          "epochs": len(result.history) - 1, "best_epoch": result.best_epoch,
                          "time_s": result.train_time_s}


class _TorchPolicy:
    """A torch controller as a numpy callable for cosim.closed_loop: (batch, n_x) -> (batch, n_u)."""

    def __init__(self, model: Controller):
        self.model = model

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.model(torch.as_tensor(x, dtype=self.model.u_min.dtype)).numpy()


# ---------------------------------------------------------------------------------------------
# Closed-loop quality


def _quality(metrics: list[dict], bands) -> dict:
    """Test case (the first run) and the distribution over the others."""
    test, rest = metrics[0], metrics[1:]
    out = {"test_case": {"settling_time": test["settling_time"], "overshoot": test["overshoot"],
                         "iae": test["iae"]}}
    if rest:
        random = {"n": len(rest), "median_overshoot": float(np.median([m["overshoot"] for m in rest]))}
        for b in bands:
            s = np.array([m["settling_time"][band_label(b)] for m in rest])
            random[band_label(b)] = {
                "median": float(np.quantile(s, 0.5, method="inverted_cdf")),
                "p95": float(np.quantile(s, 0.95, method="inverted_cdf")),
                "share_unsettled": float(np.mean(~np.isfinite(s)))}
        out["random"] = random
    return out


def evaluate_controllers(fmu_path, plant: PlantConfig, controllers: Mapping[str, Callable],
                         x0s: np.ndarray, duration: float, bands=(0.02, 0.05)) -> dict:
    """Each controller (label -> callable) in closed loop with the FMU (``plant.parameters`` set)
    from the rows of ``x0s`` (the test case first); their ``_quality`` by label."""
    from cosim.closed_loop import run_closed_loop

    out = {}
    for label, ctl in controllers.items():
        result = run_closed_loop(fmu_path, plant, ctl, x0s, duration)
        out[label] = _quality(result.metrics(tuple(bands)), bands)
    return out


# ---------------------------------------------------------------------------------------------
# The whole adaptation


def record_variant(scenario: Scenario, fmu_path, overrides: Mapping[str, float], out_path, *,
                   client=None, progress: bool = False):
    """The scenario's excitation recorded on its FMU (``fmu_path``) with the parameters
    ``overrides`` set as start values (on ``client``'s workers, the FMU shipped, else the
    recorder's process pool) into ``out_path``. Returns (the variant's plant, the recording, its
    training pairs). Adaptation and robust training (training/robust.py) make their variants so."""
    from cosim.recording import make_pairs, record_excitation

    s = scenario
    plant = dataclasses.replace(s.plant, fmu=str(fmu_path),
                                parameters={**s.plant.parameters, **overrides})
    executor = None
    if client is not None:
        from cosim.cluster import ship_fmu

        plant = dataclasses.replace(plant, fmu=str(ship_fmu(client, fmu_path)))
        executor = client.get_executor(retries=s.sweep.retries, pure=False)
    recording = record_excitation(plant, s.excitation, out_path, seed=s.seed, scenario_hash=s.hash,
                                  executor=executor, progress=progress)
    pairs = make_pairs(recording, mode=s.imitator.mode, test_fraction=s.excitation.test_fraction,
                       seed=s.seed)
    return plant, recording, pairs


def _overrides_key(overrides: Mapping[str, float]) -> str:
    return ",".join(f"{k}={overrides[k]:g}" for k in sorted(overrides))


def adapt_plant(
    scenario: Scenario,
    overrides: Mapping[str, float],
    *,
    run_dir: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    imitator_epochs: int | None = None,
    controller_epochs: int | None = None,
    rate_factor: float = 0.3,
    n_random: int | None = None,
    client=None,
    progress: bool = True,
    sources: Mapping[str, str | os.PathLike] | None = None,
) -> AdaptationResult:
    """Adapt the scenario's trained networks to the plant with parameters ``overrides`` (FMU
    parameter name -> value, SI units).

    Reads ``sources`` (``{"imitator": .pt, "controller": .pt, "lqr": lqr.json}``; ``cosim adapt``
    takes them from the run's up-to-date stages, ``cosim.pipeline.read_run``), by default
    ``<run_dir>/imitator/imitator.pt``, ``<run_dir>/controller/controller.pt`` and ``lqr.json``
    (``run_dir`` default: the scenario's). Records the changed plant with the
    scenario's excitation (on ``client``, a ``distributed.Client``, the FMU shipped to its
    workers; else the recorder's process pool), fine-tunes the imitator for ``imitator_epochs``
    (default a fifth of ``imitator.epochs``) and then the controller through it for
    ``controller_epochs`` (default a third of ``controller.epochs``), both at ``rate_factor``
    times their learning rate, and runs on the changed FMU, from the test case and ``n_random``
    (default ``validation.n_random``) random initial states: the controller before and after,
    the scenario's LQR and the LQR redesigned for the changed plant. Writes into ``out_dir``
    (default ``<run_dir>/adapt/<overrides>``) ``recording.npz``, ``imitator.pt``,
    ``controller.pt``, ``controller.onnx`` and ``adaptation.json``.
    """
    from cosim.export.network import export_controller

    t_start = time.perf_counter()
    overrides = {str(k): float(v) for k, v in overrides.items()}
    if not overrides:
        raise ScenarioError("no parameter overrides: nothing to adapt to", "plant.parameters")
    s = scenario
    run_dir = Path(run_dir) if run_dir is not None else s.run_dir
    key = _overrides_key(overrides)
    out = Path(out_dir) if out_dir is not None else run_dir / "adapt" / key
    sources = _read_sources(run_dir, sources)
    fmu_path, model_info, plant = _changed_plant(s, overrides)
    _, recording, pairs = record_variant(s, fmu_path, overrides, out / "recording.npz",
                                         client=client, progress=progress)

    extra = {"overrides": overrides, "overrides_key": key, "scenario_hash": s.hash, "seed": s.seed,
             "source_sha256": hash_file(sources["imitator"])}
    tuned_imitator, imitator_metrics = _fine_tune_imitator_step(
        s, pairs, sources["imitator"], out, extra, imitator_epochs, rate_factor, progress)
    controller = load_controller(sources["controller"])
    tuned, controller_metrics = fine_tune_controller(
        controller, tuned_imitator, plant, dataclasses.replace(
            s.controller, epochs=int(controller_epochs or max(1, s.controller.epochs // 3)),
            learning_rate=rate_factor * s.controller.learning_rate),
        s.validation, out_dir=out, seed=s.seed,
        meta={**controller.info.get("meta", {}), "adaptation": {**extra, "imitator": imitator_metrics}},
        progress=progress)
    low, high = initial_ranges(plant, s.controller, s.validation)
    onnx_path = export_controller(tuned, out / "controller.onnx", input_ranges=[(low, high)],
                                  seed=s.seed, adaptation=overrides)

    comparison = _compare_on_changed_plant(s, plant, fmu_path, run_dir, sources, recording,
                                           controller, tuned, (low, high), n_random)
    report = {"format": FORMAT, "scenario": s.name, "scenario_hash": s.hash, "seed": s.seed,
              "overrides": overrides, "nominal": {k: s.plant.parameters.get(
                  k, model_info.variables[k].start) for k in overrides},
              "recording": {"runs": len(recording.runs), "pairs_train": int(len(pairs.x_train)),
                            "pairs_test": int(len(pairs.x_test))},
              "imitator": imitator_metrics, "controller": controller_metrics, **comparison,
              "duration": s.validation.duration, "versions": collect_versions(),
              "sources": {"imitator": str(sources["imitator"]),
                          "controller": str(sources["controller"])},
              "wall_s": time.perf_counter() - t_start}
    json_path = out / "adaptation.json"
    write_json(json_path, jsonable(report), indent=1, sort_keys=True)
    return AdaptationResult(overrides=overrides, out_dir=out, imitator_path=out / "imitator.pt",
                            controller_path=out / "controller.pt", controller_onnx=Path(onnx_path),
                            json_path=json_path, report=report)


def _read_sources(run_dir: Path, sources: Mapping[str, str | os.PathLike] | None) -> dict:
    """The imitator and controller checkpoints (they must exist) and the LQR file (may not)."""
    if sources is None:
        sources = {"imitator": run_dir / "imitator" / "imitator.pt",
                   "controller": run_dir / "controller" / "controller.pt",
                   "lqr": run_dir / "controller" / "lqr.json"}
    found = {"imitator": Path(sources["imitator"]), "controller": Path(sources["controller"]),
             "lqr": Path(sources["lqr"]) if sources.get("lqr") else None}
    for p in (found["imitator"], found["controller"]):
        if not p.is_file():
            raise TrainingError(f"checkpoint {p} not found: run `cosim train-controller` on the "
                                "scenario first")
    return found


def _changed_plant(s: Scenario, overrides: dict[str, float]):
    """(FMU path, its ModelInfo, the plant section with ``overrides`` added to its parameters);
    ScenarioError when an override names no parameter of the FMU."""
    from cosim.fmu import read_model, require_variables
    from cosim.plants import resolve_fmu

    fmu_path = resolve_fmu(s.plant.fmu, s.plant.fmi_version)
    model_info = read_model(fmu_path)
    for name in overrides:
        (var,) = require_variables(model_info, [name], f"plant.parameters.{name}")
        if var.causality != "parameter":
            raise ScenarioError(f"{name!r} has causality {var.causality!r}, expected 'parameter'",
                                f"plant.parameters.{name}")
    plant = dataclasses.replace(s.plant, fmu=str(fmu_path),
                                parameters={**s.plant.parameters, **overrides})
    return fmu_path, model_info, plant


def _fine_tune_imitator_step(s: Scenario, pairs, src_imitator: Path, out: Path, extra: dict,
                             epochs: int | None, rate_factor: float, progress: bool):
    """``fine_tune_imitator`` from the checkpoint ``src_imitator``, its structure's n_sat/n_lin
    and meta kept, for ``epochs`` (default a fifth of the first training's) at ``rate_factor``
    times its learning rate."""
    imitator = load_imitator(src_imitator)
    source = read_checkpoint(src_imitator, IMITATOR_FORMAT, "imitator")
    config = dataclasses.replace(s.imitator, epochs=int(epochs or max(1, s.imitator.epochs // 5)),
                                 learning_rate=rate_factor * s.imitator.learning_rate)
    return fine_tune_imitator(imitator, pairs, config, out_dir=out, n_sat=source["n_sat"],
                              n_lin=source["n_lin"], seed=s.seed,
                              meta={**source.get("meta", {}), "adaptation": extra},
                              progress=progress)


def _compare_on_changed_plant(s: Scenario, plant: PlantConfig, fmu_path: Path, run_dir: Path,
                              sources: dict, recording, controller: Controller, tuned: Controller,
                              ranges, n_random: int | None) -> dict:
    """The controller before and after, the scenario's LQR and the LQR redesigned for the changed
    plant, in closed loop with the changed FMU from the test case and ``n_random`` random states:
    the report's ``quality``, ``x0``, ``lqr_gain`` and ``lqr_gain_redesigned``."""
    from cosim.baseline import design_baseline
    from cosim.closed_loop import LinearController, draw_initial_states

    lqr_file = sources["lqr"]
    gain = np.asarray(json.loads(lqr_file.read_text())["K"]) if lqr_file and lqr_file.is_file() else \
        design_baseline(s.plant, s.baseline, s.validation, fmu_path=fmu_path,
                        recording=run_dir / "record" / "recording.npz").K
    gain_new = design_baseline(plant, s.baseline, s.validation, fmu_path=fmu_path,
                               recording=recording).K
    n_random = s.validation.n_random if n_random is None else int(n_random)
    low, high = ranges
    lo, hi = s.validation.random_min or low.tolist(), s.validation.random_max or high.tolist()
    x0s = np.vstack([np.asarray(s.validation.initial_state, dtype=float)[None, :],
                     draw_initial_states(lo, hi, n_random, s.seed)])
    u_min, u_max = plant.input_min, plant.input_max
    # ``plant`` names the original FMU here: the closed loops run in this process
    quality = evaluate_controllers(
        fmu_path, plant,
        {"before": _TorchPolicy(controller), "after": _TorchPolicy(tuned),
         "lqr": LinearController(gain, u_min, u_max),
         "lqr_redesigned": LinearController(gain_new, u_min, u_max)},
        x0s, s.validation.duration, s.validation.bands)
    return {"quality": quality, "x0": x0s.tolist(), "lqr_gain": np.atleast_2d(gain).tolist(),
            "lqr_gain_redesigned": gain_new.tolist()}


def format_adaptation(report: dict) -> str:
    """Before/after table of an adaptation report: settling (per band) and overshoot on the test
    case, median settling and share unsettled over the random initial states."""
    def fmt(v) -> str:
        return "inf" if v is None or v == math.inf else f"{v:.3g}"

    quality = report["quality"]
    bands = list(quality["before"]["test_case"]["settling_time"])
    head = "".join(f"{'test ' + b:>10}" for b in bands) + f"{'overshoot':>10}"
    if "random" in quality["before"]:
        head += "".join(f"{'median ' + b:>11}{'unsettled':>10}" for b in bands)
    lines = [f"changed plant: {_overrides_key(report['overrides'])}",
             f"imitator test MSE (normalized) {report['imitator']['test_loss_before']:.3g} -> "
             f"{report['imitator']['test_loss_after']:.3g}; controller held-out loss "
             f"{report['controller']['holdout_loss_before']:.4g} -> "
             f"{report['controller']['holdout_loss_after']:.4g}",
             f"{'':15}{head}"]
    for label, q in quality.items():
        t = q["test_case"]
        row = "".join(f"{fmt(t['settling_time'][b]):>10}" for b in bands)
        row += f"{100 * t['overshoot']:>9.1f}%"
        if "random" in q:
            row += "".join(f"{fmt(q['random'][b]['median']):>11}"
                           f"{100 * q['random'][b]['share_unsettled']:>9.1f}%" for b in bands)
        lines.append(f"{label:15}{row}")
    return "\n".join(lines)
