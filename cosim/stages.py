"""Stages that run in order into one folder, each skipped while its inputs and files are unchanged.

Each stage writes into ``<run_dir>/<stage>/``. When it completes, a ``manifest.json`` records the
hash of what it read (its ``inputs``: scenario sections, the outputs of the stages upstream, the
seed), versions, seed, timings and the sha256 of every file it wrote. A stage is skipped when its
manifest matches its current inputs and its files are intact; it runs again when an input changed
or when ``from_stage`` forces it and the stages after it.

A manifest is written only after the stage's artifacts are complete, so a run killed midway loses
nothing complete. A stage that was interrupted leaves a ``.running.json`` marker carrying its inputs
hash: with the same inputs the next run resumes it in place (``ctx.resuming`` is true), so that a
stage that checkpoints continues from its checkpoint; with other inputs, or when forced, the folder
is cleared first.

Nothing here knows the cosim chain (``cosim/pipeline.py`` defines it); the stages bring their own
heavy imports, this module only light ones.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from cosim.artifacts import collect_versions, hash_file, is_temporary, write_json
from cosim.errors import CosimError
from cosim.scenario import section_hash

__all__ = [
    "MANIFEST",
    "MARKER",
    "Stage",
    "StageResult",
    "RunContext",
    "RunResult",
    "run_stages",
    "read_finished",
    "read_manifest",
]

MANIFEST = "manifest.json"
MARKER = ".running.json"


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
    """What the stages share: the run folder, the manifests of finished stages and, for the
    cosim chain, the scenario and its plant's ``ModelInfo`` (``model.path`` the FMU file,
    ``model.sha256`` its hash); the manifest takes ``name``, ``hash`` and ``seed`` of ``scenario``
    when it has them.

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
    """The outcome of ``run_stages``: one ``StageResult`` per stage reached, in order."""

    run_dir: Path
    stages: dict[str, StageResult]

    @property
    def ran(self) -> list[str]:
        """Names of the stages that did work (ran or resumed) in this call."""
        return [s.name for s in self.stages.values() if s.status != "skipped"]

    def summary(self, stage: str) -> dict:
        return self.stages[stage].manifest.get("summary", {})


# ---------------------------------------------------------------------------------------------
# manifests and markers


def read_manifest(stage_dir: str | Path) -> dict | None:
    """The manifest of a finished stage, or None when there is none (or it is unreadable)."""
    return _read_json(Path(stage_dir) / MANIFEST)


def _read_json(path: Path) -> dict | None:
    """The JSON object in ``path``; None when it is missing, unreadable or not an object (a
    damaged manifest or marker means the stage runs again)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _list_artifacts(stage_dir: Path) -> dict[str, dict]:
    """sha256 and size of every file a stage left, temporary files and markers excepted."""
    out = {}
    for p in sorted(stage_dir.rglob("*")):
        if (not p.is_file() or p.name in (MANIFEST, MARKER) or p.name.endswith(".tmp")
                or is_temporary(p)):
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


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------
# running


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


def read_finished(stages: tuple[Stage, ...] | list[Stage], ctx: RunContext,
                  until: str) -> RunContext:
    """Read a finished run through its manifests, running nothing: each stage up to ``until``
    must have a manifest whose inputs match its inputs now and whose files are intact; their
    manifests go into ``ctx.manifests`` (so ``ctx.artifact`` names their files). Raises
    ``CosimError`` naming the first stage and folder that is missing, stale or changed."""
    names = [s.name for s in stages]
    if until not in names:
        raise CosimError(f"unknown stage '{until}'; stages: {', '.join(names)}")
    for stage in stages[: names.index(until) + 1]:
        directory = ctx.stage_dir(stage.name)
        manifest = read_manifest(directory)
        if manifest is None:
            raise CosimError(f"stage '{stage.name}' has not finished in {directory} (no "
                             f"{MANIFEST}): run the chain up to it first")
        if manifest.get("inputs_hash") != section_hash(stage.inputs(ctx)):
            raise CosimError(f"stage '{stage.name}' in {directory} is stale: its inputs no longer "
                             "match the scenario; run the chain again to bring it up to date")
        if not _intact(directory, manifest):
            raise CosimError(f"stage '{stage.name}' in {directory}: its files changed since it "
                             "finished; run the chain again")
        ctx.manifests[stage.name] = manifest
    return ctx


def _run_stage(stage: Stage, ctx: RunContext, forced: bool) -> StageResult:
    directory = ctx.stage_dir(stage.name)
    inputs = stage.inputs(ctx)
    inputs_hash = section_hash(inputs)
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
        removed = _remove_temporaries(directory)
        ctx.say(f"{stage.name}: resuming an interrupted run"
                + (f" ({removed} stale temporary files removed)" if removed else ""))
    else:
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        write_json(directory / MARKER, {"inputs_hash": inputs_hash, "started": _now()})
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
        "outputs_hash": section_hash({k: v["sha256"] for k, v in artifacts.items()}),
        "summary": summary,
    }
    write_json(directory / MANIFEST, manifest)
    (directory / MARKER).unlink(missing_ok=True)
    ctx.manifests[stage.name] = manifest
    ctx.say(f"{stage.name}: done in {wall:.1f} s")
    return StageResult(stage.name, "resumed" if resuming else "ran", directory, wall, manifest)


def _remove_temporaries(directory: Path) -> int:
    """Remove what a killed writer of this stage left (``atomic_path`` temporaries, ``*.tmp``);
    the resumed run writes its own. Returns how many files went."""
    removed = 0
    for p in sorted(directory.rglob("*")):
        if p.is_file() and (is_temporary(p) or p.name.endswith(".tmp")):
            p.unlink(missing_ok=True)
            removed += 1
    return removed


def _read_marker(directory: Path) -> dict | None:
    return _read_json(directory / MARKER)
