"""Realistic mistakes in the API: each refused before any computation with a typed error
that names the argument (the CLI prints these as one line, tests/test_cli_corpus.py)."""

import math
from fractions import Fraction

import jax
import numpy as np
import pytest

import formjax as fj
from formjax import NonFiniteError, OutOfRangeError, PrecisionError, ShapeError
from formjax.engine import EngineOptions, _candidates, _ratio
from formjax.examples import reproduce_section5
from formjax.scenario import paper_scenario_path
from formjax.simulate import default_tolerances, simulate


@pytest.fixture(scope="module")
def paper():
    return fj.paper_example()


@pytest.fixture(scope="module")
def y0(paper):
    return fj.sample_run(jax.random.PRNGKey(0), 0, paper.system, paper.initial)


@pytest.mark.parametrize("t1", [math.inf, -math.inf, math.nan])
def test_simulate_refuses_a_non_finite_horizon(paper, y0, t1):
    with pytest.raises(NonFiniteError, match=r"`t1` must be finite, got (inf|-inf|nan)"):
        simulate(paper.system, paper.params, y0, t1)
    with pytest.raises(NonFiniteError, match=r"`t0` must be finite"):
        simulate(paper.system, paper.params, y0, 10.0, t0=t1)


def test_simulate_refuses_a_tolerance_the_dtype_cannot_meet(paper, y0):
    with pytest.raises(PrecisionError, match=r"`rtol` = 1e-20 is below what float64 resolves"):
        simulate(paper.system, paper.params, y0, 10.0, rtol=1e-20)
    with pytest.raises(PrecisionError, match=r"`atol` = 1e-17"):
        simulate(paper.system, paper.params, y0, 10.0, atol=1e-17)


def test_default_tolerances_follow_the_dtype():
    eps32 = float(np.finfo(np.float32).eps)
    assert default_tolerances(np.float64) == (1e-8, 1e-8)
    rtol32, atol32 = default_tolerances(np.float32)
    assert rtol32 == atol32 == pytest.approx(64 * eps32)


def test_K_of_the_wrong_shape_is_named_by_simulate_and_run_study(paper, y0):
    bad = paper.params._replace(K=np.asarray(paper.params.K).T)
    match = r"`params\.K` must have shape \(m, n\) = \(1, 2\), got \(2, 1\)"
    with pytest.raises(ShapeError, match=match):
        simulate(paper.system, bad, y0, 10.0)
    with pytest.raises(ShapeError, match=match):
        fj.run_study(paper.system, bad, runs=8)


def test_seed_beyond_64_bits_is_refused_by_paper_and_run_study(paper):
    seed = 2**70
    match = r"`seed` = 1180591620717411303424 is out of range: it must be in -2\^63"
    with pytest.raises(OutOfRangeError, match=match):
        reproduce_section5(seed=seed, horizon=1.0, tail=0.5)
    with pytest.raises(OutOfRangeError, match=match):
        fj.run_study(paper.system, paper.params, runs=8, seed=seed)
    with pytest.raises(OutOfRangeError, match=r"`seed` must be an integer, got float 1\.5"):
        reproduce_section5(seed=1.5)


def test_cli_bounds_match_the_library():
    from formjax import _checks, tuning
    from formjax.cli import _args, tune

    assert _args.SEED_MAX == _checks.SEED_MAX == 2**63 - 1
    assert tune.MAX_LR == tuning.MAX_LEARNING_RATE


def test_tune_refuses_a_learning_rate_that_overflows(paper):
    objective = fj.CertifiedObjective(paper.system, gamma=0.005)
    x0 = fj.DesignPoint(6.0, 0.03, 400.0, 1e-2)
    with pytest.raises(OutOfRangeError, match=r"`learning_rate` = 1e\+06 is too large"):
        fj.tune(objective, x0, steps=1, learning_rate=1e6)


def test_tune_rejects_an_overflowing_step_instead_of_crashing(paper):
    """A custom optimizer whose step overflows exp(z): the candidate is rejected, named."""
    import optax

    objective = fj.CertifiedObjective(paper.system, gamma=0.005)
    x0 = fj.DesignPoint(6.0, 0.03, 400.0, 1e-2)
    res = fj.tune(objective, x0, steps=1, optimizer=optax.sgd(1e6), max_backtracks=1, max_stalls=1)
    assert res.history[-1]["accepted"] is False
    assert "the step overflows the design scalars" in res.stopped
    assert res.best == x0


def test_every_candidate_step_and_its_warmup_step_are_valid():
    """Short horizon, large budget: the candidates go down to obs_dt / 2^k and their
    start-up steps to obs_dt / (5 2^k); each must be a step the engine accepts, so that a
    stiff loop ends in the step choice's own verdict, not in a complaint about a step the
    user never gave."""
    o = EngineOptions(horizon=10.0, tail=5.0, max_steps=10_000_000, integrator="exp")
    cands = _candidates(o, None, None)
    assert min(cands) < o.obs_dt / 4096
    for h in cands:
        for step in (h, o._warmup_step(h), o._valid_step_at_most(h / 2)):
            o._step_layout(step, "exp")  # raises on an invalid step
    assert _ratio(o.obs_dt / 5120, o.obs_dt) == Fraction(1, 5120)
    with pytest.raises(ValueError, match=r"`dt` = 0\.013 must be obs_dt / k or k obs_dt"):
        o._step_layout(0.013, "exp")


def test_scenario_refuses_an_object_field_given_a_number():
    src = fj.load_scenario(paper_scenario_path()).source
    src = {**src, "initial": {**src.get("initial", {}), "graphs": 2.0}}
    with pytest.raises(
        fj.ScenarioError,
        match=r"`initial\.graphs`: takes a RandomDigraph object.*`uncertainty\.random_topology`",
    ):
        fj.load_scenario(src)
    for key in ("seed", "runs"):
        with pytest.raises(fj.ScenarioError, match=rf"`{key}`: must be at most 2\^63 - 1"):
            fj.load_scenario({**src, "initial": {}, key: 2**64})


def test_step_choice_keeps_a_float64_tolerance():
    """The round-off floor of the step choice applies to float32 only (tests/test_x64.py)."""
    from formjax.engine import step_rtol

    assert step_rtol(1e-12) == (1e-12, "")
    assert step_rtol(1e-5) == (1e-5, "")
