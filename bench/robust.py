"""Robust HydraulicDrive controller (issue 18): trained through imitators of the plant's spread, judged
side by side with the nominal controller and the LQR on 10 000 variations of J, b, L and E.

    python bench/robust.py [--output DIR] [--variants 6] [--corners 4] [--epochs 180]
                           [--loss mean|quantile] [--quantile 0.9] [--local-radius R]
                           [--soft-band-relative 0.005] [--lqr-weight 5] [--radius-weight W]
                           [--overshoot-weight W]
                           [--spread 20]
                           [--variations 10000] [--workers 2] [--train-spread NAME=PERCENT]
                           [--name NAME] [--reuse]

Needs the trained run of ``cosim run scenarios/hydraulic_drive.toml`` (its imitator and controller
checkpoints and LQR, in ``<output>/hydraulic_drive``). Steps, each timed:
1. ``--variants`` FMU variants of +-``--spread`` % on J, b, L, E (a Latin hypercube) and
   ``--corners`` vertices of that box where the nominal controller loses most to the LQR, each
   recorded and the nominal imitator fine-tuned on it; the robust controller trained on from the nominal one
   through them and the nominal imitator (``cosim.training.robust.train_robust_controller``).
2. Both controllers exported (contract ONNX, float64) and run on the FMU: the nominal test case
   (target: robust settling <= 1.00 s at 2 %) and the test case with J + 30 % (outside the trained
   spread, no fine-tuning; target: overshoot <= 10 %).
3. The sweep (``cosim.sweep.run_sweep``, compiled loop, a local Dask cluster of ``--workers``):
   ``--variations`` variations, random initial states; target: the robust network settles faster
   than the LQR in >= 99 % at 2 % and at 5 %, none unsettled. Writes sweep.json, sweep.png,
   sweep_map.png and sweep.html into ``<run>/robust-bench/<--name>/sweep``.
The machine may be shared: timings are wall times under its load (printed).

Measured with the defaults (seed 0, 10 000 variations; the nominal controller in brackets), the
robust training through the compiled rollout kernel (training/rollout_kernel.py), load 2-3: faster
than the LQR in 99.24 % (89.02 %) at 2 % and 99.00 % (89.84 %) at 5 %, none unsettled; nominal test
case 1.00 s / 0.99 s (0.98 / 0.97 s); J + 30 % overshoot 70.7 % (141.1 %); the robust stage 372 s
(vertices 7, recording 44, imitators 80, controller 241 s: 180 epochs, best 178), both test cases
3.9 s, the sweep 65 s. The 10 % target is not reached. The same defaults through the torch path
(before the kernel took robust trainings; other sums' order, so other bits), load 6-9: 99.19 /
98.99 %, 1.00 s, 66.8 %, controller 1895 s. With 90 epochs (torch path): 98.30 / 97.58 %, 1.01 s,
76.4 %; with 30: 97.9 / 96.1 %, 1.02 s, 88.7 % (1000 variations).
(The 10 000 were run with --reuse on the controller of the 1000-variation run: same training.)
What did not help (30 epochs, 1000 variations): --radius-weight 10 (96.6 / 95.2 %: the loops at the origin then are faster than the LQR's on every member, yet the losses at
low J stay: they are near-ties of the large-signal approach), --lqr-weight 20 (98.1 / 96.6 %, but
1.14 s), --loss quantile (92.3 / 90.6 %, 1.12 s). J + 30 % trades against the rest: a static
state feedback cannot tell J from the state, so braking early enough for J = 1.3 is braking too
early for J = 1: --train-spread J=35 (with --radius-weight 10) gives 58 % overshoot at 1.04 s and
96.0 / 93.5 %, --train-spread J=35 --overshoot-weight 0.2 20.9 % at 1.12 s and 96.1 / 90.1 %.
(Those ran --overshoot-weight on the torch path; the rollout kernel now has the overshoot term,
about 9x fewer CPU seconds per batch: bench/kernel_overshoot.py.) bench/robust_j30.py maps how
close trainings aimed at only these two figures come, with the static network and with one that
also sees the last state and input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "hydraulic_drive.toml"
SPREAD = ("J", "b", "L", "E")


def _test_case(fmu, plant, onnx: dict, x0, duration, bands, parameters=None) -> dict:
    """label -> metrics of the controllers from the test case (on the changed plant with
    ``parameters``)."""
    from cosim.closed_loop import OnnxController, run_closed_loop

    plant = dataclasses.replace(plant, parameters={**plant.parameters, **(parameters or {})})
    out = {}
    for label, path in onnx.items():
        ctl = OnnxController(path) if isinstance(path, Path) else path
        res = run_closed_loop(fmu, plant, ctl, np.asarray([x0], dtype=float), duration)
        out[label] = res.metrics(bands)[0]
    return out


def _print_case(title: str, metrics: dict) -> None:
    print(f"\n{title}")
    for label, m in metrics.items():
        st = ", ".join(f"{b}: {v:.2f} s" for b, v in m["settling_time"].items())
        print(f"  {label:8} settling {st}; overshoot {100 * m['overshoot']:.1f} %")


def _arguments():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default=None, help="parent of the run folder")
    parser.add_argument("--variants", type=int, default=6)
    parser.add_argument("--epochs", type=int, default=180, help="robust epochs (0: the "
                                                               "scenario's rule)")
    parser.add_argument("--loss", choices=("mean", "quantile"), default="mean")
    parser.add_argument("--quantile", type=float, default=0.9)
    parser.add_argument("--corners", type=int, default=4, help="vertices of the spread added as "
                        "variants, those where the nominal controller loses most to the LQR")
    parser.add_argument("--local-radius", type=float, default=None, help="the robust training's "
                        "controller.local_radius (default: the scenario's)")
    parser.add_argument("--soft-band-relative", type=float, default=0.005, help="the robust "
                        "training's controller.soft_band_relative (a band relative to |phi0|)")
    parser.add_argument("--lqr-weight", type=float, default=5.0, help="the robust training's "
                        "controller.robust_lqr_weight (excess loss over the LQR's)")
    parser.add_argument("--radius-weight", type=float, default=0.0, help="the robust training's "
                        "controller.robust_radius_weight (excess spectral radius at the origin "
                        "over the LQR's, per variant)")
    parser.add_argument("--overshoot-weight", type=float, default=0.0, help="the robust "
                        "training's controller.overshoot_weight")
    parser.add_argument("--spread", type=float, default=20.0)
    parser.add_argument("--variations", type=int, default=10000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--train-spread", action="append", default=[], metavar="NAME=PERCENT",
                        help="train over a wider spread of this parameter than the sweep's "
                             "(e.g. J=35 to cover J + 30 %%); its variants then live in the "
                             "--name folder")
    parser.add_argument("--name", default="final", help="folder of this training's controller "
                        "and sweep under <run>/robust-bench (the variants are shared)")
    parser.add_argument("--reuse", action="store_true", help="take the robust controller already "
                        "trained into the --name folder (by the same options: the training is "
                        "deterministic) and go straight to the test cases and the sweep")
    return parser.parse_args()


def _train(s, args, fmu, run: Path, out: Path, gain):
    """Step 1: the variants' imitators and the robust controller, with their times."""
    from cosim.recording import BalanceWarning
    from cosim.training.robust import train_robust_controller

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BalanceWarning)
        robust = train_robust_controller(s, fmu, run / "imitator" / "imitator.pt",
                                         run / "controller" / "controller.pt", out,
                                         variants_dir=(out if args.train_spread else out.parent)
                                         / "variants", lqr_gain=gain)
    t_train = time.perf_counter() - t0
    r = robust.result
    if robust.vertices:
        print("\nvertices of the spread, nominal controller against the LQR (worst first):")
        for v in sorted(robust.vertices, key=lambda v: (-v["share_not_faster"], -v["median_ratio"])):
            print(f"  {', '.join(f'{k}={x:.4g}' for k, x in v['parameters'].items())}: not faster "
                  f"in {100 * v['share_not_faster']:.0f} %, median ratio {v['median_ratio']:.2f}")
    print("\nvariants:")
    for f in robust.imitators:
        print(f"  {', '.join(f'{k}={v:.4g}' for k, v in f['parameters'].items())}: imitator test "
              f"MSE {f['test_loss_before']:.3g} -> {f['test_loss_after']:.3g}")
    print(f"robust controller: {len(r.history) - 1} epochs, best {r.best_epoch}, held-out loss "
          f"{r.history[0]['holdout_loss']:.4g} -> {r.best_holdout_loss:.4g}")
    _print_radii(r.model, gain, run, out if args.train_spread else out.parent, len(robust.imitators))
    t = robust.times
    print(f"time: ranking vertices {t['rank']:.0f} s, recording {t['record']:.0f} s, imitators "
          f"{t['imitators']:.0f} s, controller {t['controller']:.0f} s, total {t_train:.0f} s")


