"""The LQR baseline: linear model (given or linearized from the FMU), Bryson weights, discrete LQR.

The LQR is designed on the linear model without limiters (paper Fig. 10), discretized with a
zero-order hold at the controller's sample period; in the loop its control is clipped to the
actuator limits. No torch here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import ScenarioError
from cosim.scenario import BaselineConfig, PlantConfig, ValidationConfig

__all__ = [
    "LQRDesign",
    "linearize_fmu",
    "bryson_weights",
    "design_lqr",
    "design_dlqr",
    "default_state_max",
    "design_baseline",
]


@dataclass(frozen=True)
class LQRDesign:
    """A discrete LQR. ``K`` (n_u, n_x): u = -K x. ``a``, ``b`` the continuous-time model,
    ``ad``, ``bd`` its ZOH discretization at ``ts`` (s); ``q`` (n_x, n_x), ``r`` (n_u, n_u);
    ``poles`` the discrete closed-loop eigenvalues of ad - bd K."""

    K: np.ndarray
    a: np.ndarray
    b: np.ndarray
    ad: np.ndarray
    bd: np.ndarray
    q: np.ndarray
    r: np.ndarray
    ts: float
    poles: np.ndarray
    linear_model: str = ""
    identification: dict | None = None

    def to_dict(self) -> dict:
        """JSON-ready form (poles as [real, imag] pairs; ``identification`` for an identified
        model: its residual and eigenvalues, see ``cosim.identification.IdentifiedModel``)."""
        out = {
            "K": self.K.tolist(), "a": self.a.tolist(), "b": self.b.tolist(),
            "ad": self.ad.tolist(), "bd": self.bd.tolist(), "q": self.q.tolist(),
            "r": self.r.tolist(), "ts": self.ts,
            "poles": [[float(p.real), float(p.imag)] for p in self.poles],
        }
        if self.linear_model:
            out["linear_model"] = self.linear_model
        if self.identification is not None:
            out["identification"] = self.identification
        return out


def linearize_fmu(
    fmu_path: str | Path,
    states: tuple[str, ...],
    inputs: tuple[str, ...],
    parameters: dict[str, float] | None = None,
    x0: np.ndarray | None = None,
    u0: np.ndarray | None = None,
    *,
    rel_step: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the FMU at (x0, u0) from its Model Exchange derivatives.

    Central finite differences of ``fmi*GetDerivatives`` (through
    ``cosim.fmu.ModelExchangeInstance``) with step ``rel_step * max(1, |x0_i|, nominal_i)``; the
    operating point must keep every limiter inactive (the default, the origin with zero input,
    does for our plants). ``states`` (n_x) name continuous states of the model, in the order of
    A's rows and columns; ``inputs`` (n_u) name real inputs. Returns A (n_x, n_x) and B
    (n_x, n_u) in the FMU's units per second.
    """
    from cosim.fmu import ModelExchangeInstance, read_model

    model = read_model(fmu_path)
    for key, names, pool, what in (("plant.states", states, model.states, "continuous state"),
                                   ("plant.inputs", inputs, model.variables, "variable")):
        for j, name in enumerate(names):
            if name not in pool:
                raise ScenarioError(f"{name!r} is not a {what} of {model.path.name}; those are: "
                                    f"{', '.join(sorted(pool))}", f"{key}[{j}]")
    for name in parameters or {}:
        if name not in model.variables:
            raise ScenarioError(f"{name!r} is not a variable of {model.path.name}",
                                f"plant.parameters.{name}")
    n_x, n_u = len(states), len(inputs)
    x0 = np.zeros(n_x) if x0 is None else np.asarray(x0, dtype=float)
    u0 = np.zeros(n_u) if u0 is None else np.asarray(u0, dtype=float)
    idx = np.array([model.states.index(s) for s in states])
    with ModelExchangeInstance(model.path, inputs, parameters, instance_name="linearize") as me:
        base = me.state_vector()
        base[idx] = x0
        nominal = np.abs(me.nominals())

        def derivatives(x_sub: np.ndarray, u: np.ndarray) -> np.ndarray:
            full = base.copy()
            full[idx] = x_sub
            return me.derivatives(full, u)[idx]

        A = np.zeros((n_x, n_x))
        for j in range(n_x):
            h = rel_step * max(1.0, abs(x0[j]), nominal[idx[j]])
            e = np.zeros(n_x)
            e[j] = h
            A[:, j] = (derivatives(x0 + e, u0) - derivatives(x0 - e, u0)) / (2 * h)
        B = np.zeros((n_x, n_u))
        for j in range(n_u):
            h = rel_step * max(1.0, abs(u0[j]))
            e = np.zeros(n_u)
            e[j] = h
            B[:, j] = (derivatives(x0, u0 + e) - derivatives(x0, u0 - e)) / (2 * h)
    return A, B


def bryson_weights(state_max, input_max) -> tuple[np.ndarray, np.ndarray]:
    """Bryson's rule: Q = diag(1 / state_max^2) (n_x, n_x), R = diag(1 / input_max^2) (n_u, n_u)."""
    state_max = np.asarray(state_max, dtype=float)
    input_max = np.asarray(input_max, dtype=float)
    if np.any(state_max <= 0) or np.any(input_max <= 0):
        raise ScenarioError("Bryson's rule needs positive maxima for every state and input",
                            "baseline.state_max")
    return np.diag(1.0 / state_max**2), np.diag(1.0 / input_max**2)


