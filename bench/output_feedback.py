"""Acceptance of issue 13: output feedback on the HydraulicDrive with phi measured only.

    python bench/output_feedback.py [scenarios/hydraulic_drive_output.toml] [--out DIR]
                                    [--n-random 200] [--orders 1,2,3,4] [--epochs N] [--seed N]
                                    [--controller-epochs N] [--search-criterion C]
                                    [--free-run-whole-iterations N]

    [--lqr-runs 64] [--dither 2] [--controller-order N] [--controller-batch N]
    [--controller-horizon S] [--controller-learning-rate R] [--controller-grad-clip G]
    [--start reconstruction|warm_start] [--reconstruction filter|window]
    [--state-controller runs/hydraulic_drive/controller/controller.pt]

The chain on the real HydraulicDrive FMU, through the library functions (not the pipeline):
excitation recording (phi, u and the limiter activity outputs only) plus ``--lqr-runs``
dithered closed-loop runs of the LQR with its deadbeat window (``record_output_runs``: the
FMU's states set at the start only), the search of the order n
(the smallest n whose delay-mode imitator meets imitator.search_target on the free run of the
held-out runs), the LQR of the linearized FMU with a Kalman observer on the same window (and the
deadbeat window observer, both printed), the controller trained by BPTT through the delay-mode
imitator from windows of FMU runs (in the window's state coordinates, from a warm start fitted
on the windows of the LQR's own FMU runs; ``--controller-order`` overrides the search's order
for the controller and the baselines, the check still reports the search's), its ONNX export
(history input), and the onnxruntime closed
loop against the FMU from the paper's test case [0, 0, 50, 1] and from ``--n-random`` random
start states (uniform in controller.initial_min/max, a stream the training does not use).

``controller.start = "reconstruction"`` (the scenario's): the training starts from a
full-state controller trained from the recording alone, its states reconstructed from the
windows (``train_reconstructed_start``), composed with the window's reconstruction.
``--state-controller``: the training starts from a full-state controller (of
scenarios/hydraulic_drive.toml) on the window's reconstructed state x = M w instead of the LQR
warm start, then fine-tunes it through the delay imitator: a controller that needed the full
state once (in simulation), not one found from phi alone.

Start of every run: the FMU's states set to the start state, then n - 1 samples of u = 0 that
fill the first window (the pre-roll), then the controller; settling times count from t = 0.

Checks printed: network 2 % settling <= 1.15 s and <= 0.75 x the observer-LQR's; none of the
random states unsettled; the order found. Files of an earlier run in ``--out`` (recording,
imitators) are reused when their inputs are the same (the trainers' own resume rules).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _line(label: str, m: dict) -> str:
    st = m["settling_time"]
    return (f"  {label:22s} 2 %: {st['2%']:6.3f} s   5 %: {st['5%']:6.3f} s   overshoot "
            f"{100 * m['overshoot']:6.1f} %")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" /
                                                           "hydraulic_drive_output.toml"))
    parser.add_argument("--out", default=str(ROOT / "runs" / "bench-output-feedback"))
    parser.add_argument("--n-random", type=int, default=200)
    parser.add_argument("--orders", default="")
    parser.add_argument("--epochs", type=int, default=0, help="imitator epochs (0: the scenario's)")
    parser.add_argument("--search-criterion", choices=("free_run", "linear_free_run"),
                        default=None, help="imitator.search_criterion (default: the scenario's)")
    parser.add_argument("--free-run-whole-iterations", type=int, default=None,
                        help="imitator.free_run_whole_iterations (default: the scenario's)")
    parser.add_argument("--controller-epochs", type=int, default=0,
                        help="controller epochs (0: the scenario's)")
    parser.add_argument("--controller-batch", type=int, default=0,
                        help="controller batch size (0: the scenario's)")
    parser.add_argument("--controller-order", type=int, default=0,
                        help="the window order of the controller and the baselines (0: the "
                             "order search's; its imitator must be among --orders)")
    for key in ("horizon", "learning_rate", "grad_clip"):
        parser.add_argument(f"--controller-{key.replace('_', '-')}", type=float, default=None,
                            help=f"controller.{key} (default: the scenario's)")
    parser.add_argument("--state-controller", default="",
                        help="start the training from this full-state controller checkpoint "
                             "(e.g. scenarios/hydraulic_drive.toml's controller.pt) on the "
                             "window's reconstructed state instead of the LQR warm start")
    parser.add_argument("--start", choices=("reconstruction", "warm_start"), default=None,
                        help="controller.start (default: the scenario's)")
    parser.add_argument("--reconstruction", choices=("filter", "window"), default=None,
                        help="controller.reconstruction (default: the scenario's): the start's "
                             "states from the window (x = M w) or the limited model's filter")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--lqr-runs", type=int, default=None,
                        help="closed-loop runs of the observer LQR added to the recording "
                             "(default: the scenario's excitation.closed_loop_runs)")
    parser.add_argument("--dither", type=float, default=None,
                        help="their dither, V (default: excitation.closed_loop_dither)")
    args = parser.parse_args()

    import torch

    from cosim.closed_loop import OnnxController, validate_closed_loop
    from cosim.baseline import design_baseline
    from cosim.fmu import read_model
    from cosim.output_feedback import (ObserverLQR, draw_windows, record_lqr_runs,
                                       start_plant, trace_windows, window_coordinates,
                                       window_gain, window_observer)
    from cosim.plants import resolve_fmu
    from cosim.recording import load_recording, record_excitation
    from cosim.scenario import load_scenario
    from cosim.export.network import export_controller
    from cosim.output_stages import WINDOW_ONNX
    from cosim.training.imitator import limit_threads
    from cosim.training.output_feedback import search_order, train_output_controller

    torch.set_num_threads(1)
    sc = load_scenario(args.scenario)
    seed = sc.seed if args.seed is None else args.seed
    if args.lqr_runs is None:
        args.lqr_runs = sc.excitation.closed_loop_runs
    if args.dither is None:
        args.dither = sc.excitation.closed_loop_dither
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fmu = resolve_fmu(sc.plant.fmu, fmi_version=sc.plant.fmi_version)
    model = read_model(fmu)
    plant = dataclasses.replace(sc.plant, fmu=str(fmu))
    outputs = list(plant.outputs)
    full = start_plant(plant, model)  # the FMU's states: set at the start, recorded, never fed back
    times = {}
    print(f"plant {model.path.name}: measured {outputs} (of the FMU's states {list(full.states)}),"
          f" inputs {list(plant.inputs)}, ts {plant.ts} s")

    t0 = time.perf_counter()
    rec_path = out / "recording.npz"
    recording = load_recording(rec_path) if rec_path.is_file() else record_excitation(
        plant, sc.excitation, rec_path, seed=seed, progress=False)
    times["record"] = time.perf_counter() - t0
    print(f"recording: {len(recording.runs)} runs, states recorded {list(recording.state_names)}, "
          f"outputs {list(recording.output_names)}")

    n_max = sc.imitator.order or len(model.states)
    lqr = design_baseline(full, sc.baseline, sc.validation, fmu_path=fmu)
    c = np.zeros((len(outputs), len(full.states)))
    for i, v in enumerate(outputs):
        c[i, full.states.index(v)] = 1.0
    cfg = sc.controller
    if args.controller_epochs:
        cfg = dataclasses.replace(cfg, epochs=args.controller_epochs)
    if args.controller_batch:
        cfg = dataclasses.replace(cfg, batch_size=args.controller_batch)
    for key in ("horizon", "learning_rate", "grad_clip"):
        if getattr(args, f"controller_{key}") is not None:
            cfg = dataclasses.replace(cfg, **{key: getattr(args, f"controller_{key}")})
    if args.start:
        cfg = dataclasses.replace(cfg, start=args.start)
    if args.reconstruction:
        cfg = dataclasses.replace(cfg, reconstruction=args.reconstruction)
    lo, hi = np.asarray(cfg.initial_min), np.asarray(cfg.initial_max)
    if args.lqr_runs:
        # where a controller's runs go (moving starts, braking on the limits): closed-loop runs of
        # the observer LQR with a dither, from start states of a stream of their own
        t0 = time.perf_counter()
        extra = record_lqr_runs(fmu, full, lqr, outputs, n_max, n_runs=args.lqr_runs,
                                duration=sc.excitation.duration, dither=args.dither, low=lo,
                                high=hi, seed=seed)
        recording = dataclasses.replace(recording, runs=tuple(recording.runs) + tuple(extra))
        counts = {}
        for r in extra:
            counts[r.category] = counts.get(r.category, 0) + 1
        times["record closed loop"] = time.perf_counter() - t0
        print(f"  + {len(extra)} closed-loop runs of the LQR with its deadbeat window (dither "
              f"{args.dither:g} V), categories {counts}")

    t0 = time.perf_counter()
    orders = [int(o) for o in args.orders.split(",")] if args.orders else list(range(1, n_max + 1))
    icfg = sc.imitator if not args.epochs else dataclasses.replace(sc.imitator, epochs=args.epochs)
    if args.search_criterion:
        icfg = dataclasses.replace(icfg, search_criterion=args.search_criterion)
    if args.free_run_whole_iterations is not None:
        icfg = dataclasses.replace(icfg, free_run_whole_iterations=args.free_run_whole_iterations)
    with limit_threads(1):
        found = search_order(recording, icfg, orders=orders, n_sat=len(plant.limiters),
                             out_dir=out / "imitator", test_fraction=sc.excitation.test_fraction,
                             target=sc.imitator.search_target, seed=seed,
                             meta={"ts": plant.ts, "units": {}})
    times["order search"] = time.perf_counter() - t0
    order, imitator = found["order"], found["result"].model
    judged = ("the linear part's worst free-run error on the held-out runs without limits, in "
              "units of each run's range" if icfg.search_criterion == "linear_free_run" else
              "worst free-run NRMSE on held-out runs")
    print(f"\norder search (target: {judged} <= {sc.imitator.search_target:g}):")
    for row in found["table"]:
        line = "" if row["linear_free_run"] is None else \
            f"linear free run (no limits) {row['linear_free_run']:.3g}  "
        net = "(not trained)" if row["structure"] is None else (
            f"{row['structure']:>12s}  test loss {row['test_loss']:.3e}  worst free-run NRMSE "
            f"{row['free_run']:.4f}  ({row['train_time_s']:.0f} s)")
        print(f"  n = {row['order']}: {line}{net}  {'meets' if row['meets'] else 'misses'}")
    verdict = "meets the target" if found["met"] else "target missed: the largest tried"
    print(f"  order found: n = {order} ({verdict})")
    if args.controller_order and args.controller_order != order:
        from cosim.training.imitator import load_imitator

        order = args.controller_order
        imitator = load_imitator(out / "imitator" / f"order-{order}")
        print(f"  the controller and the baselines use n = {order} (--controller-order), not "
              f"the search's")

    gain = window_gain(lqr.K, lqr.ad, lqr.bd, c, order)
    coords = window_coordinates(lqr.ad, lqr.bd, c, order)

    t0 = time.perf_counter()
    # the start states of the pipeline's controller stage (cosim/output_stages.py)
    x_train = lo + (hi - lo) * np.random.default_rng([seed, 0x0F]).random((cfg.n_train, lo.size))
    x_hold = lo + (hi - lo) * np.random.default_rng([seed, 0xF0]).random((cfg.n_holdout, lo.size))
    w_train = draw_windows(fmu, full, x_train, outputs, order)
    w_hold = draw_windows(fmu, full, x_hold, outputs, order)
    # the warm start's fit: the windows the observer LQR meets along its own FMU runs
    deadbeat = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, outputs, order, plant.input_min,
                           plant.input_max, observer="deadbeat")
    w_lqr = trace_windows(fmu, full, deadbeat, x_train, cfg.horizon, every=5)
    times["windows"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    start = {}
    if not args.state_controller and cfg.start == "reconstruction":
        from cosim.training.output_feedback import train_reconstructed_start

        m = window_observer(lqr.ad, lqr.bd, c, order)
        with limit_threads(1):
            state = train_reconstructed_start(
                recording, m, order, full, icfg, cfg, sc.validation, lqr_gain=lqr.K,
                model=(lqr.a, lqr.b, c) if cfg.reconstruction == "filter" else None,
                out_dir=out / "start",
                test_fraction=sc.excitation.test_fraction, seed=seed,
                meta={"ts": plant.ts, "units": {}})
        start = dict(state_controller=state, observer=m)
        times["start"] = time.perf_counter() - t0
        print(f"\nthe controller starts from a full-state controller trained on the recorded "
              f"runs' states reconstructed from their windows (phi and u only), "
              f"{cfg.start_epochs} epochs at {cfg.start_learning_rate:g} "
              f"({times['start']:.0f} s)")
        t0 = time.perf_counter()
    if args.state_controller:
        from cosim.training.controller import load_controller

        start = dict(state_controller=load_controller(args.state_controller),
                     observer=window_observer(lqr.ad, lqr.bd, c, order))
        print(f"\nthe controller starts from {args.state_controller} on the window's "
              f"reconstructed state (a full-state controller: not from phi alone)")
    with limit_threads(1):
        result = train_output_controller(imitator, plant, cfg, sc.validation, outputs=outputs,
                                         order=order, windows=w_train, holdout=w_hold,
                                         window_gain=gain, distill=w_lqr, coordinates=coords,
                                         **start,
                                         out_dir=out / "controller",
                                         seed=seed,
                                         meta={"ts": plant.ts})
    times["controller"] = time.perf_counter() - t0
    print(f"\ncontroller {result.model.n_x}-{'-'.join(map(str, result.model.hidden))}-"
          f"{result.model.n_u} on the window: best epoch {result.best_epoch}, held-out loss "
          f"{result.best_holdout_loss:.4g}, warm-start error {result.warm_start_error}, "
          f"training {result.train_time_s:.0f} s")
    both = np.vstack([w_train, w_hold, w_lqr])
    onnx_path = export_controller(result.model, out / "controller.onnx",
                                  input_ranges=[(both.min(0), both.max(0))], seed=seed,
                                  **WINDOW_ONNX)

    t0 = time.perf_counter()
    validation = dataclasses.replace(sc.validation, n_random=args.n_random)
    net = OnnxController(onnx_path)
    figures = {}
    for obs in ("kalman", "deadbeat"):
        base = ObserverLQR(lqr.K, lqr.ad, lqr.bd, c, outputs, order, plant.input_min,
                           plant.input_max, observer=obs)
        figures[obs] = validate_closed_loop(
            fmu, full, validation, net, base, out / f"validate-{obs}", controller_config=cfg,
            seed=seed, meta={"start": f"FMU states set, pre-roll of {order - 1} samples u = 0"},
            plot=obs == "kalman")
    times["validate"] = time.perf_counter() - t0
    res = figures["kalman"]
    test = res["test_case"]
    print(f"\ntest case: FMU states set to {test['x0']}, pre-roll of {order - 1} samples of u = 0 "
          f"(the first window), settling counted from t = 0:")
    print(_line("network (onnxruntime)", test["network"]))
    print(_line("LQR + Kalman observer", test["lqr"]))
    print(_line("LQR + deadbeat window", figures["deadbeat"]["test_case"]["lqr"]))
    rnd = res["random"]["summary"]
    rd = figures["deadbeat"]["random"]["summary"]
    print(f"\n{args.n_random} random start states (held out):")
    for band in ("2%", "5%"):
        b = rnd[band]
        print(f"  {band}: median settling network {b['median_network']:.3f} s, LQR+Kalman "
              f"{b['median_lqr']:.3f} s, LQR+deadbeat {rd[band]['median_lqr']:.3f} s; median ratio "
              f"{b['median_ratio']:.3f}, worst {b['worst_ratio']:.3f}; unsettled network "
              f"{b['unsettled_network']}, LQR+Kalman {b['unsettled_lqr']}, LQR+deadbeat "
              f"{rd[band]['unsettled_lqr']}")
    sn = test["network"]["settling_time"]["2%"]
    best_lqr = min(test["lqr"]["settling_time"]["2%"],
                   figures["deadbeat"]["test_case"]["lqr"]["settling_time"]["2%"])
    # settling times lie on the sample grid as floats (115 x 0.01 = 1.1500000000000001): the
    # bound is met on that grid, half a sample of slack
    grid = 0.5 * plant.ts
    checks = [
        ("network 2 % settling <= 1.15 s", sn <= 1.15 + grid, f"{sn:.3f} s"),
        ("<= 0.75 x the observer-LQR's (the better observer)", sn <= 0.75 * best_lqr,
         f"ratio {sn / best_lqr:.3f} (LQR {best_lqr:.3f} s)"),
        (f"{args.n_random} random states, none unsettled (2 %)",
         rnd["2%"]["unsettled_network"] == 0, f"{rnd['2%']['unsettled_network']} unsettled"),
        ("order found by the search", found["met"], f"n = {found['order']}"),
    ]
    print("\nacceptance:")
    for label, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {label}: {detail}")
    print("\nwall time per stage (s; a shared 2-core machine, noisy):")
    for k, v in times.items():
        print(f"  {k:14s} {v:7.1f}")
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
