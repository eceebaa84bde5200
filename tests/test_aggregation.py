"""Closed-loop data aggregation (training/aggregation.py, the aggregate stage cosim/aggregation.py):
the mixing rule on hand-made data, one round on the HardStopLink, the stage in the chain."""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cosim.recording import Pairs
from cosim.scenario import Limiter, PlantConfig

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::cosim.recording.BalanceWarning")


def test_each_category_admits_its_share_of_a_round_in_drawing_order():
    from cosim.training.aggregation import select_by_category

    cats = ["stop", "none", "stop", "stop", "other", "none", "stop"]
    kept, dropped = select_by_category(cats, ["none", "stop"], runs=5)
    # ceil(5 / 2) = 3 per category; a category the excitation lacks is not admitted
    assert kept == [0, 1, 2, 3, 5] and dropped == {"other": 1, "stop": 1}


def test_training_pairs_are_balanced_again_and_test_pairs_left_alone():
    from cosim.training.aggregation import balance_pairs

    cat = np.array(["none"] * 7 + ["stop"] * 3)
    x = np.arange(10.0)[:, None]
    pairs = Pairs("state", x, 2 * x, x[:2], x[:2], cat, cat[:2], ("a", "u"), ("a",), (0,), (1,))
    out = balance_pairs(pairs, seed=0)
    names, counts = np.unique(out.category_train, return_counts=True)
    assert list(names) == ["none", "stop"] and list(counts) == [7, 7]
    # the stop pairs twice over, then one of them a third time; every row stays a pair of the data
    assert sorted(np.bincount(out.x_train[out.category_train == "stop", 0].astype(int))[7:]) == [2, 2, 3]
    np.testing.assert_array_equal(out.y_train, 2 * out.x_train)
    assert out.x_test is pairs.x_test and len(out.x_train) == 14


def test_stratified_states_start_on_the_bounds_of_their_category():
    from cosim.training.aggregation import draw_by_category

    plant = PlantConfig(fmu="HydraulicDrive", inputs=("u",), states=("gamma", "p", "omega", "phi"),
                        outputs=("phi",), input_min=(-10.0,), input_max=(10.0,), ts=0.01,
                        limiters=(Limiter("cradle", "gamma", -0.3, 0.3), Limiter("relief", "p", -20, 20)))
    low, high = [-0.1, -5.0, -60.0, -1.5], [0.1, 5.0, 60.0, 1.5]
    x0 = draw_by_category(low, high, 40, plant, ["none", "cradle", "relief", "all"], seed=0, index=1)
    on_gamma, on_p = np.isin(np.abs(x0[:, 0]), [0.3]), np.isin(np.abs(x0[:, 1]), [20.0])
    assert list(on_gamma) == [i % 4 in (1, 3) for i in range(40)]
    assert list(on_p) == [i % 4 in (2, 3) for i in range(40)]
    free = x0[:, 2:]
    assert np.all((free >= low[2:]) & (free <= high[2:]))
    # both sides drawn
    assert set(np.sign(x0[on_gamma, 0])) == {-1.0, 1.0}


# The SaturationLink runs in seconds (its imitator is exact from its structured start, and a good
# controller never drives it into its limiter, so the round admits "none" runs only); the
# HardStopLink's imitator is not exact and its closed loop does reach the stop.
@pytest.fixture(scope="module", params=[
    ("saturation_link", {"epochs": 10}, {"epochs": 5, "n_train": 32}),
    pytest.param(("hard_stop_link", {"epochs": 60}, {"epochs": 8, "n_train": 64}),
                 marks=pytest.mark.slow)], ids=["SaturationLink", "HardStopLink"])
