"""Closed-loop steps per second per core on the HydraulicDrive: the compiled loop
(cosim.native_loop), the onnxruntime lockstep loop (the reference), and a hand-written FMPy loop.

    python bench/closed_loop.py [--controller ONNX] [--runs 64] [--duration 4] [--fmi 2]
                                [--repeat 3]

One closed-loop step is the controller evaluated on the state, the control set, one doStep of
ts = 0.01 s and the states and limiter flags read back. Every loop runs in this one process on
one thread, so steps per CPU second are steps per second per core; wall seconds are printed too
(the machine may be shared: CPU seconds are the steadier figure). Best of ``--repeat``; the
compiled loops run ``--runs`` runs (a short measurement is mostly timer noise), the slower ones
fewer.

- compiled, network: FMU (its FMI C API, dlopen) and the generated C of the controller ONNX in
  one native loop, all runs after each other;
- compiled, LQR: the same loop with u = clip(-K x), i.e. about the plant's own cost;
- onnxruntime loop: ``run_closed_loop(engine="python")``, 16 FMU instances in lockstep, one
  onnxruntime call per sample for all of them (what validation ran before the compiled loop);
- FMPy loop: the loop a user writes with FMPy's ``FMU2Slave``/``FMU3Slave`` and an onnxruntime
  session, one run after another, one call per sample.

The controller is ``--controller`` (a float64 graph, as the pipeline exports it) or a 4-24-8-1
controller warm-started on the LQR, exported here. Targets (issue 15): compiled >= 500 k steps/s
per core and >= 4x the onnxruntime loop. The compiled states are checked against the onnxruntime
loop's (max difference printed).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
K_HD = np.array([[55.74, 0.4566, 0.8879, 6.524]])


def make_controller(path: Path) -> Path:
    import torch

    from cosim.export.network import export_controller
    from cosim.pipeline import CONTROLLER_ONNX
    from cosim.training.controller import Controller, fit_linear_gain

    torch.manual_seed(0)
    c = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 60.0, 1.5])
    fit_linear_gain(c, K_HD, [-0.3, -20.0, -60.0, -1.5], [0.3, 20.0, 60.0, 1.5], steps=300,
                    generator=torch.Generator().manual_seed(0))
    c.info = {"states": ["gamma", "p", "omega", "phi"], "inputs": ["u"], "ts": 0.01}
    return export_controller(c, path, **CONTROLLER_ONNX)


def fmpy_loop(fmu: Path, plant, onnx: Path, x0s: np.ndarray, steps: int) -> np.ndarray:
    """The plain FMPy loop: one instance reset per run, one onnxruntime call per sample."""
    import onnxruntime as ort
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    states = [vr[n] for n in plant.states]
    flags = [vr[lim.activity] for lim in plant.limiters]
    u_vr = [vr[plant.inputs[0]]]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(onnx), sess_options=opts, providers=["CPUExecutionProvider"])
    unzip = extract(str(fmu), unzipdir=tempfile.mkdtemp(prefix="bench-fmpy-"))
    v3 = md.fmiVersion.startswith("3")
    cls = FMU3Slave if v3 else FMU2Slave
    slave = cls(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="bench")
    slave.instantiate()
    out = np.empty((len(x0s), steps + 1, len(states)))
    get_real = slave.getFloat64 if v3 else slave.getReal
    set_real = slave.setFloat64 if v3 else slave.setReal
    get_int = slave.getInt32 if v3 else slave.getInteger
    for i, x0 in enumerate(x0s):
        if i:
            slave.reset()
        set_real(states, list(map(float, x0)))
        if not v3:
            slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        x = np.array(get_real(states))
        out[i, 0] = x
        for k in range(steps):
            u = sess.run(["u"], {"state": x[None, :]})[0][0, 0]
            set_real(u_vr, [min(max(float(u), plant.input_min[0]), plant.input_max[0])])
            slave.doStep(currentCommunicationPoint=k * plant.ts, communicationStepSize=plant.ts)
            x = np.array(get_real(states))
            get_int(flags)
            out[i, k + 1] = x
    slave.terminate()
    slave.freeInstance()
    return out


def timed(fn, repeat: int):
    best = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        if best is None or c < best[1]:
            best = (w, c, result)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="", help="controller ONNX (float64 graph)")
    parser.add_argument("--runs", type=int, default=256, help="runs for the compiled loops")
    parser.add_argument("--ref-runs", type=int, default=64, help="runs for the onnxruntime loop")
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--fmi", type=int, default=2, choices=(2, 3))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--fmpy-runs", type=int, default=8, help="runs for the (slow) FMPy loop")
    args = parser.parse_args()

    from cosim.closed_loop import LinearController, OnnxController, close_sessions, run_closed_loop
    from cosim.plants import resolve_fmu
    from cosim.scenario import load_scenario

    plant = load_scenario(ROOT / "scenarios" / "hydraulic_drive.toml").plant
    fmu = resolve_fmu("HydraulicDrive", args.fmi)
    tmp = Path(tempfile.mkdtemp(prefix="bench-closed-loop-"))
    onnx = Path(args.controller) if args.controller else make_controller(tmp / "controller.onnx")
    rng = np.random.default_rng(0)
    lo, hi = np.array([-0.3, -20.0, -60.0, -1.5]), np.array([0.3, 20.0, 60.0, 1.5])
    x0s = lo + (hi - lo) * rng.random((args.runs, 4))
    x0s[0] = [0.0, 0.0, 50.0, 1.0]
    steps = int(round(args.duration / plant.ts))
    net = OnnxController(onnx)
    lqr = LinearController(K_HD, plant.input_min, plant.input_max)
    # warm-up: compile (cached), open the instances
    run_closed_loop(fmu, plant, net, x0s[:2], 0.1, engine="native")
    run_closed_loop(fmu, plant, lqr, x0s[:2], 0.1, engine="native")
    run_closed_loop(fmu, plant, net, x0s[:16], 0.1, engine="python")

    rows = {}
    n = args.runs * steps
    w, c, native = timed(lambda: run_closed_loop(fmu, plant, net, x0s, args.duration, engine="native"),
                         args.repeat)
    rows["compiled, network"] = (n, w, c)
    w, c, _ = timed(lambda: run_closed_loop(fmu, plant, lqr, x0s, args.duration, engine="native"),
                    args.repeat)
    rows["compiled, LQR"] = (n, w, c)
    r = min(args.ref_runs, args.runs)
    w, c, reference = timed(lambda: run_closed_loop(fmu, plant, net, x0s[:r], args.duration,
                                                    engine="python"), max(1, args.repeat - 1))
    rows["onnxruntime loop (16 lockstep)"] = (r * steps, w, c)
    m = min(args.fmpy_runs, args.runs)
    w, c, fm = timed(lambda: fmpy_loop(fmu, plant, onnx, x0s[:m], steps), 1)
    rows["FMPy loop (1 run at a time)"] = (m * steps, w, c)
    close_sessions()

    print(f"HydraulicDrive FMI {args.fmi}, {args.runs} runs of {args.duration:g} s ({steps} steps), "
          f"controller {onnx.name}; load average {os.getloadavg()[0]:.1f}")
    print(f"{'loop':<32} {'steps':>8} {'CPU s':>8} {'wall s':>8} {'k steps/s/core':>15} "
          f"{'wall k/s':>9}")
    for label, (k, w, c) in rows.items():
        print(f"{label:<32} {k:>8} {c:>8.3f} {w:>8.3f} {k / c / 1e3:>15.1f} {k / w / 1e3:>9.1f}")
    rate = {label: k / c for label, (k, w, c) in rows.items()}
    compiled = rate["compiled, network"]
    print(f"compiled / onnxruntime loop: {compiled / rate['onnxruntime loop (16 lockstep)']:.1f}x; "
          f"compiled / FMPy loop: {compiled / rate['FMPy loop (1 run at a time)']:.1f}x (CPU)")
    dx = np.nanmax(np.abs(native.x[:r] - reference.x))
    dfm = np.nanmax(np.abs(native.x[:m] - fm))
    print(f"max |x compiled - x onnxruntime loop| = {dx:.2e}; vs FMPy loop {dfm:.2e}")
    print(f"targets: compiled >= 500 k steps/s per core: "
          f"{'PASS' if compiled >= 5e5 else 'FAIL'} ({compiled / 1e3:.0f} k); >= 4x onnxruntime "
          f"loop: {'PASS' if compiled >= 4 * rate['onnxruntime loop (16 lockstep)'] else 'FAIL'}")


if __name__ == "__main__":
    main()
