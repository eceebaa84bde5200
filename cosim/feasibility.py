"""Whether a scenario can run here, beyond what its values mean: the FMU's declared limits, a
binary for this platform, a writable run folder, the memory the plan needs, one initialization
of the FMU, the LQR design. ``check_scenario`` (``cosim/scenario.py``) calls
``check_feasibility`` once the variables are known to exist; each failure is a ``ScenarioError``
naming the key that decides it.
"""

from __future__ import annotations

import dataclasses

from typing import Any

from cosim.errors import ScenarioError
from cosim.scenario import Scenario, nearest_state

__all__ = ["MEMORY_BOUND", "estimate_plan", "check_feasibility", "check_scenario"]

# What one scenario may ask of memory (bytes): the largest array set of any stage, estimated
# by ``estimate_plan``; beyond it check refuses rather than let a stage exhaust the machine.
MEMORY_BOUND = 4 * 2**30


def estimate_plan(s: Scenario) -> dict[str, tuple[int, str]]:
    """Bytes each part of the run plan holds in memory at its peak, with the key that sizes it
    most: ``{"record": (bytes, key), "controller": ..., "validate": ..., "sweep": ...}``.

    Rough upper estimates (float64 everywhere, the copies the stages make counted): the dataset
    and its training pairs, the controller's BPTT graph of one batch (every layer's activations
    at every step of the horizon), the closed-loop trajectories of validation, the per-variation
    results of a sweep."""
    p, e, c, v, w = s.plant, s.excitation, s.controller, s.validation, s.sweep
    n_x, n_u, n_y, n_lim = len(p.states), len(p.inputs), len(p.outputs), len(p.limiters)
    categories = n_lim + 2 if n_lim > 1 else n_lim + 1
    per_group = len(e.signals) * len(e.frequencies) * len(e.offsets) * n_u
    runs = per_group * len(e.amplitudes) if e.amplitudes else e.runs_per_category * max(categories, 1)
    samples = int(e.duration / p.ts) + 1
    # run arrays (t, u, x, y, activity) plus the pairs (inputs, targets) and their tensors
    record = runs * samples * (1 + n_u + n_x + n_y + n_lim + 3 * (2 * n_x + n_u)) * 8
    steps = int(c.horizon / p.ts) + 1
    width = n_x + n_u + sum(c.hidden) + 4 * (n_x + n_u) + sum(s.imitator.hidden) + s.imitator.linear
    controller = (c.batch_size + c.n_holdout) * steps * width * 8 * 3
    validate = (1 + v.n_random) * 2 * (int(v.duration / p.ts) + 1) * (1 + n_x + n_u + n_y) * 8
    duration = w.duration or v.duration
    sweep = w.n_variations * 4096 + w.chunk_size * 2 * (int(duration / p.ts) + 1) * (n_x + n_u) * 8
    key_record = "excitation.amplitudes" if e.amplitudes else "excitation.runs_per_category"
    return {"record": (record, key_record), "controller": (controller, "controller.batch_size"),
            "validate": (validate, "validation.n_random"), "sweep": (sweep, "sweep.n_variations")}



def check_feasibility(scenario: Scenario, model: Any) -> None:
    """Every check of this module on ``scenario`` and its plant's ``ModelInfo``, cheapest first."""
    _check_declared_ranges(scenario, model)
    _check_binary(scenario, model)
    _check_output(scenario)
    _check_memory(scenario)
    _check_initialization(scenario, model)
    _check_linear_model(scenario, model)


