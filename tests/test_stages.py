"""The stage mechanism with fast fake stages: skipping, forcing, resuming, manifests."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.artifacts import hash_file, write_atomic
from cosim.errors import CosimError
from cosim.stages import MANIFEST, MARKER, RunContext, Stage, read_manifest, run_stages


class Chain:
    """Three fake stages a -> b -> c; ``config`` is what a reads, ``calls`` counts the runs."""

    def __init__(self):
        self.config = {"a": 1, "b": 10}
        self.calls = {"a": 0, "b": 0, "c": 0}
        self.fail_in_b = None  # an exception to raise in b once it wrote its checkpoint
        self.resumed_from = None

    def stages(self) -> list[Stage]:
        def run_a(ctx, d: Path) -> dict:
            self.calls["a"] += 1
            write_atomic(d / "a.txt", f"a={self.config['a']}")
            return {"value": self.config["a"]}

        def run_b(ctx, d: Path) -> dict:
            self.calls["b"] += 1
            checkpoint = d / "checkpoint.txt"
            start = int(checkpoint.read_text()) if checkpoint.exists() else 0
            self.resumed_from = start if ctx.resuming else None
            for epoch in range(start, 5):
                write_atomic(checkpoint, str(epoch + 1))
                if self.fail_in_b is not None and epoch == 2:
                    err, self.fail_in_b = self.fail_in_b, None
                    raise err
            a = (ctx.artifact("a", "a.txt")).read_text()
            write_atomic(d / "b.txt", f"{a} b={self.config['b']}")
            return {}

        def run_c(ctx, d: Path) -> dict:
            self.calls["c"] += 1
            write_atomic(d / "c.txt", ctx.artifact("b", "b.txt").read_text() + " c")
            return {}

        return [
            Stage("a", lambda ctx: {"a": self.config["a"]}, run_a, ("a.txt",)),
            Stage("b", lambda ctx: {"b": self.config["b"], "a": ctx.outputs_hash("a")}, run_b,
                  ("b.txt",)),
            Stage("c", lambda ctx: {"b": ctx.outputs_hash("b")}, run_c, ("c.txt",)),
        ]


def run(chain: Chain, tmp_path: Path, **kw):
    return run_stages(chain.stages(), RunContext(run_dir=tmp_path / "run"), **kw)


def test_first_run_writes_manifests_and_second_run_skips_everything(tmp_path):
    chain = Chain()
    first = run(chain, tmp_path)
    assert first.ran == ["a", "b", "c"]
    manifest = read_manifest(tmp_path / "run" / "c")
    assert (tmp_path / "run" / "c" / "c.txt").read_text() == "a=1 b=10 c"
    # The manifest names each file with its hash, and the versions it was made with.
    assert manifest["artifacts"]["c.txt"]["sha256"] == hash_file(tmp_path / "run" / "c" / "c.txt")
    assert "python" in manifest["versions"] and manifest["wall_s"] >= 0
    assert not (tmp_path / "run" / "b" / MARKER).exists()

    second = run(chain, tmp_path)
    assert second.ran == []
    assert chain.calls == {"a": 1, "b": 1, "c": 1}
    assert [s.status for s in second.stages.values()] == ["skipped"] * 3


def test_a_changed_input_reruns_that_stage_and_those_downstream(tmp_path):
    chain = Chain()
    run(chain, tmp_path)
    chain.config["b"] = 11
    result = run(chain, tmp_path)
    assert result.ran == ["b", "c"]
    assert (tmp_path / "run" / "c" / "c.txt").read_text() == "a=1 b=11 c"


def test_an_upstream_rerun_with_identical_outputs_leaves_downstream_alone(tmp_path):
    chain = Chain()
    run(chain, tmp_path)
    result = run(chain, tmp_path, from_stage="a", until="a")
    assert result.ran == ["a"]
    assert run(chain, tmp_path).ran == []


def test_from_stage_forces_it_and_every_later_stage(tmp_path):
    chain = Chain()
    run(chain, tmp_path)
    result = run(chain, tmp_path, from_stage="b")
    assert result.ran == ["b", "c"]
    assert chain.calls == {"a": 1, "b": 2, "c": 2}
    # Forcing starts from scratch: the checkpoint of the finished run is not resumed.
    assert chain.resumed_from is None


def test_until_stops_after_the_named_stage(tmp_path):
    chain = Chain()
    result = run(chain, tmp_path, until="b")
    assert list(result.stages) == ["a", "b"]
    assert not (tmp_path / "run" / "c").exists()


def test_unknown_stage_names_are_errors(tmp_path):
    with pytest.raises(CosimError, match="unknown stage 'bb'.*a, b, c"):
        run(Chain(), tmp_path, from_stage="bb")


@pytest.mark.parametrize("error", [KeyboardInterrupt(), RuntimeError("crash")])
def test_an_interrupted_stage_resumes_from_its_checkpoint(tmp_path, error):
    chain = Chain()
    chain.fail_in_b = error
    with pytest.raises(type(error)):
        run(chain, tmp_path)
    b = tmp_path / "run" / "b"
    # Nothing complete is lost: a kept its manifest; b has no manifest, only its marker.
    assert read_manifest(tmp_path / "run" / "a") is not None
    assert not (b / MANIFEST).exists() and (b / MARKER).exists()
    assert (b / "checkpoint.txt").read_text() == "3"

    result = run(chain, tmp_path)
    assert [result.stages[n].status for n in "abc"] == ["skipped", "resumed", "ran"]
    assert chain.resumed_from == 3
    assert chain.calls == {"a": 1, "b": 2, "c": 1}
    assert read_manifest(b)["resumed"] is True


def test_an_interrupted_stage_with_changed_inputs_starts_afresh(tmp_path):
    chain = Chain()
    chain.fail_in_b = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        run(chain, tmp_path)
    chain.config["b"] = 12
    result = run(chain, tmp_path)
    assert result.stages["b"].status == "ran"
    assert chain.resumed_from is None


def test_a_damaged_artifact_makes_its_stage_run_again(tmp_path):
    chain = Chain()
    run(chain, tmp_path)
    (tmp_path / "run" / "b" / "b.txt").write_text("edited by hand")
    result = run(chain, tmp_path)
    assert result.ran == ["b"]
    assert (tmp_path / "run" / "b" / "b.txt").read_text() == "a=1 b=10"


def test_a_stage_that_omits_a_declared_artifact_is_an_error(tmp_path):
    stage = Stage("x", lambda ctx: {}, lambda ctx, d: {}, ("missing.bin",))
    with pytest.raises(CosimError, match="without writing missing.bin"):
        run_stages([stage], RunContext(run_dir=tmp_path))
    assert read_manifest(tmp_path / "x") is None


KILLED_CHILD = """
import sys, time
from pathlib import Path
from cosim.artifacts import write_atomic
from cosim.stages import RunContext, Stage, run_stages

