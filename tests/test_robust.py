"""Robust training on a tiny SaturationLink case: a nominal imitator and controller (k = 2,
T = 0.1 s), then the robust controller through imitators of FMU variants of k and T +-30 %.
Checked from outside the trainer: the variants are the FMU with their parameters (replayed on a
session), the objective is the mean (or quantile) over the members of their own rollout losses
(recomputed through the module rollout), and the spread travels into the ONNX contract."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from cosim.contract import read_network_metadata
from cosim.errors import ScenarioError
from cosim.fmu import CoSimSession
from cosim.plants import resolve_fmu
from cosim.recording import load_recording, make_pairs, record_excitation
from cosim.scenario import Scenario, SweepConfig
from cosim.training.controller import (_draw_training_states, initial_ranges, load_controller,
                                       train_controller)
from cosim.training.imitator import load_imitator, train_imitator
from cosim.training.robust import (draw_variants, rank_vertices, spread_box, spread_vertices,
                                   train_robust_controller)
from cosim.training.rollout import (limiter_bounds, linear_policy_radii, radius_excess, rollout,
                                    rollout_loss)
from tiny_saturation import tiny_saturation_scenario

torch.set_num_threads(1)
GAIN = 8.0  # a high-gain linear law, faster than the trained controller from some states
pytestmark = pytest.mark.filterwarnings("ignore::cosim.recording.BalanceWarning")


def _scenario(tmp_path, **controller) -> Scenario:
    return tiny_saturation_scenario(tmp_path, sweep=SweepConfig(spread_percent={"k": 30.0, "T": 30.0}),
                                    robust=True, robust_variants=3, robust_epochs=3, **controller)


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    """The nominal imitator and controller in a run folder, as the pipeline leaves them."""
    tmp = tmp_path_factory.mktemp("run")
    sc = _scenario(tmp)
    run = sc.run_dir
    rec = record_excitation(sc.plant, sc.excitation, run / "record" / "recording.npz", seed=1,
                            progress=False)
    pairs = make_pairs(rec, mode="state", test_fraction=0.25, seed=1)
    train_imitator(pairs, sc.imitator, n_sat=1, n_lin=0, out_dir=run / "imitator", seed=1,
                   progress=False)
    train_controller(load_imitator(run / "imitator" / "imitator.pt"), sc.plant, sc.controller,
                     sc.validation, lqr_gain=[[0.5]], out_dir=run / "controller", seed=1,
                     progress=False)
    return sc


def test_variants_are_a_latin_hypercube_of_the_spread(tmp_path):
    from cosim.fmu import read_model

    sc = _scenario(tmp_path)
    names, nominal, low, high = spread_box(sc, read_model(resolve_fmu("SaturationLink")))
    # the FMU's start values (docs: k = 2, T = 0.1 s), +-30 %
    assert names == ("T", "k") and nominal == {"T": 0.1, "k": 2.0}
    np.testing.assert_allclose(low, [0.07, 1.4], rtol=1e-12)
    np.testing.assert_allclose(high, [0.13, 2.6], rtol=1e-12)
    v = draw_variants(5, 1, low, high)
    assert v.shape == (5, 2)
    # one value in each fifth of every parameter's interval
    strata = np.floor((v - low) / (high - low) * 5).astype(int)
    for j in range(2):
        assert sorted(strata[:, j]) == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(v, draw_variants(5, 1, low, high))
    assert not np.array_equal(v, draw_variants(5, 2, low, high))


def test_vertices_ranked_by_the_sweep_criterion(nominal):
    from cosim.closed_loop import draw_initial_states, run_closed_loop
    from cosim.controllers import LinearController
    from cosim.fmu import read_model

    fmu = resolve_fmu("SaturationLink")
    names, _, low, high = spread_box(nominal, read_model(fmu))
    v = spread_vertices(low, high)
    np.testing.assert_allclose(v, [[0.07, 1.4], [0.13, 1.4], [0.07, 2.6], [0.13, 2.6]], rtol=1e-12)
    controller = load_controller(nominal.run_dir / "controller" / "controller.pt")
    order, ranking = rank_vertices(nominal, fmu, controller, [[0.5]], names, v, n_states=4)
    # recomputed vertex by vertex with the parameters as the plant's (not as variations)
    lo, hi = initial_ranges(nominal.plant, nominal.controller, nominal.validation)
    x0 = draw_initial_states(lo, hi, 4, nominal.seed + 0x2B05)
    lqr = LinearController(np.array([[0.5]]), nominal.plant.input_min, nominal.plant.input_max)

    def net(x):
        with torch.no_grad():
            return controller(torch.as_tensor(x)).numpy()

    shares = []
    for row, r in zip(v, ranking):
        p = dict(zip(names, row.tolist()))
        assert r["parameters"] == p
        t = [np.array([m["settling_time"]["2%"] for m in run_closed_loop(
            fmu, nominal.plant, c, x0, nominal.validation.duration, parameters=p).metrics()])
            for c in (net, lqr)]
        shares.append(np.mean(t[0] >= t[1]))
    np.testing.assert_allclose([r["share_not_faster"] for r in ranking], shares, atol=0)
    assert np.all(np.diff(np.asarray(shares)[order]) <= 0)
    with pytest.raises(ScenarioError, match="LQR"):
        train_robust_controller(dataclasses.replace(nominal, controller=dataclasses.replace(
            nominal.controller, robust_corners=1)), fmu, nominal.run_dir / "imitator" / "imitator.pt",
            nominal.run_dir / "controller" / "controller.pt", nominal.run_dir / "x")


def _member_losses(sc, controller, members, lqr_weight=0.0) -> torch.Tensor:
    """Each member's held-out loss of ``controller``, through the module rollout; with
    ``lqr_weight`` plus that times each run's excess over the run of u = clip(-GAIN x)."""
    low, high = initial_ranges(sc.plant, sc.controller, sc.validation)
    data = _draw_training_states(sc.controller, controller, low, high, sc.seed, torch.float64)
    lower, upper = limiter_bounds(sc.plant)
    steps = int(round(sc.controller.horizon / sc.plant.ts))
    kw = dict(output_index=0, y_scale=float(controller.state_scale[0]),
              state_scale=controller.state_scale,
              u_scale=torch.maximum(controller.u_max.abs(), controller.u_min.abs()), ts=0.01,
              loss=sc.controller.loss)
    def lqr(x, reference=None):
        return torch.clamp(-GAIN * x, -1.0, 1.0)

    out = []
    with torch.no_grad():
        for m in members:
            own, base = (rollout_loss(*rollout(c, m, data.x_hold, steps, lower=lower, upper=upper),
                                      reduce=False, **kw) for c in (controller, lqr))
            out.append((own + lqr_weight * torch.relu(own - base)).mean())
    return torch.stack(out)


