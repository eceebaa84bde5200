"""ONNX export of a torch network, checked against the network before the file is written.

``export_onnx`` works for any module of one or more tensor inputs (batch, n_i) and one or more
outputs (batch, m_j); ``export_imitator`` and ``export_controller`` export the two networks
under their metadata contract (``cosim.contract``, docs/design.md: its one writer and reader).
Normalization is part of the module, so it is part of the graph. The batch axis is dynamic.

The check: ``n_check`` inputs drawn uniformly over the given ranges (for the imitator: its
training data range) go through onnxruntime and through the source module in its own precision;
the error of output column j is ``max |onnx - torch| / max |torch|`` over the draws. Above
``tolerance`` it is an ``ExportMismatchError`` and nothing is written.

``cosim.contract.read_network_metadata`` reads the metadata back with ``onnx`` alone: validation
and reports read exported networks without torch.
"""

from __future__ import annotations

import copy
import io
import json
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from cosim.artifacts import collect_versions, write_atomic
from cosim.errors import ExportError, ExportMismatchError

__all__ = [
    "export_onnx",
    "export_imitator",
    "controller_metadata",
    "export_controller",
    "check_onnx",
]

_TOLERANCE = {"float32": 1e-5, "float64": 1e-12}


def _draw(ranges: Sequence[tuple[np.ndarray, np.ndarray]], n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for low, high in ranges:
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        out.append(low + (high - low) * rng.random((n, low.size)))
    return out


def _as_list(y) -> list:
    return list(y) if isinstance(y, (tuple, list)) else [y]


def check_onnx(data: bytes, reference: list[np.ndarray], inputs: dict[str, np.ndarray],
               output_names: Sequence[str]) -> float:
    """Run the ONNX model in ``data`` on ``inputs`` with onnxruntime; return the largest column
    error ``max |onnx - reference| / max |reference|`` over every output."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    # errors still raise; what is silenced is the warning that a double LeakyRelu has no
    # constant-folding kernel, printed once per session though the node runs as it should
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        got = session.run(list(output_names), inputs)
    except Exception as err:
        raise ExportError(f"onnxruntime cannot run the exported graph: {err}") from err
    worst = 0.0
    for g, ref in zip(got, reference):
        g, ref = np.asarray(g, dtype=np.float64), np.asarray(ref, dtype=np.float64)
        if g.shape != ref.shape:
            raise ExportMismatchError(f"onnxruntime returned shape {g.shape}, torch {ref.shape}")
        scale = np.maximum(np.abs(ref).max(axis=0), np.finfo(np.float64).tiny)
        err = (np.abs(g - ref).max(axis=0) / scale).max()
        worst = max(worst, float(err) if np.isfinite(err) else np.inf)
    return worst


def _exact_slopes(model, dtype):
    """``model`` with every ``nn.LeakyReLU`` exported as ONNX ``PRelu``, its slope a tensor of the
    graph's ``dtype`` (the same function bit for bit: x if x >= 0 else slope x). Why: the
    ``LeakyRelu`` operator holds its slope as a float32 attribute (0.01 becomes 0.0099999998, a
    relative 2.2e-8 on the negative side), which the later layers' weights amplify (1.6e-7 of u
    on an output-feedback controller of the HydraulicDrive, whose first layer's weights reach
    640), so torch, onnxruntime and the C generated from the graph were not the same arithmetic
    in double."""
    from torch import nn

    def replace(module):
        for name, child in list(module.named_children()):
            if isinstance(child, nn.LeakyReLU):
                setattr(module, name, nn.PReLU(init=child.negative_slope, dtype=dtype))
            else:
                replace(child)

    replace(model)
    return model


def export_onnx(model, path: str | Path, *, input_names: Sequence[str], output_names: Sequence[str],
                input_ranges: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                input_dims: Sequence[int] | None = None, metadata: dict | None = None,
                tolerance: float | None = None, n_check: int = 10000, seed: int = 0,
                dtype: str = "float32", opset: int = 17) -> Path:
    """Export ``model`` (a torch module of len(input_names) inputs) to the ONNX file ``path``.

    ``input_ranges``: (low, high) per input, arrays of that input's width (n_i,), to draw the
    check inputs from; without them the model's own ``input_ranges()`` (the imitator's training
    range) or, given ``input_dims``, [-1, 1]. ``dtype``: the graph's float type (float32 for
    deployment; float64 keeps the source precision). ``tolerance`` (default 1e-5 for float32,
    1e-12 for float64) bounds the relative column error of the check. ``metadata``: values
    stored as JSON strings, key ``cosim.`` prefixed when it is not; ``cosim.versions`` and
    ``cosim.check`` (n, max error, tolerance, dtype) are added. Metadata with ``cosim.contract``
    is checked against the contract (tensor names and widths) before anything is exported.
    Returns ``path``.
    """
    import onnx
    import torch

    if dtype not in _TOLERANCE:
        raise ExportError(f"dtype must be float32 or float64, got {dtype!r}")
    tolerance = _TOLERANCE[dtype] if tolerance is None else float(tolerance)
    path = Path(path)
    if input_ranges is None:
        if hasattr(model, "input_ranges"):
            input_ranges = model.input_ranges()
        elif input_dims is not None:
            input_ranges = [(-np.ones(d), np.ones(d)) for d in input_dims]
        else:
            raise ExportError("export_onnx needs input_ranges or input_dims to shape the inputs")
    if len(input_ranges) != len(input_names):
        raise ExportError(f"{len(input_names)} input names for {len(input_ranges)} inputs")
    if input_dims is not None and [np.asarray(lo).size for lo, _ in input_ranges] != list(input_dims):
        raise ExportError(f"input_dims {list(input_dims)} disagree with the input ranges")

    props = {(k if k.startswith("cosim.") else f"cosim.{k}"): v for k, v in (metadata or {}).items()}
    if "cosim.contract" in props:
        _check_contract(props, path, input_names, output_names, input_ranges)
    source_dtype = next(iter(model.parameters())).dtype
    samples = _draw(input_ranges, n_check, seed)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        reference = [y.detach().cpu().numpy() for y in
                     _as_list(model(*(torch.as_tensor(x, dtype=source_dtype) for x in samples)))]
    model.train(was_training)
    if len(reference) != len(output_names):
        raise ExportError(f"the model returns {len(reference)} outputs, {len(output_names)} names given")

    tdt = torch.float32 if dtype == "float32" else torch.float64
    graph_model = _exact_slopes(copy.deepcopy(model).to(tdt).eval(), tdt)
    dummy = tuple(torch.as_tensor(x[:2], dtype=tdt) for x in samples)
    axes = {name: {0: "batch"} for name in (*input_names, *output_names)}
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():
            # the TorchScript exporter is the one that needs no onnxscript; its deprecation
            # notice is not the user's business
            warnings.simplefilter("ignore")
            torch.onnx.export(graph_model, dummy, buf, input_names=list(input_names),
                              output_names=list(output_names), dynamic_axes=axes,
                              opset_version=opset, do_constant_folding=True, dynamo=False)
    except Exception as err:
        raise ExportError(f"torch.onnx.export failed for {path.name}: {err}") from err
    proto = onnx.load_from_string(buf.getvalue())
    proto.producer_name = "cosim"
    np_dtype = np.float32 if dtype == "float32" else np.float64
    inputs = {name: x.astype(np_dtype) for name, x in zip(input_names, samples)}
    max_error = check_onnx(proto.SerializeToString(), reference, inputs, output_names)
    if not max_error <= tolerance:
        raise ExportMismatchError(
            f"onnxruntime and torch disagree on {path.name}: largest relative column error "
            f"{max_error:.3g} over {n_check} draws exceeds the tolerance {tolerance:.3g}",
            max_error=max_error, tolerance=tolerance)
    props.setdefault("cosim.versions", collect_versions())
    props["cosim.check"] = {"n": int(n_check), "max_error": max_error, "tolerance": tolerance,
                            "dtype": dtype, "seed": int(seed)}
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key = key
        entry.value = json.dumps(value, sort_keys=True, default=str)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except Exception as err:
        raise ExportError(f"onnx.checker rejects {path.name}: {err}") from err
    return write_atomic(path, proto.SerializeToString())


def _check_contract(props: dict, path: Path, input_names, output_names, input_ranges) -> None:
    """A network that claims the cosim contract (``cosim.contract``) must keep it: tensor names in
    graph order and the width of each input as its columns."""
    from cosim.contract import decode_network_metadata

    contract = decode_network_metadata(
        {k: json.dumps(v, default=str) for k, v in props.items()}, path.name)
    if (tuple(input_names), tuple(output_names)) != (contract.inputs, contract.outputs):
        raise ExportError(f"{path.name}: tensors {list(input_names)} -> {list(output_names)}, the "
                          f"{contract.kind} contract ({contract.mode}) has "
                          f"{list(contract.inputs)} -> {list(contract.outputs)}")
    widths = [np.asarray(lo).size for lo, _ in input_ranges]
    if widths != [contract.width(t) for t in contract.inputs]:
        raise ExportError(f"{path.name}: input widths {widths}, cosim.variables names "
                          f"{[contract.width(t) for t in contract.inputs]} columns")


def export_imitator(model, path: str | Path, *, units: dict[str, str] | None = None,
                    **kwargs) -> Path:
    """Export a ``cosim.training.imitator.Imitator`` under the imitator contract (cosim.contract).

    Inputs ``state`` (batch, n_x) and ``input`` (batch, n_u), output ``next_state`` (batch, n_x);
    metadata from ``model.info`` (names, ts, metrics, scenario hash, seed) and the structure.
    ``units`` maps variable names to units (default ``model.info["meta"]["units"]``).
    """
    from cosim.contract import TENSORS, network_metadata

    info = getattr(model, "info", {}) or {}
    meta = info.get("meta", {}) or {}
    names = info.get("names", {})
    structure = model.structure.to_dict()
    structure["layers"] = model.structure.describe()
    props = network_metadata(
        "imitator", model.structure.mode,
        variables={tensor: list(names.get(role, [])) for tensor, role in
                   (("state", "state"), ("input", "input"), ("next_state", "output"))},
        units=dict(meta.get("units", {}) if units is None else units), ts=meta.get("ts"),
        structure=structure, metrics=info.get("metrics", {}),
        scenario_hash=info.get("scenario_hash", meta.get("scenario_hash", "")),
        seed=info.get("seed"))
    if "versions" in info:
        props["cosim.versions"] = {**collect_versions(), "training": info["versions"]}
    inputs, outputs = TENSORS["imitator"][model.structure.mode]
    return export_onnx(model, path, input_names=inputs, output_names=outputs, metadata=props,
                       **kwargs)


def controller_metadata(model, *, units: dict[str, str] | None = None,
                        adaptation: dict | None = None, certificate: dict | None = None) -> dict:
    """The controller contract's ``cosim.*`` props of a ``cosim.training.controller.Controller``:
    names, ts, mode, seed and scenario hash from ``model.info`` (as ``train_controller`` leaves
    it), the structure from ``model.spec()``, the training figures. ``units`` maps variable names
    to units (default ``model.info["meta"]["units"]``); ``adaptation``: the parameter overrides
    of an adapted controller; ``certificate``: its certified set (``cosim.certificate``). A robust
    controller's spread (``model.info["meta"]["robust"]``, training/robust.py) goes to
    ``cosim.robust``."""
    from cosim.contract import network_metadata

    info = getattr(model, "info", {}) or {}
    meta = info.get("meta", {}) or {}
    variables = {"state": info.get("states", []), "u": info.get("inputs", [])}
    mode, extra = "tracking" if model.n_ref else "regulation", {}
    if model.n_ref:
        variables["reference"] = info.get("outputs", [])[:model.n_ref]
    if info.get("mode") in ("output", "output_tracking"):
        # output feedback (training/output_feedback.py, training/output_tracking.py): the window
        # replaces the state; in tracking the reference (one per measured output) follows it
        variables = {"history": info.get("history", []), "u": info.get("inputs", [])}
        if info["mode"] == "output_tracking":
            variables["reference"] = info.get("outputs", [])[:model.n_ref]
        mode, extra = info["mode"], {"order": info.get("order"), "outputs": info.get("outputs")}
    return network_metadata(
        "controller", mode, variables=variables,
        units=dict(meta.get("units", {}) if units is None else units), ts=info.get("ts"),
        structure={**model.spec(), **extra,
                   "layers": [model.n_x + model.n_ref, *model.hidden, model.n_u]},
        metrics={k: info.get(k) for k in ("best_epoch", "best_holdout_loss", "warm_start_error",
                                          "train_time_s")},
        scenario_hash=meta.get("scenario_hash", ""), seed=info.get("seed"), adaptation=adaptation,
        certificate=certificate, robust=meta.get("robust"))


def export_controller(model, path: str | Path, *, units: dict[str, str] | None = None,
                      adaptation: dict | None = None, certificate: dict | None = None,
                      **kwargs) -> Path:
    """Export a ``cosim.training.controller.Controller`` under the controller contract: input
    ``state`` (batch, n_x) (and ``reference`` (batch, n_y) in tracking mode; ``history``, the
    output-feedback window, in output mode), output ``u`` (batch, n_u); metadata ``controller_metadata(model, units=, adaptation=)``. Other keywords go
    to ``export_onnx`` (``input_ranges`` default: the controller's own ``input_ranges()``).
    """
    from cosim.contract import TENSORS

    props = controller_metadata(model, units=units, adaptation=adaptation, certificate=certificate)
    inputs, outputs = TENSORS["controller"][props["cosim.mode"]]
    return export_onnx(model, path, input_names=inputs, output_names=outputs, metadata=props,
                       **kwargs)
