"""Acceptance of issue 14: the stability certificate of the HydraulicDrive's trained loop.

    python bench/certificate.py [scenarios/hydraulic_drive.toml] [--run-dir DIR] [--out DIR]
                                [--n-boundary 1000] [--n-error 2000]

Reads the trained imitator and controller of a finished run (``cosim run
scenarios/hydraulic_drive.toml --output /tmp/hd_cert`` once: ``--run-dir`` defaults to
/tmp/hd_cert/hydraulic_drive) and certifies their loop as the certify stage does
(cosim/certification.py), timing each part. Prints: the spectral radius, c0 (closed form) and c
(MILP-verified) of the imitator loop with every MILP level check, the plant's error ratio eta (FMU
one-step samples) and the held-out recording's error in the set, the plant's level c', the box
inscribed in {V <= c'} per state in physical units, and ``--n-boundary`` FMU runs from V = c':
non-converging runs and runs where V rose (acceptance: 0 and 0). Timings are wall-clock on a
shared machine: noisy under load. The baseline measured in the same process is the closed form
alone (c0, its time): the ratios c/c0 and t(certificate)/t(closed form) say what the MILP adds.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trained_run import run_parser  # noqa: E402 (the bench folder is on sys.path)


def main() -> int:
    parser = run_parser(__doc__)
    parser.add_argument("--out", default="", help="work folder (default: a temporary one)")
    parser.add_argument("--n-boundary", type=int, default=1000)
    parser.add_argument("--n-error", type=int, default=2000)
    args = parser.parse_args()

    from cosim.certificate import certify_loop
    from cosim.certification import certify_and_check
    from cosim.recording import load_recording, make_pairs
    from trained_run import load_trained_run

    trained = load_trained_run(args.scenario, args.run_dir)
    s, fmu, plant, controller, loop = (trained.scenario, trained.fmu, trained.plant,
                                       trained.controller, trained.loop)
    run = Path(args.run_dir)
    print(f"imitator offset f(0, 0) removed: {np.array2string(loop.offset, precision=3)}")
    scale = controller.state_scale.numpy()

    t0 = time.perf_counter()
    closed = certify_loop(loop, scale=scale, margin=s.certificate.margin, extend=False)
    t_closed = time.perf_counter() - t0
    print(f"baseline, closed form only: c0 = {closed.c0:.6g} in {t_closed:.2f} s "
          f"(bound by {closed.binding}); spectral radius {closed.rho:.6f}")

    recording = load_recording(run / "record" / "recording.npz")
    pairs = make_pairs(recording, mode=s.imitator.mode, test_fraction=s.excitation.test_fraction,
                       seed=s.seed)
    cfg = dataclasses.replace(s.certificate, n_boundary=args.n_boundary, n_error=args.n_error)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="cosim-cert-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    summary = certify_and_check(loop, plant, cfg, fmu, out, seed=s.seed,
                                duration=cfg.duration or s.validation.duration, scale=scale,
                                held_out=(pairs.x_test, pairs.y_test))
    t_all = time.perf_counter() - t0
    doc = json.loads((out / "certificate.json").read_text())
    il = doc["imitator_loop"]
    print(f"\nimitator loop: certified {il['certified']}, rho {il['spectral_radius']:.6f}, "
          f"lam^2 {il['decrease_factor']:.6f} (margin {il['margin']}), s_bar {il['sector_s_bar']:.4g}")
    print(f"  c0 = {il['c_closed_form']:.6g}, c = {il['c']:.6g} (c/c0 = {il['c'] / il['c_closed_form']:.4g})"
          f", certificate {summary['certify_wall_s']:.1f} s = "
          f"{summary['certify_wall_s'] / max(t_closed, 1e-9):.1f} x the closed form")
    for ch in il["checks"]:
        print(f"  level {ch['c']:.6g}: {ch['status']:<15} bound {ch['bound']:+.3e}  "
              f"at V = {ch['level']:.4g} exact delta {ch['delta']:+.3e}  {ch['binaries']} binaries,"
              f" {ch['nodes']} nodes{', stopped by the ' + ch['stopped'] if ch['stopped'] else ''}")
    if not il["certified"]:
        print("NOT CERTIFIED:", il.get("reason"))
        return 1
    p = doc["plant"]
    print(f"\nplant error: eta = {p['eta']:.4g} (max |e|_P/|x|_P over {p['n_fmu_samples']} FMU one-step"
          f" samples in the set), safety {p['safety']}: lam + safety eta = {p['contraction']:.4f}")
    held = p["held_out"]
    if "held_out_abs" in held:
        print(f"held-out recording: {held['n_held_out']} pairs in V <= c, imitator error |e|_P "
              f"max {held['held_out_abs']:.4g}, rms {held['held_out_rms']:.4g} (sqrt c = "
              f"{np.sqrt(il['c']):.4g})")
    else:
        print(f"held-out recording: {held.get('n_held_out', 0)} pairs in the set")
    print(f"plant level c' = {p['c']:.6g} (c'/c = {p['c'] / il['c']:.4g})")
    print("inscribed box (+-) and ellipsoid half-widths per state:")
    units = {"gamma": "rad", "p": "MPa", "omega": "rad/s", "phi": "rad"}
    for name, b, h in zip(doc["state_names"], p["inscribed_box"], p["half_widths"]):
        print(f"  {name:>6}: +-{b:.5g} {units.get(name, '')}   (half-width {h:.5g})")
    br = p["boundary_runs"]
    print(f"\n{br['n']} FMU runs of {br['duration']} s from V = c': {br['non_converging']} not "
          f"converged (V_end <= {br['tol']}^2 c'), {br['v_increase_runs']} with a V increase above "
          f"{br['floor']} c'; worst step ratio {br['worst_step_ratio']:.4f}, largest V_end/c' "
          f"{br['final_v_max']:.3g}")
    print(f"total wall time {t_all:.1f} s (certificate {summary['certify_wall_s']:.1f} s); files in {out}")
    ok = br["non_converging"] == 0 and br["v_increase_runs"] == 0
    print(f"[{'PASS' if ok else 'FAIL'}] 0 non-converging and 0 V-increase runs from the boundary")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
