"""``--scenario FILE`` for every command: one helper, used by paper, synthesize, montecarlo, tune.

Without ``--scenario`` a command runs the paper's example exactly as before (its --gamma
and --a-row2 apply). With it, the system, gains, initial-condition distribution and engine
options come from the file, and every option typed on the command line replaces the
file's value: --gamma replaces ``model.gamma``, --c ``gains.c``, --runs and --seed the
file's study defaults, --horizon / --tail / --dt its ``[engine]`` values (``--a-row2`` is
then an error). "Typed" is what the parser recorded (:func:`formjax.cli._args.given`),
never a comparison with the default, so ``--seed 0`` wins over the file's seed.

Each value's origin (:func:`settings`) is one of ``"flag"`` (typed), ``"file"`` (the
scenario's) or ``"default"`` (the command's or the engine's default); the commands
record it in their output (``manifest.json`` and ``summary.json``) and name the scenario in
their header (:func:`header`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

from ._args import ArgError, given

# option dest -> the scenario key a typed value replaces (and which supplies it otherwise)
FILE_KEYS = {"gamma": "model.gamma", "c": "gains.c"}
STUDY_KEYS = ("runs", "seed")  # the file's top-level study defaults
# option dest -> the ``[gains]`` key that supplies it when not typed (Theorem 1's design)
GAIN_KEYS = {"q_choice": "q", "kappa": "kappa", "p1": "p1", "kappa1": "kappa1"}


class ScenarioSetup(NamedTuple):
    """What a command simulates: ``(system, params, initial, options)`` (+ the scenario)."""

    system: Any
    params: Any
    initial: Any
    options: Any  # EngineOptions or None (the engine's defaults)
    scenario: Any = None  # formjax.Scenario, or None for the paper's example


def _from_file(args, dest: str, value) -> None:
    """Set ``args.dest`` to the file's ``value`` and remember where it came from."""
    setattr(args, dest, value)
    args._from_file = frozenset({*getattr(args, "_from_file", ()), dest})


def system_from_args(args, **paper_kw) -> ScenarioSetup:
    """The command's problem: from ``args.scenario``, or the paper's example.

    With a scenario, each option of :data:`FILE_KEYS` and :data:`STUDY_KEYS` that the
    command has is the typed value when given (replacing the file's) and the file's value
    otherwise (``args`` is updated, so it holds what runs); those of :data:`GAIN_KEYS`
    (Q, kappa, p1, kappa1) take ``[gains]``'s value when the file has it and none is typed.

    Raises:
        ArgError: ``--a-row2`` together with a scenario.
        ScenarioError / AssumptionError: from the file, naming the key (the CLI prints them
        as one line).
    """
    from ..examples import paper_example

    if getattr(args, "scenario", None) is None:
        kw = {"a_row2": getattr(args, "a_row2", "zero"), "gamma": getattr(args, "gamma", 0.03)}
        kw.update(paper_kw)
        if kw["gamma"] is None:
            kw.pop("gamma")
        ex = paper_example(**kw)
        return ScenarioSetup(ex.system, ex.params, ex.initial, None)
    from ..scenario import load_scenario

    if given(args, "a_row2"):
        raise ArgError("--a-row2", "is for the paper's example; with --scenario set model.A")
    sc = load_scenario(args.scenario)
    args._engine_keys = frozenset(sc.source.get("engine", {}))  # for engine_options
    typed = {
        key: float(getattr(args, dest))
        for dest, key in FILE_KEYS.items()
        if given(args, dest) and getattr(args, dest, None) is not None
    }
    if typed:
        sc = sc.with_values(typed)
    for dest in FILE_KEYS:
        if hasattr(args, dest) and not given(args, dest):
            _from_file(args, dest, float(getattr(sc.params, dest)))
    for dest in STUDY_KEYS:
        if getattr(sc, dest) is not None and hasattr(args, dest) and not given(args, dest):
            _from_file(args, dest, getattr(sc, dest))
    table = sc.source.get("gains", {})
    for dest, key in GAIN_KEYS.items():
        if key in table and hasattr(args, dest) and not given(args, dest):
            _from_file(args, dest, table[key])
    return ScenarioSetup(sc.system, sc.params, sc.initial, sc.options, sc)


