"""Acceptance of issue 5: a controller trained only through the imitator beats the LQR on the FMU;
and the cost of a training epoch: compiled kernel, fused rollout and module path (issue 15).

    python bench/controller.py [scenarios/hydraulic_drive.toml] [--out DIR] [--n-random 200]
                               [--imitator PATH] [--recording PATH] [--seed N] [--threads 1]
                               [--epochs N] [--scenario-only] [--set SECTION.KEY=JSON ...]
                               [--rollout-only] [--rollout-epochs 3]

First, seconds per training epoch of the scenario's controller section (n_train / batch_size
rollouts of the horizon, forward, backward and Adam, then the held-out rollout) with the compiled
kernel (training/rollout_kernel.py, its default threads), the fused torch rollout and the module
path, the same epochs on the same imitator (``--imitator`` or one of the scenario's structure with
random weights: the cost does not depend on the weights), CPU and wall seconds (the machine is
shared: CPU seconds are the steadier figure, but they add up both of the kernel's threads), the
ratios and the load average; ``--rollout-only`` stops there.

Runs the chain on the real HydraulicDrive FMU: LQR design (linearized FMU, Bryson weights),
excitation recording, imitator, controller training through the frozen imitator, ONNX export, and
the onnxruntime closed loop against the FMU from the test case [0, 0, 50, 1] and from
``--n-random`` held-out random initial states. Prints every figure and the acceptance checks:

- LQR: 2 % / 5 % settling and overshoot within 2 % of docs/plants.md (1.58 s / 1.47 s / 138 %);
- network: 2 % settling <= 1.10 s and <= 0.71 x the LQR's; overshoot <= 15 % of phi0 and
  <= 1/10 of the LQR's;
- random states: median per-state settling ratio network / LQR < 1, none unsettled;

then the wall time of each stage and the speed of batched against sequential FMU sessions.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PLANTS_MD_LQR = {"2%": 1.58, "5%": 1.47, "overshoot": 1.38}

# The recipe measured to meet the acceptance, applied over the scenario's controller section
# unless --scenario-only. Plain ITAE lets the controller park a 2 % error (and, through the
# imitator's slightly wrong small-signal gains, a limit cycle of ~10 mrad) beside the unavoidable
# 10 rad excursion; the soft band makes the loss count time outside the band instead, and the hinge
# on the spectral radius of the imitator loop at the origin keeps the equilibrium stable with a
# margin the real plant inherits.
RECIPE = {
    "controller": {"soft_band": 0.1, "horizon": 2.5, "local_radius": 0.95},
}


def bench_rollout(sc, imitator, epochs: int) -> None:
    """Seconds per epoch of the controller training with the compiled kernel, the fused torch
    rollout and the module path, side by side (the kernel with its default threads)."""
    import torch

    from cosim.training.controller import (_draw_training_states, _Training, build_controller,
                                           initial_ranges)
    from cosim.training.rollout_kernel import kernel_threads

    low, high = initial_ranges(sc.plant, sc.controller, sc.validation)
    print(f"controller epoch: {sc.controller.n_train} training states in batches of "
          f"{sc.controller.batch_size}, {sc.controller.n_holdout} held out, "
          f"{round(sc.controller.horizon / sc.plant.ts)} steps, imitator "
          f"{imitator.structure.describe()}, torch threads {torch.get_num_threads()}, kernel "
          f"threads {kernel_threads()}, load average {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    timing = {}
    for label in ("kernel", "kernel-1", "fused", "module") * 2:
        torch.manual_seed(0)
        controller = build_controller(sc.plant, sc.controller, low, high)
        data = _draw_training_states(sc.controller, controller, low, high, 0, torch.float64)
        run = _Training(controller, [imitator], sc.plant, sc.controller, data)
        if label.startswith("kernel") and run.kernel is None:
            continue
        if label == "kernel-1":  # one thread: its CPU seconds are the work itself
            run.kernel.threads = 1
        elif label != "kernel":
            run.kernel = None
        if label == "module":
            run.fused = [None]
        run.train_epoch(0)  # warm-up: first-call allocations
        w0, c0 = time.perf_counter(), time.process_time()
        for e in range(epochs):
            run.train_epoch(e + 1)
            run.holdout_loss()
        timing.setdefault(label, []).append(
            ((time.perf_counter() - w0) / epochs, (time.process_time() - c0) / epochs))
    best = {k: (min(w for w, _ in v), min(c for _, c in v)) for k, v in timing.items()}
    for k, (w, c) in best.items():
        print(f"  {k:8s} rollout: {c:6.3f} s CPU, {w:6.3f} s wall per epoch (best of 2 x {epochs})")
    n = sc.controller.epochs
    for a, b in (("module", "fused"), ("fused", "kernel"), ("module", "kernel"),
                 ("fused", "kernel-1")):
        if a in best and b in best:
            (wa, ca), (wb, cb) = best[a], best[b]
            print(f"  ratio {a} / {b}: {ca / cb:.2f} CPU, {wa / wb:.2f} wall; {n} epochs: about "
                  f"{n * wb:.0f} s wall {b} vs {n * wa:.0f} s {a}")


def random_imitator(sc):
    """An imitator of the scenario's structure with random weights (timing only)."""
    from cosim.training.imitator import Imitator
    from cosim.training.structure import resolve_structure

    n_sat = len(sc.plant.limiters)
    hidden = sc.imitator.hidden
    if sc.imitator.search:
        hidden = (2 * hidden[0],) * len(hidden)  # where the search ends on this plant (5-4L-24-4)
    cfg = dataclasses.replace(sc.imitator, hidden=tuple(hidden))
    structure = resolve_structure(cfg, n_state=len(sc.plant.states), n_input=len(sc.plant.inputs),
                                  n_output=len(sc.plant.states), n_sat=n_sat,
                                  n_lin=len(sc.plant.states) - n_sat)
    return Imitator(structure).eval().requires_grad_(False)


