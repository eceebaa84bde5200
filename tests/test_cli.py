"""The ``cosim`` command through ``main([...])``: help, version, error messages and exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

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


@pytest.mark.parametrize("argv", [[], ["run"], ["nope"], ["fmus", "nope"], ["run", "--nope", "s.toml"]])
def test_usage_errors_are_one_line_with_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    # one line naming the command, as every other error (the usage is what --help prints)
    assert err.count("\n") == 1 and err.startswith("cosim") and "error:" in err
    assert "--help" in err


@pytest.mark.parametrize("argv", [
    ["sweep", "s.toml", "--variations", "0"], ["sweep", "s.toml", "--variations", "-3"],
    ["sweep", "s.toml", "--workers", "0"], ["adapt", "s.toml", "--set", "k=2", "--imitator-epochs", "0"],
    ["adapt", "s.toml", "--set", "k=2", "--controller-epochs", "many"]])
def test_a_count_below_one_is_refused_before_any_run_is_read(argv, capsys):
    # they were answered "stage 'record' has not finished", or reached the sweep
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and argv[-2] in err and ("at least 1" in err or "whole" in err)
    assert err.count("\n") == 1


def test_run_help_names_the_stages(capsys):
    main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "record, imitator, controller, certify, export, validate, report" in out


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


# ---------------------------------------------------------------------------------------------
# Hardening (issue 16): many broken inputs per class, each one line naming the file and the key
# (or the FMU variable, the folder), exit code 2, and no traceback, through main([...]).

def _scenario_table() -> dict:
    import tomllib

    return tomllib.loads(GOOD)


def _broken(tmp_path, edits: dict) -> Path:
    """GOOD with ``edits`` ({"section.key": value}, None deletes) written to tmp_path/bad.toml."""
    table = _scenario_table()
    for dotted, value in edits.items():
        *parents, last = dotted.split(".")
        node = table
        for p in parents:
            node = node.setdefault(p, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(table))
    return path


def _one_line_error(capfd, code: int, *names: str, exit_code: int = 2) -> str:
    """The command failed with ``exit_code`` and one line on stderr that names ``names``; no
    traceback anywhere (fd level: worker processes included)."""
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err, err
    assert code == exit_code, err
    # progress notes of the stages ("[cosim] record: running") may come first; the failure is
    # the one other line
    lines = [line for line in err.splitlines() if not line.startswith("[cosim] ")]
    assert len(lines) == 1 and lines[0].startswith("cosim: error: "), err
    for name in names:
        assert name in lines[0], (name, err)
    return lines[0]


# class 1: meaningless values that `check` refuses (and so does `run`, before anything runs)
MEANING = [
    ({"plant.ts": -0.01}, "plant.ts"),
    ({"plant.ts": 0.0}, "plant.ts"),
    ({"plant.step_size": 0.02}, "plant.step_size"),
    ({"plant.step_size": -0.001}, "plant.step_size"),
    ({"seed": -1}, "seed"),
    ({"name": "../elsewhere"}, "[name]"),
    ({"excitation.frequencies": [0.5, 60.0]}, "excitation.frequencies[1]"),
    ({"excitation.frequencies": [50.0]}, "excitation.frequencies[0]"),
    ({"excitation.frequencies": [-1.0]}, "excitation.frequencies[0]"),
    ({"excitation.frequencies": []}, "excitation.frequencies"),
    ({"excitation.signals": []}, "excitation.signals"),
    ({"excitation.amplitudes": [0.0]}, "excitation.amplitudes[0]"),
    ({"excitation.amplitudes": [0.5, 1.5]}, "excitation.amplitudes[1]"),
    ({"excitation.offsets": [1.0]}, "excitation.offsets[0]"),
    ({"excitation.offsets": []}, "excitation.offsets"),
    ({"excitation.duration": 0.005}, "excitation.duration"),
    ({"excitation.duration": -2.0}, "excitation.duration"),
    ({"excitation.runs_per_category": 0}, "excitation.runs_per_category"),
    ({"excitation.workers": 0}, "excitation.workers"),
    ({"excitation.test_fraction": 1.0}, "excitation.test_fraction"),
    ({"imitator.hidden": [0]}, "imitator.hidden[0]"),
    ({"imitator.linear": -1}, "imitator.linear"),
    ({"imitator.epochs": 0}, "imitator.epochs"),
    ({"imitator.batch_size": 0}, "imitator.batch_size"),
    ({"imitator.learning_rate": -0.001}, "imitator.learning_rate"),
    ({"imitator.patience": 0}, "imitator.patience"),
    ({"imitator.search_target": 0.0}, "imitator.search_target"),
    ({"controller.hidden": [8, 0]}, "controller.hidden[1]"),
    ({"controller.horizon": 0.001}, "controller.horizon"),
    ({"controller.n_train": 0}, "controller.n_train"),
    ({"controller.batch_size": 0}, "controller.batch_size"),
    ({"controller.learning_rate": 0.0}, "controller.learning_rate"),
    ({"controller.model_spread": 1.5}, "controller.model_spread"),
    ({"controller.local_radius": 1.0}, "controller.local_radius"),
    ({"controller.grad_clip": -1.0}, "controller.grad_clip"),
    ({"controller.initial_min": [0.5], "controller.initial_max": [-0.5]}, "controller.initial_max[0]"),
    ({"controller.initial_max": [2.0]}, "controller.initial_max[0]"),
    ({"controller.initial_min": None}, "controller.initial_min"),
    ({"baseline.r": [0.0]}, "baseline.r[0]"),
    ({"baseline.q": [-1.0]}, "baseline.q[0]"),
    ({"baseline.state_max": [0.0]}, "baseline.state_max[0]"),
    ({"baseline.linear_model": "given", "baseline.a": [[1.0]], "baseline.b": [[0.0]]},
     "baseline.linear_model"),
    ({"baseline.linear_model": "given", "baseline.a": [[1.0, 0.0]], "baseline.b": [[1.0]]},
     "baseline.a"),
    ({"validation.initial_state": [1.5]}, "validation.initial_state[0]"),
    ({"validation.bands": [0.0]}, "validation.bands[0]"),
    ({"validation.bands": [0.02, 1.5]}, "validation.bands[1]"),
    ({"validation.n_random": -1}, "validation.n_random"),
    ({"validation.duration": 0.0}, "validation.duration"),
    ({"validation.random_min": [0.5], "validation.random_max": [0.1]}, "validation.random_max[0]"),
    ({"sweep.n_variations": 0}, "sweep.n_variations"),
    ({"sweep.spread_percent": {"k": 150.0}}, "sweep.spread_percent.k"),
    ({"sweep.spread_percent": {"k": -5.0}}, "sweep.spread_percent.k"),
    ({"sweep.chunk_size": 0}, "sweep.chunk_size"),
    ({"sweep.retries": -1}, "sweep.retries"),
    ({"sweep.workers": 0}, "sweep.workers"),
    ({"sweep.duration": 0.001}, "sweep.duration"),
    ({"sweep.range_min": {"k": 1.0}}, "sweep.range_max.k"),
    ({"sweep.range_min": {"k": 3.0}, "sweep.range_max": {"k": 1.0}}, "sweep.range_max.k"),
    ({"sweep.scheduler": "localhost"}, "sweep.scheduler"),
    ({"sweep.scheduler": "tcp://host:port"}, "sweep.scheduler"),
    ({"sweep.scheduler": "http://host:8786"}, "sweep.scheduler"),
    # memory: each of these plans would hold tens of GiB (cosim.feasibility.MEMORY_BOUND is 4 GiB)
    ({"validation.n_random": 10_000_000, "validation.duration": 10.0}, "validation.n_random"),
    ({"excitation.runs_per_category": 100_000, "excitation.duration": 1000.0},
     "excitation.runs_per_category"),
    ({"controller.batch_size": 100_000, "controller.horizon": 100.0}, "controller.batch_size"),
    ({"sweep.n_variations": 100_000_000}, "sweep.n_variations"),
    # the FMU's own limits: declared input range (+-100) and what it refuses at initialization
    ({"plant.input_max": [200.0]}, "plant.input_max[0]"),
    ({"plant.input_min": [-150.0]}, "plant.input_min[0]"),
    ({"plant.parameters": {"T": -0.1}}, "plant.parameters"),
    ({"plant.parameters": {"D": 0.0}}, "plant.parameters"),
    # the second stranger round: keys added since the first, and what it still let through
    ({"validation.bands": []}, "validation.bands"),
    ({"validation.reference.sine_amplitude": 0.1, "validation.reference.sine_frequency": 1000.0},
     "validation.reference.sine_frequency"),
    ({"excitation.start_states": [[5.0]]}, "excitation.start_states[0][0]"),
    ({"sweep.range_min": {"x": 0.0}, "sweep.range_max": {"x": 1.0}}, "sweep.range_min.x"),
    ({"plant.limiters": [{"name": "sat", "variable": "x", "lower": -1.0, "upper": 1.0,
                          "activity": "k"}]}, "plant.limiters[0].activity"),
]


@pytest.mark.parametrize("edits, key", MEANING, ids=[k for _, k in MEANING])
def test_check_refuses_meaningless_values_in_one_line(tmp_path, capfd, edits, key):
    bad = _broken(tmp_path, {"output": str(tmp_path / "runs"), **edits})
    code = main(["check", str(bad)])
    _one_line_error(capfd, code, f"{bad}: ", f"[{key}" if not key.startswith("[") else key)
    assert not (tmp_path / "runs").exists()


def test_run_refuses_what_check_refuses_before_anything_runs(tmp_path, capfd):
    bad = _broken(tmp_path, {"excitation.frequencies": [60.0]})
    code = main(["run", str(bad), "--output", str(tmp_path / "runs"), "--no-progress"])
    _one_line_error(capfd, code, f"{bad}: ", "[excitation.frequencies[0]]", "Nyquist")
    assert not (tmp_path / "runs").exists()


def _fmu_copy(tmp_path, keep, name="Vendor.fmu", extra=()) -> Path:
    """Our SaturationLink FMU rewritten keeping only the entries ``keep(name)`` accepts."""
    import zipfile

    from cosim.plants import build_plant

    src = build_plant("SaturationLink", 2)
    out = tmp_path / name
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            if keep(info.filename):
                zout.writestr(info, zin.read(info))
        for entry, data in extra:
            zout.writestr(entry, data)
    return out


# class 1/2: FMUs that cannot work here, and FMU variables that are not there
FMU_CASES = {
    # sources with <SourceFiles> are built instead (tests/test_source_fmu.py)
    "no binary, no sources": (lambda n: not n.startswith(("binaries/", "sources/")), (),
                              "no binary for this platform"),
    "sources not listed": (lambda n: not n.startswith("binaries/") and n != "modelDescription.xml",
                           "unlisted", "does not list them"),
    "windows only": (lambda n: not n.startswith(("binaries/", "sources/")),
                     (("binaries/win64/SaturationLink.dll", b"MZ"),), "binaries for win64"),
    "not a zip": (None, (), "plant.fmu"),
    "FMI 1.0": (lambda n: n != "modelDescription.xml", "fmi1", "FMI 1.0 is not supported"),
    "binary garbage": (lambda n: n != "binaries/linux64/SaturationLink.so",
                       (("binaries/linux64/SaturationLink.so", b"\x7fELF garbage"),),
                       "cannot load its binary"),
    "binary of another library": (lambda n: n != "binaries/linux64/SaturationLink.so",
                                  (("binaries/linux64/SaturationLink.so", "libm"),),
                                  "cannot load its binary"),
}


@pytest.mark.parametrize("case", list(FMU_CASES))
def test_an_fmu_without_a_binary_for_this_platform_is_one_line(tmp_path, capfd, case):
    keep, extra, expect = FMU_CASES[case]
    if keep is None:
        fmu = tmp_path / "Vendor.fmu"
        fmu.write_bytes(b"this is not a zip archive")
    else:
        if extra in ("unlisted", "fmi1"):
            import re
            import zipfile

            from cosim.plants import build_plant

            with zipfile.ZipFile(build_plant("SaturationLink", 2)) as z:
                md = z.read("modelDescription.xml").decode()
            md = re.sub(r"\s*<SourceFiles>.*?</SourceFiles>", "", md, flags=re.S) \
                if extra == "unlisted" else md.replace('fmiVersion="2.0"', 'fmiVersion="1.0"')
            extra = (("modelDescription.xml", md),)
        if extra and extra[0][1] == "libm":  # a library, but not an FMU's
            import ctypes.util

            libm = Path("/lib/x86_64-linux-gnu") / (ctypes.util.find_library("m") or "libm.so.6")
            extra = ((extra[0][0], libm.read_bytes()),)
        fmu = _fmu_copy(tmp_path, keep, extra=extra)
    bad = _broken(tmp_path, {"plant.fmu": fmu.name, "output": str(tmp_path / "runs")})
    cwd = Path.cwd()
    for command in ("check", "record"):
        code = main([command, str(bad), "--no-progress"] if command == "record" else [command, str(bad)])
        _one_line_error(capfd, code, f"{bad}: ", "[plant.fmu]", expect)
        # FMPy changes the working directory to load a library and leaves it there on failure
        assert Path.cwd() == cwd
    assert not (tmp_path / "runs").exists()


VARIABLES = [
    ({"plant.states": ["nope"], "plant.limiters": None}, "plant.states[0]", "'nope'"),
    ({"plant.outputs": ["y"]}, "plant.outputs[0]", "'y'"),
    ({"plant.inputs": ["k"]}, "plant.inputs[0]", "causality"),
    ({"plant.parameters": {"Tau": 0.1}}, "plant.parameters.Tau", "'Tau'"),
    ({"sweep.spread_percent": {"x": 10.0}}, "sweep.spread_percent.x", "causality"),
    ({"plant.interface": "me", "plant.fmi_version": 3}, "plant.fmi_version", "FMI 2.0"),
]


@pytest.mark.parametrize("edits, key, expect", VARIABLES, ids=[k for _, k, _ in VARIABLES])
def test_an_fmu_variable_that_does_not_fit_is_one_line(tmp_path, capfd, edits, key, expect):
    fmu = _fmu_copy(tmp_path, lambda n: True, name="Mine.fmu")
    bad = _broken(tmp_path, {"plant.fmu": fmu.name, **edits})
    code = main(["check", str(bad)])
    _one_line_error(capfd, code, f"{bad}: ", f"[{key}]", expect)


# class 2: files and folders: the scenario file itself, the output folder
def test_a_scenario_file_that_is_not_utf8_is_one_line(tmp_path, capfd):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(GOOD.replace("# ", "# caf\xe9 ", 1).encode("latin-1"))
    _one_line_error(capfd, main(["check", str(bad)]), f"{bad}: ", "not UTF-8")


@pytest.mark.parametrize("what", ["folder", "missing", "not toml", "binary", "empty"])
def test_a_scenario_file_that_cannot_be_read_is_one_line(tmp_path, capfd, what):
    path = tmp_path / "scenario.toml"
    if what == "folder":
        path.mkdir()
    elif what == "not toml":
        path.write_text("name = saturation\n[plant\n")
    elif what == "binary":
        path.write_bytes(bytes(range(256)))
    elif what == "empty":
        path.write_text("")
    _one_line_error(capfd, main(["check", str(path)]), str(path))


@pytest.mark.parametrize("where", ["a file", "under a file", "read-only place", "run folder a file",
                                   "run folder a link to nowhere"])
@pytest.mark.parametrize("command", ["check", "run"])
def test_an_output_folder_that_cannot_be_written_is_one_line(tmp_path, capfd, where, command):
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    output = {"a file": blocker, "under a file": blocker / "runs",
              "read-only place": Path("/proc/cosim-runs")}.get(where, tmp_path)
    if where == "run folder a file":
        (tmp_path / "saturation_link").write_text("a file where the run folder goes")
    if where == "run folder a link to nowhere":
        (tmp_path / "saturation_link").symlink_to(tmp_path / "removed")
    argv = [command, str(good), "--output", str(output)] + (["--no-progress"] if command == "run" else [])
    _one_line_error(capfd, main(argv), f"{good}: ", "[output]")


def test_a_damaged_manifest_makes_its_stage_run_again(tmp_path, capfd):
    import json

    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    argv = ["record", str(good), "--output", str(tmp_path / "runs"), "--no-progress"]
    assert main(argv) == 0
    manifest = tmp_path / "runs" / "saturation_link" / "record" / "manifest.json"
    for damage in ("[]", "{not json"):  # valid JSON of the wrong shape was exit 3
        manifest.write_text(damage)
        assert main(argv) == 0
        out, err = capfd.readouterr()
        assert "Traceback" not in out + err and "record: done" in err, err
        assert isinstance(json.loads(manifest.read_text()), dict)


def test_errors_raised_inside_a_stage_get_the_file_and_stay_one_line(tmp_path, capfd, monkeypatch):
    import cosim.recording
    from cosim.errors import FMUError, ScenarioError

    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    argv = ["record", str(good), "--output", str(tmp_path / "runs"), "--no-progress"]
    raised = [
        (ScenarioError("lost its file on the way", "excitation.duration"),
         [f"{good}: ", "[excitation.duration]"]),
        (FMUError("at t = 0.5 s", function="fmi2DoStep", status="Error",
                  log="[Error] one\n[Error] two: the reason", fmu="SaturationLink-fmi2.fmu"),
         ["fmi2DoStep returned Error", "the reason"]),
        (PermissionError(13, "Permission denied", str(tmp_path / "runs" / "x.npz")),
         [str(tmp_path / "runs" / "x.npz"), "Permission denied"]),
        (IsADirectoryError(21, "Is a directory", str(tmp_path / "runs")), [str(tmp_path / "runs")]),
    ]
    for error, names in raised:
        def fail(*args, error=error, **kwargs):
            raise error

        monkeypatch.setattr(cosim.recording, "record_excitation", fail)
        _one_line_error(capfd, main(argv), *names)


def test_errors_keep_their_key_and_file_across_processes():
    import pickle

    from cosim.errors import FMUError, ScenarioError

    err = pickle.loads(pickle.dumps(ScenarioError("bad", "plant.ts", "s.toml")))
    assert (err.reason, err.key, err.path, str(err)) == ("bad", "plant.ts", "s.toml",
                                                         "s.toml: [plant.ts] bad")
    fmu = pickle.loads(pickle.dumps(FMUError("x", function="fmi2DoStep", status="Error", log="l",
                                             fmu="A.fmu")))
    assert (fmu.function, fmu.status, fmu.log, fmu.fmu) == ("fmi2DoStep", "Error", "l", "A.fmu")


def test_an_unexpected_exception_is_one_line_with_exit_3(tmp_path, capfd, monkeypatch):
    import cosim.scenario

    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug\nover two lines")

    monkeypatch.setattr(cosim.scenario, "load_scenario", bug)
    monkeypatch.delenv("COSIM_DEBUG", raising=False)
    code = main(["check", str(tmp_path / "x.toml")])
    out, err = capfd.readouterr()
    assert code == 3 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("cosim: internal error: ZeroDivisionError: a bug over two lines")


# class 4: the Dask scheduler of a sweep
def _sweep_ready(tmp_path) -> tuple[Path, Path]:
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    w = numpy_helper.from_array(np.array([[-0.5]]), name="w")
    graph = helper.make_graph([helper.make_node("MatMul", ["state", "w"], ["u"])], "gain",
                              [helper.make_tensor_value_info("state", TensorProto.DOUBLE, ["b", 1])],
                              [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["b", 1])],
                              initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    # a controller under the contract (cosim sweep --controller refuses any other)
    from cosim.contract import network_metadata

    props = network_metadata("controller", "regulation", variables={"state": ["x"], "u": ["u"]},
                             units={}, ts=0.01, structure={"layers": [1, 1]})
    helper.set_model_props(model, {k: json.dumps(v) for k, v in props.items()})
    onnx_path = tmp_path / "controller.onnx"
    onnx.save(model, onnx_path)
    return good, onnx_path


@pytest.mark.parametrize("address", ["localhost", "tcp://127.0.0.1", "tcp://127.0.0.1:99999",
                                     "http://127.0.0.1:8786", "tcp://:8786", "tcp://a b:8786",
                                     "tcp://127.0.0.1:port"])
def test_a_malformed_scheduler_address_is_one_line(tmp_path, capfd, address):
    good, onnx_path = _sweep_ready(tmp_path)
    code = main(["sweep", str(good), "--scheduler", address, "--controller", str(onnx_path),
                 "--output", str(tmp_path / "runs"), "--no-progress"])
    _one_line_error(capfd, code, "[--scheduler]", "not a Dask scheduler address")


def test_a_refused_connection_fails_within_seconds_in_one_line(tmp_path, capfd):
    import socket
    import time

    good, onnx_path = _sweep_ready(tmp_path)
    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    code = main(["sweep", str(good), "--scheduler", f"tcp://127.0.0.1:{port}", "--controller",
                 str(onnx_path), "--output", str(tmp_path / "runs"), "--no-progress"])
    elapsed = time.monotonic() - t0
    _one_line_error(capfd, code, f"tcp://127.0.0.1:{port}", "cannot reach the Dask scheduler")
    assert elapsed < 15, elapsed  # the connect timeout is 5 s; the rest is loading the scenario


def test_certify_is_a_stage_command(capsys):
    assert main(["certify", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "Lyapunov function" in out and "--force" in out
