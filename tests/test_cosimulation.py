"""Two-FMU co-simulation (plant FMU + controller FMU) against the onnxruntime closed loop on the
same plant FMU and the same ONNX file."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from cosim.contract import network_metadata  # noqa: E402
from cosim.cosimulation import cosimulate, default_connections, write_container_fmu  # noqa: E402
from cosim.errors import FMUError  # noqa: E402
from cosim.errors import ScenarioError  # noqa: E402
from cosim.fmu import CoSimSession, read_model  # noqa: E402
from cosim.plants import resolve_fmu  # noqa: E402
from cosim.export.controller_fmu import export_controller_fmu  # noqa: E402

torch.set_num_threads(1)

STATES = ["gamma", "p", "omega", "phi"]
X0 = [0.0, 0.0, 50.0, 1.0]  # the paper's test case (plants.md)
TS = 0.01
# plants.md's LQR gain: the network below is that LQR plus a leaky-ReLU MLP term, so the loop is
# stable and brakes at relief pressure like a trained controller would.
K = [[55.74, 0.4566, 0.8879, 6.524]]
# Float32 onnxruntime (inputs rounded to float32 too) vs the double C network: u differs by ~1e-6
# relative per call; integrated through the plant with both limiters switching, the measured
# trajectory deviation is 1e-7 of each state's range. 1e-5 leaves margin and still catches a
# wrong connection, a one-step delay (1 to 16 % of the state ranges on this run) or another network.
RTOL_TRAJECTORY = 1e-5


class Controller(torch.nn.Module):
    def __init__(self, n_ref=0):
        super().__init__()
        torch.manual_seed(0)
        self.n_ref = n_ref
        self.register_buffer("scale", torch.tensor([0.3, 20.0, 50.0, 12.0]))
        self.net = torch.nn.Sequential(torch.nn.Linear(4 + n_ref, 24), torch.nn.LeakyReLU(0.01),
                                       torch.nn.Linear(24, 8), torch.nn.LeakyReLU(0.01),
                                       torch.nn.Linear(8, 1))
        self.lqr = torch.nn.Linear(4, 1, bias=False)
        self.lqr.weight.data = -torch.tensor(K)

    def forward(self, state, reference=None):
        z = state / self.scale
        error = state
        if self.n_ref:
            z = torch.cat([z, reference], dim=-1)
            error = state - torch.cat([torch.zeros_like(state[:, :3]), reference], dim=-1)
        v = self.lqr(error) + 0.5 * (self.net(z) - self.net(torch.zeros(1, z.shape[1])))
        return 10.0 * torch.tanh(v / 10.0)


def make_onnx(path, n_ref=0):
    names = ["state", "reference"][:1 + bool(n_ref)]
    args = (torch.zeros(2, 4),) + ((torch.zeros(2, n_ref),) if n_ref else ())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Controller(n_ref), args, str(path), input_names=names,
                          output_names=["u"], dynamic_axes={n: {0: "b"} for n in [*names, "u"]},
                          dynamo=False)
    model = onnx.load(str(path))
    props = network_metadata("controller", "tracking" if n_ref else "regulation",
                             variables={"state": STATES, "u": ["u"],
                                        **({"reference": ["phi"]} if n_ref else {})},
                             units={"u": "V", "phi": "rad"}, ts=TS,
                             structure={"layers": [4 + n_ref, 1]})
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    return path


def onnxruntime_loop(plant_fmu, onnx_path, x0, steps, reference=None):
    """The reference: onnxruntime called on the plant FMU's outputs at every sample."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with CoSimSession(plant_fmu, ["u"], STATES, TS) as plant:
        x = [plant.reset(dict(zip(STATES, x0)))]
        u = []
        for _ in range(steps):
            feeds = {"state": x[-1][None].astype(np.float32)}
            if reference is not None:
                feeds["reference"] = np.array([[reference]], dtype=np.float32)
            u.append(session.run(None, feeds)[0][0].astype(np.float64))
            x.append(plant.step(u[-1]))
    return np.array(x), np.array(u)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cosim")
    onnx_path = make_onnx(root / "controller.onnx")
    controllers = {v: export_controller_fmu(onnx_path, root / f"c{v}.fmu", fmi_version=v,
                                            n_check=1000) for v in (2, 3)}
    plants = {v: resolve_fmu("HydraulicDrive", v) for v in (2, 3)}
    return root, onnx_path, controllers, plants


@pytest.mark.parametrize("version", [2, 3])
def test_cosimulation_equals_onnxruntime_closed_loop(setup, version):
    _, onnx_path, controllers, plants = setup
    result = cosimulate(plants[version], controllers[version], x0=X0, duration=5.0)
    x_ref, u_ref = onnxruntime_loop(plants[version], onnx_path, X0, 500)
    assert result.t.shape == (501,) and result.controller.shape == (500, 1)
    x = np.column_stack([result[n] for n in STATES])
    scale = np.abs(x_ref).max(axis=0)
    assert np.all(np.abs(x - x_ref).max(axis=0) <= RTOL_TRAJECTORY * scale)
    np.testing.assert_allclose(result["u"], u_ref[:, 0], rtol=0, atol=RTOL_TRAJECTORY * 10.0)
    # the run is the discriminating one of plants.md: braking at relief pressure to ~11 rad
    assert result["p_limited"].any() and result["gamma_limited"].any()
    assert 10.0 < result["phi"].max() < 12.5
    assert abs(result["phi"][-1]) < 0.02


