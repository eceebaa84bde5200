"""Source FMUs of a third party through cosim: the Modelica Reference-FMUs (not a dependency;
github.com/modelica/Reference-FMUs) packed as source-only FMUs the way their CMake build packs
them (modelDescription.xml, sources/ with the model, the shared FMI glue and, for FMI 2.0,
``all.c`` listed in <SourceFiles>; for FMI 3.0 ``sources/buildDescription.xml``), no binary.

    python bench/source_fmu.py /path/to/Reference-FMUs [--models Dahlquist VanDerPol ...]

For each model and FMI version: cosim builds the binary (``cosim.source_fmu``, seconds printed),
runs it in a ``CoSimSession`` over the model's default experiment with its default step and
compares every output column of the model's committed reference ``<Model>_out.csv`` (made by
the Reference-FMUs' own importer) at the reference's time points: the largest deviation as a
fraction of the column's range. The FMU is built twice in two caches: the sha256 must agree.
Exit 1 when a build fails, the hashes differ or a deviation exceeds ``LIMIT``.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import sys
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np

# The Reference-FMUs' references come from fmusim with the same fixed-step solvers the FMUs
# carry; at their own output points CS must reproduce them up to the CSV's printed digits.
LIMIT = 1e-6
# Stair is left out: it fails its last steps on purpose ("counter cannot be incremented for values
# >= 10"), which a CoSimSession reports as the error it is.
MODELS = ("BouncingBall", "Dahlquist", "Feedthrough", "VanDerPol", "Resource")
_ALL_C = ('#define FMI_VERSION 2\n\n#include "fmi2Functions.c"\n#include "model.c"\n'
          '#include "cosimulation.c"\n')


def pack_source_fmu(root: Path, model: str, fmi_version: int, out: Path) -> Path:
    """A source-only FMU of ``model`` as the Reference-FMUs' CMakeLists.txt packs it."""
    entries = {"modelDescription.xml": (root / model / f"FMI{fmi_version}.xml").read_bytes()}
    for name in ("config.h", "model.c"):
        entries[f"sources/{name}"] = (root / model / name).read_bytes()
    for name in ("model.h", "cosimulation.h"):
        entries[f"sources/{name}"] = (root / "include" / name).read_bytes()
    for name in (f"fmi{fmi_version}Functions.c", "cosimulation.c"):
        entries[f"sources/{name}"] = (root / "src" / name).read_bytes()
    if fmi_version == 2:
        entries["sources/all.c"] = _ALL_C.encode()
    else:
        entries["sources/buildDescription.xml"] = (root / model / "buildDescription.xml").read_bytes()
    if (root / model / "y.txt").is_file():
        entries["resources/y.txt"] = (root / model / "y.txt").read_bytes()
    with zipfile.ZipFile(out, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return out


def _reference(root: Path, model: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(times, column names, values) of ``<Model>_out.csv``; at a time listed twice (an event)
    the row after it."""
    with open(root / model / f"{model}_out.csv", newline="") as f:
        rows = list(csv.reader(f))
    names, data = rows[0][1:], {}
    for row in rows[1:]:
        data[float(row[0])] = row[1:]
    times = np.array(sorted(data))
    return times, names, [data[t] for t in times]


def compare(fmu: Path, root: Path, model: str) -> tuple[float, int, list[str]]:
    """(largest deviation / column range, points compared, columns) of a CS run of ``fmu``."""
    from cosim.fmu import CoSimSession, read_model

    info = read_model(fmu)
    times, names, rows = _reference(root, model)
    stop = float(info.raw.defaultExperiment.stopTime or times[-1])
    ts = info.default_step or float(np.min(np.diff(times)))
    columns = [n for n in names if n in info.variables
               and info.variables[n].type in ("Real", "Float64", "Float32", "Integer", "Int32",
                                              "Int64", "Boolean", "Enumeration")]
    steps = int(round(stop / ts))
    with CoSimSession(fmu, [], columns, ts, instance_name=model) as session:
        Y = session.simulate(np.zeros((steps, 0)))
    grid = np.arange(steps + 1) * ts
    worst, compared = 0.0, 0
    for j, name in enumerate(columns):
        col = names.index(name)
        ref = np.array([float(r[col]) if r[col] not in ("true", "false") else float(r[col] == "true")
                        for r in rows])
        scale = max(float(np.ptp(ref)), 1e-12)
        for t, want in zip(times, ref):
            k = int(round(t / ts))
            if k <= steps and abs(grid[k] - t) <= 1e-9 * max(1.0, t):
                worst = max(worst, abs(Y[k, j] - want) / scale)
                compared += 1
    return worst, compared, columns


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reference_fmus", help="a checkout of github.com/modelica/Reference-FMUs")
    parser.add_argument("--models", nargs="*", default=list(MODELS))
    args = parser.parse_args()
    root = Path(args.reference_fmus)
    from cosim.source_fmu import plan_source_build, build_from_sources

    failed = 0
    with tempfile.TemporaryDirectory(prefix="cosim-source-fmus-") as tmp:
        print(f"{'model':<14}{'FMI':>4}{'build s':>9}{'same sha256':>13}{'points':>8}"
              f"{'max dev / range':>17}  columns")
        for model in args.models:
            for version in (2, 3):
                fmu = pack_source_fmu(root, model, version, Path(tmp) / f"{model}-fmi{version}.fmu")
                digests, seconds = [], 0.0
                try:
                    for cache in ("a", "b"):
                        t0 = time.perf_counter()
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            built = build_from_sources(plan_source_build(fmu),
                                                       Path(tmp) / f"cache-{cache}")
                        seconds = time.perf_counter() - t0
                        digests.append(hashlib.sha256(built.read_bytes()).hexdigest())
                    worst, points, columns = compare(built, root, model)
                except Exception as err:  # a bench reports every model, also after a failure
                    print(f"{model:<14}{version:>4}  FAILED: {err}")
                    failed += 1
                    continue
                same = digests[0] == digests[1]
                failed += (not same) + (worst > LIMIT)
                print(f"{model:<14}{version:>4}{seconds:>9.2f}{str(same):>13}{points:>8}"
                      f"{worst:>17.2e}  {', '.join(columns)}")
    print(f"limit {LIMIT:g} of each column's range; build seconds on a shared machine (noisy)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
