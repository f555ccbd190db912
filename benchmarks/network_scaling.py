"""Network size: compile time and cost per run from N = 4 to 1024 followers.

Families: random digraphs with a spanning tree rooted at the leader and mean in-degree
about 3 (``random_spanning_digraph`` with extra-edge probability 2 / N), and the complete
digraph up to N = 64. For each N:

* ``auto``: the kernel ``integrator="auto"`` picks (ETDRK4 while the stacked state has at
  most ``EXP_MAX_STATE`` entries; RK4 on the dense linear form up to
  ``RK4_DENSE_MAX_STATE``; the RK4 network kernel, linear in the edges, above);
* ``network``: the RK4 network kernel at every N (random family), for the fit;
* the numba and C RK4 kernels of ``benchmarks/baselines`` (dense Laplacian loops) on a
  probe of 16 runs, while a probe finishes within ``--cap`` seconds.

Reported: the compile time of one chunk program, the exponential kernel's per-study setup
(its matrix functions, computed once per study and excluded from runs/s), runs/s, and ns
per run per follower per simulated second; for the bounded-degree family a least-squares
fit ``cost = a N^p`` of the per-run cost (p <= 1: at most linear). The step is fixed per
integrator (ETDRK4 0.25 s; RK4 0.6 x its stability bound from a power-iteration estimate
of M's spectral radius, the same for the C and numba kernels), so the table measures the
kernels, not the step choice. formjax runs on one XLA device; C and numba on all cores.

Run: ``PYTHONPATH=. python benchmarks/network_scaling.py [--quick] [--out DIR]``
(--quick stops at N = 64).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _system(N, family):
    from formjax import FormationSystem, Graph
    from formjax.examples import paper_formation, paper_model
    from formjax.graph import random_spanning_digraph

    if family == "complete":
        adj = np.ones((N + 1, N + 1))
        np.fill_diagonal(adj, 0.0)
        adj[0] = 0.0
        graph = Graph(adj)
    else:
        graph = random_spanning_digraph(N, extra_edge_prob=min(1.0, 2.0 / N), seed=N)
    return FormationSystem(paper_model(), graph, paper_formation(N))


def _problem(system, params, horizon, tail):
    """The baselines' :class:`~benchmarks.problem.Problem` for this system."""
    from benchmarks.problem import problem_from

    return problem_from(system, params, horizon, tail)


@contextlib.contextmanager
def _network_kernel():
    """Force the RK4 network kernel (no dense linear form) inside the block."""
    import formjax.engine as E

    saved = E.RK4_DENSE_MAX_STATE
    E.RK4_DENSE_MAX_STATE = 0
    try:
        yield
    finally:
        E.RK4_DENSE_MAX_STATE = saved


def _rk4_dt(system, params, obs_dt):
    from formjax.engine import _spectral_step_bound

    h = 0.6 * _spectral_step_bound(system, params)
    return obs_dt / max(1, math.ceil(obs_dt / h))


