"""The order test on the linear regime of an output-feedback plant: the least-squares ARX model of
order n (the delay-mode imitator's linear part, ``imitator.skip``) fitted on the training runs that
reach no limiter, run free over the held-out runs that reach none, its worst error in units of
each run's own output range.

Why this figure picks the order: without limits the object is linear, and a linear object of
order n_x sampled with a held input is exactly an ARX model of order n_x (paper: the order of the
object determines the number of delays); a shorter window leaves a structural error. On the
HydraulicDrive (phi of four states) the worst held-out figure is 1.96, 3.50, 0.68 for n = 1..3
and 3e-11 (rounding) for n = 4. A free-run figure of the whole imitator over whole runs with
limits tells the orders apart far less (n = 3 0.015, n = 4 0.016 after the same fine-tuning):
there the error is the integrating output's drift across limiter events, which grows over the
run whatever the order. Each run's own range is the yardstick, not the recording's: runs without
limits move phi by a few rad (median 4.6 rad) against the 549 rad of the slow cradle sweeps.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cosim.errors import DatasetError

__all__ = ["LINEAR_CATEGORY", "linear_order_error"]

LINEAR_CATEGORY = "none"  # the recording's category of the runs that reach no limiter


def _features(y: np.ndarray, u: np.ndarray, k: int, n: int, difference: bool) -> np.ndarray:
    """The window at sample k: y's history (its n - 1 differences with ``difference``, else its n
    samples), u[k] .. u[k-n+1] and a constant."""
    if difference:
        ys = [y[k - j] - y[k - j - 1] for j in range(n - 1)]
    else:
        ys = [y[k - j] for j in range(n)]
    return np.concatenate([*ys, *(u[k - j] for j in range(n)), [1.0]])


def linear_order_error(recording, train_runs: Sequence[int], test_runs: Sequence[int],
                       order: int, *, difference: bool = True) -> dict:
    """The ARX model of ``order`` (the increment y[k+1] - y[k] from the window, least squares over
    the training runs of category ``LINEAR_CATEGORY``) run free from the first window of each
    held-out run of that category with its recorded inputs. Returns ``{"worst", "runs"}``: the
    largest per-run RMS error over the free run divided by that run's range of the output
    (per output, the largest), and how many held-out runs it judged."""
    n = int(order)
    if n < 1:
        raise DatasetError(f"the order must be at least 1, got {order}")
    train = [recording.runs[i] for i in train_runs if recording.runs[i].category == LINEAR_CATEGORY]
    test = [recording.runs[i] for i in test_runs if recording.runs[i].category == LINEAR_CATEGORY]
    if not test:
        raise DatasetError(f"no held-out run of category {LINEAR_CATEGORY!r} (no limiter "
                           "reached) to judge the order on")
    rows, targets = [], []
    for r in train:
        y, u = np.asarray(r.y, dtype=float), np.asarray(r.u, dtype=float)
        for k in range(n - 1, len(u)):
            rows.append(_features(y, u, k, n, difference))
            targets.append(y[k + 1] - y[k])
    if not rows or len(rows) <= 2 * len(rows[0]):
        raise DatasetError(f"too few samples of runs of category {LINEAR_CATEGORY!r} to fit the "
                           f"linear model of order {n} ({len(rows)})")
    coef, *_ = np.linalg.lstsq(np.array(rows), np.array(targets), rcond=None)
    worst = 0.0
    for r in test:
        y, u = np.asarray(r.y, dtype=float), np.asarray(r.u, dtype=float)
        pred = y.copy()  # the first window recorded, the rest overwritten by the free run
        for k in range(n - 1, len(u)):
            pred[k + 1] = pred[k] + _features(pred, u, k, n, difference) @ coef
        error = np.sqrt(((pred[n:] - y[n:]) ** 2).mean(axis=0))
        span = np.ptp(y, axis=0)
        worst = max(worst, float((error / np.where(span > 0, span, 1.0)).max()))
    return {"worst": worst, "runs": len(test)}
