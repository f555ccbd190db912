"""Runs/s of a random-topology study against the nominal study, in one process.

The paper's example (60 s horizon, 20 s tail, automatic step), two studies of the same
initial states:

1. nominal: every run on the paper's graph (the exponential kernel's matrix functions are
   computed once per study);
2. random topology: ``InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2))``, every
   run on its own digraph (the exponential kernel computes each run's matrix functions
   inside the batched program).

For each, the options are resolved first (the step choice's pilot, compiled and run, not
timed), then the compiled chunk program (:func:`formjax.montecarlo.chunk_runner`) is run
once to compile it and timed on ``--reps`` further chunks with other run ids (warm, compile
excluded). Prints the integrator and step chosen for each (with the step choice's estimated
error), runs/s and the ratio random / nominal, with the load average (the machine may be
shared: compare the ratio, not the absolute numbers).

Run from a source checkout (float64; the script sets jax_enable_x64)::

    PYTHONPATH=$PWD python benchmarks/random_topology.py               # chunk 512, 3 reps
    PYTHONPATH=$PWD python benchmarks/random_topology.py --chunk 256 --reps 2
    PYTHONPATH=$PWD python benchmarks/random_topology.py --rk4         # also per-run RK4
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


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def measure(system, params, options, initial, chunk, reps, seed=0):
    """``(resolved options, runs/s, finite fraction)`` of warm chunks of ``chunk`` runs."""
    o = options.resolve(system, params, initial=initial, seed=seed)
    run = chunk_runner(system, o, initial, chunk)
    key = jax.random.PRNGKey(seed)
    jax.block_until_ready(run(params, key, _start(0)))  # compile
    t0 = time.perf_counter()
    ok = []
    for i in range(reps):
        raw, _ = run(params, key, _start((i + 1) * chunk))
        ok.append(np.asarray(raw.finite))
    jax.block_until_ready(raw)
    wall = time.perf_counter() - t0
    return o, reps * chunk / wall, float(np.mean(np.concatenate(ok)))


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
    args = ap.parse_args(argv)
    ex = fj.paper_example()
    system, params = ex.system, ex.params
    options = EngineOptions(horizon=args.horizon)
    studies = [
        ("nominal", InitialConditions(), options),
        ("random topology", InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2)), options),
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
    rates = {}
    for name, initial, opts in studies:
        o, rate, fin = measure(system, params, opts, initial, args.chunk, args.reps)
        rates[name] = rate
        print(f"  {name:22s} {rate:9.1f} runs/s  {_describe(o)}; finite {fin:.3f}")
    base = rates["nominal"]
    for name, rate in rates.items():
        if name != "nominal":
            print(f"  ratio {name} / nominal: {rate / base:.3f}")
    print(f"load after: {_load()}")


if __name__ == "__main__":
    main()
