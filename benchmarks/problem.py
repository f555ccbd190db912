"""The benchmark problem, in plain NumPy, shared by every baseline.

The closed loop of the paper (agents (1), exosystems (2), protocol (5), observer (6),
command input v_i of Remark 3) is written here again from the equations, without
calling formjax's vector field, so that the baselines and the reference are an
independent check of formjax. Only the problem *data* (matrices, gains, graph,
formation phases) and the initial conditions come from formjax, so that every entry
integrates exactly the same runs.

Flat state layout of one run (length ``n + N n + 2 N s``)::

    [ x0 (n) | x_1 .. x_N (N n) | w_1 .. w_N (N s) | eta_1 .. eta_N (N s) ]

Metric (the one formjax's Monte Carlo engine reports): the ultimate bound
``max_k ||e(t_k)||_2`` over an observation grid ``t_k`` in the tail window
``[T - tau, T]`` with spacing ``obs_dt``, where ``e = x - d - x0`` stacks all
followers (Frobenius norm of the ``(N, n)`` formation error).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

# Benchmarks run in float64 (formjax itself never flips this flag at import).
jax.config.update("jax_enable_x64", True)

__all__ = ["Problem", "make_problem"]


@dataclasses.dataclass(frozen=True)
class Problem:
    """Data of one scenario plus the metric definition.

    Attributes:
        A, B, F, S, S_true: model matrices (S is the observer's model, S_true generates w).
        L1 (N, N), L2 (N,): Laplacian blocks.
        Bbar (m, n): left inverse of B (Remark 3).
        c, K (m, n), Lo (s, n), gamma: gains and Lipschitz scale.
        phases (N,), radius, omega: the ring formation
            ``d_i = r [sin(w t + th_i) - cos(w t + th_i); 2 sin(w t + th_i)]``.
        formation_fn: None (the ring) or any other formation, ``t (..., 1) -> (d, d')``
            each ``(..., N, n)``, written in NumPy (see ``benchmarks/generic_forcing.py``).
        horizon, tail, obs_dt: integrate on [0, horizon]; observe ||e|| on the grid
            ``horizon - tail + k obs_dt``.
    """

    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    S: np.ndarray
    S_true: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    Bbar: np.ndarray
    c: float
    K: np.ndarray
    Lo: np.ndarray
    gamma: float
    phases: np.ndarray
    radius: float
    omega: float
    horizon: float = 60.0
    tail: float = 20.0
    obs_dt: float = 0.05
    formation_fn: object = dataclasses.field(default=None, repr=False, compare=False)
    system: object = dataclasses.field(default=None, repr=False, compare=False)
    params: object = dataclasses.field(default=None, repr=False, compare=False)

    # --- sizes and layout -------------------------------------------------------------

    @property
    def N(self) -> int:
        return self.L1.shape[0]

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def s(self) -> int:
        return self.S.shape[0]

    @property
    def dim(self) -> int:
        """Length of one run's flat state."""
        return self.n + self.N * self.n + 2 * self.N * self.s

    def split(self, y):
        """Views (x0, x, w, eta) of a flat state ``(..., dim)``."""
        N, n, s = self.N, self.n, self.s
        lead = y[..., :n]
        x = y[..., n : n + N * n].reshape(*y.shape[:-1], N, n)
        w = y[..., n + N * n : n + N * n + N * s].reshape(*y.shape[:-1], N, s)
        eta = y[..., n + N * n + N * s :].reshape(*y.shape[:-1], N, s)
        return lead, x, w, eta

    def obs_grid(self) -> np.ndarray:
        """Observation times t_k of the metric."""
        k = round(self.tail / self.obs_dt)
        return self.horizon - self.tail + self.obs_dt * np.arange(k + 1)

    # --- formation -------------------------------------------------------------------

    def formation(self, t):
        """(d, d') at time t, each (N, n); the ring of Section 5 (n = 2) unless
        ``formation_fn`` is given (t broadcasts on leading axes, with a trailing axis 1)."""
        if self.formation_fn is not None:
            return self.formation_fn(t)
        ang = self.omega * t + self.phases
        sa, ca = np.sin(ang), np.cos(ang)
        d = self.radius * np.stack([sa - ca, 2.0 * sa], axis=-1)
        dd = self.radius * self.omega * np.stack([ca + sa, 2.0 * ca], axis=-1)
        return d, dd

    # --- the closed loop, as a typical engineer writes it ------------------------------

    def rhs(self, t, y):
        """Right-hand side of one run, flat ``(dim,)`` -> ``(dim,)`` (Eqs. (1), (2), (5), (6))."""
        lead, x, w, eta = self.split(y)
        d, dd = self.formation(t)
        z = self.L1 @ (x - d) + np.outer(self.L2, lead)  # (5)
        w_hat = eta + z @ self.Lo.T  # (6)
        v = (dd - d @ self.A.T) @ self.Bbar.T  # Remark 3
        u = self.c * z @ self.K.T + v - w_hat @ self.F.T  # (5)
        dx = x @ self.A.T + u @ self.B.T + self.gamma * np.sin(x) + w @ (self.B @ self.F).T
        dw = w @ self.S_true.T
        deta = (
            eta @ self.S.T
            + z @ (self.S @ self.Lo - self.Lo @ self.A).T
            - self.c * (self.L1 @ z) @ (self.Lo @ self.B @ self.K).T
        )
        dlead = self.A @ lead + self.gamma * np.sin(lead)
        return np.concatenate([dlead, dx.ravel(), dw.ravel(), deta.ravel()])

    def error_norm(self, t, y):
        """||e(t)|| for flat states ``(..., dim)`` at time(s) t (broadcast on leading axes)."""
        lead, x, _, _ = self.split(y)
        d, _ = self.formation(np.asarray(t)[..., None])
        e = x - d - lead[..., None, :]
        return np.sqrt(np.sum(e * e, axis=(-1, -2)))

    # --- initial conditions (from formjax, so every entry sees the same runs) --------

    def initial_states(self, runs: int, seed: int = 0, start: int = 0) -> np.ndarray:
        """Flat initial states ``(runs, dim)`` of runs ``start .. start + runs - 1``.

        Uses ``formjax.sample_run(PRNGKey(seed), i, system)``, vmapped over i.
        """
        import jax
        import jax.numpy as jnp

        import formjax

        key = jax.random.PRNGKey(seed)
        system = self.system

        @jax.jit
        def sample(idx):
            st = jax.vmap(lambda i: formjax.sample_run(key, i, system))(idx)
            r = idx.shape[0]
            return jnp.concatenate(
                [st.leader, st.x.reshape(r, -1), st.w.reshape(r, -1), st.eta.reshape(r, -1)], axis=1
            )

        out = []
        chunk = 65536
        for lo in range(start, start + runs, chunk):
            hi = min(lo + chunk, start + runs)
            out.append(np.asarray(sample(jnp.arange(lo, hi))))
        return np.ascontiguousarray(np.concatenate(out, axis=0), dtype=np.float64)

    def with_(self, **kw) -> Problem:
        return dataclasses.replace(self, **kw)


def make_problem(
    n_followers: int | None = None,
    *,
    graph_seed: int = 0,
    horizon: float = 60.0,
    tail: float = 20.0,
    obs_dt: float = 0.05,
) -> Problem:
    """The paper's example (``n_followers=None``) or the same agents on a random digraph.

    Args:
        n_followers: None for Fig. 1's graph (N = 4); otherwise N followers on
            ``formjax.random_spanning_digraph(N, seed=graph_seed)`` with the ring
            formation of Section 5 (phases (i - 1) pi / 2) and the published gains.
        horizon, tail, obs_dt: the metric's time settings.
    """
    import formjax

    ex = formjax.paper_example()
    if n_followers is None:
        system, params = ex.system, ex.params
    else:
        graph = formjax.random_spanning_digraph(n_followers, seed=graph_seed)
        system = formjax.FormationSystem(
            formjax.paper_model(), graph, formjax.paper_formation(n_followers)
        )
        params = system.make_params(ex.params.c, ex.params.K, ex.params.observer_gain)
    return problem_from(system, params, horizon, tail, obs_dt)


def problem_from(
    system, params, horizon: float, tail: float, obs_dt: float = 0.05, formation_fn=None
) -> Problem:
    """The :class:`Problem` (float64 NumPy copies of the matrices) of any paper-type system;
    ``formation_fn``: the NumPy form of a formation other than the ring (then the ring's
    phases, radius and omega are NaN)."""
    f64 = lambda a: np.array(a, dtype=np.float64)  # noqa: E731
    if formation_fn is None:
        fp = params.formation
    else:
        fp = dict(phases=np.full(system.n_followers, np.nan), radius=np.nan, omega=np.nan)
    return Problem(
        A=f64(system.A),
        B=f64(system.B),
        F=f64(system.F),
        S=f64(system.S),
        S_true=f64(params.S_true),
        L1=f64(system.L1),
        L2=f64(system.L2),
        Bbar=f64(system.Bbar),
        c=float(params.c),
        K=f64(params.K),
        Lo=f64(params.observer_gain),
        gamma=float(params.gamma),
        phases=f64(fp["phases"]),
        radius=float(fp["radius"]),
        omega=float(fp["omega"]),
        horizon=float(horizon),
        tail=float(tail),
        obs_dt=float(obs_dt),
        formation_fn=formation_fn,
        system=system,
        params=params,
    )
