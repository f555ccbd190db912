"""``--scenario FILE`` for every command: one helper, used by paper, synthesize, montecarlo, tune.

Without ``--scenario`` a command runs the paper's example exactly as before (its --gamma
and --a-row2 apply). With it, the system, gains, initial-condition distribution and engine
options come from the file (and so do c, Q, kappa, p1, kappa1 of ``[gains]`` for the
commands that take them, unless given); a command's --gamma, when given, replaces ``model.gamma``
(``--a-row2`` is then an error), and --horizon / --tail / --dt, when they differ from their
defaults, replace the file's ``[engine]`` values.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple


class ScenarioSetup(NamedTuple):
    """What a command simulates: ``(system, params, initial, options)`` (+ the scenario)."""

    system: Any
    params: Any
    initial: Any
    options: Any  # EngineOptions or None (the engine's defaults)
    scenario: Any = None  # formjax.Scenario, or None for the paper's example


def _given(args, name: str) -> bool:
    """True when ``--name`` was set to something other than its default (``args._parser``
    is the command's parser, set by :func:`formjax.cli.build_parser`)."""
    parser = getattr(args, "_parser", None)
    if parser is None or not hasattr(args, name):
        return False
    return getattr(args, name) != parser.get_default(name)


def system_from_args(args, **paper_kw) -> ScenarioSetup:
    """The command's problem: from ``args.scenario``, or the paper's example.

    With a scenario, ``args.gamma`` (when present) is set to the scenario's gamma unless it
    was given, in which case it replaces ``model.gamma``.

    Raises:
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

    if _given(args, "a_row2"):
        raise SystemExit("formjax: --a-row2 is for the paper's example; set model.A in the file")
    sc = load_scenario(args.scenario)
    if hasattr(args, "gamma") and args.gamma is not None and _given(args, "gamma"):
        sc = sc.with_values({"model.gamma": float(args.gamma)})
    if hasattr(args, "gamma"):
        args.gamma = float(sc.params.gamma)
    for name in ("runs", "seed"):  # the file's study defaults, unless given on the command line
        if getattr(sc, name) is not None and hasattr(args, name) and not _given(args, name):
            setattr(args, name, getattr(sc, name))
    _file_gains(args, sc)
    return ScenarioSetup(sc.system, sc.params, sc.initial, sc.options, sc)


def _file_gains(args, sc) -> None:
    """The file's design values where the command has the flag and it was not given: c
    (of the loaded gains, whatever the method), and ``[gains]`` q, kappa, p1, kappa1."""
    table = sc.source.get("gains", {})
    values = {"c": float(sc.params.c), "q_choice": table.get("q")}
    values.update({k: table.get(k) for k in ("kappa", "p1", "kappa1")})
    for name, value in values.items():
        if value is not None and hasattr(args, name) and not _given(args, name):
            setattr(args, name, value)


def engine_options(args, base, *, always: dict | None = None, **cli):
    """EngineOptions: ``base`` (the scenario's ``[engine]``, or the defaults) with the
    command's flags ``cli`` (e.g. ``horizon=args.horizon``) applied where given, and
    ``always`` applied in any case. Without a scenario every flag applies, which keeps the
    paper path exactly as it was."""
    from ..engine import EngineOptions

    if getattr(args, "scenario", None) is None:
        given = dict(cli)
    else:
        given = {k: v for k, v in cli.items() if _given(args, k)}
    given.update(always or {})
    return EngineOptions(**given) if base is None else dataclasses.replace(base, **given)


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
