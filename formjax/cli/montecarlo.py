"""``formjax montecarlo``: a Monte Carlo study of the paper's example."""

from __future__ import annotations

import argparse
import os
import sys
import time

from ._scenario import add_scenario_argument, engine_options, system_from_args

HELP = "Monte Carlo study of the ultimate bound of the paper's example (batched, chunked)"
DESCRIPTION = (
    "Integrates N closed loops of the paper's example (random follower states in [-20, 20]^2 "
    "and random disturbances per follower) with the batched RK4 engine, writes per-run "
    "metrics as Parquet chunks (atomically, resumable) with a JSON manifest, summary.json "
    "and plots, and prints a summary table. Runs are independent of --chunk and --devices."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=10_000, help="number of runs")
    p.add_argument("--horizon", type=float, default=60.0, help="final time T (s)")
    p.add_argument("--tail", type=float, default=20.0, help="tail window length tau (s)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--out", default="montecarlo_out", help="output directory")
    p.add_argument("--chunk", type=int, default=2048, help="runs per compiled chunk")
    p.add_argument("--devices", type=int, default=1, help="XLA devices (CPU: host split)")
    p.add_argument("--resume", action="store_true", help="continue a study in --out")
    p.add_argument("--dt", type=float, default=None, help="RK4 step (default: automatic)")
    p.add_argument("--gamma", type=float, default=0.03, help="Lipschitz constant of phi")
    p.add_argument("--a-row2", choices=("zero", "one"), default="zero", help="A's second row")
    p.add_argument(
        "--certified-bound",
        type=float,
        default=None,
        help="a certified ultimate bound of ||e|| to compare the runs with (see --certify)",
    )
    p.add_argument(
        "--certify",
        action="store_true",
        help="compute the certified bound of the published gains at --gamma with the "
        "S-procedure certificate (formjax.gains_certificate, a few seconds) and compare",
    )
    p.add_argument("--traces", type=int, default=200, help="runs whose ||e(t)|| is plotted")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_scenario_argument(p)


class ProgressBar:
    """A one-line progress bar on stderr with runs/s and the estimated time left."""

    def __init__(self, stream=None, width: int = 30):
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int, seconds: float) -> None:
        frac = done / total if total else 1.0
        rate = done / seconds if seconds > 0 else float("nan")
        eta = (total - done) / rate if rate and rate == rate and rate > 0 else float("nan")
        fill = round(self.width * frac)
        bar = "#" * fill + "-" * (self.width - fill)
        self.stream.write(f"\r[{bar}] {done}/{total} runs  {rate:,.0f} runs/s  ETA {eta:,.1f} s   ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def _table(summary: dict) -> str:
    cols = ("mean", "std", "min", "p1", "p5", "p25", "p50", "p75", "p95", "p99", "max")
    names = [k for k, v in summary["metrics"].items() if v is not None]
    w = max(len(n) for n in names) if names else 10
    lines = [f"{'metric':<{w}} " + " ".join(f"{c:>10}" for c in cols)]
    for n in names:
        st = summary["metrics"][n]
        lines.append(f"{n:<{w}} " + " ".join(f"{st[c]:>10.4g}" for c in cols))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import jax

    if args.devices > 1:
        try:
            jax.config.update("jax_num_cpu_devices", args.devices)
        except Exception as err:
            print(
                f"error: cannot split the host into {args.devices} devices: {err}", file=sys.stderr
            )
            return 2

    from ..montecarlo import run_study

    try:
        ex = system_from_args(args)
        options = engine_options(args, ex.options, horizon=args.horizon, tail=args.tail, dt=args.dt)
        if args.certify and args.certified_bound is None:
            from ..certificates import gains_certificate

            p = ex.params
            cert = gains_certificate(ex.system, p.c, p.K, p.observer_gain, gamma=args.gamma)
            if not cert.ok:
                print(
                    "note: the published gains are not certified at this gamma; "
                    "no certified bound to compare",
                    file=sys.stderr,
                )
            else:
                args.certified_bound = float(cert.e_bound)
                print(
                    f"certified (S-procedure, published gains, gamma = {args.gamma}): "
                    f"limsup ||e|| <= {cert.e_bound:.4g}, decay rate {cert.decay_rate:.4g} 1/s"
                )
        res = run_study(
            ex.system,
            ex.params,
            runs=args.runs,
            seed=args.seed,
            initial=ex.initial,
            options=options,
            chunk=args.chunk,
            devices=args.devices,
            out=args.out,
            resume=args.resume,
            certified_bound=args.certified_bound,
            n_traces=0 if args.no_plots else args.traces,
            progress=None if args.quiet else ProgressBar(),
        )
    except (ValueError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    s = res.summary
    tm = s["timing"]
    print(
        f"{s['count']} runs, {s['failures']} failed (excluded), {s['unsettled']} unsettled; "
        f"dt = {s['dt']:.4g} s, {tm['devices']} device(s), chunk {tm['chunk']}; "
        f"compile {tm['compile_s']:.2f} s, wall {tm['wall_s']:.2f} s, "
        f"{tm['runs_per_s']:,.0f} runs/s"
    )
    print(_table(s))
    if args.certified_bound is not None:
        print(
            f"certified bound {s['certified_bound']:.4g}: fraction of runs above it "
            f"{s['fraction_above_certified']:.3g}, certified / max observed "
            f"{s['certified_over_observed']:.3g}"
        )
    if not args.no_plots:
        _plots(res, args)
    print(f"wrote {os.path.join(args.out, 'chunks')}/*.parquet, manifest.json, summary.json")
    return 0


def _plots(res, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plotting.montecarlo import (
        plot_bound_distribution,
        plot_bound_vs_amplitude,
        plot_error_band,
    )

    figs = {
        "bound_distribution.png": plot_bound_distribution(
            res.metrics, certified_bound=args.certified_bound
        ),
        "bound_vs_amplitude.png": plot_bound_vs_amplitude(res.metrics),
    }
    if res.traces is not None:
        figs["error_band.png"] = plot_error_band(*res.traces)
    for name, fig in figs.items():
        fig.savefig(os.path.join(args.out, name), dpi=110)
        plt.close(fig)
