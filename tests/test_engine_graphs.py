"""The graph as traced data: per-run random digraphs, Assumption 4 per draw, large networks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax
from formjax.dynamics import EdgeWeights, FormationSystem
from formjax.engine import EngineOptions, flatten_state, unflatten_state
from formjax.examples import paper_formation, paper_model
from formjax.graph import random_spanning_digraph
from formjax.metrics import metrics_from_samples, observation_grid
from formjax.montecarlo import run_study
from formjax.sampling import InitialConditions, RandomDigraph, graph_key, has_spanning_tree


def _system(n_followers, seed=0, extra=None):
    graph = random_spanning_digraph(
        n_followers, extra_edge_prob=extra if extra is not None else 2.0 / n_followers, seed=seed
    )
    return FormationSystem(paper_model(), graph, paper_formation(n_followers))


def _params(system):
    ex = formjax.paper_example()
    return system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)


def test_traced_spanning_tree_check_matches_graph_class():
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = (rng.random((7, 7)) < 0.25).astype(float)
        np.fill_diagonal(a, 0.0)
        a[0] = 0.0
        try:
            formjax.Graph(a)
            expected = True
        except formjax.SpanningTreeError:
            expected = False
        assert bool(jax.jit(has_spanning_tree)(a)) == expected


def test_graph_as_data_gives_the_nominal_vector_field(key):
    """Dense adjacency, edge list and the nominal L1/L2 give the same closed loop."""
    system = _system(9, seed=2)
    p = _params(system)
    y = formjax.sample_run(key, 0, system)
    ref = flatten_state(system, system.vector_field(0.3, y, p))
    adj = np.asarray(system.adjacency)
    rec, snd = np.nonzero(adj)
    for g in (jnp.asarray(adj), EdgeWeights(rec, snd, jnp.asarray(adj[rec, snd]))):
        got = flatten_state(system, system.vector_field(0.3, y, p._replace(graph=g)))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-11)


def test_network_kernel_blocks_reproduce_the_vector_field(key):
    """The RK4 network kernel's per-agent blocks (derivatives of the vector field) and its
    runs-last layout give the system's own field and outputs, for an edge list as data and
    for per-run graphs (every ordered pair, per-run weights)."""
    from formjax.network_kernel import NetworkRK4

    system = _system(9, seed=2)
    p = _params(system)._replace(gamma=jnp.asarray(7.0))
    X = jnp.stack([flatten_state(system, formjax.sample_run(key, i, system)) for i in range(3)])
    adj = np.asarray(system.adjacency)
    rng = np.random.default_rng(0)
    per_run = adj * (rng.random((3, *adj.shape)) < 0.8)
    rec, snd = np.nonzero(adj)
    edges = p._replace(graph=EdgeWeights(rec, snd, jnp.asarray(adj[rec, snd])))
    cases = {
        "edges as data": (edges, None, "sparse"),
        "per-run graphs": (p, jnp.asarray(per_run), "sparse"),
    }
    t = 0.37

    def kernel(pk, graphs, lap):
        net = NetworkRK4(system, pk, graphs, lap, lambda v: pk.gamma * jnp.sin(v), X.dtype)
        S = net.pack(X)
        gd = jax.tree_util.tree_map(lambda a: a[0], net.forcing(jnp.asarray([t])))
        return net.unpack(S), net.unpack(net.field(gd, S)), net.outputs(t, S)

    def reference(graph, x):  # the system's own functions, one run
        pr = p._replace(graph=graph)
        y = unflatten_state(system, x)
        fns = (system.formation_error, system.observer_error, system.control_input)
        outs = tuple(jnp.ravel(f(t, y, pr)) for f in fns)
        return flatten_state(system, system.vector_field(t, y, pr)), outs

    # one compile for the kernels and one for the reference (the nominal graph given to
    # the reference as a dense adjacency per run)
    kernels = jax.jit(lambda: {k: kernel(*v) for k, v in cases.items()})()
    nominal = jnp.broadcast_to(jnp.asarray(adj), per_run.shape)
    refs = {
        g: jax.jit(jax.vmap(reference))(graphs, X)
        for g, graphs in (("nominal", nominal), ("per-run", jnp.asarray(per_run)))
    }
    for name, (back, field, outs) in kernels.items():
        np.testing.assert_array_equal(back, X)
        ref, ref_outs = refs["per-run" if name == "per-run graphs" else "nominal"]
        np.testing.assert_allclose(field, ref, rtol=1e-12, atol=1e-9, err_msg=name)
        for o, r in zip(outs, ref_outs, strict=True):
            np.testing.assert_allclose(o[:, 0], r, rtol=1e-12, atol=1e-10, err_msg=name)


def test_every_run_its_own_digraph_matches_diffrax(monkeypatch):
    """1,000 runs, each with its own random digraph on N = 16 followers: one compiled chunk
    program for every chunk, and runs match a diffrax solve of the same graph and state."""
    from formjax import chunks

    system = _system(16)
    params = _params(system)
    initial = InitialConditions(graphs=RandomDigraph(16, mean_in_degree=3.0))
    opts = EngineOptions(horizon=2.0, tail=1.0, dt=0.01, check_dt=False)
    built = []
    runner = chunks.chunk_runner

    def counted(*args, **kwargs):
        built.append(args[3])  # the chunk size of each program built
        return runner(*args, **kwargs)

    monkeypatch.setattr(chunks, "chunk_runner", counted)
    res = run_study(system, params, runs=1000, seed=5, initial=initial, options=opts, chunk=256)
    assert res.options.integrator == "rk4" and res.summary["timing"]["chunk"] == 256
    # four chunks in blocks of one size: one program built and compiled
    assert built == [res.summary["timing"]["block"]]
    m = res.metrics
    assert len(np.unique(m["graph_edges"])) > 10  # the runs really have different graphs
    assert res.summary["graphs_excluded"] == int((~m["graph_ok"]).sum())
    key = jax.random.PRNGKey(5)
    t = observation_grid(2.0, 0.05)
    for i in (0, 777, 999):
        adj, ok = initial.graphs.sample(graph_key(key, i))
        assert bool(ok) == bool(m["graph_ok"][i])
        y0 = formjax.sample_run(key, i, system, initial)
        tr = formjax.simulate(
            system,
            params._replace(graph=adj),
            y0,
            2.0,
            saveat=jnp.asarray(t),
            rtol=1e-10,
            atol=1e-10,
        )
        assert bool(tr.ok)
        ref = metrics_from_samples(
            t, tr.formation_error, tr.observer_error, tr.control_input, horizon=2.0, tail=1.0
        )
        assert m["ultimate_bound"][i] == pytest.approx(ref["ultimate_bound"], rel=1e-4)
        assert m["peak_error"][i] == pytest.approx(ref["peak_error"], rel=1e-4)


def test_exclude_mode_counts_graphs_without_spanning_tree():
    system = _system(6)
    initial = InitialConditions(graphs=RandomDigraph(6, mean_in_degree=1.0, on_failure="exclude"))
    res = run_study(
        system,
        _params(system),
        runs=64,
        initial=initial,
        options=EngineOptions(horizon=1.0, tail=0.5, dt=0.025, check_dt=False),
    )
    n_bad = int((~res.metrics["graph_ok"]).sum())
    assert 0 < n_bad < 64 and res.summary["graphs_excluded"] == n_bad
    assert res.metrics["failed"][~res.metrics["graph_ok"]].all()


def test_256_followers_end_to_end():
    """N = 256 on a sparse digraph (mean in-degree about 3): the RK4 kernel with an edge list."""
    system = _system(256, seed=1)
    res = run_study(
        system,
        _params(system),
        runs=8,
        options=EngineOptions(horizon=0.5, tail=0.25, dt=0.01, check_dt=False),
    )
    assert res.options.integrator == "rk4"
    assert np.isfinite(res.metrics["ultimate_bound"]).all() and not res.metrics["failed"].any()


def test_every_column_bitwise_across_chunk_sizes(paper):
    """All written columns, the sampled disturbance_amplitude included, do not depend on
    the chunk size (it used to differ by one ulp between chunk 300 and the default): chunks
    of 24 (the second one padded) against the default (one chunk of 40)."""
    opts = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
    runs = [
        run_study(paper.system, paper.params, runs=40, seed=3, options=opts, chunk=c).metrics
        for c in (24, None)
    ]
    for name in runs[0]:
        for other in runs[1:]:
            np.testing.assert_array_equal(runs[0][name], other[name], err_msg=name)
