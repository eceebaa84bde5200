"""FMUs that ship sources but no binary for this platform (a source FMU, or a vendor FMU built for
another system): the missing shared library is compiled from the FMU's own sources with the
system's C compiler, and the completed FMU is cached by the sha256 of the FMU it came from.

What to compile comes from the FMU: ``<SourceFiles>`` in the model description (FMI 2.0) or
``sources/buildDescription.xml`` (FMI 3.0: source file sets with their language, preprocessor
definitions and include folders), as FMPy reads them. The sources are compiled by relative name
in a private folder with ``-ffile-prefix-map`` and zipped with fixed entry metadata
(``cosim.packaging``), so the built FMU is byte-identical wherever and whenever it is built.
Only C is compiled (C++ source file sets are refused with a one-line error).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from cosim.errors import FMUError

__all__ = ["SourceBuild", "plan_source_build", "build_from_sources", "resolve_source_fmu"]

# FMI 3.0 buildDescription languages -> the GNU dialect of that standard (the GNU dialects also
# declare POSIX functions, which FMU sources commonly use).
_STANDARDS = {"C89": "gnu89", "C90": "gnu90", "C99": "gnu99", "C11": "gnu11", "C17": "gnu17",
              "C18": "gnu17", "C23": "gnu2x"}
# FMI 3.0's switch for an importer that builds a shared library from sources: plain fmi3 names,
# whatever FMI3_FUNCTION_PREFIX the sources define for static linking (fmi3Functions.h).
_NO_PREFIX = "FMI3_OVERRIDE_FUNCTION_PREFIX"
# Functions each interface's library must export, checked after linking (a function prefix
# left active would make an FMU that no importer can load).
_REQUIRED = {(2, "cs"): "fmi2Instantiate", (2, "me"): "fmi2Instantiate",
             (3, "cs"): "fmi3InstantiateCoSimulation", (3, "me"): "fmi3InstantiateModelExchange",
             (3, "se"): "fmi3InstantiateScheduledExecution"}


@dataclass(frozen=True)
class SourceFileSet:
    """One set of C files compiled alike: names relative to ``sources/``."""

    files: tuple[str, ...]
    language: str | None = None
    defines: tuple[tuple[str, str | None], ...] = ()
    include_dirs: tuple[str, ...] = ()


@dataclass(frozen=True)
class SourceBuild:
    """What building an FMU's missing binaries takes: the libraries to make
    (``binaries/<platform>/<identifier>.so`` -> the interfaces it serves and its source sets) and
    the compiler that will make them (None: none found)."""

    fmu: Path
    fmi_version: int
    platform: str
    libraries: dict[str, tuple[tuple[str, ...], tuple[SourceFileSet, ...]]] = field(
        default_factory=dict)
    compiler: str | None = None


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def plan_source_build(path: str | os.PathLike) -> SourceBuild | None:
    """None when the FMU at ``path`` has a binary for this platform for every interface it
    declares, or nothing to build one from; else what ``build_from_sources`` will compile.
    FMUError (one line, naming the FMU) when the sources it lists are not in the archive or are
    not C."""
    from cosim.fmu import read_model
    from cosim.packaging import platform_dir, shared_library_suffix

    model = read_model(path)
    folder = platform_dir(model.fmi_version)
    try:
        with zipfile.ZipFile(model.path) as zf:
            names = set(zf.namelist())
    except (OSError, zipfile.BadZipFile) as err:
        raise FMUError(f"not a readable FMU (zip): {err}", fmu=model.path.name) from None
    configs = {c.modelIdentifier: c for c in (model.raw.buildConfigurations or [])}
    libraries: dict[str, tuple[tuple[str, ...], tuple[SourceFileSet, ...]]] = {}
    for interface, identifier in model.model_identifiers.items():
        binary = f"binaries/{folder}/{identifier}{shared_library_suffix()}"
        listed = [f"sources/{f}" for s in configs[identifier].sourceFileSets
                  for f in s.sourceFiles] if identifier in configs else []
        # a model description that names sources the archive does not ship at all (a binary
        # FMU that kept its <SourceFiles>) has nothing to build from
        if binary in names or not any(f in names for f in listed):
            continue
        if binary in libraries:
            libraries[binary] = ((*libraries[binary][0], interface), libraries[binary][1])
            continue
        sets = tuple(_source_set(model.path.name, folder, s, names)
                     for s in configs[identifier].sourceFileSets)
        libraries[binary] = ((interface,), sets)
    if not libraries:
        return None
    return SourceBuild(fmu=model.path, fmi_version=model.fmi_version, platform=folder,
                       libraries=libraries, compiler=_compiler())


def _source_set(fmu: str, folder: str, source_set, names: set[str]) -> SourceFileSet:
    language = source_set.language
    if language and language not in _STANDARDS:
        raise FMUError(f"it has no binary for this platform ({folder}) and its sources are "
                       f"{language}; cosim builds C sources only ({', '.join(_STANDARDS)})",
                       fmu=fmu)
    files = tuple(source_set.sourceFiles)
    missing = [f for f in files if f"sources/{f}" not in names]
    if not files or missing:
        raise FMUError(f"it has no binary for this platform ({folder}) and its build "
                       "description lists sources the FMU does not contain: "
                       + (", ".join(f"sources/{f}" for f in missing) or "no files"), fmu=fmu)
    defines = tuple((d.name, d.value) for d in source_set.preprocessorDefinitions)
    return SourceFileSet(files=files, language=language, defines=defines,
                         include_dirs=tuple(source_set.includeDirectories))


def _cache_path(plan: SourceBuild, cache: Path) -> Path:
    """Keyed by the source FMU's bytes, the compiler and this module (a changed build rule
    builds anew)."""
    from cosim.artifacts import hash_file

    h = hashlib.sha256()
    for part in (hash_file(plan.fmu), plan.compiler or "", hash_file(__file__)):
        h.update(part.encode() + b"\0")
    return Path(cache) / "source-built" / h.hexdigest()[:16] / plan.fmu.name


def build_from_sources(plan: SourceBuild, cache: str | os.PathLike) -> Path:
    """The FMU of ``plan`` with its missing binaries compiled in, under the folder ``cache``: the
    cached copy if there is one, else built now (a warning says so on the console). FMUError, one
    line naming the FMU and the compiler's first error, when there is no compiler or compiling
    fails."""
    target = _cache_path(plan, Path(cache))
    if target.is_file():
        return target
    name = plan.fmu.name
    if plan.compiler is None:
        raise FMUError(f"it has no binary for this platform ({plan.platform}), only sources, "
                       "and no C compiler was found to build one (install gcc or set CC)", fmu=name)
    from cosim.artifacts import atomic_path
    from cosim.packaging import zip_entry

    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cosim-source-build-") as tmp:
        build = Path(tmp).resolve()
        with zipfile.ZipFile(plan.fmu) as zf:
            entries = [(info, zf.read(info)) for info in zf.infolist() if not info.is_dir()]
            zf.extractall(build / "fmu")
        built = {binary: _compile_library(plan, binary, build) for binary in plan.libraries}
        with atomic_path(target) as tmp_fmu, zipfile.ZipFile(tmp_fmu, "w") as out:
            for info, data in entries:
                out.writestr(zip_entry(info.filename, executable=info.filename.startswith(
                    "binaries/")), data)
            for binary, library in built.items():
                out.writestr(zip_entry(binary, executable=True), library.read_bytes())
    warnings.warn(f"{name} has no binary for {plan.platform}: built it from its sources with "
                  f"{Path(plan.compiler).name} ({', '.join(plan.libraries)}; cached as {target})",
                  UserWarning, stacklevel=2)
    return target


def _compile_library(plan: SourceBuild, binary: str, build: Path) -> Path:
    """Compile the source sets of ``binary`` to objects and link them; the library's path."""
    from cosim.packaging import exported_symbols, fmi_headers_dir

    interfaces, sets = plan.libraries[binary]
    sources = build / "fmu" / "sources"
    objects = build / "objects"
    objects.mkdir(exist_ok=True)
    compiled: list[str] = []
    maps = [f"-ffile-prefix-map={build}=.", f"-ffile-prefix-map={fmi_headers_dir()}=fmi"]
    for k, source_set in enumerate(sets):
        std = [f"-std={_STANDARDS[source_set.language]}"] if source_set.language else []
        includes = ["-I."] + [f"-I{d}" for d in source_set.include_dirs] + [f"-I{fmi_headers_dir()}"]
        defines = [f"-D{n}={v}" if v is not None else f"-D{n}" for n, v in source_set.defines]
        if plan.fmi_version == 3 and not any(n == _NO_PREFIX for n, _ in source_set.defines):
            defines.append(f"-D{_NO_PREFIX}")
        for j, file in enumerate(source_set.files):
            obj = objects / f"{k}-{j}.o"
            _run(plan, [plan.compiler, "-c", "-fPIC", "-O2", *std, *maps, *includes, *defines,
                        file, "-o", str(obj)], sources)
            compiled.append(str(obj.relative_to(build)))
    library = build / Path(binary).name
    _run(plan, [plan.compiler, "-shared", *maps, *compiled, "-o", library.name, "-lm"], build)
    symbols = exported_symbols(library)
    absent = [] if symbols is None else \
        sorted({_REQUIRED[(plan.fmi_version, i)] for i in interfaces} - symbols)
    if absent:
        raise FMUError(f"the library built from its sources does not export {', '.join(absent)} "
                       "(a function prefix defined?)", fmu=plan.fmu.name)
    return library


def _run(plan: SourceBuild, cmd: list[str], cwd: Path) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if proc.returncode == 0:
        return
    lines = [line.strip() for line in (proc.stderr + proc.stdout).splitlines() if line.strip()]
    first = next((line for line in lines if "error" in line.lower()), lines[0] if lines else "")
    raise FMUError(f"it has no binary for this platform ({plan.platform}); building one "
                   "from its sources failed "
                   f"({Path(plan.compiler).name} exit {proc.returncode}): {first}",
                   fmu=plan.fmu.name)


def resolve_source_fmu(path: str | os.PathLike, cache: str | os.PathLike) -> Path:
    """``path`` itself, or, when it lacks a binary for this platform that its sources can give,
    the completed FMU built from them (cached under ``cache``)."""
    plan = plan_source_build(path)
    return Path(path) if plan is None else build_from_sources(plan, cache)
