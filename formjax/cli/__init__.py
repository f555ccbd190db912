"""The ``formjax`` command line.

Each subcommand lives in its own module ``formjax.cli.<name>`` that defines
``HELP`` (one line), optionally ``check(args)`` (checks that involve several options) and
``run(args) -> int``. Its options are data: ``options.toml`` (beside this module) defines
every option once, and :func:`formjax.cli._args.add_options` builds the parser from it (a
module with sub-actions defines ``add_arguments(parser)`` instead). Options are validated by
the helpers of :mod:`formjax.cli._args` before any computation: a bad value is answered
with one line naming the option and the allowed range, exit status 2, and nothing written.
The CLI turns on float64 (``jax_enable_x64``) before any JAX work, as every shipped
workflow does.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

from ._args import ArgError, CliParser, HelpFormatter, add_options

# name -> module; a subcommand whose module is not part of this build is not offered.
COMMANDS = {
    "paper": "formjax.cli.paper",
    "synthesize": "formjax.cli.synthesize",
    "montecarlo": "formjax.cli.montecarlo",
    "tune": "formjax.cli.tune",
    "bench": "formjax.cli.bench",
    "scenario": "formjax.cli.scenario",
}


def build_parser() -> CliParser:
    """The argument parser with every available subcommand."""
    parser = CliParser(
        prog="formjax",
        description=(
            "Leader-follower formation control with disturbance observers for Lipschitz "
            "nonlinear multi-agent systems (Wang, Zuo, Gong et al. 2017), in JAX. "
            "All computations run in float64."
        ),
    )
    from .._version import __version__  # not formjax/__init__'s namespace: no JAX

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
            formatter_class=HelpFormatter,
        )
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(p)
        else:
            add_options(p, name)
        p.set_defaults(_run=mod.run, _check=getattr(mod, "check", None), _parser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``formjax`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        if args._check is not None:
            args._check(args)
        import jax

        jax.config.update("jax_enable_x64", True)
        return int(args._run(args) or 0)
    except ArgError as err:
        args._parser.error(str(err))
    except Exception as err:
        if not _is_user_error(err):
            raise
        msg = " ".join(str(err).split())
        print(f"formjax {args.command}: error: {type(err).__name__}: {msg}", file=sys.stderr)
        return 2


#: (module, name) of typed user errors in modules that import JAX
_LAZY_USER_ERRORS = (
    ("formjax.engine", "StepSizeError"),
    ("formjax.montecarlo", "ResourceError"),
    ("formjax.store", "StudyLockedError"),
    ("formjax.store", "StudyDirectoryError"),
)


def _is_user_error(err: Exception) -> bool:
    """True for a mistake in what the user gave, reported as one line without a traceback:
    the package's typed errors (bad shapes, non-finite or out-of-range values, a paper
    assumption that fails, an infeasible LMI, a step no budget meets, a study that does not
    fit), scenario errors (they carry a ``key``), a file that is missing, a directory, or
    unreadable, and solver failures. Anything else is a bug and keeps its traceback."""
    from .._errors import (
        AssumptionError,
        InfeasibleLMIError,
        NonFiniteError,
        OutOfRangeError,
        PrecisionError,
        ShapeError,
    )
    from .._io import FileWriteError

    typed = (AssumptionError, InfeasibleLMIError, NonFiniteError, OutOfRangeError)
    typed += (PrecisionError, ShapeError, FileNotFoundError, IsADirectoryError)
    typed += (NotADirectoryError, PermissionError, UnicodeDecodeError, FileWriteError)
    if isinstance(err, typed):
        return True
    # typed errors of modules loaded lazily: an error of a module not loaded cannot occur
    for modname, name in _LAZY_USER_ERRORS:
        mod = sys.modules.get(modname)
        if mod is not None and isinstance(err, getattr(mod, name)):
            return True
    return hasattr(err, "key") or type(err).__module__.startswith("cvxpy")


if __name__ == "__main__":
    sys.exit(main())
