"""The controller's training rollout, its loss and the loss's gradient in compiled C.

The fused rollout (``cosim.training.rollout.fused_rollout``) of a batch of 64 trajectories over
250 steps spends most of its time in autograd's per-operation overhead on tiny matrices, not in
arithmetic. ``rollout_kernel.c`` runs the same closed loop (controller -> fused imitator, the
limiter clamp, the per-trajectory spread), the loss of ``rollout_loss`` and reverse mode through
time to the gradient in every controller weight, one trajectory at a time, the trajectories split
over threads in fixed blocks with each trajectory's gradient in its own row, summed in trajectory
order: the same bits whatever the number of threads. It is compiled once into the cache by
``cosim.native_loop.load_library`` (the native loop's compile-and-cache machinery).

``build_kernel`` returns a ``RolloutKernel`` where the configuration is supported (regulation
controller without reference, float64, every imitator fused in state mode, loss ``itae``, ``iae``
or ``mse`` with the soft bands, effort, overshoot and terminal terms, clamp and spread) and None
otherwise; the trainer then keeps the torch path. The overshoot term's gradient flows, as
torch's through its ``amax``, only into the step (or the steps, shared evenly) of the largest
excursion. ``RolloutKernel.losses`` returns the per-trajectory losses
as a tensor whose gradient flows into the controller's parameters through an autograd function,
so penalties computed in torch (the local spectral radius) add to it and Adam, the gradient
clipping and the schedule stay as they are.

Shapes: ``x0`` and ``spread`` (batch, n_x) float64; losses (batch,).
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np
import torch

from cosim.errors import BuildError, TrainingError

__all__ = ["RolloutKernel", "ControllerFit", "build_kernel", "build_fit", "kernel_threads"]

# the rollout and its gradient, then the warm start's fit, which uses the first's functions
_SOURCES = tuple(Path(__file__).with_name(name)
                 for name in ("rollout_kernel.c", "rollout_kernel_fit.c"))
_ACTIVATIONS = {"leaky_relu": 0, "relu": 1, "tanh": 2}
_LOSSES = {"itae": 0, "iae": 1, "mse": 2}
_MAX_LAYERS = 16  # RK_MAX_LAYERS of the C source
_LIBRARY: list[ctypes.CDLL] = []


_P = ctypes.c_void_p


class _Problem(ctypes.Structure):
    """``rk_problem`` of rollout_kernel.c, field for field."""

    _fields_ = [
        ("n_x", ctypes.c_int), ("n_u", ctypes.c_int), ("steps", ctypes.c_int),
        ("c_layers", ctypes.c_int), ("c_sizes", _P), ("c_params", _P), ("c_scale", _P),
        ("c_act", ctypes.c_int), ("zero_origin", ctypes.c_int), ("u_min", _P), ("u_max", _P),
        ("m_layers", ctypes.c_int), ("m_sizes", _P), ("m_params", _P), ("residual", ctypes.c_int),
        ("lower", _P), ("upper", _P), ("loss", ctypes.c_int), ("out_index", ctypes.c_int),
        ("y_scale", ctypes.c_double), ("ts", ctypes.c_double), ("soft_band", ctypes.c_double),
        ("soft_band_relative", ctypes.c_double), ("effort_weight", ctypes.c_double),
        ("terminal_weight", ctypes.c_double), ("u_scale", _P), ("state_scale", _P),
        ("overshoot_weight", ctypes.c_double),
    ]


def _library() -> ctypes.CDLL:
    if not _LIBRARY:
        from cosim.native_loop import load_library

        lib = load_library("".join(p.read_text() for p in _SOURCES), "cosim_rollout_kernel",
                           ("-pthread",))
        p = ctypes.c_void_p
        lib.rk_n_params.restype, lib.rk_n_params.argtypes = ctypes.c_long, [p]
        lib.rk_run.restype = ctypes.c_int
        lib.rk_run.argtypes = [p, ctypes.c_int, p, p, p, p, ctypes.c_int]
        lib.rk_fit.restype = ctypes.c_int
        lib.rk_fit.argtypes = [p, ctypes.c_int, p, p, p, p, p]
        lib.rk_reduce.restype = None
        lib.rk_reduce.argtypes = [ctypes.c_int, ctypes.c_long, p, p, p]
        _LIBRARY.append(lib)
    return _LIBRARY[0]


def _array(values, dtype=np.float64) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    return np.ascontiguousarray(values, dtype=dtype)


def _address(a: np.ndarray | None):
    return None if a is None else a.ctypes.data


def kernel_threads() -> int:
    """Threads of a kernel call: the cores this process may use, at most 2 (a batch of 64
    trajectories is too small to gain from more)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(2, n))


