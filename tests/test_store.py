"""Study directories that cannot lose or mix data: hashes, locks, growth, guards, 64-bit ids."""

import errno
import json
import os
import re
import signal
import subprocess
import sys
import tracemalloc

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from formjax import _io
from formjax.engine import BatchEngine, EngineOptions, flatten_state
from formjax.metrics import finalize
from formjax.montecarlo import (
    IntegrityWarning,
    ResourceError,
    _Spec,
    _start,
    load_study,
    run_key,
    run_study,
)
from formjax.sampling import _run_ids
from formjax.store import INDEX, StudyDirectoryError, StudyLock, StudyLockedError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# an explicit, unchecked step: these tests are about the loop and the store, not accuracy
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
COLS = ("run", "failed", "settled", "ultimate_bound", "peak_error", "control_energy")


@pytest.fixture(scope="module")
def reference(paper):
    """40 runs of seed 3 in memory, chunks of 8: the uninterrupted study."""
    return run_study(paper.system, paper.params, runs=40, seed=3, options=SHORT, chunk=8)


def _study(paper, out, **kw):
    kw = {"runs": 40, "seed": 3, "options": SHORT, "chunk": 8, "out": out, **kw}
    return run_study(paper.system, paper.params, **kw)


def _same(a, b):
    for name in COLS:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def _chunk(out, first):
    return out / "chunks" / f"chunk_{first:019d}.parquet"


