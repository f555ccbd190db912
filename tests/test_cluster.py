"""Studies on a real local Dask cluster, and the bitwise invariance they rely on.

A run's result must depend on its id only: not on the process, the chunk size or the number
of devices that computed it. The cluster ships the study to its workers pickled, so the
worker's chunk program must be the client's one.
"""

import os
import signal
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from formjax import _io
from formjax.engine import BatchEngine, EngineOptions, fast_sin
from formjax.montecarlo import _Spec, load_study, run_study
from formjax.sampling import InitialConditions

distributed = pytest.importorskip("distributed")  # the test extra installs it

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# an explicit, unchecked step: these tests are about the loop and the store, not accuracy
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)


def _same_columns(a, b):
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def test_study_reaches_workers_with_the_same_kernel(paper):
    """The pickled study keeps `jnp.sin` itself, so a worker compiles the fast sine too.

    (Rebuilt by value, `jnp.sin` is another object and the engine compiled XLA's sine in
    the workers: 1 ulp apart in a few runs and 2.5x slower.)
    """
    import cloudpickle

    from formjax.cluster import dumps

    spec = _Spec(paper.system, paper.params, SHORT, InitialConditions(), 8, 5)
    back = cloudpickle.loads(dumps(spec))
    assert back.system.model.nonlinearity is jnp.sin
    assert BatchEngine(back.system, SHORT)._elementwise is fast_sin
    assert BatchEngine(paper.system, SHORT)._elementwise is fast_sin
    # objects that are not module attributes still travel by value
    f = lambda x: 2.0 * x  # noqa: E731
    assert cloudpickle.loads(dumps(f))(3.0) == 6.0


def test_worker_refuses_other_software():
    from formjax.cluster import _software, _worker_chunk

    client_side = dict(_software(), jax="0.0.1")
    with pytest.raises(RuntimeError, match=r"jax .* here, 0\.0\.1 on the client"):
        _worker_chunk(b"", "never-seen", True, client_side, 0, 8)


# one separate process with two CPU devices, started when the first test needs it and run
# while the cluster works: the study stored by one process (chunks of 264 runs, one
# device, in compiled blocks of 256 runs), and the same runs in one chunk on two devices, in
# compiled blocks of 2048 runs (the CPU's block size raised to the most), 1024 rows per
# device (from 512 rows on, XLA:CPU's reduce rounded rows differently)
ONE_PROCESS = """
import sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
import numpy as np
import formjax
import formjax.chunks as chunks
from formjax.engine import EngineOptions
from formjax.montecarlo import run_study
ex = formjax.paper_example()
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
assert len(jax.local_devices()) == 2
kw = dict(runs=int(sys.argv[2]), seed=5, options=SHORT)
run_study(ex.system, ex.params, out=sys.argv[1] + "/one", chunk=264, devices=1, **kw)
chunks.CPU_BLOCK_ENTRIES = 1 << 20
r = run_study(ex.system, ex.params, chunk=2 * kw["runs"], devices=2, **kw)
assert (r.summary["timing"]["chunk"], r.summary["timing"]["block"]) == (2 * kw["runs"], 2048)
np.savez(sys.argv[1] + "/two_devices.npz", **r.metrics)
"""
RUNS, CHUNK = 2056, 264


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """Starts the one-process references; calling the fixture's value waits for them."""
    out = tmp_path_factory.mktemp("one_process")
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    p = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(ONE_PROCESS), str(out), str(RUNS)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def wait():
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
        return out

    yield wait
    if p.poll() is None:
        p.kill()
        p.wait()


