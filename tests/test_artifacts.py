"""Atomic artifact writing: nothing half-written, normal permissions, suffixes kept, JSON, hashes."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.artifacts import (
    atomic_path,
    collect_versions,
    hash_file,
    is_temporary,
    jsonable,
    JsonText,
    jsonable_text,
    write_atomic,
    write_json,
)


def test_an_interrupted_write_leaves_neither_the_file_nor_a_temporary(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_write_keeps_the_previous_file(tmp_path):
    target = tmp_path / "out.txt"
    write_atomic(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("new, half")
            raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_written_files_get_the_permissions_open_would_give_not_0600(tmp_path):
    write_atomic(tmp_path / "a.json", "{}")
    with atomic_path(tmp_path / "b.bin") as tmp:
        tmp.write_bytes(b"b")
    # The reference: a file created by open() in the same process.
    (tmp_path / "c.txt").write_text("c")
    expected = (tmp_path / "c.txt").stat().st_mode & 0o777
    for name in ("a.json", "b.bin"):
        assert (tmp_path / name).stat().st_mode & 0o777 == expected
    assert expected != 0o600  # mkstemp's mode, which the helper must not leave


def test_the_temporary_keeps_the_suffix_so_writers_pick_the_format(tmp_path):
    with atomic_path(tmp_path / "data.npz") as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path and is_temporary(tmp)
        np.savez(tmp, a=np.arange(3))  # would write tmp + ".npz" for another suffix
    with np.load(tmp_path / "data.npz") as data:
        np.testing.assert_array_equal(data["a"], np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["data.npz"]
    assert not is_temporary(tmp_path / "data.npz")


def test_matplotlib_writes_the_format_of_the_final_name(tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure()
    FigureCanvasAgg(fig)
    fig.subplots().plot([0, 1], [1, 0])
    with atomic_path(tmp_path / "plot.svg") as tmp:
        fig.savefig(tmp)
    assert (tmp_path / "plot.svg").read_text().lstrip().startswith("<?xml")


def test_json_round_trip_and_strict_values(tmp_path):
    obj = {"b": [1, 2.5, "x"], "a": {"nested": True}, "none": None}
    path = write_json(tmp_path / "o.json", obj)
    assert json.loads(path.read_text()) == obj
    assert list(json.loads(path.read_text())) == ["b", "a", "none"]  # order kept
    plain = jsonable({1: (np.float32(0.5), np.int64(3), np.bool_(True)), "bad": [math.nan, -math.inf],
                      "array": np.array([[1.0, 2.0]])})
    write_json(tmp_path / "p.json", plain, indent=1, sort_keys=True)
    text = (tmp_path / "p.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"1": [0.5, 3, True], "array": [[1.0, 2.0]], "bad": [None, None]}


def _document(rng: np.random.Generator) -> dict:
    """A sweep-like document with every kind of value jsonable meets."""
    from collections import OrderedDict

    rows = [{"x0": rng.normal(size=4), "parameters": rng.normal(size=3).tolist(),
             "network": {"settling_time": {"2%": math.inf if i % 7 == 0 else float(rng.random()),
                                           "5%": 0.0},
                         "settled": {"2%": i % 7 != 0, "5%": True}, "overshoot": -0.0,
                         "limiter_time": {}, "peak": float(rng.normal()) * 1e-300, "n": i},
             "lqr": None if i % 5 == 0 else {"max_abs_u": np.float64(rng.random()),
                                              "hit": np.bool_(i % 2), "k": np.int64(i)}}
            for i in range(40)]
    return {"variations": rows, "empty": [[], {}, [[]], ()], 3: "int key", 2.5: "float key",
            "text": 'unicode é \u2603 "quoted" \\ \n tab\t', "path": Path("/a/b"),
            "ordered": OrderedDict(b=1, a=(2, 3.5)), "big": 10**30, "tiny": 5e-324,
            "nan": math.nan, "matrix": np.arange(6.0).reshape(2, 3), "f32": np.float32(0.1)}


@pytest.mark.parametrize("indent", [1, 2])
@pytest.mark.parametrize("sort_keys", [True, False])
def test_jsonable_text_is_the_text_of_json_dumps_of_jsonable(indent, sort_keys):
    doc = _document(np.random.default_rng(0))
    expected = json.dumps(jsonable(doc), indent=indent, sort_keys=sort_keys, default=str)
    assert jsonable_text(doc, indent=indent, sort_keys=sort_keys) == expected


@pytest.mark.parametrize("sort_keys", [True, False])
def test_parts_encoded_apart_are_put_in_at_their_level(sort_keys):
    doc = _document(np.random.default_rng(1))
    expected = jsonable_text(doc, indent=1, sort_keys=sort_keys)
    # every other variation encoded on its own first, as a sweep's workers do
    doc["variations"] = [JsonText(jsonable_text(v, indent=1, sort_keys=sort_keys)) if i % 2 else v
                         for i, v in enumerate(doc["variations"])]
    assert jsonable_text(doc, indent=1, sort_keys=sort_keys) == expected


def test_hash_file_is_the_sha256_of_the_bytes(tmp_path):
    data = bytes(range(256)) * 5000  # more than one 1 MiB block
    (tmp_path / "f").write_bytes(data)
    assert hash_file(tmp_path / "f") == hashlib.sha256(data).hexdigest()


def test_collect_versions_reads_metadata_without_importing_torch():
    code = ("import sys, json\nfrom cosim.artifacts import collect_versions\n"
            "v = collect_versions()\nprint(json.dumps([v, 'torch' in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    versions, torch_loaded = json.loads(out.stdout)
    assert not torch_loaded
    import numpy
    import torch

    assert versions["numpy"] == numpy.__version__
    assert versions["torch"].split("+")[0] == torch.__version__.split("+")[0]
    assert {"python", "cosim", "fmpy", "onnx", "onnxruntime", "scipy"} <= set(versions)
    assert versions == collect_versions()
    import dask

    assert collect_versions("dask", "numpy")["dask"] == dask.__version__
    assert "no-such-distribution" not in collect_versions("no-such-distribution")


def test_write_atomic_returns_the_path_and_creates_folders(tmp_path):
    target = tmp_path / "a" / "b" / "c.txt"
    assert write_atomic(target, "text") == target
    assert target.read_text() == "text"
    assert isinstance(target, Path)


def test_write_atomic_replaces_whole_files_and_leaves_no_temporaries(tmp_path):
    target = tmp_path / "sub" / "f.json"
    write_atomic(target, json.dumps({"x": 1}))
    write_atomic(target, b"{}")
    assert target.read_bytes() == b"{}"
    assert [p.name for p in target.parent.iterdir()] == ["f.json"]


def test_write_npz_gives_the_same_bytes_for_the_same_arrays_at_any_time(tmp_path, monkeypatch):
    import time
    import zipfile

    import numpy as np

    from cosim.artifacts import write_npz

    arrays = {"x": np.arange(6.0).reshape(2, 3), "meta": np.array('{"a": 1}')}
    a = write_npz(tmp_path / "a.npz", arrays, compress=True)
    # a later clock must not change the bytes: zip entries carry a fixed date
    later = time.time() + 86400 * 400
    monkeypatch.setattr(time, "time", lambda: later)
    monkeypatch.setattr(time, "localtime", lambda *a: time.gmtime(later))
    b = write_npz(tmp_path / "b.npz", arrays, compress=True)
    assert a.read_bytes() == b.read_bytes()
    assert {i.date_time for i in zipfile.ZipFile(a).infolist()} == {(1980, 1, 1, 0, 0, 0)}
    with np.load(a) as z:
        assert list(z.files) == ["x", "meta"]
        np.testing.assert_array_equal(z["x"], arrays["x"])
        assert str(z["meta"]) == '{"a": 1}'
