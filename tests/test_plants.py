"""Our plant FMUs: standard compliance, limiter semantics against analytic solutions and an
independent scipy integration (fmus/make_references.py), CS vs ME, FMI 2.0 vs 3.0, the LQR figures
of plants.md, bad values; and the plant registry of cosim.plants."""

import ctypes
import math
import zipfile

import numpy as np
import pytest
from scipy.optimize import brentq

from cosim.errors import FMUError, ScenarioError
from cosim.fmu import CoSimSession, read_model, simulate_me
from cosim.plants import (PLANT_NAMES, build_plant, describe_fmu, fmus_dir, list_plants,
                          resolve_fmu)

TS = 0.01
OUTPUTS = {
    "SaturationLink": ["x", "x_limited"],
    "HardStopLink": ["x1", "x2", "at_stop"],
    "HydraulicDrive": ["gamma", "p", "omega", "phi", "gamma_limited", "p_limited"],
}
PARAMETERS = {
    "SaturationLink": ["k", "T", "D", "solver_step"],
    "HardStopLink": ["k", "T", "xi", "D", "solver_step"],
    "HydraulicDrive": ["E", "V", "G", "q", "L", "J", "b", "D1", "D2", "T_g", "k", "solver_step"],
}
STATES = {"SaturationLink": ["x"], "HardStopLink": ["x1", "x2"],
          "HydraulicDrive": ["gamma", "p", "omega", "phi"]}


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("plants")
    return {(n, v): build_plant(n, v, out_dir=out) for n in PLANT_NAMES for v in (2, 3)}


def _reference(name):
    return np.genfromtxt(fmus_dir() / name / "reference.csv", delimiter=",", names=True,
                         skip_header=1)


def _simulate_cs(path, outputs, U, start=None, parameters=None, ts=TS):
    with CoSimSession(path, ["u"], outputs, ts, parameters=parameters) as s:
        return s.simulate(np.asarray(U, float).reshape(-1, 1), start=start)


# ---- standard compliance -------------------------------------------------------------------------

@pytest.mark.parametrize("name", PLANT_NAMES)
@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_validate_finds_no_problem(fmus, name, version):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus[name, version])) == []


@pytest.mark.parametrize("name", PLANT_NAMES)
@pytest.mark.parametrize("version", [2, 3])
def test_runs_in_fmpy_as_cs_and_me(fmus, name, version):
    from fmpy import simulate_fmu

    path = str(fmus[name, version])
    results = [simulate_fmu(path, fmi_type=kind, stop_time=0.5, output_interval=TS,
                            start_values={"u": 1.0}, record_events=False)
               for kind in ("CoSimulation", "ModelExchange")]
    for r in results:
        assert len(r) == 51
    for state in STATES[name]:
        cs, me = results[0][state], results[1][state]
        assert np.all(np.isfinite(cs))
        # FMPy's default CVode tolerance (rtol 1e-5 of the nominal): the two agree to a few 1e-3
        np.testing.assert_allclose(cs, me, atol=0.01 * read_model(path).variables[state].nominal)


@pytest.mark.parametrize("name", PLANT_NAMES)
@pytest.mark.parametrize("version", [2, 3])
def test_variables_follow_design_and_c_table(fmus, name, version, tmp_path):
    model = read_model(fmus[name, version])
    assert model.interfaces == ("cs", "me")
    v = model.variables
    assert v["u"].causality == "input"
    for s in STATES[name]:
        assert (v[s].causality, v[s].initial) == ("output", "exact")
        assert v[s].nominal is not None and v[s].nominal > 0
    for p in PARAMETERS[name]:
        assert v[p].causality == "parameter" and v[p].variability == "fixed"
        assert v[p].start is not None
    assert model.n_states == len(STATES[name])
    # the C variable table (exported for this check) names each value reference the same
    with zipfile.ZipFile(fmus[name, version]) as z:
        lib = [n for n in z.namelist() if n.startswith("binaries/") and n.endswith(".so")][0]
        z.extract(lib, tmp_path)
    dll = ctypes.CDLL(str(tmp_path / lib))
    dll.cosim_variable_name.restype = ctypes.c_char_p
    dll.cosim_variable_name.argtypes = [ctypes.c_uint]
    for var in v.values():
        assert dll.cosim_variable_name(var.vr).decode() == var.name
    assert dll.cosim_variable_name(len(v)) is None


