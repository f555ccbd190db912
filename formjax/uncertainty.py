"""Uncertainty models sampled per run inside the compiled program.

An :class:`Uncertainty` spec describes what a robustness study varies beyond x(0) and the
disturbance: link failures, Wiener process and measurement noise, per-run plant
parameters, random edge weights and actuator saturation. Every random quantity of run i
comes from ``run_key(fold_in(key, UNCERTAINTY_STREAM), i)`` (a stream apart from the
initial state's and the graph's, so adding uncertainty leaves x(0), w(0) and the graph of
run i unchanged), hence a run is reproducible whatever the chunking.

What each run samples and its perturbed closed loop are :mod:`formjax.uncertainty_model`'s
(:class:`Uncertainty`, :func:`sample_realisation`); a time-invariant study (no failures,
noise or saturation) runs on the batched engine instead (:mod:`formjax.uncertainty_loops`).
This module is the fixed-step kernel that integrates the others, and the public home of
all three (their names are importable from here).

Besides the metrics, each run reports ``link_down_fraction`` (the mean fraction of its
links down), ``leader_unheard_tail`` (the fraction of the tail's switching intervals in
which no follower hears the leader) and ``leader_lost`` (no follower hears the leader on
any interval of the tail: the switched graph has no spanning tree rooted at the leader,
Assumption 4, over the whole window the ultimate bound is measured on). A run that lost
the leader is counted and excluded from the statistics like a failed one
(:func:`formjax.montecarlo.summarize`): its tail measures the drift of leaderless
followers, not an ultimate bound.

The kernel is fixed-step: classical RK4 for the drift of the perturbed loop, and with noise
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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
from .sampling import InitialConditions, _start, run_key
from .uncertainty_loops import (
    PerturbedLoop,
    PerturbedLoops,
    WeightedGraphs,
    runs_batched,
    time_invariant_columns,
    time_invariant_initial,
)
from .uncertainty_model import (
    UNCERTAINTY_STREAM,
    Realisation,
    Uncertainty,
    _link_step,
    _Loop,
    _run_graph_key,
    link_sequence,
    sample_realisation,
)

__all__ = [
    "UNCERTAINTY_STREAM",
    "AccuracyWarning",
    "PerturbedLoop",
    "PerturbedLoops",
    "Realisation",
    "Uncertainty",
    "WeightedGraphs",
    "check_uncertainty",
    "link_sequence",
    "resolve_options",
    "run_inputs",
    "runs_batched",
    "sample_realisation",
    "simulate_run",
    "simulate_sde",
    "time_invariant_columns",
    "time_invariant_initial",
    "uncertain_columns",
]


class AccuracyWarning(UserWarning):
    """The uncertain kernel's step did not meet its tolerance on the pilot runs."""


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
    adj, ok, ukey = _run_graph_key(graphs, system.adjacency, key, run_id)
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
