"""Plant variations: seeded draws within their spreads and ranges; lockstep runs with per-variation
parameters against the independent closed loop and the analytic discrete solution; an FMU
failure kept to its own run."""

import math

import numpy as np
import pytest

from cosim.closed_loop import LinearController, run_closed_loop
from cosim.metrics import compute_metrics
from cosim.plants import resolve_fmu
from cosim.scenario import Limiter, PlantConfig
from cosim.variations import close_sessions, run_variations, sample_variations

PLANT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                    input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                    limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
BANDS = (0.02, 0.05)


def test_variations_are_seeded_and_within_their_spread():
    nominal = {"k": 2.0, "T": 0.1, "D": 1.0}
    x0, p, names = sample_variations(500, 7, x_low=[-1.0], x_high=[1.0], nominal=nominal,
                                     spread_percent={"k": 20.0, "T": 10.0}, ranges={"D": (0.5, 0.6)})
    assert names == ("T", "k", "D")
    again = sample_variations(500, 7, x_low=[-1.0], x_high=[1.0], nominal=nominal,
                              spread_percent={"k": 20.0, "T": 10.0}, ranges={"D": (0.5, 0.6)})
    np.testing.assert_array_equal(x0, again[0])
    np.testing.assert_array_equal(p, again[1])
    assert np.all((p[:, 0] >= 0.09) & (p[:, 0] <= 0.11))
    assert np.all((p[:, 1] >= 1.6) & (p[:, 1] <= 2.4))
    assert np.all((p[:, 2] >= 0.5) & (p[:, 2] <= 0.6)) and np.all(np.abs(x0) <= 1.0)
    # 500 uniform draws over +-20 %: each tenth of the interval is visited
    hist, _ = np.histogram(p[:, 1], bins=10, range=(1.6, 2.4))
    assert hist.min() > 20
    other = sample_variations(500, 8, x_low=[-1.0], x_high=[1.0], nominal=nominal,
                              spread_percent={"k": 20.0})
    assert not np.allclose(other[0], x0)


def test_runs_match_closed_loop_and_the_discrete_solution():
    x0, params, names = sample_variations(12, 3, x_low=[-0.9], x_high=[0.9],
                                          nominal={"k": 2.0, "T": 0.1},
                                          spread_percent={"k": 20.0, "T": 30.0})
    fmu = str(resolve_fmu("SaturationLink"))
    for gain in (2.0, 0.5):
        ctl = LinearController([[gain]], [-1.0], [1.0])
        # twice: the second call reuses the open FMU instances, reset with other parameters
        for _ in range(2):
            got, errors = run_variations(fmu, PLANT, ctl, x0, params, names, 0.6, bands=BANDS)
            assert not errors
        for i in range(12):
            p = dict(zip(names, params[i]))
            ref = run_closed_loop(fmu, PLANT, ctl, x0[i:i + 1], 0.6, parameters=p).metrics(BANDS)[0]
            # the same FMU, controller and operations on a fresh instance: equal to the last bit
            assert got[i]["settling_time"] == ref["settling_time"] and got[i]["iae"] == ref["iae"]
            # Independent reference: below the limit the ZOH loop is x+ = a x + (1 - a) k u with
            # a = exp(-ts/T). The FMU's own solver (1 ms steps) is accurate to about 5e-10 here.
            a = math.exp(-0.01 / p["T"])
            x, u = [x0[i, 0]], []
            for _ in range(60):
                u.append(float(np.clip(-gain * x[-1], -1.0, 1.0)))
                x.append(a * x[-1] + (1 - a) * p["k"] * u[-1])
            exact = compute_metrics(np.arange(61) * 0.01, np.array(x), np.array(u)[:, None],
                                    np.zeros((61, 1), bool), bands=BANDS)
            assert got[i]["settling_time"] == exact["settling_time"]
            assert got[i]["iae"] == pytest.approx(exact["iae"], rel=1e-7)
            assert got[i]["final_state"] == pytest.approx([x[-1]], rel=1e-7, abs=1e-12)
    close_sessions()


def test_fmu_failure_fails_only_its_run():
    # the FMU refuses T <= 0 at initialization (model_check)
    params = np.array([[0.1], [-0.05], [0.2], [0.0]])
    x0 = np.full((4, 1), 0.5)
    ctl = LinearController([[1.0]], [-1.0], [1.0])
    got, errors = run_variations(str(resolve_fmu("SaturationLink")), PLANT, ctl, x0, params, ("T",),
                                 0.3)
    assert set(errors) == {1, 3} and "T" in errors[1] and "reset" in errors[1]
    assert got[1] is None and got[3] is None and got[0] is not None and got[2] is not None
    # the runs around the failed ones are those of a loop without them
    alone, _ = run_variations(str(resolve_fmu("SaturationLink")), PLANT, ctl, x0[[0, 2]],
                              params[[0, 2]], ("T",), 0.3)
    assert alone[0]["iae"] == got[0]["iae"] and alone[1]["iae"] == got[2]["iae"]
    close_sessions()
