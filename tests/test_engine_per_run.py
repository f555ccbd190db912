"""The exponential kernel with per-run graphs: each run's matrix functions in the program.

References: the shared-table path given the same graph in every run, a scipy DOP853 solve
of the system's own vector field on each run's graph, and a digest of a small nominal
study's columns computed before per-run tables existed (the shared path is unchanged).
"""

import hashlib
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
from test_default_compiler import run_at_default_level

import formjax
from formjax.engine import (
    EXP_PER_RUN_MAX_STATE,
    BatchEngine,
    EngineOptions,
    _pilot_bounds,
    flatten_state,
    formation_solution,
    linear_form,
    state_size,
    unflatten_state,
)
from formjax.metrics import metrics_from_samples, observation_grid
from formjax.sampling import InitialConditions, RandomDigraph, graph_key

#: sha256 of the RawMetrics of :func:`_nominal_block` computed by the shared-table kernel
#: before the per-run path was added (XLA:CPU at its default optimisation level, float64;
#: the suite's own level, tests/conftest.py, moves these bits at round-off)
NOMINAL_DIGEST = "42887abc75a72f564225d01ebe7ba41fbc2bb32b64c29ad67d57e3a6f8148db9"


@pytest.fixture(scope="module")
def paper():
    return formjax.paper_example()


def _states(system, n, seed=3):
    key = jax.random.PRNGKey(seed)
    dist = InitialConditions()
    return jax.vmap(
        lambda i: flatten_state(system, dist.sample(jax.random.fold_in(key, i), system))
    )(jnp.arange(n)).T


def _graphs(n, seed=3):
    fam = RandomDigraph(4, mean_in_degree=2)
    key = jax.random.PRNGKey(seed)
    adj, ok = jax.vmap(lambda i: fam.sample(graph_key(key, i)))(jnp.arange(n))
    assert bool(jnp.all(ok))
    return adj


def _nominal_block(paper):
    opts = EngineOptions(horizon=4.0, tail=2.0, warmup=1.0, dt=0.25, integrator="exp")
    raw = jax.jit(BatchEngine(paper.system, opts).run)(paper.params, _states(paper.system, 12))
    h = hashlib.sha256()
    for name, a in raw._asdict().items():
        if a is not None:
            h.update(name.encode())
            h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()


def _at_default_level(expression: str):
    """``expression`` (of this module's names) evaluated in a subprocess compiling at XLA's
    default optimisation level, returned through JSON."""
    tests = pathlib.Path(__file__).resolve().parent
    script = (
        "import json, sys, jax; jax.config.update('jax_enable_x64', True); "
        f"sys.path.insert(0, {str(tests)!r}); "
        "import test_engine_per_run as m; "
        f"print(json.dumps(eval({expression!r}, vars(m))))"
    )
    return json.loads(run_at_default_level(script).splitlines()[-1])


def test_nominal_path_is_bitwise_unchanged():
    """At the default compiler level, the one the digest was taken at."""
    assert _at_default_level("_nominal_block(formjax.paper_example())") == NOMINAL_DIGEST


def test_formation_trajectory_solves_the_affine_loop_for_any_graph(paper):
    """y*(t) = (0, d(t), 0, 0): y*' = M y* + g(t) on random graphs (the particular solution
    of the per-run path), at random times."""
    system, params = paper.system, paper.params
    p0 = params._replace(gamma=0.0)

    def residual(adj, t):
        y, rate = jax.jvp(lambda t: formation_solution(system, params, t), (t,), (1.0,))
        p = p0._replace(graph=adj)
        f = flatten_state(system, system.vector_field(t, unflatten_state(system, y), p))
        return f - rate

    adj = _graphs(4)
    t = jnp.asarray([0.0, 0.37, 11.2, 47.9])
    res = jax.jit(jax.vmap(residual))(adj, t)
    np.testing.assert_allclose(res, 0.0, rtol=0, atol=1e-13)


def test_per_run_tables_with_one_graph_equal_the_shared_path(paper):
    """The same graph in every run: the per-run path equals the shared-table path to
    round-off (both integrate the linear part exactly; with the exact dense output inside
    the steps, Hermite output would interpolate their two particular solutions, which
    differ, at its own error). And a run's tables and result do not depend on the other
    runs of its block (bitwise)."""
    opts = EngineOptions(
        horizon=4.0, tail=1.0, warmup=2.0, dt=0.25, integrator="exp", dense_output="exact"
    )
    eng = jax.jit(BatchEngine(paper.system, opts).run)
    Y0 = _states(paper.system, 8)
    nominal = jnp.broadcast_to(jnp.asarray(paper.system.adjacency, float), (8, 5, 5))
    shared, per_run = (eng(paper.params, Y0, g) for g in (None, nominal))
    for name, a in shared._asdict().items():
        if a is not None and name != "finite":
            b = np.asarray(getattr(per_run, name))
            scale = np.max(np.abs(a))
            np.testing.assert_allclose(b, a, rtol=1e-11, atol=1e-11 * scale, err_msg=name)
    np.testing.assert_allclose(per_run.ultimate_bound, shared.ultimate_bound, rtol=1e-11)
    assert np.all(np.asarray(per_run.finite))
    # runs 0..3 again, beside four other runs on random graphs: the same program
    mixed = eng(
        paper.params,
        jnp.concatenate([Y0[:, :4], _states(paper.system, 4, seed=9)], axis=1),
        jnp.concatenate([nominal[:4], _graphs(4, seed=9)], axis=0),
    )
    for name, a in per_run._asdict().items():
        if a is not None:
            b = np.asarray(getattr(mixed, name))
            np.testing.assert_array_equal(b[..., :4], np.asarray(a)[..., :4], err_msg=name)
    assert not np.array_equal(np.asarray(mixed.ultimate_bound)[4:], shared.ultimate_bound[4:])


