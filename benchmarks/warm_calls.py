"""The cost of a repeated ``run_study`` call with another run count or seed (float64).

    python benchmarks/warm_calls.py [--counts 64 1000 2048 10000] [--devices 1]
                                    [--horizon 60] [--rate-runs 2048]

In one process, on the paper's example: a first (cold) 64-run call compiles and pilots;
then one call per run count, each with a new seed, is timed. For each call the table gives
its wall time, the time of its loop over chunks as ``run_study`` times it (integration,
padding included, compilation excluded), the time outside that loop (``wall - loop``: step
choice, compilation, fingerprints, summary), the runs computed as padding and their time at
the steady-state rate, and "outside the runs": ``wall - runs / rate``, everything but the
runs asked for. The steady-state rate is measured last, the best of two repeats of
``--rate-runs`` runs whose program is compiled (their loop only); on a loaded machine the
rate moves between calls, so "outside the runs" can come out negative.

Prints a table with the load average; on a shared machine the figures are noisy.
"""

from __future__ import annotations

import argparse
import os
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--counts", type=int, nargs="+", default=[64, 1000, 2048, 10_000])
    p.add_argument("--devices", type=int, default=1)
    p.add_argument("--horizon", type=float, default=60.0)
    p.add_argument("--rate-runs", type=int, default=2048)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_num_cpu_devices", args.devices)
    jax.config.update("jax_enable_x64", True)

    import formjax
    from formjax.montecarlo import run_study

    ex = formjax.paper_example()
    opts = formjax.EngineOptions(horizon=args.horizon)
    load0 = os.getloadavg()
    print(
        f"jax {jax.__version__}, {jax.default_backend()}, {args.devices} device(s), "
        f"{os.cpu_count()} CPUs, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )

    def call(runs, seed):
        t0 = time.perf_counter()
        r = run_study(
            ex.system, ex.params, runs=runs, seed=seed, options=opts, devices=args.devices
        )
        return time.perf_counter() - t0, r.summary["timing"]

    cold, tc = call(64, 0)
    print(f"cold 64-run call: {cold:.2f} s (compile {tc['compile_s']:.2f} s)")
    rows = [(runs, seed, *call(runs, seed)) for seed, runs in enumerate(args.counts, start=1)]
    # steady state: a repeat of an already-run size, so nothing is compiled or piloted
    # that is not cached; its own wall time includes what a warm call cannot avoid
    call(args.rate_runs, 99)
    reps = [call(args.rate_runs, 100 + k)[1] for k in range(2)]
    rate = max(t["computed_runs"] / t["wall_s"] for t in reps)
    print(
        f"steady state: {rate:,.0f} runs/s (best of 2 repeats of {args.rate_runs} runs, "
        "their integration loop only)"
    )
    print()
    print(
        "| runs | seed | wall (s) | loop (s) | outside loop (s) | compile_s | padded runs "
        "(s at rate) | outside the runs (s) | chunk | block |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for runs, seed, wall, t in rows:
        block = t.get("block") or t["chunk"]  # main's studies: the chunk is the program
        n_chunks = -(-runs // t["chunk"])
        last = runs - (n_chunks - 1) * t["chunk"]
        padded = (n_chunks - 1) * (-(-t["chunk"] // block) * block - t["chunk"])
        padded += -(-last // block) * block - last
        print(
            f"| {runs:,} | {seed} | {wall:.2f} | {t['wall_s']:.2f} | {wall - t['wall_s']:.2f} | "
            f"{t['compile_s']:.2f} | {padded} ({padded / rate:.2f}) | {wall - runs / rate:.2f} | "
            f"{t['chunk']} | {t.get('block', '-')} |"
        )
    load = os.getloadavg()
    print(f"\nload average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
