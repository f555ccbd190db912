"""The network RK4 kernel: the closed loop on agents' arrays with the runs as the last axis.

The closed loop of :meth:`formjax.FormationSystem.vector_field` is, for every follower i,
an affine function of its own state ``y_i = (x_i, w_i, eta_i)`` (p = n + 2 s entries), the
leader ``x0``, the relative state ``z_i`` of Eq. (5) and ``(L1 z)_i``, plus the Lipschitz
term on ``x_i``::

    y_i' = P y_i + P0 x0 + G z_i + H (L1 z)_i + g_i(t) + [gamma nl(x_i); 0; 0],
    z    = L1 (x - d(t)) + L2 x0^T,

and the outputs (e_i, w_til_i, u_i) are the same kind of function without the Lipschitz
term. The per-agent blocks ``P, P0, G, H`` are not written here: they are derivatives of
the system's own vector field and output functions (:func:`agent_maps`), taken inside the
traced program (so they stay differentiable in c, K, the observer gain, S_true and gamma),
with the graph reduced to one leader edge of weight ``a``: the block of follower 1 is then
``P + a G + a^2 H`` on its x-columns, read off by derivatives in ``a`` at 0 (exact for a
polynomial). ``g_i(t)`` is the same functions at y = 0 with no edge and gamma = 0.

Layout: ``x0 (n, B)``, agents ``(N, p, B)``: every product with a per-agent block is an
element-wise multiply-add over the runs axis, which XLA fuses into a few loops; a run's
numbers never depend on the other runs of the block (no operation mixes runs). The
Laplacian is applied as

* ``"sparse"``: the system's edge list, ``segment_sum`` over the edges (O(E) per run);
* ``"dense"``: a contraction with the ``(N, N + 1)`` adjacency rows (O(N^2) per run);
* per-run graphs ``(B, N + 1, N + 1)`` or a traced dense ``params.graph``: an edge list
  over every ordered pair with the weights read from the adjacency (O(N^2) per run).

The traced program does not depend on N: no Python loop over agents, state rows or edges.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import EdgeWeights, FormationSystem, Params, State

__all__ = ["AgentMaps", "NetworkRK4", "agent_maps"]


class AgentMaps(NamedTuple):
    """Per-follower affine map ``out_i = P y_i + P0 x0 + G z_i + H (L1 z)_i + g_i(t)``.

    Attributes:
        P: ``(k, p)`` on the follower's own state ``(x_i, w_i, eta_i)``.
        P0: ``(k, n)`` on the leader's state.
        G: ``(k, n)`` on the relative state z_i of Eq. (5).
        H: ``(k, n)`` on ``(L1 z)_i`` (None: the map does not use it).
    """

    P: Any
    P0: Any
    G: Any
    H: Any


def _probe_state(system: FormationSystem, yi, x0, dtype) -> State:
    """A state that is zero except follower 1's ``(x, w, eta) = yi`` and the leader x0."""
    N, n, _, s = system.dims
    z = jnp.zeros((N, n + 2 * s), dtype).at[0].set(yi)
    return State(leader=x0, x=z[:, :n], w=z[:, n : n + s], eta=z[:, n + s :])


def _probe_graph(a):
    """One edge, leader -> follower 1, of weight a (then z_1 = a (x_1 - d_1 - x0) and
    (L1 z)_1 = a z_1: the follower's block is P + a G + a^2 H on its x-columns)."""
    one = jnp.reshape(a, (1,))
    return EdgeWeights(np.array([1], np.int32), np.array([0], np.int32), one)


def agent_maps(system: FormationSystem, params: Params, fn, dtype, coupled=True) -> AgentMaps:
    """The blocks of ``fn(t, y, params) -> (N, k)`` (the vector field's follower part or an
    output) from ``fn`` itself at gamma = 0 and t = 0: its Jacobian in follower 1's state
    with one leader edge of weight a is ``J(a) = P + a G + a^2 H`` on the x-columns, read
    at a = 0, 1, -1 (``coupled=False``: fn does not use ``L1 z``, H = 0)."""
    _, n, _, s = system.dims
    p0 = params._replace(gamma=jnp.zeros((), dtype))
    t0 = jnp.zeros((), dtype)
    zi, zl = jnp.zeros(n + 2 * s, dtype), jnp.zeros(n, dtype)

    def f1(a, yi, x0):
        y = _probe_state(system, yi, x0, dtype)
        return fn(t0, y, p0._replace(graph=_probe_graph(a)))[0]

    J0, J1, Jm = jax.vmap(lambda a: jax.jacfwd(f1, argnums=1)(a, zi, zl))(
        jnp.asarray([0.0, 1.0, -1.0], dtype)
    )
    P0 = jax.jacfwd(f1, argnums=2)(jnp.zeros((), dtype), zi, zl)
    G = (0.5 * (J1 - Jm))[:, :n]
    H = (0.5 * (J1 + Jm) - J0)[:, :n] if coupled else None
    return AgentMaps(P=J0, P0=P0, G=G, H=H)


