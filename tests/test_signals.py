"""Signals: ZOH samples checked against values computed by hand."""

import math

import numpy as np
import pytest

from cosim.signals import SignalSpec, count_samples, make_ladder, meander, sine

# Sines are computed in floating point; a few ulps of 2 pi f t is all the error there is.
ATOL = 1e-12


def test_sine_samples_by_hand():
    # f = 1 Hz, ts = 0.25 s: the samples sit at 0, 90, 180, 270 degrees.
    u = sine(2.0, 1.0, 0.5, 1.0, 0.25)
    np.testing.assert_allclose(u, [0.5, 2.5, 0.5, -1.5], rtol=0, atol=ATOL)


def test_sine_period_and_amplitude():
    ts, f, a, o = 0.01, 2.0, 3.0, -1.0
    u = sine(a, f, o, 5.0, ts)
    assert u.shape == (500,)
    period = round(1 / (f * ts))  # 50 samples
    np.testing.assert_allclose(u[period:], u[:-period], rtol=0, atol=1e-11)
    k = np.arange(500)
    np.testing.assert_allclose(u, o + a * np.sin(2 * math.pi * f * k * ts), rtol=0, atol=ATOL)
    assert u.max() <= o + a + ATOL and u.min() >= o - a - ATOL


def test_meander_by_hand():
    u = meander(1.5, 1.0, 0.0, 2.0, 0.25)
    np.testing.assert_array_equal(u, [1.5, 1.5, -1.5, -1.5, 1.5, 1.5, -1.5, -1.5])


def test_meander_switches_on_the_half_period_whatever_the_rounding():
    u = meander(1.0, 0.2, 2.0, 5.0, 0.01)
    assert u.shape == (500,)
    assert np.all(u[:250] == 3.0) and np.all(u[250:500] == 1.0)
    # t[1125] = 11.25 s is the 63rd switching instant of a 2.8 Hz meander, but 2 * 2.8 * 1125 * 0.01
    # is 62.99999999999999 in floating point: the sample must still take the new (odd) level.
    assert 2 * 2.8 * (1125 * 0.01) < 63
    v = meander(1.0, 2.8, 0.0, 12.0, 0.01)
    assert v[1124] == 1.0 and v[1125] == -1.0


def test_meander_period_and_levels():
    u = meander(0.7, 5.0, 0.1, 1.0, 0.01)
    period = 20
    np.testing.assert_array_equal(u[period:], u[:-period])
    assert set(np.round(u, 12)) == {0.8, -0.6}
    assert np.sum(u > 0.1) == np.sum(u < 0.1)  # equal time on both levels


def test_sample_count_rounds_duration_over_ts():
    assert count_samples(5.0, 0.01) == 500
    assert count_samples(0.3, 0.1) == 3  # 0.3 / 0.1 is 2.9999999999999996: rounded, not truncated
    assert SignalSpec("sine", 1.0, 1.0).sample(0.3, 0.1).shape == (3,)
    with pytest.raises(ValueError):
        count_samples(1.0, 0.0)


def test_spec_checks_and_round_trip():
    spec = SignalSpec("meander", 2.0, 0.5, 1.0, 0)
    assert SignalSpec.from_dict(spec.to_dict()) == spec
    np.testing.assert_array_equal(spec.sample(4.0, 0.5), meander(2.0, 0.5, 1.0, 4.0, 0.5))
    for bad in (dict(kind="triangle", amplitude=1, frequency=1),
                dict(kind="sine", amplitude=1, frequency=0),
                dict(kind="sine", amplitude=-1, frequency=1)):
        with pytest.raises(ValueError):
            SignalSpec(**bad)


def test_ladder_is_the_full_product_and_its_order_is_seeded():
    plain = make_ladder(("sine", "meander"), (1.0, 2.0), (0.5, 1.0, 2.0), (0.0,))
    assert len(plain) == 12
    assert plain[0] == SignalSpec("sine", 1.0, 0.5, 0.0)
    assert plain[-1] == SignalSpec("meander", 2.0, 2.0, 0.0)
    assert len(set(plain)) == 12
    a = make_ladder(("sine", "meander"), (1.0, 2.0), (0.5, 1.0, 2.0), seed=3)
    b = make_ladder(("sine", "meander"), (1.0, 2.0), (0.5, 1.0, 2.0), seed=3)
    c = make_ladder(("sine", "meander"), (1.0, 2.0), (0.5, 1.0, 2.0), seed=4)
    assert a == b and set(a) == set(plain)
    assert a != plain and a != c


def test_zero_mean_designs_come_back_about_their_start():
    from cosim.signals import centered_meander, doublets

    ts, f = 0.01, 1.0
    cm = centered_meander(2.0, f, 0.5, 2.0, ts)
    # A quarter period at the high level, then half periods: levels offset +- amplitude.
    assert cm[:25].tolist() == [2.5] * 25 and cm[25:75].tolist() == [-1.5] * 50
    # Its integral (an integrating plant's position) swings symmetrically about the start.
    pos = np.concatenate([[0.0], np.cumsum(cm - 0.5) * ts])
    assert pos.max() == pytest.approx(0.5, abs=1e-9) and pos.min() == pytest.approx(-0.5, abs=1e-9)
    d = doublets(1.0, f, 0.0, 2.0, ts)
    # Per period 1/f = 100 samples: +1 over the first eighth (12.5 -> 13 samples), -1 over the next.
    assert d[0] == 1.0 and d[13] == -1.0 and np.all(d[26:100] == 0.0)
    assert abs(d[:100].sum()) <= 1.0  # zero mean but for the half sample of an eighth on the grid
    spec = SignalSpec("doublets", 1.0, 1.0, start=(0.1, 0.0))
    assert SignalSpec.from_dict(spec.to_dict()) == spec
    assert "start" not in SignalSpec("sine", 1.0, 1.0).to_dict()
