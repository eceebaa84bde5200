"""Tracking with output feedback (training/output_tracking.py, the tracking parts of
cosim/output_feedback.py and cosim/output_stages.py, the contract's output_tracking mode, the
controller FMU's delay line with a reference): the window's equilibrium, the refusals of a wrong
window or reference, the FMU against the onnxruntime loop, the coordinates' fold, the chain on
the SaturationLink with only the output measured."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from cosim.closed_loop import OnnxController, run_closed_loop  # noqa: E402
from cosim.contract import history_columns, network_metadata  # noqa: E402
from cosim.errors import ExportError, ScenarioError  # noqa: E402
from cosim.output_feedback import (TrackingObserverLQR, window_equilibrium,  # noqa: E402
                                   window_observer)
from cosim.plants import resolve_fmu  # noqa: E402
from cosim.scenario import Limiter, PlantConfig, ReferenceConfig, load_scenario  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
# a linear model measured in its first state whose equilibrium needs an input: x1' = x2,
# x2' = -x1 - x2 + u (x_r = (r, 0), u_r = r)
A = np.array([[0.0, 1.0], [-1.0, -1.0]])
B = np.array([[0.0], [1.0]])
C = np.array([[1.0, 0.0]])


def test_the_window_at_rest_at_the_reference_is_w_r_and_the_observer_reads_x_r():
    from scipy.linalg import expm

    from cosim.tracking import tracking_equilibrium

    x_gain, u_gain = tracking_equilibrium(A, B, [0])
    w_gain = window_equilibrium(x_gain, u_gain, C, 3)
    # y = r in each of the 3 output samples, u = u_r = r in each of the 3 input samples
    np.testing.assert_array_equal(w_gain[:, 0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    ad = expm(A * 0.1)
    bd = np.linalg.solve(A, (ad - np.eye(2)) @ B)
    # rtol 1e-9: the window's least squares on a well-conditioned 2-state model
    np.testing.assert_allclose(window_observer(ad, bd, C, 3) @ (w_gain * 0.7),
                               x_gain * 0.7, rtol=1e-9, atol=1e-12)
    # the baseline at that window and reference is at rest: u = u_r
    lqr = TrackingObserverLQR([[1.0, 0.5]], ad, bd, C, ["x"], 3, [-5.0], [5.0], x_gain=x_gain,
                              u_gain=u_gain)
    assert lqr.inputs.tensors == ("history", "reference") and lqr.inputs.preroll == 2
    np.testing.assert_allclose(lqr((w_gain * 0.7).T, [[0.7]]), [[0.7]], rtol=0, atol=1e-12)


def _tracking_window_controller(order: int, tmp_path: Path, seed: int = 0, u_gain=0.5):
    from cosim.export.network import export_controller
    from cosim.training.tracking import TrackingController

    torch.manual_seed(seed)
    cols = history_columns(["x"], ["u"], order)
    w_gain = window_equilibrium([[1.0]], [[u_gain]], [[1.0]], order)
    ctl = TrackingController(len(cols), 1, x_gain=w_gain, u_gain=[[u_gain]], u_min=[-1.0],
                             u_max=[1.0], state_scale=[1.0] * len(cols), reference_scale=[1.0],
                             hidden=(8,))
    ctl.info = {"mode": "output_tracking", "history": list(cols), "states": [], "inputs": ["u"],
                "outputs": ["x"], "order": order, "ts": 0.01}
    box = (-np.ones(len(cols)), np.ones(len(cols)))
    path = export_controller(ctl, tmp_path / "controller.onnx", dtype="float64", tolerance=1e-7,
                             input_ranges=[box, (-np.ones(1), np.ones(1))])
    return ctl, w_gain, path


def test_the_network_holds_u_r_at_each_equilibrium_window(tmp_path):
    ctl, w_gain, path = _tracking_window_controller(2, tmp_path)
    net = OnnxController(path)
    assert net.contract.mode == "output_tracking" and net.contract.inputs == ("history",
                                                                             "reference")
    assert net.contract.variables["reference"] == ("x",)
    r = np.array([[-0.8], [0.1], [0.6]])
    # u = u_r = 0.5 r exactly at w = W r (float64 graph: 1e-12)
    np.testing.assert_allclose(net(r @ w_gain.T, r), 0.5 * r, rtol=0, atol=1e-12)


def _props(history, reference=("x",), order=2):
    return network_metadata("controller", "output_tracking",
                            variables={"history": history, "reference": list(reference),
                                       "u": ["u"]},
                            units={}, ts=0.01, structure={"layers": [len(history) + 1, 4, 1],
                                                          "order": order, "outputs": ["x"]})


def test_a_wrong_history_or_reference_width_is_a_clear_error(tmp_path):
    good = list(history_columns(["x"], ["u"], 2))
    assert _props(good)["cosim.mode"] == "output_tracking"
    with pytest.raises(ExportError, match="has 4 columns"):
        _props(good[:3])
    with pytest.raises(ExportError, match=r"column 0 is 'x\[k-1\]'"):
        _props([good[1], good[0], *good[2:]])
    with pytest.raises(ExportError, match="reference columns are its measured outputs"):
        _props(good, reference=("x", "y"))
    _, _, path = _tracking_window_controller(2, tmp_path)
    net = OnnxController(path)
    with pytest.raises(ExportError, match="input 'history' has 4 columns, got 6"):
        net(np.zeros((1, 6)), np.zeros((1, 1)))
    with pytest.raises(ExportError, match="input 'reference' has 1 columns, got 2"):
        net(np.zeros((1, 4)), np.zeros((1, 2)))
    with pytest.raises(ExportError, match="needs a reference"):
        net(np.zeros((1, 4)))


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_controller_fmu_delay_line_with_reference_equals_the_onnxruntime_loop(tmp_path,
                                                                              fmi_version):
    """The controller FMU (FMI 2 and 3) fed the measured x and x_ref (its delay line inside) in
    the two-FMU co-simulation against run_closed_loop with onnxruntime on the same SaturationLink
    FMU, along a reference with steps."""
    from cosim.cosimulation import cosimulate
    from cosim.export.controller_fmu import export_controller_fmu, read_controller_fmu_info

    _, _, onnx_path = _tracking_window_controller(3, tmp_path)
    fmu = export_controller_fmu(onnx_path, tmp_path / "c.fmu", n_check=500,
                                fmi_version=fmi_version)
    info = read_controller_fmu_info(fmu)
    assert [v["name"] for v in info["inputs"]] == ["x", "x_ref"]
    assert info["fmi_version"] == fmi_version
    assert info["mode"] == "output_tracking" and info["parity"]["sequence"]
    assert info["parity"]["max_error"] <= 1e-12
    r = np.where(np.arange(201) < 80, 0.4, -0.3)
    plant = resolve_fmu("SaturationLink")
    ref = run_closed_loop(plant, SAT, OnnxController(onnx_path), [[0.2]], 2.0,
                          reference=r[None, :, None])
    got = cosimulate(plant, fmu, x0={"x": 0.2}, duration=2.0, external={"x_ref": r})
    # float64 graph and double C: the two differ by summation order only
    np.testing.assert_allclose(got["x"], ref.x[0, :, 0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["u"], ref.u[0, :, 0], rtol=0, atol=1e-5)
    assert np.all(ref.u[0, :2, 0] == 0.0) and np.any(ref.u[0, 2:, 0] != 0.0)  # the pre-roll


def test_a_tracking_controller_trained_in_coordinates_folds_into_one_on_the_window():
    from cosim.training.output_tracking import fold_tracking_coordinates
    from cosim.training.tracking import TrackingController

    rng = np.random.default_rng(3)
    t = np.eye(6) + np.triu(rng.normal(scale=30.0, size=(6, 6)), 1)
    w_gain = window_equilibrium([[1.0]], [[0.5]], [[1.0]], 3)
    on_z = TrackingController(6, 1, x_gain=t @ w_gain, u_gain=[[0.5]], u_min=[-2.0], u_max=[3.0],
                              state_scale=rng.uniform(0.5, 4, 6), reference_scale=[2.0],
                              hidden=(7, 3))
    on_w = fold_tracking_coordinates(on_z, t, rng.uniform(0.1, 2, 6))
    w = torch.as_tensor(rng.normal(size=(50, 6)))
    r = torch.as_tensor(rng.uniform(-2, 2, size=(50, 1)))
    with torch.no_grad():
        # the same function: only the first layer's deviation columns are composed with T
        # (1e-9 of u: T's entries reach 1e2, the equilibrium map goes through T^-1)
        torch.testing.assert_close(on_w(w, r), on_z(w @ torch.as_tensor(t).T, r), rtol=0,
                                   atol=1e-9)
    np.testing.assert_allclose(on_w.x_gain.numpy(), w_gain, rtol=0, atol=1e-9)


def test_output_tracking_scenario_measures_phi_only_and_tracks():
    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive_output_tracking.toml")
    assert s.plant.states == () and s.plant.outputs == ("phi",)
    assert s.controller.mode == "tracking" and s.imitator.mode == "delay"


def test_output_tracking_refuses_the_reconstruction_start(tmp_path):
    text = (ROOT / "scenarios" / "hydraulic_drive_output_tracking.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace('start = "warm_start"', 'start = "reconstruction"'))
    with pytest.raises(ScenarioError, match="controller.start"):
        load_scenario(path)


def test_output_tracking_chain_on_the_saturation_link(tmp_path):
    """Record (x only), delay-mode imitator, start windows from FMU pre-rolls, a tracking
    controller on the window through the imitator from the observer LQR's warm start, its ONNX
    (history and reference), the tracking validation on the FMU against the observer LQR in
    tracking form from the same start and pre-roll: both follow every step of the profile."""
    from cosim.baseline import design_baseline
    from cosim.export.network import export_controller
    from cosim.fmu import read_model
    from cosim.output_feedback import (ObserverLQR, draw_windows, start_plant, trace_windows,
                                       window_gain)
    from cosim.recording import make_pairs, record_excitation
    from cosim.tracking import tracking_equilibrium, validate_tracking
    from cosim.training.imitator import train_imitator
    from cosim.training.output_tracking import train_output_tracking_controller

    s = load_scenario(ROOT / "scenarios" / "saturation_link.toml")
    plant = dataclasses.replace(s.plant, fmu=str(resolve_fmu(s.plant.fmu)), states=())
    order = 1
    exc = dataclasses.replace(s.excitation, runs_per_category=3, workers=1)
    rec = record_excitation(plant, exc, tmp_path / "rec.npz", seed=0, progress=False)
    pairs = make_pairs(rec, mode="delay", n_delay=order, seed=0)
    icfg = dataclasses.replace(s.imitator, mode="delay", epochs=60, search=False, hidden=(16,))
    imitator = train_imitator(pairs, icfg, n_sat=1, n_lin=1, out_dir=tmp_path / "imi",
                              progress=False).model
    full = start_plant(plant, read_model(plant.fmu))
    lqr = design_baseline(full, s.baseline, s.validation, fmu_path=plant.fmu)
    c = np.eye(1)
    x_gain, u_gain = tracking_equilibrium(lqr.a, lqr.b, [0])
    w_gain = window_equilibrium(x_gain, u_gain, c, order)
    rng = np.random.default_rng(0)
    windows = draw_windows(plant.fmu, full, rng.uniform(-0.2, 0.2, (48, 1)), plant.outputs, order)
    deadbeat = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, plant.outputs, order, plant.input_min,
                           plant.input_max, observer="deadbeat")
    traced = trace_windows(plant.fmu, full, deadbeat, rng.uniform(-0.2, 0.2, (8, 1)), 0.5)
    cfg = dataclasses.replace(s.controller, mode="tracking", reference_min=-0.8,
                              reference_max=0.8, n_train=32, n_holdout=16, epochs=3,
                              batch_size=16, local_radius=0.0, start="warm_start")
    ref = ReferenceConfig(times=(0.0, 1.0), values=(0.5, -0.3), n_sequences=3,
                          sequence_steps=2, step_interval=1.0, step_min=0.2, step_max=0.8)
    validation = dataclasses.replace(s.validation, initial_state=(0.0,), duration=2.0,
                                     reference=ref)
    result = train_output_tracking_controller(
        imitator, plant, cfg, validation, outputs=plant.outputs, order=order,
        windows=windows[:32], holdout=windows[32:], window_x_gain=w_gain, u_gain=u_gain,
        window_gain=window_gain(lqr.K, lqr.ad, lqr.bd, c, order), distill=traced,
        out_dir=tmp_path / "ctl")
    assert result.model.info["mode"] == "output_tracking" and result.warm_start_error < 0.05
    onnx_path = export_controller(result.model, tmp_path / "c.onnx", dtype="float64",
                                  tolerance=1e-7, input_ranges=[(-np.ones(2), np.ones(2)),
                                                                (-np.ones(1), np.ones(1))])
    net = OnnxController(onnx_path)
    assert net.contract.variables["history"] == history_columns(["x"], ["u"], order)
    # at the equilibrium window of r the trained network gives u_r = r / k (k = 2) exactly
    # (float64 graph: 1e-12)
    r = np.linspace(-0.8, 0.8, 5)[:, None]
    np.testing.assert_allclose(net(r @ w_gain.T, r), r @ u_gain.T, rtol=0, atol=1e-12)
    base = TrackingObserverLQR(lqr.K, lqr.ad, lqr.bd, c, plant.outputs, order, plant.input_min,
                               plant.input_max, x_gain=x_gain, u_gain=u_gain)
    val = validate_tracking(plant.fmu, full, validation, cfg, onnx_path, base, tmp_path / "val",
                            seed=0, plot=False)
    assert json.loads((tmp_path / "val" / "validation.json").read_text())["mode"] == "tracking"
    for label in ("network", "lqr"):
        steps = val["profile"][label]
        assert [st["size"] for st in steps] == pytest.approx([0.5, -0.8])
        # each step reached to 5 % of its size by the end of its segment
        assert all(st["steady_state_error"] < 0.05 for st in steps), (label, steps)
    assert len(val["sequences"]["network"]) == 6


@pytest.mark.slow
def test_pipeline_runs_a_tracking_scenario_without_states(tmp_path):
    """`cosim run` on the SaturationLink measuring x only, in tracking mode: delay-mode imitator,
    window tracking controller, output_tracking ONNX and the controller FMU with x and x_ref,
    the tracking validation against the observer LQR in tracking form, report."""
    from cosim.contract import read_network_metadata
    from cosim.export.controller_fmu import read_controller_fmu_info
    from cosim.pipeline import run_pipeline

    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('states = ["x"]', "").replace("[imitator]\n", '[imitator]\nmode = "delay"\n'
                                                      "order = 1\n")
    text = text.replace("[controller]\n", '[controller]\nmode = "tracking"\nstart = "warm_start"\n'
                                          "reference_min = -0.8\nreference_max = 0.8\n")
    text = text.replace("initial_min = [-1.0]", "initial_min = [-0.2]").replace(
        "initial_max = [1.0]", "initial_max = [0.2]").replace("epochs = 40", "epochs = 4")
    text = text.replace("initial_state = [0.8]\nduration = 1.0",
                        "initial_state = [0.0]\nduration = 2.0")
    text += ("\n[validation.reference]\ntimes = [0.0, 1.0]\nvalues = [0.5, -0.3]\n"
             "n_sequences = 4\nsequence_steps = 2\nstep_interval = 1.0\nstep_min = 0.2\n"
             "step_max = 0.8\n")
    text = text.replace('output = "runs"', f'output = "{tmp_path}"')
    path = tmp_path / "s.toml"
    path.write_text(text)
    s = load_scenario(path)
    result = run_pipeline(s, progress=False)
    run = s.run_dir
    contract = read_network_metadata(run / "export" / "controller.onnx", kind="controller")
    assert contract.mode == "output_tracking" and contract.inputs == ("history", "reference")
    assert contract.variables["history"] == history_columns(["x"], ["u"], 1)
    fmu = read_controller_fmu_info(run / "export" / "NeuralController.fmu")
    assert [v["name"] for v in fmu["inputs"]] == ["x", "x_ref"]
    validate = result.stages["validate"].manifest["summary"]
    assert validate["mode"] == "tracking" and "pre-roll" in validate["start"]
    assert "Kalman observer" in validate["section_title"]
    val = json.loads((run / "validate" / "validation.json").read_text())
    assert [st["size"] for st in val["profile"]["lqr"]] == pytest.approx([0.5, -0.8])
    assert len(val["sequences"]["network"]) == 8
    assert (run / "report" / "report.html").is_file()
