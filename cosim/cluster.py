"""Execution on Dask (dask.distributed): the client, files shipped to workers, tasks with retries.

A local cluster of worker processes on this machine by default, or a real Dask cluster by its
scheduler address. Workers need not share a disk with the client: files (an FMU, an ONNX
controller) travel as bytes, and each process writes them once into its own cache, named by their
sha256 (``worker_cache_dir()``).

``run_tasks`` runs a list of tasks on a client (Dask ``retries``), on any
``concurrent.futures.Executor`` (resubmitted) or serially here, and reports a task that still
fails after its retries without losing the results of the others.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from cosim.artifacts import write_atomic
from cosim.errors import CosimError, ScenarioError
from cosim.progress import progress_bar

__all__ = [
    "ShippedFile",
    "make_executor",
    "worker_cache_dir",
    "ship_fmu",
    "run_tasks",
]


@contextlib.contextmanager
def make_executor(scheduler: str = "", workers: int = 2, *, timeout: float = 30.0) -> Iterator[Any]:
    """A ``distributed.Client``: connected to ``scheduler`` (``"tcp://host:port"``) or, when empty,
    to a ``LocalCluster`` of ``workers`` processes with one thread each, closed on exit.

    ``client.get_executor(retries=..., pure=False)`` is a ``concurrent.futures.Executor`` that
    ``record_excitation(executor=...)`` accepts (ship the FMU first with :func:`ship_fmu` when the
    workers do not share this disk). The workers must have cosim installed. Raises
    ``CosimError`` when the scheduler cannot be reached.
    """
    from distributed import Client, LocalCluster

    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout=timeout)
        else:
            if workers < 1:
                raise ScenarioError(f"need at least one worker, got {workers}", "sweep.workers")
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster, timeout=timeout)
    except (OSError, TimeoutError) as err:
        if cluster is not None:
            cluster.close()
        where = scheduler or f"a local cluster of {workers} workers"
        raise CosimError(f"cannot reach the Dask scheduler {where}: {err}") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def worker_cache_dir() -> Path:
    """Where a process keeps the files shipped to it: env ``COSIM_WORKER_CACHE`` or
    ``<tempdir>/cosim-files``; one folder per sha256."""
    env = os.environ.get("COSIM_WORKER_CACHE")
    return Path(env) if env else Path(tempfile.gettempdir()) / "cosim-files"


@dataclass(frozen=True)
class ShippedFile:
    """A file that travels with tasks: its name, sha256 and bytes."""

    name: str
    sha256: str
    data: bytes = field(repr=False)

    @classmethod
    def read(cls, path: str | os.PathLike) -> "ShippedFile":
        data = Path(path).read_bytes()
        return cls(Path(path).name, hashlib.sha256(data).hexdigest(), data)

    def materialize(self, root: Path | None = None) -> Path:
        """This file in the process's cache (``root``, default ``worker_cache_dir()``), written
        once, atomically, and checked against its sha256; returns its path."""
        target = (root or worker_cache_dir()) / self.sha256 / self.name
        if target.is_file():
            return target
        if hashlib.sha256(self.data).hexdigest() != self.sha256:
            raise CosimError(f"{self.name}: the shipped bytes do not match their sha256")
        return write_atomic(target, self.data)


class _ShipFile:
    """Dask worker plugin writing one file into a fixed path on every worker, present and future."""

    def __init__(self, file: ShippedFile, target: str):
        self.file = file
        self.target = target

    def setup(self, worker=None) -> None:
        self.file.materialize(Path(self.target).parent.parent)


def ship_fmu(client, path: str | os.PathLike) -> Path:
    """Put the FMU ``path`` on every worker of ``client`` (and those that join later) at the same
    content-addressed path, ``worker_cache_dir()/<sha256>/<name>`` of this process, and here too;
    returns that path. Give it as ``plant.fmu`` to ``record_excitation`` on the cluster's executor,
    whose tasks name the FMU by path. Workers must be able to write that path."""
    from distributed.diagnostics.plugin import WorkerPlugin

    file = ShippedFile.read(path)
    local = file.materialize()
    plugin = type("ShipFile", (_ShipFile, WorkerPlugin), {})(file, str(local))
    client.register_plugin(plugin, name=f"cosim-file-{file.sha256[:16]}")
    return local


def _describe(err: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(err), err)).strip()


def run_tasks(fn: Callable, tasks: Sequence, *, shared: Sequence = (), client=None, executor=None,
              retries: int = 0, weights: Sequence[int] | None = None, progress: bool = False,
              desc: str = "tasks", unit: str = "task") -> tuple[list, list[dict]]:
    """``fn(*shared, task)`` for every task, on ``client`` (a ``distributed.Client``: ``shared``
    scattered once to every worker, each task retried ``retries`` times by Dask), on
    ``executor`` (any ``concurrent.futures.Executor``; a failed task is resubmitted) or, with
    neither, here in order.

    Returns (results in task order, None for a task that failed for good; failures, one dict per
    such task: ``task`` index, ``attempts``, ``error`` message). ``weights`` (per task) advance
    the progress bar.
    """
    weights = list(weights) if weights is not None else [1] * len(tasks)
    results: list = [None] * len(tasks)
    failures: list[dict] = []
    bar = progress_bar(total=sum(weights), desc=desc, unit=unit, progress=progress, leave=False)

    def failed(i: int, attempts: int, err: BaseException) -> None:
        failures.append({"task": i, "attempts": attempts, "error": _describe(err)})

    try:
        if client is not None:
            from distributed import as_completed

            scattered = client.scatter(list(shared), broadcast=True, hash=False) if shared else []
            tag = os.urandom(4).hex()
            futures = {client.submit(fn, *scattered, task, retries=retries, pure=False,
                                     key=f"cosim-{fn.__name__}-{tag}-{i}"): i
                       for i, task in enumerate(tasks)}
            for fut in as_completed(futures):
                i = futures[fut]
                if fut.status == "error":
                    failed(i, retries + 1, fut.exception())
                else:
                    results[i] = fut.result()
                bar.update(weights[i])
                fut.release()
        elif executor is not None:
            import concurrent.futures as cf

            attempts = [1] * len(tasks)
            pending = {executor.submit(fn, *shared, task): i for i, task in enumerate(tasks)}
            while pending:
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    err = fut.exception()
                    if err is not None and attempts[i] <= retries:
                        attempts[i] += 1
                        pending[executor.submit(fn, *shared, tasks[i])] = i
                        continue
                    if err is None:
                        results[i] = fut.result()
                    else:
                        failed(i, attempts[i], err)
                    bar.update(weights[i])
        else:
            for i, task in enumerate(tasks):
                for attempt in range(1, retries + 2):
                    try:
                        results[i] = fn(*shared, task)
                        break
                    except Exception as err:  # noqa: BLE001 - reported, as a Dask task's would be
                        if attempt == retries + 1:
                            failed(i, attempt, err)
                bar.update(weights[i])
    finally:
        bar.close()
    return results, sorted(failures, key=lambda f: f["task"])
