"""The stage mechanism with fast fake stages: skipping, forcing, resuming, manifests.

The real chain on the SaturationLink scenario is exercised at the end (slow-marked where long).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.errors import CosimError
from cosim.pipeline import (
    MANIFEST,
    MARKER,
    RunContext,
    Stage,
    hash_file,
    read_manifest,
    run_stages,
    write_atomic,
)

ROOT = Path(__file__).resolve().parents[1]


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


def test_write_atomic_replaces_whole_files_and_leaves_no_temporaries(tmp_path):
    target = tmp_path / "sub" / "f.json"
    write_atomic(target, json.dumps({"x": 1}))
    write_atomic(target, b"{}")
    assert target.read_bytes() == b"{}"
    assert [p.name for p in target.parent.iterdir()] == ["f.json"]


# --- the real chain on the small SaturationLink scenario ---------------------------------------


def test_real_chain_resumes_after_an_interrupt_in_training_then_skips(tmp_path, monkeypatch, capsys):
    import training.imitator

    from cosim.cli import main
    from cosim.pipeline import STAGE_NAMES, run_pipeline
    from cosim.scenario import load_scenario

    path = ROOT / "scenarios" / "saturation_link.toml"
    scenario = dataclasses.replace(load_scenario(path), output=str(tmp_path))
    real_train = training.imitator.train_imitator

    def interrupted_train(*args, **kwargs):
        def stop_at_epoch_5(epoch, record):
            if epoch == 5:
                raise KeyboardInterrupt

        return real_train(*args, callback=stop_at_epoch_5, **kwargs)

    monkeypatch.setattr(training.imitator, "train_imitator", interrupted_train)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(scenario, progress=False)
    run_dir = tmp_path / "saturation_link"
    assert read_manifest(run_dir / "record") is not None
    assert read_manifest(run_dir / "imitator") is None
    assert (run_dir / "imitator" / "imitator-checkpoint.pt").is_file()

    monkeypatch.setattr(training.imitator, "train_imitator", real_train)
    result = run_pipeline(scenario, progress=False)
    assert [s.status for s in result.stages.values()] == [
        "skipped", "resumed", "ran", "ran", "ran", "ran"]
    # Training went on from the checkpoint of epoch 5 instead of starting over.
    assert result.summary("imitator")["metrics"]["resumed_from"] == 5
    comparison = result.summary("validate")["comparison"]
    assert list(comparison) == ["network", "LQR"]
    for name in STAGE_NAMES:
        manifest = read_manifest(run_dir / name)
        assert manifest["scenario_hash"] == scenario.hash and manifest["seed"] == scenario.seed
    for rel in ("export/imitator.onnx", "export/controller.onnx", "export/NeuralController.fmu",
                "record/recording.npz", "report/report.html"):
        assert (run_dir / rel).is_file(), rel

    # A second run through the command line redoes no stage, and prints the summary table.
    capsys.readouterr()
    assert main(["run", str(path), "--output", str(tmp_path), "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert err.count("up to date, skipped") == len(STAGE_NAMES) and "running" not in err
    assert "network" in out and "LQR" in out and "settling 2% (s)" in out
    assert f"report: {run_dir / 'report' / 'report.html'}" in out.splitlines()

    # --from redoes that stage and the later ones only.
    again = run_pipeline(scenario, from_stage="validate", progress=False)
    assert again.ran == ["validate", "report"]


KILLED_CHILD = """
import sys, time
from pathlib import Path
from cosim.pipeline import RunContext, Stage, run_stages, write_atomic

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


def test_a_tracking_scenario_is_refused_before_anything_runs(tmp_path):
    from cosim.errors import ScenarioError
    from cosim.pipeline import run_pipeline
    from cosim.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / "saturation_link.toml")
    scenario = dataclasses.replace(
        scenario, output=str(tmp_path),
        controller=dataclasses.replace(scenario.controller, mode="tracking"))
    with pytest.raises(ScenarioError) as info:
        run_pipeline(scenario, progress=False)
    assert info.value.key == "controller.mode"
    assert not (tmp_path / "saturation_link").exists()
