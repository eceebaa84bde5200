"""Progress bars for a person at a terminal, and silence in a log.

Every progress bar of cosim (recording, training, closed loops, sweeps, co-simulation) is a
``tqdm`` made by ``progress_bar``. A bar redraws itself with carriage returns several times a
second: on a terminal that is one line, in a log file (stderr redirected, CI, a batch job) it is
one ever longer line of thousands of redraws. So a bar is shown only when it is asked for and
stderr is a terminal; elsewhere it is disabled (the stage notes of ``cosim run`` still say what
runs). ``COSIM_PROGRESS=1`` shows bars in a log anyway, redrawn at most once a minute;
``COSIM_PROGRESS=0`` hides them on a terminal too.
"""

from __future__ import annotations

import os
import sys

__all__ = ["progress_bar", "show_progress"]

# redraws in a log when forced (COSIM_PROGRESS=1 without a terminal): one line a minute at most
LOG_INTERVAL_S = 60.0


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def show_progress(wanted: bool, stream=None) -> bool:
    """Whether a bar the caller ``wanted`` is shown on ``stream`` (default stderr)."""
    forced = os.environ.get("COSIM_PROGRESS", "").strip()
    if forced == "0":
        return False
    if forced == "1":
        return bool(wanted)
    return bool(wanted) and _is_terminal(sys.stderr if stream is None else stream)


def progress_bar(iterable=None, *, progress: bool, **kwargs):
    """A ``tqdm`` over ``iterable`` (or of ``total=``), shown per ``show_progress(progress)``;
    other keywords go to tqdm (``desc``, ``unit``, ``total``, ``initial``, ``leave``)."""
    from tqdm import tqdm

    stream = kwargs.get("file") or sys.stderr
    shown = show_progress(progress, stream)
    if shown and not _is_terminal(stream):
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        kwargs.setdefault("maxinterval", LOG_INTERVAL_S)
        kwargs.setdefault("ascii", True)
    return tqdm(iterable, disable=not shown, **kwargs)
