"""The trained networks of a finished run, as the certificate benches read them.

``run_parser(doc)``: the command line every such bench starts from (the scenario, ``--run-dir``);
``load_trained_run(scenario, run_dir)``: the scenario, its plant with the FMU resolved, the
controller and imitator checkpoints of ``run_dir`` (a run folder of ``cosim run``) and their
closed loop as the certify stage builds it (the predicted states clamped at the limiters).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from types import SimpleNamespace

__all__ = ["run_parser", "load_trained_run"]

ROOT = Path(__file__).resolve().parents[1]


def run_parser(doc: str) -> argparse.ArgumentParser:
    """A parser described by ``doc``'s first line, with the scenario and ``--run-dir`` (a run
    folder of ``cosim run scenarios/hydraulic_drive.toml --output /tmp/hd_cert``)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("scenario", nargs="?",
                        default=str(ROOT / "scenarios" / "hydraulic_drive.toml"))
    parser.add_argument("--run-dir", default="/tmp/hd_cert/hydraulic_drive")
    return parser


def load_trained_run(scenario: str, run_dir: str, controller: str = "") -> SimpleNamespace:
    """``controller``: a checkpoint to use instead of ``<run_dir>/controller/controller.pt``.
    Returns a namespace with ``scenario, plant, fmu, controller, imitator, lower, upper, loop``."""
    from cosim.certificate import loop_from_models
    from cosim.plants import resolve_fmu
    from cosim.scenario import load_scenario
    from cosim.training.controller import load_controller
    from cosim.training.imitator import load_imitator
    from cosim.training.rollout import limiter_bounds

    s = load_scenario(scenario)
    run = Path(run_dir)
    fmu = resolve_fmu(s.plant.fmu, fmi_version=s.plant.fmi_version)
    trained = load_controller(controller or run / "controller" / "controller.pt")
    imitator = load_imitator(run / "imitator" / "imitator.pt")
    lower, upper = (b.numpy() for b in limiter_bounds(s.plant))
    loop = loop_from_models(trained, imitator, lower=lower, upper=upper, state_names=s.plant.states)
    return SimpleNamespace(scenario=s, plant=dataclasses.replace(s.plant, fmu=str(fmu)), fmu=fmu,
                           controller=trained, imitator=imitator, lower=lower, upper=upper,
                           loop=loop)