def _check_declared_ranges(scenario: Scenario, model: Any) -> None:
    """Actuator limits and parameter overrides inside the FMU's declared min/max: the plant FMUs
    refuse an input beyond them, so a run would fail at its first step."""
    p = scenario.plant
    for j, name in enumerate(p.inputs):
        var = model.variables[name]
        if var.min is not None and p.input_min[j] < var.min:
            raise ScenarioError(f"{p.input_min[j]:g} is below the declared min {var.min:g} of the "
                                f"FMU input {name!r}", f"plant.input_min[{j}]")
        if var.max is not None and p.input_max[j] > var.max:
            raise ScenarioError(f"{p.input_max[j]:g} is above the declared max {var.max:g} of the "
                                f"FMU input {name!r}", f"plant.input_max[{j}]")
    overrides = {f"plant.parameters.{k}": (k, x) for k, x in p.parameters.items()}
    overrides.update({f"sweep.range_min.{k}": (k, x) for k, x in scenario.sweep.range_min.items()})
    overrides.update({f"sweep.range_max.{k}": (k, x) for k, x in scenario.sweep.range_max.items()})
    for key, (name, value) in overrides.items():
        var = model.variables.get(name)
        if var is None:
            continue
        if (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
            raise ScenarioError(f"{value:g} is outside the declared range [{var.min}, {var.max}] "
                                f"of the FMU parameter {name!r}", key)


def _platform_folder(fmi_version: int) -> tuple[str, str]:
    import sys

    from fmpy import platform, platform_tuple

    ext = ".dll" if sys.platform == "win32" else ".dylib" if sys.platform == "darwin" else ".so"
    return (platform_tuple if fmi_version == 3 else platform), ext


def _check_binary(scenario: Scenario, model: Any) -> None:
    """The FMU has a binary for this platform for every interface the scenario uses (a vendor FMU
    often ships Windows binaries only); otherwise one line here, not a worker's traceback."""
    import zipfile

    try:
        with zipfile.ZipFile(model.path) as zf:
            names = set(zf.namelist())
    except (OSError, zipfile.BadZipFile) as err:
        raise ScenarioError(f"{model.path.name} is not a readable FMU (zip): {err}", "plant.fmu") from None
    used = {scenario.plant.interface, scenario.excitation.interface or scenario.plant.interface}
    from cosim.identification import resolve_linear_model

    if resolve_linear_model(scenario.baseline.linear_model, model.interfaces) == "linearize":
        used.add("me")
    folder, ext = _platform_folder(model.fmi_version)
    for interface in sorted(used):
        if interface not in model.interfaces:
            key = "baseline.linear_model" if interface == "me" and interface not in (
                scenario.plant.interface, scenario.excitation.interface) else "plant.interface"
            raise ScenarioError(f"the FMU has no {interface!r} interface (it has "
                                f"{', '.join(model.interfaces)})"
                                + ("; linearizing needs Model Exchange: give linear_model = "
                                   "'given' with a and b" if key.startswith("baseline") else ""), key)
        identifier = model.model_identifier_cs if interface == "cs" else model.model_identifier_me
        binary = f"binaries/{folder}/{identifier}{ext}"
        if binary not in names:
            present = sorted({n.split("/")[1] for n in names
                              if n.startswith("binaries/") and n.count("/") >= 2 and n.split("/")[1]})
            sources = any(n.startswith("sources/") and n.endswith(".c") for n in names)
            raise ScenarioError(
                f"{model.path.name} has no binary for this platform ({binary}); it has "
                + (f"binaries for {', '.join(present)}" if present else "no binaries")
                + ("; it ships C sources but does not list them (FMI 2.0 <SourceFiles> in the "
                   "model description, FMI 3.0 sources/buildDescription.xml), so cosim cannot "
                   "build the binary" if sources else ""),
                "plant.fmu")


def _check_output(scenario: Scenario) -> None:
    """The run folder can be made and written: not under a file, not on a read-only place."""
    import os
    import tempfile

    run_dir = scenario.run_dir
    if run_dir.exists() and not run_dir.is_dir():
        raise ScenarioError(f"the run folder {run_dir} is a file, not a folder", "output")
    existing = run_dir
    while not existing.exists() and existing != existing.parent:
        if existing.is_symlink():
            raise ScenarioError(f"cannot make the run folder {run_dir}: {existing} is a link to "
                                f"{os.readlink(existing)}, which does not exist", "output")
        existing = existing.parent
    if not existing.is_dir():
        raise ScenarioError(f"cannot make the run folder {run_dir}: {existing} is a file",
                            "output")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        raise ScenarioError(f"cannot write into {existing} (for the run folder {run_dir}): "
                            f"{err.strerror or err}", "output") from None


def _check_memory(scenario: Scenario) -> None:
    for part, (size, key) in estimate_plan(scenario).items():
        if size > MEMORY_BOUND:
            raise ScenarioError(f"the {part} stage would hold about {size / 2**30:.1f} GiB in "
                                f"memory, above the bound of {MEMORY_BOUND / 2**30:.0f} GiB "
                                "(cosim.feasibility.MEMORY_BOUND): make the run smaller", key)


def _check_linear_model(scenario: Scenario, model: Any) -> None:
    """Design the LQR baseline now (it takes milliseconds): a linear model that cannot be
    stabilized, or Bryson weights without maxima, fail here and not after training. An identified
    model needs the recording, which does not exist yet: its fit is checked when it is made."""
    from cosim.baseline import design_baseline
    from cosim.identification import resolve_linear_model

    if resolve_linear_model(scenario.baseline.linear_model, model.interfaces) == "identify":
        return
    design_baseline(scenario.plant, scenario.baseline, scenario.validation, fmu_path=model.path)


def _check_initialization(scenario: Scenario, model: Any) -> None:
    """Initialize the FMU once with the scenario's parameters and test case (milliseconds): a
    parameter or initial state the model itself refuses fails here, with the FMU's message."""
    from cosim.errors import FMUError
    from cosim.fmu import CoSimSession, plant_parameters

    p = scenario.plant
    if "cs" not in model.interfaces:
        return
    start = dict(zip(p.states, scenario.validation.initial_state))

    def reason(err: FMUError) -> str:
        log = [line for line in err.log.splitlines() if line.strip()]
        return log[-1] if log else str(err).splitlines()[0]

    try:
        session = CoSimSession(model.path, p.inputs, p.outputs, p.ts,
                               parameters=plant_parameters(p, model))
    except FMUError as err:
        # before any value is set: the binary, its GUID or a variable type is what fails
        raise ScenarioError(f"the FMU cannot be opened here: {reason(err)}", "plant.fmu") from None
    with session:
        try:
            session.reset(start=start)
        except FMUError as err:
            key = "plant.parameters" if p.parameters or p.step_size else "validation.initial_state"
            raise ScenarioError(f"the FMU refuses to initialize with these values: {reason(err)}",
                                key) from None


def check_scenario(scenario: Scenario) -> Any:
    """Check every variable name of ``scenario`` against its plant FMU; return the ``ModelInfo``.

    Resolves ``plant.fmu`` (one of our plants by name, built on first use, or a file) and reads its
    model description. Raises ``ScenarioError`` naming the key path (and the nearest valid name)
    for a plant that does not exist, an interface or FMI version the FMU does not have, a variable
    that is not in the FMU, or one of the wrong causality (inputs must be inputs, parameter
    overrides parameters), a state that can be set neither before initialization nor through
    ``plant.initial_parameters``, and ``baseline.linear_model = "linearize"`` without Model
    Exchange; then whether the scenario can run here at all
    (``cosim.feasibility.check_feasibility``: declared limits, platform binary, run folder,
    memory, initialization, LQR).
    """
    # Imported here: parsing a scenario needs no FMU; only this check reads the model description.
    from cosim.errors import FMUError
    from cosim.fmu import read_model, require_settable_states, require_variables
    from cosim.identification import resolve_linear_model
    from cosim.plants import resolve_fmu

    p = scenario.plant
    try:
        try:
            model = read_model(resolve_fmu(p.fmu, fmi_version=p.fmi_version))
        except FMUError as err:
            raise ScenarioError(str(err).splitlines()[0], "plant.fmu") from None
        if model.fmi_version != p.fmi_version:
            raise ScenarioError(f"the FMU is FMI {model.fmi_version}.0; set fmi_version = "
                                f"{model.fmi_version}", "plant.fmi_version")
        for key, interface in (("plant.interface", p.interface),
                               ("excitation.interface", scenario.excitation.interface)):
            if interface and interface not in model.interfaces:
                raise ScenarioError(f"the FMU has no {interface!r} interface (it has "
                                    f"{', '.join(model.interfaces)})", key)
        if not p.states:
            # output feedback: the start states, limiters and LQR are the FMU's own states
            p = dataclasses.replace(p, states=tuple(model.states))
            scenario = dataclasses.replace(scenario, plant=p)
        groups = [("plant.inputs", p.inputs, "input"), ("plant.states", p.states, ""),
                  ("plant.outputs", p.outputs, "")]
        for key, names, causality in groups:
            variables = require_variables(model, names, key)
            _check_causality(variables, causality, [f"{key}[{i}]" for i in range(len(names))])
        refs = [(f"plant.limiters[{i}].variable", lim.variable) for i, lim in enumerate(p.limiters)]
        refs += [(f"plant.initial_parameters.{n}", n) for n in p.initial_parameters]
        for key, name in refs:
            if name not in p.states:
                raise ScenarioError(f"'{name}' is not among plant.states ({', '.join(p.states)}); "
                                    f"nearest: {', '.join(nearest_state(name, p.states))}", key)
        require_settable_states(model, p.states, p.initial_parameters)
        resolve_linear_model(scenario.baseline.linear_model, model.interfaces)
        singles = [(f"plant.limiters[{i}].activity", lim.activity, "")
                   for i, lim in enumerate(p.limiters) if lim.activity]
        singles += [(f"plant.parameters.{k}", k, "parameter") for k in p.parameters]
        singles += [(f"sweep.{table}.{k}", k, "parameter")
                    for table in ("spread_percent", "range_min", "range_max")
                    for k in getattr(scenario.sweep, table)]
        for key, name, causality in singles:
            try:
                variables = require_variables(model, [name], key)
            except ScenarioError as err:
                raise ScenarioError(err.reason, key=key) from None
            _check_causality(variables, causality, [key])
            if key.endswith(".activity") and variables[0].causality not in ("output", "local"):
                raise ScenarioError(f"variable {name!r} has causality {variables[0].causality!r}: "
                                    "a limiter's activity must be an output the FMU computes",
                                    key)
        check_feasibility(scenario, model)
    except ScenarioError as err:
        if scenario.path and err.path is None:
            raise ScenarioError(err.reason, key=err.key, path=scenario.path) from None
        raise
    return model


def _check_causality(variables: list, causality: str, keys: list[str]) -> None:
    if not causality:
        return
    for var, key in zip(variables, keys):
        if var.causality != causality:
            raise ScenarioError(f"variable {var.name!r} has causality {var.causality!r}, "
                                f"expected {causality!r}", key)
