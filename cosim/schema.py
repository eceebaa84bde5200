"""The scenario schema's rules: each numeric key's physical range, each string key's choices, and
the conversion of a TOML table into the frozen dataclasses of ``cosim.scenario``.

The dataclasses (fields, types, defaults, docs) are in ``cosim.scenario``; this module knows the
rules that the annotations alone cannot state, keyed by the dotted key path (``plant.ts``,
``baseline.q[]`` for each item of a list, ``sweep.spread_percent.*`` for each value of a table),
the checks of what values mean together (``check_measured``, ``check_reference``,
``check_meaning``: each raises a ``ScenarioError`` naming the key), and the two helpers both use: ``section_hash`` (a section's canonical hash, re-exported by
``cosim.scenario``) and ``nearest_state``.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import types
import typing
from typing import Any

from cosim.errors import ScenarioError

__all__ = ["RANGES", "CHOICES", "SIGNALS", "build_table", "range_text", "check_measured",
           "check_reference", "check_meaning", "nearest_state", "section_hash"]

_INTERNAL = {"path", "hash"}
CHOICES = {
    "plant.interface": ("cs", "me"),
    "plant.fmi_version": (2, 3),
    "excitation.interface": ("", "cs", "me"),
    "imitator.mode": ("state", "delay"),
    "imitator.search_criterion": ("free_run", "linear_free_run"),
    "imitator.dtype": ("float32", "float64"),
    "controller.mode": ("regulation", "tracking"),
    "controller.activation": ("leaky_relu", "relu", "tanh"),
    "controller.loss": ("itae", "iae", "mse"),
    "controller.warm_start": ("lqr", "none"),
    "controller.start": ("reconstruction", "warm_start"),
    "controller.reconstruction": ("window", "filter"),
    "controller.robust_loss": ("mean", "quantile"),
    "baseline.linear_model": ("auto", "linearize", "identify", "given"),
    "excitation.zero_mean": ("auto", "always", "never"),
    "sweep.initial": ("random", "test_case"),
    "export.fmi_version": (2, 3),
}
SIGNALS = ("sine", "meander", "centered_meander", "doublets")

# The physical range of every numeric key: (low, high, low included, high included), None for no
# bound; a list key ("x[]") bounds each item, a table key ("x.*") each value. Units as the schema
# docstrings give them. Cross-field bounds (step_size <= ts, frequencies below the Nyquist limit
# 1 / (2 ts), min below max, offsets inside the actuator limits) are in _check.
RANGES: dict[str, tuple[float | None, float | None, bool, bool]] = {
    "seed": (0, 2**32 - 1, True, True),
    "plant.ts": (0.0, 3600.0, False, True),
    "plant.step_size": (0.0, None, True, False),
    "excitation.frequencies[]": (0.0, None, False, False),
    "excitation.amplitudes[]": (0.0, None, False, False),
    "excitation.duration": (0.0, 1e6, False, True),
    "excitation.runs_per_category": (1, 100_000, True, True),
    "excitation.workers": (1, 1024, True, True),
    "excitation.test_fraction": (0.0, 1.0, False, False),
    "excitation.closed_loop_runs": (0, 100_000, True, True),
    "excitation.closed_loop_dither": (0.0, None, True, False),
    "imitator.hidden[]": (1, 100_000, True, True),
    "imitator.linear": (0, 100_000, True, True),
    "imitator.epochs": (1, 10_000_000, True, True),
    "imitator.batch_size": (1, None, True, False),
    "imitator.learning_rate": (0.0, 10.0, False, True),
    "imitator.target_loss": (0.0, None, True, False),
    "imitator.patience": (1, None, True, False),
    "imitator.search_steps": (0, 100, True, True),
    "imitator.search_from": (0, 100, True, True),
    "imitator.order": (0, 100, True, True),
    "imitator.search_target": (0.0, 1.0, False, True),
    "imitator.free_run_steps": (0, 100_000, True, True),
    "imitator.free_run_iterations": (1, 10_000_000, True, True),
    "imitator.free_run_whole_iterations": (0, 10_000_000, True, True),
    "controller.hidden[]": (1, 100_000, True, True),
    "controller.certificate_weight": (0.0, None, True, False),
    "certificate.margin": (0.0, 1.0, False, False),
    "certificate.grid": (2, None, True, False),
    "certificate.bisections": (0, None, True, False),
    "certificate.node_limit": (1, None, True, False),
    "certificate.time_limit": (0.0, None, False, False),
    "certificate.c_max_factor": (1.0, None, True, False),
    "certificate.n_error": (2, None, True, False),
    "certificate.safety": (1.0, None, True, False),
    "certificate.n_boundary": (1, None, True, False),
    "certificate.duration": (0.0, None, True, False),
    "certificate.tolerance": (0.0, 1.0, False, False),
    "controller.effort_weight": (0.0, None, True, False),
    "controller.horizon": (0.0, 1e6, False, True),
    "controller.n_train": (1, 10_000_000, True, True),
    "controller.n_holdout": (1, 10_000_000, True, True),
    "controller.epochs": (1, 10_000_000, True, True),
    "controller.batch_size": (1, None, True, False),
    "controller.learning_rate": (0.0, 10.0, False, True),
    "controller.terminal_weight": (0.0, None, True, False),
    "controller.grad_clip": (0.0, None, True, False),
    "controller.model_spread": (0.0, 1.0, True, False),
    "controller.soft_band": (0.0, None, True, False),
    "controller.soft_band_relative": (0.0, 1.0, True, False),
    "controller.overshoot_weight": (0.0, None, True, False),
    "controller.local_radius": (0.0, 1.0, True, False),
    "controller.rest_radius": (0.0, None, True, False),
    "controller.start_epochs": (1, 10_000_000, True, True),
    "controller.start_learning_rate": (0.0, 10.0, False, True),
    "controller.robust_variants": (1, 10_000, True, True),
    "controller.robust_quantile": (0.0, 1.0, False, True),
    "controller.robust_epochs": (0, 10_000_000, True, True),
    "controller.robust_corners": (0, 1024, True, True),
    "controller.robust_lqr_weight": (0.0, None, True, False),
    "controller.robust_radius_weight": (0.0, None, True, False),
    "baseline.q[]": (0.0, None, True, False),
    "baseline.r[]": (0.0, None, False, False),
    "baseline.state_max[]": (0.0, None, False, False),
    "baseline.input_max[]": (0.0, None, False, False),
    "validation.duration": (0.0, 1e6, False, True),
    "validation.bands[]": (0.0, 1.0, False, False),
    "validation.n_random": (0, 10_000_000, True, True),
    "validation.reference.times[]": (0.0, 1e6, True, True),
    "validation.reference.sine_amplitude": (0.0, None, True, False),
    "validation.reference.sine_frequency": (0.0, 1e3, True, True),
    "validation.reference.sine_start": (0.0, 1e6, True, True),
    "validation.reference.duration": (0.0, 1e6, True, True),
    "validation.reference.n_sequences": (0, 100_000, True, True),
    "validation.reference.sequence_steps": (1, 1000, True, True),
    "validation.reference.step_interval": (0.0, 1e6, False, True),
    "validation.reference.step_min": (0.0, None, True, False),
    "validation.reference.step_max": (0.0, None, True, False),
    "sweep.n_variations": (1, 100_000_000, True, True),
    "sweep.spread_percent.*": (0.0, 100.0, True, False),
    "sweep.duration": (0.0, 1e6, True, True),
    "sweep.workers": (1, 1024, True, True),
    "sweep.chunk_size": (1, 1_000_000, True, True),
    "sweep.retries": (0, 100, True, True),
    "aggregation.rounds": (1, 100, True, True),
    "aggregation.runs": (1, 100_000, True, True),
    "aggregation.eval_runs": (1, 100_000, True, True),
    "aggregation.dither": (0.0, 1.0, True, True),
    "aggregation.dither_hold": (0.0, 1e6, False, True),
    "aggregation.duration": (0.0, 1e6, True, True),
    "aggregation.tolerance": (0.0, 1.0, True, False),
    "aggregation.imitator_epochs": (0, 10_000_000, True, True),
    "aggregation.controller_epochs": (0, 10_000_000, True, True),
    "aggregation.rate_factor": (0.0, 10.0, False, True),
}
def range_text(bounds: tuple) -> str:
    low, high, low_in, high_in = bounds
    left = ("[" if low_in else "(") + ("-inf" if low is None else f"{low:g}")
    right = ("inf" if high is None else f"{high:g}") + ("]" if high_in else ")")
    return f"{left}, {right}"


def _in_range(value: float, bounds: tuple) -> bool:
    low, high, low_in, high_in = bounds
    if low is not None and (value < low or (value == low and not low_in)):
        return False
    return not (high is not None and (value > high or (value == high and not high_in)))


def _check_range(path: str, value: Any) -> None:
    """Raise ``ScenarioError`` when ``value`` at ``path`` (or an item of it) leaves RANGES."""
    if isinstance(value, tuple):
        bounds = RANGES.get(f"{path}[]")
        items = [(f"{path}[{i}]", v) for i, v in enumerate(value)]
    elif isinstance(value, dict):
        bounds = RANGES.get(f"{path}.*")
        items = [(f"{path}.{k}", v) for k, v in value.items()]
    else:
        bounds = RANGES.get(path)
        items = [(path, value)]
    if bounds is None:
        return
    for key, v in items:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not _in_range(v, bounds):
            raise ScenarioError(f"{v!r} is outside its range {range_text(bounds)}", key)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        return f"list of {_type_name(args[0])}"
    if origin is dict:
        return f"table of {_type_name(typing.get_args(tp)[1])}s"
    if dataclasses.is_dataclass(tp):
        return "table"
    return {float: "number", int: "integer", str: "string", bool: "boolean"}.get(tp, str(tp))


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in the dataclass's form."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        raise TypeError("unions are not used in the schema")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(f"expected a table, got {type(value).__name__}", key)
        return build_table(tp, value, key)
    if origin is tuple:
        (item,) = typing.get_args(tp)[:1]
        if not isinstance(value, list):
            raise ScenarioError(f"expected a {_type_name(tp)}, got {type(value).__name__}", key)
        return tuple(_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ScenarioError(f"expected a table, got {type(value).__name__}", key)
        return {str(k): _convert(v, typing.get_args(tp)[1], f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"expected true or false, got {value!r}", key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"expected an integer, got {value!r}", key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"expected a number, got {value!r}", key)
        if not math.isfinite(value):
            raise ScenarioError(f"expected a finite number, got {value!r}", key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"expected a string, got {value!r}", key)
        return value
    raise TypeError(f"unsupported schema type {tp!r}")


def build_table(cls: type, table: dict, prefix: str) -> Any:
    """An instance of the dataclass ``cls`` from ``table``: unknown keys, wrong types, values out of
    range and choices not offered are ``ScenarioError``s naming the key path under ``prefix``."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _INTERNAL}
    for key in table:
        if key not in fields:
            path = f"{prefix}.{key}" if prefix else key
            near = difflib.get_close_matches(key, list(fields), n=1)
            hint = f"; did you mean '{near[0]}'?" if near else f"; valid keys: {', '.join(fields)}"
            raise ScenarioError(f"unknown key '{key}'{hint}", path)
    kwargs = {}
    for name, f in fields.items():
        path = f"{prefix}.{name}" if prefix else name
        if name in table:
            kwargs[name] = _convert(table[name], hints[name], path)
            _check_range(path, kwargs[name])
            choices = CHOICES.get(path)
            if choices is not None and kwargs[name] not in choices:
                raise ScenarioError(
                    f"{kwargs[name]!r} is not one of {', '.join(map(repr, choices))}", path
                )
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"missing required key '{name}'", path)
    return cls(**kwargs)