def test_corrupted_chunks_are_detected_and_recomputed(paper, reference, tmp_path):
    out = tmp_path / "s"
    _study(paper, out)
    # three kinds of damage: bytes changed, truncated, one chunk copied over another
    data = bytearray(_chunk(out, 8).read_bytes())
    data[len(data) // 2] ^= 0xFF
    _chunk(out, 8).write_bytes(bytes(data))
    _chunk(out, 16).write_bytes(_chunk(out, 16).read_bytes()[:100])
    _chunk(out, 32).write_bytes(_chunk(out, 24).read_bytes())
    untouched = {f: os.path.getmtime(_chunk(out, f)) for f in (0, 24)}
    with pytest.raises(ValueError, match="does not verify"):
        load_study(out)
    with pytest.warns(IntegrityWarning) as rec:
        res = _study(paper, out, resume=True)
    msgs = sorted(str(w.message) for w in rec)
    assert len(msgs) == 3 and all("content hash differs" in m for m in msgs), msgs
    assert res.summary["integrity"]["kept_chunks"] == 2
    assert res.summary["integrity"]["computed_chunks"] == 3
    assert {f: os.path.getmtime(_chunk(out, f)) for f in (0, 24)} == untouched
    _same(reference.metrics, res.metrics)
    _, cols = load_study(out)  # now verifies: every run id exactly once
    _same(reference.metrics, cols)
    assert np.array_equal(np.unique(cols["run"]), np.arange(40)) and cols["run"].size == 40


def test_index_entry_and_manifest_loss(paper, reference, tmp_path):
    out = tmp_path / "s"
    _study(paper, out)
    # a chunk whose index line is gone is never used; a torn last index line is skipped
    lines = (out / "chunks" / "index.jsonl").read_text().splitlines()
    kept = [ln for ln in lines if '"first": 16' not in ln]
    (out / "chunks" / "index.jsonl").write_text("\n".join(kept) + '\n{"file": "chu')
    with pytest.warns(IntegrityWarning, match="not in the chunk index"):
        res = _study(paper, out, resume=True)
    assert res.summary["integrity"]["computed_chunks"] == 1
    _same(reference.metrics, res.metrics)
    # no manifest: not adopted without resume, and never by a study of another seed
    (out / "manifest.json").unlink()
    with pytest.raises(FileExistsError, match="holds chunk data but no manifest"):
        _study(paper, out, seed=4)
    with pytest.warns(IntegrityWarning, match="fingerprint differs"):
        res4 = _study(paper, out, seed=4, resume=True)
    assert res4.summary["integrity"]["kept_chunks"] == 0
    fresh4 = run_study(paper.system, paper.params, runs=40, seed=4, options=SHORT, chunk=8)
    _same(fresh4.metrics, res4.metrics)
    manifest, cols = load_study(out)
    assert manifest["seed"] == 4
    _same(fresh4.metrics, cols)


HOLDER = """
import sys, time
from formjax.store import StudyLock
lock = StudyLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(600)
"""


def test_second_writer_refused_and_stale_lock_taken_over(paper, reference, tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    p = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(StudyLockedError, match=rf"being written by pid {p.pid} on host"):
            _study(paper, out)
        assert not (out / "manifest.json").exists()  # refused before writing anything
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    # the holder died: its lock file still names it, the lock is taken over
    assert json.loads((out / "lock").read_text())["pid"] == p.pid
    with pytest.warns(UserWarning, match=rf"stale lock .* pid {p.pid} .*no longer running"):
        res = _study(paper, out)
    _same(reference.metrics, res.metrics)
    # the same process cannot write a directory it is already writing either
    with StudyLock(str(out)), pytest.raises(StudyLockedError, match=f"pid {os.getpid()}"):
        _study(paper, out, resume=True)


def test_runs_raised_on_resume_computes_only_new_runs(paper, reference, tmp_path):
    out = tmp_path / "grow"
    small = _study(paper, out, runs=20)
    assert small.summary["integrity"]["computed_chunks"] == 3
    before = {f: os.path.getmtime(f) for f in (out / "chunks").glob("*.parquet")}
    with pytest.raises(ValueError, match="can grow, not shrink"):
        _study(paper, out, runs=16, resume=True)
    grown = _study(paper, out, runs=40, resume=True)
    assert grown.summary["timing"]["computed_runs"] == 20  # 20..23 fill the last chunk
    assert grown.summary["integrity"]["kept_runs"] == 20
    assert {f: os.path.getmtime(f) for f in before} == before
    _same(reference.metrics, grown.metrics)  # equals a fresh study of 40 runs
    manifest, cols = load_study(out)
    assert manifest["runs"] == 40
    _same(reference.metrics, cols)


def test_run_ids_are_64_bit(paper):
    key = jax.random.PRNGKey(3)
    ids = [0, 5, 2**31 - 1, 2**31 + 5, 2**32 - 1]
    for i in ids:  # below 2^32: exactly fold_in(key, i), the keys of every earlier study
        np.testing.assert_array_equal(
            run_key(key, _start(i)), jax.random.fold_in(key, np.uint32(i))
        )
    pairs = np.asarray(_run_ids(_start(2**32 - 2), 4))
    assert pairs.tolist() == [[0, 2**32 - 2], [0, 2**32 - 1], [1, 0], [1, 1]]
    assert not np.array_equal(run_key(key, _start(2**32 + 5)), run_key(key, _start(5)))
    # a chunk across the 2^32 boundary equals runs built one by one from their keys
    first = 2**32 - 4
    opts = SHORT.resolve(paper.system, paper.params)
    spec = _Spec(paper.system, paper.params, opts, reference_initial(), 8, 3)
    cols, _ = spec.compute(first, 8, [jax.local_devices()[0]])
    assert cols["run"].tolist() == list(range(first, first + 8))
    keys = [
        jax.random.fold_in(key, np.uint32(i % 2**32))
        if i < 2**32
        else jax.random.fold_in(jax.random.fold_in(key, np.uint32(i % 2**32)), np.uint32(1))
        for i in range(first, first + 8)
    ]
    Y0 = jnp.stack(
        [flatten_state(paper.system, reference_initial().sample(k, paper.system)) for k in keys],
        axis=1,
    )
    direct = finalize(jax.jit(BatchEngine(paper.system, opts).run)(paper.params, Y0), opts)
    np.testing.assert_array_equal(direct["ultimate_bound"], cols["ultimate_bound"])


def reference_initial():
    from formjax.sampling import InitialConditions

    return InitialConditions()


@pytest.mark.parametrize(
    "argv",
    # a chunk is never above the runs, so a huge --chunk is refused with as many runs
    [
        ["--runs", "1000000000000"],
        ["--runs", "3000000000"],
        ["--runs", "100000000", "--chunk", "100000000"],
    ],
)
def test_guards_refuse_oversize_quickly(tmp_path, capsys, monkeypatch, argv):
    """Refused before any program is built or run (no compiled chunk, no step pilot), and
    without allocating the study's arrays."""
    from formjax import chunks, engine
    from formjax.cli import main

    def forbidden(*a, **k):
        raise AssertionError("a refused study built or ran a program")

    for mod, name in [(chunks, "chunk_runner"), (chunks, "_compiled_runner")]:
        monkeypatch.setattr(mod, name, forbidden)
    monkeypatch.setattr(engine, "_pilot", forbidden)
    out = tmp_path / "big"
    tracemalloc.start()
    rc = main(["montecarlo", *argv, "--out", str(out), "--no-plots", "--quiet"])
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "does not fit this machine" in err and "GiB are available" in err, err
    assert "--allow-large" in err
    assert peak < 50 * 2**20, peak
    assert not out.exists()


def test_unrepresentable_numbers_refused(paper):
    with pytest.raises(ValueError, match=r"`seed` = 18446744073709551616 is out of range"):
        run_study(paper.system, paper.params, runs=8, seed=2**64, options=SHORT)
    with pytest.raises(ValueError, match=r"`runs` = 9223372036854775808 is out of range"):
        run_study(paper.system, paper.params, runs=2**63, options=SHORT)
    with pytest.raises(ResourceError, match="GiB"):
        run_study(paper.system, paper.params, runs=2**62, options=SHORT)


def test_summary_json_is_strict_when_everything_fails(tmp_path):
    import formjax

    ex = formjax.paper_example(a_row2="one")
    params = ex.params._replace(c=np.float64(0.0))  # diverges: every run fails
    out = tmp_path / "fail"
    res = run_study(
        ex.system,
        params,
        runs=8,
        chunk=8,
        # an explicit step: the step choice of a diverging loop is not the subject here
        options=EngineOptions(horizon=40.0, tail=10.0, dt=0.25, check_dt=False),
        out=out,
        certified_bound=float("nan"),
    )
    assert res.failures == 8
    s = _io.loads_json_strict((out / "summary.json").read_text())
    assert s["metrics"]["ultimate_bound"] is None and "every run failed" in s["note"]
    assert s["certified_bound"] is None and s["certified_bound_nonfinite"] == "nan"
    assert s["fraction_above_certified"] is None and s["certified_note"] == "no successful run"


# --- what formjax did not write: refused in one line, never touched --------------------


def _valid_manifest(paper, folder):
    from formjax.montecarlo import _manifest
    from formjax.sampling import InitialConditions

    m = _manifest(paper.system, paper.params, SHORT, InitialConditions(), 0, 8)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "manifest.json").write_text(json.dumps(m))
    return m


def _cli_err(argv, capsys):
    from formjax.cli import main

    rc = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return rc, err.strip()


MANIFEST_DAMAGE = {
    "not JSON": (b'{"format": ', r"manifest.json is not valid JSON"),
    "a list": (b"[]", r"manifest.json holds a JSON list, not an object"),
    "empty object": (b"{}", r"manifest.json has no formjax `format`"),
    "not UTF-8": (b'{"format": "\xff"}', r"manifest.json is not UTF-8 text \(byte 12\)"),
    "older format": (None, r"manifest.json has format 'formjax-montecarlo-1', this formjax"),
    "no fingerprint": (None, r"manifest.json `fingerprint` must be 64 hex digits, got None"),
    "runs a string": (
        None,
        r"manifest.json `runs` must be an integer in 1 \.\. 2\^63 - 1, got 'ten'",
    ),
    "seed missing": (None, r"manifest.json `seed` must be an integer, got None"),
}


def test_damaged_manifest_is_one_line_exit_2(paper, tmp_path_factory, capsys):
    tmp_path = tmp_path_factory.mktemp("damaged")  # outside tmp_path's strict-JSON check
    for name, (data, match) in MANIFEST_DAMAGE.items():
        folder = tmp_path / name.replace(" ", "_")
        m = _valid_manifest(paper, folder)
        if data is None:
            edit = {
                "older format": {"format": "formjax-montecarlo-1"},
                "no fingerprint": {"fingerprint": None},
                "runs a string": {"runs": "ten"},
                "seed missing": {"seed": None},
            }[name]
            data = json.dumps({**m, **edit}).encode()
        (folder / "manifest.json").write_bytes(data)
        line = rf"this is not a formjax study directory: {re.escape(str(folder))}: {match}"
        with pytest.raises(StudyDirectoryError, match=line):
            load_study(folder)
        with pytest.raises(StudyDirectoryError, match=line):
            _study(paper, folder, resume=True)
        argv = ["montecarlo", "--out", str(folder), "--resume", "--runs", "8", "--dt", "0.25"]
        rc, err = _cli_err([*argv, "--no-plots", "--quiet"], capsys)
        assert rc == 2 and re.search(line, err), (name, err)
        assert not (folder / "chunks").exists()  # refused before anything was written
    # a directory where the manifest should be
    folder = tmp_path / "dir"
    (folder / "manifest.json").mkdir(parents=True)
    with pytest.raises(StudyDirectoryError, match=r"manifest.json cannot be read"):
        load_study(folder)


INDEX_DAMAGE = {
    "keys": ('{"file": "x"}', r"line 2: expected an object with keys \['file', 'first'"),
    "file name": (
        '{"file": "../../etc/x", "first": 0, "n": 8, "sha256": "%s", "fingerprint": "%s"}',
        r"line 2: `file` must be 'chunk_0000000000000000000.parquet' for first = 0",
    ),
    "run count": (
        '{"file": "chunk_0000000000000000000.parquet", "first": 0, "n": -8, '
        '"sha256": "%s", "fingerprint": "%s"}',
        r"line 2: `n` must be a run count >= 1, got -8",
    ),
    "a list": ("[1, 2]", r"line 2: expected an object with keys .* got list"),
}


@pytest.mark.parametrize("damage", list(INDEX_DAMAGE))
def test_hand_edited_index_line_is_one_line_exit_2(paper, tmp_path, capsys, damage):
    folder = tmp_path / "s"
    m = _valid_manifest(paper, folder)
    (folder / "chunks").mkdir()
    line, match = INDEX_DAMAGE[damage]
    if "%s" in line:
        line = line % ("0" * 64, m["fingerprint"])
    # a torn first line (a crash) is skipped; the edited second line is refused
    (folder / "chunks" / "index.jsonl").write_text('{"file": "chu\n' + line + "\n")
    where = rf"this is not a formjax study directory: {re.escape(str(folder))}: chunks/index.jsonl "
    with pytest.raises(StudyDirectoryError, match=where + match):
        load_study(folder)
    argv = ["montecarlo", "--out", str(folder), "--resume", "--runs", "8", "--dt", "0.25"]
    rc, err = _cli_err([*argv, "--no-plots", "--quiet"], capsys)
    assert rc == 2 and re.search(where + match, err), err


@pytest.mark.parametrize("content", [b"my notes: do not delete\n", b"", b'{"pid": 12}'])
def test_a_users_lock_file_is_never_touched(paper, tmp_path, capsys, content):
    folder = tmp_path / "mine"
    folder.mkdir()
    lock = folder / "lock"
    lock.write_bytes(content)
    os.utime(lock, (1_000_000_000, 1_000_000_000))
    size = "an empty file" if not content else f"{len(content)} bytes"
    match = (
        rf"this is not a formjax study directory: {re.escape(str(folder))}: `lock` \({size}\) "
        "is not a formjax lock file, and formjax does not touch files it did not write"
    )
    with pytest.raises(StudyDirectoryError, match=match):
        _study(paper, folder)
    with pytest.raises(StudyDirectoryError, match=match):
        StudyLock(str(folder)).acquire()  # the lock itself checks too
    rc, err = _cli_err(["montecarlo", "--out", str(folder), "--no-plots", "--quiet"], capsys)
    assert rc == 2 and re.search(match, err), err
    assert lock.read_bytes() == content and os.stat(lock).st_mtime == 1_000_000_000
    assert sorted(os.listdir(folder)) == ["lock"]  # nothing written beside it


def test_lock_records_are_formjax_records(tmp_path):
    with StudyLock(str(tmp_path)):
        held = json.loads((tmp_path / "lock").read_text())
        assert held["formjax"] == "study lock" and held["pid"] == os.getpid()
    released = json.loads((tmp_path / "lock").read_text())
    assert released["formjax"] == "study lock" and "pid" not in released
    with StudyLock(str(tmp_path)):  # a released lock is taken without a warning
        pass
    assert [f for f in os.listdir(tmp_path) if f != "lock"] == []  # no temporary left


def _no_space(real, failing):
    def fake(*args):
        if failing(*args):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*args)

    return fake


