"""Categories, the bisection of limiter thresholds and the amplitude plan, on known reach functions."""

import math

import numpy as np
import pytest

from cosim.categories import (THRESHOLD_RTOL, balance_report, category_counts, expected_categories,
                              find_thresholds, format_balance, name_category, plan_amplitudes)
from cosim.recording import Recording, Run
from cosim.signals import SignalSpec


def test_category_names():
    names = ("cradle", "relief")
    assert name_category([False, False], names) == "none"
    assert name_category([True, False], names) == "cradle"
    assert name_category([False, True], names) == "relief"
    assert name_category([True, True], names) == "all"
    assert name_category([True], ("x_limited",)) == "x_limited"  # one limiter: never "all"
    assert name_category([True, False, True], ("a", "b", "c")) == "a+c"
    assert expected_categories(names) == ["none", "cradle", "relief", "all"]
    assert expected_categories(("x",)) == ["none", "x"]


def test_bisection_finds_known_thresholds():
    # Limiter 0 is reached from amplitude 3.1, limiter 1 from 7.3, limiter 2 never (a_max = 10).
    calls = []

    def reach(a):
        calls.append(a)
        return [a >= 3.1, a >= 7.3, False]

    thresholds, n = find_thresholds(reach, 10.0, 3)
    tol = THRESHOLD_RTOL * 10.0  # the bisection stops once its bracket is this narrow
    assert 3.1 <= thresholds[0] <= 3.1 + tol
    assert 7.3 <= thresholds[1] <= 7.3 + tol
    assert math.isinf(thresholds[2])
    assert n == len(set(calls))  # every simulation counted once, none repeated
    assert n <= 1 + 2 * math.ceil(math.log2(1 / THRESHOLD_RTOL))


def _groups(thresholds_per_group, a_max=10.0):
    return [{"spec": SignalSpec("sine", 0.0, f, 0.0), "a_max": a_max, "thresholds": list(t)}
            for f, t in zip((0.5, 1.0, 2.0), thresholds_per_group)]


def test_plan_fills_every_reachable_category_inside_its_interval():
    names = ("a", "b")
    # Group 0: a from 2, b from 6; group 1: b from 1, a from 5; group 2: a from 3, b never.
    groups = _groups([(2.0, 6.0), (5.0, 1.0), (3.0, math.inf)])
    specs, planned, sel = plan_amplitudes(groups, names, runs_per_category=4, seed=0)
    assert len(specs) == len(planned)
    counts = {c: planned.count(c) for c in set(planned)}
    assert counts == {"none": 4, "a": 4, "b": 4, "all": 4}
    truth = [lambda x: (x >= 2, x >= 6), lambda x: (x >= 5, x >= 1), lambda x: (x >= 3, False)]
    freq_index = {0.5: 0, 1.0: 1, 2.0: 2}
    for spec, category in zip(specs, planned):
        reached = truth[freq_index[spec.frequency]](spec.amplitude)
        assert name_category(reached, names) == category
        assert 0 < spec.amplitude < 10.0
    assert sel["unreachable"] == {}
    # "b" alone only in group 1, "all" only in groups 0 and 1: each group's share of a category
    # is dealt round-robin, so 4 runs over 2 groups is 2 each.
    amps = {g["frequency"]: g["amplitudes"] for g in sel["groups"]}
    assert len(amps[1.0]["b"]) == 4 and "b" not in amps[0.5]
    assert len(amps[0.5]["all"]) == 2 and len(amps[1.0]["all"]) == 2


def test_plan_reports_a_limiter_that_is_never_reached_alone():
    names = ("cradle", "relief")
    # The relief valve always comes first; the cradle is reached only together with it.
    groups = _groups([(6.0, 0.5), (7.0, 0.8), (math.inf, 0.3)])
    specs, planned, sel = plan_amplitudes(groups, names, runs_per_category=3, seed=1)
    assert set(planned) == {"none", "relief", "all"}
    assert "cradle" in sel["unreachable"]
    assert "relief always reached first" in sel["unreachable"]["cradle"]
    assert set(sel["unreachable"]) == {"cradle"}


def test_plan_is_seeded():
    groups = _groups([(2.0, 6.0), (5.0, 1.0), (3.0, math.inf)])
    a = plan_amplitudes(groups, ("a", "b"), 2, seed=5)[0]
    b = plan_amplitudes(groups, ("a", "b"), 2, seed=5)[0]
    assert a == b


def _run(category, n=10):
    return Run(t=np.arange(n + 1) * 0.1, u=np.zeros((n, 1)), x=np.zeros((n + 1, 1)),
               y=np.zeros((n + 1, 1)), active=np.zeros((n + 1, 2), bool), category=category,
               signal={"kind": "sine", "amplitude": 1.0, "frequency": 1.0, "offset": 0.0, "input": 0})


def test_balance_report_counts_and_flags_problems():
    runs = [_run("none")] * 4 + [_run("b")] * 4 + [_run("all")] * 3
    rec = Recording(runs=tuple(runs), input_names=("u",), state_names=("x",), output_names=("x",),
                    limiter_names=("a", "b"), ts=0.1,
                    meta={"target_runs_per_category": 4,
                          "selection": {"unreachable": {"a": "a cannot be reached alone"}, "groups": []}})
    counts = category_counts(rec)
    assert list(counts)[:4] == ["none", "a", "b", "all"]
    assert counts["none"] == {"runs": 4, "samples": 40}
    report = balance_report(rec)
    assert report["target_samples"] == 40
    assert set(report["problems"]) == {"a", "all"}  # a empty, all 25 % short (> 20 %)
    assert "cannot be reached alone" in report["problems"]["a"]
    text = format_balance(report)
    assert "not reachable: a" in text and "-25 %" in text


@pytest.mark.parametrize("n_all, flagged", [(4, False), (6, False), (3, True), (7, True)])
def test_twenty_percent_rule(n_all, flagged):
    runs = [_run("none")] * 5 + [_run("x")] * n_all
    rec = Recording(runs=tuple(runs), input_names=("u",), state_names=("x",), output_names=("x",),
                    limiter_names=("x",), ts=0.1, meta={"target_runs_per_category": 5})
    assert ("x" in balance_report(rec)["problems"]) == flagged
