"""Our plant FMUs: sources under ``fmus/<Name>/`` plus the shared runtime ``fmus/runtime/``.

A plant is built on first use into a cache keyed by the hash of its sources (env ``COSIM_CACHE``,
default ``~/.cache/cosim``), so the same sources never compile twice and an edit rebuilds.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from cosim.errors import BuildError, FMUError, ScenarioError

__all__ = [
    "PLANT_NAMES",
    "fmus_dir",
    "cache_dir",
    "plant_sources",
    "build_plant",
    "resolve_fmu",
    "list_plants",
    "describe_fmu",
]

PLANT_NAMES: tuple[str, ...] = ("SaturationLink", "HardStopLink", "HydraulicDrive")

_RUNTIME_COMMON = ("model.h", "instance.c", "solver.c")


def fmus_dir() -> Path:
    """The folder of plant sources: env ``COSIM_FMUS_DIR`` or the installed ``cosim.fmus`` data."""
    env = os.environ.get("COSIM_FMUS_DIR")
    if env:
        return Path(env)
    import cosim.fmus

    return Path(cosim.fmus.__file__).resolve().parent


def cache_dir() -> Path:
    """Where built FMUs are cached: env ``COSIM_CACHE`` or ``~/.cache/cosim``."""
    env = os.environ.get("COSIM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cosim"


def _check_name(name: str) -> None:
    if name not in PLANT_NAMES:
        import difflib

        near = difflib.get_close_matches(name, PLANT_NAMES, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ScenarioError(f"unknown plant {name!r}{hint}; plants: {', '.join(PLANT_NAMES)}",
                            key="plant.fmu")


def _check_version(fmi_version: int) -> None:
    if fmi_version not in (2, 3):
        raise ScenarioError(f"fmi_version must be 2 or 3, got {fmi_version!r}", key="plant.fmi_version")


def plant_sources(name: str, fmi_version: int = 2) -> tuple[Path, list[Path]]:
    """(model description, C sources and headers) of plant ``name`` for ``fmi_version``."""
    _check_name(name)
    _check_version(fmi_version)
    root = fmus_dir()
    runtime = root / "runtime"
    folder = root / name
    sources = [runtime / f for f in _RUNTIME_COMMON] + [runtime / f"fmi{fmi_version}.c"]
    sources += [folder / "config.h", folder / "model.c"]
    missing = [str(p) for p in sources if not p.is_file()]
    md = folder / f"FMI{fmi_version}.xml"
    if not md.is_file():
        missing.append(str(md))
    if missing:
        raise BuildError(f"plant {name}: missing files {', '.join(missing)} (fmus dir {root})")
    return md, sources


def _source_hash(md: Path, sources: list[Path], fmi_version: int) -> str:
    import cosim.packaging

    h = hashlib.sha256(f"fmi{fmi_version}".encode())
    # the build route (flags, archive layout) is part of what is cached
    for path in [md, *sources, Path(cosim.packaging.__file__)]:
        h.update(path.name.encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def build_plant(name: str, fmi_version: int = 2, out_dir: str | os.PathLike | None = None) -> Path:
    """Build ``<name>-fmi<version>.fmu`` (CS + ME, source FMU); returns its path.

    With ``out_dir`` the FMU is written there (always rebuilt, for ``cosim fmus build``); without,
    it lands in the cache under the source hash and is reused while the sources are unchanged.
    """
    from cosim.packaging import build_fmu

    md, sources = plant_sources(name, fmi_version)
    filename = f"{name}-fmi{fmi_version}.fmu"
    if out_dir is not None:
        return build_fmu(name, md, sources, Path(out_dir) / filename, fmi_version)
    target = cache_dir() / _source_hash(md, sources, fmi_version) / filename
    if target.is_file():
        return target
    return build_fmu(name, md, sources, target, fmi_version)


def resolve_fmu(fmu: str | os.PathLike, fmi_version: int = 2, *, build: bool = True) -> Path:
    """An FMU file for ``fmu``: one of our plant names (built on first use) or a path to an FMU;
    with ``build``, an FMU without a binary for this platform but with sources is completed from
    them (``cosim.source_fmu``, cached)."""
    if isinstance(fmu, str) and fmu in PLANT_NAMES:
        return build_plant(fmu, fmi_version)
    path = Path(fmu)
    if path.is_file():
        if build:
            from cosim.source_fmu import resolve_source_fmu

            return resolve_source_fmu(path, cache_dir())
        return path
    if isinstance(fmu, str) and os.sep not in fmu and not fmu.endswith(".fmu"):
        _check_name(fmu)
    raise ScenarioError(f"FMU file not found: {path}", key="plant.fmu")


def list_plants() -> list[dict[str, str]]:
    """One entry per plant: ``name``, ``description`` (from its FMI 2.0 model description), ``folder``."""
    import xml.etree.ElementTree as ET

    entries = []
    for name in PLANT_NAMES:
        folder = fmus_dir() / name
        description = ""
        md = folder / "FMI2.xml"
        if md.is_file():
            description = ET.parse(md).getroot().get("description", "")
        entries.append({"name": name, "description": description, "folder": str(folder)})
    return entries


_INTERFACE_NAMES = {"cs": "Co-Simulation", "me": "Model Exchange", "se": "Scheduled Execution"}
# Capability flags of an interface element worth a user's eye (FMPy attribute names).
_CAPABILITIES = ("canHandleVariableCommunicationStepSize", "canGetAndSetFMUstate",
                 "canSerializeFMUstate", "providesDirectionalDerivative",
                 "providesAdjointDerivatives", "hasEventMode", "canReturnEarlyAfterIntermediateUpdate",
                 "needsCompletedIntegratorStep", "completedIntegratorStepNotNeeded")


def describe_fmu(path: str | os.PathLike) -> str:
    """Human-readable summary of an FMU: version, every interface (Co-Simulation, Model Exchange,
    FMI 3.0 Scheduled Execution) with its model identifier and capabilities, variables with types,
    array dimensions, units and starts."""
    from cosim.fmu import read_model

    model = read_model(path)
    if not model.variables:
        raise FMUError(f"{path}: no variables in the model description")
    lines = [f"{Path(path).name}: {model.name}, FMI {model.fmi_version}",
             f"sha256 {model.sha256}"]
    elements = {"cs": model.raw.coSimulation, "me": model.raw.modelExchange,
                "se": getattr(model.raw, "scheduledExecution", None)}
    lines.append("interfaces:" if model.interfaces else "interfaces: none")
    for kind in model.interfaces:
        flags = [f for f in _CAPABILITIES if getattr(elements[kind], f, False) is True]
        lines.append(f"  {_INTERFACE_NAMES[kind]} ({kind}): modelIdentifier "
                     f"{model.model_identifiers[kind]}"
                     + (f"; {', '.join(flags)}" if flags else ""))
    lines.append(f"{model.n_states} continuous states, {model.n_event_indicators} event indicators")
    if model.description:
        lines.append(model.description)
    width = max(len(n) for n in model.variables)
    causalities = ("input", "output", "parameter", "structuralParameter", "calculatedParameter")
    for causality in causalities:
        group = [v for v in model.variables.values() if v.causality == causality]
        if not group:
            continue
        lines.append(f"{causality}s:")
        for v in group:
            kind = v.type + (f"[{', '.join(v.dimensions)}]" if v.dimensions else "")
            if v.dimensions and any(not d.isdigit() for d in v.dimensions):
                kind += f" shape {v.shape}"
            unit = f" [{v.unit}]" if v.unit else ""
            start = f" start={v.start:g}" if v.start is not None else ""
            if v.initial == "exact" and v.nominal is not None and causality == "output":
                start += f" nominal={v.nominal:g} (state, initial exact)"
            lines.append(f"  {v.name:<{width}} {kind}{unit}{start}  {v.description}".rstrip())
    return "\n".join(lines)
