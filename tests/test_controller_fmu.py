"""The controller FMU: parity with onnxruntime through FMPy, FMPy validation, the model structure,
rebuild from its sources, and the errors of the export."""

from __future__ import annotations

import json
import shutil
import warnings
import zipfile

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")
fmpy = pytest.importorskip("fmpy")

from cosim.contract import network_metadata  # noqa: E402
from cosim.errors import ExportError, ExportMismatchError  # noqa: E402
from cosim.export import controller_fmu  # noqa: E402
from cosim.export.network import controller_metadata  # noqa: E402
from cosim.export.controller_fmu import (  # noqa: E402
    TOLERANCE,
    export_controller_fmu,
    read_controller_fmu_info,
)

torch.set_num_threads(1)

STATES = [("gamma", "rad"), ("p", "MPa"), ("omega", "rad/s"), ("phi", "rad")]
SCALE = np.array([0.3, 20.0, 50.0, 12.0])
TS = 0.01


class Regulator(torch.nn.Module):
    """The project's controller shape (training/controller.py): scaling, 4-24-8-1 leaky ReLU,
    u(0) = 0 by subtracting net(0), per-side tanh bound to +-10 V; optionally a reference."""

    def __init__(self, n_ref=0):
        super().__init__()
        torch.manual_seed(3)
        self.n_ref = n_ref
        self.register_buffer("scale", torch.tensor(SCALE, dtype=torch.float32))
        self.net = torch.nn.Sequential(torch.nn.Linear(4 + n_ref, 24), torch.nn.LeakyReLU(0.01),
                                       torch.nn.Linear(24, 8), torch.nn.LeakyReLU(0.01),
                                       torch.nn.Linear(8, 1))
        with torch.no_grad():
            self.net[4].weight.mul_(8.0)  # drive the output into its bound for part of the box

    def forward(self, state, reference=None):
        z = state / self.scale
        if self.n_ref:
            z = torch.cat([reference / 5.0, z], dim=-1)
        z = self.net(z) - self.net(torch.zeros(1, z.shape[1]))
        side = torch.where(z >= 0, torch.tensor(10.0), torch.tensor(10.0))
        return side * torch.tanh(z)


def make_onnx(path, n_ref=0, metadata=True):
    names = ["state", "reference"][:1 + bool(n_ref)]
    args = (torch.zeros(2, 4),) + ((torch.zeros(2, n_ref),) if n_ref else ())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Regulator(n_ref), args, str(path), input_names=names, output_names=["u"],
                          dynamic_axes={n: {0: "batch"} for n in [*names, "u"]}, dynamo=False)
    model = onnx.load(str(path))
    if metadata:
        props = network_metadata(
            "controller", "tracking" if n_ref else "regulation",
            variables={"state": [n for n, _ in STATES], "u": ["u"],
                       **({"reference": ["phi"]} if n_ref else {})},
            units={**dict(STATES), "u": "V"}, ts=TS, structure={"layers": [4 + n_ref, 24, 8, 1]},
            scenario_hash="abc123", seed=7)
        for key, value in props.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    return path


def onnxruntime_u(path, x, reference=None):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"state": x.astype(np.float32)}
    if reference is not None:
        feeds["reference"] = reference.astype(np.float32)
    return session.run(None, feeds)[0].astype(np.float64)


def draw_states(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, size=(n, 4)) * SCALE
    return x.astype(np.float32).astype(np.float64)  # the same numbers on both sides


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("controller_fmu")
    path = make_onnx(root / "controller.onnx")
    fmus = {v: export_controller_fmu(path, root / f"controller-fmi{v}.fmu", fmi_version=v)
            for v in (2, 3)}
    return path, fmus


def open_slave(fmu_path, root):
    """FMPy's own slave class (not cosim's session): instantiate and initialize."""
    md = fmpy.read_model_description(str(fmu_path))
    unzipdir = fmpy.extract(str(fmu_path), unzipdir=str(root))
    if md.fmiVersion.startswith("3"):
        from fmpy.fmi3 import FMU3Slave

        slave = FMU3Slave(guid=md.guid, unzipDirectory=unzipdir,
                          modelIdentifier=md.coSimulation.modelIdentifier)
        slave.instantiate()
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        return md, slave, slave.setFloat64, slave.getFloat64
    from fmpy.fmi2 import FMU2Slave

    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                      modelIdentifier=md.coSimulation.modelIdentifier)
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    return md, slave, slave.setReal, slave.getReal


