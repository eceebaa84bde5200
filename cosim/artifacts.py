"""Writing artifacts safely and describing them: atomic files, JSON, hashes, versions.

Every artifact goes through a temporary file in its own folder that is ``os.replace``d onto its
name once complete, so a reader sees the old file or the new one, never half of one, and a
killed writer leaves at worst a temporary (``is_temporary`` names them, so that listings skip
them). The temporary keeps the artifact's suffix because writers pick the format from it
(``np.savez`` appends ``.npz`` otherwise, matplotlib chooses PNG or SVG by it).

Only the standard library is imported here: workers, the CLI and torch-free stages use it.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import math
import os
import platform
import tempfile
from pathlib import Path
from typing import Any, Iterator

__all__ = [
    "atomic_path",
    "write_atomic",
    "write_json",
    "write_npz",
    "jsonable",
    "jsonable_text",
    "JsonText",
    "hash_file",
    "is_temporary",
    "collect_versions",
]

# The tag every temporary carries: ".<name>.tmp-<random><suffix>".
_TMP_TAG = ".tmp-"
# Read once: os.umask can only be read by setting it, which is not safe to repeat among threads.
_UMASK = os.umask(0)
os.umask(_UMASK)
_VERSIONED = ("cosim", "numpy", "scipy", "fmpy", "torch", "onnx", "onnxruntime", "control")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``, with its suffix, for the caller to write; on
    success it gets the permissions ``open`` would give (``0o666 & ~umask``), is synced and
    ``os.replace``d onto ``path``; on any exception (KeyboardInterrupt included) it is removed.

    The temporary exists (empty) when yielded; writers that replace or truncate it are fine.
    The parent folder is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{_TMP_TAG}",
                                suffix=path.suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        # mkstemp creates the file private (0600); an artifact is meant to be read by others.
        os.chmod(tmp, 0o666 & ~_UMASK)
        _sync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _sync(path: Path) -> None:
    # The data must be on disk before the rename makes it visible, or a crash can leave the new
    # name pointing to an empty file.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write ``data`` (str as UTF-8) to ``path`` atomically; returns ``path``."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2,
               sort_keys: bool = False) -> Path:
    """Write ``obj`` as JSON (with a final newline) to ``path`` atomically; returns ``path``.

    Values JSON does not know are written as ``str``; pass ``jsonable(obj)`` for numpy values
    and non-finite floats (null). Key order is kept unless ``sort_keys``.
    """
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=str)
    return write_atomic(path, text + "\n")


# Zip entries carry this date, not the time of writing: the same arrays give the same bytes.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | os.PathLike, arrays: dict, *, compress: bool = False) -> Path:
    """Write ``arrays`` (name -> array) as an ``.npz`` that ``np.load`` reads, atomically, with
    fixed zip timestamps and entries in the given order, so that equal arrays give equal bytes
    whatever numpy's own ``savez`` does with dates. Returns ``path``."""
    import zipfile

    import numpy as np  # lazy: the rest of this module is stdlib only

    path = Path(path)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for name, value in arrays.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return path


def jsonable(obj: Any) -> Any:
    """``obj`` with plain JSON values: numpy scalars and arrays as Python numbers and lists,
    tuples as lists, keys as str, NaN and infinities as None (strict JSON has no such numbers)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy array or scalar, not imported
        return jsonable(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


class JsonText(str):
    """A value ``jsonable_text`` has already encoded (at level 0, with the same ``indent`` and
    ``sort_keys``): a later ``jsonable_text`` puts it in as it is, re-indented to where it
    stands, so that parts of a large document can be encoded elsewhere (a sweep's workers
    encode their variations). Only ``jsonable_text`` knows it: ``json`` sees a string."""


def jsonable_text(obj: Any, *, indent: int = 1, sort_keys: bool = False) -> str:
    """``json.dumps(jsonable(obj), indent=indent, sort_keys=sort_keys, default=str)``, the same
    text, several times faster on large documents (a sweep's 10 000 variations: 3 s of the pure
    Python encoder, which ``json`` uses whenever ``indent`` is set): the plain values go through
    one recursive function here; anything else (subclasses, other types) goes through ``json``
    itself, its lines re-indented (JSON text holds no raw newline, so that is safe)."""
    pad = " " * int(indent)
    breaks: list[str] = []  # "\n" and the indentation of each level, made once
    strings: dict[str, str] = {}  # the keys repeat in every variation: each encoded once
    finite, real = math.isfinite, float.__repr__

    def string(s: str) -> str:
        text = strings.get(s)
        if text is None:
            text = strings[s] = json.dumps(s)
        return text

    def encode(o: Any, level: int) -> str:
        t = type(o)
        if t is float:
            return real(o) if finite(o) else "null"
        if t is str:
            return string(o)
        if o is None:
            return "null"
        if o is True:
            return "true"
        if o is False:
            return "false"
        if t is int:
            return int.__repr__(o)
        while len(breaks) <= level + 1:
            breaks.append("\n" + pad * len(breaks))
        inner, outer = breaks[level + 1], breaks[level]
        if t is JsonText:
            return o.replace("\n", outer)
        if t is list or t is tuple:
            if not o:
                return "[]"
            # floats, most of a sweep's values, without a call each
            parts = [real(v) if type(v) is float and finite(v) else encode(v, level + 1) for v in o]
            return "[" + inner + ("," + inner).join(parts) + outer + "]"
        if t is dict:
            if not o:
                return "{}"
            if not all(type(k) is str for k in o):
                o = {str(k): v for k, v in o.items()}  # as jsonable does
            items = sorted(o.items()) if sort_keys else o.items()
            parts = [string(k) + ": " + (real(v) if type(v) is float and finite(v)
                                         else encode(v, level + 1)) for k, v in items]
            return "{" + inner + ("," + inner).join(parts) + outer + "}"
        text = json.dumps(jsonable(o), indent=int(indent), sort_keys=sort_keys, default=str)
        return text.replace("\n", outer)

    return encode(obj, 0)


def hash_file(path: str | os.PathLike) -> str:
    """sha256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_temporary(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a temporary ``atomic_path`` made (left behind by a killed writer)."""
    name = Path(path).name
    return name.startswith(".") and _TMP_TAG in name


def collect_versions(*extra: str) -> dict[str, str]:
    """Versions of Python and of the packages artifacts depend on (cosim, numpy, scipy, fmpy,
    torch, onnx, onnxruntime, control, then the ``extra`` distribution names; those installed),
    read from the package metadata so that nothing, torch least of all, is imported."""
    versions = {"python": platform.python_version()}
    for name in dict.fromkeys((*_VERSIONED, *extra)):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions
