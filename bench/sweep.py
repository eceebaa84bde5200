"""Robustness sweep throughput and outcome on HydraulicDrive.

    python bench/sweep.py [--controller ONNX] [--output DIR] [--rate-variations 1024] [--repeat 2]
                          [--variations 10000] [--spread 20] [--duration 5] [--initial random]

1. Closed-loop runs per second on a local Dask cluster of 1 and 2 worker processes (and serially
   in this process), on the same ``--rate-variations`` variations, best of ``--repeat``. The time
   counts the tasks from submission to the last result (the FMU and ONNX shipped, metrics
   computed), after a warm-up sweep of one task per worker (imports, FMU instances opened), not
   the cluster's start. Each variation is two runs: the network and the LQR.
2. ``--variations`` HydraulicDrive variations, +-``--spread`` % on J, b, L and E, initial states
   drawn from the scenario's ranges (``--initial test_case``: all from the test case), on the
   2-worker cluster: the share of variations where the network settles faster than the LQR, and
   the distributions. ``--variations 0`` skips it, ``--rate-variations 0`` the rates.

The controller is the pipeline's ``<run_dir>/export/controller.onnx`` (``cosim run
scenarios/hydraulic_drive.toml``), the LQR its ``controller/lqr.json`` (else designed now). The
machine is shared: the load average is printed with the rates.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from cosim.plants import resolve_fmu
from cosim.scenario import load_scenario
from cosim.cluster import make_executor
from cosim.sweep import format_sweep, load_lqr_gain, run_sweep

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hydraulic_drive.toml"
SPREAD = ("J", "b", "L", "E")


def _load() -> str:
    return "load average %.1f %.1f %.1f" % os.getloadavg()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default=None, help="controller ONNX (default: the run's)")
    parser.add_argument("--output", default=None, help="parent of the run folder (default: the "
                                                        "scenario's 'output')")
    parser.add_argument("--rate-variations", type=int, default=1024)
    parser.add_argument("--variations", type=int, default=10000)
    parser.add_argument("--spread", type=float, default=20.0, help="percent on J, b, L, E")
    parser.add_argument("--duration", type=float, default=5.0, help="s per closed-loop run")
    parser.add_argument("--initial", choices=("random", "test_case"), default="random")
    parser.add_argument("--chunk", type=int, default=32, help="variations per task")
    parser.add_argument("--repeat", type=int, default=2, help="rate: best of this many sweeps")
    args = parser.parse_args()

    scenario = load_scenario(SCENARIO)
    if args.output:
        scenario = dataclasses.replace(scenario, output=args.output)
    onnx = Path(args.controller) if args.controller else scenario.run_dir / "export" / "controller.onnx"
    if not onnx.is_file():
        raise SystemExit(f"no controller ONNX at {onnx}: run `cosim run {SCENARIO}` first "
                         "or give --controller")
    fmu = resolve_fmu(scenario.plant.fmu, scenario.plant.fmi_version)
    gain = load_lqr_gain(scenario, fmu)
    spread = {name: args.spread for name in SPREAD}
    sweep = dataclasses.replace(scenario.sweep, spread_percent=spread, chunk_size=args.chunk,
                                initial=args.initial, duration=args.duration)
    scenario = dataclasses.replace(scenario, sweep=sweep)
    out = scenario.run_dir / "bench-sweep"
    print(f"controller {onnx}\nLQR K = {np.round(gain, 4).tolist()}")
    print(f"{args.duration:g} s per run at ts = {scenario.plant.ts:g} s, +-{args.spread:g} % on "
          f"{', '.join(SPREAD)}, {args.initial} initial states, {args.chunk} variations per task")

    n = args.rate_variations
    rates = {}
    if n > 0:
        warm = {"n_variations": args.chunk, "plot": False}
        run_sweep(scenario, onnx, gain, out_dir=out / "warm", **warm)
        serial = min((run_sweep(scenario, onnx, gain, n_variations=n, out_dir=out / "serial",
                                plot=False) for _ in range(args.repeat)), key=lambda r: r.wall_s)
        print(f"serial (this process): {serial.runs_per_s:7.1f} runs/s ({2 * n} runs in "
              f"{serial.wall_s:.1f} s; {_load()})")
        for workers in (1, 2):
            t0 = time.perf_counter()
            with make_executor(workers=workers) as client:
                start = time.perf_counter() - t0
                run_sweep(scenario, onnx, gain, client=client, out_dir=out / "warm",
                          **{**warm, "n_variations": args.chunk * workers})
                res = min((run_sweep(scenario, onnx, gain, n_variations=n, client=client,
                                     out_dir=out / f"dask{workers}", plot=False)
                           for _ in range(args.repeat)), key=lambda r: r.wall_s)
            rates[workers] = res.runs_per_s
            same = all(np.array_equal(serial.settling(lb, 0.02), res.settling(lb, 0.02),
                                      equal_nan=True) for lb in ("network", "lqr"))
            plural = "s" if workers > 1 else " "
            print(f"Dask, {workers} worker{plural}:  {res.runs_per_s:7.1f} runs/s "
                  f"({2 * n} runs in {res.wall_s:.1f} s, cluster start {start:.1f} s; results equal "
                  f"to serial: {same}; {_load()})")
        print(f"ratio 2 workers / 1 worker: {rates[2] / rates[1]:.2f} (2 cores shared with other work)")

    if args.variations > 0:
        n = args.variations
        if rates:
            print(f"\n{n} variations on 2 workers: expect about {2 * n / rates[2] / 60:.0f} min")
        with make_executor(workers=2) as client:
            res = run_sweep(scenario, onnx, gain, n_variations=n, client=client,
                            out_dir=out / f"big-{args.initial}", progress=True)
        print(format_sweep(res.summary))
        print(f"{2 * n} runs in {res.wall_s:.0f} s ({res.runs_per_s:.1f} runs/s; {_load()})")
        for f in res.failures:
            print(f"failed task {f['chunk']}: {f['error']}")
        # bands and overshoot are relative to |phi0|: near zero the 2 % band is a milliradian
        phi0 = np.abs(res.x0[:, scenario.plant.states.index(scenario.plant.outputs[0])])
        split = float(np.median(phi0))
        sn, sl = res.settling("network", 0.02), res.settling("lqr", 0.02)
        parts = (("above", phi0 >= split), ("below", phi0 < split)) if np.ptp(phi0) > 0 else ()
        for name, part in parts:
            print(f"|phi0| {name} its median {split:.2f} rad: network faster (2 %) in "
                  f"{100 * np.mean(sn[part] < sl[part]):.1f} %, unsettled network "
                  f"{100 * np.mean(~np.isfinite(sn[part])):.1f} %, LQR "
                  f"{100 * np.mean(~np.isfinite(sl[part])):.1f} %")
        c = res.summary["comparison"]
        print("share of variations where the network settles faster than the LQR: "
              + ", ".join(f"{b}: {100 * v['share_network_faster']:.1f} %" for b, v in c.items()))
        print(f"written: {res.json_path}, {res.plot_path}")


if __name__ == "__main__":
    main()
