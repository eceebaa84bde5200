"""The chain record -> imitator -> controller -> export -> validate -> report, with manifests.

Each stage writes into ``<run_dir>/<stage>/``. When it completes, a ``manifest.json`` records the
hashes of what it read (the scenario sections it uses and the artifacts of the stages upstream),
versions, seed, timings and the sha256 of every file it wrote. A stage is skipped when its manifest
matches its current inputs and its files are intact; it runs again when an input changed or when
``from_stage`` forces it and the stages after it.

A manifest is written only after the stage's artifacts are complete, so a run killed midway loses
nothing complete. A stage that was interrupted leaves a ``.running.json`` marker carrying its inputs
hash: with the same inputs the next run resumes it in place (the training stages continue from their
checkpoints); with other inputs, or when forced, the folder is cleared first.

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
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from cosim.errors import CosimError, ScenarioError

__all__ = [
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
    """What the stages share: the scenario, the run folder and the manifests of finished stages.

    ``resuming`` is true inside a stage's run function when it continues an interrupted run of
    itself. ``notify`` receives one-line messages meant for a person (the CLI prints them).
    """

    run_dir: Path
    scenario: Any = None
    progress: bool = True
    notify: Callable[[str], None] | None = None
    manifests: dict[str, dict] = field(default_factory=dict)
    resuming: bool = False
    cache: dict[str, Any] = field(default_factory=dict)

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
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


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
