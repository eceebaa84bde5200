"""Dask execution: tasks run on a local cluster of 2 worker processes, on an executor and here,
with retries and failures reported while the other results are kept; files shipped by content;
recording on the cluster with the FMU shipped to the workers."""

import concurrent.futures as cf
import dataclasses
import shutil
import sys
import time
from pathlib import Path

import cloudpickle
import numpy as np
import pytest

from cosim.cluster import ShippedFile, make_executor, offload, run_tasks, ship_fmu
from cosim.errors import CosimError
from cosim.plants import resolve_fmu
from cosim.recording import record_excitation
from cosim.scenario import ExcitationConfig, Limiter, PlantConfig

# _flaky travels to the Dask workers by value: the workers cannot import this file.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _flaky(log_dir: str, task: tuple[int, int]) -> int:
    """Task ``(i, failures)``: fails its first ``failures`` attempts (counted in files, the
    workers share this disk in the test), then returns i squared."""
    i, failures = task
    done = len(list(Path(log_dir).glob(f"{i}-*")))
    if done < failures:
        (Path(log_dir) / f"{i}-{done}").touch()
        raise RuntimeError(f"injected failure of task {i}")
    return i * i


@pytest.fixture(scope="module")
def client():
    with make_executor(workers=2) as c:
        yield c


@pytest.mark.parametrize("where", ["dask", "executor", "here"])
def test_failed_tasks_are_retried_and_reported_the_others_kept(tmp_path, client, where):
    tasks = [(0, 0), (1, 1), (2, 0), (3, 5), (4, 2)]  # 3 fails for good with 2 retries
    with cf.ThreadPoolExecutor(2) as pool:
        kw = {"client": client} if where == "dask" else {"executor": pool} if where == "executor" else {}
        results, failures = run_tasks(_flaky, tasks, shared=(str(tmp_path),), retries=2, **kw)
    assert results == [0, 1, 4, None, 16]
    assert [f["task"] for f in failures] == [3] and failures[0]["attempts"] == 3
    assert "injected failure of task 3" in failures[0]["error"]
    attempts = {i: len(list(tmp_path.glob(f"{i}-*"))) for i in range(5)}
    assert attempts == {0: 0, 1: 1, 2: 0, 3: 3, 4: 2}


def test_tasks_run_on_both_workers(client):
    assert len(client.scheduler_info()["workers"]) == 2
    results, failures = run_tasks(_pid_after, [0.3] * 4, client=client)
    assert not failures and len(set(results)) == 2


def _square_or_fail(offset: int, x: int) -> int:
    if x < 0:
        raise RuntimeError("injected failure")
    return (x + offset) ** 2


@pytest.mark.parametrize("where", ["dask", "executor", "here"])
def test_offload_returns_at_once_and_none_for_what_did_not_finish_there(client, where):
    with cf.ThreadPoolExecutor(2) as pool:
        kw = {"client": client} if where == "dask" else {"executor": pool} if where == "executor" else {}
        collect = offload(_square_or_fail, [1, -1, 2], shared=(1,), **kw)
        results = collect(60.0)
    # a failed task, or nowhere to run: None, for the caller to run itself
    assert results == ([None] * 3 if where == "here" else [4, None, 9])


def test_offload_gives_up_after_the_timeout(client):
    # short: a cancelled task still holds its worker until it ends (the tests after share them)
    collect = offload(_pid_after, [4.0], client=client)
    t0 = time.perf_counter()
    assert collect(0.5) == [None]
    assert time.perf_counter() - t0 < 3.0  # the wait, not the task


def _worker_config() -> tuple:
    import dask

    return (dask.config.get("distributed.worker.profile.enabled"),
            dask.config.get("distributed.admin.tick.interval"))


def test_local_workers_run_without_the_statistical_profiler(client):
    # the profiler and a 20 ms tick cost a third of the tasks' CPU on each worker of a sweep
    assert set(client.run(_worker_config).values()) == {(False, "1s")}


def _pid_after(seconds: float) -> int:
    import os

    time.sleep(seconds)
    return os.getpid()


def test_shipped_file_is_content_addressed(tmp_path):
    source = tmp_path / "model.fmu"
    source.write_bytes(b"not really an FMU")
    f = ShippedFile.read(source)
    target = f.materialize(tmp_path / "cache")
    assert target == tmp_path / "cache" / f.sha256 / "model.fmu"
    assert target.read_bytes() == b"not really an FMU"
    bad = dataclasses.replace(f, data=b"tampered")
    with pytest.raises(CosimError, match="sha256"):
        bad.materialize(tmp_path / "other")


def test_unreachable_scheduler_is_a_cosim_error():
    with pytest.raises(CosimError, match="tcp://127.0.0.1:9"):
        with make_executor("tcp://127.0.0.1:9", timeout=2):
            pass


# two amplitudes per frequency cannot balance the categories; balance is not what is tested here
@pytest.mark.filterwarnings("ignore::cosim.recording.BalanceWarning")
def test_recording_on_the_cluster_with_the_fmu_shipped(tmp_path, client):
    plant = PlantConfig(fmu="", inputs=("u",), states=("x",), outputs=("x",), input_min=(-1.0,),
                        input_max=(1.0,), ts=0.01, limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
    copy = tmp_path / "copy" / "SaturationLink-fmi2.fmu"
    copy.parent.mkdir()
    shutil.copy(resolve_fmu("SaturationLink"), copy)
    excitation = ExcitationConfig(frequencies=(1.0, 3.0), amplitudes=(0.3, 0.8), duration=0.5,
                                  runs_per_category=1, workers=1)
    local = record_excitation(dataclasses.replace(plant, fmu=str(copy)), excitation,
                              tmp_path / "local.npz", seed=1, progress=False, reuse=False)
    shipped = ship_fmu(client, copy)
    copy.unlink()  # the workers read their own copy, put there by the plugin
    remote = record_excitation(dataclasses.replace(plant, fmu=str(shipped)), excitation,
                               tmp_path / "remote.npz", seed=1, progress=False, reuse=False,
                               executor=client.get_executor(retries=1, pure=False))
    assert len(remote.runs) == len(local.runs) == 8
    for a, b in zip(local.runs, remote.runs):
        np.testing.assert_array_equal(a.x, b.x)
        assert a.category == b.category


