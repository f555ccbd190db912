"""The cost of a repeated ``run_study`` call with another run count or seed (float64).

    python benchmarks/warm_calls.py [--counts 64 1000 2048 10000] [--devices 1]
                                    [--horizon 60] [--rate-runs 2048]

In one process, on the paper's example: a first (cold) 64-run call compiles and pilots;
then one call per run count, each with a new seed, is timed. Each call's time outside the
runs themselves is its wall time minus ``runs / rate``, where ``rate`` is the steady-state
runs/s of the engine measured last, on a repeat of ``--rate-runs`` runs whose program is
already compiled: the loop over its chunks alone, as ``run_study`` times it. The padding of
a chunk therefore counts as time outside the runs. The table also shows the compile seconds
that ``run_study`` reports and its chunk size.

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
    print("| runs | seed | wall (s) | runs/rate (s) | outside runs (s) | compile_s | chunk |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for runs, seed, wall, t in rows:
        inside = runs / rate
        print(
            f"| {runs:,} | {seed} | {wall:.2f} | {inside:.2f} | {wall - inside:.2f} | "
            f"{t['compile_s']:.2f} | {t.get('chunk', '?')} |"
        )
    load = os.getloadavg()
    print(f"\nload average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
