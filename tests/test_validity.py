"""Validity travels with the result: growing and leaderless runs are flagged and kept out
of the statistics, the checks behind a number (stability, Lipschitz, accuracy) are fields
of summary.json and of the design JSON, and the engine options a file and the CLI accept
are the same."""

import json
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax as fj
from formjax import scenario as fsc
from formjax.engine import StepSizeError
from formjax.metrics import metrics_from_samples, observation_grid
from formjax.scenario import paper_scenario_path
from formjax.simulate import simulate
from formjax.uncertainty import resolve_options

# a short study with an explicit, unchecked step: about the flags, not the accuracy
FAST = dict(dt=0.25, check_dt=False)


def _cli(argv):
    from formjax.cli import main

    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith(("error", "formjax"))]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _unstable_loop():
    """The paper's example with A = [[-1, 1], [1, 0]] and c = 0: the formation error grows
    at the rate of A's unstable eigenvalue (1 + sqrt 5) / 2 - 1 = 0.618 1/s."""
    ex = fj.paper_example(a_row2="one")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fj.UnstableLoopWarning)
        params = ex.system.make_params(0.0, ex.params.K, ex.params.observer_gain)
    return ex, params


# --- the growth and two-sided settled tests, on closed-form trajectories ---------------------


def _samples(norm, horizon, tail):
    """Metrics of a run whose ||e(t)|| is ``norm(t)`` (one follower, n = 1)."""
    t = observation_grid(horizon)
    e = norm(t)[:, None, None]
    zero = np.zeros_like(e)
    return metrics_from_samples(t, e, zero, zero, horizon=horizon, tail=tail)


@pytest.mark.parametrize("rate", [0.02, 0.05, 0.2])
def test_exponential_growth_is_measured_and_flagged_above_the_threshold(rate):
    horizon, tail = 20.0, 10.0
    m = _samples(lambda t: np.exp(rate * t), horizon, tail)
    # the max over each half of the tail is its last point: the ratio is exp(rate * tail / 2)
    assert m["tail_growth"] == pytest.approx(math.exp(rate * tail / 2), rel=1e-12)
    threshold = math.log(2.0) / tail  # growth_factor 2 per tail length
    assert m["growing"] == (rate > threshold)
    assert not m["settled"] and not m["failed"]


def test_two_sided_settled_test():
    horizon, tail = 40.0, 10.0  # the window before the tail is [20, 30) s
    steady = _samples(lambda t: 1.0 + 0.5 * np.exp(-t) + 0.1 * np.sin(3 * t) ** 2, horizon, tail)
    assert steady["settled"] and not steady["growing"]
    # rising 10 % from the window before the tail to the tail: neither settled nor growing
    rising = _samples(lambda t: 1.0 + 0.01 * t, horizon, tail)
    assert rising["ultimate_bound"] > 1.05 * rising["previous_window_max"]
    assert not rising["settled"] and not rising["growing"]
    # still shrinking
    shrinking = _samples(lambda t: np.exp(-0.1 * t), horizon, tail)
    assert not shrinking["settled"] and not shrinking["growing"]
    # a burst: the tail's maximum is far above the window before, but not growing within it
    burst = _samples(lambda t: 1.0 + 10.0 * np.exp(-((t - 31.5) ** 2)), horizon, tail)
    assert burst["ultimate_bound"] > 2 * burst["previous_window_max"]
    assert burst["tail_growth"] < 1 and not burst["growing"] and not burst["settled"]


def test_growth_factor_is_validated():
    with pytest.raises(ValueError, match="`growth_factor` must be a finite number > 1"):
        fj.EngineOptions(growth_factor=1.0)


# --- the unstable loop over a short horizon ----------------------------------------------------


