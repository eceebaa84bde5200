"""The pipeline's stages for a scenario that measures only its outputs (``plant.states`` empty,
output feedback: docs/design.md, "Output feedback"). ``cosim.pipeline`` runs these in place of
the stages of the same name; their inputs, files and manifests are the same stages'. Each takes
the run context, the stage folder and the stage's ``meta`` (provenance and units).

imitator: the delay-mode imitator of order ``imitator.order`` (0: the FMU's number of continuous
states), or with ``imitator.search`` the smallest order up to it that meets the target;
controller: the LQR of the linearized FMU, windows of FMU runs from the controller's start
states, the window controller; certify: not covered (written as uncertified); export: imitator
and controller ONNX (history input) and the controller FMU with its delay line; validate: the
network against the LQR with its Kalman observer, both from the same start and pre-roll.

Tracking (``controller.mode = "tracking"``): the controller stage trains u = nn(history, r)
(training/output_tracking.py) on the equilibrium map of the linear model, the export's ONNX takes
``history`` and ``reference`` and the controller FMU the measured outputs and ``<output>_ref``,
and the validation is the tracking one (``cosim.tracking.validate_tracking``: the reference
profile and the random step sequences) against the observer LQR in tracking form
(``TrackingObserverLQR``), from the same start and pre-roll.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from cosim.artifacts import write_json
from cosim.errors import ScenarioError
from cosim.output_feedback import (ObserverLQR, draw_windows, start_plant, trace_windows,
                                   window_coordinates, window_gain)

__all__ = ["WINDOW_ONNX", "window_order", "record_inputs", "add_closed_loop_runs",
           "run_imitator", "run_controller", "run_certify", "run_export", "run_validate"]

# A window controller's graph in double, checked against torch at 1e-10 rather than the float64
# default 1e-12: the check draws each window column on its own over the windows' box, which
# implies speeds far beyond any run (1e3 rad/s on the HydraulicDrive), so the first layer's
# pre-activations reach 1e4-1e5 and torch's and onnxruntime's double sums round differently
# there (measured 2.4e-13 of u on seed 2's controller, 1.3e-14 on the tracking one); a real
# mismatch is far larger (the float32 LeakyRelu slope was 1.6e-7).
WINDOW_ONNX = {"dtype": "float64", "tolerance": 1e-10}


def window_order(ctx) -> int:
    """The order n of the run's windows: the imitator's when it exists, else the scenario's
    ``imitator.order``, else the FMU's number of continuous states."""
    path = ctx.run_dir / "imitator" / "imitator.pt"
    if "imitator" in ctx.manifests and path.is_file():
        from cosim.training.imitator import load_imitator

        s = load_imitator(path).structure
        return s.n_state // s.n_output
    return ctx.scenario.imitator.order or len(ctx.model.states)


def _plants(ctx):
    """(the plant with its FMU file, the same with the FMU's states to start and record)."""
    plant = dataclasses.replace(ctx.scenario.plant, fmu=str(ctx.model.path))
    return plant, start_plant(plant, ctx.model)


def record_inputs(ctx) -> dict:
    """What the closed-loop runs of the record stage read besides the excitation: the LQR's
    design, the start states' box and the window order (empty without such runs)."""
    s = ctx.scenario
    if not s.excitation.closed_loop_runs:
        return {}
    from cosim.scenario import section_hash

    return {"baseline": section_hash(s.baseline), "order": s.imitator.order,
            "starts": [list(s.controller.initial_min), list(s.controller.initial_max)]}


