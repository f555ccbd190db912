"""Scenario files: the packaged paper scenario is exactly paper_example(), every wrong key is
named, registries are what they claim, and the CLI runs a scenario from its file alone."""

import copy
import math
import re
import tomllib

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import formjax as fj
from formjax import scenario as fsc
from formjax.formations import polygon
from formjax.nonlinearities import NONLINEARITIES
from formjax.scenario import paper_scenario_path, scenario_template


def _source(name):
    with open(fsc.scenario_path(name), "rb") as fh:
        return tomllib.load(fh)


@pytest.fixture(scope="module")
def di_source():
    return _source("double_integrator")


# --- the paper's scenario is the paper's example -------------------------------------------


def test_paper_scenario_equals_paper_example():
    sc = fj.load_scenario(paper_scenario_path())
    ex = fj.paper_example()
    assert bool(eqx.tree_equal(sc.system, ex.system))
    assert bool(eqx.tree_equal(sc.params, ex.params))
    assert bool(eqx.tree_equal(sc.initial, ex.initial))
    assert sc.options is None and sc.name == "paper"
    # the engine's fast sin path recognises the function object itself
    assert sc.system.model.nonlinearity is jnp.sin
    for field in ("A", "B", "F", "S", "L1", "L2", "Bbar"):
        np.testing.assert_array_equal(getattr(sc.system, field), getattr(ex.system, field))
    np.testing.assert_array_equal(sc.params.K, fj.examples.PAPER_K)


def test_template_paper_is_the_packaged_file_and_blank_loads():
    assert scenario_template("paper") == open(paper_scenario_path()).read()
    di = fj.scenario_path("double_integrator")
    assert scenario_template("double_integrator") == open(di).read()
    blank = fj.load_scenario(tomllib.loads(scenario_template("blank")))
    assert blank.system.dims == (2, 4, 2, 2)
    # its polygon keeps the followers at the radius, rotating
    d = np.asarray(blank.system.formation(jnp.asarray(1.0)))
    np.testing.assert_allclose(np.hypot(d[:, 0], d[:, 1]), 2.0, rtol=1e-14)
    with pytest.raises(ValueError, match="no packaged scenario 'mine'; shipped: \\["):
        scenario_template("mine")


def test_toml_writer_round_trips_every_packaged_scenario():
    for name in ("paper", "double_integrator", "blank"):
        src = _source(name)
        assert tomllib.loads(fsc.scenario_to_toml(src)) == src
    odd = {"x": [1.5, float("inf"), -0.1], "s": 'a "q"\\', "t": {"u": {"v": True}}}
    back = tomllib.loads(fsc.scenario_to_toml(odd))
    assert back == odd


def test_with_values_and_set_key(di_source):
    sc = fj.load_scenario(di_source)
    sc2 = sc.with_values({"model.gamma": 0.02, "gains.c": 3.0})
    assert float(sc2.params.gamma) == 0.02 and float(sc2.params.c) == 3.0
    assert float(sc.params.gamma) == 0.005  # the original is untouched
    src = copy.deepcopy(di_source)
    msg = re.escape("scenario key `model.gamma`: is not a table")
    with pytest.raises(fj.ScenarioError, match=msg):
        fsc.set_key(src, "model.gamma.x", 1.0)


# --- every wrong key is named ---------------------------------------------------------------


def _drop(key):
    def f(src):
        t = src
        parts = key.split(".")
        for p in parts[:-1]:
            t = t[p]
        del t[parts[-1]]

    return f


def _set(key, value):
    return lambda src: fsc.set_key(src, key, value)


