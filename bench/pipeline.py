"""Wall time of each stage of a scenario run end to end in a temporary folder.

    python bench/pipeline.py [scenarios/hydraulic_drive.toml] [--keep DIR] [--threads N]

Prints one line per stage (wall time in s), the total (the FMU build and scenario check
included) and the network-vs-LQR table of the test case. Target for hydraulic_drive on the 2-core
development machine: the whole run within 10 minutes, 5 as the goal.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "hydraulic_drive.toml"))
    parser.add_argument("--keep", metavar="DIR", help="run into DIR (kept) instead of a temp folder")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads (default: torch's own choice)")
    parser.add_argument("--progress", action="store_true", help="show the stages' progress bars")
    args = parser.parse_args()

    t_start = time.perf_counter()
    from cosim.pipeline import run_pipeline
    from cosim.report import format_comparison
    from cosim.feasibility import check_scenario
    from cosim.scenario import load_scenario

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    check_scenario(scenario)  # builds the plant FMU on first use (cached afterwards)
    t_check = time.perf_counter() - t0

    with tempfile.TemporaryDirectory(prefix="cosim-bench-") as tmp:
        output = args.keep or tmp
        scenario = dataclasses.replace(scenario, output=output)
        t0 = time.perf_counter()
        result = run_pipeline(scenario, progress=args.progress,
                              notify=lambda m: print(f"  [{time.perf_counter() - t0:7.1f} s] {m}",
                                                     file=sys.stderr, flush=True))
        t_run = time.perf_counter() - t0
        print(f"scenario {scenario.name} ({args.scenario})")
        print(f"{'stage':<12} {'wall (s)':>9}")
        print(f"{'check+build':<12} {t_check:>9.1f}")
        for name, stage in result.stages.items():
            print(f"{name:<12} {stage.wall_s:>9.1f}")
        print(f"{'pipeline':<12} {t_run:>9.1f}")
        print(f"{'total':<12} {time.perf_counter() - t_start:>9.1f}   (imports, check, pipeline)")
        table = format_comparison(result.summary("validate"))
        if table:
            print(table)
        if args.keep:
            print(f"run folder: {Path(output) / scenario.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
