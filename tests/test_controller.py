import dataclasses
import math

import pytest
import torch

from cosim.errors import TrainingError
from cosim.scenario import ControllerConfig, Limiter, PlantConfig, ValidationConfig
from cosim.training.controller import (Controller, fit_linear_gain, load_controller,
                                 sample_initial_states, train_controller)
from cosim.training.rollout import linearize_imitator, local_spectral_radius, rollout

torch.set_num_threads(1)

SAT = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                  input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                  limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))


class SaturationStandIn(torch.nn.Module):
    """The SaturationLink's exact discrete step below the limit, clamped at it (plants.md:
    k = 2, T = 0.1 s): a differentiable stand-in for a trained imitator."""

    def __init__(self):
        super().__init__()
        self.a = torch.nn.Parameter(torch.tensor(math.exp(-0.01 / 0.1), dtype=torch.float64))
        self.k = torch.nn.Parameter(torch.tensor(2.0, dtype=torch.float64))

    def forward(self, state, input):
        return torch.clamp(self.a * state + (1 - self.a) * self.k * input, -1.0, 1.0)


def _config(**kw):
    base = dict(hidden=(8,), horizon=0.5, initial_min=(-1.0,), initial_max=(1.0,), n_train=32,
                n_holdout=16, epochs=8, batch_size=16, learning_rate=3e-3)
    base.update(kw)
    return ControllerConfig(**base)


def test_zero_at_origin_and_bounds():
    torch.manual_seed(0)
    c = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20, 50, 1])
    zero = c(torch.zeros(3, 4, dtype=torch.float64))
    assert torch.equal(zero, torch.zeros(3, 1, dtype=torch.float64))
    big = c(1e6 * torch.randn(200, 4, dtype=torch.float64))
    assert big.abs().max() <= 10.0
    # asymmetric limits: each side bounded by its own limit, still 0 at the origin
    c2 = Controller(2, 1, u_min=[-1.0], u_max=[3.0], state_scale=[1, 1])
    out = c2(1e3 * torch.randn(500, 2, dtype=torch.float64))
    assert out.min() >= -1.0 and out.max() <= 3.0
    assert c2(torch.zeros(1, 2, dtype=torch.float64)).item() == 0.0
    with pytest.raises(TrainingError, match="zero_at_origin"):
        Controller(1, 1, u_min=[0.0], u_max=[1.0], state_scale=[1.0])


def test_tracking_controller_takes_reference():
    c = Controller(2, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1, 1], n_ref=1,
                   reference_scale=[2.0])
    x = torch.zeros(5, 2, dtype=torch.float64)
    r = torch.linspace(-2, 2, 5, dtype=torch.float64)[:, None]
    assert c(x, r).shape == (5, 1)
    assert c(x[:1], torch.zeros(1, 1, dtype=torch.float64)).item() == 0.0
    with pytest.raises(TrainingError, match="reference"):
        c(x)


def test_warm_start_fits_the_clipped_lqr():
    torch.manual_seed(0)
    c = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], hidden=(8,))
    g = torch.Generator().manual_seed(0)
    err = fit_linear_gain(c, [[2.5]], [-1.0], [1.0], steps=800, batch=128, generator=g)
    x = torch.linspace(-1, 1, 101, dtype=torch.float64)[:, None]
    target = torch.clamp(-2.5 * x, -1, 1)
    # an 8-neuron leaky-ReLU net under a tanh bound fits a clipped line to a few percent of the
    # range in RMS; the tanh rounds the knee, where the largest error sits
    assert err < 0.03
    assert (c(x) - target).abs().max().item() < 0.2


def test_training_freezes_imitator_and_keeps_best_holdout(tmp_path):
    imitator = SaturationStandIn()
    before = {k: v.clone() for k, v in imitator.state_dict().items()}
    res = train_controller(imitator, SAT, _config(), ValidationConfig(), lqr_gain=[[2.0]],
                           out_dir=tmp_path, seed=0, progress=False, meta={"scenario_hash": "h"})
    for k, v in imitator.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert all(not p.requires_grad for p in imitator.parameters())
    hold = [h["holdout_loss"] for h in res.history]
    assert res.best_holdout_loss == min(hold)
    assert res.history[res.best_epoch + 1]["holdout_loss"] == res.best_holdout_loss
    # training through the stand-in improves on the warm start (history[0] is before training)
    assert res.best_holdout_loss < hold[0]
    loaded = load_controller(res.path)
    x = torch.linspace(-1, 1, 21, dtype=torch.float64)[:, None]
    assert torch.equal(loaded(x), res.model(x))
    assert loaded.info["meta"] == {"scenario_hash": "h"}
    assert loaded.info["seed"] == 0 and loaded.info["states"] == ["x"]


def test_training_is_deterministic_for_a_seed(tmp_path):
    cfg = _config(epochs=3, warm_start="none", model_spread=0.1)
    kw = dict(seed=3, progress=False)
    a = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(), out_dir=tmp_path / "a", **kw)
    b = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(), out_dir=tmp_path / "b", **kw)
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(va, vb), k


