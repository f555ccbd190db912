"""The closed-loop network: protocol (5), observer (6), agents (1), exosystems (2).

State layout (a :class:`State` NamedTuple): the leader ``x0 (n,)``, followers
``x (N, n)``, their disturbances ``w (N, s)`` and observer states ``eta (N, s)``. All
agents are handled at once in Laplacian form; there is no Python loop over agents.

Tunable quantities live in :class:`Params` (c, K, observer gain, gamma, the true
exosystem matrix and the formation parameters) so ``jax.jit`` traces them as values:
changing them neither recompiles nor hides them from gradients.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_matrix, positive_scalar, warn_if_no_x64
from ._errors import ShapeError
from .graph import Graph
from .model import AgentModel, Formation, check_formation_feasibility, input_decomposition
from .stability import check_error_system

__all__ = [
    "EdgeWeights",
    "FormationSystem",
    "Params",
    "State",
    "error_system_matrix",
    "vector_field",
]


class State(NamedTuple):
    """Closed-loop state: leader, followers, disturbances, observer internal states."""

    leader: Any  # (n,)
    x: Any  # (N, n)
    w: Any  # (N, s)
    eta: Any  # (N, s)


class Params(NamedTuple):
    """Everything that may be tuned, swept or differentiated.

    Attributes:
        c: coupling gain of protocol (5), scalar.
        K: feedback gain ``(m, n)``, Eq. (10).
        observer_gain: the observer gain L ``(s, n)`` of (6), (11) (not the Laplacian).
        gamma: scale of the nonlinearity, ``phi = gamma * nonlinearity``.
        S_true: ``(s, s)`` exosystem that actually generates w (the observer uses the
            model's S); equal to it unless a mismatch is being studied.
        formation: pytree of formation parameters passed to ``d(t, params)``.
        graph: ``None`` (the system's nominal graph, ``system.L1``/``system.L2``) or the
            graph as traced data: a dense ``(N + 1, N + 1)`` adjacency (leader first, row i
            lists whom i hears) or an :class:`EdgeWeights` edge list; see
            :meth:`FormationSystem.laplacian_apply`.
    """

    c: Any
    K: Any
    observer_gain: Any
    gamma: Any
    S_true: Any
    formation: Any
    graph: Any = None


class EdgeWeights(NamedTuple):
    """A sparse graph as data: edge k carries information ``senders[k] -> receivers[k]``.

    Node 0 is the leader, 1..N the followers (``receivers`` are never 0). ``weights`` are
    traced (differentiable); the indices are integer arrays of the same length.
    """

    receivers: Any
    senders: Any
    weights: Any


class FormationSystem(eqx.Module):
    """The leader-follower network with disturbance observers: static problem data.

    Args:
        model: the agent model (A, B, F, S, nonlinearity, gamma).
        graph: the communication graph (Assumption 4 checked by Graph).
        formation: the formation d(t); condition (26) of Remark 3 is checked on
            ``feasibility_grid`` and the command input ``v_i = -Bbar A d_i + Bbar d_i'``
            is built from it.
        feasibility_grid: times for the Remark 3 check (default 0..60 s); a simulation
            past its last time checks the rest of its horizon.

    Raises:
        ShapeError: if the graph, model and formation disagree on N or n.
        FormationFeasibilityError: if Remark 3 fails.
    """

    model: AgentModel
    A: jax.Array
    B: jax.Array
    F: jax.Array
    S: jax.Array
    L1: jax.Array
    L2: jax.Array
    Bbar: jax.Array
    formation: Formation
    adjacency: np.ndarray
    feasibility_horizon: float = eqx.field(static=True)

    def __init__(
        self, model: AgentModel, graph: Graph, formation: Formation, *, feasibility_grid=None
    ):
        if formation.n != model.n:
            raise ShapeError(
                f"`formation` has state dimension {formation.n}, the model has n = {model.n}"
            )
        if formation.n_followers != graph.n_followers:
            raise ShapeError(
                f"`formation` has {formation.n_followers} followers, the graph has "
                f"{graph.n_followers}"
            )
        warn_if_no_x64("formjax.FormationSystem")
        report = check_formation_feasibility(model, formation, feasibility_grid)
        # simulations beyond this time re-check Remark 3 up to their horizon
        self.feasibility_horizon = report.t_max
        self.model = model
        self.A, self.B, self.F, self.S = (
            np.asarray(a) for a in (model.A, model.B, model.F, model.S)
        )
        self.L1 = np.asarray(graph.L1)
        self.L2 = np.asarray(graph.L2)
        self.Bbar = input_decomposition(model.B)[0]
        self.formation = formation
        self.adjacency = np.asarray(graph.adjacency)

    @property
    def graph(self) -> Graph:
        """The communication graph, rebuilt from ``adjacency`` (the system itself keeps
        only the NumPy arrays it needs: L1, L2 and the adjacency)."""
        return Graph(self.adjacency)

    @property
    def n_followers(self) -> int:
        """N, the number of followers (the leader is not counted)."""
        return int(self.L1.shape[0])

    @property
    def dims(self) -> tuple[int, int, int, int]:
        """(N, n, m, s)."""
        return self.n_followers, self.model.n, self.model.m, self.model.s

    # --- parameters and states ---------------------------------------------------

    def make_params(
        self, c, K, observer_gain, *, gamma=None, S_true=None, formation=None
    ) -> Params:
        """Validated :class:`Params` (shapes checked, NumPy float64 arrays).

        The linear error system (14)/(16) is checked for every eigenvalue of L1; an
        unstable loop warns (:class:`~formjax.UnstableLoopWarning`) naming the mode.
        ``gamma`` defaults to the model's ``gamma`` (a default only: Params is where
        the simulation reads gamma and the formation parameters).

        Raises:
            ShapeError: e.g. "`K` must have shape (1, 2), got (2, 1)".
        """
        _, n, m, s = self.dims
        params = Params(
            c=np.float64(positive_scalar("c", c, allow_zero=True)),
            K=as_matrix("K", np.atleast_2d(np.asarray(K, float)), (m, n)),
            observer_gain=as_matrix("observer_gain", observer_gain, (s, n)),
            gamma=np.float64(
                self.model.gamma
                if gamma is None
                else positive_scalar("gamma", gamma, allow_zero=True)
            ),
            S_true=as_matrix("S_true", self.S if S_true is None else S_true, (s, s)),
            formation=self.formation.params if formation is None else formation,
        )
        check_error_system(self, params)
        return params

    def check_state(self, y: State) -> State:
        """Check the shapes of a state; returns it unchanged."""
        N, n, _, s = self.dims
        for name, val, shape in (
            ("leader", y.leader, (n,)),
            ("x", y.x, (N, n)),
            ("w", y.w, (N, s)),
            ("eta", y.eta, (N, s)),
        ):
            if tuple(jnp.shape(val)) != shape:
                raise ShapeError(
                    f"state.{name} must have shape {shape}, got {tuple(jnp.shape(val))}"
                )
        return y

    # --- the vector field ----------------------------------------------------------

    def phi(self, x, gamma):
        """gamma * nonlinearity applied to each row of ``x`` (..., n)."""
        f = self.model.nonlinearity
        flat = x.reshape(-1, x.shape[-1])
        return gamma * jax.vmap(f)(flat).reshape(x.shape)

    def laplacian_apply(self, params: Params, v, v0=None):
        """``L1 v + L2 v0^T`` for ``v (N, k)``, ``v0 (k,)`` (omitted: 0) with the params' graph.

        ``params.graph`` None uses the nominal ``L1``/``L2`` matrices; a dense adjacency
        ``a`` gives ``z_i = sum_j a_ij (v_i - v_j)`` over nodes j = 0..N with ``v_0 = v0``
        (a contraction); an :class:`EdgeWeights` list gives the same by ``segment_sum``
        over the edges. Either way the traced program does not grow with N.
        """
        g = params.graph
        if g is None:
            out = self.L1 @ v
            return out if v0 is None else out + self.L2[:, None] * v0[None, :]
        v0 = jnp.zeros_like(v[0]) if v0 is None else v0
        V = jnp.concatenate([v0[None, :], v], axis=0)
        if isinstance(g, EdgeWeights):
            r = jnp.asarray(g.receivers)
            diff = jnp.asarray(g.weights)[:, None] * (V[r] - V[jnp.asarray(g.senders)])
            return jax.ops.segment_sum(diff, r - 1, num_segments=v.shape[0])
        a = jnp.asarray(g)[1:]
        # a broadcast product and a sum, not `a @ V`: batched over runs, a matmul becomes
        # one tiny GEMM call per run on XLA:CPU
        return jnp.sum(a, axis=1)[:, None] * v - jnp.sum(a[:, :, None] * V[None, :, :], axis=1)

    def relative_state(self, t, y: State, params: Params):
        """z_i of Eq. (5): ``sum_j a_ij [(x_i - d_i) - (x_j - d_j)]`` with d_0 = 0, (N, n)."""
        d = self.formation(t, params.formation)
        return self.laplacian_apply(params, y.x - d, y.leader)

    def command_input(self, t, params: Params):
        """v_i = -Bbar A d_i + Bbar d_i' of Remark 3, shape (N, m)."""
        d, dd = self.formation.value_and_rate(t, params.formation)
        return (dd - d @ self.A.T) @ self.Bbar.T

    def vector_field(self, t, y: State, params: Params) -> State:
        """The closed loop (1), (2), (5), (6) with v_i of Remark 3.

        Equations, for all followers at once (rows are agents)::

            z     = L1 (x - d) + L2 x0^T                          (5)
            w_hat = eta + z L^T                                   (6)
            u     = c z K^T + v - w_hat F^T                       (5)
            x'    = x A^T + u B^T + gamma nl(x) + w F^T B^T        (1), phi = gamma nl
            w'    = w S_true^T                                    (2)
            eta'  = eta S^T + z (S L - L A)^T - c (L1 z) (L B K)^T (6)
            x0'   = A x0 + gamma phi(x0)                          (leader, u0 = 0, w0 = 0)
        """
        A, B, F, S = self.A, self.B, self.F, self.S
        Lo, K, c = params.observer_gain, params.K, params.c
        z = self.relative_state(t, y, params)
        w_hat = y.eta + z @ Lo.T
        u = c * (z @ K.T) + self.command_input(t, params) - w_hat @ F.T
        dx = y.x @ A.T + u @ B.T + self.phi(y.x, params.gamma) + y.w @ (B @ F).T
        dw = y.w @ params.S_true.T
        L1z = self.laplacian_apply(params, z)
        deta = y.eta @ S.T + z @ (S @ Lo - Lo @ A).T - c * L1z @ (Lo @ B @ K).T
        dleader = A @ y.leader + self.phi(y.leader, params.gamma)
        return State(leader=dleader, x=dx, w=dw, eta=deta)

    # --- outputs ---------------------------------------------------------------------

    def formation_error(self, t, y: State, params: Params):
        """e_i = x_i - d_i - x_0, shape (N, n)."""
        return y.x - self.formation(t, params.formation) - y.leader[None, :]

    def observer_error(self, t, y: State, params: Params):
        """w_til_i = w_hat_i - w_i (the paper's sign), shape (N, s)."""
        z = self.relative_state(t, y, params)
        return y.eta + z @ params.observer_gain.T - y.w

    def control_input(self, t, y: State, params: Params):
        """u_i of protocol (5), shape (N, m)."""
        z = self.relative_state(t, y, params)
        w_hat = y.eta + z @ params.observer_gain.T
        return params.c * (z @ params.K.T) + self.command_input(t, params) - w_hat @ self.F.T

    def observer_initial_state(self, t0, x, leader, params: Params, w_hat0=None):
        """eta(0) such that w_hat(0) = w_hat0 (default 0, i.e. eta(0) = -L z(0)).

        The paper's Fig. 6 shows w_hat(0) = L z(0), which is eta(0) = 0; that is the
        default of the samplers. This helper serves other choices.
        """
        y = State(
            leader=leader,
            x=x,
            w=jnp.zeros((x.shape[0], self.model.s)),
            eta=jnp.zeros((x.shape[0], self.model.s)),
        )
        z = self.relative_state(t0, y, params)
        target = jnp.zeros_like(y.eta) if w_hat0 is None else w_hat0
        return target - z @ params.observer_gain.T


def error_system_matrix(system: FormationSystem, params: Params) -> np.ndarray:
    """The stacked linear part of (14) and (16) in the unknowns ``(e, w_til)``.

        [e' ; w_til'] = [[I (x) A + c L1 (x) B K,  -(I (x) B F)],
                         [0,                        I (x) S - L1 (x) L B F]] [e; w_til]
                        + [I; L1 (x) L] eps

    Agent-major ordering (e_1, ..., e_N, w_til_1, ..., w_til_N). Built in NumPy.

    Raises:
        ProblemSizeError: above :data:`formjax._size.MAX_DENSE_STATE` rows (its modes come
            from :func:`formjax.stability.error_system_modes` without forming it).
    """
    from ._size import MAX_DENSE_STATE, check_size

    N, n, _, s = system.dims
    check_size("the dense error system (14)/(16)", "N (n + s)", N * (n + s), MAX_DENSE_STATE)
    A, B, F, S = (np.asarray(a) for a in (system.A, system.B, system.F, system.S))
    L1 = np.asarray(system.L1)
    K, Lo, c = np.asarray(params.K), np.asarray(params.observer_gain), float(params.c)
    top = np.hstack([np.kron(np.eye(N), A) + c * np.kron(L1, B @ K), -np.kron(np.eye(N), B @ F)])
    bot = np.hstack([np.zeros((N * s, N * n)), np.kron(np.eye(N), S) - np.kron(L1, Lo @ B @ F)])
    return np.vstack([top, bot])


def vector_field(t, y: State, args) -> State:
    """Functional form of :meth:`FormationSystem.vector_field` for diffrax and jit.

    Args:
        t: time.
        y: the :class:`State`.
        args: ``(system, params)``; both are pytrees, so ``jax.jit(vector_field)``
            traces every array in them and changing c, K or the observer gain does not
            recompile.
    """
    system, params = args
    return system.vector_field(t, y, params)