def test_units_and_derived_coefficients_of_hydraulic_drive(fmus):
    v = read_model(fmus["HydraulicDrive", 2]).variables
    assert (v["p"].unit, v["gamma"].unit, v["omega"].unit, v["u"].unit) == ("MPa", "rad", "rad/s", "V")
    s = {n: v[n].start for n in PARAMETERS["HydraulicDrive"]}
    # the coefficients of plants.md in MPa (to its printed digits; G = 3.333e-3 gives 5832.75)
    assert s["k"] / s["T_g"] == pytest.approx(1.2)
    assert s["E"] / s["V"] * s["G"] / 1e6 == pytest.approx(5833.3, rel=1e-4)
    assert s["E"] * s["L"] / s["V"] == pytest.approx(3.5)
    assert s["E"] / s["V"] * s["q"] / 1e6 == pytest.approx(11.14, rel=1e-3)
    assert s["q"] * 1e6 / s["J"] == pytest.approx(6.366)


# ---- SaturationLink --------------------------------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3])
def test_saturation_step_below_limit_is_analytic(fmus, version):
    path = fmus["SaturationLink", version]
    n, u = 100, 0.4
    t = np.arange(n + 1) * TS
    exact = 2.0 * u * (1 - np.exp(-t / 0.1))
    cs = _simulate_cs(path, ["x", "x_limited"], np.full(n, u))
    # RK4 at solver_step / T = 0.01 has a global error ~1e-11 here: 1e-9 is rounding plus margin
    np.testing.assert_allclose(cs[:, 0], exact, rtol=0, atol=1e-9)
    assert np.all(cs[:, 1] == 0)
    me = simulate_me(path, ["u"], ["x"], np.full((n, 1), u), TS)
    # CVode at rtol 1e-8 (simulate_me's default) stays within 1e-6 of the state's scale
    np.testing.assert_allclose(me[:, 0], exact, rtol=0, atol=1e-6)


@pytest.mark.parametrize("version", [2, 3])
def test_saturation_holds_limit_exactly_and_leaves_when_input_turns(fmus, version):
    path = fmus["SaturationLink", version]
    U = np.r_[np.full(50, 1.0), np.full(50, -0.2)]   # k u = 2 > D, then -0.4 < D
    t = np.arange(101) * TS
    t_hit = -0.1 * math.log(1 - 1.0 / 2.0)             # 0.0693 s
    for Y in (_simulate_cs(path, ["x", "x_limited"], U),
              simulate_me(path, ["u"], ["x", "x_limited"], U[:, None], TS)):
        on = (t > t_hit + 1e-9) & (t <= 0.5)
        assert np.all(Y[on, 0] == 1.0)                  # exactly D, not D +- integration error
        assert np.all(Y[on, 1] == 1)
        after = t > 0.5
        exact = -0.4 + 1.4 * np.exp(-(t[after] - 0.5) / 0.1)
        # leaves at once when the push turns inward: the free response from D (tolerances as above)
        np.testing.assert_allclose(Y[after, 0], exact, atol=1e-6)
        assert np.all(Y[after, 1] == 0)
        before = t < t_hit
        np.testing.assert_allclose(Y[before, 0], 2 * (1 - np.exp(-t[before] / 0.1)), atol=1e-6)


def test_saturation_parameters_change_before_initialization(fmus):
    Y = _simulate_cs(fmus["SaturationLink", 2], ["x"], np.full(60, 1.0), parameters={"D": 0.5, "k": 3.0})
    t = np.arange(61) * TS
    free = 3.0 * (1 - np.exp(-t / 0.1))
    np.testing.assert_allclose(Y[free < 0.5, 0], free[free < 0.5], atol=1e-9)
    assert np.all(Y[free > 0.5, 0] == 0.5)


# ---- references by the independent scipy integration ---------------------------------------------------

