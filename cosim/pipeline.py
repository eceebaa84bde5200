"""The chain record -> imitator -> controller -> export -> validate -> report, with manifests.

Each stage writes into ``<run_dir>/<stage>/``. When it completes, a ``manifest.json`` records the
hashes of what it read (the scenario sections it uses and the artifacts of the stages upstream),
versions, seed, timings and the sha256 of every file it wrote. A stage is skipped when its manifest
matches its current inputs and its files are intact; it runs again when an input changed or when
``from_stage`` forces it and the stages after it.

A manifest is written only after the stage's artifacts are complete, so a run killed midway loses
nothing complete. A stage that was interrupted leaves a ``.running.json`` marker carrying its inputs
hash: with the same inputs the next run resumes it in place, so that a trainer that checkpoints
continues from its checkpoint (the imitator's does; the controller's starts over); with other
inputs, or when forced, the folder is cleared first.

The stages import ``training`` and ``export`` only inside their run functions, so importing this
module stays light (no torch, fmpy or onnxruntime).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from cosim import __version__
from cosim.errors import CosimError, ScenarioError
from cosim.scenario import Scenario, check_scenario, load_scenario, section_hash

__all__ = [
    "MANIFEST",
    "MARKER",
    "Stage",
    "StageResult",
    "RunContext",
    "RunResult",
    "STAGE_NAMES",
    "default_stages",
    "run_stages",
    "run_pipeline",
    "run_record",
    "run_imitator",
    "run_controller",
    "run_export",
    "run_validate",
    "run_report",
    "read_manifest",
    "write_atomic",
    "hash_file",
    "collect_versions",
]

MANIFEST = "manifest.json"
MARKER = ".running.json"
_UMASK = os.umask(0)
os.umask(_UMASK)
_VERSIONED = ("cosim", "numpy", "scipy", "fmpy", "torch", "onnx", "onnxruntime", "control")


@dataclass(frozen=True)
class Stage:
    """One step of the chain.

    ``inputs(ctx)`` returns a JSON-able dict of everything the stage reads (scenario section hashes,
    upstream output hashes, the seed); its hash decides whether the stage must run. ``run(ctx, dir)``
    writes the stage's files into ``dir`` and returns a JSON-able summary that goes into the manifest
    (the report reads its ``figures`` and ``tables``). ``artifacts`` are the files (relative to
    ``dir``) that must exist once the stage has run.
    """

    name: str
    inputs: Callable[["RunContext"], dict]
    run: Callable[["RunContext", Path], dict]
    artifacts: tuple[str, ...] = ()


@dataclass(frozen=True)
class StageResult:
    """What became of one stage: ``status`` is ``"ran"``, ``"resumed"`` or ``"skipped"``."""

    name: str
    status: str
    directory: Path
    wall_s: float
    manifest: dict


@dataclass
class RunContext:
    """What the stages share: the scenario, its plant's ``ModelInfo`` (``model.path`` the FMU
    file, ``model.sha256`` its hash), the run folder and the manifests of finished stages.

    ``resuming`` is true inside a stage's run function when it continues an interrupted run of
    itself. ``notify`` receives one-line messages meant for a person (the CLI prints them).
    """

    run_dir: Path
    scenario: Any = None
    model: Any = None
    progress: bool = True
    notify: Callable[[str], None] | None = None
    manifests: dict[str, dict] = field(default_factory=dict)
    resuming: bool = False

    def stage_dir(self, name: str) -> Path:
        return self.run_dir / name

    def artifact(self, stage: str, name: str) -> Path:
        """Path of the file ``name`` written by the finished stage ``stage``."""
        manifest = self.manifests.get(stage)
        if manifest is None:
            raise CosimError(f"stage '{stage}' has not run yet in {self.run_dir}")
        if name not in manifest["artifacts"]:
            raise CosimError(f"stage '{stage}' has no artifact '{name}' in {self.run_dir}")
        return self.stage_dir(stage) / name

    def outputs_hash(self, stage: str) -> str:
        """The hash of everything ``stage`` wrote: what a downstream stage's inputs name."""
        manifest = self.manifests.get(stage)
        if manifest is None:
            raise CosimError(f"stage '{stage}' has not run yet in {self.run_dir}")
        return manifest["outputs_hash"]

    def say(self, message: str) -> None:
        if self.notify is not None:
            self.notify(message)


