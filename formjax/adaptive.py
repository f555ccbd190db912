"""A fully distributed variant of the protocol: adaptive coupling gains (Remark 4).

The static protocol (5)-(6) needs one global number, the coupling gain
``c >= 2 q_max / p0`` of Lemma 1, which depends on the whole Laplacian. Here every
follower integrates its own gain ``c_i(t)`` from what it hears, so no follower needs
the eigenvalues of L1, q, p0 or c_min.

Construction followed. The gain law is the node-based adaptive protocol of

* Z. Li, G. Wen, Z. Duan, W. Ren, "Designing fully distributed consensus protocols for
  linear multi-agent systems with directed graphs", IEEE Trans. Automatic Control
  60(4):1152-1157, 2015 (leader-follower case, directed graph with a spanning tree
  rooted at the leader): ``u_i = (c_i + rho_i) K xi_i``, ``c_i' = xi_i^T Gamma xi_i``,
  ``rho_i = xi_i^T P xi_i``, ``Gamma = P B B^T P``, ``K = -B^T P``, where P > 0 solves
  ``A^T P + P A - 2 P B B^T P < 0`` (their P^{-1}; our P is the paper's W^{-1} of (10));

with ``rho_weight = 0`` it is the simpler node-based law ``u_i = c_i K xi_i`` of
Z. Li, W. Ren, X. Liu, L. Xie, "Distributed consensus of linear multi-agent systems
with adaptive dynamic protocols", Automatica 49(7):1986-1995, 2013, proven there for
undirected graphs. Here xi_i is the relative state z_i of (5).

What is this module's own adaptation (not in those papers):

1. **Disturbance observer (6).** The paper's observer cancels the neighbours' feedback
   inputs through the term ``c L B K sum_j l_ij z_j``. With per-follower gains the
   neighbours' inputs are ``g_j K z_j``, ``g_j = c_j + rho_j``, so the term becomes
   ``L B K sum_j l_ij g_j z_j``: each follower uses its in-neighbours' z_j and c_j (one
   hop further than z_i itself, as Remark 2 already notes for the static observer).
   With it, the observer error obeys **exactly** the static error equation (16),
   whatever the gains do (proven by the derivation in :func:`adaptive_vector_field`,
   checked along trajectories in the tests).
2. **Leakage and dead zone.** The Lipschitz term ``phi(x_i) - phi(x_0)`` does not vanish
   on the formation (x_i - x_0 = d_i != 0), nor does w_til, so z_i keeps a residual and
   the pure integrator ``c_i' = z_i^T Gamma z_i`` creeps up for ever. The gain law is
   therefore the sigma-modification of robust adaptive control (P. A. Ioannou, J. Sun,
   *Robust Adaptive Control*, Prentice Hall 1996, Sec. 8.5) with an optional dead zone
   delta::

       c_i' = max(z_i^T Gamma z_i - delta, 0) - sigma (c_i - c0)

What is proven and what is only observed:

* Proven here (elementary, the c-equation is linear in c_i with a non-negative input
  r_i = max(z_i^T Gamma z_i - delta, 0)): for sigma > 0,
  ``c_i(t) = c0 + (c_i(0) - c0) e^{-sigma t} + int_0^t e^{-sigma (t - s)} r_i(s) ds``,
  hence ``min(c_i(0), c0) <= c_i(t)`` and
  ``c_i(t) <= c0 + (c_i(0) - c0) e^{-sigma t} + (1 - e^{-sigma t}) max_{s <= t} r_i(s) / sigma``
  (:func:`gain_bound`): the gains stay bounded whenever the relative states do, and
  ``limsup c_i <= c0 + limsup r_i / sigma``. The observer identity (16) of item 1.
* Proven in the cited papers, for their setting only: with no disturbance, no
  nonlinearity, no formation and sigma = delta = 0, z -> 0 and every c_i converges
  (directed graphs with rho_weight = 1; undirected graphs for rho_weight = 0).
* **Not proven:** uniform ultimate boundedness of the full adaptive loop with the
  observer, the Lipschitz term and sigma-modification, and anything for rho_weight = 0
  on directed graphs. These are observed in simulation (tests and
  :func:`formjax.protocols.compare_protocols`), not certified.

Layout. :class:`AdaptiveState` is :class:`formjax.State` plus the gains ``c (N,)``;
:class:`AdaptiveParams` holds everything tunable. :func:`adaptive_vector_field` is the
one pure vector field ``f(t, y, (system, params))``; it evaluates the static vector
field of :mod:`formjax.dynamics` at the per-follower gains and adds only what differs.
:func:`simulate_adaptive` integrates one run with diffrax. :mod:`formjax.adaptive_engine`
carries the gains in a batched state ``(B, D + N)`` (checked fixed-step RK4, the graph of
each run as traced data); :func:`formjax.protocols.compare_protocols` runs Monte Carlo
comparisons on it against the static protocol on the batched engine
(:func:`formjax.study_columns`), and :func:`formjax.run_study` takes AdaptiveParams for a
stored, resumable study of the adaptive protocol alone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_matrix, positive_scalar, warn_if_no_x64
from ._errors import AssumptionError, ShapeError
from .dynamics import FormationSystem, Params, State
from .examples import ring_formation
from .graph import random_spanning_digraph
from .model import Formation
from .simulate import (
    DEFAULT_ATOL,
    DEFAULT_MAX_STEPS,
    DEFAULT_RTOL,
    STATUS_MAX_STEPS,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    Trajectory,
    default_solver,
)

if TYPE_CHECKING:  # annotations only; diffrax is imported where a run is solved
    import diffrax

__all__ = [
    "AdaptiveParams",
    "AdaptiveState",
    "adaptive_params",
    "adaptive_state",
    "adaptive_vector_field",
    "feedback_gains",
    "gain_bound",
    "random_graph_systems",
    "simulate_adaptive",
]


# State's fields (leader (n,), x (N, n), w (N, s), eta (N, s)) followed by c (N,)
_AdaptiveFields = NamedTuple("_AdaptiveFields", [(f, Any) for f in (*State._fields, "c")])


class AdaptiveState(_AdaptiveFields):
    """The closed-loop :class:`formjax.State` plus the per-follower coupling gains c (N,)."""

    __slots__ = ()

    @property
    def base(self) -> State:
        """The state without the gains."""
        return State(*self[: len(State._fields)])


class AdaptiveParams(NamedTuple):
    """Everything tunable in the adaptive loop (all arrays; traced by jit).

    Attributes:
        K: feedback gain ``(m, n)``.
        observer_gain: observer gain L ``(s, n)`` of (6) (not the Laplacian).
        gamma: scale of the nonlinearity.
        S_true: exosystem that generates w.
        formation: formation parameters for ``d(t, params)``.
        Gamma: ``(n, n)`` adaptation weight of ``c_i' = z_i^T Gamma z_i - ...``.
        sigma: leakage rate (sigma-modification), >= 0.
        c0: the value the leakage pulls the gains towards (also their default start).
        dead_zone: delta, no adaptation while ``z_i^T Gamma z_i <= delta``.
        P: ``(n, n)`` matrix of ``rho_i = z_i^T P z_i`` (Li et al. 2015).
        rho_weight: 1 for the directed-graph law ``g_i = c_i + rho_i``, 0 for ``g_i = c_i``.
        graph: None (the system's graph); kept for :class:`formjax.Params` compatibility,
            whose relative state (5) reads it.
    """

    K: Any
    observer_gain: Any
    gamma: Any
    S_true: Any
    formation: Any
    Gamma: Any
    sigma: Any
    c0: Any
    dead_zone: Any
    P: Any
    rho_weight: Any
    graph: Any = None

    def static(self, c) -> Params:
        """The static :class:`formjax.Params` with coupling gain ``c`` (scalar or (N, 1))."""
        shared = {f: getattr(self, f) for f in Params._fields if f != "c"}
        return Params(c=c, **shared)


def adaptive_params(
    system: FormationSystem,
    K,
    observer_gain,
    *,
    Gamma=None,
    gamma_weight: float = 1.0,
    sigma: float = 0.05,
    c0: float = 1.0,
    dead_zone: float = 0.0,
    P=None,
    rho_weight: float = 0.0,
    gamma=None,
    S_true=None,
    formation=None,
) -> AdaptiveParams:
    """Validated :class:`AdaptiveParams` from agent-level data only (no graph quantity).

    Args:
        system: the network (gives n, m, s and the model).
        K, observer_gain: the feedback and observer gains (e.g. the published ones).
        Gamma: adaptation weight; default ``gamma_weight * K^T K`` (= P B B^T P).
        gamma_weight: scalar weight of the default Gamma (> 0).
        sigma: leakage rate (>= 0; 0 gives the pure integrator, which may drift).
        c0: leakage target and default initial gain (>= 0).
        dead_zone: delta >= 0.
        P: ``(n, n)`` with ``B^T P = -K`` and ``A^T P + P A - 2 P B B^T P < 0``; needed
            only when ``rho_weight > 0`` (checked then).
        rho_weight: weight of rho_i (>= 0).
        gamma, S_true, formation: as for :meth:`FormationSystem.make_params`.

    Raises:
        ShapeError: on wrongly shaped gains.
        AssumptionError: when ``rho_weight > 0`` and P violates the conditions above.

    Example:
        >>> import jax
        >>> jax.config.update("jax_enable_x64", True)
        >>> import formjax as fj
        >>> ex = fj.paper_example()
        >>> p = adaptive_params(ex.system, ex.params.K, ex.params.observer_gain, sigma=0.1)
        >>> p.Gamma.shape
        (2, 2)
    """
    base = system.make_params(c0, K, observer_gain, gamma=gamma, S_true=S_true, formation=formation)
    n = system.model.n
    Kn = np.asarray(base.K)
    if Gamma is None:
        Gamma = positive_scalar("gamma_weight", gamma_weight) * Kn.T @ Kn
    Gamma = as_matrix("Gamma", Gamma, (n, n))
    if np.linalg.eigvalsh(0.5 * (Gamma + Gamma.T)).min() < -1e-12 * max(1.0, abs(Gamma).max()):
        raise ValueError("`Gamma` must be positive semidefinite")
    rho_weight = positive_scalar("rho_weight", rho_weight, allow_zero=True)
    if P is None:
        if rho_weight > 0:
            raise ValueError("`rho_weight` > 0 needs `P` (rho_i = z_i^T P z_i)")
        P = np.zeros((n, n))
    P = as_matrix("P", P, (n, n))
    if rho_weight > 0:
        _check_riccati_matrix(system, Kn, P)
    return AdaptiveParams(
        K=base.K,
        observer_gain=base.observer_gain,
        gamma=base.gamma,
        S_true=base.S_true,
        formation=base.formation,
        Gamma=Gamma,
        sigma=np.float64(positive_scalar("sigma", sigma, allow_zero=True)),
        c0=np.float64(positive_scalar("c0", c0, allow_zero=True)),
        dead_zone=np.float64(positive_scalar("dead_zone", dead_zone, allow_zero=True)),
        P=P,
        rho_weight=np.float64(rho_weight),
    )


def _check_riccati_matrix(system, K, P):
    A, B = np.asarray(system.A), np.asarray(system.B)
    scale = max(1.0, abs(P).max())
    if not np.allclose(P, P.T, atol=1e-12 * scale) or np.linalg.eigvalsh(P).min() <= 0:
        raise AssumptionError("`P` must be symmetric positive definite (Li et al. 2015)")
    if np.abs(B.T @ P + K).max() > 1e-9 * scale:
        raise AssumptionError(
            f"`P` must satisfy K = -B^T P (Eq. (10)); max |B^T P + K| = "
            f"{np.abs(B.T @ P + K).max():.3g}"
        )
    ric = A.T @ P + P @ A - 2 * P @ B @ B.T @ P
    top = np.linalg.eigvalsh(0.5 * (ric + ric.T)).max()
    if top >= 0:
        raise AssumptionError(
            f"`P` must satisfy A^T P + P A - 2 P B B^T P < 0 (Li et al. 2015); its largest "
            f"eigenvalue is {top:.3g}"
        )


def adaptive_state(y: State, c) -> AdaptiveState:
    """Extend a :class:`formjax.State` (e.g. from :func:`formjax.sample_run`) by gains ``c``."""
    N = jnp.shape(y.x)[0]
    c = jnp.broadcast_to(jnp.asarray(c, dtype=jnp.result_type(y.x)), (N,))
    return AdaptiveState(*y, c)


def _quadratic(z, M):
    """Row-wise z_i^T M z_i, shape (N,)."""
    return jnp.sum((z @ M) * z, axis=-1)


def feedback_gains(z, c, params: AdaptiveParams):
    """Each follower's feedback gain ``g_i = c_i + rho_weight z_i^T P z_i``, shape (N,).

    Row i uses only follower i's own z_i and c_i.
    """
    return c + params.rho_weight * _quadratic(z, params.P)


def gain_rate(z, c, params: AdaptiveParams):
    """``c_i' = max(z_i^T Gamma z_i - delta, 0) - sigma (c_i - c0)``, shape (N,) (own data)."""
    drive = jnp.maximum(_quadratic(z, params.Gamma) - params.dead_zone, 0.0)
    return drive - params.sigma * (c - params.c0)


def adaptive_vector_field(t, y: AdaptiveState, args) -> AdaptiveState:
    """The adaptive closed loop, for all followers at once (Laplacian form).

    With ``g_i = c_i + rho_weight z_i^T P z_i`` (rows are agents)::

        z     = L1 (x - d) + L2 x0^T                            (5), row i: i's neighbours
        u     = g z K^T + v - w_hat F^T                          (5) with c -> g_i
        eta'  = eta S^T + z (S L - L A)^T - (L1 (g z)) (L B K)^T  (6) with neighbours' g_j
        c'    = max(diag(z Gamma z^T) - delta, 0) - sigma (c - c0)
        x', w', x0' as in :meth:`formjax.FormationSystem.vector_field`

    It is computed as the static vector field at the per-follower gains ``c = g[:, None]``
    (which already gives u and x', w', x0') plus the one term that differs: the static
    observer uses ``g_i (L1 z)_i`` where the neighbours' inputs need ``(L1 (g z))_i``, so
    eta' gets ``sum_j l_ij (g_i - g_j) z_j (L B K)^T``; the diagonal term cancels and
    only in-neighbours j (``a_ij != 0``) contribute.

    Why (16) survives: with (9) exact, ``e' = A e + B g K z - B F w_til + eps`` row-wise,
    so ``z_i' = sum_j l_ij (A e_j + B g_j K z_j - B F w_til_j + eps_j)``; adding
    ``L z_i'`` to eta_i' the ``L B K sum_j l_ij g_j z_j`` terms cancel and
    ``w_til' = (I (x) S - L1 (x) L B F) w_til + (L1 (x) L) eps``, independent of the gains.

    Args:
        t: time.
        y: the :class:`AdaptiveState`.
        args: ``(system, params)`` with ``params`` an :class:`AdaptiveParams`.
    """
    system, p = args
    z = system.relative_state(t, y, p)
    g = feedback_gains(z, y.c, p)
    static = system.vector_field(t, y.base, p.static(g[:, None]))
    LBK = p.observer_gain @ system.B @ p.K
    # L1 through the params' graph (None: the system's), so a batch may carry its graphs
    L1z, L1gz = system.laplacian_apply(p, z), system.laplacian_apply(p, g[:, None] * z)
    correction = (g[:, None] * L1z - L1gz) @ LBK.T
    return AdaptiveState(
        leader=static.leader,
        x=static.x,
        w=static.w,
        eta=static.eta + correction,
        c=gain_rate(z, y.c, p),
    )


def gain_bound(ts, r, c_init, params: AdaptiveParams):
    """The sigma-modification bounds of the gains along a run (NumPy).

    For ``sigma > 0`` and ``r_i(t) = max(z_i^T Gamma z_i - delta, 0)``::

        lower_i(t) = c0 + (c_i(0) - c0) e^{-sigma t}  (>= min(c_i(0), c0))
        upper_i(t) = lower_i(t) + (1 - e^{-sigma t}) max_{s <= t} r_i(s) / sigma

    Both follow from the variation-of-constants formula of the linear gain equation.
    ``max_{s <= t}`` is taken over the samples given, so the samples must be dense
    enough to catch the peaks of r.

    Args:
        ts: ``(T,)`` times starting at the initial time.
        r: ``(T, N)`` samples of r_i.
        c_init: ``(N,)`` initial gains.
        params: gives sigma and c0.

    Returns:
        ``(lower, upper)``, each ``(T, N)``.
    """
    sigma = float(params.sigma)
    if not sigma > 0:
        raise ValueError(f"`params.sigma` must be > 0 for a gain bound, got {sigma}")
    ts = np.asarray(ts, float)
    decay = np.exp(-sigma * (ts - ts[0]))[:, None]
    c0 = float(params.c0)
    lower = c0 + (np.asarray(c_init, float)[None, :] - c0) * decay
    upper = lower + (1.0 - decay) * np.maximum.accumulate(np.asarray(r, float), axis=0) / sigma
    return lower, upper


def drive(system: FormationSystem, t, y: AdaptiveState, params: AdaptiveParams):
    """``r_i(t) = max(z_i^T Gamma z_i - delta, 0)`` at one time, shape (N,)."""
    z = system.relative_state(t, y, params)
    return jnp.maximum(_quadratic(z, params.Gamma) - params.dead_zone, 0.0)


def adaptive_outputs(system: FormationSystem, t, y: AdaptiveState, params: AdaptiveParams):
    """``(e, w_til, u, g)`` at one time: formation error, observer error, input, gains g_i."""
    z = system.relative_state(t, y, params)
    g = feedback_gains(z, y.c, params)
    static = params.static(g[:, None])
    return (
        system.formation_error(t, y.base, static),
        system.observer_error(t, y.base, static),
        system.control_input(t, y.base, static),
        g,
    )


def _outputs(system, params, ts, ys):
    e, w_til, u, _ = jax.vmap(lambda t, y: adaptive_outputs(system, t, y, params))(ts, ys)
    return e, w_til, u, jnp.linalg.norm(e.reshape(e.shape[0], -1), axis=-1)


def _finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(tree)]))