def _apply(M, X):
    """``M (k, c)`` applied to ``X (..., c, B)`` along the component axis: (..., k, B)."""
    k, c = M.shape
    lead = (1,) * (X.ndim - 2)
    return jnp.sum(M.reshape(*lead, k, c, 1) * X[..., None, :, :], axis=-2)


class NetworkRK4:
    """The pieces the engine's RK4 loop needs for the network kernel.

    Args:
        system: the static problem data.
        params: the scenario (traced); ``params.graph`` None uses the system's graph.
        graphs: optional per-run adjacency ``(B, N + 1, N + 1)`` (traced).
        laplacian: ``"dense"`` or ``"sparse"`` (for the one-graph case).
        phi_rows: ``X (R, B) -> gamma nl(X)`` on rows of n components stacked (callable
            of the engine: the fast sine where it applies).
        dtype: the state's dtype.

    The state is the pytree ``(x0 (n, B), Y (N, p, B))``.
    """

    def __init__(self, system, params, graphs, laplacian, phi_rows, dtype):
        N, n, m, s = system.dims
        self.system, self.params, self.dtype = system, params, dtype
        self.dims = (N, n, m, s)
        self.p = n + 2 * s
        self.phi_rows = phi_rows
        self._lap = self._laplacian(system, params, graphs, laplacian, dtype)

        def follower_field(t, y, pr):
            f = system.vector_field(t, y, pr)
            return jnp.concatenate([f.x, f.w, f.eta], axis=1)

        def outputs(t, y, pr):
            return jnp.concatenate(
                [
                    system.formation_error(t, y, pr),
                    system.observer_error(t, y, pr),
                    system.control_input(t, y, pr),
                ],
                axis=1,
            )

        self._fns = (follower_field, outputs)
        self.field_maps = agent_maps(system, params, follower_field, dtype)
        self.out_maps = agent_maps(system, params, outputs, dtype, coupled=False)
        p0 = params._replace(gamma=jnp.zeros((), dtype), graph=_probe_graph(jnp.zeros((), dtype)))
        self._p0 = p0
        zero = _probe_state(system, jnp.zeros(self.p, dtype), jnp.zeros(n, dtype), dtype)
        self._zero = zero
        t0 = jnp.zeros((), dtype)
        self.A_leader = jax.jacfwd(
            lambda x0: system.vector_field(t0, zero._replace(leader=x0), p0).leader
        )(jnp.zeros(n, dtype))

    # --- the Laplacian ------------------------------------------------------------------

    @staticmethod
    def _laplacian(system, params, graphs, laplacian, dtype):
        """``lap(v (N, k, B), v0 (k, B) | None) -> (L1 v + L2 v0^T) (N, k, B)``.

        The system's graph: its edge list (``"sparse"``) or the contraction with its
        adjacency rows (``"dense"``). A traced dense ``params.graph`` or per-run graphs:
        an edge list over every ordered pair, the weights read from the adjacency (a gather
        and a ``segment_sum`` are faster on XLA:CPU than the contraction, measured)."""
        N = system.n_followers
        if graphs is not None:
            rec, snd = _all_pairs(N)
            w = jnp.asarray(graphs, dtype)[:, rec, snd].T  # (E, B): runs last
            return _edge_lap(rec, snd, w[:, None, :], N)
        g = params.graph
        if g is None:
            adj = np.asarray(system.adjacency)
            if laplacian == "dense":
                a = jnp.asarray(adj[1:], dtype)
                return _dense_lap(a[:, :, None, None], jnp.sum(a, axis=1)[:, None, None])
            rec, snd = np.nonzero(adj)
            return _edge_lap(rec, snd, jnp.asarray(adj[rec, snd], dtype)[:, None, None], N)
        if isinstance(g, EdgeWeights):
            w = jnp.asarray(g.weights, dtype)[:, None, None]
            return _edge_lap(g.receivers, g.senders, w, N)
        rec, snd = _all_pairs(N)
        return _edge_lap(rec, snd, jnp.asarray(g, dtype)[rec, snd][:, None, None], N)

    # --- state conversion ---------------------------------------------------------------

    def pack(self, X):
        """Flat runs-first states ``(B, D)`` -> ``(x0 (n, B), Y (N, p, B))``."""
        N, n, _, s = self.dims
        B = X.shape[0]
        i1, i2, i3 = n, n + N * n, n + N * n + N * s
        parts = [X[:, i1:i2].reshape(B, N, n), X[:, i2:i3].reshape(B, N, s)]
        parts.append(X[:, i3:].reshape(B, N, s))
        return X[:, :i1].T, jnp.moveaxis(jnp.concatenate(parts, axis=2), 0, -1)

    def unpack(self, S):
        """Inverse of :meth:`pack`."""
        _, n, _, s = self.dims
        x0, Y = S
        Y = jnp.moveaxis(Y, -1, 0)
        B = Y.shape[0]
        return jnp.concatenate(
            [
                x0.T,
                Y[:, :, :n].reshape(B, -1),
                Y[:, :, n : n + s].reshape(B, -1),
                Y[:, :, n + s :].reshape(B, -1),
            ],
            axis=1,
        )

    # --- field and outputs --------------------------------------------------------------

    def _forcing(self, k, t):
        """g_i(t) of map k (0 field, 1 outputs) and d(t): the function at y = 0, no edge."""
        g = self._fns[k](t, self._zero, self._p0)
        d = self.system.formation(t, self.params.formation)
        return g.astype(self.dtype), jnp.asarray(d, self.dtype)

    def forcing(self, ts):
        """The field's ``(g(t), d(t))`` at the times ``ts (T,)``: ``(T, N, p), (T, N, n)``
        (computed once for the stages of several steps: one traced copy of the forcing)."""
        return jax.vmap(lambda t: self._forcing(0, t))(jnp.asarray(ts, self.dtype))

    def _affine(self, mp: AgentMaps, g, d, x0, Y):
        n = self.dims[1]
        z = self._lap(Y[:, :n] - d[:, :, None], x0)
        out = _apply(mp.P, Y) + _apply(mp.G, z) + _apply(mp.P0, x0)[None] + g[:, :, None]
        return out if mp.H is None else out + _apply(mp.H, self._lap(z, None))

    def field(self, gd, S):
        """The closed loop on ``(x0, Y)``, with the forcing ``gd = (g(t), d(t))`` of
        :meth:`forcing` at the time wanted."""
        n = self.dims[1]
        x0, Y = S
        dY = self._affine(self.field_maps, *gd, x0, Y)
        phi = self.phi_rows(jnp.concatenate([x0[None], Y[:, :n]], axis=0))
        dY = dY.at[:, :n].add(phi[1:])
        dx0 = _apply(self.A_leader, x0) + phi[0]
        return dx0, dY

    def outputs(self, t, S):
        """``(e, w_til, u)`` as ``(B, 1, N k)`` blocks (agent-major, like the flat layout)."""
        _, n, m, s = self.dims
        x0, Y = S
        g, d = self._forcing(1, jnp.asarray(t, self.dtype))
        out = jnp.moveaxis(self._affine(self.out_maps, g, d, x0, Y), -1, 0)  # (B, N, q)
        B = out.shape[0]
        return tuple(
            out[:, :, a:b].reshape(B, 1, -1) for a, b in ((0, n), (n, n + s), (n + s, n + s + m))
        )


