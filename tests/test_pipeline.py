"""The real chain on the SaturationLink scenario (the stage mechanism: tests/test_stages.py)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from cosim.stages import read_manifest

ROOT = Path(__file__).resolve().parents[1]


def test_real_chain_resumes_after_an_interrupt_in_training_then_skips(tmp_path, monkeypatch, capsys):
    import cosim.training.fidelity

    from cosim.cli import main
    from cosim.pipeline import STAGE_NAMES, run_pipeline
    from cosim.scenario import load_scenario

    # a cache of our own, to delete below
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "cache"))
    path = ROOT / "scenarios" / "saturation_link.toml"
    scenario = dataclasses.replace(load_scenario(path), output=str(tmp_path))
    real_train = cosim.training.fidelity.train_imitator

    def interrupted_train(*args, **kwargs):
        def stop_at_epoch_5(epoch, record):
            if epoch == 5:
                raise KeyboardInterrupt

        return real_train(*args, callback=stop_at_epoch_5, **kwargs)

    monkeypatch.setattr(cosim.training.fidelity, "train_imitator", interrupted_train)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(scenario, progress=False)
    run_dir = tmp_path / "saturation_link"
    assert read_manifest(run_dir / "record") is not None
    assert read_manifest(run_dir / "imitator") is None
    assert (run_dir / "imitator" / "imitator-checkpoint.pt").is_file()

    monkeypatch.setattr(cosim.training.fidelity, "train_imitator", real_train)
    result = run_pipeline(scenario, progress=False)
    assert [s.status for s in result.stages.values()] == [
        "skipped", "resumed", "ran", "ran", "ran", "ran", "ran"]
    # Training went on from the checkpoint of epoch 5 instead of starting over.
    assert result.summary("imitator")["metrics"]["resumed_from"] == 5
    comparison = result.summary("validate")["comparison"]
    assert list(comparison) == ["network", "LQR"]
    for name in STAGE_NAMES:
        manifest = read_manifest(run_dir / name)
        assert manifest["scenario_hash"] == scenario.hash and manifest["seed"] == scenario.seed
    certificate = result.summary("certify")
    assert certificate["certified"] and certificate["c_plant"] > 0
    assert certificate["boundary_runs"]["non_converging"] == 0
    from cosim.contract import read_network_metadata

    meta = read_network_metadata(run_dir / "export" / "controller.onnx", kind="controller").certificate
    assert meta["c"] == certificate["c_plant"] and len(meta["P"]) == len(scenario.plant.states)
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

    # A plant FMU rebuilt from scratch is byte-identical (reproducible build), so a deleted FMU
    # cache costs a compile and no stage.
    import shutil

    from cosim.fmu import read_model
    from cosim.plants import resolve_fmu

    fmu = read_model(resolve_fmu(scenario.plant.fmu, scenario.plant.fmi_version))
    shutil.rmtree(tmp_path / "cache")
    rebuilt = run_pipeline(scenario, progress=False)
    assert [s.status for s in rebuilt.stages.values()] == ["skipped"] * len(STAGE_NAMES)
    assert rebuilt.ran == []
    assert read_model(fmu.path).sha256 == fmu.sha256 and fmu.path.is_file()

    # --from redoes that stage and the later ones only.
    again = run_pipeline(scenario, from_stage="validate", progress=False)
    assert again.ran == ["validate", "report"]

    # export-fmu --fmi-version 3 re-exports the controller as an FMI 3.0 FMU, and only that stage
    # (with validate and report downstream when they run); a second call finds it up to date.
    from fmpy.validation import validate_fmu

    capsys.readouterr()
    argv = ["export-fmu", str(path), "--output", str(tmp_path), "--no-progress",
            "--fmi-version", "3"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert err.count("up to date, skipped") == 4  # record, imitator, controller, certify
    controller_fmu = run_dir / "export" / "NeuralController.fmu"
    assert read_model(controller_fmu).fmi_version == 3
    assert validate_fmu(str(controller_fmu)) == []
    assert main(argv) == 0
    assert capsys.readouterr().err.count("up to date, skipped") == 5


# sweep and adapt read a run through its stage manifests -------------------------------------------


def _write_scenario(path: Path, output: Path, controller_epochs: int = 3) -> Path:
    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('output = "runs"', f'output = "{output}"')
    text = text.replace("epochs = 150", "epochs = 20")  # the imitator
    text = text.replace("epochs = 40", f"epochs = {controller_epochs}")  # the controller
    text += "\n[sweep]\nn_variations = 4\nchunk_size = 4\nspread_percent = { k = 10.0 }\n"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A SaturationLink run brought up to the export stage through the command line."""
    from cosim.cli import main

    root = tmp_path_factory.mktemp("run")
    scenario = _write_scenario(root / "sat.toml", root / "out")
    assert main(["export-fmu", str(scenario), "--no-progress"]) == 0
    return root, scenario