def check_measured(s) -> None:
    """What a scenario measures: the states, or (``plant.states`` empty) only the outputs, which
    is output feedback: a delay-mode imitator and a controller on the window of the last n
    outputs and inputs, and the reference in tracking (docs/design.md, "Output feedback"). ``s``
    is a ``Scenario``."""
    if not s.plant.states and s.imitator.mode != "delay":
        raise ScenarioError("without plant.states only the outputs are measured: the imitator "
                            "needs imitator.mode = 'delay'", "imitator.mode")
    if not s.plant.states and s.controller.mode == "tracking" and \
            s.controller.start == "reconstruction":
        raise ScenarioError("output-feedback tracking starts from the warm start (the "
                            "reconstruction start trains a regulation controller): "
                            "controller.start = 'warm_start'", "controller.start")
    if s.imitator.free_run_steps and s.imitator.mode != "delay":
        raise ScenarioError("imitator.free_run_steps fine-tunes a delay-mode imitator "
                            "(mode = 'delay')", "imitator.free_run_steps")
    if s.imitator.free_run_whole_iterations and not s.imitator.free_run_steps:
        raise ScenarioError("imitator.free_run_whole_iterations is the second stage of the "
                            "free-run fine-tuning (imitator.free_run_steps > 0)",
                            "imitator.free_run_whole_iterations")
    for key in ("difference", "skip"):
        if getattr(s.imitator, key) and (s.imitator.mode != "delay" or not s.imitator.residual):
            raise ScenarioError(f"imitator.{key} is for the delay mode predicting the increment "
                                "(mode = 'delay', residual = true)", f"imitator.{key}")


