"""Monte Carlo studies: chunk/device independence, resume after kill -9, sweeps, statistics."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax
from formjax.engine import BatchEngine, EngineOptions, flatten_state
from formjax.metrics import finalize
from formjax.montecarlo import load_study, run_study, summarize
from formjax.sweeps import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# an explicit, unchecked step: these tests are about the loop and the store, not accuracy
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
RUNS = 40


@pytest.fixture(scope="module")
def reference(paper):
    """40 runs in chunks of 16 (the last one partly padding)."""
    return run_study(paper.system, paper.params, runs=RUNS, seed=3, options=SHORT, chunk=16)


def _subprocess(code, *args, env_extra=None, **kw):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", **(env_extra or {}))
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], env=env, **kw)


PRELUDE = """
import sys, time, json
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import formjax
from formjax.engine import EngineOptions
from formjax.montecarlo import run_study
ex = formjax.paper_example()
# an explicit, unchecked step: these tests are about the loop and the store, not accuracy
SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
"""


def _same_runs(a, b, names=("ultimate_bound", "peak_error", "control_energy", "settling_time")):
    for name in ("run", "failed", "settled", *names):
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def test_chunked_equals_unchunked_and_direct_engine(paper, reference):
    one = run_study(paper.system, paper.params, runs=RUNS, seed=3, options=SHORT, chunk=48)
    _same_runs(reference.metrics, one.metrics)
    # and a hand-built block through the engine (runs 0..39 via fold_in(key, i))
    opts = SHORT.resolve(paper.system, paper.params)
    key = jax.random.PRNGKey(3)
    Y0 = jnp.stack(
        [
            flatten_state(paper.system, formjax.sample_run(key, i, paper.system))
            for i in range(RUNS)
        ],
        axis=1,
    )
    direct = finalize(jax.jit(BatchEngine(paper.system, opts).run)(paper.params, Y0), opts)
    np.testing.assert_array_equal(direct["ultimate_bound"], reference.metrics["ultimate_bound"])
    assert reference.metrics["run"].tolist() == list(range(RUNS))


def test_odd_run_counts_in_padded_blocks_reuse_one_program(paper, reference, monkeypatch):
    """A chunk is integrated as blocks of one compiled size, the last one padded: 37 and
    21 runs (other seeds, an equal system built again) reuse the reference's program of
    16-run blocks, compile nothing and give the reference's runs bit for bit."""
    import formjax.chunks as chunks
    import formjax.engine as fe

    monkeypatch.setattr(chunks, "_BLOCKS", {})  # the block size is chosen again ...
    monkeypatch.setattr(chunks, "CPU_BLOCK_ENTRIES", 16 * fe.state_size(paper.system))  # ... as 16
    odd = run_study(paper.system, paper.params, runs=37, seed=3, options=SHORT)
    t = odd.summary["timing"]
    assert (t["chunk"], t["block"], t["compile_s"]) == (48, 16, 0.0)  # 3 blocks, 11 padded
    _same_runs({k: v[:37] for k, v in reference.metrics.items()}, odd.metrics)
    again = formjax.paper_example()  # a new object with the same fingerprint
    assert again.system is not paper.system
    other = run_study(again.system, again.params, runs=21, seed=11, options=SHORT)
    assert other.summary["timing"]["compile_s"] == 0.0
    assert other.metrics["run"].tolist() == list(range(21))


def test_two_devices_equal_one_device(reference, tmp_path):
    code = (
        "import jax\njax.config.update('jax_num_cpu_devices', 2)\n"
        + PRELUDE
        + """
assert len(jax.local_devices()) == 2
r = run_study(ex.system, ex.params, runs=40, seed=3, options=SHORT, chunk=16, devices=2)
np.savez(sys.argv[1], **r.metrics)
"""
    )
    out = tmp_path / "two.npz"
    p = _subprocess(code, str(out))
    assert p.wait(timeout=300) == 0
    two = dict(np.load(out))
    _same_runs(reference.metrics, two)


def test_progress_moves_within_a_chunk(paper, reference, monkeypatch):
    """The bar moves while a chunk computes (the engine reports each envelope block of
    each compiled block: here one chunk of three 16-run blocks), and the runs are those
    of the study without a progress callback."""
    import formjax.chunks as chunks
    import formjax.engine as fe

    monkeypatch.setattr(chunks, "_BLOCKS", {})
    monkeypatch.setattr(chunks, "CPU_BLOCK_ENTRIES", 16 * fe.state_size(paper.system))
    calls = []
    res = run_study(
        paper.system,
        paper.params,
        runs=RUNS,
        seed=3,
        options=SHORT,
        chunk=48,
        progress=lambda done, total, s: calls.append((done, total)),
    )
    assert (res.summary["timing"]["chunk"], res.summary["timing"]["block"]) == (48, 16)
    done = [d for d, _ in calls]
    assert all(t == RUNS for _, t in calls)
    assert done == sorted(done) and done[-1] == RUNS
    inside = {d for d in done if 0 < d < RUNS}
    assert any(d < 14 for d in inside) and any(d > 27 for d in inside), done  # every block
    _same_runs(res.metrics, reference.metrics)


