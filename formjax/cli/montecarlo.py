"""``formjax montecarlo``: a Monte Carlo study of the paper's example."""

from __future__ import annotations

import argparse
import os
import sys

from . import _args
from ._files import save_figure
from ._progress import StudyProgress, announce_compile
from ._scenario import add_scenario_argument, engine_options, system_from_args

HELP = "Monte Carlo study of the ultimate bound of the paper's example (batched, chunked)"
DESCRIPTION = (
    "Integrates N closed loops of the paper's example (random follower states in [-20, 20]^2 "
    "and random disturbances per follower) with the batched RK4 engine, writes per-run "
    "metrics as Parquet chunks (atomically, resumable) with a JSON manifest, summary.json "
    "and plots, and prints a summary table. Runs are independent of --chunk and --devices."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``formjax montecarlo``."""
    p.add_argument("--runs", type=_args.positive_int, default=10_000, help="number of runs (>= 1)")
    _args.add_window(p, horizon=60.0, tail=20.0, grid=True)
    p.add_argument("--seed", type=_args.nonneg_int, default=0, help="PRNG seed (integer >= 0)")
    p.add_argument(
        "--out",
        type=_args.writable_dir,
        default="montecarlo_out",
        help="output directory (created if missing; checked writable before anything runs)",
    )
    p.add_argument(
        "--chunk",
        type=_args.positive_int,
        default=2048,
        help="runs per compiled chunk (>= 1; rounded up to a multiple of 8 x devices)",
    )
    p.add_argument(
        "--devices",
        type=_args.positive_int,
        default=1,
        help="XLA devices to shard each chunk over (>= 1; on the CPU the host is split)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the study in --out (same options); without it an existing study "
        "in --out is an error",
    )
    p.add_argument(
        "--dt",
        type=_args.positive_float,
        default=None,
        help="RK4 step (s, > 0, dividing 0.05 s); when omitted the largest stable step "
        "dividing 0.05 s is chosen",
    )
    p.add_argument(
        "--gamma",
        type=_args.nonneg_float,
        default=0.03,
        help="Lipschitz constant (>= 0) of phi",
    )
    _args.add_a_row2(p)
    p.add_argument(
        "--certified-bound",
        type=_args.positive_float,
        default=None,
        help="a certified ultimate bound (> 0) of ||e|| to compare the runs with; when "
        "omitted none (see --certify)",
    )
    p.add_argument(
        "--certify",
        action="store_true",
        help="compute the certified bound of the published gains at --gamma with the "
        "S-procedure certificate (formjax.gains_certificate, a few seconds) and compare",
    )
    p.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run each chunk as a task on a Dask cluster: a scheduler address "
        "(tcp://host:8786) or local:N for N local worker processes (when omitted, this process; "
        "needs pip install 'formjax[cluster]'); --devices is then per worker 1",
    )
    p.add_argument(
        "--allow-large",
        action="store_true",
        help="run even when the memory / disk estimate says the study does not fit",
    )
    p.add_argument(
        "--traces",
        type=_args.nonneg_int,
        default=200,
        help="runs (>= 0) whose ||e(t)|| is drawn in error_band.png",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no compile notice, no progress bar")
    add_scenario_argument(p)


def check(args: argparse.Namespace) -> None:
    """Checks that involve several options (each names the one to change)."""
    _args.check_window(args, grid=True)
    _args.require(
        not (args.certify and args.certified_bound is not None),
        "--certify",
        "give --certify or --certified-bound, not both",
    )
    manifest = os.path.join(args.out, "manifest.json")
    _args.require(
        args.resume or not os.path.exists(manifest),
        "--out",
        f"{args.out!r} already holds a study; pass --resume to continue it or choose "
        "another directory",
    )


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
    from ..store import StudyLockedError

    try:
        ex = system_from_args(args)
        unc = getattr(ex.scenario, "uncertainty", None)  # [uncertainty] of a scenario file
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
        announce_compile(f"the batched engine for {args.devices} device(s)", enabled=not args.quiet)
        progress = None if args.quiet else StudyProgress()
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
            n_traces=0 if args.no_plots or unc is not None else args.traces,
            progress=progress,
            cluster=args.cluster,
            allow_large=args.allow_large,
            uncertainty=unc,
        )
    except (ValueError, FileExistsError, StudyLockedError) as err:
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
            f"certified bound {s['certified_bound']:.4g}: _args.fraction of runs above it "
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
        save_figure(fig, os.path.join(args.out, name), dpi=110)