def add_closed_loop_runs(ctx, recording, path: Path):
    """``recording`` plus ``excitation.closed_loop_runs`` dithered runs of the LQR with its
    deadbeat window observer (``record_lqr_runs``, order ``imitator.order`` or the FMU's number
    of states), saved to ``path``; runs of that kind already in it (a resumed stage) are
    replaced, not doubled."""
    from cosim.baseline import design_baseline
    from cosim.output_feedback import record_lqr_runs
    from cosim.recording import save_recording

    s = ctx.scenario
    e, cfg = s.excitation, s.controller
    if not e.closed_loop_runs:
        return recording
    plant, full = _plants(ctx)
    lqr = design_baseline(full, s.baseline, s.validation, fmu_path=ctx.model.path)
    runs = record_lqr_runs(ctx.model.path, full, lqr, list(plant.outputs),
                           s.imitator.order or len(ctx.model.states), n_runs=e.closed_loop_runs,
                           duration=e.duration, dither=e.closed_loop_dither,
                           low=cfg.initial_min, high=cfg.initial_max, seed=s.seed)
    kept = tuple(r for r in recording.runs if r.signal.get("kind") != "closed_loop")
    recording = dataclasses.replace(recording, runs=kept + tuple(runs))
    save_recording(recording, path)
    return recording


def run_imitator(ctx, d: Path, meta: dict) -> dict:
    from cosim.recording import load_recording, make_pairs
    from cosim.training.fidelity import evaluate_imitator
    from cosim.training.imitator import train_imitator
    from cosim.training.output_feedback import search_order

    s = ctx.scenario
    recording = load_recording(ctx.artifact("record", "recording.npz"))
    n_max = s.imitator.order or len(ctx.model.states)
    tables = []
    if s.imitator.search:
        found = search_order(recording, s.imitator, orders=range(1, n_max + 1),
                             n_sat=len(s.plant.limiters), out_dir=d,
                             test_fraction=s.excitation.test_fraction,
                             target=s.imitator.search_target, seed=s.seed, meta=meta,
                             progress=ctx.progress)
        shutil.copyfile(found["result"].path, d / "imitator.pt")
        result, order = found["result"], found["order"]
        judged = ("the linear part's worst free-run error on the held-out runs without limits, "
                  "in units of each run's range" if s.imitator.search_criterion ==
                  "linear_free_run" else "worst free-run NRMSE, held-out runs")
        tables.append({"title": "Order search: the smallest n that meets "
                                f"{s.imitator.search_target:g} ({judged}; an order not trained: "
                                "no imitator figures)",
                       "columns": ["n", "linear free run (no limits)", "structure", "test loss",
                                   "worst free-run NRMSE", "meets"],
                       "rows": [[r["order"], r["linear_free_run"], r["structure"], r["test_loss"],
                                 r["free_run"], "yes" if r["meets"] else "no"]
                                for r in found["table"]]})
        metrics = {**result.metrics, "order": order, "order_search": found["table"],
                   "search_met": found["met"]}
    else:
        order = n_max
        pairs = make_pairs(recording, mode="delay", n_delay=order,
                           test_fraction=s.excitation.test_fraction, seed=s.seed)
        # the free-run fine-tuning's key is its one-step source's bytes: the source is kept in
        # its own folder (as the order search's are), so that d/imitator.pt, the fine-tuned
        # copy, is never taken for it when the stage runs again in this folder
        result = train_imitator(pairs, s.imitator, n_sat=len(s.plant.limiters),
                                n_lin=max(order - len(s.plant.limiters), 1),
                                out_dir=d / f"order-{order}" if s.imitator.free_run_steps else d,
                                seed=s.seed, meta=meta, progress=ctx.progress)
        if s.imitator.free_run_steps:
            from cosim.training.free_run import fine_tune_free_run

            result = fine_tune_free_run(result, recording, pairs.train_runs,
                                        steps=s.imitator.free_run_steps,
                                        iterations=s.imitator.free_run_iterations, seed=s.seed,
                                        whole_iterations=s.imitator.free_run_whole_iterations)
            shutil.copyfile(result.path, d / "imitator.pt")
        metrics = {**result.metrics, "order": order}
    pairs = make_pairs(recording, mode="delay", n_delay=order,
                       test_fraction=s.excitation.test_fraction, seed=s.seed)
    fidelity = evaluate_imitator(result.model, recording, pairs.test_runs)
    names = list(s.plant.outputs)
    tables.insert(0, {"title": f"Delay-mode imitator of order {order} on held-out runs (NRMSE)",
                      "columns": ["category", "runs", *[f"one-step {n}" for n in names],
                                  *[f"free run {n}" for n in names]],
                      "rows": [[c, e["runs"], *[e["one_step"][n] for n in names],
                                *[e["free_run"][n] for n in names]]
                               for c, e in fidelity["categories"].items()]})
    # no Figs. 6-7: plot_fidelity draws state-mode imitators; the table holds the figures
    return {"metrics": metrics, "fidelity": fidelity, "tables": tables,
            "artifacts": {"imitator checkpoint": "imitator.pt"}}