def test_unstable_loop_is_flagged_in_the_summary_and_kept_out_of_the_quantiles(tmp_path):
    ex, params = _unstable_loop()
    opts = fj.EngineOptions(horizon=10.0, tail=2.0, **FAST)
    res = fj.run_study(ex.system, params, runs=8, options=opts, out=tmp_path / "s")
    m, s = res.metrics, res.summary
    # nothing diverged past divergence_bound: the runs look valid without the flag
    assert not m["failed"].any() and (m["ultimate_bound"] > 100).all()
    assert m["growing"].all() and not m["settled"].any()
    # reference: the growth within the tail is that of the unstable mode, exp(0.618 * 1 s)
    lam = (1 + math.sqrt(5)) / 2 - 1
    np.testing.assert_allclose(m["tail_growth"], math.exp(lam * 1.0), rtol=1e-3)
    on_disk = json.loads((tmp_path / "s" / "summary.json").read_text())
    for summ in (s, on_disk):
        assert summ["failures"] == 0 and summ["growing"] == 8 and summ["excluded"] == 8
        assert summ["metrics"]["ultimate_bound"] is None  # no quantile of growing runs
        assert "excluded" in summ["note"]
        es = summ["validity"]["error_system"]
        assert es["stable"] is False and es["max_real"] == pytest.approx(lam, rel=1e-9)
        assert any("UNSTABLE" in p for p in summ["validity"]["problems"])
    assert res.ok.sum() == 0


def test_healthy_study_validity_block(paper):
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, **FAST)
    res = fj.run_study(paper.system, paper.params, runs=8, options=opts, certified_bound=10.0)
    v = res.summary["validity"]
    assert v["error_system"]["stable"] is True and v["lipschitz"]["ok"] is True
    assert v["accuracy"]["met"] is None  # an unchecked explicit dt: not estimated
    assert v["certified"] is True and v["problems"] == []
    assert res.summary["growing"] == 0 and res.summary["excluded"] == 0


def test_lipschitz_violation_is_in_the_summary_and_uncertifies(paper):
    """A nonlinearity declared Lipschitz 1 (the model's convention) but sampled at 5."""
    with pytest.warns(fj.LipschitzWarning, match="above the declared gamma"):
        model = fj.AgentModel(
            A=paper.system.A,
            B=paper.system.B,
            F=paper.system.F,
            S=paper.system.S,
            nonlinearity=lambda x: jnp.sin(5.0 * x),
            gamma=0.03,
        )
    assert model.lipschitz_estimate == pytest.approx(5.0, rel=1e-3)
    system = fj.FormationSystem(model, paper.system.graph, paper.system.formation)
    params = system.make_params(paper.params.c, paper.params.K, paper.params.observer_gain)
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, **FAST)
    res = fj.run_study(system, params, runs=8, options=opts, certified_bound=10.0)
    v = res.summary["validity"]
    assert v["lipschitz"]["ok"] is False and v["lipschitz"]["sampled"] > 4.9
    assert v["certified"] is False
    assert any("Lipschitz constant of the nonlinearity is 5" in p for p in v["problems"])


# --- the design JSON ---------------------------------------------------------------------------


def _scenario_file(tmp_path, **model):
    src = fsc.load_scenario(paper_scenario_path()).source
    src = json.loads(json.dumps(src))
    src["model"].update(model)
    path = tmp_path / "s.toml"
    path.write_text(fsc.scenario_to_toml(src))
    return path


def test_synthesize_json_carries_the_lipschitz_verdict(tmp_path, capsys):
    # sinh is declared Lipschitz 1 but is far steeper on the sampled box
    path = _scenario_file(tmp_path, nonlinearity="jax.numpy:sinh", lipschitz=1.0)
    out = tmp_path / "d.json"
    argv = ["synthesize", "--scenario", str(path), "--kappa", "1", "--p1", "10", "--json"]
    with pytest.warns(fj.LipschitzWarning):
        status = _cli([*argv, str(out)])
    text = capsys.readouterr().out
    rep = json.loads(out.read_text())
    pub = rep["published_certificate"]
    assert pub["validity"]["lipschitz"]["ok"] is False and pub["certified"] is False
    assert "NOT CERTIFIED: published_certificate:" in text
    if status == 0:  # the Theorem 1 design at this point, when feasible, is uncertified too
        assert rep["design"]["certified"] is False


