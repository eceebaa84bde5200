"""cosim.fmu: model descriptions, the Co-Simulation session (reset instead of re-instantiation,
errors naming the FMI function with the FMU's log) and Model Exchange runs."""

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import FMUError, ScenarioError
from cosim.fmu import (CoSimSession, ModelExchangeInstance, check_start, plant_parameters,
                       read_model, require_variables, simulate_me, starts_taken)
from cosim.plants import build_plant
from cosim.scenario import PlantConfig

TS = 0.01


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("fmus")
    return {(n, v): build_plant(n, v, out_dir=out)
            for n in ("SaturationLink", "HydraulicDrive") for v in (2, 3)}


@pytest.mark.parametrize("version", [2, 3])
def test_read_model(fmus, version):
    path = fmus["HydraulicDrive", version]
    model = read_model(path)
    assert model.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert model.fmi_version == version and model.name == "HydraulicDrive"
    assert model.interfaces == ("cs", "me") and model.n_states == 4 and model.n_event_indicators == 2
    p = model.variables["p"]
    assert (p.vr, p.causality, p.unit, p.start, p.nominal) == (3, "output", "MPa", 0.0, 20.0)
    assert p.type == ("Real" if version == 2 else "Float64")
    assert model.variables["p_limited"].type == ("Integer" if version == 2 else "Int32")
    assert model.variables["E"].start == 1.4e9
    assert model.states == ("gamma", "p", "omega", "phi")
    assert model.model_identifiers == {"cs": "HydraulicDrive", "me": "HydraulicDrive"}
    assert p.shape == () and p.dimensions == ()
    assert read_model(path) is model  # cached while the file is unchanged


def test_read_model_errors(tmp_path):
    with pytest.raises(FMUError, match="not found"):
        read_model(tmp_path / "none.fmu")
    junk = tmp_path / "junk.fmu"
    junk.write_bytes(b"not a zip")
    with pytest.raises(FMUError, match="cannot read the model description"):
        read_model(junk)


def test_require_variables_names_key_and_nearest(fmus):
    model = read_model(fmus["HydraulicDrive", 2])
    got = require_variables(model, ["phi", "omega"], "plant.states")
    assert [v.name for v in got] == ["phi", "omega"]
    with pytest.raises(ScenarioError) as info:
        require_variables(model, ["phi", "omgea"], "plant.states")
    assert info.value.key == "plant.states[1]" and "omega" in str(info.value)


def test_plant_parameters_add_the_solver_step_where_the_fmu_has_it(fmus):
    model = read_model(fmus["SaturationLink", 3])
    plant = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                        input_min=(-1.0,), input_max=(1.0,), ts=TS, parameters={"k": 2.0})
    assert plant_parameters(plant, model) == {"k": 2.0}  # step_size 0: the FMU keeps its step
    fine = dataclasses.replace(plant, step_size=1e-4, parameters={"k": 2.0, "solver_step": 1e-3})
    assert plant_parameters(fine, model) == {"k": 2.0, "solver_step": 1e-4}
    foreign = dataclasses.replace(model, variables={n: v for n, v in model.variables.items()
                                                    if n != "solver_step"})
    assert plant_parameters(dataclasses.replace(fine, parameters={"k": 2.0}), foreign) == {"k": 2.0}
    assert plant.parameters == {"k": 2.0}  # the plant's own table is left alone


@pytest.mark.parametrize("version", [2, 3])
def test_session_reset_step_simulate(fmus, version):
    path = fmus["HydraulicDrive", version]
    outs = ["gamma", "p", "omega", "phi", "p_limited"]
    U = np.r_[np.full(50, 10.0), np.full(50, -10.0)][:, None]
    with CoSimSession(path, ["u"], outs, TS) as s:
        y0 = s.reset(start={"omega": 50.0, "phi": 1.0})
        assert y0.dtype == np.float64 and y0.shape == (5,)
        np.testing.assert_array_equal(y0, [0.0, 0.0, 50.0, 1.0, 0.0])
        y1 = s.step([10.0])
        assert s.time == pytest.approx(TS) and y1[3] > 1.0
        Y1 = s.simulate(U, start={"omega": 50.0})
        Y2 = s.simulate(U, start={"omega": 50.0})
        Y3 = s.simulate(U)
    assert Y1.shape == (101, 5)
    np.testing.assert_array_equal(Y1, Y2)            # a reset restores everything
    assert Y1[0, 2] == 50.0 and Y3[0, 2] == 0.0      # start values do not leak into the next run
    assert set(np.unique(Y1[:, 4])) <= {-1.0, 0.0, 1.0} and Y1[:, 4].any()