@pytest.mark.parametrize("version", [2, 3])
def test_direct_feedthrough_matches_onnxruntime(built, version, tmp_path):
    """Set the inputs, get u at the same communication point (no doStep): the network at those
    inputs. 1000 draws through FMPy's slave; the export itself checked 10 000 through cosim."""
    onnx_path, fmus = built
    md, slave, set_values, get_values = open_slave(fmus[version], tmp_path / "unzip")
    vrs = {v.name: v.valueReference for v in md.modelVariables}
    x = draw_states(1000, seed=11)
    got = np.empty((len(x), 1))
    for i, row in enumerate(x):
        set_values([vrs[n] for n, _ in STATES], list(row))
        got[i] = get_values([vrs["u"]])
    slave.terminate()
    slave.freeInstance()
    expected = onnxruntime_u(onnx_path, x)
    # relative column error, as the export checks it (TOLERANCE: float32 graph vs double C)
    error = np.abs(got - expected).max() / np.abs(expected).max()
    assert error <= TOLERANCE["float32"]
    assert np.abs(expected).max() > 9.0  # the draws reach the tanh bound, not only its centre
    info = read_controller_fmu_info(fmus[version])
    assert info["parity"]["n"] == 10_000
    assert info["parity"]["max_error"] <= info["parity"]["tolerance"] == TOLERANCE["float32"]
    assert info["parity"]["reference"] == "onnxruntime"


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_validates_and_simulates(built, version):
    from fmpy.validation import validate_fmu

    onnx_path, fmus = built
    assert validate_fmu(str(fmus[version])) == []
    x0 = np.array([[0.1, 5.0, 50.0, 1.0]])
    result = fmpy.simulate_fmu(str(fmus[version]), stop_time=0.1,
                               start_values=dict(zip([n for n, _ in STATES], x0[0])))
    # FMPy runs at the default step, the sample time
    np.testing.assert_allclose(np.diff(result["time"]), TS, rtol=1e-9)
    expected = onnxruntime_u(onnx_path, x0)[0, 0]
    # constant inputs: u is the network at x0 all along (same tolerance as the parity check)
    np.testing.assert_allclose(result["u"], expected, rtol=0,
                               atol=TOLERANCE["float32"] * abs(expected))


@pytest.mark.parametrize("version", [2, 3])
def test_model_description_declares_names_units_dependencies(built, version):
    _, fmus = built
    md = fmpy.read_model_description(str(fmus[version]))
    assert md.coSimulation is not None and md.modelExchange is None
    assert md.defaultExperiment.stepSize in (TS, str(TS))
    variables = {v.name: v for v in md.modelVariables}
    for name, unit in STATES:
        assert variables[name].causality == "input"
        assert variables[name].unit == unit
    assert variables["u"].causality == "output" and variables["u"].unit == "V"
    (output,) = md.outputs
    assert output.variable.name == "u"
    assert sorted(d.name for d in output.dependencies) == sorted(n for n, _ in STATES)
    assert [u.variable.name for u in md.initialUnknowns] == ["u"]
    names = zipfile.ZipFile(fmus[version]).namelist()
    for source in ("controller_network.c", "controller_model.c", f"fmi{version}.c", "config.h"):
        assert f"sources/{source}" in names
    assert "resources/controller.onnx" in names
    info = read_controller_fmu_info(fmus[version])
    assert info["scenario_hash"] == "abc123" and info["seed"] == 7 and info["ts"] == TS


@pytest.mark.parametrize("version", [2, 3])
def test_rebuild_from_sources_gives_the_same_controller(built, version, tmp_path):
    """The sources inside are complete: FMPy's CMake route (no cosim involved) rebuilds the
    binary from them alone, and the rebuilt FMU computes the same u."""
    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed")
    from fmpy.build import build_platform_binary

    _, fmus = built
    unzipped = tmp_path / "fmu"
    with zipfile.ZipFile(fmus[version]) as zf:
        zf.extractall(unzipped)
    shutil.rmtree(unzipped / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "build")
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for path in unzipped.rglob("*"):
            if path.is_file():
                zf.write(path, path.relative_to(unzipped).as_posix())
    x0 = {"gamma": 0.05, "p": -3.0, "omega": 20.0, "phi": 2.0}
    a = fmpy.simulate_fmu(str(fmus[version]), stop_time=0.02, start_values=x0)["u"]
    b = fmpy.simulate_fmu(str(rebuilt), stop_time=0.02, start_values=x0)["u"]
    # another compiler invocation (CMake's flags): the same network up to double rounding
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)


