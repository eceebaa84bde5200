"""The trained controller as an FMU: ONNX -> plain C -> FMI 2.0 / 3.0 Co-Simulation FMU.

The controller's ONNX file is the single source of truth: the network (weights, normalization and
output bound) is translated to C by ``cosim.export.network_c``; the FMU variable names, units and the
sample time come from its metadata contract (``cosim.contract``: ``controller_fmu_variables`` is the
controller FMU contract, docs/design.md). The C model runs on the project's FMU runtime
(``fmus/runtime``) with no continuous state: inputs are the plant variables the controller reads
(``state`` names, then ``<output>_ref`` for each reference in tracking mode), outputs the plant
inputs it drives (``u``). The outputs depend directly on the
current inputs (declared in the model structure), the sample time is the default step.

The FMU is a source FMU (runtime, model and network C inside) with the binary for this platform,
the ONNX file and ``resources/controller.json`` (variables, ts, provenance, the parity check).
Before it is written, its outputs are compared with onnxruntime on ``n_check`` inputs (relative
column error, as ``cosim.export.network`` does: 1e-5 for a float32 graph, 1e-12 for float64) and FMPy's
validation must find no problem.
"""

from __future__ import annotations

import hashlib
import json
import re
import string
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cosim.artifacts import atomic_path, collect_versions
from cosim.errors import ExportError, ExportMismatchError
from cosim.contract import (CONTRACT_VERSION, WINDOW_MODES, check_graph,
                            controller_fmu_variables, decode_network_metadata)

__all__ = [
    "TOLERANCE",
    "controller_variables",
    "export_controller_fmu",
    "read_controller_fmu_info",
    "check_controller_fmu",
]

# Relative column error max|fmu - onnxruntime| / max|onnxruntime|. A float32 graph is rounded to
# float32 at every operation by onnxruntime (eps 1.2e-7) while the C runs in double: through the
# 4-24-8-1 layers the observed error is 1-3 eps, the bound K eps per dot product ~1e-5. A float64
# graph differs only in summation order and libm.
TOLERANCE = {"float32": 1e-5, "float64": 1e-12}
_TEMPLATES = Path(__file__).resolve().parent / "templates"
_RUNTIME_FILES = ("model.h", "instance.c", "solver.c")
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def controller_variables(model, network, input_names=None, output_names=None):
    """FMU inputs and outputs [(name, unit)] of a controller graph, in the ``in``/``out`` order of
    its C function: the controller FMU contract of its metadata
    (``cosim.contract.controller_fmu_variables``), names replaced by ``input_names`` /
    ``output_names`` when given. A graph without cosim metadata needs both.
    """
    props = {e.key: e.value for e in model.metadata_props}
    ins: list[tuple[str, str]] | None = None
    outs: list[tuple[str, str]] | None = None
    if any(k.startswith("cosim.") for k in props):
        contract = decode_network_metadata(props, "controller graph")
        check_graph(contract, model, "controller graph")
        fmu_ins, fmu_outs = controller_fmu_variables(contract)
        ins = [(r["name"], r["unit"]) for r in fmu_ins]
        outs = [(r["name"], r["unit"]) for r in fmu_outs]
    elif input_names is None or output_names is None:
        raise ExportError("the graph has no cosim metadata (cosim.contract) to name the FMU "
                          "variables: pass input_names and output_names")
    for given, what, n in ((input_names, "input_names", network.n_in),
                           (output_names, "output_names", network.n_out)):
        if given is None:
            continue
        given = [str(g) for g in given]
        if len(given) != n:
            raise ExportError(f"{what}: {len(given)} names for {n} values")
        rows = ins if what == "input_names" else outs
        units = dict(rows or [])
        named = [(g, units.get(g, "")) for g in given]
        if what == "input_names":
            ins = named
        else:
            outs = named
    names = [n for n, _ in ins + outs]
    for name in names:
        if not _IDENTIFIER.match(name) or name == "time":
            raise ExportError(f"{name!r} cannot be an FMU variable name here (flat identifier, "
                              "not 'time')")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ExportError(f"FMU variable names must be unique, repeated: {dup}")
    return ins, outs