NO_TREE = [[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]

BAD = [
    # unknown keys
    ("unknown top-level", _set("modle", {}), "modle", fj.ScenarioError),
    ("unknown model key", _set("model.Gamma", 1.0), "model.Gamma", fj.ScenarioError),
    ("unknown engine key", _set("engine.horizont", 1.0), "engine.horizont", fj.ScenarioError),
    ("unknown initial key", _set("initial.box", 1.0), "initial.box", fj.ScenarioError),
    ("unknown gains key", _set("gains.kappa", 1.0), "gains.kappa", fj.ScenarioError),
    (
        "formation key of another family",
        _set("formation.radius", 1.0),
        "formation.radius",
        fj.ScenarioError,
    ),
    (
        "unknown nonlinearity",
        _set("model.nonlinearity", "cosh"),
        "model.nonlinearity",
        fj.ScenarioError,
    ),
    ("unknown formation", _set("formation.family", "circle"), "formation.family", fj.ScenarioError),
    ("unknown gain method", _set("gains.method", "magic"), "gains.method", fj.ScenarioError),
    (
        "bad entry point",
        _set("model.nonlinearity", "jax.numpy:nosuch"),
        "model.nonlinearity",
        ValueError,
    ),
    # missing keys
    ("missing A", _drop("model.A"), "model.A", fj.ScenarioError),
    ("missing K", _drop("gains.K"), "gains.K", fj.ScenarioError),
    ("missing graph", _drop("graph"), "graph", fj.ScenarioError),
    ("missing gamma", _drop("model.gamma"), "model.gamma", fj.ScenarioError),
    (
        "entry point without lipschitz",
        _set("model.nonlinearity", "jax.numpy:sin"),
        "model.nonlinearity",
        ValueError,
    ),
    # wrong types
    ("gamma a string", _set("model.gamma", "small"), "model.gamma", fj.ScenarioError),
    ("S_true wrong shape", _set("model.S_true", [[0.0, 1.0]]), "model.S_true", fj.ShapeError),
    (
        "S_true nan",
        _set("model.S_true", [[0.0, math.nan], [0.0, 0.0]]),
        "model.S_true",
        fj.ScenarioError,
    ),
    ("horizon a string", _set("engine.horizon", "60"), "engine.horizon", fj.ScenarioError),
    ("fast_sin not a bool", _set("engine.fast_sin", 1), "engine.fast_sin", fj.ScenarioError),
    ("runs a float", _set("runs", 10.5), "runs", fj.ScenarioError),
    ("A a number", _set("model.A", 1.0), "model.A", fj.ScenarioError),
    ("graph a number", _set("graph", 3), "graph", fj.ScenarioError),
    ("matrix entry a string", _set("gains.K", [[-1.0, "x"]]), "gains.K", fj.ScenarioError),
    # wrong shapes
    ("B wrong shape", _set("model.B", [[0.0, 1.0]]), "model.B", fj.ShapeError),
    ("K wrong shape", _set("gains.K", [[-1.0, -1.5, 0.0]]), "gains.K", fj.ShapeError),
    (
        "observer gain wrong shape",
        _set("gains.observer_gain", [[0.0, 2.0]]),
        "gains.observer_gain",
        fj.ShapeError,
    ),
    ("ragged A", _set("model.A", [[0.0, 1.0], [0.0]]), "model.A", fj.ScenarioError),
    (
        "offsets wrong shape",
        _set("formation.offsets", [[1.0, 0.0]]),
        "formation.offsets",
        fj.ShapeError,
    ),
    (
        "amplitude not a pair",
        _set("initial.amplitude", [1.0]),
        "initial.amplitude",
        fj.ScenarioError,
    ),
    (
        "adjacency not square",
        _set("graph.adjacency", [[0.0, 0.0, 0.0]]),
        "graph.adjacency",
        fj.ShapeError,
    ),
    # not finite
    ("gamma nan", _set("model.gamma", math.nan), "model.gamma", fj.ScenarioError),
    ("A nan", _set("model.A", [[0.0, math.nan], [0.0, 0.0]]), "model.A", fj.ScenarioError),
    ("c inf", _set("gains.c", math.inf), "gains.c", fj.ScenarioError),
    ("tail nan", _set("engine.tail", math.nan), "engine.tail", fj.ScenarioError),
    ("box nan", _set("initial.follower_box", math.nan), "initial.follower_box", fj.ScenarioError),
    # out of range
    ("gamma negative", _set("model.gamma", -0.1), "model.gamma", fj.ScenarioError),
    ("negative box", _set("initial.follower_box", -1.0), "initial.follower_box", ValueError),
    ("horizon zero", _set("engine.horizon", 0.0), "engine.horizon", ValueError),
    (
        "no followers",
        lambda s: s.__setitem__("graph", {"random": {"followers": 0}}),
        "graph.random.followers",
        fj.ScenarioError,
    ),
    ("adjacency and random", _set("graph.random", {"followers": 3}), "graph", fj.ScenarioError),
    # failed assumptions of the paper
    ("no spanning tree", _set("graph.adjacency", NO_TREE), "graph.adjacency", fj.SpanningTreeError),
    (
        "uncontrollable",
        _set("model.B", [[1.0], [0.0]]),
        "model.A, model.B",
        fj.ControllabilityError,
    ),
    ("unobservable", _set("model.F", [[0.0, 0.0]]), "model.S, model.F", fj.ObservabilityError),
    (
        "S not on the axis",
        _set("model.S", [[0.1, 0.5], [-0.5, 0.0]]),
        "model.S",
        fj.ExosystemAssumptionError,
    ),
    (
        "infeasible formation",
        _set("formation.offsets", [[-1.0, 0.5], [-2.0, 0.0], [-3.0, 0.0]]),
        "formation",
        fj.FormationFeasibilityError,
    ),
    (
        "paper gains take no keys",
        _set("gains", {"method": "paper", "c": 1.0}),
        "gains.c",
        fj.ScenarioError,
    ),
    # [uncertainty] (formjax.Uncertainty)
    (
        "uncertainty unknown",
        _set("uncertainty.failure", 1.0),
        "uncertainty.failure",
        fj.ScenarioError,
    ),
    (
        "negative failure rate",
        _set("uncertainty.failure_rate", -1.0),
        "uncertainty.failure_rate",
        fj.ScenarioError,
    ),
    (
        "nan noise",
        _set("uncertainty.process_noise", math.nan),
        "uncertainty.process_noise",
        fj.ScenarioError,
    ),
    (
        "weights shape",
        _set("uncertainty.edge_weights", [1.0]),
        "uncertainty.edge_weights",
        fj.ScenarioError,
    ),
    (
        "weights range",
        _set("uncertainty.edge_weights", [2.0, 1.0]),
        "uncertainty.edge_weights",
        fj.ScenarioError,
    ),
    (
        "perturbation kind",
        _set("uncertainty.perturbation", "uniform"),
        "uncertainty.perturbation",
        fj.ScenarioError,
    ),
    ("u_max type", _set("uncertainty.u_max", "big"), "uncertainty.u_max", fj.ScenarioError),
    (
        "topology degree",
        _set("uncertainty.random_topology", 10.0),
        "uncertainty.random_topology",
        fj.ScenarioError,
    ),
    (
        "topology unknown key",
        _set("uncertainty.random_topology", {"model": "knn", "K": 2}),
        "uncertainty.random_topology.K",
        fj.ScenarioError,
    ),
    (
        "topology radius",
        _set("uncertainty.random_topology", {"model": "geometric", "radius": 2.0}),
        "uncertainty.random_topology.radius",
        fj.ScenarioError,
    ),
    (
        "topology k",
        _set("uncertainty.random_topology", {"model": "knn", "k": 4}),
        "uncertainty.random_topology.k",
        fj.ScenarioError,
    ),
    (
        "noise through saturation",
        lambda src: _set("uncertainty", {"u_max": 1.0, "measurement_noise": 0.1})(src),
        "uncertainty.measurement_noise",
        fj.ScenarioError,
    ),
]


@pytest.mark.parametrize(("mutate", "key", "exc"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_wrong_key_is_named(di_source, mutate, key, exc):
    src = copy.deepcopy(di_source)
    mutate(src)
    with pytest.raises(exc, match="^" + re.escape(f"scenario key `{key}`:")) as info:
        fj.load_scenario(src)
    assert info.value.key == key


def test_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\nA = 1")
    with pytest.raises(fj.ScenarioError, match="is not valid TOML"):
        fj.load_scenario(bad)
    with pytest.raises(FileNotFoundError):
        fj.load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="no packaged scenario 'nope'; shipped: "):
        fj.scenario_path("nope")


# --- registries -------------------------------------------------------------------------------


def test_registry_nonlinearities_have_lipschitz_one_and_vanish_at_zero():
    # difference quotients in NumPy over a fine grid: the supremum of |f'| is 1 (0 for zero)
    x = np.linspace(-4.0, 4.0, 80001)
    for name, (fn, _) in NONLINEARITIES.items():
        y = np.asarray(fn(jnp.asarray(x)))
        assert abs(float(fn(jnp.zeros(1))[0])) == 0.0
        slope = np.max(np.abs(np.diff(y) / np.diff(x)))
        want = 0.0 if name == "zero" else 1.0
        assert slope <= 1.0 + 1e-9
        assert slope == pytest.approx(want, abs=1e-3), name


def test_entry_point_nonlinearity_is_scaled_once(di_source):
    src = copy.deepcopy(di_source)
    src["model"].update(nonlinearity="jax.numpy:sin", lipschitz=2.0)
    del src["model"]["gamma"]
    sc = fj.load_scenario(src)
    # gamma defaults to the declared constant, and phi is the user's function itself
    assert float(sc.params.gamma) == 2.0
    x = jnp.asarray([0.3, -1.2])
    np.testing.assert_allclose(np.asarray(sc.system.model.phi(x)), np.sin([0.3, -1.2]))
    src["model"]["gamma"] = 0.5  # an explicit gamma rescales to that Lipschitz constant
    phi = fj.load_scenario(src).system.model.phi(x)
    np.testing.assert_allclose(np.asarray(phi), 0.25 * np.sin([0.3, -1.2]))
    src["model"].update(nonlinearity="tanh")
    msg = re.escape("`model.lipschitz`: `lipschitz` is only for")
    with pytest.raises(fj.ScenarioError, match=msg):
        fj.load_scenario(src)


def test_polygon_formation_positions_and_rates():
    f = polygon(5, 4, radius=1.5, omega=0.7, phase0=0.2, position=[0, 1], velocity=[2, 3])
    t = 2.3
    ang = 0.7 * t + 0.2 + 2 * np.pi * np.arange(5) / 5
    d = np.asarray(f(jnp.asarray(t)))
    np.testing.assert_allclose(d[:, 0], 1.5 * np.cos(ang), rtol=1e-13)
    np.testing.assert_allclose(d[:, 1], 1.5 * np.sin(ang), rtol=1e-13)
    # the velocity components are the time derivative of the positions (central difference)
    h = 1e-5
    fd = (np.asarray(f(jnp.asarray(t + h))) - np.asarray(f(jnp.asarray(t - h)))) / (2 * h)
    np.testing.assert_allclose(d[:, 2:], fd[:, :2], atol=1e-8)
    with pytest.raises(ValueError, match="`velocity` \\[1, 2\\] overlaps `position`"):
        polygon(3, 4, velocity=[1, 2])


def test_random_graph_and_theorem1_gains(di_source):
    src = copy.deepcopy(di_source)
    src["graph"] = {"random": {"followers": 3, "extra_edge_prob": 0.5, "seed": 3}}
    sc = fj.load_scenario(src)
    ref = fj.random_spanning_digraph(3, extra_edge_prob=0.5, seed=3)
    np.testing.assert_array_equal(sc.system.adjacency, ref.adjacency)
    # theorem1 with a fixed (kappa, p1): the gains are synthesize()'s
    src = copy.deepcopy(di_source)
    src["gains"] = {"method": "theorem1", "c": 3.0, "q": "lemma", "kappa": 0.05, "p1": 200.0}
    sc = fj.load_scenario(src)
    des = fj.synthesize(sc.system, c=3.0, kappa=0.05, p1=200.0, q="lemma")
    np.testing.assert_array_equal(sc.params.K, des.K)
    np.testing.assert_array_equal(sc.params.observer_gain, des.observer_gain)
    src["gains"]["p1"] = 1.0  # (13) infeasible: the typed error names the gains table
    with pytest.raises(fj.InfeasibleLMIError, match=r"^scenario key `gains`: Theorem 1"):
        fj.load_scenario(src)


# --- the CLI ----------------------------------------------------------------------------------


def _cli(argv):
    """Exit status of ``formjax.cli.main(argv)`` (argument errors exit through SystemExit)."""
    from formjax.cli import main

    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.slow
def test_cli_montecarlo_paper_scenario_equals_default_study(tmp_path, capsys):
    """Acceptance: `montecarlo --scenario paper.toml` gives today's per-run results."""
    from formjax.montecarlo import load_study

    out = tmp_path / "mc"
    argv = ["montecarlo", "--runs", "64", "--horizon", "10", "--tail", "5", "--seed", "3"]
    argv += ["--chunk", "64", "--no-plots", "--quiet", "--out", str(out)]
    assert _cli([*argv, "--scenario", paper_scenario_path()]) == 0
    got = load_study(out)[1]
    ex = fj.paper_example()
    ref = fj.run_study(
        ex.system,
        ex.params,
        runs=64,
        seed=3,
        initial=ex.initial,
        options=fj.EngineOptions(horizon=10.0, tail=5.0),
        chunk=64,
    )
    assert set(got) == set(ref.metrics)
    for k, v in ref.metrics.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)


def test_cli_scenario_init_check_and_one_line_errors(tmp_path, capsys, di_source):
    path = tmp_path / "mine.toml"
    assert _cli(["scenario", "init", "--preset", "blank", "--out", str(path)]) == 0
    assert _cli(["scenario", "init", "--out", str(path)]) == 2  # exists, no --force
    capsys.readouterr()
    assert _cli(["scenario", "check", str(path)]) == 0
    assert "N = 2 followers, n = 4, m = 2, s = 2" in capsys.readouterr().out
    src = copy.deepcopy(di_source)
    src["graph"]["adjacency"] = NO_TREE
    bad = tmp_path / "bad.toml"
    bad.write_text(fsc.scenario_to_toml(src))
    for cmd in (["scenario", "check", str(bad)], ["synthesize", "--scenario", str(bad)]):
        assert _cli(cmd) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert "SpanningTreeError: scenario key `graph.adjacency`: Assumption 4 fails" in err


@pytest.mark.slow
def test_cli_double_integrator_synthesize_montecarlo_from_file(tmp_path, capsys):
    di = fj.scenario_path("double_integrator")
    argv = ["synthesize", "--scenario", di, "--q-choice", "lemma", "--c", "3"]
    argv += ["--kappa", "0.05", "--p1", "200", "--json", str(tmp_path / "s.json")]
    assert _cli(argv) == 0
    out = capsys.readouterr().out
    assert "gamma = 0.005" in out and "verdict: CERTIFIED" in out
    # the S-procedure certificate of the file's own gains
    assert "CERTIFIED at gamma = 0.005" in out
    mc = tmp_path / "mc"
    argv = ["montecarlo", "--scenario", di, "--runs", "16", "--chunk", "16", "--horizon", "4"]
    assert _cli([*argv, "--tail", "2", "--no-plots", "--quiet", "--out", str(mc)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"formjax montecarlo: scenario 'double_integrator' ({di})")
    assert "seed 0 (file)" in out[0] and "horizon 4 (flag)" in out[0]
    assert out[1].startswith("16 runs, 0 failed")
    # --horizon / --tail replaced the file's [engine] values, the file's seed was kept
    from formjax._io import loads_json_strict

    man = loads_json_strict((mc / "manifest.json").read_text())
    assert man["options"]["horizon"] == 4.0 and man["options"]["tail"] == 2.0
    assert man["seed"] == 0 and man["initial"]["follower_box"] == 5.0


@pytest.mark.slow
def test_cli_double_integrator_tune_writes_a_scenario_read_back(tmp_path, capsys):
    di = fj.scenario_path("double_integrator")
    out = tmp_path / "tune"
    # certified mode: Theorem 1's bound as the loss (no simulated training runs), so the
    # only simulation is the held-out check; the empirical mode shares this scenario path
    argv = ["tune", "--scenario", di, "--mode", "certified", "--q-choice", "lemma", "--c", "3"]
    argv += ["--kappa", "0.05", "--p1", "200", "--kappa1", "1e-3", "--steps", "1"]
    argv += ["--eval-runs", "0", "--heldout", "2", "--horizon", "2", "--tail", "1"]
    argv += ["--no-plots", "--out", str(out)]
    assert _cli(argv) == 0
    capsys.readouterr()
    tuned = fj.load_scenario(out / "scenario.toml")
    from formjax._io import loads_json_strict

    design = loads_json_strict((out / "design.json").read_text())["design"]
    np.testing.assert_array_equal(tuned.params.K, np.asarray(design["K"]))
    np.testing.assert_array_equal(tuned.params.observer_gain, np.asarray(design["observer_gain"]))
    assert float(tuned.params.c) == design["c"] and float(tuned.params.gamma) == 0.005
    assert tuned.source["model"] == _source("double_integrator")["model"]
    assert (
        _cli(
            [
                "synthesize",
                "--scenario",
                str(out / "scenario.toml"),
                "--c",
                "3",
                "--kappa",
                "0.05",
                "--p1",
                "200",
                "--q-choice",
                "lemma",
            ]
        )
        == 0
    )
    assert "CERTIFIED" in capsys.readouterr().out


def test_cli_flags_and_file_defaults_merge():
    from formjax.cli import build_parser
    from formjax.cli._args import ArgError
    from formjax.cli._scenario import engine_options, system_from_args

    di = fj.scenario_path("double_integrator")
    parser = build_parser()
    args = parser.parse_args(["montecarlo", "--scenario", di, "--gamma", "0.01", "--tail", "3"])
    setup = system_from_args(args)
    assert float(setup.params.gamma) == 0.01 and args.gamma == 0.01
    assert (args.runs, args.seed) == (1000, 0)  # the file's study defaults
    opts = engine_options(args, setup.options, horizon=args.horizon, tail=args.tail, dt=args.dt)
    assert (opts.horizon, opts.tail, opts.dt) == (40.0, 3.0, None)  # file horizon, flag tail
    args = parser.parse_args(["montecarlo", "--scenario", di, "--runs", "7"])
    system_from_args(args)
    assert args.runs == 7 and args.gamma == 0.005
    with pytest.raises(ArgError, match="argument --a-row2: is for the paper's example"):
        system_from_args(parser.parse_args(["montecarlo", "--scenario", di, "--a-row2", "one"]))
    # without a scenario: the paper's example, every flag applies as before
    args = parser.parse_args(["montecarlo", "--gamma", "0.05", "--horizon", "30"])
    setup = system_from_args(args)
    assert float(setup.params.gamma) == 0.05 and setup.options is None
    assert engine_options(args, None, horizon=args.horizon, tail=args.tail, dt=args.dt) == (
        fj.EngineOptions(horizon=30.0, tail=20.0)
    )


def test_entry_point_formation_equals_the_named_family():
    src = _source("paper")
    src["formation"] = {
        "family": "formjax.examples:ring_formation",
        "params": {"phases": (np.arange(4) * np.pi / 2).tolist(), "radius": 1.0, "omega": 1.0},
    }
    sc = fj.load_scenario(src)
    ref = fj.paper_formation(4)
    for t in (0.0, 0.7, 3.1):
        np.testing.assert_array_equal(
            np.asarray(sc.system.formation(jnp.asarray(t))), np.asarray(ref(jnp.asarray(t)))
        )
    src["formation"]["params"]["radius"] = [1.0, math.nan]
    with pytest.raises(fj.ScenarioError, match=re.escape("`formation.params.radius`: must be")):
        fj.load_scenario(src)


def test_true_exosystem_mismatch(di_source):
    src = copy.deepcopy(di_source)
    s_true = (1.2 * np.asarray(src["model"]["S"])).tolist()
    src["model"]["S_true"] = s_true
    sc = fj.load_scenario(src)
    np.testing.assert_array_equal(sc.params.S_true, np.asarray(s_true))
    np.testing.assert_array_equal(sc.system.S, np.asarray(di_source["model"]["S"]))
    ref = fj.load_scenario(di_source)
    assert bool(eqx.tree_equal(sc.params._replace(S_true=ref.params.S_true), ref.params))


def test_error_system_modes_and_check_flags_an_unstable_loop(di_source, tmp_path, capsys):
    sc = fj.load_scenario(di_source).with_values({"model.gamma": 0.0})
    # (14)/(16) with gamma = 0 are block triangular: eig(I (x) A + c L1 (x) B K) and
    # eig(I (x) S - L1 (x) L B F), built here with np.kron from the file's numbers
    m = di_source["model"]
    A, B, F, S = (np.asarray(m[k]) for k in ("A", "B", "F", "S"))
    g = di_source["gains"]
    K, L, c = np.asarray(g["K"]), np.asarray(g["observer_gain"]), g["c"]
    adj = np.asarray(di_source["graph"]["adjacency"])
    L1 = (np.diag(adj.sum(1)) - adj)[1:, 1:]
    I3 = np.eye(3)
    ref = np.concatenate(
        [
            np.linalg.eigvals(np.kron(I3, A) + c * np.kron(L1, B @ K)),
            np.linalg.eigvals(np.kron(I3, S) - np.kron(L1, L @ B @ F)),
        ]
    )
    assert sc.error_system_abscissa() == pytest.approx(np.max(ref.real), abs=1e-9)
    # an LQR-style gain with the wrong sign for u = +c K z: check exits 1 naming the mode
    src = copy.deepcopy(di_source)
    src["gains"]["K"] = [[1.0, 1.5]]
    bad = tmp_path / "unstable.toml"
    bad.write_text(fsc.scenario_to_toml(src))
    assert _cli(["scenario", "check", str(bad)]) == 1
    out = capsys.readouterr()
    assert "NOT stable: eigenvalue" in out.out and "UNSTABLE" in out.err


def test_scenario_files_are_utf8_with_or_without_bom(tmp_path):
    text = open(paper_scenario_path(), encoding="utf-8").read()
    text = text.replace('name = "paper"', 'name = "Wäng"')  # one non-ASCII character
    plain = tmp_path / "plain.toml"
    plain.write_bytes(text.encode("utf-8"))
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    a, b = fj.load_scenario(plain), fj.load_scenario(bom)
    assert a.name == b.name == "Wäng" and a.source == b.source


@pytest.mark.parametrize(
    "encoding, match",
    [
        ("utf-16", r"is UTF-16 text \(byte-order mark\); save it as UTF-8"),
        ("utf-16-le", r"looks like UTF-16 text \(no byte-order mark\); save it as UTF-8"),
        ("utf-32", r"is UTF-32 text \(byte-order mark\); save it as UTF-8"),
        ("latin-1", r"is not UTF-8: byte 0xE4 on line 1 .*Latin-1.*; save it as UTF-8"),
    ],
)
def test_other_encodings_are_named_in_one_line(tmp_path, capsys, encoding, match):
    text = "# Wäng et al.\n" + open(paper_scenario_path(), encoding="utf-8").read()
    path = tmp_path / f"s-{encoding}.toml"
    path.write_bytes(text.encode(encoding))
    with pytest.raises(fsc.ScenarioError, match=re.escape(str(path)) + " " + match):
        fj.load_scenario(path)
    assert _cli(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert str(path) in err and "UTF-8" in err
