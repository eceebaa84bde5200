"""ONNX -> C generator, checked against onnxruntime and torch on the same ONNX file."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from cosim.errors import ExportError  # noqa: E402
from cosim.export.compiled_network import compile_network  # noqa: E402
from cosim.export.network_c import generate_network_c  # noqa: E402

torch.set_num_threads(1)

# float32 graph vs double C: onnxruntime rounds every intermediate to float32 (eps 1.2e-7); through
# three layers of dot products of up to 24 terms the observed error is 1-3 eps of the output scale,
# the bound K * eps per layer is ~1e-5 relative. A wrong weight, bias or operator gives errors of
# order 1e-2 and more.
RTOL_FLOAT32 = 1e-5
# float64 graph: both sides in double, differing only in summation order and libm.
RTOL_FLOAT64 = 1e-12


class Regulator(torch.nn.Module):
    """The project's controller shape: normalization, 4-24-8-1 MLP, u(0) = 0, tanh output bound."""

    def __init__(self, dtype=torch.float32, activation=torch.nn.LeakyReLU):
        super().__init__()
        self.register_buffer("mean", torch.tensor([0.0, 0.0, 10.0, 1.0], dtype=dtype))
        self.register_buffer("scale", torch.tensor([0.3, 20.0, 50.0, 1.0], dtype=dtype))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(4, 24), activation(), torch.nn.Linear(24, 8), activation(),
            torch.nn.Linear(8, 1)).to(dtype)
        self.register_buffer("u_max", torch.tensor([10.0], dtype=dtype))

    def forward(self, state):
        z = (state - self.mean) / self.scale
        v = self.net(z) - self.net(torch.zeros_like(z))
        return self.u_max * torch.tanh(v / self.u_max)


