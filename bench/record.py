"""Recording throughput: samples per second recording HydraulicDrive with 1 and 2 worker processes.

    python bench/record.py [--duration 5] [--interface cs] [--repeat 2]

A fixed ladder (sine and meander x 4 amplitudes x 5 frequencies = 40 runs) so that both worker
counts record exactly the same runs; the amplitude search is timed once, separately, since its cost
is that of its probe runs. Each figure is the best of ``--repeat`` recordings (the machine is
shared), timed around ``record_excitation`` with ``reuse=False``, so process start-up, FMU
instantiation, result transfer and the atomic file write are all included.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import os
import tempfile
import time
import warnings
from pathlib import Path

from cosim.recording import BalanceWarning, record_excitation
from cosim.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hydraulic_drive.toml"


def time_recording(plant, excitation, out: Path, repeat: int) -> tuple[float, int]:
    """Best wall time (s) of ``repeat`` recordings and the number of samples (steps) recorded."""
    best, samples = float("inf"), 0
    for _ in range(repeat):
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BalanceWarning)
            rec = record_excitation(plant, excitation, out, progress=False, reuse=False)
        best = min(best, time.perf_counter() - start)
        samples = sum(len(r.u) for r in rec.runs)
    return best, samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="s per run")
    parser.add_argument("--interface", choices=("cs", "me"), default="cs")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()

    scenario = load_scenario(SCENARIO)
    plant = scenario.plant
    ladder = dataclasses.replace(scenario.excitation, amplitudes=(0.5, 2.0, 5.0, 9.0),
                                 frequencies=(0.2, 0.5, 1.0, 2.0, 5.0), duration=args.duration,
                                 interface=args.interface)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.npz"
        rates = {}
        for workers in (1, 2):
            wall, samples = time_recording(plant, dataclasses.replace(ladder, workers=workers), out, args.repeat)
            rates[workers] = samples / wall
            print(f"{workers} worker(s): {samples} samples in {wall:.2f} s = {rates[workers]:.0f} samples/s "
                  f"({args.interface}, Ts {plant.ts} s, {args.duration} s per run)")
        print(f"speed-up 2 vs 1 workers: {rates[2] / rates[1]:.2f}x")
        with cf.ThreadPoolExecutor(1) as pool:  # the FMU runs alone, without process start-up
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", BalanceWarning)
                rec = record_excitation(plant, ladder, out, executor=pool, progress=False, reuse=False)
            wall = time.perf_counter() - start
        print(f"in this process (one thread, no pool): {sum(len(r.u) for r in rec.runs) / wall:.0f} samples/s")
        print(f"load average over the last minute: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")

        chosen = dataclasses.replace(ladder, amplitudes=(), workers=2)
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BalanceWarning)
            rec = record_excitation(plant, chosen, out, progress=False, reuse=False)
        wall = time.perf_counter() - start
        probes = rec.meta["selection"]["probe_runs"]
        print(f"chosen amplitudes, 2 workers: {len(rec.runs)} runs + {probes} probe runs in {wall:.2f} s")


if __name__ == "__main__":
    main()
