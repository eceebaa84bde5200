"""Closed-loop data aggregation on the HydraulicDrive main scenario (issue 18 item 2).

Runs the main scenario's chain (scenarios/hydraulic_drive.toml) with ``[aggregation]`` enabled
into a folder of its own, through the validate stage (without the certify stage, which this bench
does not measure), and prints per round: the imitator's
free-run NRMSE along the closed-loop FMU runs before and after its refit, the pair's, the
held-out fidelity on the excitation runs, the FMU settling of the test case (2 %, 5 %) and the
median over the evaluation states, the FMU-vs-imitator settling gap, and the time of each step.
Round 0 is the trained pair (the baseline, measured in the same process on the same states);
the validate stage then gives the final controller's test case and random-state ratio against
the LQR (main without aggregation, README: 0.99 s at 2 %, median ratio 0.654).

    python bench/aggregation.py [--rounds 3] [--runs 32] [--eval-runs 32] [--dither 0.1]
                                [--rate-factor F] [--out DIR]

Timings are wall seconds on whatever machine runs it (noisy on a shared machine). Rerunning with
the same arguments skips the stages that are up to date.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "never" if math.isinf(v) else f"{v:.4g}"
    return str(v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--runs", type=int, default=32)
    parser.add_argument("--eval-runs", type=int, default=32)
    parser.add_argument("--dither", type=float, default=0.1)
    parser.add_argument("--rate-factor", type=float, default=None,
                        help="fine-tuning learning rates (default: the scenario's)")
    parser.add_argument("--out", default=str(ROOT / ".cache" / "bench-aggregation"))
    args = parser.parse_args(argv)

    from cosim.pipeline import default_stages, run_pipeline
    from cosim.scenario import load_scenario

    base = load_scenario(ROOT / "scenarios" / "hydraulic_drive.toml")
    scenario = dataclasses.replace(base, output=args.out, aggregation=dataclasses.replace(
        base.aggregation, enabled=True, rounds=args.rounds, runs=args.runs,
        eval_runs=args.eval_runs, dither=args.dither,
        rate_factor=args.rate_factor or base.aggregation.rate_factor))
    # the certificate is not what this bench measures: export and validate go without it
    stages = tuple(st for st in default_stages(scenario) if st.name != "certify")
    t0 = time.perf_counter()
    result = run_pipeline(scenario, until="validate", progress=False, stages=stages,
                          notify=lambda m: print(f"[{time.perf_counter() - t0:7.1f} s] {m}",
                                                 file=sys.stderr, flush=True))
    stages = {name: r.wall_s for name, r in result.stages.items()}
    agg = result.summary("aggregate")
    print(f"HydraulicDrive, aggregation: rounds <= {args.rounds}, {args.runs} dithered runs per "
          f"round (dither {args.dither} of the half range, fine-tuning at "
          f"{scenario.aggregation.rate_factor} x the learning rates), judged on the test case + "
          f"{args.eval_runs} undithered FMU runs")
    print("stage wall times (s, 0 = up to date): "
          + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))
    cols = ["round", "NRMSE before", "NRMSE refit", "NRMSE pair", "held-out", "test 2% FMU",
            "test 5% FMU", "test 2% imit", "median 2% FMU", "gap (s)", "added", "record s",
            "imitator s", "controller s", "judge s", "improved"]
    print(" | ".join(cols))
    for rec in agg["rounds"]:
        t = rec["time_s"]
        row = [rec["round"], rec.get("error_before"), rec.get("error_refit"), rec["error"],
               rec["fidelity_free_run"], rec["settling_fmu"]["2%"], rec["settling_fmu"]["5%"],
               rec["settling_imitator"]["2%"], rec["median_settling_fmu"]["2%"], rec["gap"],
               sum((rec.get("admitted") or {}).values()), t.get("record"), t.get("imitator"),
               t.get("controller"), t.get("judge"), rec["improved"]]
        print(" | ".join(_fmt(v) for v in row))
        if rec["round"]:
            print(f"      admitted {rec['admitted']}, dropped {rec['dropped']}, balance problems "
                  f"{rec['balance_problems'] or 'none'}; imitator test loss "
                  f"{rec['imitator']['test_loss_before']:.3g} -> {rec['imitator']['test_loss_after']:.3g}; "
                  f"controller held-out loss {rec['controller']['holdout_loss_before']:.4g} -> "
                  f"{rec['controller']['holdout_loss_after']:.4g}")
    first, final = agg["rounds"][0], agg["rounds"][agg["final_round"]]
    print(f"final round {agg['final_round']} ({agg['stop_reason']}): free-run NRMSE along closed-loop "
          f"runs {first['error']:.4g} -> {final['error']:.4g} (ratio "
          f"{final['error'] / first['error']:.3f}); settling gap {first['gap']:.4g} -> "
          f"{final['gap']:.4g} s; test case 2% on the FMU {first['settling_fmu']['2%']:.3g} -> "
          f"{final['settling_fmu']['2%']:.3g} s")
    val = result.summary("validate")
    comp = val["comparison"]
    table = {r[0]: r for r in val.get("tables", [{}])[0].get("rows", [])}
    print(f"validate (final controller, ONNX on the FMU): test case network 2% "
          f"{comp['network']['settling_time']['2%']:.3g} s, 5% "
          f"{comp['network']['settling_time']['5%']:.3g} s, overshoot "
          f"{100 * comp['network']['overshoot']:.3g} %; LQR 2% "
          f"{comp['LQR']['settling_time']['2%']:.3g} s")
    if "2%" in table:
        print(f"  random states: median ratio network/LQR 2% {table['2%'][3]:.3f}, 5% "
              f"{table.get('5%', [None] * 4)[3]:.3f}; unsettled network {table['2%'][5]}")
    print(f"total wall {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
