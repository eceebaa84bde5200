"""The metadata contract of cosim's artifacts: what an exported network and a controller FMU say
about themselves, written by one function and read by one function each (docs/design.md,
"Artifact contracts").

An ONNX network of cosim (imitator or controller) carries ``cosim.*`` metadata props, each value a
JSON text: its kind and mode, the variable behind every column of every graph tensor
(``cosim.variables``) with units, the sample time, structure, training figures and provenance.
``network_metadata`` builds these props (the writer; ``cosim.export.network`` stores them and adds
``cosim.versions`` and ``cosim.check``), ``decode_network_metadata`` / ``read_network_metadata``
check and decode them (the reader: stdlib only, plus ``onnx`` to open a file, never torch).
``controller_fmu_variables`` derives the variables of the controller FMU from a controller's
contract: the FMU contract.

A column is a plant variable name, optionally with a sample index: ``phi`` and ``phi[k]`` are phi
at t[k], ``phi[k-2]`` phi two samples earlier. Delayed columns make a history window (the
delay-mode imitator's inputs, the output-feedback controller's ``history`` input); the columns'
order is the tensor's column order. An output-feedback controller's window of order n is
``history_columns(outputs, inputs, n)``: the last n outputs ``y[k] .. y[k-n+1]``, then the last
n inputs ``u[k-1] .. u[k-n]``, each sample's variables in their order; ``check_history`` refuses
any other order or length. An output-feedback tracking controller (mode ``output_tracking``)
reads that window and then ``reference``, r[k] of each measured output, in the outputs' order.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.errors import ExportError

__all__ = [
    "CONTRACT_VERSION",
    "TENSORS",
    "WINDOW_MODES",
    "NetworkContract",
    "parse_column",
    "network_metadata",
    "decode_network_metadata",
    "read_network_metadata",
    "check_graph",
    "history_columns",
    "check_history",
    "controller_fmu_variables",
]

CONTRACT_VERSION = 1

# kind -> mode -> (graph inputs, graph outputs), in graph order
TENSORS: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "imitator": {"state": (("state", "input"), ("next_state",)),
                 "delay": (("state", "input"), ("next_state",))},
    "controller": {"regulation": (("state",), ("u",)),
                   "tracking": (("state", "reference"), ("u",)),
                   "output": (("history",), ("u",)),
                   "output_tracking": (("history", "reference"), ("u",))},
}

# the controller modes on the output-feedback window (``history``): regulation and tracking
WINDOW_MODES = ("output", "output_tracking")

# keys every network carries (besides cosim.versions and cosim.check, added by the exporter)
_REQUIRED = ("cosim.contract", "cosim.kind", "cosim.mode", "cosim.variables", "cosim.units",
             "cosim.ts", "cosim.structure", "cosim.metrics", "cosim.scenario_hash", "cosim.seed")
_OPTIONAL = ("cosim.versions", "cosim.check", "cosim.adaptation", "cosim.certificate",
             "cosim.robust")
_COLUMN = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*)(?:\[k(?:-([1-9][0-9]*))?\])?$")


def _lag(name: str, delay: int) -> str:
    return f"{name}[k]" if delay == 0 else f"{name}[k-{delay}]"


def history_columns(outputs: Sequence[str], inputs: Sequence[str], order: int) -> tuple[str, ...]:
    """The columns of an output-feedback window of ``order`` n: ``y[k] .. y[k-n+1]`` of every
    measured output, then ``u[k-1] .. u[k-n]`` of every plant input (u[k] is what the controller
    computes), sample by sample, each sample's variables in the order given."""
    if int(order) < 1:
        raise ExportError(f"a history window needs an order of at least 1, got {order}")
    n = int(order)
    return (tuple(_lag(v, j) for j in range(n) for v in outputs)
            + tuple(_lag(v, j) for j in range(1, n + 1) for v in inputs))


