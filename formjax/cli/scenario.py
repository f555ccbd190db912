"""``formjax scenario``: write a commented scenario template, or validate a scenario file."""

from __future__ import annotations

import argparse
import os
import sys

from . import _args

HELP = "scenario files: `init` writes a commented template, `check FILE` validates one"
DESCRIPTION = (
    "A scenario TOML file describes a whole study (agents, nonlinearity, graph, formation, "
    "gains, initial conditions, engine options); every command takes it with --scenario FILE. "
    "`formjax scenario init [--preset NAME] [--out FILE]` writes a commented template of a "
    "shipped scenario (paper, blank, double_integrator, ...) "
    "(to stdout without --out); `formjax scenario check FILE` validates it, naming any wrong "
    "key, and prints a summary (dimensions, graph, Lemma 1, the error system's slowest mode)."
)


ACTIONS = {
    "init": "write a commented scenario template",
    "check": "validate a scenario file and print a summary",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The actions of ``formjax scenario``, each with its options from options.toml."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    for action, text in ACTIONS.items():
        p = sub.add_parser(action, help=text, description=text, formatter_class=_args.HelpFormatter)
        _args.add_options(p, f"scenario {action}")


def check(args: argparse.Namespace) -> None:
    """Checks that involve several options (before anything is written)."""
    if getattr(args, "action", None) == "init" and args.out is not None:
        _args.require(
            args.force or not os.path.exists(args.out),
            "--out",
            f"{args.out!r} exists; pass --force to overwrite it",
        )


def run(args: argparse.Namespace) -> int:
    if args.action == "init":
        from ..scenario import scenario_template

        text = scenario_template(args.preset)
        if args.out is None:
            sys.stdout.write(text)
            return 0
        from .._io import atomic_write_text

        atomic_write_text(args.out, text)
        print(f"wrote {args.out} (preset {args.preset}); check it with `formjax scenario check`")
        return 0
    if args.action == "check":
        from ..scenario import load_scenario

        sc = load_scenario(args.file)  # errors become one line in formjax.cli.main
        print("\n".join(sc.describe()))
        if sc.error_system_abscissa() >= 0:
            print("UNSTABLE: the error system (14)/(16) has a mode with Re >= 0", file=sys.stderr)
            return 1
        print("OK")
        return 0
    print("usage: formjax scenario {init,check} ... (see --help)", file=sys.stderr)
    return 2
