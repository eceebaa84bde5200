"""cosim.source_fmu: an FMU that ships sources but no binary for this platform is completed from
its sources (FMI 2.0 <SourceFiles>, FMI 3.0 sources/buildDescription.xml), reproducibly, cached
by the source FMU's hash, said on the console; when it cannot be built, one line says why.

The source FMUs are our plants with their binaries stripped: the FMU built from the sources must
step exactly as the original (the same C at the same optimization level; only flags that change
no arithmetic differ). A third-party check (the Modelica Reference-FMUs packed as source FMUs) is
bench/source_fmu.py."""

from __future__ import annotations

import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main
from cosim.errors import FMUError

ROOT = Path(__file__).resolve().parents[1]


def _source_only(tmp_path: Path, version: int, name: str = "Vendor.fmu", edit=None) -> Path:
    """Our SaturationLink FMU without its binaries; ``edit(entry, data) -> data`` rewrites
    entries."""
    from cosim.plants import build_plant

    out = tmp_path / name
    with zipfile.ZipFile(build_plant("SaturationLink", version)) as zin, \
            zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            if info.filename.startswith("binaries/"):
                continue
            data = zin.read(info)
            zout.writestr(info.filename, edit(info.filename, data) if edit else data)
    return out


def _scenario(tmp_path: Path, fmu: Path, version: int = 2) -> Path:
    text = (ROOT / "scenarios" / "saturation_link.toml").read_text()
    assert 'fmu = "SaturationLink"' in text and "fmi_version" not in text
    text = text.replace('fmu = "SaturationLink"', f'fmu = "{fmu.name}"\nfmi_version = {version}', 1)
    text = re.sub(r'(?m)^output = ".*"', f'output = "{tmp_path / "runs"}"', text, count=1)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("version", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_a_source_fmu_is_built_steps_like_the_original_and_is_cached(tmp_path, version):
    from cosim.fmu import CoSimSession
    from cosim.plants import build_plant
    from cosim.source_fmu import build_from_sources, plan_source_build

    fmu = _source_only(tmp_path, version)
    plan = plan_source_build(fmu)
    assert plan is not None and plan.compiler
    [(binary, (interfaces, _))] = plan.libraries.items()
    assert binary.endswith("/SaturationLink.so") and set(interfaces) == {"cs", "me"}
    digests = []
    for cache in ("a", "b"):
        with pytest.warns(UserWarning, match="Vendor.fmu has no binary .* built it from its sources"):
            built = build_from_sources(plan, tmp_path / cache)
        digests.append(built.read_bytes())
    # the same FMU and compiler in two caches (two build folders): the same bytes
    assert digests[0] == digests[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # cached: no second build, no second message
        assert build_from_sources(plan, tmp_path / "b") == built
    assert plan_source_build(built) is None
    U = np.sin(np.linspace(0.0, 6.0, 200))[:, None] * 8.0  # enters and leaves the saturation
    with CoSimSession(built, ["u"], ["x", "x_limited"], 0.01) as s, \
            CoSimSession(build_plant("SaturationLink", version), ["u"], ["x", "x_limited"], 0.01) as r:
        # same C, same -O2: equal to rounding (the flags that differ touch no arithmetic)
        np.testing.assert_allclose(s.simulate(U), r.simulate(U), rtol=0, atol=1e-12)


def test_check_says_it_built_the_fmu_and_run_uses_it(tmp_path, capfd):
    fmu = _source_only(tmp_path, 3)
    scenario = _scenario(tmp_path, fmu, 3)
    assert main(["check", str(scenario)]) == 0
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    assert "ok" in out and "its binary built from its sources" in out, out
    assert "cosim: warning: Vendor.fmu has no binary for x86_64-linux: built it from its sources" \
        in err, err
    # a second check finds it cached: ok, no second build message
    assert main(["check", str(scenario)]) == 0
    out, err = capfd.readouterr()
    assert "built from its sources" in out and "warning" not in err, err


def _break_model_c(entry: str, data: bytes) -> bytes:
    return data + b"\nthis is not C;\n" if entry == "sources/model.c" else data


def _cpp(entry: str, data: bytes) -> bytes:
    return data.replace(b'language="C99"', b'language="C++17"') if entry.endswith(
        "buildDescription.xml") else data


def _missing_file(entry: str, data: bytes) -> bytes:
    return data.replace(b'name="model.c"', b'name="nowhere.c"') if entry in (
        "modelDescription.xml", "sources/buildDescription.xml") else data


BROKEN = [
    (2, _break_model_c, ["Vendor.fmu", "no binary for this platform", "from its sources failed", "error"]),
    (3, _break_model_c, ["Vendor.fmu", "no binary for this platform", "from its sources failed", "error"]),
    (3, _cpp, ["Vendor.fmu", "C++17", "C sources only"]),
    (2, _missing_file, ["Vendor.fmu", "sources/nowhere.c"]),
    (3, _missing_file, ["Vendor.fmu", "sources/nowhere.c"]),
]


@pytest.mark.parametrize("version, edit, names", BROKEN,
                         ids=["fmi2 compile error", "fmi3 compile error", "C++", "fmi2 missing file",
                              "fmi3 missing file"])
def test_a_source_fmu_that_cannot_be_built_is_one_line_naming_the_fmu(tmp_path, capfd, version,
                                                                       edit, names):
    scenario = _scenario(tmp_path, _source_only(tmp_path, version, edit=edit), version)
    # run refuses what check refuses (one case is enough: both go through check_scenario)
    for command in ("check", "run") if edit is _break_model_c and version == 2 else ("check",):
        code = main([command, str(scenario)] + (["--no-progress"] if command == "run" else []))
        out, err = capfd.readouterr()
        assert "Traceback" not in out + err
        lines = [line for line in err.splitlines() if not line.startswith("[cosim] ")]
        assert code == 2 and len(lines) == 1, err
        assert lines[0].startswith(f"cosim: error: {scenario}: [plant.fmu] "), err
        for name in names:
            assert name in lines[0], (name, err)
    assert not (tmp_path / "runs").exists()


def test_without_a_compiler_check_says_it_cannot_build(tmp_path, capfd, monkeypatch):
    import cosim.source_fmu

    monkeypatch.setattr(cosim.source_fmu, "_compiler", lambda: None)
    scenario = _scenario(tmp_path, _source_only(tmp_path, 2))
    code = main(["check", str(scenario)])
    out, err = capfd.readouterr()
    assert code == 2 and "Traceback" not in out + err
    assert "[plant.fmu] Vendor.fmu: it has no binary for this platform (linux64), only sources, " \
        "and no C compiler" in err, err


def test_an_fmu_with_a_binary_is_left_alone(tmp_path):
    from cosim.plants import build_plant, resolve_fmu
    from cosim.source_fmu import plan_source_build

    ours = build_plant("HardStopLink", 2)
    assert plan_source_build(ours) is None
    copy = tmp_path / "Copy.fmu"
    copy.write_bytes(ours.read_bytes())
    assert resolve_fmu(copy) == copy
    with pytest.raises(FMUError, match="not a readable FMU|cannot read the model description"):
        (tmp_path / "Bad.fmu").write_bytes(b"no zip")
        plan_source_build(tmp_path / "Bad.fmu")
