"""cosim: neural-network controllers for FMU plants with limiters.

The public API, one import away::

    import cosim
    scenario = cosim.load_scenario("scenarios/hydraulic_drive.toml")
    result = cosim.run_pipeline(scenario)
    with cosim.CoSimSession(fmu, ["u"], ["phi"], 0.01) as session: ...

``import cosim`` stays light: the names below are resolved on first use (module ``__getattr__``),
so that importing the package loads neither numpy nor fmpy nor onnxruntime, and torch never (the
networks live in ``cosim.training`` and ``cosim.export``). The errors are imported eagerly: they
are the standard library's.
"""

from __future__ import annotations

import importlib

from cosim.errors import (
    BuildError,
    CosimError,
    DatasetError,
    ExportError,
    ExportMismatchError,
    FMUError,
    ScenarioError,
    TrainingError,
)

__version__ = "0.1.0"

# public name -> the module that defines it
_LAZY = {
    **dict.fromkeys(("Scenario", "load_scenario", "parse_scenario"), "cosim.scenario"),
    "check_scenario": "cosim.feasibility",
    **dict.fromkeys(("STAGE_NAMES", "run_pipeline", "read_run"), "cosim.pipeline"),
    **dict.fromkeys(("run_stages", "read_manifest"), "cosim.stages"),
    **dict.fromkeys(("ModelInfo", "read_model", "plant_parameters", "CoSimSession", "simulate_me"),
                    "cosim.fmu"),
    **dict.fromkeys(("build_plant", "resolve_fmu", "list_plants", "describe_fmu"), "cosim.plants"),
    **dict.fromkeys(("record_excitation", "load_recording", "make_pairs"), "cosim.recording"),
    **dict.fromkeys(("design_lqr", "design_baseline", "linearize_fmu"), "cosim.baseline"),
    **dict.fromkeys(("run_closed_loop", "validate_closed_loop", "OnnxController",
                     "LinearController"), "cosim.closed_loop"),
    "compute_metrics": "cosim.metrics",
    **dict.fromkeys(("cosimulate", "write_container_fmu"), "cosim.cosimulation"),
    **dict.fromkeys(("NetworkContract", "read_network_metadata", "controller_fmu_variables"),
                    "cosim.contract"),
    "write_report": "cosim.report",
    "run_sweep": "cosim.sweep",
}

__all__ = [
    "__version__",
    "CosimError",
    "ScenarioError",
    "FMUError",
    "BuildError",
    "DatasetError",
    "TrainingError",
    "ExportError",
    "ExportMismatchError",
    *_LAZY,
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cosim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
