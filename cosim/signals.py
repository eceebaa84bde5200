"""Excitation signals (paper section 4, item 1): sines and meanders, and ladders of them.

A signal is sampled for zero-order hold at the sample period ``ts``: ``u[k]`` is the value at
``t[k] = k ts`` and is held over [t[k], t[k+1]). A signal of ``duration`` s has
``N = round(duration / ts)`` samples, matching a run of N steps (docs/design.md).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["SIGNAL_KINDS", "ZERO_MEAN_KINDS", "SignalSpec", "sine", "meander", "centered_meander",
           "doublets", "count_samples", "make_ladder"]

SIGNAL_KINDS = ("sine", "meander", "centered_meander", "doublets")
# Designs whose integral returns to zero within each period: an integrating plant (a position
# behind a stop) stays about its start instead of drifting into the stop.
ZERO_MEAN_KINDS = ("centered_meander", "doublets")

# Slack when locating a sample on the meander's half-period grid: k * ts * f is computed in
# floating point, and a sample that falls exactly on a switching instant must take the new level
# whatever the rounding (e.g. 250 * 0.01 * 0.2 = 0.5000000000000001).
_EDGE_SLACK = 1e-9


def count_samples(duration: float, ts: float) -> int:
    """Number of ZOH samples N = round(duration / ts) of a signal lasting ``duration`` s."""
    if ts <= 0:
        raise ValueError(f"sample period must be positive, got {ts!r}")
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration!r}")
    return int(round(duration / ts))


def _sample_times(duration: float, ts: float) -> np.ndarray:
    return np.arange(count_samples(duration, ts)) * ts


def sine(amplitude: float, frequency: float, offset: float, duration: float, ts: float) -> np.ndarray:
    """``offset + amplitude sin(2 pi frequency t)`` at t[k] = k ts; (N,) array, N = round(duration/ts).

    ``frequency`` in Hz, ``duration`` and ``ts`` in s, amplitude and offset in the input's unit.
    """
    t = _sample_times(duration, ts)
    return offset + amplitude * np.sin(2.0 * math.pi * frequency * t)


def meander(amplitude: float, frequency: float, offset: float, duration: float, ts: float) -> np.ndarray:
    """Square wave ``offset +- amplitude`` at t[k] = k ts; (N,) array, N = round(duration/ts).

    It starts at ``offset + amplitude`` (the sign of the sine of the same frequency) and switches
    at every half period ``m / (2 frequency)``; a sample on a switching instant takes the new level.
    """
    t = _sample_times(duration, ts)
    half_period_index = np.floor(2.0 * frequency * t + _EDGE_SLACK)
    sign = np.where(half_period_index % 2 == 0, 1.0, -1.0)
    return offset + amplitude * sign


def centered_meander(amplitude: float, frequency: float, offset: float, duration: float,
                     ts: float) -> np.ndarray:
    """The meander shifted by a quarter period: ``offset + amplitude`` over the first quarter
    period, then switching every half period, so that its integral swings symmetrically about
    its start value (+-amplitude / (4 frequency)) instead of about amplitude / (4 frequency)."""
    t = _sample_times(duration, ts)
    index = np.floor(2.0 * frequency * t + 0.5 + _EDGE_SLACK)
    return offset + amplitude * np.where(index % 2 == 0, 1.0, -1.0)


def doublets(amplitude: float, frequency: float, offset: float, duration: float,
             ts: float) -> np.ndarray:
    """Short pulse pairs once per period: ``offset + amplitude`` over the first eighth of each
    period, ``offset - amplitude`` over the second, ``offset`` for the rest; the integral of each
    pair is zero, so the plant comes back about where it was."""
    t = _sample_times(duration, ts)
    phase = np.floor(8.0 * frequency * t + _EDGE_SLACK) % 8
    return offset + amplitude * np.select([phase == 0, phase == 1], [1.0, -1.0], 0.0)


_SAMPLERS = {"sine": sine, "meander": meander, "centered_meander": centered_meander,
             "doublets": doublets}


@dataclass(frozen=True)
class SignalSpec:
    """One excitation signal: ``kind`` (``"sine"`` or ``"meander"``), amplitude and offset in the
    input's unit, frequency in Hz; ``input`` is the index of the plant input it drives; ``start``
    the plant state (n_x) the run starts from, empty for the FMU's start values."""

    kind: str
    amplitude: float
    frequency: float
    offset: float = 0.0
    input: int = 0
    start: tuple[float, ...] = ()

    def __post_init__(self):
        if self.kind not in _SAMPLERS:
            raise ValueError(f"unknown signal kind {self.kind!r}; one of {', '.join(SIGNAL_KINDS)}")
        if not self.frequency > 0:
            raise ValueError(f"frequency must be positive, got {self.frequency!r}")
        if self.amplitude < 0:
            raise ValueError(f"amplitude must not be negative, got {self.amplitude!r}")

    def sample(self, duration: float, ts: float) -> np.ndarray:
        """The ZOH samples, (N,) with N = round(duration / ts)."""
        return _SAMPLERS[self.kind](self.amplitude, self.frequency, self.offset, duration, ts)

    def to_dict(self) -> dict:
        """Plain JSON-able parameters (kind, amplitude, frequency, offset, input, and start when
        there is one)."""
        out = asdict(self)
        if self.start:
            out["start"] = list(self.start)
        else:
            del out["start"]
        return out

    @classmethod
    def from_dict(cls, table: dict) -> SignalSpec:
        """Inverse of ``to_dict``."""
        return cls(kind=str(table["kind"]), amplitude=float(table["amplitude"]),
                   frequency=float(table["frequency"]), offset=float(table.get("offset", 0.0)),
                   input=int(table.get("input", 0)),
                   start=tuple(float(v) for v in table.get("start", ())))


def make_ladder(
    kinds: tuple[str, ...] | list[str],
    amplitudes: tuple[float, ...] | list[float],
    frequencies: tuple[float, ...] | list[float],
    offsets: tuple[float, ...] | list[float] = (0.0,),
    *,
    inputs: tuple[int, ...] | list[int] = (0,),
    seed: int | None = None,
) -> list[SignalSpec]:
    """Every combination of kind x amplitude x frequency x offset x input, as ``SignalSpec``s.

    Without ``seed`` the order is the nested order of the arguments (kinds outermost); with a
    seed it is a random permutation drawn from ``numpy.random.default_rng(seed)``, the same for
    the same seed.
    """
    specs = [SignalSpec(kind, float(a), float(f), float(o), int(j))
             for kind, a, f, o, j in itertools.product(kinds, amplitudes, frequencies, offsets, inputs)]
    if seed is not None:
        order = np.random.default_rng(seed).permutation(len(specs))
        specs = [specs[i] for i in order]
    return specs
