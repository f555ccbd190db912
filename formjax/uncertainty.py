"""Uncertainty models sampled per run inside the compiled program.

An :class:`Uncertainty` spec describes what a robustness study varies beyond x(0) and the
disturbance: link failures, Wiener process and measurement noise, per-run plant
parameters, random edge weights and actuator saturation. Every random quantity of run i
comes from ``run_key(fold_in(key, UNCERTAINTY_STREAM), i)`` (a stream apart from the
initial state's and the graph's, so adding uncertainty leaves x(0), w(0) and the graph of
run i unchanged), hence a run is reproducible whatever the chunking.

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

Besides the metrics, each run reports ``link_down_fraction`` (the mean fraction of its
links down), ``leader_unheard_tail`` (the fraction of the tail's switching intervals in
which no follower hears the leader) and ``leader_lost`` (no follower hears the leader on
any interval of the tail: the switched graph has no spanning tree rooted at the leader,
Assumption 4, over the whole window the ultimate bound is measured on). A run that lost
the leader is counted and excluded from the statistics like a failed one
(:func:`formjax.montecarlo.summarize`): its tail measures the drift of leaderless
followers, not an ultimate bound.

The closed loop is the one :meth:`FormationSystem.vector_field`; the perturbed plant adds
``x_i dA_i^T + (sat(u_i) + F w_i) B_i^T - (u_i + F w_i) B^T`` to it, and measurement noise
enters by the derivative of that field with respect to an offset of z (exact: the field
is affine in z). The kernel is fixed-step: classical RK4 for the drift, and with noise
the Wiener increment ``g = G dW`` split around it, ``y+ = RK4_h(y + g/2) + g/2``. For
additive noise this has strong order 1 (order 4 without noise); on a linear loop its
stationary covariance is off by about ``(x/2) coth(x/2) - 1 ~ x^2/12`` per mode
(``x = |lambda| h``), where adding ``G dW`` after the step would be off by O(x). The step
obeys the RK4 stability rule and is checked by step doubling on the study's first runs
with the same graph sequence and Brownian path (:func:`resolve_options`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import runge_kutta
from ._sharding import over_runs, program_key
from .dynamics import FormationSystem, Params, State
from .engine import (
    EngineOptions,
    RawMetrics,
    StepChoice,
    StepSizeError,
    _row_sum,
    rk4_stability_limit,
)
from .metrics import chunk_columns, finalize
from .sampling import InitialConditions, _start, run_key, sample_graph

__all__ = [
    "UNCERTAINTY_STREAM",
    "AccuracyWarning",
    "PerturbedLoop",
    "PerturbedLoops",
    "Realisation",
    "Uncertainty",
    "check_uncertainty",
    "link_sequence",
    "resolve_options",
    "run_inputs",
    "runs_batched",
    "sample_realisation",
    "simulate_run",
    "simulate_sde",
    "uncertain_columns",
]

#: key stream of the per-run uncertainty draws, apart from x(0)'s and the graph's
UNCERTAINTY_STREAM = 0x756E63


class AccuracyWarning(UserWarning):
    """The uncertain kernel's step did not meet its tolerance on the pilot runs."""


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
        return (
            self.A_scale > 0 or self.B_scale > 0 or self.frequency > 0 or self.gamma is not None
        )

    @property
    def time_invariant(self) -> bool:
        """Whether each run's closed loop is a fixed semilinear loop of its own: no link
        fails, no noise, no saturation; edge weights, plant parameters, the true exosystem
        and gamma may be drawn per run (and the graph, by ``InitialConditions.graphs``).
        Such a study is a per-run study of the batched engine (:class:`WeightedGraphs`,
        :class:`PerturbedLoops`), integrated by the exponential kernel at its large step
        (:func:`runs_batched`)."""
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


