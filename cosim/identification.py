"""A discrete-time linear model of the plant identified from its excitation recording.

For an FMU without Model Exchange (no derivatives to differentiate) and without equations from the
user, the LQR baseline needs a linear model all the same: the pairs ``(x[k], u[k]) -> x[k+1]`` of
the recorded runs where no limiter is active at either end obey ``x[k+1] = Ad x[k] + Bd u[k]``
exactly for a plant that is linear between its limiters (in the dataset's own units, at the
recording's ts), so least squares on them gives Ad, Bd. No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import DatasetError, ScenarioError

__all__ = [
    "IdentifiedModel",
    "linear_pairs",
    "identify_linear_model",
    "continuous_equivalent",
    "resolve_linear_model",
    "identification_tables",
]


@dataclass(frozen=True)
class IdentifiedModel:
    """``x[k+1] = ad x[k] + bd u[k]``: ``ad`` (n_x, n_x), ``bd`` (n_x, n_u) at ``ts`` (s).

    ``residual`` (n_x,) is the RMS one-step residual of each state over the pairs used divided by
    that state's range over them (NRMSE); ``eigenvalues`` (n_x,) those of ``ad``; ``n_pairs``
    pairs from ``n_runs`` runs were used, ``n_outliers`` limiter-free pairs left out as outliers.
    """

    ad: np.ndarray
    bd: np.ndarray
    ts: float
    residual: np.ndarray
    eigenvalues: np.ndarray
    n_pairs: int
    n_outliers: int
    n_runs: int
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    def to_dict(self) -> dict:
        """JSON-ready form (eigenvalues as [real, imag] pairs)."""
        return {
            "ad": self.ad.tolist(), "bd": self.bd.tolist(), "ts": self.ts,
            "residual_nrmse": dict(zip(self.state_names, map(float, self.residual))),
            "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues],
            "n_pairs": self.n_pairs, "n_outliers": self.n_outliers, "n_runs": self.n_runs,
        }


def linear_pairs(recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The pairs of ``recording`` with every limiter inactive at both t[k] and t[k+1].

    Returns ``x`` (M, n_x), ``u`` (M, n_u), ``x_next`` (M, n_x) and the number of runs that gave
    at least one pair. A limiter that engages or releases inside a step is active at one of its
    ends (the activity is sampled at t[k]), so such a step is left out too.
    """
    xs, us, xn, n_runs = [], [], [], 0
    for run in recording.runs:
        active = np.asarray(run.active, dtype=bool).reshape(len(run.x), -1).any(axis=1)
        keep = ~(active[:-1] | active[1:])
        if keep.any():
            n_runs += 1
            xs.append(run.x[:-1][keep])
            us.append(run.u[keep])
            xn.append(run.x[1:][keep])
    n_x, n_u = len(recording.state_names), len(recording.input_names)
    if not xs:
        return np.zeros((0, n_x)), np.zeros((0, n_u)), np.zeros((0, n_x)), 0
    return np.vstack(xs), np.vstack(us), np.vstack(xn), n_runs


def identify_linear_model(recording, *, min_pairs_per_unknown: int = 5,
                          outlier_factor: float = 10.0) -> IdentifiedModel:
    """Least-squares Ad, Bd from the limiter-free pairs of ``recording`` (a ``Recording`` or the
    path of one).

    The regressors are scaled to unit RMS before the solve, so states of very different units
    (rad against MPa) weigh alike in its conditioning. A limiter can engage and release within
    one step, unseen at the samples: such steps are outliers of the fit, so pairs whose residual
    exceeds ``outlier_factor`` times the 90th percentile are dropped and the fit repeated (twice
    at most; ``n_outliers`` says how many). Raises ``DatasetError`` when the pairs are
    too few (under ``min_pairs_per_unknown`` per unknown of a row) or do not excite every state and
    input (rank deficient): the excitation then needs runs that stay off the limiters.
    """
    if isinstance(recording, (str, Path)):
        from cosim.recording import load_recording

        recording = load_recording(recording)
    x, u, x_next, n_runs = linear_pairs(recording)
    n_x, n_u = x.shape[1], u.shape[1]
    n_theta = n_x + n_u
    if len(x) < min_pairs_per_unknown * n_theta:
        raise DatasetError(
            f"only {len(x)} recorded steps have every limiter inactive, {min_pairs_per_unknown * n_theta}"
            f" are needed to identify a linear model of {n_x} states and {n_u} inputs; add runs that "
            "stay off the limiters (excitation.runs_per_category, smaller excitation.amplitudes)")
    phi = np.hstack([x, u])
    scale = np.sqrt(np.mean(phi**2, axis=0))
    scale[scale == 0] = 1.0
    span = np.ptp(x_next, axis=0)
    span[span == 0] = 1.0
    keep = np.ones(len(phi), dtype=bool)
    for trim in range(3):
        theta, _, rank, sv = np.linalg.lstsq(phi[keep] / scale, x_next[keep], rcond=None)
        if trim == 2:
            break
        error = np.max(np.abs(x_next - (phi / scale) @ theta) / span, axis=1)
        # The floor keeps rounding noise of an exact fit from being taken for outliers.
        limit = max(outlier_factor * np.percentile(error[keep], 90), 1e-12)
        worse = keep & (error > limit)
        if not worse.any() or keep.sum() - worse.sum() < min_pairs_per_unknown * n_theta:
            break
        keep &= ~worse
    if rank < n_theta or sv[-1] < 1e-9 * sv[0]:
        names = (*recording.state_names, *recording.input_names)
        # The right singular vector of the smallest singular value: the combination least excited.
        weakest = names[int(np.argmax(np.abs(np.linalg.svd(phi / scale)[2][-1])))]
        raise DatasetError(
            f"the limiter-free recorded steps do not excite every state and input (rank {rank} of "
            f"{n_theta}; least varied: {weakest}): a linear model cannot be identified from them")
    theta = theta / scale[:, None]
    ad, bd = theta[:n_x].T, theta[n_x:].T
    resid = (x_next - phi @ theta)[keep]
    nrmse = np.sqrt(np.mean(resid**2, axis=0)) / span
    return IdentifiedModel(ad=ad, bd=bd, ts=float(recording.ts), residual=nrmse,
                           eigenvalues=np.linalg.eigvals(ad), n_pairs=int(keep.sum()),
                           n_outliers=int((~keep).sum()), n_runs=n_runs,
                           state_names=tuple(recording.state_names),
                           input_names=tuple(recording.input_names))


