"""ONNX export: names, dynamic batch, normalization in the graph, metadata, the parity check.

The reference for every comparison is the torch module itself, run here independently of the
export's own check, and onnxruntime on the written file.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from cosim.errors import ExportError, ExportMismatchError
from cosim.contract import read_network_metadata
from cosim.export.network import export_imitator, export_onnx
from cosim.training.exact import exact_first_order

A = math.exp(-0.1)


def imitator_with_normalization():
    """The exact SaturationLink network with a non-trivial normalization and info, so that the
    graph must carry shift and scale to reproduce it."""
    model = exact_first_order(-A, 2 * (1 - A), -1.0, 1.0)
    with torch.no_grad():
        # (x - 0.2) / 0.5 at the input, undone in the first layer: the same function, but the
        # buffers now matter
        model.state_shift.fill_(0.2)
        model.state_scale.fill_(0.5)
        first = model.layers()[0]
        first.bias += 0.2 * first.weight[:, 0]
        first.weight[:, 0] *= 0.5
        model.state_low.fill_(-1.0)
        model.state_high.fill_(1.0)
        model.input_low.fill_(-1.0)
        model.input_high.fill_(1.0)
    model.info = {"names": {"state": ["x"], "input": ["u"], "output": ["x"]},
                  "meta": {"ts": 0.01, "scenario_hash": "abc"}, "metrics": {"test_loss": 1e-9},
                  "seed": 7, "scenario_hash": "abc", "versions": {"torch": torch.__version__}}
    return model


def run_onnx(path, feeds):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess, sess.run(None, feeds)


@pytest.mark.parametrize("dtype, atol", [("float32", 1e-6), ("float64", 1e-14)])
def test_imitator_export_names_batch_and_parity(tmp_path, dtype, atol):
    model = imitator_with_normalization()
    path = export_imitator(model, tmp_path / "imitator.onnx", units={"x": "1", "u": "V"}, dtype=dtype)
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    np_dtype = np.float32 if dtype == "float32" else np.float64
    rng = np.random.default_rng(0)
    for batch in (1, 37):
        x = rng.uniform(-1, 1, (batch, 1))
        u = rng.uniform(-1, 1, (batch, 1))
        sess, (got,) = run_onnx(path, {"state": x.astype(np_dtype), "input": u.astype(np_dtype)})
        with torch.no_grad():
            ref = model(torch.as_tensor(x), torch.as_tensor(u)).numpy()
        assert got.shape == (batch, 1)
        # float32: a few roundings of values of order 1 (unit roundoff 6e-8); float64: exact-ish
        assert np.max(np.abs(got - ref)) <= atol
    assert [i.name for i in sess.get_inputs()] == ["state", "input"]
    assert [o.name for o in sess.get_outputs()] == ["next_state"]
    meta = read_network_metadata(path, kind="imitator")
    assert (meta.kind, meta.mode) == ("imitator", "state")
    assert meta.variables == {"state": ("x",), "input": ("u",), "next_state": ("x",)}
    assert meta.units == {"state": ("1",), "input": ("V",), "next_state": ("1",)}
    assert meta.ts == 0.01 and meta.scenario_hash == "abc" and meta.seed == 7
    assert meta.structure["layers"] == "2-4-1"
    assert meta.metrics == {"test_loss": 1e-9}
    assert {"onnx", "onnxruntime", "torch"} <= set(meta.versions)
    check = meta.check
    assert check["n"] == 10000 and check["max_error"] <= check["tolerance"]


class TwoInTwoOut(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(5, 4, dtype=torch.float64)

    def forward(self, a, b):
        h = torch.relu(self.lin(torch.cat([a, b], dim=-1)))
        return h[:, :1] * 2.0, h[:, 1:] - 1.0


def test_generic_module_with_several_inputs_and_outputs(tmp_path):
    torch.manual_seed(0)
    model = TwoInTwoOut()
    path = export_onnx(model, tmp_path / "net.onnx", input_names=("a", "b"), output_names=("p", "q"),
                       input_dims=(2, 3), metadata={"kind": "test"})
    a, b = np.ones((3, 2), np.float32), -np.ones((3, 3), np.float32)
    _, (p, q) = run_onnx(path, {"a": a, "b": b})
    with torch.no_grad():
        rp, rq = model(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64))
    # float32 graph against the float64 module: values of order 1
    assert np.allclose(p, rp.numpy(), atol=1e-6) and np.allclose(q, rq.numpy(), atol=1e-6)
    props = {e.key: e.value for e in onnx.load(str(path)).metadata_props}
    assert props["cosim.kind"] == '"test"' and "cosim.check" in props


def test_leaky_relu_slope_exact_in_a_double_graph(tmp_path):
    """A leaky-ReLU network with large first-layer weights (an output-feedback controller's reach
    640): ONNX's LeakyRelu would hold the slope 0.01 as a float32 attribute (a relative 2.2e-8 off
    on the negative side, amplified by the weights after it); exported as PRelu with a double
    slope the graph is the module's arithmetic."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(8, 24), nn.LeakyReLU(0.01), nn.Linear(24, 8),
                          nn.LeakyReLU(0.01), nn.Linear(8, 1)).double()
    with torch.no_grad():
        model[0].weight.mul_(600.0)
        model[2].weight.mul_(50.0)
    path = export_onnx(model, tmp_path / "leaky.onnx", input_names=("x",), output_names=("y",),
                       input_ranges=[(-30 * np.ones(8), 30 * np.ones(8))], dtype="float64")
    ops = [n.op_type for n in onnx.load(str(path)).graph.node]
    assert "LeakyRelu" not in ops and ops.count("PRelu") == 2
    x = np.random.default_rng(1).uniform(-30, 30, (2000, 8))
    _, (y,) = run_onnx(path, {"x": x})
    with torch.no_grad():
        ref = model(torch.as_tensor(x)).numpy()
    # the same operations in double: rounding of sums of about 1e6 only
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    # the float32 slope the LeakyRelu operator would have used is visibly off at these weights
    slope32 = float(np.float32(0.01))
    h = x @ model[0].weight.detach().numpy().T + model[0].bias.detach().numpy()
    off = np.where(h >= 0, h, slope32 * h) - np.where(h >= 0, h, 0.01 * h)
    assert np.abs(off).max() > 1e-6