def _start_states(cfg, n: int, seed: int, stream: int) -> np.ndarray:
    lo, hi = np.asarray(cfg.initial_min, dtype=float), np.asarray(cfg.initial_max, dtype=float)
    return lo + (hi - lo) * np.random.default_rng([seed, stream]).random((n, lo.size))


def _training_windows(ctx, plant, full, lqr, c, order: int) -> tuple[list[np.ndarray], np.ndarray]:
    """([training windows, held-out windows], traced windows) of an output controller: the FMU's
    windows from start states in the controller's box through the pre-roll, and for the warm
    start's fit the windows the deadbeat observer LQR meets along its own FMU runs."""
    s, cfg, outputs = ctx.scenario, ctx.scenario.controller, list(plant.outputs)
    starts = _start_states(cfg, cfg.n_train, s.seed, 0x0F)
    windows = [draw_windows(ctx.model.path, full, x0, outputs, order)
               for x0 in (starts, _start_states(cfg, cfg.n_holdout, s.seed, 0xF0))]
    deadbeat = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, outputs, order, plant.input_min,
                           plant.input_max, observer="deadbeat")
    return windows, trace_windows(ctx.model.path, full, deadbeat, starts, cfg.horizon, every=5)


def run_controller(ctx, d: Path, meta: dict) -> dict:
    from cosim.baseline import design_baseline
    from cosim.training.imitator import limit_threads, load_imitator
    from cosim.training.output_feedback import train_output_controller

    s = ctx.scenario
    if s.controller.mode == "tracking":
        return _run_tracking_controller(ctx, d, meta)
    plant, full = _plants(ctx)
    outputs = list(plant.outputs)
    order = window_order(ctx)
    lqr = design_baseline(full, s.baseline, s.validation, fmu_path=ctx.model.path)
    c = np.eye(len(full.states))[[full.states.index(v) for v in outputs]]
    write_json(d / "lqr.json", {**lqr.to_dict(), "c": c.tolist(), "outputs": outputs,
                                "order": order, "states": list(full.states)})
    cfg = s.controller
    windows, traced = _training_windows(ctx, plant, full, lqr, c, order)
    with limit_threads(1):
        start = _reconstructed_start(ctx, d, meta, full, lqr, c, order)
        result = train_output_controller(
            load_imitator(ctx.artifact("imitator", "imitator.pt")), plant, cfg, s.validation,
            outputs=outputs, order=order, windows=windows[0], holdout=windows[1],
            window_gain=window_gain(lqr.K, lqr.ad, lqr.bd, c, order), distill=traced,
            coordinates=window_coordinates(lqr.ad, lqr.bd, c, order), out_dir=d, seed=s.seed,
            meta=meta, progress=ctx.progress, **start)
    both = np.vstack([*windows, traced])
    write_json(d / "windows.json", {"low": both.min(0).tolist(), "high": both.max(0).tolist()})
    return {"lqr_gain": lqr.K.tolist(), "order": order, "best_epoch": result.best_epoch,
            "best_holdout_loss": result.best_holdout_loss,
            "warm_start_error": result.warm_start_error, "train_time_s": result.train_time_s,
            "tables": [{"title": f"LQR of the FMU's states {list(full.states)} (with a Kalman "
                                 f"observer on the window of order {order} in validation)",
                        "columns": ["", *full.states],
                        "rows": [[f"K[{i}]", *row] for i, row in enumerate(lqr.K.tolist())]}],
            "artifacts": {"controller checkpoint": "controller.pt", "LQR design": "lqr.json"}}