def _print_radii(model, gain, run: Path, variants: Path, n: int) -> None:
    """The spectral radius of the loop linearized at the origin through each member's imitator
    (nominal, then the variants): the robust network's against the LQR's."""
    from cosim.training.imitator import load_imitator
    from cosim.training.rollout import linear_policy_radii

    members = [load_imitator(run / "imitator" / "imitator.pt")] + [
        load_imitator(variants / "variants" / f"variant-{i}" / "imitator.pt") for i in range(n)]
    lqr = [float(rho) for _, _, rho in linear_policy_radii(gain, members, 4, 1)]
    print("local spectral radius at the origin (nominal, variants): robust "
          + " ".join(f"{x:.3f}" for x in model.info["local_radius"]) + "; LQR "
          + " ".join(f"{x:.3f}" for x in lqr))


def _cases(s, fmu, run: Path, out: Path, gain) -> tuple[dict, dict, dict]:
    """Step 2: both controllers exported; the test case on the nominal plant and with J + 30 %."""
    from cosim.closed_loop import LinearController
    from cosim.export.network import export_controller
    from cosim.pipeline import CONTROLLER_ONNX
    from cosim.training.controller import initial_ranges, load_controller

    low, high = initial_ranges(s.plant, s.controller, s.validation)
    t0 = time.perf_counter()
    onnx = {}
    for label, pt in (("robust", out / "controller.pt"), ("nominal", run / "controller" / "controller.pt")):
        onnx[label] = Path(export_controller(load_controller(pt), out / f"{label}.onnx",
                                             input_ranges=[(low, high)], seed=s.seed,
                                             **CONTROLLER_ONNX))
    lqr = LinearController(gain, s.plant.input_min, s.plant.input_max)
    x0, dur, bands = s.validation.initial_state, s.validation.duration, s.validation.bands
    nominal_case = _test_case(fmu, s.plant, {**onnx, "lqr": lqr}, x0, dur, bands)
    heavy_case = _test_case(fmu, s.plant, {**onnx, "lqr": lqr}, x0, dur, bands, {"J": 1.3})
    _print_case("test case, nominal plant:", nominal_case)
    _print_case("test case, J + 30 % (1.3 kg m^2), no fine-tuning:", heavy_case)
    print(f"time: export and test cases {time.perf_counter() - t0:.1f} s")
    return onnx, nominal_case, heavy_case


