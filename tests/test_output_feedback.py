"""Output feedback (cosim/output_feedback.py, training/output_feedback.py, the contract's output
mode, the controller FMU's delay line): the window's layout and its refusals, the window observer
against the linear model, the FMU's delay line against the onnxruntime loop, and the delay-mode
chain on the SaturationLink and the HardStopLink with only the output measured."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from cosim.closed_loop import OnnxController, run_closed_loop  # noqa: E402
from cosim.contract import check_history, history_columns, network_metadata  # noqa: E402
from cosim.controllers import ControllerInputs, history_window  # noqa: E402
from cosim.errors import ExportError, ScenarioError  # noqa: E402
from cosim.output_feedback import ObserverLQR, draw_windows, window_observer  # noqa: E402
from cosim.plants import resolve_fmu  # noqa: E402
from cosim.scenario import Limiter, PlantConfig, load_scenario  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))


def test_window_columns_and_values_follow_one_layout():
    assert history_columns(["phi"], ["u"], 3) == ("phi[k]", "phi[k-1]", "phi[k-2]", "u[k-1]",
                                                  "u[k-2]", "u[k-3]")
    assert history_columns(["a", "b"], ["u"], 2) == ("a[k]", "b[k]", "a[k-1]", "b[k-1]",
                                                     "u[k-1]", "u[k-2]")
    y = np.arange(10.0).reshape(1, 5, 2)        # y[k] = (2k, 2k+1)
    u = 100.0 + np.arange(4.0).reshape(1, 4, 1)  # u[k] = 100 + k
    w = history_window(y, u, 4, 2)
    # a[4], b[4], a[3], b[3], u[3], u[2]
    np.testing.assert_array_equal(w, [[8.0, 9.0, 6.0, 7.0, 103.0, 102.0]])
    # u before t = 0 is 0
    np.testing.assert_array_equal(history_window(y, u, 1, 2), [[2.0, 3.0, 0.0, 1.0, 100.0, 0.0]])
    with pytest.raises(ValueError, match="full from sample 1"):
        history_window(y, u, 0, 2)


def _output_props(history, order=2, outputs=("x",)):
    return network_metadata("controller", "output", variables={"history": history, "u": ["u"]},
                            units={}, ts=0.01, structure={"layers": [len(history), 4, 1],
                                                          "order": order, "outputs": list(outputs)})


def test_a_window_in_wrong_order_or_length_is_a_clear_error():
    good = list(history_columns(["x"], ["u"], 2))
    assert _output_props(good)["cosim.mode"] == "output"
    with pytest.raises(ExportError, match=r"column 0 is 'x\[k-1\]'.*'x\[k\]' there"):
        _output_props([good[1], good[0], *good[2:]])
    with pytest.raises(ExportError, match="has 4 columns"):
        _output_props(good[:3])
    with pytest.raises(ExportError, match="order must be an integer >= 1"):
        _output_props(good, order=0)
    with pytest.raises(ExportError, match=r"column 2 is 'u\[k-2\]'"):
        check_history(["x[k]", "x[k-1]", "u[k-2]", "u[k-1]"], ["x"], ["u"], 2)


def _window_controller(order: int, tmp_path: Path, seed: int = 0):
    from cosim.export.network import export_controller
    from cosim.training.controller import Controller

    torch.manual_seed(seed)
    cols = history_columns(["x"], ["u"], order)
    ctl = Controller(len(cols), 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0] * len(cols),
                     hidden=(8,))
    ctl.info = {"mode": "output", "history": list(cols), "states": [], "inputs": ["u"],
                "outputs": ["x"], "order": order, "ts": 0.01}
    box = (-np.ones(len(cols)), np.ones(len(cols)))
    return export_controller(ctl, tmp_path / "controller.onnx", input_ranges=[box],
                             dtype="float64", tolerance=1e-7)


def test_onnx_controller_refuses_a_window_of_another_width(tmp_path):
    net = OnnxController(_window_controller(2, tmp_path))
    assert net.contract.mode == "output" and net.contract.structure["order"] == 2
    with pytest.raises(ExportError, match="'history' has 4 columns, got 3"):
        net(np.zeros((1, 3)))
    # the compiled loop runs state controllers; a window runs on the Python engine
    with pytest.raises(ExportError, match="history has no C form for the native loop"):
        run_closed_loop(resolve_fmu("SaturationLink"), SAT, net, [[0.5]], 0.1, engine="native")
    # a plant whose input is named otherwise does not fit the window's u columns
    other = dataclasses.replace(SAT, inputs=("v",))
    with pytest.raises(ExportError, match="history"):
        run_closed_loop(resolve_fmu("SaturationLink"), other, net, [[0.5]], 0.1)


def test_window_observer_reconstructs_the_linear_model_state():
    """x[k] = M window[k] exactly on trajectories of an observable linear model (third order,
    one output), independent integration of the difference equation."""
    rng = np.random.default_rng(1)
    ad = np.array([[0.9, 0.1, 0.0], [0.0, 0.95, 0.2], [0.05, 0.0, 0.8]])
    bd = np.array([[0.0], [0.1], [0.3]])
    c = np.array([[1.0, 0.0, 0.0]])
    n = 3
    x = rng.normal(size=(3,))
    xs, us = [x], rng.normal(size=(12, 1))
    for k in range(12):
        xs.append(ad @ xs[-1] + bd @ us[k])
    xs = np.array(xs)
    y = (xs @ c.T)[None]
    m = window_observer(ad, bd, c, n)
    for k in range(n - 1, 12):
        # rtol 1e-9: the observability matrix of this model has condition ~1e3
        np.testing.assert_allclose(m @ history_window(y, us[None], k, n)[0], xs[k], rtol=1e-9,
                                   atol=1e-9)


def test_reconstructed_recording_holds_the_linear_model_states():
    """Each run's states from its windows (``reconstruct_recording``) equal an independent
    integration of the linear model from the first full window on, and the run's other columns
    are cut to the same samples."""
    from cosim.output_feedback import reconstruct_recording
    from cosim.recording import Recording, Run

    rng = np.random.default_rng(2)
    ad = np.array([[0.9, 0.1, 0.0], [0.0, 0.95, 0.2], [0.05, 0.0, 0.8]])
    bd = np.array([[0.0], [0.1], [0.3]])
    c = np.array([[1.0, 0.0, 0.0]])
    n, steps, runs, truth = 3, 15, [], []
    for _ in range(2):
        xs, us = [rng.normal(size=(3,))], rng.normal(size=(steps, 1))
        for k in range(steps):
            xs.append(ad @ xs[-1] + bd @ us[k])
        xs = np.array(xs)
        truth.append(xs)
        runs.append(Run(t=0.01 * np.arange(steps + 1), u=us, x=np.zeros((steps + 1, 0)),
                        y=xs @ c.T, active=np.zeros((steps + 1, 1), bool), category="none",
                        signal={}))
    rec = Recording(tuple(runs), ("u",), (), ("y",), ("lim",), 0.01)
    out = reconstruct_recording(rec, window_observer(ad, bd, c, n), n, ("a", "b", "y"))
    assert out.state_names == ("a", "b", "y")
    for r, xs in zip(out.runs, truth):
        assert r.x.shape == (steps + 2 - n, 3) and len(r.u) == len(r.t) - 1 == steps + 1 - n
        # 1e-9: the observability matrix's condition ~1e3, as the observer test above
        np.testing.assert_allclose(r.x, xs[n - 1:], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(r.y[:, 0], xs[n - 1:, 0])
    lim = Limiter("b_lim", "b", -0.2, 0.1, "")
    clipped = reconstruct_recording(rec, window_observer(ad, bd, c, n), n, ("a", "b", "y"),
                                    (lim,))
    for r, xs in zip(clipped.runs, truth):  # a limited state stays within its limiter's bounds
        np.testing.assert_allclose(r.x[:, 1], np.clip(xs[n - 1:, 1], -0.2, 0.1), rtol=1e-9,
                                   atol=1e-9)
        np.testing.assert_allclose(r.x[:, [0, 2]], xs[n - 1:][:, [0, 2]], rtol=1e-9, atol=1e-9)


def test_limited_model_clips_a_first_order_state_as_its_saturation_limiter():
    """A first-order state x' = (k u - x) / T driven by a held input beyond its bound: the
    limited model's sample (sub-steps, each clipped) is the free exponential clipped at the
    bound, the saturation limiter's own trajectory; below the bound it is the ZOH step."""
    from cosim.output_feedback import LimitedModel

    t_g, k, ts = 0.05, 0.06, 0.01
    lm = LimitedModel([[-1 / t_g]], [[k / t_g]], [[1.0]], ts, [(0, -0.3, 0.3)])
    x, free = np.zeros((1, 1)), 0.0
    for _ in range(30):
        x = lm.step(x, np.array([[10.0]]))
        free = k * 10.0 + (free - k * 10.0) * np.exp(-ts / t_g)
        # 1e-12: the matrix exponential against the scalar one, rounding only
        np.testing.assert_allclose(x[0, 0], min(free, 0.3), rtol=1e-12, atol=1e-12)
    below = lm.step(np.zeros((1, 1)), np.array([[1.0]]))
    np.testing.assert_allclose(below[0, 0], k * (1 - np.exp(-ts / t_g)), rtol=1e-12, atol=1e-12)


