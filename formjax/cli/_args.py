"""Argument validation shared by every ``formjax`` command.

Two kinds of helpers:

* ``type=`` callables for argparse (:func:`positive_float`, :func:`nonneg_int`,
  :func:`writable_dir`, ...). They raise :class:`argparse.ArgumentTypeError`, which argparse
  turns into ``formjax CMD: error: argument --opt: <reason>`` and exit status 2.
* :class:`ArgError` for checks that involve several options (``--tail`` below
  ``--horizon``); each command's ``check(args)`` raises it and :func:`formjax.cli.main`
  reports it the same way.

Everything here is pure Python (no NumPy, no JAX), so a bad value is answered in
milliseconds, before any computation, and nothing is written: the output-path checks
probe writability with a temporary file that is removed at once.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile

__all__ = [
    "OBS_DT",
    "ArgError",
    "CliParser",
    "HelpFormatter",
    "add_a_row2",
    "add_q_choice",
    "add_window",
    "check_window",
    "existing_dir",
    "finite_float",
    "fraction",
    "nonneg_float",
    "nonneg_int",
    "positive_float",
    "positive_int",
    "require",
    "writable_dir",
    "writable_file",
]


class ArgError(ValueError):
    """A bad combination of options; ``option`` names the one to change."""

    def __init__(self, option: str, message: str):
        super().__init__(f"argument {option}: {message}")
        self.option = option


class CliParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block) with exit status 2."""

    def error(self, message: str):
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to each option's help, except flags and unset options.

    A flag (default False) and an option whose default is None (its help says what
    happens when it is omitted) get no ``(default: ...)`` suffix.
    """

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def _number(text: str, kind, wanted: str, ok) -> float | int:
    """Parse ``text`` as ``kind``; ``wanted`` describes the allowed values, ``ok`` tests them."""
    try:
        value = kind(text)
    except (TypeError, ValueError):
        value = None
    if value is None or (kind is float and not math.isfinite(value)) or not ok(value):
        raise argparse.ArgumentTypeError(f"must be {wanted}, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """Any finite real number."""
    return _number(text, float, "a finite number", lambda v: True)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _number(text, float, "a finite number > 0", lambda v: v > 0)


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    return _number(text, float, "a finite number >= 0", lambda v: v >= 0)


def fraction(text: str) -> float:
    """A number in the open interval (0, 1)."""
    return _number(text, float, "a number in the open interval (0, 1)", lambda v: 0 < v < 1)


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _number(text, int, "an integer >= 1", lambda v: v >= 1)


def nonneg_int(text: str) -> int:
    """An integer >= 0."""
    return _number(text, int, "an integer >= 0", lambda v: v >= 0)


def _probe(folder: str) -> None:
    """Raise ArgumentTypeError unless a file can be created in the existing ``folder``."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".formjax-probe-", dir=folder)
    except OSError as err:
        raise argparse.ArgumentTypeError(
            f"cannot write into {folder!r} ({err.strerror or err})"
        ) from None
    os.close(fd)
    os.unlink(tmp)


def writable_dir(text: str) -> str:
    """A directory that exists and is writable, or can be created (nothing is created)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a directory, got an empty string")
    path = os.path.abspath(text)
    if os.path.exists(path) and not os.path.isdir(path):
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
    probe = path
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise argparse.ArgumentTypeError(f"cannot create {text!r}: {probe!r} is not a directory")
    _probe(probe)
    return text


def existing_dir(text: str) -> str:
    """A directory that exists (read only)."""
    if not text.strip() or not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"must be an existing directory, got {text!r}")
    return text


def readable_file(text: str) -> str:
    """A file that exists and can be read."""
    if not text.strip() or not os.path.isfile(text) or not os.access(text, os.R_OK):
        raise argparse.ArgumentTypeError(f"must be an existing, readable file, got {text!r}")
    return text


def writable_file(text: str) -> str:
    """A file path whose folder exists and is writable; the file itself may exist."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a file, got an empty string")
    path = os.path.abspath(text)
    if os.path.isdir(path):
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, expected a file name")
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise argparse.ArgumentTypeError(
            f"the folder of {text!r} does not exist (create {folder!r} first)"
        )
    _probe(folder)
    return text


def require(ok: bool, option: str, message: str) -> None:
    """Raise :class:`ArgError` naming ``option`` unless ``ok``."""
    if not ok:
        raise ArgError(option, message)


# --- options shared by several commands ------------------------------------------------

OBS_DT = 0.05  # the engine's observation step (EngineOptions.obs_dt)

Q_HELP = {
    "paper": "'paper' is Q = diag(1/q), which reproduces the printed numbers",
    "lemma": "'lemma' is the lemma's own Q = diag(q) with q = (L1^T)^-1 1",
    "optimized": "'optimized' is the diagonal Q maximising p0/q_max (an SDP)",
}


def add_a_row2(parser) -> None:
    """``--a-row2``: the illegible second row of the example's A."""
    parser.add_argument(
        "--a-row2",
        choices=("zero", "one"),
        default="zero",
        help="the garbled second row of A: 'zero' gives A = [[-1, 1], [0, 0]] (the likely "
        "reading), 'one' gives A = [[-1, 1], [1, 0]]",
    )


def add_q_choice(parser, choices=("paper", "lemma", "optimized"), *, role: str) -> None:
    """``--q-choice``: Lemma 1's Q; ``role`` says where Q enters in this command."""
    parser.add_argument(
        "--q-choice",
        choices=choices,
        default="paper",
        help="Lemma 1's Q: " + "; ".join(Q_HELP[c] for c in choices) + f". {role}",
    )


def add_window(parser, *, horizon: float, tail: float, grid: bool) -> None:
    """``--horizon`` and ``--tail``; ``grid``: both must be multiples of :data:`OBS_DT`."""
    on_grid = f", a multiple of {OBS_DT:g} s" if grid else ""
    parser.add_argument(
        "--horizon",
        type=positive_float,
        default=horizon,
        help=f"simulated time T (s, > 0{on_grid}); the tail window should start after the "
        "slow observer modes have decayed",
    )
    parser.add_argument(
        "--tail",
        type=positive_float,
        default=tail,
        help=f"length tau of the final window [T - tau, T] (s, 0 < tau < T{on_grid}) over "
        "which max ||e(t)|| is taken: the empirical ultimate bound",
    )


def _on_grid(value: float, step: float) -> bool:
    k = round(value / step)
    return k >= 1 and abs(value - k * step) <= 1e-9 * max(1.0, value)


def check_window(args, *, grid: bool) -> None:
    """``--tail`` below ``--horizon`` and, with ``grid``, both on the observation grid."""
    require(
        args.tail < args.horizon,
        "--tail",
        f"must be < --horizon = {args.horizon:g} (the window [T - tau, T] must start after "
        f"t = 0), got {args.tail:g}",
    )
    if grid:
        for opt, val in (("--horizon", args.horizon), ("--tail", args.tail)):
            require(
                _on_grid(val, OBS_DT),
                opt,
                f"must be a multiple of the observation step {OBS_DT:g} s, got {val:g}",
            )
    if grid and getattr(args, "dt", None) is not None:
        require(
            _on_grid(OBS_DT, args.dt),
            "--dt",
            f"must divide the observation step {OBS_DT:g} s (e.g. 0.01, 0.0125), got {args.dt:g}",
        )
