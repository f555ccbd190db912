"""Network size: compile time and cost per run from N = 4 to 1024 followers.

Families: random digraphs with a spanning tree rooted at the leader and mean in-degree
about 3 (``random_spanning_digraph`` with extra-edge probability 2 / N), and the complete
digraph up to N = 64. For each N: the engine's integrator (``"auto"``: ETDRK4 while the
stacked state has at most 512 entries, else the RK4 kernel with the Laplacian as a
contraction, dense up to 64 followers and an edge list above), the compile time of one
chunk, runs/s, and ns per run per follower per simulated second; for the bounded-degree
family a least-squares fit ``cost = a N^p`` of the per-run cost (p <= 1 means at most
linear). The step is fixed per integrator (ETDRK4 0.25 s; RK4 0.6 x its stability bound
from a power-iteration estimate of M's spectral radius), so the table measures the kernel,
not the step choice.

Run: ``PYTHONPATH=. python benchmarks/network_scaling.py [--quick] [--out DIR]``
(about 5 minutes on 2 quiet cores; --quick stops at N = 64).
"""

from __future__ import annotations

import argparse
import json
import math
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


def measure(N, family, horizon=10.0, tail=5.0, runs=None):
    import formjax
    from formjax.engine import (
        BatchEngine,
        EngineOptions,
        _spectral_step_bound,
        flatten_state,
        state_size,
    )

    system = _system(N, family)
    ex = formjax.paper_example()
    params = system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)
    base = EngineOptions(horizon=horizon, tail=tail)
    integ = base.integrator_for(system)
    if integ == "exp":
        dt = 0.25
    else:
        h = 0.6 * _spectral_step_bound(system, params)
        dt = base.obs_dt / max(1, math.ceil(base.obs_dt / h))
    opts = EngineOptions(horizon=horizon, tail=tail, dt=dt, integrator=integ)
    eng = BatchEngine(system, opts)
    runs = runs or int(max(64, min(4096, 65536 // N)))
    key = jax.random.PRNGKey(0)
    Y0 = jax.vmap(lambda i: flatten_state(system, formjax.sample_run(key, i, system)))(
        jax.numpy.arange(runs)
    ).T
    f = jax.jit(lambda p, Y: eng.run(p, Y).ultimate_bound)
    t = time.perf_counter()
    comp = f.lower(params, Y0).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(comp(params, Y0))
    t = time.perf_counter()
    ub = jax.block_until_ready(comp(params, Y0))
    wall = time.perf_counter() - t
    edges = int(np.count_nonzero(system.adjacency))
    return dict(
        N=N,
        family=family,
        D=state_size(system),
        edges=edges,
        integrator=integ,
        laplacian=eng.laplacian if integ == "rk4" else "dense (matrix functions)",
        dt=dt,
        runs=runs,
        compile_s=compile_s,
        wall_s=wall,
        runs_per_s=runs / wall,
        ns_per_run_follower_s=1e9 * wall / (runs * N * horizon),
        us_per_run=1e6 * wall / runs,
        finite=bool(np.all(np.isfinite(np.asarray(ub)))),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "local" / "network_scaling"))
    args = ap.parse_args(argv)
    sizes = [4, 16, 64] if args.quick else [4, 16, 64, 256, 1024]
    rows = []
    for fam, Ns in (("random, in-degree ~3", sizes), ("complete", [4, 16, 64])):
        for N in Ns:
            r = measure(N, "complete" if fam == "complete" else "random")
            rows.append(r)
            print(json.dumps(r), flush=True)
    rnd = [r for r in rows if r["family"] == "random"]
    fit = None
    if len(rnd) >= 3:
        # the kernel switches at D = 512 (ETDRK4 -> RK4): fit each integrator's range
        fit = {}
        for integ in ("exp", "rk4"):
            sub = [r for r in rnd if r["integrator"] == integ]
            if len(sub) >= 2:
                x = np.log([r["N"] for r in sub])
                y = np.log([r["us_per_run"] for r in sub])
                p, _ = np.polyfit(x, y, 1)
                fit[integ] = dict(exponent=float(p), points=[r["N"] for r in sub])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "network_scaling.json").write_text(json.dumps(dict(rows=rows, fit=fit), indent=1))
    lines = [
        "| family | N | D | edges | kernel | dt | compile s | runs/s | ns/run/follower/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['family']} | {r['N']} | {r['D']} | {r['edges']} | {r['integrator']} "
            f"({r['laplacian']}) | {r['dt']:.4g} | {r['compile_s']:.1f} | "
            f"{r['runs_per_s']:.0f} | {r['ns_per_run_follower_s']:.1f} |"
        )
    if fit:
        lines.append("")
        for k, v in fit.items():
            lines.append(f"fit cost per run ~ N^{v['exponent']:.2f} ({k}, N = {v['points']})")
    (out / "network_scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