# CS: RK4 + located events vs DOP853 at rtol 1e-11: measured <= 7e-8 (p in MPa), so 1e-6 of the
# nominal. ME: FMPy CVode at rtol 1e-8 accumulates to <= 9e-5 rad on phi: 2e-5 of the nominal.
@pytest.mark.parametrize("name", PLANT_NAMES)
@pytest.mark.parametrize("version", [2, 3])
def test_matches_independent_reference(fmus, name, version):
    ref = _reference(name)
    path = fmus[name, version]
    model = read_model(path)
    outs = OUTPUTS[name]
    U = ref["u"][:-1]
    cs = _simulate_cs(path, outs, U)
    me = simulate_me(path, ["u"], outs, U[:, None], TS)
    for j, o in enumerate(outs):
        if o in STATES[name]:
            nominal = model.variables[o].nominal
            np.testing.assert_allclose(cs[:, j], ref[o], rtol=0, atol=1e-6 * nominal, err_msg=o)
            np.testing.assert_allclose(me[:, j], ref[o], rtol=0, atol=2e-5 * nominal, err_msg=o)
        else:
            np.testing.assert_array_equal(cs[:, j], ref[o], err_msg=o)
            np.testing.assert_array_equal(me[:, j], ref[o], err_msg=o)
    limited = [o for o in outs if o not in STATES[name]]
    for o in limited:  # the reference input reaches both bounds of every limiter
        assert set(np.unique(ref[o])) == {-1.0, 0.0, 1.0}, o


# ---- HardStopLink --------------------------------------------------------------------------------------

def _free_position(t, ku=1.0, T=0.05, xi=0.3):
    """Analytic x1(t) of the free link from rest under a step k u (underdamped)."""
    wd = math.sqrt(1 - xi**2) / T
    return ku * (1 - math.exp(-xi * t / T) * (math.cos(wd * t) + xi / math.sqrt(1 - xi**2) * math.sin(wd * t)))


@pytest.mark.parametrize("version", [2, 3])
def test_hard_stop_impact_resets_velocity_and_times_agree(fmus, version):
    from fmpy import simulate_fmu

    path = fmus["HardStopLink", version]
    t_exact = brentq(lambda t: _free_position(t) - 0.5, 1e-4, 0.06)
    h = 1e-3  # the default solver_step
    n = 200
    cs = _simulate_cs(path, ["x1", "x2", "at_stop"], np.full(n, 1.0), ts=h)
    t = np.arange(n + 1) * h
    k_cs = np.argmax(cs[:, 2] == 1)
    t_cs = t[k_cs]                                   # first sample on the stop: t* <= t_cs < t* + h
    assert np.all(cs[k_cs:, 0] == 0.5) and np.all(cs[k_cs:, 1] == 0.0)
    assert cs[k_cs - 1, 1] > 1.0                     # it arrived fast: the reset is a jump
    me = simulate_fmu(str(path), fmi_type="ModelExchange", stop_time=0.2, output_interval=h,
                      start_values={"u": 1.0}, relative_tolerance=1e-8, record_events=True)
    k_me = np.argmax(me["at_stop"] == 1)
    t_me = me["time"][k_me]                          # the located event time itself
    assert me["x2"][k_me] == 0.0 and np.all(me["x2"][k_me:] == 0.0)
    assert t_me == pytest.approx(t_exact, abs=1e-7)  # CVode event location vs the closed form
    assert 0 <= t_cs - t_me <= h                     # within one solver step
    assert t_cs - t_exact < h
    # the CS solver's own located event time (logged with debug logging): bisection to 1e-13 s
    with CoSimSession(path, ["u"], ["x1"], TS, debug_logging=True) as s:
        s.simulate(np.full((10, 1), 1.0))
        events = [float(line.rsplit("=", 1)[1]) for line in s.log.splitlines() if "event at t" in line]
    assert len(events) == 1
    assert events[0] == pytest.approx(t_exact, abs=1e-9)  # brentq's xtol and RK4's error, not h
    assert abs(events[0] - t_me) <= h


@pytest.mark.parametrize("name, amplitude", [("SaturationLink", 1.0), ("HardStopLink", 0.8),
                                             ("HydraulicDrive", 10.0)])
