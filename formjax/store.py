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
  directory. The file holds a small JSON record marked ``"formjax": "study lock"`` with the
  holder's pid and host (so that a refused writer can name it), or a released record. The
  kernel releases the lock when the holder dies, so a stale lock file (a dead pid) is
  simply taken over. A file named ``lock`` without that mark is someone else's: it is
  never opened for writing, and the study is refused.

Anything in the directory that formjax would read but did not write (a manifest or index
line that does not parse as what formjax writes, a foreign ``lock``) raises
:class:`StudyDirectoryError`, one line: ``this is not a formjax study directory: <path>:
<what is wrong>``.

Run ids are 64-bit (``int64`` in the tables, file names padded to 19 digits).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import socket
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from . import _io

__all__ = [
    "ChunkRecord",
    "StudyDirectoryError",
    "StudyLock",
    "StudyLockedError",
    "StudyStore",
    "missing_ranges",
]

INDEX = "index.jsonl"
MAX_RUN_ID = 2**63 - 1


class StudyLockedError(RuntimeError):
    """Another live process holds the study directory's lock."""


class StudyDirectoryError(ValueError):
    """The directory holds files formjax would read or write that formjax did not write.

    Attributes:
        path: the directory (or file) concerned.
    """

    def __init__(self, path: str, what: str):
        super().__init__(f"this is not a formjax study directory: {path}: {what}")
        self.path = path