def test_mismatch_is_an_error_and_writes_nothing(tmp_path):
    model = imitator_with_normalization()
    target = tmp_path / "imitator.onnx"
    target.write_bytes(b"previous")
    # a float32 graph cannot match the float64 module to zero error
    with pytest.raises(ExportMismatchError) as err:
        export_imitator(model, target, tolerance=0.0)
    assert err.value.max_error > 0 and err.value.tolerance == 0.0
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imitator.onnx"]


def test_bad_arguments_are_export_errors(tmp_path):
    with pytest.raises(ExportError, match="input_ranges or input_dims"):
        export_onnx(TwoInTwoOut(), tmp_path / "x.onnx", input_names=("a", "b"), output_names=("p", "q"))
    with pytest.raises(ExportError, match="outputs"):
        export_onnx(TwoInTwoOut(), tmp_path / "x.onnx", input_names=("a", "b"), output_names=("p",),
                    input_dims=(2, 3))
    with pytest.raises(ExportError, match="not found"):
        read_network_metadata(tmp_path / "missing.onnx")


def test_read_metadata_needs_no_torch(tmp_path):
    path = export_imitator(imitator_with_normalization(), tmp_path / "imitator.onnx")
    code = ("import sys; sys.modules['torch'] = None\n"
            "from cosim.contract import read_network_metadata\n"
            f"m = read_network_metadata({str(path)!r})\n"
            "assert m.kind == 'imitator', m\n"
            "assert 'torch' not in [k for k, v in sys.modules.items() if v is not None]\n")
    subprocess.run([sys.executable, "-c", code], check=True)