class Tracker(torch.nn.Module):
    """Tracking: state and reference concatenated, MatMul + Add, ReLU, sigmoid, clamp bound."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(1)
        self.w1 = torch.nn.Parameter(torch.randn(5, 16, generator=g))
        self.b1 = torch.nn.Parameter(torch.randn(16, generator=g))
        self.w2 = torch.nn.Parameter(torch.randn(16, 2, generator=g))
        self.register_buffer("inv_scale", torch.tensor([1 / 0.3, 1 / 20, 1 / 50, 1.0, 1.0]))

    def forward(self, state, reference):
        z = torch.cat([state, reference], dim=1) * self.inv_scale
        h = torch.nn.Identity()(torch.relu(z @ self.w1 + self.b1))
        return torch.clamp((torch.sigmoid(h) - 0.5) @ self.w2, -10.0, 10.0)


class Assorted(torch.nn.Module):
    """ELU, softplus, hardtanh, max, reshapes, a transpose and a flip."""

    def __init__(self):
        super().__init__()
        self.l1 = torch.nn.Linear(3, 6)
        self.l2 = torch.nn.Linear(6, 2)

    def forward(self, state):
        h = torch.nn.functional.elu(self.l1(state * 2.0 + 1.0))
        h = h.unsqueeze(1).transpose(1, 2).flatten(1)
        h = torch.nn.functional.softplus(h) + torch.nn.functional.hardtanh(h)
        y = self.l2(h).unsqueeze(-1).squeeze(-1)
        return torch.maximum(y, torch.tensor(-3.0)).flip(1)


def export_torch(module, args, names, path, dynamic=True):
    torch.manual_seed(0)
    axes = {n: {0: "batch"} for n in [*names, "u"]} if dynamic else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=names, output_names=["u"],
                          dynamic_axes=axes, dynamo=False)
    return path


def run_onnxruntime(path, network, x):
    """onnxruntime on x (N, n_in) split into the graph inputs, one row at a time (batch 1)."""
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    dtype = np.float64 if session.get_inputs()[0].type == "tensor(double)" else np.float32
    rows = []
    for row in x:
        feeds, offset = {}, 0
        for name, size in network.inputs:
            feeds[name] = row[None, offset:offset + size].astype(dtype)
            offset += size
        rows.append(session.run(None, feeds)[0][0])
    return np.array(rows, dtype=np.float64)


CASES = {
    "regulator": (lambda: Regulator(), [(1, 4)], ["state"], np.float32),
    "regulator_f64_tanh": (lambda: Regulator(torch.float64, torch.nn.Tanh), [(1, 4)], ["state"],
                           np.float64),
    "tracker": (lambda: Tracker(), [(1, 4), (1, 1)], ["state", "reference"], np.float32),
    "assorted": (lambda: Assorted(), [(1, 3)], ["state"], np.float32),
}


@pytest.mark.parametrize("case", list(CASES))
def test_generated_c_matches_onnxruntime(case, tmp_path):
    make, shapes, names, dtype = CASES[case]
    torch.manual_seed(0)
    module = make()
    args = tuple(torch.zeros(s, dtype=torch.float64 if dtype == np.float64 else torch.float32)
                 for s in shapes)
    path = export_torch(module, args, names, tmp_path / "net.onnx", dynamic=case != "tracker")
    network = generate_network_c(path)
    assert [n for n, _ in network.inputs] == names
    compiled = compile_network(network, tmp_path / "build")
    rng = np.random.default_rng(7)
    # Inputs representable in the graph's dtype, so both sides see the very same numbers.
    x = (rng.normal(size=(10_000, network.n_in)) * 3.0).astype(dtype).astype(np.float64)
    expected = run_onnxruntime(path, network, x)
    got = compiled.evaluate(x)
    rtol = RTOL_FLOAT64 if dtype == np.float64 else RTOL_FLOAT32
    scale = np.abs(expected).max()
    assert np.abs(got - expected).max() <= rtol * scale
    # The same network in torch (float64 evaluation of the module itself) as a second reference.
    with torch.no_grad():
        feeds, offset = [], 0
        for _, size in network.inputs:
            feeds.append(torch.tensor(x[:100, offset:offset + size], dtype=args[0].dtype))
            offset += size
        reference = module(*feeds).double().numpy()
    np.testing.assert_allclose(got[:100], reference, rtol=0, atol=10 * rtol * scale)


def test_constant_branch_is_folded(tmp_path):
    """The u(0) = 0 branch net(zeros) depends on no input: it becomes one literal, not code."""
    torch.manual_seed(0)
    path = export_torch(Regulator(), (torch.zeros(1, 4),), ["state"], tmp_path / "r.onnx")
    network = generate_network_c(path)
    assert network.operators.count("Gemm") == 3
    assert "ConstantOfShape" not in network.operators
    compiled = compile_network(network, tmp_path / "b")
    # Folded in double: u at the normalization centre cancels to double rounding (1e-7 in float32).
    np.testing.assert_allclose(compiled(np.array([0.0, 0.0, 10.0, 1.0])), [0.0], atol=1e-14)


def test_unsupported_operator_names_operator_and_node(tmp_path):
    class Soft(torch.nn.Module):
        def forward(self, state):
            return torch.softmax(state, dim=1)

    path = export_torch(Soft(), (torch.zeros(1, 4),), ["state"], tmp_path / "s.onnx")
    node = onnx.load(str(path)).graph.node[-1].name
    with pytest.raises(ExportError, match=rf"'Softmax' \(node '{node}'\)"):
        generate_network_c(path)


def test_symbolic_feature_dimension_is_rejected(tmp_path):
    path = export_torch(Regulator(), (torch.zeros(1, 4),), ["state"], tmp_path / "r.onnx")
    model = onnx.load(str(path))
    model.graph.input[0].type.tensor_type.shape.dim[1].dim_param = "n"
    with pytest.raises(ExportError, match="state"):
        generate_network_c(model)


class Wide(torch.nn.Module):
    """One Gemm of 19 outputs (two blocks of register sums and a part block), then a MatMul."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.l1 = torch.nn.Linear(5, 19).double()
        self.w2 = torch.nn.Parameter(torch.randn(19, 2, generator=g, dtype=torch.float64))

    def forward(self, state):
        return self.l1(state) @ self.w2


def test_gemm_sums_each_output_over_k_in_order(tmp_path):
    # the blocked sums must be the plain sums term by term (the compiled closed loop's runs stay
    # bit for bit those of the straightforward loop): checked with exact equality against the
    # sums formed in Python in that order
    torch.manual_seed(0)
    module = Wide()
    path = export_torch(module, (torch.zeros(1, 5, dtype=torch.float64),), ["state"],
                        tmp_path / "wide.onnx")
    compiled = compile_network(generate_network_c(path), tmp_path / "build")
    w1, b1 = module.l1.weight.detach().numpy(), module.l1.bias.detach().numpy()
    w2 = module.w2.detach().numpy()
    x = np.random.default_rng(2).normal(size=(50, 5))

    def in_order(a, w):  # a (k,), w (n, k): sum_k a[k] w[j, k] from 0.0, k ascending
        out = []
        for row in w:
            s = 0.0
            for ak, wk in zip(a, row):
                s += float(ak) * float(wk)
            out.append(s)
        return np.array(out)

    expected = np.array([in_order(in_order(row, w1) + b1, w2.T) for row in x])
    assert np.array_equal(compiled.evaluate(x), expected)