def _pack_imitator(fused) -> tuple[np.ndarray, np.ndarray]:
    """(sizes, parameters) of a fused imitator in the kernel's packing: per layer the weight
    (out x in) then the bias, the first layer on [x, u]."""
    layers = [(torch.cat([fused.a_x, fused.a_u], 0).T, fused.c)]
    layers += [(w.T, b) for w, b in fused.hidden]
    layers.append((fused.w_out.T, fused.b_out))
    sizes = [layers[0][0].shape[1]] + [w.shape[0] for w, _ in layers]
    params = np.concatenate([np.concatenate([_array(w).ravel(), _array(b).ravel()])
                             for w, b in layers])
    return np.asarray(sizes, dtype=np.intc), params


class _KernelLosses(torch.autograd.Function):
    """Per-trajectory losses whose backward is the kernel's gradient rows weighted by the
    upstream gradient (summed in trajectory order)."""

    @staticmethod
    def forward(ctx, kernel, member, x0, spread, *params):
        losses, rows = kernel.run(member, x0, spread, gradient=True)
        ctx.kernel, ctx.rows = kernel, rows
        return torch.from_numpy(losses)

    @staticmethod
    def backward(ctx, grad):
        weights = _array(grad)
        total = np.empty(ctx.rows.shape[1])
        _library().rk_reduce(len(weights), total.size, _address(weights), _address(ctx.rows),
                             _address(total))
        return (None, None, None, None, *_split(ctx.kernel.params, total))


def _split(params, flat: np.ndarray) -> list[torch.Tensor]:
    """The flat gradient (n_params,) as one tensor per parameter of ``params``."""
    grads, at = [], 0
    for p in params:
        grads.append(torch.from_numpy(flat[at:at + p.numel()].copy()).reshape(p.shape))
        at += p.numel()
    return grads


class _ControllerPart:
    """The controller's fields of ``rk_problem``: layer widths, activation, scales and limits
    (the arrays kept alive here), its weights packed at each call."""

    def __init__(self, controller):
        self.controller = controller
        # the tensors themselves: the optimizer and load_state_dict change them in place
        self.params = list(controller.parameters())
        layers = [m for m in controller.net if isinstance(m, torch.nn.Linear)]
        self.sizes = np.asarray([controller.n_x] + [m.out_features for m in layers], dtype=np.intc)
        self.fixed = {name: _array(getattr(controller, name))
                      for name in ("state_scale", "u_min", "u_max")}
        self.n_params = sum(p.numel() for p in self.params)
        self.settings = dict(n_x=controller.n_x, n_u=controller.n_u, c_layers=len(layers),
                             c_act=_ACTIVATIONS[controller.activation],
                             zero_origin=int(controller.zero_at_origin))

    def fields(self) -> tuple[dict, np.ndarray]:
        """(the problem's controller fields, the packed weights they point to)."""
        params = _array(torch.cat([p.detach().reshape(-1) for p in self.params]))
        f = self.fixed
        return dict(**self.settings, c_sizes=_address(self.sizes), c_params=_address(params),
                    c_scale=_address(f["state_scale"]), u_min=_address(f["u_min"]),
                    u_max=_address(f["u_max"])), params


def _check(lib, problem: _Problem, n_params: int) -> None:
    if lib.rk_n_params(ctypes.byref(problem)) != n_params:
        raise TrainingError("rollout kernel: its parameter layout differs from the controller's")


class RolloutKernel:
    """The compiled rollout of ``controller`` through each of the fused ``members`` with the
    loss settings of ``rollout_loss`` (``loss_kw``, no reference) and the clamp bounds."""

    def __init__(self, controller, members, loss_kw: dict, lower, upper, steps: int,
                 threads: int | None = None):
        self.controller = controller
        self.threads = kernel_threads() if threads is None else max(1, int(threads))
        self._part = _ControllerPart(controller)
        self.params = self._part.params
        n_x = controller.n_x
        self._members = [_pack_imitator(m) for m in members]
        self._residual = [bool(m.residual) for m in members]
        inf = np.full(n_x, np.inf)
        self._lower = -inf if lower is None else _array(lower)
        self._upper = inf if upper is None else _array(upper)
        self._u_scale = _array(loss_kw["u_scale"])
        self._loss_scale = _array(loss_kw["state_scale"])
        self._settings = dict(
            steps=int(steps), loss=_LOSSES[loss_kw["loss"]], out_index=int(loss_kw["output_index"]),
            y_scale=float(loss_kw["y_scale"]), ts=float(loss_kw["ts"]),
            soft_band=float(loss_kw.get("soft_band", 0.0)),
            soft_band_relative=float(loss_kw.get("soft_band_relative", 0.0)),
            effort_weight=float(loss_kw.get("effort_weight", 0.0)),
            terminal_weight=float(loss_kw.get("terminal_weight", 0.0)),
            overshoot_weight=float(loss_kw.get("overshoot_weight", 0.0)))
        self.n_params = self._part.n_params

    def _problem(self, member: int, fields: dict) -> _Problem:
        sizes, m_params = self._members[member]
        return _Problem(
            **self._settings, **fields, m_layers=len(sizes) - 1, m_sizes=_address(sizes),
            m_params=_address(m_params), residual=int(self._residual[member]),
            lower=_address(self._lower), upper=_address(self._upper),
            u_scale=_address(self._u_scale), state_scale=_address(self._loss_scale))

    def run(self, member: int, x0, spread=None, *, gradient: bool = False
            ) -> tuple[np.ndarray, np.ndarray | None]:
        """(losses (batch,), the gradient rows (batch, n_params) or None) of the rollouts from
        ``x0`` through imitator ``member`` with the controller's current weights."""
        x0 = _array(x0)
        batch = x0.shape[0]
        s = None if spread is None else _array(spread)
        fields, c_params = self._part.fields()  # c_params: kept alive over the call
        problem = self._problem(member, fields)
        losses = np.empty(batch)
        rows = np.empty((batch, self.n_params)) if gradient else None
        lib = _library()
        _check(lib, problem, self.n_params)
        status = lib.rk_run(ctypes.byref(problem), batch, _address(x0), _address(s),
                            _address(losses), _address(rows), self.threads)
        if status != 0:
            raise TrainingError(f"rollout kernel failed (status {status}: -1 a layout or batch "
                                "it rejects, -2 out of memory)")
        return losses, rows

    def losses(self, member: int, x0, spread=None) -> torch.Tensor:
        """Per-trajectory losses (batch,) as ``rollout_loss(..., reduce=False)`` of the rollout;
        differentiable in the controller's parameters when autograd is on."""
        if torch.is_grad_enabled() and any(p.requires_grad for p in self.params):
            return _KernelLosses.apply(self, member, x0, spread, *self.params)
        return torch.from_numpy(self.run(member, x0, spread)[0])