def _all_pairs(N):
    """Every ordered pair j -> i (i = 1..N followers, j = 0..N, j != i), receivers sorted."""
    rec, snd = np.nonzero(1 - np.eye(N + 1)[1:])
    return (rec + 1).astype(np.int32), snd.astype(np.int32)


def _dense_lap(a, deg):
    """Laplacian from adjacency rows ``a (N, N + 1, 1 | k?, B | 1)`` and in-degrees."""

    def lap(v, v0):
        v0 = jnp.zeros_like(v[0]) if v0 is None else v0
        V = jnp.concatenate([v0[None], v], axis=0)  # (N + 1, k, B)
        return deg * v - jnp.sum(a * V[None], axis=1)

    return lap


def _edge_lap(receivers, senders, w, N):
    """``z_i = sum_k w_k (v_i - v_{s_k})`` over the edges k with ``r_k = i``: a gather and
    a ``segment_sum`` (O(E) per run); ``w`` is ``(E, 1, 1)`` or per run ``(E, 1, B)``."""
    sorted_ = isinstance(receivers, np.ndarray) and bool(np.all(np.diff(receivers) >= 0))
    r, snd = jnp.asarray(receivers), jnp.asarray(senders)

    def lap(v, v0):
        v0 = jnp.zeros_like(v[0]) if v0 is None else v0
        V = jnp.concatenate([v0[None], v], axis=0)
        diff = w * (V[r] - V[snd])
        return jax.ops.segment_sum(diff, r - 1, num_segments=N, indices_are_sorted=sorted_)

    return lap
