"""The cosim chain record -> imitator -> controller -> certify -> export -> validate -> report.

Each stage is a ``cosim.stages.Stage``: its inputs name the scenario sections it uses (the plant's
FMU by content), the seed and the outputs of the stages upstream, so that ``run_pipeline`` skips
what is up to date, reruns what changed and resumes an interrupted stage (both trainers, the
imitator's and the controller's, continue from the checkpoint of their last finished epoch).
Manifests, markers and the rules of skipping live in ``cosim/stages.py``; ``read_run`` reads a
finished run back through them (``cosim sweep``, ``cosim adapt``).

The stages import ``training`` and ``export`` only inside their run functions, so importing this
module stays light (no torch, fmpy or onnxruntime).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Callable

from cosim import __version__
from cosim import aggregation
from cosim.aggregation import aggregated_inputs, final_network
from cosim.artifacts import collect_versions, write_json
from cosim.errors import ScenarioError, TrainingError
from cosim.feasibility import check_scenario
from cosim.scenario import Scenario, load_scenario, section_hash
from cosim.stages import RunContext, RunResult, Stage, StageResult, read_finished, run_stages

__all__ = ["STAGE_NAMES", "default_stages", "run_pipeline", "read_run", "run_record",
           "run_imitator", "run_controller", "run_certify", "run_export", "run_validate",
           "run_report"]


STAGE_NAMES = ("record", "imitator", "controller", "certify", "export", "validate", "report")
# The controller graph in double: the controller FMU and the native validation loop compute it in
# double, so onnxruntime, the FMU and the validation are the same arithmetic (the two loops agree
# to 1e-9 on the states), checked against torch at the float64 default (1e-12).
CONTROLLER_ONNX = {"dtype": "float64"}


def _plant_inputs(ctx: RunContext) -> dict:
    """What every stage touching the plant reads: its section (the FMU by content, not by path,
    so that moving the project keeps the run valid), the FMU's hash and the cosim version."""
    plant = dataclasses.replace(ctx.scenario.plant, fmu="")
    # The cosim version stands for the code of the stages: an upgrade redoes the run.
    return {"plant": section_hash(plant), "fmu_sha256": ctx.model.sha256,
            "cosim": __version__}


def _section(ctx: RunContext, name: str) -> str:
    return section_hash(getattr(ctx.scenario, name))


