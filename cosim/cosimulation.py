"""Two-FMU co-simulation: the plant FMU and the controller FMU connected by variable names.

A small fixed-step master. Each communication point t[k] = k ts:

    plant outputs at t[k] -> controller inputs; controller outputs (direct feedthrough, read at
    the same point) -> plant inputs; both FMUs step over [t[k], t[k+1]).

The controller's outputs are read after its inputs are set and before it steps, so a controller FMU
whose outputs depend directly on its inputs (ours: declared in its model structure) gives u[k] for
x[k], as the onnxruntime closed loop (``cosim.closed_loop``) does. The master passes values as they
are: no clipping, no interpolation. Time grid and shapes follow docs/design.md.

``write_container_fmu`` packs the same two FMUs and connections into one FMI 3.0 container FMU
(FMPy's ``container_fmu``), so any FMI 3.0 importer runs the closed loop; FMPy's container applies
the connections in the order given (plant -> controller first, then controller -> plant) before
stepping, which is the order above.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from cosim.artifacts import atomic_path
from cosim.errors import FMUError, ScenarioError
from cosim.progress import progress_bar

__all__ = ["CosimulationResult", "default_connections", "cosimulate", "write_container_fmu"]


@dataclass
class CosimulationResult:
    """``t`` (N+1,) s; ``plant`` (N+1, n_p) recorded plant variables at t[k] (``plant_names``);
    ``controller`` (N, n_c) controller outputs u[k], held over [t[k], t[k+1])
    (``controller_names``); ``connections`` source -> destination (``plant.x`` / ``controller.x``).
    ``result["phi"]`` is the trajectory of a plant variable or controller output by name."""

    t: np.ndarray
    plant: np.ndarray
    controller: np.ndarray
    plant_names: tuple[str, ...]
    controller_names: tuple[str, ...]
    connections: dict[str, str]

    def __getitem__(self, name: str) -> np.ndarray:
        if name in self.plant_names:
            return self.plant[:, self.plant_names.index(name)]
        if name in self.controller_names:
            return self.controller[:, self.controller_names.index(name)]
        raise KeyError(f"{name!r} is neither a recorded plant variable "
                       f"({', '.join(self.plant_names)}) nor a controller output "
                       f"({', '.join(self.controller_names)})")


def _split(name: str) -> tuple[str, str]:
    side, _, var = name.partition(".")
    if side not in ("plant", "controller") or not var:
        raise ScenarioError(f"connection end {name!r} must be 'plant.<variable>' or "
                            "'controller.<variable>'", "connections")
    return side, var


def default_connections(plant_model, controller_model) -> dict[str, str]:
    """Same-name connections: each controller input from the plant variable of that name (an
    output, or a state exposed as output), each controller output to the plant input of that
    name."""
    out = {}
    for v in sorted(controller_model.variables.values(), key=lambda v: v.vr):
        p = plant_model.variables.get(v.name)
        if v.causality == "input" and p is not None and p.causality in ("output", "local"):
            out[f"plant.{v.name}"] = f"controller.{v.name}"
        elif v.causality == "output" and p is not None and p.causality == "input":
            out[f"controller.{v.name}"] = f"plant.{v.name}"
    return out


def cosimulate(plant_fmu: str | os.PathLike, controller_fmu: str | os.PathLike,
               connections: Mapping[str, str] | None = None, x0=None, duration: float = 5.0,
               ts: float | None = None, *, parameters: Mapping[str, float] | None = None,
               external: Mapping[str, float] | None = None, record: Sequence[str] | None = None,
               progress: bool = False) -> CosimulationResult:
    """Run the plant FMU and the controller FMU together for ``duration`` s at step ``ts``.

    ``connections``: source -> destination, ``"plant.<name>"`` / ``"controller.<name>"`` (default
    ``default_connections``). ``x0``: plant start values, a mapping name -> value or a sequence in
    the order of the plant variables that feed the controller (the state, for our controllers).
    ``ts`` default: the controller FMU's default step. ``parameters``: plant parameters.
    ``external``: values held on controller inputs that no connection feeds (the reference of a
    tracking controller, ``{"phi_ref": 2.0}``), or a signal per input, one value per
    communication point t[k] (at least N of them: ``{"phi_ref": r}``, r (N,) or (N+1,)). ``record``: plant variables to record (default:
    every plant output). Raises ``ScenarioError`` for an unknown or unfed variable, ``FMUError``
    when an FMU call fails.
    """
    from cosim.fmu import CoSimSession, read_model, require_variables

    plant, ctl = read_model(plant_fmu), read_model(controller_fmu)
    for m in (plant, ctl):
        if "cs" not in m.interfaces:
            raise FMUError(f"{m.path.name} does not support Co-Simulation", fmu=m.path.name)
    ordered, links = _links(plant, ctl, connections)
    feeds = [(a_var, b_var) for a, a_var, _, b_var in ordered if a == "plant"]
    drives = [(a_var, b_var) for a, a_var, _, b_var in ordered if a == "controller"]
    if ts is None:
        ts = ctl.default_step
    if ts is None or not ts > 0:
        raise ScenarioError(f"no valid step: ts = {ts!r} and {ctl.path.name} has no default "
                            "step", "ts")
    steps = int(round(duration / ts))
    if steps < 1:
        raise ScenarioError(f"duration {duration} s is shorter than one step of {ts} s", "duration")
    external = dict(external or {})
    require_variables(ctl, list(external), "external")
    ctl_inputs = [v.name for v in sorted(ctl.variables.values(), key=lambda v: v.vr)
                  if v.causality == "input"]
    fed = {d for _, d in feeds} | set(external)
    unfed = [n for n in ctl_inputs if n not in fed]
    if unfed:
        raise ScenarioError(f"controller inputs {unfed} are fed by no connection: connect them "
                            "or give them in external", "connections")
    ctl_outputs = list(dict.fromkeys(s for s, _ in drives))
    plant_inputs = [d for _, d in drives]
    if record is None:
        record = [v.name for v in sorted(plant.variables.values(), key=lambda v: v.vr)
                  if v.causality == "output"]
    read = list(dict.fromkeys([*[s for s, _ in feeds], *record]))
    require_variables(plant, read, "record")
    if x0 is None:
        start = {}
    elif isinstance(x0, Mapping):
        start = {str(k): float(v) for k, v in x0.items()}
    else:
        values = np.asarray(x0, dtype=float).reshape(-1)
        sources = list(dict.fromkeys(s for s, _ in feeds))
        if values.size != len(sources):
            raise ScenarioError(f"x0 has {values.size} values for the {len(sources)} plant "
                                f"variables that feed the controller ({', '.join(sources)})", "x0")
        start = dict(zip(sources, values.tolist()))
    feed_cols = [read.index(s) for s, _ in feeds]
    feed_dst = [ctl_inputs.index(d) for _, d in feeds]
    ext_dst = [ctl_inputs.index(n) for n in external]
    drive_cols = [ctl_outputs.index(s) for s, _ in drives]
    rec_cols = [read.index(n) for n in record]

    y = np.empty((steps + 1, len(read)))
    c = np.empty((steps, len(ctl_outputs)))
    c_in = np.zeros(len(ctl_inputs))
    # (n_ext, steps): a held value repeated, a signal read at each communication point
    ext = np.zeros((len(external), steps))
    for i, (name, value) in enumerate(external.items()):
        v = np.asarray(value, dtype=float).reshape(-1)
        if v.size != 1 and v.size < steps:
            raise ScenarioError(f"the signal for {name!r} has {v.size} values for {steps} "
                                "communication points", "external")
        ext[i] = v[0] if v.size == 1 else v[:steps]
    c_in[ext_dst] = ext[:, 0]
    with CoSimSession(plant_fmu, plant_inputs, read, ts, parameters=parameters) as session, \
            CoSimSession(ctl.path, ctl_inputs, ctl_outputs, ts,
                         instance_name="controller") as controller:
        controller.reset({n: c_in[i] for i, n in enumerate(ctl_inputs)})
        y[0] = session.reset(start)
        for k in progress_bar(range(steps), desc="co-simulation", unit="step", progress=progress,
                              leave=False):
            c_in[feed_dst] = y[k, feed_cols]
            c_in[ext_dst] = ext[:, k]
            c[k] = controller.exchange(c_in)
            y[k + 1] = session.step(c[k, drive_cols])
            controller.advance()
    return CosimulationResult(t=np.arange(steps + 1) * ts, plant=y[:, rec_cols], controller=c,
                              plant_names=tuple(record), controller_names=tuple(ctl_outputs),
                              connections=links)


def _links(plant, ctl, connections):
    """Checked connections as (source side, source var, destination side, destination var)."""
    links = dict(default_connections(plant, ctl) if connections is None else connections)
    from cosim.fmu import require_variables

    out = []
    for src, dst in links.items():
        (s_side, s_var), (d_side, d_var) = _split(src), _split(dst)
        require_variables(plant if s_side == "plant" else ctl, [s_var], src)
        require_variables(plant if d_side == "plant" else ctl, [d_var], dst)
        if s_side == d_side:
            raise ScenarioError(f"connection {src} -> {dst} must join the plant and the "
                                "controller", "connections")
        out.append((s_side, s_var, d_side, d_var))
    # plant -> controller first: the controller's outputs are then read for the new inputs
    return sorted(out, key=lambda link: link[0] != "plant"), links


def write_container_fmu(plant_fmu: str | os.PathLike, controller_fmu: str | os.PathLike,
                        out_path: str | os.PathLike, connections: Mapping[str, str] | None = None,
                        *, start: Mapping[str, float] | None = None,
                        parameters: Mapping[str, float] | None = None,
                        external: Mapping[str, float] | None = None,
                        record: Sequence[str] | None = None, ts: float | None = None,
                        duration: float = 5.0, model_name: str = "ClosedLoop") -> os.PathLike:
    """One FMI 3.0 Co-Simulation FMU holding the plant FMU and the controller FMU, connected.

    Both FMUs must be FMI 3.0 (FMPy's container passes FMI 2.0 types to its FMI 3.0 runtime
    unconverted). The container exposes the recorded plant variables (``record``, default every
    plant output; those in ``start`` get that start value, e.g. the initial state), the controller
    outputs (named ``controller_<name>`` when a plant variable has the name), ``external``
    controller inputs as inputs and ``parameters`` as plant parameters. Fixed step ``ts`` (default
    the controller's), default stop time ``duration``. Written atomically; returns ``out_path``.
    """
    import pathlib
    import uuid

    from fmpy import read_model_description
    from fmpy.container_fmu.cli import create_container_fmu
    from fmpy.container_fmu.config import Component, Configuration, Connection
    from fmpy.model_description import (CoSimulation, DefaultExperiment, ModelDescription,
                                        ModelVariable, Unknown)

    from cosim.fmu import read_model, require_variables

    plant, ctl = read_model(plant_fmu), read_model(controller_fmu)
    for m in (plant, ctl):
        if m.fmi_version != 3 or "cs" not in m.interfaces:
            raise FMUError(f"{m.path.name}: the container needs FMI 3.0 Co-Simulation FMUs",
                           fmu=m.path.name)
    ordered, _ = _links(plant, ctl, connections)
    ts = ctl.default_step if ts is None else ts
    if ts is None or not ts > 0:
        raise ScenarioError(f"no valid step: ts = {ts!r}", "ts")
    start, parameters, external = dict(start or {}), dict(parameters or {}), dict(external or {})
    if record is None:
        record = [v.name for v in sorted(plant.variables.values(), key=lambda v: v.vr)
                  if v.causality == "output"]
    require_variables(plant, [*record, *start, *parameters], "record")
    require_variables(ctl, list(external), "external")
    out_path = pathlib.Path(out_path)
    with tempfile.TemporaryDirectory(prefix="cosim-container-") as tmp:
        tmp = pathlib.Path(tmp)
        comps = {}
        for side, model in (("plant", plant), ("controller", ctl)):
            # the container names the nested FMU's resources folder after the file's stem
            local = tmp / f"{side}.fmu"
            shutil.copyfile(model.path, local)
            md = read_model_description(str(local), validate=False)
            comps[side] = (Component(name=side, filename=local, modelDescription=md),
                           {v.name: v for v in md.modelVariables})
        conns = [Connection(comps[a][0], [comps[a][1][av]], comps[b][0], [comps[b][1][bv]])
                 for a, av, b, bv in ordered]
        md = ModelDescription(
            fmiVersion="3.0", modelName=model_name, generationTool="cosim",
            instantiationToken="{" + str(uuid.uuid4()) + "}",
            description=f"{plant.path.name} in closed loop with {ctl.path.name}",
            coSimulation=CoSimulation(modelIdentifier="container_fmu", fixedInternalStepSize=ts),
            defaultExperiment=DefaultExperiment(startTime="0", stopTime=repr(float(duration)),
                                                stepSize=repr(float(ts))))
        md.modelVariables.append(ModelVariable(name="time", type="Float64",
                                               causality="independent", variability="continuous"))
        mapping = {}

        def expose(side, name, causality, exposed, value=None):
            inner = comps[side][1][name]
            var = ModelVariable(name=exposed, type=inner.type, causality=causality,
                                variability=inner.variability or "continuous",
                                initial=("exact" if value is not None and causality == "output"
                                         else None), unit=inner.unit)
            var.start = None if value is None else repr(float(value))
            md.modelVariables.append(var)
            mapping[var] = [(comps[side][0], inner)]
            if causality == "output":
                md.outputs.append(Unknown(variable=var))
                if value is None:
                    md.initialUnknowns.append(Unknown(variable=var))

        for name, value in parameters.items():
            expose("plant", name, "parameter", name, value)
        for name in record:
            expose("plant", name, "output", name, start.get(name))
        for name, value in external.items():
            expose("controller", name, "input", name, value)
        for a, av, _, _ in ordered:
            if a == "controller":
                expose("controller", av, "output",
                       f"controller_{av}" if av in plant.variables else av)
        units = {u.name: u for comp, _ in comps.values()
                 for u in comp.modelDescription.unitDefinitions}
        used = {v.unit for v in md.modelVariables if v.unit}
        md.unitDefinitions = [units[name] for name in sorted(used) if name in units]
        config = Configuration(parallelDoStep=False, modelDescription=md,
                               components=[comps["plant"][0], comps["controller"][0]],
                               connections=conns, variableMappings=mapping)
        staged = tmp / "container.fmu"
        (tmp / "unzip").mkdir()
        create_container_fmu(config, tmp / "unzip", staged)
        # fmpy renames its archive onto the name it is given, which fails across file systems:
        # it is built in the temporary folder and copied next to out_path.
        with atomic_path(out_path) as partial:
            shutil.copyfile(staged, partial)
    return out_path
