"""Byte-reproducibility of a whole run: the scenario (default the main one,
scenarios/hydraulic_drive.toml) runs twice from scratch, each time in a fresh process, its own
folder and its own ``COSIM_CACHE`` (so the plant FMU is built anew too), and every artifact of
both runs is hashed.

    python bench/reproducibility.py [scenarios/hydraulic_drive.toml] [--keep DIR]

Prints the sha256 of every file of both run folders (and of the plant FMUs each cache built),
side by side, then the files that differ or exist in one run only; the exit status is 1 when any
does. Same scenario and seed must give the same bytes (issue 16): timings live only in the
manifests' timing fields, which are not artifacts of their own but are part of ``manifest.json``
files, so those are compared with their timing fields removed and listed separately. Each run
takes a few minutes (the whole pipeline); wall seconds per run are printed (noisy on a shared
machine).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Fields of a stage manifest that say when and how long, never what (cosim/stages.py).
_TIMING_FIELDS = ("started", "finished", "wall_s", "seconds", "timing")
# ... and the stage summaries' own durations (the imitator's and controller's ``train_time_s``,
# the certify stage's ``certify_wall_s``): the manifest is where timings belong, never an artifact.
_TIMING_SUFFIXES = ("wall_s", "time_s")


def _is_timing(key: str) -> bool:
    return key in _TIMING_FIELDS or key.endswith(_TIMING_SUFFIXES)


def _run(scenario: Path, folder: Path) -> float:
    """``cosim run`` of ``scenario`` in ``folder`` (cwd and output), cache under it; wall s."""
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "COSIM_CACHE": str(folder / "cache"), "MPLBACKEND": "Agg"}
    code = ("import sys; from cosim.cli import main; "
            f"sys.exit(main(['run', {str(scenario)!r}, '--output', {str(folder / 'runs')!r}]))")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], cwd=folder, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"run in {folder} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall


def _without_timing(data):
    if isinstance(data, dict):
        return {k: _without_timing(v) for k, v in data.items() if not _is_timing(k)}
    if isinstance(data, list):
        return [_without_timing(v) for v in data]
    return data


def _digests(folder: Path) -> dict[str, tuple[str, str]]:
    """relative path -> (sha256 of the bytes, sha256 with a manifest's timing fields removed)."""
    out = {}
    roots = [(folder / "runs", ""), (folder / "cache", "cache/")]
    for root, prefix in roots:
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            rel = prefix + str(path.relative_to(root))
            if prefix and path.suffix != ".fmu":
                continue  # of the cache, only the FMUs are artifacts (the rest is compiled code)
            data = path.read_bytes()
            raw = hashlib.sha256(data).hexdigest()
            semantic = raw
            if path.name == "manifest.json":
                text = json.dumps(_without_timing(json.loads(data)), sort_keys=True)
                semantic = hashlib.sha256(text.encode()).hexdigest()
            out[rel] = (raw, semantic)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios/hydraulic_drive.toml"))
    parser.add_argument("--keep", help="folder for both runs (default: a temporary one, removed)")
    args = parser.parse_args()
    scenario = Path(args.scenario).resolve()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="cosim-repro-"))
    walls = [_run(scenario, base / name) for name in ("a", "b")]
    a, b = _digests(base / "a"), _digests(base / "b")
    width = max(len(k) for k in {*a, *b})
    print(f"{'artifact':<{width}}  {'sha256 run a':<16}  {'sha256 run b':<16}")
    differ, timing_only = [], []
    for rel in sorted({*a, *b}):
        ha, hb = a.get(rel, ("-", "-")), b.get(rel, ("-", "-"))
        mark = ""
        if ha[0] != hb[0]:
            if ha[1] == hb[1]:
                timing_only.append(rel)
                mark = "  (timing fields only)"
            else:
                differ.append(rel)
                mark = "  DIFFERS"
        print(f"{rel:<{width}}  {ha[0][:16]:<16}  {hb[0][:16]:<16}{mark}")
    print(f"\n{len(a)} artifacts in run a, {len(b)} in run b; wall {walls[0]:.0f} s and "
          f"{walls[1]:.0f} s (shared machine: noisy)")
    print(f"manifests differing in their timing fields only: {len(timing_only)}")
    print(f"artifacts that differ: {len(differ)}" + (f": {', '.join(differ)}" if differ else ""))
    if not args.keep:
        import shutil

        shutil.rmtree(base, ignore_errors=True)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