def _meta(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {"scenario": s.name, "scenario_hash": s.hash, "seed": s.seed, "ts": s.plant.ts,
            "fmu_sha256": ctx.model.sha256, "versions": collect_versions()}


def _resolved_plant(ctx: RunContext):
    """The plant section with ``fmu`` the resolved FMU file."""
    return dataclasses.replace(ctx.scenario.plant, fmu=str(ctx.model.path))


def _units(ctx: RunContext) -> dict[str, str]:
    model = ctx.model
    p = ctx.scenario.plant
    return {n: model.variables[n].unit for n in (*p.inputs, *p.states, *p.outputs)}


# record ------------------------------------------------------------------------------------------


def _record_inputs(ctx: RunContext) -> dict:
    inputs = {**_plant_inputs(ctx), "excitation": _section(ctx, "excitation"),
              "seed": ctx.scenario.seed}
    if not ctx.scenario.plant.states:
        from cosim import output_stages

        inputs.update(output_stages.record_inputs(ctx))
    return inputs


def _record_run(ctx: RunContext, d: Path) -> dict:
    from cosim.recording import balance_report, plot_coverage, record_excitation

    s = ctx.scenario
    # Our own folder is cleared before a fresh run, so the recorder's reuse only ever finds a
    # recording of these very inputs (a resumed run).
    recording = record_excitation(_resolved_plant(ctx), s.excitation, d / "recording.npz",
                                  seed=s.seed, scenario_hash=s.hash, progress=ctx.progress)
    if not s.plant.states:
        from cosim import output_stages

        recording = output_stages.add_closed_loop_runs(ctx, recording, d / "recording.npz")
    plot_coverage(recording, d / "coverage.png")
    balance = balance_report(recording)
    total = sum(v["samples"] for v in balance["counts"].values()) or 1
    rows = [[c, v["runs"], v["samples"], 100.0 * v["samples"] / total,
             balance["problems"].get(c, "")] for c, v in balance["counts"].items()]
    return {
        "runs": len(recording.runs),
        "balance": {k: balance[k] for k in ("counts", "target_samples", "problems", "unreachable")},
        "tables": [{"title": f"Category balance of the excitation runs (target "
                             f"{balance['target_samples']:.0f} samples per category)",
                    "columns": ["category", "runs", "samples", "share (%)", "problem"],
                    "rows": rows}],
        "figures": [{"file": "coverage.png",
                     "caption": "Coverage: range of each state visited per category, with the "
                                "limiter bounds"}],
        "artifacts": {"dataset": "recording.npz", "coverage plot": "coverage.png"},
    }


# imitator ----------------------------------------------------------------------------------------


def _imitator_inputs(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {**_plant_inputs(ctx), "imitator": _section(ctx, "imitator"),
            "test_fraction": s.excitation.test_fraction, "seed": s.seed,
            "record": ctx.outputs_hash("record")}


def _imitator_pairs(ctx: RunContext):
    from cosim.recording import load_recording, make_pairs

    s = ctx.scenario
    recording = load_recording(ctx.artifact("record", "recording.npz"))
    pairs = make_pairs(recording, mode=s.imitator.mode, test_fraction=s.excitation.test_fraction,
                       seed=s.seed)
    return recording, pairs


def _imitator_run(ctx: RunContext, d: Path) -> dict:
    from cosim.training.fidelity import evaluate_imitator, fit_imitator, plot_fidelity

    s = ctx.scenario
    recording, pairs = _imitator_pairs(ctx)
    # Eq. 7 counts one saturated coordinate per limiter and a linear one for every other state.
    n_sat = len(s.plant.limiters)
    n_lin = max(len(s.plant.states) - n_sat, 0)
    result = fit_imitator(pairs, s.imitator, n_sat=n_sat, n_lin=n_lin, out_dir=d, seed=s.seed,
                          meta={**_meta(ctx), "units": _units(ctx)}, progress=ctx.progress,
                          recording=recording)
    fidelity = evaluate_imitator(result.model, recording, pairs.test_runs)
    figures = plot_fidelity(result.model, recording, pairs.test_runs, d)
    captions = {"fidelity-linear.png": "Fig. 6: FMU (solid) and imitator free run (dashed) "
                                       "without reaching the limiters (a held-out run)",
                "fidelity-limiters.png": "Fig. 7: FMU (solid) and imitator free run (dashed) "
                                         "reaching the limiters (a held-out run)"}
    names = list(s.plant.states)
    rows = []
    for cat, entry in fidelity["categories"].items():
        rows.append([cat, entry["runs"]] + [entry["one_step"][n] for n in names]
                    + [entry["free_run"][n] for n in names])
    columns = (["category", "runs"] + [f"one-step {n}" for n in names]
               + [f"free run {n}" for n in names])
    tables = [{"title": "Imitator error on held-out runs (NRMSE: RMS error / range)",
               "columns": columns, "rows": rows}]
    warns = []
    if result.metrics.get("search") and not result.metrics.get("search_met", True):
        best = min(r["error"] for r in result.metrics["search"])
        text = (f"the imitator's structure search missed its target: the best worst free-run NRMSE "
                f"is {best:.4g} > imitator.search_target {s.imitator.search_target:g} after "
                f"{len(result.metrics['search'])} structures")
        if s.imitator.require_target:
            raise TrainingError(text + " (imitator.require_target = true)")
        warnings.warn(text, UserWarning, stacklevel=2)
        warns.append(text)
    if result.metrics.get("search"):
        tables.append({
            "title": "Structure search: grown from the eq. 7 minimum until the worst free-run "
                     f"NRMSE on held-out runs is at most {s.imitator.search_target:g}",
            "columns": ["structure", "parameters", "epochs", "test loss", "worst free-run NRMSE",
                        "meets"],
            "rows": [[r["structure"], r["parameters"], r["epochs"], r["test_loss"], r["error"],
                      "yes" if r["meets"] else "no"] for r in result.metrics["search"]]})
    return {
        "metrics": result.metrics,
        "warnings": warns,
        "fidelity": fidelity,
        "tables": tables,
        "figures": [{"file": Path(f).name, "caption": captions.get(Path(f).name, Path(f).name)}
                    for f in figures],
        "artifacts": {"imitator checkpoint": Path(result.path).name},
    }


# controller --------------------------------------------------------------------------------------


def _controller_inputs(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {**_plant_inputs(ctx), "controller": _section(ctx, "controller"),
            "baseline": _section(ctx, "baseline"), "validation": _section(ctx, "validation"),
            "seed": s.seed, "imitator": ctx.outputs_hash("imitator"),
            **({"robust_spread": section_hash([s.sweep.spread_percent, s.sweep.range_min,
                                               s.sweep.range_max])} if s.controller.robust else {})}


def _controller_run(ctx: RunContext, d: Path) -> dict:
    from cosim.baseline import design_baseline
    from cosim.identification import identification_tables
    from cosim.training.controller import train_controller
    from cosim.training.imitator import limit_threads, load_imitator

    s = ctx.scenario
    lqr = design_baseline(s.plant, s.baseline, s.validation, fmu_path=ctx.model.path,
                          recording=ctx.artifact("record", "recording.npz"))
    if s.controller.mode == "tracking":
        return _tracking_controller_run(ctx, d, lqr)
    write_json(d / "lqr.json", lqr.to_dict())
    imitator = load_imitator(ctx.artifact("imitator", "imitator.pt"))
    # One torch thread, as the imitator trains: with tiny networks a second thread that waits for
    # a busy core made this stage five times slower on the 2-core machine (4.4 s against 23 s).
    # robust: the nominal controller in nominal/, the robust one trained on from it is the stage's
    nominal = d / "nominal" if s.controller.robust else d
    with limit_threads(1):
        result = train_controller(imitator, s.plant, s.controller, s.validation, lqr_gain=lqr.K,
                                  out_dir=nominal, seed=s.seed,
                                  meta={**_meta(ctx), "units": _units(ctx)}, progress=ctx.progress)
    robust = {}
    if s.controller.robust:
        from cosim.training.robust import run_robust_stage

        robust = run_robust_stage(s, ctx.model.path, ctx.artifact("imitator", "imitator.pt"),
                                  nominal / "controller.pt", d, lqr_gain=lqr.K,
                                  progress=ctx.progress)
    return {
        "lqr_gain": lqr.K.tolist(),
        "best_epoch": result.best_epoch,
        "best_holdout_loss": result.best_holdout_loss,
        "warm_start_error": result.warm_start_error,
        "train_time_s": result.train_time_s,
        "linear_model": lqr.linear_model,
        "tables": [{"title": "LQR baseline (designed on the "
                             f"{_MODEL_WORDS.get(lqr.linear_model, lqr.linear_model)} linear "
                             "model, limiters ignored)",
                    "columns": ["", *s.plant.states],
                    "rows": [[f"K[{i}]", *row] for i, row in enumerate(lqr.K.tolist())]}]
        + identification_tables(lqr, s.plant) + ([robust["table"]] if robust else []),
        **({"robust": robust["robust"]} if robust else {}),
        "artifacts": {"controller checkpoint": "controller.pt", "LQR design": "lqr.json"},
    }


def _tracking_controller_run(ctx: RunContext, d: Path, lqr) -> dict:
    """The tracking controller: the equilibrium map x_r = X r, u_r = U r from the linear model
    (``lqr.json`` gets ``x_gain``/``u_gain`` for the tracking LQR), trained on reference profiles."""
    from cosim.tracking import tracking_equilibrium
    from cosim.training.imitator import limit_threads, load_imitator
    from cosim.training.tracking import train_tracking_controller

    s = ctx.scenario
    x_gain, u_gain = tracking_equilibrium(lqr.a, lqr.b, [s.plant.states.index(n)
                                                         for n in s.plant.outputs])
    write_json(d / "lqr.json", {**lqr.to_dict(), "x_gain": x_gain.tolist(),
                                "u_gain": u_gain.tolist()})
    imitator = load_imitator(ctx.artifact("imitator", "imitator.pt"))
    with limit_threads(1):
        result = train_tracking_controller(
            imitator, s.plant, s.controller, s.validation, lqr_gain=lqr.K, x_gain=x_gain,
            u_gain=u_gain, out_dir=d, seed=s.seed, meta={**_meta(ctx), "units": _units(ctx)},
            progress=ctx.progress)
    eq = result.equilibria
    y_name = s.plant.outputs[0]
    return {
        "lqr_gain": lqr.K.tolist(), "x_gain": x_gain.tolist(), "u_gain": u_gain.tolist(),
        "best_epoch": result.best_epoch, "best_holdout_loss": result.best_holdout_loss,
        "warm_start_error": result.warm_start_error, "train_time_s": result.train_time_s,
        "equilibria": eq,
        "tables": [
            {"title": "LQR baseline (designed on the linear model, limiters ignored)",
             "columns": ["", *s.plant.states],
             "rows": [[f"K[{i}]", *row] for i, row in enumerate(lqr.K.tolist())]},
            {"title": f"Tracking equilibria: steady input from the linear model and from the "
                      f"imitator's fixed point with {y_name} = r",
             "columns": [f"r ({y_name})", *[f"u_r {n} linear" for n in s.plant.inputs],
                         *[f"u_r {n} imitator" for n in s.plant.inputs],
                         *[f"{n} imitator" for n in s.plant.states], "residual"],
             "rows": [[r, *ul, *ui, *xi, res] for r, ul, ui, xi, res in zip(
                 eq["reference"], eq["u_linear"], eq["u"], eq["x"], eq["residual"])]},
            {"title": "Tracking controller training",
             "columns": ["best epoch", "held-out loss", "warm-start error", "training time (s)"],
             "rows": [[result.best_epoch, result.best_holdout_loss, result.warm_start_error,
                       result.train_time_s]]}],
        "artifacts": {"controller checkpoint": Path(result.path).name, "LQR design": "lqr.json"},
    }


_MODEL_WORDS = {"identify": "identified", "linearize": "linearized", "given": "given"}


# certify -----------------------------------------------------------------------------------------


def _certify_inputs(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {**_plant_inputs(ctx), "certificate": _section(ctx, "certificate"),
            "validation_duration": s.validation.duration, "seed": s.seed,
            "record": ctx.outputs_hash("record"), "imitator": ctx.outputs_hash("imitator"),
            "controller": ctx.outputs_hash("controller"), **aggregated_inputs(ctx)}


def _certify_run(ctx: RunContext, d: Path) -> dict:
    from cosim.certificate import CertificateError, loop_from_models
    from cosim.certification import certify_and_check, uncertified
    from cosim.training.tracking import load_any_controller
    from cosim.training.imitator import load_imitator
    from cosim.training.rollout import limiter_bounds

    s = ctx.scenario
    controller = load_any_controller(final_network(ctx, "controller.pt"))
    imitator = load_imitator(final_network(ctx, "imitator.pt"))
    # the loop the controller was trained in: the predicted states clamped as in its rollouts
    lower = upper = None
    if s.controller.clamp_limiters:
        lower, upper = (b.numpy() for b in limiter_bounds(s.plant))
    try:
        loop = loop_from_models(controller, imitator, lower=lower, upper=upper,
                                state_names=s.plant.states)
    except CertificateError as err:
        # a loop the method does not cover (a tanh controller, say) is reported, not fatal
        return uncertified(d, str(err), {"meta": _meta(ctx)})
    _, pairs = _imitator_pairs(ctx)
    return certify_and_check(loop, _resolved_plant(ctx), s.certificate, ctx.model.path, d,
                             seed=s.seed, duration=s.certificate.duration or s.validation.duration,
                             scale=controller.state_scale.numpy(),
                             held_out=(pairs.x_test, pairs.y_test), meta=_meta(ctx),
                             units=_units(ctx))


# export ------------------------------------------------------------------------------------------


def _export_inputs(ctx: RunContext) -> dict:
    from cosim.contract import CONTRACT_VERSION

    inputs = {**_plant_inputs(ctx), "imitator": ctx.outputs_hash("imitator"),
              "controller": ctx.outputs_hash("controller"), "export": _section(ctx, "export"),
              "contract": CONTRACT_VERSION, **aggregated_inputs(ctx)}
    if "certify" in ctx.manifests:
        inputs["certify"] = ctx.outputs_hash("certify")
    return inputs


def _certificate(ctx: RunContext) -> dict | None:
    """The plant's certified set {x' P x <= c} for ``cosim.certificate`` (docs/design.md), when
    the certify stage ran and certified a set of the plant: none where the loop is uncertified
    or the plant's sampled error leaves no level (c = 0, though the imitator loop's holds)."""
    if "certify" not in ctx.manifests:
        return None
    doc = json.loads(ctx.artifact("certify", "certificate.json").read_text())
    if "P" not in doc or not doc["c"] > 0:
        return None
    return {"P": doc["P"], "c": doc["c"], "states": doc["state_names"],
            "spectral_radius": doc["imitator_loop"]["spectral_radius"]}


def _export_run(ctx: RunContext, d: Path) -> dict:
    import numpy as np

    from cosim.export.controller_fmu import export_controller_fmu
    from cosim.export.network import export_controller, export_imitator
    from cosim.training.controller import initial_ranges
    from cosim.training.tracking import load_any_controller
    from cosim.training.imitator import load_imitator

    s = ctx.scenario
    units = _units(ctx)
    export_imitator(load_imitator(final_network(ctx, "imitator.pt")), d / "imitator.onnx",
                    units=units, seed=s.seed)
    controller = load_any_controller(final_network(ctx, "controller.pt"))
    low, high = initial_ranges(s.plant, s.controller, s.validation)
    ranges = [(low, high)]
    if s.controller.mode == "tracking":
        # the contract's second input reference (batch, n_y): the FMU's <output>_ref
        ranges = controller.input_ranges(factor=1.0)
    export_controller(controller, d / "controller.onnx", units=units, input_ranges=ranges,
                      seed=s.seed, certificate=_certificate(ctx), **CONTROLLER_ONNX)
    if s.controller.robust:  # the nominal one too, for the sweep's side-by-side
        export_controller(load_any_controller(ctx.artifact("controller", "nominal/controller.pt")),
                          d / "nominal-controller.onnx", units=units, input_ranges=ranges,
                          seed=s.seed, **CONTROLLER_ONNX)
    fmu_ranges = (low, high) if len(ranges) == 1 else tuple(
        np.concatenate([r[i] for r in ranges]) for i in (0, 1))
    fmu = export_controller_fmu(d / "controller.onnx", d / "NeuralController.fmu",
                                fmi_version=s.export.fmi_version, input_ranges=fmu_ranges,
                                seed=s.seed)
    return {"artifacts": {"imitator ONNX": "imitator.onnx", "controller ONNX": "controller.onnx",
                          "controller FMU": Path(fmu).name}}


# validate ----------------------------------------------------------------------------------------


def _validate_inputs(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {**_plant_inputs(ctx), "validation": _section(ctx, "validation"),
            "controller_ranges": [s.controller.initial_min, s.controller.initial_max],
            "seed": s.seed, "controller": ctx.outputs_hash("controller"),
            "export": ctx.outputs_hash("export"), **aggregated_inputs(ctx)}


def _validate_run(ctx: RunContext, d: Path) -> dict:
    from cosim.closed_loop import LinearController, validate_closed_loop

    s = ctx.scenario
    lqr = json.loads(ctx.artifact("controller", "lqr.json").read_text())
    if s.controller.mode == "tracking":
        return _tracking_validate_run(ctx, d, lqr)
    result = validate_closed_loop(
        ctx.model.path, s.plant, s.validation, ctx.artifact("export", "controller.onnx"),
        LinearController(lqr["K"], s.plant.input_min, s.plant.input_max), d,
        controller_config=s.controller, seed=s.seed, meta=_meta(ctx), progress=ctx.progress)
    test = result["test_case"]
    summary = {
        "comparison_title": f"Test case from {test['x0']}: network vs LQR on the FMU",
        "comparison": {"network": test["network"], "LQR": test["lqr"]},
        "settling_ratio": test["settling_ratio"],
        "figures": [{"file": "closed_loop.png",
                     "caption": "Fig. 11: closed loop on the FMU from the test case, network vs LQR"}],
        "artifacts": {"validation metrics": "validation.json",
                      "closed-loop trajectories": "validation.npz",
                      "closed-loop plot": "closed_loop.png"},
    }
    random = result["random"].get("summary") or {}
    bands = [k for k, v in random.items() if isinstance(v, dict)]
    if bands:
        rows = [[b, random[b]["median_network"], random[b]["median_lqr"],
                 random[b]["median_ratio"], random[b]["fraction_faster"],
                 random[b]["unsettled_network"], random[b]["unsettled_lqr"]] for b in bands]
        summary["tables"] = [{
            "title": f"{random['n']} random initial states (held out from training)",
            "columns": ["band", "median settling network (s)", "median settling LQR (s)",
                        "median ratio network/LQR", "share network faster",
                        "unsettled network", "unsettled LQR"],
            "rows": rows}]
    return summary


def _tracking_validate_run(ctx: RunContext, d: Path, lqr: dict) -> dict:
    """Network against the tracking LQR on the FMU: the scenario's profile, per step, and the
    random step sequences; the summary is the report's tracking section."""
    from cosim.tracking import TrackingLinearController, tracking_summary, validate_tracking

    s = ctx.scenario
    baseline = TrackingLinearController(lqr["K"], lqr["x_gain"], lqr["u_gain"], s.plant.input_min,
                                        s.plant.input_max)
    result = validate_tracking(ctx.model.path, s.plant, s.validation, s.controller,
                               ctx.artifact("export", "controller.onnx"), baseline, d,
                               seed=s.seed, meta=_meta(ctx))
    return tracking_summary(result, s.plant, s.validation.bands)


# report ------------------------------------------------------------------------------------------


def _report_inputs(ctx: RunContext) -> dict:
    return {name: ctx.outputs_hash(name) for name in STAGE_NAMES[:-1]} | aggregated_inputs(ctx)


def _report_run(ctx: RunContext, d: Path) -> dict:
    from cosim.report import write_report

    path = write_report(ctx.run_dir, d / "report.html")
    return {"artifacts": {"report": path.name}}


def _measured(run: Callable, name: str) -> Callable:
    """The stage's run, or output feedback's (``cosim.output_stages``) for a scenario that
    measures no states."""
    def dispatch(ctx: RunContext, d: Path) -> dict:
        if ctx.scenario.plant.states:
            return run(ctx, d)
        from cosim import output_stages

        return getattr(output_stages, f"run_{name}")(ctx, d, {**_meta(ctx), "units": _units(ctx)})
    return dispatch


def default_stages(scenario: Scenario | None = None) -> tuple[Stage, ...]:
    """The chain, in order (names as in ``STAGE_NAMES``; with ``scenario.aggregation.enabled``
    the aggregate stage after the controller, ``cosim.aggregation``)."""
    aggregate = (Stage(aggregation.STAGE, lambda ctx: {**_plant_inputs(ctx), **aggregation.aggregate_inputs(ctx)},
                       lambda ctx, d: aggregation.run_aggregate(ctx, d, plant=_resolved_plant(ctx), meta=_meta(ctx)),
                       aggregation.ARTIFACTS),) if aggregation.enabled(scenario) else ()
    return (
        Stage("record", _record_inputs, _record_run, ("recording.npz", "coverage.png")),
        Stage("imitator", _imitator_inputs, _measured(_imitator_run, "imitator"), ("imitator.pt",)),
        Stage("controller", _controller_inputs, _measured(_controller_run, "controller"),
              ("controller.pt", "lqr.json")),
        *aggregate,
        Stage("certify", _certify_inputs, _measured(_certify_run, "certify"), ("certificate.json",)),
        Stage("export", _export_inputs, _measured(_export_run, "export"),
              ("imitator.onnx", "controller.onnx")),
        Stage("validate", _validate_inputs, _measured(_validate_run, "validate"),
              ("validation.json", "closed_loop.png")),
        Stage("report", _report_inputs, _report_run, ("report.html",)),
    )


def run_pipeline(scenario, from_stage: str | None = None, progress: bool = True, *,
                 until: str | None = None, notify: Callable[[str], None] | None = None,
                 stages: tuple[Stage, ...] | None = None) -> RunResult:
    """Run the scenario's chain into ``scenario.run_dir``, skipping what is up to date.

    ``scenario`` is a ``Scenario`` or the path of its TOML file. It is checked against its FMU
    first (``check_scenario``): nothing runs on a bad scenario. ``from_stage`` forces that stage and
    all later ones; ``until`` stops after that stage; ``notify`` receives one line per stage event.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    model = check_scenario(scenario)
    ctx = RunContext(run_dir=scenario.run_dir, scenario=scenario, model=model, progress=progress,
                     notify=notify)
    aggregation.remove_stale(ctx)
    try:
        return run_stages(stages or default_stages(scenario), ctx, from_stage=from_stage, until=until)
    except ScenarioError as err:
        # raised deep in a stage (or in a worker): the file it is about is this scenario's
        if err.path is None and scenario.path:
            raise ScenarioError(err.reason, key=err.key, path=scenario.path) from None
        raise


def read_run(scenario, until: str, *, run_dir=None) -> RunContext:
    """The finished run of ``scenario`` (a ``Scenario`` or its TOML file) through the stage
    ``until``, read through the stage manifests: ``ctx.artifact(stage, file)`` gives the files.
    Nothing runs. Raises ``CosimError`` naming the stage and its folder when a stage up to
    ``until`` has not finished, is stale (its inputs no longer match the scenario) or its files
    changed. ``run_dir`` default: ``scenario.run_dir``."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    model = check_scenario(scenario)
    ctx = RunContext(run_dir=Path(run_dir) if run_dir is not None else scenario.run_dir,
                     scenario=scenario, model=model, progress=False)
    return read_finished(default_stages(scenario), ctx, until)


def _stage_function(name: str) -> Callable[..., StageResult]:
    def run(scenario, force: bool = False, progress: bool = True, *,
            notify: Callable[[str], None] | None = None) -> StageResult:
        result = run_pipeline(scenario, from_stage=name if force else None, progress=progress,
                              until=name, notify=notify)
        return result.stages[name]

    run.__name__ = run.__qualname__ = f"run_{name}"
    run.__doc__ = (f"Bring the run up to date through the {name} stage (earlier stages run only if "
                   f"they are not); ``force`` redoes {name}. Returns its ``StageResult``.")
    return run


run_record = _stage_function("record")
run_imitator = _stage_function("imitator")
run_controller = _stage_function("controller")
run_certify = _stage_function("certify")
run_export = _stage_function("export")
run_validate = _stage_function("validate")
run_report = _stage_function("report")