def test_interrupted_training_resumes_to_the_same_controller(tmp_path):
    cfg = _config(epochs=6, warm_start="lqr")
    kw = dict(seed=5, progress=False, lqr_gain=[[0.5]])
    whole = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(),
                             out_dir=tmp_path / "whole", **kw)

    class Stop(Exception):
        pass

    def stop_after_two(epoch, loss):
        if epoch == 2:
            raise Stop

    with pytest.raises(Stop):
        train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(),
                         out_dir=tmp_path / "cut", callback=stop_after_two, **kw)
    assert (tmp_path / "cut" / "controller-checkpoint.pt").is_file()
    seen = []
    resumed = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(),
                               out_dir=tmp_path / "cut", callback=lambda e, l: seen.append(e), **kw)
    assert seen == [3, 4, 5]  # only the epochs the interruption lost are trained again
    # Bit-identical: the checkpoint holds the optimizer, schedule and random stream as well.
    for (k, va), vb in zip(whole.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(va, vb), k
    assert resumed.best_epoch == whole.best_epoch
    assert not (tmp_path / "cut" / "controller-checkpoint.pt").exists()


def test_training_from_an_initial_controller(tmp_path):
    """``initial`` replaces building and warm start: the start is history[0], the imitator stays
    frozen, and a checkpoint of one start is not resumed by a training from another."""
    cfg = _config(epochs=4, warm_start="lqr")
    first = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(), lqr_gain=[[0.5]],
                             out_dir=tmp_path / "first", seed=2, progress=False)
    start = {k: v.clone() for k, v in first.model.state_dict().items()}
    imitator = SaturationStandIn()
    fine = dataclasses.replace(cfg, epochs=3, learning_rate=1e-3)
    kw = dict(initial=first.model, seed=2, progress=False)
    a = train_controller(imitator, SAT, fine, ValidationConfig(), out_dir=tmp_path / "a", **kw)
    assert all(not p.requires_grad for p in imitator.parameters())
    for k, v in first.model.state_dict().items():
        assert torch.equal(v, start[k]), k  # the initial controller is copied, not trained
    # the start's held-out loss is the one the first training ended on (same imitator and
    # draws; rel 1e-12: equal but for float summation order)
    assert a.history[0]["holdout_loss"] == pytest.approx(first.best_holdout_loss, rel=1e-12)
    assert a.warm_start_error is None and a.best_holdout_loss <= a.history[0]["holdout_loss"]

    class Stop(Exception):
        pass

    def stop(epoch, loss):
        raise Stop

    with pytest.raises(Stop):
        train_controller(SaturationStandIn(), SAT, fine, ValidationConfig(), out_dir=tmp_path / "b",
                         callback=stop, **kw)
    other = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], hidden=(8,))
    seen = []
    train_controller(SaturationStandIn(), SAT, fine, ValidationConfig(), out_dir=tmp_path / "b",
                     initial=other, seed=2, progress=False, callback=lambda e, l: seen.append(e))
    assert seen == [0, 1, 2]  # another start: the checkpoint is not resumed
    seen.clear()
    with pytest.raises(Stop):
        train_controller(SaturationStandIn(), SAT, fine, ValidationConfig(), out_dir=tmp_path / "c",
                         callback=stop, **kw)
    resumed = train_controller(SaturationStandIn(), SAT, fine, ValidationConfig(),
                               out_dir=tmp_path / "c", callback=lambda e, l: seen.append(e), **kw)
    assert seen == [1, 2]  # the same start resumes after its first epoch, to the same weights
    for (k, va), vb in zip(a.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(va, vb), k


def test_trained_controller_settles_the_stand_in(tmp_path):
    res = train_controller(SaturationStandIn(), SAT, _config(epochs=15, warm_start="none"),
                           ValidationConfig(), out_dir=tmp_path, progress=False)
    x0 = sample_initial_states([-1.0], [1.0], 20, torch.Generator().manual_seed(9))
    with torch.no_grad():
        xs, us = rollout(res.model, SaturationStandIn(), x0, 100)
    # from |x0| <= 1 the loop is within 2 % of 1 after 1 s (open-loop decay alone leaves 37 %)
    assert xs[:, -1, 0].abs().max().item() < 0.02
    assert us.abs().max().item() <= 1.0


def test_tracking_controller_follows_a_constant_reference(tmp_path):
    cfg = _config(mode="tracking", loss="mse", warm_start="none", epochs=60, horizon=0.5,
                  learning_rate=1e-2,
                  reference_min=-0.5, reference_max=0.5, initial_min=(-0.5,), initial_max=(0.5,))
    res = train_controller(SaturationStandIn(), SAT, cfg, ValidationConfig(), out_dir=tmp_path,
                           progress=False)
    assert res.model.n_ref == 1
    r = torch.tensor([[-0.4], [0.0], [0.3]], dtype=torch.float64)
    with torch.no_grad():
        xs, _ = rollout(res.model, SaturationStandIn(), torch.zeros(3, 1, dtype=torch.float64), 100, r)
    # x = r needs u = r / k inside the actuator range; a few percent of the reference range is
    # what 60 short epochs of a small network reach
    assert (xs[:, -1, :] - r).abs().max().item() < 0.05


def test_local_spectral_radius_of_the_linearized_loop(tmp_path):
    imitator = SaturationStandIn()
    a, b = linearize_imitator(imitator, 1, 1)
    a_ref = math.exp(-0.1)
    # the stand-in is linear inside the limits: its Jacobian is exact
    assert a.item() == pytest.approx(a_ref, rel=1e-12)
    assert b.item() == pytest.approx(2.0 * (1 - a_ref), rel=1e-12)
    torch.manual_seed(1)
    c = Controller(1, 1, u_min=[-1.0], u_max=[1.0], state_scale=[1.0], hidden=(8,))
    h = 1e-7
    x = torch.tensor([[h], [-h]], dtype=torch.float64)
    with torch.no_grad():
        u = c(x)
    j = ((u[0] - u[1]) / (2 * h)).item()
    # central difference of a piecewise-linear net through tanh at 0: exact to ~1e-8
    rho = local_spectral_radius(c, a, b).item()
    assert rho == pytest.approx(abs(a_ref + 2.0 * (1 - a_ref) * j), rel=1e-6)
    # the hinge on a target well below what the loss alone reaches pulls the radius down
    kw = dict(epochs=30, warm_start="none", learning_rate=1e-2)
    radii = [train_controller(imitator, SAT, _config(local_radius=target, **kw), ValidationConfig(),
                              out_dir=tmp_path / str(target), progress=False).model.info["local_radius"][0]
             for target in (0.0, 0.4)]
    assert radii[1] < radii[0] - 0.02


def test_errors_name_what_is_missing(tmp_path):
    with pytest.raises(TrainingError, match="initial"):
        train_controller(SaturationStandIn(), SAT, _config(initial_min=(), initial_max=()),
                         ValidationConfig(), out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="lqr_gain"):
        train_controller(SaturationStandIn(), SAT, _config(warm_start="lqr"), ValidationConfig(),
                         out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="not found"):
        load_controller(tmp_path / "missing.pt")
    plant = dataclasses.replace(SAT, outputs=("y",))
    with pytest.raises(TrainingError, match="controlled output"):
        train_controller(SaturationStandIn(), plant, _config(), ValidationConfig(),
                         out_dir=tmp_path, progress=False)


def test_ensemble_members_all_stay_frozen(tmp_path):
    a, b = SaturationStandIn(), SaturationStandIn()
    with torch.no_grad():
        b.k.fill_(1.9)
    before = [p.clone() for m in (a, b) for p in m.parameters()]
    res = train_controller([a, b], SAT, _config(epochs=2, warm_start="none"), ValidationConfig(),
                           out_dir=tmp_path, progress=False)
    after = [p for m in (a, b) for p in m.parameters()]
    assert all(torch.equal(x, y) for x, y in zip(before, after))
    assert res.model.info["n_imitators"] == 2


def test_whole_chain_on_saturation_link_settles(tmp_path):
    """record -> imitator -> controller (through the imitator) -> ONNX -> closed loop on the FMU."""
    from cosim.closed_loop import LinearController, OnnxController, run_closed_loop
    from cosim.plants import resolve_fmu
    from cosim.recording import make_pairs, record_excitation
    from cosim.scenario import ExcitationConfig, ImitatorConfig
    from cosim.export.network import export_controller
    from cosim.training.imitator import train_imitator

    excitation = ExcitationConfig(frequencies=(0.5, 2.0, 5.0), duration=2.0, runs_per_category=3,
                                  workers=1, test_fraction=0.25)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # category balance of a tiny ladder is not the point here
        rec = record_excitation(SAT, excitation, tmp_path / "rec.npz", seed=0, progress=False)
    pairs = make_pairs(rec, "state", test_fraction=0.25, seed=0)
    imitator = train_imitator(pairs, ImitatorConfig(epochs=150, batch_size=256), n_sat=1, n_lin=0,
                              out_dir=tmp_path / "imitator", seed=0, progress=False).model
    cfg = _config(epochs=12, horizon=1.0, n_train=64, batch_size=32)
    res = train_controller(imitator, SAT, cfg, ValidationConfig(), lqr_gain=[[2.0]],
                           out_dir=tmp_path / "controller", seed=0, progress=False)
    onnx_path = export_controller(res.model, tmp_path / "controller.onnx")
    fmu = resolve_fmu("SaturationLink")
    x0s = [[0.8], [-0.9], [0.3]]
    net = run_closed_loop(fmu, SAT, OnnxController(onnx_path), x0s, 1.0).metrics()
    lqr = run_closed_loop(fmu, SAT, LinearController([[2.0]], [-1.0], [1.0]), x0s, 1.0).metrics()
    for m_net, m_lqr in zip(net, lqr):
        assert m_net["settled"]["2%"]
        # the network trained to minimize ITAE through the imitator is no slower than the LQR it
        # started from, give or take two samples of the imitator's error
        assert m_net["settling_time"]["2%"] <= m_lqr["settling_time"]["2%"] + 0.02
