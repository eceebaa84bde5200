"""One checkpoint reader for both networks: a missing, corrupt or foreign checkpoint of either the
imitator or the controller is a TrainingError naming the file; only a training state of another
training is passed over (that training starts afresh)."""

from __future__ import annotations

import math

import pytest
import torch

from cosim.errors import CosimError, TrainingError
from cosim.scenario import ControllerConfig, Limiter, PlantConfig, ValidationConfig
from cosim.training.checkpoint import read_training_state, save_checkpoint
from cosim.training.controller import (CHECKPOINT_NAME, Controller, load_controller,
                                       train_controller)
from cosim.training.exact import exact_first_order
from cosim.training.imitator import load_imitator

torch.set_num_threads(1)

SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
A = math.exp(-0.1)


class StandIn(torch.nn.Module):
    """SaturationLink step, clamped at the limit: a differentiable imitator stand-in."""

    def forward(self, state, input):
        return torch.clamp(A * state + (1 - A) * 2.0 * input, -1.0, 1.0)


def _config(**kw):
    return ControllerConfig(hidden=(4,), horizon=0.2, initial_min=(-1.0,), initial_max=(1.0,),
                            n_train=16, n_holdout=8, batch_size=16, warm_start="none", **kw)


def _saved_imitator(tmp_path):
    from cosim.training.imitator import FORMAT

    model = exact_first_order(-A, 2 * (1 - A), -1.0, 1.0)
    path = tmp_path / "imitator.pt"
    save_checkpoint({"format": FORMAT, "structure": model.structure.to_dict(), "dtype": "float64",
                     "model": model.state_dict(), "meta": {"ts": 0.01}}, path)
    return model, path


@pytest.mark.parametrize("load", [load_imitator, load_controller], ids=["imitator", "controller"])
def test_missing_and_corrupt_checkpoints_name_the_file(load, tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(TrainingError, match="not found") as err:
        load(missing)
    assert str(missing) in str(err.value)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a zip archive")
    with pytest.raises(TrainingError, match="not a readable") as err:
        load(corrupt)
    assert str(corrupt) in str(err.value) and isinstance(err.value, CosimError)


def test_a_checkpoint_of_the_other_network_is_refused(tmp_path):
    _, imitator_path = _saved_imitator(tmp_path)
    with pytest.raises(TrainingError, match="expected 'cosim.controller/1'") as err:
        load_controller(imitator_path)
    assert str(imitator_path) in str(err.value)
    result = train_controller(StandIn(), SAT, _config(epochs=1), ValidationConfig(),
                              out_dir=tmp_path / "c", progress=False)
    with pytest.raises(TrainingError, match="expected 'cosim.imitator/1'"):
        load_imitator(result.path)


def test_weights_that_do_not_fit_the_description_are_refused(tmp_path):
    model, path = _saved_imitator(tmp_path)
    ckpt = torch.load(path, weights_only=True)
    ckpt["structure"]["hidden"] = [6]  # the weights are of 4 ReLUs
    save_checkpoint(ckpt, path)
    with pytest.raises(TrainingError, match="does not describe") as err:
        load_imitator(path)
    assert str(path) in str(err.value)
    result = train_controller(StandIn(), SAT, _config(epochs=1), ValidationConfig(),
                              out_dir=tmp_path / "c", progress=False)
    ckpt = torch.load(result.path, weights_only=True)
    ckpt["spec"]["hidden"] = [5]
    save_checkpoint(ckpt, result.path)
    with pytest.raises(TrainingError, match="does not describe"):
        load_controller(result.path)


def test_a_corrupt_controller_training_state_raises_instead_of_restarting(tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / CHECKPOINT_NAME).write_bytes(b"truncated")
    with pytest.raises(TrainingError, match=CHECKPOINT_NAME) as err:
        train_controller(StandIn(), SAT, _config(epochs=2), ValidationConfig(), out_dir=out,
                         progress=False)
    assert "not a readable controller training checkpoint" in str(err.value)
    # the file is left for the user to look at, not overwritten
    assert (out / CHECKPOINT_NAME).read_bytes() == b"truncated"


def test_a_training_state_of_another_training_is_passed_over(tmp_path):
    path = tmp_path / "state.pt"
    save_checkpoint({"key": "other", "epoch": 3}, path)
    assert read_training_state(path, "mine", "controller", key="key") is None
    assert read_training_state(path, "other", "controller", key="key")["epoch"] == 3
    assert read_training_state(tmp_path / "none.pt", "mine", "controller") is None


def test_controller_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    result = train_controller(StandIn(), SAT, _config(epochs=1), ValidationConfig(),
                              out_dir=tmp_path, progress=False)
    again = load_controller(result.path)
    assert isinstance(again, Controller)
    for (k, a), b in zip(result.model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k


def test_a_corrupt_imitator_training_state_raises_like_the_controller_s(tmp_path):
    from cosim.recording import make_pairs
    from cosim.scenario import ImitatorConfig
    from cosim.training.imitator import CHECKPOINT_NAME as IMITATOR_CHECKPOINT
    from cosim.training.imitator import train_imitator
    from tests.test_imitator import saturation_recording

    pairs = make_pairs(saturation_recording(0.5), test_fraction=0.25, seed=0)
    (tmp_path / IMITATOR_CHECKPOINT).write_bytes(b"truncated")
    with pytest.raises(TrainingError, match="not a readable imitator training checkpoint") as err:
        train_imitator(pairs, ImitatorConfig(epochs=2), n_sat=1, n_lin=0, out_dir=tmp_path,
                       progress=False)
    assert str(tmp_path / IMITATOR_CHECKPOINT) in str(err.value)