def test_me_event_count_is_bounded_through_limiter_hits(fmus, name, amplitude):
    """Every event beyond the input jumps is a limiter hit or leave; none chatters. (A ZOH input:
    FMPy evaluates the derivatives with a stale linearly interpolated input, which stalls CVode.)"""
    from fmpy import simulate_fmu

    path = fmus[name, 2]
    hold, n = 0.05, 60
    t = np.arange(n + 1) * hold
    u = amplitude * np.sin(2 * np.pi * 1.0 * t[:-1])
    table = np.zeros(2 * n, dtype=[("time", float), ("u", float)])
    table["time"][0::2], table["time"][1::2] = t[:-1], t[1:]
    table["u"][0::2] = table["u"][1::2] = u
    calls = []
    result = simulate_fmu(str(path), fmi_type="ModelExchange", stop_time=t[-1], output_interval=TS,
                          input=table, relative_tolerance=1e-8, record_events=True,
                          fmi_call_logger=lambda m: calls.append(m) if m.startswith("fmi2EnterEventMode") else None)
    activity = [o for o in OUTPUTS[name] if o not in STATES[name]]
    transitions = sum(int(np.count_nonzero(np.diff(result[a]))) for a in activity)
    assert transitions >= 4 * len(activity)          # 3 periods: hits and leaves happened
    input_events = n - 1
    # at most one state event per transition (one at an input jump needs none), 2 spare
    assert len(calls) - input_events <= transitions + 2, (len(calls), transitions)


# ---- HydraulicDrive --------------------------------------------------------------------------------------

def test_hydraulic_drive_cs_and_me_agree_through_both_limiters(fmus):
    path = fmus["HydraulicDrive", 2]
    outs = OUTPUTS["HydraulicDrive"]
    t = np.arange(400) * TS
    # within the declared actuator range +-10 V (the FMU refuses more)
    U = (7.0 * np.sign(np.sin(2 * np.pi * t / 1.3)) + 3.0 * np.sin(2 * np.pi * 2.1 * t))[:, None]
    cs = _simulate_cs(path, outs, U[:, 0])
    me = simulate_me(path, ["u"], outs, U, TS, relative_tolerance=1e-12)
    assert set(np.unique(cs[:, 4])) == {-1, 0, 1} and set(np.unique(cs[:, 5])) == {-1, 0, 1}
    dev = np.abs(cs[:, :4] - me[:, :4]).max(axis=0)
    # measured max |CS - ME| (gamma, p, omega, phi) = (5e-10 rad, 7e-8 MPa, 3e-8 rad/s, 4e-8 rad)
    # with CVode at rtol 1e-12 (at 1e-8: up to 1.4e-4 rad on phi, CVode's own error); bound:
    # 2e-8 of the nominals, about 5x the measured
    nominal = np.array([0.3, 20.0, 100.0, 10.0])
    assert np.all(dev <= 2e-8 * nominal), dev
    # the activity agrees except possibly at a sample next to a switching instant
    assert np.count_nonzero(cs[:, 4:] != me[:, 4:]) <= 4


def _metrics(phi, phi0):
    t = np.arange(len(phi)) * TS
    out = {}
    for band in (0.02, 0.05):
        outside = np.nonzero(np.abs(phi) > band * abs(phi0))[0]
        out[band] = t[outside[-1] + 1] if len(outside) else 0.0
    out["overshoot"] = max(0.0, np.max(-np.sign(phi0) * phi)) / abs(phi0)
    return out


@pytest.mark.parametrize("version", [2, 3])
def test_lqr_closed_loop_reproduces_plants_md(fmus, version):
    K = np.array([55.74, 0.4566, 0.8879, 6.524])
    with CoSimSession(fmus["HydraulicDrive", version], ["u"], ["gamma", "p", "omega", "phi"], TS) as s:
        x = s.reset(start={"omega": 50.0, "phi": 1.0})
        phi = [x[3]]
        for _ in range(500):
            x = s.step([np.clip(-K @ x, -10.0, 10.0)])
            phi.append(x[3])
    m = _metrics(np.array(phi), 1.0)
    # plants.md: settling 2 % 1.58 s, 5 % 1.47 s, overshoot 138 % of phi0; within 2 %
    assert m[0.02] == pytest.approx(1.58, rel=0.02)
    assert m[0.05] == pytest.approx(1.47, rel=0.02)
    assert m["overshoot"] == pytest.approx(1.38, rel=0.02)
    assert max(phi) == pytest.approx(11.0, abs=0.5)  # braking at relief pressure carries phi to ~11 rad


@pytest.mark.parametrize("name", PLANT_NAMES)
def test_cs_fmi2_and_fmi3_agree(fmus, name):
    ref = _reference(name)
    U = ref["u"][:-1]
    y2 = _simulate_cs(fmus[name, 2], OUTPUTS[name], U)
    y3 = _simulate_cs(fmus[name, 3], OUTPUTS[name], U)
    np.testing.assert_array_equal(y2, y3)  # the same C model and solver: bit-identical