def engine_options(args, base, **cli):
    """EngineOptions: ``base`` (the scenario's ``[engine]``, or the defaults) with the
    command's flags ``cli`` (e.g. ``horizon=args.horizon``) applied where given. Without a
    scenario every flag applies, which keeps the paper path exactly as it was. With one, an
    option that was not typed takes the file's (or the engine's default) value, and
    ``args`` is updated to it."""
    from ..engine import EngineOptions

    if getattr(args, "scenario", None) is None:
        chosen = dict(cli)
    else:
        chosen = {k: v for k, v in cli.items() if given(args, k)}
        resolved = EngineOptions() if base is None else base
        for k in cli:
            if k not in chosen and hasattr(args, k):
                if k in getattr(args, "_engine_keys", ()):
                    _from_file(args, k, getattr(resolved, k))
                else:  # the engine's default, which may differ from the command's
                    setattr(args, k, getattr(resolved, k))
    return EngineOptions(**chosen) if base is None else dataclasses.replace(base, **chosen)


def settings(args) -> dict:
    """Every option of the command with the value that runs and where it came from:
    ``{dest: {"value": v, "source": "flag" | "file" | "default"}}``."""
    out = {}
    for dest, value in sorted(vars(args).items()):
        if dest.startswith("_") or dest in ("command", "action"):
            continue
        if given(args, dest):
            source = "flag"
        elif dest in getattr(args, "_from_file", ()):
            source = "file"
        else:
            source = "default"
        out[dest] = {"value": value, "source": source}
    return out


def header(command: str, args, setup: ScenarioSetup, names=()) -> str:
    """One line: what runs (the scenario's name and file, or the paper's example) and the
    listed options with their origin, e.g. ``seed 7 (file)``."""
    sc = setup.scenario
    what = "the paper's example" if sc is None else f"scenario {sc.name!r} ({args.scenario})"
    st = settings(args)
    parts = [
        f"{n} {_fmt(st[n]['value'])} ({st[n]['source']})"
        for n in names
        if n in st and st[n]["value"] is not None
    ]
    return f"formjax {command}: {what}" + (": " + ", ".join(parts) if parts else "")


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def note_ignored_tables(command: str, setup: ScenarioSetup, *, later: str = "") -> str | None:
    """Print (to stderr) and return the one-line notice for a scenario's tables that
    ``command`` does not use (``[uncertainty]``); None when there are none. ``later`` is
    appended (e.g. when a later release will use the table)."""
    import sys

    sc = setup.scenario
    if sc is None or getattr(sc, "uncertainty", None) is None:
        return None
    text = (
        f"note: formjax {command} ignores the scenario's [uncertainty] table (it works on "
        "the nominal system; `formjax montecarlo --scenario` samples it)"
    )
    text += f"; {later}" if later else ""
    print(text, file=sys.stderr, flush=True)
    return text


def write_tuned_scenario(args, setup: ScenarioSetup, design, path) -> str:
    """Write a complete scenario with the tuned gains as an explicit ``[gains]`` table.

    The source is ``--scenario``'s file, or the packaged paper scenario; ``model.gamma`` is
    the plant's. Returns the path written.
    """
    import numpy as np

    from .._io import atomic_write_text
    from ..scenario import load_scenario, paper_scenario_path, scenario_to_toml

    sc = setup.scenario if setup.scenario is not None else load_scenario(paper_scenario_path())
    src = dict(sc.source)
    src["gains"] = {
        "method": "explicit",
        "c": float(design.c),
        "K": np.asarray(design.K, dtype=float).tolist(),
        "observer_gain": np.asarray(design.observer_gain, dtype=float).tolist(),
    }
    src.setdefault("model", {})["gamma"] = float(setup.params.gamma)
    src["name"] = f"{sc.name}_tuned"
    text = scenario_to_toml(
        src,
        header=(
            f"{sc.name} with the gains of `formjax tune` (its design.json has the certificate).\n"
            "Read it back with `formjax montecarlo --scenario` or `formjax synthesize --scenario`."
        ),
    )
    load_scenario(tomllib_loads(text))  # what we write must read back
    atomic_write_text(path, text)
    return str(path)


def tomllib_loads(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)
