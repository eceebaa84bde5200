"""The third-party scenario end to end: a PythonFMU plant through the whole chain, no equations.

    python bench/third_party.py [--fast] [--keep DIR]

Builds the Carriage FMU from scenarios/third_party/carriage.py with PythonFMU, runs
scenarios/third_party.toml into a temporary folder (``--fast``: the cut-down configuration of
tests/test_third_party.py) and prints the wall time per stage (CPU time of this process and its
recording workers alongside: the wall times are noisy on a shared machine), the category balance,
the identified linear model against the plant's exact ZOH model (analytic, from carriage.py's
parameters), the LQR gain, and the report's network-vs-LQR table. Also prints, for our three
plants, the identified against the linearized Ad, Bd and K and the LQR's settling time with each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _compare_our_plants(work: Path) -> None:
    from cosim.baseline import design_baseline
    from cosim.closed_loop import LinearController, run_closed_loop
    from cosim.metrics import compute_metrics
    from cosim.plants import resolve_fmu
    from cosim.recording import record_excitation
    from cosim.scenario import load_scenario

    np.set_printoptions(precision=6, suppress=False, linewidth=140)
    for name in ("saturation_link", "hard_stop_link", "hydraulic_drive"):
        s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        fmu = resolve_fmu(s.plant.fmu, s.plant.fmi_version)
        plant = dataclasses.replace(s.plant, fmu=str(fmu))
        rec = record_excitation(plant, s.excitation, work / f"{name}.npz", progress=False)
        designs = {mode: design_baseline(plant, dataclasses.replace(s.baseline, linear_model=mode),
                                         s.validation, fmu_path=fmu, recording=rec)
                   for mode in ("identify", "linearize")}
        x0 = np.asarray(s.validation.initial_state)[None, :]
        print(f"\n== {name}: identified vs linearized (ts = {plant.ts} s)")
        for mode, d in designs.items():
            res = run_closed_loop(fmu, plant, LinearController(d.K, plant.input_min, plant.input_max),
                                  x0, s.validation.duration)
            m = compute_metrics(res.t, res.y[0], res.u[0], res.active[0], bands=(0.02,))
            print(f"{mode:>9}: Ad = {d.ad.tolist()}\n{'':>11}Bd = {d.bd.ravel().tolist()}\n"
                  f"{'':>11}K  = {d.K.ravel().tolist()}   LQR settling 2 % from {x0[0].tolist()}: "
                  f"{m['settling_time']['2%']:.3f} s")
        i, lin = designs["identify"], designs["linearize"]
        rel = lambda a, b: float(np.max(np.abs(a - b)) / np.max(np.abs(b)))  # noqa: E731
        ident = i.identification
        print(f"max |diff| / max |entry|: Ad {rel(i.ad, lin.ad):.2e}, Bd {rel(i.bd, lin.bd):.2e}, "
              f"K {rel(i.K, lin.K):.2e}; identification: {ident['n_pairs']} pairs of "
              f"{ident['n_runs']} runs, {ident['n_outliers']} outliers, residual NRMSE "
              f"{max(ident['residual_nrmse'].values()):.2e}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="the test's cut-down configuration")
    parser.add_argument("--keep", metavar="DIR", help="run into DIR (kept) instead of a temp folder")
    parser.add_argument("--no-plants", action="store_true",
                        help="skip the identify-vs-linearize comparison on our three plants")
    args = parser.parse_args()

    from cosim.pipeline import run_pipeline
    from cosim.recording import balance_report, format_balance, load_recording
    from cosim.report import format_comparison
    from cosim.scenario import parse_scenario

    with tempfile.TemporaryDirectory(prefix="cosim-third-party-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f",
                        str(ROOT / "scenarios" / "third_party" / "carriage.py"), "-d", str(work)],
                       check=True, capture_output=True, cwd=work)
        print(f"pythonfmu build: {time.perf_counter() - t0:.1f} s")
        table = tomllib.loads((ROOT / "scenarios" / "third_party.toml").read_text())
        table["plant"]["fmu"] = str(work / "Carriage.fmu")
        table["output"] = str(work / "runs")
        if args.fast:
            sys.path.insert(0, str(ROOT / "tests"))
            from test_third_party import _fast

            _fast(table)
        scenario = parse_scenario(table, path=str(ROOT / "scenarios" / "third_party.toml"))
        lines = []
        marks = {}

        def notify(line: str) -> None:
            stage = line.split(":")[0].strip()
            if line.endswith("running"):
                marks[stage] = (time.perf_counter(), _cpu())
            elif stage in marks:
                w, c = marks.pop(stage)
                lines.append(f"{stage:<11} wall {time.perf_counter() - w:7.1f} s   "
                             f"cpu {_cpu() - c:7.1f} s")

        t0, c0 = time.perf_counter(), _cpu()
        result = run_pipeline(scenario, progress=False, notify=notify)
        print("\n".join(lines))
        print(f"{'total':<11} wall {time.perf_counter() - t0:7.1f} s   cpu {_cpu() - c0:7.1f} s")
        run = scenario.run_dir
        print("\n" + format_balance(balance_report(load_recording(run / "record" / "recording.npz"))))
        lqr = json.loads((run / "controller" / "lqr.json").read_text())
        from scipy.linalg import expm

        k, T = 0.1, 0.05  # carriage.py's drive gain (m/s per V) and lag (s)
        m = np.zeros((3, 3))
        m[:2, :2] = [[0.0, 1.0], [0.0, -1.0 / T]]
        m[1, 2] = k / T
        e = expm(m * scenario.plant.ts)
        ident = lqr["identification"]
        print(f"\nlinear model: {lqr['linear_model']}; identified Ad = {lqr['ad']}, Bd = {lqr['bd']}")
        print(f"exact ZOH    Ad = {e[:2, :2].tolist()}, Bd = {e[:2, 2:].tolist()}")
        print(f"max |identified - exact|: Ad {np.max(np.abs(np.array(lqr['ad']) - e[:2, :2])):.2e}, "
              f"Bd {np.max(np.abs(np.array(lqr['bd']) - e[:2, 2:])):.2e}; residual NRMSE "
              f"{ident['residual_nrmse']}; eigenvalues {ident['eigenvalues']}; "
              f"{ident['n_pairs']} pairs, {ident['n_outliers']} outliers")
        print(f"LQR K = {lqr['K']}")
        print("\n" + format_comparison(result.summary("validate")))
        random = result.summary("validate").get("tables")
        if random:
            t = random[0]
            print(t["title"])
            for row in t["rows"]:
                print("  " + ", ".join(f"{c}: {v:.3g}" if isinstance(v, float) else f"{c}: {v}"
                                       for c, v in zip(t["columns"], row)))
        print(f"report: {run / 'report' / 'report.html'}")
        if not args.no_plants:
            _compare_our_plants(work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
