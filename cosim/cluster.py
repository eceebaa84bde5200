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
    "parse_scheduler_address",
    "make_executor",
    "worker_cache_dir",
    "ship_fmu",
    "run_tasks",
    "offload",
]


_PROTOCOLS = ("tcp", "tls", "ucx", "ws", "wss", "inproc")
_LOCAL_WORKER_CONFIG = {"distributed.worker.profile.enabled": False,
                        "distributed.admin.tick.interval": "1s"}


def parse_scheduler_address(address: str, key: str = "sweep.scheduler") -> str:
    """``address`` as Dask takes it (``tcp://host:port``; a bare ``host:port`` gets ``tcp://``);
    ``ScenarioError`` naming ``key`` when it is not one (no port, a port out of range, spaces,
    an unknown protocol). Only the form is checked here: reaching it is ``make_executor``'s."""
    text = address.strip()
    protocol, sep, rest = text.partition("://")
    if not sep:
        protocol, rest = "tcp", text
    if protocol not in _PROTOCOLS:
        raise ScenarioError(f"{address!r} is not a Dask scheduler address: unknown protocol "
                            f"{protocol!r} (one of {', '.join(_PROTOCOLS)}); e.g. tcp://host:8786", key)
    if protocol == "inproc":
        return text
    host, colon, port = rest.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    bad = (not colon or not host or not port.isdigit() or not 0 < int(port) < 65536
           or any(ch.isspace() or ch in "/?#@" for ch in host))
    if bad:
        raise ScenarioError(f"{address!r} is not a Dask scheduler address: expected "
                            "tcp://HOST:PORT with a port in 1-65535, e.g. tcp://127.0.0.1:8786", key)
    return f"{protocol}://{rest}"


@contextlib.contextmanager
def make_executor(scheduler: str = "", workers: int = 2, *, timeout: float = 5.0,
                  key: str = "sweep.scheduler") -> Iterator[Any]:
    """A ``distributed.Client``: connected to ``scheduler`` (``"tcp://host:port"``) or, when empty,
    to a ``LocalCluster`` of ``workers`` processes with one thread each, closed on exit.

    ``client.get_executor(retries=..., pure=False)`` is a ``concurrent.futures.Executor`` that
    ``record_excitation(executor=...)`` accepts (ship the FMU first with :func:`ship_fmu` when the
    workers do not share this disk). The workers must have cosim installed. Raises
    ``ScenarioError`` naming ``key`` for a malformed address, ``CosimError`` when the scheduler
    cannot be reached within ``timeout`` s (a refused connection fails then, not after Dask's
    default 30 s).
    """
    if scheduler:
        scheduler = parse_scheduler_address(scheduler, key)
    from distributed import Client, LocalCluster

    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout=timeout)
        else:
            if workers < 1:
                raise ScenarioError(f"need at least one worker, got {workers}", "sweep.workers")
            import dask

            # the workers get this config: no statistical profiler (it samples the task thread
            # every 10 ms for a dashboard we do not start) and a slower event-loop tick; together
            # they took a third as much CPU as the tasks on each worker of a 10 000-variation sweep
            with dask.config.set(_LOCAL_WORKER_CONFIG):
                cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                       processes=True, dashboard_address=None,
                                       silence_logs=logging.ERROR)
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
              desc: str = "tasks", unit: str = "task", report: dict | None = None,
              notify: Callable[[str], None] | None = None,
              lost_after: float = 20.0) -> tuple[list, list[dict]]:
    """``fn(*shared, task)`` for every task, on ``client`` (a ``distributed.Client``; each task
    retried ``retries`` times by Dask), on ``executor`` (any ``concurrent.futures.Executor``; a
    failed task is resubmitted) or, with neither, here in order.

    On a client, ``shared`` travels inside every task rather than scattered once: scattered data
    lives on the workers that hold it and dies with them, and losing the only holder used to
    abort the whole run. A worker that is lost is reported through ``notify`` (one line each,
    with the tasks it was running, which Dask runs again elsewhere) and in ``report``
    (``lost_workers``: address and tasks; ``retried``: task indices). When the cluster has had
    no worker for ``lost_after`` s, or the scheduler is gone, the tasks not finished are given up
    as failures and ``report["cluster_lost"]`` says why; the finished results are returned.

    Returns (results in task order, None for a task that failed for good; failures, one dict per
    such task: ``task`` index, ``attempts``, ``error`` message). ``weights`` (per task) advance
    the progress bar.
    """
    weights = list(weights) if weights is not None else [1] * len(tasks)
    results: list = [None] * len(tasks)
    failures: list[dict] = []
    report = report if report is not None else {}
    report.update(lost_workers=[], retried=[], cluster_lost=None)
    bar = progress_bar(total=sum(weights), desc=desc, unit=unit, progress=progress, leave=False)

    def failed(i: int, attempts: int, err: BaseException | str) -> None:
        failures.append({"task": i, "attempts": attempts,
                         "error": err if isinstance(err, str) else _describe(err)})

    try:
        if client is not None:
            _run_on_client(client, fn, tasks, shared, retries, results, failed, report,
                           notify, lost_after, lambda i: bar.update(weights[i]))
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


