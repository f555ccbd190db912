"""The ``formjax`` command line.

Each subcommand lives in its own module ``formjax.cli.<name>`` that defines
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``. The CLI turns
on float64 (``jax_enable_x64``) before any JAX work, as every shipped workflow does.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> module; a subcommand whose module is not part of this build is not offered.
COMMANDS = {
    "paper": "formjax.cli.paper",
    "synthesize": "formjax.cli.synthesize",
    "montecarlo": "formjax.cli.montecarlo",
    "tune": "formjax.cli.tune",
    "bench": "formjax.cli.bench",
    "scenario": "formjax.cli.scenario",
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog="formjax",
        description=(
            "Leader-follower formation control with disturbance observers for Lipschitz "
            "nonlinear multi-agent systems (Wang, Zuo, Gong et al. 2017), in JAX. "
            "All computations run in float64."
        ),
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"formjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        if importlib.util.find_spec(modname) is None:
            continue
        mod = importlib.import_module(modname)
        p = sub.add_parser(
            name,
            help=mod.HELP,
            description=getattr(mod, "DESCRIPTION", mod.HELP),
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``formjax`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        return int(args._run(args) or 0)
    except Exception as err:
        if not _is_user_error(err):
            raise
        msg = " ".join(str(err).split())
        print(f"formjax {args.command}: error: {type(err).__name__}: {msg}", file=sys.stderr)
        return 2


def _is_user_error(err: Exception) -> bool:
    """The package's typed errors, scenario errors, missing files and solver failures: one
    line, no traceback."""
    from .._errors import AssumptionError, InfeasibleLMIError, ShapeError

    if isinstance(err, AssumptionError | InfeasibleLMIError | ShapeError | FileNotFoundError):
        return True
    return hasattr(err, "key") or type(err).__module__.startswith("cvxpy")


if __name__ == "__main__":
    sys.exit(main())
