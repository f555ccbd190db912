"""Runs/s of a random-topology study against the nominal study, in one process.

The paper's example (60 s horizon, 20 s tail, automatic step), two studies of the same
initial states:

1. nominal: every run on the paper's graph (the exponential kernel's matrix functions are
   computed once per study);
2. random topology: ``InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2))``, every
   run on its own digraph (the exponential kernel computes each run's matrix functions
   inside the batched program);
3. edge weights: ``Uncertainty(edge_weights=(0.5, 1.5))`` on the paper's graph, which
   ``run_study`` hands to the same per-run path (:class:`formjax.uncertainty.WeightedGraphs`);
4. random topology with those weights;
5. plant error: ``Uncertainty(A_scale=0.05, B_scale=0.05)`` (every follower's A and B
   perturbed per run), which ``run_study`` hands to the exponential kernel with per-run
   loops (:class:`formjax.uncertainty.PerturbedLoops`: per-run matrix functions and a
   per-run forcing).

``--fixed-step`` also times the edge-weight and the plant-error studies on the fixed-step
kernel of :mod:`formjax.uncertainty` (RK4 at the step its check picks: the path such
studies took before they moved to the batched engine).

For each, the options are resolved first (the step choice's pilot, compiled and run, not
timed) and the compiled chunk program (:func:`formjax.chunks.chunk_runner`) is run
once to compile it; then ``--reps`` further chunks of each study, with other run ids, are
timed interleaved (warm, compile excluded). Prints the integrator and step chosen for each
(with the step choice's estimated error), runs/s (median over the reps) and the ratio
random / nominal, with the load average (the machine may be shared: compare the ratio, not
the absolute numbers).

Run from a source checkout (float64; the script sets jax_enable_x64)::

    PYTHONPATH=$PWD python benchmarks/random_topology.py               # chunk 512, 3 reps
    PYTHONPATH=$PWD python benchmarks/random_topology.py --chunk 256 --reps 2
    PYTHONPATH=$PWD python benchmarks/random_topology.py --rk4         # also per-run RK4
    PYTHONPATH=$PWD python benchmarks/random_topology.py --fixed-step  # also the old kernel
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import formjax as fj  # noqa: E402
from formjax.engine import EngineOptions  # noqa: E402
from formjax.montecarlo import _start, chunk_runner  # noqa: E402
from formjax.sampling import InitialConditions, RandomDigraph  # noqa: E402
from formjax.uncertainty import resolve_options, run_chunk, time_invariant_initial  # noqa: E402


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def prepare(system, params, options, initial, chunk, seed=0):
    """Resolved options and the compiled chunk program (one chunk run, not timed)."""
    o = options.resolve(system, params, initial=initial, seed=seed)
    run = chunk_runner(system, o, initial, chunk)
    key = jax.random.PRNGKey(seed)
    jax.block_until_ready(run(params, key, _start(0)))  # compile
    return o, run


def prepare_fixed(system, params, options, unc, chunk, seed=0):
    """The fixed-step kernel's resolved options and a chunk function (compiled by one run)."""
    initial = InitialConditions()
    o = resolve_options(options, system, params, unc, initial=initial, seed=seed)

    def run(p, key, start):
        first = int(start[0]) << 32 | int(start[1])
        raw, extra, _ = run_chunk(system, p, o, initial, unc, chunk, seed, first)
        return raw, extra

    jax.block_until_ready(run(params, None, _start(0)))
    return o, run


def time_chunk(run, params, chunk, index, seed=0):
    """``(seconds, finite flags)`` of chunk ``index`` (warm)."""
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    raw, _ = run(params, key, _start(index * chunk))
    jax.block_until_ready(raw)
    return time.perf_counter() - t0, np.asarray(raw.finite)


def _describe(o) -> str:
    a = o.accuracy
    err = (
        "not estimated" if a is None or np.isnan(a.estimated_error) else f"{a.estimated_error:.2g}"
    )
    return f"{o.integrator}, dt = {o.dt:g} s ({a.rule if a else '?'}, estimated error {err})"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunk", type=int, default=512, help="runs per timed chunk (x 8)")
    ap.add_argument("--reps", type=int, default=3, help="timed chunks per study")
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--rk4", action="store_true", help="also time per-run graphs on RK4")
    ap.add_argument(
        "--fixed-step",
        action="store_true",
        help="also the edge weights and the plant error on the fixed-step kernel",
    )
    args = ap.parse_args(argv)
    ex = fj.paper_example()
    system, params = ex.system, ex.params
    options = EngineOptions(horizon=args.horizon)
    studies = [
        ("nominal", InitialConditions(), options),
        ("random topology", InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2)), options),
    ]
    weights = fj.Uncertainty(edge_weights=(0.5, 1.5))
    plant = fj.Uncertainty(A_scale=0.05, B_scale=0.05)
    random = studies[1][1]
    studies += [
        ("edge weights", time_invariant_initial(system, InitialConditions(), weights), options),
        ("topology + weights", time_invariant_initial(system, random, weights), options),
        ("plant error", time_invariant_initial(system, InitialConditions(), plant), options),
    ]
    if args.rk4:
        studies.append(
            (
                "random topology, rk4",
                studies[1][1],
                dataclasses.replace(options, integrator="rk4"),
            )
        )
    print(
        f"paper example, {args.horizon:g} s horizon, chunks of {args.chunk} runs x {args.reps}, "
        f"{jax.default_backend()} ({len(jax.devices())} device), load {_load()}"
    )
    # every study compiled first, then the timed chunks interleaved (study after study,
    # rep after rep), so that a change of the machine's load falls on all of them alike
    built = [(name, *prepare(system, params, o, init, args.chunk)) for name, init, o in studies]
    if args.fixed_step:
        for name, unc in (("edge weights", weights), ("plant error", plant)):
            built.append(
                (f"{name}, fixed-step", *prepare_fixed(system, params, options, unc, args.chunk))
            )
    secs = {name: [] for name, *_ in built}
    fin = {name: [] for name, *_ in built}
    for rep in range(args.reps):
        for name, _o, run in built:
            dt, ok = time_chunk(run, params, args.chunk, rep + 1)
            secs[name].append(dt)
            fin[name].append(ok)
    rates = {}
    for name, o, _run in built:
        rates[name] = args.chunk / float(np.median(secs[name]))
        f = float(np.mean(np.concatenate(fin[name])))
        print(f"  {name:22s} {rates[name]:9.1f} runs/s  {_describe(o)}; finite {f:.3f}")
    base = np.asarray(secs["nominal"])
    for name in rates:
        if name != "nominal":
            per_rep = base / np.asarray(secs[name])
            print(
                f"  ratio {name} / nominal: {rates[name] / rates['nominal']:.3f} (median; "
                f"per rep {', '.join(f'{r:.2f}' for r in per_rep)})"
            )
    print(f"load after: {_load()}")


if __name__ == "__main__":
    main()
