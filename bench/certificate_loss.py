"""What the optional loss term ``controller.certificate_weight`` buys and costs (issue 14, item 4).

    python bench/certificate_loss.py [scenarios/hydraulic_drive.toml] [--run-dir DIR]
                                     [--weight 1.0] [--epochs 40] [--n-random 100]

From the trained controller of a finished run (``--run-dir``, default /tmp/hd_cert/hydraulic_drive),
fine-tunes two copies through the run's imitator for ``--epochs`` epochs with the scenario's
controller section: the baseline with certificate_weight = 0 and one with ``--weight``, same seed,
same initial states. For each: the closed-form certified level c0 and the MILP-verified c of the
imitator loop (cosim/certificate.py, the stage's settings), the geometric-mean half-width of the
ellipsoid in units of the state scales, and on the FMU the 2 % / 5 % settling time from the test
case and the median over ``--n-random`` held-out random initial states. Prints the ratios weighted /
baseline (both measured in this process). Training times are wall-clock on a shared machine.
"""

from __future__ import annotations

import dataclasses
import math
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
    parser.add_argument("--weight", type=float, default=1.0)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--n-random", type=int, default=100)
    parser.add_argument("--controller", default="", help="controller checkpoint to start from "
                        "(default: <run-dir>/controller/controller.pt)")
    args = parser.parse_args()

    import torch

    from cosim.certificate import certify_loop, loop_from_models
    from cosim.closed_loop import draw_initial_states, run_closed_loop
    from cosim.training.controller import train_controller
    from cosim.training.imitator import limit_threads
    from trained_run import load_trained_run

    run = load_trained_run(args.scenario, args.run_dir, args.controller)
    s, fmu, plant, imitator, trained = run.scenario, run.fmu, run.plant, run.imitator, run.controller
    lower, upper = run.lower, run.upper
    x_test = np.asarray(s.validation.initial_state, dtype=float)[None, :]
    x_rand = draw_initial_states(s.controller.initial_min, s.controller.initial_max,
                                 args.n_random, s.seed)
    x0s = np.vstack([x_test, x_rand])
    results = {}
    for label, weight in (("baseline", 0.0), ("certificate term", args.weight)):
        config = dataclasses.replace(s.controller, epochs=args.epochs, certificate_weight=weight)
        out = Path(tempfile.mkdtemp(prefix="cosim-certloss-"))
        t0 = time.perf_counter()
        with limit_threads(1):
            res = train_controller(imitator, plant, config, s.validation, initial=trained,
                                   out_dir=out, seed=s.seed, progress=False)
        t_train = time.perf_counter() - t0
        loop = loop_from_models(res.model, imitator, lower=lower, upper=upper)
        scale = res.model.state_scale.numpy()
        t0 = time.perf_counter()
        cert = certify_loop(loop, scale=scale, margin=s.certificate.margin, grid=s.certificate.grid,
                            bisections=s.certificate.bisections, node_limit=s.certificate.node_limit,
                            time_limit=s.certificate.time_limit,
                            c_max_factor=s.certificate.c_max_factor)
        t_cert = time.perf_counter() - t0
        radius = math.nan
        if cert.certified:
            ps = cert.P * np.outer(scale, scale)
            radius = math.exp(0.5 * (math.log(cert.c) - np.linalg.slogdet(ps)[1] / len(scale)))

        def net(x):
            with torch.no_grad():
                return res.model(torch.as_tensor(x)).numpy()

        r = run_closed_loop(fmu, plant, net, x0s, s.validation.duration)
        metrics = r.metrics(s.validation.bands)
        st = {b: np.array([m["settling_time"][b] for m in metrics]) for b in ("2%", "5%")}
        results[label] = {"train_s": t_train, "cert_s": t_cert, "c0": cert.c0, "c": cert.c,
                          "rho": cert.rho, "radius": radius, "certified": cert.certified,
                          "test_2": st["2%"][0], "test_5": st["5%"][0],
                          "median_2": float(np.median(st["2%"][1:])),
                          "median_5": float(np.median(st["5%"][1:])),
                          "unsettled": int(np.sum(~np.isfinite(st["2%"][1:])))}
        print(f"{label} (certificate_weight {weight}): trained {args.epochs} epochs in {t_train:.0f} s;"
              f" rho {cert.rho:.4f}, c0 {cert.c0:.4g}, c {cert.c:.4g} (certified {cert.certified},"
              f" {t_cert:.0f} s), geometric-mean half-width {radius:.4g} x scale; FMU settling 2 %"
              f" test case {st['2%'][0]:.3f} s, median of {args.n_random} random "
              f"{results[label]['median_2']:.3f} s (5 %: {st['5%'][0]:.3f} / "
              f"{results[label]['median_5']:.3f} s), unsettled {results[label]['unsettled']}",
              flush=True)
    base, term = results["baseline"], results["certificate term"]
    print("\nratios certificate term / baseline:")
    # c itself depends on the scale of each run's own P: the half-width is what compares
    for key, text in (("radius", "geometric-mean half-width of the certified set"), ("test_2", "test-case 2 % settling"),
                      ("median_2", "median random 2 % settling"), ("test_5", "test-case 5 % settling"),
                      ("median_5", "median random 5 % settling")):
        ratio = term[key] / base[key] if base[key] else math.nan
        print(f"  {text}: {ratio:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