def _sweep(s, args, onnx: dict, gain, judged: dict, out: Path):
    """Step 3: the sweep, robust and nominal side by side."""
    from cosim.cluster import make_executor
    from cosim.sweep import format_sweep, run_sweep

    t0 = time.perf_counter()
    with make_executor(workers=args.workers) as client:
        t_start = time.perf_counter() - t0
        res = run_sweep(s, {"robust": onnx["robust"], "nominal": onnx["nominal"]}, gain,
                        n_variations=args.variations, spread_percent=judged, client=client,
                        out_dir=out / "sweep")
    print(f"\nsweep: {args.variations} variations x 3 controllers, runs {res.wall_s:.1f} s, whole "
          f"{time.perf_counter() - t0:.1f} s (cluster start {t_start:.1f} s); load average "
          f"{os.getloadavg()[0]:.1f}")
    print(format_sweep(res.summary))
    print(f"written: {res.report_path} ({res.map_path.name}, {res.plot_path.name})")
    return res


def main() -> None:
    args = _arguments()
    import torch

    from cosim.plants import resolve_fmu
    from cosim.scenario import load_scenario

    torch.set_num_threads(1)
    s = load_scenario(SCENARIO)
    if args.output:
        s = dataclasses.replace(s, output=args.output)
    judged = {n: args.spread for n in SPREAD}
    trained = {**judged, **{k: float(v) for k, v in (a.split("=") for a in args.train_spread)}}
    s = dataclasses.replace(
        s, sweep=dataclasses.replace(s.sweep, spread_percent=trained, initial="random",
                                     chunk_size=500),
        controller=dataclasses.replace(s.controller, robust=True, robust_variants=args.variants,
                                       robust_loss=args.loss, robust_quantile=args.quantile,
                                       robust_epochs=args.epochs or 0,
                                       robust_corners=args.corners,
                                       soft_band_relative=args.soft_band_relative,
                                       robust_lqr_weight=args.lqr_weight,
                                       robust_radius_weight=args.radius_weight,
                                       overshoot_weight=args.overshoot_weight,
                                       local_radius=(s.controller.local_radius
                                                     if args.local_radius is None
                                                     else args.local_radius)))
    run = s.run_dir
    fmu = resolve_fmu(s.plant.fmu, s.plant.fmi_version)
    out = run / "robust-bench" / args.name
    gain = np.asarray(json.loads((run / "controller" / "lqr.json").read_text())["K"])
    print(f"run {run}; sweep +-{args.spread:g} % on {', '.join(SPREAD)}; trained over "
          f"{', '.join(f'{k} +-{v:g} %' for k, v in trained.items())}; {args.variants} variants, "
          f"loss {args.loss}{f' q={args.quantile:g}' if args.loss == 'quantile' else ''}; "
          f"load average {os.getloadavg()[0]:.1f}")
    times = [time.perf_counter()]
    if args.reuse and (out / "controller.pt").exists():
        print(f"\nrobust controller reused: {out / 'controller.pt'} (no training)")
    else:
        _train(s, args, fmu, run, out, gain)
    times.append(time.perf_counter())
    onnx, nominal_case, heavy_case = _cases(s, fmu, run, out, gain)
    times.append(time.perf_counter())
    res = _sweep(s, args, onnx, gain, judged, out)
    times.append(time.perf_counter())
    t_train, t_cases, t_sweep = np.diff(times)

    cmp, rob = res.summary["comparisons"], res.summary["robust"]
    print("\nacceptance:")
    for band in cmp["robust"]:
        share = cmp["robust"][band]["share_network_faster"]
        unsettled = rob[band]["share_unsettled"]
        print(f"  robust faster than LQR ({band}): {100 * share:.2f} % (target >= 99 %, nominal "
              f"{100 * cmp['nominal'][band]['share_network_faster']:.2f} %) "
              f"{'PASS' if share >= 0.99 else 'FAIL'}; unsettled {100 * unsettled:.2f} % "
              f"{'PASS' if unsettled == 0 else 'FAIL'}")
    st = nominal_case["robust"]["settling_time"]["2%"]
    print(f"  robust nominal test case settling (2 %): {st:.2f} s (target <= 1.00 s) "
          f"{'PASS' if st <= 1.0 else 'FAIL'}")
    ov = heavy_case["robust"]["overshoot"]
    print(f"  robust J + 30 % overshoot: {100 * ov:.1f} % (target <= 10 %) "
          f"{'PASS' if ov <= 0.10 else 'FAIL'}")
    print(f"  time (wall, under the machine's load): robust training {t_train:.0f} s; both test "
          f"cases {t_cases:.1f} s (with the export); the sweep (both bands, unsettled; "
          f"{args.variations} variations x 3 controllers) {t_sweep:.0f} s")


if __name__ == "__main__":
    main()
