"""Studies of the adaptive protocol (Remark 4) through the one study loop of run_study.

A run of an adaptive study is the static study's run (same initial state, same per-run
graph) integrated with per-follower gains c_i(t); its columns must depend on its id only,
never on the chunk size, the devices, the cluster, or a resume. The studies here are small
(5 s horizon, at most 40 runs, each with a digraph of its own) and share one compiled
kernel of 16 runs.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import formjax
from formjax.adaptive import AdaptiveParams, adaptive_state
from formjax.adaptive_engine import flatten_adaptive, run_adaptive_batch
from formjax.engine import EngineOptions
from formjax.metrics import METRIC_COLUMNS
from formjax.montecarlo import load_study, run_study
from formjax.sampling import InitialConditions, RandomDigraph, graph_key, sample_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHORT = EngineOptions(horizon=5.0, tail=2.0)
# a graph per run, some without a spanning tree (failed runs), in every study of the file
INITIAL = InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2.0, on_failure="exclude"))
STUDY = {"seed": 3, "options": SHORT, "initial": INITIAL}
ADAPTIVE_COLUMNS = ("gain_final", "gain_max", "feedback_max", "dt", "refused", "inaccurate")


def _adaptive(paper, **kw):
    p = paper.params
    return formjax.adaptive_params(paper.system, p.K, p.observer_gain, **kw)


def _same_columns(a, b, rows=None):
    assert list(a) == list(b)
    for name in a:
        x = np.asarray(a[name]) if rows is None else np.asarray(a[name])[rows]
        np.testing.assert_array_equal(x, np.asarray(b[name]), err_msg=name)


@pytest.fixture(scope="module")
def params(paper):
    return _adaptive(paper)


@pytest.fixture(scope="module")
def straight(paper, params):
    """40 runs in memory, chunks of 16 (the last one 8 runs): the reference."""
    return run_study(paper.system, params, runs=40, chunk=16, **STUDY)


@pytest.fixture(scope="module")
def stored(paper, params, tmp_path_factory):
    """The first 24 runs of the same study, stored in chunks of 8, and its progress calls."""
    out = tmp_path_factory.mktemp("adaptive") / "study"
    calls = []
    res = run_study(
        paper.system, params, runs=24, chunk=8, out=out, **STUDY,
        progress=lambda done, total, s: calls.append((done, total)),
    )  # fmt: skip
    return res, out, calls


def test_columns_are_the_static_ones_plus_the_adaptive_ones(straight):
    m = straight.metrics
    static = ("run", "failed", "settled", *METRIC_COLUMNS, "disturbance_amplitude", "graph_ok")
    for name in (*static, "graph_edges", *ADAPTIVE_COLUMNS):
        assert name in m, name
    assert m["run"].tolist() == list(range(40))
    # a draw without a spanning tree is a failed run, as in a static study
    assert np.any(~m["graph_ok"]) and np.any(m["graph_ok"])
    assert np.all(m["failed"][~m["graph_ok"]]) and not np.any(m["settled"][~m["graph_ok"]])
    assert straight.summary["graphs_excluded"] == int((~m["graph_ok"]).sum())
    ok = m["graph_ok"]  # the gains moved away from c0 = 1 and stayed positive
    assert np.all(m["gain_max"][ok] > 1.0) and np.all(m["gain_final"][ok] > 0.0)
    assert np.all(m["dt"] <= straight.options.dt)


def test_runs_are_the_static_study_runs_integrated_by_the_adaptive_kernel(paper, params, straight):
    """Run i starts from sample_run(PRNGKey(seed), i) on the graph of graph_key(PRNGKey(seed),
    i), as in every study; its columns are run_adaptive_batch's at the study's step."""
    key = jax.random.PRNGKey(3)
    ys = [sample_run(key, i, paper.system, INITIAL) for i in range(16)]
    Y0 = np.stack([np.asarray(flatten_adaptive(adaptive_state(y, params.c0))) for y in ys])
    draws = [INITIAL.graphs.sample(graph_key(key, i)) for i in range(16)]
    A = np.stack([np.asarray(a) for a, _ in draws])
    ref = run_adaptive_batch(paper.system, params, Y0, A, options=SHORT, dt=straight.options.dt)
    got = {k: v[:16] for k, v in straight.metrics.items()}
    np.testing.assert_array_equal(got["graph_ok"], [bool(ok) for _, ok in draws])
    np.testing.assert_array_equal(got["graph_edges"], (A > 0).sum(axis=(1, 2)))
    for name, v in ref.metrics.items():
        if name not in ("failed", "settled"):  # those also say whether the graph is valid
            np.testing.assert_allclose(got[name], v, rtol=1e-12, err_msg=name)
    np.testing.assert_array_equal(got["failed"], ref.metrics["failed"] | ~got["graph_ok"])
    amp = [float(np.sqrt(np.max(np.sum(np.asarray(y.w) ** 2, axis=-1)))) for y in ys]
    np.testing.assert_allclose(got["disturbance_amplitude"], amp, rtol=1e-14)


def test_chunk_size_does_not_change_a_run(straight, stored):
    _same_columns(straight.metrics, stored[0].metrics, rows=slice(0, 24))


def test_summary_accuracy_and_validity(straight):
    s = straight.summary
    acc = s["accuracy"]
    assert acc["integrator"] == "dop853" and acc["rule"] == "accuracy" and acc["met"] is True
    assert acc["dt"] == s["dt"] == straight.options.dt
    assert acc["pilot_runs"] == SHORT.pilot_runs and acc["estimated_error"] <= SHORT.rtol
    assert s["validity"]["error_system"]["stable"] is None  # no static c to check
    assert s["metrics"]["gain_max"]["n"] == s["count"] - s["excluded"]


def test_summary_counts_the_runs_the_step_did_not_suit(paper):
    """The rho law of Li et al. from +-20 m is stiffer than the step in most runs: those
    are refused (their initial stability limit is below every step refinement reaches)
    and failed, and the summary counts them."""
    P = np.array([[0.5, -0.0333], [-0.0333, 0.6113]])  # B^T P = -K, Riccati inequality
    rho = _adaptive(paper, P=P, rho_weight=1.0)
    options = EngineOptions(horizon=5.0, tail=2.0, dt=0.025)
    res = run_study(paper.system, rho, runs=16, seed=3, options=options, initial=INITIAL)
    m, acc = res.metrics, res.summary["accuracy"]
    assert acc["rule"] == "explicit" and acc["met"] is None
    assert acc["refused"] == int(m["refused"].sum()) > 0
    assert acc["inaccurate"] == int(m["inaccurate"].sum())
    assert acc["refined"] == int((m["dt"] < 0.025).sum())
    assert np.all(m["failed"][m["refused"] | m["inaccurate"]])
    np.testing.assert_array_equal(m["refused"], m["stability_limit"] < m["dt"])


def test_manifest_records_the_protocol_and_resume_grows_to_the_straight_study(
    paper, params, straight, stored
):
    out = stored[1]
    manifest, _ = load_study(out)
    assert manifest["protocol"] == "adaptive"
    assert manifest["adaptive"]["method"] == "dop853"
    assert "sigma" in json.dumps(manifest["scenario"]["params"])
    grown = run_study(paper.system, params, runs=40, chunk=16, out=out, resume=True, **STUDY)
    assert grown.summary["integrity"]["kept_runs"] == 24
    _same_columns(straight.metrics, grown.metrics)


def test_resume_with_other_params_or_protocol_is_refused(paper, stored):
    out = stored[1]
    other = _adaptive(paper, sigma=0.1)
    with pytest.raises(ValueError, match=r"cannot resume.*fingerprint differs"):
        run_study(paper.system, other, runs=24, out=out, resume=True, **STUDY)
    # the static protocol at an explicit step: refused by the fingerprint, nothing compiled
    static = dict(STUDY, options=EngineOptions(horizon=5.0, tail=2.0, dt=0.025, check_dt=False))
    with pytest.raises(ValueError, match=r"cannot resume.*fingerprint differs"):
        run_study(paper.system, paper.params, runs=24, out=out, resume=True, **static)


def test_bad_combinations_are_refused_before_computing(paper, params):
    with pytest.raises(ValueError, match=r"`n_traces` must be 0 with adaptive params"):
        run_study(paper.system, params, runs=8, options=SHORT, n_traces=2)
    with pytest.raises(ValueError, match=r"`uncertainty` is not available with adaptive"):
        run_study(paper.system, params, runs=8, options=SHORT, uncertainty=formjax.Uncertainty())
    odd = EngineOptions(horizon=5.0, tail=2.0, dt=0.05 / 3)
    with pytest.raises(ValueError, match=r"`dt` must be obs_dt / k with k even"):
        run_study(paper.system, params, runs=8, options=odd)


def test_progress_reaches_the_end_in_order(stored):
    calls = stored[2]
    assert calls[-1] == (24, 24) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert {d for d, _ in calls} >= {8, 16, 24}


def test_cli_protocol_adaptive_studies_the_adaptive_gains(tmp_path, monkeypatch):
    """``--protocol adaptive`` hands run_study adaptive params with the example's K and L
    and no traces (bad values of the flag: tests/test_cli_corpus.py)."""
    import formjax.montecarlo as mc
    from formjax.cli import main

    class Stop(Exception):
        pass

    seen = {}

    def stop(system, params, **kw):
        seen.update(params=params, **kw)
        raise Stop

    monkeypatch.setattr(mc, "run_study", stop)
    with pytest.raises(Stop):
        main(["montecarlo", "--protocol", "adaptive", "--out", str(tmp_path / "y"), "--quiet"])
    p, published = seen["params"], formjax.paper_example().params
    assert isinstance(p, AdaptiveParams) and float(p.sigma) == 0.05 and float(p.c0) == 1.0
    np.testing.assert_array_equal(p.K, published.K)
    np.testing.assert_array_equal(p.observer_gain, published.observer_gain)
    assert seen["n_traces"] == 0
    assert seen["settings"]["protocol"] == {"value": "adaptive", "source": "flag"}


TWO_DEVICES = """
import sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
import distributed
import numpy as np
import formjax
from formjax.engine import EngineOptions
ex = formjax.paper_example()
p = formjax.adaptive_params(ex.system, ex.params.K, ex.params.observer_gain)
graphs = formjax.RandomDigraph(4, mean_in_degree=2.0, on_failure="exclude")
kw = dict(seed=3, options=EngineOptions(horizon=5.0, tail=2.0),
          initial=formjax.InitialConditions(graphs=graphs))
r = formjax.run_study(ex.system, p, runs=32, chunk=32, devices=2, **kw)
assert r.summary["timing"]["block"] == 16, r.summary["timing"]  # a block per device
np.savez(sys.argv[1] + "/two_devices.npz", **r.metrics)
# the chunks as tasks of a Dask cluster: pickled, shipped, computed by its worker
with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                              dashboard_address=None) as cluster, distributed.Client(cluster) as c:
    r = formjax.run_study(ex.system, p, runs=24, chunk=8, cluster=c, devices=1, **kw)
assert r.summary["timing"]["cluster"] is not None
np.savez(sys.argv[1] + "/cluster.npz", **r.metrics)
"""


def test_two_devices_and_a_cluster_give_the_runs_of_one_process(straight, tmp_path):
    """In a process of its own with two CPU devices: the study on both devices, and on a
    Dask cluster (each chunk a task, the study shipped pickled), gives the straight
    study's runs, bit for bit."""
    pytest.importorskip("distributed")
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    code = textwrap.dedent(TWO_DEVICES)
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    for name, n in (("two_devices", 32), ("cluster", 24)):
        got = dict(np.load(tmp_path / f"{name}.npz"))
        _same_columns({k: v[:n] for k, v in straight.metrics.items()}, got)
