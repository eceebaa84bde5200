"""Adaptation of the HydraulicDrive controller to a heavier load: J +30 % (1.0 -> 1.3 kg m^2).

    python bench/adaptation.py [--output DIR] [--set J=1.3] [--imitator-epochs N]
                               [--controller-epochs N] [--n-random 50]

Needs the trained run of ``cosim run scenarios/hydraulic_drive.toml`` (its imitator and
controller checkpoints and LQR). Records the changed plant, fine-tunes the imitator and then the
controller from their checkpoints (by default a fifth and a third of the scenario's epochs) and
prints, on the changed FMU, the settling times and overshoot from the test case and over the
random initial states: the controller before and after fine-tuning, the scenario's LQR and the
LQR redesigned for the changed plant. Also prints the wall time of each step.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
import warnings
from pathlib import Path

import torch

from cosim.recording import BalanceWarning
from cosim.scenario import load_scenario
from cosim.training.adaptation import adapt_plant, format_adaptation

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hydraulic_drive.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default=None, help="parent of the run folder (default: the "
                                                        "scenario's 'output')")
    parser.add_argument("--set", dest="overrides", action="append", default=None,
                        metavar="NAME=VALUE", help="changed parameter (default J=1.3)")
    parser.add_argument("--imitator-epochs", type=int, default=None)
    parser.add_argument("--controller-epochs", type=int, default=None)
    parser.add_argument("--n-random", type=int, default=None,
                        help="random initial states (default: validation.n_random)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    scenario = load_scenario(SCENARIO)
    if args.output:
        scenario = dataclasses.replace(scenario, output=args.output)
    overrides = {}
    for item in args.overrides or ["J=1.3"]:
        name, _, value = item.partition("=")
        overrides[name] = float(value)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BalanceWarning)
        result = adapt_plant(scenario, overrides, imitator_epochs=args.imitator_epochs,
                             controller_epochs=args.controller_epochs, n_random=args.n_random,
                             progress=False)
    r = result.report
    print(format_adaptation(r))
    print(f"recording: {r['recording']['runs']} runs; imitator fine-tuning {r['imitator']['epochs']} "
          f"epochs in {r['imitator']['time_s']:.0f} s; controller {r['controller']['epochs']} epochs "
          f"(best {r['controller']['best_epoch']}) in {r['controller']['time_s']:.0f} s; "
          f"total {time.perf_counter() - t0:.0f} s (load average {os.getloadavg()[0]:.1f})")
    q = r["quality"]
    for band in q["before"]["test_case"]["settling_time"]:
        before = q["before"]["test_case"]["settling_time"][band]
        after = q["after"]["test_case"]["settling_time"][band]
        change = (after - before) / before if before and math.isfinite(before) else math.nan
        print(f"test case, settling {band}: before {before:.3g} s, after {after:.3g} s "
              f"({100 * change:+.1f} %)")
        if "random" in q["before"]:
            rb, ra = q["before"]["random"][band], q["after"]["random"][band]
            print(f"  random states, median {band}: before {rb['median']:.3g} s, after "
                  f"{ra['median']:.3g} s;"
                  f" unsettled {100 * rb['share_unsettled']:.0f} % -> {100 * ra['share_unsettled']:.0f} %")
    print(f"written: {result.json_path}")


if __name__ == "__main__":
    main()
