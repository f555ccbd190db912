"""Random geometric and k-nearest-neighbour digraphs per run: the traced sampler against an
independent NumPy/SciPy construction from the same positions, Assumption 4 against a BFS,
a study with a graph per run, the argument errors and the scenario keys."""

import copy
import tomllib

import jax
import numpy as np
import pytest
from scipy.spatial.distance import cdist

import formjax as fj
from formjax import scenario as fsc
from formjax.sampling import RandomDigraph, graph_key

# --- independent references (NumPy, SciPy, plain Python) -----------------------------------


def _draws(g, keys):
    """``(adjacency, ok, u)`` per key in one compiled call: the sampler's output and the
    uniforms the reference builds from, ``uniform(key, shape)`` (exclude mode) or
    ``uniform(fold_in(key, t), shape)`` for every try t < max_tries (resample mode)."""
    shape = _shape(g)

    def one(key):
        if g.on_failure == "exclude":
            u = jax.random.uniform(key, shape)
        else:
            tries = np.arange(g.max_tries)
            u = jax.vmap(lambda t: jax.random.uniform(jax.random.fold_in(key, t), shape))(tries)
        return (*g.sample(key), u)

    return tuple(np.asarray(x) for x in jax.jit(jax.vmap(one))(keys))


def _shape(g):
    n = g.n_followers + 1
    return (n, n) if g.model == "erdos_renyi" else (n, len(g.box))


def _reference_graph(positions, model, radius=None, k=None):
    d = cdist(positions, positions)
    n = len(d)
    a = np.zeros((n, n))
    for i in range(1, n):  # row 0: the leader hears nobody
        others = [j for j in range(n) if j != i]
        if model == "geometric":
            hears = [j for j in others if d[i, j] <= radius]
        else:
            hears = sorted(others, key=lambda j: (d[i, j], j))[:k]
        a[i, hears] = 1.0
    return a


def _reference_draw(g, u):
    """The family's graph from its uniforms u (positions before scaling, or the ER coins)."""
    if g.model == "erdos_renyi":
        a = (u < g.mean_in_degree / g.n_followers) * 1.0
        np.fill_diagonal(a, 0.0)
        a[0] = 0.0
        return a
    return _reference_graph(u * np.asarray(g.box), g.model, g.radius, g.k)


def _leader_reaches_all(a):
    """Breadth-first search from node 0 along j -> i whenever a[i, j] > 0."""
    seen, frontier = {0}, [0]
    while frontier:
        j = frontier.pop(0)
        for i in np.nonzero(a[:, j] > 0)[0]:
            if int(i) not in seen:
                seen.add(int(i))
                frontier.append(int(i))
    return len(seen) == len(a)


def _reference_samples(g, uniforms):
    """The resample rule: draw t from fold_in(key, t) until the leader reaches every node;
    ``[(adjacency, found, draws)]`` per key, from the uniforms of :func:`_draws`."""
    out = []
    for u in uniforms:
        if g.on_failure == "exclude":
            a = _reference_draw(g, u)
            out.append((a, _leader_reaches_all(a), 1))
            continue
        for t, u_t in enumerate(u):
            a = _reference_draw(g, u_t)
            if _leader_reaches_all(a):
                out.append((a, True, t + 1))
                break
        else:
            out.append((a, False, g.max_tries))
    return out


def _keys(seed, n):
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(np.arange(n))


# --- the sampler ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "g",
    [
        RandomDigraph(7, model="geometric", radius=0.8, box=(2.0, 1.0), on_failure="exclude"),
        RandomDigraph(7, model="knn", k=3, box=(1.0, 3.0, 0.5), on_failure="exclude"),
    ],
    ids=["geometric-box", "knn-3-in-3d"],
)
def test_sampler_equals_numpy_construction_from_the_same_positions(g):
    keys = _keys(11, 24)
    adj, ok, u = _draws(g, keys)
    n = g.n_followers + 1
    positions = u * np.asarray(g.box)
    np.testing.assert_array_equal(np.asarray(jax.vmap(g.positions)(keys)), positions)
    assert (positions >= 0).all() and (positions <= np.asarray(g.box)).all()
    for r, p in enumerate(positions):
        ref = _reference_graph(p, g.model, g.radius, g.k)
        np.testing.assert_array_equal(adj[r], ref)
        assert bool(ok[r]) == _leader_reaches_all(ref)
        assert (adj[r, 0] == 0).all() and (np.diag(adj[r]) == 0).all()
        if g.model == "knn":
            np.testing.assert_array_equal(adj[r, 1:].sum(axis=1), g.k)
        else:  # exactly the pairs within the radius
            d = cdist(p, p)
            off = ~np.eye(n, dtype=bool)
            off[0] = False
            np.testing.assert_array_equal(adj[r] > 0, off & (d <= g.radius))
    assert len({adj[r].tobytes() for r in range(len(keys))}) > 20  # the draws really differ


