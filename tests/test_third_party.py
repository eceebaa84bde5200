"""A plant FMU that our C runtime did not build: scenarios/third_party/carriage.py, exported with
PythonFMU (Co-Simulation only, states as outputs with initial="calculated", start values through
parameters, a speed saturation and hard end stops), through check and the whole chain."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import FMUError, ScenarioError

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "scenarios" / "third_party" / "carriage.py"
TOML = ROOT / "scenarios" / "third_party.toml"
# The plant's parameters (carriage.py): drive gain k (m/s per V), lag T (s).
K, T = 0.1, 0.05


@pytest.fixture(scope="module")
def carriage(tmp_path_factory) -> Path:
    pytest.importorskip("pythonfmu")
    out = tmp_path_factory.mktemp("carriage")
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(SOURCE), "-d", str(out)],
                   check=True, capture_output=True, cwd=out)
    return out / "Carriage.fmu"


def _scenario(fmu: Path, output: Path, edit=None):
    from cosim.scenario import parse_scenario

    table = tomllib.loads(TOML.read_text())
    table["plant"]["fmu"] = str(fmu)
    table["output"] = str(output)
    if edit is not None:
        edit(table)
    return parse_scenario(table, path=str(TOML))


def _zoh():
    """Exact ZOH discretization at ts = 0.01 s of the Carriage between its limiters."""
    from scipy.linalg import expm

    m = np.zeros((3, 3))
    m[:2, :2] = [[0.0, 1.0], [0.0, -1.0 / T]]
    m[1, 2] = K / T
    e = expm(m * 0.01)
    return e[:2, :2], e[:2, 2:]


def test_check_accepts_the_template_and_refuses_what_cannot_work(carriage, tmp_path):
    from cosim.feasibility import check_scenario

    check_scenario(_scenario(carriage, tmp_path))

    def refused(edit):
        with pytest.raises(ScenarioError) as info:
            check_scenario(_scenario(carriage, tmp_path, edit))
        return info.value

    # linearize needs Model Exchange, which a PythonFMU does not have.
    err = refused(lambda t: t["baseline"].update(linear_model="linearize"))
    assert err.key == "baseline.linear_model" and "identify" in err.reason and "given" in err.reason
    # vel is initial="calculated": without its parameter it cannot be started anywhere.
    err = refused(lambda t: t["plant"]["initial_parameters"].pop("vel"))
    assert err.key == "plant.states[1]"
    assert "initial 'calculated'" in err.reason and "initial_parameters" in err.reason
    assert "vel0" in err.reason  # the candidate parameter
    # ... nor through a variable that is not a settable parameter.
    err = refused(lambda t: t["plant"]["initial_parameters"].update(vel="pos"))
    assert err.key == "plant.initial_parameters.vel" and "parameter" in err.reason
    # A misspelt state is reported at plant.states (case-insensitive nearest), not at a limiter.
    err = refused(lambda t: t["plant"].update(states=["Pos", "vel"]))
    assert err.key == "plant.states[0]" and "nearest: pos" in err.reason
    err = refused(lambda t: t["plant"]["limiters"][1].update(variable="Pos"))
    assert err.key == "plant.limiters[1].variable" and "nearest: pos" in err.reason


def test_cosim_check_refuses_linearize_without_model_exchange(carriage, tmp_path, capsys):
    from cosim.cli import main

    text = TOML.read_text().replace('"third_party/Carriage.fmu"', json.dumps(str(carriage)))
    (tmp_path / "ok.toml").write_text(text)
    assert main(["check", str(tmp_path / "ok.toml")]) == 0
    bad = text.replace('# linear_model = "given"', 'linear_model = "linearize"')
    (tmp_path / "bad.toml").write_text(bad)
    capsys.readouterr()
    assert main(["check", str(tmp_path / "bad.toml")]) == 2
    err = capsys.readouterr().err
    assert "[baseline.linear_model]" in err and "Model Exchange" in err and "identify" in err


def test_a_start_state_the_fmu_does_not_take_is_an_error_naming_it(carriage, tmp_path):
    from cosim.closed_loop import LinearController, run_closed_loop

    # k is a settable parameter, so check cannot tell; the read-back after initialization can.
    s = _scenario(carriage, tmp_path, lambda t: t["plant"]["initial_parameters"].update(pos="k"))
    ctl = LinearController([[0.0, 0.0]], s.plant.input_min, s.plant.input_max)
    with pytest.raises(FMUError, match="state 'pos'.*parameter 'k'"):
        run_closed_loop(carriage, s.plant, ctl, [[0.05, 0.0]], 0.1)
    good = run_closed_loop(carriage, _scenario(carriage, tmp_path).plant, ctl, [[0.05, 0.2]], 0.1)
    np.testing.assert_array_equal(good.x[0, 0], [0.05, 0.2])


def test_excitation_runs_start_from_the_states_asked_for(carriage, tmp_path):
    import concurrent.futures as cf

    from cosim.recording import record_excitation

    s = _scenario(carriage, tmp_path)
    starts = ((0.05, 0.0), (-0.05, 0.2))
    excitation = dataclasses.replace(s.excitation, signals=("sine",), frequencies=(1.0,),
                                     amplitudes=(1.0,), duration=0.2, start_states=starts)
    with cf.ThreadPoolExecutor(1) as pool, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # two runs cannot balance the categories
        rec = record_excitation(s.plant, excitation, tmp_path / "rec.npz", executor=pool,
                                progress=False)
    assert sorted(tuple(r.x[0]) for r in rec.runs) == sorted(starts)
    assert sorted(tuple(r.signal["start"]) for r in rec.runs) == sorted(starts)
    wrong = dataclasses.replace(s.plant, initial_parameters={"pos": "k", "vel": "vel0"})
    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(FMUError, match="state 'pos'"):
        record_excitation(wrong, excitation, tmp_path / "bad.npz", executor=pool, progress=False)


def _fast(table):
    """The template cut down to test size: fewer groups, runs and epochs."""
    table["excitation"].update(frequencies=[0.2, 1.0], runs_per_category=4, duration=1.5)
    table["imitator"].update(epochs=80, search=True, search_steps=0, search_target=1e-6)
    table["controller"].update(epochs=25, n_train=48, n_holdout=16, horizon=0.7)
    table["validation"].update(n_random=8, duration=1.2)


def _run_and_check_chain(scenario, search_missed: bool):
    """Run the chain on ``scenario``; check what the issue asks of it. Returns the result."""
    from cosim.export.controller_fmu import read_controller_fmu_info
    from cosim.pipeline import run_pipeline
    from cosim.recording import load_recording
    import onnx

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = run_pipeline(scenario, progress=False)
    run = scenario.run_dir
    # Excitation: sines and meanders from rest drive the position into a stop before the speed
    # saturates; the zero-mean designs fill "speed" alone.
    rec = load_recording(run / "record" / "recording.npz")
    counts = {c: v["runs"] for c, v in result.summary("record")["balance"]["counts"].items()}
    assert all(counts[c] > 0 for c in ("none", "speed", "stop", "all")), counts
    added = rec.meta["selection"]["zero_mean_added"]
    assert added["for"] == ["speed"] and added["filled"] == ["speed"]
    assert {r.signal["kind"] for r in rec.runs if r.category == "speed"} <= {"centered_meander",
                                                                           "doublets"}
    # LQR on the identified model: the Carriage's exact ZOH model (analytic), to rounding.
    lqr = json.loads((run / "controller" / "lqr.json").read_text())
    assert lqr["linear_model"] == "identify"
    ad, bd = _zoh()
    np.testing.assert_allclose(lqr["ad"], ad, atol=1e-10)
    np.testing.assert_allclose(lqr["bd"], bd, atol=1e-10)
    assert max(lqr["identification"]["residual_nrmse"].values()) < 1e-9
    # A structure search that misses its target: a warning and a report banner.
    missed = any("missed its target" in str(w.message) for w in caught)
    assert missed == search_missed
    assert bool(result.summary("imitator")["warnings"]) == search_missed
    assert ('class="banner"' in (run / "report" / "report.html").read_text()) == search_missed
    # The identified LQR settles; the network beats it on the test case.
    comparison = result.summary("validate")["comparison"]
    lqr_settling = comparison["LQR"]["settling_time"]["2%"]
    net_settling = comparison["network"]["settling_time"]["2%"]
    assert np.isfinite(lqr_settling) and net_settling < lqr_settling
    # Both exports passed their parity checks.
    check = json.loads({p.key: p.value for p in onnx.load(
        run / "export" / "controller.onnx").metadata_props}["cosim.check"])
    assert check["max_error"] <= check["tolerance"]
    parity = read_controller_fmu_info(run / "export" / "NeuralController.fmu")["parity"]
    assert parity["max_error"] <= parity["tolerance"]
    return result


def test_whole_chain_on_the_third_party_fmu_without_a_linear_model(carriage, tmp_path):
    from cosim.errors import TrainingError
    from cosim.pipeline import run_pipeline

    # The search target 1e-6 cannot be met: the missed search shows as a warning and a banner.
    _run_and_check_chain(_scenario(carriage, tmp_path, _fast), search_missed=True)
    # require_target turns it into an error (the recording is reused).
    strict = _scenario(carriage, tmp_path, lambda t: (_fast(t), t["imitator"].update(
        require_target=True, epochs=5, lbfgs=False)))
    with pytest.raises(TrainingError, match="require_target"):
        run_pipeline(strict, until="imitator", progress=False)


@pytest.mark.slow
def test_whole_chain_of_the_third_party_template_as_shipped(carriage, tmp_path):
    _run_and_check_chain(_scenario(carriage, tmp_path), search_missed=False)
