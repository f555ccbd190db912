"""``formjax montecarlo``: a Monte Carlo study of the paper's example."""

from __future__ import annotations

import argparse
import os
import sys
import textwrap

from . import _args
from ._files import save_figure
from ._progress import StudyProgress, announce_compile
from ._scenario import engine_options, header, settings, system_from_args

HELP = "Monte Carlo study of the ultimate bound of the paper's example (batched, chunked)"
DESCRIPTION = (
    "Integrates N closed loops of the paper's example (random follower states in [-20, 20]^2 "
    "and random disturbances per follower) with the batched engine (formjax.engine: the "
    "exponential integrator for small networks such as this one, RK4 for large ones; the "
    "step chosen by accuracy unless --dt), writes per-run metrics as Parquet chunks "
    "(atomically, resumable) with a JSON manifest, summary.json and plots, and prints a "
    "summary table. Runs are independent of --chunk and --devices. --protocol adaptive "
    "integrates the same runs with the adaptive gains of Remark 4 (formjax.adaptive) instead."
)


def check(args: argparse.Namespace) -> None:
    """Checks that involve several options (each names the one to change)."""
    _args.check_window(args, grid=True)
    _args.require(
        not (args.certify and args.certified_bound is not None),
        "--certify",
        "give --certify or --certified-bound, not both",
    )
    _args.require(
        not (args.certify and args.protocol == "adaptive"),
        "--certify",
        "certifies the static gain c; with --protocol adaptive give --certified-bound to compare",
    )
    if args.cluster is not None:  # syntax and reachability (2 s), before the step pilot
        from ..cluster import check_cluster

        try:
            check_cluster(args.cluster)
        except (ValueError, ImportError) as err:
            raise _args.ArgError("--cluster", str(err)) from None
    manifest = os.path.join(args.out, "manifest.json")
    _args.require(
        args.resume or not os.path.exists(manifest),
        "--out",
        f"{args.out!r} already holds a study; pass --resume to continue it or choose "
        "another directory",
    )


# the options named, with their origin, in the header line
HEADER = ("runs", "seed", "gamma", "horizon", "tail", "dt", "protocol")


def resolve(args: argparse.Namespace):
    """``(setup, engine options)`` of the study: the scenario (or the paper's example) with
    the typed options applied; ``args`` then holds every value that runs (see
    :func:`formjax.cli._scenario.settings` for their origin)."""
    ex = system_from_args(args)
    options = engine_options(args, ex.options, horizon=args.horizon, tail=args.tail, dt=args.dt)
    if args.protocol == "adaptive":  # the same K, L, plant and formation, gains c_i(t)
        from ..adaptive import adaptive_params

        p = ex.params
        ap = adaptive_params(
            ex.system, p.K, p.observer_gain, gamma=p.gamma, S_true=p.S_true, formation=p.formation
        )
        ex = ex._replace(params=ap)
    return ex, options


def _table(summary: dict) -> str:
    """The quantile table; a metric that is one value (its spread over the runs within the
    numerical error) gets its value with the error instead of eleven equal numbers."""
    cols = ("mean", "std", "min", "p1", "p5", "p25", "p50", "p75", "p95", "p99", "max")
    names = [k for k, v in summary["metrics"].items() if v is not None]
    w = max(len(n) for n in names) if names else 10
    lines = [f"{'metric':<{w}} " + " ".join(f"{c:>10}" for c in cols)]
    for n in names:
        st = summary["metrics"][n]
        if st.get("one_value"):
            lines.append(
                f"{n:<{w}} {st['p50']:>10.4g} +- {st['error']:.2g}: one value in all "
                f"{st['n']} runs (relative spread {st['relative_spread']:.2g}, see the note)"
            )
            continue
        lines.append(f"{n:<{w}} " + " ".join(f"{st[c]:>10.4g}" for c in cols))
    note = (summary.get("spread") or {}).get("note")
    if note:
        lines += textwrap.wrap("note: " + note, width=100, subsequent_indent="  ")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import jax

    if args.devices > 1:
        try:
            jax.config.update("jax_num_cpu_devices", args.devices)
        except Exception as err:
            print(
                f"formjax montecarlo: error: argument --devices: cannot split the host into "
                f"{args.devices} devices: {err}",
                file=sys.stderr,
            )
            return 2

    from .._io import FileWriteError
    from ..montecarlo import run_study
    from ..store import StudyLockedError

    try:
        ex, options = resolve(args)
        unc = getattr(ex.scenario, "uncertainty", None)  # [uncertainty] of a scenario file
        if unc is not None and args.protocol == "adaptive":
            raise _args.ArgError(
                "--protocol", "'adaptive' does not take a scenario's [uncertainty] table"
            )
        print(header("montecarlo", args, ex, HEADER), flush=True)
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
        adaptive = args.protocol == "adaptive"
        engine = "the adaptive kernel" if adaptive else "the batched engine"
        announce_compile(f"{engine} for {args.devices} device(s)", enabled=not args.quiet)
        progress = None if args.quiet else StudyProgress()
        res = run_study(
            ex.system,
            ex.params,
            initial=ex.initial,
            options=options,
            n_traces=0 if args.no_plots or unc is not None or adaptive else args.traces,
            progress=progress,
            uncertainty=unc,
            settings=settings(args),
            **_args.pick(args, "runs", "seed", "chunk", "devices", "out", "resume"),
            **_args.pick(args, "certified_bound", "cluster", "allow_large"),
        )
    except _args.ArgError:
        raise  # formjax.cli.main reports it as the option's error
    except (ValueError, FileExistsError, StudyLockedError, FileWriteError) as err:
        msg = " ".join(str(err).split())
        print(f"formjax montecarlo: error: {type(err).__name__}: {msg}", file=sys.stderr)
        return 2
    s = res.summary
    tm = s["timing"]
    print(
        f"{s['count']} runs, {s['failures']} failed (excluded), {s['unsettled']} unsettled; "
        f"dt = {s['dt']:.4g} s, {tm['devices']} device(s), chunk {tm['chunk']}; "
        f"compile {tm['compile_s']:.2f} s, wall {tm['wall_s']:.2f} s, "
        f"{tm['runs_per_s']:,.0f} runs/s"
    )
    acc = s.get("accuracy") or {}
    if "refused" in acc:  # the adaptive kernel's per-run step checks
        print(
            f"adaptive gains: {acc['refined']} runs refined to a smaller step, "
            f"{acc['refused']} refused (stiffer than the step), {acc['inaccurate']} inaccurate "
            "(both failed)"
        )
    if s["excluded"] > s["failures"]:
        print(
            f"{s['excluded'] - s['failures']} more runs excluded: {s.get('growing', 0)} growing "
            f"over the tail, {s.get('leader_lost', 0)} without the leader over the tail"
        )
    for line in s["validity"]["problems"]:  # the checks behind the numbers (summary.json)
        print(f"warning: {line}", file=sys.stderr)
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

    from ..plotting.montecarlo import (
        plot_bound_distribution,
        plot_bound_vs_amplitude,
        plot_error_band,
    )

    figs = {
        "bound_distribution.png": plot_bound_distribution(
            res.metrics,
            certified_bound=args.certified_bound,
            numerical_error=res.summary["spread"]["numerical_error"],
            convergence=res.summary["spread"].get("convergence"),
        ),
        "bound_vs_amplitude.png": plot_bound_vs_amplitude(res.metrics),
    }
    if res.traces is not None:
        figs["error_band.png"] = plot_error_band(*res.traces)
    for name, fig in figs.items():
        save_figure(fig, os.path.join(args.out, name), dpi=110)