LOCK_MARK = "study lock"
_HEX64 = re.compile(r"[0-9a-f]{64}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def read_manifest(folder: str, expected_format: str) -> dict | None:
    """``folder/manifest.json`` checked to be a formjax manifest, or None if absent.

    A manifest must be a JSON object with ``format`` = ``expected_format``, a 64-digit hex
    ``fingerprint``, an integer ``runs`` in 1 .. 2^63 - 1 and an integer ``seed``.

    Raises:
        StudyDirectoryError: naming the file and the first thing wrong with it.
    """
    path = os.path.join(folder, "manifest.json")
    if not os.path.lexists(path):
        return None

    def bad(what: str):
        return StudyDirectoryError(folder, f"manifest.json {what}")

    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as err:
        raise bad(f"cannot be read ({err.strerror or type(err).__name__})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise bad(f"is not UTF-8 text (byte {err.start})") from None
    try:
        d = _io.loads_json_strict(text)
    except ValueError as err:
        raise bad(f"is not valid JSON ({err})") from None
    if not isinstance(d, dict):
        raise bad(f"holds a JSON {type(d).__name__}, not an object")
    fmt = d.get("format")
    if fmt != expected_format:
        if not isinstance(fmt, str) or not fmt.startswith("formjax-"):
            raise bad(f"has no formjax `format` (expected {expected_format!r}, got {fmt!r})")
        raise bad(
            f"has format {fmt!r}, this formjax reads {expected_format!r} (use the formjax "
            "that wrote it, or another directory)"
        )
    fp = d.get("fingerprint")
    if not isinstance(fp, str) or not _HEX64.fullmatch(fp):
        raise bad(f"`fingerprint` must be 64 hex digits, got {fp!r}")
    runs = d.get("runs")
    if not _is_int(runs) or not 1 <= runs <= MAX_RUN_ID:
        raise bad(f"`runs` must be an integer in 1 .. 2^63 - 1, got {runs!r}")
    if not _is_int(d.get("seed")):
        raise bad(f"`seed` must be an integer, got {d.get('seed')!r}")
    return d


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

    The lock file is created with its record already inside (written to a temporary
    file, then hard-linked into place), so a ``lock`` file that is empty or holds
    anything but a formjax lock record was not written by formjax and is left alone.

    Raises:
        StudyLockedError: when another process holds it; the message names its pid and
            host and when it started.
        StudyDirectoryError: when ``folder/lock`` is not a formjax lock file (it is not
            touched).
    """

    def __init__(self, folder: str):
        self.folder = folder
        self.path = os.path.join(folder, "lock")
        self._fd: int | None = None
        self.took_over: dict | None = None

    def _owner(self) -> dict:
        return {
            "formjax": LOCK_MARK,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def _create(self) -> bool:
        """Create the lock file holding this process's record; False if it exists."""
        data = _io.dumps_json(self._owner(), indent=None).encode()
        tmp = os.path.join(self.folder, f".lock-{os.getpid()}-{time.monotonic_ns()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                return False
            except OSError:  # a file system without hard links: create, then write
                try:
                    fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                except FileExistsError:
                    return False
                try:
                    os.write(fd, data)
                finally:
                    os.close(fd)
            return True
        finally:
            os.unlink(tmp)

    def acquire(self) -> StudyLock:
        try:
            created = self._create()
        except OSError as err:  # a full disk, a read-only folder: one line naming the file
            raise _io.FileWriteError(self.path, err) from err
        if not created:  # read-only first: a foreign file is never opened for writing
            check_lock_file(self.folder)
        fd = os.open(self.path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _lock_record(os.pread(fd, 4097, 0)) or {}
            os.close(fd)
            who = (
                f"pid {owner.get('pid')} on host {owner.get('host')!r} (since {owner.get('since')})"
                if "pid" in owner
                else "another process"
            )
            raise StudyLockedError(
                f"the study directory {self.folder!r} is being written by "
                f"{who}; wait for it to finish or stop it (a second writer would mix chunks)"
            ) from None
        previous = _lock_record(os.pread(fd, 4097, 0))
        if previous is None:  # replaced between the check and the open: not ours after all
            os.close(fd)
            raise StudyDirectoryError(
                self.folder, "`lock` changed while it was being opened and is not a formjax lock"
            )
        mine = previous.get("pid") == os.getpid() and previous.get("host") == socket.gethostname()
        if "pid" in previous and not (created and mine):
            # the lock was free, so its recorded holder is gone: a stale lock, taken over
            self.took_over = previous
            pid = previous.get("pid")
            alive = (
                previous.get("host") == socket.gethostname() and _is_int(pid) and _pid_alive(pid)
            )
            warnings.warn(
                f"took over a stale lock of {self.folder!r} left by pid "
                f"{pid} on host {previous.get('host')!r} "
                f"({'alive but not holding it' if alive else 'no longer running'})",
                stacklevel=3,
            )
        try:
            self._write(fd, self._owner())
        except OSError as err:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise _io.FileWriteError(self.path, err) from err
        self._fd = fd
        return self

    @staticmethod
    def _write(fd: int, record: dict) -> None:
        os.ftruncate(fd, 0)
        os.pwrite(fd, _io.dumps_json(record, indent=None).encode(), 0)
        os.fsync(fd)

    def release(self) -> None:
        if self._fd is not None:
            released = {
                "formjax": LOCK_MARK,
                "released": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            try:
                # released cleanly; on a full disk the holder's record stays (a later
                # writer takes it over as stale), and the error that got us here is kept
                with contextlib.suppress(OSError):
                    self._write(self._fd, released)
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> StudyLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_lock_file(folder: str) -> None:
    """Raise unless ``folder/lock`` is absent or a formjax lock file (read-only check).

    Raises:
        StudyDirectoryError: naming the file, which is left as it is.
    """
    path = os.path.join(folder, "lock")
    if not os.path.lexists(path):
        return
    if os.path.islink(path) or not os.path.isfile(path):
        raise StudyDirectoryError(
            folder, "`lock` is not a regular file; formjax leaves it alone (move it away)"
        )
    try:
        with open(path, "rb") as fh:
            head = fh.read(4097)
    except OSError as err:
        raise StudyDirectoryError(
            folder, f"`lock` cannot be read ({err.strerror or type(err).__name__})"
        ) from None
    if _lock_record(head) is None:
        size = os.path.getsize(path)
        raise StudyDirectoryError(
            folder,
            f"`lock` ({'an empty file' if size == 0 else f'{size} bytes'}) is not a formjax "
            "lock file, and formjax does not touch files it did not write: move it away or "
            "choose another directory",
        )


def check_directory(folder: str, expected_format: str) -> dict | None:
    """Read-only checks of a study directory before any computation: its manifest
    (:func:`read_manifest`, returned), its lock file and its chunk index. Nothing is
    created; an absent directory passes (None).

    Raises:
        StudyDirectoryError: the first thing that formjax did not write.
    """
    if not os.path.lexists(folder):
        return None
    if not os.path.isdir(folder):
        raise StudyDirectoryError(folder, "not a directory")
    manifest = read_manifest(folder, expected_format)
    check_lock_file(folder)
    read_index(folder)
    return manifest


def _lock_record(data: bytes) -> dict | None:
    """The formjax lock record in ``data`` (held: pid, host, since; or released), or None."""
    if len(data) > 4096:
        return None
    try:
        d = _io.loads_json_strict(data.decode("utf-8"))
    except ValueError:
        return None
    if not isinstance(d, dict) or d.get("formjax") != LOCK_MARK:
        return None
    return d


def read_index(folder: str) -> list[ChunkRecord]:
    """The records of ``folder/chunks/index.jsonl``, the last line per file winning.

    A line that does not parse as JSON is one torn by a crash: skipped (its chunk is
    recomputed). A line that parses but is not a record formjax writes was edited.

    Raises:
        StudyDirectoryError: on an edited line (naming its number) or an index that is
            not a readable file.
    """
    path = os.path.join(folder, "chunks", INDEX)
    if not os.path.lexists(path):
        return []
    where = os.path.join("chunks", INDEX)
    try:
        with open(path, "rb") as fh:
            lines = fh.read().split(b"\n")
    except OSError as err:
        why = err.strerror or type(err).__name__
        raise StudyDirectoryError(folder, f"{where} cannot be read ({why})") from None
    out: dict[str, ChunkRecord] = {}
    for number, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            d = _io.loads_json_strict(raw.decode("utf-8"))
        except ValueError:  # UnicodeDecodeError included: a line cut short by a crash
            continue
        rec = _record(d)
        if isinstance(rec, str):
            raise StudyDirectoryError(folder, f"{where} line {number}: {rec}")
        out[rec.file] = rec
    return list(out.values())


def _record(d) -> ChunkRecord | str:
    """The index line ``d`` as a record, or what is wrong with it."""
    keys = ("file", "first", "n", "sha256", "fingerprint")
    if not isinstance(d, dict) or set(d) != set(keys):
        got = sorted(d) if isinstance(d, dict) else type(d).__name__
        return f"expected an object with keys {list(keys)}, got {got}"
    first, n = d["first"], d["n"]
    if not _is_int(first) or not 0 <= first <= MAX_RUN_ID:
        return f"`first` must be a run id (an integer >= 0), got {first!r}"
    if not _is_int(n) or not 1 <= n <= MAX_RUN_ID - first + 1:
        return f"`n` must be a run count >= 1, got {n!r}"
    if d["file"] != chunk_name(first):
        return f"`file` must be {chunk_name(first)!r} for first = {first}, got {d['file']!r}"
    for k in ("sha256", "fingerprint"):
        if not isinstance(d[k], str) or not _HEX64.fullmatch(d[k]):
            return f"`{k}` must be 64 hex digits, got {d[k]!r}"
    return ChunkRecord(d["file"], first, n, d["sha256"], d["fingerprint"])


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
        if os.path.lexists(self.chunks) and not os.path.isdir(self.chunks):
            raise StudyDirectoryError(folder, "`chunks` exists but is not a directory")
        os.makedirs(self.chunks, exist_ok=True)
        self.index_path = os.path.join(self.chunks, INDEX)

    # -- index -----------------------------------------------------------------------

    def records(self) -> list[ChunkRecord]:
        """The index's records (:func:`read_index`)."""
        return read_index(self.folder)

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
        try:
            with open(self.index_path, "a+b", buffering=0) as fh:
                fh.seek(0, os.SEEK_END)
                size = fh.tell()
                if size:  # after a line torn by a crash, start a new line
                    fh.seek(-1, os.SEEK_END)
                    if fh.read(1) != b"\n":
                        line = "\n" + line
                try:
                    fh.write(line.encode("utf-8"))
                    fh.flush()
                    os.fsync(fh.fileno())
                except OSError:
                    fh.truncate(size)  # no partial line left behind
                    raise
        except OSError as err:
            with contextlib.suppress(OSError):  # a chunk without its index line is never used
                os.unlink(os.path.join(self.chunks, name))
            raise _io.FileWriteError(self.index_path, err, len(line)) from err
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