# ---- bad values ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("name, parameters, message", [
    ("SaturationLink", {"T": -0.1}, "T = -0.1"),
    ("HardStopLink", {"xi": -1.0}, "xi = -1"),
    ("HydraulicDrive", {"T_g": 0.0}, "T_g = 0"),
    ("HydraulicDrive", {"solver_step": -1e-3}, "solver_step"),
])
def test_bad_parameter_is_an_fmi_error_with_log(fmus, version, name, parameters, message):
    with CoSimSession(fmus[name, version], ["u"], STATES[name], TS, parameters=parameters) as s:
        with pytest.raises(FMUError) as info:
            s.reset()
    assert info.value.function == f"fmi{version}ExitInitializationMode"
    assert info.value.status == "Error"
    assert message in info.value.log


@pytest.mark.parametrize("version", [2, 3])
def test_nan_input_and_out_of_range_start_are_fmi_errors(fmus, version):
    path = fmus["HydraulicDrive", version]
    with CoSimSession(path, ["u"], ["phi"], TS) as s:
        s.reset()
        with pytest.raises(FMUError) as info:
            s.step([float("nan")])
        assert info.value.function == ("fmi2SetReal" if version == 2 else "fmi3SetFloat64")
        assert "not a finite number" in info.value.log
        s.reset()                                   # the session recovers by a reset
        assert np.isfinite(s.step([1.0])).all()
        with pytest.raises(FMUError) as info:
            s.reset(start={"p": 25.0})
        assert "outside the relief setting" in info.value.log


@pytest.mark.parametrize("version", [2, 3])
def test_illegal_call_sequence_is_an_fmi_error(fmus, version, tmp_path):
    from fmpy import extract
    from fmpy.fmi1 import FMICallException

    path = fmus["SaturationLink", version]
    model = read_model(path)
    unzip = extract(str(path), unzipdir=str(tmp_path / "x"))
    log = []
    if version == 2:
        from fmpy.fmi2 import FMU2Slave, defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        fmu = FMU2Slave(guid=model.guid, unzipDirectory=unzip, modelIdentifier="SaturationLink")
        cb = fmi2CallbackFunctions()
        logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log.append(msg.decode()))
        cb.logger, cb.allocateMemory, cb.freeMemory = logger, defaultCallbacks.allocateMemory, defaultCallbacks.freeMemory
        fmu.instantiate(callbacks=cb)
    else:
        from fmpy.fmi3 import FMU3Slave

        fmu = FMU3Slave(guid=model.guid, unzipDirectory=unzip, modelIdentifier="SaturationLink")
        fmu.instantiate(logMessage=lambda env, status, cat, msg: log.append(msg.decode()))
    try:
        with pytest.raises(FMICallException):
            fmu.doStep(0.0, TS)                      # before initialization
        assert any("illegal call sequence" in m for m in log)
        fmu.reset()
        if version == 2:
            fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        with pytest.raises(FMICallException):
            fmu.setReal([read_model(path).variables["T"].vr], [0.2]) if version == 2 else \
                fmu.setFloat64([read_model(path).variables["T"].vr], [0.2])
        assert any("only before fmiExitInitializationMode" in m for m in log)
        with pytest.raises(FMICallException):
            fmu.doStep(0.5, TS)                      # wrong communication point
        fmu.terminate()
    finally:
        fmu.freeInstance()


# ---- registry ------------------------------------------------------------------------------------------

def test_build_plant_caches_by_source_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "cache"))
    first = build_plant("SaturationLink", 2)
    mtime = first.stat().st_mtime_ns
    assert build_plant("SaturationLink", 2) == first and first.stat().st_mtime_ns == mtime
    assert resolve_fmu("SaturationLink") == first
    assert first.name == "SaturationLink-fmi2.fmu" and first.parent.parent == tmp_path / "cache"
    # a copy of the sources with one edit lands under another hash
    import shutil

    fmus = tmp_path / "fmus"
    shutil.copytree(fmus_dir(), fmus)
    (fmus / "SaturationLink" / "model.c").write_text(
        (fmus / "SaturationLink" / "model.c").read_text() + "\n/* edited */\n")
    monkeypatch.setenv("COSIM_FMUS_DIR", str(fmus))
    second = build_plant("SaturationLink", 2)
    assert second != first and second.is_file()