def measure(N, family, kernel="auto", horizon=10.0, tail=5.0, runs=None):
    import formjax
    from formjax.engine import BatchEngine, EngineOptions, flatten_state, state_size

    system = _system(N, family)
    ex = formjax.paper_example()
    params = system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)
    base = EngineOptions(horizon=horizon, tail=tail)
    integ = "rk4" if kernel == "network" else base.integrator_for(system)
    dt = 0.25 if integ == "exp" else _rk4_dt(system, params, base.obs_dt)
    opts = EngineOptions(horizon=horizon, tail=tail, dt=dt, integrator=integ)
    runs = runs or int(max(64, min(4096, 65536 // N)))
    key = jax.random.PRNGKey(0)
    Y0 = jax.vmap(lambda i: flatten_state(system, formjax.sample_run(key, i, system)))(
        jax.numpy.arange(runs)
    ).T
    ctx = _network_kernel() if kernel == "network" else contextlib.nullcontext()
    with ctx:
        eng = BatchEngine(system, opts)
        setup_s, tables = 0.0, None
        if integ == "exp":
            t = time.perf_counter()
            tables = jax.block_until_ready(jax.jit(eng.prepare)(params))
            setup_s = time.perf_counter() - t
        f = jax.jit(lambda p, Y, tb: eng.run(p, Y, tables=tb).ultimate_bound)
        t = time.perf_counter()
        comp = f.lower(params, Y0, tables).compile()
        compile_s = time.perf_counter() - t
    jax.block_until_ready(comp(params, Y0, tables))
    t = time.perf_counter()
    ub = jax.block_until_ready(comp(params, Y0, tables))
    wall = time.perf_counter() - t
    edges = int(np.count_nonzero(system.adjacency))
    if integ == "exp":
        lap = "dense (matrix functions)"
    elif state_size(system) <= _dense_max() and kernel != "network":
        lap = "dense linear form"
    else:
        lap = f"network, {eng.laplacian}"
    row = dict(
        N=N,
        family=family,
        kernel=kernel,
        D=state_size(system),
        edges=edges,
        integrator=integ,
        laplacian=lap,
        dt=dt,
        runs=runs,
        compile_s=compile_s,
        setup_s=setup_s,
        wall_s=wall,
        runs_per_s=runs / wall,
        ns_per_run_follower_s=1e9 * wall / (runs * N * horizon),
        us_per_run=1e6 * wall / runs,
        finite=bool(np.all(np.isfinite(np.asarray(ub)))),
    )
    rk4_dt = dt if integ == "rk4" else _rk4_dt(system, params, base.obs_dt)
    return row, (system, params, Y0, rk4_dt, np.asarray(ub))


def _dense_max():
    import formjax.engine as E

    return E.RK4_DENSE_MAX_STATE


def measure_baseline(name, system, params, Y0, dt, ub, horizon=10.0, tail=5.0, probe=16):
    """numba or C RK4 at step dt on ``probe`` runs (all cores); None when unavailable.
    ``max_rel_diff_vs_formjax`` compares with formjax's bounds (its own kernel and step)."""
    p = _problem(system, params, horizon, tail)
    y0s = np.ascontiguousarray(np.asarray(Y0).T[:probe])
    if name == "c":
        from benchmarks.baselines import c_kernel

        if c_kernel.available() is not None:
            return None
        k = c_kernel.CKernel(p)
        run = lambda: k.bounds(y0s, dt, threads=os.cpu_count())  # noqa: E731
    else:
        from benchmarks.baselines.numba_rk4 import NumbaBlocksRK4

        k = NumbaBlocksRK4(p)
        k.bounds(y0s[:8], dt, threads=os.cpu_count())  # compile
        run = lambda: k.bounds(y0s, dt, threads=os.cpu_count())  # noqa: E731
    t = time.perf_counter()
    out = np.asarray(run())
    wall = time.perf_counter() - t
    N = system.n_followers
    return dict(
        N=N,
        kernel=name,
        runs=len(y0s),
        wall_s=wall,
        runs_per_s=len(y0s) / wall,
        ns_per_run_follower_s=1e9 * wall / (len(y0s) * N * horizon),
        us_per_run=1e6 * wall / len(y0s),
        max_rel_diff_vs_formjax=float(
            np.max(np.abs(out - ub[: len(y0s)]) / np.abs(ub[: len(y0s)]))
        ),
    )


def _fit(rows):
    x = np.log([r["N"] for r in rows])
    y = np.log([r["us_per_run"] for r in rows])
    p, _ = np.polyfit(x, y, 1)
    return dict(exponent=float(p), points=[r["N"] for r in rows])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--cap", type=float, default=60.0, help="largest projected seconds of a baseline probe"
    )
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--sizes", default=None, help="comma-separated N (random family only)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "local" / "network_scaling"))
    args = ap.parse_args(argv)
    sizes = [4, 16, 64] if args.quick else [4, 16, 64, 256, 1024]
    complete = [4, 16, 64]
    if args.sizes:
        sizes, complete = [int(x) for x in args.sizes.split(",")], []
    rows, base_rows = [], []
    alive = {"numba": not args.no_baselines, "c": not args.no_baselines}
    last = {}
    for fam, Ns in (("random", sizes), ("complete", complete)):
        for N in Ns:
            r, ctx = measure(N, fam)
            rows.append(r)
            print(json.dumps(r), flush=True)
            if fam == "random" and not r["laplacian"].startswith("network"):
                r2, _ = measure(N, fam, kernel="network")
                rows.append(r2)
                print(json.dumps(r2), flush=True)
            for name in ("numba", "c"):
                prev = last.get(name)
                # the baselines loop over the dense Laplacian: cost ~ N^2 per run
                if prev is not None and prev[1] * (N / prev[0]) ** 2 > args.cap:
                    alive[name] = False
                if not alive[name]:
                    continue
                b = measure_baseline(name, *ctx[:4], ctx[4])
                if b is None:
                    alive[name] = False
                    continue
                b["family"] = fam
                base_rows.append(b)
                last[name] = (N, b["wall_s"])
                print(json.dumps(b), flush=True)
        alive = {"numba": not args.no_baselines, "c": not args.no_baselines}
        last = {}
    rnd = [r for r in rows if r["family"] == "random"]
    fit = {}
    net = [r for r in rnd if r["laplacian"].startswith("network")]
    if len(net) >= 3:
        fit["network RK4"] = _fit(net)
        big = [r for r in net if r["N"] >= 16]
        if len(big) >= 3:
            fit["network RK4, N >= 16"] = _fit(big)
    auto = [r for r in rnd if r["kernel"] == "auto"]
    if len(auto) >= 3:
        fit["auto"] = _fit(auto)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "network_scaling.json").write_text(
        json.dumps(dict(rows=rows, baselines=base_rows, fit=fit), indent=1)
    )
    lines = [
        "| family | N | D | edges | kernel | dt | compile s | setup s | runs/s "
        "| ns/run/follower/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['family']} | {r['N']} | {r['D']} | {r['edges']} | {r['kernel']}: "
            f"{r['integrator']} ({r['laplacian']}) | {r['dt']:.4g} | {r['compile_s']:.1f} | "
            f"{r['setup_s']:.1f} | {r['runs_per_s']:.1f} | {r['ns_per_run_follower_s']:.1f} |"
        )
    for b in base_rows:
        lines.append(
            f"| {b['family']} | {b['N']} | | | {b['kernel']} RK4 ({b['runs']} runs) | | | | "
            f"{b['runs_per_s']:.1f} | {b['ns_per_run_follower_s']:.1f} |"
        )
    lines.append("")
    for k, v in fit.items():
        lines.append(f"fit cost per run ~ N^{v['exponent']:.2f} ({k}, N = {v['points']})")
    (out / "network_scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