def design_lqr(a, b, ts: float, q, r) -> LQRDesign:
    """Discrete LQR on the ZOH discretization of (a, b) at ``ts`` (control.c2d + control.dlqr)."""
    import control

    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    n_x, n_u = b.shape
    try:
        sysd = control.c2d(control.ss(a, b, np.eye(n_x), np.zeros((n_x, n_u))), ts, method="zoh")
        ad, bd = np.asarray(sysd.A), np.asarray(sysd.B)
        K, _, poles = control.dlqr(ad, bd, q, r)
    except ValueError as err:  # numpy's LinAlgError included: no stabilizing solution
        unstable = [complex(x) for x in np.linalg.eigvals(a) if x.real >= 0]
        raise ScenarioError(f"no LQR for this linear model ({err}); its modes with Re >= 0: "
                            f"{', '.join(f'{x.real:g}{x.imag:+g}j' for x in unstable) or 'none'} "
                            "must be reachable from the inputs (stabilizable)",
                            "baseline.linear_model") from None
    return LQRDesign(K=np.asarray(K), a=a, b=b, ad=ad, bd=bd, q=q, r=r, ts=float(ts),
                     poles=np.asarray(poles))


def design_dlqr(ad, bd, ts: float, q, r, **fields) -> LQRDesign:
    """Discrete LQR on a discrete-time model (ad, bd) at ``ts`` (control.dlqr); ``a``/``b`` of the
    design are its continuous equivalent where one exists, else empty (n_x, 0) arrays."""
    import control

    from cosim.identification import continuous_equivalent

    ad, bd = np.atleast_2d(np.asarray(ad, dtype=float)), np.asarray(bd, dtype=float)
    bd = bd.reshape(ad.shape[0], -1)
    q, r = np.atleast_2d(np.asarray(q, dtype=float)), np.atleast_2d(np.asarray(r, dtype=float))
    K, _, poles = control.dlqr(ad, bd, q, r)
    cont = continuous_equivalent(ad, bd, ts)
    a, b = cont if cont is not None else (np.zeros((ad.shape[0], 0)), np.zeros((ad.shape[0], 0)))
    return LQRDesign(K=np.asarray(K), a=a, b=b, ad=ad, bd=bd, q=q, r=r, ts=float(ts),
                     poles=np.asarray(poles), **fields)


def default_state_max(plant: PlantConfig, validation: ValidationConfig) -> np.ndarray:
    """Bryson maxima per state (n_x): the larger of the limiter's bound on that state and the test
    case's initial deviation (docs/plants.md: 0.3 rad, 20 MPa, 50 rad/s, 1 rad)."""
    x0 = np.abs(np.asarray(validation.initial_state, dtype=float)) if validation.initial_state \
        else np.zeros(len(plant.states))
    out = x0.copy()
    for lim in plant.limiters:
        if lim.variable in plant.states:
            i = plant.states.index(lim.variable)
            out[i] = max(out[i], abs(lim.lower), abs(lim.upper))
    for i, v in enumerate(out):
        if v <= 0:
            raise ScenarioError(
                f"no Bryson maximum for state {plant.states[i]!r}: it has no limiter and no initial"
                " deviation in validation.initial_state; give baseline.state_max or baseline.q",
                "baseline.state_max")
    return out


def design_baseline(
    plant: PlantConfig,
    baseline: BaselineConfig,
    validation: ValidationConfig,
    fmu_path: str | Path | None = None,
    recording=None,
) -> LQRDesign:
    """The scenario's LQR: the linear model given, linearized from ``fmu_path`` at the origin or
    identified from ``recording`` (a ``Recording`` or its path; ``"auto"`` picks linearize when
    the FMU has Model Exchange, identify otherwise); Q, R from ``baseline.q``/``r`` or Bryson's
    rule (``state_max``/``input_max``, defaulting to the limiter bounds, the test case's
    deviations and the actuator limits)."""
    mode = baseline.linear_model
    if mode in ("auto", "linearize"):
        if fmu_path is None:
            raise ScenarioError("linearizing needs the FMU file", "baseline.linear_model")
        from cosim.fmu import read_model
        from cosim.identification import resolve_linear_model

        mode = resolve_linear_model(mode, read_model(fmu_path).interfaces)
    q, r = _baseline_weights(plant, baseline, validation)
    if mode == "identify":
        from cosim.identification import identify_linear_model

        if recording is None:
            raise ScenarioError("identifying the linear model needs the excitation recording",
                                "baseline.linear_model")
        model = identify_linear_model(recording)
        return design_dlqr(model.ad, model.bd, plant.ts, q, r, linear_model="identify",
                           identification=model.to_dict())
    if mode == "given":
        a, b = np.array(baseline.a, dtype=float), np.array(baseline.b, dtype=float)
    else:
        a, b = linearize_fmu(fmu_path, plant.states, plant.inputs, dict(plant.parameters))
    return dataclasses.replace(design_lqr(a, b, plant.ts, q, r), linear_model=mode)


def _baseline_weights(plant: PlantConfig, baseline: BaselineConfig, validation: ValidationConfig):
    state_max = np.array(baseline.state_max, dtype=float) if baseline.state_max \
        else default_state_max(plant, validation)
    input_max = np.array(baseline.input_max, dtype=float) if baseline.input_max else np.maximum(
        np.abs(plant.input_min), np.abs(plant.input_max))
    q_b, r_b = bryson_weights(state_max, input_max)
    q = np.diag(np.array(baseline.q, dtype=float)) if baseline.q else q_b
    r = np.diag(np.array(baseline.r, dtype=float)) if baseline.r else r_b
    return q, r
