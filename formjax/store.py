"""The study directory: manifest, chunk index with content hashes, lock, verification.

A study directory holds

- ``manifest.json``: what the study is (scenario, options, seed, run count, versions) and
  its ``fingerprint``, the SHA-256 of everything that determines a run's result; the run
  count is not part of it, so a study can grow.
- ``chunks/chunk_<first run id>.parquet``: per-run rows for a contiguous range of run ids,
  written atomically (:func:`formjax._io.write_parquet`).
- ``chunks/index.jsonl``: one strict-JSON line per written chunk (file name, first run id,
  run count, SHA-256 of the file's bytes, the fingerprint it was computed under), appended
  and fsynced after the chunk file is in place. A chunk is *kept* on resume only when its
  line exists, names this study's fingerprint, its bytes hash to the recorded value and its
  ``run`` column is exactly the recorded range; anything else is recomputed.
- ``lock``: an advisory lock (``fcntl.flock``) held by the one process writing the
  directory, with its pid and host written inside so that a refused writer can name the
  holder. The kernel releases the lock when the holder dies, so a stale lock file (a dead
  pid) is simply taken over.

Run ids are 64-bit (``int64`` in the tables, file names padded to 19 digits).
"""

from __future__ import annotations

import fcntl
import os
import socket
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from . import _io

__all__ = [
    "ChunkRecord",
    "StudyLock",
    "StudyLockedError",
    "StudyStore",
    "missing_ranges",
]

INDEX = "index.jsonl"
MAX_RUN_ID = 2**63 - 1


class StudyLockedError(RuntimeError):
    """Another live process holds the study directory's lock."""


@dataclass(frozen=True)
class ChunkRecord:
    """One line of the chunk index: rows ``first .. first + n - 1`` in ``file``."""

    file: str
    first: int
    n: int
    sha256: str
    fingerprint: str

    @property
    def stop(self) -> int:
        return self.first + self.n


