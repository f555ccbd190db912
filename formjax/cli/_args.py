"""The options of every ``formjax`` command, and their validation.

Every option is data: ``options.toml`` beside this module defines each one once (flag,
validator, default, metavar, help) and lists, per command, which options it takes and the
defaults or help that differ there; :func:`add_options` builds a command's parser from it.

Two kinds of validators:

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
import functools
import math
import os
import tempfile
import tomllib
from importlib import resources

__all__ = [
    "ENVELOPE_DT",
    "OBS_DT",
    "ArgError",
    "CliParser",
    "Default",
    "HelpFormatter",
    "add_options",
    "check_window",
    "existing_dir",
    "finite_float",
    "fraction",
    "given",
    "nonneg_float",
    "nonneg_int",
    "option_spec",
    "option_table",
    "pick",
    "positive_float",
    "positive_int",
    "readable_file",
    "require",
    "require_engine_grid",
    "seed",
    "writable_dir",
    "writable_file",
]


class ArgError(ValueError):
    """A bad combination of options; ``option`` names the one to change."""

    def __init__(self, option: str, message: str):
        super().__init__(f"argument {option}: {message}")
        self.option = option


class Default:
    """An option's default as the parser holds it: the value, marked as not typed.

    Every option of :func:`add_options` has such a default; after parsing,
    :class:`CliParser` replaces each one by its value and records the options that were
    given on the command line in ``args._given``, so "given" never means "differs from the
    default" (``--seed 0`` is given even though 0 is the default). It prints and compares
    as its value, for the help text.
    """

    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value

    def __str__(self) -> str:
        return str(self.value)

    def __repr__(self) -> str:
        return repr(self.value)

    def __eq__(self, other) -> bool:
        return self.value == (other.value if isinstance(other, Default) else other)

    def __hash__(self) -> int:
        return hash(self.value)


class CliParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block) with exit status 2, and
    which records the options given on the command line (``args._given``, a frozenset of
    dests; see :class:`Default` and :func:`given`)."""

    def error(self, message: str):
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} (see {self.prog} --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        ns, extras = super().parse_known_args(args, namespace)
        typed = set(getattr(ns, "_given", ()))
        for action in self._actions:
            dest = action.dest
            if dest in (argparse.SUPPRESS, "help") or not hasattr(ns, dest):
                continue
            value = getattr(ns, dest)
            if isinstance(value, Default):
                value = value.value
                if isinstance(value, str) and action.type is not None:
                    # argparse's rule for string defaults: checked like a typed value
                    value = self._get_value(action, value)
                setattr(ns, dest, value)
            elif not isinstance(action, argparse._SubParsersAction):
                typed.add(dest)
        ns._given = frozenset(typed)
        return ns, extras


def given(args, dest: str) -> bool:
    """True when option ``dest`` was typed on the command line (whatever its value)."""
    return dest in getattr(args, "_given", ())


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to each option's help, except flags and unset options.

    A flag (default False) and an option whose default is None (its help says what
    happens when it is omitted) get no ``(default: ...)`` suffix.
    """

    def _get_help_string(self, action):
        default = action.default.value if isinstance(action.default, Default) else action.default
        if default is None or default is False:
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


SEED_MAX = 2**63 - 1  # formjax._checks.check_seed's bound (a 64-bit PRNG seed)


def seed(text: str) -> int:
    """A PRNG seed: an integer in 0 .. 2^63 - 1."""
    return _number(text, int, "an integer in 0 .. 2^63 - 1", lambda v: 0 <= v <= SEED_MAX)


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


def pick(args, *names: str) -> dict:
    """``{name: args.name}`` for options passed unchanged to a library call."""
    return {name: getattr(args, name) for name in names}


def require(ok: bool, option: str, message: str) -> None:
    """Raise :class:`ArgError` naming ``option`` unless ``ok``."""
    if not ok:
        raise ArgError(option, message)


# --- the options of every command, from options.toml ----------------------------------------

OBS_DT = 0.05  # the engine's observation step (EngineOptions.obs_dt)
ENVELOPE_DT = 0.5  # the engine's envelope block (EngineOptions.envelope_dt): divides the horizon
EXP_MAX_STATE = 512  # the engine's EXP_MAX_STATE: "auto" picks ETDRK4 up to this state size

VALIDATORS = {
    f.__name__: f
    for f in (
        finite_float,
        positive_float,
        nonneg_float,
        fraction,
        positive_int,
        nonneg_int,
        seed,
        writable_dir,
        existing_dir,
        readable_file,
        writable_file,
    )
}
_OPTION_KEYS = {"flag", "positional", "type", "choices", "choice_help", "action", "default"}
_OPTION_KEYS |= {"metavar", "help", "engine_help", "more"}


@functools.cache
def option_table() -> dict:
    """``options.toml`` (packaged beside this module): ``{"option": ..., "command": ...}``."""
    text = resources.files(__package__).joinpath("options.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def option_spec(command: str, name: str) -> dict:
    """The option ``name`` as ``command`` declares it: the shared definition with the
    command's defaults, ``unset`` list and ``[command.COMMAND.NAME]`` table applied."""
    table = option_table()
    cmd = table["command"][command]
    spec = {**table["option"][name], **cmd.get(name, {})}
    if name in cmd.get("defaults", {}):
        spec["default"] = cmd["defaults"][name]
    if name in cmd.get("unset", ()):
        spec.pop("default", None)
    unknown = set(spec) - _OPTION_KEYS
    if unknown:
        raise KeyError(f"options.toml: option {name!r} of {command!r} has unknown keys {unknown}")
    return spec


def _help(spec: dict, engine: bool) -> str:
    """The help text: the option's, each offered choice's, the engine note, the command's."""
    parts = [spec["help"]]
    parts += [spec["choice_help"][c] for c in spec.get("choices", ()) if "choice_help" in spec]
    if engine and "engine_help" in spec:
        parts.append(spec["engine_help"])
    if "more" in spec:
        parts.append(spec["more"])
    text = "; ".join(parts).format(
        obs_dt=f"{OBS_DT:g}", envelope_dt=f"{ENVELOPE_DT:g}", exp_max_state=EXP_MAX_STATE
    )
    return text.replace("%", "%%")  # argparse formats help strings with %


def add_options(parser: argparse.ArgumentParser, command: str) -> None:
    """Add every option of ``command`` (a key of options.toml's ``[command]``), in order."""
    cmd = option_table()["command"][command]
    for name in cmd["options"]:
        spec = option_spec(command, name)
        kw: dict = {"help": _help(spec, cmd.get("engine", False))}
        if spec.get("action"):
            kw["action"] = spec["action"]
            kw["default"] = Default(spec["action"] == "store_false")
        else:
            kw["default"] = Default(spec.get("default"))
            if "type" in spec:
                kw["type"] = VALIDATORS[spec["type"]]
            if "choices" in spec:
                kw["choices"] = tuple(spec["choices"])
        if "metavar" in spec:
            kw["metavar"] = spec["metavar"]
        if spec.get("positional"):
            kw.pop("default")
            parser.add_argument(name, **kw)
        else:
            parser.add_argument(spec.get("flag", f"--{name}"), **kw)


def _on_grid(value: float, step: float) -> bool:
    k = round(value / step)
    return k >= 1 and abs(value - k * step) <= 1e-9 * max(1.0, value)


def require_engine_grid(horizon: float, tail: float, *, horizon_opt: str, tail_opt: str) -> None:
    """The engine's grid: the horizon a multiple of :data:`ENVELOPE_DT`, the tail of
    :data:`OBS_DT` (``*_opt`` name the options)."""
    for opt, val, step, what in (
        (horizon_opt, horizon, ENVELOPE_DT, "the engine's envelope block"),
        (tail_opt, tail, OBS_DT, "the observation step"),
    ):
        require(_on_grid(val, step), opt, f"must be a multiple of {what} {step:g} s, got {val:g}")


def check_window(args, *, grid: bool) -> None:
    """``--tail`` below ``--horizon`` and, with ``grid``, both on the engine's grid."""
    require(
        args.tail < args.horizon,
        "--tail",
        f"must be < --horizon = {args.horizon:g} (the window [T - tau, T] must start after "
        f"t = 0), got {args.tail:g}",
    )
    if grid:
        require_engine_grid(args.horizon, args.tail, horizon_opt="--horizon", tail_opt="--tail")
    if grid and getattr(args, "dt", None) is not None:
        # obs_dt / k (any integrator) or k obs_dt dividing the envelope block (the
        # exponential integrator's long steps: 0.1, 0.25, 0.5 s)
        long_step = _on_grid(args.dt, OBS_DT) and _on_grid(ENVELOPE_DT, args.dt)
        require(
            _on_grid(OBS_DT, args.dt) or long_step,
            "--dt",
            f"must divide the observation step {OBS_DT:g} s (e.g. 0.01, 0.0125) or be a "
            f"multiple of it dividing {ENVELOPE_DT:g} s (0.1, 0.25, 0.5), got {args.dt:g}",
        )
