"""Structure of the neural imitator (paper section 3, eq. 7) and its exact ReLU construction (Fig. 5).

Structure rule. A plant of order n = n_sat + n_lin (n_sat limited state variables, n_lin free ones)
needs at least ``4 n_sat + 2 n_lin`` ReLU neurons in one hidden layer (eq. 7). State mode: inputs
the state and the control (n_x + n_u), outputs the next state (n_x). Delay mode: inputs the n last
controls and the n last outputs (2n for one input and one output), output the next output.

Exact construction. A limited linear difference equation

    x[k+1] = clip(A x[k] + B u[k], lower, upper)        (componentwise; +-inf = not limited)

is a ReLU network without error beyond rounding: with z = A x + B u,

    free component:     z = relu(z) - relu(-z)                                    (2 neurons)
    limited component:  clip(z, lb, ub) = relu(z) - relu(-z) - relu(z - ub) + relu(lb - z)
                                                                                   (4 neurons)

which is exactly eq. 7's count. The second-order link of Fig. 5 is the limited difference equation
y[k+1] = clip(-a1 y[k] - a2 y[k-1] + b1 u[k] + b2 u[k-1], lb, ub) in observer canonical form, the
limit acting on the output: 3 inputs, 6 hidden neurons, 2 outputs. A physical hard stop whose
velocity is reset on impact is not of this form (the reset is discontinuous in the state); see
fmus/HardStopLink/readme.md. The networks built from these weights: ``cosim.training.exact``
(``exact_first_order``, ``exact_second_order``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from cosim.errors import ScenarioError

__all__ = [
    "Structure",
    "ExactWeights",
    "hidden_size",
    "resolve_structure",
    "grow_structure",
    "exact_weights",
]


def hidden_size(n_sat: int, n_lin: int) -> int:
    """Minimum number of ReLU neurons in the hidden layer (paper eq. 7): ``4 n_sat + 2 n_lin``."""
    if n_sat < 0 or n_lin < 0 or n_sat + n_lin == 0:
        raise ValueError(f"need n_sat, n_lin >= 0 and n_sat + n_lin > 0, got {n_sat}, {n_lin}")
    return 4 * n_sat + 2 * n_lin


@dataclass(frozen=True)
class Structure:
    """Layer sizes of an imitator.

    ``n_state`` and ``n_input`` are the widths of the two network inputs (state mode: n_x and n_u;
    delay mode: the output history n n_y and the control history n n_u), ``n_output`` the width of
    the prediction. ``linear`` > 0 is a first hidden layer without activation and without bias,
    ``hidden`` the ReLU layers (with bias). ``residual``: the network predicts the increment of the
    first ``n_output`` state columns rather than their next value. ``difference`` (delay mode,
    with ``residual``): the network reads the output history as its n - 1 differences
    y[k] - y[k-1] .. y[k-n+2] - y[k-n+1] instead of the n values, so that a plant whose dynamics
    do not depend on the output's level (an angle that integrates a speed) is imitated the same
    at every level, far outside the recorded ones too. ``skip`` (delay mode): a fixed affine map
    of the network's physical input, the least-squares fit on the runs that reach no limiter,
    adds to the prediction, so that the network learns only what the limits change and small
    signals keep the accuracy of the linear fit.
    """

    mode: str
    n_state: int
    n_input: int
    n_output: int
    hidden: tuple[int, ...]
    linear: int = 0
    residual: bool = True
    difference: bool = False
    skip: bool = False

    def __post_init__(self):
        if self.skip and self.mode != "delay":
            raise ScenarioError("the linear skip is for the delay mode (imitator.mode = 'delay')",
                                "imitator.skip")
        if self.difference and (self.mode != "delay" or not self.residual):
            raise ScenarioError("a difference imitator is in delay mode and predicts the "
                                "increment (imitator.mode = 'delay', residual = true)",
                                "imitator.difference")

    def n_features(self) -> int:
        """Width of the network's input: the state part (differenced or not) and the input."""
        return self.n_state - (self.n_output if self.difference else 0) + self.n_input

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Structure":
        d = dict(d)
        d["hidden"] = tuple(int(h) for h in d["hidden"])
        return cls(**d)

    def describe(self) -> str:
        """``"5-4-12-4"``-style layer sizes (the linear layer marked ``L``)."""
        sizes = [str(self.n_state + self.n_input)]
        if self.linear:
            sizes.append(f"{self.linear}L")
        sizes += [str(h) for h in self.hidden]
        sizes.append(str(self.n_output))
        return "-".join(sizes)


