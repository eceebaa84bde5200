"""The six plant FMUs (3 plants x FMI 2.0/3.0) in the FMI reference importer ``fmusim``:
Co-Simulation and Model Exchange with CVODE, deviations against the independent references.

``fmusim`` is the simulator of the Modelica Reference-FMUs (github.com/modelica/Reference-FMUs,
last shipped at commit c8d4e6d; it is not a dependency of cosim). Build it from those sources
with CVODE (sundials >= 6), libxml2 and minizip, e.g. on Debian 12:

    apt-get install libsundials-dev libxml2-dev libminizip-dev zlib1g-dev
    cd Reference-FMUs/fmusim && gcc -O2 -DSUN_COMM_NULL=NULL -DFMUSIM_VERSION='"c8d4e6d"' \\
        -I. -I../include -I/usr/include/libxml2 -I/usr/include/minizip \\
        ../src/FMI*.c ../src/structured_variable_name.*.c *.c -o fmusim \\
        -lsundials_cvode -lsundials_nvecserial -lsundials_sunmatrixdense \\
        -lsundials_sunlinsoldense -lxml2 -lminizip -lz -ldl -lm

(sundials 6 names ``SUN_COMM_NULL`` differently; the define bridges it.)

Two inputs, each entering and leaving both bounds of every limiter, held over each sample period,
with references by the independent scipy integration of ``fmus/make_references.py`` (DOP853 at
rtol 1e-11 with located events):
- ``reference``: the committed ``fmus/<Name>/reference.csv`` (a sampled sine for the two links,
  a +-10 V meander of period 1.2 s for the HydraulicDrive): the input jumps at every sample;
- ``meander``: a +-amplitude meander of period 0.6 s (the HydraulicDrive keeps its reference),
  i.e. a few input jumps, references integrated here by ``make_references``.
fmusim's Model Exchange loop restarts CVODE only when the FMU reports
``valuesOfContinuousStatesChanged``, not at an input jump, and its right-hand side does not apply
the inputs (only its root function does): CVODE, which steps past each output point and
interpolates back, integrates parts of the samples with stale inputs. An input that jumps at every
sample is therefore off by several percent in fmusim ME (an importer property, not the FMU's: CS
and FMPy's ME on the same FMUs agree with the references, tests/test_plants.py); the meander input
shows the FMUs' own accuracy under CVODE. The figures are the largest deviation of each
state on the sample grid, as a fraction of the state's nominal value, and the number of grid
samples where a limiter's activity output differs from the reference.

Run: FMUSIM=/path/to/fmusim python bench/fmusim.py [--tolerance 1e-8] [--keep DIR]
Exit code 0 when every run finishes and stays within ``LIMITS``, 1 otherwise.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TS = 0.01
STATES = {"SaturationLink": ["x"], "HardStopLink": ["x1", "x2"],
          "HydraulicDrive": ["gamma", "p", "omega", "phi"]}
ACTIVITY = {"SaturationLink": ["x_limited"], "HardStopLink": ["at_stop"],
            "HydraulicDrive": ["gamma_limited", "p_limited"]}
# Largest state deviation / nominal accepted per interface: CS is our RK4 with located events
# (tests/test_plants.py measures <= 7e-8 through FMPy, bound 1e-6); ME is fmusim's CVODE at the
# given relative tolerance, whose error accumulates over the run (FMPy's CVode at 1e-8: 2e-5).
# ME on the sampled ``reference`` input is one sample late in fmusim (module docstring): only
# reported, not held to a limit.
LIMITS = {"cs": 1e-6, "me": 1e-4}
INPUTS = ("reference", "meander")
MEANDER = {"SaturationLink": 1.0, "HardStopLink": 0.8}  # amplitude; period 0.6 s


def find_fmusim() -> Path | None:
    """The fmusim binary: env ``FMUSIM`` (a path), else ``fmusim`` on PATH; None if neither."""
    env = os.environ.get("FMUSIM")
    if env:
        return Path(env) if Path(env).is_file() and os.access(env, os.X_OK) else None
    found = shutil.which("fmusim")
    return Path(found) if found else None


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of a CSV (comment lines starting with # skipped), by header name, as float64."""
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    names = [n.strip().strip('"') for n in rows[0]]
    data = np.array([[float(x) for x in r] for r in rows[1:]], dtype=float)
    return {n: data[:, j] for j, n in enumerate(names)}


