"""The uncertainty model: what a robustness study samples per run, and the perturbed loop.

:class:`Uncertainty` is the spec, :func:`sample_realisation` a run's draws from its
uncertainty key (:data:`UNCERTAINTY_STREAM`, see :mod:`formjax.uncertainty`),
:func:`link_sequence` its switching graphs and ``_Loop`` its closed loop. The kernels that
integrate these loops are :mod:`formjax.uncertainty` (fixed step) and, for a time-invariant
study, the batched engine (:mod:`formjax.uncertainty_loops`).

What is sampled, per run:

- **edge weights**: each edge of the run's graph (the system's, or the run's
  :class:`~formjax.RandomDigraph` draw) gets a weight uniform in ``edge_weights``;
- **link failures**: each edge is a two-state Markov chain (up -> down at
  ``failure_rate``, down -> up at ``recovery_rate``, per second), all up at t = 0. The
  chain is sampled exactly at the observation grid ``t_j = j obs_dt`` with the
  two-state transition matrix ``P(h) = exp(Q h)``, and the Laplacian is held constant on
  ``[t_j, t_{j+1})``: switching happens on the observation grid (excursions shorter than
  one interval are missed), independently of the integrator step;
- **plant parameters**: follower i's true ``A_i = A + dA_i`` and ``B_i = B + dB_i`` with
  entries ``N(0, scale^2)`` (``perturbation="gaussian"``) or uniform in
  ``[-scale, scale]`` (``"interval"``); the controller and observer keep the nominal A, B;
  the true exosystem ``S_true = (1 + delta) S`` (every disturbance frequency scaled, delta
  drawn the same way with scale ``frequency``); gamma uniform in the ``gamma`` range;
- **noise**: ``dx_i = f dt + process_noise dW_i`` on every follower state component, and
  ``measurement_noise`` white noise added to each follower's relative measurement z_i
  (which then enters u, the observer and the z shared with neighbours);
- **saturation**: the plant receives ``clip(u_i, -u_max, u_max)`` componentwise.

The closed loop is the one :meth:`FormationSystem.vector_field`; the perturbed plant adds
``x_i dA_i^T + (sat(u_i) + F w_i) B_i^T - (u_i + F w_i) B^T`` to it, and measurement noise
enters by the derivative of that field with respect to an offset of z (exact: the field
is affine in z).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import runge_kutta
from .dynamics import FormationSystem, Params, State
from .sampling import run_key, sample_graph

__all__ = [
    "UNCERTAINTY_STREAM",
    "Realisation",
    "Uncertainty",
    "link_sequence",
    "sample_realisation",
]

#: key stream of the per-run uncertainty draws, apart from x(0)'s and the graph's
UNCERTAINTY_STREAM = 0x756E63


def _nonneg(name, v, *, allow_inf=False):
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise ValueError(f"`{name}` must be a number, got {v!r}")
    v = float(v)
    if math.isnan(v) or v < 0 or (math.isinf(v) and not allow_inf):
        kind = "a number > 0 (inf: none)" if allow_inf else "a finite number >= 0"
        raise ValueError(f"`{name}` must be {kind}, got {v!r}")
    return v


def _range(name, v, *, positive=False):
    if v is None:
        return None
    try:
        lo, hi = (float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a (lo, hi) pair of numbers, got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi) or (positive and lo <= 0):
        bound = "0 < lo" if positive else "0 <= lo"
        raise ValueError(f"`{name}` must be a finite range with {bound} <= hi, got {v!r}")
    return (lo, hi)


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """What a robustness study samples per run (see the module docstring).

    Every field's default switches its model off, so ``Uncertainty()`` is the nominal loop
    (integrated by the fixed-step kernel of this module).

    Args:
        failure_rate: rate (1/s) at which each working edge fails.
        recovery_rate: rate (1/s) at which a failed edge recovers (> 0).
        edge_weights: ``(lo, hi)``: every edge's weight uniform in it, per run (lo > 0).
        process_noise: intensity sigma of the Wiener noise on each follower state
            component (units of x per sqrt(s)).
        measurement_noise: intensity of the white noise on each component of z_i.
        perturbation: ``"gaussian"`` (entries N(0, scale^2)) or ``"interval"`` (uniform in
            [-scale, scale]) for ``A_scale``, ``B_scale`` and ``frequency``.
        A_scale, B_scale: size of each follower's additive perturbation of A and B.
        frequency: relative size of the perturbation of the true exosystem,
            ``S_true = (1 + delta) S`` (delta >= -0.9 is enforced by clipping).
        gamma: ``(lo, hi)``: the run's gamma uniform in it (None: the params' gamma).
        u_max: actuator limit, ``|u_i| <= u_max`` componentwise (inf: none).
        rtol: tolerance of the step check on the ultimate bound (relative).

    Raises:
        ValueError: one line naming the bad argument.
    """

    failure_rate: float = 0.0
    recovery_rate: float = 1.0
    edge_weights: tuple[float, float] | None = None
    process_noise: float = 0.0
    measurement_noise: float = 0.0
    perturbation: str = "gaussian"
    A_scale: float = 0.0
    B_scale: float = 0.0
    frequency: float = 0.0
    gamma: tuple[float, float] | None = None
    u_max: float = math.inf
    rtol: float = 1e-3

    def __post_init__(self):
        for name in (
            "failure_rate",
            "process_noise",
            "measurement_noise",
            "A_scale",
            "B_scale",
            "frequency",
        ):
            object.__setattr__(self, name, _nonneg(name, getattr(self, name)))
        rec = _nonneg("recovery_rate", self.recovery_rate)
        if rec <= 0:
            raise ValueError(f"`recovery_rate` must be > 0, got {self.recovery_rate!r}")
        object.__setattr__(self, "recovery_rate", rec)
        u_max = _nonneg("u_max", self.u_max, allow_inf=True)
        if u_max <= 0:
            raise ValueError(f"`u_max` must be > 0 (inf: no saturation), got {self.u_max!r}")
        object.__setattr__(self, "u_max", u_max)
        rtol = _nonneg("rtol", self.rtol)
        if rtol <= 0:
            raise ValueError(f"`rtol` must be > 0, got {self.rtol!r}")
        object.__setattr__(self, "rtol", rtol)
        if self.perturbation not in ("gaussian", "interval"):
            raise ValueError(
                f"`perturbation` must be 'gaussian' or 'interval', got {self.perturbation!r}"
            )
        object.__setattr__(
            self, "edge_weights", _range("edge_weights", self.edge_weights, positive=True)
        )
        object.__setattr__(self, "gamma", _range("gamma", self.gamma))
        if math.isfinite(self.u_max) and self.measurement_noise > 0:
            raise ValueError(
                "`measurement_noise` > 0 with a finite `u_max` is not supported: white noise "
                "through a saturation is not additive noise (use one of them)"
            )

    @property
    def noisy(self) -> bool:
        """Whether a Wiener term is integrated."""
        return self.process_noise > 0 or self.measurement_noise > 0

    @property
    def parametric(self) -> bool:
        """Whether the plant, the true exosystem or gamma is drawn per run."""
        return self.A_scale > 0 or self.B_scale > 0 or self.frequency > 0 or self.gamma is not None

    @property
    def time_invariant(self) -> bool:
        """Whether each run's closed loop is a fixed semilinear loop of its own: no link
        fails, no noise, no saturation; edge weights, plant parameters, the true exosystem
        and gamma may be drawn per run (and the graph, by ``InitialConditions.graphs``).
        Such a study is a per-run study of the batched engine (:mod:`formjax.uncertainty_loops`:
        :class:`WeightedGraphs`, :class:`PerturbedLoops`), integrated by the exponential
        kernel at its large step (:func:`runs_batched`)."""
        return self.failure_rate == 0 and not self.noisy and math.isinf(self.u_max)

    def to_dict(self) -> dict:
        """Plain values (for manifests); inf is written as None."""
        d = dataclasses.asdict(self)
        d["u_max"] = None if math.isinf(self.u_max) else self.u_max
        return d

    def values(self, params: Params) -> dict:
        """The numbers as arrays, traced by the kernel (changing them does not recompile)."""
        return self._values(float(params.gamma))

    def _values(self, gamma: float) -> dict:
        g = (gamma,) * 2 if self.gamma is None else self.gamma
        w = (1.0, 1.0) if self.edge_weights is None else self.edge_weights
        f64 = jnp.result_type(float)
        return {
            k: jnp.asarray(v, f64)
            for k, v in dict(
                failure_rate=self.failure_rate,
                recovery_rate=self.recovery_rate,
                weight_lo=w[0],
                weight_hi=w[1],
                process_noise=self.process_noise,
                measurement_noise=self.measurement_noise,
                A_scale=self.A_scale,
                B_scale=self.B_scale,
                frequency=self.frequency,
                gamma_lo=g[0],
                gamma_hi=g[1],
                u_max=self.u_max,
                interval=float(self.perturbation == "interval"),
            ).items()
        }


class Realisation(NamedTuple):
    """One run's sampled uncertainty (everything but the link chain and the noise path).

    Attributes:
        adjacency: ``(N + 1, N + 1)`` weighted adjacency before failures (leader first).
        dA: ``(N, n, n)`` and dB ``(N, n, m)``: the followers' plant perturbations.
        S_true: ``(s, s)`` the true exosystem.
        gamma: the run's gamma.
        u_max: the actuator limit.
        p_fail, p_recover: per-interval transition probabilities of each edge's chain.
        link_key, noise_key: keys of the link chain and of the Brownian path.
    """

    adjacency: Any
    dA: Any
    dB: Any
    S_true: Any
    gamma: Any
    u_max: Any
    p_fail: Any
    p_recover: Any
    link_key: Any
    noise_key: Any


def _draw(key, shape, scale, interval):
    g = jax.random.normal(key, shape)
    u = jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)
    return scale * jnp.where(interval, u, g)


def sample_realisation(
    system: FormationSystem, values: dict, key, adjacency, obs_dt: float
) -> Realisation:
    """Run's :class:`Realisation` from its uncertainty key (traceable).

    Args:
        system: gives A, B, S and the dimensions.
        values: :meth:`Uncertainty.values`.
        key: the run's uncertainty key.
        adjacency: the run's ``(N + 1, N + 1)`` adjacency (nominal or its random draw).
        obs_dt: the switching interval.
    """
    N, n, m, _ = system.dims
    kw, ka, kb, kf, kg, kl, kn = jax.random.split(key, 7)
    interval = values["interval"] > 0
    a = jnp.asarray(adjacency)
    wts = jax.random.uniform(
        kw, a.shape, minval=values["weight_lo"], maxval=values["weight_hi"], dtype=a.dtype
    )
    delta = jnp.maximum(_draw(kf, (), values["frequency"], interval), -0.9)
    lam, mu = values["failure_rate"], values["recovery_rate"]
    decay = -jnp.expm1(-(lam + mu) * obs_dt)  # 1 - exp(-(lam + mu) h)
    return Realisation(
        adjacency=jnp.where(a > 0, a * wts, 0.0),
        dA=_draw(ka, (N, n, n), values["A_scale"], interval),
        dB=_draw(kb, (N, n, m), values["B_scale"], interval),
        S_true=(1.0 + delta) * jnp.asarray(system.S),
        gamma=jax.random.uniform(kg, (), minval=values["gamma_lo"], maxval=values["gamma_hi"]),
        u_max=values["u_max"],
        p_fail=lam / (lam + mu) * decay,
        p_recover=mu / (lam + mu) * decay,
        link_key=kl,
        noise_key=kn,
    )


def _run_graph_key(graphs, adjacency, key, run_id):
    """``(adjacency, graph ok, uncertainty key)`` of run ``run_id`` of the study key: the
    graph family's draw (``graphs`` None: the fixed ``adjacency``) and the run's key on
    :data:`UNCERTAINTY_STREAM`."""
    if graphs is None:
        a = jnp.asarray(adjacency, jnp.result_type(float))
        ok = jnp.bool_(True)
    else:
        a, ok = sample_graph(graphs, key, run_id)
    return a, ok, run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), run_id)


def _link_step(real: Realisation, up, j):
    """Edge states on interval j from those on interval j - 1 (one exact chain step)."""
    u = jax.random.uniform(jax.random.fold_in(real.link_key, j), up.shape)
    return jnp.where(up, u >= real.p_fail, u < real.p_recover)


def link_sequence(real: Realisation, n_intervals: int):
    """``(n_intervals, N + 1, N + 1)`` adjacency on each ``[t_j, t_{j+1})`` after failures.

    The same chain the kernel integrates (all links up on interval 0); for references.
    """

    def body(up, j):
        up = jnp.where(j == 0, up, _link_step(real, up, j))
        return up, real.adjacency * up

    up0 = jnp.ones(real.adjacency.shape, bool)
    return jax.lax.scan(body, up0, jnp.arange(n_intervals))[1]


class _MeasuredSystem(FormationSystem):
    """The system with an offset ``z_noise`` added to every relative measurement z_i."""

    z_noise: Any = None

    def __init__(self, base: FormationSystem, z_noise):
        for f in dataclasses.fields(base):
            setattr(self, f.name, getattr(base, f.name))
        self.z_noise = z_noise

    def relative_state(self, t, y, params):
        return super().relative_state(t, y, params) + self.z_noise


class _Loop:
    """The uncertain closed loop of one run on one switching interval."""

    def __init__(self, system: FormationSystem, params: Params, real: Realisation, adj):
        self.system = system
        self.real = real
        self.p = params._replace(graph=adj, gamma=real.gamma, S_true=real.S_true)
        self.B = jnp.asarray(system.B)
        self.F = jnp.asarray(system.F)

    def applied_input(self, t, y, sysm=None):
        """(u of (5), the input the plant receives)."""
        u = (self.system if sysm is None else sysm).control_input(t, y, self.p)
        return u, jnp.clip(u, -self.real.u_max, self.real.u_max)

    def drift(self, t, y: State, z_noise=None) -> State:
        """The uncertain closed loop's field; ``z_noise`` is added to every z_i."""
        sysm = self.system if z_noise is None else _MeasuredSystem(self.system, z_noise)
        f = sysm.vector_field(t, y, self.p)
        u, u_sat = self.applied_input(t, y, sysm)
        wf = y.w @ self.F.T
        Bi = self.B[None] + self.real.dB
        extra = (
            jnp.einsum("iab,ib->ia", self.real.dA, y.x)
            + jnp.einsum("iab,ib->ia", Bi, u_sat + wf)
            - (u + wf) @ self.B.T
        )
        return f._replace(x=f.x + extra)

    def step(self, t, y: State, h, dw=None, values=None) -> State:
        """One RK4 step; ``dw`` = (process, measurement) Brownian increments, or None.

        With noise, the increment ``g = G dW`` (state independent: the noise is additive)
        is split around the drift step, ``y+ = RK4_h(y + g / 2) + g / 2``
        (:func:`formjax.runge_kutta.step`)."""
        g = None if dw is None else self.noise(t, y, dw[0], dw[1], values)
        c = jnp.asarray(runge_kutta.RK4.c)

        def field(i, yi):
            return self.drift(t + c[i] * h, yi)

        return runge_kutta.step(field, y, h, runge_kutta.RK4, increment=g)

    def noise(self, t, y, dw_process, dw_meas, values):
        """G dW: process noise on x plus the measurement noise through the loop (exact)."""
        zeros = jnp.zeros_like(y.x)
        _, g = jax.jvp(
            lambda zn: self.drift(t, y, zn), (zeros,), (values["measurement_noise"] * dw_meas,)
        )
        return g._replace(x=g.x + values["process_noise"] * dw_process)

    def outputs(self, t, y):
        s, p = self.system, self.p
        e = s.formation_error(t, y, p)
        wt = s.observer_error(t, y, p)
        _, u_sat = self.applied_input(t, y)
        return e, wt, u_sat