def check_history(columns: Sequence[str], outputs: Sequence[str], inputs: Sequence[str],
                  order: int, where: str = "history") -> None:
    """Raise ``ExportError`` unless ``columns`` are exactly ``history_columns(outputs, inputs,
    order)``: a window of another length or order names the first column that differs."""
    expected = history_columns(outputs, inputs, order)
    got = tuple(columns)
    if got == expected:
        return
    if len(got) != len(expected):
        raise ExportError(f"{where}: a window of order {order} of {list(outputs)} and "
                          f"{list(inputs)} has {len(expected)} columns {list(expected)}, got "
                          f"{len(got)}: {list(got)}")
    i = next(j for j, (a, b) in enumerate(zip(got, expected)) if a != b)
    raise ExportError(f"{where}: column {i} is {got[i]!r}, the window of order {order} has "
                      f"{expected[i]!r} there (order: {list(expected)})")


def parse_column(column: str) -> tuple[str, int]:
    """``"phi"`` -> ("phi", 0), ``"phi[k]"`` -> ("phi", 0), ``"u[k-2]"`` -> ("u", 2): the variable
    and how many samples before t[k] the column holds it. Raises ``ExportError`` otherwise."""
    m = _COLUMN.match(column) if isinstance(column, str) else None
    if m is None:
        raise ExportError(f"{column!r} is not a column name (a variable, 'name[k]' or 'name[k-d]')")
    return m.group(1), int(m.group(2) or 0)


@dataclass(frozen=True)
class NetworkContract:
    """The decoded metadata of a cosim network. ``inputs``/``outputs``: graph tensor names in
    graph order; ``variables``/``units``: tensor -> column names / units (same lengths)."""

    kind: str
    mode: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    variables: dict[str, tuple[str, ...]]
    units: dict[str, tuple[str, ...]]
    ts: float
    structure: dict
    metrics: dict
    scenario_hash: str
    seed: int | None
    versions: dict = field(default_factory=dict)
    check: dict = field(default_factory=dict)
    adaptation: dict | None = None
    certificate: dict | None = None
    robust: dict | None = None

    def width(self, tensor: str) -> int:
        return len(self.variables[tensor])