def test_resolve_fmu_and_listing(fmus, tmp_path):
    path = fmus["HardStopLink", 3]
    assert resolve_fmu(str(path)) == path
    with pytest.raises(ScenarioError, match="HardStopLink"):
        resolve_fmu("HardStopLnk")
    with pytest.raises(ScenarioError, match="not found"):
        resolve_fmu(str(tmp_path / "missing.fmu"))
    names = [p["name"] for p in list_plants()]
    assert names == list(PLANT_NAMES)
    text = describe_fmu(fmus["HydraulicDrive", 2])
    assert "FMI 2" in text and "p" in text and "[MPa]" in text and "solver_step" in text


@pytest.mark.parametrize("version", [2, 3])
def test_a_mode_switch_at_an_event_reports_changed_continuous_states(fmus, version, tmp_path):
    """Leaving the bound moves no state but changes the right-hand side: the event update must
    say valuesOfContinuousStatesChanged so that an importer restarts its integrator (fmusim's
    CVODE otherwise aborts with "Root found at and very near t"); with nothing switching it
    must not."""
    import fmpy

    path = fmus["SaturationLink", version]
    model = read_model(path)
    vr = {n: model.variables[n].vr for n in ("x", "u", "x_limited")}
    unzipdir = fmpy.extract(str(path), unzipdir=str(tmp_path / "unzip"))
    if version == 3:
        from fmpy.fmi3 import FMU3Model

        fmu = FMU3Model(guid=model.guid, unzipDirectory=unzipdir, modelIdentifier="SaturationLink")
        fmu.instantiate()
        set_real, get_integer = fmu.setFloat64, fmu.getInt32
        update = fmu.updateDiscreteStates
    else:
        from fmpy.fmi2 import FMU2Model

        fmu = FMU2Model(guid=model.guid, unzipDirectory=unzipdir, modelIdentifier="SaturationLink")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        set_real, get_integer = fmu.setReal, fmu.getInteger
        update = fmu.newDiscreteStates
    try:
        # x on its bound D = 1 with k u = 2 pushing outward: limited from the start
        set_real([vr["x"], vr["u"]], [1.0, 1.0])
        fmu.enterInitializationMode(**({"startTime": 0.0} if version == 3 else {}))
        fmu.exitInitializationMode()
        update()
        fmu.enterContinuousTimeMode()
        assert get_integer([vr["x_limited"]]) == [1]
        set_real([vr["u"]], [-1.0])  # the push turns inward: the limiter is left
        fmu.enterEventMode()
        values_changed = update()[3]
        assert get_integer([vr["x_limited"]]) == [0]
        assert values_changed
        assert not update()[3]  # a second update switches nothing
        fmu.terminate()
    finally:
        fmu.freeInstance()


_ARRAYS_FMI3 = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="Arrays" instantiationToken="{0}">
  <ModelExchange modelIdentifier="ArraysME"/>
  <CoSimulation modelIdentifier="ArraysCS" hasEventMode="true"/>
  <ScheduledExecution modelIdentifier="ArraysSE"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
    <UInt64 name="n" valueReference="1" causality="structuralParameter" variability="fixed"
            start="2"/>
    <Float64 name="A" valueReference="2" causality="parameter" variability="fixed"
             start="1 2 3 4 5 6" unit="m">
      <Dimension valueReference="1"/>
      <Dimension start="3"/>
    </Float64>
    <Float64 name="y" valueReference="3" causality="output" variability="continuous">
      <Dimension start="3"/>
    </Float64>
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="3"/>
  </ModelStructure>
