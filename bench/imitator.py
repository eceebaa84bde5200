"""Imitator fidelity and cost on the real plant FMUs (issue 4 acceptance figures).

    python bench/imitator.py [--plant hydraulic_drive] [--duration 5] [--runs-per-category N]
                             [--steps 4] [--target 0.01] [--no-variants]
    python bench/imitator.py --epoch-cost RECORDING.npz [--epochs 5]

``--epoch-cost``: seconds per Adam epoch of the hydraulic_drive imitator (5-4L-24-4, its batch
size) on that recording, the trainer's epoch (features normalized once, fused Adam, dead-ReLU
revival every REVIVE_EVERY epochs) against the loop it replaced (normalization per batch, Adam's
per-tensor loop, revival every epoch), the same epochs side by side, CPU and wall; nothing else.

For each scenario (scenarios/<plant>.toml): records the excitation through the real FMU and the
recorder (cached under .cache/bench-imitator/), then times the imitator stage as the pipeline runs
it: train_imitator with the scenario's [imitator] section, evaluate_imitator on the held-out runs,
plot_fidelity, export_imitator (ONNX with its 10 000-draw parity check). Prints one-step and
free-run NRMSE (RMS error / range of the state over the recording, printed as a fraction: 1.00e-02
is 1 %) per category of held-out runs,
the training time, a comparison of design choices on the scenario's structure (increment vs
absolute target, structured vs random start), and the structure-search table (eq. 7 minimum,
growing until the worst free-run NRMSE on held-out runs is <= --target). torch on one thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
import warnings
from pathlib import Path

import torch

from cosim.recording import BalanceWarning, make_pairs, record_excitation
from cosim.scenario import load_scenario
from cosim.contract import read_network_metadata
from cosim.export.network import export_imitator
from cosim.training.fidelity import evaluate_imitator, plot_fidelity, search_structure
from cosim.training.imitator import train_imitator

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / ".cache" / "bench-imitator"


def pct(v: float) -> str:
    """An NRMSE as a fraction of the range (0.01 = 1 %), readable from 1e-16 to 1."""
    return f"{v:8.2e}"


def print_fidelity(ev: dict, names: list[str]) -> None:
    head = " ".join(f"{n:>8}" for n in names)
    print(f"    {'category':<10} runs | one-step NRMSE {head} | free-run NRMSE {head}")
    for cat, e in ev["categories"].items():
        one = " ".join(pct(e["one_step"][n]) for n in names)
        free = " ".join(pct(e["free_run"][n]) for n in names)
        print(f"    {cat:<10} {e['runs']:>4} | {'':14} {one} | {'':14} {free}")
    print(f"    worst free-run NRMSE: all held-out runs {pct(ev['worst_free_run'])}, "
          f"limiter runs {pct(ev['worst_free_run_limiters'])} (horizon {ev['horizon_s']:.2f} s)")


def bench_scenario(name: str, args) -> None:
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    excitation = dataclasses.replace(s.excitation, duration=args.duration or s.excitation.duration,
                                     runs_per_category=args.runs_per_category
                                     or s.excitation.runs_per_category)
    cache = CACHE / f"{name}-{excitation.duration:g}s-{excitation.runs_per_category}"
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BalanceWarning)
        rec = record_excitation(s.plant, excitation, cache / "recording.npz", seed=s.seed,
                                scenario_hash=s.hash, progress=False)
    t_rec = time.perf_counter() - t0
    pairs = make_pairs(rec, mode=s.imitator.mode, test_fraction=excitation.test_fraction, seed=s.seed)
    n_sat = len({lim.variable for lim in s.plant.limiters})
    n_lin = len(s.plant.states) - n_sat
    meta = {"ts": s.plant.ts, "scenario_hash": s.hash, "seed": s.seed,
            "limiters": rec.meta.get("limiters", [])}
    names = list(rec.state_names)
    cats = sorted({rec.runs[i].category for i in pairs.test_runs})
    print(f"== {name}: {len(rec.runs)} runs of {excitation.duration} s ({t_rec:.1f} s to record or "
          f"load), {len(pairs.x_train)} training / {len(pairs.x_test)} test pairs, held-out runs "
          f"{len(pairs.test_runs)} ({', '.join(cats)}), n_sat={n_sat} n_lin={n_lin}")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        res = train_imitator(pairs, s.imitator, n_sat=n_sat, n_lin=n_lin, out_dir=tmp / "stage",
                             seed=s.seed, meta=meta, progress=False, resume=False)
        t_train = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = evaluate_imitator(res.model, rec, pairs.test_runs)
        t_eval = time.perf_counter() - t0
        t0 = time.perf_counter()
        plot_fidelity(res.model, rec, pairs.test_runs, tmp / "stage")
        t_plot = time.perf_counter() - t0
        t0 = time.perf_counter()
        onnx_path = export_imitator(res.model, tmp / "stage" / "imitator.onnx")
        t_export = time.perf_counter() - t0
        check = read_network_metadata(onnx_path).check
        m = res.metrics
        print(f"  scenario imitator {m['structure']} ({m['parameters']} parameters, start "
              f"{m['init']}): {m['epochs']} epochs ({m['stop_reason']}, best {m['best_epoch']}), "
              f"L-BFGS rounds kept {m['lbfgs_rounds']}, test loss {m['test_loss']:.3g}")
        print(f"  stage time: train {t_train:.1f} s + evaluate {t_eval:.1f} s + plots {t_plot:.1f} s "
              f"+ ONNX export {t_export:.1f} s = {t_train + t_eval + t_plot + t_export:.1f} s")
        print(f"  ONNX parity ({check['dtype']}): max relative column error {check['max_error']:.2g} "
              f"over {check['n']} draws (tolerance {check['tolerance']:.0e})")
        print("  fidelity on held-out runs:")
        print_fidelity(ev, names)

        if args.variants:
            print(f"  design choices on {m['structure']} (same data, seed {s.seed}):")
            print(f"    {'target':<10} {'start':<11} {'test loss':>10} {'worst 1-step':>13} "
                  f"{'free, limiter runs':>19} {'free, all':>10} {'time':>7}")
            for residual in (True, False):
                for init in ("structured", "random"):
                    t0 = time.perf_counter()
                    r = train_imitator(pairs, s.imitator, n_sat=n_sat, n_lin=n_lin,
                                       out_dir=tmp / f"v-{residual}-{init}", seed=s.seed, meta=meta,
                                       progress=False, resume=False, residual=residual, init=init)
                    dt = time.perf_counter() - t0
                    e = evaluate_imitator(r.model, rec, pairs.test_runs)
                    print(f"    {'increment' if residual else 'absolute':<10} {init:<11} "
                          f"{r.metrics['test_loss']:>10.3g} {pct(e['worst_one_step']):>13} "
                          f"{pct(e['worst_free_run_limiters']):>19} {pct(e['worst_free_run']):>10} "
                          f"{dt:>6.1f}s")

        t0 = time.perf_counter()
        search = search_structure(pairs, dataclasses.replace(s.imitator, hidden=()), n_sat=n_sat,
                                  n_lin=n_lin, out_dir=tmp / "search", target=args.target,
                                  recording=rec, seed=s.seed, meta=meta, steps=args.steps,
                                  progress=False)
        t_search = time.perf_counter() - t0
        print(f"  structure search from eq. 7 (target: {search.criterion} <= {pct(args.target)}), "
              f"{t_search:.1f} s:")
        print(f"    {'structure':<18} {'params':>6} {'epochs':>6} {'test loss':>10} {'1-step pool':>11} "
              f"{'free, limiter':>13} {'free, all':>10} {'train':>7}  meets")
        for row in search.table:
            print(f"    {row['structure']:<18} {row['parameters']:>6} {row['epochs']:>6} "
                  f"{row['test_loss']:>10.3g} {pct(row['one_step_nrmse_max']):>11} "
                  f"{pct(row['free_run_nrmse_limiters']):>13} {pct(row['free_run_nrmse_max']):>10} "
                  f"{row['train_time_s']:>6.1f}s  {'yes' if row['meets'] else 'no'}")
        chosen = search.result.metrics["structure"]
        print(f"    -> {'first structure meeting the target' if search.met else 'target not met; best'}: "
              f"{chosen}")


def bench_epoch_cost(recording: str, epochs: int) -> None:
    """The trainer's Adam epoch against the loop it replaced, same model start and data."""
    import copy

    from cosim.recording import load_recording
    from cosim.training import imitator as im
    from cosim.training.initial_weights import revive_dead_relus

    s = load_scenario(ROOT / "scenarios" / "hydraulic_drive.toml")
    rec = load_recording(recording)
    pairs = make_pairs(rec, mode=s.imitator.mode, test_fraction=s.excitation.test_fraction, seed=s.seed)
    cfg = dataclasses.replace(s.imitator, hidden=(24,), search=False)
    n_sat = len(s.plant.limiters)
    meta = {"limiters": rec.meta.get("limiters", [])}
    plan = im._plan_training(pairs, cfg, "structured", None, n_sat, len(s.plant.states) - n_sat, 0, meta)
    model, data, structured = im._start_model(pairs, cfg, plan, 0, meta)

    def legacy(run):
        # the loop before issue 15: normalization per batch, per-tensor Adam, revival each epoch
        d, m = run.data, run.model
        perm = torch.randperm(len(d.s), generator=torch.Generator().manual_seed(run.epoch))
        batch = cfg.batch_size
        for i in range(0, len(d.s), batch):
            idx = perm[i:i + batch]
            run.opt.zero_grad(set_to_none=True)
            loss = ((m.normalized(d.s[idx], d.u[idx]) - d.t[idx]) ** 2).mean()
            loss.backward()
            run.opt.step()
            loss.item()
        revive_dead_relus(m, run.opt, d.s, d.u, torch.Generator().manual_seed(run.epoch + 7))
        with torch.no_grad():
            ((m.normalized(d.s_te, d.u_te) - d.t_te) ** 2).mean().item()
        run.epoch += 1

    timing = {}
    for label in ("before", "trainer", "before ", "trainer "):
        run = im._AdamRun(copy.deepcopy(model), cfg, plan, data, 0, structured)
        if label.strip() == "before":
            run.opt = torch.optim.Adam(run.model.parameters(), lr=cfg.learning_rate, foreach=False)
        step = (lambda r=run: legacy(r)) if label.strip() == "before" else run.run_epoch
        step()
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(epochs):
            step()
        timing.setdefault(label.strip(), []).append(((time.perf_counter() - w0) / epochs,
                                                     (time.process_time() - c0) / epochs))
    print(f"imitator epoch, {plan.structure.describe()}, {len(data.z)} training pairs in batches of "
          f"{cfg.batch_size}, {len(data.z_te)} test pairs, torch threads {torch.get_num_threads()}:")
    best = {k: (min(w for w, _ in v), min(c for _, c in v)) for k, v in timing.items()}
    for k, (w, c) in best.items():
        print(f"  {k:8s} {c:6.3f} s CPU, {w:6.3f} s wall per epoch (best of 2 x {epochs})")
    print(f"  ratio before / trainer: {best['before'][1] / best['trainer'][1]:.2f} CPU, "
          f"{best['before'][0] / best['trainer'][0]:.2f} wall")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epoch-cost", metavar="RECORDING", default="",
                        help="only time the Adam epoch on this recording, trainer vs before")
    parser.add_argument("--epochs", type=int, default=5, help="epochs per variant (--epoch-cost)")
    parser.add_argument("--plant", action="append", choices=("hydraulic_drive", "saturation_link"),
                        help="scenario(s) to bench (default: both)")
    parser.add_argument("--duration", type=float, default=5.0,
                        help="s per excitation run, so the free run lasts as long (0: the scenario's)")
    parser.add_argument("--runs-per-category", type=int, default=0,
                        help="excitation runs per category (0: the scenario's)")
    parser.add_argument("--steps", type=int, default=4, help="growth steps of the structure search")
    parser.add_argument("--target", type=float, default=0.01, help="free-run NRMSE requirement")
    parser.add_argument("--no-variants", dest="variants", action="store_false",
                        help="skip the increment/absolute x structured/random comparison")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.epoch_cost:
        bench_epoch_cost(args.epoch_cost, args.epochs)
        return
    for name in args.plant or ("saturation_link", "hydraulic_drive"):
        bench_scenario(name, args)


if __name__ == "__main__":
    main()