def _dop853_bounds(system, params, adj, y0, horizon, tail):
    p = params._replace(graph=adj)
    f = jax.jit(
        lambda t, y: flatten_state(system, system.vector_field(t, unflatten_state(system, y), p))
    )
    t = observation_grid(horizon, 0.05)
    sol = scipy.integrate.solve_ivp(
        lambda t, y: np.asarray(f(t, y)),
        (0.0, horizon),
        np.asarray(y0),
        method="DOP853",
        t_eval=t,
        rtol=1e-11,
        atol=1e-11,
    )
    assert sol.success
    states = [unflatten_state(system, jnp.asarray(y)) for y in sol.y.T]
    e = np.stack(
        [np.asarray(system.formation_error(ti, s, p)) for ti, s in zip(t, states, strict=True)]
    )
    w = np.stack(
        [np.asarray(system.observer_error(ti, s, p)) for ti, s in zip(t, states, strict=True)]
    )
    u = np.stack(
        [np.asarray(system.control_input(ti, s, p)) for ti, s in zip(t, states, strict=True)]
    )
    return metrics_from_samples(t, e, w, u, horizon=horizon, tail=tail)


def test_auto_chooses_exp_for_per_run_graphs_and_the_step_is_right(paper):
    """ "auto" takes the exponential kernel for per-run random digraphs, the step choice
    validates it on the pilot runs' own graphs, and the chosen step's bounds agree with
    DOP853 (rtol 1e-11) on each run's graph to the accuracy target (a loose one, so that
    the choice stops at the first candidates)."""
    system, params = paper.system, paper.params
    assert state_size(system) <= EXP_PER_RUN_MAX_STATE
    horizon, tail, rtol = 6.0, 2.0, 1e-3
    initial = InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2))
    o = EngineOptions(horizon=horizon, tail=tail, warmup=2.0, pilot_runs=8, rtol=rtol)
    o = o.resolve(system, params, initial=initial, seed=1)
    assert o.integrator == "exp" and o.accuracy.met, o.accuracy
    Y0, adj = _states(system, 8, seed=7), _graphs(8, seed=7)
    # the pilot's own compiled program at the chosen step (its bound and flag)
    ub, ok = _pilot_bounds(system, params, o, o.dt, Y0, adj)
    assert ok.all()
    for i in range(3):
        ref = _dop853_bounds(system, params, adj[i], Y0[:, i], horizon, tail)
        assert ub[i] == pytest.approx(ref["ultimate_bound"], rel=rtol), (i, o.dt)


def test_integrator_choice_and_table_errors(paper):
    o = EngineOptions()
    assert o.integrator_for(paper.system, per_run_graph=True) == "exp"
    assert EngineOptions(integrator="rk4").integrator_for(paper.system, True) == "rk4"
    eng = BatchEngine(paper.system, EngineOptions(horizon=2.0, tail=1.0, dt=0.25))
    tb = jax.eval_shape(eng.prepare, paper.params)
    Y0, adj = _states(paper.system, 8), _graphs(8)
    with pytest.raises(ValueError, match="`tables` are one study's matrix functions"):
        eng.run(paper.params, Y0, adj, tables=tb)


def _sub_block_mismatches() -> list[str]:
    """The RawMetrics fields in which a block of 20 per-run graphs integrated in sub-blocks
    (three of 8, the last padded) differs from one block, bit for bit."""
    import formjax.engine as engine

    paper = formjax.paper_example()
    opts = EngineOptions(horizon=1.0, tail=0.5, warmup=0.5, dt=0.25, integrator="exp")
    eng = BatchEngine(paper.system, opts)
    Y0, adj = _states(paper.system, 20, seed=4), _graphs(20, seed=4)
    whole = jax.jit(eng.run)(paper.params, Y0, adj)
    saved, engine.PER_RUN_BLOCK = engine.PER_RUN_BLOCK, 8
    try:
        split = jax.jit(eng.run)(paper.params, Y0, adj)
    finally:
        engine.PER_RUN_BLOCK = saved
    return [
        name
        for name, a in whole._asdict().items()
        if a is not None and not np.array_equal(getattr(split, name), a)
    ]


def test_per_run_blocks_do_not_change_a_run():
    """Every run bitwise as in one block, at XLA's default level (the one users run; without
    backend optimisation, the suite's level, a few runs move by one ulp on some CPUs)."""
    assert _at_default_level("_sub_block_mismatches()") == []


def test_per_run_phi_functions_match_scipy(paper):
    """phi_0..3(tau M) of a random graph's M (the per-run scaling and column restriction)
    against scipy's expm of the block matrix that holds them."""
    import scipy.linalg

    from formjax.engine import _phi_functions_at

    adj = _graphs(1, seed=2)[0]
    M = np.asarray(linear_form(paper.system, paper.params._replace(graph=adj)).M)
    D, r = M.shape[0], 10
    got = jax.jit(lambda M: _phi_functions_at(M, [0.025, 0.125], cols=r))(jnp.asarray(M))
    for tau, phis in zip((0.025, 0.125), got, strict=True):
        big = np.zeros((4 * D, 4 * D))
        big[:D, :D] = tau * M
        for k in range(3):
            big[k * D : (k + 1) * D, (k + 1) * D : (k + 2) * D] = np.eye(D)
        ex = scipy.linalg.expm(big)
        refs = [ex[:D, :D]] + [ex[:D, k * D : (k + 1) * D][:, :r] for k in (1, 2, 3)]
        for k, (a, b) in enumerate(zip(phis, refs, strict=True)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.max(np.abs(b)), err_msg=k)
