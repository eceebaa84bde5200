import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cosim.closed_loop import (LinearController, OnnxController, draw_initial_states,
                               run_closed_loop, validate_closed_loop)
from cosim.scenario import Limiter, PlantConfig, ValidationConfig

SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
HD = PlantConfig(fmu="HydraulicDrive", inputs=("u",), states=("gamma", "p", "omega", "phi"),
                 outputs=("phi",), input_min=(-10.0,), input_max=(10.0,), ts=0.01,
                 limiters=(Limiter("cradle", "gamma", -0.3, 0.3, "gamma_limited"),
                           Limiter("relief", "p", -20.0, 20.0, "p_limited")))
K_HD = np.array([[55.74, 0.4566, 0.8879, 6.524]])


@pytest.fixture(scope="module")
def sat_fmu():
    from cosim.plants import resolve_fmu

    return resolve_fmu("SaturationLink")


@pytest.fixture(scope="module")
def hd_fmu():
    from cosim.plants import resolve_fmu

    return resolve_fmu("HydraulicDrive")


def _linear_onnx(path, K, u_min, u_max, dtype=np.float64):
    """u = clip(-K x) as an ONNX graph built with onnx.helper (no torch)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    elem = TensorProto.DOUBLE if dtype == np.float64 else TensorProto.FLOAT
    K = np.atleast_2d(np.asarray(K, dtype=dtype))
    n_u, n_x = K.shape
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["state", "W"], ["z"]),
         helper.make_node("Clip", ["z", "lo", "hi"], ["u"])],
        "linear",
        [helper.make_tensor_value_info("state", elem, ["batch", n_x])],
        [helper.make_tensor_value_info("u", elem, ["batch", n_u])],
        [numpy_helper.from_array(-K.T.copy(), "W"),
         numpy_helper.from_array(np.array(u_min, dtype=dtype).reshape(()), "lo"),
         numpy_helper.from_array(np.array(u_max, dtype=dtype).reshape(()), "hi")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("engine", ["native", "python"])
def test_saturation_link_loop_matches_discrete_solution(sat_fmu, engine):
    # Below the limit, T x' = k u - x with u held over ts is exactly x+ = a x + (1 - a) k u,
    # a = exp(-ts/T) (plants.md: k = 2, T = 0.1). u = clip(-0.4 x) keeps x inside |x| <= 1.
    gain = 0.4
    res = run_closed_loop(sat_fmu, SAT, LinearController([[gain]], [-1.0], [1.0]), [[0.8], [-0.5]], 0.5,
                          engine=engine)
    a = math.exp(-0.01 / 0.1)
    x = np.array([0.8, -0.5])
    ref = [x.copy()]
    for _ in range(50):
        x = a * x + (1 - a) * 2.0 * np.clip(-gain * x, -1, 1)
        ref.append(x.copy())
    # the FMU's CS solver integrates a linear ODE between events: 1e-7 covers its local error
    np.testing.assert_allclose(res.x[:, :, 0], np.array(ref).T, rtol=1e-7, atol=1e-9)
    assert res.x.shape == (2, 51, 1) and res.u.shape == (2, 50, 1) and res.active.shape == (2, 51, 1)
    assert not res.active.any()
    np.testing.assert_allclose(res.t, np.arange(51) * 0.01, rtol=0, atol=1e-15)


def test_limiter_activity_is_read_back(sat_fmu):
    # u = +1 drives x to k u = 2 > D = 1: the limiter engages after T ln 2 = 69.3 ms
    res = run_closed_loop(sat_fmu, SAT, lambda x: np.ones((len(x), 1)), [[0.0]], 0.2)
    first = int(np.argmax(res.active[0, :, 0]))
    assert res.active[0, -1, 0] and first == 7
    assert res.x[0, -1, 0] == pytest.approx(1.0, abs=1e-12)


def test_batched_sessions_equal_sequential(hd_fmu):
    x0s = draw_initial_states([-0.3, -20, -60, -1.5], [0.3, 20, 60, 1.5], 5, seed=3)
    lqr = LinearController(K_HD, [-10.0], [10.0])
    seq = run_closed_loop(hd_fmu, HD, lqr, x0s, 1.0, max_sessions=1, engine="python")
    bat = run_closed_loop(hd_fmu, HD, lqr, x0s, 1.0, max_sessions=3, engine="python")
    # the same FMU steps; only the controller's matrix product rounds differently for a batch of
    # one and of three (last-bit differences, amplified a little over 100 steps)
    np.testing.assert_allclose(seq.x, bat.x, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(seq.u, bat.u, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(seq.active, bat.active)


def test_lqr_reproduces_plants_md_figures(hd_fmu):
    m = run_closed_loop(hd_fmu, HD, LinearController(K_HD, [-10.0], [10.0]),
                        [[0.0, 0.0, 50.0, 1.0]], 5.0).metrics()[0]
    # plants.md: 1.58 s / 1.47 s / 138 %, "within 2 %"
    assert m["settling_time"]["2%"] == pytest.approx(1.58, rel=0.02)
    assert m["settling_time"]["5%"] == pytest.approx(1.47, rel=0.02)
    assert m["overshoot"] == pytest.approx(1.38, rel=0.02)
    assert m["limiter_hit"] == {"cradle": True, "relief": True}


def test_onnx_controller_matches_linear_controller(tmp_path):
    lqr = LinearController(K_HD, [-10.0], [10.0])
    x = draw_initial_states([-0.3, -20, -60, -1.5], [0.3, 20, 60, 1.5], 50, seed=0)
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 1e-5)):
        path = _linear_onnx(tmp_path / f"lin_{dtype.__name__}.onnx", K_HD, -10.0, 10.0, dtype)
        net = OnnxController(path)
        # float64 graph: rounding only; float32: single precision relative to |u| <= 10
        np.testing.assert_allclose(net(x), lqr(x), rtol=tol, atol=10 * tol)
        assert net(x).dtype == np.float64


def test_closed_loop_never_imports_torch(tmp_path, sat_fmu, hd_fmu):
    path = _linear_onnx(tmp_path / "lin.onnx", [[0.4]], -1.0, 1.0)
    hd_path = _linear_onnx(tmp_path / "lin_hd.onnx", K_HD, -10.0, 10.0)
    code = textwrap.dedent(f"""
        import sys
        from cosim.closed_loop import OnnxController, run_closed_loop
        from tests.test_closed_loop import HD, SAT
        res = run_closed_loop({str(sat_fmu)!r}, SAT, OnnxController({str(path)!r}), [[0.8]], 0.2)
        assert res.x.shape == (1, 21, 1)
        # the compiled loop too: the ONNX graph translated to C needs onnx, not torch
        res = run_closed_loop({str(hd_fmu)!r}, HD, OnnxController({str(hd_path)!r}),
                              [[0.0, 0.0, 50.0, 1.0]], 0.2, engine="native")
        assert res.x.shape == (1, 21, 4)
        print("torch" in sys.modules)
    """)
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_validate_writes_json_npz_and_plot(tmp_path, sat_fmu):
    # a faster linear gain as the "network" against a slow LQR: its settling ratio must be < 1
    net = _linear_onnx(tmp_path / "net.onnx", [[2.0]], -1.0, 1.0)
    lqr = LinearController([[0.3]], [-1.0], [1.0])
    val = ValidationConfig(initial_state=(0.8,), duration=1.0, n_random=6,
                           random_min=(-0.9,), random_max=(0.9,))
    out = validate_closed_loop(sat_fmu, SAT, val, net, lqr, tmp_path / "val", seed=1,
                               meta={"scenario_hash": "abc"})
    data = json.loads((tmp_path / "val" / "validation.json").read_text())
    assert data["meta"]["scenario_hash"] == "abc"
    assert len(data["random"]["network"]) == 6 and len(data["random"]["x0"]) == 6
    assert data["test_case"]["settling_ratio"]["2%"] < 1.0
    assert data["random"]["summary"]["2%"]["median_ratio"] < 1.0
    assert data["random"]["summary"]["2%"]["unsettled_network"] == 0
    assert out["test_case"]["x0"] == [0.8]
    arrays = np.load(tmp_path / "val" / "validation.npz")
    assert arrays["network_x"].shape == (7, 101, 1)
    png = (tmp_path / "val" / "closed_loop.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_draw_initial_states_is_seeded_and_inside_the_box():
    a = draw_initial_states([0, -1], [1, 1], 100, seed=4)
    assert a.shape == (100, 2)
    np.testing.assert_array_equal(a, draw_initial_states([0, -1], [1, 1], 100, seed=4))
    assert np.all(a >= [0, -1]) and np.all(a <= [1, 1])
    assert not np.array_equal(a, draw_initial_states([0, -1], [1, 1], 100, seed=5))


def test_validation_reads_the_controller_contract_and_refuses_other_states(tmp_path, sat_fmu):
    """A controller ONNX under the cosim contract whose state columns are not the plant's
    states (another plant, another order) is refused before any run."""
    import onnx

    from cosim.contract import network_metadata
    from cosim.errors import ExportError

    path = _linear_onnx(tmp_path / "net.onnx", [[2.0]], -1.0, 1.0)
    model = onnx.load(str(path))
    for names, target in ((["x"], "ok.onnx"), (["phi"], "other.onnx")):
        del model.metadata_props[:]
        props = network_metadata("controller", "regulation", variables={"state": names, "u": ["u"]},
                                 units={}, ts=0.01, structure={"layers": [1, 1]})
        for key, value in props.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, json.dumps(value)
        onnx.save(model, str(tmp_path / target))
    assert OnnxController(tmp_path / "ok.onnx").contract.variables["state"] == ("x",)
    assert OnnxController(path).contract is None  # no cosim metadata: a plain graph
    val = ValidationConfig(initial_state=(0.8,), duration=0.2, n_random=0)
    lqr = LinearController([[0.3]], [-1.0], [1.0])
    with pytest.raises(ExportError, match=r"reads the states \['phi'\], the plant has \['x'\]"):
        validate_closed_loop(sat_fmu, SAT, val, tmp_path / "other.onnx", lqr, tmp_path / "v")
    assert not (tmp_path / "v").exists()