def chunk_name(first: int) -> str:
    """File name of the chunk whose first run id is ``first`` (19 digits: any int64)."""
    return f"chunk_{int(first):019d}.parquet"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class StudyLock:
    """Advisory lock on a study directory (context manager).

    Raises:
        StudyLockedError: when another process holds it; the message names its pid and
            host and when it started.
    """

    def __init__(self, folder: str):
        self.path = os.path.join(folder, "lock")
        self._fd: int | None = None
        self.took_over: dict | None = None

    def acquire(self) -> StudyLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = self._read(fd)
            os.close(fd)
            who = (
                f"pid {owner.get('pid')} on host {owner.get('host')!r} (since {owner.get('since')})"
                if owner
                else "another process"
            )
            raise StudyLockedError(
                f"the study directory {os.path.dirname(self.path)!r} is being written by "
                f"{who}; wait for it to finish or stop it (a second writer would mix chunks)"
            ) from None
        previous = self._read(fd)
        if previous:
            # the lock was free, so its recorded holder is gone: a stale lock, taken over
            self.took_over = previous
            alive = previous.get("host") == socket.gethostname() and _pid_alive(
                int(previous.get("pid", -1))
            )
            warnings.warn(
                f"took over a stale lock of {os.path.dirname(self.path)!r} left by pid "
                f"{previous.get('pid')} on host {previous.get('host')!r} "
                f"({'alive but not holding it' if alive else 'no longer running'})",
                stacklevel=3,
            )
        owner = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, _io.dumps_json(owner, indent=None).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    @staticmethod
    def _read(fd: int) -> dict | None:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        if not text:
            return None
        try:
            return _io.loads_json_strict(text)
        except ValueError:
            return {"pid": "?", "host": "?", "since": "?"}

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # an empty file: released cleanly
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> StudyLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def missing_ranges(runs: int, kept: Iterable[ChunkRecord], chunk: int) -> list[tuple[int, int]]:
    """``(first, n)`` pieces of at most ``chunk`` runs covering ``[0, runs)`` minus ``kept``.

    Pieces start on multiples of ``chunk`` where possible, so a fresh study's chunks are
    ``k * chunk``; a grown study fills the gaps and appends.
    """
    covered = sorted((r.first, r.stop) for r in kept)
    gaps, pos = [], 0
    for a, b in covered:
        if a > pos:
            gaps.append((pos, min(a, runs)))
        pos = max(pos, b)
        if pos >= runs:
            break
    if pos < runs:
        gaps.append((pos, runs))
    out = []
    for a, b in gaps:
        while a < b:
            stop = min(b, (a // chunk + 1) * chunk)
            out.append((a, stop - a))
            a = stop
    return out


class StudyStore:
    """Chunk files and their index in ``folder/chunks`` (the caller holds the lock)."""

    def __init__(self, folder: str):
        self.folder = folder
        self.chunks = os.path.join(folder, "chunks")
        os.makedirs(self.chunks, exist_ok=True)
        self.index_path = os.path.join(self.chunks, INDEX)

    # -- index -----------------------------------------------------------------------

    def records(self) -> list[ChunkRecord]:
        """The index's records, the last line per file winning; unreadable lines skipped."""
        if not os.path.exists(self.index_path):
            return []
        out: dict[str, ChunkRecord] = {}
        with open(self.index_path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                try:
                    d = _io.loads_json_strict(line)
                    rec = ChunkRecord(
                        str(d["file"]),
                        int(d["first"]),
                        int(d["n"]),
                        str(d["sha256"]),
                        str(d["fingerprint"]),
                    )
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut short by a crash: its chunk is recomputed
                out[rec.file] = rec
        return list(out.values())

    def write_chunk(self, columns: dict[str, np.ndarray], fingerprint: str) -> ChunkRecord:
        """Write one chunk atomically, then append its index line (fsynced)."""
        run = np.asarray(columns["run"], np.int64)
        first, n = int(run[0]), int(run.size)
        if not np.array_equal(run, np.arange(first, first + n, dtype=np.int64)):
            raise ValueError("a chunk's `run` column must be a contiguous range")
        name = chunk_name(first)
        digest = _io.write_parquet(os.path.join(self.chunks, name), columns)
        rec = ChunkRecord(name, first, n, digest, fingerprint)
        line = _io.dumps_json(rec.__dict__, indent=None)
        with open(self.index_path, "a+b") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell():  # after a line torn by a crash, start a new line
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":
                    line = "\n" + line
            fh.write(line.encode("utf-8"))
            fh.flush()
            os.fsync(fh.fileno())
        return rec

    # -- verification ----------------------------------------------------------------

    def verify(self, fingerprint: str, runs: int) -> tuple[list[ChunkRecord], list[str]]:
        """The chunks that may be kept, and one line per chunk that may not (and why).

        A chunk is kept when its index line carries ``fingerprint``, the file's SHA-256
        equals the recorded one, its ``run`` column is exactly the recorded range, the
        range lies inside ``[0, runs)`` and does not overlap a chunk already kept.
        """
        kept: list[ChunkRecord] = []
        problems: list[str] = []
        indexed = set()
        for rec in sorted(self.records(), key=lambda r: r.first):
            indexed.add(rec.file)
            path = os.path.join(self.chunks, rec.file)
            why = None
            if rec.fingerprint != fingerprint:
                why = "computed for another study (fingerprint differs)"
            elif not os.path.exists(path):
                why = "file missing"
            elif _io.file_sha256(path) != rec.sha256:
                why = "content hash differs from the one recorded when it was written"
            elif rec.first < 0 or rec.stop > runs:
                why = f"run ids {rec.first}..{rec.stop - 1} outside 0..{runs - 1}"
            elif kept and rec.first < kept[-1].stop:
                why = f"run ids overlap {kept[-1].file}"
            else:
                try:
                    run = _io.read_parquet(path)["run"]
                except Exception as err:  # unreadable although the hash matched
                    why = f"unreadable ({type(err).__name__})"
                else:
                    if not np.array_equal(run, np.arange(rec.first, rec.stop)):
                        why = "its run column is not the recorded range"
            if why is None:
                kept.append(rec)
            else:
                problems.append(f"{rec.file}: {why}; recomputing it")
        for name in sorted(os.listdir(self.chunks)):
            if name.endswith(".parquet") and name not in indexed:
                problems.append(f"{name}: not in the chunk index; not used")
        return kept, problems

    def load(self, records: list[ChunkRecord], runs: int) -> dict[str, np.ndarray]:
        """Concatenate the chunks' columns in run order, checking every id exactly once."""
        records = sorted(records, key=lambda r: r.first)
        tables = [_io.read_parquet(os.path.join(self.chunks, r.file)) for r in records]
        if not tables:
            raise ValueError(f"the study in {self.folder!r} holds no chunk")
        cols = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
        check_run_ids(cols["run"], runs)
        return cols


def check_run_ids(run: np.ndarray, runs: int) -> None:
    """Raise unless ``run`` is ``0 .. runs - 1``, each exactly once, in order."""
    run = np.asarray(run)
    if run.size != runs or not np.array_equal(run, np.arange(runs, dtype=run.dtype)):
        ids, counts = np.unique(run, return_counts=True)
        dup = ids[counts > 1][:5].tolist()
        n_missing = runs - int(np.isin(ids, np.arange(runs)).sum()) if runs < 1e8 else "?"
        raise ValueError(
            f"run ids are not 0..{runs - 1} exactly once: {run.size} rows, "
            f"duplicated {dup}, {n_missing} missing"
        )