def _reconstructed_start(ctx, d: Path, meta: dict, full, lqr, c, order: int) -> dict:
    """``controller.start = "reconstruction"``: the full-state controller trained from the
    recording's reconstructed states (in ``d/start``) and the window observer M to compose it
    with, as ``train_output_controller`` takes them; ``{}`` for the warm start."""
    s = ctx.scenario
    if s.controller.start != "reconstruction":
        return {}
    from cosim.output_feedback import window_observer
    from cosim.recording import load_recording
    from cosim.training.output_feedback import train_reconstructed_start

    m = window_observer(lqr.ad, lqr.bd, c, order)
    model = None
    if s.controller.reconstruction == "filter":
        if not lqr.a.shape[1]:
            raise ScenarioError("the filter reconstruction needs a continuous linear model (the "
                                "identified one has none): use 'window'",
                                "controller.reconstruction")
        model = (lqr.a, lqr.b, c)
    controller = train_reconstructed_start(
        load_recording(ctx.artifact("record", "recording.npz")), m, order, full, s.imitator,
        s.controller, s.validation, lqr_gain=lqr.K, model=model, out_dir=d / "start",
        test_fraction=s.excitation.test_fraction, seed=s.seed, meta=meta, progress=ctx.progress)
    return {"state_controller": controller, "observer": m}


def run_certify(ctx, d: Path, meta: dict) -> dict:
    from cosim.certification import uncertified

    return uncertified(d, "output feedback: the certificate covers loops on the full state",
                       {"meta": meta})


def run_export(ctx, d: Path, meta: dict) -> dict:
    from cosim.export.controller_fmu import export_controller_fmu
    from cosim.export.network import export_controller, export_imitator
    from cosim.training.controller import load_controller
    from cosim.training.imitator import load_imitator

    s = ctx.scenario
    if s.controller.mode == "tracking":
        return _run_tracking_export(ctx, d, meta)
    units = meta.get("units", {})
    export_imitator(load_imitator(ctx.artifact("imitator", "imitator.pt")), d / "imitator.onnx",
                    units=units, seed=s.seed)
    box = json.loads(ctx.artifact("controller", "windows.json").read_text())
    low, high = np.asarray(box["low"]), np.asarray(box["high"])
    export_controller(load_controller(ctx.artifact("controller", "controller.pt")),
                      d / "controller.onnx", units=units, input_ranges=[(low, high)],
                      seed=s.seed, **WINDOW_ONNX)
    n_y = len(s.plant.outputs)
    export_controller_fmu(d / "controller.onnx", d / "NeuralController.fmu",
                          fmi_version=s.export.fmi_version, input_ranges=(low[:n_y], high[:n_y]),
                          seed=s.seed, n_check=2000)
    return {"artifacts": {"imitator ONNX": "imitator.onnx", "controller ONNX": "controller.onnx",
                          "controller FMU": "NeuralController.fmu"}}


def run_validate(ctx, d: Path, meta: dict) -> dict:
    from cosim.closed_loop import validate_closed_loop

    s = ctx.scenario
    if s.controller.mode == "tracking":
        return _run_tracking_validate(ctx, d, meta)
    _, full = _plants(ctx)
    lqr = json.loads(ctx.artifact("controller", "lqr.json").read_text())
    order = lqr["order"]
    baseline = ObserverLQR(lqr["K"], lqr["ad"], lqr["bd"], lqr["c"], lqr["outputs"], order,
                           s.plant.input_min, s.plant.input_max)
    start = _pre_roll_words(full, order)
    result = validate_closed_loop(ctx.model.path, full, s.validation,
                                  ctx.artifact("export", "controller.onnx"), baseline, d,
                                  controller_config=s.controller, seed=s.seed,
                                  meta={**meta, "start": start}, progress=ctx.progress)
    test = result["test_case"]
    return {"comparison_title": f"Test case from {test['x0']} ({start}): output-feedback network "
                                "vs LQR with a Kalman observer on the FMU",
            "comparison": {"network": test["network"], "LQR + observer": test["lqr"]},
            "settling_ratio": test["settling_ratio"], "start": start,
            "random_summary": result["random"].get("summary") or {},
            "figures": [{"file": "closed_loop.png",
                         "caption": "Closed loop on the FMU from the test case: output-feedback "
                                    "network vs LQR with a Kalman observer"}],
            "artifacts": {"validation metrics": "validation.json",
                          "closed-loop trajectories": "validation.npz",
                          "closed-loop plot": "closed_loop.png"}}


