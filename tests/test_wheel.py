"""The built wheel on its own: it carries the plant sources and the runtime, installs only the
``cosim`` import name, and runs the whole chain from a folder that knows nothing of this checkout.

``COSIM_WHEEL`` names a wheel built beforehand (``.ci/run`` builds one with ``python -m build``);
without it the test builds one with ``pip wheel``. The wheel is installed with ``--no-deps
--target`` into a fresh folder that comes first on ``PYTHONPATH``, so the dependencies are those of
the test environment while every cosim module comes from the wheel (checked, not assumed).
"""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    given = os.environ.get("COSIM_WHEEL")
    if given:
        return Path(given)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(ROOT)], check=True, capture_output=True)
    return next(out.glob("cosim-*.whl"))


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                    str(target), str(wheel)], check=True, capture_output=True)
    return target


def _env(site: Path, cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("COSIM_FMUS_DIR", "PYTHONPATH")}
    env.update(PYTHONPATH=str(site), COSIM_CACHE=str(cache), MPLBACKEND="Agg")
    return env


def test_wheel_holds_every_plant_folder_the_runtime_and_only_the_cosim_name(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"cosim"}
    plant_dirs = sorted(p.name for p in (ROOT / "fmus").iterdir()
                        if p.is_dir() and (p / "model.c").is_file())
    for plant in plant_dirs:
        for file in ("model.c", "config.h", "FMI2.xml", "FMI3.xml", "readme.md", "reference.csv"):
            assert f"cosim/fmus/{plant}/{file}" in names, (plant, file)
    runtime = sorted(p.name for p in (ROOT / "fmus" / "runtime").iterdir() if p.is_file())
    assert all(f"cosim/fmus/runtime/{f}" in names for f in runtime)
    assert "cosim/export/templates/controller_model.c" in names


def test_installed_wheel_runs_the_chain_from_an_unrelated_folder(installed, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    scenario = work / "plant.toml"
    scenario.write_text((ROOT / "scenarios" / "saturation_link.toml").read_text())
    env = _env(installed, tmp_path / "cache")
    where = subprocess.run(
        [sys.executable, "-c", "import cosim.cli, cosim.training.imitator, cosim.export.network, "
         "cosim.plants, json; print(json.dumps([cosim.cli.__file__, "
         "cosim.training.imitator.__file__, cosim.export.network.__file__, "
         "str(cosim.plants.fmus_dir())]))"],
        cwd=work, env=env, capture_output=True, text=True, check=True)
    for path in json.loads(where.stdout):
        assert Path(path).resolve().is_relative_to(installed.resolve()), path
    run = subprocess.run([sys.executable, "-m", "cosim", "run", str(scenario), "--no-progress"],
                         cwd=work, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    run_dir = work / "runs" / "saturation_link"
    for rel in ("record/recording.npz", "export/controller.onnx", "export/NeuralController.fmu",
                "validate/validation.json", "report/report.html"):
        assert (run_dir / rel).is_file(), rel
