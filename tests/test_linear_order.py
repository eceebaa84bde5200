"""The order test on the linear regime (cosim/linear_order.py) on the integrating limited link of
tests/test_imitator.py: off the limit phi is exactly an ARX model of order 2 (an integrator of a
first-order speed), so the linear fit of order 2 runs free to rounding and order 1 does not."""

from __future__ import annotations

import dataclasses

import pytest

from cosim.errors import DatasetError
from cosim.linear_order import linear_order_error
from cosim.recording import make_pairs

from tests.test_imitator import integrator_recording


@pytest.fixture(scope="module")
def split():
    rec = integrator_recording()
    pairs = make_pairs(rec, mode="delay", n_delay=2, test_fraction=0.25, seed=0)
    return rec, pairs.train_runs, pairs.test_runs


def test_the_order_of_the_object_runs_free_exactly_and_a_shorter_window_does_not(split):
    rec, train, test = split
    errors = {n: linear_order_error(rec, train, test, n) for n in (1, 2, 3)}
    assert all(e["runs"] == 1 for e in errors.values())  # the one held-out run without limits
    # measured: 0.23 (a structural error), 5e-15 and 3e-13 (rounding): bounds far from both
    assert errors[1]["worst"] > 0.1
    assert errors[2]["worst"] < 1e-9 and errors[3]["worst"] < 1e-9


def test_the_runs_with_limits_are_left_out(split):
    rec, train, test = split
    # the runs that reach the limit change neither the fit nor the judged runs
    kept = [i for i in train if rec.runs[i].category == "none"]
    assert linear_order_error(rec, kept, test, 1) == linear_order_error(rec, train, test, 1)


def test_without_a_held_out_run_without_limits_it_refuses(split):
    rec, train, test = split
    limited = [i for i in test if rec.runs[i].category != "none"]
    with pytest.raises(DatasetError, match="no held-out run"):
        linear_order_error(rec, train, limited, 2)
    few = dataclasses.replace(rec, runs=tuple(dataclasses.replace(r, category="sat")
                                              if i in train else r
                                              for i, r in enumerate(rec.runs)))
    with pytest.raises(DatasetError, match="too few samples"):
        linear_order_error(few, train, test, 2)
    with pytest.raises(DatasetError, match="at least 1"):
        linear_order_error(rec, train, test, 0)