def test_model_reconstruction_follows_a_limited_run_the_window_misses():
    """On runs of the limited model itself, driven into its limiter, the model-based
    reconstruction (``reconstruct_recording(model=...)``) follows the true states, where the
    window's linear reconstruction goes wrong while the limiter acts."""
    from cosim.output_feedback import LimitedModel, reconstruct_recording
    from cosim.recording import Recording, Run

    a = np.array([[-20.0, 0.0, 0.0], [50.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    b = np.array([[1.2], [0.0], [0.0]])
    c = np.array([[0.0, 0.0, 1.0]])
    ts, n, steps = 0.01, 3, 200
    plant = LimitedModel(a, b, c, ts, [(0, -0.3, 0.3)])
    free = LimitedModel(a, b, c, ts, substeps=1)  # one unclipped step: the ZOH model
    ad, bd = free.a_sub, free.b_sub
    rng = np.random.default_rng(4)
    us = np.repeat(rng.uniform(-10, 10, (steps // 20, 1)), 20, axis=0)
    xs = [np.zeros(3)]
    for k in range(steps):
        xs.append(plant.step(xs[-1][None], us[k][None])[0])
    xs = np.array(xs)
    active = (np.abs(xs[:, :1]) >= 0.3 - 1e-12)
    assert active.mean() > 0.3  # the run spends a good part of its time on the limit
    rec = Recording((Run(t=ts * np.arange(steps + 1), u=us, x=np.zeros((steps + 1, 0)),
                         y=xs @ c.T, active=active, category="lim", signal={}),),
                    ("u",), (), ("y",), ("lim",), ts)
    lim = Limiter("lim", "a", -0.3, 0.3, "")
    m = window_observer(ad, bd, c, n)
    window = reconstruct_recording(rec, m, n, ("a", "b", "y"), (lim,)).runs[0].x
    model = reconstruct_recording(rec, m, n, ("a", "b", "y"), (lim,), model=(a, b, c),
                                  ts=ts).runs[0].x
    truth = xs[n - 1:]
    err = lambda x: np.abs(x[:, 0] - truth[:, 0]).max()  # noqa: E731
    # the model's run is the plant's: 1e-9 (the filter's rounding only, 2e-16 measured); the
    # window's reconstruction is off by more than 1 % of the bound (0.0089 measured)
    assert err(model) < 1e-9 and err(window) > 3e-3


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_controller_fmu_delay_line_equals_the_onnxruntime_loop(tmp_path, fmi_version):
    """The controller FMU (FMI 2 and 3) fed only the measured x (its delay line inside) in the
    two-FMU co-simulation against run_closed_loop with onnxruntime on the same SaturationLink
    FMU."""
    from cosim.cosimulation import cosimulate
    from cosim.export.controller_fmu import export_controller_fmu, read_controller_fmu_info
    from cosim.fmu import read_model

    onnx_path = _window_controller(3, tmp_path)
    fmu = export_controller_fmu(onnx_path, tmp_path / "c.fmu", n_check=500,
                                fmi_version=fmi_version)
    info = read_controller_fmu_info(fmu)
    assert [v["name"] for v in info["inputs"]] == ["x"] and info["mode"] == "output"
    assert info["fmi_version"] == fmi_version
    assert info["parity"]["sequence"] and info["parity"]["max_error"] <= 1e-12
    model = read_model(fmu)
    assert sorted(v.name for v in model.variables.values() if v.causality == "input") == ["x"]
    plant = resolve_fmu("SaturationLink")
    ref = run_closed_loop(plant, SAT, OnnxController(onnx_path), [[0.7]], 2.0)
    got = cosimulate(plant, fmu, x0={"x": 0.7}, duration=2.0)
    # float64 graph and double C: the two differ by summation order only
    np.testing.assert_allclose(got["x"], ref.x[0, :, 0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["u"], ref.u[0, :, 0], rtol=0, atol=1e-5)
    assert np.all(ref.u[0, :2, 0] == 0.0) and np.any(ref.u[0, 2:, 0] != 0.0)  # the pre-roll


def test_window_coordinates_are_the_output_then_the_implied_states():
    """z = T w on trajectories of a linear model measured in its first state: y[k], then the
    other states of x[k] (independent integration), then the past inputs; a window that does not
    hold the state (order below n_x) gives y[k] and its differences."""
    from cosim.output_feedback import window_coordinates

    rng = np.random.default_rng(2)
    ad = np.array([[0.9, 0.1, 0.0], [0.0, 0.95, 0.2], [0.05, 0.0, 0.8]])
    bd = np.array([[0.0], [0.1], [0.3]])
    c = np.array([[1.0, 0.0, 0.0]])
    xs, us = [rng.normal(size=(3,))], rng.normal(size=(8, 1))
    for k in range(8):
        xs.append(ad @ xs[-1] + bd @ us[k])
    xs = np.array(xs)
    t = window_coordinates(ad, bd, c, 3)
    w = history_window((xs @ c.T)[None], us[None], 6, 3)[0]
    # rtol 1e-9: the observability matrix of this model has condition ~1e3
    np.testing.assert_allclose(t @ w, [*xs[6], *us[5::-1, 0][:3]], rtol=1e-9, atol=1e-9)
    # order 2 < n_x: x[k], x[k] - x[k-1], then u[k-1], u[k-2]
    np.testing.assert_array_equal(window_coordinates(ad, bd, c, 2) @ [3.0, 1.0, 5.0, 7.0],
                                  [3.0, 2.0, 5.0, 7.0])


def test_a_controller_trained_in_coordinates_folds_into_one_on_the_window():
    import torch

    from cosim.training.controller import Controller
    from cosim.training.output_feedback import fold_coordinates

    rng = np.random.default_rng(3)
    t = np.eye(6) + np.triu(rng.normal(scale=30.0, size=(6, 6)), 1)
    on_z = Controller(6, 1, u_min=[-2.0], u_max=[3.0], state_scale=rng.uniform(0.5, 4, 6),
                      hidden=(7, 3))
    on_w = fold_coordinates(on_z, t, rng.uniform(0.1, 2, 6))
    w = torch.as_tensor(rng.normal(size=(50, 6)))
    with torch.no_grad():
        # the same function: only the first layer's affine map is composed with T (1e-12 of u)
        torch.testing.assert_close(on_w(w), on_z(w @ torch.as_tensor(t).T), rtol=0, atol=1e-12)
    assert on_w.spec()["hidden"] == [7, 3] and on_w.n_x == 6


def _small(scenario: str, tmp_path: Path):
    s = load_scenario(ROOT / "scenarios" / scenario)
    plant = dataclasses.replace(s.plant, fmu=str(resolve_fmu(s.plant.fmu)), states=())
    return s, plant


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["saturation_link.toml", "hard_stop_link.toml"])
def test_delay_mode_chain_with_only_the_output_measured(scenario, tmp_path):
    """Record (the output only), delay-mode imitator, windows from FMU pre-rolls, a controller
    trained through the imitator from the observer LQR's window gain, its ONNX, the loop on the
    FMU after the pre-roll: the observer LQR brings the output to a fifth of its start, the
    network (three epochs) at least closer to 0 than it started."""
    from cosim.baseline import design_baseline
    from cosim.fmu import read_model
    from cosim.output_feedback import start_plant, window_gain
    from cosim.recording import make_pairs, record_excitation
    from cosim.export.network import export_controller
    from cosim.training.imitator import train_imitator
    from cosim.training.output_feedback import train_output_controller

    s, plant = _small(scenario, tmp_path)
    order = len(s.plant.states)
    exc = dataclasses.replace(s.excitation, runs_per_category=3, workers=1)
    rec = record_excitation(plant, exc, tmp_path / "rec.npz", seed=0, progress=False)
    assert rec.state_names == () and rec.runs[0].x.shape[1] == 0
    pairs = make_pairs(rec, mode="delay", n_delay=order, seed=0)
    icfg = dataclasses.replace(s.imitator, mode="delay", epochs=60, search=False, hidden=(16,))
    imitator = train_imitator(pairs, icfg, n_sat=1, n_lin=1, out_dir=tmp_path / "imi",
                              progress=False).model
    full = start_plant(plant, read_model(plant.fmu))
    lqr = design_baseline(full, s.baseline, s.validation, fmu_path=plant.fmu)
    c = np.eye(len(full.states))[[full.states.index(plant.outputs[0])]]
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(s.controller.initial_min), np.asarray(s.controller.initial_max)
    starts = lo + (hi - lo) * rng.random((48, lo.size))
    windows = draw_windows(plant.fmu, full, starts, plant.outputs, order)
    cfg = dataclasses.replace(s.controller, epochs=3, batch_size=16, local_radius=0.0)
    result = train_output_controller(
        imitator, plant, cfg, s.validation, outputs=plant.outputs, order=order,
        windows=windows[:32], holdout=windows[32:],
        window_gain=window_gain(lqr.K, lqr.ad, lqr.bd, c, order), out_dir=tmp_path / "ctl")
    assert result.model.info["mode"] == "output" and result.model.n_x == 2 * order
    onnx_path = export_controller(result.model, tmp_path / "c.onnx", dtype="float64",
                                  tolerance=1e-7, input_ranges=[(windows.min(0), windows.max(0))])
    net = OnnxController(onnx_path)
    assert net.contract.variables["history"] == history_columns(plant.outputs, plant.inputs, order)
    base = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, plant.outputs, order, plant.input_min,
                       plant.input_max)
    x0 = np.asarray(s.validation.initial_state)[None]
    runs = {label: run_closed_loop(plant.fmu, full, ctl, x0, s.validation.duration)
            for label, ctl in (("network", net), ("lqr", base))}
    i = full.states.index(plant.outputs[0])
    for label, r in runs.items():
        assert np.all(r.u[0, :order - 1] == 0.0)  # the pre-roll
        assert abs(r.x[0, -1, i]) < (0.2 if label == "lqr" else 1.0) * abs(x0[0, i]), label


def test_output_feedback_scenario_measures_phi_only():
    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive_output.toml")
    assert s.plant.states == () and s.plant.outputs == ("phi",)
    assert s.imitator.mode == "delay" and s.controller.mode == "regulation"


def test_without_states_the_imitator_must_be_in_delay_mode(tmp_path):
    text = (ROOT / "scenarios" / "hydraulic_drive_output.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace('mode = "delay"', 'mode = "state"'))
    with pytest.raises(ScenarioError, match="imitator.mode"):
        load_scenario(path)


def test_reconstruction_and_free_run_keys_are_checked(tmp_path):
    text = (ROOT / "scenarios" / "hydraulic_drive_output.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace('reconstruction = "window"', 'reconstruction = "filter"')
                    .replace("free_run_steps = 100", "free_run_steps = 50"))
    s = load_scenario(path)
    assert s.controller.reconstruction == "filter" and s.imitator.free_run_steps == 50
    path.write_text(text.replace('reconstruction = "window"', 'reconstruction = "kalman"'))
    with pytest.raises(ScenarioError, match="controller.reconstruction"):
        load_scenario(path)
    state = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    path.write_text(state.replace("[imitator]\n", "[imitator]\nfree_run_steps = 10\n"))
    with pytest.raises(ScenarioError, match="imitator.free_run_steps"):
        load_scenario(path)  # a state-mode imitator has no free-run fine-tuning
    assert load_scenario(ROOT / "scenarios" / "hydraulic_drive_output.toml").imitator \
        .search_criterion == "linear_free_run"
    path.write_text(text.replace('search_criterion = "linear_free_run"',
                                 'search_criterion = "linear"'))
    with pytest.raises(ScenarioError, match="imitator.search_criterion"):
        load_scenario(path)
    path.write_text(text.replace("free_run_steps = 100", "free_run_steps = 0")
                    .replace("free_run_whole_iterations = 0", "free_run_whole_iterations = 10"))
    with pytest.raises(ScenarioError, match="imitator.free_run_whole_iterations"):
        load_scenario(path)  # the whole-run stage follows the short one


def test_closed_loop_runs_are_recorded_for_output_feedback_only(tmp_path):
    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[excitation]\n", "[excitation]\nclosed_loop_runs = 4\n"))
    with pytest.raises(ScenarioError, match="excitation.closed_loop_runs"):
        load_scenario(path)  # the SaturationLink scenario measures its state


def test_distilled_warm_start_depends_on_its_seed_only():
    from cosim.training.output_feedback import distill_controller, window_plant

    wplant = window_plant(SAT, ["x"], 2)
    cfg = load_scenario(ROOT / "scenarios" / "saturation_link.toml").controller
    w = np.random.default_rng(0).uniform(-1, 1, (64, 4))

    def fit(global_seed):
        torch.manual_seed(global_seed)  # what ran before must not change the fresh weights
        return distill_controller(wplant, cfg, [[1.0, 0.5, 0.2, 0.1]], w, seed=3, steps=5)

    a, b = fit(1), fit(2)
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), name


def test_a_state_controller_composed_with_the_observer_reads_the_window():
    from cosim.training.controller import Controller
    from cosim.training.output_feedback import compose_state_controller

    rng = np.random.default_rng(4)
    on_x = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 60.0, 1.5],
                      hidden=(6, 3))
    m = rng.normal(scale=50.0, size=(4, 8))
    on_w = compose_state_controller(on_x, m, rng.uniform(1, 10, 8))
    w = torch.as_tensor(rng.normal(size=(40, 8)) * 0.01)
    with torch.no_grad():  # the same function of the window: the first layer composed with M
        torch.testing.assert_close(on_w(w), on_x(w @ torch.as_tensor(m).T), rtol=0, atol=1e-12)


def test_linear_at_rest_keeps_the_skip_slope_at_rest_and_the_imitator_far_from_it():
    from cosim.training.imitator import Imitator
    from cosim.training.output_feedback import LinearAtRest
    from cosim.training.structure import Structure

    torch.manual_seed(0)
    im = Imitator(Structure("delay", 3, 3, 1, (8,), residual=True, difference=True, skip=True))
    with torch.no_grad():
        im.skip_weight.copy_(torch.tensor([[0.7, -0.2, 0.01, 0.02, 0.03]], dtype=torch.float64))
        for p in im.net.parameters():
            p.mul_(3.0)  # a network whose slope at rest is far from zero

    def slope(model, s, u):
        s, u = s.clone().requires_grad_(True), u.clone().requires_grad_(True)
        return torch.cat(torch.autograd.grad(model(s, u).sum(), (s, u)), dim=1)

    rest = LinearAtRest(im, radius=0.5)
    z = torch.zeros(1, 3, dtype=torch.float64)
    # at rest: residual (1 on y[k]) plus the skip on the differences y[k] - y[k-1], y[k-1] - y[k-2]
    linear = torch.tensor([[1.7, -0.9, 0.2, 0.01, 0.02, 0.03]], dtype=torch.float64)
    assert not torch.allclose(slope(im, z, z), linear, atol=1e-3)
    torch.testing.assert_close(slope(rest, z, z), linear, rtol=0, atol=1e-12)
    with torch.no_grad():
        torch.testing.assert_close(rest(z, z), im(z, z), rtol=0, atol=0)  # the value at rest kept
        far_s, far_u = torch.tensor([[9.0, 3.0, -2.0]]), torch.tensor([[8.0, -9.0, 7.0]])
        # 20 spreads from rest: the fade is exp(-800), the imitator itself
        torch.testing.assert_close(rest(far_s.double(), far_u.double()),
                                   im(far_s.double(), far_u.double()), rtol=0, atol=1e-12)


def test_observer_lqr_reads_the_same_window_as_the_network():
    ad, bd = np.array([[1.0, 0.01], [0.0, 1.0]]), np.array([[0.0], [0.01]])
    c = np.array([[1.0, 0.0]])
    base = ObserverLQR([[1.0, 0.5]], ad, bd, c, ["x"], 2, [-1.0], [1.0])
    assert base.inputs == ControllerInputs(("history",), ("x",), 2)
    w = np.array([[0.2, 0.1, 0.0, 0.0]])  # x moving at 10 / s, no input yet
    base.start(1)
    np.testing.assert_allclose(base(w), [[-np.clip(0.2 + 0.5 * 10.0, -1, 1)]])


@pytest.mark.slow
def test_pipeline_runs_a_scenario_without_states(tmp_path):
    """`cosim run` on the SaturationLink measuring x only: delay-mode imitator found by the order
    search, window controller, output-mode ONNX and controller FMU, validation against the
    observer LQR from the same start and pre-roll, report."""
    from cosim.contract import read_network_metadata
    from cosim.export.controller_fmu import read_controller_fmu_info
    from cosim.pipeline import run_pipeline

    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('states = ["x"]', "").replace("[imitator]\n", '[imitator]\nmode = "delay"\n'
                                                      "order = 2\nsearch = true\n"
                                                      "search_target = 0.05\n"
                                                      "free_run_steps = 5\n"
                                                      "free_run_iterations = 3\n")
    text = text.replace("epochs = 40", "epochs = 4\nstart_epochs = 3").replace("n_random = 10",
                                                                       "n_random = 3")
    text = text.replace("[excitation]\n", "[excitation]\nclosed_loop_runs = 3\n")
    text = text.replace('output = "runs"', f'output = "{tmp_path}"')
    path = tmp_path / "s.toml"
    path.write_text(text)
    s = load_scenario(path)
    result = run_pipeline(s, progress=False)
    run = s.run_dir
    imitator = result.stages["imitator"].manifest["summary"]["metrics"]
    assert imitator["order"] in (1, 2) and imitator["order_search"][0]["order"] == 1
    # the free-run fine-tuned imitator is the stage's
    assert imitator["free_run_steps"] == 5 and imitator["free_run_iterations"] == 3
    contract = read_network_metadata(run / "export" / "controller.onnx", kind="controller")
    n = imitator["order"]
    assert contract.mode == "output" and contract.variables["history"] == history_columns(
        ["x"], ["u"], n)
    assert read_controller_fmu_info(run / "export" / "NeuralController.fmu")["inputs"] == [
        {"name": "x", "unit": contract.units["history"][0]}]
    validate = result.stages["validate"].manifest["summary"]
    assert "pre-roll" in validate["start"] and set(validate["comparison"]) == {
        "network", "LQR + observer"}
    assert (run / "report" / "report.html").is_file()
    from cosim.recording import load_recording

    kinds = [r.signal.get("kind") for r in load_recording(run / "record" / "recording.npz").runs]
    assert kinds.count("closed_loop") == 3  # the LQR's closed-loop runs, once


def test_closed_loop_windows_and_runs_keep_only_what_is_measured():
    """``trace_windows`` gives the window the controller read at every sample (checked against
    the run it leaves, after the pre-roll); ``record_output_runs`` keeps the output, the input
    and the activity, the state only set at the start."""
    from cosim.output_feedback import record_output_runs, trace_windows

    fmu = resolve_fmu("SaturationLink")
    base = ObserverLQR([[2.0]], [[0.9]], [[0.2]], [[1.0]], ["x"], 2, [-1.0], [1.0],
                       observer="deadbeat")
    x0 = np.array([[0.8], [-0.5]])
    seen = []

    class Recorder:
        inputs = base.inputs

        def __call__(self, w):
            seen.append(np.array(w))
            return base(w)

    run_closed_loop(fmu, SAT, Recorder(), x0, 0.3, engine="python")
    traced = trace_windows(fmu, SAT, base, x0, 0.3)
    # the controller is called from sample n - 1 = 1 on, every sample, both runs at once
    np.testing.assert_array_equal(traced, np.concatenate(seen))
    assert traced.shape == (2 * 29, 4)
    runs = record_output_runs(fmu, SAT, base, x0, 0.3, dither=0.1, seed=0)
    assert len(runs) == 2 and runs[0].x.shape == (31, 0) and runs[0].y.shape[0] == 31
    assert runs[0].y[0, 0] == 0.8 and runs[0].u[0, 0] == 0.0  # the start, the pre-roll
    assert runs[0].signal["kind"] == "closed_loop"


def test_a_resumed_imitator_stage_fine_tunes_the_same_one_step_imitator(tmp_path):
    """Without the order search, the free-run fine-tuned imitator.pt must come out the same when
    an interrupted imitator stage resumes in its folder: the one-step source it is keyed on is
    kept apart from the copy (before, the resumed stage took the fine-tuned copy for the
    one-step fit and fine-tuned it once more)."""
    from cosim.pipeline import run_pipeline
    from cosim.stages import MANIFEST, MARKER

    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('states = ["x"]', "").replace("[imitator]\n", '[imitator]\nmode = "delay"\n'
                                                      "order = 1\nsearch = false\n"
                                                      "free_run_steps = 5\n"
                                                      "free_run_iterations = 3\n")
    text = text.replace("epochs = 150", "epochs = 3").replace('output = "runs"',
                                                             f'output = "{tmp_path}"')
    path = tmp_path / "s.toml"
    path.write_text(text)
    s = load_scenario(path)
    run_pipeline(s, progress=False, until="imitator")
    d = s.run_dir / "imitator"
    first = (d / "imitator.pt").read_bytes()
    # an interruption after the copy: the stage's marker is there, its manifest not yet
    inputs_hash = json.loads((d / MANIFEST).read_text())["inputs_hash"]
    (d / MANIFEST).unlink()
    (d / MARKER).write_text(json.dumps({"inputs_hash": inputs_hash}))
    result = run_pipeline(s, progress=False, until="imitator")
    assert result.stages["imitator"].status == "resumed"
    assert (d / "imitator.pt").read_bytes() == first


def test_order_search_on_the_linear_part_trains_only_the_order_it_finds(tmp_path):
    """search_criterion = "linear_free_run": the integrating link is of order 2 off its limit; the
    linear part of order 1 misses (0.23 of the held-out run's range), order 2 meets to rounding,
    and only order 2's imitator is trained."""
    from cosim.scenario import ImitatorConfig
    from cosim.training.output_feedback import search_order
    from tests.test_imitator import integrator_recording

    rec = integrator_recording()
    cfg = ImitatorConfig(mode="delay", hidden=(8,), epochs=5, batch_size=256, difference=True,
                         skip=True, lbfgs=False, search_criterion="linear_free_run")
    found = search_order(rec, cfg, orders=[1, 2, 3], n_sat=1, out_dir=tmp_path,
                         test_fraction=0.25, target=0.01)
    first, second = found["table"]
    assert found["order"] == 2 and found["met"]
    assert first["linear_free_run"] > 0.1 and not first["meets"] and first["structure"] is None
    assert second["linear_free_run"] < 1e-9 and second["meets"] and second["free_run"] > 0
    assert found["result"].model.structure.n_state == 2
    assert not (tmp_path / "order-1").exists() and (tmp_path / "order-2").is_dir()
