"""Closed-loop data aggregation as a stage of the chain (``aggregate``, between controller and
certify, only when ``aggregation.enabled``): its inputs, its run (the rounds of
``cosim.training.aggregation``), and which imitator and controller the later stages use.

With the stage in the chain, certify, export, validate and report take the networks it ends
with (``final_network``) and name its outputs among their inputs (``aggregated_inputs``); without
it they take those of the imitator and controller stages and their inputs are what they were, so
a run without aggregation is unchanged by this module. Torch is imported only inside the run.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

from cosim.artifacts import jsonable, write_atomic, write_json
from cosim.scenario import section_hash
from cosim.stages import MANIFEST, RunContext

__all__ = ["STAGE", "ARTIFACTS", "enabled", "final_network", "aggregated_inputs",
           "aggregate_inputs", "run_aggregate", "remove_stale"]

STAGE = "aggregate"
ARTIFACTS = ("aggregation.json", "imitator.pt", "controller.pt", "recording.npz")
_SOURCES = {"imitator.pt": "imitator", "controller.pt": "controller"}


def enabled(scenario) -> bool:
    return bool(scenario is not None and scenario.aggregation.enabled)


def final_network(ctx: RunContext, name: str) -> Path:
    """``imitator.pt`` or ``controller.pt`` as the later stages use it: the aggregation's when
    the stage is in this run's chain, else the imitator's or controller's stage's."""
    if STAGE in ctx.manifests:
        return ctx.artifact(STAGE, name)
    return ctx.artifact(_SOURCES[name], name)


def aggregated_inputs(ctx: RunContext) -> dict:
    """What a later stage adds to its inputs: the aggregation's outputs when it ran, else nothing."""
    return {STAGE: ctx.outputs_hash(STAGE)} if STAGE in ctx.manifests else {}


def aggregate_inputs(ctx: RunContext) -> dict:
    """The stage's inputs beyond the plant's: its section, the trainers' sections it fine-tunes
    with, the validation (test case, ranges, bands), the split and seed, the upstream outputs."""
    s = ctx.scenario
    return {"aggregation": section_hash(s.aggregation), "imitator_config": section_hash(s.imitator),
            "controller_config": section_hash(s.controller),
            "validation": section_hash(s.validation), "test_fraction": s.excitation.test_fraction,
            "seed": s.seed, **{k: ctx.outputs_hash(k) for k in ("record", "imitator", "controller")}}


def remove_stale(ctx: RunContext) -> None:
    """Aggregation off: an ``aggregate`` folder of an earlier run is no stage of this chain; it
    goes, so that the report does not show it."""
    folder = ctx.stage_dir(STAGE)
    if not enabled(ctx.scenario) and (folder / MANIFEST).is_file():
        shutil.rmtree(folder)
        ctx.say(f"{STAGE}: off (aggregation.enabled = false), its earlier folder removed")


def _round_path(d: Path, r: int, name: str) -> Path:
    return d / f"round-{r}" / _SOURCES[name] / name


def run_aggregate(ctx: RunContext, d: Path, *, plant, meta: dict) -> dict:
    """Run the rounds into ``d``; write the final networks, the aggregated dataset and
    ``aggregation.json`` (every round without its times: same scenario and seed, same bytes);
    return the summary (rounds with times, the report's table)."""
    from cosim.recording import load_recording, save_recording
    from cosim.training.aggregation import aggregate_closed_loop
    from cosim.training.controller import load_controller
    from cosim.training.imitator import load_imitator

    s = ctx.scenario
    result = aggregate_closed_loop(
        plant.fmu, plant, s.aggregation, s.imitator, s.controller, s.validation,
        recording=load_recording(ctx.artifact("record", "recording.npz")),
        test_fraction=s.excitation.test_fraction,
        imitator=load_imitator(ctx.artifact("imitator", "imitator.pt")),
        controller=load_controller(ctx.artifact("controller", "controller.pt")),
        out_dir=d, seed=s.seed, meta=meta, progress=ctx.progress)
    r = result.final_round
    for name in _SOURCES:
        source = _round_path(d, r, name) if r else ctx.artifact(_SOURCES[name], name)
        write_atomic(d / name, source.read_bytes())
    save_recording(result.recording, d / "recording.npz")
    untimed = [{k: v for k, v in rec.items() if k != "time_s"} for rec in result.rounds]
    write_json(d / "aggregation.json", jsonable({
        "final_round": r, "stop_reason": result.stop_reason, "rounds": untimed,
        "train_runs": result.split[0], "test_runs": result.split[1],
        "settings": dataclasses.asdict(s.aggregation), "meta": meta}),
        indent=1, sort_keys=True)
    return {"final_round": r, "stop_reason": result.stop_reason,
            "rounds": jsonable(result.rounds), "tables": [_rounds_table(result, s)],
            "artifacts": {"aggregation rounds": "aggregation.json",
                          "final imitator checkpoint": "imitator.pt",
                          "final controller checkpoint": "controller.pt",
                          "aggregated dataset": "recording.npz"}}


def _rounds_table(result, s) -> dict:
    from cosim.metrics import band_label

    bands = [band_label(b) for b in s.validation.bands]
    rows = []
    for rec in result.rounds:
        times = rec["time_s"]
        rows.append([rec["round"], rec.get("error_before", math.nan),
                     rec.get("error_refit", math.nan), rec["error"], rec["fidelity_free_run"],
                     *[rec["settling_fmu"][b] for b in bands],
                     rec["median_settling_fmu"][bands[0]], rec["settling_imitator"][bands[0]],
                     rec["gap"], sum((rec.get("admitted") or {}).values()),
                     sum(times.values()), "yes" if rec["improved"] else "no"])
    return {"title": f"Closed-loop data aggregation: round 0 is the trained pair; final round "
                     f"{result.final_round} ({result.stop_reason.replace('_', ' ')}); judged on "
                     f"the test case and {s.aggregation.eval_runs} undithered FMU runs",
            "columns": ["round", "NRMSE before refit", "NRMSE after refit", "NRMSE (this pair)",
                        "held-out NRMSE (excitation)",
                        *[f"test case settling {b} FMU (s)" for b in bands],
                        f"median settling {bands[0]} FMU (s)",
                        f"test case settling {bands[0]} imitator (s)",
                        "mean settling gap (s)", "runs added", "time (s)", "improved"],
            "rows": rows}