def test_exchange_then_advance_is_a_step(fmus):
    outs = ["gamma", "p", "omega", "phi"]
    path = fmus["HydraulicDrive", 2]
    with CoSimSession(path, ["u"], outs, TS) as a, CoSimSession(path, ["u"], outs, TS) as b:
        a.reset(start={"omega": 50.0})
        b.reset(start={"omega": 50.0})
        for u in (10.0, -3.0, 7.5):
            y_a = a.step([u])
            now = b.exchange([u])
            # exchange reads at the same communication point: time and states do not move
            assert b.time == pytest.approx(a.time - TS) and now[2] != y_a[2]
            b.advance()
            np.testing.assert_array_equal(b.exchange([u]), y_a)  # same arithmetic, bit for bit
    with CoSimSession(path, ["u"], outs, TS) as c, pytest.raises(FMUError, match="before reset"):
        c.advance()


def test_many_resets_reuse_one_instance(fmus):
    U = np.full((20, 1), 1.0)
    with CoSimSession(fmus["SaturationLink", 2], ["u"], ["x"], TS) as s:
        first = s.simulate(U)
        for _ in range(500):
            last = s.simulate(U)
    np.testing.assert_array_equal(first, last)


def test_session_parameters_apply_at_every_reset(fmus):
    with CoSimSession(fmus["SaturationLink", 3], ["u"], ["x"], TS, parameters={"D": 0.25}) as s:
        for _ in range(2):
            Y = s.simulate(np.full((60, 1), 1.0))
            assert Y[-1, 0] == 0.25


def test_session_errors(fmus):
    path = fmus["SaturationLink", 2]
    with pytest.raises(ScenarioError) as info:
        CoSimSession(path, ["v"], ["x"], TS)
    assert info.value.key == "plant.inputs[0]"
    with pytest.raises(ScenarioError):
        CoSimSession(path, ["u"], ["x"], 0.0)
    s = CoSimSession(path, ["u"], ["x"], TS, parameters={"T": -1.0})
    with pytest.raises(FMUError, match="step\\(\\) before reset"):
        s.step([0.0])
    with pytest.raises(FMUError) as info:
        s.reset()
    err = info.value
    assert err.function == "fmi2ExitInitializationMode" and err.status == "Error"
    assert "T = -1" in err.log and "FMU log" in str(err) and err.fmu == path.name
    assert "T = -1" in s.log
    s.close()
    s.close()                                         # idempotent
    with pytest.raises(FMUError, match="closed"):
        s.reset()


@pytest.mark.parametrize("version", [2, 3])
def test_simulate_me_grid_and_activity_before_input_jump(fmus, version):
    path = fmus["SaturationLink", version]
    U = np.r_[np.full(50, 1.0), np.full(50, -0.2)][:, None]
    me = simulate_me(path, ["u"], ["x", "x_limited"], U, TS, start={"x": 0.5})
    with CoSimSession(path, ["u"], ["x", "x_limited"], TS) as s:
        cs = s.simulate(U, start={"x": 0.5})
    assert me.shape == (101, 2) and me[0, 0] == 0.5
    # Y[50] is at t = 0.5 before the input turns: still on the limit, as the CS session reports it
    assert me[50, 1] == 1 and cs[50, 1] == 1 and me[51, 1] == 0
    np.testing.assert_array_equal(me[:, 1], cs[:, 1])
    # CVode at rtol 1e-8 against RK4 with located events: 1e-6 of a unit-scale state
    np.testing.assert_allclose(me[:, 0], cs[:, 0], atol=1e-6)
    t_hit = 0.1 * math.log((2.0 - 0.5) / (2.0 - 1.0))
    t = np.arange(101) * TS
    assert np.all(me[(t > t_hit + 1e-9) & (t <= 0.5), 0] == 1.0)


