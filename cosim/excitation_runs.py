"""Excitation runs simulated in worker processes: what a worker needs (``Job``), the simulator
of one FMU instance (Co-Simulation, reset between runs, or Model Exchange), the chunks of runs and
the threshold probes of ``cosim.recording``, and the gathering of their results.

Everything here is top-level and picklable, for any ``concurrent.futures`` executor; the FMU
travels as a file path. An FMU failure in a worker comes back as a plain dict (``error_info``)
and is raised again in the caller's process by ``raise_failure``.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from cosim.categories import find_thresholds
from cosim.errors import FMUError
from cosim.metrics import limiter_active
from cosim.scenario import PlantConfig
from cosim.signals import SignalSpec, count_samples

__all__ = ["Job", "Simulator", "input_matrix", "detect_activity", "error_info", "raise_failure",
           "record_chunk", "probe_group", "gather"]


@dataclass(frozen=True)
class Job:
    """What a worker needs to simulate runs; the FMU travels as a file path."""

    path: str
    interface: str
    inputs: tuple[str, ...]
    read: tuple[str, ...]
    ts: float
    duration: float
    parameters: tuple[tuple[str, float], ...]
    rest: tuple[float, ...]
    # (column of the variable in ``read``, lower, upper, column of the activity output or -1)
    limiters: tuple[tuple[int, float, float, int], ...]
    # states and initial_parameters: how a run's start state is set and read back
    plant: PlantConfig | None = None


def input_matrix(job: Job, spec: SignalSpec) -> np.ndarray:
    n = count_samples(job.duration, job.ts)
    u = np.tile(np.asarray(job.rest, dtype=float), (n, 1))
    u[:, spec.input] = spec.sample(job.duration, job.ts)
    return u


def detect_activity(job: Job, y: np.ndarray) -> np.ndarray:
    """(N+1, n_lim) bool: limiter j active at t[k], from its activity output or its bounds."""
    cols = []
    for col, lower, upper, act in job.limiters:
        cols.append(limiter_active(y[:, act if act >= 0 else col], lower, upper,
                                   activity_output=act >= 0))
    return np.stack(cols, axis=1) if cols else np.zeros((len(y), 0), dtype=bool)


class Simulator:
    """Runs of one job on one FMU instance (Co-Simulation, reset between runs) or Model Exchange."""

    def __init__(self, job: Job):
        self.job = job
        self.session = None

    def __enter__(self) -> Simulator:
        if self.job.interface == "cs":
            from cosim.fmu import CoSimSession

            self.session = CoSimSession(self.job.path, list(self.job.inputs), list(self.job.read),
                                        self.job.ts, parameters=dict(self.job.parameters) or None)
            self.session.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.session is not None:
            self.session.__exit__(*exc)

    def run(self, spec: SignalSpec) -> tuple[np.ndarray, np.ndarray]:
        """(U (N, n_u), Y (N+1, n_read)) of one run from ``spec.start`` (else the FMU's start
        values); FMUError when the FMU did not take the start state."""
        from cosim.fmu import check_start, simulate_me, start_values

        u = input_matrix(self.job, spec)
        plant = self.job.plant
        start = start_values(plant, spec.start) if spec.start else None
        if self.session is not None:
            y = self.session.simulate(u, start=start)
        else:
            y = simulate_me(self.job.path, list(self.job.inputs), list(self.job.read), u, self.job.ts,
                            start=start, parameters=dict(self.job.parameters) or None)
        y = np.asarray(y, dtype=float)
        if spec.start:
            check_start(plant, spec.start, y[0, [self.job.read.index(n) for n in plant.states]],
                        fmu=Path(self.job.path).name)
        return u, y


def error_info(err: FMUError, index: int | None, spec: SignalSpec) -> dict:
    text = str(err.args[0]) if err.args else ""
    return {"index": index, "signal": spec.to_dict(), "message": text.split("\nFMU log:\n")[0],
            "function": err.function, "status": err.status, "log": err.log, "fmu": err.fmu}


def raise_failure(failure: dict, what: str) -> None:
    """Raise the worker's FMU failure again, in this process, prefixed by ``what``."""
    err = FMUError(f"{what} failed: {failure['message']}", log=failure["log"] or "")
    err.function, err.status, err.fmu = failure["function"], failure["status"], failure["fmu"]
    raise err


def record_chunk(job: Job, items: list[tuple[int, dict]]) -> tuple[list, dict | None]:
    """Simulate the runs ``items`` ((index, signal dict) pairs); stop at the first FMU failure.

    Returns the runs done as (index, U, Y) and the failure (or None).
    """
    done = []
    try:
        with Simulator(job) as sim:
            for index, table in items:
                done.append((index, *sim.run(SignalSpec.from_dict(table))))
    except FMUError as err:
        index, table = items[len(done)] if len(done) < len(items) else (None, items[-1][1])
        return done, error_info(err, index, SignalSpec.from_dict(table))
    return done, None


def probe_group(job: Job, table: dict, a_max: float, rtol: float) -> tuple[list, int, dict | None]:
    """Thresholds of one group (see ``find_thresholds``), simulated on one FMU instance."""
    base = SignalSpec.from_dict(table)
    spec = base
    try:
        with Simulator(job) as sim:
            def reach(a: float) -> np.ndarray:
                nonlocal spec
                spec = dataclasses.replace(base, amplitude=a)
                return detect_activity(job, sim.run(spec)[1]).any(axis=0)

            thresholds, n = find_thresholds(reach, a_max, len(job.limiters), rtol=rtol)
    except FMUError as err:
        return [], 0, error_info(err, None, spec)
    return thresholds, n, None


def gather(executor: cf.Executor, fn: Callable, tasks: list[tuple], weights: list[int], bar) -> tuple[list, dict | None]:
    """Run ``fn(*task)`` for every task; results in task order. On the first reported failure the
    pending tasks are cancelled and those already running are waited for (their runs are kept)."""
    futures = {executor.submit(fn, *task): i for i, task in enumerate(tasks)}
    results: list = [None] * len(tasks)
    failure = None
    try:
        for fut in cf.as_completed(futures):
            if fut.cancelled():
                continue
            res = fut.result()
            results[futures[fut]] = res
            bar.update(weights[futures[fut]])
            if res[-1] is not None and failure is None:
                failure = res[-1]
                for other in futures:
                    other.cancel()
    except BaseException:
        for other in futures:
            other.cancel()
        raise
    return results, failure