def test_ties_closed_radius_and_lower_index_first_on_a_lattice():
    """Positions on a 3 x 3 integer lattice (many equal distances): the radius is closed and
    kNN ties go to the lower index, as the NumPy reference sorts by (distance, index)."""
    p = np.array([(x, y) for x in range(3) for y in range(3)], dtype=np.float64)
    knn = RandomDigraph(8, model="knn", k=3, box=(2.0, 2.0))
    geo = RandomDigraph(8, model="geometric", radius=1.0, box=(2.0, 2.0))
    a_knn = np.asarray(jax.jit(knn.adjacency_from_positions)(p))
    a_geo = np.asarray(jax.jit(geo.adjacency_from_positions)(p))
    np.testing.assert_array_equal(a_knn, _reference_graph(p, "knn", k=3))
    np.testing.assert_array_equal(a_geo, _reference_graph(p, "geometric", radius=1.0))
    # the centre (1, 1) is node 4; at distance 1 lie nodes 1, 3, 5, 7: the lowest three
    assert np.nonzero(a_knn[4])[0].tolist() == [1, 3, 5]
    assert np.nonzero(a_geo[4])[0].tolist() == [1, 3, 5, 7]
    with pytest.raises(ValueError, match=r"^`model` 'erdos_renyi' has no positions"):
        RandomDigraph(8).adjacency_from_positions(p)


@pytest.mark.parametrize(
    "g",
    [RandomDigraph(6, model="geometric", radius=0.35), RandomDigraph(6, model="knn", k=2)],
    ids=["geometric", "knn"],
)
def test_resample_mode_follows_the_rule_and_accepts_only_spanning_trees(g):
    keys = _keys(3, 32)
    adj, ok, u = _draws(g, keys)
    tries = []
    for r, (ref, found, t) in enumerate(_reference_samples(g, u)):
        tries.append(t)
        np.testing.assert_array_equal(np.asarray(adj[r]), ref)
        assert bool(ok[r]) == found
        if bool(ok[r]):
            assert _leader_reaches_all(np.asarray(adj[r]))
    assert max(tries) > 1  # the resampling branch really ran
    assert np.asarray(ok).mean() > 0.9


# --- a study with a graph per run -----------------------------------------------------------


def test_study_with_a_graph_per_run_reports_the_graph_columns(paper):
    """One compiled study (the engine path is the same for every family; the sampler tests
    above cover the families themselves)."""
    g = RandomDigraph(4, model="knn", k=2)
    initial = fj.InitialConditions(graphs=g)
    # dt = 0.01: the paper's gains put RK4's stability limit at 0.045 s on the paper's graph
    # (dt = 0.05 is refused), and denser graphs have faster modes
    opts = fj.EngineOptions(horizon=2.0, tail=1.0, dt=0.01, check_dt=False)
    res = fj.run_study(paper.system, paper.params, runs=16, seed=7, initial=initial, options=opts)
    m = res.metrics
    key = jax.random.PRNGKey(7)
    _, _, u = _draws(g, jax.vmap(lambda i: graph_key(key, i))(np.arange(16)))
    refs = _reference_samples(g, u)
    np.testing.assert_array_equal(m["graph_edges"], [int(a.sum()) for a, _, _ in refs])
    np.testing.assert_array_equal(m["graph_ok"], [ok for _, ok, _ in refs])
    assert res.summary["graphs_excluded"] == int((~m["graph_ok"]).sum())
    good = m["graph_ok"]
    assert good.sum() >= 12 and np.isfinite(m["ultimate_bound"][good]).all()
    assert not m["failed"][good].any() and m["failed"][~good].all()
    assert (m["graph_edges"] == 4 * 2).all()  # every follower hears exactly k = 2


# --- bad arguments --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(model="geometric"), "radius"),
        (dict(model="geometric", radius=0.0), "radius"),
        (dict(model="geometric", radius=1.5), "radius"),  # > sqrt(2), the unit square's diagonal
        (dict(model="geometric", radius=float("nan")), "radius"),
        (dict(model="geometric", radius="0.4"), "radius"),
        (dict(model="geometric", radius=0.4, box=(1.0, 0.0)), "box"),
        (dict(model="geometric", radius=0.4, box=()), "box"),
        (dict(model="knn"), "k"),
        (dict(model="knn", k=0), "k"),
        (dict(model="knn", k=5), "k"),  # > n_followers = 4
        (dict(model="knn", k=2.0), "k"),
        (dict(model="knn", k=2, mean_in_degree=2.0), "mean_in_degree"),
        (dict(model="knn", k=2, radius=0.4), "radius"),
        (dict(radius=0.4), "radius"),
        (dict(k=2), "k"),
        (dict(model="ring"), "model"),
        (dict(mean_in_degree=5.0), "mean_in_degree"),
        (dict(model="knn", k=2, on_failure="retry"), "on_failure"),
        (dict(model="geometric", radius=0.4, max_tries=0), "max_tries"),
    ],
)
def test_bad_arguments_raise_one_line_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"^`{name}`") as info:
        RandomDigraph(4, **kwargs)
    assert "\n" not in str(info.value)


