"""Every option typed on the command line wins over the scenario file, even when its value
is the parser's default, and every value records where it came from.

Driven by ``options.toml``: for each command that takes ``--scenario``, each of its options
with a default is typed with that very default against a scenario whose values all differ
from the defaults; the resolved value (what the command would run) must be the typed one.
No study is run: the commands' own resolution functions are called.
"""

import pathlib

import pytest

from formjax.cli import _args, build_parser
from formjax.cli import montecarlo as mc_cmd
from formjax.cli._scenario import (
    engine_options,
    header,
    note_ignored_tables,
    settings,
    system_from_args,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = (ROOT / "formjax" / "scenarios" / "paper.toml").read_text(encoding="utf-8")
# values that differ from every command's defaults (the parser's defaults are 0.03, 6, 0,
# 10000 / 16 runs, 60 or 80 s and 20 s)
FILE_VALUES = {"gamma": 0.01, "c": 7.0, "seed": 7, "runs": 5, "horizon": 40.0, "tail": 10.0}
COMMANDS = ("paper", "synthesize", "montecarlo", "tune")


def _scenario_text(uncertainty: bool = False) -> str:
    text = PAPER.replace("gamma = 0.03 ", "gamma = 0.01 ").replace("c = 6.0", "c = 7.0")
    text = text.replace('name = "paper"', 'name = "provenance"\nruns = 5\nseed = 7')
    text += "\n[engine]\nhorizon = 40.0\ntail = 10.0\n"
    if uncertainty:
        text += "\n[uncertainty]\nfailure_rate = 0.2\nrecovery_rate = 1.0\n"
    assert text.count("0.01") >= 1 and "c = 7.0" in text
    return text


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("provenance") / "provenance.toml"
    path.write_text(_scenario_text(), encoding="utf-8")
    return str(path)


def _resolve(command, args):
    """What the command runs: (setup, engine options or None), by its own functions."""
    if args._check is not None:
        args._check(args)
    if command == "montecarlo":
        return mc_cmd.resolve(args)
    if command == "tune":  # as formjax.cli.tune.run does
        ex = system_from_args(args, gamma=0.03)
        opts = engine_options(args, ex.options, horizon=args.horizon, tail=args.tail)
        return ex, opts
    return system_from_args(args), None


def _cases():
    table = _args.option_table()
    for command in COMMANDS:
        for name in table["command"][command]["options"]:
            spec = _args.option_spec(command, name)
            if spec.get("action") or spec.get("default") is None or name == "a-row2":
                continue  # switches, options without a default; a-row2 is refused below
            yield command, name, spec["default"]


CASES = list(_cases())


def test_every_command_taking_a_scenario_is_covered():
    covered = {c for c, _, _ in CASES}
    assert covered == set(COMMANDS)
    names = {(c, n) for c, n, _ in CASES}
    table = _args.option_table()["command"]
    for c in COMMANDS:  # every option a scenario file also sets is among the cases
        for n in set(FILE_VALUES) & set(table[c]["options"]) - {"gamma" if c == "tune" else ""}:
            assert (c, n) in names, (c, n)
    assert ("montecarlo", "runs") in names and ("paper", "c") in names


@pytest.mark.parametrize(("command", "name", "default"), CASES, ids=lambda v: str(v))
def test_typed_default_overrides_the_file(
    command, name, default, scenario_file, monkeypatch, tmp_path
):
    monkeypatch.chdir(tmp_path)
    dest = name.replace("-", "_")
    args = build_parser().parse_args(
        [command, "--scenario", scenario_file, f"--{name}", str(default)]
    )
    ex, options = _resolve(command, args)
    assert getattr(args, dest) == default
    st = settings(args)
    assert st[dest] == {"value": default, "source": "flag"}
    # the value that runs, where the file also sets it
    if dest in ("gamma", "c"):
        assert float(getattr(ex.params, dest)) == default
    if options is not None and dest in ("horizon", "tail"):
        assert getattr(options, dest) == default


@pytest.mark.parametrize("command", COMMANDS)
def test_untyped_values_come_from_the_file(command, scenario_file, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    argv = [command, "--scenario", scenario_file]
    if command in ("paper", "synthesize"):  # they check --tail / --window against the CLI horizon
        argv += ["--horizon", "60"]
    args = build_parser().parse_args(argv)
    ex, options = _resolve(command, args)
    st = settings(args)
    from_file = {"gamma": 0.01, "c": 7.0, "seed": 7}
    if command in ("montecarlo", "tune"):
        from_file.update(runs=5, horizon=40.0, tail=10.0)
        assert (options.horizon, options.tail) == (40.0, 10.0)
    from_file = {d: v for d, v in from_file.items() if d in st}  # the command's options
    assert {"gamma", "seed"} & set(from_file) or command == "synthesize"
    for dest, value in from_file.items():
        assert st[dest] == {"value": value, "source": "file"}, dest
    assert float(ex.params.gamma) == 0.01 and float(ex.params.c) == 7.0
    assert st["scenario"]["source"] == "flag"
    if command in ("paper", "synthesize"):
        assert st["horizon"]["source"] == "flag"
    untouched = [d for d, v in st.items() if v["source"] == "default"]
    assert untouched, st  # the rest: the command's defaults


def test_without_a_scenario_every_value_is_the_flag_or_the_default(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["montecarlo", "--seed", "0", "--runs", "3"])
    ex, options = mc_cmd.resolve(args)
    st = settings(args)
    assert st["seed"] == {"value": 0, "source": "flag"}
    assert st["runs"] == {"value": 3, "source": "flag"}
    assert st["gamma"] == {"value": 0.03, "source": "default"}
    assert options.horizon == 60.0 and st["horizon"]["source"] == "default"
    assert header("montecarlo", args, ex, ("runs", "seed")).startswith(
        "formjax montecarlo: the paper's example: runs 3 (flag), seed 0 (flag)"
    )


def test_header_names_the_scenario(scenario_file, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["montecarlo", "--scenario", scenario_file, "--seed", "0"])
    ex, _ = mc_cmd.resolve(args)
    line = header("montecarlo", args, ex, mc_cmd.HEADER)
    assert line.startswith(f"formjax montecarlo: scenario 'provenance' ({scenario_file})")
    assert "seed 0 (flag)" in line and "runs 5 (file)" in line and "horizon 40 (file)" in line


@pytest.mark.parametrize("command", COMMANDS)
def test_a_row2_with_a_scenario_is_refused_even_at_its_default(command, scenario_file, capsys):
    from formjax.cli import main

    with pytest.raises(SystemExit) as exc:
        main([command, "--scenario", scenario_file, "--a-row2", "zero"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --a-row2: is for the paper's example" in err and "Traceback" not in err


# what each command calls right after reading the scenario: stopped there
NEXT_STEP = {
    "paper": ("formjax.examples", "reproduce_section5"),
    "synthesize": ("formjax.graph", "lemma1"),
    "tune": ("formjax.synthesis", "synthesize"),
}


class _Stop(Exception):
    pass


@pytest.mark.parametrize("command", sorted(NEXT_STEP))
def test_commands_that_ignore_uncertainty_say_so(command, tmp_path, capsys, monkeypatch):
    import importlib

    from formjax.cli import main

    def stop(*a, **k):
        raise _Stop

    module, name = NEXT_STEP[command]
    monkeypatch.setattr(importlib.import_module(module), name, stop)
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "unc.toml"
    for uncertain in (True, False):
        path.write_text(_scenario_text(uncertainty=uncertain), encoding="utf-8")
        with pytest.raises(_Stop):
            main([command, "--scenario", str(path), "--horizon", "60"])
        err = capsys.readouterr().err.strip().splitlines()
        if not uncertain or command == "tune":  # tune samples [uncertainty] (robust tuning)
            assert err == []
            continue
        assert len(err) == 1, err
        assert err[0].startswith(
            f"note: formjax {command} ignores the scenario's [uncertainty] table"
        )
    ex = system_from_args(build_parser().parse_args([command, "--scenario", str(path)]))
    assert note_ignored_tables(command, ex) is None
