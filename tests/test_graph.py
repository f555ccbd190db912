"""Graph, Laplacian blocks, Assumption 4 and Lemma 1 (Section 3.2)."""

import numpy as np
import pytest
import scipy.linalg
from _paper_reference import PAPER_ADJ, laplacian_block
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import formjax
from formjax.graph import Graph, lemma1, random_spanning_digraph

PAPER_L1 = np.array([[2, 0, -1, 0], [-1, 1, 0, 0], [0, -1, 2, -1], [-1, 0, 0, 2]], float)


def test_paper_graph_blocks():
    g = formjax.paper_graph()
    assert g.n_followers == 4
    np.testing.assert_array_equal(g.L1, PAPER_L1)
    np.testing.assert_array_equal(g.L2, -PAPER_L1 @ np.ones(4))
    np.testing.assert_array_equal(g.laplacian @ np.ones(5), np.zeros(5))
    np.testing.assert_array_equal(g.laplacian[0], np.zeros(5))


def test_paper_eig_L1():
    """eig(L1): positive real parts, trace 7 and det 5 (cofactor expansion by hand)."""
    eig = np.linalg.eigvals(formjax.paper_graph().L1)
    assert np.all(eig.real > 0)
    assert np.sum(eig).real == pytest.approx(7.0)
    assert np.prod(eig).real == pytest.approx(5.0)
    assert abs(np.prod(eig).imag) < 1e-12
    assert np.sort(eig.real)[0] == pytest.approx(0.441, abs=1e-3)


def test_lemma1_reproduces_printed_numbers():
    """Q = diag(1/q) reproduces Q = diag(0.3846, 0.3571, 0.5556, 0.7143), p0 = 0.2573."""
    res = lemma1(formjax.paper_graph().L1, "paper")
    # q = (L1^T)^-1 1 = (13, 14, 9, 7) / 5 exactly, so Q = diag(5/13, 5/14, 5/9, 5/7)
    np.testing.assert_allclose(res.q, [5 / 13, 5 / 14, 5 / 9, 5 / 7], rtol=1e-12)
    np.testing.assert_array_equal(np.round(res.q, 4), [0.3846, 0.3571, 0.5556, 0.7143])
    assert round(res.p0, 4) == 0.2573
    assert res.q_max == pytest.approx(5 / 7)
    assert res.q_min == pytest.approx(5 / 14)
    # printed 5.5523 comes from the rounded 2 * 0.7143 / 0.2573; exact values give 5.5530
    assert 2 * round(res.q_max, 4) / round(res.p0, 4) == pytest.approx(5.5523, abs=5e-5)
    assert res.c_min == pytest.approx(5.5530, abs=5e-5)
    assert round(res.c_min, 2) == 5.55
    np.testing.assert_allclose(res.Q, np.diag(res.q))
    sym = res.Q @ PAPER_L1 + PAPER_L1.T @ res.Q
    assert scipy.linalg.eigh(sym, eigvals_only=True)[0] == pytest.approx(res.p0, rel=1e-12)


def test_lemma1_lemma_choice():
    """Q = diag(q): q = (2.6, 2.8, 1.8, 1.4), p0 = 1.8599, 2 q_max / p0 = 3.011 (docs/theory.md)."""
    res = lemma1(formjax.paper_graph(), "lemma")
    np.testing.assert_allclose(res.q, [2.6, 2.8, 1.8, 1.4], rtol=1e-12)
    assert res.p0 == pytest.approx(1.8599, abs=1e-4)
    assert res.c_min == pytest.approx(3.011, abs=1e-3)


def test_lemma1_custom_and_errors():
    res = lemma1(PAPER_L1, "custom", q=np.ones(4))
    assert res.choice == "custom"
    assert res.p0 == pytest.approx(np.linalg.eigvalsh(PAPER_L1 + PAPER_L1.T)[0])
    with pytest.raises(ValueError, match="needs `q`"):
        lemma1(PAPER_L1, "custom")
    with pytest.raises(ValueError, match="only accepted with choice='custom'"):
        lemma1(PAPER_L1, "paper", q=np.ones(4))
    with pytest.raises(ValueError, match="`choice` must be"):
        lemma1(PAPER_L1, "best")
    with pytest.raises(ValueError, match="4 positive numbers"):
        lemma1(PAPER_L1, "custom", q=-np.ones(4))
    with pytest.raises(formjax.ShapeError, match="`L1` must be square"):
        lemma1(np.ones((2, 3)))
    with pytest.raises(formjax.AssumptionError, match="singular"):
        lemma1(np.array([[1.0, -1.0], [-1.0, 1.0]]), "lemma")
    with pytest.raises(formjax.AssumptionError, match="non-positive entries"):
        lemma1(np.array([[1.0, 2.0], [0.0, 1.0]]), "lemma")