def _first_step(system, params, y0, t0, t1, controller):
    """``0.01 ||y0|| / ||f(t0, y0)||`` in the tolerances' RMS norm (at most 1e-6 when tiny).

    diffrax (0.7) applies its Hairer-Wanner first-step rule only to a bare ODETerm, and
    ``diffeqsolve`` wraps every term first, so ``dt0=None`` always starts at 0.01 s. From
    large initial errors the rho law's gains g_i = c_i + z_i^T P z_i reach thousands, the
    Jacobian has eigenvalues near -2e4, a first step of 0.01 s overflows, the error
    estimate is NaN, the PID factor becomes NaN and every later step is rejected. This is
    the first half of that rule (the step that makes one Euler step change y by 1 %).
    """
    f0 = adaptive_vector_field(t0, y0, (system, params))
    scale = jax.tree_util.tree_map(lambda y: controller.atol + controller.rtol * jnp.abs(y), y0)

    def rms(tree):
        leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(jnp.divide, tree, scale))
        return jnp.sqrt(jnp.mean(jnp.concatenate([jnp.ravel(a) ** 2 for a in leaves])))

    d0, d1 = rms(y0), rms(f0)
    small = (d0 < 1e-5) | (d1 < 1e-5) | ~jnp.isfinite(d1)
    return jnp.minimum(jnp.where(small, 1e-6, 0.01 * d0 / jnp.where(small, 1.0, d1)), t1 - t0)


