"""Scaling of runs/s with the number of runs, the number of followers and the horizon.

formjax (its default RK4 settings; the runs sweep on 2 host devices in a child process, the
others on 1 device in-process), the C kernel (2 threads) and numba (blocks, 2 threads), on
the same runs. Followers: ``formjax.random_spanning_digraph(N, seed=0)`` with the paper's
agents, gains and ring formation; each N uses the RK4 step that formjax's engine picks for it
(the stiffest mode grows with the graph), the same for every entry. The accuracy of those
larger cases is not re-checked against DOP853 (the step rule is the one validated on the
example). Plots runs/s against each variable.
"""

from __future__ import annotations

import json
import time

import numpy as np

__all__ = ["scaling_report"]


def _time(fn, y):
    t = time.perf_counter()
    fn(y)
    return time.perf_counter() - t


def _runs_child(sizes, single=True):
    """formjax on 2 devices for several batch sizes in one child (one compile)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import json,sys,time;from benchmarks.problem import make_problem;"
        "from benchmarks.formjax_entry import FormjaxEntry;p=make_problem();"
        f"sizes={list(sizes)};y=p.initial_states(max(sizes));out={{}}\n"
        "for n in sizes:\n"
        " e=FormjaxEntry(p,devices=2,chunk=min(2048,-(-n//16)*8));e.compile();"
        "e.bounds(y[:e.chunk])\n"
        " t=time.perf_counter();e.bounds(y[:n]);out[n]=time.perf_counter()-t\n"
        "print(json.dumps(out))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        timeout=3600,
    )
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-2000:])
    return {int(k): v for k, v in json.loads(res.stdout.strip().splitlines()[-1]).items()}


def _single_run_ms(p):
    """One jitted run of the example (60 s): ETDRK4 at dt = 0.25 s with its per-study tables
    computed once (:meth:`BatchEngine.prepare`) and passed in, best of 5. The output between
    step ends is the Hermite interpolant, as in ``ratio.py`` and the C ETDRK4 kernel (at this
    step it is the more accurate of the two outputs, and the cheaper one)."""
    import jax
    import jax.numpy as jnp

    from benchmarks.formjax_entry import exp_options
    from formjax.engine import BatchEngine

    opts = exp_options(p)
    eng = BatchEngine(p.system, opts)
    tables = jax.jit(eng.prepare)(p.params)
    f = jax.jit(lambda prm, y, tb: eng.run_single(prm, y, tables=tb).ultimate_bound)
    y0 = jnp.asarray(p.initial_states(1)[0])
    f(p.params, y0, tables).block_until_ready()
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        f(p.params, y0, tables).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def scaling_report(p, out_dir, quick=False, long=False):
    from benchmarks.baselines import c_kernel
    from benchmarks.baselines.numba_rk4 import NumbaBlocksRK4
    from benchmarks.formjax_entry import FormjaxEntry
    from benchmarks.problem import make_problem
    from formjax.engine import EngineOptions

    rep = {}
    has_c = c_kernel.available() is None
    dt = (
        EngineOptions(
            horizon=p.horizon, tail=p.tail, obs_dt=p.obs_dt, integrator="rk4", step="stability"
        )
        .resolve(p.system, p.params)
        .dt
    )
    # --- single run latency ----------------------------------------------------------
    rep["single_run_ms"] = _single_run_ms(p)
    print(f"scaling: single run {rep['single_run_ms']:.2f} ms", flush=True)
    # --- runs --------------------------------------------------------------------------
    sizes = [100, 1000, 10_000] if quick else [100, 1000, 10_000, 100_000]
    if long:
        sizes.append(1_000_000)
    rr = {"runs": sizes, "formjax_2dev": {}, "c_2thr": {}, "numba_2thr": {}}
    fj = _runs_child(sizes)
    rr["formjax_2dev"] = {n: n / fj[n] for n in sizes}
    if 1_000_000 in fj:
        rep["million_runs_s"] = fj[1_000_000]
    y = p.initial_states(max(sizes))
    if has_c:
        ck = c_kernel.CKernel(p, block=8)
        for n in sizes:
            rr["c_2thr"][n] = n / _time(lambda a: ck.bounds(a, dt, threads=2), y[:n])
    nb = NumbaBlocksRK4(p)
    nb.bounds(y[:8], dt, threads=2)
    for n in [s for s in sizes if s <= 10_000]:
        rr["numba_2thr"][n] = n / _time(lambda a: nb.bounds(a, dt, threads=2), y[:n])
    rep["runs"] = rr
    print("scaling runs:", json.dumps(rr), flush=True)
    # --- followers -----------------------------------------------------------------------
    Ns = [4, 8, 16, 32] if quick else [4, 8, 16, 32, 64, 128]
    if long:
        Ns = [4, 8, 16, 32, 64, 128, 256]
    fj_Ns = [4, 8] if not long else [4, 8, 16]
    rf = {"N": Ns, "dt": {}, "formjax_1dev": {}, "c_2thr": {}, "numba_2thr": {}, "runs": {}}
    for N in Ns:
        q = make_problem(N)
        dtN = (
            EngineOptions(
                horizon=q.horizon,
                tail=q.tail,
                obs_dt=q.obs_dt,
                integrator="rk4",
                step="stability",
            )
            .resolve(q.system, q.params)
            .dt
        )
        # fewer runs for bigger graphs (cost per run ~ N^2 / dt with these dense-ish digraphs)
        R = max(8, int(8192 * 4 / N**1.5 / (0.025 / dtN)) // 8 * 8)
        if quick:
            R = max(8, R // 8 // 8 * 8)
        yq = q.initial_states(R)
        rf["dt"][N], rf["runs"][N] = dtN, R
        if has_c:
            ck = c_kernel.CKernel(q, block=8)
            ck.bounds(yq[:8], dtN, threads=2)
            rf["c_2thr"][N] = R / _time(lambda a, ck=ck, h=dtN: ck.bounds(a, h, threads=2), yq)
        nq = NumbaBlocksRK4(q)
        rf["numba_2thr"][N] = R / _time(lambda a, nq=nq, h=dtN: nq.bounds(a, h, threads=2), yq)
        if N in fj_Ns:
            e = FormjaxEntry(q, chunk=min(2048, R))
            e.compile()
            e.bounds(yq[: e.chunk])
            rf["formjax_1dev"][N] = R / _time(e.bounds, yq)
        print(
            f"scaling N={N}: dt {dtN:.4g}, "
            + json.dumps({k: v.get(N) for k, v in rf.items() if isinstance(v, dict)}),
            flush=True,
        )
    rep["followers"] = rf
    # --- horizon -------------------------------------------------------------------------
    Ts = [15.0, 30.0, 60.0, 120.0]
    rh = {"T": Ts, "formjax_1dev": {}, "c_2thr": {}}
    R = 1024 if quick else 4096
    for T in Ts:
        q = p.with_(horizon=T, tail=T / 3)
        yq = q.initial_states(R)
        if has_c:
            ck = c_kernel.CKernel(q, block=8)
            rh["c_2thr"][T] = R / _time(lambda a, ck=ck: ck.bounds(a, dt, threads=2), yq)
        e = FormjaxEntry(q, chunk=min(2048, R))
        e.compile()
        e.bounds(yq[: e.chunk])
        rh["formjax_1dev"][T] = R / _time(e.bounds, yq)
    rep["horizon"] = rh
    print("scaling horizon:", json.dumps(rh), flush=True)
    _plots(rep, out_dir)
    return rep


def _plots(rep, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    specs = (
        ("runs", "runs", "number of runs", "scaling_runs.png"),
        ("followers", "N", "followers N (random digraph)", "scaling_followers.png"),
        ("horizon", "T", "horizon T (s)", "scaling_horizon.png"),
    )
    labels = {
        "formjax_2dev": "formjax (2 devices)",
        "formjax_1dev": "formjax (1 device)",
        "c_2thr": "C kernel (2 threads)",
        "numba_2thr": "numba blocks (2 threads)",
    }
    for key, _xkey, xlabel, fname in specs:
        d = rep.get(key)
        if not d:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for series, lab in labels.items():
            if d.get(series):
                xs = sorted(d[series])
                ax.plot(xs, [d[series][x] for x in xs], "o-", label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("runs / s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        ax.set_title(f"runs/s vs {xlabel}")
        fig.tight_layout()
        fig.savefig(out_dir / fname, dpi=120)
        plt.close(fig)