class _FitLoss(torch.autograd.Function):
    """The warm start's loss (a scalar) whose backward is the kernel's gradient."""

    @staticmethod
    def forward(ctx, fit, x, target, *params):
        value, grad = fit.run(x, target)
        ctx.fit, ctx.grad = fit, grad
        return torch.tensor(value, dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad):
        return (None, None, None, *_split(ctx.fit.params, ctx.grad * float(grad)))


class ControllerFit:
    """The warm start's loss mean(((u(x) - target) / span)^2) over a batch (x (batch, n_x),
    target (batch, n_u), span (n_u,)) and its gradient in the controller's weights, in C
    (``fit_linear_gain``'s 1500 steps otherwise spend their time in autograd's overhead)."""

    def __init__(self, controller, span):
        self.controller = controller
        self._part = _ControllerPart(controller)
        self.params = self._part.params
        self._span = _array(span)

    def run(self, x, target) -> tuple[float, np.ndarray]:
        """(the loss, its gradient (n_params,)) with the controller's current weights."""
        x, target = _array(x), _array(target)
        fields, c_params = self._part.fields()
        problem = _Problem(**fields, m_layers=0)
        loss, grad = ctypes.c_double(), np.empty(self._part.n_params)
        lib = _library()
        _check(lib, problem, self._part.n_params)
        status = lib.rk_fit(ctypes.byref(problem), x.shape[0], _address(x), _address(target),
                            _address(self._span), ctypes.byref(loss), _address(grad))
        if status != 0:
            raise TrainingError(f"rollout kernel fit failed (status {status}: -1 a layout or "
                                "batch it rejects, -2 out of memory)")
        return loss.value, grad

    def loss(self, x, target) -> torch.Tensor:
        """The loss as a tensor, differentiable in the controller's parameters."""
        return _FitLoss.apply(self, x, target, *self.params)


def _supported(controller) -> bool:
    """Whether the kernel computes this controller: regulation (no reference), float64, an
    activation and depth the C source has."""
    if controller.n_ref or controller.activation not in _ACTIVATIONS:
        return False
    if any(t.dtype != torch.float64 for t in [controller.u_min, *controller.parameters()]):
        return False
    layers = [m for m in controller.net if isinstance(m, torch.nn.Linear)]
    if len(layers) > _MAX_LAYERS:
        return False
    try:
        _library()
    except (BuildError, OSError):
        return False
    return True


def build_fit(controller, span) -> ControllerFit | None:
    """The compiled warm-start loss for ``controller``, None where the kernel does not apply."""
    return ControllerFit(controller, span) if _supported(controller) else None


def build_kernel(controller, fused: list, loss_kw: dict, lower, upper, steps: int,
                 threads: int | None = None) -> RolloutKernel | None:
    """The kernel for this training, or None where it does not apply (a reference input, a
    member not fused or stacked, another dtype, activation or loss, too many layers, no C
    compiler): the trainer's torch path then runs."""
    if not fused or any(m is None or m.a_x.dim() != 2 or m.a_x.dtype != torch.float64
                            for m in fused):
        return None
    if loss_kw.get("loss") not in _LOSSES or any(len(m.hidden) + 2 > _MAX_LAYERS for m in fused):
        return None
    if not _supported(controller):
        return None
    return RolloutKernel(controller, fused, loss_kw, lower, upper, steps, threads)
