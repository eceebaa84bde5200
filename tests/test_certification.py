"""The certify stage's FMU side (cosim/certification.py): the certified controller in the compiled
closed loop against the Python loop that evaluates the same arrays with numpy."""

import numpy as np
import pytest

from cosim.certification import LoopController, loop_controller_c, simulate_from_boundary
from cosim.closed_loop import run_closed_loop
from cosim.plants import resolve_fmu
from cosim.pwa import ClosedLoop, PwaNetwork
from cosim.scenario import Limiter, PlantConfig

HD = PlantConfig(fmu="HydraulicDrive", inputs=("u",), states=("gamma", "p", "omega", "phi"),
                 outputs=("phi",), input_min=(-10.0,), input_max=(10.0,), ts=0.01,
                 limiters=(Limiter("cradle", "gamma", -0.3, 0.3, "gamma_limited"),
                           Limiter("relief", "p", -20.0, 20.0, "p_limited")))
K_HD = np.array([55.74, 0.4566, 0.8879, 6.524])  # docs/plants.md, the Bryson LQR
X0 = np.array([[0.0, 0.0, 50.0, 1.0], [0.1, 5.0, -20.0, -1.2], [-0.3, -20.0, 60.0, 1.5],
               [0.0, 0.0, 0.0, 0.0]])


def _loop(output: str, slope: float = 0.01) -> ClosedLoop:
    """A 4-8-1 controller whose first two units carry +-K/10 (so the loop is the LQR's, bounded,
    and stable) and six random ones with small output weights; the imitator is not used here."""
    rng = np.random.default_rng(3)
    W0 = np.vstack([K_HD / 10, -K_HD / 10, 0.1 * rng.normal(size=(6, 4))])
    b0 = np.concatenate([[0.0, 0.0], 0.1 * rng.normal(size=6)])
    scale = 1.0 / (1.0 + slope)
    W1 = np.concatenate([[-scale, scale], 0.01 * rng.normal(size=6)])[None, :]
    # tanh: u = 10 tanh(s); clip: u = clip(s, -10, 10), the same slope at the origin
    W1 = W1 * (10.0 if output == "clip" else 1.0)
    ctl = PwaNetwork((W0, W1), (b0, np.zeros(1)), slope)
    ctl = ctl.shifted(ctl.forward(np.zeros(4))[0])
    imitator = PwaNetwork((np.hstack([np.eye(4), np.zeros((4, 1))]),), (np.zeros(4),))
    return ClosedLoop(ctl, imitator, np.array([-10.0]), np.array([10.0]), output=output)


def test_generated_c_is_the_controller_arithmetic():
    loop = _loop("tanh")
    source = loop_controller_c(loop)
    # every weight printed so that it reads back to the same double
    assert repr(float(loop.controller.weights[0][2, 1])) in source
    assert "tanh(" in source and "clip" not in source


@pytest.mark.parametrize("output", ["tanh", "clip"])
def test_compiled_loop_equals_the_numpy_controller_loop(output):
    fmu = resolve_fmu("HydraulicDrive", 2)
    loop = _loop(output)
    native = run_closed_loop(fmu, HD, LoopController(loop), X0, 2.0, engine="native")
    python = run_closed_loop(fmu, HD, loop.control, X0, 2.0, engine="python")
    # the same FMU calls; the controller's sums may round in another order (C loop against BLAS),
    # so the states agree to rounding, held to 1e-9 over 2 s through both limiters
    np.testing.assert_allclose(native.x, python.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(native.u, python.u, rtol=1e-9, atol=1e-9)
    assert np.abs(native.u).max() > 9.0  # the runs reach the actuator bound


def test_boundary_runs_count_converging_and_decreasing_runs():
    fmu = resolve_fmu("HydraulicDrive", 2)
    loop = _loop("tanh")
    P = np.diag(1.0 / np.array([0.3, 20.0, 60.0, 1.5]) ** 2)
    res = simulate_from_boundary(fmu, HD, loop, P, 0.01, n=16, duration=4.0, seed=0)
    V = res["V"]
    np.testing.assert_allclose(V[:, 0], 0.01, rtol=1e-9)  # started on the boundary V = c
    converged = V[:, -1] <= 1e-6 * 0.01
    assert res["n"] == 16 and res["non_converging"] == int((~converged).sum())
    above = V[:, :-1] > 1e-8 * 0.01
    assert res["v_increase_runs"] == int(np.any(above & (V[:, 1:] >= V[:, :-1]), axis=1).sum())
