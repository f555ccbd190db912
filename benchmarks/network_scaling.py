"""Network size: compile time and cost per run from N = 4 to 1024 followers.

Families: random digraphs with a spanning tree rooted at the leader and mean in-degree
about 3 (``random_spanning_digraph`` with extra-edge probability 2 / N), and the complete
digraph up to N = 64; with ``--indeg3``, random digraphs in which every follower hears
exactly 3 nodes (bounded in-degree, so a bounded RK4 stability step). For each N:

* ``auto``: the kernel ``integrator="auto"`` picks (ETDRK4 while the stacked state has at
  most ``EXP_MAX_STATE`` entries; RK4 on the dense linear form up to
  ``RK4_DENSE_MAX_STATE``; the RK4 network kernel, linear in the edges, above);
* ``network``: the RK4 network kernel at every N (random family), for the fit;
* ``exp`` (``--exp-too``): the exponential kernel on the complete digraphs where auto
  picks RK4 (a stiff problem: the RK4 step is ~1/lambda_max(L1), ETDRK4's is not);
* the numba and C RK4 kernels of ``benchmarks/baselines`` (dense Laplacian loops) on a
  probe of 16 runs, while a probe finishes within ``--cap`` seconds.

Reported: the compile time of one chunk program, the exponential kernel's per-study setup
(its matrix functions, computed once per study and excluded from runs/s), runs/s, ns per
run per follower per simulated second and ns per step per follower; the largest modulus
of an eigenvalue of L1 and the largest in-degree (the RK4 stability step is inversely
proportional to the first); for the bounded-degree family least-squares fits
``cost = a N^p`` of the cost per run and of the cost per step (p <= 1: at most linear).
The step is fixed per integrator (ETDRK4 0.25 s; RK4 0.6 x its stability bound from a
power-iteration estimate of M's spectral radius, the same for the C and numba kernels), so
the table measures the kernels, not the step choice. formjax runs on one XLA device; C and
numba on all cores.

Time caps: an entry's runs are cut (powers of two, at least 16) so that it integrates at
most ``--work`` follower-steps, and so that its projected time (from the cost per
follower-step of the last entry of the same kind) stays under ``--entry-cap``; an entry
whose 16-run projection is over the cap is not run and is listed as such. A call that
takes more than 2 s is timed once (no warm-up call), shorter ones twice (the best is kept).

Run: ``PYTHONPATH=. python benchmarks/network_scaling.py [--quick] [--out DIR]``
(--quick stops at N = 64).
``--interleaved FAMILY``: only the network kernel's cost per step at ``--sizes``, one
short program per N called in turn (best of 5), which is less sensitive to other load.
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
    elif family == "indeg3":
        graph = Graph(_in_degree_3(N, seed=N))
    else:
        graph = random_spanning_digraph(N, extra_edge_prob=min(1.0, 2.0 / N), seed=N)
    return FormationSystem(paper_model(), graph, paper_formation(N))


def _in_degree_3(N, seed):
    """Adjacency of a random digraph in which every follower hears exactly min(3, N) nodes:
    its parent in a random spanning tree rooted at the leader, and distinct random others
    (a bounded-degree family: |lambda(L1)| <= 6 by Gershgorin's theorem)."""
    rng = np.random.default_rng(seed)
    adj = np.zeros((N + 1, N + 1))
    order = rng.permutation(np.arange(1, N + 1))
    for k, i in enumerate(order):
        adj[i, rng.choice(np.concatenate([[0], order[:k]]))] = 1.0  # the tree edge
    for i in range(1, N + 1):
        others = np.setdiff1d(np.arange(N + 1), [i, *np.nonzero(adj[i])[0]])
        adj[i, rng.choice(others, size=min(2, len(others)), replace=False)] = 1.0
    return adj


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


def _kind(integ, D, kernel):
    """Which kernel runs: "exp", "dense" (RK4 on the dense linear form) or "network"."""
    if integ == "exp":
        return "exp"
    return "dense" if D <= _dense_max() and kernel != "network" else "network"


def _projected_s(hint, runs, N, steps, size):
    """Seconds of one call from ``hint = (ns per follower-step, size)`` of an earlier entry
    of the same kind; ``size``: D for the dense kernels (their cost per follower-step grows
    like D), edges / N for the network kernel (like the in-degree)."""
    ns, size0 = hint
    return 1e-9 * ns * max(1.0, size / size0) * runs * N * steps


def _timed(comp, *args):
    """Seconds of one call (two calls, the best kept, when the first takes under 2 s) and
    the output of the last call."""
    t = time.perf_counter()
    out = jax.block_until_ready(comp(*args))
    wall = time.perf_counter() - t
    if wall < 2.0:
        t = time.perf_counter()
        out = jax.block_until_ready(comp(*args))
        wall = min(wall, time.perf_counter() - t)
    return wall, out


def measure(
    N, family, kernel="auto", horizon=10.0, tail=5.0, runs=None, work=6e7, cap=120.0, hints=None
):
    """One formjax entry. ``hints``: kind -> (ns per follower-step, size) of the last entry
    of that kind, for the time cap (:func:`_projected_s`; updated with this entry's)."""
    import formjax
    from formjax.engine import BatchEngine, EngineOptions, flatten_state, state_size

    system = _system(N, family)
    ex = formjax.paper_example()
    params = system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)
    base = EngineOptions(horizon=horizon, tail=tail)
    integ = {"network": "rk4", "exp": "exp"}.get(kernel) or base.integrator_for(system)
    dt = 0.25 if integ == "exp" else _rk4_dt(system, params, base.obs_dt)
    steps = round(horizon / dt)
    D = state_size(system)
    adj = np.asarray(system.adjacency)
    edges = int(np.count_nonzero(adj))
    kind = _kind(integ, D, kernel)
    size = edges / N if kind == "network" else D
    runs = runs or int(max(64, min(4096, 65536 // N)))
    while runs > 16 and runs * N * steps > work:
        runs //= 2
    hints = {} if hints is None else hints
    proj = None
    if kind in hints:
        proj = _projected_s(hints[kind], runs, N, steps, size)
        while runs > 16 and proj > cap:
            runs //= 2
            proj = _projected_s(hints[kind], runs, N, steps, size)
    lam = float(np.max(np.abs(np.linalg.eigvals(np.asarray(system.L1, np.float64)))))
    row = dict(
        N=N,
        family=family,
        kernel=kernel,
        D=D,
        edges=edges,
        max_in_degree=int(np.max(np.count_nonzero(adj[1:], axis=1))),
        lambda_max_L1=lam,
        integrator=integ,
        laplacian=kind,
        dt=dt,
        steps=steps,
        runs=runs,
        projected_s=proj,
    )
    rk4_dt = dt if integ == "rk4" else _rk4_dt(system, params, base.obs_dt)
    if proj is not None and proj > cap:
        row["skipped"] = f"projected {proj:.0f} s for {runs} runs > --entry-cap {cap:g} s"
        return row, None
    key = jax.random.PRNGKey(0)
    Y0 = jax.vmap(lambda i: flatten_state(system, formjax.sample_run(key, i, system)))(
        jax.numpy.arange(runs)
    ).T
    opts = EngineOptions(horizon=horizon, tail=tail, dt=dt, integrator=integ)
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
    wall, ub = _timed(comp, params, Y0, tables)
    if kind == "network":
        kind_txt = f"network, {eng.laplacian}"
    else:
        kind_txt = {"exp": "dense (matrix functions)", "dense": "dense linear form"}[kind]
    row.update(
        laplacian=kind_txt,
        compile_s=compile_s,
        setup_s=setup_s,
        wall_s=wall,
        runs_per_s=runs / wall,
        ns_per_run_follower_s=1e9 * wall / (runs * N * horizon),
        ns_per_step_follower=1e9 * wall / (runs * N * steps),
        us_per_run=1e6 * wall / runs,
        us_per_step_run=1e6 * wall / (runs * steps),
        finite=bool(np.all(np.isfinite(np.asarray(ub)))),
    )
    hints[kind] = (row["ns_per_step_follower"], size)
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
    steps = round(horizon / dt)
    return dict(
        N=N,
        kernel=name,
        runs=len(y0s),
        dt=dt,
        steps=steps,
        wall_s=wall,
        runs_per_s=len(y0s) / wall,
        ns_per_run_follower_s=1e9 * wall / (len(y0s) * N * horizon),
        ns_per_step_follower=1e9 * wall / (len(y0s) * N * steps),
        us_per_run=1e6 * wall / len(y0s),
        max_rel_diff_vs_formjax=float(
            np.max(np.abs(out - ub[: len(y0s)]) / np.abs(ub[: len(y0s)]))
        ),
    )


def _fit(rows, key="us_per_run"):
    x = np.log([r["N"] for r in rows])
    y = np.log([r[key] for r in rows])
    p, _ = np.polyfit(x, y, 1)
    return dict(exponent=float(p), points=[r["N"] for r in rows], of=key)


def _fits(rows):
    """Fits ``a N^p`` of the cost per run, per step, of the steps and of lambda_max(L1)."""
    groups = {}
    for fam in ("random", "indeg3"):
        rnd = [r for r in rows if r["family"] == fam and "skipped" not in r]
        net = [r for r in rnd if r["laplacian"].startswith("network")]
        groups[f"{fam}, network RK4"] = net
        groups[f"{fam}, network RK4, N >= 16"] = [r for r in net if r["N"] >= 16]
        groups[f"{fam}, auto"] = [r for r in rnd if r["kernel"] == "auto"]
    fit = {}
    for name, g in groups.items():
        if len(g) < 3:
            continue
        keys = [("us_per_run", "per run"), ("us_per_step_run", "per step")]
        if "network" in name:  # one integrator: its step follows lambda_max(L1)
            keys += [("steps", "steps"), ("lambda_max_L1", "lambda_max(L1)")]
        for key, label in keys:
            fit[f"{name}: {label}"] = _fit(g, key)
    return fit


def _base_projection(prev, N, steps):
    """Projected seconds of a baseline probe from its last probe ``(N, steps, wall)``: the
    C and numba kernels loop over the dense Laplacian, ~N^2 per step."""
    N0, steps0, wall0 = prev
    return wall0 * (N / N0) ** 2 * (steps / steps0)


def _table(rows, base_rows, fit):
    lines = [
        "| family | N | D | edges | max in-deg | lambda_max(L1) | kernel | dt | runs | compile s "
        "| setup s | runs/s | ns/run/follower/s | ns/step/follower |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        head = (
            f"| {r['family']} | {r['N']} | {r['D']} | {r['edges']} | {r['max_in_degree']} | "
            f"{r['lambda_max_L1']:.1f} | {r['kernel']}: {r['integrator']} ({r['laplacian']}) | "
            f"{r['dt']:.4g} | {r['runs']} |"
        )
        if "skipped" in r:
            lines.append(head + f" not run: {r['skipped']} | | | | |")
            continue
        lines.append(
            head + f" {r['compile_s']:.1f} | {r['setup_s']:.1f} | {r['runs_per_s']:.3g} | "
            f"{r['ns_per_run_follower_s']:,.0f} | {r['ns_per_step_follower']:.0f} |"
        )
    for b in base_rows:
        head = f"| {b['family']} | {b['N']} | | | | | {b['kernel']} RK4 (all cores) |"
        if "skipped" in b:
            lines.append(head + f" {b['dt']:.4g} | | not run: {b['skipped']} | | | | |")
            continue
        lines.append(
            head + f" {b['dt']:.4g} | {b['runs']} | | | {b['runs_per_s']:.3g} | "
            f"{b['ns_per_run_follower_s']:,.0f} | {b['ns_per_step_follower']:.0f} |"
        )
    lines.append("")
    for k, v in fit.items():
        lines.append(f"fit {k} ~ N^{v['exponent']:.2f} (N = {v['points']})")
    return lines


def interleaved_steps(family, sizes, reps=5, horizon=1.0, work=4e6):
    """Load-robust cost per step of the network kernel: one short program per N, all
    compiled first, then called in turn ``reps`` times; the best call per N is kept.
    Returns rows ``(N, steps per simulated second, runs, best ns per step per follower)``."""
    import formjax
    from formjax.engine import BatchEngine, EngineOptions, flatten_state

    ex = formjax.paper_example()
    key = jax.random.PRNGKey(0)
    progs = []
    for N in sizes:
        system = _system(N, family)
        params = system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)
        dt = _rk4_dt(system, params, 0.05)
        steps = round(horizon / dt)
        runs = max(16, 2 ** int(math.log2(max(1.0, work / (N * steps)))))
        Y0 = jax.vmap(lambda i, s=system: flatten_state(s, formjax.sample_run(key, i, s)))(
            jax.numpy.arange(runs)
        ).T
        with _network_kernel():
            eng = BatchEngine(
                system,
                EngineOptions(horizon=horizon, tail=horizon / 2, dt=dt, integrator="rk4"),
            )
            f = jax.jit(lambda p, Y, e=eng: e.run(p, Y).ultimate_bound)
            comp = f.lower(params, Y0).compile()
        jax.block_until_ready(comp(params, Y0))
        progs.append((N, steps, runs, comp, params, Y0))
    best = {N: math.inf for N in sizes}
    for _ in range(reps):
        for N, steps, runs, comp, params, Y0 in progs:
            t = time.perf_counter()
            jax.block_until_ready(comp(params, Y0))
            best[N] = min(best[N], 1e9 * (time.perf_counter() - t) / (runs * N * steps))
    return [(N, steps / horizon, runs, best[N]) for N, steps, runs, *_ in progs]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--cap", type=float, default=60.0, help="largest projected seconds of a baseline probe"
    )
    ap.add_argument(
        "--entry-cap", type=float, default=120.0, help="largest projected seconds of a call"
    )
    ap.add_argument(
        "--work", type=float, default=6e7, help="largest follower-steps of a formjax entry"
    )
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument(
        "--exp-too",
        action="store_true",
        help="also the exponential kernel on complete digraphs where auto picks RK4 (its "
        "per-study setup is O(D^3): minutes at D = 386)",
    )
    ap.add_argument("--sizes", default=None, help="comma-separated N (random family)")
    ap.add_argument("--complete", default=None, help="comma-separated N (complete digraph)")
    ap.add_argument(
        "--indeg3", default="", help="comma-separated N (every follower hears exactly 3 nodes)"
    )
    ap.add_argument(
        "--interleaved",
        default=None,
        metavar="FAMILY",
        help="only the load-robust per-step figures of the network kernel for FAMILY "
        "(random, indeg3) at --sizes, interleaved in one process, and their fits",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "local" / "network_scaling"))
    args = ap.parse_args(argv)
    if args.interleaved:
        Ns = [int(x) for x in (args.sizes or "4,16,64,256,1024").split(",") if x]
        res = interleaved_steps(args.interleaved, Ns)
        for N, sps, runs, ns in res:
            per_run = ns * N * sps * 10.0 / 1e3
            print(
                f"{args.interleaved} N = {N}: {sps:.0f} steps/s, {runs} runs, best "
                f"{ns:.0f} ns/step/follower, {per_run:,.0f} us per 10 s run"
            )
        x = np.log([r[0] for r in res])
        for label, y in (
            ("per step", [r[3] * r[0] for r in res]),
            ("per run", [r[3] * r[0] * r[1] for r in res]),
        ):
            print(f"fit {label} ~ N^{np.polyfit(x, np.log(y), 1)[0]:.2f} (N = {Ns})")
        return 0
    sizes = [4, 16, 64] if args.quick else [4, 16, 64, 256, 1024]
    complete = [4, 16, 64]
    if args.sizes is not None or args.complete is not None:
        sizes = [int(x) for x in (args.sizes or "").split(",") if x]
        complete = [int(x) for x in (args.complete or "").split(",") if x]
    rows, base_rows = [], []
    hints = {}
    indeg3 = [int(x) for x in args.indeg3.split(",") if x]
    for fam, Ns in (("random", sizes), ("complete", complete), ("indeg3", indeg3)):
        last = {}
        for N in Ns:
            kw = dict(work=args.work, cap=args.entry_cap, hints=hints)
            r, ctx = measure(N, fam, **kw)
            rows.append(r)
            print(json.dumps(r), flush=True)
            extra = []
            if fam != "complete" and not r["laplacian"].startswith("network"):
                extra.append("network")
            if args.exp_too and fam == "complete" and r["integrator"] != "exp":
                extra.append("exp")
            for kernel in extra:
                r2, _ = measure(N, fam, kernel=kernel, **kw)
                rows.append(r2)
                print(json.dumps(r2), flush=True)
            for name in () if args.no_baselines else ("numba", "c"):
                if ctx is None:
                    break
                dt = ctx[3]
                steps = round(10.0 / dt)
                prev = last.get(name)
                proj = None if prev is None else _base_projection(prev, N, steps)
                if proj is not None and proj > args.cap:
                    b = dict(N=N, kernel=name, dt=dt, steps=steps, projected_s=proj)
                    b["skipped"] = f"projected {proj:.0f} s > --cap {args.cap:g} s"
                else:
                    b = measure_baseline(name, *ctx[:4], ctx[4])
                    if b is None:
                        continue
                    last[name] = (N, steps, b["wall_s"])
                b["family"] = fam
                base_rows.append(b)
                print(json.dumps(b), flush=True)
    fit = _fits(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "network_scaling.json").write_text(
        json.dumps(dict(rows=rows, baselines=base_rows, fit=fit, load=os.getloadavg()), indent=1)
    )
    lines = _table(rows, base_rows, fit)
    (out / "network_scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
