"""Adaptation on a tiny SaturationLink case: networks trained on k = 2, the plant changed to
k = 1.2; the changed plant is what gets recorded and evaluated, and fine-tuning improves the
imitator's fit to it without losing the checkpoint formats."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from cosim.closed_loop import run_closed_loop
from cosim.fmu import CoSimSession
from cosim.plants import resolve_fmu
from cosim.recording import load_recording, make_pairs, record_excitation
from cosim.training.adaptation import _TorchPolicy, adapt_plant, fine_tune_imitator, format_adaptation
from cosim.training.controller import load_controller, train_controller
from cosim.training.imitator import load_imitator, train_imitator
from tiny_saturation import tiny_saturation_scenario

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore::cosim.recording.BalanceWarning")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Imitator and controller of the nominal plant (k = 2) in a run folder, as the pipeline
    leaves them."""
    tmp = tmp_path_factory.mktemp("run")
    sc = tiny_saturation_scenario(tmp)
    run = sc.run_dir
    rec = record_excitation(sc.plant, sc.excitation, run / "record" / "recording.npz", seed=1,
                            progress=False)
    pairs = make_pairs(rec, mode="state", test_fraction=0.25, seed=1)
    imitator = train_imitator(pairs, sc.imitator, n_sat=1, n_lin=0, out_dir=run / "imitator",
                              seed=1, progress=False).model
    train_controller(imitator, sc.plant, sc.controller, sc.validation, lqr_gain=[[0.5]],
                     out_dir=run / "controller", seed=1, progress=False)
    (run / "controller" / "lqr.json").write_text(json.dumps({"K": [[0.5]]}))
    return sc


def test_adaptation_records_and_evaluates_the_changed_plant(trained, tmp_path):
    sc = trained
    result = adapt_plant(sc, {"k": 1.2}, out_dir=tmp_path / "adapt", imitator_epochs=15,
                         controller_epochs=3, progress=False)
    report = result.report
    # the recording is the changed plant's: a run replayed on a session with k = 1.2 matches
    rec = load_recording(tmp_path / "adapt" / "recording.npz")
    assert rec.meta["plant"]["parameters"] == {"k": 1.2}
    run = rec.runs[0]
    with CoSimSession(resolve_fmu("SaturationLink"), ["u"], ["x"], 0.01, parameters={"k": 1.2}) as s:
        np.testing.assert_array_equal(s.simulate(run.u)[:, 0], run.x[:, 0])  # same FMU, same steps
    # the original imitator learned k = 2: on k = 1.2 data it is off, fine-tuning brings it back
    im = report["imitator"]
    assert im["test_loss_after"] < 0.5 * im["test_loss_before"]
    assert report["controller"]["holdout_loss_after"] <= report["controller"]["holdout_loss_before"]
    # "before" is the original controller on the changed FMU, run independently here
    plant = dataclasses.replace(sc.plant, parameters={"k": 1.2})
    original = load_controller(sc.run_dir / "controller" / "controller.pt")
    x0s = np.asarray(report["x0"])
    ref = run_closed_loop(resolve_fmu("SaturationLink"), plant, _TorchPolicy(original), x0s, 0.8)
    test = ref.metrics((0.02, 0.05))[0]
    assert report["quality"]["before"]["test_case"]["settling_time"] == test["settling_time"]
    assert report["quality"]["before"]["test_case"]["iae"] == pytest.approx(test["iae"], rel=1e-12)
    assert set(report["quality"]) == {"before", "after", "lqr", "lqr_redesigned"}
    # the artifacts load back: checkpoints in their formats, the ONNX file runs
    load_imitator(result.imitator_path)
    tuned = load_controller(result.controller_path)
    from cosim.closed_loop import OnnxController

    x = np.linspace(-1, 1, 9)[:, None]
    np.testing.assert_allclose(OnnxController(result.controller_onnx)(x), _TorchPolicy(tuned)(x),
                               atol=1e-5)  # a float32 graph
    text = format_adaptation(json.loads(result.json_path.read_text()))
    assert "k=1.2" in text and "before" in text and "after" in text


def test_fine_tuning_keeps_the_start_when_nothing_improves(trained, tmp_path):
    sc = trained
    rec = load_recording(sc.run_dir / "record" / "recording.npz")
    pairs = make_pairs(rec, mode="state", test_fraction=0.25, seed=1)
    imitator = load_imitator(sc.run_dir / "imitator" / "imitator.pt")
    # a learning rate of zero cannot improve anything: the start is kept, weights unchanged
    config = dataclasses.replace(sc.imitator, epochs=2, learning_rate=0.0, lbfgs=False)
    tuned, metrics = fine_tune_imitator(imitator, pairs, config, out_dir=tmp_path, n_sat=1, n_lin=0)
    assert metrics["best_epoch"] == 0 and metrics["test_loss_after"] == metrics["test_loss_before"]
    for a, b in zip(imitator.state_dict().values(), tuned.state_dict().values()):
        assert torch.equal(a, b)
