"""Progress bars draw on a terminal and stay out of logs (stderr not a terminal)."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from cosim.progress import progress_bar, show_progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def no_override(monkeypatch):
    monkeypatch.delenv("COSIM_PROGRESS", raising=False)


def test_a_bar_is_shown_only_when_wanted_and_on_a_terminal():
    assert show_progress(True, Terminal())
    assert not show_progress(False, Terminal())
    assert not show_progress(True, io.StringIO())


def test_a_log_gets_nothing_a_terminal_gets_the_bar():
    log = io.StringIO()
    for _ in progress_bar(range(500), progress=True, file=log, desc="x"):
        pass
    assert log.getvalue() == ""
    term = Terminal()
    for _ in progress_bar(range(500), progress=True, file=term, desc="x", mininterval=0):
        pass
    assert "500/500" in term.getvalue()


def test_the_environment_forces_bars_on_or_off(monkeypatch):
    monkeypatch.setenv("COSIM_PROGRESS", "0")
    assert not show_progress(True, Terminal())
    monkeypatch.setenv("COSIM_PROGRESS", "1")
    assert show_progress(True, io.StringIO()) and not show_progress(False, io.StringIO())
    log = io.StringIO()
    for _ in progress_bar(range(10_000), progress=True, file=log, desc="x"):
        pass
    # forced into a log: drawn at the start and the end, not 10 000 times (one a minute at most)
    assert log.getvalue().count("\r") <= 3 and "10000/10000" in log.getvalue()


def test_a_training_run_with_stderr_in_a_file_writes_no_bar(tmp_path):
    """The real controller trainer, progress asked for, stderr redirected to a file."""
    code = (
        "import torch\n"
        "from cosim.scenario import ControllerConfig, Limiter, PlantConfig, ValidationConfig\n"
        "from cosim.training.controller import train_controller\n"
        "plant = PlantConfig(fmu='SaturationLink', inputs=('u',), states=('x',), outputs=('x',),\n"
        "    input_min=(-1.0,), input_max=(1.0,), ts=0.01,\n"
        "    limiters=(Limiter('sat', 'x', -1.0, 1.0, 'x_limited'),))\n"
        "cfg = ControllerConfig(hidden=(4,), horizon=0.1, initial_min=(-1.0,), initial_max=(1.0,),\n"
        "    n_train=8, n_holdout=4, batch_size=8, epochs=30, warm_start='none')\n"
        "step = lambda x, u: torch.clamp(0.9 * x + 0.2 * u, -1.0, 1.0)\n"
        "class Step(torch.nn.Module):\n"
        "    def forward(self, x, u): return step(x, u)\n"
        f"train_controller(Step(), plant, cfg, ValidationConfig(), out_dir={str(tmp_path)!r},\n"
        "    progress=True)\n")
    log = tmp_path / "stderr.log"
    with open(log, "w") as err:
        subprocess.run([sys.executable, "-c", code], check=True, stderr=err)
    assert "controller" not in log.read_text() and "\r" not in log.read_text()
    # the same run forced to show its bar: the bar is there, drawn a few times, not 30
    import os

    with open(log, "w") as err:
        subprocess.run([sys.executable, "-c", code], check=True, stderr=err,
                       env={**os.environ, "COSIM_PROGRESS": "1"})
    text = log.read_text()
    assert "controller" in text and text.count("\r") <= 3
