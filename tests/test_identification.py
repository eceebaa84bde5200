"""Identified linear models: exact on synthetic data, against linearization on our three plants."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import DatasetError, ScenarioError
from cosim.identification import (continuous_equivalent, identify_linear_model, linear_pairs,
                                  resolve_linear_model)
from cosim.recording import Recording, Run

ROOT = Path(__file__).resolve().parents[1]


def _recording(ad, bd, runs, bound, seed=0, glitch=None):
    """Runs of x[k+1] = clip(ad x[k] + bd u[k]) with the first state clamped to +-bound; ``glitch``
    (run, step) adds 0.05 to the first state there without flagging the limiter, as a limiter
    that engages and releases within one step leaves it."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(runs):
        u = rng.uniform(-1, 1, (200, bd.shape[1]))
        x = np.zeros((201, ad.shape[0]))
        active = np.zeros((201, 1), dtype=bool)
        for k in range(200):
            nxt = ad @ x[k] + bd @ u[k]
            if abs(nxt[0]) >= bound:
                nxt[0] = np.clip(nxt[0], -bound, bound)
                active[k + 1, 0] = True
            x[k + 1] = nxt
            if glitch == (len(out), k):
                x[k + 1, 0] += 0.05
        out.append(Run(t=np.arange(201) * 0.01, u=u, x=x, y=x[:, :1], active=active,
                       category="lim" if active.any() else "none", signal={}))
    return Recording(runs=tuple(out), input_names=("u",), state_names=("a", "b"),
                     output_names=("a",), limiter_names=("lim",), ts=0.01)


AD = np.array([[0.99, 0.05], [-0.2, 0.9]])
BD = np.array([[0.01], [0.1]])


def test_identification_recovers_a_linear_plant_exactly_despite_its_clamp():
    rec = _recording(AD, BD, runs=4, bound=0.15, glitch=(1, 100))
    assert any(r.active.any() for r in rec.runs)  # the clamp is reached: those steps are nonlinear
    model = identify_linear_model(rec)
    assert model.n_outliers == 1  # the unflagged glitch, left out after the first fit
    # Noise-free data of a linear plant off its limiter: least squares is exact up to rounding.
    np.testing.assert_allclose(model.ad, AD, atol=1e-12)
    np.testing.assert_allclose(model.bd, BD, atol=1e-12)
    assert np.all(model.residual < 1e-12)
    np.testing.assert_allclose(np.sort_complex(model.eigenvalues), np.sort_complex(np.linalg.eigvals(AD)))
    x, u, xn, n_runs = linear_pairs(rec)
    n_active = sum(int((r.active[:-1, 0] | r.active[1:, 0]).sum()) for r in rec.runs)
    assert len(x) == 4 * 200 - n_active and n_runs == 4 and model.n_pairs == len(x) - 1


def test_too_few_or_unexciting_pairs_are_a_dataset_error():
    rec = _recording(AD, BD, runs=1, bound=1e-4)  # at the clamp almost at once
    with pytest.raises(DatasetError, match="limiter inactive|do not excite"):
        identify_linear_model(rec)
    flat = dataclasses.replace(rec, runs=tuple(dataclasses.replace(
        r, u=np.zeros_like(r.u), x=np.zeros_like(r.x), active=np.zeros_like(r.active))
        for r in _recording(AD, BD, runs=2, bound=10).runs))
    with pytest.raises(DatasetError, match="do not excite"):
        identify_linear_model(flat)


def test_continuous_equivalent_inverts_the_zero_order_hold():
    import control

    a = np.array([[0.0, 1.0], [-4.0, -0.5]])
    b = np.array([[0.0], [2.0]])
    sysd = control.c2d(control.ss(a, b, np.eye(2), np.zeros((2, 1))), 0.01)
    a2, b2 = continuous_equivalent(np.asarray(sysd.A), np.asarray(sysd.B), 0.01)
    np.testing.assert_allclose(a2, a, atol=1e-9)
    np.testing.assert_allclose(b2, b, atol=1e-9)
    assert continuous_equivalent(np.array([[-0.5]]), np.array([[1.0]]), 0.01) is None


def test_auto_rule_and_linearize_without_model_exchange():
    assert resolve_linear_model("auto", ("cs", "me")) == "linearize"
    assert resolve_linear_model("auto", ("cs",)) == "identify"
    assert resolve_linear_model("given", ("cs",)) == "given"
    with pytest.raises(ScenarioError) as info:
        resolve_linear_model("linearize", ("cs",))
    assert info.value.key == "baseline.linear_model"
    assert "identify" in str(info.value) and "given" in str(info.value)


# Our plants: the LQR designed on the identified model against the one on the linearized model.
# Both see the same plant, linear between the limiters; the identified Ad, Bd come from the CS
# FMU's RK4 sub-steps (solver_step), the linearized ones from exact ZOH of central differences
# (relative step 1e-6), so they differ by the RK4 error (~(h/T)^4) and the difference step:
# 1e-6 relative on every entry, K within 1e-4 relative, and the settling time on the FMU within
# 2 % (the requirement; in practice it is the same sample).
@pytest.mark.parametrize("name", ["saturation_link", "hard_stop_link", "hydraulic_drive"])
def test_identified_lqr_matches_the_linearized_one_on_our_plants(name, tmp_path):
    from cosim.baseline import design_baseline
    from cosim.closed_loop import LinearController, run_closed_loop
    from cosim.metrics import compute_metrics
    from cosim.plants import resolve_fmu
    from cosim.recording import record_excitation
    from cosim.scenario import load_scenario

    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    fmu = resolve_fmu(s.plant.fmu, s.plant.fmi_version)
    plant = dataclasses.replace(s.plant, fmu=str(fmu))
    excitation = dataclasses.replace(s.excitation, runs_per_category=2, workers=1)
    rec = record_excitation(plant, excitation, tmp_path / "rec.npz", progress=False)
    ident = design_baseline(plant, dataclasses.replace(s.baseline, linear_model="identify"),
                            s.validation, fmu_path=fmu, recording=rec)
    lin = design_baseline(plant, dataclasses.replace(s.baseline, linear_model="linearize"),
                          s.validation, fmu_path=fmu)
    assert ident.linear_model == "identify" and lin.linear_model == "linearize"
    scale_a = np.abs(lin.ad).max()
    np.testing.assert_allclose(ident.ad, lin.ad, rtol=1e-6, atol=1e-6 * scale_a)
    np.testing.assert_allclose(ident.bd, lin.bd, rtol=1e-6, atol=1e-6 * np.abs(lin.bd).max())
    np.testing.assert_allclose(ident.K, lin.K, rtol=1e-4, atol=1e-4 * np.abs(lin.K).max())
    assert max(ident.identification["residual_nrmse"].values()) < 1e-6
    x0 = np.asarray(s.validation.initial_state)[None, :]
    settling = []
    for design in (ident, lin):
        res = run_closed_loop(fmu, plant, LinearController(design.K, plant.input_min, plant.input_max),
                              x0, s.validation.duration)
        m = compute_metrics(res.t, res.y[0], res.u[0], res.active[0], bands=(0.02,))
        settling.append(m["settling_time"]["2%"])
    assert np.isfinite(settling[1])
    assert abs(settling[0] - settling[1]) <= 0.02 * settling[1]
