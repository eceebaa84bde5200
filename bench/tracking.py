"""Tracking on the HydraulicDrive FMU: the network against the tracking LQR, per step of the
example profile and over random step sequences, with the issue's acceptance figures.

    python bench/tracking.py [scenarios/hydraulic_drive_tracking.toml] [--output DIR]
                             [--regulation]

Runs the scenario's chain into DIR (default ``runs``; stages that are up to date are skipped) and
prints, from its validation (onnxruntime on the real FMU, the LQR u = clip(-K (x - x_r) + u_r) in
the same process): each step of the profile (2 % / 5 % settling, rise, overshoot, steady-state
error, IAE, limiter time) for both and the ratios, the sine's tracking error, the random-sequence
figures and the training time. Targets: per step settling 2 % network/LQR <= 0.75, overshoot
<= 5 % and steady-state error <= 0.2 % of the step; over the sequences a median ratio < 0.75 and
no step unsettled. ``--regulation`` also runs scenarios/hydraulic_drive.toml and prints its test
case and random-state figures (they must not get worse than README's 0.99 s and 0.65). Wall times
are of a shared 2-core machine: noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _f(v, digits=3):
    if v is None:
        return "never"
    return "never" if isinstance(v, float) and math.isinf(v) else f"{v:.{digits}g}"


def _run(path: str, output: str):
    from cosim.pipeline import run_pipeline
    from cosim.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario(path), output=output)
    t0 = time.perf_counter()
    result = run_pipeline(scenario, progress=False,
                          notify=lambda m: print(f"  [{time.perf_counter() - t0:7.1f} s] {m}",
                                                 file=sys.stderr, flush=True))
    return scenario, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?",
                        default=str(ROOT / "scenarios" / "hydraulic_drive_tracking.toml"))
    parser.add_argument("--output", default="runs", help="run folder root (default runs)")
    parser.add_argument("--regulation", action="store_true",
                        help="also run scenarios/hydraulic_drive.toml and print its figures")
    args = parser.parse_args()

    scenario, result = _run(args.scenario, args.output)
    run_dir = scenario.run_dir
    val = json.loads((run_dir / "validate" / "validation.json").read_text())
    ctl = result.summary("controller")
    ok = True
    print(f"scenario {scenario.name}: training {ctl['train_time_s']:.1f} s "
          f"(best epoch {ctl['best_epoch']}, held-out loss {ctl['best_holdout_loss']:.4g}, "
          f"warm-start error {ctl['warm_start_error']:.3g})")
    eq = ctl.get("equilibria", {})
    if eq:
        print("steady input u_r: linear model " + ", ".join(f"{u[0]:.3g}" for u in eq["u_linear"])
              + " V; imitator fixed point " + ", ".join(f"{u[0]:.3g}" for u in eq["u"])
              + f" V at r = {eq['reference']}")
    print("\nexample profile, per step (settling s, overshoot and steady-state error % of step)")
    head = (f"{'t':>5} {'step':>5} | {'net 2%':>7} {'LQR 2%':>7} {'ratio':>6} | {'net 5%':>7} "
            f"{'LQR 5%':>7} | {'rise':>6} {'LQR rise':>8} | {'overs.':>6} {'LQR ov.':>7} | "
            f"{'ss err':>8} | {'IAE':>6} {'LQR IAE':>7} | limiter s (net)")
    print(head)
    for n, q in zip(val["profile"]["network"], val["profile"]["lqr"]):
        s2n, s2l = n["settling_time"]["2%"], q["settling_time"]["2%"]
        ratio = s2n / s2l if s2n is not None and s2l else math.inf
        good = (ratio <= 0.75 and n["overshoot"] <= 0.05 and n["steady_state_error"] <= 0.002)
        ok &= good
        lim = ", ".join(f"{k} {v:.2f}" for k, v in n["limiter_time"].items())
        print(f"{n['t_step']:>5.1f} {n['size']:>+5.1f} | {_f(s2n):>7} {_f(s2l):>7} {_f(ratio):>6} | "
              f"{_f(n['settling_time']['5%']):>7} {_f(q['settling_time']['5%']):>7} | "
              f"{_f(n['rise_time']):>6} {_f(q['rise_time']):>8} | {100 * n['overshoot']:>6.2f} "
              f"{100 * q['overshoot']:>7.1f} | {100 * n['steady_state_error']:>8.4f} | "
              f"{n['iae']:>6.3f} {q['iae']:>7.3f} | {lim}  {'ok' if good else 'MISSED'}")
    sine = [val["profile"].get(f"sine_{k}") for k in ("network", "lqr")]
    if all(sine):
        print(f"sine segment: RMS error network {sine[0]['rms_error']:.4g}, LQR "
              f"{sine[1]['rms_error']:.4g}; max |error| {sine[0]['max_error']:.4g} / "
              f"{sine[1]['max_error']:.4g} rad")
    seq = val.get("sequences", {})
    if seq.get("summary"):
        s = seq["summary"]
        print(f"\n{seq['n']} random step sequences ({s['n_steps']} steps, seed {seq['seed']}):")
        for b in ("2%", "5%"):
            print(f"  {b}: median settling network {s[b]['median_network']:.3f} s, LQR "
                  f"{s[b]['median_lqr']:.3f} s, median ratio {s[b]['median_ratio']:.3f}, worst "
                  f"{s[b]['worst_ratio']:.3f}, unsettled network {s[b]['unsettled_network']}, "
                  f"LQR {s[b]['unsettled_lqr']}")
        print(f"  largest overshoot network {100 * s['max_overshoot_network']:.2f} %, LQR "
              f"{100 * s['max_overshoot_lqr']:.1f} %; largest steady-state error network "
              f"{100 * s['max_steady_state_error_network']:.4f} % of the step")
        good = s["2%"]["median_ratio"] < 0.75 and s["2%"]["unsettled_network"] == 0
        ok &= good
        print(f"  target median ratio < 0.75, none unsettled: {'ok' if good else 'MISSED'}")
    if args.regulation:
        reg, reg_result = _run(str(ROOT / "scenarios" / "hydraulic_drive.toml"), args.output)
        summary = reg_result.summary("validate")
        net, lqr = summary["comparison"]["network"], summary["comparison"]["LQR"]
        print(f"\nregulation ({reg.name}), test case: network settling 2 % "
              f"{_f(net['settling_time']['2%'])} s, 5 % {_f(net['settling_time']['5%'])} s, "
              f"overshoot {100 * net['overshoot']:.1f} %; LQR {_f(lqr['settling_time']['2%'])} s")
        rnd = json.loads((reg.run_dir / "validate" / "validation.json").read_text())
        rs = rnd["random"]["summary"]["2%"]
        print(f"  {rnd['random']['summary']['n']} random states: median ratio "
              f"{rs['median_ratio']:.3f}, unsettled network {rs['unsettled_network']} "
              "(README: 0.99 s, median 0.65, none unsettled)")
    print(f"\nall tracking targets met: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
