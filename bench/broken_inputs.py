"""A stranger's round (issue 16): broken inputs of every class through ``cosim.cli.main``, as a new
user would make them, and what each gets.

    python bench/broken_inputs.py [--only CLASS] [--keep DIR]

Classes: scenario values (every section, the keys added since the first round included),
scenario files, FMUs, output folders, interrupted or damaged runs, command-line options. Each
case runs ``main([...])`` in this process with stdout and stderr captured at the file-descriptor
level (so a worker's traceback is seen too) and a time limit; it is classed as
- ``one-line``: exit 2 and a single ``cosim: error:`` line (``cosim <command>: error:`` for a
  command-line mistake; the promised answer),
- ``ok``: exit 0 where the input is fine after all (said so in the table),
- ``TRACEBACK``, ``EXIT 0`` (on meaningless input), ``EXIT n`` (another code, or several lines),
  ``NO ANSWER`` (past the limit): bugs.
Prints one row per case and the count per class and outcome; exit 1 when any case is a bug.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import sys
import tempfile
import time
import tomllib
import zipfile
from collections import Counter
from pathlib import Path

import tomli_w

from cosim.stages import MARKER

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "scenarios" / "saturation_link.toml").read_text()
LIMIT_S = 240


class _NoAnswer(BaseException):
    """Raised by the alarm: past the time limit (a BaseException, so main does not catch it)."""


def scenario(folder: Path, edits: dict | None = None, name: str = "bad.toml") -> Path:
    """GOOD with ``edits`` ({"section.key": value}, None deletes) and output under ``folder``."""
    table = tomllib.loads(GOOD)
    table["output"] = str(folder / "runs")
    for dotted, value in (edits or {}).items():
        *parents, last = dotted.split(".")
        node = table
        for p in parents:
            node = node.setdefault(p, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    path = folder / name
    path.write_text(tomli_w.dumps(table))
    return path


def fmu_copy(folder: Path, name="Vendor.fmu", keep=lambda n: True, edit=None, extra=()) -> Path:
    """Our SaturationLink FMU (FMI 2.0) rewritten: entries ``keep`` accepts, ``edit(name, data)``."""
    from cosim.plants import build_plant

    out = folder / name
    with zipfile.ZipFile(build_plant("SaturationLink", 2)) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            if keep(info.filename):
                data = zin.read(info)
                zout.writestr(info.filename, edit(info.filename, data) if edit else data)
        for entry, data in extra:
            zout.writestr(entry, data)
    return out


def _md_edit(pattern: str, replacement: str):
    def edit(name: str, data: bytes) -> bytes:
        if name != "modelDescription.xml":
            return data
        return re.sub(pattern, replacement, data.decode(), count=1, flags=re.S).encode()
    return edit


def _with_fmu(folder: Path, fmu: Path, edits: dict | None = None) -> list[str]:
    return ["check", str(scenario(folder, {"plant.fmu": str(fmu), **(edits or {})}))]


# ---- the cases: (name, setup(folder) -> argv) per class --------------------------------------

def _values():
    bad = {
        # [certificate] (added with the certify stage)
        "certificate.margin = 0": {"certificate.margin": 0.0},
        "certificate.margin = 1": {"certificate.margin": 1.0},
        "certificate.grid = 1": {"certificate.grid": 1},
        "certificate.bisections = -1": {"certificate.bisections": -1},
        "certificate.time_limit = 0": {"certificate.time_limit": 0.0},
        "certificate.node_limit = 0": {"certificate.node_limit": 0},
        "certificate.c_max_factor = 0.5": {"certificate.c_max_factor": 0.5},
        "certificate.n_error = 1": {"certificate.n_error": 1},
        "certificate.safety = 0.5": {"certificate.safety": 0.5},
        "certificate.n_boundary = 0": {"certificate.n_boundary": 0},
        "certificate.duration = -1": {"certificate.duration": -1.0},
        "certificate.tolerance = 2": {"certificate.tolerance": 2.0},
        "certificate.unknown key": {"certificate.levels": 3},
        "controller.certificate_weight = -1": {"controller.certificate_weight": -1.0},
        # tracking and [validation.reference] (added with tracking)
        "controller.mode = bogus": {"controller.mode": "bogus"},
        "tracking without reference": {"controller.mode": "tracking"},
        "reference.times decreasing": {"validation.reference.times": [1.0, 0.5],
                                       "validation.reference.values": [[0.1], [0.2]]},
        "reference values length": {"validation.reference.times": [0.0, 0.5],
                                    "validation.reference.values": [[0.1]]},
        "reference.sine_frequency 1e3": {"validation.reference.sine_amplitude": 0.1,
                                         "validation.reference.sine_frequency": 1000.0},
        "reference.csv missing": {"validation.reference.csv": "nowhere.csv"},
        "reference.step_min > step_max": {"validation.reference.step_min": 0.5,
                                          "validation.reference.step_max": 0.1},
        "reference.sequence_steps = 0": {"validation.reference.sequence_steps": 0},
        "reference.step_interval = 0": {"validation.reference.step_interval": 0.0},
        # export (added with --fmi-version)
        "export.fmi_version = 4": {"export.fmi_version": 4},
        "export.fmi_version = '3'": {"export.fmi_version": "3"},
        # sweep
        "sweep.range_min > range_max": {"sweep.range_min": {"k": 3.0}, "sweep.range_max": {"k": 1.0}},
        "sweep.range_min of a state": {"sweep.range_min": {"x": 0.0}, "sweep.range_max": {"x": 1.0}},
        "sweep.range_min only": {"sweep.range_min": {"k": 1.0}},
        "sweep.initial = bogus": {"sweep.initial": "bogus"},
        "sweep.n_variations = 0": {"sweep.n_variations": 0},
        "sweep.chunk_size = 0": {"sweep.chunk_size": 0},
        "sweep.spread_percent.k = 150": {"sweep.spread_percent": {"k": 150.0}},
        # excitation
        "excitation.start_states length": {"excitation.start_states": [[0.1, 0.2]]},
        "excitation.start_states beyond limiter": {"excitation.start_states": [[5.0]]},
        "excitation.start_states nan": {"excitation.start_states": [[float("nan")]]},
        "excitation.zero_mean = sometimes": {"excitation.zero_mean": "sometimes"},
        "excitation.signals = [square]": {"excitation.signals": ["square"]},
        "excitation.signals = []": {"excitation.signals": []},
        "excitation.frequencies = []": {"excitation.frequencies": []},
        "excitation.amplitudes = [0]": {"excitation.amplitudes": [0.0]},
        "excitation.duration = inf": {"excitation.duration": float("inf")},
        "excitation.offsets beyond input": {"excitation.offsets": [5.0]},
        # plant
        "plant.ts = nan": {"plant.ts": float("nan")},
        "plant.ts = inf": {"plant.ts": float("inf")},
        "plant.ts = true": {"plant.ts": True},
        "plant.initial_parameters unknown": {"plant.initial_parameters": {"x": "x_start"}},
        "plant.parameters.k = nan": {"plant.parameters": {"k": float("nan")}},
        "plant.parameters.T = 0": {"plant.parameters": {"T": 0.0}},
        "limiter lower > upper": {"plant.limiters": [{"name": "sat", "variable": "x", "lower": 1.0,
                                                      "upper": -1.0, "activity": "x_limited"}]},
        "limiter activity not an output": {"plant.limiters": [{"name": "sat", "variable": "x",
                                                               "lower": -1.0, "upper": 1.0,
                                                               "activity": "k"}]},
        "limiter variable not a state": {"plant.limiters": [{"name": "sat", "variable": "u",
                                                             "lower": -1.0, "upper": 1.0}]},
        "two limiters with one name": {"plant.limiters": [
            {"name": "sat", "variable": "x", "lower": -1.0, "upper": 1.0},
            {"name": "sat", "variable": "x", "lower": -0.5, "upper": 0.5}]},
        "input_min = input_max": {"plant.input_min": [1.0], "plant.input_max": [1.0]},
        "input_min nan": {"plant.input_min": [float("nan")]},
        # baseline, controller, validation
        "baseline.linear_model = given, no a": {"baseline.linear_model": "given"},
        "baseline.a wrong shape": {"baseline.linear_model": "given", "baseline.a": [[1.0, 2.0]],
                                   "baseline.b": [[1.0]]},
        "baseline.q length": {"baseline.q": [1.0, 2.0]},
        "controller.hidden = []": {"controller.hidden": []},
        "controller.initial_min > max": {"controller.initial_min": [1.0],
                                         "controller.initial_max": [-1.0]},
        "controller.initial_max inf": {"controller.initial_max": [float("inf")]},
        "imitator.hidden = []": {"imitator.hidden": []},
        "validation.bands = []": {"validation.bands": []},
        "validation.initial_state length": {"validation.initial_state": [0.1, 0.2]},
        "validation.initial_state nan": {"validation.initial_state": [float("nan")]},
        "validation.random_min > random_max": {"validation.random_min": [0.5],
                                               "validation.random_max": [-0.5]},
        # top level
        "name = ''": {"name": ""},
        "name = '.'": {"name": "."},
        "seed = 2**63-1": {"seed": 2**63 - 1},
        "output = ''": {"output": ""},
    }
    return {k: (lambda folder, e=e: ["check", str(scenario(folder, e))]) for k, e in bad.items()}


def _files():
    def write(content: bytes | str, name="s.toml"):
        def setup(folder):
            p = folder / name
            p.write_bytes(content if isinstance(content, bytes) else content.encode())
            return ["check", str(p)]
        return setup

    def loop(folder):
        p = folder / "loop.toml"
        os.symlink(p, p)
        return ["check", str(p)]

    return {
        "UTF-8 with BOM": write("\ufeff" + GOOD),
        "UTF-16": write(GOOD.encode("utf-16")),
        "NUL bytes": write(GOOD.encode() + b"\0\0"),
        "duplicate key": write(GOOD.replace("seed = 0", "seed = 0\nseed = 1")),
        "a section twice": write(GOOD + "\n[plant]\nts = 0.02\n"),
        "symlink loop": loop,
        "scenario given as a folder with .toml": lambda folder: (folder / "d.toml").mkdir() or
        ["check", str(folder / "d.toml")],
        "a TOML list at the top": write("plant = [1, 2]\n" + GOOD.split("[plant]", 1)[0]),
        "only a name": write('name = "x"\n'),
        "huge number": write(GOOD.replace("seed = 0", "seed = 99999999999999999999")),
    }


def _fmus():
    def vendor(**kw):
        return lambda folder: _with_fmu(folder, fmu_copy(folder, **kw))

    def write(data: bytes):
        def setup(folder):
            p = folder / "Vendor.fmu"
            p.write_bytes(data)
            return _with_fmu(folder, p)
        return setup

    so = "binaries/linux64/SaturationLink.so"
    return {
        "empty file": write(b""),
        "zip without modelDescription": vendor(keep=lambda n: n != "modelDescription.xml"),
        "modelDescription not XML": vendor(edit=lambda n, d: b"<fmiModel" if n == "modelDescription.xml" else d),
        "FMI 1.0": vendor(edit=_md_edit(r'fmiVersion="2.0"', 'fmiVersion="1.0"')),
        "no CS or ME element": vendor(edit=_md_edit(r"<CoSimulation.*?</CoSimulation>|<CoSimulation[^>]*/>", "")),
        "guid changed": vendor(edit=_md_edit(r'guid="[^"]*"', 'guid="{00000000-0000-0000-0000-000000000000}"')),
        "binary garbage": vendor(keep=lambda n: n != so, extra=((so, b"\x7fELF garbage"),)),
        "binary of another library": vendor(keep=lambda n: n != so,
                                             extra=((so, Path("/usr/lib/x86_64-linux-gnu/libm.so.6").read_bytes()),)),
        "model identifier changed": vendor(edit=_md_edit(r'modelIdentifier="SaturationLink"',
                                                          'modelIdentifier="Other"')),
        "a folder named .fmu": lambda folder: (folder / "Dir.fmu").mkdir() or _with_fmu(folder, folder / "Dir.fmu"),
        "dangling symlink": lambda folder: os.symlink(folder / "none.fmu", folder / "Link.fmu") or
        _with_fmu(folder, folder / "Link.fmu"),
        "state variable a String": vendor(edit=_md_edit(r'(<ScalarVariable name="x"[^>]*>\s*)<Real[^>]*/>', r"\1<String/>")),
        "input declared min > max": vendor(edit=_md_edit(r'(<ScalarVariable name="u".*?<Real)', r'\1 min="5" max="-5"')),
    }


def _outputs():
    def out(path_of):
        def setup(folder):
            return ["check", str(scenario(folder)), "--output", str(path_of(folder))]
        return setup

    def stage_is_file(folder):
        run = folder / "runs" / "saturation_link"
        run.mkdir(parents=True)
        (run / "record").write_text("not a folder")
        return ["record", str(scenario(folder)), "--no-progress"]

    return {
        "name too long": out(lambda f: f / ("x" * 300)),
        "/dev/null": out(lambda f: Path("/dev/null")),
        "under /dev/null": out(lambda f: Path("/dev/null/runs")),
        "/proc": out(lambda f: Path("/proc/cosim")),
        "/sys": out(lambda f: Path("/sys/cosim")),
        "the FMU cache file": out(lambda f: Path(os.environ["COSIM_CACHE"]) / "x.fmu" / "runs"),
        "stage folder is a file": stage_is_file,
        "run folder a symlink to nowhere": lambda folder: (folder / "runs").mkdir() or
        os.symlink(folder / "nowhere", folder / "runs" / "saturation_link") or
        ["check", str(scenario(folder))],
    }


def _damaged_runs():
    """A finished ``record`` stage, then damaged; the next command must cope (or say why)."""
    def after_record(damage, command=("record",)):
        def setup(folder):
            from cosim.cli import main

            s = scenario(folder)
            if main(["record", str(s), "--no-progress"]) != 0:
                raise RuntimeError("record failed on the good scenario")
            damage(folder / "runs" / "saturation_link" / "record")
            if command == ("report-dir",):
                return ["report", str(folder / "runs" / "saturation_link")]
            return [*command, str(s), "--no-progress"]
        return setup

    def truncate(name):
        return lambda d: (d / name).write_bytes((d / name).read_bytes()[:100])

    return {
        "recording truncated, record": after_record(truncate("recording.npz")),
        "recording truncated, train-imitator": after_record(truncate("recording.npz"), ("train-imitator",)),
        "manifest garbage": after_record(lambda d: (d / "manifest.json").write_text("{not json")),
        "manifest a list": after_record(lambda d: (d / "manifest.json").write_text("[]")),
        "manifest removed, marker left": after_record(
            lambda d: ((d / "manifest.json").unlink(), (d / MARKER).write_text("{}"))),
        "stale temporaries": after_record(lambda d: (d / "recording.npz.tmp123").write_bytes(b"x")),
        "recording removed": after_record(lambda d: (d / "recording.npz").unlink()),
        "recording replaced by folder": after_record(
            lambda d: ((d / "recording.npz").unlink(), (d / "recording.npz").mkdir())),
        "report of the half run folder": after_record(lambda d: None, ("report-dir",)),
        "sweep before training": after_record(lambda d: None, ("sweep", "--variations", "4")),
        "adapt before training": after_record(lambda d: None, ("adapt", "--set", "k=2.2")),
    }


def _interrupted():
    """``record`` in a process of its own, stopped by a signal once its stage has started; then
    the same command again, which must finish (resume or redo) and leave no temporaries."""
    def stopped(sig: int, after_s: float = 0.0):
        def setup(folder):
            import subprocess

            s = scenario(folder)
            code = f"import sys; from cosim.cli import main; sys.exit(main(['record', {str(s)!r}, '--no-progress']))"
            proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, start_new_session=True)
            marker = folder / "runs" / "saturation_link" / "record" / MARKER
            t0 = time.time()
            while not marker.exists() and proc.poll() is None and time.time() - t0 < 120:
                time.sleep(0.05)
            time.sleep(after_s)
            os.killpg(proc.pid, sig)
            proc.wait()
            return ["record", str(s), "--no-progress"]
        return setup

    return {
        "SIGKILL at the stage's start": stopped(signal.SIGKILL),
        "SIGKILL 2 s into the stage": stopped(signal.SIGKILL, 2.0),
        "SIGINT 2 s into the stage": stopped(signal.SIGINT, 2.0),
        "SIGTERM 2 s into the stage": stopped(signal.SIGTERM, 2.0),
    }


def _options():
    def cmd(*args, good=True):
        def setup(folder):
            return [a.replace("{s}", str(scenario(folder))) for a in args]
        return setup

    return {
        "adapt --set k": cmd("adapt", "{s}", "--set", "k"),
        "adapt --set k=abc": cmd("adapt", "{s}", "--set", "k=abc"),
        "adapt --set nope=1": cmd("adapt", "{s}", "--set", "nope=1"),
        "adapt --set x=1 (a state)": cmd("adapt", "{s}", "--set", "x=1"),
        "adapt --imitator-epochs 0": cmd("adapt", "{s}", "--set", "k=2", "--imitator-epochs", "0"),
        "sweep --variations 0": cmd("sweep", "{s}", "--variations", "0"),
        "sweep --variations -3": cmd("sweep", "{s}", "--variations", "-3"),
        "sweep --workers 0": cmd("sweep", "{s}", "--workers", "0"),
        "sweep --controller missing": cmd("sweep", "{s}", "--controller", "/nowhere.onnx"),
        "sweep --controller not onnx": cmd("sweep", "{s}", "--controller", str(ROOT / "README.md")),
        "sweep --scheduler tcp://": cmd("sweep", "{s}", "--scheduler", "tcp://"),
        "report of a missing folder": cmd("report", "/nowhere/at/all"),
        "report of an empty folder": lambda folder: ["report", str(folder)],
        "fmus info of a missing file": cmd("fmus", "info", "/nowhere.fmu"),
        "fmus info of a text file": cmd("fmus", "info", str(ROOT / "README.md")),
        "fmus build unknown plant": cmd("fmus", "build", "Nope"),
        "fmus build --out-dir a file": cmd("fmus", "build", "SaturationLink", "--out-dir",
                                           str(ROOT / "README.md")),
        "run --from unknown stage": cmd("run", "{s}", "--from", "nope"),
    }


CLASSES = {"scenario values": _values, "scenario files": _files, "FMUs": _fmus,
           "output folders": _outputs, "damaged runs": _damaged_runs, "interrupted": _interrupted,
           "options": _options}


def run_case(argv: list[str]) -> tuple[int | None, str, str, float]:
    """(exit code or None past the limit, stdout, stderr, seconds) of ``main(argv)``."""
    from cosim.cli import main

    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        sys.stdout.flush(), sys.stderr.flush()
        os.dup2(out.fileno(), 1), os.dup2(err.fileno(), 2)

        def alarm(*_):
            raise _NoAnswer()

        signal.signal(signal.SIGALRM, alarm)
        signal.alarm(LIMIT_S)
        t0 = time.perf_counter()
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else 2
        except _NoAnswer:
            code = None
        except BaseException as exc:  # noqa: BLE001 - what escapes main is itself the finding
            import traceback

            traceback.print_exc()
            code = f"raised {type(exc).__name__}"
        finally:
            signal.alarm(0)
            sys.stdout.flush(), sys.stderr.flush()
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
            os.close(saved[0]), os.close(saved[1])
        seconds = time.perf_counter() - t0
        out.seek(0), err.seek(0)
        return code, out.read().decode(errors="replace"), err.read().decode(errors="replace"), seconds


def classify(code, out: str, err: str) -> tuple[str, str]:
    if code is None:
        return "NO ANSWER", ""
    if "Traceback" in out + err:
        return "TRACEBACK", err.strip().splitlines()[-1] if err.strip() else ""
    lines = [line for line in err.splitlines()
             if line.strip() and not line.startswith(("[cosim] ", "cosim: warning: "))]
    if code == 0:
        return "ok", (out.strip().splitlines() or [""])[-1]
    # "cosim: error: ..." or, for a command-line mistake, "cosim <command>: error: ..."
    if code == 2 and len(lines) == 1 and re.match(r"cosim( [a-z-]+)*: error: ", lines[0]):
        return "one-line", lines[0]
    return f"EXIT {code}", " / ".join(lines[-3:])


def _temporaries(runs: Path) -> list[str]:
    """Temporaries of killed writers (``cosim.artifacts.is_temporary``) and stage markers left in
    the run folders after a command that finished."""
    from cosim.artifacts import is_temporary

    if not runs.is_dir():
        return []
    return sorted(str(p.relative_to(runs)) for p in runs.rglob("*")
                  if is_temporary(p) or p.name == MARKER)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=list(CLASSES))
    parser.add_argument("--keep", help="folder for the cases (default: temporary)")
    args = parser.parse_args()
    base = Path(args.keep or tempfile.mkdtemp(prefix="cosim-broken-"))
    counts: Counter = Counter()
    bugs = 0
    for cls, make in CLASSES.items():
        if args.only and cls != args.only:
            continue
        for i, (name, setup) in enumerate(make().items()):
            folder = base / f"{cls.replace(' ', '_')}-{i}"
            folder.mkdir(parents=True, exist_ok=True)
            try:
                argv = setup(folder)
            except Exception as exc:  # noqa: BLE001 - a case that cannot be made is reported
                print(f"{cls:<16} {name:<40} SETUP FAILED: {exc}")
                continue
            code, out, err, seconds = run_case(argv)
            outcome, line = classify(code, out, err)
            left = _temporaries(folder / "runs")
            if left and outcome == "ok":
                outcome, line = "TEMPORARIES", ", ".join(left)
            counts[cls, outcome] += 1
            bugs += outcome.isupper() and outcome != "ok"
            print(f"{cls:<16} {name:<40} {outcome:<10} {seconds:5.1f}s  {line[:200]}", flush=True)
    print()
    for cls in CLASSES:
        row = {o: n for (c, o), n in counts.items() if c == cls}
        if row:
            print(f"{cls:<16} {sum(row.values()):>3} cases: " + ", ".join(f"{n} {o}" for o, n in sorted(row.items())))
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)
    return 1 if bugs else 0


if __name__ == "__main__":
    sys.exit(main())
