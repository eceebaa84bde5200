"""Cost of one controller step: the controller FMU (through FMPy, through cosim's session, the
generated C function through ctypes and in a C loop) against onnxruntime at batch 1.

    python bench/controller_fmu.py [--onnx controller.onnx] [--calls 20000] [--repeat 5]

Without ``--onnx`` a controller of the project's shape (normalization, 4-24-8-1 leaky ReLU,
u(0) = 0, tanh bound) is exported with torch. Each figure is the best over ``--repeat`` rounds of
``--calls`` calls (the machine is shared), in microseconds per call; inputs change at every call.

- ``C loop``: the generated function called from a C loop (the network's own cost).
- ``C via ctypes``: one ctypes call per step (Python -> C overhead included).
- ``FMU, FMPy set/get``: FMPy's ``setReal``/``getReal`` (direct feedthrough, no doStep).
- ``FMU, FMPy set/get/doStep``: what an FMPy-based master pays per communication point.
- ``FMU, cosim CoSimSession.step``: cosim's ctypes fast path (set, doStep, get).
- ``onnxruntime run``: ``InferenceSession.run`` with a (1, n_in) float32 array, one thread.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

STATES = ["gamma", "p", "omega", "phi"]


def make_controller(path: Path) -> Path:
    import onnx
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)

    class Controller(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("scale", torch.tensor([0.3, 20.0, 50.0, 12.0]))
            self.net = torch.nn.Sequential(torch.nn.Linear(4, 24), torch.nn.LeakyReLU(0.01),
                                           torch.nn.Linear(24, 8), torch.nn.LeakyReLU(0.01),
                                           torch.nn.Linear(8, 1))

        def forward(self, state):
            z = self.net(state / self.scale) - self.net(torch.zeros(1, 4))
            return 10.0 * torch.tanh(z)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Controller(), (torch.zeros(2, 4),), str(path), input_names=["state"],
                          output_names=["u"], dynamic_axes={"state": {0: "b"}, "u": {0: "b"}},
                          dynamo=False)
    model = onnx.load(str(path))
    from cosim.contract import network_metadata

    props = network_metadata("controller", "regulation", variables={"state": STATES, "u": ["u"]},
                             units={}, ts=0.01, structure={"layers": [4, 24, 8, 1]})
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    return path


def best_of(repeat: int, calls: int, fn) -> float:
    """Best time per call (us) of ``repeat`` rounds of ``fn(i)`` for i < calls."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for i in range(calls):
            fn(i)
        best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e6


def time_c_loop(network, directory: Path, calls: int, repeat: int) -> float:
    """The generated function in a C loop over ``calls`` varying inputs; best us per call."""
    harness = directory / "loop.c"
    harness.write_text(f"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
void {network.function}(const double *in, double *out);
int main(void) {{
    double in[{network.n_in}], out[{network.n_out}], sink = 0.0, best = 1e30;
    for (int r = 0; r < {repeat}; ++r) {{
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (long i = 0; i < {calls}L; ++i) {{
            for (int j = 0; j < {network.n_in}; ++j)
                in[j] = 1e-4 * (double)((i + 7 * j) % 2001 - 1000);
            {network.function}(in, out);
            sink += out[0];
        }}
        clock_gettime(CLOCK_MONOTONIC, &b);
        double t = (b.tv_sec - a.tv_sec) + 1e-9 * (b.tv_nsec - a.tv_nsec);
        if (t < best) best = t;
    }}
    printf("%.6g %g\\n", best / {calls} * 1e6, sink);
    return 0;
}}
""")
    source = directory / "net.c"
    source.write_text(network.source)
    exe = directory / "loop"
    subprocess.run(["gcc", "-O2", "-std=c99", str(harness), str(source), "-o", str(exe), "-lm"],
                   check=True, capture_output=True)
    return float(subprocess.run([str(exe)], check=True, capture_output=True,
                                text=True).stdout.split()[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--onnx", type=Path, default=None, help="controller ONNX file")
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    import fmpy
    import onnx
    import onnxruntime as ort
    from fmpy.fmi2 import FMU2Slave

    from cosim.fmu import CoSimSession, read_model
    from cosim.export.controller_fmu import export_controller_fmu
    from cosim.export.compiled_network import compile_network
    from cosim.export.network_c import generate_network_c

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        onnx_path = args.onnx or make_controller(tmp / "controller.onnx")
        network = generate_network_c(onnx.load(str(onnx_path)))
        fmu_path = export_controller_fmu(onnx_path, tmp / "controller.fmu", fmi_version=2)
        rng = np.random.default_rng(0)
        x = rng.uniform(-1, 1, size=(args.calls, network.n_in)) * 10.0
        x32 = x.astype(np.float32)
        figures = {"C loop": time_c_loop(network, tmp, args.calls * 10, args.repeat)}

        compiled = compile_network(network, tmp / "lib")
        figures["C via ctypes"] = best_of(args.repeat, args.calls, lambda i: compiled(x[i]))

        model = read_model(fmu_path)
        ins = [v for v in sorted(model.variables.values(), key=lambda v: v.vr)
               if v.causality == "input"]
        outs = [v for v in model.variables.values() if v.causality == "output"]
        slave = FMU2Slave(guid=model.guid,
                          unzipDirectory=fmpy.extract(str(fmu_path), str(tmp / "u")),
                          modelIdentifier=model.model_identifier_cs)
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        vr_in, vr_out = [v.vr for v in ins], [v.vr for v in outs]
        rows = [list(r) for r in x]

        def set_get(i):
            slave.setReal(vr_in, rows[i])
            return slave.getReal(vr_out)

        clock = [0]  # communication points continue across rounds: the FMU checks the time

        def set_get_step(i):
            slave.setReal(vr_in, rows[i])
            u = slave.getReal(vr_out)
            slave.doStep(clock[0] * 0.01, 0.01)
            clock[0] += 1
            return u

        figures["FMU, FMPy set/get"] = best_of(args.repeat, args.calls, set_get)
        figures["FMU, FMPy set/get/doStep"] = best_of(args.repeat, args.calls, set_get_step)
        slave.terminate()
        slave.freeInstance()

        with CoSimSession(fmu_path, [v.name for v in ins], [v.name for v in outs], 0.01) as s:
            s.reset()
            figures["FMU, cosim CoSimSession.step"] = best_of(args.repeat, args.calls,
                                                              lambda i: s.step(x[i]))

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
        name = session.get_inputs()[0].name
        figures["onnxruntime run (batch 1)"] = best_of(
            args.repeat, args.calls, lambda i: session.run(None, {name: x32[i:i + 1]}))

    print(f"controller {onnx_path.name if args.onnx else '(4-24-8-1, generated)'}: "
          f"n_in {network.n_in}, n_out {network.n_out}, operators {' '.join(network.operators)}")
    ort_cost = figures["onnxruntime run (batch 1)"]
    for label, us in figures.items():
        print(f"  {label:32s} {us:9.3f} us/call   ({ort_cost / us:6.1f}x onnxruntime's speed)")


if __name__ == "__main__":
    main()