class WeightedGraphs(eqx.Module):
    """Per-run graphs with the edge weights of :attr:`Uncertainty.edge_weights`.

    Run i's graph is ``base``'s draw for run i (or the fixed ``adjacency`` when ``base`` is
    None), each edge weighted by the uniform draw that :func:`sample_realisation` makes
    from run i's uncertainty key: the same weights, bit for bit, as the fixed-step kernel
    of this module gives that run. Used as ``InitialConditions.graphs``, it hands a
    time-invariant uncertain study (:attr:`Uncertainty.time_invariant`) to the batched
    engine's per-run graphs.
    """

    base: Any
    adjacency: Any
    weight_lo: float = eqx.field(static=True)
    weight_hi: float = eqx.field(static=True)

    def check_feasible(self) -> None:
        """The base family's check (Assumption 4 possible at all)."""
        if self.base is not None:
            self.base.check_feasible()

    def sample_run(self, key, run_id):
        """``(weighted adjacency (N + 1, N + 1), ok)`` of run ``run_id`` of the study key."""
        if self.base is None:
            a = jnp.asarray(self.adjacency, jnp.result_type(float))
            ok = jnp.bool_(True)
        else:
            a, ok = sample_graph(self.base, key, run_id)
        ukey = run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), run_id)
        kw = jax.random.split(ukey, 7)[0]  # the weights' key of sample_realisation
        f64 = jnp.result_type(float)
        lo, hi = jnp.asarray(self.weight_lo, f64), jnp.asarray(self.weight_hi, f64)
        wts = jax.random.uniform(kw, a.shape, minval=lo, maxval=hi, dtype=a.dtype)
        return jnp.where(a > 0, a * wts, 0.0), ok


class PerturbedLoop(NamedTuple):
    """One run's time-invariant uncertain loop, as the batched engine's per-run loop
    (:meth:`formjax.engine.BatchEngine.run`): the fields of its :class:`Realisation` that
    a loop without failures, noise and saturation reads.

    Attributes:
        adjacency: ``(N + 1, N + 1)`` weighted adjacency.
        dA, dB: ``(N, n, n)``, ``(N, n, m)`` the followers' plant perturbations.
        S_true: ``(s, s)`` the true exosystem.
        gamma: the run's gamma, or None: the params' gamma.
    """

    adjacency: Any
    dA: Any
    dB: Any
    S_true: Any
    gamma: Any = None

    def loop(self, system: FormationSystem, params: Params, gamma=None) -> _Loop:
        """The run's :class:`_Loop` (the fixed-step kernel's field) at ``gamma`` (default:
        the run's, else the params')."""
        if gamma is None:
            gamma = params.gamma if self.gamma is None else self.gamma
        real = Realisation(
            self.adjacency, self.dA, self.dB, self.S_true, gamma, jnp.inf, 0.0, 0.0, None, None
        )
        return _Loop(system, params, real, self.adjacency)

    def affine_maps(self, system: FormationSystem, params: Params):
        """``t, v -> (y', e, w_til, u)`` on stacked states at gamma = 0: the fixed-step
        kernel's drift (:meth:`_Loop.drift`) and the outputs it reports."""
        from .engine import flatten_state, unflatten_state

        loop = self.loop(system, params, jnp.zeros_like(jnp.asarray(params.gamma)))

        def vf(t, v):
            return flatten_state(system, loop.drift(t, unflatten_state(system, v)))

        def err(t, v):
            return jnp.ravel(system.formation_error(t, unflatten_state(system, v), loop.p))

        def obs(t, v):
            return jnp.ravel(system.observer_error(t, unflatten_state(system, v), loop.p))

        def ctl(t, v):
            return jnp.ravel(loop.applied_input(t, unflatten_state(system, v))[1])

        return vf, err, obs, ctl


class PerturbedLoops(eqx.Module):
    """Per-run loops with the plant, exosystem, gamma and edge-weight draws of a
    time-invariant :class:`Uncertainty`.

    Run i's :class:`PerturbedLoop` comes from :func:`sample_realisation` on run i's
    uncertainty key and graph (``base``'s draw, or the system's), so its draws are those
    the fixed-step kernel gives that run, bit for bit. Used as ``InitialConditions.graphs``,
    it hands a parametric time-invariant study to the batched engine's exponential kernel
    with per-run matrix functions.
    """

    system: Any
    base: Any
    uncertainty: Uncertainty = eqx.field(static=True)

    def check_feasible(self) -> None:
        """The base family's check (Assumption 4 possible at all)."""
        if self.base is not None:
            self.base.check_feasible()

    def sample_run(self, key, run_id):
        """``(PerturbedLoop, ok)`` of run ``run_id`` of the study key."""
        if self.base is None:
            a = jnp.asarray(self.system.adjacency, jnp.result_type(float))
            ok = jnp.bool_(True)
        else:
            a, ok = sample_graph(self.base, key, run_id)
        ukey = run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), run_id)
        # gamma's own value does not matter here: without a gamma range the engine uses
        # the params' (the draw would be that value, lo = hi)
        real = sample_realisation(self.system, self.uncertainty._values(0.0), ukey, a, 1.0)
        gamma = None if self.uncertainty.gamma is None else real.gamma
        return PerturbedLoop(real.adjacency, real.dA, real.dB, real.S_true, gamma), ok