def write_input(path: Path, u: np.ndarray, ts: float) -> None:
    """``u`` (N,) held over [k ts, (k+1) ts) as fmusim reads it: a repeated time is a jump."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "u"])
        for k, value in enumerate(u):
            w.writerow([repr(k * ts), repr(float(value))])
            w.writerow([repr((k + 1) * ts), repr(float(value))])


def on_grid(result: dict[str, np.ndarray], n: int, ts: float) -> np.ndarray:
    """Row index of each grid time k ts (k = 0..n) in an fmusim result: the first row at or after
    it, i.e. the value before an event there (as the references and a CS master see it)."""
    t = np.arange(n + 1) * ts
    rows = np.minimum(np.searchsorted(result["time"], t - 1e-9 * ts), len(result["time"]) - 1)
    if not np.allclose(result["time"][rows], t, atol=1e-9 * ts + 1e-12):
        raise ValueError("the result misses grid times")
    return rows


def run_fmusim(fmusim: Path, fmu: Path, interface: str, input_csv: Path, out_csv: Path,
               stop_time: float, tolerance: float) -> subprocess.CompletedProcess:
    cmd = [str(fmusim), "--interface-type", interface, "--stop-time", repr(stop_time),
           "--output-interval", repr(TS), "--input-file", str(input_csv),
           "--output-file", str(out_csv)]
    if interface == "me":
        cmd += ["--solver", "cvode", "--tolerance", repr(tolerance)]
    cmd.append(str(fmu))
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def reference(name: str, kind: str) -> dict[str, np.ndarray]:
    """The reference columns (``u`` and every state and activity output, N+1 rows) of ``kind``."""
    from cosim.plants import fmus_dir

    committed = read_csv(fmus_dir() / name / "reference.csv")
    if kind == "reference" or name not in MEANDER:
        return committed
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_references",
                                                  fmus_dir() / "make_references.py")
    make = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make)
    amplitude, n = MEANDER[name], len(committed["u"]) - 1
    u_of_k = lambda k: amplitude if (k * TS) % 0.6 < 0.3 - 1e-9 else -amplitude  # noqa: E731
    columns = {"SaturationLink": make.saturation_link,
               "HardStopLink": make.hard_stop_link}[name](n, u_of_k=u_of_k)
    return {k: np.asarray(v, dtype=float) for k, v in columns.items()}


def compare(name: str, fmi_version: int, interface: str, fmu: Path, fmusim: Path, work: Path,
            tolerance: float, kind: str = "reference") -> dict:
    """One run: ``{"ok", "error" (or ""), "deviation" {state: max|dev|/nominal},
    "activity_mismatches", "samples"}``; ``ok`` is only False by a limit for ME on the sampled
    ``reference`` input when fmusim fails."""
    from cosim.fmu import read_model

    ref = reference(name, kind)
    u = ref["u"][:-1]
    n = len(u)
    stem = f"{name}-fmi{fmi_version}-{interface}-{kind}"
    input_csv, out_csv = work / f"{stem}-input.csv", work / f"{stem}.csv"
    write_input(input_csv, u, TS)
    proc = run_fmusim(fmusim, fmu, interface, input_csv, out_csv, n * TS, tolerance)
    entry = {"ok": False, "error": "", "deviation": {}, "activity_mismatches": None, "samples": n + 1}
    if proc.returncode != 0 or not out_csv.is_file():
        lines = (proc.stderr + proc.stdout).strip().splitlines()
        entry["error"] = f"exit {proc.returncode}: {lines[-1] if lines else 'no output'}"
        return entry
    result = read_csv(out_csv)
    rows = on_grid(result, n, TS)
    model = read_model(fmu)
    for s in STATES[name]:
        nominal = model.variables[s].nominal or 1.0
        entry["deviation"][s] = float(np.max(np.abs(result[s][rows] - ref[s])) / nominal)
    entry["activity_mismatches"] = int(sum(np.count_nonzero(result[a][rows] != ref[a])
                                           for a in ACTIVITY[name]))
    held = not (interface == "me" and kind == "reference" and name in MEANDER)
    entry["limited"] = held
    entry["ok"] = not held or (max(entry["deviation"].values()) <= LIMITS[interface]
                               and entry["activity_mismatches"] == 0)
    return entry


def run_all(fmusim: Path, work: Path, tolerance: float = 1e-8,
            inputs: tuple[str, ...] = INPUTS) -> dict[tuple[str, int, str, str], dict]:
    """Every plant, FMI version, interface and input; FMUs built from the sources into ``work``.
    Keys ``(plant, fmi_version, "cs"|"me", input)``."""
    from cosim.plants import PLANT_NAMES, build_plant

    results = {}
    for name in PLANT_NAMES:
        for version in (2, 3):
            fmu = build_plant(name, version, out_dir=work)
            for kind in inputs:
                if kind == "meander" and name not in MEANDER:
                    continue  # the HydraulicDrive's reference is a meander already
                for interface in ("cs", "me"):
                    results[name, version, interface, kind] = compare(
                        name, version, interface, fmu, fmusim, work, tolerance, kind)
    return results


def format_table(results: dict) -> str:
    lines = [f"{'plant':<15} {'FMI':>3} {'interface':<9} {'input':<10} {'max |dev|/nominal':>18} "
             f"{'worst state':<11} {'activity mismatches':>19}  result"]
    for (name, version, interface, kind), r in results.items():
        label = "CS" if interface == "cs" else "ME-CVODE"
        head = f"{name:<15} {version:>3} {label:<9} {kind:<10}"
        if r["error"]:
            lines.append(f"{head} {'-':>18} {'-':<11} {'-':>19}  FAILED {r['error']}")
            continue
        worst = max(r["deviation"], key=r["deviation"].get)
        verdict = ("ok" if r["ok"] else "OUT OF LIMIT") if r["limited"] else "runs (no limit)"
        lines.append(f"{head} {r['deviation'][worst]:>18.2e} {worst:<11} "
                     f"{r['activity_mismatches']:>19}  {verdict}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tolerance", type=float, default=1e-8,
                        help="CVODE relative tolerance for ME (default 1e-8)")
    parser.add_argument("--keep", metavar="DIR", help="keep FMUs, inputs and results there")
    parser.add_argument("--input", choices=INPUTS, action="append",
                        help="input (repeatable; default: both)")
    args = parser.parse_args(argv)
    fmusim = find_fmusim()
    if fmusim is None:
        print("fmusim not found: set FMUSIM to the binary (see the docstring to build it)",
              file=sys.stderr)
        return 2
    version = subprocess.run([str(fmusim), "--version"], capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory(prefix="cosim-fmusim-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        results = run_all(fmusim, work, args.tolerance, tuple(args.input or INPUTS))
    print(f"{version.strip()}; ME tolerance {args.tolerance:g}; limits CS {LIMITS['cs']:g}, "
          f"ME {LIMITS['me']:g} of the nominal (ME on the sampled reference input: no limit); "
          "references: fmus/*/reference.csv, the meander by fmus/make_references.py")
    print(format_table(results))
    return 0 if all(r["ok"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
