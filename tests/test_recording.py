"""Recordings: pairs, split, dataset file and coverage plot on hand-made recordings built from known
difference equations; excitation runs on our plant FMUs."""

import os

import numpy as np
import pytest

from cosim.errors import DatasetError
from cosim.recording import (Recording, Run, load_recording, make_pairs, plot_coverage, save_recording,
                             split_runs)
from cosim.signals import SignalSpec

TS = 0.01


def _step_limited(x, u):
    """A limited first-order link and an integrator: x1' clipped to [-1, 1], x2 sums x1."""
    return np.array([np.clip(0.9 * x[0] + 0.2 * u[0], -1.0, 1.0), x[1] + TS * x[0]])


def _hand_run(spec, n=60):
    u = spec.sample(n * TS, TS)[:, None]
    x = np.zeros((n + 1, 2))
    for k in range(n):
        x[k + 1] = _step_limited(x[k], u[k])
    active = (np.abs(x[:, :1]) >= 1.0)
    category = "x1_limited" if active.any() else "none"
    return Run(t=np.arange(n + 1) * TS, u=u, x=x, y=x[:, :1].copy(), active=active, category=category,
               signal=spec.to_dict())


def _hand_recording(amplitudes=(0.5, 0.8, 1.0, 3.0, 4.0, 6.0, 8.0, 0.2, 0.3, 5.0, 7.0, 9.0)):
    runs = tuple(_hand_run(SignalSpec("sine" if i % 2 else "meander", a, 2.0 + i, 0.0))
                 for i, a in enumerate(amplitudes))
    return Recording(runs=runs, input_names=("u",), state_names=("x1", "x2"), output_names=("x1",),
                     limiter_names=("x1_limited",), ts=TS,
                     meta={"limiters": [{"name": "x1_limited", "variable": "x1", "lower": -1.0,
                                         "upper": 1.0, "activity": ""}]})


def test_hand_recording_has_both_categories():
    cats = [r.category for r in _hand_recording().runs]
    assert cats.count("none") >= 2 and cats.count("x1_limited") >= 2


def test_state_pairs_are_successors_under_the_input():
    rec = _hand_recording()
    pairs = make_pairs(rec, mode="state", test_fraction=0.25, seed=0)
    assert pairs.input_names == ("x1", "x2", "u") and pairs.output_names == ("x1", "x2")
    n = len(rec.runs[0].u)
    assert pairs.x_train.shape == (n * len(pairs.train_runs), 3)
    assert pairs.y_train.shape == (n * len(pairs.train_runs), 2)
    assert pairs.x_test.shape == (n * len(pairs.test_runs), 3)
    for xs, ys in ((pairs.x_train, pairs.y_train), (pairs.x_test, pairs.y_test)):
        expected = np.array([_step_limited(row[:2], row[2:]) for row in xs])
        # the same floating-point operations as the recording: equal to the last bit
        np.testing.assert_array_equal(ys, expected)
    # and the first pair of the first training run is (x[0], u[0]) -> x[1] of that very run
    first = rec.runs[pairs.train_runs[0]]
    np.testing.assert_array_equal(pairs.x_train[0], np.r_[first.x[0], first.u[0]])
    np.testing.assert_array_equal(pairs.y_train[0], first.x[1])


def _arx_recording(n_runs=6, n=40):
    """y[k+1] = 1.5 y[k] - 0.7 y[k-1] + 0.3 u[k] + 0.1 u[k-1], from rest (y[-1] = u[-1] = 0)."""
    rng = np.random.default_rng(7)
    runs = []
    for i in range(n_runs):
        u = rng.uniform(-1, 1, (n, 1))
        y = np.zeros(n + 1)
        for k in range(n):
            y_prev = y[k - 1] if k else 0.0
            u_prev = u[k - 1, 0] if k else 0.0
            y[k + 1] = 1.5 * y[k] - 0.7 * y_prev + 0.3 * u[k, 0] + 0.1 * u_prev
        x = np.c_[y, np.r_[0.0, y[:-1]]]
        runs.append(Run(t=np.arange(n + 1) * TS, u=u, x=x, y=y[:, None], active=np.zeros((n + 1, 0), bool),
                        category="none" if i % 2 else "other", signal={}))
    return Recording(runs=tuple(runs), input_names=("u",), state_names=("y", "y_prev"),
                     output_names=("y",), limiter_names=(), ts=TS)