def test_cosimulation_equals_run_closed_loop_with_onnx_controller(setup):
    """The project's own onnxruntime validation loop (cosim.closed_loop) as the reference."""
    from cosim.closed_loop import OnnxController, run_closed_loop
    from cosim.scenario import Limiter, PlantConfig

    _, onnx_path, controllers, plants = setup
    plant = PlantConfig(fmu="HydraulicDrive", inputs=("u",), states=tuple(STATES),
                        outputs=("phi",), input_min=(-10.0,), input_max=(10.0,), ts=TS,
                        limiters=(Limiter("cradle", "gamma", -0.3, 0.3, "gamma_limited"),
                                  Limiter("relief", "p", -20.0, 20.0, "p_limited")))
    reference = run_closed_loop(plants[2], plant, OnnxController(onnx_path), [X0], 5.0)
    result = cosimulate(plants[2], controllers[2], x0=X0, duration=5.0)
    x = np.column_stack([result[n] for n in STATES])
    scale = np.abs(reference.x[0]).max(axis=0)
    assert np.all(np.abs(x - reference.x[0]).max(axis=0) <= RTOL_TRAJECTORY * scale)
    np.testing.assert_allclose(result["u"], reference.u[0, :, 0], rtol=0,
                               atol=RTOL_TRAJECTORY * 10.0)
    np.testing.assert_array_equal(result["p_limited"] != 0, reference.active[0, :, 1])


def test_connections_by_name_and_explicit_mapping_agree(setup):
    _, _, controllers, plants = setup
    links = default_connections(read_model(plants[2]), read_model(controllers[2]))
    assert links == {**{f"plant.{n}": f"controller.{n}" for n in STATES},
                     "controller.u": "plant.u"}
    a = cosimulate(plants[2], controllers[2], x0=dict(zip(STATES, X0)), duration=0.5)
    b = cosimulate(plants[2], controllers[2], connections=links, x0=X0, duration=0.5,
                   record=["phi", "omega"])
    np.testing.assert_array_equal(a["phi"], b["phi"])  # the same calls in the same order
    assert b.plant_names == ("phi", "omega")


def test_a_one_step_delay_would_be_caught(setup):
    """The tolerance is meaningful: u[k] computed from x[k-1] instead of x[k] breaks it."""
    _, onnx_path, controllers, plants = setup
    x_ref, _ = onnxruntime_loop(plants[2], onnx_path, X0, 300)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with CoSimSession(plants[2], ["u"], STATES, TS) as plant:
        x = [plant.reset(dict(zip(STATES, X0)))]
        for k in range(300):
            lagged = x[max(k - 1, 0)][None].astype(np.float32)
            x.append(plant.step(session.run(None, {"state": lagged})[0][0].astype(np.float64)))
    deviation = np.abs(np.array(x) - x_ref).max(axis=0) / np.abs(x_ref).max(axis=0)
    assert deviation.max() > 100 * RTOL_TRAJECTORY


def test_tracking_reference_comes_from_external(setup):
    root, _, _, plants = setup
    onnx_path = make_onnx(root / "tracking.onnx", n_ref=1)
    fmu = export_controller_fmu(onnx_path, root / "tracking.fmu", fmi_version=3, n_check=500)
    with pytest.raises(ScenarioError, match="phi_ref"):
        cosimulate(plants[3], fmu, x0=X0, duration=0.1)
    result = cosimulate(plants[3], fmu, x0=X0, duration=3.0, external={"phi_ref": 2.0})
    x_ref, u_ref = onnxruntime_loop(plants[3], onnx_path, X0, 300, reference=2.0)
    scale = np.abs(x_ref).max(axis=0)
    x = np.column_stack([result[n] for n in STATES])
    assert np.all(np.abs(x - x_ref).max(axis=0) <= RTOL_TRAJECTORY * scale)


def test_bad_connection_names_the_variable(setup):
    _, _, controllers, plants = setup
    with pytest.raises(ScenarioError, match="omegga"):
        cosimulate(plants[2], controllers[2], connections={"plant.omegga": "controller.omega"},
                   x0=X0, duration=0.1)
    with pytest.raises(ScenarioError, match="plant.<variable>"):
        cosimulate(plants[2], controllers[2], connections={"omega": "controller.omega"},
                   x0=X0, duration=0.1)


def test_container_fmu_runs_the_same_loop_in_fmpy(setup):
    """FMPy's container FMU (FMI 3.0) with the same two FMUs and connections: FMPy's own master
    drives it, and it must give the master loop's result (same binaries, same call order)."""
    import fmpy
    from fmpy.validation import validate_fmu

    root, _, controllers, plants = setup
    x0 = dict(zip(STATES, X0))
    container = write_container_fmu(plants[3], controllers[3], root / "loop.fmu", start=x0,
                                    duration=2.0)
    assert validate_fmu(str(container)) == []
    got = fmpy.simulate_fmu(str(container), output_interval=TS)
    expected = cosimulate(plants[3], controllers[3], x0=x0, duration=2.0)
    np.testing.assert_allclose(got["time"], expected.t, rtol=0, atol=1e-12)
    for name in STATES:
        # identical calls on identical binaries: equal up to the last bits
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["controller_u"][:-1], expected["u"], rtol=1e-12, atol=1e-12)


def test_container_refuses_fmi2(setup):
    root, _, controllers, plants = setup
    with pytest.raises(FMUError, match="FMI 3.0"):
        write_container_fmu(plants[2], controllers[2], root / "loop2.fmu")