@pytest.mark.parametrize("loss", ["mean", pytest.param("quantile", marks=pytest.mark.slow)])
def test_robust_training_over_k_and_t(nominal, tmp_path, loss):
    from cosim.export.network import export_controller

    # the mean case also adds the worst vertex, holds each run against the LQR's and each
    # member's loop at the origin against the LQR's
    corners, lqr_weight, radius_weight = (1, 2.0, 3.0) if loss == "mean" else (0, 0.0, 0.0)
    sc = dataclasses.replace(nominal, controller=dataclasses.replace(
        nominal.controller, robust_loss=loss, robust_quantile=0.75, robust_corners=corners,
        robust_lqr_weight=lqr_weight, robust_radius_weight=radius_weight))
    run = sc.run_dir
    fmu = resolve_fmu("SaturationLink")
    res = train_robust_controller(sc, fmu, run / "imitator" / "imitator.pt",
                                  run / "controller" / "controller.pt", tmp_path,
                                  lqr_gain=[[GAIN]])
    assert res.variants.shape == (3 + corners, 2)
    assert set(res.times) == {"rank", "record", "imitators", "controller"}
    if corners:
        # the worst vertex of the ranking, after the Latin hypercube
        worst = max(res.vertices, key=lambda v: (v["share_not_faster"], v["median_ratio"]))
        assert dict(zip(res.parameter_names, res.variants[-1])) == worst["parameters"]
    # each variant's recording is the FMU with its parameters: a run replays exactly
    for i, row in enumerate(res.variants):
        params = dict(zip(res.parameter_names, row.tolist()))
        rec = load_recording(tmp_path / "variants" / f"variant-{i}" / "recording.npz")
        assert rec.meta["plant"]["parameters"] == params
        with CoSimSession(fmu, ["u"], ["x"], 0.01, parameters=params) as s:
            np.testing.assert_array_equal(s.simulate(rec.runs[1].u)[:, 0], rec.runs[1].x[:, 0])
    # the imitators learned their variants: fine-tuning brought each one's test error down
    assert all(f["test_loss_after"] < f["test_loss_before"] for f in res.imitators)
    # the objective: mean / 0.75-quantile over nominal + variants of each member's own loss
    members = [load_imitator(run / "imitator" / "imitator.pt")] + [
        load_imitator(tmp_path / "variants" / f"variant-{i}" / "imitator.pt")
        for i in range(3 + corners)]
    robust = load_controller(tmp_path / "controller.pt")
    losses = _member_losses(sc, robust, members, lqr_weight)
    anchors = linear_policy_radii([[GAIN]], members, 1, 1)

    def radius(c):
        return radius_weight * radius_excess(c, anchors).item() if radius_weight else 0.0

    expected = losses.mean() if loss == "mean" else torch.quantile(losses, 0.75)
    assert res.result.best_holdout_loss == pytest.approx(expected.item() + radius(robust), rel=1e-9)
    start_controller = load_controller(run / "controller" / "controller.pt")
    start = _member_losses(sc, start_controller, members, lqr_weight)
    if lqr_weight:
        # the LQR term is active: some runs of the nominal controller lose to the LQR's
        plain = _member_losses(sc, load_controller(run / "controller" / "controller.pt"), members)
        assert torch.all(start >= plain) and torch.any(start > plain)
    expected0 = start.mean() if loss == "mean" else torch.quantile(start, 0.75)
    if radius_weight:
        # the radius term is active: the nominal controller's loop is slower than the LQR's
        assert radius(start_controller) > 0
    assert res.result.history[0]["holdout_loss"] == pytest.approx(
        expected0.item() + radius(start_controller), rel=1e-9)
    # the spread is in the checkpoint and, through the one contract, in the ONNX metadata
    assert robust.info["meta"]["robust"]["variants"] == res.variants.tolist()
    low, high = initial_ranges(sc.plant, sc.controller, sc.validation)
    onnx = export_controller(robust, tmp_path / "robust.onnx", input_ranges=[(low, high)], seed=1)
    spread = read_network_metadata(onnx, kind="controller").robust
    assert spread["parameters"] == ["T", "k"] and spread["nominal"] == {"T": 0.1, "k": 2.0}
    assert spread["loss"] == loss and spread["quantile"] == (0.75 if loss == "quantile" else None)
    assert json.loads(json.dumps(spread["variants"])) == res.variants.tolist()