def test_delay_pairs_follow_the_difference_equation():
    rec = _arx_recording()
    pairs = make_pairs(rec, mode="delay", n_delay=2, test_fraction=0.3, seed=1)
    assert pairs.input_names == ("u[k]", "u[k-1]", "y[k]", "y[k-1]") and pairs.output_names == ("y",)
    n = len(rec.runs[0].u)
    assert pairs.x_train.shape == ((n - 1) * len(pairs.train_runs), 4)
    col = {name: i for i, name in enumerate(pairs.input_names)}
    for xs, ys in ((pairs.x_train, pairs.y_train), (pairs.x_test, pairs.y_test)):
        predicted = (1.5 * xs[:, col["y[k]"]] - 0.7 * xs[:, col["y[k-1]"]] + 0.3 * xs[:, col["u[k]"]]
                     + 0.1 * xs[:, col["u[k-1]"]])
        # rounding of the recursion in another association order: a few ulps of |y| <~ 3
        np.testing.assert_allclose(ys[:, 0], predicted, rtol=0, atol=1e-13)
    # default n is n_x = 2
    assert make_pairs(rec, mode="delay").input_names == pairs.input_names
    three = make_pairs(rec, mode="delay", n_delay=3)
    assert three.x_train.shape[1] == 6 and three.x_train.shape[0] == (n - 2) * len(three.train_runs)


def test_split_by_run_is_disjoint_and_stratified():
    cats = ["none"] * 10 + ["a"] * 5 + ["all"] * 2 + ["lonely"]
    train, test = split_runs(cats, test_fraction=0.1, seed=3)
    assert set(train).isdisjoint(test) and sorted(train + test) == list(range(len(cats)))
    test_cats = [cats[i] for i in test]
    # round(0.1 * n) but at least one test run per category with 2 or more runs, none from "lonely"
    assert sorted(test_cats) == ["a", "all", "none"]
    assert split_runs(cats, 0.1, seed=3) == (train, test)
    assert split_runs(cats, 0.1, seed=4) != (train, test)
    assert len(split_runs(["none"] * 30, 0.1, 0)[1]) == 3


def test_pairs_never_share_a_run_between_parts():
    rec = _hand_recording()
    pairs = make_pairs(rec, test_fraction=0.2, seed=2)
    assert set(pairs.train_runs).isdisjoint(pairs.test_runs)
    assert set(pairs.train_runs) | set(pairs.test_runs) == set(range(len(rec.runs)))
    assert {rec.runs[i].category for i in pairs.test_runs} == {"none", "x1_limited"}
    # every test row comes from a test run: rows of a training run never match a test row
    train_rows = {tuple(r) for r in pairs.x_train if np.any(r[2:] != 0)}
    assert not any(tuple(r) in train_rows for r in pairs.x_test)
    assert list(pairs.category_test) == [c for i in pairs.test_runs for c in [rec.runs[i].category] * 60]


def test_pairs_reject_bad_arguments():
    rec = _hand_recording()
    with pytest.raises(DatasetError, match="mode"):
        make_pairs(rec, mode="recurrent")
    with pytest.raises(DatasetError, match="n_delay"):
        make_pairs(rec, mode="delay", n_delay=0)
    with pytest.raises(DatasetError, match="test_fraction"):
        make_pairs(rec, test_fraction=1.0)


def test_save_and_load_round_trip(tmp_path):
    rec = _hand_recording()
    path = save_recording(rec, tmp_path / "sub" / "rec.npz")
    back = load_recording(path)
    assert back.state_names == rec.state_names and back.limiter_names == rec.limiter_names
    assert back.ts == rec.ts and len(back.runs) == len(rec.runs)
    for a, b in zip(rec.runs, back.runs):
        for name in ("t", "u", "x", "y", "active"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.category == b.category and a.signal == b.signal
    assert os.listdir(tmp_path / "sub") == ["rec.npz"]  # no temporary left behind


def test_load_rejects_missing_and_damaged_files(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_recording(tmp_path / "nothing.npz")
    path = save_recording(_hand_recording(), tmp_path / "rec.npz")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="cut.npz"):
        load_recording(tmp_path / "cut.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(DatasetError, match="other.npz"):
        load_recording(tmp_path / "other.npz")


def test_interrupted_save_leaves_the_old_file(tmp_path, monkeypatch):
    path = save_recording(_hand_recording((0.5, 3.0)), tmp_path / "rec.npz")
    before = path.read_bytes()

    def fail(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", fail)
    with pytest.raises(KeyboardInterrupt):
        save_recording(_hand_recording(), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["rec.npz"]


def test_coverage_plot_is_a_png(tmp_path):
    out = plot_coverage(_hand_recording(), tmp_path / "coverage.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert os.listdir(tmp_path) == ["coverage.png"]