def test_read_run_gives_the_files_of_up_to_date_stages(exported):
    from cosim.pipeline import read_run

    root, scenario = exported
    run = read_run(scenario, "export")
    assert run.artifact("export", "controller.onnx") == root / "out" / "saturation_link" / \
        "export" / "controller.onnx"
    assert set(run.manifests) == {"record", "imitator", "controller", "certify", "export"}
    # the pipeline's artifacts under their contracts (tests/test_contract.py: the spec itself)
    from cosim.contract import read_network_metadata
    from cosim.export.controller_fmu import read_controller_fmu_info

    controller = read_network_metadata(run.artifact("export", "controller.onnx"), kind="controller")
    imitator = read_network_metadata(run.artifact("export", "imitator.onnx"), kind="imitator")
    assert controller.variables == {"state": ("x",), "u": ("u",)} and controller.ts == 0.01
    assert imitator.variables == {"state": ("x",), "input": ("u",), "next_state": ("x",)}
    assert controller.scenario_hash == imitator.scenario_hash == run.scenario.hash
    fmu = read_controller_fmu_info(run.stage_dir("export") / "NeuralController.fmu")
    assert [v["name"] for v in fmu["inputs"]] == ["x"] and fmu["mode"] == "regulation"


def test_sweep_and_adapt_refuse_a_stale_controller(exported, tmp_path, capsys):
    from cosim.cli import main

    root, _ = exported
    # the same run folder, another controller section: the controller stage no longer matches
    stale = _write_scenario(tmp_path / "sat.toml", root / "out", controller_epochs=4)
    run_dir = root / "out" / "saturation_link"
    for argv in (["sweep", str(stale), "--no-progress"],
                 ["adapt", str(stale), "--set", "k=1.5", "--no-progress"]):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert f"stage 'controller' in {run_dir / 'controller'} is stale" in err


