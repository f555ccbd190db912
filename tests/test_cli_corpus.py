"""Malformed input to every command: one error line, exit status 2, no traceback.

Each case calls :func:`formjax.cli.main` in this process (argparse's exit caught), so the
whole corpus runs in seconds: every case must be refused before any simulation, LMI or
compilation. A case passes when the exit status is 2, stderr holds exactly one non-empty
line of the form ``formjax <command>: error: ...`` and no ``Traceback``, and the line
names what is wrong (``match``). An unexpected exception (a bug) propagates and fails the
test with its traceback, as it would on the command line.
"""

import os
import re

import pytest

from formjax.cli import _is_user_error, main

PAPER_TOML = """
[model]
A = [[-1.0, 1.0], [0.0, 0.0]]
B = [[0.0], [1.0]]
F = [[1.0, 1.0]]
S = [[0.0, -0.1], [0.1, 0.0]]
nonlinearity = "sin"
gamma = 0.03

[graph]
adjacency = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]

[formation]
family = "paper_ring"
radius = 1.0
omega = 1.0
phases = [0.0, 3.14]

[gains]
method = "explicit"
c = 6.0
K = [[0.0333, -0.6113]]
observer_gain = [[0.0, 21.6926], [0.0, 1.6114]]
"""

# name -> (file contents as bytes, what the error line must name)
SCENARIOS = {
    "malformed_toml": (b"[model\nA = 1\n", r"not valid TOML"),
    "empty": (b"", r"`model`: is required"),
    "unknown_top_key": (b'colour = "red"\n' + PAPER_TOML.encode(), r"`colour`: unknown key"),
    "unknown_model_key": (
        PAPER_TOML.replace("gamma = 0.03", "gamma = 0.03\ngama = 0.05").encode(),
        r"`model.gama`: unknown key",
    ),
    "gamma_string": (
        PAPER_TOML.replace("gamma = 0.03", 'gamma = "0.03"').encode(),
        r"`model.gamma`: expected a number, got str",
    ),
    "gamma_nan": (PAPER_TOML.replace("gamma = 0.03", "gamma = nan").encode(), r"`model.gamma`"),
    "gamma_inf": (PAPER_TOML.replace("gamma = 0.03", "gamma = inf").encode(), r"`model.gamma`"),
    "gamma_negative": (
        PAPER_TOML.replace("gamma = 0.03", "gamma = -1.0").encode(),
        r"`model.gamma`: must be >= 0",
    ),
    "matrix_with_inf": (
        PAPER_TOML.replace("B = [[0.0], [1.0]]", "B = [[0.0], [inf]]").encode(),
        r"`model.B`: must be finite",
    ),
    "matrix_ragged": (
        PAPER_TOML.replace("B = [[0.0], [1.0]]", "B = [[0.0], [1.0, 2.0]]").encode(),
        r"`model.B`: rows must be non-empty, of one length",
    ),
    "K_wrong_shape": (
        PAPER_TOML.replace("K = [[0.0333, -0.6113]]", "K = [[0.0333], [-0.6113]]").encode(),
        r"`gains.K`",
    ),
    "huge_seed": (b"seed = 1180591620717411303424\n" + PAPER_TOML.encode(), r"`seed`: must be at"),
    "runs_float": (b"runs = 1e3\n" + PAPER_TOML.encode(), r"`runs`: expected an integer"),
    "initial_graphs_number": (
        PAPER_TOML.encode() + b"\n[initial]\ngraphs = 2.0\n",
        r"`initial.graphs`: takes a RandomDigraph object.*uncertainty.random_topology",
    ),
    "engine_unknown": (PAPER_TOML.encode() + b"\n[engine]\nhorizn = 60.0\n", r"`engine.horizn`"),
    "no_spanning_tree": (
        PAPER_TOML.replace(
            "[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]",
            "[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]",
        ).encode(),
        r"`graph.adjacency`",
    ),
    "binary_garbage": (b"\xff\xfe\x00\x01garbage", r"(?i)utf-8|decode|encoding"),
    "utf16": (PAPER_TOML.encode("utf-16"), r"(?i)utf-8|utf-16|decode|encoding"),
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The scenario corpus on disk, a directory, and a plain file where a directory goes."""
    root = tmp_path_factory.mktemp("corpus")
    paths = {}
    for name, (data, _) in SCENARIOS.items():
        p = root / f"{name}.toml"
        p.write_bytes(data)
        paths[name] = str(p)
    (root / "a_dir").mkdir()
    paths["dir"] = str(root / "a_dir")
    (root / "plain.txt").write_text("not a directory\n", encoding="utf-8")
    paths["file"] = str(root / "plain.txt")
    paths["missing"] = str(root / "no_such_file.toml")
    (root / "ok.toml").write_text(PAPER_TOML, encoding="utf-8")
    paths["ok"] = str(root / "ok.toml")
    paths["out"] = str(root / "out")
    return paths


def run_cli(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_error_line(argv, capsys, match):
    rc, out, err = run_cli(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1, err
    assert re.match(r"formjax( [a-z]+)*: error: ", lines[0]), lines[0]
    assert re.search(match, lines[0]), lines[0]
    return lines[0]


HUGE = "1180591620717411303424"  # 2^70

# (command line with {placeholders} from the `files` fixture, what the line must name)
FLAG_CASES = [
    # paper
    ("paper --gamma nan", r"--gamma: must be a finite number >= 0"),
    ("paper --gamma inf", r"--gamma"),
    ("paper --gamma -1", r"--gamma"),
    ("paper --gamma abc", r"--gamma"),
    ("paper --c 0", r"--c: must be a finite number > 0"),
    (f"paper --seed {HUGE}", r"--seed: must be an integer in 0 \.\. 2\^63 - 1"),
    ("paper --seed -1", r"--seed"),
    ("paper --seed 1.5", r"--seed"),
    ("paper --horizon inf", r"--horizon"),
    ("paper --horizon 10 --tail 20", r"--tail: must be < --horizon"),
    ("paper --dpi 0", r"--dpi"),
    (f"paper --dpi {HUGE}", r"--dpi"),
    ("paper --max-steps 0", r"--max-steps"),
    ("paper --rtol 1e-300", r"--rtol: must be >= 1\.8e-15"),
    ("paper --atol 0", r"--atol"),
    ("paper --out {file}", r"--out: .* exists and is not a directory"),
    ("paper --scenario {missing}", r"--scenario: must be an existing, readable file"),
    ("paper --scenario {dir}", r"--scenario: must be an existing, readable file"),
    ("paper --solver rk45", r"--solver: invalid choice"),
    ("paper --no-such-flag", r"unrecognized arguments"),
    ("paper --scenario {ok} --a-row2 zero", r"--a-row2: is for the paper's example"),
    # synthesize
    ("synthesize --gamma nan", r"--gamma"),
    ("synthesize --kappa -1", r"--kappa"),
    ("synthesize --grid 0", r"--grid"),
    ("synthesize --png {dir}", r"--png: .* is a directory"),
    ("synthesize --json {missing}/x/y.json", r"--json: the folder of"),
    ("synthesize --scenario {dir}", r"--scenario"),
    # montecarlo
    ("montecarlo --runs 0", r"--runs: must be an integer >= 1"),
    ("montecarlo --runs 1e3", r"--runs"),
    (f"montecarlo --seed {HUGE}", r"--seed: must be an integer in 0"),
    ("montecarlo --horizon nan", r"--horizon"),
    (
        "montecarlo --horizon 60 --tail 0.07",
        r"--tail: .*integer multiple of obs_dt",
    ),
    ("montecarlo --dt 0.013", r"--dt: .*must be obs_dt / k or k obs_dt"),
    ("montecarlo --chunk 0", r"--chunk"),
    ("montecarlo --devices 0", r"--devices"),
    ("montecarlo --out {file}", r"--out"),
    ("montecarlo --scenario {missing}", r"--scenario"),
    ("montecarlo --scenario {ok} --a-row2 one", r"--a-row2: is for the paper's example"),
    ("montecarlo --protocol foo", r"--protocol: invalid choice: 'foo'"),
    ("montecarlo --protocol adaptive --certify", r"--certify: certifies the static gain c"),
    # tune
    ("tune --lr 1e6", r"--lr: must be in \(0, 10\]"),
    ("tune --lr 0", r"--lr"),
    ("tune --lr nan", r"--lr"),
    ("tune --tune c,foo", r"--tune: must list distinct names"),
    ("tune --tune c,c", r"--tune"),
    ("tune --alpha 1.5", r"--alpha"),
    ("tune --steps -1", r"--steps"),
    ("tune --runs 0", r"--runs"),
    ("tune --heldout-seed -1", r"--heldout-seed"),
    (f"tune --seed {HUGE}", r"--seed"),
    ("tune --horizon 20 --tail 25", r"--tail"),
    ("tune --out {file}", r"--out"),
    # scenario
    ("scenario check {missing}", r"FILE|must be an existing, readable file"),
    ("scenario check {dir}", r"must be an existing, readable file"),
    ("scenario init --preset foo", r"--preset: invalid choice"),
    ("scenario init --out {dir}", r"--out: .* is a directory"),
    ("scenario init --out {missing}/x/y.toml", r"--out: the folder of"),
    ("scenario init --out {file}", r"--out: .* exists; pass --force"),
    ("scenario frobnicate", r"invalid choice"),
    # bench: argument errors only
    ("bench --quick --repo {missing}", r"--repo: must be an existing directory"),
    ("bench --quick --repo {file}", r"--repo"),
    ("bench --quick --repo {dir}", r"--repo` = .* has no benchmarks/run_all\.py"),
    ("bench --quick --out {file}", r"--out"),
    # the top level
    ("frobnicate", r"invalid choice"),
]


@pytest.mark.parametrize(("line", "match"), FLAG_CASES, ids=[c[0] for c in FLAG_CASES])
def test_bad_flag_is_one_line(line, match, files, capsys):
    argv = [a.format(**files) for a in line.split()]
    assert_one_error_line(argv, capsys, match)


COMMANDS_WITH_SCENARIO = ("paper", "synthesize", "montecarlo", "tune")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_bad_scenario_file_is_one_line(name, files, capsys):
    """`scenario check` and every command taking --scenario refuse the file in one line."""
    match = SCENARIOS[name][1]
    assert_one_error_line(["scenario", "check", files[name]], capsys, match)
    for cmd in COMMANDS_WITH_SCENARIO:
        argv = [cmd, "--scenario", files[name]]
        if cmd != "synthesize":
            argv += ["--out", os.path.join(files["out"], cmd)]
        assert_one_error_line(argv, capsys, match)
    assert not os.path.exists(files["out"]), "a refused command wrote its output directory"


def test_an_internal_error_keeps_its_traceback(monkeypatch, capsys):
    """A bug inside a command is not turned into a one-line error: it propagates."""
    import formjax.cli.scenario as scenario_cli

    def broken(args):
        raise KeyError("an internal bug")

    monkeypatch.setattr(scenario_cli, "run", broken)
    with pytest.raises(KeyError, match="an internal bug"):
        main(["scenario", "init"])


def test_bugs_keep_their_traceback():
    """Only user mistakes become one line; a plain internal error is not one of them."""
    from formjax import NonFiniteError, OutOfRangeError, PrecisionError, ShapeError

    for err in (
        ShapeError("x"),
        NonFiniteError("x"),
        OutOfRangeError("x"),
        PrecisionError("x"),
        FileNotFoundError("x"),
        IsADirectoryError("x"),
    ):
        assert _is_user_error(err), err
    for err in (ValueError("x"), TypeError("x"), KeyError("x"), AttributeError("x"), IndexError()):
        assert not _is_user_error(err), err