def test_accepted_arguments_and_the_default_family():
    assert RandomDigraph(4) == RandomDigraph(4, mean_in_degree=3.0)  # the ER default is kept
    assert RandomDigraph(4).mean_in_degree == 3.0 and RandomDigraph(4).radius is None
    g = RandomDigraph(4, model="geometric", radius=2.2, box=[2, 1])  # diagonal sqrt(5)
    assert g.box == (2.0, 1.0) and g.radius == 2.2 and g.mean_in_degree is None
    assert RandomDigraph(4, model="knn", k=4).k == 4


# --- scenario files -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def di_source():
    with open(fsc.scenario_path("double_integrator"), "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize(
    ("table", "want"),
    [
        ({"model": "geometric", "radius": 0.5}, RandomDigraph(3, model="geometric", radius=0.5)),
        (
            {"model": "knn", "k": 2, "box": [2.0, 1.0], "on_failure": "exclude"},
            RandomDigraph(3, model="knn", k=2, box=(2.0, 1.0), on_failure="exclude"),
        ),
        ({"mean_in_degree": 2.0, "max_tries": 8}, RandomDigraph(3, 2.0, max_tries=8)),
        (1.5, RandomDigraph(3, mean_in_degree=1.5)),
    ],
    ids=["geometric", "knn", "erdos_renyi-table", "erdos_renyi-number"],
)
def test_scenario_random_topology_families_parse_and_round_trip(di_source, table, want):
    src = copy.deepcopy(di_source)
    fsc.set_key(src, "uncertainty.random_topology", table)
    sc = fj.load_scenario(src)
    assert sc.initial.graphs == want
    again = fj.load_scenario(tomllib.loads(fsc.scenario_to_toml(src)))
    assert again.initial.graphs == want


# --- bounded redraws ------------------------------------------------------------------------


@pytest.mark.parametrize("tries", [0, 3_000_000_000, 2.0])
def test_max_tries_out_of_range_is_refused(tries):
    """3e9 used to wrap to a negative int32 counter in the program and never redraw."""
    with pytest.raises(ValueError, match=r"^`max_tries` must be an integer in 1 \.\. 1024"):
        RandomDigraph(4, max_tries=tries)


@pytest.mark.parametrize(
    "g",
    [
        RandomDigraph(6, mean_in_degree=1.0, on_failure="exclude"),
        RandomDigraph(7, model="geometric", radius=0.4, on_failure="exclude"),
        RandomDigraph(7, model="knn", k=2, on_failure="exclude"),
    ],
    ids=["erdos_renyi", "geometric", "knn"],
)
def test_up_front_estimate_matches_the_traced_sampler(g):
    """The NumPy estimate of the spanning-tree probability and the rate of the compiled
    sampler's own draws agree within sampling error (512 draws each)."""
    _, ok = jax.vmap(g.sample)(_keys(11, 512))
    rate = float(np.mean(np.asarray(ok)))
    est = g.spanning_tree_probability(draws=512)
    sd = np.sqrt(max(rate * (1 - rate), 0.01) * 2 / 512)
    assert 0 < rate < 1 and abs(est - rate) < 4 * sd, (est, rate)


def test_hopeless_family_is_refused_before_compiling(monkeypatch):
    """Mean in-degree 0.1 with many redraws: one line naming the family and the estimate,
    from run_study before anything is compiled, and from a scenario file."""
    g = RandomDigraph(8, mean_in_degree=0.1, max_tries=1000)
    with pytest.raises(fj.SpanningTreeError, match=r"erdos_renyi \(N = 8, mean_in_degree = 0.1\)"):
        g.check_feasible()
    import formjax.montecarlo as mc

    monkeypatch.setattr(mc, "estimate_resources", lambda *a, **k: pytest.fail("went on"))
    ex = fj.paper_example()
    g4 = RandomDigraph(ex.system.n_followers, mean_in_degree=0.1, max_tries=1000)
    with pytest.raises(fj.SpanningTreeError, match=r"estimated probability < 0.012 per draw"):
        fj.run_study(ex.system, ex.params, runs=8, initial=fj.InitialConditions(graphs=g4))


def test_hopeless_family_in_a_scenario_names_the_key(di_source):
    src = copy.deepcopy(di_source)
    fsc.set_key(src, "uncertainty.random_topology", {"mean_in_degree": 0.05, "max_tries": 500})
    with pytest.raises(fj.SpanningTreeError, match=r"`uncertainty.random_topology`.*none of 256"):
        fj.load_scenario(src)
