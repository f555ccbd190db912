"""Parametric time-invariant uncertainty (plant error, exosystem frequency error, a gamma
range) on the batched engine's exponential kernel with per-run matrix functions: the
fixed-step kernel's draws, its vector field and its columns."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax as fj
from formjax.engine import BatchEngine, flatten_state, formation_solution, unflatten_state
from formjax.sampling import _run_ids, _start
from formjax.uncertainty import (
    PerturbedLoops,
    run_inputs,
    runs_batched,
    time_invariant_initial,
    uncertain_columns,
)

# one phase (no warm-up step): a smaller program to compile
OPTS = fj.EngineOptions(horizon=10.0, tail=4.0, warmup=0.0)
RUNS = 32
PLANT = dict(A_scale=0.1, B_scale=0.1, frequency=0.1, gamma=(0.02, 0.05))


def _draws(system, initial, unc, key, n):
    """The per-run loops of the batched route and the fixed-step kernel's realisations."""
    loops = time_invariant_initial(system, initial, unc).graphs
    assert isinstance(loops, PerturbedLoops)
    ids = _run_ids(_start(0), n)
    values = unc.values(fj.paper_example().params)
    mine = jax.jit(jax.vmap(lambda i: loops.sample_run(key, i)[0]))(ids)
    theirs = jax.jit(
        jax.vmap(lambda i: run_inputs(system, initial, values, key, i, OPTS.obs_dt)[1])
    )(ids)
    return mine, theirs


def test_routing_to_the_batched_engine(paper):
    assert fj.Uncertainty(**PLANT).time_invariant
    assert fj.Uncertainty(A_scale=0.1).parametric
    assert not fj.Uncertainty(edge_weights=(0.5, 2.0)).parametric
    for kw in (dict(failure_rate=0.1), dict(process_noise=0.01), dict(u_max=5.0)):
        unc = fj.Uncertainty(A_scale=0.1, **kw)
        assert not unc.time_invariant and not runs_batched(unc, paper.system, OPTS), kw
    assert runs_batched(fj.Uncertainty(**PLANT), paper.system, OPTS)  # "auto": exp (D = 26)
    rk4 = dataclasses.replace(OPTS, integrator="rk4")
    # the RK4 network kernel has no perturbed plant: such a study stays on the fixed step
    assert not runs_batched(fj.Uncertainty(**PLANT), paper.system, rk4)
    assert runs_batched(fj.Uncertainty(edge_weights=(0.5, 2.0)), paper.system, rk4)
    with pytest.raises(ValueError, match="not time-invariant"):
        time_invariant_initial(paper.system, fj.InitialConditions(), fj.Uncertainty(u_max=1.0))