def continuous_equivalent(ad: np.ndarray, bd: np.ndarray, ts: float
                          ) -> tuple[np.ndarray, np.ndarray] | None:
    """The (A, B) whose ZOH discretization at ``ts`` is (ad, bd), from the matrix logarithm of
    [[ad, bd], [0, I]]; None when that has no real logarithm (an eigenvalue of ad on or near the
    negative real axis, which no continuous plant sampled with a hold produces)."""
    from scipy.linalg import logm

    n_x, n_u = bd.shape
    m = np.block([[ad, bd], [np.zeros((n_u, n_x)), np.eye(n_u)]])
    if np.any((np.abs(np.linalg.eigvals(ad).imag) < 1e-12) & (np.linalg.eigvals(ad).real <= 0)):
        return None
    log = logm(m) / ts
    if np.iscomplexobj(log):
        if np.max(np.abs(log.imag)) > 1e-8 * max(1.0, np.max(np.abs(log.real))):
            return None
        log = log.real
    if not np.all(np.isfinite(log)):
        return None
    return log[:n_x, :n_x], log[:n_x, n_x:]


def resolve_linear_model(linear_model: str, interfaces) -> str:
    """The linear model the baseline uses: ``linear_model`` as given, or for ``"auto"``
    ``"linearize"`` when the FMU has Model Exchange (``"me"`` in ``interfaces``) and
    ``"identify"`` otherwise. Raises ``ScenarioError`` for ``"linearize"`` without Model
    Exchange, naming the alternatives."""
    if linear_model == "auto":
        return "linearize" if "me" in interfaces else "identify"
    if linear_model == "linearize" and "me" not in interfaces:
        raise ScenarioError(
            "'linearize' needs the FMU's Model Exchange interface, and it has only "
            f"{', '.join(interfaces) or 'none'}; use \"identify\" (least squares on the recorded "
            "runs where no limiter is active), \"given\" (continuous-time baseline.a and baseline.b)"
            " or leave the key out (\"auto\")", "baseline.linear_model")
    return linear_model


def identification_tables(lqr, plant) -> list[dict]:
    """The report tables of an LQR design whose linear model was identified (``lqr`` a
    ``cosim.baseline`` design with ``identification``): Ad, Bd, one-step NRMSE per state and the
    eigenvalues of Ad; none for a linearized or given model."""
    ident = lqr.identification
    if ident is None:
        return []
    rows = [[f"Ad[{i}]", *row] for i, row in enumerate(lqr.ad.tolist())]
    rows += [[f"Bd[:, {j}] ({name})", *lqr.bd[:, j].tolist()] for j, name in enumerate(plant.inputs)]
    rows.append(["one-step NRMSE", *[ident["residual_nrmse"][n] for n in plant.states]])
    eig = ", ".join(f"{re:.6g}{im:+.3g}j" if im else f"{re:.6g}" for re, im in ident["eigenvalues"])
    return [{"title": f"Identified linear model x[k+1] = Ad x[k] + Bd u[k] at ts = {lqr.ts:g} s "
                      f"({ident['n_pairs']} limiter-free steps of {ident['n_runs']} runs, "
                      f"{ident['n_outliers']} outliers left out; "
                      f"eigenvalues of Ad: {eig})",
             "columns": ["", *plant.states], "rows": rows}]
