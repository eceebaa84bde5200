"""Robustness sweeps: the serial sweep and its files, a local Dask cluster of 2 worker processes
against the serial runs, failed tasks retried and reported while the others are kept, FMU
failures kept to their run, the ``cosim sweep`` command."""

import json
import sys
from pathlib import Path

import cloudpickle
import numpy as np
import pytest

from cosim.closed_loop import LinearController
from cosim.cluster import make_executor
from cosim.plants import resolve_fmu
from cosim.scenario import Limiter, PlantConfig, Scenario, SweepConfig, ValidationConfig
from cosim.sweep import run_sweep
from cosim.variations import run_variations

# The test's controllers travel to the Dask workers by value: the workers cannot import this file.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

K_LQR = [[0.5]]
K_NET = [[2.0]]
BANDS = (0.02, 0.05)


def _scenario(tmp_path, **sweep) -> Scenario:
    plant = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                        input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                        limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
    cfg = {"n_variations": 20, "spread_percent": {"k": 20.0, "T": 30.0}, "chunk_size": 4,
           "retries": 1, **sweep}
    return Scenario(name="sat", plant=plant, seed=3, output=str(tmp_path),
                    validation=ValidationConfig(initial_state=(0.8,), duration=0.6, bands=BANDS,
                                                random_min=(-0.9,), random_max=(0.9,)),
                    sweep=SweepConfig(**cfg))


def _network():
    return LinearController(K_NET, [-1.0], [1.0])


