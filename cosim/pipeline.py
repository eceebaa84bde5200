"""The cosim chain record -> imitator -> controller -> export -> validate -> report.

Each stage is a ``cosim.stages.Stage``: its inputs name the scenario sections it uses (the plant's
FMU by content), the seed and the outputs of the stages upstream, so that ``run_pipeline`` skips
what is up to date, reruns what changed and resumes an interrupted stage (the imitator's trainer
continues from its checkpoint; the controller's starts over). Manifests, markers and the rules of
skipping live in ``cosim/stages.py``.

The stages import ``training`` and ``export`` only inside their run functions, so importing this
module stays light (no torch, fmpy or onnxruntime).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable

from cosim import __version__
from cosim.artifacts import collect_versions, write_json
from cosim.errors import ScenarioError
from cosim.scenario import Scenario, check_scenario, load_scenario, section_hash
from cosim.stages import RunContext, RunResult, Stage, StageResult, run_stages

__all__ = [
    "STAGE_NAMES",
    "default_stages",
    "run_pipeline",
    "run_record",
    "run_imitator",
    "run_controller",
    "run_export",
    "run_validate",
    "run_report",
]


STAGE_NAMES = ("record", "imitator", "controller", "export", "validate", "report")
# The controller graph in double: the controller FMU and the native validation loop compute it in
# double, so onnxruntime, the FMU and the validation are the same arithmetic (the two loops agree
# to 1e-9 on the states). The parity check against torch allows 1e-7, since ONNX holds the
# LeakyRelu slope as a float32 attribute (0.01 is off by a relative 2e-8 there).
CONTROLLER_ONNX = {"dtype": "float64", "tolerance": 1e-7}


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
    return {**_plant_inputs(ctx), "excitation": _section(ctx, "excitation"),
            "seed": ctx.scenario.seed}


def _record_run(ctx: RunContext, d: Path) -> dict:
    from cosim.recording import balance_report, plot_coverage, record_excitation

    s = ctx.scenario
    # Our own folder is cleared before a fresh run, so the recorder's reuse only ever finds a
    # recording of these very inputs (a resumed run).
    recording = record_excitation(_resolved_plant(ctx), s.excitation, d / "recording.npz",
                                  seed=s.seed, scenario_hash=s.hash, progress=ctx.progress)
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
    from cosim.training.imitator import evaluate_imitator, plot_fidelity, train_imitator

    s = ctx.scenario
    recording, pairs = _imitator_pairs(ctx)
    # Eq. 7 counts one saturated coordinate per limiter and a linear one for every other state.
    n_sat = len(s.plant.limiters)
    n_lin = max(len(s.plant.states) - n_sat, 0)
    result = train_imitator(pairs, s.imitator, n_sat=n_sat, n_lin=n_lin, out_dir=d, seed=s.seed,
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
            "seed": s.seed, "imitator": ctx.outputs_hash("imitator")}


def _controller_run(ctx: RunContext, d: Path) -> dict:
    from cosim.baseline import design_baseline
    from cosim.training.controller import train_controller
    from cosim.training.imitator import limit_threads, load_imitator

    s = ctx.scenario
    lqr = design_baseline(s.plant, s.baseline, s.validation, fmu_path=ctx.model.path)
    write_json(d / "lqr.json", lqr.to_dict())
    imitator = load_imitator(ctx.artifact("imitator", "imitator.pt"))
    # One torch thread, as the imitator trains: with tiny networks a second thread that waits for
    # a busy core made this stage five times slower on the 2-core machine (4.4 s against 23 s).
    with limit_threads(1):
        result = train_controller(imitator, s.plant, s.controller, s.validation, lqr_gain=lqr.K,
                                  out_dir=d, seed=s.seed,
                                  meta={**_meta(ctx), "units": _units(ctx)}, progress=ctx.progress)
    return {
        "lqr_gain": lqr.K.tolist(),
        "best_epoch": result.best_epoch,
        "best_holdout_loss": result.best_holdout_loss,
        "warm_start_error": result.warm_start_error,
        "train_time_s": result.train_time_s,
        "tables": [{"title": "LQR baseline (designed on the linear model, limiters ignored)",
                    "columns": ["", *s.plant.states],
                    "rows": [[f"K[{i}]", *row] for i, row in enumerate(lqr.K.tolist())]}],
        "artifacts": {"controller checkpoint": Path(result.path).name, "LQR design": "lqr.json"},
    }


# export ------------------------------------------------------------------------------------------


def _export_inputs(ctx: RunContext) -> dict:
    return {**_plant_inputs(ctx), "imitator": ctx.outputs_hash("imitator"),
            "controller": ctx.outputs_hash("controller")}


def _export_run(ctx: RunContext, d: Path) -> dict:
    from cosim.export.controller_fmu import export_controller_fmu
    from cosim.export.network import export_imitator, export_onnx
    from cosim.training.controller import initial_ranges, load_controller
    from cosim.training.imitator import load_imitator

    s = ctx.scenario
    units = _units(ctx)
    export_imitator(load_imitator(ctx.artifact("imitator", "imitator.pt")), d / "imitator.onnx",
                    units=units, seed=s.seed)
    controller = load_controller(ctx.artifact("controller", "controller.pt"))
    low, high = initial_ranges(s.plant, s.controller, s.validation)
    roles = {"state": s.plant.states, "input": s.plant.inputs, "output": s.plant.outputs}
    variables = {role: [{"name": n, "unit": units.get(n, "")} for n in names]
                 for role, names in roles.items()}
    export_onnx(controller, d / "controller.onnx", input_names=("state",), output_names=("u",),
                input_ranges=[(low, high)], seed=s.seed, **CONTROLLER_ONNX,
                metadata={"cosim.kind": "controller", "cosim.variables": variables,
                          "cosim.ts": s.plant.ts, "cosim.structure": dataclasses.asdict(s.controller),
                          "cosim.scenario_hash": s.hash, "cosim.seed": s.seed,
                          "cosim.metrics": ctx.manifests["controller"]["summary"].get(
                              "best_holdout_loss")})
    fmu = export_controller_fmu(d / "controller.onnx", d / "NeuralController.fmu",
                                input_ranges=(low, high), seed=s.seed)
    return {"artifacts": {"imitator ONNX": "imitator.onnx", "controller ONNX": "controller.onnx",
                          "controller FMU": Path(fmu).name}}


# validate ----------------------------------------------------------------------------------------


def _validate_inputs(ctx: RunContext) -> dict:
    s = ctx.scenario
    return {**_plant_inputs(ctx), "validation": _section(ctx, "validation"),
            "controller_ranges": [s.controller.initial_min, s.controller.initial_max],
            "seed": s.seed, "controller": ctx.outputs_hash("controller"),
            "export": ctx.outputs_hash("export")}


def _validate_run(ctx: RunContext, d: Path) -> dict:
    from cosim.closed_loop import LinearController, validate_closed_loop

    s = ctx.scenario
    lqr = json.loads(ctx.artifact("controller", "lqr.json").read_text())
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


# report ------------------------------------------------------------------------------------------


def _report_inputs(ctx: RunContext) -> dict:
    return {name: ctx.outputs_hash(name) for name in STAGE_NAMES[:-1]}


def _report_run(ctx: RunContext, d: Path) -> dict:
    from cosim.report import write_report

    path = write_report(ctx.run_dir, d / "report.html")
    return {"artifacts": {"report": path.name}}


def default_stages() -> tuple[Stage, ...]:
    """The chain, in order (names as in ``STAGE_NAMES``)."""
    return (
        Stage("record", _record_inputs, _record_run, ("recording.npz", "coverage.png")),
        Stage("imitator", _imitator_inputs, _imitator_run, ("imitator.pt",)),
        Stage("controller", _controller_inputs, _controller_run, ("controller.pt", "lqr.json")),
        Stage("export", _export_inputs, _export_run, ("imitator.onnx", "controller.onnx")),
        Stage("validate", _validate_inputs, _validate_run, ("validation.json", "closed_loop.png")),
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
    if scenario.controller.mode != "regulation":
        # The validation compares with an LQR regulating to zero, and the exports name only the
        # state input: a tracking controller has no counterpart in this chain yet.
        raise ScenarioError("the pipeline runs regulation controllers only; train a tracking "
                            "controller with cosim.training.controller.train_controller",
                            "controller.mode", scenario.path or None)
    ctx = RunContext(run_dir=scenario.run_dir, scenario=scenario, model=model, progress=progress,
                     notify=notify)
    return run_stages(stages or default_stages(), ctx, from_stage=from_stage, until=until)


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
run_export = _stage_function("export")
run_validate = _stage_function("validate")
run_report = _stage_function("report")
