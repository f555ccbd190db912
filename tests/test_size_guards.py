"""One size guard before every dense step: a network above the limits is refused with one line
naming its size and the limit, before anything is built; the error system's spectrum comes
from eig(L1) and small blocks; a large graph is an edge list in the manifest."""

import copy
import tomllib

import numpy as np
import pytest

import formjax as fj
from formjax import _size
from formjax import scenario as fsc
from formjax.graph import random_spanning_digraph
from formjax.montecarlo import DENSE_GRAPH_RECORD, _graph_record
from formjax.sampling import RandomDigraph

TOO_MANY = _size.MAX_FOLLOWERS + 1
SIZE_LINE = rf"N = {TOO_MANY:,} exceeds the limit {_size.MAX_FOLLOWERS:,}"


def _source(name):
    with open(fsc.scenario_path(name), "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize(
    "build",
    [
        lambda: fj.Graph(np.zeros((TOO_MANY + 1, TOO_MANY + 1))),
        lambda: random_spanning_digraph(TOO_MANY),
        lambda: RandomDigraph(TOO_MANY),
    ],
    ids=["Graph", "random_spanning_digraph", "RandomDigraph"],
)
def test_a_graph_above_the_limit_is_refused(build):
    with pytest.raises(fj.ProblemSizeError, match=SIZE_LINE) as info:
        build()
    assert "\n" not in str(info.value)


def test_scenario_check_on_5000_followers_is_refused_at_once(tmp_path, capsys):
    """Before: the dense error system and its eigenvalues (15 minutes, 7 GB, no output)."""
    from formjax.cli import main

    src = _source("double_integrator")
    src["graph"] = {"random": {"followers": 5000, "seed": 1}}
    path = tmp_path / "big.toml"
    path.write_text(fsc.scenario_to_toml(src))
    assert main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "graph.random.followers" in err and "N = 5,000 exceeds the limit" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize("name", ["paper", "double_integrator"])
def test_structured_spectrum_equals_the_dense_error_system(name):
    """eig(L1) and the blocks A + c lam B K, S - lam L B F give the eigenvalues of the
    dense stacked matrix (14)/(16)."""
    sc = fj.load_scenario(fsc.scenario_path(name))
    dense = np.linalg.eigvals(fj.error_system_matrix(sc.system, sc.params))
    got = sc.error_system_eigenvalues()
    assert got.shape == dense.shape
    key = lambda z: (round(z.real, 6), round(z.imag, 6))  # noqa: E731
    np.testing.assert_allclose(sorted(got, key=key), sorted(dense, key=key), atol=1e-9)


def test_dense_error_system_and_lmi_guards(monkeypatch, paper):
    """The limits are read when the step runs: the paper's N (n + s) = 16 above a lowered
    limit is refused by name."""
    monkeypatch.setattr(_size, "MAX_DENSE_STATE", 8)
    with pytest.raises(fj.ProblemSizeError, match=r"dense error system .* = 16 exceeds .* 8"):
        fj.error_system_matrix(paper.system, paper.params)
    monkeypatch.setattr(_size, "MAX_LMI_STATE", 8)
    p = paper.params
    with pytest.raises(fj.ProblemSizeError, match=r"certificate \(an LMI\).* = 16 exceeds"):
        fj.gains_certificate(paper.system, p.c, p.K, p.observer_gain)


def test_large_graph_is_an_edge_list_in_the_manifest():
    n = DENSE_GRAPH_RECORD + 6
    g = random_spanning_digraph(n, extra_edge_prob=0.05, seed=2)
    sc = fj.load_scenario(fsc.scenario_path("double_integrator"))
    src = copy.deepcopy(sc.source)
    src["graph"] = {"adjacency": g.adjacency.tolist()}
    src["formation"] = {"family": "offsets", "offsets": [[-i, 0.0] for i in range(n)]}
    big = fj.load_scenario(src)
    rec = _graph_record(big.system)
    assert set(rec) == {"n_followers", "edges"} and rec["n_followers"] == n
    rebuilt = np.zeros((n + 1, n + 1))
    e = rec["edges"]
    rebuilt[e[:, 0].astype(int), e[:, 1].astype(int)] = e[:, 2]
    np.testing.assert_array_equal(rebuilt, g.adjacency)
    assert set(_graph_record(sc.system)) == {"L1", "L2"}  # small: as before