def model_info_radius(result) -> str:
    radii = result.model.info.get("local_radius")
    return "n/a" if not radii else ", ".join(f"{r:.4f}" for r in radii)


def _check(label: str, ok: bool, detail: str) -> bool:
    print(f"  [{'PASS' if ok else 'FAIL'}] {label}: {detail}")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "hydraulic_drive.toml"))
    parser.add_argument("--out", default="", help="work folder (default: a temporary one)")
    parser.add_argument("--n-random", type=int, default=200)
    parser.add_argument("--seed", type=int, default=None, help="default: the scenario's seed")
    parser.add_argument("--recording", default="", help="reuse this recording instead of recording")
    parser.add_argument("--imitator", default="", help="reuse this imitator checkpoint")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--epochs", type=int, default=0, help="override controller.epochs")
    parser.add_argument("--scenario-only", action="store_true",
                        help="use the scenario as it is, without the RECIPE overrides")
    parser.add_argument("--rollout-only", action="store_true",
                        help="only time the training epoch, fused vs module rollout")
    parser.add_argument("--rollout-epochs", type=int, default=3, help="epochs timed per variant")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON",
                        help="override one scenario value, e.g. imitator.hidden=[12] (repeatable)")
    args = parser.parse_args()

    import tempfile

    import torch

    torch.set_num_threads(args.threads)
    from cosim.baseline import design_baseline
    from cosim.closed_loop import LinearController, OnnxController, run_closed_loop, validate_closed_loop
    from cosim.metrics import band_label
    from cosim.plants import resolve_fmu
    from cosim.recording import load_recording, make_pairs, record_excitation
    from cosim.scenario import load_scenario
    from cosim.export.network import export_controller
    from cosim.training.controller import train_controller
    from cosim.training.imitator import load_imitator, train_imitator

    sc = load_scenario(args.scenario)
    if not args.scenario_only:
        applied = {}
        for section, values in RECIPE.items():
            current = getattr(sc, section)
            changed = {k: v for k, v in values.items() if getattr(current, k) != v}
            if changed:
                sc = dataclasses.replace(sc, **{section: dataclasses.replace(current, **changed)})
                applied[section] = changed
        if applied:
            from cosim.scenario import section_hash

            # the artifacts record the hash of what actually ran
            sc = dataclasses.replace(sc, hash=section_hash(dataclasses.replace(sc, path="", hash="")))
        print(f"recipe over the scenario: {applied or 'none (the scenario has it)'}")
    if args.set:
        import json

        for item in args.set:
            key, _, text = item.partition("=")
            section, _, name = key.partition(".")
            value = json.loads(text)
            value = tuple(value) if isinstance(value, list) else value
            sc = dataclasses.replace(sc, **{section: dataclasses.replace(getattr(sc, section),
                                                                         **{name: value})})
        from cosim.scenario import section_hash

        sc = dataclasses.replace(sc, hash=section_hash(dataclasses.replace(sc, path="", hash="")))
        print(f"set: {args.set}")
    bench_rollout(sc, load_imitator(args.imitator) if args.imitator else random_imitator(sc),
                  args.rollout_epochs)
    if args.rollout_only:
        return 0
    seed = sc.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-controller-"))
    out.mkdir(parents=True, exist_ok=True)
    plant = sc.plant
    controller_cfg = sc.controller if not args.epochs else dataclasses.replace(sc.controller, epochs=args.epochs)
    validation = dataclasses.replace(sc.validation, n_random=args.n_random)
    times: dict[str, float] = {}
    print(f"scenario {sc.name} ({args.scenario}), seed {seed}, work folder {out}")

    t0 = time.perf_counter()
    fmu = resolve_fmu(plant.fmu, plant.fmi_version)
    lqr_design = design_baseline(plant, sc.baseline, sc.validation, fmu)
    times["LQR design"] = time.perf_counter() - t0
    np.set_printoptions(precision=5, suppress=True)
    print(f"LQR K = {lqr_design.K.ravel()}  (docs/plants.md: [55.74, 0.4566, 0.8879, 6.524])")
    lqr = LinearController(lqr_design.K, plant.input_min, plant.input_max)

    t0 = time.perf_counter()
    if args.recording:
        rec = load_recording(args.recording)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec = record_excitation(plant, sc.excitation, out / "recording.npz", seed=seed,
                                    scenario_hash=sc.hash, progress=False, reuse=False)
    times["record"] = time.perf_counter() - t0
    print(f"recording: {len(rec.runs)} runs, categories "
          f"{dict(zip(*np.unique([r.category for r in rec.runs], return_counts=True)))}")

    t0 = time.perf_counter()
    if args.imitator:
        imitator = load_imitator(args.imitator)
    else:
        pairs = make_pairs(rec, sc.imitator.mode, test_fraction=sc.excitation.test_fraction, seed=seed)
        n_sat = len(plant.limiters)
        imitator = train_imitator(pairs, sc.imitator, n_sat=n_sat, n_lin=len(plant.states) - n_sat,
                                  out_dir=out / "imitator", seed=seed, progress=False,
                                  resume=False).model
    times["imitator"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = train_controller(imitator, plant, controller_cfg, sc.validation, lqr_gain=lqr_design.K,
                              out_dir=out / "controller", seed=seed, meta={"scenario_hash": sc.hash},
                              progress=False)
    times["controller"] = time.perf_counter() - t0
    print(f"controller: best held-out epoch {result.best_epoch} of {controller_cfg.epochs}, "
          f"held-out loss {result.best_holdout_loss:.5g}, warm-start error "
          f"{result.warm_start_error}, training {result.train_time_s:.1f} s, spectral radius of "
          f"the imitator loop at the origin {model_info_radius(result)}")

    t0 = time.perf_counter()
    model = result.model
    onnx_path = export_controller(model, out / "controller.onnx")
    times["export"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    val = validate_closed_loop(fmu, plant, validation, onnx_path, lqr, out / "validation",
                               controller_config=controller_cfg, seed=seed + 1,
                               meta={"scenario_hash": sc.hash})
    times["validate"] = time.perf_counter() - t0

    test = val["test_case"]
    net_m, lqr_m = test["network"], test["lqr"]
    print(f"\ntest case from {test['x0']} on the FMU (onnxruntime network vs clipped LQR):")
    print(f"  {'':10s} {'settle 2%':>10s} {'settle 5%':>10s} {'overshoot':>10s} {'IAE':>8s} "
          f"{'ITAE':>8s} {'peak':>8s}")
    for label, m in (("network", net_m), ("LQR", lqr_m)):
        print(f"  {label:10s} {m['settling_time']['2%']:10.3f} {m['settling_time']['5%']:10.3f} "
              f"{100 * m['overshoot']:9.1f}% {m['iae']:8.3f} {m['itae']:8.3f} {m['peak']:8.3f}")
    for label, m in (("network", net_m), ("LQR", lqr_m)):
        print(f"  {label} limiter time: {m['limiter_time']}")

    summary = val["random"]["summary"]
    s2 = summary[band_label(0.02)]
    print(f"\n{summary['n']} held-out random initial states in {val['random']['low']} .. "
          f"{val['random']['high']}:")
    for key in (band_label(b) for b in validation.bands):
        s = summary[key]
        print(f"  {key}: median ratio {s['median_ratio']:.3f}, worst {s['worst_ratio']:.3f}, "
              f"network faster on {100 * s['fraction_faster']:.0f} %, unsettled network "
              f"{s['unsettled_network']} / LQR {s['unsettled_lqr']}, median settling "
              f"{s['median_network']:.3f} s vs {s['median_lqr']:.3f} s")
    print(f"  median overshoot: network {100 * summary['median_overshoot_network']:.1f} %, "
          f"LQR {100 * summary['median_overshoot_lqr']:.1f} %")

    print("\nacceptance:")
    ok = True
    for key in ("2%", "5%"):
        v = lqr_m["settling_time"][key]
        ok &= _check(f"LQR {key} settling vs docs/plants.md", abs(v / PLANTS_MD_LQR[key] - 1) <= 0.02,
                     f"{v:.3f} s vs {PLANTS_MD_LQR[key]} s")
    ok &= _check("LQR overshoot vs docs/plants.md",
                 abs(lqr_m["overshoot"] / PLANTS_MD_LQR["overshoot"] - 1) <= 0.02,
                 f"{100 * lqr_m['overshoot']:.1f} % vs {100 * PLANTS_MD_LQR['overshoot']:.0f} %")
    sn, sl = net_m["settling_time"]["2%"], lqr_m["settling_time"]["2%"]
    ok &= _check("network 2 % settling <= 1.10 s", sn <= 1.10, f"{sn:.3f} s")
    ok &= _check("network / LQR 2 % settling <= 0.71", sn / sl <= 0.71, f"{sn / sl:.3f}")
    on, ol = net_m["overshoot"], lqr_m["overshoot"]
    ok &= _check("network overshoot <= 15 %", on <= 0.15, f"{100 * on:.1f} %")
    ok &= _check("network overshoot <= LQR's / 10", on <= ol / 10, f"{100 * on:.1f} % vs {100 * ol / 10:.1f} %")
    med = s2["median_ratio"]
    ok &= _check("random states: median 2 % settling ratio < 1", med < 1, f"{med:.3f}")
    ok &= _check("random states: none unsettled (network)", s2["unsettled_network"] == 0,
                 f"{s2['unsettled_network']} unsettled")

    # batched sessions (one onnxruntime call per step for the whole chunk) against one session
    # run state after state
    net = OnnxController(onnx_path)
    x0s = np.asarray(val["random"]["x0"][:32], dtype=float)
    rates = {}
    for label, n_sessions in (("batched, 32 sessions", 32), ("batched, 16 sessions", 16),
                              ("batched, 8 sessions", 8), ("sequential, 1 session", 1)):
        t0 = time.perf_counter()
        run_closed_loop(fmu, plant, net, x0s, validation.duration, max_sessions=n_sessions)
        rates[label] = time.perf_counter() - t0
    print(f"\nclosed-loop speed, {len(x0s)} runs of {validation.duration} s:")
    for label, t in rates.items():
        steps = len(x0s) * round(validation.duration / plant.ts)
        print(f"  {label:24s} {t:6.2f} s  ({1e6 * t / steps:.1f} us per step)")

    print("\nwall time per stage (s):")
    for k, v in times.items():
        print(f"  {k:12s} {v:7.1f}")
    print(f"  {'total':12s} {sum(times.values()):7.1f}")
    print(f"\nresults: {out / 'validation' / 'validation.json'}, plot: "
          f"{out / 'validation' / 'closed_loop.png'}")
    print("ALL PASS" if ok else "SOME CHECKS FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
