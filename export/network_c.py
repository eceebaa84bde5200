"""A controller network as plain C: an ONNX graph translated into one double-precision function.

The weights, the graph and its normalization and output bounds come from the ONNX file alone. The
result is one C function with static weight arrays and stack buffers (no allocation, no runtime
library) for batch 1:

    void <prefix>_eval(const double *in, double *out)

``in`` is the concatenation of the graph inputs in graph order (``state`` (n_x), then
``reference`` (n_y) in tracking mode), ``out`` of the graph outputs (``u`` (n_u)).

Translation is a static pass over the graph with the batch size fixed to 1: every tensor that does
not depend on a graph input (weights, ``Shape`` -> ``ConstantOfShape`` chains, a whole ``net(0)``
branch of a controller with u(0) = 0) is folded into a constant (in double, by onnxruntime); pure
data-movement operators (Reshape, Transpose, Concat, Slice, Gather, ...) are resolved into index
copies by running them on address tensors; what is left (Gemm, MatMul, elementwise arithmetic and
activations) is emitted as loops. Anything else with a run-time input is an ``ExportError`` naming
the operator and the node.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field

import numpy as np

from cosim.errors import ExportError

__all__ = [
    "NetworkC",
    "SUPPORTED_OPERATORS",
    "generate_network_c",
]

# Elementwise operators: C expression over operands {0}, {1}, ... and attributes.
_UNARY = {
    "Relu": "({0} > 0.0 ? {0} : 0.0)",
    "Tanh": "tanh({0})",
    "Sigmoid": "(1.0 / (1.0 + exp(-{0})))",
    "Neg": "(-{0})",
    "Abs": "fabs({0})",
    "Exp": "exp({0})",
    "Log": "log({0})",
    "Sqrt": "sqrt({0})",
    "Reciprocal": "(1.0 / {0})",
    "Erf": "erf({0})",
    "Softsign": "({0} / (1.0 + fabs({0})))",
    "Softplus": "({0} > 0.0 ? {0} + log1p(exp(-{0})) : log1p(exp({0})))",
    "Sin": "sin({0})",
    "Cos": "cos({0})",
    "Sign": "(double)(({0} > 0.0) - ({0} < 0.0))",
    "Not": "(double)({0} == 0.0)",
}
_BINARY = {
    "Add": "({0} + {1})",
    "Sub": "({0} - {1})",
    "Mul": "({0} * {1})",
    "Div": "({0} / {1})",
    "Pow": "pow({0}, {1})",
    "PRelu": "({0} >= 0.0 ? {0} : {1} * {0})",
    # Booleans are carried as 0.0 / 1.0 in double buffers.
    "Greater": "(double)({0} > {1})",
    "GreaterOrEqual": "(double)({0} >= {1})",
    "Less": "(double)({0} < {1})",
    "LessOrEqual": "(double)({0} <= {1})",
    "Equal": "(double)({0} == {1})",
    "And": "(double)({0} != 0.0 && {1} != 0.0)",
    "Or": "(double)({0} != 0.0 || {1} != 0.0)",
    "Xor": "(double)(({0} != 0.0) != ({1} != 0.0))",
}
_BLOCK = 8  # output sums a Gemm/MatMul keeps in registers at once (SSE2 has 16)


def _at_column(expr: str, j: int) -> str:
    """``expr`` with the loop index ``j`` (a whole identifier) replaced by the column ``j``."""
    return re.sub(r"\bj\b", str(j), expr)


_VARIADIC = {"Sum": "+", "Min": "fmin", "Max": "fmax", "Mean": "+"}
# Data movement: positions of the inputs whose elements move (the others must be constant).
_MOVE = {
    "Reshape": (0,), "Flatten": (0,), "Squeeze": (0,), "Unsqueeze": (0,), "Transpose": (0,),
    "Slice": (0,), "Gather": (0,), "Split": (0,), "Expand": (0,), "Tile": (0,),
    "Identity": (0,), "Concat": None,
}
_FLOAT_TYPES = (1, 10, 11, 16)  # FLOAT, FLOAT16, DOUBLE, BFLOAT16
_ADDRESS_BITS = 32
SUPPORTED_OPERATORS = tuple(sorted(
    set(_UNARY) | set(_BINARY) | set(_VARIADIC) | set(_MOVE)
    | {"Gemm", "MatMul", "LeakyRelu", "Elu", "Selu", "Celu", "HardSigmoid", "HardSwish", "Clip",
       "Cast", "Dropout", "BatchNormalization", "Constant", "Shape", "Size", "Where"}))


@dataclass
class NetworkC:
    """Generated C for one ONNX graph.

    ``inputs``/``outputs``: graph tensor names with their batch-1 sizes, in the order they are laid
    out in the ``in``/``out`` arrays; ``source`` the C text; ``function`` the function name.
    """

    source: str
    function: str
    inputs: list[tuple[str, int]]
    outputs: list[tuple[str, int]]
    operators: list[str] = field(default_factory=list)

    @property
    def n_in(self) -> int:
        return sum(n for _, n in self.inputs)

    @property
    def n_out(self) -> int:
        return sum(n for _, n in self.outputs)


@dataclass
class _Dyn:
    """A run-time tensor: a C array expression (double) and its shape."""

    expr: str
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))


def _literal(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "HUGE_VAL" if v > 0 else "(-HUGE_VAL)"
    text = repr(v)
    return text if ("." in text or "e" in text) else text + ".0"


def _widen(value) -> np.ndarray:
    array = np.asarray(value)
    return array.astype(np.float64) if array.dtype.kind == "f" else array


def _run_onnx_node(node, feeds: dict[str, np.ndarray], opsets: dict[str, int]) -> list[np.ndarray]:
    """Run one node in onnxruntime (constant folding, address tensors): its own float semantics."""
    import onnx
    import onnx.helper as oh
    import onnxruntime as ort

    inputs = [oh.make_tensor_value_info(k, oh.np_dtype_to_tensor_dtype(v.dtype), v.shape)
              for k, v in feeds.items()]
    outputs = [onnx.ValueInfoProto(name=o) for o in node.output if o]
    graph = oh.make_graph([node], "fold", inputs, outputs)
    model = oh.make_model(graph, opset_imports=[oh.make_opsetid(d, v) for d, v in opsets.items()])
    model.ir_version = min(model.ir_version, 10)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(model.SerializeToString(), options,
                                       providers=["CPUExecutionProvider"])
        return session.run(None, feeds)
    except Exception as err:  # onnxruntime raises its own exception types
        ort_error = err
    # onnxruntime lacks some kernels (LeakyRelu in double): the ONNX reference evaluator has them.
    from onnx.reference import ReferenceEvaluator

    try:
        return ReferenceEvaluator(model).run(None, feeds)
    except Exception as err:  # the reference evaluator raises arbitrary exception types
        raise ExportError(f"cannot evaluate ONNX operator {node.op_type!r} (node {node.name!r}) "
                          f"on constant inputs: {ort_error}; reference evaluator: {err}") from None


class _Emitter:
    """Walks the graph once, folding constants and emitting C statements."""

    def __init__(self, model, prefix: str):
        import onnx.numpy_helper as nh

        self.model = model
        self.prefix = prefix
        self.opsets = {o.domain or "": o.version for o in model.opset_import}
        self.values: dict[str, np.ndarray | _Dyn] = {}
        self.const_arrays: dict[int, tuple[str, np.ndarray, str]] = {}
        self.decls: list[str] = []
        self.body: list[str] = []
        self.n_tmp = 0
        self.operators: list[str] = []
        self.names: dict[int, str] = {}
        for init in model.graph.initializer:
            self.values[init.name] = _widen(nh.to_array(init))
            self.names[id(self.values[init.name])] = init.name

    # -- helpers -------------------------------------------------------------------------------
    def const_expr(self, array: np.ndarray, why: str) -> str:
        """A static const double array holding ``array`` (deduplicated by content)."""
        flat = np.asarray(array, dtype=np.float64).ravel()
        key = hash((flat.tobytes(), flat.size))
        if key not in self.const_arrays:
            name = f"{self.prefix}_c{len(self.const_arrays)}"
            self.const_arrays[key] = (name, flat, why)
        return self.const_arrays[key][0]

    def operand(self, value, why: str) -> tuple[str, tuple[int, ...], bool]:
        """(C array expression or literal, shape, is_scalar_literal)."""
        if isinstance(value, _Dyn):
            return value.expr, value.shape, False
        array = np.asarray(value)
        if array.dtype.kind not in "fiub":
            raise ExportError(f"{why}: constant of dtype {array.dtype} cannot be used in C")
        if array.size == 1:
            return _literal(array.ravel()[0]), array.shape, True
        name = self.names.get(id(value))
        return self.const_expr(array, f"{name} {array.shape}" if name else why), array.shape, False

    def new_buffer(self, shape: tuple[int, ...], why: str) -> _Dyn:
        size = max(1, int(np.prod(shape, dtype=np.int64)))
        name = f"t{self.n_tmp}"
        self.n_tmp += 1
        self.decls.append(f"    double {name}[{size}]; /* {why} {tuple(shape)} */")
        return _Dyn(name, tuple(shape))

    def index_table(self, table: np.ndarray) -> str:
        name = f"{self.prefix}_i{len(self.const_arrays)}"
        self.const_arrays[hash((table.tobytes(), "idx", name))] = (name, table.astype(np.int64),
                                                                    "index table")
        return name

    def indexed(self, expr: str, shape, out_shape, scalar: bool, loop: str) -> str:
        """``expr`` read at the broadcast position of flat output index ``loop``."""
        if scalar:
            return expr
        n_out = int(np.prod(out_shape, dtype=np.int64))
        size = int(np.prod(shape, dtype=np.int64))
        table = np.broadcast_to(np.arange(size).reshape(shape), out_shape).ravel()
        if size == n_out and np.array_equal(table, np.arange(n_out)):
            return f"{expr}[{loop}]"
        if np.all(table == 0):
            return f"{expr}[0]"
        return f"{expr}[{self.index_table(table)}[{loop}]]"

    # -- operator families ---------------------------------------------------------------------
    def emit_elementwise(self, node, operands: list, template: str) -> _Dyn:
        why = f"{node.op_type} {node.name!r}"
        ops = [self.operand(v, why) for v in operands]
        try:
            out_shape = tuple(np.broadcast_shapes(*[s for _, s, _ in ops]))
        except ValueError:
            raise ExportError(f"{why}: shapes {[s for _, s, _ in ops]} do not broadcast") from None
        out = self.new_buffer(out_shape, why)
        args = [self.indexed(e, s, out_shape, sc, "i") for e, s, sc in ops]
        self.body.append(f"    for (int i = 0; i < {out.size}; ++i) "
                         f"{out.expr}[i] = {template.format(*args)};")
        return out

    def emit_matmul(self, node, a, b, *, trans_a=False, trans_b=False, alpha=1.0, beta=1.0,
                    c=None) -> _Dyn:
        why = f"{node.op_type} {node.name!r}"
        ea, sa, sca = self.operand(a, why)
        eb, sb, scb = self.operand(b, why)
        if sca or scb or len(sa) == 0 or len(sb) == 0:
            raise ExportError(f"{why}: scalar operands are not a matrix product")
        sa, sb = list(sa), list(sb)
        squeeze_a, squeeze_b = len(sa) == 1, len(sb) == 1
        if squeeze_a:
            sa = [1] + sa
        if squeeze_b:
            sb = sb + [1]
        if trans_a:
            sa[-2:] = sa[-1], sa[-2]
        if trans_b:
            sb[-2:] = sb[-1], sb[-2]
        m, k, k2, n = sa[-2], sa[-1], sb[-2], sb[-1]
        if k != k2:
            raise ExportError(f"{why}: inner dimensions {k} and {k2} differ")
        batch = tuple(np.broadcast_shapes(tuple(sa[:-2]), tuple(sb[:-2])))
        out_shape = list(batch + (m, n))
        if squeeze_b:
            out_shape.pop(-1)
        if squeeze_a:
            out_shape.pop(-1 if squeeze_b else -2)
        out = self.new_buffer(tuple(out_shape), why)
        bias = ""
        if c is not None:
            ec, scs, scc = self.operand(c, why)
            bias = self.indexed(ec, scs, (m, n), scc, "i * %d + j" % n)
            bias = bias if beta == 1.0 else f"{_literal(beta)} * {bias}"
        ia = "k * %d + i" % m if trans_a else "i * %d + k" % k
        ib = "j * %d + k" % k if trans_b else "k * %d + j" % n
        scale = "" if alpha == 1.0 else f"{_literal(alpha)} * "
        size_a, size_b = m * k, k * n
        for index in np.ndindex(*batch) if batch else [()]:
            off_a = int(np.ravel_multi_index(
                tuple(i if d > 1 else 0 for i, d in zip(index[len(index) - len(sa) + 2:],
                                                         sa[:-2])), sa[:-2])) if sa[:-2] else 0
            off_b = int(np.ravel_multi_index(
                tuple(i if d > 1 else 0 for i, d in zip(index[len(index) - len(sb) + 2:],
                                                         sb[:-2])), sb[:-2])) if sb[:-2] else 0
            off_o = int(np.ravel_multi_index(index, batch)) * m * n if batch else 0
            pa = f"{ea} + {off_a * size_a}" if off_a else ea
            pb = f"{eb} + {off_b * size_b}" if off_b else eb
            # the sums of up to _BLOCK outputs side by side in registers, each over k in order
            # (the same sums as one after the other, so the same bits): their adds overlap
            # instead of each waiting on the one before
            for j0 in range(0, n, _BLOCK):
                js = range(j0, min(n, j0 + _BLOCK))
                zero = ", ".join(f"s{j} = 0.0" for j in js)
                adds = " ".join(f"s{j} += a * ({pb})[{_at_column(ib, j)}];" for j in js)
                stores = " ".join(f"{out.expr}[{off_o} + i * {n} + {j}] = {scale}s{j}"
                                  f"{' + ' + _at_column(bias, j) if bias else ''};"
                                  for j in js)
                self.body.append(
                    f"    for (int i = 0; i < {m}; ++i) {{\n"
                    f"        double {zero};\n"
                    f"        for (int k = 0; k < {k}; ++k) {{\n"
                    f"            const double a = ({pa})[{ia}];\n"
                    f"            {adds}\n"
                    f"        }}\n"
                    f"        {stores}\n    }}")
        return out

    def emit_move(self, node, inputs: list, positions) -> list:
        """Data movement: run the operator on address tensors, emit the resulting copies."""
        why = f"{node.op_type} {node.name!r}"
        positions = range(len(inputs)) if positions is None else positions
        sources: list[tuple[str, tuple[int, ...]]] = []
        feeds = {}
        for pos, (name, value) in enumerate(zip(node.input, inputs)):
            if not name:
                continue
            if pos in positions:
                expr, shape, scalar = self.operand(value, why)
                if scalar:
                    expr = self.const_expr(np.asarray(value), why)
                sid = len(sources)
                sources.append((expr, tuple(np.shape(value) if not isinstance(value, _Dyn)
                                            else value.shape)))
                size = int(np.prod(sources[-1][1], dtype=np.int64))
                feeds[name] = ((sid << _ADDRESS_BITS) + np.arange(size, dtype=np.int64)).reshape(
                    sources[-1][1])
            elif isinstance(value, _Dyn):
                raise ExportError(f"{why}: input {pos} ({name!r}) must be constant for the C "
                                  "generator, it depends on the controller inputs")
            else:
                feeds[name] = np.asarray(value)
        results = _run_onnx_node(node, feeds, self.opsets)
        outs = []
        for table in results:
            table = np.asarray(table, dtype=np.int64)
            sid = table.ravel() >> _ADDRESS_BITS
            idx = table.ravel() & ((1 << _ADDRESS_BITS) - 1)
            if table.size and np.all(sid == sid[0]) and np.array_equal(idx, np.arange(idx.size)):
                outs.append(_Dyn(sources[int(sid[0])][0], tuple(table.shape)))
                continue
            out = self.new_buffer(tuple(table.shape), why)
            start = 0
            while start < table.size:
                stop = start + 1
                while (stop < table.size and sid[stop] == sid[start]
                       and idx[stop] == idx[stop - 1] + 1):
                    stop += 1
                src = sources[int(sid[start])][0]
                self.body.append(f"    for (int i = 0; i < {stop - start}; ++i) "
                                 f"{out.expr}[{start} + i] = {src}[{int(idx[start])} + i];")
                start = stop
            outs.append(out)
        return outs

    # -- one node ------------------------------------------------------------------------------
    def visit(self, node) -> None:
        import onnx.helper as oh

        op = node.op_type
        why = f"ONNX operator {op!r} (node {node.name!r})"
        if node.domain not in ("", "ai.onnx"):
            raise ExportError(f"{why} of domain {node.domain!r} is not supported")
        try:
            inputs = [self.values[name] if name else None for name in node.input]
        except KeyError as err:
            raise ExportError(f"{why}: input {err.args[0]!r} is not produced by the "
                              "graph") from None
        attrs = {a.name: oh.get_attribute_value(a) for a in node.attribute}
        dynamic = any(isinstance(v, _Dyn) for v in inputs)
        if not dynamic:
            # Folded in double like the rest of the C, so a u(0) = 0 branch cancels to rounding of
            # double, not of float32.
            feeds = {n: _widen(v) for n, v in zip(node.input, inputs) if n}
            results = _run_onnx_node(node, feeds, self.opsets)
            for name, value in zip([o for o in node.output if o], results):
                self.values[name] = _widen(value)
                self.names[id(self.values[name])] = name
            return
        x = inputs[0]
        if op in ("Shape", "Size"):
            # Shapes are static at batch 1: these fold to constants.
            shape = np.asarray(x.shape, dtype=np.int64)
            if op == "Size":
                self.values[node.output[0]] = np.asarray(x.size, dtype=np.int64)
            else:
                start, end = attrs.get("start", 0), attrs.get("end", len(shape))
                self.values[node.output[0]] = shape[start:end]
            return
        self.operators.append(op)
        if op in _UNARY:
            outs = [self.emit_elementwise(node, [x], _UNARY[op])]
        elif op in _BINARY:
            outs = [self.emit_elementwise(node, inputs[:2], _BINARY[op])]
        elif op in _VARIADIC:
            fn = _VARIADIC[op]
            slots = [f"{{{i}}}" for i in range(len(inputs))]
            if fn == "+":
                expr = "(" + " + ".join(slots) + ")"
                if op == "Mean":
                    expr = f"({expr} / {_literal(len(inputs))})"
            else:
                expr = slots[0]
                for s in slots[1:]:
                    expr = f"{fn}({expr}, {s})"
            outs = [self.emit_elementwise(node, inputs, expr)]
        elif op == "LeakyRelu":
            a = _literal(attrs.get("alpha", 0.01))
            outs = [self.emit_elementwise(node, [x], f"({{0}} >= 0.0 ? {{0}} : {a} * {{0}})")]
        elif op == "Elu":
            a = _literal(attrs.get("alpha", 1.0))
            outs = [self.emit_elementwise(node, [x],
                                          f"({{0}} >= 0.0 ? {{0}} : {a} * expm1({{0}}))")]
        elif op == "Celu":
            a = _literal(attrs.get("alpha", 1.0))
            outs = [self.emit_elementwise(
                node, [x], f"(fmax(0.0, {{0}}) + fmin(0.0, {a} * expm1({{0}} / {a})))")]
        elif op == "Selu":
            a = _literal(attrs.get("alpha", 1.6732632423543772))
            g = _literal(attrs.get("gamma", 1.0507009873554805))
            outs = [self.emit_elementwise(
                node, [x], f"({g} * ({{0}} > 0.0 ? {{0}} : {a} * expm1({{0}})))")]
        elif op in ("HardSigmoid", "HardSwish"):
            a = _literal(attrs.get("alpha", 0.2 if op == "HardSigmoid" else 1.0 / 6.0))
            b = _literal(attrs.get("beta", 0.5))
            hs = f"fmax(0.0, fmin(1.0, {a} * {{0}} + {b}))"
            outs = [self.emit_elementwise(node, [x], hs if op == "HardSigmoid" else
                                          f"({{0}} * {hs})")]
        elif op == "Clip":
            lo = attrs.get("min", -math.inf) if len(inputs) < 2 or inputs[1] is None else inputs[1]
            hi = attrs.get("max", math.inf) if len(inputs) < 3 or inputs[2] is None else inputs[2]
            lo = np.asarray(lo) if not isinstance(lo, _Dyn) else lo
            hi = np.asarray(hi) if not isinstance(hi, _Dyn) else hi
            # Clip's NaN and order semantics: min first, then max, as onnxruntime does.
            outs = [self.emit_elementwise(
                node, [x, lo, hi], "({0} < {1} ? {1} : ({0} > {2} ? {2} : {0}))")]
        elif op == "Gemm":
            outs = [self.emit_matmul(node, x, inputs[1], trans_a=bool(attrs.get("transA", 0)),
                                     trans_b=bool(attrs.get("transB", 0)),
                                     alpha=float(attrs.get("alpha", 1.0)),
                                     beta=float(attrs.get("beta", 1.0)),
                                     c=inputs[2] if len(inputs) > 2 else None)]
        elif op == "MatMul":
            outs = [self.emit_matmul(node, x, inputs[1])]
        elif op == "Where":
            outs = [self.emit_elementwise(node, inputs[:3], "({0} != 0.0 ? {1} : {2})")]
        elif op == "Cast":
            if attrs.get("to") == 9:  # BOOL
                outs = [self.emit_elementwise(node, [x], "(double)({0} != 0.0)")]
            elif attrs.get("to") in _FLOAT_TYPES:
                outs = [x]
            else:
                raise ExportError(f"{why}: cast of a run-time tensor to a non-float type")
        elif op == "Dropout":
            outs = [x]  # inference: identity; a mask output is not supported
            if len([o for o in node.output if o]) > 1:
                raise ExportError(f"{why}: the mask output is not supported")
        elif op == "BatchNormalization":
            scale, bias, mean, var = (np.asarray(v, dtype=np.float64) for v in inputs[1:5])
            if any(isinstance(v, _Dyn) for v in inputs[1:5]):
                raise ExportError(f"{why}: statistics must be constant")
            a = scale / np.sqrt(var + float(attrs.get("epsilon", 1e-5)))
            shape = (-1,) + (1,) * (len(x.shape) - 2)
            outs = [self.emit_elementwise(node, [x, a.reshape(shape), (bias - a * mean).reshape(
                shape)], "({1} * {0} + {2})")]
        elif op in _MOVE:
            outs = self.emit_move(node, inputs, _MOVE[op])
        else:
            raise ExportError(f"{why} is not supported by the C generator; supported operators: "
                              + ", ".join(SUPPORTED_OPERATORS))
        for name, value in zip([o for o in node.output if o], outs):
            self.values[name] = value


def generate_network_c(model, prefix: str = "cosim_net") -> NetworkC:
    """Translate an ONNX model (``onnx.ModelProto`` or path) into C for batch 1.

    The graph inputs must be float tensors whose first dimension is the batch (symbolic or 1) and
    whose other dimensions are fixed. Returns the C source of ``void <prefix>_eval(const double
    *in, double *out)`` and its input/output layout.
    """
    import onnx

    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    graph = model.graph
    em = _Emitter(model, prefix)
    inits = {i.name for i in graph.initializer}
    layout_in, offset = [], 0
    for inp in graph.input:
        if inp.name in inits:
            continue
        tt = inp.type.tensor_type
        if tt.elem_type not in _FLOAT_TYPES:
            raise ExportError(f"graph input {inp.name!r} is not a float tensor")
        dims = [d.dim_value if d.HasField("dim_value") else 0 for d in tt.shape.dim]
        if not dims:
            raise ExportError(f"graph input {inp.name!r} has no shape")
        if any(d <= 0 for d in dims[1:]):
            raise ExportError(f"graph input {inp.name!r} has a symbolic non-batch dimension")
        if dims[0] > 1:
            raise ExportError(f"graph input {inp.name!r} has a fixed batch of {dims[0]}, "
                              "expected 1 or symbolic")
        shape = (1,) + tuple(dims[1:])
        size = int(np.prod(shape))
        em.values[inp.name] = _Dyn(f"(in + {offset})" if offset else "in", shape)
        layout_in.append((inp.name, size))
        offset += size
    for node in graph.node:
        em.visit(node)
    layout_out, copies, offset = [], [], 0
    for out in graph.output:
        value = em.values[out.name]
        if isinstance(value, _Dyn):
            expr, size = value.expr, value.size
        else:
            size = int(np.asarray(value).size)
            expr = em.const_expr(np.asarray(value), f"constant output {out.name}")
        copies.append(f"    for (int i = 0; i < {size}; ++i) out[{offset} + i] = {expr}[i];")
        layout_out.append((out.name, size))
        offset += size
    sha = hashlib.sha256(model.SerializeToString()).hexdigest()
    lines = [
        f"/* Generated by cosim (export/network_c.py) from an ONNX graph, sha256 {sha}.",
        f" * {prefix}_eval(in, out): batch 1, double precision, no allocation.",
        " * in:  " + ", ".join(f"{n} [{s}]" for n, s in layout_in),
        " * out: " + ", ".join(f"{n} [{s}]" for n, s in layout_out) + " */",
        "#include <math.h>",
        "",
    ]
    for name, flat, why in em.const_arrays.values():
        if flat.dtype.kind == "i":
            body = ", ".join(str(int(v)) for v in flat)
            lines.append(f"static const int {name}[{flat.size}] = {{{body}}};")
        else:
            body = ", ".join(_literal(v) for v in flat)
            lines.append(f"/* {why} */\nstatic const double {name}[{flat.size}] = {{{body}}};")
    lines += ["", f"void {prefix}_eval(const double *in, double *out)", "{"]
    lines += em.decls + em.body + copies + ["}", ""]
    return NetworkC("\n".join(lines), f"{prefix}_eval", layout_in, layout_out, em.operators)
