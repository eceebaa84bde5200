"""The ``cosim`` command through ``main([...])``: help, version, error messages and exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import cosim
from cosim.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_cli_and_printing_help_loads_no_heavy_package():
    code = (
        "import sys, contextlib, io\n"
        "import cosim.cli\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert cosim.cli.main(['--help']) == 0\n"
        "    assert cosim.cli.main(['run', '--help']) == 0\n"
        "heavy = [m for m in ('torch', 'fmpy', 'onnxruntime', 'onnx', 'matplotlib', 'dask')\n"
        "         if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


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