def test_per_run_loops_are_the_uncertain_loops_draws_and_field(paper):
    """The draws bit for bit (Gaussian plant error, edge weights), then
    drift(y) - (M y + g(t) + Phi(y)) at random states: the per-run M (the Jacobian the
    kernel's matrix functions come from), the forcing g = y*' + defect - M y* from the
    kernel's own per-run defect table, Phi = the run's gamma times the nonlinearity."""
    system, params = paper.system, paper.params
    unc = fj.Uncertainty(edge_weights=(0.5, 1.5), **PLANT)
    mine, theirs = _draws(system, fj.InitialConditions(), unc, jax.random.PRNGKey(11), 8)
    for name in ("adjacency", "dA", "dB", "S_true", "gamma"):
        a, b = np.asarray(getattr(mine, name)), np.asarray(getattr(theirs, name))
        np.testing.assert_array_equal(a, b, err_msg=name)
        assert np.unique(a).size >= 8, name  # drawn per run
    assert np.abs(np.asarray(mine.dA)).max() > 0.1  # Gaussian tails
    eng = BatchEngine(system, dataclasses.replace(OPTS, dt=0.25, integrator="exp"))
    tb = jax.jit(lambda p, d: eng.prepare(p, graphs=d))(params, mine)
    M = jax.jit(jax.vmap(lambda d: eng.per_run_linear_form(params, d)[0]))(mine)
    D, r = eng.D, eng.r
    grid = np.asarray(eng._step_grid())  # the times the kernel reads the forcing at
    assert tb.defect_rows.shape == (grid.size, 8, r) and grid[-1] == OPTS.horizon
    assert tb.gamma.shape == (8, 1)
    rng = np.random.default_rng(0)

    @jax.jit
    def residual(b, k, y):
        t = jnp.asarray(grid)[k]
        real = jax.tree_util.tree_map(lambda a: a[b], theirs)
        loop = fj.uncertainty._Loop(system, params, real, real.adjacency)
        lhs = flatten_state(system, loop.drift(t, unflatten_state(system, y)))
        ys, rate = jax.jvp(lambda s: formation_solution(system, params, s), (t,), (1.0,))
        defect = jnp.zeros(D).at[:r].set(tb.defect_rows[k, b])
        g = rate + defect - M[b] @ ys
        phi = jnp.zeros(D).at[:r].set(eng._phi_rows(y[None, :r], tb.gamma[b][None, :])[0])
        return lhs - (M[b] @ y + g + phi), lhs

    n_fine = tb.defect_rows.shape[0]
    for b in (0, 3, 7):
        for k in (0, n_fine // 3, n_fine - 1):
            y = jnp.asarray(rng.normal(size=D))
            res, lhs = residual(b, k, y)
            assert np.max(np.abs(res)) <= 1e-12 * max(1.0, float(np.max(np.abs(lhs)))), (b, k)
    # the runs' linear parts and forcings differ (the plant error enters both)
    assert np.max(np.abs(np.asarray(M[0] - M[1]))) > 1e-3
    assert np.max(np.abs(np.asarray(tb.defect_rows[:, 0] - tb.defect_rows[:, 1]))) > 1e-3


def test_study_equals_the_fixed_step_kernel_on_the_same_runs(paper):
    """The per-run columns of the exponential kernel at its large step (0.25 s) against the
    fixed-step kernel (RK4, 1/160 s) on the same runs and draws (interval plant error).

    Tolerances, relative: 1e-4 on the tail's error metrics (ultimate bounds, per follower
    too, final error, tail growth): the exponential kernel's step choice on this loop
    estimates the ultimate bound's error at 0.25 s below its rtol 1e-5, a follower's
    smaller bound is off by a few times that, and RK4 at 1/160 s is closer to the
    limit (1e-7, by halving its step). 5e-4 on the rest: the control energy and the final
    observer error follow the observer's fast transient and its small decayed value, which
    the tail's rtol does not control (RK4 itself moves them by 1e-5 when halved). The
    draws' columns (gamma, the exosystem's scale) are equal bit for bit."""
    system, params = paper.system, paper.params
    unc = fj.Uncertainty(perturbation="interval", edge_weights=(0.5, 1.5), **PLANT)
    # an explicit step, not checked here (the step choice is the engine's, tested there)
    opts = dataclasses.replace(OPTS, dt=0.25, check_dt=False)
    res = fj.run_study(system, params, runs=RUNS, chunk=RUNS, options=opts, uncertainty=unc)
    assert res.summary["accuracy"]["integrator"] == "exp"
    assert res.options.dt == 0.25
    o_old = dataclasses.replace(OPTS, dt=1 / 160)
    initial = fj.InitialConditions()
    old, _ = uncertain_columns(system, params, o_old, initial, unc, RUNS, 0, 0, RUNS)
    new = res.metrics
    assert set(new) == set(old)
    for k in old:
        a, b = np.asarray(old[k]), np.asarray(new[k])
        assert a.dtype == b.dtype, k
        if k in ("gamma", "frequency_scale", "link_down_fraction", "leader_lost", "run"):
            np.testing.assert_array_equal(b, a, err_msg=k)  # the draws themselves
        elif a.dtype.kind == "f" and k != "settling_time":
            tail = k.startswith(("ultimate_bound", "final_error", "tail_growth", "previous"))
            np.testing.assert_allclose(b, a, rtol=1e-4 if tail else 5e-4, atol=1e-12, err_msg=k)
        else:
            np.testing.assert_array_equal(b, a, err_msg=k)
    assert np.unique(new["gamma"]).size == RUNS and np.unique(new["frequency_scale"]).size > 1
    assert np.all((new["gamma"] >= 0.02) & (new["gamma"] <= 0.05))