def test_resume_after_kill_equals_uninterrupted(paper, reference, tmp_path):
    out = tmp_path / "study"
    code = (
        PRELUDE
        + """
slow = lambda done, total, s: time.sleep(0.4) if done % 8 == 0 else None  # slow chunks
run_study(ex.system, ex.params, runs=40, seed=3, options=SHORT, chunk=8, out=sys.argv[1],
          progress=slow)
"""
    )
    p = _subprocess(code, str(out))
    chunks = out / "chunks"
    t0 = time.time()
    while time.time() - t0 < 240:
        if chunks.exists() and len([f for f in os.listdir(chunks) if f.endswith(".parquet")]) >= 2:
            break
        assert p.poll() is None, "the study finished or crashed before it could be killed"
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    done_before = sorted(f for f in os.listdir(chunks) if f.endswith(".parquet"))
    assert 2 <= len(done_before) < 5
    mtimes = {f: os.path.getmtime(chunks / f) for f in done_before}
    with pytest.raises(FileExistsError, match="already holds a study; pass resume=True"):
        run_study(paper.system, paper.params, runs=40, seed=3, options=SHORT, chunk=8, out=out)
    res = run_study(
        paper.system, paper.params, runs=40, seed=3, options=SHORT, chunk=8, out=out, resume=True
    )
    assert {f: os.path.getmtime(chunks / f) for f in done_before} == mtimes  # not recomputed
    _same_runs(reference.metrics, res.metrics)
    manifest, cols = load_study(out)
    assert manifest["runs"] == 40 and manifest["seed"] == 3 and "jax" in manifest["versions"]
    _same_runs(reference.metrics, cols)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["count"] == 40
    with pytest.raises(ValueError, match="different scenario, options or seed"):
        run_study(
            paper.system,
            paper.params,
            runs=40,
            seed=4,
            options=SHORT,
            chunk=8,
            out=out,
            resume=True,
        )


def test_failed_runs_are_counted_and_excluded(paper, key):
    opts = SHORT.resolve(paper.system, paper.params)
    eng = BatchEngine(paper.system, opts)
    Y0 = jnp.stack(
        [flatten_state(paper.system, formjax.sample_run(key, i, paper.system)) for i in range(6)],
        axis=1,
    )
    Y0 = Y0.at[5, 2].set(jnp.nan)  # run 2: a NaN injected in a follower's state
    cols = finalize(jax.jit(eng.run)(paper.params, Y0), opts)
    assert cols["failed"].tolist() == [False, False, True, False, False, False]
    s = summarize(cols)
    assert s["count"] == 6 and s["failures"] == 1
    good = cols["ultimate_bound"][~cols["failed"]]
    assert s["metrics"]["ultimate_bound"]["mean"] == pytest.approx(good.mean(), rel=1e-14)
    assert s["metrics"]["ultimate_bound"]["max"] == good.max()
    cb = float(np.median(good))
    s = summarize(cols, certified_bound=cb)
    assert s["fraction_above_certified"] == pytest.approx(np.mean(good > cb))
    assert s["certified_over_observed"] == pytest.approx(cb / good.max())


def test_diverging_scenario_all_failed(key):
    ex = formjax.paper_example(a_row2="one")  # unstable A; with c = 0 nothing stabilises it
    params = ex.params._replace(c=np.float64(0.0))
    res = run_study(
        ex.system,
        params,
        runs=8,
        options=EngineOptions(horizon=40.0, tail=10.0, dt=0.05, check_dt=False),
        chunk=8,
    )
    assert res.summary["failures"] == 8 and res.summary["metrics"]["ultimate_bound"] is None


def test_summary_and_traces(paper, reference):
    s = reference.summary
    ub = reference.metrics["ultimate_bound"]
    st = s["metrics"]["ultimate_bound"]
    assert (
        st["p50"] == pytest.approx(np.median(ub))
        and st["min"] <= st["p1"] <= st["p99"] <= st["max"]
    )
    assert s["count"] == RUNS and s["failures"] == 0 and s["timing"]["chunk"] == 16
    res = run_study(
        paper.system, paper.params, runs=16, seed=3, options=SHORT, chunk=16, n_traces=5
    )
    t, en = res.traces
    assert en.shape == (t.size, 5) and t[-1] == pytest.approx(2.0)
    tail = en[t >= 1.0 - 1e-9]
    np.testing.assert_allclose(
        tail.max(axis=0), reference.metrics["ultimate_bound"][:5], rtol=1e-13
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(runs=0), "`runs` must be a positive integer, got 0"),
        (dict(runs=-5), "`runs` must be a positive integer, got -5"),
        (dict(runs=2.5), "`runs` must be a positive integer"),
        (dict(runs=8, chunk=0), "`chunk` must be a positive integer"),
        (dict(runs=8, devices=64), "`devices` = 64 but 1 local device"),
        (dict(runs=8, seed="a"), "`seed` must be an integer"),
    ],
)
def test_bad_arguments(paper, kwargs, match):
    with pytest.raises(ValueError, match=match):
        run_study(paper.system, paper.params, options=SHORT, **kwargs)


