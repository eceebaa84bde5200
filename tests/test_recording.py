"""Recordings: pairs, split, dataset file and coverage plot on hand-made recordings built from known
difference equations; excitation runs on our plant FMUs."""

import concurrent.futures as cf
import dataclasses
import os

import numpy as np
import pytest

from cosim.errors import DatasetError, FMUError, ScenarioError
from cosim.recording import (BalanceWarning, Recording, Run, format_balance, load_recording, make_pairs,
                             plot_coverage, record_excitation, save_recording, split_runs)
from cosim.scenario import ExcitationConfig, Limiter, PlantConfig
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

    monkeypatch.setattr(np.lib.format, "write_array", fail)
    with pytest.raises(KeyboardInterrupt):
        save_recording(_hand_recording(), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["rec.npz"]


def test_coverage_plot_is_a_png(tmp_path):
    out = plot_coverage(_hand_recording(), tmp_path / "coverage.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert os.listdir(tmp_path) == ["coverage.png"]


# ---------------------------------------------------------------------------------------------
# Excitation runs on our plant FMUs (short runs, few of them: each test takes a second or two)

HYDRAULIC = PlantConfig(
    fmu="HydraulicDrive", inputs=("u",), states=("gamma", "p", "omega", "phi"), outputs=("phi",),
    input_min=(-10.0,), input_max=(10.0,), ts=0.01,
    limiters=(Limiter("cradle", "gamma", -0.3, 0.3, "gamma_limited"),
              Limiter("relief", "p", -20.0, 20.0, "p_limited")))
SATURATION = PlantConfig(
    fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",), input_min=(-1.0,),
    input_max=(1.0,), ts=0.01, limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))


class _RefusingExecutor(cf.Executor):
    """Proves a recording was reused: any simulation submitted to it fails the test."""

    def submit(self, fn, *args, **kwargs):
        raise AssertionError("the recording should have been reused, not simulated")


def test_saturation_link_labels_match_the_limit(tmp_path):
    excitation = ExcitationConfig(frequencies=(1.0, 3.0), duration=1.0, runs_per_category=3, workers=2)
    rec = record_excitation(SATURATION, excitation, tmp_path / "sat.npz", progress=False)
    cats = [r.category for r in rec.runs]
    assert cats.count("none") == 3 and cats.count("sat") == 3
    for run in rec.runs:
        x = np.abs(run.x[:, 0])
        if run.category == "none":
            assert x.max() < 1.0 and not run.active.any()
        else:
            # the FMU clamps exactly: x is D to the last bit wherever the limiter is active
            assert np.all(x[run.active[:, 0]] == 1.0)
            assert np.all(x <= 1.0)
            # and it holds there: some stretch of consecutive active samples
            assert np.any(run.active[1:, 0] & run.active[:-1, 0])
        assert run.u.shape == (100, 1) and run.x.shape == (101, 1) and run.t[-1] == pytest.approx(1.0)
        assert np.all(np.abs(run.u) <= 1.0)


def test_hydraulic_drive_reaches_each_limiter_and_reports(tmp_path):
    excitation = ExcitationConfig(frequencies=(0.5, 2.0), duration=2.0, runs_per_category=2, workers=2)
    with pytest.warns(BalanceWarning, match="'cradle'.*cannot be reached alone"):
        rec = record_excitation(HYDRAULIC, excitation, tmp_path / "hd.npz", progress=False,
                                scenario_hash="abc", seed=1)
    assert any(r.active[:, 0].any() for r in rec.runs)  # the cradle limit
    assert any(r.active[:, 1].any() for r in rec.runs)  # the relief valve
    report = rec.meta["balance"]
    assert {c: v["runs"] for c, v in report["counts"].items()} == {"none": 2, "cradle": 0, "relief": 2, "all": 2}
    assert "relief always reached first" in report["unreachable"]["cradle"]
    # zero_mean = "auto" tried the zero-mean designs for the empty category, in vain here.
    assert rec.meta["selection"]["zero_mean_added"] == {
        "kinds": ["centered_meander", "doublets"], "for": ["cradle"], "filled": []}
    assert "zero-mean designs" in report["unreachable"]["cradle"]
    text = format_balance(report)
    assert "none" in text and "relief" in text and "not reachable: cradle" in text
    for run in rec.runs:  # every chosen amplitude is listed in the report
        assert f"{run.signal['amplitude']:.4g}" in text
    meta = load_recording(tmp_path / "hd.npz").meta
    assert meta["scenario_hash"] == "abc" and meta["seed"] == 1 and len(meta["fmu_sha256"]) == 64
    assert {"numpy", "fmpy", "cosim"} <= set(meta["versions"])


def test_recording_is_reused_only_for_the_same_inputs(tmp_path):
    out = tmp_path / "hd.npz"
    excitation = ExcitationConfig(signals=("meander",), frequencies=(1.0,), amplitudes=(0.2, 8.0),
                                  duration=0.5, workers=1)
    with cf.ThreadPoolExecutor(1) as pool:
        with pytest.warns(BalanceWarning):
            first = record_excitation(HYDRAULIC, excitation, out, executor=pool, progress=False)
    stamp = out.stat().st_mtime_ns
    again = record_excitation(HYDRAULIC, dataclasses.replace(excitation, workers=2), out,
                              executor=_RefusingExecutor(), progress=False)
    assert out.stat().st_mtime_ns == stamp and len(again.runs) == len(first.runs)
    np.testing.assert_array_equal(again.runs[1].x, first.runs[1].x)
    with pytest.raises(AssertionError, match="reused"):  # another seed is another recording
        record_excitation(HYDRAULIC, excitation, out, seed=5, executor=_RefusingExecutor(), progress=False)
    with pytest.raises(AssertionError, match="reused"):  # and reuse=False always records
        record_excitation(HYDRAULIC, excitation, out, reuse=False, executor=_RefusingExecutor(),
                          progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hd.npz"]


def test_bad_variable_name_lists_the_fmu_variables(tmp_path):
    plant = dataclasses.replace(HYDRAULIC, states=("gamma", "p", "omgea", "phi"))
    with pytest.raises(ScenarioError) as info:
        record_excitation(plant, ExcitationConfig(duration=0.1), tmp_path / "x.npz", progress=False)
    assert info.value.key == "plant.states[2]"
    assert "omgea" in str(info.value) and "omega" in str(info.value) and "p_limited" in str(info.value)
    assert not (tmp_path / "x.npz").exists()


def test_amplitude_beyond_the_actuator_limits_is_refused(tmp_path):
    excitation = ExcitationConfig(amplitudes=(2.0, 12.0), duration=0.1)
    with pytest.raises(ScenarioError, match=r"leaves the actuator limits") as info:
        record_excitation(HYDRAULIC, excitation, tmp_path / "x.npz", progress=False)
    assert info.value.key == "excitation.amplitudes[1]"


def test_fmu_failure_names_the_run_and_carries_the_log(tmp_path):
    # J = 0 is refused by the FMU at initialization, with a log message saying why.
    plant = dataclasses.replace(HYDRAULIC, parameters={"J": 0.0})
    excitation = ExcitationConfig(signals=("sine",), frequencies=(1.0,), amplitudes=(1.0,), duration=0.1)
    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(FMUError) as info:
        record_excitation(plant, excitation, tmp_path / "hd.npz", executor=pool, progress=False)
    message = str(info.value)
    assert "run 0 (sine amplitude 1" in message and "must be > 0" in info.value.log
    assert "hd.partial.npz" in message and not (tmp_path / "hd.npz").exists()


def test_runs_done_before_a_failure_are_kept(tmp_path, monkeypatch):
    # A failure in the middle of a recording: the runs before it must survive in the partial file.
    from cosim import excitation_runs

    real_run = excitation_runs.Simulator.run

    def failing_run(self, spec):
        if spec.amplitude == 2.0:
            raise FMUError("at t = 0.2 s", function="fmi2DoStep", status="Error", log="[Error] boom")
        return real_run(self, spec)

    monkeypatch.setattr(excitation_runs.Simulator, "run", failing_run)
    excitation = ExcitationConfig(signals=("sine",), frequencies=(1.0,), amplitudes=(1.0, 2.0, 3.0, 4.0),
                                  duration=0.2, workers=1)
    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(FMUError) as info:
        record_excitation(HYDRAULIC, excitation, tmp_path / "hd.npz", executor=pool, progress=False)
    err = info.value
    assert err.function == "fmi2DoStep" and err.log == "[Error] boom"
    partial = load_recording(tmp_path / "hd.partial.npz")
    assert partial.meta["partial"] is True
    # The seeded order is 3, 1, 2, 4 (one run per chunk, one thread): 3 and 1 ran before the
    # failure; 4 may have started before the cancellation arrived.
    kept = {r.signal["amplitude"] for r in partial.runs}
    assert {3.0, 1.0} <= kept and 2.0 not in kept
    assert "amplitude 2 " in str(err) and f"the {len(kept)} runs done are kept in" in str(err)
    assert not (tmp_path / "hd.npz").exists()


def test_model_exchange_agrees_with_co_simulation(tmp_path):
    # Bounds detection (no activity output) on the ME run; CVode against the FMU's own CS solver.
    plant = dataclasses.replace(HYDRAULIC, limiters=(Limiter("cradle", "gamma", -0.3, 0.3),
                                                     Limiter("relief", "p", -20.0, 20.0)))
    excitation = ExcitationConfig(signals=("sine",), frequencies=(1.0,), amplitudes=(0.2, 2.0, 8.0), duration=1.0)
    with cf.ThreadPoolExecutor(1) as pool, pytest.warns(BalanceWarning, match="'cradle': empty"):
        cs = record_excitation(plant, excitation, tmp_path / "cs.npz", executor=pool, progress=False)
        me = record_excitation(plant, dataclasses.replace(excitation, interface="me"), tmp_path / "me.npz",
                               executor=pool, progress=False)
    assert [r.category for r in cs.runs] == [r.category for r in me.runs]
    assert {r.category for r in cs.runs} == {"none", "relief", "all"}
    for a, b in zip(cs.runs, me.runs):
        # CVode at rtol 1e-8 against the FMU's fixed-step RK4 (its solver_step default): the
        # difference is RK4's truncation error, seen at 1e-5 of each state's range; allow 1e-4.
        scale = np.abs(a.x).max(axis=0)
        np.testing.assert_allclose(b.x / scale, a.x / scale, rtol=0, atol=1e-4)


def test_fmi3_records_the_same_runs_as_fmi2(tmp_path):
    excitation = ExcitationConfig(signals=("sine",), frequencies=(1.0,), amplitudes=(0.2, 8.0), duration=1.0)
    with cf.ThreadPoolExecutor(1) as pool, pytest.warns(BalanceWarning):
        two = record_excitation(HYDRAULIC, excitation, tmp_path / "two.npz", executor=pool, progress=False)
        three = record_excitation(dataclasses.replace(HYDRAULIC, fmi_version=3), excitation,
                                  tmp_path / "three.npz", executor=pool, progress=False)
    assert three.meta["fmi_version"] == 3 and three.meta["fmu_sha256"] != two.meta["fmu_sha256"]
    for a, b in zip(two.runs, three.runs):
        # the same C model and solver behind both wrappers: identical to the last bit
        np.testing.assert_array_equal(a.x, b.x)
        assert a.category == b.category


def test_nothing_to_record_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError) as info:
        record_excitation(SATURATION, ExcitationConfig(runs_per_category=0, duration=0.1), tmp_path / "x.npz",
                          executor=_RefusingExecutor(), progress=False)
    assert info.value.key == "excitation.runs_per_category"


def test_pairs_take_an_explicit_split():
    rec = _hand_recording()
    pairs = make_pairs(rec, mode="state", split=([0, 2, 3], [1]))
    assert pairs.train_runs == (0, 2, 3) and pairs.test_runs == (1,)
    n = len(rec.runs[0].u)
    np.testing.assert_array_equal(pairs.x_test[:, :2], rec.runs[1].x[:-1])
    assert len(pairs.x_train) == 3 * n


def test_closed_loop_runs_carry_the_dither_and_the_category_rule(tmp_path):
    from cosim.plants import resolve_fmu
    from cosim.recording import record_closed_loop

    fmu = resolve_fmu("SaturationLink", 2)
    gain = 0.5

    def controller(x):
        return -gain * x

    x0s = np.array([[0.9], [-0.5], [0.0]])
    runs = record_closed_loop(fmu, SATURATION, controller, x0s, 0.5, dither=0.3, dither_hold=0.05,
                              seed=3, chunk=2)
    plain = record_closed_loop(fmu, SATURATION, controller, x0s, 0.5, chunk=2)
    assert [r.signal["kind"] for r in runs] == ["closed_loop"] * 3
    for run, ref, x0 in zip(runs, plain, x0s):
        np.testing.assert_array_equal(run.x[0], x0)
        # the input the FMU got minus the controller's own value at the state it read: the dither,
        # within +-0.3 of the half range 1, one level per 5 samples
        d = run.u[:, 0] + gain * run.x[:-1, 0]
        assert np.all(np.abs(d) <= 0.3) and np.ptp(d) > 0.05
        np.testing.assert_allclose(d.reshape(-1, 5), d.reshape(-1, 5)[:, :1].repeat(5, axis=1),
                                   atol=1e-12)  # the clip is never reached here: |u| <= 0.75
        np.testing.assert_allclose(ref.u[:, 0], -gain * ref.x[:-1, 0], rtol=0, atol=0)
        # the category rule: the FMU's limiter output never fired (|x| < 1 throughout)
        assert run.category == ("sat" if np.any(np.abs(run.x) >= 1.0) else "none")