# tracking (controller.mode = "tracking"): u = nn(history, r) against the observer LQR in
# tracking form ---------------------------------------------------------------------------------


def _pre_roll_words(full, order: int) -> str:
    return (f"the FMU's states {list(full.states)} set, then a pre-roll of {order - 1} samples "
            "of u = 0 (the first window); settling counted from t = 0")


def _run_tracking_controller(ctx, d: Path, meta: dict) -> dict:
    """The tracking window controller: the equilibrium map of the linear model on the FMU's
    states (``lqr.json`` gets ``x_gain``/``u_gain`` and the window's ``window_x_gain``), the
    start windows and the observer LQR's traced windows as in regulation, the training of
    training/output_tracking.py; ``windows.json`` the box of the windows it meets, shifted over
    the reference range, and that range."""
    from cosim.baseline import design_baseline
    from cosim.output_feedback import window_equilibrium
    from cosim.tracking import tracking_equilibrium
    from cosim.training.imitator import limit_threads, load_imitator
    from cosim.training.output_tracking import train_output_tracking_controller

    s = ctx.scenario
    plant, full = _plants(ctx)
    outputs, cfg = list(plant.outputs), s.controller
    order = window_order(ctx)
    lqr = design_baseline(full, s.baseline, s.validation, fmu_path=ctx.model.path)
    if not lqr.a.shape[1]:
        raise ScenarioError("tracking needs the equilibrium map of a continuous linear model (the "
                            "identified one has none): baseline.linear_model = 'linearize' or "
                            "'given'", "baseline.linear_model")
    c = np.eye(len(full.states))[[full.states.index(v) for v in outputs]]
    x_gain, u_gain = tracking_equilibrium(lqr.a, lqr.b, [full.states.index(v) for v in outputs])
    w_gain = window_equilibrium(x_gain, u_gain, c, order)
    write_json(d / "lqr.json", {**lqr.to_dict(), "c": c.tolist(), "outputs": outputs,
                                "order": order, "states": list(full.states),
                                "x_gain": x_gain.tolist(), "u_gain": u_gain.tolist(),
                                "window_x_gain": w_gain.tolist()})
    windows, traced = _training_windows(ctx, plant, full, lqr, c, order)
    with limit_threads(1):
        result = train_output_tracking_controller(
            load_imitator(ctx.artifact("imitator", "imitator.pt")), plant, cfg, s.validation,
            outputs=outputs, order=order, windows=windows[0], holdout=windows[1],
            window_x_gain=w_gain, u_gain=u_gain,
            window_gain=window_gain(lqr.K, lqr.ad, lqr.bd, c, order), distill=traced,
            coordinates=window_coordinates(lqr.ad, lqr.bd, c, order), out_dir=d, seed=s.seed,
            meta=meta, progress=ctx.progress)
    both = np.vstack([*windows, traced])
    # W r over the box of references: each column's extremes at one end of each r's range
    ends = w_gain * cfg.reference_min, w_gain * cfg.reference_max
    write_json(d / "windows.json", {
        "low": (both.min(0) + np.minimum(*ends).sum(1)).tolist(),
        "high": (both.max(0) + np.maximum(*ends).sum(1)).tolist(),
        "reference_low": [cfg.reference_min] * len(outputs),
        "reference_high": [cfg.reference_max] * len(outputs)})
    eq = result.equilibria
    return {"lqr_gain": lqr.K.tolist(), "x_gain": x_gain.tolist(), "u_gain": u_gain.tolist(),
            "order": order, "best_epoch": result.best_epoch,
            "best_holdout_loss": result.best_holdout_loss,
            "warm_start_error": result.warm_start_error, "train_time_s": result.train_time_s,
            "equilibria": eq,
            "tables": [{"title": f"LQR of the FMU's states {list(full.states)} (in tracking form "
                                 "with a Kalman observer on the window of order "
                                 f"{order} in validation)",
                        "columns": ["", *full.states],
                        "rows": [[f"K[{i}]", *row] for i, row in enumerate(lqr.K.tolist())]},
                       {"title": f"Tracking equilibria: steady input from the linear model and "
                                 f"from the imitator's fixed point with {outputs[0]} = r",
                        "columns": [f"r ({outputs[0]})",
                                    *[f"u_r {n} linear" for n in plant.inputs],
                                    *[f"u_r {n} imitator" for n in plant.inputs], "residual"],
                        "rows": [[r, *ul, *ui, res] for r, ul, ui, res in zip(
                            eq["reference"], eq["u_linear"], eq["u"], eq["residual"])]}],
            "artifacts": {"controller checkpoint": "controller.pt", "LQR design": "lqr.json"}}


