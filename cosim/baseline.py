"""The LQR baseline: linear model (given or linearized from the FMU), Bryson weights, discrete LQR.

The LQR is designed on the linear model without limiters (paper Fig. 10), discretized with a
zero-order hold at the controller's sample period; in the loop its control is clipped to the
actuator limits. No torch here.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import FMUError, ScenarioError
from cosim.scenario import BaselineConfig, PlantConfig, ValidationConfig

__all__ = [
    "LQRDesign",
    "linearize_fmu",
    "bryson_weights",
    "design_lqr",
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

    def to_dict(self) -> dict:
        """JSON-ready form (poles as [real, imag] pairs)."""
        return {
            "K": self.K.tolist(), "a": self.a.tolist(), "b": self.b.tolist(),
            "ad": self.ad.tolist(), "bd": self.bd.tolist(), "q": self.q.tolist(),
            "r": self.r.tolist(), "ts": self.ts,
            "poles": [[float(p.real), float(p.imag)] for p in self.poles],
        }


def _open_model_exchange(fmu_path: str, md, unzipdir: str, fmi_version: int):
    from fmpy.fmi2 import FMU2Model
    from fmpy.fmi3 import FMU3Model

    if md.modelExchange is None:
        raise FMUError("the FMU has no Model Exchange interface, needed to linearize it",
                       fmu=fmu_path)
    cls = FMU2Model if fmi_version == 2 else FMU3Model
    kwargs = dict(guid=md.guid, unzipDirectory=unzipdir,
                  modelIdentifier=md.modelExchange.modelIdentifier, instanceName="linearize")
    return cls(**kwargs)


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

    Central finite differences of ``fmi*GetDerivatives`` with step ``rel_step * max(1, |x0_i|,
    nominal_i)``; the operating point must keep every limiter inactive (the default, the origin with
    zero input, does for our plants). ``states`` (n_x) name continuous states of the model, in the
    order of A's rows and columns; ``inputs`` (n_u) name real inputs. Returns A (n_x, n_x) and B
    (n_x, n_u) in the FMU's units per second.
    """
    import shutil

    from fmpy import extract, read_model_description

    fmu_path = str(fmu_path)
    md = read_model_description(fmu_path)
    fmi_version = 3 if md.fmiVersion.startswith("3") else 2
    variables = {v.name: v for v in md.modelVariables}
    state_index = {}
    for i, unknown in enumerate(md.derivatives):
        state = unknown.variable.derivative
        if state is not None:
            state_index[state.name] = i
    for key, names, pool in (("plant.states", states, state_index), ("plant.inputs", inputs, variables)):
        for j, name in enumerate(names):
            if name not in pool:
                raise ScenarioError(
                    f"{name!r} is not a {'continuous state' if pool is state_index else 'variable'}"
                    f" of {Path(fmu_path).name}; those are: {', '.join(sorted(pool))}",
                    f"{key}[{j}]")
    for name in parameters or {}:
        if name not in variables:
            raise ScenarioError(f"{name!r} is not a variable of {Path(fmu_path).name}",
                                f"plant.parameters.{name}")
    n_x, n_u = len(states), len(inputs)
    n_cont = len(md.derivatives)
    x0 = np.zeros(n_x) if x0 is None else np.asarray(x0, dtype=float)
    u0 = np.zeros(n_u) if u0 is None else np.asarray(u0, dtype=float)

    unzipdir = extract(fmu_path)
    fmu = _open_model_exchange(fmu_path, md, unzipdir, fmi_version)
    try:
        set_real = fmu.setReal if fmi_version == 2 else fmu.setFloat64
        get_der = fmu.getDerivatives if fmi_version == 2 else fmu.getContinuousStateDerivatives
        if fmi_version == 2:
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
        else:
            fmu.instantiate()
        for name, value in (parameters or {}).items():
            set_real([variables[name].valueReference], [float(value)])
        for name, value in zip(states, x0):
            set_real([variables[name].valueReference], [float(value)])
        if fmi_version == 2:
            fmu.enterInitializationMode()
        else:
            fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        if fmi_version == 2:
            fmu.newDiscreteStates()
        else:
            fmu.updateDiscreteStates()
        fmu.enterContinuousTimeMode()
        base = (ctypes.c_double * n_cont)()
        fmu.getContinuousStates(base, n_cont)
        base = np.array(base[:])
        nominal = (ctypes.c_double * n_cont)()
        fmu.getNominalsOfContinuousStates(nominal, n_cont)
        nominal = np.abs(np.array(nominal[:]))
        idx = np.array([state_index[s] for s in states])
        base[idx] = x0
        u_vr = [variables[name].valueReference for name in inputs]

        def derivatives(x_sub: np.ndarray, u: np.ndarray) -> np.ndarray:
            full = base.copy()
            full[idx] = x_sub
            fmu.setContinuousStates((ctypes.c_double * n_cont)(*full), n_cont)
            set_real(u_vr, [float(v) for v in u])
            out = (ctypes.c_double * n_cont)()
            get_der(out, n_cont)
            return np.array(out[:])[idx]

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
        fmu.terminate()
    except FMUError:
        raise
    except Exception as err:
        raise FMUError(f"linearization failed: {err}", fmu=fmu_path) from err
    finally:
        try:
            fmu.freeInstance()
        finally:
            shutil.rmtree(unzipdir, ignore_errors=True)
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
    sysd = control.c2d(control.ss(a, b, np.eye(n_x), np.zeros((n_x, n_u))), ts, method="zoh")
    ad, bd = np.asarray(sysd.A), np.asarray(sysd.B)
    K, _, poles = control.dlqr(ad, bd, q, r)
    return LQRDesign(K=np.asarray(K), a=a, b=b, ad=ad, bd=bd, q=q, r=r, ts=float(ts),
                     poles=np.asarray(poles))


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
) -> LQRDesign:
    """The scenario's LQR: the linear model given or linearized from ``fmu_path`` at the origin;
    Q, R from ``baseline.q``/``r`` or Bryson's rule (``state_max``/``input_max``, defaulting to
    the limiter bounds, the test case's deviations and the actuator limits)."""
    if baseline.linear_model == "given":
        a, b = np.array(baseline.a, dtype=float), np.array(baseline.b, dtype=float)
    else:
        if fmu_path is None:
            raise ScenarioError("linearizing needs the FMU file", "baseline.linear_model")
        a, b = linearize_fmu(fmu_path, plant.states, plant.inputs, dict(plant.parameters))
    state_max = np.array(baseline.state_max, dtype=float) if baseline.state_max \
        else default_state_max(plant, validation)
    input_max = np.array(baseline.input_max, dtype=float) if baseline.input_max else np.maximum(
        np.abs(plant.input_min), np.abs(plant.input_max))
    q_b, r_b = bryson_weights(state_max, input_max)
    q = np.diag(np.array(baseline.q, dtype=float)) if baseline.q else q_b
    r = np.diag(np.array(baseline.r, dtype=float)) if baseline.r else r_b
    return design_lqr(a, b, plant.ts, q, r)
