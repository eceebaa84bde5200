"""What the certificate of the imitator's loop means for the real plant, checked on the FMU.

``cosim.certificate`` proves ``V(F(x)) <= lam^2 V(x)`` on ``S_c = {x' P x <= c}`` for the loop
``F`` of the controller and the imitator. The plant's loop is ``x+ = F(x) + e(x)`` with ``e(0) = 0``
(the origin is the plant's equilibrium, and the imitator's offset f(0, 0) was moved out of F). If
``|e(x)|_P <= eta |x|_P`` on ``S_c'`` and ``lam + eta < 1``, then ``|x+|_P <= (lam + eta) |x|_P``: V
decreases strictly on ``S_c'`` minus the origin for the plant too, and ``S_c'`` is invariant
(docs/design.md, "Stability certificate"). Here:

- ``eta`` is measured from FMU one-step runs from states drawn in ``S_c`` (uniform in volume and on
  level shells) under the certified controller, as the running maximum of ``|e|_P / |x|_P`` over the
  levels, times a safety factor (a sampled maximum is not a bound); the held-out recording gives
  the imitator's open-loop error at the recorded states inside ``S_c`` as a cross-check;
- ``c'`` (``c_plant``) is the largest sampled level ``<= c`` with ``lam + safety * eta(c') < 1``;
- FMU closed-loop runs from points on the boundary ``V = c'`` must all converge, with V decreasing
  at every step until it reaches the FMU's noise floor.

No torch here: the controller runs from the certificate's arrays (``ClosedLoop.control``), the same
function as the trained network.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from cosim.artifacts import atomic_path
from cosim.certificate import ClosedLoop
from cosim.scenario import PlantConfig

__all__ = [
    "bound_plant_error",
    "certify_and_check",
    "LoopController",
    "loop_controller_c",
    "limiter_level",
    "uncertified",
    "sample_ellipsoid",
    "measure_plant_error",
    "plant_level",
    "simulate_from_boundary",
    "plot_slice",
]


def sample_ellipsoid(P: np.ndarray, c: float, n: int, seed: int, *, surface: bool = False
                     ) -> np.ndarray:
    """``n`` points (n, n_x) uniform in volume in ``{x' P x <= c}``, or on its surface."""
    rng = np.random.default_rng([int(seed), 0xCE27])
    n_x = P.shape[0]
    d = rng.normal(size=(int(n), n_x))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.ones((int(n), 1)) if surface else rng.random((int(n), 1)) ** (1.0 / n_x)
    # x = sqrt(c) L'^-1 d with P = L L': then x' P x = c |d|^2
    L = np.linalg.cholesky(P)
    return math.sqrt(c) * np.linalg.solve(L.T, (d * r).T).T


def _c_array(name: str, a: np.ndarray) -> str:
    values = ", ".join(repr(float(v)) for v in np.asarray(a, dtype=float).ravel()) or "0.0"
    return f"static const double {name}[] = {{{values}}};"


def _c_affine(out: str, W: str, b: str, inp: str, n_out: int, n_in: int) -> str:
    return (f"    for (i = 0; i < {n_out}; ++i) {{ double h = 0.0; for (j = 0; j < {n_in}; ++j) "
            f"h += {W}[i * {n_in} + j] * {inp}[j]; {out}[i] = h + {b}[i]; }}")


def loop_controller_c(loop: ClosedLoop, function: str = "cosim_certified_controller") -> str:
    """C source of ``loop.control``: ``void function(const double *in, double *out)``, in the
    n_x states, out the n_u inputs; the controller network's weights as static doubles (printed
    to round trip exactly), its leaky ReLUs, then the tanh or clip output."""
    net = loop.controller
    lines, body = ["#include <math.h>"], []
    prev, width = "in", net.n_in
    for li, (W, b) in enumerate(zip(net.weights, net.biases)):
        lines += [_c_array(f"W{li}", W), _c_array(f"b{li}", b)]
        body.append(f"    double a{li}[{W.shape[0]}];")
        body.append(_c_affine(f"a{li}", f"W{li}", f"b{li}", prev, W.shape[0], width))
        if li < len(net.weights) - 1:
            body.append(f"    for (i = 0; i < {W.shape[0]}; ++i) {{ double h = a{li}[i], g = "
                        f"{net.slope!r} * h; a{li}[i] = h > g ? h : g; }}")
        prev, width = f"a{li}", W.shape[0]
    if net.skip is not None:
        lines.append(_c_array("S", net.skip))
        body.append(f"    for (i = 0; i < {net.n_out}; ++i) for (j = 0; j < {net.n_in}; ++j) "
                    f"{prev}[i] += S[i * {net.n_in} + j] * in[j];")
    lines += [_c_array("u_min", loop.u_min), _c_array("u_max", loop.u_max)]
    if loop.output == "tanh":
        body.append(f"    for (i = 0; i < {net.n_out}; ++i) out[i] = ({prev}[i] >= 0.0 ? u_max[i] "
                    f": -u_min[i]) * tanh({prev}[i]);")
    else:
        body.append(f"    for (i = 0; i < {net.n_out}; ++i) out[i] = {prev}[i] < u_min[i] ? "
                    f"u_min[i] : {prev}[i] > u_max[i] ? u_max[i] : {prev}[i];")
    return "\n".join([*lines, f"void {function}(const double *in, double *out) {{",
                       "    int i, j;", *body, "}", ""])


class LoopController:
    """``loop.control`` as a controller of the closed loop (``cosim.closed_loop``): callable on
    (batch, n_x), and with a C form (``native()``) so that the FMU runs from the certified set go
    through the compiled loop."""

    def __init__(self, loop: ClosedLoop):
        self.loop = loop
        self._native = None

    def __call__(self, x: np.ndarray, reference=None) -> np.ndarray:
        return self.loop.control(x)

    def native(self):
        if self._native is None:
            from cosim.native_loop import compile_c_controller

            self._native = compile_c_controller(loop_controller_c(self.loop),
                                                "cosim_certified_controller", self.loop.n_x,
                                                self.loop.n_u)
        return self._native


def _one_step(fmu_path, plant: PlantConfig, loop: ClosedLoop, x: np.ndarray) -> np.ndarray:
    from cosim.closed_loop import run_closed_loop

    return run_closed_loop(fmu_path, plant, LoopController(loop), x, plant.ts).x[:, 1]


def measure_plant_error(fmu_path, plant: PlantConfig, loop: ClosedLoop, P: np.ndarray, c: float,
                        *, n: int, seed: int, held_out: tuple[np.ndarray, np.ndarray] | None = None
                        ) -> dict:
    """The plant's one-step error against the certified loop on ``S_c``.

    FMU: ``n`` states (half uniform in volume, half on 16 shells V = c (k/16)^2 so that the small
    levels are sampled too), each one step of the FMU under ``loop.control`` against ``loop.step``.
    ``held_out``: the recording's held-out pairs (inputs [x, u] (M, n_x + n_u), targets x+ (M, n_x));
    those with x in ``S_c`` give the imitator's open-loop error there. Returns the error by level
    (``bound_plant_error``) and the held-out figures."""
    half = n // 2
    inner = sample_ellipsoid(P, c, half, seed)
    shells = sample_ellipsoid(P, c, n - half, seed + 1, surface=True)
    shells *= (np.arange(1, len(shells) + 1) % 16 + 1)[:, None] / 16.0
    x = np.vstack([inner, shells])
    e = _one_step(fmu_path, plant, loop, x) - loop.step(x)
    out = {"fmu": bound_plant_error(P, x, e), "n_fmu": int(len(x))}
    if held_out is not None:
        xu, y = held_out
        n_x = loop.n_x
        v = np.einsum("ij,jk,ik->i", xu[:, :n_x], P, xu[:, :n_x])
        inside = v <= c
        out["n_held_out"] = int(inside.sum())
        if inside.any():
            lo, hi = loop.bounds()
            pred = np.clip(loop.imitator.forward(xu[inside]), lo, hi)
            err = y[inside] - pred
            ne = np.sqrt(np.einsum("ij,jk,ik->i", err, P, err))
            out["held_out_abs"] = float(ne.max())
            out["held_out_rms"] = float(np.sqrt(np.mean(ne**2)))
            out["held_out_levels"] = [float(v[inside].min()), float(v[inside].max())]
    return out


def plant_level(error: dict, c: float, lam: float, safety: float) -> tuple[float, float]:
    """(c', eta): the largest sampled level c' <= c at which lam + safety eta(c') < 1, and eta(c')
    (the sampled ratio, before the safety factor). (0, eta(c)) when no level qualifies."""
    levels, ratio = error["fmu"]["levels"], error["fmu"]["ratio"]
    ok = lam + safety * ratio < 1.0
    if ok.all():
        return float(c), float(ratio[-1])
    first_bad = int(np.argmin(ok))
    if first_bad == 0:
        return 0.0, float(ratio[0])
    # the decrease is only known up to the last sampled level before the first failure
    return float(levels[first_bad - 1]), float(ratio[first_bad - 1])


def simulate_from_boundary(fmu_path, plant: PlantConfig, loop: ClosedLoop, P: np.ndarray, c: float,
                           *, n: int, duration: float, seed: int, tol: float = 1e-3,
                           floor: float = 1e-8, x0: np.ndarray | None = None) -> dict:
    """FMU closed-loop runs of ``duration`` s from ``n`` points on ``{V = c}`` (or from ``x0``).

    Converged: ``V(x_end) <= tol^2 c`` (|x|_P shrunk by 1/tol). V decreasing: ``V(x[k+1]) < V(x[k])``
    at every step with ``V(x[k]) > floor c`` (below that the FMU solver's own error dominates).
    Returns counts, the worst step ratio V(x[k+1]) / V(x[k]) above the floor and the runs."""
    from cosim.closed_loop import run_closed_loop

    x0 = sample_ellipsoid(P, c, n, seed, surface=True) if x0 is None else np.atleast_2d(x0)
    runs = run_closed_loop(fmu_path, plant, LoopController(loop), x0, duration)
    V = np.einsum("bkj,jl,bkl->bk", runs.x, P, runs.x)
    converged = V[:, -1] <= tol**2 * c
    above = V[:, :-1] > floor * c
    step_ratio = np.where(above, V[:, 1:] / np.maximum(V[:, :-1], np.finfo(float).tiny), 0.0)
    increases = np.any(above & (V[:, 1:] >= V[:, :-1]), axis=1)
    return {"n": int(len(x0)), "non_converging": int((~converged).sum()),
            "v_increase_runs": int(increases.sum()),
            "worst_step_ratio": float(step_ratio.max()) if step_ratio.size else math.nan,
            "final_v_max": float(V[:, -1].max() / c), "tol": tol, "floor": floor,
            "duration": duration, "runs": runs, "V": V}


def plot_slice(P: np.ndarray, c: float, names, pair: tuple[str, str], path: str | os.PathLike, *,
               runs=None, c_closed_form: float | None = None, title: str = "") -> Path:
    """The slice of ``{x' P x <= c}`` in the plane of the states ``pair`` (the others 0), with the
    closed-form level's slice and the (projected) trajectories of ``runs`` (a ClosedLoopResult).
    PNG (matplotlib Agg), written atomically."""
    from matplotlib.figure import Figure

    names = list(names)
    i, j = names.index(pair[0]), names.index(pair[1])
    S = P[np.ix_([i, j], [i, j])]
    t = np.linspace(0, 2 * math.pi, 400)
    circle = np.vstack([np.cos(t), np.sin(t)])
    L = np.linalg.cholesky(S)
    fig = Figure(figsize=(6.0, 5.0), layout="tight")
    ax = fig.subplots()
    if runs is not None:
        for b in range(runs.x.shape[0]):
            ax.plot(runs.x[b, :, i], runs.x[b, :, j], color="C0", lw=0.7, alpha=0.7)
            ax.plot(runs.x[b, 0, i], runs.x[b, 0, j], "o", color="C0", ms=2.5)
    for level, style, label in ((c, "C3", f"certified V <= {c:.4g}"),
                                (c_closed_form, "C2", "closed form (origin's region)")):
        if level:
            edge = math.sqrt(level) * np.linalg.solve(L.T, circle)
            ax.plot(edge[0], edge[1], color=style, lw=1.5, label=label)
    ax.plot(0, 0, "k+")
    ax.set_xlabel(pair[0])
    ax.set_ylabel(pair[1])
    ax.legend(loc="upper right", fontsize="small")
    if title:
        ax.set_title(title, fontsize="small")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def uncertified(out_dir, reason: str, doc: dict | None = None, summary: dict | None = None,
                rows: list | None = None) -> dict:
    """Write ``certificate.json`` for a loop that is not certified (``reason``) and return the
    stage summary saying so: the chain goes on, the report shows why."""
    from cosim.artifacts import jsonable, write_json

    doc = {"imitator_loop": {"certified": False, "reason": reason}, **(doc or {})}
    write_json(Path(out_dir) / "certificate.json", jsonable(doc), indent=1, sort_keys=True)
    rows = list(rows or []) + [["certified", False], ["reason", reason]]
    return {**(summary or {}), "certified": False, "reason": reason,
            "tables": [{"title": "Stability certificate", "columns": ["", "value"], "rows": rows}],
            "artifacts": {"certificate": "certificate.json"}}


def limiter_level(P: np.ndarray, plant: PlantConfig) -> float:
    """The largest level c whose ellipsoid {x' P x <= c} lies between every limiter's bounds:
    c <= b^2 / (P^-1)_ii for a bound b of the limited state i (inf without limiters)."""
    S = np.linalg.inv(P)
    level = math.inf
    for lim in plant.limiters:
        i = list(plant.states).index(lim.variable)
        b = min(abs(lim.lower), abs(lim.upper))
        level = min(level, b * b / S[i, i])
    return level


def _without_wall_times(data):
    if isinstance(data, dict):
        return {k: _without_wall_times(v) for k, v in data.items() if k != "wall_s"}
    if isinstance(data, list):
        return [_without_wall_times(v) for v in data]
    return data


def certify_and_check(loop: ClosedLoop, plant: PlantConfig, config, fmu_path, out_dir, *,
                      seed: int, duration: float, scale=None, held_out=None,
                      meta: dict | None = None, units: dict | None = None,
                      workers: int | None = None) -> dict:
    """The certify stage's work: certificate of ``loop`` (``config`` a ``CertificateConfig``),
    the plant's error bound and level c', FMU runs from the boundary of S_c', the (phi, omega)
    slice (the output and the last other state), ``certificate.json``. Returns the stage summary
    (tables, figures, artifacts) with the figures the report and the ONNX metadata take.
    ``workers``: processes for the MILPs of the level search (default: 2, or 1 on one core)."""
    import time

    from cosim.artifacts import jsonable, write_json

    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    held = None if held_out is None else (held_out[0], held_out[1])
    cert, first = _certify_imitator_loop(loop, plant, config, fmu_path, seed=seed, scale=scale,
                                         held=held, workers=workers)
    t_cert = time.perf_counter() - t0
    names = list(plant.states)
    # the MILPs' wall times stay out of the artifact (same scenario and seed, same bytes): the
    # stage summary (the manifest) keeps the total
    doc = {"imitator_loop": _without_wall_times(cert.to_dict()), "meta": dict(meta or {}),
           "imitator_offset": None if loop.offset is None else loop.offset.tolist(),
           "state_names": names,
           # the safety limit makes an outcome depend on the machine's speed: say where it bound
           "milp_stopped_by_time_limit": sum(ch.stopped == "time limit" for ch in cert.checks)}
    summary: dict = {"certified": cert.certified, "spectral_radius": cert.rho, "c": cert.c,
                     "c_closed_form": cert.c0, "certify_wall_s": t_cert,
                     "reached_c_max": bool(cert.certified and cert.c >= min(
                         config.c_max_factor * cert.c0, limiter_level(cert.P, plant)) * (1 - 1e-12))}
    rows = [["spectral radius at the origin", cert.rho]]
    if not cert.certified:
        return uncertified(out_dir, cert.reason, doc, summary, rows)
    doc["milp_extension"] = ("run" if first.get("extended") else "not run: the plant's sampled "
                             "error or the limiters bound its set inside the closed-form level")
    plant_doc, error, checks = _certify_plant(cert, loop, plant, config, fmu_path, first, doc,
                                              seed=seed, duration=duration, held=held)
    write_json(out_dir / "certificate.json", jsonable(doc), indent=1, sort_keys=True)
    c_plant, eta = plant_doc["c"], plant_doc["eta"]
    figures = _slice_figure(cert, loop, plant, config, fmu_path, c_plant, out_dir, seed=seed,
                            duration=duration)
    rows += _certificate_rows(cert, config, doc, summary, plant_doc, checks, error)
    units = dict(units or {})
    box, half = plant_doc["inscribed_box"], plant_doc["half_widths"]
    box_rows = [[n, units.get(n, ""), float(b), float(h)] for n, b, h in zip(names, box, half)]
    summary.update({
        "c_plant": c_plant, "eta": eta, "inscribed_box": box, "half_widths": half,
        "boundary_runs": plant_doc.get("boundary_runs"),
        "tables": [{"title": "Stability certificate (V = x' P x)", "columns": ["", "value"],
                    "rows": rows},
                   {"title": "Extent of the plant's certified set V(x) <= c' per state",
                    "columns": ["state", "unit", "inscribed box (+-)", "ellipsoid half-width"],
                    "rows": box_rows}],
        "figures": figures,
        "artifacts": {"certificate": "certificate.json",
                      **({"slice plot": "certificate_slice.png"} if figures else {})},
    })
    return summary


def _certify_imitator_loop(loop: ClosedLoop, plant: PlantConfig, config, fmu_path, *, seed: int,
                           scale, held, workers: int | None):
    """``certify_loop`` of the controller-imitator loop, the MILP extension beyond c0 only where
    it can enlarge the plant's set. Returns (the Certificate, what the closed-form step measured:
    ``c_fit``, ``error``, ``extended``)."""
    from cosim.certificate import certify_loop

    first: dict = {}

    def worth_extending(closed_form) -> bool:
        # The plant's set is cut to fit between the limiters and to where its sampled error
        # allows the decrease (below). When that already stops it inside the closed-form set, no
        # larger level of the imitator loop can enlarge it: the MILPs are not run.
        c_fit = min(closed_form.c0, limiter_level(closed_form.P, plant))
        error = measure_plant_error(fmu_path, plant, loop, closed_form.P, c_fit,
                                    n=config.n_error, seed=seed, held_out=held)
        first.update(c_fit=c_fit, error=error)
        c_plant, _ = plant_level(error, c_fit, math.sqrt(closed_form.lam2), config.safety)
        first["extended"] = c_plant >= c_fit and c_fit >= closed_form.c0
        return first["extended"]

    cert = certify_loop(loop, scale=scale, margin=config.margin, grid=config.grid,
                        bisections=config.bisections, node_limit=config.node_limit,
                        time_limit=config.time_limit,
                        c_max_factor=config.c_max_factor, extend=worth_extending,
                        # the MILPs need not look beyond the limiters' level either
                        c_max=lambda P: limiter_level(P, plant),
                        workers=min(2, os.cpu_count() or 1) if workers is None else workers)
    return cert, first


def _certify_plant(cert, loop: ClosedLoop, plant: PlantConfig, config, fmu_path, first: dict,
                   doc: dict, *, seed: int, duration: float, held):
    """The plant's level c' inside the certified one (cut to the limiters, bounded by its
    sampled error) and the FMU runs from its boundary; fills ``doc`` (``c_limiters``, ``plant``,
    ``P``, ``c``). Returns (the plant's part of the certificate, the error samples, the boundary
    runs' summary or None)."""
    from cosim.certificate import inscribed_box

    lam = math.sqrt(cert.lam2)
    # A sublevel set of V inside the certified one is certified too; the plant can only be
    # inside its limiters, so the set the FMU is run from is cut to fit between them.
    c_fit = min(cert.c, limiter_level(cert.P, plant))
    doc["c_limiters"] = c_fit
    error = first["error"] if first.get("c_fit") == c_fit else measure_plant_error(
        fmu_path, plant, loop, cert.P, c_fit, n=config.n_error, seed=seed, held_out=held)
    c_plant, eta = plant_level(error, c_fit, lam, config.safety)
    checks = None
    if c_plant > 0:
        checks = simulate_from_boundary(fmu_path, plant, loop, cert.P, c_plant,
                                        n=config.n_boundary, duration=duration, seed=seed,
                                        tol=config.tolerance)
    box = inscribed_box(cert.P, c_plant) if c_plant > 0 else np.zeros(len(plant.states))
    half = np.sqrt(c_plant * np.diag(np.linalg.inv(cert.P)))
    plant_doc = {"c": c_plant, "eta": eta, "safety": config.safety, "decrease_factor": lam,
                 "contraction": lam + config.safety * eta, "inscribed_box": box.tolist(),
                 "half_widths": half.tolist(), "n_fmu_samples": error["n_fmu"],
                 "held_out": {k: v for k, v in error.items() if k.startswith("held_out")
                              or k == "n_held_out"}}
    if checks is not None:
        plant_doc["boundary_runs"] = {k: v for k, v in checks.items() if k not in ("runs", "V")}
    doc["plant"] = plant_doc
    doc["P"] = cert.P.tolist()
    doc["c"] = c_plant
    return plant_doc, error, checks


def _slice_figure(cert, loop: ClosedLoop, plant: PlantConfig, config, fmu_path, c_plant: float,
                  out_dir: Path, *, seed: int, duration: float) -> list[dict]:
    """The (output, last other state) slice of the plant's certified set with FMU runs from 24
    points on its boundary, the other states 0: ``certificate_slice.png`` and its figure entry
    (none when c' is 0 or the plant has one state)."""
    names = list(plant.states)
    out_name = plant.outputs[0]
    others = [n for n in names if n != out_name]
    pair = (out_name, others[-1]) if others else (out_name, out_name)
    if not (c_plant > 0 and pair[0] != pair[1]):
        return []
    i, j = names.index(pair[0]), names.index(pair[1])
    S = cert.P[np.ix_([i, j], [i, j])]
    ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    edge = math.sqrt(c_plant) * np.linalg.solve(np.linalg.cholesky(S).T,
                                                np.vstack([np.cos(ang), np.sin(ang)]))
    x0 = np.zeros((len(ang), len(names)))
    x0[:, i], x0[:, j] = edge[0], edge[1]
    sl = simulate_from_boundary(fmu_path, plant, loop, cert.P, c_plant, n=len(ang),
                                duration=duration, seed=seed, x0=x0, tol=config.tolerance)
    plot_slice(cert.P, c_plant, names, pair, out_dir / "certificate_slice.png",
               runs=sl["runs"], c_closed_form=min(cert.c0, c_plant),
               title=f"slice {pair[0]}-{pair[1]} (other states 0), FMU runs from its boundary")
    return [{"file": "certificate_slice.png",
             "caption": f"Certified set V(x) <= c' sliced in the ({pair[0]}, {pair[1]}) "
                        "plane, the closed-form level inside it, and FMU closed-loop "
                        "trajectories from the slice's boundary"}]


def _certificate_rows(cert, config, doc: dict, summary: dict, plant_doc: dict, checks,
                      error: dict) -> list[list]:
    """The report table's rows after the spectral radius (the wall time: the manifest's)."""
    lam, eta, c_plant = math.sqrt(cert.lam2), plant_doc["eta"], plant_doc["c"]
    rows = [["certified (imitator loop)", True],
            ["imitator loop: level c (MILP-verified)", cert.c],
            ["largest level tried reached (c_max_factor x c0, or the limiters' level)",
             summary["reached_c_max"]],
            ["imitator loop: closed-form level c0 (origin's region)", cert.c0],
            ["closed form bound by", cert.binding],
            ["MILP extension beyond c0", doc["milp_extension"]],
            ["MILPs stopped by the time limit (their outcome depends on the machine)",
             doc["milp_stopped_by_time_limit"]],
            ["required decrease V(x+) <= lam^2 V(x), lam^2", cert.lam2],
            ["plant error ratio eta (sampled, on the set)", eta],
            ["lam + safety x eta", lam + config.safety * eta],
            ["plant: certified level c'", c_plant]]
    if checks is not None:
        rows += [[f"FMU runs from V = c' ({checks['n']}): not converged",
                  checks["non_converging"]],
                 ["FMU runs with a V increase above the floor", checks["v_increase_runs"]],
                 ["worst step ratio V(x+)/V(x)", checks["worst_step_ratio"]]]
    if "held_out_abs" in error:
        rows.append([f"held-out pairs in the set ({error['n_held_out']}): max |e|_P",
                     error["held_out_abs"]])
    return rows


def bound_plant_error(P: np.ndarray, x: np.ndarray, error: np.ndarray) -> dict:
    """The plant's one-step error against the certified loop in the P norm, by level.

    ``x`` (m, n_x) states, ``error`` (m, n_x) = plant's x+ minus the loop's F(x) there. Returns
    ``levels`` (sorted V(x)), ``ratio`` the running maximum of |e|_P / |x|_P up to each level
    (the relative bound eta(c')) and ``absolute`` the running maximum of |e|_P."""
    x = np.atleast_2d(x)
    e = np.atleast_2d(error)
    v = np.einsum("ij,jk,ik->i", x, P, x)
    ne = np.sqrt(np.einsum("ij,jk,ik->i", e, P, e))
    order = np.argsort(v)
    ratio = ne[order] / np.sqrt(np.maximum(v[order], np.finfo(float).tiny))
    return {"levels": v[order], "ratio": np.maximum.accumulate(ratio),
            "absolute": np.maximum.accumulate(ne[order])}