def test_assumption4_names_unreachable_followers():
    adj = np.zeros((5, 5))
    adj[1, 0] = 1  # 1 hears the leader
    adj[4, 1] = 1  # 4 hears 1
    adj[2, 3] = adj[3, 2] = 1  # 2 and 3 only hear each other
    with pytest.raises(formjax.SpanningTreeError, match=r"Assumption 4.*followers \[2, 3\]"):
        Graph(adj)
    with pytest.raises(formjax.AssumptionError):
        Graph(adj)


def test_graph_input_errors():
    with pytest.raises(formjax.ShapeError, match="must be square"):
        Graph(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="non-negative"):
        Graph([[0, 0], [-1, 0]])
    with pytest.raises(ValueError, match="zero diagonal"):
        Graph([[0, 0], [1, 1]])
    with pytest.raises(ValueError, match=r"row 0 \(the leader\) must be zero"):
        Graph([[0, 1], [1, 0]])


@st.composite
def spanning_digraphs(draw):
    """Adjacency with a directed spanning tree from the leader and random extra weights."""
    N = draw(st.integers(1, 8))
    n = N + 1
    adj = np.zeros((n, n))
    order = draw(st.permutations(list(range(1, n))))
    placed = [0]
    weight = st.floats(0.1, 5.0, allow_nan=False)
    for i in order:
        parent = draw(st.sampled_from(placed))
        adj[i, parent] = draw(weight)
        placed.append(i)
    for i in range(1, n):
        for j in range(n):
            if j != i and draw(st.booleans()) and draw(st.booleans()):
                adj[i, j] = draw(weight)
    return adj


def _check_certificate(res, L1):
    Q = np.diag(res.q)
    sym = Q @ L1 + L1.T @ Q
    eig = scipy.linalg.eigh(sym, eigvals_only=True)
    assert res.p0 == pytest.approx(eig[0], rel=1e-9, abs=1e-12)
    assert res.p0 > 0
    # Q L1 + L1^T Q - p0 I is positive semidefinite (Lemma 1)
    assert eig[0] - res.p0 >= -1e-9 * max(1.0, eig[-1])
    assert res.c_min == pytest.approx(2 * np.max(res.q) / res.p0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spanning_digraphs())
def test_lemma1_on_random_spanning_digraphs(adj):
    g = Graph(adj)
    L1 = laplacian_block(adj)
    np.testing.assert_allclose(g.L1, L1, atol=1e-12)
    q = np.linalg.solve(L1.T, np.ones(L1.shape[0]))
    assert np.all(q > 0)  # L1 is a nonsingular M-matrix under Assumption 4
    # the lemma's Q = diag(q) always works: Q L1 + L1^T Q has row sums >= 1 (a Z-matrix)
    res = lemma1(g, "lemma")
    np.testing.assert_allclose(res.q, q, rtol=1e-9)
    _check_certificate(res, L1)
    # the paper's reciprocal Q = diag(1/q) is not guaranteed: it must succeed exactly when
    # Q L1 + L1^T Q is positive definite, and otherwise say that Lemma 1 fails
    Qr = np.diag(1 / q)
    lam = scipy.linalg.eigh(Qr @ L1 + L1.T @ Qr, eigvals_only=True)[0]
    if lam > 1e-9:
        res = lemma1(g, "paper")
        np.testing.assert_allclose(res.q, 1 / q, rtol=1e-9)
        _check_certificate(res, L1)
    elif lam < -1e-9:
        with pytest.raises(formjax.AssumptionError, match="Lemma 1 fails for choice='paper'"):
            lemma1(g, "paper")


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 10), st.floats(0.0, 1.0), st.integers(1, 4), st.integers(0, 2**31))
def test_random_spanning_digraph_satisfies_assumption4(N, p, links, seed):
    g = random_spanning_digraph(N, extra_edge_prob=p, leader_links=links, seed=seed)
    assert g.n_followers == N
    assert g.unreachable_followers() == []
    assert np.count_nonzero(g.adjacency[1:, 0]) >= min(links, N)
    assert np.all(np.diag(g.adjacency) == 0)
    _check_certificate(lemma1(g, "lemma"), g.L1)


def test_paper_adjacency_matches_reference():
    np.testing.assert_array_equal(formjax.paper_graph().adjacency, PAPER_ADJ)
