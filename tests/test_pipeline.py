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


def _artifact_digests(run_dir: Path) -> dict[str, str]:
    """sha256 of every file the stages wrote, manifests (timings) excepted; an FMU by the sha256
    of each member (name and bytes), its zip container being cosim/packaging.py's affair."""
    import hashlib
    import zipfile

    out = {}
    for p in sorted(run_dir.rglob("*")):
        if not p.is_file() or p.name == "manifest.json":
            continue
        rel = p.relative_to(run_dir).as_posix()
        if p.suffix == ".fmu":
            with zipfile.ZipFile(p) as z:
                for info in sorted(z.infolist(), key=lambda i: i.filename):
                    out[f"{rel}!{info.filename}"] = hashlib.sha256(z.read(info)).hexdigest()
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.mark.slow
def test_two_runs_from_scratch_in_different_folders_give_identical_artifacts(tmp_path, capsys):
    from cosim.cli import main

    scenario = Path(__file__).resolve().parents[1] / "scenarios" / "saturation_link.toml"
    digests = []
    for where in ("first", "second/deeper"):
        assert main(["run", str(scenario), "--output", str(tmp_path / where), "--no-progress"]) == 0
        digests.append(_artifact_digests(tmp_path / where / "saturation_link"))
    capsys.readouterr()
    first, second = digests
    assert set(first) == set(second)
    # every artifact: dataset, checkpoints, ONNX, plots, validation, report, FMU contents
    for suffix in (".npz", ".pt", ".onnx", ".png", ".json", ".html"):
        assert any(k.endswith(suffix) for k in first), suffix
    assert any(".fmu!" in k for k in first)
    differ = {k for k in first if first[k] != second[k]}
    # The controller FMU's zip container (dates: cosim/packaging.py, made reproducible on its own
    # branch) enters the export stage's outputs hash, which the report's stage table shows for
    # export and validate. Until that lands, the report is compared without those hash cells.
    if "report/report.html" in differ:
        import re

        cells = [re.sub(r"<td>[0-9a-f]{12}</td>", "<td>HASH</td>",
                        (tmp_path / where / "saturation_link/report/report.html").read_text())
                 for where in ("first", "second/deeper")]
        assert cells[0] == cells[1]
        differ.discard("report/report.html")
    assert differ == set()
    # and none names the folder it was written in
    for name in first:
        path = tmp_path / "second/deeper" / "saturation_link" / name.split("!")[0]
        if path.suffix in (".json", ".html"):
            assert str(tmp_path) not in path.read_text(), name
