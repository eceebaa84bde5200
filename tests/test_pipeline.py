"""The real chain on the SaturationLink scenario (the stage mechanism: tests/test_stages.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cosim.stages import read_manifest

ROOT = Path(__file__).resolve().parents[1]


def test_real_chain_resumes_after_an_interrupt_in_training_then_skips(tmp_path, monkeypatch, capsys):
    import cosim.training.imitator

    from cosim.cli import main
    from cosim.pipeline import STAGE_NAMES, run_pipeline
    from cosim.scenario import load_scenario

    path = ROOT / "scenarios" / "saturation_link.toml"
    scenario = dataclasses.replace(load_scenario(path), output=str(tmp_path))
    real_train = cosim.training.imitator.train_imitator

    def interrupted_train(*args, **kwargs):
        def stop_at_epoch_5(epoch, record):
            if epoch == 5:
                raise KeyboardInterrupt

        return real_train(*args, callback=stop_at_epoch_5, **kwargs)

    monkeypatch.setattr(cosim.training.imitator, "train_imitator", interrupted_train)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(scenario, progress=False)
    run_dir = tmp_path / "saturation_link"
    assert read_manifest(run_dir / "record") is not None
    assert read_manifest(run_dir / "imitator") is None
    assert (run_dir / "imitator" / "imitator-checkpoint.pt").is_file()

    monkeypatch.setattr(cosim.training.imitator, "train_imitator", real_train)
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
