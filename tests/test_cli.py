"""The ``cosim`` command through ``main([...])``: help, version, error messages and exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import cosim
from cosim.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_cli_and_the_pipeline_and_printing_help_loads_no_heavy_package():
    code = (
        "import sys, contextlib, io\n"
        "import cosim.cli, cosim.pipeline, cosim.report, cosim.scenario\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert cosim.cli.main(['--help']) == 0\n"
        "    assert cosim.cli.main(['run', '--help']) == 0\n"
        "heavy = [m for m in ('torch', 'fmpy', 'onnxruntime', 'onnx', 'matplotlib', 'dask')\n"
        "         if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_help_alone_imports_not_even_numpy():
    # `cosim --help` should be instant: the CLI module itself stays on the standard library.
    code = (
        "import sys, contextlib, io\n"
        "import cosim.cli\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert cosim.cli.main(['--help']) == 0\n"
        "    assert cosim.cli.main(['sweep', '--help']) == 0\n"
        "print('numpy' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("argv", [
    ["--help"], ["run", "--help"], ["record", "--help"], ["train-imitator", "--help"],
    ["train-controller", "--help"], ["export-fmu", "--help"], ["validate", "--help"],
    ["report", "--help"], ["check", "--help"], ["fmus", "--help"], ["fmus", "list", "--help"],
    ["fmus", "build", "--help"], ["fmus", "info", "--help"],
])
def test_every_level_has_help(argv, capsys):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: cosim")


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cosim {cosim.__version__}"


def test_usage_errors_exit_with_2(capsys):
    assert main([]) == 2
    assert main(["run"]) == 2
    assert "scenario" in capsys.readouterr().err


def test_run_help_names_the_stages(capsys):
    main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "record, imitator, controller, export, validate, report" in out


def test_a_missing_scenario_file_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "absent.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "scenario file not found" in err


def test_registered_extension_commands_appear(monkeypatch, tmp_path, capsys):
    (tmp_path / "cosim_fake_ext.py").write_text(
        "def add_cli_commands(register):\n"
        "    def configure(p):\n"
        "        p.add_argument('n', type=int)\n"
        "    register('twice', 'print twice n', configure, lambda args: print(2 * args.n) or 0)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr("cosim.cli.COMMAND_MODULES", ("cosim_fake_ext", "cosim_absent_module"))
    assert main(["twice", "21"]) == 0
    assert capsys.readouterr().out.strip() == "42"


GOOD = (ROOT / "scenarios" / "saturation_link.toml").read_text()


@pytest.mark.parametrize("edit, expect", [
    (("[plant]\n", "[plant]\nstatez = [\"x\"]\n"), "[plant.statez] unknown key 'statez'; did you mean 'states'?"),
    (("ts = 0.01", "ts = \"fast\""), "[plant.ts] expected a number, got 'fast'"),
    (('states = ["x"]', 'states = ["xx"]'), "[plant.states[0]] SaturationLink-fmi2.fmu has no variable 'xx'; nearest: x"),
    (('fmu = "SaturationLink"', 'fmu = "plants/Missing.fmu"'), "[plant.fmu] FMU file not found:"),
    (('fmu = "SaturationLink"', 'fmu = "SaturatonLink"'), "did you mean 'SaturationLink'"),
])
@pytest.mark.parametrize("command", ["run", "check", "record"])
def test_a_broken_scenario_is_one_line_naming_it_and_exit_2(tmp_path, capsys, edit, expect, command):
    old, new = edit
    assert old in GOOD
    # The variable check runs against the FMU before anything else: `xx` also has to be the
    # limited variable for the file to parse.
    text = GOOD.replace(old, new, 1)
    if new == 'states = ["xx"]':
        text = text.replace('variable = "x"', 'variable = "xx"')
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    code = main([command, str(bad), "--output", str(tmp_path / "runs"), "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(f"cosim: error: {bad}: ")
    assert expect in err
    assert not (tmp_path / "runs").exists()  # nothing ran


@pytest.mark.parametrize("name, plant", [("saturation_link", "SaturationLink"),
                                         ("hard_stop_link", "HardStopLink"),
                                         ("hydraulic_drive", "HydraulicDrive")])
def test_check_accepts_the_ready_scenarios(capsys, name, plant):
    assert main(["check", str(ROOT / "scenarios" / f"{name}.toml")]) == 0
    assert capsys.readouterr().out.strip().endswith(f"(scenario '{name}', plant {plant})")


def test_unknown_stage_for_from_is_exit_2(capsys):
    code = main(["run", str(ROOT / "scenarios" / "saturation_link.toml"), "--from", "training"])
    assert code == 2
    assert "unknown stage 'training'" in capsys.readouterr().err


def test_an_interrupt_exits_130_and_says_the_run_resumes(monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("cosim.pipeline.run_pipeline", interrupted)
    assert main(["run", str(ROOT / "scenarios" / "saturation_link.toml")]) == 130
    assert "resume" in capsys.readouterr().err


def test_fmus_list_and_info(capsys):
    assert main(["fmus", "list"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert names == ["SaturationLink", "HardStopLink", "HydraulicDrive"]
    assert main(["fmus", "info", "HydraulicDrive"]) == 0
    out = capsys.readouterr().out
    for var in ("gamma", "p", "omega", "phi", "gamma_limited", "p_limited", "solver_step"):
        assert var in out
    assert "Co-Simulation (cs)" in out and "Model Exchange (me)" in out


@pytest.mark.parametrize("argv, version", [([], 2), (["--fmi-version", "3"], 3),
                                           (["--fmi-version", "2"], 2)])
def test_export_fmu_passes_the_fmi_version_to_the_export_stage(argv, version, monkeypatch):
    seen = {}

    def fake_run_pipeline(scenario, **kwargs):
        seen["version"], seen["until"] = scenario.export.fmi_version, kwargs.get("until")
        raise KeyboardInterrupt  # stop here: the real chain runs in tests/test_pipeline.py

    monkeypatch.setattr("cosim.pipeline.run_pipeline", fake_run_pipeline)
    path = ROOT / "scenarios" / "saturation_link.toml"
    assert main(["export-fmu", str(path), *argv]) == 130
    assert seen == {"version": version, "until": "export"}


def test_export_fmu_refuses_other_fmi_versions(capsys):
    assert main(["export-fmu", str(ROOT / "scenarios" / "saturation_link.toml"),
                 "--fmi-version", "1"]) == 2
    assert "--fmi-version: invalid choice: 1" in capsys.readouterr().err


def test_report_of_a_run_folder(tmp_path, capsys):
    stage = tmp_path / "run" / "record"
    stage.mkdir(parents=True)
    (stage / "manifest.json").write_text(
        '{"stage": "record", "scenario": "s", "artifacts": {}, "summary": {"tables": [{"title": '
        '"category balance", "columns": ["category", "runs"], "rows": [["none", 3]]}]}}')
    assert main(["report", str(tmp_path / "run")]) == 0
    page = tmp_path / "run" / "report" / "report.html"
    assert capsys.readouterr().out.strip() == f"report: {page.resolve()}"
    assert "<td>none</td><td>3</td>" in page.read_text()