def test_synthesize_simulate_claims_nothing_inside_an_infinite_bound(tmp_path, capsys):
    out = tmp_path / "d.json"
    # gamma = 1: no certificate for the published gains (nor a design at this point), and a
    # step choice of four candidates (gamma = 5 needs six compiled pilot programs)
    argv = ["synthesize", "--gamma", "1", "--kappa", "1", "--p1", "10", "--simulate", "8"]
    argv += ["--horizon", "2", "--window", "1", "--json", str(out)]
    _cli(argv)
    rep = json.loads(out.read_text())
    pub = rep["published_certificate"]
    assert pub["ok"] is False and pub["certified"] is False
    sim = pub["simulation"]
    assert sim["bound"] is None  # inf, written as null
    assert sim["inside_bound_tail"] is None and sim["inside_bound_whole_run"] is None
    assert "no run is claimed inside" in sim["note"]
    assert "no certificate, so no run is claimed inside a bound" in capsys.readouterr().out


# --- one validator for the engine options --------------------------------------------------------


def _engine_file(tmp_path, engine):
    src = fsc.load_scenario(paper_scenario_path()).source
    src = json.loads(json.dumps(src))
    src["engine"] = engine
    path = tmp_path / "e.toml"
    path.write_text(fsc.scenario_to_toml(src))
    return path


def test_tail_equal_to_horizon_is_refused_from_the_file_the_cli_and_the_api(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"`tail` = 10.0 s must be < `horizon` = 10.0 s"):
        fj.EngineOptions(horizon=10.0, tail=10.0)
    path = _engine_file(tmp_path, {"horizon": 10.0, "tail": 10.0})
    assert _cli(["scenario", "check", str(path)]) == 2
    _one_line_error(capsys, "engine.tail", "must be < `horizon`")
    out = tmp_path / "mc"
    argv = ["montecarlo", "--scenario", str(path), "--runs", "8", "--out", str(out), "--quiet"]
    assert _cli(argv) == 2
    _one_line_error(capsys, "engine.tail")
    assert not (out / "summary.json").exists()
    argv = ["montecarlo", "--horizon", "10", "--tail", "10", "--out", str(tmp_path / "m2")]
    assert _cli(argv) == 2
    _one_line_error(capsys, "--tail")


def test_max_steps_is_honoured(tmp_path, capsys, paper):
    with pytest.raises(ValueError, match=r"`max_steps` = 1 allows no step"):
        fj.EngineOptions(max_steps=1)
    path = _engine_file(tmp_path, {"max_steps": 1})
    assert _cli(["scenario", "check", str(path)]) == 2
    _one_line_error(capsys, "engine.max_steps", "allows no step")
    # an explicit dt is held to it when the options are resolved, before any pilot
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, dt=0.25, max_steps=4)
    with pytest.raises(StepSizeError, match=r"needs 8 steps per run .* `max_steps` = 4"):
        opts.resolve(paper.system, paper.params)
    # the exponential integrator's long steps count too: 0.5 s needs 4 steps, and the step
    # choice needs a second candidate to compare it with
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, max_steps=4)
    with pytest.raises(StepSizeError, match=r"`max_steps` = 4 allows no step"):
        opts.resolve(paper.system, paper.params)


# --- the true exosystem ------------------------------------------------------------------------


def test_growing_true_exosystem_is_refused(tmp_path, capsys, paper):
    growing = [[0.05, -0.1], [0.1, 0.05]]  # eigenvalues 0.05 +- 0.1i
    p = paper.params
    with pytest.raises(fj.ExosystemAssumptionError, match=r"Assumption 1 fails for `S_true`"):
        paper.system.make_params(p.c, p.K, p.observer_gain, S_true=growing)
    # a decaying disturbance stays bounded: accepted
    paper.system.make_params(p.c, p.K, p.observer_gain, S_true=[[-0.05, -0.1], [0.1, -0.05]])
    bad = p._replace(S_true=np.asarray(growing))
    with pytest.raises(fj.ExosystemAssumptionError, match=r"`params.S_true`.* grows"):
        fj.run_study(paper.system, bad, runs=8, options=fj.EngineOptions(horizon=2.0, tail=1.0))
    with pytest.raises(fj.ExosystemAssumptionError, match=r"`params.S_true`"):
        simulate(paper.system, bad, fj.sample_run(jax.random.PRNGKey(0), 0, paper.system), 1.0)
    path = _scenario_file(tmp_path, S_true=growing)
    assert _cli(["scenario", "check", str(path)]) == 2
    _one_line_error(capsys, "model.S_true", "Assumption 1")