def offload(fn: Callable, tasks: Sequence, *, shared: Sequence = (), client=None, executor=None
            ) -> Callable[[float], list]:
    """Start ``fn(*shared, task)`` for every task on ``client`` (a ``distributed.Client``) or
    ``executor`` (a ``concurrent.futures.Executor``) and return at once, so that this process can
    do other work meanwhile (a sweep writes its JSON while idle workers draw its figures).

    Returns ``collect(timeout)``: the results in task order, None for each task that did not
    finish there within ``timeout`` s (failed, its worker or the cluster lost, or nowhere to
    run: neither client nor executor); the caller then runs those itself. Never raises for a
    task's failure.
    """
    if client is not None:
        import cloudpickle

        payload = cloudpickle.dumps((fn, tuple(shared)))
        futures = [client.submit(_run_packed, payload, cloudpickle.dumps(task), pure=False,
                                 key=f"cosim-{fn.__name__}-{os.urandom(4).hex()}-{i}")
                   for i, task in enumerate(tasks)]
    elif executor is not None:
        futures = [executor.submit(fn, *shared, task) for task in tasks]
    else:
        futures = []

    def collect(timeout: float) -> list:
        if not futures:
            return [None] * len(tasks)
        import concurrent.futures as cf

        try:
            if client is not None:
                from distributed import wait

                wait(futures, timeout=timeout)
            else:
                cf.wait(futures, timeout=timeout)
        except Exception:  # noqa: BLE001 - a timeout or a lost cluster: the caller runs the rest
            pass
        results = []
        for fut in futures:
            try:
                # result() of a finished future returns at once (Dask's takes no timeout of 0)
                results.append(fut.result() if fut.done() else None)
            except Exception:  # noqa: BLE001 - as above
                results.append(None)
            fut.cancel()
        return results

    return collect


_UNPACKED: dict = {}


def _run_packed(payload: bytes, task: bytes):
    """A task of ``_run_on_client``: ``fn(*shared, task)`` from their pickles (the function and
    shared inputs unpickled once per process and payload)."""
    import cloudpickle

    key = hashlib.sha256(payload).hexdigest()
    if key not in _UNPACKED:
        _UNPACKED.clear()  # one sweep at a time per worker: keep memory flat
        _UNPACKED[key] = cloudpickle.loads(payload)
    fn, shared = _UNPACKED[key]
    return fn(*shared, cloudpickle.loads(task))


def _say(notify, message: str) -> None:
    if notify is not None:
        notify(message)


def _run_on_client(client, fn, tasks, shared, retries, results, failed, report, notify,
                   lost_after, advance) -> None:
    """The client branch of ``run_tasks``: submit, collect as they finish, watch the workers."""
    import time

    from distributed import wait

    import cloudpickle

    tag = os.urandom(4).hex()
    prefix = f"cosim-{fn.__name__}-{tag}-"
    # Packed into bytes here: the scheduler deserializes task graphs and need not import what
    # the tasks carry (a user's controller class); the same bytes go with every task.
    payload = cloudpickle.dumps((fn, tuple(shared)))
    futures = {client.submit(_run_packed, payload, cloudpickle.dumps(task), retries=retries,
                             pure=False, key=f"{prefix}{i}"): i for i, task in enumerate(tasks)}
    pending = set(futures)
    seen_events: set = set()
    started = time.time()
    empty_since = None
    try:
        while pending:
            try:
                done, _ = wait(list(pending), timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            for fut in done:
                i = futures[fut]
                pending.discard(fut)
                if fut.status == "error":
                    failed(i, retries + 1, fut.exception())
                elif fut.status == "cancelled":
                    failed(i, 1, "cancelled (its worker or the scheduler was lost)")
                else:
                    results[i] = fut.result()
                advance(i)
                fut.release()
            if not pending:
                break
            _note_lost_workers(client, prefix, started, seen_events, report, notify)
            workers = client.scheduler_info(n_workers=-1).get("workers", {})
            if workers:
                empty_since = None
            elif empty_since is None:
                empty_since = time.monotonic()
            elif time.monotonic() - empty_since > lost_after:
                report["cluster_lost"] = f"no Dask worker left for {lost_after:g} s"
                break
        # a worker lost just before the last task finished is still reported
        _note_lost_workers(client, prefix, started, seen_events, report, notify)
    except (OSError, TimeoutError) as err:  # the scheduler itself is gone (CommClosedError is an OSError)
        report["cluster_lost"] = f"the Dask scheduler was lost ({_describe(err)})"
    if pending:
        for fut in pending:
            failed(futures[fut], 1, f"not finished: {report['cluster_lost']}")
        try:
            client.cancel(list(pending))
        except Exception:  # noqa: BLE001 - the cluster is gone; nothing to cancel there
            pass
        _say(notify, f"{report['cluster_lost']}: {len(pending)} of {len(futures)} tasks not "
                     "finished; the finished ones are kept")


def _note_lost_workers(client, prefix, started, seen, report, notify) -> None:
    """Report each worker the scheduler removed since ``started``, with our tasks it was running."""
    events = client.get_events("all")
    for stamp, msg in events:
        if not isinstance(msg, dict) or msg.get("action") != "remove-worker" or stamp < started:
            continue
        ident = (stamp, msg.get("worker"))
        if ident in seen:
            continue
        seen.add(ident)
        keys = [str(k) for k in msg.get("processing-tasks", ())]
        mine = sorted(int(k[len(prefix):]) for k in keys if k.startswith(prefix))
        report["lost_workers"].append({"worker": msg.get("worker"), "tasks": mine})
        report["retried"] = sorted(set(report["retried"]) | set(mine))
        _say(notify, f"lost Dask worker {msg.get('worker')}"
                     + (f"; its tasks {', '.join(map(str, mine))} run again on the others"
                        if mine else " (it was running none of our tasks)"))