def _tensors(kind: str, mode: str, where: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if kind not in TENSORS:
        raise ExportError(f"{where}: cosim.kind must be one of {', '.join(TENSORS)}, got {kind!r}")
    if mode not in TENSORS[kind]:
        raise ExportError(f"{where}: cosim.mode of a {kind} must be one of "
                          f"{', '.join(TENSORS[kind])}, got {mode!r}")
    return TENSORS[kind][mode]


def _check_values(values: Mapping[str, Any], where: str) -> NetworkContract:
    """The checks both the writer and the reader make; ``values`` holds decoded ``cosim.*``."""
    missing = [k for k in _REQUIRED if k not in values]
    if missing:
        raise ExportError(f"{where}: metadata lacks {', '.join(missing)} (contract "
                          f"{CONTRACT_VERSION}, docs/design.md); export the network again")
    unknown = sorted(k for k in values if k not in _REQUIRED + _OPTIONAL)
    if unknown:
        raise ExportError(f"{where}: unknown metadata keys {', '.join(unknown)}")
    if values["cosim.contract"] != CONTRACT_VERSION:
        raise ExportError(f"{where}: cosim.contract is {values['cosim.contract']!r}, this cosim "
                          f"reads {CONTRACT_VERSION}; export the network again")
    kind, mode = values["cosim.kind"], values["cosim.mode"]
    inputs, outputs = _tensors(kind, mode, where)
    variables, units = values["cosim.variables"], values["cosim.units"]
    for key, table in (("cosim.variables", variables), ("cosim.units", units)):
        if not isinstance(table, dict) or set(table) != set(inputs + outputs):
            got = sorted(table) if isinstance(table, dict) else type(table).__name__
            raise ExportError(f"{where}: {key} must name the tensors {list(inputs + outputs)}, "
                              f"got {got}")
        for tensor, cols in table.items():
            if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
                raise ExportError(f"{where}: {key}[{tensor!r}] must be a list of strings")
    for tensor, cols in variables.items():
        if not cols:
            raise ExportError(f"{where}: cosim.variables[{tensor!r}] is empty")
        for col in cols:
            try:
                parse_column(col)
            except ExportError as err:
                raise ExportError(f"{where}: cosim.variables[{tensor!r}]: {err}") from None
        if len(set(cols)) != len(cols):
            raise ExportError(f"{where}: cosim.variables[{tensor!r}] repeats a column: {cols}")
        if len(units[tensor]) != len(cols):
            raise ExportError(f"{where}: cosim.units[{tensor!r}] has {len(units[tensor])} units "
                              f"for {len(cols)} columns")
    if kind == "controller" and mode in WINDOW_MODES:
        _check_window(values["cosim.structure"], variables, where)
    ts = values["cosim.ts"]
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not (math.isfinite(ts) and ts > 0):
        raise ExportError(f"{where}: cosim.ts must be a sample time > 0 s, got {ts!r}")
    for key in ("cosim.structure", "cosim.metrics"):
        if not isinstance(values[key], dict):
            raise ExportError(f"{where}: {key} must be an object, got {type(values[key]).__name__}")
    seed = values["cosim.seed"]
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ExportError(f"{where}: cosim.seed must be an integer or null, got {seed!r}")
    if not isinstance(values["cosim.scenario_hash"], str):
        raise ExportError(f"{where}: cosim.scenario_hash must be a string")
    adaptation = values.get("cosim.adaptation")
    if adaptation is not None and not isinstance(adaptation, dict):
        raise ExportError(f"{where}: cosim.adaptation must be an object of parameter overrides")
    certificate = values.get("cosim.certificate")
    if certificate is not None:
        _check_certificate(certificate, values["cosim.variables"].get("state", []), where)
    robust = values.get("cosim.robust")
    if robust is not None:
        _check_robust(robust, where)
    return NetworkContract(
        kind=kind, mode=mode, inputs=inputs, outputs=outputs,
        variables={t: tuple(variables[t]) for t in inputs + outputs},
        units={t: tuple(units[t]) for t in inputs + outputs}, ts=float(ts),
        structure=values["cosim.structure"], metrics=values["cosim.metrics"],
        scenario_hash=values["cosim.scenario_hash"], seed=seed,
        versions=values.get("cosim.versions") or {}, check=values.get("cosim.check") or {},
        adaptation=adaptation, certificate=certificate, robust=robust)


def _check_robust(robust, where: str) -> None:
    """``cosim.robust``: {"parameters": names, "nominal": name -> value, "variants": one row of
    values per FMU variant trained through, "loss": "mean" or "quantile", "quantile": q or null}."""
    if not isinstance(robust, dict) or set(robust) != {"parameters", "nominal", "variants", "loss",
                                                       "quantile"}:
        raise ExportError(f"{where}: cosim.robust must be an object with exactly parameters, "
                          "nominal, variants, loss and quantile")
    names = robust["parameters"]
    if not (isinstance(names, list) and names and isinstance(robust["nominal"], dict)
            and set(robust["nominal"]) == set(names)):
        raise ExportError(f"{where}: cosim.robust.parameters must name the nominal's parameters")
    rows = robust["variants"]
    if not (isinstance(rows, list) and rows and all(isinstance(r, list) and len(r) == len(names)
                                                    for r in rows)):
        raise ExportError(f"{where}: cosim.robust.variants must be rows of {len(names)} values")
    q = robust["quantile"]
    if robust["loss"] not in ("mean", "quantile") or (robust["loss"] == "quantile") != (q is not None):
        raise ExportError(f"{where}: cosim.robust.loss must be 'mean' (quantile null) or "
                          f"'quantile' (with its quantile), got {robust['loss']!r}, {q!r}")


def _check_window(structure, variables, where: str) -> None:
    """An output-feedback controller: ``cosim.structure`` names its ``order`` n and ``outputs``,
    and ``history`` is the window of those outputs and of the ``u`` columns (``check_history``)."""
    order, outputs = structure.get("order"), structure.get("outputs")
    if isinstance(order, bool) or not isinstance(order, int) or order < 1:
        raise ExportError(f"{where}: an output-feedback controller's cosim.structure.order must be "
                          f"an integer >= 1, got {order!r}")
    if not isinstance(outputs, list) or not outputs or not all(isinstance(v, str) for v in outputs):
        raise ExportError(f"{where}: cosim.structure.outputs must list the measured outputs")
    check_history(variables["history"], outputs, variables["u"], order,
                  f"{where}: cosim.variables['history']")
    if "reference" in variables and list(variables["reference"]) != list(outputs):
        raise ExportError(f"{where}: an output-feedback tracking controller's reference columns "
                          f"are its measured outputs {outputs}, got {variables['reference']}")


def _check_certificate(cert, states, where: str) -> None:
    """``cosim.certificate``: {"P": n_x x n_x, "c": > 0, "states": the state columns,
    "spectral_radius": number}, the certified set {x : x' P x <= c} in physical units."""
    if not isinstance(cert, dict) or set(cert) != {"P", "c", "states", "spectral_radius"}:
        raise ExportError(f"{where}: cosim.certificate must be an object with exactly P, c, "
                          "states and spectral_radius")
    n = len(cert["states"])
    if list(cert["states"]) != list(states):
        raise ExportError(f"{where}: cosim.certificate.states {cert['states']} are not the "
                          f"controller's state columns {list(states)}")
    rows = cert["P"]
    if not (isinstance(rows, list) and len(rows) == n
            and all(isinstance(r, list) and len(r) == n for r in rows)):
        raise ExportError(f"{where}: cosim.certificate.P must be {n} x {n}")
    if not isinstance(cert["c"], (int, float)) or not cert["c"] > 0:
        raise ExportError(f"{where}: cosim.certificate.c must be a level > 0, got {cert['c']!r}")


def network_metadata(kind: str, mode: str, *, variables: Mapping[str, Sequence[str]],
                     units: Mapping[str, str], ts: float, structure: Mapping,
                     metrics: Mapping | None = None, scenario_hash: str = "",
                     seed: int | None = None, adaptation: Mapping | None = None,
                     certificate: Mapping | None = None, robust: Mapping | None = None) -> dict:
    """The ``cosim.*`` metadata props of a network (values not yet JSON-encoded): the writer.

    ``variables``: graph tensor -> its column names (see ``parse_column``), one entry per tensor of
    ``TENSORS[kind][mode]``; ``units``: variable name -> unit (a delayed column takes its
    variable's unit; unknown is ""); ``ts`` (s); ``structure``: the network's shape (``layers``
    among it); ``metrics``: training figures; ``adaptation``: the parameter overrides of an
    adapted network; ``certificate``: a controller's certified set (``_check_certificate``);
    ``robust``: the spread a robust controller was trained over (``_check_robust``). Raises ``ExportError`` where the result would break the contract.
    """
    cols = {t: [str(c) for c in v] for t, v in variables.items()}
    unit_lists = {}
    for tensor, names in cols.items():
        unit_lists[tensor] = []
        for name in names:
            try:
                unit_lists[tensor].append(str(units.get(parse_column(name)[0], "") or ""))
            except ExportError:
                unit_lists[tensor].append("")  # the check below names the bad column
    values = {"cosim.contract": CONTRACT_VERSION, "cosim.kind": kind, "cosim.mode": mode,
              "cosim.variables": cols, "cosim.units": unit_lists,
              "cosim.ts": float(ts) if isinstance(ts, (int, float)) else ts,
              "cosim.structure": dict(structure), "cosim.metrics": dict(metrics or {}),
              "cosim.scenario_hash": str(scenario_hash or ""),
              "cosim.seed": None if seed is None else int(seed)}
    if adaptation is not None:
        values["cosim.adaptation"] = {str(k): float(v) for k, v in adaptation.items()}
    if certificate is not None:
        values["cosim.certificate"] = dict(certificate)
    if robust is not None:
        values["cosim.robust"] = dict(robust)
    # JSON round trip: what the reader will see (tuples become lists, numpy floats plain floats)
    values = json.loads(json.dumps(values, default=float))
    _check_values(values, f"{kind} metadata")
    return values


def decode_network_metadata(props: Mapping[str, str], source: str = "network") -> NetworkContract:
    """Check and decode the metadata props ``props`` (key -> JSON text, as in an ONNX file's
    ``metadata_props`` or onnxruntime's ``custom_metadata_map``): the reader. Keys outside
    ``cosim.*`` are ignored. Raises ``ExportError`` naming ``source`` and the key."""
    values = {}
    for key, text in props.items():
        if not key.startswith("cosim."):
            continue
        try:
            values[key] = json.loads(text)
        except (TypeError, json.JSONDecodeError):
            raise ExportError(f"{source}: metadata {key} is not JSON: {text!r:.60}") from None
    return _check_values(values, source)


def _graph_widths(proto) -> tuple[dict[str, int | None], dict[str, int | None]]:
    def width(value_info) -> int | None:
        dims = value_info.type.tensor_type.shape.dim
        return int(dims[-1].dim_value) if len(dims) == 2 and dims[-1].dim_value > 0 else None

    inits = {i.name for i in proto.graph.initializer}
    ins = {v.name: width(v) for v in proto.graph.input if v.name not in inits}
    outs = {v.name: width(v) for v in proto.graph.output}
    return ins, outs


def check_graph(contract: NetworkContract, proto, source: str = "network") -> None:
    """Raise ``ExportError`` unless the graph of ``proto`` (an ``onnx.ModelProto``) has exactly
    the contract's inputs and outputs, in order, each (batch, width of its columns)."""
    ins, outs = _graph_widths(proto)
    for what, graph, names in (("inputs", ins, contract.inputs), ("outputs", outs, contract.outputs)):
        if tuple(graph) != names:
            raise ExportError(f"{source}: graph {what} {list(graph)}, the {contract.kind} "
                              f"contract ({contract.mode}) has {list(names)}")
        for name in names:
            if graph[name] is not None and graph[name] != contract.width(name):
                raise ExportError(f"{source}: tensor {name!r} has {graph[name]} columns, "
                                  f"cosim.variables names {contract.width(name)}")


def read_network_metadata(path: str | Path, kind: str | None = None) -> NetworkContract:
    """The contract of the ONNX file ``path``, checked against its graph (and, given ``kind``,
    that it is one). Needs ``onnx``, not torch. Raises ``ExportError`` naming the file."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"ONNX file not found: {path}")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as err:  # onnx raises DecodeError and others
        raise ExportError(f"cannot read ONNX file {path}: {err}") from None
    props = {e.key: e.value for e in proto.metadata_props}
    contract = decode_network_metadata(props, str(path))
    check_graph(contract, proto, str(path))
    if kind is not None and contract.kind != kind:
        raise ExportError(f"{path}: a {contract.kind} network, expected a {kind}")
    return contract


def controller_fmu_variables(contract: NetworkContract) -> tuple[list[dict], list[dict]]:
    """The controller FMU's inputs and outputs for a controller's contract, in the order of the
    C function's ``in``/``out`` arrays (value references 1.. after ``time``): each
    ``{"name", "unit", "tensor", "column"}``.

    ``state`` column v -> input ``v`` (the plant variable the controller reads), ``reference``
    column v -> input ``v_ref`` (never shadowing the state v), ``u`` column v -> output ``v``
    (the plant input it drives). An output-feedback controller's ``history`` window becomes one
    input per measured output (its ``[k]`` columns): the FMU keeps the delayed values in its own
    delay line (the window's layout is fixed by ``check_history``); in tracking
    (``output_tracking``) the inputs ``<output>_ref`` follow. Any other delayed column raises
    ``ExportError``.
    """
    if contract.kind != "controller":
        raise ExportError(f"an FMU is exported from a controller, not from a {contract.kind}")
    if contract.mode in WINDOW_MODES:
        units = dict(zip(contract.variables["history"], contract.units["history"]))
        ins = [{"name": v, "unit": units[_lag(v, 0)], "tensor": "history", "column": _lag(v, 0)}
               for v in contract.structure["outputs"]]
        if "reference" in contract.inputs:  # then r[k] of each output, as in state tracking
            ins += [{"name": v + "_ref", "unit": u, "tensor": "reference", "column": v}
                    for v, u in zip(contract.variables["reference"],
                                    contract.units["reference"])]
        outs = [{"name": parse_column(c)[0], "unit": u, "tensor": "u", "column": c}
                for c, u in zip(contract.variables["u"], contract.units["u"])]
        return ins, outs

    def rows(tensor: str, suffix: str) -> list[dict]:
        out = []
        for column, unit in zip(contract.variables[tensor], contract.units[tensor]):
            name, delay = parse_column(column)
            if delay:
                raise ExportError(f"column {column!r} of {tensor!r} is a delayed value: contract "
                                  f"{CONTRACT_VERSION} has no controller FMU for a history window")
            out.append({"name": name + suffix, "unit": unit, "tensor": tensor, "column": column})
        return out

    suffixes = {"state": "", "reference": "_ref"}
    ins = [r for tensor in contract.inputs for r in rows(tensor, suffixes[tensor])]
    outs = [r for tensor in contract.outputs for r in rows(tensor, "")]
    return ins, outs