def runs_batched(unc: Uncertainty, system, options: EngineOptions) -> bool:
    """Whether ``run_study`` hands a study with ``unc`` to the batched engine: a
    time-invariant ``unc`` whose per-run loops the engine can integrate (edge weights on
    any kernel; plant, exosystem or gamma draws on the exponential kernel only, which
    ``options`` must resolve to with per-run graphs)."""
    if not unc.time_invariant:
        return False
    return not unc.parametric or options.integrator_for(system, per_run_graph=True) == "exp"


def time_invariant_initial(system, initial: InitialConditions, unc: Uncertainty):
    """``initial`` whose graphs carry ``unc``'s per-run draws, for a time-invariant
    ``unc``: :class:`PerturbedLoops` when the plant, exosystem or gamma is drawn,
    :class:`WeightedGraphs` for edge weights alone, ``initial`` itself for neither."""
    if not unc.time_invariant:
        raise ValueError(
            "the uncertainty is not time-invariant (link failures, noise or saturation)"
        )
    if unc.parametric:
        graphs = PerturbedLoops(system, getattr(initial, "graphs", None), unc)
        return dataclasses.replace(initial, graphs=graphs)
    if unc.edge_weights is None:
        return initial
    graphs = WeightedGraphs(
        getattr(initial, "graphs", None),
        np.asarray(system.adjacency, np.float64),
        float(unc.edge_weights[0]),
        float(unc.edge_weights[1]),
    )
    return dataclasses.replace(initial, graphs=graphs)


def _drawn_columns(loops: PerturbedLoops, params, seed: int, runs) -> tuple:
    """``(gamma, frequency_scale)`` of the given run ids, as the fixed-step kernel
    computes them (:func:`sample_realisation` on the traced values, the same expressions)."""
    system, unc = loops.system, loops.uncertainty
    s_norm2 = float(np.sum(np.asarray(system.S) ** 2))
    runs = np.asarray(runs, np.uint64)
    ids = np.stack([runs >> np.uint64(32), runs & np.uint64(0xFFFFFFFF)], 1).astype(np.uint32)
    adj = jnp.asarray(system.adjacency, jnp.result_type(float))

    @jax.jit
    def draws(values, key, ids):
        def one(rid):
            ukey = run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), rid)
            real = sample_realisation(system, values, ukey, adj, 1.0)
            return real.gamma, jnp.sum(real.S_true * system.S) / max(s_norm2, 1e-300)

        return jax.vmap(one)(ids)

    g, f = draws(unc.values(params), jax.random.PRNGKey(seed), jnp.asarray(ids))
    return np.asarray(g, np.float64), np.asarray(f, np.float64)


def time_invariant_columns(
    cols: dict, params, had_graphs: bool, graphs=None, seed: int = 0
) -> dict:
    """The columns the fixed-step kernel adds, for a time-invariant study run by the
    batched engine: no link is ever down, the leader is unheard in every interval exactly
    when the run's graph fails Assumption 4; gamma and the exosystem's scale are the
    runs' draws (``graphs`` a :class:`PerturbedLoops`, the study's ``seed``), else
    nominal."""
    out = dict(cols)
    n = out["run"].size
    ok = np.asarray(out.get("graph_ok", np.ones(n, bool)), bool)
    out["link_down_fraction"] = np.zeros(n)
    out["leader_unheard_tail"] = np.where(ok, 0.0, 1.0).astype(np.float32)  # as the kernel's
    out["leader_lost"] = ~ok
    if isinstance(graphs, PerturbedLoops):
        out["gamma"], out["frequency_scale"] = _drawn_columns(graphs, params, seed, out["run"])
    else:
        out["gamma"] = np.full(n, float(params.gamma))
        out["frequency_scale"] = np.ones(n)
    if not had_graphs:  # the fixed-step kernel reports graph columns for drawn graphs only
        out.pop("graph_ok", None)
        out.pop("graph_edges", None)
    return out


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


