"""Robustness sweep throughput and outcome on HydraulicDrive: the compiled closed loop against the
Python loop it replaced, and 10 000 variations on a local cluster of 2 worker processes.

    python bench/sweep.py [--controller ONNX] [--output DIR] [--variations 10000]
                          [--ref-variations 64] [--spread 20] [--duration 5] [--chunk 1000]
                          [--initial random] [--no-plot]

1. Serially in this process, on the same ``--ref-variations`` variations: closed-loop runs per
   second with the Python loop (onnxruntime in lockstep, ``engine="python"``) and with the
   compiled loop (``engine="auto"``), CPU and wall, and whether their settling times are equal.
   Each variation is two runs: the network and the LQR.
2. ``--variations`` variations, +-``--spread`` % on J, b, L and E, initial states drawn from the
   scenario's ranges, on a local Dask cluster of 2 workers, ``--chunk`` variations per task: the
   wall time of the whole ``run_sweep`` call (target <= 15 s on 2 cores for 10 000) and its
   stages (the runs: submission to the last result, metrics included; summary and document;
   sweep.json and .npz; the figures, drawn by the workers while the files are written, and
   sweep.html; ``--no-plot`` leaves them out), and the cluster's start; the CPU seconds of each
   worker and of this process over the call; then the outcome (share where the network settles
   faster than the LQR, distributions).

The controller is ``--controller``, else the pipeline's ``<run_dir>/export/controller.onnx``,
else a 4-24-8-1 controller warm-started on the LQR (bench/closed_loop.py); the LQR the run's
``controller/lqr.json`` (else designed now). The machine may be shared: the load average is
printed with the rates.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "hydraulic_drive.toml"
SPREAD = ("J", "b", "L", "E")


def _load() -> str:
    return "load average %.1f %.1f %.1f" % os.getloadavg()


def _cpu_seconds() -> float:
    """CPU seconds of the calling process (run on each Dask worker)."""
    return time.process_time()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default=None, help="controller ONNX (default: the run's)")
    parser.add_argument("--output", default=None, help="parent of the run folder (default: the "
                                                        "scenario's 'output')")
    parser.add_argument("--ref-variations", type=int, default=64)
    parser.add_argument("--variations", type=int, default=10000)
    parser.add_argument("--spread", type=float, default=20.0, help="percent on J, b, L, E")
    parser.add_argument("--duration", type=float, default=5.0, help="s per closed-loop run")
    parser.add_argument("--initial", choices=("random", "test_case"), default="random")
    parser.add_argument("--chunk", type=int, default=1000, help="variations per task")
    parser.add_argument("--no-plot", action="store_true", help="write no figures")
    args = parser.parse_args()

    from cosim.cluster import make_executor
    from cosim.plants import resolve_fmu
    from cosim.scenario import load_scenario
    from cosim.sweep import format_sweep, load_lqr_gain, run_sweep

    scenario = load_scenario(SCENARIO)
    if args.output:
        scenario = dataclasses.replace(scenario, output=args.output)
    onnx = Path(args.controller) if args.controller else scenario.run_dir / "export" / "controller.onnx"
    if not onnx.is_file():
        sys.path.insert(0, str(ROOT / "bench"))
        from closed_loop import make_controller

        onnx = make_controller(Path(tempfile.mkdtemp(prefix="bench-sweep-")) / "controller.onnx")
    fmu = resolve_fmu(scenario.plant.fmu, scenario.plant.fmi_version)
    gain = load_lqr_gain(scenario, fmu)
    spread = {name: args.spread for name in SPREAD}
    sweep = dataclasses.replace(scenario.sweep, spread_percent=spread, chunk_size=args.chunk,
                                initial=args.initial, duration=args.duration)
    scenario = dataclasses.replace(scenario, sweep=sweep)
    out = Path(tempfile.mkdtemp(prefix="bench-sweep-out-"))
    print(f"controller {onnx}\nLQR K = {np.round(gain, 4).tolist()}")
    print(f"{args.duration:g} s per run at ts = {scenario.plant.ts:g} s, +-{args.spread:g} % on "
          f"{', '.join(SPREAD)}, {args.initial} initial states")

    n = args.ref_variations
    if n > 0:
        rows = {}
        for engine in ("python", "auto"):
            run_sweep(scenario, onnx, gain, n_variations=4, out_dir=out / "warm", plot=False,
                      engine=engine)
            c0 = time.process_time()
            res = run_sweep(scenario, onnx, gain, n_variations=n, out_dir=out / engine, plot=False,
                            engine=engine)
            rows[engine] = (res, time.process_time() - c0)
        print(f"\nserial, {n} variations ({2 * n} runs), {_load()}:")
        for engine, (res, cpu) in rows.items():
            label = "Python loop (onnxruntime)" if engine == "python" else "compiled loop"
            print(f"  {label:<26} {2 * n / cpu:8.1f} runs/s per CPU s  {res.runs_per_s:8.1f} runs/s wall")
        (rp, cp), (rc, cc) = rows["python"], rows["auto"]
        same = all(np.array_equal(rp.settling(lb, b), rc.settling(lb, b), equal_nan=True)
                   for lb in ("network", "lqr") for b in rp.bands)
        print(f"  compiled / Python: {cp / cc:.1f}x CPU, {rc.runs_per_s / rp.runs_per_s:.1f}x wall; "
              f"settling times equal: {same}")

    if args.variations > 0:
        n, plot = args.variations, not args.no_plot
        t0 = time.perf_counter()
        with make_executor(workers=2) as client:
            start = time.perf_counter() - t0
            # imports (matplotlib too), builds and FMU instances on each worker
            run_sweep(scenario, onnx, gain, n_variations=2 * args.chunk, client=client,
                      out_dir=out / "warm", plot=plot)
            cpu0 = client.run(_cpu_seconds)
            c0, t1 = time.process_time(), time.perf_counter()
            res = run_sweep(scenario, onnx, gain, n_variations=n, client=client,
                            out_dir=out / "big", plot=plot)
            call, client_cpu = time.perf_counter() - t1, time.process_time() - c0
            cpu1 = client.run(_cpu_seconds)
        worker_cpu = [cpu1[w] - cpu0[w] for w in cpu1 if w in cpu0]
        stages = ", ".join(f"{k} {v:.2f}" for k, v in res.stage_s.items())
        print(f"\n{n} variations ({2 * n} runs of {args.duration:g} s) on 2 workers: whole call "
              f"{call:.2f} s ({stages}; {'figures drawn' if plot else 'no figures'}), cluster "
              f"start {start:.1f} s; {res.runs_per_s:.0f} runs/s; {_load()}")
        print(f"CPU seconds over the call: workers {' + '.join(f'{c:.2f}' for c in worker_cpu)} = "
              f"{sum(worker_cpu):.2f} ({1e3 * sum(worker_cpu) / (2 * n):.3f} ms per run), this "
              f"process {client_cpu:.2f}")
        print(f"target <= 15 s for the whole call: {'PASS' if call <= 15 else 'FAIL'} "
              f"({_load()}); files in {out / 'big'}")
        print(format_sweep(res.summary))
        for f in res.failures:
            print(f"failed task {f['chunk']}: {f['error']}")
        c = res.summary["comparison"]
        print("share of variations where the network settles faster than the LQR: "
              + ", ".join(f"{b}: {100 * v['share_network_faster']:.1f} %" for b, v in c.items()))


if __name__ == "__main__":
    main()
