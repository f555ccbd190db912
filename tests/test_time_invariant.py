"""Time-invariant uncertain studies (edge weights, random topologies, nothing switching)
run on the batched engine's per-run graphs: the same runs as the fixed-step kernel."""

import dataclasses

import jax
import numpy as np
import pytest

import formjax as fj
from formjax.sampling import _run_ids, _start
from formjax.uncertainty import (
    WeightedGraphs,
    run_inputs,
    time_invariant_initial,
    uncertain_columns,
)

OPTS = fj.EngineOptions(horizon=6.0, tail=2.0)
RUNS = 16


def test_what_is_time_invariant():
    # a fixed loop per run: weights, plant, exosystem and gamma draws (the parametric ones
    # are tests/test_parametric_exp.py's); switching, noise and saturation are not
    for kw in (
        {},
        dict(edge_weights=(0.5, 2.0)),
        dict(A_scale=0.1),
        dict(B_scale=0.1),
        dict(frequency=0.1),
        dict(gamma=(0.01, 0.02)),
    ):
        assert fj.Uncertainty(**kw).time_invariant, kw
    for kw in (
        dict(failure_rate=0.1),
        dict(process_noise=0.01),
        dict(measurement_noise=0.01),
        dict(u_max=5.0),
    ):
        assert not fj.Uncertainty(**kw).time_invariant, kw
    with pytest.raises(ValueError, match="not time-invariant"):
        time_invariant_initial(None, fj.InitialConditions(), fj.Uncertainty(failure_rate=0.1))


@pytest.mark.parametrize("graphs", [None, fj.RandomDigraph(4, mean_in_degree=2)])
def test_weights_are_those_of_the_fixed_step_kernel_bit_for_bit(paper, graphs):
    unc = fj.Uncertainty(edge_weights=(0.5, 1.5))
    initial = fj.InitialConditions(graphs=graphs)
    wg = time_invariant_initial(paper.system, initial, unc).graphs
    assert isinstance(wg, WeightedGraphs)
    key = jax.random.PRNGKey(7)
    ids = _run_ids(_start(0), 8)
    values = unc.values(paper.params)
    mine = jax.jit(jax.vmap(lambda i: wg.sample_run(key, i)[0]))(ids)
    theirs = jax.jit(
        jax.vmap(
            lambda i: run_inputs(paper.system, initial, values, key, i, OPTS.obs_dt)[1].adjacency
        )
    )(ids)
    np.testing.assert_array_equal(np.asarray(mine), np.asarray(theirs))
    w = np.asarray(mine)[np.asarray(mine) > 0]
    assert w.min() >= 0.5 and w.max() <= 1.5 and np.unique(w).size > 8  # weighted, varied


def test_study_equals_the_fixed_step_kernel_on_the_same_runs(paper):
    initial = fj.InitialConditions(graphs=fj.RandomDigraph(4, mean_in_degree=2))
    unc = fj.Uncertainty(edge_weights=(0.5, 1.5))
    # an explicit step, checked on the pilot by step doubling (two compiled pilots)
    opts = dataclasses.replace(OPTS, dt=0.05)
    res = fj.run_study(
        paper.system, paper.params, runs=RUNS, options=opts, initial=initial, uncertainty=unc
    )
    acc = res.summary["accuracy"]  # the exponential kernel at a step RK4 cannot take here
    assert acc["integrator"] == "exp" and acc["estimated_error"] < 1e-5
    # the fixed-step kernel at a step its own check accepts on these graphs (RK4, 1/160 s)
    o_old = dataclasses.replace(OPTS, dt=1 / 160)
    old, _ = uncertain_columns(paper.system, paper.params, o_old, initial, unc, RUNS, 0, 0, RUNS)
    new = res.metrics
    assert set(new) == set(old)
    for k in old:
        a, b = np.asarray(old[k]), np.asarray(new[k])
        assert a.dtype == b.dtype, k
        if a.dtype.kind == "f" and k not in ("settling_time",):
            # the fixed-step kernel's step check is at rtol 1e-3; both are far better here
            np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-12, err_msg=k)
        else:
            np.testing.assert_array_equal(b, a, err_msg=k)
    assert np.unique(new["graph_edges"]).size > 1  # a graph of its own per run
    # the manifest records what the user asked for
    assert res.summary["count"] == RUNS