def test_tracking_controller_gets_reference_inputs(tmp_path):
    path = make_onnx(tmp_path / "tracking.onnx", n_ref=1)
    fmu = export_controller_fmu(path, tmp_path / "tracking.fmu", fmi_version=2, n_check=2000)
    md = fmpy.read_model_description(str(fmu))
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    assert inputs == ["gamma", "p", "omega", "phi", "phi_ref"]
    assert read_controller_fmu_info(fmu)["parity"]["max_error"] <= TOLERANCE["float32"]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_project_controller_with_its_own_metadata(dtype, tmp_path):
    """training.controller.Controller (tracking, u(0) = 0, per-side bound) exported as torch
    does it, with the metadata it writes itself (controller roles: ``output`` is u). onnxruntime
    has no double LeakyRelu: a float64 graph is checked against the ONNX reference evaluator."""
    import copy

    from cosim.training.controller import Controller

    torch.manual_seed(0)
    controller = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=SCALE, n_ref=1,
                            reference_scale=[5.0])
    controller.info = {"states": [n for n, _ in STATES], "inputs": ["u"], "outputs": ["phi"],
                       "ts": TS, "seed": 3, "meta": {"scenario_hash": "h"}}
    graph_dtype = getattr(torch, dtype)
    module = copy.deepcopy(controller).to(graph_dtype).eval()
    path = tmp_path / "controller.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (torch.zeros(2, 4, dtype=graph_dtype),
                                   torch.zeros(2, 1, dtype=graph_dtype)), str(path),
                          input_names=["state", "reference"], output_names=["u"],
                          dynamic_axes={n: {0: "b"} for n in ("state", "reference", "u")},
                          dynamo=False)
    model = onnx.load(str(path))
    for key, value in controller_metadata(controller).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    box = np.concatenate([10 * SCALE, [5.0]])
    fmu = export_controller_fmu(path, tmp_path / "c.fmu", fmi_version=3, n_check=2000,
                                input_ranges=(-box, box))
    info = read_controller_fmu_info(fmu)
    assert [v["name"] for v in info["inputs"]] == ["gamma", "p", "omega", "phi", "phi_ref"]
    assert [v["name"] for v in info["outputs"]] == ["u"]
    assert info["parity"]["tolerance"] == TOLERANCE[dtype]
    assert info["parity"]["max_error"] <= TOLERANCE[dtype]
    assert info["parity"]["reference"] == ("onnxruntime" if dtype == "float32" else "onnx.reference")
    # u(0) = 0 survives the translation (the zero branch is folded in double)
    md = fmpy.read_model_description(str(fmu))
    _, slave, set_values, get_values = open_slave(fmu, tmp_path / "unzip")
    vrs = {v.name: v.valueReference for v in md.modelVariables}
    set_values([vrs[n] for n in ("gamma", "p", "omega", "phi", "phi_ref")], [0.0] * 5)
    assert abs(get_values([vrs["u"]])[0]) <= 1e-12
    slave.terminate()
    slave.freeInstance()


def test_names_and_ts_can_be_given_when_metadata_lacks_them(tmp_path):
    path = make_onnx(tmp_path / "bare.onnx", metadata=False)
    with pytest.raises(ExportError, match="input_names"):
        export_controller_fmu(path, tmp_path / "bare.fmu", ts=TS)
    with pytest.raises(ExportError, match="sample time"):
        export_controller_fmu(path, tmp_path / "bare.fmu", input_names=["a", "b", "c", "d"],
                              output_names=["v"])
    fmu = export_controller_fmu(path, tmp_path / "bare.fmu", input_names=["a", "b", "c", "d"],
                                output_names=["v"], ts=0.02, n_check=500)
    md = fmpy.read_model_description(str(fmu))
    assert [v.name for v in md.modelVariables][1:] == ["a", "b", "c", "d", "v"]
    assert float(md.defaultExperiment.stepSize) == 0.02


def test_mismatch_is_an_error_and_writes_nothing(tmp_path, monkeypatch):
    """With a tolerance below double-vs-float32 rounding the check must fail: it really compares."""
    path = make_onnx(tmp_path / "c.onnx")
    monkeypatch.setitem(controller_fmu.TOLERANCE, "float32", 1e-12)
    target = tmp_path / "c.fmu"
    with pytest.raises(ExportMismatchError) as info:
        export_controller_fmu(path, target, n_check=500)
    assert 1e-12 < info.value.max_error < 1e-5
    assert not target.exists() and list(tmp_path.glob("*.fmu")) == []


def test_unsupported_operator_is_named(tmp_path):
    class Soft(torch.nn.Module):
        def forward(self, state):
            return torch.softmax(state, dim=1)[:, :1]

    path = tmp_path / "soft.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Soft(), (torch.zeros(1, 4),), str(path), input_names=["state"],
                          output_names=["u"], dynamo=False)
    with pytest.raises(ExportError, match="'Softmax'"):
        export_controller_fmu(path, tmp_path / "soft.fmu", input_names=["a", "b", "c", "d"],
                              output_names=["u"], ts=TS)


@pytest.mark.parametrize("version", [2, 3])
def test_exporting_twice_gives_a_byte_identical_fmu(built, version, tmp_path):
    from cosim.artifacts import hash_file

    onnx_path, fmus = built
    again = export_controller_fmu(onnx_path, tmp_path / "elsewhere" / "again.fmu",
                                  fmi_version=version, n_check=2000)
    first = export_controller_fmu(onnx_path, tmp_path / "first.fmu", fmi_version=version,
                                  n_check=2000)
    assert hash_file(again) == hash_file(first)