@eqx.filter_jit
def _solve_adaptive(system, params, y0, t0, t1, ts, solver, controller, max_steps, bound):
    import diffrax  # imported on first use: a study needs none of it

    def diverged(t, y, args, **kwargs):
        big = jnp.max(jnp.stack([jnp.max(jnp.abs(a)) for a in jax.tree_util.tree_leaves(y)]))
        return ~(_finite(y) & (big < bound))

    # the same solve as formjax.simulate's, with the adaptive vector field and state
    term, event = diffrax.ODETerm(adaptive_vector_field), diffrax.Event(diverged)
    dt0 = _first_step(system, params, y0, t0, t1, controller)
    sol = diffrax.diffeqsolve(
        term, solver, t0, t1, dt0, y0, args=(system, params), saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller, max_steps=max_steps, event=event, throw=False,
    )  # fmt: skip
    R = diffrax.RESULTS
    ok = (sol.result == R.successful) & _finite(sol.ys) & _finite(y0)
    status = jnp.where(
        ok,
        STATUS_OK,
        jnp.where(
            sol.result == R.max_steps_reached,
            STATUS_MAX_STEPS,
            jnp.where(sol.result == R.internal_error, STATUS_SOLVER_FAILED, STATUS_NONFINITE),
        ),
    )
    e, w_til, u, e_norm = _outputs(system, params, sol.ts, sol.ys)
    return Trajectory(
        ts=sol.ts,
        ys=sol.ys,
        formation_error=e,
        observer_error=w_til,
        control_input=u,
        error_norm=e_norm,
        status=status.astype(jnp.int32),
        num_steps=sol.stats["num_steps"],
        num_rejected_steps=sol.stats["num_rejected_steps"],
    )


