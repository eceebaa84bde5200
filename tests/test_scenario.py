"""Scenario files: parsing, key-path errors, cross-field checks and the check against the FMU."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest

from cosim.errors import ScenarioError
from cosim.feasibility import check_scenario
from cosim.scenario import load_scenario, parse_scenario, section_hash

ROOT = Path(__file__).resolve().parents[1]
# third_party.toml names an FMU built by PythonFMU, not kept in the repository:
# tests/test_third_party.py builds it and checks that scenario.
SCENARIOS = sorted(p for p in (ROOT / "scenarios").glob("*.toml") if p.stem != "third_party")

BASE = {
    "name": "t",
    "plant": {"fmu": "SaturationLink", "inputs": ["u"], "states": ["x"], "outputs": ["x"],
              "input_min": [-1.0], "input_max": [1.0], "ts": 0.01,
              "limiters": [{"name": "sat", "variable": "x", "lower": -1.0, "upper": 1.0,
                            "activity": "x_limited"}]},
}


def with_(path: str, value) -> dict:
    """A copy of BASE with the dotted key ``path`` set (``None`` deletes it)."""
    table = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node = table
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    if value is None:
        del node[last]
    else:
        node[last] = value
    return table


def error_of(table: dict, **kw) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(table, **kw)
    return info.value


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_ready_scenarios_parse(path):
    s = load_scenario(path)
    assert s.name == path.stem and len(s.hash) == 64
    assert s.validation.initial_state and len(s.validation.initial_state) == len(s.plant.states)


def test_hydraulic_drive_is_the_papers_example():
    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive.toml")
    p = s.plant
    assert (p.fmu, p.inputs, p.states, p.outputs) == (
        "HydraulicDrive", ("u",), ("gamma", "p", "omega", "phi"), ("phi",))
    assert (p.input_min, p.input_max, p.ts) == ((-10.0,), (10.0,), 0.01)
    assert [(l.name, l.variable, l.lower, l.upper, l.activity) for l in p.limiters] == [
        ("cradle", "gamma", -0.3, 0.3, "gamma_limited"), ("relief", "p", -20.0, 20.0, "p_limited")]
    assert s.validation.initial_state == (0.0, 0.0, 50.0, 1.0)
    assert (s.imitator.linear, s.imitator.hidden) == (4, (12,))
    assert (s.controller.hidden, s.controller.activation) == ((24, 8), "leaky_relu")


def test_unknown_key_names_its_path_and_the_nearest_key():
    err = error_of(with_("plant.input_maxx", [1.0]))
    assert err.key == "plant.input_maxx" and "did you mean 'input_max'" in str(err)
    err = error_of(with_("imitator", {"epoch": 3}))
    assert err.key == "imitator.epoch" and "'epochs'" in str(err)


def test_unknown_key_inside_a_limiter_names_the_index():
    table = copy.deepcopy(BASE)
    table["plant"]["limiters"][0]["uper"] = 2.0
    err = error_of(table)
    assert err.key == "plant.limiters[0].uper" and "'upper'" in str(err)


@pytest.mark.parametrize("path, value, expect", [
    ("plant.ts", "0.01", "expected a number"),
    ("plant.inputs", "u", "expected a list of string"),
    ("seed", 1.5, "expected an integer"),
    ("imitator.lbfgs", 1, "expected true or false"),
    ("plant.interface", "fmi", "is not one of 'cs', 'me'"),
])
def test_wrong_types_name_the_key(path, value, expect):
    err = error_of(with_(path, value))
    assert err.key == path and expect in str(err)


def test_wrong_type_inside_a_list_names_the_element():
    err = error_of(with_("plant.states", ["x", 3]))
    assert err.key == "plant.states[1]"


def test_missing_required_key():
    err = error_of(with_("plant.ts", None))
    assert err.key == "plant.ts" and "missing required key" in str(err)


def test_missing_fmu_file_is_named(tmp_path):
    err = error_of(with_("plant.fmu", "plants/Absent.fmu"), base_dir=tmp_path)
    assert err.key == "plant.fmu" and str(tmp_path / "plants" / "Absent.fmu") in str(err)


def test_fmu_path_is_relative_to_the_scenario_file(tmp_path):
    (tmp_path / "m.fmu").write_bytes(b"")
    (tmp_path / "s.toml").write_text(
        'name = "s"\n[plant]\nfmu = "m.fmu"\ninputs = ["u"]\nstates = ["x"]\noutputs = ["x"]\n'
        "input_min = [-1.0]\ninput_max = [1.0]\nts = 0.01\n")
    assert load_scenario(tmp_path / "s.toml").plant.fmu == str(tmp_path / "m.fmu")


@pytest.mark.parametrize("path, value, key", [
    ("plant.input_max", [1.0, 2.0], "plant.input_max"),
    ("plant.input_min", [2.0], "plant.input_max[0]"),
    ("plant.ts", 0.0, "plant.ts"),
    ("plant.limiters.0.variable", "y", "plant.limiters[0].variable"),
    ("plant.limiters.0.lower", 1.0, "plant.limiters[0].upper"),
    ("validation", {"initial_state": [0.0, 1.0]}, "validation.initial_state"),
    ("excitation", {"signals": ["square"]}, "excitation.signals[0]"),
    ("excitation", {"test_fraction": 1.0}, "excitation.test_fraction"),
    ("controller", {"mode": "tracking"}, "controller.reference_max"),
    ("validation", {"reference": {"times": [0.0, 1.0], "values": [1.0]}},
     "validation.reference.values"),
    ("validation", {"reference": {"times": [1.0, 0.5], "values": [1.0, 2.0]}},
     "validation.reference.times"),
    ("validation", {"reference": {"sine_amplitude": 1.0}}, "validation.reference.sine_frequency"),
    ("validation", {"reference": {"step_min": 2.0, "step_max": 1.0}},
     "validation.reference.step_max"),
    ("validation", {"reference": {"n_sequences": 5, "sequence_steps": 0}},
     "validation.reference.sequence_steps"),
])
def test_cross_field_checks(path, value, key):
    err = error_of(with_(path, value))
    assert err.key == key


def test_errors_from_a_file_name_the_file_in_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "b"\n[plant]\nfmu = "SaturationLink"\nstate = ["x"]\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    text = str(info.value)
    assert text.startswith(f"{f}: [plant.state] ") and "\n" not in text
    f.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)


def test_hash_ignores_comments_and_follows_content(tmp_path):
    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    a, b, c = tmp_path / "a.toml", tmp_path / "b.toml", tmp_path / "c.toml"
    a.write_text(text)
    b.write_text("# a comment\n" + text)
    c.write_text(text.replace("seed = 0", "seed = 1"))
    assert load_scenario(a).hash == load_scenario(b).hash != load_scenario(c).hash
    s = load_scenario(a)
    assert section_hash(s.plant) == section_hash(dataclasses.replace(s.plant))


# --- against the FMU (builds our SaturationLink and HardStopLink FMUs on first use) ---


def test_ready_scenarios_match_their_fmus():
    for path in SCENARIOS:
        model = check_scenario(load_scenario(path))
        assert model.variables


@pytest.mark.parametrize("path, value, key, near", [
    ("plant.states", ["xx"], "plant.states[0]", "x"),
    ("plant.inputs", ["uu"], "plant.inputs[0]", "u"),
    ("plant.outputs", ["x", "x_limted"], "plant.outputs[1]", "x_limited"),
    ("plant.limiters.0.activity", "x_limit", "plant.limiters[0].activity", "x_limited"),
    ("plant.parameters", {"TT": 0.2}, "plant.parameters.TT", "T"),
])
def test_a_variable_not_in_the_fmu_names_the_key_and_the_nearest_name(path, value, key, near):
    table = with_(path, value)
    if path == "plant.states":
        table["plant"]["limiters"][0]["variable"] = "xx"
    scenario = parse_scenario(table)
    with pytest.raises(ScenarioError) as info:
        check_scenario(scenario)
    assert info.value.key == key
    assert f"nearest: {near}" in str(info.value)


def test_a_variable_of_the_wrong_causality_is_an_error():
    scenario = parse_scenario(with_("plant.inputs", ["x"]))
    with pytest.raises(ScenarioError, match="causality") as info:
        check_scenario(scenario)
    assert info.value.key == "plant.inputs[0]"


def test_an_unknown_plant_name_suggests_ours():
    scenario = parse_scenario(with_("plant.fmu", "SaturationLinc"))
    with pytest.raises(ScenarioError, match="did you mean 'SaturationLink'") as info:
        check_scenario(scenario)
    assert info.value.key == "plant.fmu"


def test_hydraulic_drive_tracking_is_the_issue_example():
    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive_tracking.toml")
    ref = s.validation.reference
    assert s.controller.mode == "tracking"
    levels = (0.0, *ref.values)
    assert [b - a for a, b in zip(levels, levels[1:])] == [1.0, -3.0, 6.0]
    assert (ref.sine_amplitude, ref.sine_frequency) == (2.0, 0.2)
    assert ref.n_sequences == 200


def test_reference_csv_is_relative_to_the_scenario_and_must_exist(tmp_path):
    table = with_("validation", {"reference": {"csv": "r.csv"}})
    err = error_of(table, base_dir=tmp_path)
    assert err.key == "validation.reference.csv"
    (tmp_path / "r.csv").write_text("t,x\n0,0.5\n")
    s = parse_scenario(table, base_dir=tmp_path)
    assert s.validation.reference.csv == str(tmp_path / "r.csv")


def test_export_section_chooses_the_controller_fmu_version():
    assert parse_scenario(BASE).export.fmi_version == 2
    assert parse_scenario(with_("export", {"fmi_version": 3})).export.fmi_version == 3
    assert error_of(with_("export", {"fmi_version": 1})).key == "export.fmi_version"
    assert error_of(with_("export", {"fmi": 3})).key == "export.fmi"
    assert load_scenario(ROOT / "scenarios" / "hydraulic_drive.toml").export.fmi_version == 2


def test_new_keys_of_a_bring_your_own_fmu_scenario():
    s = parse_scenario(with_("plant.initial_parameters", {"x": "x0"}))
    assert s.plant.initial_parameters == {"x": "x0"} and s.baseline.linear_model == "auto"
    assert error_of(with_("plant.initial_parameters", {"x": 1.0})).key == "plant.initial_parameters.x"
    assert error_of(with_("plant.initial_parameters", {"y": "y0"})).key == "plant.initial_parameters.y"
    assert error_of(with_("baseline.linear_model", "identified")).key == "baseline.linear_model"
    assert parse_scenario(with_("baseline.linear_model", "identify")).baseline.linear_model == "identify"
    assert error_of(with_("excitation.start_states", [[0.1, 0.0]])).key == "excitation.start_states[0]"
    assert parse_scenario(with_("excitation.start_states", [[0.1]])).excitation.start_states == ((0.1,),)
    assert error_of(with_("excitation.zero_mean", "sometimes")).key == "excitation.zero_mean"
    assert parse_scenario(with_("excitation.signals", ["doublets"])).excitation.signals == ("doublets",)
    assert parse_scenario(with_("imitator.require_target", True)).imitator.require_target


def test_a_misspelt_state_is_reported_at_plant_states_not_at_the_limiter():
    # Parsing cannot tell which of the two is wrong; the check against the FMU can.
    scenario = parse_scenario(with_("plant.states", ["X"]))
    with pytest.raises(ScenarioError) as info:
        check_scenario(scenario)
    assert info.value.key == "plant.states[0]" and "nearest: x" in str(info.value)
    # A limiter naming no state at all is still an error at load time.
    assert error_of(with_("plant.limiters.0.variable", "speed")).key == "plant.limiters[0].variable"


# ---- physical ranges (cosim.schema.RANGES) ---------------------------------------------------

def _numeric_keys() -> list[str]:
    """Every numeric key of the schema, lists as ``key[]`` and tables of numbers as ``key.*``."""
    import typing

    from cosim.scenario import Scenario

    out = []

    def walk(cls, prefix):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in ("path", "hash"):
                continue
            tp, key = hints[f.name], f"{prefix}{f.name}"
            origin, args = typing.get_origin(tp), typing.get_args(tp)
            if dataclasses.is_dataclass(tp):
                walk(tp, key + ".")
            elif tp in (int, float):
                out.append(key)
            elif origin is tuple and args[0] in (int, float):
                out.append(key + "[]")
            elif origin is dict and args[1] in (int, float):
                out.append(key + ".*")
    walk(Scenario, "")
    return out


# Numeric keys whose meaning is cross-field (checked in _check against other keys), free (a
# plant's own units), or a choice (the FMI versions): they have no fixed range of their own.
_CROSS_FIELD = {
    "plant.input_min[]", "plant.input_max[]", "plant.parameters.*", "plant.fmi_version",
    "export.fmi_version",
    "excitation.offsets[]", "controller.initial_min[]", "controller.initial_max[]",
    "controller.reference_min", "controller.reference_max", "validation.initial_state[]",
    "validation.random_min[]", "validation.random_max[]", "sweep.range_min.*", "sweep.range_max.*",
    "validation.reference.values[]",  # inside controller.reference_min/max in tracking mode
}


def test_every_numeric_key_has_a_range_or_a_cross_field_check():
    from cosim.schema import RANGES

    keys = set(_numeric_keys())
    assert keys - set(RANGES) - _CROSS_FIELD == set()
    assert set(RANGES) - keys == set(), "a range for a key the schema does not have"


def _outside_and_inside(bounds, integer: bool):
    """A value just outside each finite bound and one just inside, for a range tuple."""
    low, high, low_in, high_in = bounds
    step = 1 if integer else 1e-9 * max(1.0, abs(low or 0), abs(high or 0))
    outside, inside = [], []
    if low is not None:
        outside.append(low if not low_in else low - step)
        inside.append(low if low_in else low + step)
    if high is not None:
        outside.append(high if not high_in else high + step)
        inside.append(high if high_in else high - step)
    return outside, inside


def _table_for(key: str, value):
    """BASE with ``key`` (``x[]`` a one-item list, ``x.*`` a one-entry table) set to ``value``."""
    if key.endswith("[]"):
        path, value = key[:-2], [value]
    elif key.endswith(".*"):
        path, value = key[:-2], {"k": value}
    else:
        path = key
    return with_(path, value)


@pytest.mark.parametrize("key", sorted(__import__("cosim.schema", fromlist=["RANGES"]).RANGES))
def test_each_range_refuses_just_outside_and_accepts_just_inside(key):
    from cosim.schema import RANGES

    bounds = RANGES[key]
    integer = all(isinstance(b, int) for b in bounds[:2] if b is not None)
    outside, inside = _outside_and_inside(bounds, integer)
    for value in outside:
        err = error_of(_table_for(key, value))
        assert "outside its range" in err.reason, (key, value, err)
        assert err.key.startswith(key.rstrip("[]*").rstrip(".")), (key, err.key)
    for value in inside:
        try:
            parse_scenario(_table_for(key, value))
        except ScenarioError as err:  # only another rule (a cross-field one) may refuse it
            assert "outside its range" not in err.reason, (key, value, err)

