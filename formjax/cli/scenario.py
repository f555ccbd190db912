"""``formjax scenario``: write a commented scenario template, or validate a scenario file."""

from __future__ import annotations

import argparse
import os
import sys

HELP = "scenario files: `init` writes a commented template, `check FILE` validates one"
DESCRIPTION = (
    "A scenario TOML file describes a whole study (agents, nonlinearity, graph, formation, "
    "gains, initial conditions, engine options); every command takes it with --scenario FILE. "
    "`formjax scenario init [--preset paper|blank] [--out FILE]` writes a commented template "
    "(to stdout without --out); `formjax scenario check FILE` validates it, naming any wrong "
    "key, and prints a summary (dimensions, graph, Lemma 1, the error system's slowest mode)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``formjax scenario``."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    p = sub.add_parser("init", help="write a commented scenario template")
    p.add_argument("--preset", choices=("paper", "blank"), default="paper")
    p.add_argument("--out", metavar="FILE", default=None, help="file to write (default stdout)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p = sub.add_parser("check", help="validate a scenario file and print a summary")
    p.add_argument("file", metavar="FILE")


def summary_lines(sc) -> list[str]:
    """A human summary of a loaded :class:`~formjax.Scenario`."""
    import numpy as np

    from ..dynamics import error_system_matrix
    from ..graph import lemma1

    system, params = sc.system, sc.params
    N, n, m, s = system.dims
    adj = np.asarray(system.adjacency)
    eig = np.linalg.eigvals(error_system_matrix(system, params))
    worst = float(np.max(eig.real))
    lem = lemma1(system.L1, "lemma")
    nl = system.model.nonlinearity
    lines = [
        f"scenario {sc.name!r}" + (f" ({sc.path})" if sc.path else ""),
        f"  N = {N} followers, n = {n}, m = {m}, s = {s}; "
        f"nonlinearity {sc.source['model'].get('nonlinearity', 'sin')} "
        f"({getattr(nl, '__name__', type(nl).__name__)}), gamma = {float(params.gamma):g}",
        f"  graph: {int(np.count_nonzero(adj))} edges, {int(np.count_nonzero(adj[1:, 0]))} "
        f"follower(s) hear the leader; Lemma 1 (Q = diag(q)): p0 = {lem.p0:.4g}, "
        f"c >= 2 q_max/p0 = {lem.c_min:.4g}",
        f"  formation: {sc.source['formation'].get('family')}; gains: "
        f"{sc.source['gains'].get('method', 'explicit')}, c = {float(params.c):g}, "
        f"K = {np.asarray(params.K).round(5).tolist()}",
        (
            f"  error system (14)/(16): slowest eigenvalue real part {worst:.4g} "
            f"(time constant {-1 / worst:.3g} s)"
            if worst < 0
            else f"  error system (14)/(16) is NOT stable: max real part {worst:.4g}"
        ),
        f"  engine: {_changed(sc.options)}; runs = {sc.runs}, seed = {sc.seed}",
    ]
    return lines


def _changed(options) -> str:
    import dataclasses

    from ..engine import EngineOptions

    if options is None:
        return "defaults"
    base = EngineOptions()
    diff = [
        f"{f.name} = {getattr(options, f.name)!r}"
        for f in dataclasses.fields(options)
        if getattr(options, f.name) != getattr(base, f.name)
    ]
    return ", ".join(diff) + " (others default)" if diff else "defaults"


def run(args: argparse.Namespace) -> int:
    if args.action == "init":
        from ..scenario import scenario_template

        text = scenario_template(args.preset)
        if args.out is None:
            sys.stdout.write(text)
            return 0
        if os.path.exists(args.out) and not args.force:
            print(f"error: {args.out} exists (use --force to overwrite)", file=sys.stderr)
            return 2
        from .._io import atomic_write_text

        atomic_write_text(args.out, text)
        print(f"wrote {args.out} (preset {args.preset}); check it with `formjax scenario check`")
        return 0
    if args.action == "check":
        from ..scenario import load_scenario

        sc = load_scenario(args.file)  # errors become one line in formjax.cli.main
        print("\n".join(summary_lines(sc)))
        print("OK")
        return 0
    print("usage: formjax scenario {init,check} ... (see --help)", file=sys.stderr)
    return 2