def simulate_adaptive(
    system: FormationSystem,
    params: AdaptiveParams,
    y0: State | AdaptiveState,
    t1,
    *,
    t0=0.0,
    saveat=None,
    n_save: int = 1001,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    max_steps: int = DEFAULT_MAX_STEPS,
    divergence_threshold: float = 1e12,
) -> Trajectory:
    """Integrate the adaptive closed loop from ``y0`` over ``[t0, t1]`` (one run).

    The solver defaults are those of :func:`formjax.simulate` (Tsit5, PID controller at
    rtol = atol = 1e-8). A plain :class:`formjax.State` starts with ``c_i(0) = c0``.
    Nothing is raised from inside the solve; see ``Trajectory.status``.

    Returns:
        A :class:`formjax.Trajectory` whose ``ys`` is an :class:`AdaptiveState` (the gains
        are ``traj.ys.c``, ``(T, N)``) and whose ``control_input`` uses the adaptive gains.

    Raises:
        ShapeError: if ``y0`` does not match the system's dimensions.
        ValueError: on bad ``t1``, ``n_save``, ``max_steps`` or ``saveat``.

    Example:
        >>> import jax
        >>> jax.config.update("jax_enable_x64", True)
        >>> import formjax as fj
        >>> ex = fj.paper_example()
        >>> p = fj.adaptive_params(ex.system, ex.params.K, ex.params.observer_gain)
        >>> y0 = fj.sample_run(jax.random.PRNGKey(0), 0, ex.system, ex.initial)
        >>> traj = fj.simulate_adaptive(ex.system, p, y0, 10.0, n_save=11)
        >>> bool(traj.ok), traj.ys.c.shape
        (True, (11, 4))
    """
    import diffrax  # imported on first use: a study needs none of it

    N = system.n_followers
    if not isinstance(y0, AdaptiveState):
        y0 = adaptive_state(y0, params.c0)
    system.check_state(y0.base)
    if tuple(jnp.shape(y0.c)) != (N,):
        raise ShapeError(f"state.c must have shape ({N},), got {tuple(jnp.shape(y0.c))}")
    if int(max_steps) < 1:
        raise ValueError(f"`max_steps` must be a positive integer, got {max_steps}")
    warn_if_no_x64("formjax.simulate_adaptive")
    dtype = jnp.result_type(float)
    y0 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), y0)
    gains = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dtype=dtype), params._replace(formation=None)
    )
    params = gains._replace(formation=jax.tree_util.tree_map(jnp.asarray, params.formation))
    if not float(t1) > float(t0):
        raise ValueError(f"`t1` must be greater than t0 = {float(t0)}, got {float(t1)}")
    if saveat is None:
        if int(n_save) < 2:
            raise ValueError(f"`n_save` must be >= 2, got {n_save}")
        ts = np.linspace(float(t0), float(t1), int(n_save))
    else:
        ts = np.asarray(saveat, dtype=float)
        if ts.ndim != 1 or ts.size < 1 or np.any(np.diff(ts) < 0):
            raise ValueError("`saveat` must be a 1-D increasing array of times")
        if ts[0] < float(t0) or ts[-1] > float(t1):
            raise ValueError(f"`saveat` must lie within [t0, t1] = [{float(t0)}, {float(t1)}]")
    solver = default_solver() if solver is None else solver
    return _solve_adaptive(
        system,
        params,
        y0,
        jnp.asarray(t0, dtype),
        jnp.asarray(t1, dtype),
        jnp.asarray(ts, dtype),
        solver,
        diffrax.PIDController(rtol=rtol, atol=atol),
        int(max_steps),
        jnp.asarray(divergence_threshold, dtype),
    )


def random_graph_systems(
    model, n_followers: int, n_graphs: int, *, seed=0, extra_edge_prob: float = 0.2
) -> list[FormationSystem]:
    """Systems on ``n_graphs`` graphs from :func:`formjax.random_spanning_digraph`.

    The formation is the rotating ring of Section 5 with the followers evenly spaced,
    phases ``2 pi (i - 1) / N``; graph k uses ``seed = (seed, k)``.
    """

    ring = {
        "phases": jnp.asarray(2 * np.pi * np.arange(n_followers) / n_followers),
        "radius": jnp.asarray(1.0),
        "omega": jnp.asarray(1.0),
    }
    formation = Formation(ring_formation, ring, n_followers=n_followers, n=2)
    return [
        FormationSystem(
            model,
            random_spanning_digraph(
                n_followers, extra_edge_prob=extra_edge_prob, seed=np.random.SeedSequence([seed, k])
            ),
            formation,
        )
        for k in range(int(n_graphs))
    ]