def _model_description(version: int, ident: str, token: str, ts: float, ins, outs,
                       description: str) -> str:
    """FMI 2.0 / 3.0 model description: vr 0 time, 1.. inputs, then outputs, u depends on all x."""
    v3 = version == 3
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "3.0" if v3 else "2.0", "modelName": ident,
        ("instantiationToken" if v3 else "guid"): token, "description": description,
        "generationTool": "cosim", **({} if v3 else {"variableNamingConvention": "flat",
                                                     "numberOfEventIndicators": "0"})})
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": ident, "canHandleVariableCommunicationStepSize": "true",
        "canGetAndSetFMUState" if v3 else "canGetAndSetFMUstate": "true",
        "canSerializeFMUState" if v3 else "canSerializeFMUstate": "true"})
    units = sorted({"s"} | {u for _, u in ins + outs if u})
    unit_defs = ET.SubElement(root, "UnitDefinitions")
    for unit in units:
        ET.SubElement(unit_defs, "Unit", name=unit)
    ET.SubElement(root, "DefaultExperiment", startTime="0", stepSize=repr(float(ts)))
    variables = ET.SubElement(root, "ModelVariables")
    rows = [("time", "s", "independent", "Simulation time")]
    rows += [(n, u, "input", "controller input (plant variable it reads)") for n, u in ins]
    rows += [(n, u, "output", "controller output (plant input it drives)") for n, u in outs]
    for vr, (name, unit, causality, text) in enumerate(rows):
        attrs = {"name": name, "valueReference": str(vr), "causality": causality,
                 "variability": "continuous", "description": text}
        value = {"unit": unit} if unit else {}
        if causality == "input":
            value["start"] = "0"
        if v3:
            ET.SubElement(variables, "Float64", {**attrs, **value})
        else:
            ET.SubElement(ET.SubElement(variables, "ScalarVariable", attrs), "Real", value)
    structure = ET.SubElement(root, "ModelStructure")
    first_out = 1 + len(ins)
    # FMI 2.0 refers to variables by 1-based index in ModelVariables, FMI 3.0 by value reference.
    deps = " ".join(str(vr + (0 if v3 else 1)) for vr in range(1, 1 + len(ins)))
    kinds = " ".join(["dependent"] * len(ins))
    dep = {"dependencies": deps, "dependenciesKind": kinds} if ins else {}
    if v3:
        for tag in ("Output", "InitialUnknown"):
            for vr in range(first_out, first_out + len(outs)):
                ET.SubElement(structure, tag, {"valueReference": str(vr), **dep})
    else:
        for tag in ("Outputs", "InitialUnknowns"):
            group = ET.SubElement(structure, tag)
            for vr in range(first_out, first_out + len(outs)):
                attrs = {"index": str(vr + 1), **dep}
                if tag == "InitialUnknowns":
                    attrs.pop("dependenciesKind", None)  # FMI 2.0: only "dependent" allowed there
                ET.SubElement(group, "Unknown", attrs)
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _affine_box(model, name: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A box of inputs around the graph's own input normalization z = a x + b (followed through
    Identity/Sub/Add/Mul/Div by constants): the x that map to |z| <= 2, else [-1, 1]."""
    import onnx.numpy_helper as nh

    consts = {i.name: nh.to_array(i).astype(np.float64) for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            consts[node.output[0]] = nh.to_array(node.attribute[0].t).astype(np.float64)
    a, b, tensor = np.ones(size), np.zeros(size), name
    while True:
        users = [n for n in model.graph.node if tensor in n.input]
        if len(users) != 1:
            break
        node = users[0]
        other = [i for i in node.input if i != tensor]
        c = consts.get(other[0]) if len(other) == 1 else None
        if node.op_type == "Identity":
            tensor = node.output[0]
            continue
        if c is None or node.op_type not in ("Sub", "Add", "Mul", "Div") or c.size not in (1, size):
            break
        c = np.broadcast_to(c.ravel(), (size,))
        first = node.input[0] == tensor
        if node.op_type == "Add":
            b = b + c
        elif node.op_type == "Sub":
            a, b = (a, b - c) if first else (-a, c - b)
        elif node.op_type == "Mul":
            a, b = a * c, b * c
        elif first and np.all(c != 0):
            a, b = a / c, b / c
        else:
            break
        tensor = node.output[0]
    if np.all(a == 1) and np.all(b == 0):
        return -np.ones(size), np.ones(size)
    lo, hi = (-2.0 - b) / a, (2.0 - b) / a
    return np.minimum(lo, hi), np.maximum(lo, hi)


def _onnx_reference(model, network, x: np.ndarray) -> tuple[np.ndarray, str]:
    """onnxruntime's outputs (N, n_out) for inputs x (N, n_in); the ONNX reference evaluator
    where onnxruntime has no kernel for the graph (LeakyRelu in double)."""
    import onnxruntime as ort

    elem = model.graph.input[0].type.tensor_type.elem_type
    dtype = np.float64 if elem == 11 else np.float32
    feeds, offset = {}, 0
    for name, size in network.inputs:
        feeds[name] = x[:, offset:offset + size].astype(dtype)
        offset += size
    batch_fixed = any(d.dim_value == 1 for d in model.graph.input[0].type.tensor_type.shape.dim[:1])
    try:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        session = ort.InferenceSession(model.SerializeToString(), options,
                                       providers=["CPUExecutionProvider"])
        runner, engine = (lambda f: session.run(None, f)), "onnxruntime"
    except Exception as err:  # onnxruntime raises its own exception types
        if "NOT_IMPLEMENTED" not in str(err):
            raise ExportError(f"onnxruntime cannot load the controller graph: {err}") from None
        from onnx.reference import ReferenceEvaluator

        evaluator = ReferenceEvaluator(model)
        runner, engine = (lambda f: evaluator.run(None, f)), "onnx.reference"
    if batch_fixed:
        rows = [np.concatenate([np.asarray(o, np.float64).reshape(-1) for o in
                                runner({k: v[i:i + 1] for k, v in feeds.items()})])
                for i in range(x.shape[0])]
        return np.array(rows), engine
    outs = runner(feeds)
    return np.concatenate([np.asarray(o, np.float64).reshape(x.shape[0], -1) for o in outs],
                          axis=1), engine


def check_controller_fmu(fmu_path, onnx_path, *, input_ranges=None, n_check: int = 10_000,
                         seed: int = 0) -> dict:
    """Compare the FMU's outputs with onnxruntime on ``n_check`` inputs drawn uniformly from
    ``input_ranges`` ((low, high), each (n_in,); default: around the graph's input normalization).
    Inputs are rounded to the graph's float type first, so both sides see the same numbers.
    Returns ``{"n", "max_error", "tolerance", "dtype", "reference", "seed"}`` (relative column
    error, see ``TOLERANCE``)."""
    import onnx

    from cosim.fmu import CoSimSession, read_model
    from cosim.export.network_c import generate_network_c

    model = onnx.load(str(onnx_path))
    network = generate_network_c(model)
    info = read_model(fmu_path)
    names = sorted((v for v in info.variables.values() if v.causality in ("input", "output")),
                   key=lambda v: v.vr)
    ins = [v.name for v in names if v.causality == "input"]
    outs = [v.name for v in names if v.causality == "output"]
    if len(ins) != network.n_in or len(outs) != network.n_out:
        raise ExportError(f"{Path(fmu_path).name} has {len(ins)} inputs and {len(outs)} outputs, "
                          f"the graph {network.n_in} and {network.n_out}")
    if input_ranges is None:
        boxes = [_affine_box(model, name, size) for name, size in network.inputs]
        low = np.concatenate([b[0] for b in boxes])
        high = np.concatenate([b[1] for b in boxes])
    else:
        low, high = (np.asarray(r, dtype=np.float64).reshape(network.n_in) for r in input_ranges)
    rng = np.random.default_rng(seed)
    elem = model.graph.input[0].type.tensor_type.elem_type
    dtype = "float64" if elem == 11 else "float32"
    x = (low + (high - low) * rng.random((n_check, network.n_in))).astype(dtype).astype(np.float64)
    expected, engine = _onnx_reference(model, network, x)
    got = np.empty_like(expected)
    # Static network: the output after a step, inputs held, is the network at those inputs.
    with CoSimSession(fmu_path, ins, outs, info.default_step or 1.0) as session:
        session.reset()
        for i in range(n_check):
            got[i] = session.step(x[i])
    scale = np.maximum(np.abs(expected).max(axis=0), np.finfo(np.float64).tiny)
    error = float((np.abs(got - expected).max(axis=0) / scale).max())
    return {"n": int(n_check), "max_error": error if np.isfinite(error) else float("inf"),
            "tolerance": TOLERANCE[dtype], "dtype": dtype, "reference": engine, "seed": int(seed),
            "input_low": low.tolist(), "input_high": high.tolist()}


def _delay_line_fields(contract, n_in: int, n_out: int) -> dict:
    """Template fields of an output-feedback controller: its window, and the delay line as
    internal variables after the outputs (the window's delayed columns, then the count of
    communication points committed). Of the ``n_in`` inputs the first are the measured outputs,
    the rest (a tracking controller's) the references."""
    columns = contract.variables["history"]
    order = int(contract.structure["order"])
    n_y = len(contract.structure["outputs"])
    line = list(columns[n_y:])
    vr_line = 1 + n_in + n_out
    defines = {"CONTROLLER_ORDER": order, "CONTROLLER_WINDOW": len(columns),
               "CONTROLLER_N_MEASURED": n_y, "CONTROLLER_N_REF": n_in - n_y,
               "CONTROLLER_VR_LINE": vr_line, "CONTROLLER_N_LINE_Y": (order - 1) * n_y,
               "CONTROLLER_N_LINE_U": order * n_out, "CONTROLLER_VR_COUNT": vr_line + len(line)}
    return {"n_variables": vr_line + len(line) + 1,
            "extra_defines": "".join(f"#define {k} {v}\n" for k, v in defines.items()),
            "rows": [(c, "KIND_LOCAL") for c in line] + [("delay_count", "KIND_LOCAL")]}


def check_delay_line_fmu(fmu_path, onnx_path, *, input_ranges=None, n_check: int = 10_000,
                         seed: int = 0) -> dict:
    """An output-feedback controller FMU against onnxruntime over one sequence of ``n_check``
    communication points: the FMU's inputs (measured outputs, then a tracking controller's
    references) drawn uniformly from ``input_ranges`` ((low, high), each of the FMU's input
    count; default: around the graph's normalization of the window's y[k] columns and of the
    reference), the FMU's u[k] against the network on the window of the same sequence and its own
    past u (``cosim.controllers.history_window``, u = 0 during the pre-roll) and r[k]. Returns the
    parity record of ``check_controller_fmu``."""
    import onnx

    from cosim.controllers import OnnxController, history_window
    from cosim.fmu import CoSimSession, read_model

    net = OnnxController(onnx_path)
    contract = net.contract
    order = int(contract.structure["order"])
    info = read_model(fmu_path)
    ordered = sorted((v for v in info.variables.values() if v.causality in ("input", "output")),
                     key=lambda v: v.vr)
    ins = [v.name for v in ordered if v.causality == "input"]
    outs = [v.name for v in ordered if v.causality == "output"]
    n_y = len(contract.structure["outputs"])
    tracking = "reference" in contract.inputs
    if input_ranges is None:
        proto = onnx.load(str(onnx_path))
        low, high = _affine_box(proto, "history", len(contract.variables["history"]))
        low, high = low[:n_y], high[:n_y]
        if tracking:
            r_low, r_high = _affine_box(proto, "reference", len(ins) - n_y)
            low, high = np.concatenate([low, r_low]), np.concatenate([high, r_high])
    else:
        low, high = (np.asarray(r, dtype=np.float64).reshape(len(ins)) for r in input_ranges)
    rng = np.random.default_rng(seed)
    v = low + (high - low) * rng.random((1, n_check, len(ins)))
    y = v[..., :n_y]
    expected = np.zeros((1, n_check, len(outs)))
    got = np.empty((n_check, len(outs)))
    with CoSimSession(fmu_path, ins, outs, info.default_step or 1.0) as session:
        session.reset()
        for k in range(n_check):
            if k >= order - 1:
                w = history_window(y[:, :k + 1], expected[:, :k], k, order)
                expected[:, k] = net(w, v[:, k, n_y:]) if tracking else net(w)
            got[k] = session.exchange(v[0, k])
            session.advance()
    scale = np.maximum(np.abs(expected[0]).max(axis=0), np.finfo(np.float64).tiny)
    error = float((np.abs(got - expected[0]).max(axis=0) / scale).max())
    dtype = "float64" if net._dtype == np.float64 else "float32"
    return {"n": int(n_check), "max_error": error if np.isfinite(error) else float("inf"),
            "tolerance": TOLERANCE[dtype], "dtype": dtype, "reference": "onnxruntime",
            "seed": int(seed), "input_low": low.tolist(), "input_high": high.tolist(),
            "sequence": True}


def export_controller_fmu(onnx_path, out_path, *, fmi_version: int = 2,
                          input_names: Sequence[str] | None = None,
                          output_names: Sequence[str] | None = None, ts: float | None = None,
                          model_identifier: str = "NeuralController", input_ranges=None,
                          n_check: int = 10_000, seed: int = 0, validate: bool = True) -> Path:
    """Write the controller of ``onnx_path`` as an FMI ``fmi_version`` Co-Simulation FMU.

    ``input_names`` (n_in) / ``output_names`` (n_u) override the names from ``cosim.variables``;
    ``ts`` (s) overrides ``cosim.ts``. ``input_ranges``: (low, high) of the parity check inputs.
    Raises ``ExportError`` (unsupported operator, missing names, FMPy validation problems),
    ``ExportMismatchError`` when the FMU and onnxruntime disagree beyond ``TOLERANCE``,
    ``BuildError`` when compiling fails. Writes atomically; returns ``out_path``.
    """
    import onnx

    from cosim.packaging import build_fmu, write_zip_entry
    from cosim.plants import fmus_dir
    from cosim.export.network_c import generate_network_c

    if fmi_version not in (2, 3):
        raise ExportError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    if not _IDENTIFIER.match(model_identifier):
        raise ExportError(f"model_identifier {model_identifier!r} is not a C identifier")
    onnx_path, out_path = Path(onnx_path), Path(out_path)
    if not onnx_path.is_file():
        raise ExportError(f"ONNX file not found: {onnx_path}")
    data = onnx_path.read_bytes()
    model = onnx.load_from_string(data)
    props = {e.key: e.value for e in model.metadata_props}
    contract = (decode_network_metadata(props, onnx_path.name)
                if any(k.startswith("cosim.") for k in props) else None)
    network = generate_network_c(model, prefix=f"{model_identifier}_net")
    ins, outs = controller_variables(model, network, input_names, output_names)
    if ts is None and contract is not None:
        ts = contract.ts
    try:
        ts = float(ts)
    except (TypeError, ValueError):
        ts = float("nan")
    if not (np.isfinite(ts) and ts > 0):
        raise ExportError(f"no valid sample time: pass ts or store 'cosim.ts' in {onnx_path.name}")
    window = contract is not None and contract.mode in WINDOW_MODES
    sha = hashlib.sha256(data).hexdigest()
    token = "{" + str(uuid.UUID(sha[:32])) + "}"
    description = (f"Neural controller from {onnx_path.name} (sha256 {sha[:12]}), sample time "
                   f"{ts:g} s")
    runtime = fmus_dir() / "runtime"
    fields = {"model_identifier": model_identifier, "onnx_sha256": sha, "token": token,
              "n_variables": 1 + len(ins) + len(outs), "n_inputs": len(ins),
              "vr_outputs": 1 + len(ins), "n_outputs": len(outs), "function": network.function,
              "network_file": "controller_network.c",
              "extra_defines": "", "variable_rows": [(n, "KIND_INPUT") for n, _ in ins]
              + [(n, "KIND_OUTPUT") for n, _ in outs]}
    if window:
        line = _delay_line_fields(contract, len(ins), len(outs))
        fields.update(n_variables=line["n_variables"], extra_defines=line["extra_defines"])
        fields["variable_rows"] += line["rows"]
    fields["variable_rows"] = "\n".join(f'    {{"{n}", TYPE_REAL, {kind}, 0.0, 1.0}},'
                                         for n, kind in fields["variable_rows"])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cosim-controller-") as tmp:
        tmp = Path(tmp)
        for template, target in (("controller_config.h", "config.h"),
                                 ("controller_model.c", "controller_model.c")):
            text = string.Template((_TEMPLATES / template).read_text()).substitute(fields)
            (tmp / target).write_text(text)
        (tmp / "controller_network.c").write_text(network.source)
        md = tmp / "modelDescription.xml"
        md.write_text(_model_description(fmi_version, model_identifier, token, ts, ins, outs,
                                         description))
        (tmp / "controller.onnx").write_bytes(data)
        sources = [runtime / f for f in _RUNTIME_FILES] + [runtime / f"fmi{fmi_version}.c"]
        sources += [tmp / "config.h", tmp / "controller_model.c", tmp / "controller_network.c"]
        with atomic_path(out_path) as staged:
            build_fmu(model_identifier, md, sources, staged, fmi_version,
                      resources=[tmp / "controller.onnx"])
            check = (check_delay_line_fmu if window else check_controller_fmu)(
                staged, onnx_path, input_ranges=input_ranges, n_check=n_check, seed=seed)
            if not check["max_error"] <= check["tolerance"]:
                raise ExportMismatchError(
                    f"controller FMU and {check['reference']} disagree on {onnx_path.name}: "
                    f"relative column error {check['max_error']:.3g} over {n_check} inputs exceeds "
                    f"{check['tolerance']:.3g}", max_error=check["max_error"],
                    tolerance=check["tolerance"])
            record = {"onnx": onnx_path.name, "onnx_sha256": sha, "fmi_version": fmi_version,
                      "ts": ts, "inputs": [{"name": n, "unit": u} for n, u in ins],
                      "outputs": [{"name": n, "unit": u} for n, u in outs],
                      "graph_inputs": network.inputs, "graph_outputs": network.outputs,
                      "operators": network.operators, "parity": check,
                      "exported_with": collect_versions(),
                      "contract": CONTRACT_VERSION}
            if contract is not None:
                record.update(kind=contract.kind, mode=contract.mode, seed=contract.seed,
                              scenario_hash=contract.scenario_hash, versions=contract.versions)
            with zipfile.ZipFile(staged, "a", zipfile.ZIP_DEFLATED) as zf:
                write_zip_entry(zf, "resources/controller.json",
                                json.dumps(record, indent=2, default=str))
            if validate:
                from fmpy.validation import validate_fmu

                problems = validate_fmu(str(staged))
                if problems:
                    raise ExportError(f"FMPy finds problems in the controller FMU: {problems}")
    return out_path


def read_controller_fmu_info(fmu_path) -> dict:
    """``resources/controller.json`` of a controller FMU: variables, ts, provenance, parity."""
    try:
        with zipfile.ZipFile(fmu_path) as zf:
            return json.loads(zf.read("resources/controller.json"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ExportError(f"{fmu_path} is not a cosim controller FMU: {err}") from None