</fmiModelDescription>
"""


def test_describe_fmu_shows_every_interface_and_array_dimensions(fmus, tmp_path):
    fmu = tmp_path / "Arrays.fmu"
    with zipfile.ZipFile(fmu, "w") as z:  # a model description is all describe_fmu reads
        z.writestr("modelDescription.xml", _ARRAYS_FMI3)
    model = read_model(fmu)
    assert model.interfaces == ("cs", "me", "se")
    assert model.variables["A"].shape == (2, 3) and model.variables["A"].dimensions == ("n", "3")
    text = describe_fmu(fmu).splitlines()
    assert "  Co-Simulation (cs): modelIdentifier ArraysCS; hasEventMode" in text
    assert "  Model Exchange (me): modelIdentifier ArraysME" in text
    assert "  Scheduled Execution (se): modelIdentifier ArraysSE" in text
    assert any(line.split()[:4] == ["A", "Float64[n,", "3]", "shape"] and "(2, 3)" in line
               and "[m]" in line for line in text), text
    assert any(line.split()[:2] == ["y", "Float64[3]"] for line in text), text
    assert "structuralParameters:" in text
    ours = describe_fmu(fmus["HydraulicDrive", 3])
    assert "Co-Simulation (cs): modelIdentifier HydraulicDrive" in ours
    assert "Model Exchange (me): modelIdentifier HydraulicDrive" in ours
    assert "Scheduled Execution" not in ours


# ---- the FMI reference importer (fmusim) ----------------------------------------------------------

def _fmusim_bench():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "fmusim.py"
    spec = importlib.util.spec_from_file_location("bench_fmusim", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fmusim_runs_every_plant_in_cs_and_me_cvode(tmp_path):
    """bench/fmusim.py's acceptance: all six FMUs finish in fmusim CS and ME with CVODE (the
    ME run used to abort with "Root found at and very near t" after a limiter was left) and
    stay within its limits of the scipy references."""
    bench = _fmusim_bench()
    fmusim = bench.find_fmusim()
    if fmusim is None:
        pytest.skip("fmusim not available: set FMUSIM to a Reference-FMUs fmusim binary built "
                    "with CVODE (see bench/fmusim.py)")
    results = bench.run_all(fmusim, tmp_path)
    assert len(results) == 20  # 6 FMUs x CS/ME x the inputs (the HydraulicDrive has one)
    failed = {key: r["error"] for key, r in results.items() if r["error"]}
    assert not failed
    out_of_limit = [key for key, r in results.items() if not r["ok"]]
    assert not out_of_limit, bench.format_table(results)


# ---- declared input ranges and loss of accuracy --------------------------------------------------

DECLARED_U = {"SaturationLink": 100.0, "HardStopLink": 100.0, "HydraulicDrive": 10.0}


@pytest.mark.parametrize("name", PLANT_NAMES)
@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_an_input_beyond_its_declared_range_is_an_fmi_error_with_a_message(fmus, name, version,
                                                                           side):
    path = fmus[name, version]
    bound = DECLARED_U[name]
    u = read_model(path).variables["u"]
    assert (u.min, u.max) == (-bound, bound), "the model description declares the range"
    outs = OUTPUTS[name]
    # on the bound is fine; twice beyond it is refused at the first step, with the reason logged
    _simulate_cs(path, outs, [side * bound] * 3)
    with pytest.raises(FMUError) as info:
        _simulate_cs(path, outs, [0.0, side * 2 * bound])
    err = info.value
    assert err.function == f"fmi{version}SetFloat64" if version == 3 else "fmi2SetReal"
    assert err.status == "Error" and "outside its declared range" in err.log


def test_a_solver_step_too_large_for_the_dynamics_reports_loss_of_accuracy(fmus):
    import warnings

    from cosim.errors import FMUWarning

    path = fmus["SaturationLink", 2]
    outs = OUTPUTS["SaturationLink"]
    # T = 2 ms against an RK4 step of 10 ms: lambda h = -5, beyond RK4's stability limit -2.79
    fast = {"T": 0.002, "solver_step": 0.01}
    with pytest.warns(FMUWarning, match="loss of accuracy"):
        y = _simulate_cs(path, outs, [0.2] * 5, parameters=fast)
    # independent check that the states are wrong: the exact response of T x' = k u - x
    exact = 0.4 * (1 - np.exp(-np.arange(6) * TS / 0.002))
    assert np.abs(y[:, 0] - exact).max() > 0.1
    # the default step (1 ms) on the same plant is accurate, and says nothing
    with warnings.catch_warnings():
        warnings.simplefilter("error", FMUWarning)
        y = _simulate_cs(path, outs, [0.2] * 5, parameters={"T": 0.002})
    np.testing.assert_allclose(y[:, 0], exact, atol=1e-3)  # RK4 at lambda h = -0.5
