"""Compile C sources into an FMU's shared library and zip a standard source FMU.

Generic: used for our plants (``cosim.plants``) and for generated models such as the controller
FMU. The FMI 2.0 / 3.0 headers come from FMPy's ``c-code`` folder (not vendored). The FMU carries
the binary for this platform and its sources (with the file list in the model description for
FMI 2.0, in ``sources/buildDescription.xml`` for FMI 3.0), so any platform can rebuild it, for
example with ``fmpy.build.build_platform_binary``.

Builds are reproducible: the same sources and compiler give a byte-identical FMU wherever it is
built. The sources are copied flat into the build folder and compiled by relative name with
``-ffile-prefix-map`` (no build path reaches the binary), and every zip entry has a fixed
timestamp, fixed permissions and a fixed order. Stage caches key on the FMU's sha256, so a
rebuilt FMU cache keeps every stage of an unchanged scenario up to date.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from cosim.artifacts import atomic_path
from cosim.errors import BuildError

__all__ = [
    "build_fmu",
    "fmi_headers_dir",
    "platform_dir",
    "shared_library_suffix",
    "exported_symbols",
    "zip_entry",
    "write_zip_entry",
]

# The DOS epoch, the earliest time a zip entry can carry: a build never records when it ran.
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)

# Functions every FMU of the version must export; checked after linking so a prefixed build
# (FMI3_FUNCTION_PREFIX) never ships.
_REQUIRED_SYMBOLS = {
    2: ("fmi2Instantiate", "fmi2DoStep", "fmi2GetReal", "fmi2NewDiscreteStates", "fmi2FreeInstance"),
    3: ("fmi3InstantiateCoSimulation", "fmi3InstantiateModelExchange", "fmi3DoStep",
        "fmi3GetFloat64", "fmi3UpdateDiscreteStates", "fmi3FreeInstance"),
}


def fmi_headers_dir() -> Path:
    """The folder holding fmi2Functions.h and fmi3Functions.h (FMPy's ``c-code``)."""
    import fmpy

    path = Path(fmpy.__file__).parent / "c-code"
    if not (path / "fmi2Functions.h").is_file() or not (path / "fmi3Functions.h").is_file():
        raise BuildError(f"FMI headers not found in {path} (FMPy installation incomplete)")
    return path


def platform_dir(fmi_version: int) -> str:
    """The ``binaries/`` subfolder for this platform: ``linux64`` (FMI 2.0), ``x86_64-linux`` (3.0)."""
    machine = platform.machine().lower()
    arch = {"amd64": "x86_64", "x86_64": "x86_64", "arm64": "aarch64", "aarch64": "aarch64"}.get(machine)
    if arch is None:
        raise BuildError(f"unsupported machine {machine!r}")
    system = {"linux": "linux", "darwin": "darwin", "win32": "windows"}.get(sys.platform)
    if system is None:
        raise BuildError(f"unsupported platform {sys.platform!r}")
    if fmi_version == 3:
        return f"{arch}-{system}"
    if fmi_version == 2:
        if arch != "x86_64" and system != "darwin":
            raise BuildError(f"FMI 2.0 defines no binaries folder for {arch}-{system}")
        return {"linux": "linux64", "darwin": "darwin64", "windows": "win64"}[system]
    raise BuildError(f"unsupported FMI version {fmi_version}")


def shared_library_suffix() -> str:
    return {"darwin": ".dylib", "win32": ".dll"}.get(sys.platform, ".so")


def exported_symbols(library: Path) -> set[str] | None:
    """Dynamic symbols the library defines (``nm -D --defined-only``), None if nm is missing."""
    nm = shutil.which("nm")
    if nm is None or sys.platform != "linux":
        return None
    proc = subprocess.run([nm, "-D", "--defined-only", str(library)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"nm failed on {library}:\n{proc.stderr}")
    return {line.split()[-1] for line in proc.stdout.splitlines() if line.strip()}


def zip_entry(name: str, *, executable: bool = False) -> zipfile.ZipInfo:
    """A zip entry with fixed metadata: the DOS epoch as time, Unix regular file ``0o644``
    (``0o755`` when ``executable``), deflated. Entries made this way do not depend on when or
    where (umask, file times) the archive is written."""
    info = zipfile.ZipInfo(name, date_time=_ZIP_DATE_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.create_system = 3  # Unix, so that external_attr holds the permission bits
    info.external_attr = (0o100000 | (0o755 if executable else 0o644)) << 16
    return info


def write_zip_entry(zf: zipfile.ZipFile, name: str, data: bytes | str, *,
                    executable: bool = False) -> None:
    """Write ``data`` (str as UTF-8) as entry ``name`` of ``zf`` with ``zip_entry`` metadata."""
    zf.writestr(zip_entry(name, executable=executable),
                data.encode("utf-8") if isinstance(data, str) else data)


def _compile(model_identifier: str, sources: Sequence[Path], include_dirs: Sequence[Path],
             defines: Mapping[str, str], build_dir: Path, out_name: str, compiler: str,
             extra_flags: Sequence[str]) -> None:
    """Compile the flat copies in ``build_dir`` (cwd, relative names) to ``build_dir/out_name``.
    The prefix maps keep the build folder and FMPy's location out of debug info and __FILE__,
    should ``extra_flags`` ask for them."""
    cmd = [compiler, "-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-fvisibility=hidden"]
    cmd += [f"-ffile-prefix-map={build_dir}=.", f"-ffile-prefix-map={fmi_headers_dir()}=fmi"]
    cmd += ["-I."] + [f"-I{d}" for d in include_dirs]
    cmd += [f"-D{k}={v}" if v != "" else f"-D{k}" for k, v in defines.items()]
    cmd += list(extra_flags)
    cmd += [s.name for s in sources if s.suffix == ".c"]
    cmd += ["-o", out_name, "-lm"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=build_dir)
    except FileNotFoundError as exc:
        raise BuildError(f"C compiler {compiler!r} not found; install gcc or set CC") from exc
    if proc.returncode != 0:
        raise BuildError(
            f"compiling {model_identifier} failed (exit {proc.returncode}):\n{' '.join(cmd)}\n"
            f"{proc.stdout}{proc.stderr}"
        )


def _model_description_fmi2(text: str, source_names: Sequence[str]) -> str:
    """Add <SourceFiles> to both interface elements of an FMI 2.0 model description."""
    root = ET.fromstring(text)
    for tag in ("ModelExchange", "CoSimulation"):
        element = root.find(tag)
        if element is None or element.find("SourceFiles") is not None:
            continue
        files = ET.SubElement(element, "SourceFiles")
        for name in source_names:
            ET.SubElement(files, "File", name=name)
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _build_description_fmi3(model_identifier: str, source_names: Sequence[str],
                            defines: Mapping[str, str]) -> str:
    root = ET.Element("fmiBuildDescription", fmiVersion="3.0")
    config = ET.SubElement(root, "BuildConfiguration", modelIdentifier=model_identifier)
    files = ET.SubElement(config, "SourceFileSet", language="C99")
    for name in source_names:
        ET.SubElement(files, "SourceFile", name=name)
    for key, value in defines.items():
        attrs = {"name": key}
        if value != "":
            attrs["value"] = value
        ET.SubElement(files, "PreprocessorDefinition", **attrs)
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def build_fmu(
    model_identifier: str,
    model_description: str | os.PathLike,
    sources: Sequence[str | os.PathLike],
    out_path: str | os.PathLike,
    fmi_version: int,
    *,
    defines: Mapping[str, str] | None = None,
    resources: Sequence[str | os.PathLike] = (),
    compiler: str | None = None,
    extra_flags: Sequence[str] = (),
) -> Path:
    """Compile ``sources`` and write a source FMU to ``out_path``; returns ``out_path``.

    ``model_identifier``: the modelIdentifier of the model description (the library's name).
    ``model_description``: path of the FMI 2.0 or 3.0 modelDescription.xml to ship.
    ``sources``: C files and the headers they include, flat names (they all go to ``sources/``
    and are compiled with ``-I`` on their folders and FMPy's FMI headers); only ``.c`` files are
    compiled. ``defines``: preprocessor definitions (``{"NAME": "value"}``, ``""`` for a bare
    define), recorded in the FMU so a rebuild uses them. ``resources``: files for ``resources/``.
    ``compiler``: default ``$CC`` or ``gcc``. The FMI 3.0 library is built without function
    prefix and checked to export plain ``fmi3...`` symbols. Writes atomically. Raises
    ``BuildError`` with the compiler output on failure.
    """
    if fmi_version not in (2, 3):
        raise BuildError(f"unsupported FMI version {fmi_version}")
    source_paths = [Path(s) for s in sources]
    missing = [str(s) for s in source_paths if not s.is_file()]
    if missing:
        raise BuildError(f"source files not found: {', '.join(missing)}")
    names = [s.name for s in source_paths]
    if len(set(names)) != len(names):
        raise BuildError(f"source file names must be unique (they share sources/): {names}")
    md_path = Path(model_description)
    if not md_path.is_file():
        raise BuildError(f"model description not found: {md_path}")
    md_text = md_path.read_text(encoding="utf-8")
    all_defines = dict(defines or {})
    if fmi_version == 3:
        # Plain fmi3 names: an importer looks the functions up without any prefix.
        all_defines.setdefault("FMI3_OVERRIDE_FUNCTION_PREFIX", "")
    c_names = [s.name for s in source_paths if s.suffix == ".c"]
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cosim-build-") as tmp:
        build_dir = Path(tmp).resolve()
        # Flat copies, as the FMU's sources/ folder has them: the compiler sees relative names
        # only, so nothing of where the sources or the build folder lie enters the binary.
        for src in source_paths:
            shutil.copyfile(src, build_dir / src.name)
        library = build_dir / (model_identifier + shared_library_suffix())
        _compile(model_identifier, source_paths, [fmi_headers_dir()], all_defines, build_dir,
                 library.name, compiler or os.environ.get("CC", "gcc"), extra_flags)
        symbols = exported_symbols(library)
        if symbols is not None:
            absent = [s for s in _REQUIRED_SYMBOLS[fmi_version] if s not in symbols]
            if absent:
                raise BuildError(
                    f"{library.name} does not export {', '.join(absent)} (function prefix "
                    f"active?); exported: {', '.join(sorted(symbols)[:10])}"
                )
        if fmi_version == 2:
            md_text = _model_description_fmi2(md_text, c_names)
        with (atomic_path(out_path) as tmp_fmu,
              zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as zf):
            write_zip_entry(zf, "modelDescription.xml", md_text)
            write_zip_entry(zf, f"binaries/{platform_dir(fmi_version)}/{library.name}",
                            library.read_bytes(), executable=True)
            for src in source_paths:
                write_zip_entry(zf, f"sources/{src.name}", src.read_bytes())
            if fmi_version == 3:
                write_zip_entry(zf, "sources/buildDescription.xml",
                                _build_description_fmi3(model_identifier, c_names, all_defines))
            for res in resources:
                write_zip_entry(zf, f"resources/{Path(res).name}", Path(res).read_bytes())
    return out_path