def check_reference(s) -> None:
    """The tracking keys: a reference range, and a ``[validation.reference]`` that fits it (``s`` a
    ``Scenario``)."""
    ref, c = s.validation.reference, s.controller
    if c.robust and (c.mode != "regulation" or not (s.sweep.spread_percent or s.sweep.range_min)):
        raise ScenarioError("a robust controller is a regulation controller over the [sweep] "
                            "spread: give sweep.spread_percent or ranges", "controller.robust")
    if c.mode == "tracking" and not c.reference_min < c.reference_max:
        raise ScenarioError("tracking needs reference_min < reference_max",
                            "controller.reference_max")
    if len(ref.times) != len(ref.values):
        raise ScenarioError(f"{len(ref.times)} times for {len(ref.values)} values",
                            "validation.reference.values")
    if any(b <= a for a, b in zip(ref.times, ref.times[1:])) or any(t < 0 for t in ref.times):
        raise ScenarioError("times must be >= 0 and increasing", "validation.reference.times")
    if ref.csv and ref.times:
        raise ScenarioError("give steps (times, values) or a csv, not both", "validation.reference.csv")
    for key in ("sine_amplitude", "sine_frequency", "sine_start", "duration", "step_min",
                "step_max"):
        if getattr(ref, key) < 0:
            raise ScenarioError("must be >= 0", f"validation.reference.{key}")
    if ref.sine_amplitude > 0 and ref.sine_frequency <= 0:
        raise ScenarioError("a sine needs a positive frequency", "validation.reference.sine_frequency")
    if ref.n_sequences < 0 or ref.sequence_steps < 1:
        raise ScenarioError("n_sequences must be >= 0 and sequence_steps >= 1",
                            "validation.reference.sequence_steps")
    if ref.step_interval <= 0:
        raise ScenarioError("must be positive", "validation.reference.step_interval")
    if ref.step_max and ref.step_max < ref.step_min:
        raise ScenarioError("step_max must be 0 (the reference span) or >= step_min",
                            "validation.reference.step_max")
    if c.mode == "tracking":
        levels = [v for v in ref.values]
        for i, v in enumerate(levels):
            if not c.reference_min <= v <= c.reference_max:
                raise ScenarioError(f"{v} lies outside controller.reference_min/max "
                                    f"[{c.reference_min}, {c.reference_max}]",
                                    f"validation.reference.values[{i}]")