def test_tail_longer_than_horizon_and_unknown_option(paper):
    with pytest.raises(ValueError, match=r"`tail` = 30\.0 s must be < `horizon` = 20\.0 s"):
        EngineOptions(horizon=20.0, tail=30.0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'horizn'"):
        EngineOptions(horizn=20.0)
    with pytest.raises(ValueError, match="`grid` names 'kappa', which is not a field of Params"):
        sweep(paper.system, paper.params, {"kappa": [1.0]}, runs=8, options=SHORT)


def test_sweep_gamma_by_c_and_plots(paper, reference, tmp_path):
    import matplotlib.pyplot as plt

    from formjax.plotting import (
        plot_bound_distribution,
        plot_bound_vs_amplitude,
        plot_error_band,
        plot_sweep,
    )

    res = sweep(
        paper.system, paper.params, {"gamma": [0.0, 0.03], "c": [6.0, 8.0]}, runs=16, options=SHORT
    )
    assert res.stats["p50"].shape == (2, 2) and np.all(res.stats["failures"] == 0)
    # the (gamma = 0.03, c = 6) point is the reference scenario's first 16 runs
    ub16 = reference.metrics["ultimate_bound"][:16]
    # reference used seed 3, the sweep seed 0: compare with a seed-0 study instead
    base = run_study(paper.system, paper.params, runs=16, seed=0, options=SHORT, chunk=16)
    assert res.stats["max"][1, 0] == base.metrics["ultimate_bound"].max()
    assert ub16.size == 16
    S = np.asarray(paper.system.S)
    one = sweep(
        paper.system,
        lambda k: paper.params._replace(S_true=k * S),
        {"k": [0.5, 1.0, 2.0]},
        runs=8,
        options=SHORT,
    )
    # a Params pytree with a grid axis: the same three scenarios, the same numbers
    stacked = jax.tree_util.tree_map(
        lambda *xs: np.stack(xs), *[paper.params._replace(S_true=k * S) for k in (0.5, 1.0, 2.0)]
    )
    batched = sweep(paper.system, stacked, runs=8, options=SHORT)
    assert batched.names == ("point",) and batched.shape == (3,)
    for name in ("p50", "max", "failures"):
        np.testing.assert_array_equal(batched.stats[name], one.stats[name])
    # the point k = 1 is the base scenario: its statistics are a plain study's
    base8 = run_study(paper.system, paper.params, runs=8, seed=0, options=SHORT, chunk=8)
    assert one.stats["max"][1] == base8.ultimate_bound.max()
    assert one.argmin("p50")["k"] in (0.5, 1.0, 2.0)
    figs = [
        plot_sweep(res),
        one.plot(),
        base.plot(),
        plot_bound_distribution(reference.metrics, certified_bound=0.5),
        plot_bound_vs_amplitude(reference.metrics),
        plot_error_band(np.linspace(0, 1, 5), np.ones((5, 3))),
    ]
    # a certificate far above the data: the axis keeps the data readable (arrow, no line)
    ub_max = reference.metrics["ultimate_bound"].max()
    far = plot_bound_distribution(reference.metrics, certified_bound=100 * ub_max)
    assert far.axes[0].get_xlim()[1] < 2 * ub_max
    assert any("certified" in t.get_text() for t in far.axes[0].texts)
    figs.append(far)
    for f in figs:
        f.savefig(tmp_path / "f.png")
        plt.close(f)


def test_cli_montecarlo(tmp_path, capsys):
    from formjax.cli import main

    out = tmp_path / "cli"
    rc = main(
        ["montecarlo", "--runs", "16", "--horizon", "2", "--tail", "1", "--chunk", "16",
         "--out", str(out), "--traces", "4", "--certified-bound", "1.0"]
    )  # fmt: skip
    assert rc == 0
    cap = capsys.readouterr()
    assert "16 runs, 0 failed" in cap.out and "ultimate_bound" in cap.out
    assert "runs/s" in cap.err and "ETA" in cap.err
    for name in ("manifest.json", "summary.json", "bound_distribution.png", "error_band.png"):
        assert (out / name).exists(), name
    with pytest.raises(SystemExit) as exc:
        main(["montecarlo", "--runs", "0", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2 and "--runs: must be an integer >= 1" in capsys.readouterr().err