class _Static(NamedTuple):
    n_obs: int
    k: int  # steps per observation interval
    r: int  # Brownian sub-increments per step
    h: float
    noisy: bool
    checkpoint: bool = False  # rematerialise each observation interval (reverse mode)


def _static(options: EngineOptions, unc: Uncertainty, r: int = 1) -> _Static:
    k = options.steps_per_obs()
    return _Static(options.n_obs, k, r, options.obs_dt / k, unc.noisy, bool(options.checkpoint))


def _increments(real: Realisation, st: _Static, j, shape):
    """Brownian increments of interval j: ``(k, 2, *shape)``, each of r summed draws."""
    z = jax.random.normal(jax.random.fold_in(real.noise_key, j), (st.k, st.r, 2, *shape))
    return jnp.sum(z, axis=1) * jnp.sqrt(st.h / st.r)


def _trajectory(system, params, real, y0, values, st: _Static, increments=None):
    """Norms on the observation grid: ``(||e||, ||w_til||, |u|^2, ||e_i||)``, the end state,
    the mean fraction of links down and, per interval ``[t_j, t_{j+1})``, whether some
    follower hears the leader.

    ``increments``: ``(n_obs, k, 2, N, n)`` Brownian increments to use instead of the
    run's own (a reference's path).
    """
    N, n, _, _ = system.dims

    def norms(t, y, loop):
        e, wt, u = loop.outputs(t, y)
        ef2 = _row_sum(e * e)  # per follower
        return (
            jnp.sqrt(_row_sum(ef2)),
            jnp.sqrt(_row_sum(_row_sum(wt * wt))),
            _row_sum(_row_sum(u * u)),
            jnp.sqrt(ef2),
        )

    def interval(carry, j):
        y, up = carry
        up = jnp.where(j == 0, up, _link_step(real, up, j))
        loop = _Loop(system, params, real, real.adjacency * up)
        if st.noisy:
            dW = _increments(real, st, j, (N, n)) if increments is None else increments[j]

        def step(i, y):
            t = (j * st.k + i) * st.h
            return loop.step(t, y, st.h, (dW[i, 0], dW[i, 1]) if st.noisy else None, values)

        y = jax.lax.fori_loop(0, st.k, step, y)
        out = norms((j + 1) * st.k * st.h, y, loop)
        down = jnp.sum((real.adjacency > 0) & ~up) / jnp.maximum(jnp.sum(real.adjacency > 0), 1)
        heard = jnp.any((real.adjacency[1:, 0] > 0) & up[1:, 0])  # a follower hears the leader
        return (y, up), (out, down, heard)

    loop0 = _Loop(system, params, real, real.adjacency)
    first = norms(0.0, y0, loop0)
    up0 = jnp.ones(real.adjacency.shape, bool)
    # with checkpoint, reverse mode keeps only each interval's carry and recomputes the
    # interval's steps on the way back (memory O(n_obs), not O(n_obs * k * stages))
    body = jax.checkpoint(interval) if st.checkpoint else interval
    (yT, _), (rest, down, heard) = jax.lax.scan(body, (y0, up0), jnp.arange(st.n_obs))
    series = tuple(jnp.concatenate([a[None], b]) for a, b in zip(first, rest, strict=True))
    return series, yT, _ordered_sum(down) / st.n_obs, heard


def _ordered_sum(v):
    """Sum of a run's series, added in time order: the same operations whatever the
    number of runs beside it (XLA:CPU rounds a reduction over many rows differently from
    one over few)."""
    return jax.lax.scan(lambda acc, x: (acc + x, None), jnp.zeros((), v.dtype), v)[0]