def check_meaning(s) -> None:
    """What the values mean together: excitation the sample time can represent and the actuator
    can deliver, durations of at least one sample, boxes with min below max, initial states inside
    the limiters, complete sweep ranges."""
    p, e, c, v, w = s.plant, s.excitation, s.controller, s.validation, s.sweep
    nyquist = 0.5 / p.ts
    if not e.signals:
        raise ScenarioError("no signals: give 'sine' and/or 'meander'", "excitation.signals")
    if not e.frequencies:
        raise ScenarioError("no frequencies to excite", "excitation.frequencies")
    if not v.bands:
        raise ScenarioError("no settling bands: give at least one (e.g. [0.02, 0.05])",
                            "validation.bands")
    if v.reference.sine_frequency >= nyquist:
        raise ScenarioError(f"{v.reference.sine_frequency:g} Hz is not below the Nyquist limit "
                            f"1/(2 ts) = {nyquist:g} Hz of ts = {p.ts:g} s",
                            "validation.reference.sine_frequency")
    for i, f in enumerate(e.frequencies):
        if f >= nyquist:
            raise ScenarioError(f"{f:g} Hz is not below the Nyquist limit 1/(2 ts) = {nyquist:g} Hz "
                                f"of ts = {p.ts:g} s: the samples cannot represent it",
                                f"excitation.frequencies[{i}]")
    for key, value in (("excitation.duration", e.duration), ("validation.duration", v.duration),
                       ("controller.horizon", c.horizon)):
        if value < 2 * p.ts:
            raise ScenarioError(f"{value:g} s is shorter than two samples of ts = {p.ts:g} s", key)
    for key, value in (("sweep.duration", w.duration), ("aggregation.duration", s.aggregation.duration)):
        if 0 < value < 2 * p.ts:
            raise ScenarioError(f"{value:g} s is shorter than two samples of ts = {p.ts:g} s "
                                "(0 takes validation.duration)", key)
    if s.imitator.search_from > s.imitator.search_steps:
        raise ScenarioError(f"search_from {s.imitator.search_from} is beyond search_steps "
                            f"{s.imitator.search_steps}", "imitator.search_from")
    if s.aggregation.enabled and c.mode != "regulation":
        raise ScenarioError("aggregation fine-tunes regulation controllers only", "aggregation.enabled")
    if s.aggregation.dither_hold < p.ts:
        raise ScenarioError(f"shorter than one sample (ts = {p.ts:g} s)", "aggregation.dither_hold")
    if not e.offsets:
        raise ScenarioError("at least one offset is needed (0 for none)", "excitation.offsets")
    for j, name in enumerate(p.inputs):
        lo, hi = p.input_min[j], p.input_max[j]
        for i, off in enumerate(e.offsets):
            if not lo < off < hi:
                raise ScenarioError(f"offset {off:g} leaves no room inside the actuator limits "
                                    f"[{lo:g}, {hi:g}] of {name}", f"excitation.offsets[{i}]")
            for k, a in enumerate(e.amplitudes):
                if off - a < lo - 1e-12 or off + a > hi + 1e-12:
                    raise ScenarioError(f"amplitude {a:g} about offset {off:g} leaves the actuator "
                                        f"limits [{lo:g}, {hi:g}] of {name}",
                                        f"excitation.amplitudes[{k}]")
    for low_key, high_key, low, high in (
            ("controller.initial_min", "controller.initial_max", c.initial_min, c.initial_max),
            ("validation.random_min", "validation.random_max", v.random_min, v.random_max)):
        if bool(low) != bool(high):
            raise ScenarioError(f"give both {low_key} and {high_key}, or neither",
                                high_key if low else low_key)
        for i, (lo, hi) in enumerate(zip(low, high)):
            if lo > hi:
                raise ScenarioError(f"{hi:g} is below {low_key}[{i}] = {lo:g}", f"{high_key}[{i}]")
    if c.reference_min > c.reference_max:
        raise ScenarioError(f"reference_min {c.reference_min:g} is above reference_max "
                            f"{c.reference_max:g}", "controller.reference_max")
    boxes = [("validation.initial_state", v.initial_state), ("controller.initial_min", c.initial_min),
             ("controller.initial_max", c.initial_max), ("validation.random_min", v.random_min),
             ("validation.random_max", v.random_max)]
    boxes += [(f"excitation.start_states[{k}]", vec) for k, vec in enumerate(e.start_states)]
    for lim in p.limiters:
        if lim.variable not in p.states:
            continue  # a near-miss name: check_scenario reports it at plant.states or the limiter
        i = p.states.index(lim.variable)
        for key, vec in boxes:
            if vec and not lim.lower <= vec[i] <= lim.upper:
                raise ScenarioError(f"{vec[i]:g} is outside the limiter '{lim.name}' "
                                    f"[{lim.lower:g}, {lim.upper:g}] of {lim.variable}: the plant "
                                    "cannot be in that state", f"{key}[{i}]")
    for name in sorted(set(w.range_min) | set(w.range_max)):
        if name not in w.range_min or name not in w.range_max:
            missing = "range_min" if name not in w.range_min else "range_max"
            raise ScenarioError(f"{name!r} needs both range_min and range_max",
                                f"sweep.{missing}.{name}")
        if not w.range_min[name] < w.range_max[name]:
            raise ScenarioError(f"range_min {w.range_min[name]:g} is not below range_max "
                                f"{w.range_max[name]:g}", f"sweep.range_max.{name}")
    if w.scheduler:
        from cosim.cluster import parse_scheduler_address  # stdlib only

        parse_scheduler_address(w.scheduler, "sweep.scheduler")


def nearest_state(name: str, names) -> list[str]:
    """The names close to ``name``, ignoring case (nearest first)."""
    lower = {n.lower(): n for n in names}
    return [lower[n] for n in difflib.get_close_matches(name.lower(), list(lower), n=3)]


def section_hash(obj: Any) -> str:
    """sha256 of a dataclass (or plain value) in canonical JSON: stable across runs and comments."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