def _onnx_gain(path: Path, gain: float) -> Path:
    """A one-layer ONNX controller u = -gain x (float64), written without torch."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.array([[-gain]]), name="w")
    graph = helper.make_graph([helper.make_node("MatMul", ["state", "w"], ["u"])], "gain",
                              [helper.make_tensor_value_info("state", TensorProto.DOUBLE, ["batch", 1])],
                              [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["batch", 1])],
                              initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    from cosim.contract import network_metadata

    props = network_metadata("controller", "regulation", variables={"state": ["x"], "u": ["u"]},
                             units={}, ts=0.01, structure={"layers": [1, 1]})
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, path)
    return path


def _assert_same_metrics(a, b):
    """Equal to the last bit: the same floating-point operations on the same batches."""
    for label in ("network", "lqr"):
        for band in BANDS:
            np.testing.assert_array_equal(a.settling(label, band), b.settling(label, band))
        for name in ("overshoot", "iae", "itae", "max_abs_u"):
            np.testing.assert_array_equal(a.values(label, name), b.values(label, name))


@pytest.fixture(scope="module")
def client():
    with make_executor(workers=2) as c:
        yield c


def test_serial_sweep_writes_its_summary_and_files(tmp_path):
    sc = _scenario(tmp_path)
    res = run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "sweep")
    assert not res.failures and not res.errors
    # variation i is run_variations of the i-th draw, whatever the chunk it fell in
    fmu = str(resolve_fmu("SaturationLink"))
    whole, _ = run_variations(fmu, sc.plant, _network(), res.x0, res.parameters,
                              res.parameter_names, 0.6, bands=BANDS)
    assert [m["iae"] for m in whole] == list(res.values("network", "iae"))
    doc = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert doc["seed"] == 3 and len(doc["variations"]) == 20 and doc["summary"]["n_variations"] == 20
    assert doc["variations"][7]["parameters"] == res.parameters[7].tolist()
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 10_000
    # the network (gain 2) settles faster than the LQR (gain 0.5) on every variation
    assert res.summary["comparison"]["2%"]["share_network_faster"] == 1.0
    s = res.summary["lqr"]["2%"]
    finite = res.settling("lqr", 0.02)
    assert s["median"] in finite and s["worst"] == finite.max() and s["share_unsettled"] == 0.0
    assert s["median"] == np.sort(finite)[9]  # the 10th of 20: a sample value, not interpolated


def test_networks_side_by_side_and_where_they_lose(tmp_path):
    """Two networks against the LQR (gain 0.5) on the first-order link T x' = k u - x: gain 2
    is faster everywhere; gain 0.3 (never saturating from |x0| <= 0.9) is slower everywhere,
    by the closed-loop time constants' ratio (1 + 0.5 k) / (1 + 0.3 k), which grows with k: its
    worst variations are the ones of large k, whatever T and x0."""
    from cosim.sweep_view import format_sweep

    sc = _scenario(tmp_path, n_variations=40)
    slow = LinearController([[0.3]], [-1.0], [1.0])
    res = run_sweep(sc, {"fast": _network(), "slow": slow}, K_LQR, out_dir=tmp_path / "sweep")
    assert res.networks == ("fast", "slow") and list(res.metrics) == ["fast", "slow", "lqr"]
    alone = run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "alone", plot=False)
    np.testing.assert_array_equal(res.values("fast", "iae"), alone.values("network", "iae"))
    c = res.summary["comparisons"]
    assert c["fast"]["2%"]["share_network_faster"] == 1.0 == c["fast"]["5%"]["share_network_faster"]
    assert c["slow"]["2%"]["share_network_slower"] == 1.0
    assert res.summary["comparison"] == c["fast"]
    ratio = res.ratio("slow", 0.02)
    np.testing.assert_array_equal(ratio, res.settling("slow", 0.02) / res.settling("lqr", 0.02))
    worst = res.summary["losses"]["slow"]["2%"]["worst"]
    assert worst[0]["ratio"] == ratio.max() and len(worst) == 20
    k = res.parameters[:, res.parameter_names.index("k")]
    # settling times are whole samples (about 0.2 s of 0.01 s each here): the ratio follows the
    # analytic one up to that rounding, so the worst ones lie at large k
    analytic = (1 + 0.5 * k) / (1 + 0.3 * k)
    assert np.corrcoef(ratio, analytic)[0, 1] > 0.5  # 0.69 measured; about 0 +- 0.16 if unrelated
    assert np.mean([w["parameters"]["k"] for w in worst[:10]]) > np.mean(k)
    assert res.summary["losses"]["slow"]["2%"]["by_parameter"]["k"]["share_slower"] == [1.0] * 5
    # the map and the page that shows it, with the text table
    assert res.map_path.stat().st_size > 10_000
    page = res.report_path.read_text()
    assert page.count("data:image/png;base64,") == 2
    assert "slow settles faster than the LQR (2%): 0.0 %" in format_sweep(res.summary)
    assert "slow loses most (2%) evenly" in page and "fast is slower than the LQR (2%) nowhere" in page
    doc = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert set(doc["variations"][0]) == {"x0", "parameters", "fast", "slow", "lqr"}


def test_dask_two_workers_equal_serial(tmp_path, client):
    assert len(client.scheduler_info()["workers"]) == 2
    sc = _scenario(tmp_path, n_variations=24)
    onnx = _onnx_gain(tmp_path / "net.onnx", 2.0)
    serial = run_sweep(sc, onnx, K_LQR, out_dir=tmp_path / "serial", plot=False)
    dask = run_sweep(sc, onnx, K_LQR, client=client, out_dir=tmp_path / "dask", plot=False)
    assert not serial.failures and not dask.failures
    _assert_same_metrics(serial, dask)
    # ONNX or the same gain in numpy: the same loop within rounding
    np.testing.assert_allclose(dask.values("network", "iae"),
                               run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "np",
                                         plot=False).values("network", "iae"), rtol=1e-12)


def test_figures_drawn_on_the_workers_are_those_drawn_here_and_the_files_the_same(tmp_path, client):
    sc = _scenario(tmp_path, n_variations=24)
    onnx = _onnx_gain(tmp_path / "net.onnx", 2.0)
    run_sweep(sc, onnx, K_LQR, out_dir=tmp_path / "serial")
    dask = run_sweep(sc, onnx, K_LQR, client=client, out_dir=tmp_path / "dask")
    assert set(dask.stage_s) == {"runs", "summary", "files", "figures"}
    # the workers draw from the figure view: it must hold all they read
    for name in ("sweep.png", "sweep_map.png", "sweep.npz"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "serial" / name).read_bytes()
    docs = [json.loads((tmp_path / d / "sweep.json").read_text()) for d in ("serial", "dask")]
    for doc in docs:
        del doc["wall_s"], doc["runs_per_s"]
    assert docs[0] == docs[1]
    assert dask.report_path.read_text().count("data:image/png;base64,") == 2


class FlakyController:
    """The network gain, raising on a batch that holds ``marker`` for the first ``failures``
    attempts; each failure appends a line to ``log`` (the workers share this disk in the test)."""

    def __init__(self, marker: float, log: Path, failures: int):
        self.inner = LinearController(K_NET, [-1.0], [1.0])
        self.marker, self.log, self.failures = marker, Path(log), failures

    def __call__(self, x):
        if np.any(x[:, 0] == self.marker):
            done = len(self.log.read_text().splitlines()) if self.log.exists() else 0
            if done < self.failures:
                with self.log.open("a") as f:
                    f.write("failed\n")
                raise RuntimeError("injected failure")
        return self.inner(x)


@pytest.mark.parametrize("where", ["dask", "serial"])
def test_failed_task_is_retried_and_reported_the_others_kept(tmp_path, client, where):
    sc = _scenario(tmp_path)
    reference = run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "ref", plot=False)
    marker = float(reference.x0[5, 0])  # variation 5: the second chunk of 4
    kw = {"client": client} if where == "dask" else {}

    once = FlakyController(marker, tmp_path / "once.log", failures=1)
    res = run_sweep(sc, once, K_LQR, out_dir=tmp_path / "once", plot=False, **kw)
    assert len((tmp_path / "once.log").read_text().splitlines()) == 1
    assert not res.failures
    _assert_same_metrics(reference, res)

    always = FlakyController(marker, tmp_path / "always.log", failures=99)
    res = run_sweep(sc, always, K_LQR, out_dir=tmp_path / "always", plot=False, **kw)
    assert len((tmp_path / "always.log").read_text().splitlines()) == 2  # retries = 1
    assert [f["chunk"] for f in res.failures] == [1] and res.failures[0]["rows"] == [4, 5, 6, 7]
    assert "injected failure" in res.failures[0]["error"]
    for label in ("network", "lqr"):
        assert all(res.metrics[label][i] is None for i in range(4, 8))
        kept = [i for i in range(20) if not 4 <= i < 8]
        for i in kept:
            assert res.metrics[label][i] == reference.metrics[label][i]
    assert res.summary["failed_tasks"] == 1
    doc = json.loads((tmp_path / "always" / "sweep.json").read_text())
    assert doc["failures"][0]["rows"] == [4, 5, 6, 7]


def test_fmu_failure_on_the_cluster_fails_only_its_run(tmp_path, client):
    # T drawn in [-0.05, 0.15]: the FMU refuses T <= 0 at initialization
    sc = _scenario(tmp_path, spread_percent={}, range_min={"T": -0.05}, range_max={"T": 0.15})
    res = run_sweep(sc, _network(), K_LQR, client=client, out_dir=tmp_path / "s", plot=False)
    bad = {i for i in range(20) if res.parameters[i, 0] <= 0}
    assert bad and set(res.errors) == bad and not res.failures
    assert "T" in next(iter(res.errors.values()))
    for i in range(20):
        assert (res.metrics["lqr"][i] is None) == (i in bad)
    assert res.summary["lqr"]["2%"]["n"] == 20 - len(bad)


def test_cosim_sweep_command(tmp_path, capsys):
    from cosim.cli import main

    text = (Path(__file__).resolve().parent.parent / "scenarios" / "saturation_link.toml").read_text()
    text = text.replace('output = "runs"', f'output = "{tmp_path}"')
    text += '\n[sweep]\nn_variations = 8\nchunk_size = 4\nspread_percent = { k = 10.0 }\n'
    (tmp_path / "sat.toml").write_text(text)
    onnx = _onnx_gain(tmp_path / "net.onnx", 2.0)
    code = main(["sweep", str(tmp_path / "sat.toml"), "--workers", "1", "--controller", str(onnx),
                 "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0 and "8 variations, 0 failed tasks" in out
    doc = json.loads((tmp_path / "saturation_link" / "sweep" / "sweep.json").read_text())
    assert doc["spread_percent"] == {"k": 10.0} and len(doc["variations"]) == 8
    assert main(["sweep", str(tmp_path / "sat.toml"), "--no-progress"]) == 2  # no trained controller
    assert "cosim export-fmu" in capsys.readouterr().err
    assert main(["adapt", str(tmp_path / "sat.toml"), "--set", "k"]) == 2
    assert "NAME=NUMBER" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# A real cluster: `dask scheduler` and `dask worker` processes on 127.0.0.1, workers killed


class SlowController:
    """The network gain, a little slow (so that a sweep lasts seconds), leaving a marker file
    ``<pid>-<n>`` in ``marks`` at its first call and every ``every`` calls after in each
    process: the test sees how far each worker is (a chunk of 0.6 s at ts = 0.01 s is 60 calls)
    and kills it mid-task."""

    def __init__(self, marks: Path, delay: float = 0.003, every: int = 30):
        self.inner = LinearController(K_NET, [-1.0], [1.0])
        self.marks, self.delay, self.every, self.calls = Path(marks), delay, every, 0

    def __call__(self, x):
        import os
        import time

        if self.calls % self.every == 0:
            (self.marks / f"{os.getpid()}-{self.calls}").touch()
        self.calls += 1
        time.sleep(self.delay)
        return self.inner(x)


class DaskCluster:
    """`dask scheduler` plus ``n`` `dask worker --no-nanny` processes (a killed worker stays
    dead), all on 127.0.0.1, stopped and reaped on exit."""

    def __init__(self, tmp_path: Path, n: int):
        import shutil
        import subprocess

        dask = shutil.which("dask", path=str(Path(sys.executable).parent))
        assert dask, "the dask command comes with distributed"
        self.file = tmp_path / "scheduler.json"
        log = (tmp_path / "dask.log").open("w")
        self.procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                        "--no-dashboard", "--scheduler-file", str(self.file)],
                                       stdout=log, stderr=log)]
        try:
            self._wait(self._address, "the scheduler")
            self.address = self._address()
            self.workers = [subprocess.Popen([dask, "worker", self.address, "--nthreads", "1",
                                              "--no-nanny", "--no-dashboard", "--host",
                                              "127.0.0.1"], stdout=log, stderr=log)
                            for _ in range(n)]
            self.procs += self.workers
        except BaseException:
            self.__exit__()  # nothing started is left running
            raise

    def _address(self) -> str | None:
        try:  # the scheduler may be writing the file right now
            return json.loads(self.file.read_text())["address"]
        except (OSError, ValueError, KeyError):
            return None

    def _wait(self, ready, what: str, limit: float = 60.0) -> None:
        import time

        deadline = time.monotonic() + limit
        while not ready():
            assert time.monotonic() < deadline, f"{what} did not start within {limit} s"
            assert all(p.poll() is None for p in self.procs), f"{what} exited"
            time.sleep(0.1)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)


def _kill_when(cluster, worker, marks: Path, started: int):
    """A thread that SIGKILLs ``worker`` once it has left ``started`` markers."""
    import signal
    import threading
    import time

    def watch():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if len(list(marks.glob(f"{worker.pid}-*"))) >= started:
                worker.send_signal(signal.SIGKILL)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.slow
def test_a_killed_worker_of_two_loses_nothing_and_is_reported(tmp_path):
    from distributed import Client

    sc = _scenario(tmp_path, n_variations=40, chunk_size=2, retries=0)
    marks = tmp_path / "marks"
    marks.mkdir()
    serial = run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "serial", plot=False)
    said = []
    with DaskCluster(tmp_path, 2) as cluster, Client(cluster.address, timeout=30) as client:
        client.wait_for_workers(2, timeout=60)
        victim = cluster.workers[0]
        killer = _kill_when(cluster, victim, marks, started=3)
        res = run_sweep(sc, SlowController(marks), K_LQR, client=client, plot=False,
                        out_dir=tmp_path / "dask", notify=said.append)
        killer.join(timeout=5)
        assert victim.poll() is not None, "the worker was not killed during the sweep"
    assert not res.failures and not res.errors
    _assert_same_metrics(serial, res)
    # said so: on the console (notify) and in sweep.json, with the chunk that ran again
    assert len(res.lost_workers) == 1 and res.retried_chunks
    assert any("lost Dask worker" in line and "run again" in line for line in said), said
    doc = json.loads(res.json_path.read_text())
    assert doc["lost_workers"] == res.lost_workers and doc["retried_chunks"] == res.retried_chunks
    assert doc["cluster_lost"] is None


@pytest.mark.slow
def test_losing_the_only_worker_writes_the_finished_chunks_and_fails_in_one_line(tmp_path):
    import time

    from distributed import Client

    from cosim.errors import CosimError

    sc = _scenario(tmp_path, n_variations=40, chunk_size=2, retries=0)
    marks = tmp_path / "marks"
    marks.mkdir()
    serial = run_sweep(sc, _network(), K_LQR, out_dir=tmp_path / "serial", plot=False)
    said = []
    with DaskCluster(tmp_path, 1) as cluster, Client(cluster.address, timeout=30) as client:
        client.wait_for_workers(1, timeout=60)
        killer = _kill_when(cluster, cluster.workers[0], marks, started=6)
        t0 = time.monotonic()
        with pytest.raises(CosimError) as info:
            run_sweep(sc, SlowController(marks), K_LQR, client=client, plot=False,
                      out_dir=tmp_path / "dask", notify=said.append, lost_after=3.0)
        assert time.monotonic() - t0 < 60
        killer.join(timeout=5)
    message = str(info.value)
    assert "\n" not in message and "no Dask worker left" in message and "sweep.json" in message
    doc = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    assert doc["cluster_lost"] and len(doc["lost_workers"]) == 1
    finished = [i for i, v in enumerate(doc["variations"]) if v["network"] is not None]
    assert len(finished) >= 2 and len(finished) < 40
    # what finished is the serial run's, to the last bit
    for i in finished:
        assert doc["variations"][i]["network"]["iae"] == serial.metrics["network"][i]["iae"]
    failed_rows = {r for f in doc["failures"] for r in f["rows"]}
    assert failed_rows == set(range(40)) - set(finished)
