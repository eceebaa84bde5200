"""The controllers the closed loop runs, and what each reads every sample.

``ControllerInputs`` describes a controller's inputs from its contract (``cosim.contract``): the
plant's states, the reference, or the output-feedback window of the last n measured outputs and
inputs (``history_window`` builds it, in the column order of ``cosim.contract.history_columns``).
``LinearController`` is the clipped LQR on the state, ``OnnxController`` any controller ONNX file
run by onnxruntime. No torch here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.contract import WINDOW_MODES, check_history, decode_network_metadata
from cosim.errors import ExportError, ScenarioError
from cosim.scenario import PlantConfig

__all__ = [
    "ControllerInputs",
    "controller_inputs",
    "history_window",
    "LinearController",
    "OnnxController",
]


@dataclass(frozen=True)
class ControllerInputs:
    """What a controller reads each sample: one argument per name of ``tensors`` (its contract's
    graph inputs, in order): ``state`` (b, n_x) the values of ``plant.states``, ``reference``
    (b, n_y) r[k], ``history`` (b, n (n_y + n_u)) the window of ``order`` n of the measured
    ``outputs`` and the plant inputs (``cosim.contract.history_columns``)."""

    tensors: tuple[str, ...]
    outputs: tuple[str, ...] = ()
    order: int = 0

    @property
    def preroll(self) -> int:
        """Samples of u = 0 before the first window is full."""
        return max(0, self.order - 1) if "history" in self.tensors else 0


def controller_inputs(controller, plant: PlantConfig, tracking: bool = False) -> ControllerInputs:
    """The inputs of ``controller``: its ``inputs`` attribute (a ``ControllerInputs``), else its
    ONNX contract, else the state (and the reference when ``tracking``). A window whose columns
    do not fit the plant's outputs and inputs is an ``ExportError`` naming the column."""
    given = getattr(controller, "inputs", None)
    contract = getattr(controller, "contract", None)
    if isinstance(given, ControllerInputs):
        spec = given
    elif contract is not None and contract.mode in WINDOW_MODES:
        spec = ControllerInputs(contract.inputs, tuple(contract.structure["outputs"]),
                                int(contract.structure["order"]))
        check_history(contract.variables["history"], spec.outputs, plant.inputs, spec.order,
                      f"{getattr(controller, 'path', 'controller')}: history")
    elif contract is not None:
        spec = ControllerInputs(contract.inputs)
    else:
        spec = ControllerInputs(("state", "reference") if tracking else ("state",))
    if "history" in spec.tensors and (spec.order < 1 or not spec.outputs):
        raise ExportError("an output-feedback controller needs its window's order and outputs")
    return spec


def history_window(y: np.ndarray, u: np.ndarray, k: int, order: int) -> np.ndarray:
    """The window at sample ``k`` (b, order (n_y + n_u)): ``y[k] .. y[k-n+1]`` from ``y``
    (b, >= k+1, n_y), then ``u[k-1] .. u[k-n]`` from ``u`` (b, >= k, n_u), u = 0 before t = 0;
    the column order of ``cosim.contract.history_columns``. Needs ``k >= order - 1``."""
    if k < order - 1:
        raise ValueError(f"the window of order {order} is full from sample {order - 1}, not {k}")
    b, n_u = u.shape[0], u.shape[-1]
    zero = np.zeros((b, n_u))
    parts = [y[:, k - j] for j in range(order)]
    parts += [u[:, k - j] if k - j >= 0 else zero for j in range(1, order + 1)]
    return np.concatenate(parts, axis=1)


class LinearController:
    """u = clip(-K x, u_min, u_max): ``K`` (n_u, n_x); ``__call__(x (batch, n_x)) -> (batch, n_u)``."""

    def __init__(self, K, u_min, u_max):
        self.K = np.atleast_2d(np.asarray(K, dtype=float))
        self.u_min = np.asarray(u_min, dtype=float).reshape(-1)
        self.u_max = np.asarray(u_max, dtype=float).reshape(-1)
        if self.u_min.size != self.K.shape[0] or self.u_max.size != self.K.shape[0]:
            raise ScenarioError(f"{self.K.shape[0]} inputs in K but {self.u_min.size} actuator limits",
                                "plant.input_min")

    def __call__(self, x: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
        return np.clip(-np.atleast_2d(x) @ self.K.T, self.u_min, self.u_max)


class OnnxController:
    """A controller ONNX file run by onnxruntime: input ``state`` (batch, n_x) or the
    output-feedback window ``history`` (and ``reference`` (batch, n_y) for a tracking
    controller of either), output ``u`` (batch, n_u); float64 in and out whatever
    the graph's precision. ``contract``: its ``cosim.contract.NetworkContract`` (None for a graph
    without cosim metadata); a graph whose metadata breaks the contract is an ``ExportError``."""

    def __init__(self, path: str | os.PathLike, *, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ExportError(f"controller ONNX file not found: {self.path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # errors still raise; what is silenced is the warning that a double LeakyRelu has no
        # constant-folding kernel, printed once per session though the node runs as it should
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as err:
            raise ExportError(f"{self.path}: onnxruntime cannot load it ({err})") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        if "state" not in inputs and "history" not in inputs:
            raise ExportError(f"{self.path}: no input named 'state' or 'history' (has "
                              f"{', '.join(inputs)})")
        outputs = [o.name for o in self.session.get_outputs()]
        if "u" not in outputs:
            raise ExportError(f"{self.path}: no output named 'u' (has {', '.join(outputs)})")
        self.tracking = "reference" in inputs
        self._names = [i.name for i in self.session.get_inputs()]
        self._widths = [i.shape[-1] if isinstance(i.shape[-1], int) else None
                        for i in self.session.get_inputs()]
        first = inputs.get("state", inputs.get("history"))
        self._dtype = np.float32 if first.type == "tensor(float)" else np.float64
        props = self.session.get_modelmeta().custom_metadata_map
        self.contract = (decode_network_metadata(props, str(self.path))
                         if any(k.startswith("cosim.") for k in props) else None)
        if self.contract is not None and self.contract.kind != "controller":
            raise ExportError(f"{self.path}: a {self.contract.kind} network, not a controller")

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        """One argument per graph input in graph order: ``state`` or ``history``, then
        ``reference`` for a tracking controller; each (batch, its width)."""
        if len(args) < len(self._names) or (len(args) > len(self._names) and args[-1] is not None):
            raise ExportError(f"{self.path.name} takes {', '.join(self._names)}; got {len(args)} "
                              f"input(s)" + (" (a tracking controller needs a reference)"
                                             if self.tracking else ""))
        feed = {}
        for name, width, a in zip(self._names, self._widths, args):
            a = np.ascontiguousarray(np.atleast_2d(a), dtype=self._dtype)
            if width is not None and a.shape[-1] != width:
                raise ExportError(f"{self.path.name}: input {name!r} has {width} columns, got "
                                  f"{a.shape[-1]}")
            feed[name] = a
        return np.asarray(self.session.run(["u"], feed)[0], dtype=float)
