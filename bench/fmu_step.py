"""Co-Simulation steps per second of each plant FMU through cosim's CoSimSession, and the ratio to
FMPy's plain simulate_fmu on the same input (a ZOH sine that drives the limiters).

Run: python bench/fmu_step.py [--runs 20] [--steps 1000] [--fmi 2]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

AMPLITUDE = {"SaturationLink": 1.0, "HardStopLink": 0.8, "HydraulicDrive": 10.0}
OUTPUTS = {
    "SaturationLink": ["x", "x_limited"],
    "HardStopLink": ["x1", "x2", "at_stop"],
    "HydraulicDrive": ["gamma", "p", "omega", "phi", "gamma_limited", "p_limited"],
}
TS = 0.01


def zoh_table(u: np.ndarray, ts: float) -> np.ndarray:
    n = len(u)
    t = np.arange(n + 1) * ts
    table = np.zeros(2 * n, dtype=[("time", np.float64), ("u", np.float64)])
    table["time"][0::2], table["time"][1::2] = t[:-1], t[1:]
    table["u"][0::2] = table["u"][1::2] = u
    return table


def bench_plant(name: str, fmi_version: int, runs: int, steps: int) -> dict[str, float]:
    from fmpy import simulate_fmu

    from cosim.fmu import CoSimSession
    from cosim.plants import build_plant

    path = build_plant(name, fmi_version)
    u = AMPLITUDE[name] * np.sin(2 * np.pi * 1.0 * np.arange(steps) * TS)
    with CoSimSession(path, ["u"], OUTPUTS[name], TS) as s:
        s.simulate(u[:, None])  # warm up
        t0 = time.perf_counter()
        for _ in range(runs):
            Y = s.simulate(u[:, None])
        session = runs * steps / (time.perf_counter() - t0)
    table = zoh_table(u, TS)
    fmpy_runs = max(1, runs // 5)
    t0 = time.perf_counter()
    for _ in range(fmpy_runs):
        result = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=steps * TS,
                              output_interval=TS, input=table, output=OUTPUTS[name], validate=False)
    plain = fmpy_runs * steps / (time.perf_counter() - t0)
    agree = max(float(np.max(np.abs(Y[:, j] - result[o][: steps + 1])))
                for j, o in enumerate(OUTPUTS[name]))
    return {"session": session, "fmpy": plain, "ratio": session / plain, "max_diff": agree}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--fmi", type=int, choices=(2, 3), nargs="*", default=[2, 3])
    args = parser.parse_args()
    print(f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"ts = {TS} s, solver_step 1e-3 s (10 RK4 sub-steps per step), {args.runs} x {args.steps} steps")
    print(f"{'plant':<16} {'FMI':>3} {'session steps/s':>16} {'simulate_fmu steps/s':>21} "
          f"{'ratio':>7} {'max |diff|':>11}")
    for version in args.fmi:
        for name in AMPLITUDE:
            r = bench_plant(name, version, args.runs, args.steps)
            print(f"{name:<16} {version:>3} {r['session']:>16,.0f} {r['fmpy']:>21,.0f} "
                  f"{r['ratio']:>7.1f} {r['max_diff']:>11.2e}")


if __name__ == "__main__":
    main()