def _run_tracking_export(ctx, d: Path, meta: dict) -> dict:
    """Imitator and controller ONNX (inputs ``history`` and ``reference``) and the controller
    FMU (inputs the measured outputs, then ``<output>_ref``; its delay line), the parity checks
    on the box of ``windows.json``."""
    from cosim.export.controller_fmu import export_controller_fmu
    from cosim.export.network import export_controller, export_imitator
    from cosim.training.imitator import load_imitator
    from cosim.training.tracking import load_tracking_controller

    s = ctx.scenario
    units = meta.get("units", {})
    export_imitator(load_imitator(ctx.artifact("imitator", "imitator.pt")), d / "imitator.onnx",
                    units=units, seed=s.seed)
    box = json.loads(ctx.artifact("controller", "windows.json").read_text())
    low, high = np.asarray(box["low"]), np.asarray(box["high"])
    r_low, r_high = np.asarray(box["reference_low"]), np.asarray(box["reference_high"])
    export_controller(load_tracking_controller(ctx.artifact("controller", "controller.pt")),
                      d / "controller.onnx", units=units,
                      input_ranges=[(low, high), (r_low, r_high)], seed=s.seed, **WINDOW_ONNX)
    n_y = len(s.plant.outputs)
    export_controller_fmu(d / "controller.onnx", d / "NeuralController.fmu",
                          fmi_version=s.export.fmi_version,
                          input_ranges=(np.concatenate([low[:n_y], r_low]),
                                        np.concatenate([high[:n_y], r_high])),
                          seed=s.seed, n_check=2000)
    return {"artifacts": {"imitator ONNX": "imitator.onnx", "controller ONNX": "controller.onnx",
                          "controller FMU": "NeuralController.fmu"}}


def _run_tracking_validate(ctx, d: Path, meta: dict) -> dict:
    """The tracking validation on the FMU (the reference profile, the random step sequences) of
    the network against the observer LQR in tracking form, u = clip(-K (x_hat - X r) + U r),
    both from the same start and pre-roll."""
    from cosim.output_feedback import TrackingObserverLQR
    from cosim.tracking import tracking_summary, validate_tracking

    s = ctx.scenario
    _, full = _plants(ctx)
    lqr = json.loads(ctx.artifact("controller", "lqr.json").read_text())
    order = lqr["order"]
    baseline = TrackingObserverLQR(lqr["K"], lqr["ad"], lqr["bd"], lqr["c"], lqr["outputs"],
                                   order, s.plant.input_min, s.plant.input_max,
                                   x_gain=lqr["x_gain"], u_gain=lqr["u_gain"])
    start = _pre_roll_words(full, order)
    words = "the LQR with a Kalman observer in tracking form"
    result = validate_tracking(ctx.model.path, full, s.validation, s.controller,
                               ctx.artifact("export", "controller.onnx"), baseline, d,
                               seed=s.seed, meta={**meta, "start": start},
                               baseline="LQR + Kalman observer")
    summary = tracking_summary(result, full, s.validation.bands)
    summary.update(
        start=start,
        comparison_title=summary["comparison_title"].replace("tracking LQR", words),
        section_title=f"Tracking with output feedback on the FMU: network vs {words} ({start})")
    summary["figures"][0]["caption"] = summary["figures"][0]["caption"].replace(
        "tracking LQR", words)
    return summary
