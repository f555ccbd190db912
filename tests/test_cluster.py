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


def test_killed_worker_study_completes_and_equals_one_process(paper, tmp_path):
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
        kw = dict(runs=48, seed=5, options=SHORT, chunk=8)
        res = run_study(
            paper.system,
            paper.params,
            out=tmp_path / "cluster",
            cluster=client,
            progress=kill_one_worker,
            **kw,
        )
    finally:
        client.close()
        cluster.close()
    assert killed and res.summary["timing"]["computed_runs"] == 48
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    one = run_study(paper.system, paper.params, out=tmp_path / "one", **kw)
    _same_columns(res.metrics, one.metrics)  # bitwise, every column
    m_cluster, cols = load_study(tmp_path / "cluster")
    m_one, _ = load_study(tmp_path / "one")
    assert m_cluster == m_one  # the manifest is the same document
    idx = [
        sorted(
            (d["file"], d["first"], d["n"], d["sha256"])
            for d in map(_io.loads_json_strict, f.read_text().splitlines())
        )
        for f in (tmp_path / "cluster/chunks/index.jsonl", tmp_path / "one/chunks/index.jsonl")
    ]
    assert idx[0] == idx[1]  # the same chunk files, byte for byte
    assert cols["run"].tolist() == list(range(48))


DEVICES = """
import sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
import numpy as np
import formjax
from formjax.engine import EngineOptions
from formjax.montecarlo import study_columns
ex = formjax.paper_example()
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
assert len(jax.local_devices()) == 2
for name, chunk, devices in [("two", 4112, 2), ("one", 2048, 1), ("small", 264, 1)]:
    cols = study_columns(ex.system, ex.params, runs=2056, seed=11, options=SHORT, chunk=chunk,
                         devices=devices)
    np.savez(f"{sys.argv[1]}/{name}.npz", **cols)
"""


def test_bitwise_across_chunk_sizes_and_devices_at_study_sizes(tmp_path):
    """2056 runs: one chunk of 2056 runs per device on two devices, chunks of 2048 (the
    second mostly padding) and of 264 on one device: the same bits in every column."""
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    p = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(DEVICES), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    two, one, small = (dict(np.load(tmp_path / f"{n}.npz")) for n in ("two", "one", "small"))
    assert two["run"].tolist() == list(range(2056))
    _same_columns(two, one)
    _same_columns(two, small)