def test_killed_worker_study_completes_and_equals_one_process(paper, tmp_path, one_process):
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    client = distributed.Client(cluster)
    killed = []

    def kill_one_worker(done, total, seconds):
        if not killed:  # after the first chunk is back, one worker dies mid-study
            pids = client.run(os.getpid)
            victim = sorted(pids.values())[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    try:
        res = run_study(
            paper.system,
            paper.params,
            runs=RUNS,
            seed=5,
            options=SHORT,
            chunk=CHUNK,
            out=tmp_path / "cluster",
            cluster=client,
            progress=kill_one_worker,
        )
    finally:
        client.close()
        cluster.close()
    assert killed and res.summary["timing"]["computed_runs"] == RUNS
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    ref = one_process()
    m_cluster, cols = load_study(tmp_path / "cluster")
    m_one, one = load_study(ref / "one")
    _same_columns(cols, one)  # bitwise, every column
    assert m_cluster == m_one  # the manifest is the same document
    idx = [
        sorted(
            (d["file"], d["first"], d["n"], d["sha256"])
            for d in map(_io.loads_json_strict, f.read_text().splitlines())
        )
        for f in (tmp_path / "cluster/chunks/index.jsonl", ref / "one/chunks/index.jsonl")
    ]
    assert len(idx[0]) == -(-RUNS // CHUNK) and idx[0] == idx[1]  # the same files, bytes
    assert cols["run"].tolist() == list(range(RUNS))


def test_bitwise_across_chunk_sizes_and_devices_at_study_sizes(one_process):
    """2056 runs in one chunk of two 2048-run blocks (1024 runs per device) on two devices
    equal the chunks of 264 runs in 256-run blocks on one device (the last ones partly
    padding), bit for bit in every column."""
    ref = one_process()
    _, one = load_study(ref / "one")
    two = dict(np.load(ref / "two_devices.npz"))
    assert two["run"].tolist() == list(range(RUNS))
    _same_columns(two, one)


# --- the address is checked before any computation ------------------------------------


def _listener(greeting: bytes | None):
    """A local TCP server on a free port that sends ``greeting`` to each connection (None:
    accepts and stays silent); returns ``(address, close)``."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    stop = threading.Event()

    def serve():
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            if greeting is not None:
                conn.sendall(greeting)
            stop.wait(1.0)
            conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()

    def close():
        stop.set()
        th.join()
        srv.close()

    return f"tcp://127.0.0.1:{srv.getsockname()[1]}", close


@pytest.mark.parametrize(
    ("address", "match"),
    [
        ("local:abc", r"'local:abc': expected 'local:N' with N >= 1"),
        ("local:0", r"expected 'local:N' with N >= 1"),
        ("foo://host:1", r"unknown protocol 'foo'"),
        ("tcp://host", r"'tcp://host': no host:port"),
        ("tcp://host:99999", r"no host:port \(port 1 \.\. 65535\)"),
        ("tcp://127.0.0.1:1", r"no scheduler answers at 127\.0\.0\.1:1 within 0\.5 s"),
        ("", r"`cluster` must be a dask Client"),
    ],
)
def test_cluster_address_refused_up_front(address, match):
    from formjax.cluster import check_cluster

    with pytest.raises(ValueError, match=match):
        check_cluster(address, timeout=0.5)


def test_cluster_address_that_does_not_greet_like_dask_is_refused():
    from formjax.cluster import check_cluster

    silent, close = _listener(None)
    try:
        with pytest.raises(ValueError, match=r"did not greet like a Dask scheduler within 0\.3 s"):
            check_cluster(silent, timeout=0.3)
    finally:
        close()
    greets, close = _listener((58).to_bytes(8, "little"))  # a framed message's length
    try:
        check_cluster(greets, timeout=2.0)
    finally:
        close()


def test_cli_cluster_refused_before_the_pilot(tmp_path, capsys, monkeypatch):
    """`--cluster` is checked in the command's check(), before anything is computed."""
    import formjax.engine
    from formjax.cli import main

    def no_pilot(*a, **k):
        raise AssertionError("the step pilot ran")

    monkeypatch.setattr(formjax.engine, "choose_step", no_pilot)
    for address, match in (("local:abc", "expected 'local:N'"), ("tcp://127.0.0.1:1", "no sched")):
        with pytest.raises(SystemExit) as exc:
            main(["montecarlo", "--runs", "16", "--cluster", address, "--out", str(tmp_path / "m")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "argument --cluster" in err and match in err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m").exists()
