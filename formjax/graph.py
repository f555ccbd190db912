"""Communication graph, Laplacian blocks and Lemma 1 (Section 3.2 of the paper).

Conventions: node 0 is the leader, nodes 1..N the followers. ``adjacency[i, j] = 1``
when agent i *receives* information from agent j (row i is what i hears). The
Laplacian is ``D - Adj`` with the row sums on the diagonal; the leader hears no one, so

    L = [[0, 0], [L2, L1]],   L1 in R^{N x N} a nonsingular M-matrix (Assumption 4).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Literal

import numpy as np

from ._checks import as_matrix
from ._errors import AssumptionError, ShapeError, SpanningTreeError
from ._size import MAX_FOLLOWERS, check_size

__all__ = ["Graph", "Lemma1", "QChoice", "lemma1", "optimized_q", "random_spanning_digraph"]

QChoice = Literal["lemma", "paper"]


@dataclasses.dataclass(frozen=True, eq=False)
class Graph:
    """A leader-follower communication graph, validated once at construction.

    Args:
        adjacency: ``(N + 1, N + 1)`` non-negative weights, leader first; row i lists
            whom agent i hears. The leader's row must be zero (the leader has no
            neighbours, Section 2) and the diagonal must be zero.

    Raises:
        ShapeError: if ``adjacency`` is not square with at least two nodes.
        ValueError: on negative weights, self-loops or a leader that hears someone.
        SpanningTreeError: if Assumption 4 fails; the message names the followers the
            leader cannot reach.

    Example:
        >>> g = Graph([[0, 0], [1, 0]])
        >>> g.L1
        array([[1.]])
    """

    adjacency: np.ndarray

    def __post_init__(self):
        adj = as_matrix("adjacency", self.adjacency, (None, None))
        if adj.shape[0] != adj.shape[1] or adj.shape[0] < 2:
            raise _shape_error(adj.shape)
        check_size("`adjacency`", "N", adj.shape[0] - 1, MAX_FOLLOWERS)
        if np.any(adj < 0):
            raise ValueError("`adjacency` weights must be non-negative")
        if np.any(np.diag(adj) != 0):
            raise ValueError("`adjacency` must have a zero diagonal (no self-loops)")
        if np.any(adj[0] != 0):
            raise ValueError(
                "`adjacency` row 0 (the leader) must be zero: the leader has no neighbours "
                f"(Section 2), got {adj[0].tolist()}"
            )
        adj.setflags(write=False)
        object.__setattr__(self, "adjacency", adj)
        unreachable = self.unreachable_followers()
        if unreachable:
            raise SpanningTreeError(
                "Assumption 4 fails: the graph has no directed spanning tree rooted at the "
                f"leader; followers {unreachable} receive no information, directly or "
                "indirectly, from the leader (node 0). Add an edge from the leader or a "
                "reachable follower to each of them."
            )

    @property
    def n_followers(self) -> int:
        """N, the number of followers."""
        return self.adjacency.shape[0] - 1

    @property
    def laplacian(self) -> np.ndarray:
        """The full ``(N + 1, N + 1)`` Laplacian ``D - Adj``."""
        adj = self.adjacency
        return np.diag(adj.sum(axis=1)) - adj

    @property
    def L1(self) -> np.ndarray:
        """The follower block ``L1`` (N x N), a nonsingular M-matrix."""
        return self.laplacian[1:, 1:]

    @property
    def L2(self) -> np.ndarray:
        """The leader column ``L2`` (N,), equal to ``-L1 @ 1``."""
        return self.laplacian[1:, 0]

    def unreachable_followers(self) -> list[int]:
        """Followers (1-based) that the leader cannot reach along directed edges."""
        n = self.adjacency.shape[0]
        reached = {0}
        frontier = [0]
        while frontier:
            j = frontier.pop()
            # information flows j -> i when i hears j, i.e. adjacency[i, j] > 0
            for i in np.nonzero(self.adjacency[:, j] > 0)[0]:
                if int(i) not in reached:
                    reached.add(int(i))
                    frontier.append(int(i))
        return [i for i in range(1, n) if i not in reached]


def _shape_error(shape):
    return ShapeError(f"`adjacency` must be square (N + 1, N + 1) with N >= 1, got {shape}")


@dataclasses.dataclass(frozen=True)
class Lemma1:
    """The result of Lemma 1: a diagonal Q with ``Q L1 + L1^T Q >= p0 I``.

    Attributes:
        choice: ``"lemma"`` (Q = diag(q), q = (L1^T)^{-1} 1, as the lemma states) or
            ``"paper"`` (Q = diag(1/q), which reproduces the numbers printed in Section 5)
            or ``"optimized"``/``"custom"`` for a Q supplied from elsewhere.
        q: the diagonal of Q.
        p0: ``lambda_min(Q L1 + L1^T Q)``, positive (the certificate of the lemma).
        q_min, q_max: extreme entries of q.
        c_min: the coupling-gain lower bound ``2 q_max / p0`` of Eq. (5).
        residual_eigenvalues: all eigenvalues of ``Q L1 + L1^T Q``, for inspection.
    """

    choice: str
    q: np.ndarray
    p0: float
    q_min: float
    q_max: float
    c_min: float
    residual_eigenvalues: np.ndarray

    @property
    def Q(self) -> np.ndarray:
        """Q as a diagonal matrix."""
        return np.diag(self.q)


def lemma1(L1, choice: QChoice | str = "lemma", q=None) -> Lemma1:
    """Lemma 1 for the nonsingular M-matrix ``L1``, with the coupling-gain bound.

    Computes ``q = (L1^T)^{-1} 1`` and takes ``Q = diag(q)`` (``choice="lemma"``, the
    lemma's own construction) or ``Q = diag(1/q)`` (``choice="paper"``, the one that
    reproduces the printed Q = diag(0.3846, 0.3571, 0.5556, 0.7143), p0 = 0.2573; see
    docs/theory.md). Then ``p0 = lambda_min(Q L1 + L1^T Q)`` and ``c >= 2 q_max / p0``.

    Args:
        L1: ``(N, N)`` follower block of the Laplacian (or a :class:`Graph`).
        choice: ``"lemma"`` (default; always valid for a nonsingular M-matrix) or
            ``"paper"`` (matches Section 5's printed numbers, but not guaranteed to
            satisfy the lemma on other graphs); ``"custom"`` with ``q`` given.
        q: explicit positive diagonal of Q (only with ``choice="custom"``).

    Returns:
        A :class:`Lemma1` with q, p0, q_min, q_max and c_min.

    Raises:
        AssumptionError: if ``Q L1 + L1^T Q`` is not positive definite for the chosen Q
            (Lemma 1 fails, e.g. for an L1 that is not a nonsingular M-matrix).

    Example:
        >>> from formjax.examples import paper_graph
        >>> res = lemma1(paper_graph().L1, "paper")
        >>> round(res.p0, 4), round(res.c_min, 4)  # the paper prints 5.5523 (rounded inputs)
        (0.2573, 5.553)
    """
    if isinstance(L1, Graph):
        L1 = L1.L1
    L1 = as_matrix("L1", L1, (None, None))
    n = L1.shape[0]
    if L1.shape != (n, n):
        raise ShapeError(f"`L1` must be square, got {L1.shape}")
    if choice in ("lemma", "paper"):
        if q is not None:
            raise ValueError("`q` is only accepted with choice='custom'")
        try:
            qv = np.linalg.solve(L1.T, np.ones(n))
        except np.linalg.LinAlgError:
            raise AssumptionError(
                "Lemma 1 needs a nonsingular M-matrix L1 (Assumption 4); L1 is singular"
            ) from None
        if np.any(qv <= 0):
            raise AssumptionError(
                f"Lemma 1: q = (L1^T)^-1 1 = {qv} has non-positive entries, so L1 is not a "
                "nonsingular M-matrix (check Assumption 4)"
            )
        if choice == "paper":
            qv = 1.0 / qv
    elif choice in ("custom", "optimized"):
        if q is None:
            raise ValueError(f"choice={choice!r} needs `q`, the diagonal of Q")
        qv = np.asarray(q, dtype=np.float64).reshape(-1)
        if qv.shape != (n,) or np.any(qv <= 0):
            raise ValueError(f"`q` must be {n} positive numbers, got {qv}")
    else:
        raise ValueError(f"`choice` must be 'paper', 'lemma' or 'custom', got {choice!r}")
    Q = np.diag(qv)
    sym = Q @ L1 + L1.T @ Q
    eig = np.linalg.eigvalsh(sym)
    p0 = float(eig[0])
    if p0 <= 0:
        raise AssumptionError(
            f"Lemma 1 fails for choice={choice!r}: lambda_min(Q L1 + L1^T Q) = {p0:.4g} <= 0"
            + (
                "; the reciprocal Q of the paper's Section 5 is not guaranteed to work on "
                "other graphs, use choice='lemma' (Q = diag((L1^T)^-1 1))"
                if choice == "paper"
                else ""
            )
        )
    qmax, qmin = float(qv.max()), float(qv.min())
    return Lemma1(
        choice=str(choice),
        q=qv,
        p0=p0,
        q_min=qmin,
        q_max=qmax,
        c_min=2.0 * qmax / p0,
        residual_eigenvalues=eig,
    )


def optimized_q(L1, *, tol: float = 1e-9, solver: str | None = None) -> Lemma1:
    """Lemma 1 with the diagonal Q > 0 that maximises ``p0 / q_max``.

    ``p0 / q_max`` with ``p0 = lambda_min(Q L1 + L1^T Q)`` is homogeneous of degree 0
    in q, hence quasi-concave; fixing the scale by ``q_i <= 1`` turns the bisection
    over ``t = p0 / q_max`` into the single SDP

        maximise p0  s.t.  Q L1 + L1^T Q >= p0 I,  0 <= q_i <= 1,

    whose value is the largest ratio (the optimum has q_max = 1 unless it is not
    attained; we rescale by max q afterwards). The returned Q is packaged with
    :func:`lemma1` (``choice="custom"``), which recomputes p0, q_min, q_max and
    c_min in NumPy and checks positive definiteness, and relabelled ``"optimized"``.

    Args:
        L1: the ``(N, N)`` follower Laplacian block (or a Graph).
        tol: entries of q below ``tol`` are lifted to ``tol`` (Q must be positive).
        solver: a cvxpy solver name (default Clarabel).

    Raises:
        AssumptionError: if no diagonal Q > 0 gives a positive p0 (L1 is then not a
            nonsingular M-matrix).
    """
    import cvxpy as cp

    if isinstance(L1, Graph):
        L1 = L1.L1
    L1 = as_matrix("L1", L1, (None, None))
    n = L1.shape[0]
    q = cp.Variable(n)
    p0 = cp.Variable()
    Q = cp.diag(q)
    sym = Q @ L1 + L1.T @ Q
    prob = cp.Problem(cp.Maximize(p0), [(sym + sym.T) / 2 >> p0 * np.eye(n), q >= 0, q <= 1])
    status = "not solved"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            prob.solve(solver=solver or cp.CLARABEL)
            status = prob.status
        except cp.error.SolverError as exc:
            status = f"solver error ({exc})"
    if status not in ("optimal", "optimal_inaccurate") or p0.value is None or p0.value <= 0:
        raise AssumptionError(
            "Lemma 1: no positive diagonal Q makes Q L1 + L1^T Q positive definite "
            f"(solver status {status}); L1 is not a nonsingular M-matrix"
        )
    qv = np.maximum(np.asarray(q.value, dtype=np.float64), tol)
    qv = qv / qv.max()
    res = lemma1(L1, "custom", q=qv)
    return dataclasses.replace(res, choice="optimized")


def random_spanning_digraph(
    n_followers: int, *, extra_edge_prob: float = 0.2, leader_links: int = 1, seed=0
) -> Graph:
    """A random digraph whose followers all descend from the leader (Assumption 4).

    A random spanning tree rooted at the leader is drawn first (each follower hears
    one earlier node in a random order), then each remaining ordered follower pair
    gets an edge with probability ``extra_edge_prob``, and further followers hear the
    leader directly until ``leader_links`` of them do.

    Args:
        n_followers: N >= 1.
        extra_edge_prob: probability of each additional follower-follower edge.
        leader_links: number of followers that hear the leader directly (clipped to
            [1, N]).
        seed: NumPy seed or Generator.

    Returns:
        A validated :class:`Graph` with 0/1 weights.
    """
    if n_followers < 1:
        raise ValueError(f"`n_followers` must be >= 1, got {n_followers}")
    check_size("`n_followers`", "N", n_followers, MAX_FOLLOWERS)
    if not 0 <= extra_edge_prob <= 1:
        raise ValueError(f"`extra_edge_prob` must be in [0, 1], got {extra_edge_prob}")
    rng = np.random.default_rng(seed)
    n = n_followers + 1
    adj = np.zeros((n, n))
    order = rng.permutation(np.arange(1, n))
    placed = [0]
    for i in order:
        adj[i, rng.choice(placed)] = 1.0
        placed.append(int(i))
    extra = rng.random((n, n)) < extra_edge_prob
    extra[0, :] = False
    extra[:, 0] = False
    np.fill_diagonal(extra, False)
    adj[extra] = 1.0
    k = min(max(leader_links, 1), n_followers)
    unlinked = np.nonzero(adj[1:, 0] == 0)[0] + 1
    more = k - int(np.count_nonzero(adj[1:, 0]))
    if more > 0:
        adj[rng.choice(unlinked, size=more, replace=False), 0] = 1.0
    return Graph(adj)
