"""build_fmu: archive layout, plain FMI 3.0 symbols, compiler errors, and that the source FMU
rebuilds by FMPy's standard CMake route into an FMU that behaves the same."""

import shutil
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import BuildError
from cosim.fmu import CoSimSession
from cosim.packaging import build_fmu, exported_symbols, fmi_headers_dir, platform_dir
from cosim.plants import plant_sources


def _build(tmp_path, version, **kwargs):
    md, sources = plant_sources("SaturationLink", version)
    return build_fmu("SaturationLink", md, sources, tmp_path / f"S{version}.fmu", version, **kwargs)


def test_headers_come_from_fmpy():
    import fmpy

    assert fmi_headers_dir() == Path(fmpy.__file__).parent / "c-code"
    assert (fmi_headers_dir() / "fmi3Functions.h").is_file()


@pytest.mark.parametrize("version, binaries", [(2, "linux64"), (3, "x86_64-linux")])
def test_archive_layout(tmp_path, version, binaries):
    fmu = _build(tmp_path, version)
    assert platform_dir(version) == binaries
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
        md = ET.fromstring(z.read("modelDescription.xml"))
        build = ET.fromstring(z.read("sources/buildDescription.xml")) if version == 3 else None
    assert f"binaries/{binaries}/SaturationLink.so" in names
    c_files = {"instance.c", "solver.c", f"fmi{version}.c", "model.c"}
    assert {f"sources/{n}" for n in c_files | {"model.h", "config.h"}} <= names
    if version == 2:
        for tag in ("ModelExchange", "CoSimulation"):
            listed = {f.get("name") for f in md.find(tag).find("SourceFiles")}
            assert listed == c_files
    else:
        listed = {f.get("name") for f in build.iter("SourceFile")}
        assert listed == c_files
        defines = {d.get("name") for d in build.iter("PreprocessorDefinition")}
        assert "FMI3_OVERRIDE_FUNCTION_PREFIX" in defines


def test_fmi3_exports_plain_symbols(tmp_path):
    fmu = _build(tmp_path, 3)
    with zipfile.ZipFile(fmu) as z:
        z.extract("binaries/x86_64-linux/SaturationLink.so", tmp_path)
    symbols = exported_symbols(tmp_path / "binaries/x86_64-linux/SaturationLink.so")
    assert symbols is not None
    fmi = {s for s in symbols if "fmi3" in s}
    assert {"fmi3InstantiateCoSimulation", "fmi3DoStep", "fmi3GetFloat64"} <= fmi
    assert all(s.startswith("fmi3") for s in fmi)      # no SaturationLink_fmi3... prefix


def test_prefixed_build_is_refused(tmp_path):
    with pytest.raises(BuildError, match="does not export fmi3InstantiateCoSimulation"):
        _build(tmp_path, 3, defines={"FMI3_ACTUAL_FUNCTION_PREFIX": "SaturationLink_"})
    assert not (tmp_path / "S3.fmu").exists()


def test_compiler_error_carries_output(tmp_path):
    md, sources = plant_sources("SaturationLink", 2)
    bad = tmp_path / "model.c"
    bad.write_text(sources[-1].read_text().replace("return STATUS_OK;", "return STATUS_OK", 1))
    sources = [s if s.name != "model.c" else bad for s in sources]
    with pytest.raises(BuildError) as info:
        build_fmu("SaturationLink", md, sources, tmp_path / "bad.fmu", 2)
    assert "model.c" in str(info.value) and "error" in str(info.value)
    assert not (tmp_path / "bad.fmu").exists()
    with pytest.raises(BuildError, match="not found"):
        build_fmu("SaturationLink", md, [tmp_path / "missing.c"], tmp_path / "x.fmu", 2)
    with pytest.raises(BuildError, match="unsupported FMI version"):
        build_fmu("SaturationLink", md, sources, tmp_path / "x.fmu", 4)


@pytest.mark.parametrize("version", [2, 3])
def test_source_fmu_rebuilds_with_fmpy_cmake(tmp_path, version):
    """The sources inside rebuild with FMPy's CMake route (no cosim) into the same behaviour."""
    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed")
    from fmpy.build import build_platform_binary

    fmu = _build(tmp_path, version)
    unzip = tmp_path / "unzip"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(unzip)
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(unzip, build_dir=tmp_path / "build")
    library = unzip / "binaries" / platform_dir(version) / "SaturationLink.so"
    symbols = exported_symbols(library)
    assert f"fmi{version}DoStep" in symbols
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as z:
        for path in unzip.rglob("*"):
            if path.is_file():
                z.write(path, path.relative_to(unzip).as_posix())
    U = np.sin(np.arange(100) * 0.1)[:, None]
    results = []
    for path in (fmu, rebuilt):
        with CoSimSession(path, ["u"], ["x", "x_limited"], 0.01) as s:
            results.append(s.simulate(U))
    # compiled with other flags (-O2 vs CMake Release -O3): the same arithmetic up to rounding
    np.testing.assert_allclose(results[0], results[1], rtol=0, atol=1e-12)


# ---- reproducible builds ---------------------------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3])
def test_the_same_sources_give_a_byte_identical_fmu_wherever_built(tmp_path, version):
    """Two builds of the HydraulicDrive from source copies in differently named folders, into
    differently named folders, at different times: the same sha256, and no folder of either
    build inside the binary (nor the umask's or the clock's mark in the zip)."""
    import os
    import time

    from cosim.artifacts import hash_file

    md, sources = plant_sources("HydraulicDrive", version)
    builds = []
    for i, where in enumerate(("first-place", "elsewhere-entirely")):
        src = tmp_path / where / "src"
        src.mkdir(parents=True)
        copies = [Path(shutil.copy(s, src / s.name)) for s in sources]
        os.utime(copies[0], (1e9 + i * 1e6, 1e9 + i * 1e6))  # source file times must not count
        builds.append(build_fmu("HydraulicDrive", md, copies,
                                tmp_path / where / "out" / "HydraulicDrive.fmu", version))
        time.sleep(1.1)  # past the zip format's 2-second clock resolution between the builds
    assert hash_file(builds[0]) == hash_file(builds[1])
    with zipfile.ZipFile(builds[0]) as z:
        infos = z.infolist()
        binary = z.read(f"binaries/{platform_dir(version)}/HydraulicDrive.so")
    assert [i.filename for i in infos][:2] == [
        "modelDescription.xml", f"binaries/{platform_dir(version)}/HydraulicDrive.so"]
    assert {i.date_time for i in infos} == {(1980, 1, 1, 0, 0, 0)}
    assert {i.external_attr >> 16 for i in infos} == {0o100644, 0o100755}
    for folder in (tmp_path, sources[0].parent, fmi_headers_dir()):
        assert str(folder).encode() not in binary
    assert b"cosim-build-" not in binary and b"/tmp" not in binary