def trained(request):
    """A scenario's short trainings: excitation, imitator and controller."""
    from cosim.baseline import design_baseline
    from cosim.plants import resolve_fmu
    from cosim.recording import make_pairs, record_excitation
    from cosim.scenario import load_scenario
    from cosim.training.controller import train_controller
    from cosim.training.imitator import limit_threads, train_imitator

    import tempfile

    name, imitator_keys, controller_keys = request.param
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    tmp = Path(tempfile.mkdtemp(prefix="aggregation-"))
    plant = dataclasses.replace(s.plant, fmu=str(resolve_fmu(s.plant.fmu, s.plant.fmi_version)))
    excitation = dataclasses.replace(s.excitation, runs_per_category=4, workers=1)
    with cf.ThreadPoolExecutor(1) as pool:  # no worker process to start
        recording = record_excitation(plant, excitation, tmp / "rec.npz", seed=0, progress=False,
                                      executor=pool)
    pairs = make_pairs(recording, test_fraction=s.excitation.test_fraction, seed=0)
    imitator_cfg = dataclasses.replace(s.imitator, **imitator_keys)
    n_sat = len(plant.limiters)
    imitator = train_imitator(pairs, imitator_cfg, n_sat=n_sat, n_lin=len(plant.states) - n_sat,
                              out_dir=tmp / "im", seed=0, progress=False).model
    lqr = design_baseline(plant, s.baseline, s.validation, fmu_path=plant.fmu, recording=tmp / "rec.npz")
    controller_cfg = dataclasses.replace(s.controller, **controller_keys)
    with limit_threads(1):  # as the pipeline trains it: tiny networks, a loaded machine
        controller = train_controller(imitator, plant, controller_cfg, s.validation,
                                      lqr_gain=lqr.K, out_dir=tmp / "ctl", seed=0,
                                      progress=False).model
    return s, plant, recording, imitator, controller, imitator_cfg, controller_cfg, tmp


def test_an_aggregation_round_keeps_the_categories_and_the_held_out_fidelity(trained):
    from cosim.recording import split_runs
    from cosim.training.aggregation import aggregate_closed_loop

    s, plant, recording, imitator, controller, imitator_cfg, controller_cfg, tmp = trained
    lim = plant.limiters[0]
    config = dataclasses.replace(s.aggregation, enabled=True, rounds=1, runs=8, eval_runs=6,
                                 dither=0.2, imitator_epochs=15, controller_epochs=4, tolerance=0.0)
    result = aggregate_closed_loop(plant.fmu, plant, config, imitator_cfg, controller_cfg,
                                   s.validation, recording=recording,
                                   test_fraction=s.excitation.test_fraction, imitator=imitator,
                                   controller=controller, out_dir=tmp / "agg", seed=0)
    first, second = result.rounds
    added = result.added[0]
    # the category rule: from the limiter's activity output over the run; and, from the states
    # themselves, a run that never touches a bound cannot have reached the limiter (both plants
    # clamp onto the bound exactly; a start on the bound that the loop leaves at once is "none")
    from cosim.categories import name_category

    for run in added:
        x = run.x[:, plant.states.index(lim.variable)]
        touches = np.any(np.minimum(np.abs(x - lim.lower), np.abs(x - lim.upper)) < 1e-9)
        assert run.category == "none" or touches
        assert run.category == name_category(run.active.any(axis=0), [lim.name])
    counts = {c: sum(r.category == c for r in added) for c in ("none", lim.name)}
    assert second["admitted"] == counts and all(n <= 4 for n in counts.values())  # ceil(8 / 2)
    assert second["recorded"] + second["refused"] == 8
    assert sum(counts.values()) + sum(second["dropped"].values()) == second["recorded"]
    # both categories of the excitation in the training pairs, equally weighted
    assert set(second["training_pairs"]) == {"none", lim.name}
    assert len(set(second["training_pairs"].values())) == 1
    # held-out fidelity on the excitation's own test runs (never trained on): within 25 % of the
    # trained imitator's (the refit keeps the best epoch on the mixed test part, which these
    # runs are only part of) and the pair's figures are finite
    assert second["fidelity_free_run"] <= 1.25 * first["fidelity_free_run"]
    for rec in result.rounds:
        assert np.isfinite(rec["error"]) and np.isfinite(rec["gap"])
    assert second["error_before"] == first["error"]
    # an improving round hands on its dataset: the excitation runs first, unchanged, with their
    # split; the admitted runs after them
    if result.final_round == 1:
        n = len(recording.runs)
        assert result.recording.runs[:n] == recording.runs
        assert [r.category for r in result.recording.runs[n:]] == [r.category for r in added]
        train, test = split_runs([r.category for r in recording.runs], s.excitation.test_fraction, 0)
        assert set(test) <= set(result.split[1]) and set(train) <= set(result.split[0])
    else:
        assert result.recording is recording and result.stop_reason == "no_improvement"


