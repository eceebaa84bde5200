"""Free-run fine-tuning of a delay-mode imitator (training/free_run.py) on the integrating
limited link of tests/test_imitator.py (phi integrates a limited first-order speed, only phi
measured): the free run improves, the training is deterministic and a second call with the same
inputs loads the saved file."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from cosim.errors import TrainingError  # noqa: E402
from cosim.recording import make_pairs  # noqa: E402
from cosim.scenario import ImitatorConfig  # noqa: E402
from cosim.training.fidelity import evaluate_imitator  # noqa: E402
from cosim.training.free_run import FREE_RUN_NAME, fine_tune_free_run  # noqa: E402
from cosim.training.imitator import train_imitator  # noqa: E402

from tests.test_imitator import integrator_recording  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def one_step(tmp_path_factory):
    rec = integrator_recording()
    pairs = make_pairs(rec, mode="delay", n_delay=2, test_fraction=0.25, seed=0)
    # a short one-step fit without skip: its free run drifts, which the fine-tuning corrects
    cfg = ImitatorConfig(mode="delay", hidden=(12,), epochs=15, batch_size=256,
                         difference=True, lbfgs=False)
    res = train_imitator(pairs, cfg, n_sat=1, n_lin=1,
                         out_dir=tmp_path_factory.mktemp("one-step"), progress=False)
    return rec, pairs, res


def test_free_run_fine_tuning_cuts_the_free_run_error(one_step):
    rec, pairs, res = one_step
    before = evaluate_imitator(res.model, rec, pairs.test_runs)["worst_free_run"]
    tuned = fine_tune_free_run(res, rec, pairs.train_runs, steps=30, iterations=150, seed=0)
    after = evaluate_imitator(tuned.model, rec, pairs.test_runs)["worst_free_run"]
    assert tuned.path.name == FREE_RUN_NAME and tuned.path.parent == res.path.parent
    # measured: 0.051 -> 0.033; a loose bound for a 150-batch fine-tuning
    assert after < 0.8 * before, (before, after)
    loss = tuned.metrics["free_run_loss"]
    assert loss[1] < loss[0]


def test_free_run_fine_tuning_is_deterministic_and_reused(one_step):
    rec, pairs, res = one_step
    first = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=3)
    data = first.path.read_bytes()
    again = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=3)
    assert again.metrics["free_run_time_s"] == 0.0 and again.path.read_bytes() == data
    first.path.unlink()
    retrained = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=3)
    assert retrained.path.read_bytes() == data  # the same inputs give the same bytes
    other = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=4)
    assert other.path.read_bytes() != data


def test_free_run_fine_tuning_refuses_what_it_cannot_roll_out(one_step):
    rec, pairs, res = one_step
    with pytest.raises(TrainingError, match="steps and iterations"):
        fine_tune_free_run(res, rec, pairs.train_runs, steps=0, iterations=10)
    with pytest.raises(TrainingError, match="at least"):
        fine_tune_free_run(res, rec, pairs.train_runs, steps=10_000, iterations=10)


def test_the_whole_run_stage_trains_on_whole_runs_and_keys_its_file(one_step):
    rec, pairs, res = one_step
    short = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=5)
    data = short.path.read_bytes()
    both = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=5,
                              whole_iterations=30)
    assert both.path.read_bytes() != data and both.metrics["free_run_whole_iterations"] == 30
    assert "free_run_whole_iterations" not in short.metrics
    loss = both.metrics["free_run_whole_loss"]
    assert loss[1] < loss[0]  # measured on the whole runs: it falls within 30 batches
    again = fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20, seed=5,
                               whole_iterations=30)
    assert again.metrics["free_run_time_s"] == 0.0  # the same key: loaded, not trained
    with pytest.raises(TrainingError, match="whole_iterations"):
        fine_tune_free_run(res, rec, pairs.train_runs, steps=10, iterations=20,
                           whole_iterations=-1)