def test_full_disk_is_one_line_and_leaves_nothing_partial(paper, reference, tmp_path, monkeypatch):
    from formjax._io import FileWriteError, write_json

    # any atomic write: the reason, the bytes needed, the old content kept, no temporary
    path = tmp_path / "summary.json"
    path.write_text('{"old": true}\n')
    with monkeypatch.context() as mp:
        mp.setattr(os, "fsync", _no_space(os.fsync, lambda fd: True))
        need = len(_io.dumps_json({"x": list(range(100))}).encode())
        with pytest.raises(
            FileWriteError,
            match=rf"^cannot write {re.escape(str(path))}: no space left on the device "
            rf"\({need:,} bytes needed, [\d,]+ bytes free\); free some space and run again$",
        ):
            write_json(path, {"x": list(range(100))})
    assert path.read_text() == '{"old": true}\n' and os.listdir(tmp_path) == ["summary.json"]
    # a chunk's index line: the index keeps its size, the chunk without a line is removed
    from formjax.store import StudyStore

    store = StudyStore(str(tmp_path / "st"))
    cols = {"run": np.arange(8, dtype=np.int64), "x": np.zeros(8)}
    store.write_chunk(cols, "0" * 64)
    size = os.path.getsize(store.index_path)
    calls = []
    with monkeypatch.context() as mp:  # the chunk's own fsync passes, the index's fails
        mp.setattr(os, "fsync", _no_space(os.fsync, lambda fd: calls.append(fd) or len(calls) > 1))
        with pytest.raises(FileWriteError, match=r"cannot write .*index\.jsonl: no space left"):
            store.write_chunk({**cols, "run": np.arange(8, 16, dtype=np.int64)}, "0" * 64)
    assert os.path.getsize(store.index_path) == size
    assert sorted(os.listdir(store.chunks)) == ["chunk_0000000000000000000.parquet", INDEX]
    # a study whose summary.json hits a full disk: the chunks stay, resume works
    out = tmp_path / "s"
    _study(paper, out)
    with monkeypatch.context() as mp:
        real = os.replace
        mp.setattr(os, "replace", _no_space(real, lambda a, b: str(b).endswith("summary.json")))
        with pytest.raises(FileWriteError, match=r"cannot write .*summary\.json: no space left"):
            _study(paper, out, resume=True)
    assert not [f for f in os.listdir(out) if f.startswith(".tmp-")]
    res = _study(paper, out, resume=True)
    assert res.summary["integrity"]["computed_chunks"] == 0
    _same(reference.metrics, res.metrics)


def test_full_disk_when_taking_the_lock(tmp_path, monkeypatch):
    from formjax._io import FileWriteError

    monkeypatch.setattr(os, "fsync", _no_space(os.fsync, lambda fd: True))
    with pytest.raises(FileWriteError, match=r"^cannot write .*/lock: no space left on the device"):
        StudyLock(str(tmp_path)).acquire()
    assert os.listdir(tmp_path) == []  # neither the lock nor its temporary file