def test_aggregation_keys_are_checked(tmp_path):
    from cosim.errors import ScenarioError
    from cosim.scenario import load_scenario

    text = (ROOT / "scenarios" / "hydraulic_drive_tracking.toml").read_text()
    path = tmp_path / "t.toml"
    path.write_text(text + "\n[aggregation]\nenabled = true\n")
    with pytest.raises(ScenarioError, match="regulation controllers only") as info:
        load_scenario(path)
    assert info.value.key == "aggregation.enabled"
    path.write_text((ROOT / "scenarios" / "saturation_link.toml").read_text()
                    + "\n[aggregation]\ndither_hold = 0.001\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.key == "aggregation.dither_hold"
    path.write_text((ROOT / "scenarios" / "saturation_link.toml").read_text()
                    + "\n[aggregation]\ndither = 1.5\n")
    with pytest.raises(ScenarioError, match="outside its range"):
        load_scenario(path)


@pytest.mark.slow
def test_the_aggregate_stage_hands_its_networks_to_the_later_stages(tmp_path):
    """The chain with aggregation on: the stage runs after the controller, export carries its
    final controller, a rerun skips everything, and turning it off brings back the plain chain."""
    import torch

    from cosim.pipeline import run_pipeline
    from cosim.scenario import load_scenario
    from cosim.stages import read_manifest
    from cosim.training.controller import load_controller

    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('output = "runs"', f'output = "{tmp_path}"').replace("epochs = 150", "epochs = 20")
    path = tmp_path / "sat.toml"
    path.write_text(text + "\n[aggregation]\nenabled = true\nrounds = 1\nruns = 4\neval_runs = 4\n"
                    "tolerance = 0.0\n")
    result = run_pipeline(load_scenario(path), progress=False, until="export")
    assert list(result.stages) == ["record", "imitator", "controller", "aggregate", "certify", "export"]
    run_dir = tmp_path / "saturation_link"
    agg = read_manifest(run_dir / "aggregate")
    assert [r["round"] for r in agg["summary"]["rounds"]] == [0, 1]
    assert read_manifest(run_dir / "export")["inputs"]["aggregate"] == agg["outputs_hash"]
    final = load_controller(run_dir / "aggregate" / "controller.pt")
    import onnxruntime as ort

    x = np.linspace(-1, 1, 7)[:, None]
    onnx_u = ort.InferenceSession(str(run_dir / "export" / "controller.onnx")).run(
        ["u"], {"state": x})[0]
    with torch.no_grad():
        np.testing.assert_allclose(onnx_u, final(torch.as_tensor(x)).numpy(), rtol=0, atol=1e-9)
    assert run_pipeline(load_scenario(path), progress=False, until="export").ran == []
    # same scenario and seed in another folder (as `--output` moves it: the scenario's hash, which
    # the artifacts carry, stays): the same bytes
    other = tmp_path / "other"
    run_pipeline(dataclasses.replace(load_scenario(path), output=str(other)), progress=False,
                 until="aggregate")
    again = read_manifest(other / "saturation_link" / "aggregate")
    assert again["artifacts"] == agg["artifacts"] and again["outputs_hash"] == agg["outputs_hash"]
    path.write_text(text)
    off = run_pipeline(load_scenario(path), progress=False, until="export")
    assert "aggregate" not in off.stages and not (run_dir / "aggregate").exists()
    assert off.ran == ["certify", "export"]
