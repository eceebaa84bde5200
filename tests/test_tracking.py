"""Tracking: equilibria, reference signals, per-step metrics (cosim/tracking.py), the tracking
controller and its training (training/tracking.py), and the chain on the SaturationLink.

References come from outside the code under test: the equilibria of the linear models solved by
hand (plants.md), the metrics of an analytic first-order step response, the SaturationLink's exact
steady input r / k, torch itself for the exports.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cosim.scenario import ReferenceConfig, load_scenario

ROOT = Path(__file__).resolve().parents[1]

# plants.md: HydraulicDrive linear model with the default parameters
A_HD = np.array([[-20.0, 0, 0, 0], [5832.75, -3.5, -11.14, 0], [0, 6.366, -0.1, 0], [0, 0, 1.0, 0]])
B_HD = np.array([[1.2], [0.0], [0.0], [0.0]])


def test_equilibrium_of_the_hydraulic_drive_and_the_saturation_link():
    from cosim.tracking import tracking_equilibrium

    x_gain, u_gain = tracking_equilibrium(A_HD, B_HD, [3])
    np.testing.assert_array_equal(x_gain, [[0.0], [0.0], [0.0], [1.0]])
    np.testing.assert_array_equal(u_gain, [[0.0]])
    # SaturationLink T x' = k u - x, k = 2, T = 0.1 s: x = r needs u = r / k
    x_gain, u_gain = tracking_equilibrium([[-10.0]], [[20.0]], [0])
    np.testing.assert_allclose(u_gain, [[0.5]], rtol=1e-14)


def test_tracking_lqr_is_zero_at_each_equilibrium_and_clipped():
    from cosim.tracking import TrackingLinearController

    lqr = TrackingLinearController([[55.74, 0.4566, 0.8879, 6.524]], [[0], [0], [0], [1]], [[0]],
                                   [-10.0], [10.0])
    r = np.array([[-3.0], [0.5], [6.0]])
    x = np.hstack([np.zeros((3, 3)), r])
    np.testing.assert_array_equal(lqr(x, r), np.zeros((3, 1)))
    # from rest at 0 towards r = 1: -K (x - x_r) = 6.524 V; r = 6 saturates at 10 V
    np.testing.assert_allclose(lqr(np.zeros((2, 4)), np.array([[1.0], [6.0]]))[:, 0],
                               [6.524, 10.0], rtol=1e-12)


def test_reference_profile_of_steps_and_a_sine():
    from cosim.tracking import make_reference

    cfg = ReferenceConfig(times=(0.0, 2.0, 4.0), values=(1.0, -2.0, 4.0), sine_amplitude=2.0,
                          sine_frequency=0.2, sine_start=6.0)
    sig = make_reference(cfg, 0.01, 11.0)
    assert sig.r.shape == (1101, 1)
    assert [s["size"] for s in sig.steps] == [1.0, -3.0, 6.0]
    assert [(s["k"], s["end"]) for s in sig.steps] == [(0, 200), (200, 400), (400, 600)]
    assert sig.sine == (600, 1101)
    t = sig.t[600:]
    np.testing.assert_allclose(sig.r[600:, 0], 4.0 + 2.0 * np.sin(2 * np.pi * 0.2 * (t - 6.0)),
                               atol=1e-12)


def test_reference_from_csv_holds_rows_and_finds_steps(tmp_path):
    from cosim.tracking import make_reference

    path = tmp_path / "r.csv"
    path.write_text("t,phi\n0,0\n1.0,2.5\n1.5,-1\n")
    sig = make_reference(ReferenceConfig(csv=str(path)), 0.01, 3.0)
    assert sig.r[99, 0] == 0.0 and sig.r[100, 0] == 2.5 and sig.r[150, 0] == -1.0
    assert [(s["k"], s["end"], s["size"]) for s in sig.steps] == [(100, 150, 2.5), (150, 301, -3.5)]


def test_random_step_sequences_stay_in_range_and_are_seeded():
    from cosim.tracking import draw_step_sequences

    cfg = ReferenceConfig(n_sequences=50, sequence_steps=3, step_interval=1.0, step_min=0.5,
                          step_max=6.0)
    seqs = draw_step_sequences(cfg, -6.0, 6.0, 0.01, 50, seed=3)
    sizes = np.array([s["size"] for q in seqs for s in q.steps])
    assert len(sizes) == 150 and np.all(np.abs(sizes) >= 0.5 - 1e-12)
    assert np.all(np.abs(sizes) <= 6.0 + 1e-12)
    assert all(np.all(np.abs(q.r) <= 6.0) for q in seqs)
    again = draw_step_sequences(cfg, -6.0, 6.0, 0.01, 50, seed=3)
    assert all(np.array_equal(a.r, b.r) for a, b in zip(seqs, again))


def test_step_metrics_of_a_first_order_response():
    from cosim.tracking import ReferenceSignal, step_metrics

    ts, tau, size = 0.001, 0.1, -3.0
    t = np.arange(2001) * ts
    r = np.full((2001, 1), 1.0 + size)
    y = 1.0 + size * (1 - np.exp(-t / tau))
    sig = ReferenceSignal(t, r, [{"k": 0, "end": 2001, "size": size, "level": 1.0 + size}])
    active = np.zeros((2001, 1), dtype=bool)
    active[:50] = True
    (m,) = step_metrics(t, y, active, sig, bands=(0.02, 0.05), limiter_names=("cradle",))
    # analytic: |e| = |s| exp(-t / tau) leaves the band b |s| at tau ln(1 / b)
    assert m["settling_time"]["2%"] == pytest.approx(tau * math.log(50), abs=ts)
    assert m["settling_time"]["5%"] == pytest.approx(tau * math.log(20), abs=ts)
    assert m["rise_time"] == pytest.approx(tau * math.log(9), abs=ts)
    assert m["overshoot"] == 0.0
    assert m["iae"] == pytest.approx(abs(size) * tau * (1 - math.exp(-20)), rel=1e-4)
    assert m["steady_state_error"] == pytest.approx(np.mean(np.exp(-t[-200:] / tau)), rel=1e-9)
    assert m["limiter_time"]["cradle"] == pytest.approx(0.05, abs=1e-12)


def test_tracking_controller_is_u_r_at_equilibrium_and_bounded():
    import torch

    from cosim.training.tracking import TrackingController

    torch.manual_seed(0)
    c = TrackingController(1, 1, x_gain=[[1.0]], u_gain=[[0.5]], u_min=[-1.0], u_max=[1.0],
                           state_scale=[1.0], reference_scale=[0.8], hidden=(8,))
    r = torch.linspace(-0.8, 0.8, 9, dtype=torch.float64)[:, None]
    torch.testing.assert_close(c(r.clone(), r), 0.5 * r, rtol=0, atol=1e-15)
    big = c(1e4 * torch.randn(300, 1, dtype=torch.float64), r.repeat(34, 1)[:300])
    assert big.min() >= -1.0 and big.max() <= 1.0


def test_imitator_equilibrium_of_the_saturation_stand_in():
    import torch

    from cosim.training.tracking import imitator_equilibria

    a = math.exp(-0.01 / 0.1)

    def stand_in(x, u):  # the SaturationLink's exact ZOH step below its limit, k = 2
        return a * x + (1 - a) * 2.0 * u

    eq = imitator_equilibria(stand_in, 1, 1, 0, [-0.6, 0.0, 0.9])
    np.testing.assert_allclose(np.array(eq["u"])[:, 0], [-0.3, 0.0, 0.45], rtol=0, atol=1e-12)
    assert max(eq["residual"]) < 1e-12
    del torch


def test_reference_profiles_cover_kinds_and_stay_in_range():
    import torch

    from cosim.training.tracking import draw_reference_profiles

    g = torch.Generator().manual_seed(0)
    prof, r0 = draw_reference_profiles(400, 250, 0.01, -6.0, 6.0, step_min=0.5, step_max=6.0,
                                       generator=g)
    assert prof.shape == (400, 251, 1)
    assert prof.abs().max() <= 6.0 + 1e-12
    jumps = (prof[:, 1:, 0] - prof[:, :-1, 0]).abs() > 1e-9
    n_jumps = jumps.sum(1)
    assert (n_jumps == 0).any()          # a step at t = 0 only (k = 0 is the start level)
    assert (n_jumps == 1).any()          # a second step
    assert (n_jumps > 20).any()          # ramps and sines move every sample
    first = prof[:, 0, 0] - r0[:, 0]
    steps = first[n_jumps <= 1].abs()
    assert steps.max() <= 6.0 + 1e-12


@pytest.fixture(scope="module")
def saturation_tracking(tmp_path_factory):
    """The chain on the SaturationLink in tracking mode (fast: well under a minute)."""
    from cosim.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("tracking")
    s = load_scenario(ROOT / "scenarios" / "saturation_link.toml")
    s = dataclasses.replace(
        s, output=str(out),
        controller=dataclasses.replace(s.controller, mode="tracking", reference_min=-0.8,
                                       reference_max=0.8, initial_min=(-0.2,),
                                       initial_max=(0.2,), n_train=32, batch_size=32,
                                       epochs=20),
        validation=dataclasses.replace(
            s.validation, initial_state=(0.0,), duration=3.0,
            reference=ReferenceConfig(times=(0.0, 1.0, 2.0), values=(0.5, -0.3, 0.6),
                                      n_sequences=8, sequence_steps=2, step_interval=1.0,
                                      step_min=0.2, step_max=0.8)))
    result = run_pipeline(s, progress=False)
    return s, result, out / s.name


def test_tracking_runs_through_the_pipeline(saturation_tracking):
    import json

    s, result, run_dir = saturation_tracking
    from cosim.pipeline import STAGE_NAMES

    assert [st.status for st in result.stages.values()] == ["ran"] * len(STAGE_NAMES)
    summary = result.summary("validate")
    assert summary["mode"] == "tracking"
    val = json.loads((run_dir / "validate" / "validation.json").read_text())
    assert [st["size"] for st in val["profile"]["network"]] == pytest.approx([0.5, -0.8, 0.9])
    assert val["sequences"]["n"] == 8 and len(val["sequences"]["network"]) == 16
    assert summary["sequences_summary"]["2%"]["unsettled_network"] == 0
    lqr = json.loads((run_dir / "controller" / "lqr.json").read_text())
    # the linearized FMU's steady input is the analytic r / k, k = 2
    assert lqr["u_gain"][0][0] == pytest.approx(0.5, rel=1e-6)
    eq = result.summary("controller")["equilibria"]
    np.testing.assert_allclose(np.array(eq["u"])[:, 0], 0.5 * np.array(eq["reference"]),
                               rtol=0, atol=0.02)  # the imitator's fixed point: its fit error
    html = (run_dir / "report" / "report.html").read_text()
    assert "Tracking on the FMU" in html and "random step sequences" in html


def test_constant_reference_is_held_on_the_fmu(saturation_tracking):
    """Held from rest at r = 0.5 on the FMU: the steady-state error bound 1e-4 (0.02 % of the
    step) covers the float32 graph and the linearized steady input (exact to ~1e-9 here)."""
    from cosim.closed_loop import OnnxController
    from cosim.tracking import run_reference_loop

    s, _, run_dir = saturation_tracking
    net = OnnxController(run_dir / "export" / "controller.onnx")
    refs = np.full((3, 301, 1), 0.0)
    refs[:, :, 0] = np.array([0.5, -0.7, 0.2])[:, None]
    res = run_reference_loop(_plant_fmu(s), s.plant, net, np.zeros((3, 1)), refs)
    err = np.abs(res.y[:, -50:, 0] - refs[:, -50:, 0]).max(axis=1)
    assert np.all(err <= 1e-4 * np.ones(3)), err


def _plant_fmu(s):
    from cosim.plants import resolve_fmu

    return resolve_fmu(s.plant.fmu, fmi_version=s.plant.fmi_version)


def test_onnx_and_controller_fmu_give_torch_u_for_state_reference_pairs(saturation_tracking):
    import torch

    from cosim.closed_loop import OnnxController
    from cosim.contract import read_network_metadata
    from cosim.fmu import CoSimSession
    from cosim.training.tracking import load_tracking_controller

    s, _, run_dir = saturation_tracking
    model = load_tracking_controller(run_dir / "controller" / "controller.pt")
    rng = np.random.default_rng(5)
    x = rng.uniform(-1.0, 1.0, (200, 1))
    r = rng.uniform(-0.8, 0.8, (200, 1))
    with torch.no_grad():
        want = model(torch.as_tensor(x), torch.as_tensor(r)).numpy()
    contract = read_network_metadata(run_dir / "export" / "controller.onnx", kind="controller")
    assert (contract.mode, contract.inputs) == ("tracking", ("state", "reference"))
    assert contract.variables["reference"] == ("x",)
    onnx_u = OnnxController(run_dir / "export" / "controller.onnx")(x, r)
    # float32 graph: inputs and weights rounded to 1.2e-7 relative, |u| <= 1
    np.testing.assert_allclose(onnx_u, want, rtol=0, atol=2e-6)
    fmu = run_dir / "export" / "NeuralController.fmu"
    got = np.empty_like(want)
    with CoSimSession(fmu, ["x", "x_ref"], ["u"], s.plant.ts) as session:
        session.reset()
        for i in range(len(x)):
            got[i] = session.step(np.array([x[i, 0], r[i, 0]]))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)


def test_two_fmu_cosimulation_follows_a_reference_signal(saturation_tracking):
    """The plant FMU and the controller FMU driven by r(t) give the onnxruntime loop's run."""
    from cosim.closed_loop import OnnxController
    from cosim.cosimulation import cosimulate
    from cosim.tracking import make_reference, run_reference_loop

    s, _, run_dir = saturation_tracking
    sig = make_reference(s.validation.reference, s.plant.ts, s.validation.duration)
    fmu = run_dir / "export" / "NeuralController.fmu"
    co = cosimulate(_plant_fmu(s), fmu, x0={"x": 0.0}, duration=s.validation.duration,
                    external={"x_ref": sig.r[:, 0]}, record=["x"])
    ref = run_reference_loop(_plant_fmu(s), s.plant,
                            OnnxController(run_dir / "export" / "controller.onnx"),
                            np.zeros((1, 1)), sig.r[None])
    # the FMU runs the network in double, onnxruntime in float32: 1e-5 of the range of x
    np.testing.assert_allclose(co["x"], ref.y[0, :, 0], rtol=0, atol=1e-5)


