"""Issue 16: the certificate's MILPs give the same outcome at any machine load.

    python bench/certificate_load.py [scenarios/hydraulic_drive.toml] [--run-dir DIR]
                                     [--node-limit 200] [--hogs 4] [--bisections 2]

Reads the trained imitator and controller of a finished run (``cosim run
scenarios/hydraulic_drive.toml --output /tmp/hd_cert`` once; ``--run-dir`` defaults to
/tmp/hd_cert/hydraulic_drive) and certifies their loop with the MILP extension forced (the main
scenario skips it, its plant error already bounding the set), twice: on the machine as it is,
then with ``--hogs`` busy processes competing for the cores. Each MILP is bounded by
``--node-limit`` nodes (the work limit) with the time limit far away (the safety). Prints every
level check of both runs (level, status, nodes, bound, wall time) and whether the certificates,
wall times left out, are identical. The baseline in the same process is the same search bounded
by a wall-clock limit instead (the median wall time of the node-limited checks): its outcomes
follow the load.
"""

from __future__ import annotations

import json
import multiprocessing
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trained_run import run_parser  # noqa: E402 (the bench folder is on sys.path)


def _spin(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def _certify(loop, scale, s, *, node_limit: int, time_limit: float, bisections: int, hogs: int):
    from cosim.certificate import certify_loop

    stop = multiprocessing.Event()
    procs = [multiprocessing.Process(target=_spin, args=(stop,), daemon=True) for _ in range(hogs)]
    for p in procs:
        p.start()
    try:
        t0 = time.perf_counter()
        cert = certify_loop(loop, scale=scale, margin=s.certificate.margin, grid=s.certificate.grid,
                            bisections=bisections, node_limit=node_limit, time_limit=time_limit,
                            c_max_factor=s.certificate.c_max_factor, workers=1)
        return cert, time.perf_counter() - t0
    finally:
        stop.set()
        for p in procs:
            p.join()


def _without_wall(cert) -> str:
    doc = cert.to_dict()
    doc.pop("wall_s")
    for ch in doc["checks"]:
        ch.pop("wall_s")
    return json.dumps(doc, sort_keys=True, default=str)


def _print(label: str, cert, wall: float) -> None:
    print(f"{label}: c = {cert.c:.6g} (c0 {cert.c0:.6g}), {len(cert.checks)} MILPs, {wall:.1f} s")
    for ch in cert.checks:
        print(f"    level {ch.c:11.5g}  {ch.status:14s} nodes {ch.nodes:6d}  bound {ch.bound:11.4g}"
              f"  stopped {ch.stopped or '-':10s} {ch.wall_s:6.1f} s")


def main() -> int:
    parser = run_parser(__doc__)
    parser.add_argument("--node-limit", type=int, default=200)
    parser.add_argument("--hogs", type=int, default=4)
    parser.add_argument("--bisections", type=int, default=2)
    args = parser.parse_args()

    import numpy as np

    from trained_run import load_trained_run

    run = load_trained_run(args.scenario, args.run_dir)
    s, loop, scale = run.scenario, run.loop, run.controller.state_scale.numpy()
    common = dict(bisections=args.bisections)
    quiet, t_quiet = _certify(loop, scale, s, node_limit=args.node_limit, time_limit=1e4, hogs=0,
                              **common)
    _print("node limit, machine as it is", quiet, t_quiet)
    loaded, t_loaded = _certify(loop, scale, s, node_limit=args.node_limit, time_limit=1e4,
                                hogs=args.hogs, **common)
    _print(f"node limit, {args.hogs} busy processes beside it", loaded, t_loaded)
    same = _without_wall(quiet) == _without_wall(loaded)
    print(f"node-limited certificates identical (wall times left out): {same}; "
          f"wall time loaded / as is = {t_loaded / t_quiet:.2f}")

    budget = float(np.median([ch.wall_s for ch in quiet.checks])) if quiet.checks else 1.0
    timed = [_certify(loop, scale, s, node_limit=10**9, time_limit=budget, hogs=h, **common)
             for h in (0, args.hogs)]
    for h, (cert, wall) in zip((0, args.hogs), timed):
        _print(f"baseline: time limit {budget:.1f} s, {h} busy processes", cert, wall)
    nodes = [[ch.nodes for ch in cert.checks] for cert, _ in timed]
    print(f"time-limited: nodes per MILP as is {nodes[0]} vs loaded {nodes[1]}; certificates "
          f"identical: {_without_wall(timed[0][0]) == _without_wall(timed[1][0])}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