def run_a(ctx, d):
    write_atomic(d / "a.txt", "a")
    return {}

def run_b(ctx, d):
    write_atomic(d / "checkpoint.txt", "1")
    time.sleep(60)  # killed here
    return {}

run_stages([Stage("a", lambda ctx: {}, run_a, ("a.txt",)),
            Stage("b", lambda ctx: {}, run_b)], RunContext(run_dir=Path(sys.argv[1])))
"""


def test_a_killed_run_keeps_what_was_complete_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-c", KILLED_CHILD, str(run_dir)])
    try:
        deadline = time.monotonic() + 30
        while not (run_dir / "b" / "checkpoint.txt").exists():
            assert time.monotonic() < deadline and child.poll() is None
            time.sleep(0.05)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert read_manifest(run_dir / "a") is not None and read_manifest(run_dir / "b") is None

    seen = {}

    def run_b(ctx, d):
        seen["checkpoint"] = (d / "checkpoint.txt").read_text()
        seen["resuming"] = ctx.resuming
        return {}

    result = run_stages([Stage("a", lambda ctx: {}, lambda ctx, d: {}, ("a.txt",)),
                         Stage("b", lambda ctx: {}, run_b)], RunContext(run_dir=run_dir))
    assert [s.status for s in result.stages.values()] == ["skipped", "resumed"]
    assert seen == {"checkpoint": "1", "resuming": True}


KILLED_WRITER = """
import os, signal, sys
from pathlib import Path
from cosim.artifacts import atomic_path, write_atomic
from cosim.stages import RunContext, Stage, run_stages

def run_b(ctx, d):
    write_atomic(d / "checkpoint.txt", "1")
    (d / "scratch.tmp").write_text("partial")
    with atomic_path(d / "sub" / "weights.npz") as tmp:
        tmp.write_bytes(b"half a file")
        os.kill(os.getpid(), signal.SIGKILL)  # killed while writing: the temporary stays
    return {}

run_stages([Stage("b", lambda ctx: {}, run_b)], RunContext(run_dir=Path(sys.argv[1])))
"""


def test_a_resumed_stage_removes_the_temporaries_of_its_killed_run(tmp_path):
    run_dir = tmp_path / "run"
    child = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(run_dir)], timeout=60)
    assert child.returncode == -signal.SIGKILL
    left = sorted(p.name for p in (run_dir / "b").rglob("*") if p.is_file())
    assert "scratch.tmp" in left and any(n.startswith(".weights.npz.tmp-") for n in left)

    said = []
    seen = {}

    def run_b(ctx, d):
        seen["files"] = sorted(p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file())
        write_atomic(d / "b.txt", "b")
        return {}

    result = run_stages([Stage("b", lambda ctx: {}, run_b, ("b.txt",))],
                        RunContext(run_dir=run_dir, notify=said.append))
    assert result.stages["b"].status == "resumed"
    # The checkpoint (complete, written atomically) is kept for the resumed run; the temporaries
    # are gone before it starts, and the manifest lists neither.
    assert seen["files"] == [MARKER, "checkpoint.txt"]
    assert "2 stale temporary files removed" in " ".join(said)
    assert set(read_manifest(run_dir / "b")["artifacts"]) == {"b.txt", "checkpoint.txt"}


@pytest.mark.parametrize("damage", ["{not json", "[]", '"a string"', "3"])
def test_a_damaged_manifest_reruns_its_stage(tmp_path, damage):
    chain = Chain()
    run(chain, tmp_path)
    (tmp_path / "run" / "b" / MANIFEST).write_text(damage)
    assert read_manifest(tmp_path / "run" / "b") is None
    run(chain, tmp_path)
    assert chain.calls == {"a": 1, "b": 2, "c": 1}  # b's outputs are the same bytes: c is kept