def _raw(series, yT, options: EngineOptions) -> RawMetrics:
    """One run's :class:`RawMetrics` (scalars; envelope (n_blocks,)) from the grid norms."""
    ne, nw, uu, nf = series
    j0 = options.tail_start
    jp = max(0, j0 - (options.n_obs - j0))
    prev = jnp.max(ne[jp:j0]) if j0 > jp else -jnp.inf
    K = options.obs_per_block
    env = jnp.max(ne[1:].reshape(-1, K), axis=1)
    env = env.at[0].max(ne[0])
    peak, peak_w = jnp.max(ne), jnp.max(nw)
    soft = None
    if options.soft_temperature is not None:  # the engine's log-mean-exp over the tail
        T = options.soft_temperature
        x = ne[j0:] / T
        top = jax.lax.stop_gradient(jnp.max(x))
        top = jnp.where(jnp.isfinite(top), top, 0.0)
        soft = T * (top + jnp.log(_ordered_sum(jnp.exp(x - top))) - math.log(x.shape[0]))
    finite = (
        jnp.all(jnp.isfinite(ne))
        & jnp.all(jnp.isfinite(nw))
        & jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(yT)]))
        & (peak <= options.divergence_bound)
        & (peak_w <= options.divergence_bound)
    )
    return RawMetrics(
        ultimate_bound=jnp.max(ne[j0:]),
        ultimate_bound_follower=jnp.max(nf[j0:], axis=0),
        previous_window_max=prev,
        peak_error=peak,
        peak_observer_error=peak_w,
        final_observer_error=nw[-1],
        final_error=ne[-1],
        control_energy=_ordered_sum(0.5 * options.obs_dt * (uu[1:] + uu[:-1])),
        finite=finite,
        envelope=env,
        soft_bound=soft,
        error_norm=ne if options.record_error_norm else None,
    )


def simulate_run(
    system, params, real, y0, values, options, *, noisy: bool, increments=None, substeps: int = 1
):
    """One run of the uncertain kernel: ``(series, final state, mean link-down fraction)``.

    ``series`` = ``(||e(t_j)||, ||w_til(t_j)||, |u(t_j)|^2, ||e_i(t_j)||)`` on the
    observation grid (u: the input the plant receives; with measurement noise, its
    noise-free part). ``options.dt`` must be resolved. ``increments`` replaces the run's
    Brownian path (``(n_obs, k, 2, N, n)``: process, then measurement noise);
    ``substeps`` sums that many draws per step (the coarse half of a step-doubling pair).
    """
    st = _Static(
        options.n_obs,
        options.steps_per_obs(),
        int(substeps),
        options.obs_dt / options.steps_per_obs(),
        bool(noisy),
    )
    return _trajectory(system, params, real, y0, values, st, increments)[:3]


# --------------------------------------------------------------------------------------
# the batched chunk
# --------------------------------------------------------------------------------------


def run_inputs(system, initial, values, key, run_id, obs_dt):
    """Run ``run_id``'s ``(y0, Realisation, graph ok, adjacency)`` from the study key.

    ``run_id`` is the ``(hi, lo)`` uint32 pair of :func:`formjax.sampling.run_key`; x(0)
    and the graph use the keys a nominal study uses, the uncertainty its own stream.
    """
    graphs = getattr(initial, "graphs", None)
    y0 = initial.sample(run_key(key, run_id), system)
    if graphs is not None:
        adj, ok = sample_graph(graphs, key, run_id)
    else:
        adj, ok = jnp.asarray(system.adjacency, jnp.result_type(float)), jnp.bool_(True)
    ukey = run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), run_id)
    return y0, sample_realisation(system, values, ukey, adj, obs_dt), ok, adj


