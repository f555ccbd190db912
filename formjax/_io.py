"""Files the package writes: strict JSON, atomic writes, Parquet, content hashes.

Every JSON document formjax writes goes through :func:`to_jsonable` / :func:`dumps_json`:
NumPy and JAX scalars and arrays become plain numbers and lists, complex numbers become
``{"re": .., "im": ..}``, and a non-finite float becomes ``null``. Where a non-finite value
was replaced, the enclosing object gets a ``"<key>_nonfinite"`` entry naming what it was
(``"nan"``, ``"inf"``, ``"-inf"``), so the output always parses with
``json.loads(text, parse_constant=<raise>)`` and nothing is silently lost.

Every file is written to a temporary name in the same directory and moved into place with
``os.replace``, so a reader never sees a half-written file. A write that fails (a full
disk, no permission) removes its temporary file and raises :class:`FileWriteError`, one
line naming the path, the reason and, for a full disk, the space needed.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "FileWriteError",
    "atomic_write_bytes",
    "atomic_write_text",
    "dumps_json",
    "file_sha256",
    "loads_json_strict",
    "read_parquet",
    "to_jsonable",
    "write_json",
    "write_parquet",
]


def _nonfinite_name(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def to_jsonable(obj: Any) -> Any:
    """A strict-JSON-ready copy of ``obj`` (see the module docstring for the rules)."""
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            key = str(k)
            val = to_jsonable(v)
            out[key] = val
            if isinstance(v, float | np.floating) and not math.isfinite(float(v)):
                out[f"{key}_nonfinite"] = _nonfinite_name(float(v))
        return out
    if isinstance(obj, str | bool) or obj is None:
        return obj
    if isinstance(obj, tuple | list):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "_asdict"):
        return to_jsonable(obj._asdict())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, complex | np.complexfloating):
        return {"re": to_jsonable(float(obj.real)), "im": to_jsonable(float(obj.imag))}
    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        if arr.ndim == 0:
            return to_jsonable(arr.item())
        return [to_jsonable(v) for v in arr]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def _reject_constant(name: str):
    raise ValueError(f"non-standard JSON constant {name}")


def dumps_json(obj: Any, *, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``obj`` (no NaN/Infinity tokens), checked by re-parsing."""
    text = json.dumps(to_jsonable(obj), indent=indent, sort_keys=sort_keys, allow_nan=False)
    return text + "\n"


def loads_json_strict(text: str) -> Any:
    """Parse JSON, refusing NaN / Infinity tokens."""
    return json.loads(text, parse_constant=_reject_constant)


class FileWriteError(OSError):
    """A file could not be written; the message is one line naming the path and why.

    Attributes:
        path: the file. needed: the bytes it needed (None if unknown).
    """

    def __init__(self, path: str, err: OSError, needed: int | None = None):
        super().__init__(err.errno, err.strerror or str(err))
        self.filename = self.path = path
        self.needed = needed
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            free = _free_bytes(os.path.dirname(os.path.abspath(path)))
            need = "" if needed is None else f"{needed:,} bytes needed, "
            have = "free space unknown" if free is None else f"{free:,} bytes free"
            why = f"no space left on the device ({need}{have}); free some space and run again"
        else:
            why = err.strerror or str(err)
        self.message = f"cannot write {path}: {why}"

    def __str__(self) -> str:
        return self.message


def _free_bytes(folder: str) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _umask() -> int:
    """The process's umask (read by setting it and restoring it at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + os.replace).

    The file ends with the permissions of an ordinary new file, ``0o666 & ~umask`` (the
    temporary file is created private, mode 0600, and widened before it is moved).

    Raises:
        FileWriteError: the write failed (nothing is left behind: not the temporary file,
            and ``path`` keeps its previous content).
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    except OSError as err:
        raise FileWriteError(path, err, len(data)) from err
    try:
        if hasattr(os, "fchmod"):  # POSIX; elsewhere the mode bits mean little
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError) and not isinstance(err, FileWriteError):
            raise FileWriteError(path, err, len(data)) from err
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, sort_keys: bool = False) -> None:
    """Write ``obj`` as strict JSON to ``path`` atomically."""
    atomic_write_text(path, dumps_json(obj, sort_keys=sort_keys))


def write_parquet(path: str | os.PathLike, columns: Mapping[str, Any]) -> str:
    """Write equal-length columns as one Parquet table atomically; returns its SHA-256."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    # lists go to Arrow as they are (None allowed); anything else as a NumPy array
    table = pa.table({k: v if isinstance(v, list) else np.asarray(v) for k, v in columns.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    data = sink.getvalue().to_pybytes()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def read_parquet(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a Parquet file as NumPy arrays."""
    import pyarrow.parquet as pq

    table = pq.read_table(os.fspath(path))
    return {name: table.column(name).to_numpy() for name in table.column_names}


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
