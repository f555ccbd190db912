"""Every command answers every bad value with one line naming the option, exit 2, no file.

Each case runs ``formjax.cli.main`` in-process in an empty working directory; validation
happens before any JAX work, so a case takes milliseconds (the infeasible design gamma of
``tune``, which needs one Theorem 1 solve, about a second or two).
"""

import argparse
import dataclasses
import os
import re
import subprocess

import pytest

from formjax.cli import COMMANDS, _args, build_parser, main
from formjax.engine import EngineOptions

BAD = {
    "paper": [
        (["--c", "-1"], "--c"),
        (["--c", "0"], "--c"),
        (["--dpi", "0"], "--dpi"),
        (["--dpi", "1.5"], "--dpi"),
        (["--dpi", "5000"], "--dpi"),
        (["--max-steps", "0"], "--max-steps"),
        (["--rtol", "-1"], "--rtol"),
        (["--rtol", "inf"], "--rtol"),
        (["--atol", "0"], "--atol"),
        (["--gamma", "-1"], "--gamma"),
        (["--gamma", "nan"], "--gamma"),
        (["--horizon", "0"], "--horizon"),
        (["--tail", "0"], "--tail"),
        (["--tail", "80"], "--tail"),
        (["--horizon", "10", "--tail", "20"], "--tail"),
        (["--plot-until", "100"], "--plot-until"),
        (["--save-dt", "0"], "--save-dt"),
        (["--save-dt", "30"], "--save-dt"),
        (["--seed", "-1"], "--seed"),
        (["--seed", "x"], "--seed"),
        (["--zoom", "0"], "--zoom"),
        (["--solver", "euler"], "--solver"),
        (["--a-row2", "two"], "--a-row2"),
        (["--out", ""], "--out"),
        (["--out", "{file}"], "--out"),
        (["--out", "{file}/sub"], "--out"),
        (["--out", "{readonly}"], "--out"),
    ],
    "synthesize": [
        (["--gamma", "-1"], "--gamma"),
        (["--c", "0"], "--c"),
        (["--c", "abc"], "--c"),
        (["--kappa", "0"], "--kappa"),
        (["--kappa", "1"], "--p1"),
        (["--p1", "1"], "--kappa"),
        (["--kappa", "1", "--p1", "-3"], "--p1"),
        (["--kappa1", "0"], "--kappa1"),
        (["--grid", "0"], "--grid"),
        (["--grid", "1000"], "--grid"),
        (["--simulate", "-1"], "--simulate"),
        (["--horizon", "0"], "--horizon"),
        (["--window", "100"], "--window"),
        (["--simulate", "2", "--horizon", "60.05"], "--horizon"),
        (["--simulate", "2", "--window", "0.02"], "--window"),
        (["--q-choice", "best"], "--q-choice"),
        (["--json", "/nonexistent/x.json"], "--json"),
        (["--json", ""], "--json"),
        (["--json", "{dir}"], "--json"),
        (["--json", "{readonly}/x.json"], "--json"),
        (["--png", "/nonexistent/a.png"], "--png"),
    ],
    "montecarlo": [
        (["--traces", "-1"], "--traces"),
        (["--certified-bound", "-1"], "--certified-bound"),
        (["--certified-bound", "0"], "--certified-bound"),
        (["--out", ""], "--out"),
        (["--out", "{file}"], "--out"),
        (["--out", "{readonly}"], "--out"),
        (["--out", "{study}"], "--out"),
        (["--tail", "60"], "--tail"),
        (["--tail", "70"], "--tail"),
        (["--tail", "0.02"], "--tail"),
        (["--horizon", "60.01"], "--horizon"),
        (["--horizon", "60.05"], "--horizon"),  # on the 0.05 s grid, not the 0.5 s blocks
        (["--runs", "0"], "--runs"),
        (["--runs", "1e4"], "--runs"),
        (["--chunk", "0"], "--chunk"),
        (["--devices", "0"], "--devices"),
        (["--dt", "0"], "--dt"),
        (["--dt", "0.03"], "--dt"),
        (["--dt", "0.15"], "--dt"),  # a multiple of 0.05 s that does not divide 0.5 s
        (["--dt", "1.0"], "--dt"),
        (["--gamma", "nan"], "--gamma"),
        (["--seed", "-1"], "--seed"),
        (["--certify", "--certified-bound", "1"], "--certify"),
        (["--scenario", "/nonexistent/s.toml"], "--scenario"),
        (["--scenario", "{dir}"], "--scenario"),
    ],
    "tune": [
        (["--runs", "0"], "--runs"),
        (["--lr", "nan"], "--lr"),
        (["--lr", "0"], "--lr"),
        (["--steps", "-1"], "--steps"),
        (["--alpha", "1"], "--alpha"),
        (["--temperature", "0"], "--temperature"),
        (["--heldout", "0"], "--heldout"),
        (["--eval-runs", "-2"], "--eval-runs"),
        (["--tail", "60"], "--tail"),
        (["--horizon", "0"], "--horizon"),
        (["--horizon", "10.25", "--tail", "5"], "--horizon"),
        (["--tune", "c,foo"], "--tune"),
        (["--tune", "c,c"], "--tune"),
        (["--tune", ""], "--tune"),
        (["--energy-weight", "-1"], "--energy-weight"),
        (["--min-lmi-margin", "-1"], "--min-lmi-margin"),
        (["--mode", "exact"], "--mode"),
        (["--grad", "sideways"], "--grad"),
        (["--statistic", "median"], "--statistic"),
        (["--out", "{file}"], "--out"),
        (["--out", "{readonly}"], "--out"),
        (["--design-gamma", "1", "--steps", "0"], "--design-gamma"),
    ],
    "scenario": [
        (["init", "--preset", "nope"], "--preset"),
        (["init", "--out", "/nonexistent/x.toml"], "--out"),
        (["init", "--out", "{dir}"], "--out"),
        (["init", "--out", "{file}"], "--out"),
        (["check", "/nonexistent/s.toml"], "FILE"),
        (["check", "{dir}"], "FILE"),
    ],
    "bench": [
        (["--out", ""], "--out"),
        (["--out", "{file}"], "--out"),
        (["--repo", "/nonexistent"], "--repo"),
    ],
}
CASES = [
    pytest.param(cmd, argv, opt, id=f"{cmd} {' '.join(argv)}")
    for cmd, cases in BAD.items()
    for argv, opt in cases
]