def _chunk_fn(
    system, options, initial, unc: Uncertainty, chunk: int, substeps: int = 1, devices=None
):
    """``f(params, values, key, start) -> (RawMetrics batch-last, extra)`` for one block of
    ``chunk`` runs, split over ``devices`` (:func:`formjax._sharding.over_runs`; default
    one device). Each run is a function of (key, run id) alone, so its results do not
    depend on the block size or the devices."""
    st = _static(options, unc, substeps)
    graphs = getattr(initial, "graphs", None)
    s_norm2 = float(np.sum(np.asarray(system.S) ** 2))  # S_true = (1 + delta) S

    def one(params, values, key, rid):
        y0, real, ok, adj = run_inputs(system, initial, values, key, rid, options.obs_dt)
        series, yT, down, heard = _trajectory(system, params, real, y0, values, st)
        raw = _raw(series, yT, options)
        raw = raw._replace(finite=raw.finite & ok)
        w = y0.w
        unheard = jnp.mean(~heard[options.tail_start :])  # intervals j >= j0: the tail
        extra = {
            "disturbance_amplitude": jnp.sqrt(jnp.max(_row_sum(w * w))),
            "link_down_fraction": down,
            "leader_unheard_tail": unheard,
            "leader_lost": unheard >= 1.0,
            "gamma": real.gamma,
            # S_true * S = (1 + delta) S^2 >= 0 (delta >= -0.9): terms for _row_sum
            "frequency_scale": _row_sum(_row_sum(real.S_true * system.S)) / max(s_norm2, 1e-300),
        }
        if graphs is not None:
            extra["graph_ok"] = ok
            extra["graph_edges"] = jnp.sum(adj > 0).astype(jnp.int32)
        return raw, extra

    def local(params, values, key, ids):
        raw, extra = jax.vmap(one, in_axes=(None, None, None, 0))(params, values, key, ids)
        raw = raw._replace(
            ultimate_bound_follower=raw.ultimate_bound_follower.T,
            envelope=raw.envelope.T,
            error_norm=None if raw.error_norm is None else raw.error_norm.T,
        )
        return raw, extra

    return over_runs(local, chunk, devices)


_CACHE: dict = {}


def block_program(
    system, options, initial, unc, block, params, substeps=1, devices=None, scenario=None
):
    """The program of one ``block`` of runs over ``devices``, compiled once per process for
    what determines it (:func:`formjax._sharding.program_key` of the options without their
    step report, whether the loop is noisy, the block, the sub-steps): another seed, run
    count or uncertainty level compiles nothing. ``scenario``: the system's and the initial
    conditions' fingerprints, when the caller has them. Returns ``(compiled, values,
    compile seconds)`` (0 on a cache hit)."""
    import time

    values = unc.values(params)
    devices = list(devices) if devices is not None else [jax.local_devices()[0]]
    # the step report (its pilot error depends on the seed) does not enter the program
    bare = dataclasses.replace(options, accuracy=None)
    key = (
        program_key(system, bare, initial, params, devices, scenario),
        unc.noisy,
        int(block),
        int(substeps),
    )
    hit = _CACHE.get(key)
    if hit is not None:
        return hit, values, 0.0
    t0 = time.perf_counter()
    fn = _chunk_fn(system, bare, initial, unc, block, substeps, devices)
    compiled = fn.lower(params, values, jax.random.PRNGKey(0), _start(0)).compile()
    if len(_CACHE) > 16:
        _CACHE.clear()
    _CACHE[key] = compiled
    return compiled, values, time.perf_counter() - t0


def run_chunk(system, params, options, initial, unc, chunk, seed, first, substeps=1, devices=None):
    """``(RawMetrics, extra, compile seconds)`` of runs ``first .. first + chunk - 1``."""
    params = jax.tree_util.tree_map(jnp.asarray, params)
    fn, values, c_s = block_program(system, options, initial, unc, chunk, params, substeps, devices)
    raw, extra = fn(params, values, jax.random.PRNGKey(seed), _start(first))
    return raw, extra, c_s


def uncertain_columns(system, params, options, initial, unc, chunk, seed, first, n, devices=None):
    """Columns of runs ``first .. first + n - 1`` (one block of ``chunk`` runs, as
    montecarlo's) and compile seconds."""
    raw, extra, c_s = run_chunk(
        system, params, options, initial, unc, chunk, seed, first, devices=devices
    )
    return chunk_columns(raw, extra, options, first, n), c_s


# --------------------------------------------------------------------------------------
# the step: stability rule and step doubling
# --------------------------------------------------------------------------------------


