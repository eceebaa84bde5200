"""The compiled closed loop (cosim/native_loop.py) against the reference it replaces: the Python
lockstep loop with onnxruntime (or the numpy LQR) on the same FMU, FMI 2.0 and 3.0, with per-run
parameters, a tracking reference, an FMU failure in one run, and the build cache."""

import numpy as np
import pytest
import torch

from cosim.closed_loop import (LinearController, OnnxController, close_sessions, native_controller,
                               run_closed_loop)
from cosim.native_loop import NativePlant
from cosim.pipeline import CONTROLLER_ONNX
from cosim.plants import resolve_fmu
from cosim.scenario import Limiter, PlantConfig

torch.set_num_threads(1)

HD = PlantConfig(fmu="HydraulicDrive", inputs=("u",), states=("gamma", "p", "omega", "phi"),
                 outputs=("phi",), input_min=(-10.0,), input_max=(10.0,), ts=0.01,
                 limiters=(Limiter("cradle", "gamma", -0.3, 0.3, "gamma_limited"),
                           Limiter("relief", "p", -20.0, 20.0, "p_limited")))
SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, ""),))  # activity from the bound
K_HD = np.array([[55.74, 0.4566, 0.8879, 6.524]])
X0 = np.array([[0.0, 0.0, 50.0, 1.0], [0.1, 5.0, -20.0, -1.2], [-0.3, -20.0, 60.0, 1.5],
               [0.0, 0.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def controller_onnx(tmp_path_factory):
    """A controller of the main scenario's shape (4-24-8-1 leaky ReLU, bound and origin shift
    inside) warm-started on the LQR as the pipeline does (so the loop is stable and rounding is not
    amplified), exported as the pipeline exports it."""
    from cosim.export.network import export_controller
    from cosim.training.controller import Controller, fit_linear_gain

    torch.manual_seed(0)
    c = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 60.0, 1.5])
    fit_linear_gain(c, K_HD, [-0.3, -20.0, -60.0, -1.5], [0.3, 20.0, 60.0, 1.5], steps=300,
                    generator=torch.Generator().manual_seed(0))
    c.info = {"states": ["gamma", "p", "omega", "phi"], "inputs": ["u"], "ts": 0.01}
    return export_controller(c, tmp_path_factory.mktemp("onnx") / "controller.onnx",
                             **CONTROLLER_ONNX)


def _assert_same(a, b):
    # The two loops make the same FMU calls with the same values; the controllers are the same
    # graph in double (onnxruntime's kernels and the generated C may sum in another order), so
    # the states agree to rounding, held to 1e-9 over a 3 s loop through both limiters.
    np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(a.active, b.active)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_native_loop_equals_onnxruntime_loop(controller_onnx, fmi_version):
    fmu = resolve_fmu("HydraulicDrive", fmi_version)
    ctl = OnnxController(controller_onnx)
    ref = run_closed_loop(fmu, HD, ctl, X0, 3.0, engine="python")
    got = run_closed_loop(fmu, HD, ctl, X0, 3.0, engine="native")
    assert got.active.any(axis=(0, 1)).all()  # both limiters were reached
    _assert_same(ref, got)
    lqr = LinearController(K_HD, [-10.0], [10.0])
    _assert_same(run_closed_loop(fmu, HD, lqr, X0, 3.0, engine="python"),
                 run_closed_loop(fmu, HD, lqr, X0, 3.0, engine="native"))
    close_sessions()


def test_native_loop_with_parameter_variations(controller_onnx):
    fmu = resolve_fmu("HydraulicDrive")
    rng = np.random.default_rng(0)
    values = np.array([1.0, 1.0]) * (1.0 + 0.2 * (2.0 * rng.random((len(X0), 2)) - 1.0))
    # +-20 % on the drive's inertia and damping (nominal J = 1, b = 0.1), leakage doubled for all
    kw = dict(variations=(("J", "b"), values * [1.0, 0.1]), parameters={"L": 4e-12})
    ctl = OnnxController(controller_onnx)
    ref = run_closed_loop(fmu, HD, ctl, X0, 2.0, engine="python", **kw)
    got = run_closed_loop(fmu, HD, ctl, X0, 2.0, engine="native", **kw)
    _assert_same(ref, got)
    nominal = run_closed_loop(fmu, HD, ctl, X0, 2.0, engine="native")
    assert np.abs(nominal.x - got.x).max() > 1e-3  # the parameters did reach the FMU
    close_sessions()


def test_native_loop_tracking_reference(tmp_path):
    """A tracking graph takes [state, reference]; the bound-based activity rule (no activity
    output) gives the same flags as the reference loop."""
    from cosim.export.network import export_controller
    from cosim.training.controller import Controller

    torch.manual_seed(1)
    c = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], n_ref=1,
                   reference_scale=[1.0], hidden=(8,))
    c.info = {"states": ["x"], "inputs": ["u"], "outputs": ["x"], "ts": 0.01}
    path = export_controller(c, tmp_path / "tracking.onnx", **CONTROLLER_ONNX)
    fmu = resolve_fmu("SaturationLink")
    ctl = OnnxController(path)
    x0 = [[0.5], [-0.2], [0.9]]
    r = [[0.3], [-0.7], [0.8]]
    ref = run_closed_loop(fmu, SAT, ctl, x0, 1.0, reference=r, engine="python")
    got = run_closed_loop(fmu, SAT, ctl, x0, 1.0, reference=r, engine="native")
    _assert_same(ref, got)
    close_sessions()