@dataclass(frozen=True)
class RunResult:
    """The outcome of ``run_pipeline``: one ``StageResult`` per stage reached, in order."""

    run_dir: Path
    stages: dict[str, StageResult]

    @property
    def ran(self) -> list[str]:
        """Names of the stages that did work (ran or resumed) in this call."""
        return [s.name for s in self.stages.values() if s.status != "skipped"]

    def summary(self, stage: str) -> dict:
        return self.stages[stage].manifest.get("summary", {})


# ---------------------------------------------------------------------------------------------
# files


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        data = data.encode()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates the file private (0600); give it the permissions open() would.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def hash_file(path: Path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _hash_json(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _write_json(path: Path, obj: Any) -> None:
    # Key order is kept: the report shows summaries in the order the stage wrote them.
    write_atomic(path, json.dumps(obj, indent=2, default=str) + "\n")


def read_manifest(stage_dir: Path) -> dict | None:
    """The manifest of a finished stage, or None when there is none (or it is unreadable)."""
    try:
        return json.loads((Path(stage_dir) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def _list_artifacts(stage_dir: Path) -> dict[str, dict]:
    """sha256 and size of every file a stage left, temporary files and markers excepted."""
    out = {}
    for p in sorted(stage_dir.rglob("*")):
        if not p.is_file() or p.name in (MANIFEST, MARKER) or p.name.endswith(".tmp"):
            continue
        rel = p.relative_to(stage_dir).as_posix()
        out[rel] = {"sha256": hash_file(p), "bytes": p.stat().st_size}
    return out


def _intact(stage_dir: Path, manifest: dict) -> bool:
    for rel, info in manifest.get("artifacts", {}).items():
        p = stage_dir / rel
        if not p.is_file() or p.stat().st_size != info["bytes"] or hash_file(p) != info["sha256"]:
            return False
    return True


def collect_versions() -> dict[str, str]:
    """Versions of Python and the packages the artifacts depend on, read without importing them."""
    versions = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------
# the generic mechanism


def run_stages(
    stages: tuple[Stage, ...] | list[Stage],
    ctx: RunContext,
    from_stage: str | None = None,
    until: str | None = None,
) -> RunResult:
    """Run ``stages`` in order into ``ctx.run_dir``, skipping those that are up to date.

    ``from_stage`` forces that stage and every later one to run afresh (their folders are cleared,
    checkpoints included); ``until`` stops after that stage. Raises ``CosimError`` for an unknown
    stage name; whatever a stage raises propagates, leaving its marker for the next run to resume.
    """
    names = [s.name for s in stages]
    for label, value in (("from", from_stage), ("until", until)):
        if value is not None and value not in names:
            raise CosimError(f"unknown stage '{value}' for --{label}; stages: {', '.join(names)}")
    first_forced = names.index(from_stage) if from_stage is not None else len(names)
    last = names.index(until) if until is not None else len(names) - 1
    results: dict[str, StageResult] = {}
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    for i, stage in enumerate(stages[: last + 1]):
        results[stage.name] = _run_stage(stage, ctx, forced=i >= first_forced)
    return RunResult(run_dir=ctx.run_dir, stages=results)


def _run_stage(stage: Stage, ctx: RunContext, forced: bool) -> StageResult:
    directory = ctx.stage_dir(stage.name)
    inputs = stage.inputs(ctx)
    inputs_hash = _hash_json(inputs)
    manifest = read_manifest(directory)
    if (not forced and manifest is not None and manifest.get("inputs_hash") == inputs_hash
            and _intact(directory, manifest)):
        ctx.manifests[stage.name] = manifest
        ctx.say(f"{stage.name}: up to date, skipped")
        return StageResult(stage.name, "skipped", directory, 0.0, manifest)

    marker = _read_marker(directory)
    resuming = not forced and marker is not None and marker.get("inputs_hash") == inputs_hash
    if resuming:
        (directory / MANIFEST).unlink(missing_ok=True)
        ctx.say(f"{stage.name}: resuming an interrupted run")
    else:
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        _write_json(directory / MARKER, {"inputs_hash": inputs_hash, "started": _now()})
        ctx.say(f"{stage.name}: running")
    ctx.manifests.pop(stage.name, None)

    started = _now()
    t0 = time.perf_counter()
    ctx.resuming = resuming
    try:
        summary = stage.run(ctx, directory) or {}
    finally:
        ctx.resuming = False
    wall = time.perf_counter() - t0

    missing = [a for a in stage.artifacts if not (directory / a).is_file()]
    if missing:
        raise CosimError(f"stage '{stage.name}' finished without writing {', '.join(missing)}")
    artifacts = _list_artifacts(directory)
    scenario = ctx.scenario
    manifest = {
        "stage": stage.name,
        "scenario": getattr(scenario, "name", ""),
        "scenario_hash": getattr(scenario, "hash", ""),
        "seed": getattr(scenario, "seed", None),
        "inputs": inputs,
        "inputs_hash": inputs_hash,
        "versions": collect_versions(),
        "started": started,
        "finished": _now(),
        "wall_s": round(wall, 3),
        "resumed": resuming,
        "artifacts": artifacts,
        "outputs_hash": _hash_json({k: v["sha256"] for k, v in artifacts.items()}),
        "summary": summary,
    }
    _write_json(directory / MANIFEST, manifest)
    (directory / MARKER).unlink(missing_ok=True)
    ctx.manifests[stage.name] = manifest
    ctx.say(f"{stage.name}: done in {wall:.1f} s")
    return StageResult(stage.name, "resumed" if resuming else "ran", directory, wall, manifest)


def _read_marker(directory: Path) -> dict | None:
    try:
        return json.loads((directory / MARKER).read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------------
# the chain


STAGE_NAMES = ("record", "imitator", "controller", "export", "validate", "report")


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
    from training.imitator import evaluate_imitator, plot_fidelity, train_imitator

    s = ctx.scenario
    recording, pairs = _imitator_pairs(ctx)
    # Eq. 7 counts one saturated coordinate per limiter and a linear one for every other state.
    n_sat = len(s.plant.limiters)
    n_lin = max(len(s.plant.states) - n_sat, 0)
    result = train_imitator(pairs, s.imitator, n_sat=n_sat, n_lin=n_lin, out_dir=d, seed=s.seed,
                            meta={**_meta(ctx), "units": _units(ctx)}, progress=ctx.progress)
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
    return {
        "metrics": result.metrics,
        "fidelity": fidelity,
        "tables": [{"title": "Imitator error on held-out runs (NRMSE: RMS error / range)",
                    "columns": columns, "rows": rows}],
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
    from training.controller import train_controller
    from training.imitator import limit_threads, load_imitator

    s = ctx.scenario
    lqr = design_baseline(s.plant, s.baseline, s.validation, fmu_path=ctx.model.path)
    write_atomic(d / "lqr.json", json.dumps(lqr.to_dict(), indent=2) + "\n")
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
    from export.controller_fmu import export_controller_fmu
    from export.network import export_imitator, export_onnx
    from training.controller import initial_ranges, load_controller
    from training.imitator import load_imitator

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
                input_ranges=[(low, high)], seed=s.seed,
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
                            "controller with training.controller.train_controller",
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