def _pilot_error(system, params, options, initial, unc, seed, dt):
    """``(max_r |ub_r(dt) - ub_r(dt/2)| / ub_r(dt/2), "")`` on the pilot runs, same paths;
    ``(nan, why)`` when no pilot run can be compared (every graph excluded, or every run
    failed at both steps)."""
    n = -(-options.pilot_runs // 8) * 8
    o1 = dataclasses.replace(options, dt=dt, integrator="rk4", accuracy=None)
    o2 = dataclasses.replace(options, dt=dt / 2, integrator="rk4", accuracy=None)
    raw1, extra, _ = run_chunk(system, params, o1, initial, unc, n, seed, 0, 2)
    c1 = finalize(jax.device_get(raw1), o1)
    c2 = finalize(jax.device_get(run_chunk(system, params, o2, initial, unc, n, seed, 0, 1)[0]), o2)
    if "graph_ok" in extra and not np.any(np.asarray(extra["graph_ok"])):
        return math.nan, (
            f"none of the {n} pilot runs' graphs has a directed spanning tree rooted at the "
            "leader (Assumption 4), so every pilot run is excluded and the step's accuracy "
            "cannot be estimated; the random topology almost never meets Assumption 4 "
            "(raise its mean in-degree or leader links)"
        )
    if np.any(c1["failed"] & ~c2["failed"]):  # failed at dt only: unstable, not the model
        return math.inf, ""
    ok = ~c1["failed"] & ~c2["failed"]
    if not ok.any():
        return math.nan, (
            f"every one of the {n} pilot runs fails at dt and at dt / 2 (the loop diverges), "
            "so the step's accuracy cannot be estimated"
        )
    ub1, ub2 = c1["ultimate_bound"][ok], c2["ultimate_bound"][ok]
    return float(np.max(np.abs(ub1 - ub2) / np.maximum(np.abs(ub2), 1e-300))), ""


def _check_steps(options: EngineOptions, dt: float) -> None:
    if round(options.horizon / dt) > options.max_steps:
        raise StepSizeError(
            f"the uncertain kernel's step dt = {dt:.3g} s needs {round(options.horizon / dt)} "
            f"steps per run over `horizon` = {options.horizon} s, more than `max_steps` = "
            f"{options.max_steps}; raise `max_steps` or shorten the horizon"
        )


def resolve_options(
    options: EngineOptions,
    system: FormationSystem,
    params: Params,
    unc: Uncertainty,
    *,
    initial=None,
    seed: int = 0,
    max_halvings: int = 3,
) -> EngineOptions:
    """The kernel's step: RK4 stability rule, then step doubling on the pilot runs.

    The step starts at the largest ``obs_dt / k`` below ``step_fraction`` times the RK4
    stability limit of the nominal loop, and, with per-run graphs or weights above 1, of
    the loop on the complete digraph at the largest weight (an explicit ``dt`` must stay
    below ``safety`` times it). A pilot run that fails at dt but not at dt/2 counts as an
    infinite error; when no pilot run can be compared (every graph fails Assumption 4, or
    every run fails at both steps) the error is not estimated (NaN) and the reason is the
    warning and the note. With ``options.check_dt`` the pilot (the study's first
    ``pilot_runs`` runs, their own graph sequences and Brownian paths) is run at dt and
    dt/2, the coarse run summing the fine run's Brownian increments in pairs; the
    difference of the ultimate bounds estimates the error at dt (for strong order 1 about
    the error itself). An automatic dt is halved until it meets ``unc.rtol`` (at most
    ``max_halvings`` times; the step used is always the last one checked); a step that
    does not meet it warns (:class:`AccuracyWarning`) and is recorded as
    NOT met in ``options.accuracy``.

    Raises:
        ValueError: an explicit dt above ``safety`` x the stability limit.
        StepSizeError: dt would need more than ``max_steps`` steps.
    """
    initial = InitialConditions() if initial is None else initial
    h_max = rk4_stability_limit(system, params)
    w_hi = 1.0 if unc.edge_weights is None else unc.edge_weights[1]
    if getattr(initial, "graphs", None) is not None or w_hi > 1.0:
        # per-run graphs: also the complete digraph at the largest weight (the largest
        # in-degrees, hence the fastest modes by Gershgorin; a heuristic, the pilot checks)
        N = system.n_followers
        full = w_hi * (1.0 - np.eye(N + 1))
        full[0] = 0.0
        h_max = min(h_max, rk4_stability_limit(system, params._replace(graph=full)))
    if options.dt is None:  # the largest obs_dt / k below step_fraction x the limit
        ratio = options.obs_dt / (options.step_fraction * h_max)
        dt, auto = options.obs_dt / max(1, math.ceil(ratio)), True
    else:
        dt, auto = float(options.dt), False
        if dt > options.safety * h_max:
            raise ValueError(
                f"`dt` = {dt} exceeds {options.safety} x the RK4 stability limit {h_max:.4g} s "
                "of these params; use a smaller dt (obs_dt / k) or dt=None"
            )
    tried = []
    note = f"RK4 stability limit {h_max:.4g} s (nominal loop)"
    _check_steps(options, dt)
    if options.check_dt:
        for i in range(max_halvings + 1):
            _check_steps(options, dt)
            err, why = _pilot_error(system, params, options, initial, unc, seed, dt)
            tried.append((dt, err))
            # the step used is the step checked last: no halving after the last check
            if why or err <= unc.rtol or not auto or i == max_halvings:
                break
            dt = dt / 2
        if why:
            note += f"; accuracy not estimated: {why}"
            warnings.warn(f"uncertain kernel: {why}", AccuracyWarning, stacklevel=3)
        elif err > unc.rtol:
            note += f"; tolerance NOT met: estimated error {err:.3g} > rtol {unc.rtol:g}"
            warnings.warn(
                f"uncertain kernel: the step {dt:.4g} s misses rtol = {unc.rtol:g} on the pilot "
                f"runs (estimated relative error of the ultimate bound {err:.3g})",
                AccuracyWarning,
                stacklevel=3,
            )
        rule = "accuracy" if auto else "explicit"
    else:
        err, rule = math.nan, "stability" if auto else "explicit"
        note += "; accuracy not estimated (check_dt=False)"
    choice = StepChoice(
        "rk4-sde" if unc.noisy else "rk4",
        float(dt),
        rule,
        unc.rtol,
        float(err),
        options.pilot_runs if options.check_dt else 0,
        tuple(tried),
        note,
    )
    return dataclasses.replace(options, dt=dt, integrator="rk4", accuracy=choice)


# --------------------------------------------------------------------------------------
# single runs with diffrax
# --------------------------------------------------------------------------------------


def simulate_sde(
    system: FormationSystem,
    params: Params,
    real: Realisation,
    y0: State,
    values: dict,
    t1: float,
    *,
    key,
    dt: float,
    solver=None,
    ts=None,
    tol: float = 1e-3,
):
    """One run of the uncertain loop as an SDE with diffrax on a VirtualBrownianTree.

    The graph is the realisation's weighted adjacency (no failures: use
    :func:`simulate_run` for switching). Drift and diffusion are those of the batched
    kernel; the Brownian motion has 2 N n components (process, then measurement).

    Args:
        key: key of the VirtualBrownianTree (its increments can be read with
            ``tree.evaluate(t0, t1)`` to drive :func:`simulate_run` on the same path).
        dt: the solver's fixed step. solver: a diffrax SDE solver (default Heun).
        ts: save times (default t1 only).

    Returns:
        ``(solution, tree)``: the diffrax solution (``.ys`` a :class:`State`) and the tree.
    """
    import diffrax

    N, n, _, _ = system.dims
    loop = _Loop(system, params, real, real.adjacency)
    tree = diffrax.VirtualBrownianTree(0.0, t1, tol=tol, shape=(2, N, n), key=key)

    import lineax as lx

    shape = jax.ShapeDtypeStruct((2, N, n), jnp.result_type(float))

    def diffusion(t, y, args):
        return lx.FunctionLinearOperator(lambda dw: loop.noise(t, y, dw[0], dw[1], values), shape)

    drift = diffrax.ODETerm(lambda t, y, args: loop.drift(t, y))
    noise = diffrax.ControlTerm(diffusion, tree)
    terms = diffrax.MultiTerm(drift, noise)
    sol = diffrax.diffeqsolve(
        terms,
        diffrax.Heun() if solver is None else solver,
        0.0,
        t1,
        dt,
        y0,
        saveat=diffrax.SaveAt(ts=ts) if ts is not None else diffrax.SaveAt(t1=True),
        max_steps=math.ceil(t1 / dt) + 16,
    )
    return sol, tree


def check_uncertainty(uncertainty, n_traces: int = 0) -> None:
    """Check ``run_study``'s ``uncertainty`` argument (one line naming it)."""
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(
            f"`uncertainty` must be a formjax.Uncertainty or None, got {type(uncertainty).__name__}"
        )
    if n_traces:
        raise ValueError("`n_traces` must be 0 with `uncertainty` (traces are nominal runs)")