# --- the uncertain kernel ------------------------------------------------------------------------


def test_leader_lost_for_good_is_flagged_and_excluded(paper):
    unc = fj.Uncertainty(failure_rate=1000.0, recovery_rate=1e-6)
    opts = fj.EngineOptions(horizon=4.0, tail=2.0, check_dt=False)  # the stability rule
    res = fj.run_study(paper.system, paper.params, runs=8, options=opts, uncertainty=unc)
    m, s = res.metrics, res.summary
    assert m["leader_lost"].all() and (m["leader_unheard_tail"] == 1.0).all()
    assert not m["settled"].any()
    assert s["leader_lost"] == 8 and s["excluded"] == 8 and s["failures"] == 0
    assert s["metrics"]["ultimate_bound"] is None
    # without failures nobody loses the leader
    calm = fj.run_study(
        paper.system, paper.params, runs=8, options=opts, uncertainty=fj.Uncertainty()
    )
    assert not calm.metrics["leader_lost"].any() and calm.summary["leader_lost"] == 0
    assert calm.summary["metrics"]["ultimate_bound"]["n"] == 8


def test_uncertain_step_used_is_the_step_checked(paper):
    unc = fj.Uncertainty(process_noise=0.5, rtol=1e-12)  # a tolerance no step meets
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, pilot_runs=8)
    with pytest.warns(fj.AccuracyWarning, match="misses rtol"):
        got = resolve_options(opts, paper.system, paper.params, unc, max_halvings=1)
    acc = got.accuracy
    assert len(acc.tried) == 2 and acc.tried[1][0] == acc.tried[0][0] / 2
    assert got.dt == acc.dt == acc.tried[-1][0]  # no halving after the last check
    assert acc.estimated_error == acc.tried[-1][1] and acc.met is False


def test_pilot_without_spanning_trees_names_the_cause(paper):
    graphs = fj.RandomDigraph(n_followers=4, mean_in_degree=0.01, max_tries=1)
    initial = fj.InitialConditions(graphs=graphs)
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, pilot_runs=8)
    with pytest.warns(fj.AccuracyWarning, match=r"spanning tree rooted at the leader"):
        got = resolve_options(opts, paper.system, paper.params, fj.Uncertainty(), initial=initial)
    acc = got.accuracy
    assert math.isnan(acc.estimated_error) and acc.met is None
    assert "Assumption 4" in acc.note and len(acc.tried) == 1


def test_growing_runs_of_the_uncertain_kernel_are_flagged():
    """The same flags on the uncertain kernel's path (a plant perturbation that makes the
    loop unstable is the usual case; here the unstable loop itself, so every run grows)."""
    ex, params = _unstable_loop()
    opts = fj.EngineOptions(horizon=10.0, tail=2.0, check_dt=False)
    # a saturation that never acts keeps the loop nominal but needs the fixed-step kernel
    # (Uncertainty() alone is time-invariant: the batched engine's path)
    unc = fj.Uncertainty(u_max=1e12)
    res = fj.run_study(ex.system, params, runs=8, options=opts, uncertainty=unc)
    m, s = res.metrics, res.summary
    assert not m["failed"].any() and m["growing"].all() and not m["settled"].any()
    lam = (1 + math.sqrt(5)) / 2 - 1
    np.testing.assert_allclose(m["tail_growth"], math.exp(lam * 1.0), rtol=1e-3)
    assert s["growing"] == 8 and s["excluded"] == 8 and s["leader_lost"] == 0
    assert s["validity"]["error_system"]["stable"] is False
