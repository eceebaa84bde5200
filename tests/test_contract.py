"""The artifact contract (docs/design.md, "Artifact contracts"): written artifacts checked against
the spec as the document states it, the reader's refusals, and the controller FMU's variables."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from cosim.contract import (  # noqa: E402
    CONTRACT_VERSION,
    TENSORS,
    controller_fmu_variables,
    decode_network_metadata,
    network_metadata,
    parse_column,
    read_network_metadata,
)
from cosim.errors import ExportError  # noqa: E402
from cosim.export.network import export_controller, export_imitator  # noqa: E402
from cosim.training.controller import Controller  # noqa: E402
from cosim.training.exact import exact_first_order  # noqa: E402

torch.set_num_threads(1)
DESIGN = Path(__file__).resolve().parents[1] / "docs" / "design.md"
JSON_TYPES = {"integer": int, "string": str, "object": dict, "number": (int, float)}


def spec_keys() -> dict[str, str]:
    """key -> JSON type, from the key table of the contract section of docs/design.md."""
    text = DESIGN.read_text().split("## Artifact contracts")[1]
    return dict(re.findall(r"^\| `(cosim\.[a-z_]+)` \| ([a-z ,]+?) \|", text, re.M))


def raw_props(path) -> dict:
    return {e.key: json.loads(e.value) for e in onnx.load(str(path)).metadata_props}


def check_against_spec(props: dict, kind: str, mode: str) -> None:
    spec = spec_keys()
    optional = {k for k, t in spec.items() if "optional" in t}
    assert set(props) <= set(spec), set(props) - set(spec)
    assert set(spec) - optional <= set(props), set(spec) - optional - set(props)
    for key, value in props.items():
        kinds = [t.strip() for t in re.split(r" or |, ", spec[key]) if t.strip() != "optional"]
        ok = any(value is None if t == "null" else isinstance(value, JSON_TYPES[t]) for t in kinds)
        assert ok and not isinstance(value, bool), (key, value, spec[key])
    assert props["cosim.contract"] == CONTRACT_VERSION
    assert (props["cosim.kind"], props["cosim.mode"]) == (kind, mode)
    inputs, outputs = TENSORS[kind][mode]
    assert list(props["cosim.variables"]) and set(props["cosim.variables"]) == {*inputs, *outputs}
    for tensor, columns in props["cosim.variables"].items():
        assert len(props["cosim.units"][tensor]) == len(columns)
    assert props["cosim.ts"] > 0
    assert props["cosim.check"]["max_error"] <= props["cosim.check"]["tolerance"]


def test_the_spec_table_is_the_code_s_key_set():
    from cosim import contract

    assert set(spec_keys()) == set(contract._REQUIRED + contract._OPTIONAL)
    assert spec_keys()["cosim.adaptation"].endswith("optional")


def _imitator():
    a = math.exp(-0.1)
    model = exact_first_order(-a, 2 * (1 - a), -1.0, 1.0)
    model.info = {"names": {"state": ["x"], "input": ["u"], "output": ["x"]},
                  "meta": {"ts": 0.01, "units": {"x": "1", "u": "V"}}, "metrics": {"test_loss": 0.0},
                  "seed": 3, "scenario_hash": "h1"}
    return model


def _controller(n_ref: int = 0) -> Controller:
    torch.manual_seed(0)
    c = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[0.3, 20.0, 50.0, 12.0],
                   n_ref=n_ref, reference_scale=[5.0] * n_ref or None, hidden=(8,))
    c.info = {"states": ["gamma", "p", "omega", "phi"], "inputs": ["u"], "outputs": ["phi"],
              "ts": 0.01, "seed": 5, "best_epoch": 2, "best_holdout_loss": 0.5,
              "warm_start_error": None, "train_time_s": 1.0,
              "meta": {"scenario_hash": "h2", "units": {"gamma": "rad", "p": "MPa",
                                                        "omega": "rad/s", "phi": "rad", "u": "V"}}}
    return c


def test_an_exported_imitator_keeps_the_contract(tmp_path):
    path = export_imitator(_imitator(), tmp_path / "imitator.onnx")
    check_against_spec(raw_props(path), "imitator", "state")
    contract = read_network_metadata(path, kind="imitator")
    assert contract.variables == {"state": ("x",), "input": ("u",), "next_state": ("x",)}
    assert contract.units["input"] == ("V",) and contract.seed == 3 and contract.ts == 0.01


@pytest.mark.parametrize("n_ref, mode", [(0, "regulation"), (1, "tracking")])
def test_an_exported_controller_keeps_the_contract(tmp_path, n_ref, mode):
    path = export_controller(_controller(n_ref), tmp_path / "controller.onnx", n_check=500)
    props = raw_props(path)
    check_against_spec(props, "controller", mode)
    assert props["cosim.structure"]["layers"] == [4 + n_ref, 8, 1]
    assert props["cosim.metrics"]["best_holdout_loss"] == 0.5
    contract = read_network_metadata(path, kind="controller")
    assert contract.inputs == (("state", "reference") if n_ref else ("state",))
    assert contract.variables["state"] == ("gamma", "p", "omega", "phi")
    assert contract.units["state"] == ("rad", "MPa", "rad/s", "rad")
    ins, outs = controller_fmu_variables(contract)
    assert [r["name"] for r in ins] == ["gamma", "p", "omega", "phi"] + ["phi_ref"] * n_ref
    assert [(r["name"], r["unit"]) for r in outs] == [("u", "V")]


def test_columns_name_a_variable_and_its_sample():
    assert parse_column("phi") == ("phi", 0) and parse_column("phi[k]") == ("phi", 0)
    assert parse_column("u[k-12]") == ("u", 12)
    for bad in ("phi[k+1]", "phi[k-0]", "1x", "", "a b"):
        with pytest.raises(ExportError, match="column"):
            parse_column(bad)


def test_a_delay_imitator_names_its_history_columns():
    props = network_metadata("imitator", "delay",
                             variables={"state": ["y[k]", "y[k-1]"], "input": ["u[k]", "u[k-1]"],
                                        "next_state": ["y"]},
                             units={"y": "rad", "u": "V"}, ts=0.01, structure={"layers": "4-8-1"})
    assert props["cosim.units"]["state"] == ["rad", "rad"]
    contract = decode_network_metadata({k: json.dumps(v) for k, v in props.items()})
    assert [parse_column(c) for c in contract.variables["state"]] == [("y", 0), ("y", 1)]


DROP = object()


def _props(change: dict | None = None) -> dict:
    props = network_metadata("controller", "regulation", variables={"state": ["x"], "u": ["u"]},
                             units={}, ts=0.01, structure={"layers": [1, 1]})
    props.update(change or {})
    return {k: json.dumps(v) for k, v in props.items() if v is not DROP}


@pytest.mark.parametrize("change, match", [
    ({"cosim.contract": 2}, "reads 1"),
    ({"cosim.ts": DROP}, "lacks cosim.ts"),
    ({"cosim.role": "x"}, "unknown metadata keys cosim.role"),
    ({"cosim.variables": {"state": ["x"], "input": ["u"]}}, "must name the tensors"),
    ({"cosim.variables": {"state": [], "u": ["u"]}}, "is empty"),
    ({"cosim.units": {"state": ["1", "2"], "u": [""]}}, "2 units for 1 columns"),
    ({"cosim.mode": "feedback"}, "mode of a controller"),
    ({"cosim.ts": -1.0}, "sample time"),
    ({"cosim.seed": 1.5}, "seed"),
    ({"cosim.robust": {"parameters": ["J"], "nominal": {"J": 1.0}, "variants": [[1.1]]}},
     "exactly parameters"),
    ({"cosim.robust": {"parameters": ["J"], "nominal": {"b": 1.0}, "variants": [[1.1]],
                       "loss": "mean", "quantile": None}}, "name the nominal"),
    ({"cosim.robust": {"parameters": ["J", "b"], "nominal": {"J": 1.0, "b": 2.0},
                       "variants": [[1.1]], "loss": "mean", "quantile": None}}, "rows of 2"),
    ({"cosim.robust": {"parameters": ["J"], "nominal": {"J": 1.0}, "variants": [[1.1]],
                       "loss": "quantile", "quantile": None}}, "with its quantile"),
])
def test_the_reader_refuses_what_breaks_the_contract(change, match):
    assert decode_network_metadata(_props(), "c.onnx").kind == "controller"
    with pytest.raises(ExportError, match=match):
        decode_network_metadata(_props(change), "c.onnx")


def test_a_robust_controller_carries_its_spread():
    spread = {"parameters": ["J", "b"], "nominal": {"J": 1.0, "b": 2.0},
              "variants": [[1.1, 1.9], [0.9, 2.2]], "loss": "quantile", "quantile": 0.9}
    props = network_metadata("controller", "regulation", variables={"state": ["x"], "u": ["u"]},
                             units={}, ts=0.01, structure={"layers": [1, 1]}, robust=spread)
    contract = decode_network_metadata({k: json.dumps(v) for k, v in props.items()})
    assert contract.robust == spread
    assert decode_network_metadata(_props()).robust is None


def test_the_reader_checks_the_graph_and_the_kind(tmp_path):
    path = export_controller(_controller(), tmp_path / "c.onnx", n_check=200)
    with pytest.raises(ExportError, match="a controller network, expected a imitator"):
        read_network_metadata(path, kind="imitator")
    model = onnx.load(str(path))
    for entry in model.metadata_props:
        if entry.key == "cosim.variables":
            entry.value = json.dumps({"state": ["gamma", "p", "omega"], "u": ["u"]})
        if entry.key == "cosim.units":
            entry.value = json.dumps({"state": ["", "", ""], "u": [""]})
    onnx.save(model, str(tmp_path / "narrow.onnx"))
    with pytest.raises(ExportError, match="'state' has 4 columns, cosim.variables names 3"):
        read_network_metadata(tmp_path / "narrow.onnx")


def test_the_writer_refuses_a_controller_without_names(tmp_path):
    c = _controller()
    c.info = {"ts": 0.01}
    with pytest.raises(ExportError, match=r"cosim.variables\['state'\] is empty"):
        export_controller(c, tmp_path / "c.onnx")
    assert not (tmp_path / "c.onnx").exists()


def _output_controller() -> Controller:
    """An output-feedback controller of order 2 on phi (training/output_feedback.py's info)."""
    torch.manual_seed(0)
    cols = ["phi[k]", "phi[k-1]", "u[k-1]", "u[k-2]"]
    c = Controller(4, 1, u_min=[-10.0], u_max=[10.0], state_scale=[1.0, 1.0, 10.0, 10.0],
                   hidden=(8,))
    c.info = {"mode": "output", "history": cols, "states": [], "inputs": ["u"],
              "outputs": ["phi"], "order": 2, "ts": 0.01, "seed": 5,
              "meta": {"units": {"phi": "rad", "u": "V"}}}
    return c


def test_an_exported_output_controller_keeps_the_contract(tmp_path):
    path = export_controller(_output_controller(), tmp_path / "controller.onnx", n_check=500)
    props = raw_props(path)
    check_against_spec(props, "controller", "output")
    assert (props["cosim.structure"]["order"], props["cosim.structure"]["outputs"]) == (2, ["phi"])
    contract = read_network_metadata(path, kind="controller")
    assert contract.inputs == ("history",)
    assert contract.variables["history"] == ("phi[k]", "phi[k-1]", "u[k-1]", "u[k-2]")
    assert contract.units["history"] == ("rad", "rad", "V", "V")
    ins, outs = controller_fmu_variables(contract)
    # the FMU reads the measured phi only; its delay line holds the rest of the window
    assert [(r["name"], r["unit"]) for r in ins] == [("phi", "rad")]
    assert [(r["name"], r["unit"]) for r in outs] == [("u", "V")]
    # the reader refuses a window whose order does not match its columns
    bad = {e.key: e.value for e in onnx.load(str(path)).metadata_props}
    structure = json.loads(bad["cosim.structure"])
    bad["cosim.structure"] = json.dumps({**structure, "order": 3})
    with pytest.raises(ExportError, match="window of order 3"):
        decode_network_metadata(bad)


def test_a_delayed_state_column_has_no_controller_fmu():
    props = network_metadata("controller", "regulation",
                             variables={"state": ["phi[k]", "phi[k-1]"], "u": ["u"]}, units={},
                             ts=0.01, structure={"layers": [2, 1]})
    contract = decode_network_metadata({k: json.dumps(v) for k, v in props.items()})
    with pytest.raises(ExportError, match="history window"):
        controller_fmu_variables(contract)


def test_the_controller_fmu_declares_the_contract_s_variables(tmp_path):
    fmpy = pytest.importorskip("fmpy")
    from cosim.export.controller_fmu import export_controller_fmu, read_controller_fmu_info

    onnx_path = export_controller(_controller(1), tmp_path / "c.onnx", n_check=500)
    contract = read_network_metadata(onnx_path)
    fmu = export_controller_fmu(onnx_path, tmp_path / "c.fmu", n_check=500)
    md = fmpy.read_model_description(str(fmu))
    rows = sorted(md.modelVariables, key=lambda v: v.valueReference)
    ins, outs = controller_fmu_variables(contract)
    assert [(v.name, v.causality) for v in rows] == (
        [("time", "independent")] + [(r["name"], "input") for r in ins]
        + [(r["name"], "output") for r in outs])
    assert [v.unit or "" for v in rows[1:]] == [r["unit"] for r in ins + outs]
    assert float(md.defaultExperiment.stepSize) == contract.ts
    info = read_controller_fmu_info(fmu)
    assert info["contract"] == CONTRACT_VERSION and info["mode"] == "tracking"
    assert info["scenario_hash"] == "h2" and info["seed"] == 5
    assert np.isclose(info["ts"], 0.01)