def test_adapt_refuses_a_controller_without_its_manifest(exported, tmp_path, capsys):
    from cosim.cli import main

    root, _ = exported
    copy = tmp_path / "out" / "saturation_link"
    shutil.copytree(root / "out" / "saturation_link", copy)
    (copy / "controller" / "manifest.json").unlink()
    scenario = _write_scenario(tmp_path / "sat.toml", tmp_path / "out")
    assert main(["adapt", str(scenario), "--set", "k=1.5", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"stage 'controller' has not finished in {copy / 'controller'}" in err
    assert "cosim train-controller" in err


def test_sweep_and_adapt_of_an_up_to_date_run(exported, tmp_path, capsys):
    """Both commands run on the run read through its manifests, and the adapted controller,
    written by the same contract writer as the pipeline's, exports to an FMU."""
    import json

    from cosim.cli import main
    from cosim.contract import read_network_metadata
    from cosim.export.controller_fmu import export_controller_fmu, read_controller_fmu_info

    root, scenario = exported
    assert main(["sweep", str(scenario), "--workers", "1", "--no-progress"]) == 0
    doc = json.loads((root / "out" / "saturation_link" / "sweep" / "sweep.json").read_text())
    assert doc["network"] == "controller.onnx" and len(doc["variations"]) == 4  # no absolute paths
    assert main(["adapt", str(scenario), "--set", "k=1.6", "--imitator-epochs", "2",
                 "--controller-epochs", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    onnx = Path(out.split("adapted controller: ")[1].split(";")[0])
    contract = read_network_metadata(onnx, kind="controller")
    assert contract.adaptation == {"k": 1.6} and contract.variables["state"] == ("x",)
    fmu = export_controller_fmu(onnx, tmp_path / "adapted.fmu", n_check=500)
    info = read_controller_fmu_info(fmu)
    assert [v["name"] for v in info["inputs"]] == ["x"]
    assert [v["name"] for v in info["outputs"]] == ["u"]
    assert info["contract"] == 1 and info["scenario_hash"] == contract.scenario_hash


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


@pytest.mark.slow
def test_a_robust_run_and_its_side_by_side_sweep(tmp_path, capsys):
    """controller.robust through the command line: the controller stage keeps the nominal
    controller and trains the robust one over the [sweep] spread, the export carries both (the
    robust one with its spread in the contract), and `cosim sweep` runs them side by side."""
    import json

    from cosim.cli import main
    from cosim.contract import read_network_metadata

    scenario = _write_scenario(tmp_path / "sat.toml", tmp_path / "out")
    text = scenario.read_text().replace(
        "batch_size = 32", "batch_size = 32\nrobust = true\nrobust_variants = 2\nrobust_epochs = 2")
    scenario.write_text(text.replace("spread_percent = { k = 10.0 }",
                                     "spread_percent = { k = 20.0, T = 20.0 }"))
    assert main(["export-fmu", str(scenario), "--no-progress"]) == 0
    run_dir = tmp_path / "out" / "saturation_link"
    robust = read_network_metadata(run_dir / "export" / "controller.onnx", kind="controller").robust
    assert robust["parameters"] == ["T", "k"] and len(robust["variants"]) == 2
    assert read_network_metadata(run_dir / "export" / "nominal-controller.onnx",
                                 kind="controller").robust is None
    summary = read_manifest(run_dir / "controller")["summary"]
    assert summary["robust"]["variants"] == robust["variants"]
    assert (run_dir / "controller" / "nominal" / "controller.pt").is_file()
    capsys.readouterr()
    assert main(["sweep", str(scenario), "--workers", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "robust settles faster than the LQR" in out and "nominal settles faster" in out
    doc = json.loads((run_dir / "sweep" / "sweep.json").read_text())
    assert doc["networks"] == {"robust": "controller.onnx", "nominal": "nominal-controller.onnx"}
    assert (run_dir / "sweep" / "sweep_map.png").is_file() and (run_dir / "sweep" / "sweep.html").is_file()


def test_a_plant_level_of_zero_exports_no_certificate(tmp_path):
    """The imitator loop certified but the plant's sampled error leaves no level (c = 0, seen on
    the HydraulicDrive): the exports carry no certificate, where the ONNX contract refuses c = 0."""
    import json
    from types import SimpleNamespace

    from cosim.pipeline import _certificate

    doc = {"P": [[1.0, 0.0], [0.0, 1.0]], "c": 0.0, "state_names": ["a", "b"],
           "imitator_loop": {"spectral_radius": 0.9, "c": 14.5}}
    path = tmp_path / "certificate.json"
    path.write_text(json.dumps(doc))
    ctx = SimpleNamespace(manifests={"certify": {}}, artifact=lambda stage, name: path)
    assert _certificate(ctx) is None
    path.write_text(json.dumps({**doc, "c": 0.25}))
    assert _certificate(ctx) == {"P": doc["P"], "c": 0.25, "states": ["a", "b"],
                                 "spectral_radius": 0.9}