def test_simulate_me_parameters_and_errors(fmus):
    path = fmus["SaturationLink", 2]
    Y = simulate_me(path, ["u"], ["x"], np.full((40, 1), 1.0), TS, parameters={"D": 0.5})
    assert Y[-1, 0] == 0.5
    with pytest.raises(FMUError) as info:
        simulate_me(path, ["u"], ["x"], np.full((10, 1), 1.0), TS, parameters={"T": -0.1})
    assert "T = -0.1" in info.value.log
    with pytest.raises(ScenarioError):
        simulate_me(path, ["u"], ["y"], np.zeros((10, 1)), TS)


@pytest.mark.parametrize("version", [2, 3])
def test_model_exchange_instance_gives_the_free_right_hand_side(fmus, version):
    """SaturationLink x' = (k u - x) / T off its bound: k = 2, T = 0.1 (fmus/SaturationLink)."""
    path = fmus["SaturationLink", version]
    with ModelExchangeInstance(path, ["u"], parameters={"T": 0.2}, start={"x": 0.25}) as me:
        assert me.states == ("x",)
        np.testing.assert_array_equal(me.state_vector(), [0.25])
        assert me.nominals()[0] > 0
        # exact in double: (2 * 0.25 - 0.5) / 0.2 and (2 * -1 - 0.1) / 0.2
        assert me.derivatives(np.array([0.5]), np.array([0.25]))[0] == 0.0
        assert me.derivatives([0.1], [-1.0])[0] == pytest.approx(-10.5, rel=1e-15)
    assert me._fmu is None and me._unzipdir is None  # freed and removed
    with pytest.raises(FMUError, match="closed"):
        me.derivatives([0.0], [0.0])


def test_model_exchange_instance_frees_what_a_failed_open_made(fmus, monkeypatch):
    import shutil as shutil_module

    removed = []
    real_rmtree = shutil_module.rmtree
    monkeypatch.setattr("cosim.fmu.instance.shutil.rmtree",
                        lambda p, **kw: (removed.append(p), real_rmtree(p, **kw)))
    with pytest.raises(FMUError) as info:
        ModelExchangeInstance(fmus["SaturationLink", 2], ["u"], parameters={"T": -0.1})
    assert info.value.function == "fmi2ExitInitializationMode"
    assert "T = -0.1" in info.value.log
    assert len(removed) == 1 and not Path(removed[0]).exists()


def test_settable_before_initialization_follows_the_fmi_tables():
    from cosim.fmu import FMUVariable, default_initial, nearest_names, settable_before_init

    def var(causality, variability="continuous", initial=""):
        return FMUVariable(name="v", vr=0, causality=causality, type="Real",
                           variability=variability, initial=initial)

    # FMI 2.0 2.2.7 / FMI 3.0 2.4.7.4: defaults of initial by causality and variability.
    assert default_initial(var("parameter", "fixed")) == "exact"
    assert default_initial(var("calculatedParameter", "fixed")) == "calculated"
    assert default_initial(var("output")) == "calculated"
    assert default_initial(var("local", "constant")) == "exact"
    assert settable_before_init(var("output", initial="exact"))
    assert settable_before_init(var("local", initial="approx"))
    assert settable_before_init(var("input"))
    assert settable_before_init(var("parameter", "tunable"))
    assert not settable_before_init(var("output", initial="calculated"))
    assert not settable_before_init(var("output"))
    assert not settable_before_init(var("local", "constant"))
    assert not settable_before_init(var("calculatedParameter", "fixed"))
    assert nearest_names("PHI", ["phi", "p", "omega"])[0] == "phi"


def test_starts_taken_is_check_starts_rule_on_a_batch():
    plant = PlantConfig(fmu="x.fmu", states=["a", "b"], outputs=["a"], inputs=["u"], ts=0.01,
                        input_min=[-1.0], input_max=[1.0])
    rng = np.random.default_rng(0)
    want = rng.normal(scale=[0.5, 50.0], size=(400, 2))
    # within, just within, just beyond the 1e-6 relative (absolute below 1) tolerance, NaN
    tol = 1e-6 * np.maximum(1.0, np.abs(want))
    step = rng.choice([0.0, 0.5, 1.0, 1.0 + 1e-9, 3.0], size=want.shape) * rng.choice([-1, 1], size=want.shape)
    got = want + step * tol
    got[::37, 1] = np.nan
    expected = []
    for w, g in zip(want, got):
        try:
            check_start(plant, w, g)
            expected.append(True)
        except FMUError:
            expected.append(False)
    assert starts_taken(want, got).tolist() == expected
    assert 0 < sum(expected) < len(expected)