def resolve_structure(config, *, n_state: int, n_input: int, n_output: int, n_sat: int, n_lin: int,
                      residual: bool = True) -> Structure:
    """The structure an ``ImitatorConfig`` asks for: its ``hidden`` or, when empty, eq. 7."""
    hidden = tuple(config.hidden) if config.hidden else (hidden_size(n_sat, n_lin),)
    if any(h < 1 for h in hidden):
        raise ScenarioError(f"hidden layer sizes must be positive, got {list(hidden)}", "imitator.hidden")
    if config.linear < 0:
        raise ScenarioError(f"must be >= 0, got {config.linear}", "imitator.linear")
    return Structure(mode=config.mode, n_state=n_state, n_input=n_input, n_output=n_output,
                     hidden=hidden, linear=config.linear, residual=residual,
                     difference=bool(getattr(config, "difference", False)),
                     skip=bool(getattr(config, "skip", False)))


def grow_structure(hidden: tuple[int, ...], step: int) -> tuple[int, ...]:
    """The ``step``-th larger hidden part in the search (paper: step-by-step more neurons, layers).

    Steps alternate doubling the width and adding a layer of that width:
    ``(h,) -> (2h,) -> (2h, 2h) -> (4h, 4h) -> (4h, 4h, 4h) -> ...``; step 0 is ``hidden`` itself.
    """
    width, depth = hidden[0], len(hidden)
    if step == 0:
        return tuple(hidden)
    width *= 2 ** ((step + 1) // 2)
    depth += step // 2
    return (width,) * depth


@dataclass(frozen=True)
class ExactWeights:
    """Weights of a one-hidden-layer ReLU network: ``out = w2 relu(w1 [x; u] + b1) + b2``.

    ``w1`` (H, n_x + n_u), ``b1`` (H,), ``w2`` (n_x, H), ``b2`` (n_x,), float64.
    """

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray


def exact_weights(a: np.ndarray, b: np.ndarray, lower, upper) -> ExactWeights:
    """ReLU weights reproducing ``x[k+1] = clip(a x[k] + b u[k], lower, upper)``.

    ``a`` (n_x, n_x), ``b`` (n_x, n_u) (a vector is taken as one input), ``lower``/``upper``
    (n_x,) with ``-inf``/``inf`` for a free component. Each limited component takes 4 neurons,
    each free one 2 (eq. 7); a one-sided limit takes 3.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    n_x = a.shape[0]
    b = np.asarray(b, dtype=np.float64).reshape(n_x, -1)
    lower = np.broadcast_to(np.asarray(lower, dtype=np.float64), (n_x,))
    upper = np.broadcast_to(np.asarray(upper, dtype=np.float64), (n_x,))
    if a.shape != (n_x, n_x):
        raise ValueError(f"a must be square, got shape {a.shape}")
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower >= upper):
        raise ValueError(f"need lower < upper componentwise, got {lower} and {upper}")
    ab = np.hstack([a, b])
    rows, bias, out = [], [], []
    for i in range(n_x):
        # (row sign, bias, output weight): z = relu(z) - relu(-z), then the two clip corrections
        terms = [(1.0, 0.0, 1.0), (-1.0, 0.0, -1.0)]
        if math.isfinite(upper[i]):
            terms.append((1.0, -upper[i], -1.0))
        if math.isfinite(lower[i]):
            terms.append((-1.0, lower[i], 1.0))
        for sign, b0, w_out in terms:
            rows.append(sign * ab[i])
            bias.append(b0)
            col = np.zeros(n_x)
            col[i] = w_out
            out.append(col)
    return ExactWeights(w1=np.array(rows), b1=np.array(bias), w2=np.array(out).T, b2=np.zeros(n_x))