def test_tracking_lqr_steps_on_the_fmu_match_plants_md():
    """plants.md: steps from rest, u = clip(-K (x - [0, 0, 0, r])), 2 % settling 0.55 / 0.58 /
    0.63 s for r = 1 / 3 / 6 (on the 0.01 s grid: within one sample)."""
    from cosim.plants import resolve_fmu
    from cosim.tracking import ReferenceSignal, TrackingLinearController, run_reference_loop, step_metrics

    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive_tracking.toml")
    lqr = TrackingLinearController([[55.74, 0.4566, 0.8879, 6.524]], [[0], [0], [0], [1]], [[0]],
                                   [-10.0], [10.0])
    refs = np.zeros((3, 201, 1))
    refs[:, :, 0] = np.array([1.0, 3.0, 6.0])[:, None]
    res = run_reference_loop(resolve_fmu("HydraulicDrive", fmi_version=2), s.plant, lqr,
                            np.zeros((3, 4)), refs)
    got = []
    for i in range(3):
        sig = ReferenceSignal(res.t, refs[i], [{"k": 0, "end": 201, "size": refs[i, 0, 0],
                                                "level": refs[i, 0, 0]}])
        got.append(step_metrics(res.t, res.y[i, :, 0], res.active[i], sig)[0]["settling_time"]["2%"])
    np.testing.assert_allclose(got, [0.55, 0.58, 0.63], rtol=0, atol=0.0101)