@pytest.fixture
def places(tmp_path, monkeypatch):
    """An empty working directory plus a regular file, a read-only folder, an old study."""
    work = tmp_path / "work"
    work.mkdir()
    (tmp_path / "afile.txt").write_text("not a directory\n")
    study = tmp_path / "study"
    study.mkdir()
    (study / "manifest.json").write_text("{}\n")
    if os.geteuid() == 0:
        # root writes through permission bits; /sys refuses new entries even to root
        readonly = "/sys/formjax-test-readonly"
    else:
        ro = tmp_path / "readonly"
        ro.mkdir()
        ro.chmod(0o555)
        readonly = str(ro)
    monkeypatch.chdir(work)
    return {
        "file": str(tmp_path / "afile.txt"),
        "dir": str(tmp_path),
        "readonly": readonly,
        "study": str(study),
    }


def _snapshot(root):
    return sorted(
        os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs
    )


@pytest.mark.parametrize(("cmd", "argv", "option"), CASES)
def test_bad_value_exits_2_with_one_line(cmd, argv, option, places, tmp_path, capsys):
    argv = [a.format(**places) for a in argv]
    before = _snapshot(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([cmd, *argv])
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    # a command with actions (scenario init / check) names the action too
    assert re.match(rf"formjax {cmd}( \w+)?: error: argument {option}", lines[0]), lines[0]
    assert out == ""
    assert _snapshot(tmp_path) == before
    assert not os.path.exists("/sys/formjax-test-readonly")


def test_every_command_is_covered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == set(BAD)


def test_removed_linear_option_is_unknown(places, capsys):
    """``--linear`` had no effect and is gone: argparse's own error, no engine option."""
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--linear", "dense"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --linear dense" in capsys.readouterr().err
    assert "linear" not in {f.name for f in dataclasses.fields(EngineOptions)}


def _subparsers(parser=None, prefix=""):
    """(name, parser) of every command and action (``scenario init``), depth first."""
    parser = build_parser() if parser is None else parser
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += [(prefix + name, sub), *_subparsers(sub, prefix + name + " ")]
    return out


@pytest.mark.parametrize(("name", "parser"), list(_subparsers()), ids=lambda v: str(v)[:12])
def test_help_explains_every_option_with_its_default_once(name, parser):
    text = parser.format_help()
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        assert action.help and len(action.help) > 10, (name, action.dest)
        # the default appears in the formatter's suffix only, never also in the help text
        assert "default" not in action.help.lower(), (name, action.dest, action.help)
        if action.default not in (None, False):
            assert f"(default: {action.default})" in " ".join(text.split()), (name, action.dest)


def test_tune_help_explains_mode_q_choice_grad_statistic():
    parser = dict(_subparsers())["tune"]
    helps = {a.dest: a.help for a in parser._actions}
    for dest, words in {
        "mode": ("empirical", "certified"),
        "q_choice": ("diag(1/q)", "diag(q)"),
        "grad": ("forward", "reverse"),
        "statistic": ("mean", "cvar"),
    }.items():
        assert all(w in helps[dest] for w in words), (dest, helps[dest])


def test_study_progress_reports_rate_and_eta_without_the_compile(capsys):
    from formjax.cli._progress import StudyProgress, announce_compile

    announce_compile("the batched engine")
    bar = StudyProgress()
    for done in (16, 32, 48):
        bar(done, 48, seconds=done / 16.0)  # 16 runs per second after the compile
    err = capsys.readouterr().err
    assert err.startswith("compiling the batched engine")
    assert "48/48 runs" in err and "ETA" in err
    last = [s for s in err.split("\r") if "48/48 runs" in s][-1]
    rate = float(last.split("runs/s")[0].split()[-1])
    assert 12 < rate < 20, last  # back-dated by `seconds`: about 16 runs/s


def test_options_toml_defines_each_option_once_and_every_command_uses_it():
    table = _args.option_table()
    used = [name for cmd in table["command"].values() for name in cmd["options"]]
    assert set(used) == set(table["option"])  # nothing defined and left unused
    for command, cmd in table["command"].items():
        assert len(set(cmd["options"])) == len(cmd["options"]), command
        assert set(cmd.get("defaults", {})) <= set(cmd["options"]), command
        for name in cmd["options"]:
            spec = _args.option_spec(command, name)  # raises on an unknown key
            assert spec.get("type") is None or spec["type"] in _args.VALIDATORS
    parsers = dict(_subparsers())
    assert {c for c in table["command"]} == {n for n, p in parsers.items() if n != "scenario"}
    assert set(COMMANDS) <= set(parsers)
    # shared options: one definition, so the same flag, validator and choices everywhere
    for name in ("seed", "gamma", "a-row2", "horizon", "tail", "quiet", "no-plots", "scenario"):
        kinds = set()
        for command, cmd in table["command"].items():
            if name in cmd["options"]:
                act = next(a for a in parsers[command]._actions if a.dest == name.replace("-", "_"))
                kinds.add((tuple(act.option_strings), act.type, act.choices, type(act)))
        assert len(kinds) == 1, (name, kinds)


def test_engine_help_states_the_engine_defaults():
    from formjax.engine import EXP_MAX_STATE, EngineOptions

    o = EngineOptions()
    assert (_args.OBS_DT, _args.ENVELOPE_DT) == (o.obs_dt, o.envelope_dt)
    assert _args.EXP_MAX_STATE == EXP_MAX_STATE
    helps = {a.dest: a.help for a in dict(_subparsers())["montecarlo"]._actions}
    rtol = f"{o.rtol:.0e}".replace("e-0", "e-")  # 1e-5
    for fact in (f"{o.obs_dt:g} s", f"{o.envelope_dt:g} s", rtol, f"first {o.pilot_runs} runs"):
        assert fact in helps["dt"], (fact, helps["dt"])
    assert f"{EXP_MAX_STATE} states" in helps["dt"] and "RK4 step" not in helps["dt"]
    assert f"{o.envelope_dt:g} s envelope" in helps["horizon"]


@pytest.mark.parametrize("argv", [["--quick"], ["--quick", "--out", "{dir}"]])
def test_bench_passes_out_only_when_given(argv, places, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(subprocess, "call", lambda cmd, cwd: calls.append(cmd) or 0)
    assert main(["bench", *[a.format(**places) for a in argv]]) == 0
    (cmd,) = calls
    assert cmd[2:] == ["--quick"] if len(argv) == 1 else ["--quick", "--out", places["dir"]]


@pytest.mark.parametrize("dt", [0.0125, 0.025, 0.05, 0.1, 0.25, 0.5])
def test_long_exponential_steps_are_accepted(dt):
    """--dt: obs_dt / k, or k obs_dt dividing the 0.5 s envelope block (ETDRK4's steps)."""
    import types

    from formjax.cli import _args

    _args.check_window(types.SimpleNamespace(horizon=60.0, tail=20.0, dt=dt), grid=True)