def test_fmu_failure_fails_only_its_run():
    # the SaturationLink refuses T <= 0 at initialization
    fmu = resolve_fmu("SaturationLink")
    ctl = LinearController([[1.0]], [-1.0], [1.0])
    x0 = np.full((4, 1), 0.5)
    kw = dict(variations=(("T",), np.array([[0.1], [-0.05], [0.2], [0.0]])), on_error="record")
    ref = run_closed_loop(fmu, SAT, ctl, x0, 0.3, engine="python", **kw)
    got = run_closed_loop(fmu, SAT, ctl, x0, 0.3, engine="native", **kw)
    assert set(got.errors) == set(ref.errors) == {1, 3}
    assert "reset" in got.errors[1] and "T" in got.errors[1]
    assert np.isnan(got.x[1]).all() and np.isfinite(got.x[[0, 2]]).all()
    np.testing.assert_array_equal(got.x[[0, 2]], ref.x[[0, 2]])
    with pytest.raises(Exception, match="reset"):
        run_closed_loop(fmu, SAT, ctl, x0, 0.3, engine="native", variations=kw["variations"])
    close_sessions()


def test_native_builds_are_cached(controller_onnx):
    from cosim.native_loop import _compile_cached, load_loop_library

    load_loop_library()
    source = "double cosim_cache_probe(void) { return 1.0; }\n"
    first = _compile_cached(source, "probe")
    stamp = first.stat().st_mtime_ns
    assert _compile_cached(source, "probe") == first and first.stat().st_mtime_ns == stamp
    assert _compile_cached(source + "\n", "probe") != first  # another source, another build
    a = native_controller(OnnxController(controller_onnx))
    b = native_controller(OnnxController(controller_onnx))
    assert a.function == b.function  # the same generated C: one library, loaded once


def test_python_callable_has_no_native_form():
    assert native_controller(lambda x: -x) is None
    with pytest.raises(Exception, match="no C form"):
        run_closed_loop(resolve_fmu("SaturationLink"), SAT, lambda x: -x, [[0.5]], 0.1,
                        engine="native")


def test_native_plant_checks_its_inputs():
    with NativePlant(resolve_fmu("SaturationLink"), ["u"], ["x"], ["x"]) as plant:
        lqr = native_controller(LinearController([[1.0]], [-1.0], [1.0]))
        with pytest.raises(ValueError, match="start rows"):
            plant.run(lqr, np.zeros((2, 3)), 10, 0.01, [0], [-1.0], [1.0])
        run = plant.run(lqr, np.array([[0.5]]), 10, 0.01, [0], [-1.0], [1.0])
        assert run.raw.shape == (1, 11, 1) and run.u.shape == (1, 10, 1) and not run.errors
