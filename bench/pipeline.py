"""Wall time of each stage of a scenario run end to end, over seeds, with the regulation figures,
and optionally the same run of another checkout (the code before a change) in the same process
tree, one after the other.

    python bench/pipeline.py [scenarios/hydraulic_drive.toml] [--seeds 0 1 2] [--keep DIR]
                             [--threads N] [--baseline-root /path/to/old/checkout]
                             [--baseline-python /path/to/its/.venv/bin/python]

Per seed: one line per stage (wall s), the total, and the figures the main job must not lose
(issue 15: test-case 2 % settling <= 1.00 s, median random-state settling ratio network / LQR
<= 0.66, none unsettled), PASS/FAIL each. With ``--baseline-root`` the same seeds run first in
that checkout (its own interpreter, ``--baseline-python``, default its ``.venv``), and the stage
table shows both and their ratio. Wall and CPU seconds per stage: CPU of the pipeline's process
and of those of its child processes that ended (``RUSAGE_CHILDREN``); the recorder's and the
certifier's worker processes are started by a forkserver, so they are not its children and their
CPU is not in it. On a shared machine the CPU seconds are the steadier figure. The load average is
printed.
Target for hydraulic_drive on a quiet 2-core machine: at most 60 s per seed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMITS = {"settling_2pct_s": 1.00, "median_ratio_2pct": 0.66, "unsettled": 0}

# What runs in either checkout: the pipeline into a temporary folder, one JSON line out.
_RUN = textwrap.dedent("""
    import dataclasses, json, resource, sys, tempfile, time
    from pathlib import Path
    from cosim.pipeline import run_pipeline
    from cosim.feasibility import check_scenario
    from cosim.scenario import load_scenario, section_hash
    path, seed, keep = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    if __name__ == "__main__":
        t0 = time.perf_counter()
        s = load_scenario(path)
        s = dataclasses.replace(s, seed=seed)
        s = dataclasses.replace(s, hash=section_hash(dataclasses.replace(s, path="", hash="")))
        check_scenario(s)  # builds the plant FMU on first use (cached afterwards)
        t_check = time.perf_counter() - t0
        out = keep or tempfile.mkdtemp(prefix="cosim-bench-")
        s = dataclasses.replace(s, output=out)
        cpu, started = {}, {}

        main_cpu = {}

        def cpu_now():
            # this process, and its worker processes that ended (RUSAGE_CHILDREN)
            c = resource.getrusage(resource.RUSAGE_CHILDREN)
            return time.process_time(), c.ru_utime + c.ru_stime

        def notify(message):
            name, _, event = message.partition(": ")
            if event.startswith("running"):
                started[name] = cpu_now()
            elif event.startswith("done") and name in started:
                (m0, c0), (m1, c1) = started[name], cpu_now()
                main_cpu[name], cpu[name] = m1 - m0, (m1 - m0) + (c1 - c0)

        t0 = time.perf_counter()
        result = run_pipeline(s, progress=False, notify=notify)
        total = time.perf_counter() - t0
        v = json.loads((s.run_dir / "validate" / "validation.json").read_text())
        band = v["random"]["summary"]["2%"]
        print("RESULT " + json.dumps({
            "stages": {"check+build": t_check, **{k: st.wall_s for k, st in result.stages.items()}},
            "cpu": cpu, "main_cpu": main_cpu,
            "pipeline": total,
            "settling_2pct_s": v["test_case"]["network"]["settling_time"]["2%"],
            "median_ratio_2pct": band["median_ratio"],
            "unsettled": band["unsettled_network"],
            "run_dir": str(s.run_dir)}))
""")


def run_one(python: str, root: Path, scenario: str, seed: int, keep: str, threads: int) -> dict:
    env = dict(os.environ, MPLBACKEND="Agg")
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(_RUN)
    try:
        proc = subprocess.run([python, f.name, scenario, str(seed), keep], cwd=root, env=env,
                              capture_output=True, text=True)
    finally:
        os.unlink(f.name)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise SystemExit(f"the run in {root} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")


def _load() -> str:
    return "load average %.1f %.1f %.1f" % os.getloadavg()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "hydraulic_drive.toml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--keep", metavar="DIR", default="", help="run into DIR/seed-N (kept)")
    parser.add_argument("--threads", type=int, default=0, help="OMP_NUM_THREADS for the runs")
    parser.add_argument("--baseline-root", default="", help="another checkout to run first")
    parser.add_argument("--baseline-python", default="", help="its interpreter")
    args = parser.parse_args()
    scenario = str(Path(args.scenario).resolve())
    variants = [("new", sys.executable, ROOT)]
    if args.baseline_root:
        broot = Path(args.baseline_root).resolve()
        variants.insert(0, ("old", args.baseline_python or str(broot / ".venv" / "bin" / "python"), broot))
    ok = True
    for seed in args.seeds:
        results = {}
        for label, python, root in variants:
            keep = str(Path(args.keep) / f"{label}-seed-{seed}") if args.keep else ""
            print(f"seed {seed}: {label} code ({root}) ... {_load()}", flush=True)
            results[label] = run_one(python, root, scenario, seed, keep, args.threads)
        new = results["new"]
        names = list(new["stages"])
        head = f"{'stage':<12}" + "".join(f"{k + ' wall':>10}{k + ' CPU':>10}" for k in results)
        print(f"\nseed {seed}, {Path(scenario).name} (s)\n{head}"
              + ("  old/new wall  old/new CPU" if "old" in results else ""))
        for name in [*names, "pipeline"]:
            vals = {k: (r["stages"].get(name) if name != "pipeline" else r["pipeline"]) for k, r in results.items()}
            cpus = {k: (r["cpu"].get(name) if name != "pipeline" else sum(r["cpu"].values()))
                    for k, r in results.items()}
            line = f"{name:<12}" + "".join(
                (f"{vals[k]:>10.1f}" if vals[k] is not None else f"{'-':>10}")
                + (f"{cpus[k]:>10.1f}" if cpus[k] is not None else f"{'-':>10}") for k in results)
            if "old" in vals and vals["old"] and vals["new"]:
                line += f"  {vals['old'] / vals['new']:12.2f}"
                if cpus["old"] and cpus["new"]:
                    line += f"  {cpus['old'] / cpus['new']:11.2f}"
            print(line)
        for label, r in results.items():
            checks = [("test-case 2 % settling", r["settling_2pct_s"], r["settling_2pct_s"] <= LIMITS["settling_2pct_s"], "s <= 1.00"),
                      ("median random 2 % ratio", r["median_ratio_2pct"], r["median_ratio_2pct"] <= LIMITS["median_ratio_2pct"], "<= 0.66"),
                      ("unsettled (network)", r["unsettled"], r["unsettled"] == 0, "== 0")]
            text = ", ".join(f"{n} {v:.3g} {lim} [{'PASS' if p else 'FAIL'}]" for n, v, p, lim in checks)
            print(f"  {label}: {text}")
            if label == "new":
                ok &= all(p for _, _, p, _ in checks)
        print(f"  ({_load()})\n", flush=True)
    print("ALL PASS" if ok else "SOME FIGURES WORSE THAN THE LIMITS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
