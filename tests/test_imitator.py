"""Imitator model, training, checkpoints, structure search and fidelity.

Data: the SaturationLink T x' = k u - x, |x| <= D (plants.md section 1) under ZOH input. Its limited
solution over one step is exactly clip(a x + k (1 - a) u, -D, D) with a = exp(-ts/T) (the free
solution is monotone towards k u, so it crosses the bound at most once and stays there), which
gives an analytic recording to train and judge on, independent of the code under test.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cosim.errors import TrainingError
from cosim.recording import Recording, Run, make_pairs
from cosim.scenario import ImitatorConfig
from cosim.training.fidelity import (
    evaluate_imitator,
    fit_imitator,
    plot_fidelity,
    search_structure,
    simulate_imitator,
)
from cosim.training.exact import exact_first_order
from cosim.training.imitator import (
    CHECKPOINT_NAME,
    Imitator,
    load_imitator,
    train_imitator,
)
from cosim.training.structure import Structure

K, T, D, TS = 2.0, 0.1, 1.0, 0.01
A = math.exp(-TS / T)
B = K * (1 - A)


def limited_step(x: float, u: float) -> float:
    return min(max(A * x + B * u, -D), D)


def saturation_recording(duration: float = 2.0) -> Recording:
    """Sines and meanders, 4 amplitudes x 4 frequencies: half the runs stay below the limit."""
    n = int(round(duration / TS))
    t = np.arange(n + 1) * TS
    runs = []
    for kind in ("sine", "meander"):
        for amp in (0.2, 0.4, 0.8, 1.0):
            for freq in (0.5, 1.0, 2.0, 5.0):
                s = np.sin(2 * np.pi * freq * t[:-1])
                u = amp * (s if kind == "sine" else np.where(s >= 0, 1.0, -1.0))
                x = np.zeros(n + 1)
                for k in range(n):
                    x[k + 1] = limited_step(x[k], u[k])
                active = (np.abs(x) >= D)[:, None]
                runs.append(Run(t=t, u=u[:, None], x=x[:, None], y=x[:, None], active=active,
                                category="sat" if active.any() else "none",
                                signal={"kind": kind, "amplitude": amp, "frequency": freq}))
    meta = {"ts": TS, "scenario_hash": "test-hash",
            "limiters": [{"name": "sat", "variable": "x", "lower": -D, "upper": D}]}
    return Recording(runs=tuple(runs), input_names=("u",), state_names=("x",), output_names=("x",),
                     limiter_names=("sat",), ts=TS, meta=meta)


@pytest.fixture(scope="module")
def recording() -> Recording:
    return saturation_recording()


@pytest.fixture(scope="module")
def pairs(recording):
    return make_pairs(recording, test_fraction=0.25, seed=0)


SHORT = ImitatorConfig(epochs=8, batch_size=256, patience=100, lbfgs=True)


def states_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_forward_is_physical_with_normalization_inside(dtype):
    s = Structure(mode="state", n_state=2, n_input=1, n_output=2, hidden=(6,), residual=True)
    model = Imitator(s, dtype=dtype)
    td = torch.float32 if dtype == "float32" else torch.float64
    with torch.no_grad():
        for layer in model.layers():
            layer.weight.zero_()
            layer.bias.zero_()
        model.output_shift.copy_(torch.tensor([0.5, -1.0]))
        model.output_scale.copy_(torch.tensor([2.0, 3.0]))
    state, u = torch.tensor([[1.0, 2.0], [3.0, 4.0], [0.0, 0.0]], dtype=td), torch.ones(3, 1, dtype=td)
    out = model(state, u)
    assert out.shape == (3, 2) and out.dtype == td
    # a zero network predicts the mean increment: next = state + output_shift
    assert torch.allclose(out, state + torch.tensor([0.5, -1.0], dtype=td))


def test_minimal_structure_reaches_target_on_held_out_runs(recording, pairs, tmp_path):
    res = train_imitator(pairs, ImitatorConfig(epochs=60, batch_size=256), n_sat=1, n_lin=0,
                         out_dir=tmp_path, meta=recording.meta, progress=False)
    assert res.metrics["structure"] == "2-4-1"  # eq. 7: 4 n_sat neurons
    ev = evaluate_imitator(res.model, recording, pairs.test_runs)
    assert set(ev["categories"]) == {"none", "sat"}, "held-out runs at and below the limit"
    # stated target: free-run NRMSE <= 0.1 % of the range for every held-out category; the limited
    # linear link is exactly representable with 4 ReLUs, so float64 training reaches far below it
    assert ev["worst_free_run"] <= 1e-3
    assert ev["worst_one_step"] <= 1e-4


def test_same_seed_same_result_other_seed_other_result(pairs, tmp_path):
    cfg = dataclasses.replace(SHORT, epochs=4, lbfgs=False)
    a = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "a", seed=3,
                       progress=False, init="random")
    b = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "b", seed=3,
                       progress=False, init="random")
    c = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "c", seed=4,
                       progress=False, init="random")
    assert states_equal(a.model, b.model)
    assert [h["train_loss"] for h in a.history] == [h["train_loss"] for h in b.history]
    assert not states_equal(a.model, c.model)


def test_training_from_a_given_imitator_keeps_its_normalization(recording, pairs, tmp_path):
    cfg = dataclasses.replace(SHORT, epochs=4, lbfgs=False)
    first = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "first", seed=3,
                           progress=False, init="random").model
    # other data (a 10 % higher gain): a refit would move every scale, fine-tuning keeps them
    changed = dataclasses.replace(pairs, y_train=pairs.y_train * 1.1, y_test=pairs.y_test * 1.1)
    tuned = train_imitator(changed, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "tuned", seed=3,
                           progress=False, init=first)
    buffers = dict(first.named_buffers())
    for name, value in tuned.model.named_buffers():
        assert torch.equal(value, buffers[name]), name
    assert tuned.metrics["init"] == "given"
    assert tuned.metrics["test_loss"] < tuned.metrics["initial_test_loss"]
    # another start with the same data, config and seed is another training, not the cached one
    other = train_imitator(changed, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "tuned", seed=3,
                           progress=False, init=tuned.model)
    # the same weights on the same test part: equal but for float summation order
    assert other.metrics["initial_test_loss"] == pytest.approx(tuned.metrics["test_loss"], rel=1e-12)
    assert not states_equal(other.model, tuned.model)


class Interrupt(Exception):
    pass


def test_interrupted_training_resumes_to_the_same_result(pairs, tmp_path):
    cfg = dataclasses.replace(SHORT, epochs=10)
    full = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "full", seed=1,
                          progress=False, init="random")

    def stop_at_4(epoch, record):
        if epoch == 4:
            raise Interrupt

    with pytest.raises(Interrupt):
        train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "cut", seed=1,
                       progress=False, init="random", callback=stop_at_4)
    assert (tmp_path / "cut" / CHECKPOINT_NAME).is_file()
    resumed = train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "cut", seed=1,
                             progress=False, init="random")
    assert resumed.metrics["resumed_from"] == 4
    # same epochs in the same order with the same optimizer state: bit for bit the same weights
    assert states_equal(full.model, resumed.model)
    assert [h["test_loss"] for h in full.history] == [h["test_loss"] for h in resumed.history]
    assert not (tmp_path / "cut" / CHECKPOINT_NAME).exists()


def test_checkpoint_describes_itself_and_is_reused(recording, pairs, tmp_path):
    res = train_imitator(pairs, SHORT, n_sat=1, n_lin=0, out_dir=tmp_path, seed=0,
                         meta=recording.meta, progress=False)
    ckpt = torch.load(res.path, weights_only=True)
    for key in ("structure", "model", "config", "seed", "scenario_hash", "versions", "names",
                "meta", "epoch", "metrics", "history", "data_hash"):
        assert key in ckpt, key
    assert ckpt["scenario_hash"] == "test-hash" and ckpt["meta"]["ts"] == TS
    assert ckpt["names"] == {"state": ["x"], "input": ["u"], "output": ["x"]}
    loaded = load_imitator(res.path)
    x, u = torch.linspace(-1, 1, 7, dtype=torch.float64)[:, None], torch.full((7, 1), 0.7, dtype=torch.float64)
    assert torch.equal(loaded(x, u), res.model(x, u))
    assert loaded.info["ts"] == TS

    def must_not_train(epoch, record):
        raise AssertionError("a finished training with the same inputs is not redone")

    again = train_imitator(pairs, SHORT, n_sat=1, n_lin=0, out_dir=tmp_path, seed=0,
                           meta=recording.meta, progress=False, callback=must_not_train)
    # the same metrics, but no training time: wall times are not kept in checkpoints
    assert again.metrics == {**res.metrics, "train_time_s": 0.0}
    calls = []
    train_imitator(pairs, dataclasses.replace(SHORT, learning_rate=1e-3), n_sat=1, n_lin=0,
                   out_dir=tmp_path, seed=0, meta=recording.meta, progress=False,
                   callback=lambda e, r: calls.append(e))
    assert calls, "a changed configuration trains anew"


def test_evaluate_matches_hand_computed_errors(recording):
    # the exact network with an output offset c: every one-step error is exactly c
    c = 1e-3
    model = exact_first_order(-A, B, -D, D)
    with torch.no_grad():
        model.layers()[-1].bias.fill_(c)
    runs = [0, 20]
    ev = evaluate_imitator(model, recording, runs)
    rng = np.ptp(np.concatenate([r.x[:, 0] for r in recording.runs]))
    assert rng == pytest.approx(2 * D)
    for i in runs:
        run = recording.runs[i]
        cat = ev["categories"][run.category]
        # float64 rounding of the offset and the clip
        assert cat["one_step"]["x"] == pytest.approx(c / rng, rel=1e-9)
        x = np.zeros(len(run.u) + 1)
        for k, uk in enumerate(run.u[:, 0]):
            x[k + 1] = limited_step(x[k], uk) + c
        ref = np.sqrt(np.mean((x[1:] - run.x[1:, 0]) ** 2)) / rng
        assert cat["free_run"]["x"] == pytest.approx(ref, rel=1e-9)
    free = simulate_imitator(model, np.zeros((1, 1)), recording.runs[0].u[None])
    assert free.shape == (1, len(recording.runs[0].u) + 1, 1)


def test_search_grows_until_the_target(recording, pairs, tmp_path):
    cfg = dataclasses.replace(SHORT, epochs=3, lbfgs=False)
    unmet = search_structure(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "a", target=0.0,
                             recording=recording, steps=1, meta=recording.meta, progress=False)
    assert [row["structure"] for row in unmet.table] == ["2-4-1", "2-8-1"]
    assert not unmet.met and all(not row["meets"] for row in unmet.table)
    met = search_structure(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "b", target=1e-3,
                           recording=recording, steps=3, meta=recording.meta, progress=False)
    assert met.met and len(met.table) == 1 and met.table[0]["free_run_nrmse_max"] <= 1e-3


def test_a_search_from_a_later_step_trains_the_same_structures_from_there(recording, pairs,
                                                                           tmp_path):
    # search_from skips structures known to miss: the grown ones stay those from eq. 7, and each
    # one's training depends only on the pairs, the config and the seed, so it is the same network
    cfg = dataclasses.replace(SHORT, epochs=3, lbfgs=False)
    full = search_structure(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "a", target=0.0,
                            recording=recording, steps=2, meta=recording.meta, progress=False)
    later = search_structure(pairs, dataclasses.replace(cfg, search_from=1), n_sat=1, n_lin=0,
                             out_dir=tmp_path / "b", target=0.0, recording=recording, steps=2,
                             meta=recording.meta, progress=False)
    assert [r["structure"] for r in full.table] == ["2-4-1", "2-8-1", "2-8-8-1"]
    assert [r["structure"] for r in later.table] == ["2-8-1", "2-8-8-1"]
    assert [r["error"] for r in later.table] == [r["error"] for r in full.table[1:]]
    for step in (1, 2):
        assert states_equal(load_imitator(tmp_path / "b" / f"search-{step}"),
                            load_imitator(tmp_path / "a" / f"search-{step}"))
    assert not (tmp_path / "b" / "search-0").exists()


def test_a_search_with_the_next_structure_in_a_worker_is_the_same_search(recording, pairs,
                                                                         tmp_path):
    # the worker trains on one thread from the same pairs, config and seed: the same bytes; a
    # structure that meets the target stops the worker and leaves no folder of the next one
    cfg = dataclasses.replace(SHORT, epochs=3, lbfgs=False)
    runs = {w: search_structure(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / f"w{w}",
                                target=0.0, recording=recording, steps=2, meta=recording.meta,
                                progress=False, workers=w) for w in (1, 2)}
    assert [r["error"] for r in runs[2].table] == [r["error"] for r in runs[1].table]
    assert len(runs[2].table) == 3
    for step in (0, 1, 2):
        assert ((tmp_path / "w2" / f"search-{step}" / "imitator.pt").read_bytes()
                == (tmp_path / "w1" / f"search-{step}" / "imitator.pt").read_bytes())
    met = search_structure(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / "met", target=1e-3,
                           recording=recording, steps=2, meta=recording.meta, progress=False,
                           workers=2)
    assert met.met and len(met.table) == 1
    assert sorted(p.name for p in (tmp_path / "met").iterdir()) == ["search-0"]


def test_train_with_search_keeps_the_chosen_network(recording, pairs, tmp_path):
    cfg = dataclasses.replace(SHORT, epochs=3, lbfgs=False, search=True, search_steps=2)
    with pytest.raises(TrainingError, match="fit_imitator"):
        train_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path, progress=False)
    res = fit_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path, meta=recording.meta,
                       progress=False, recording=recording)
    assert res.path == tmp_path / "imitator.pt" and res.path.is_file()
    assert res.metrics["search_met"] and [r["structure"] for r in res.metrics["search"]] == ["2-4-1"]
    assert load_imitator(tmp_path).structure.describe() == "2-4-1"


def test_a_searched_imitator_checkpoint_is_the_same_bytes_in_another_folder(recording, pairs,
                                                                           tmp_path):
    # the search table carries each structure's run time: the stage manifest gets it, the
    # checkpoint must not (it differed between two runs of the HydraulicDrive, bench/reproducibility.py)
    cfg = dataclasses.replace(SHORT, epochs=3, lbfgs=False, search=True, search_steps=1)
    results = [fit_imitator(pairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path / where,
                            meta=recording.meta, progress=False, recording=recording)
               for where in ("a", "b/deeper")]
    assert all("train_time_s" in row for row in results[0].metrics["search"])
    assert results[0].path.read_bytes() == results[1].path.read_bytes()


def test_plot_fidelity_writes_both_figures(recording, pairs, tmp_path):
    model = exact_first_order(-A, B, -D, D)
    paths = plot_fidelity(model, recording, pairs.test_runs, tmp_path)
    assert [p.name for p in paths] == ["fidelity-linear.png", "fidelity-limiters.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_delay_mode_trains_and_runs_free(recording, tmp_path):
    dpairs = make_pairs(recording, mode="delay", n_delay=1, test_fraction=0.25, seed=0)
    cfg = ImitatorConfig(mode="delay", hidden=(8,), epochs=30, batch_size=256)
    res = train_imitator(dpairs, cfg, n_sat=1, n_lin=0, out_dir=tmp_path, progress=False)
    assert res.metrics["structure"] == "2-8-1"
    ev = evaluate_imitator(res.model, recording, dpairs.test_runs)
    # a first-order link in delay form is the same map as in state form; a loose bound, since
    # delay mode starts from random weights
    assert ev["worst_one_step"] <= 0.05


def test_training_errors_name_the_problem(pairs, tmp_path):
    with pytest.raises(TrainingError, match="delay"):
        train_imitator(pairs, ImitatorConfig(mode="delay"), n_sat=1, n_lin=0, out_dir=tmp_path,
                       progress=False)
    with pytest.raises(TrainingError, match="not found"):
        load_imitator(tmp_path / "nothing.pt")


def integrator_recording(duration: float = 2.0) -> Recording:
    """An angle that integrates the limited first-order speed of ``limited_step``: phi[k+1] =
    phi[k] + TS v[k], only phi measured (the HydraulicDrive's shape, in small)."""
    n = int(round(duration / TS))
    t = np.arange(n + 1) * TS
    runs = []
    for amp in (0.3, 1.0):
        for freq in (0.5, 1.0, 2.0, 5.0):
            s = np.sin(2 * np.pi * freq * t[:-1])
            u = amp * np.where(s >= 0, 1.0, -1.0)
            v, phi = np.zeros(n + 1), np.zeros(n + 1)
            for k in range(n):
                v[k + 1] = limited_step(v[k], u[k])
                phi[k + 1] = phi[k] + TS * v[k]
            x = np.stack([v, phi], axis=1)
            active = (np.abs(v) >= D)[:, None]
            runs.append(Run(t=t, u=u[:, None], x=x, y=phi[:, None], active=active,
                            category="sat" if active.any() else "none",
                            signal={"kind": "meander", "amplitude": amp, "frequency": freq}))
    return Recording(runs=tuple(runs), input_names=("u",), state_names=("v", "phi"),
                     output_names=("phi",), limiter_names=("sat",), ts=TS,
                     meta={"ts": TS, "scenario_hash": "test-hash"})


@pytest.mark.parametrize("skip", [False, True])
def test_difference_imitator_is_the_same_at_every_level(tmp_path, skip):
    rec = integrator_recording()
    dpairs = make_pairs(rec, mode="delay", n_delay=2, test_fraction=0.25, seed=0)
    cfg = ImitatorConfig(mode="delay", hidden=(12,), epochs=60, batch_size=256, difference=True,
                         skip=skip)
    res = train_imitator(dpairs, cfg, n_sat=1, n_lin=1, out_dir=tmp_path, progress=False)
    model = res.model
    # 2 phi samples read as their 1 difference, with the 2 inputs
    assert model.structure.difference and model.layers()[0].in_features == 3
    assert load_imitator(res.path).structure.difference
    ev = evaluate_imitator(model, rec, dpairs.test_runs)
    if skip:
        # off the limit the plant is linear in the difference and the inputs: the linear part
        # alone predicts the runs without limits to rounding (1e-9 of phi's range of ~0.25)
        with torch.no_grad():
            f = torch.cat([model.state_features(s_all := torch.as_tensor(
                dpairs.x_train[:, 2:])), torch.as_tensor(dpairs.x_train[:, :2])], dim=1)
            pred = s_all[:, :1] + f @ model.skip_weight.T + model.skip_bias
        free = dpairs.category_train == "none"
        assert np.abs(pred.numpy()[free] - dpairs.y_train[free]).max() <= 1e-9
        # at rest with no input the prediction is rest (pin_rest), to rounding
        rest = torch.zeros(1, 2, dtype=torch.float64)
        with torch.no_grad():
            assert abs(float(model(rest, rest)[0, 0])) <= 1e-15
    # phi[k+1] - phi[k] = TS v[k] and v is a function of the difference and u[k-1] off the
    # limit: a loose bound for a 60-epoch fit (the range of phi is about 0.25)
    assert ev["worst_one_step"] <= 0.01
    s = torch.as_tensor(dpairs.x_test[:50, 2:])
    u = torch.as_tensor(dpairs.x_test[:50, :2])
    with torch.no_grad():
        shifted = model(s + 100.0, u) - 100.0
        # translation invariance is exact up to rounding of 100 + phi (1e-14 relative to 100)
        assert torch.allclose(shifted, model(s, u), rtol=0, atol=1e-10)


def test_difference_needs_the_delay_mode_and_the_increment():
    from cosim.errors import ScenarioError

    with pytest.raises(ScenarioError, match="difference"):
        Structure(mode="state", n_state=2, n_input=1, n_output=2, hidden=(4,), difference=True)
    with pytest.raises(ScenarioError, match="difference"):
        Structure(mode="delay", n_state=2, n_input=2, n_output=1, hidden=(4,), residual=False,
                  difference=True)
