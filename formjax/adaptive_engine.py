"""Batched fixed-step integration of the adaptive loop: the gains are part of the batched state.

One run's state is :class:`~formjax.adaptive.AdaptiveState` stacked as a vector of length
``D + N`` (leader, followers, disturbances, observer states, then the gains c_i); a batch
is ``(B, D + N)``. Each run may carry its own graph as traced data (a dense adjacency, as
:attr:`formjax.Params.graph`), so one compiled program serves every graph of one size.
The right-hand side is :func:`formjax.adaptive.adaptive_vector_field` itself, vmapped over the runs
(no second copy of the loop).

Integrator: a fixed step ``dt = obs_dt / k`` (k even) of an explicit Runge-Kutta method,
by default the eighth-order formula of Dormand and Prince's DOP853 (12 stages; classical
RK4 with ``method="rk4"``), and every run checks its own step. Over each observation
interval the state is advanced twice from the same start: k steps of dt (the result) and
k/2 steps of 2 dt; for a method of order p the difference divided by 2^p - 1 estimates
the error of the result (Richardson), in the scaled max norm
``|diff| / (atol + rtol |y|)``. A run whose estimate exceeds 1 in any interval is
integrated again at dt / 2 (at most ``refine`` times, in small padded blocks) and flagged
``inaccurate`` if it still fails. Before integrating, the stability limit of the method
for the vector field's Jacobian at each run's initial state (eigenvalues with negative
real part) is computed; a run whose limit is below its step is refined the same way, and
``refused`` when no refinement reaches its limit (the rho law of Li et al. 2015 from
large initial errors has eigenvalues near -2e4). The step itself is chosen by
:func:`choose_adaptive_step`: stable for the pilot runs, then step doubling on the pilot
(dt against dt / 2 over the whole horizon) until the metrics agree to ``rtol`` and the
pilot runs pass their own check (all but a quarter, which refinement takes care of).
With several devices (``devices=``) the blocks of runs are dealt out to them and run
concurrently. :func:`formjax.run_study` with adaptive params runs its chunks here
(:func:`resolve_adaptive_options` once per study, then :func:`adaptive_columns` per chunk),
with the store, devices, clusters and progress of every study.

Metrics are those of :mod:`formjax.metrics`, computed by
:func:`formjax.metrics.metrics_from_samples` on the observation grid: every metric depends on the
formation error only through ``||e_i(t_j)||``, on the observer error through
``||w_til(t_j)||`` and on the input through ``||u(t_j)||``, so the kernel returns these
norms and nothing larger.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import runge_kutta
from ._fingerprint import fingerprint, system_key
from .adaptive import (
    AdaptiveParams,
    AdaptiveState,
    adaptive_outputs,
    adaptive_state,
    adaptive_vector_field,
)
from .dynamics import FormationSystem
from .engine import EngineOptions, StepChoice, StepSizeError, fast_sin, sample_runs
from .metrics import metrics_from_samples, observation_grid
from .runge_kutta import stability_limits, tableau
from .sampling import _run_ids, _start

__all__ = [
    "AdaptiveBatchResult",
    "AdaptiveStepChoice",
    "choose_adaptive_step",
    "flatten_adaptive",
    "initial_stability_limit",
    "run_adaptive_batch",
    "unflatten_adaptive",
]

#: batches are padded to a multiple of this many runs (one compiled shape per size class)
PAD = 8

#: the smallest padded block (the default pilot's size): the pilot and small refinement
#: blocks compile once between them
SMALL_BLOCK = 16


def flatten_adaptive(y: AdaptiveState):
    """One run's state as a vector ``(D + N,)``: leader, x, w, eta, then the gains."""
    return jnp.concatenate([jnp.ravel(a) for a in y])


def unflatten_adaptive(system: FormationSystem, v) -> AdaptiveState:
    """Inverse of :func:`flatten_adaptive` for one run."""
    N, n, _, s = system.dims
    cuts = np.cumsum([n, N * n, N * s, N * s])
    parts = jnp.split(v, cuts)
    shapes = [(n,), (N, n), (N, s), (N, s), (N,)]
    return AdaptiveState(*(p.reshape(sh) for p, sh in zip(parts, shapes, strict=True)))


def _run_params(params: AdaptiveParams, graph):
    return params if graph is None else params._replace(graph=graph)


def _batched_field(system, params, graphs):
    """``F(t, Y)`` for Y ``(B, D + N)``: the adaptive vector field vmapped over the runs."""

    def one(t, v, graph):
        y = unflatten_adaptive(system, v)
        return flatten_adaptive(adaptive_vector_field(t, y, (system, _run_params(params, graph))))

    if graphs is None:
        return jax.vmap(lambda t, v: one(t, v, None), in_axes=(None, 0))
    return lambda t, Y: jax.vmap(one, in_axes=(None, 0, 0))(t, Y, graphs)


def _batched_norms(system, params, graphs):
    """``(||e_i|| (B, N), ||w_til|| (B,), ||u|| (B,), max_i g_i (B,), max_i c_i (B,))``."""

    def one(t, v, graph):
        y = unflatten_adaptive(system, v)
        e, w_til, u, g = adaptive_outputs(system, t, y, _run_params(params, graph))
        return (
            jnp.sqrt(jnp.sum(e * e, axis=-1)),
            jnp.sqrt(jnp.sum(w_til * w_til)),
            jnp.sqrt(jnp.sum(u * u)),
            jnp.max(g),
            jnp.max(y.c),
        )

    if graphs is None:
        return jax.vmap(lambda t, v: one(t, v, None), in_axes=(None, 0))
    return lambda t, Y: jax.vmap(one, in_axes=(None, 0, 0))(t, Y, graphs)


class _Raw(NamedTuple):
    e_follower: Any  # (n_obs + 1, B, N) ||e_i(t_j)||
    observer: Any  # (n_obs + 1, B) ||w_til(t_j)||
    input_norm: Any  # (n_obs + 1, B) ||u(t_j)||
    feedback_max: Any  # (B,) max over the grid and i of g_i = c_i + rho_i
    gain_max: Any  # (B,) max over the grid and i of c_i
    gains_final: Any  # (B, N) c_i(T)
    gains_tail: Any  # (B, N) c_i at the start of the tail window
    step_error: Any  # (B,) max over the intervals of the Richardson estimate


#: the integrators of :func:`run_adaptive_batch`
METHODS = ("dop853", "rk4")


def _in_loop_system(system: FormationSystem) -> FormationSystem:
    """``system`` with the element-wise sine replaced by :func:`formjax.engine.fast_sin`.

    XLA:CPU's float64 sine is several times slower than the polynomial one (the engine's
    inner loop makes the same swap; they agree to a few ulp). Other nonlinearities stay.
    """
    if system.model.nonlinearity not in (jnp.sin, np.sin):
        return system
    model = copy.copy(system.model)
    object.__setattr__(model, "nonlinearity", fast_sin)
    fast = copy.copy(system)
    object.__setattr__(fast, "model", model)
    return fast


@eqx.filter_jit
def _kernel(system, params, Y0, graphs, ks, j0, obs_dt, rtol, atol, method):
    F = _batched_field(_in_loop_system(system), params, graphs)
    norms = _batched_norms(system, params, graphs)
    tab = tableau(method)
    c_ = jnp.asarray(tab.c, Y0.dtype)

    def step(t, Y, h):
        return runge_kutta.step(lambda i, Yi: F(t + c_[i] * h, Yi), Y, h, tab)

    richardson = 2.0**tab.order - 1.0  # err(dt) ~ (y_dt - y_2dt) / (2^p - 1)

    def both(t0, Y, dt, k):
        """k steps of dt, then k / 2 steps of 2 dt from the same start: one loop, one
        copy of the step in the program (the compile time of a 12-stage step is long)."""
        h2 = 2.0 * dt

        def body(i, carry):
            Z, Y1 = carry
            restart = i == k  # Y1 is done: keep it and begin the 2 dt pass at Y
            Y1 = jnp.where(restart, Z, Y1)
            Z = jnp.where(restart, Y, Z)
            first = i < k
            t = jnp.where(first, t0 + i * dt, t0 + (i - k) * h2)
            return step(t, Z, jnp.where(first, dt, h2)), Y1

        Y2, Y1 = jax.lax.fori_loop(0, k + k // 2, body, (Y, Y))
        return Y1, Y2

    def interval(carry, jk):
        (Y, err, gmax, cmax, ctail), (j, k) = carry, jk
        t0 = j * obs_dt
        dt = obs_dt / k
        Y1, Y2 = both(t0, Y, dt, k)
        scale = atol + rtol * jnp.maximum(jnp.abs(Y), jnp.abs(Y1))
        est = jnp.max(jnp.abs(Y1 - Y2) / scale, axis=1) / richardson
        ne, nw, nu, g, c = norms(t0 + obs_dt, Y1)
        # jnp.maximum propagates NaN: a run that turns non-finite keeps it (and is failed)
        ctail = jnp.where(j + 1 == j0, Y1[:, -N:], ctail)
        carry = (Y1, jnp.maximum(err, est), jnp.maximum(gmax, g), jnp.maximum(cmax, c), ctail)
        return carry, (ne, nw, nu)

    N = system.n_followers
    ne0, nw0, nu0, g0, c0 = norms(jnp.zeros_like(obs_dt), Y0)
    err0 = jnp.zeros_like(g0)
    (Y, err, gmax, cmax, ctail), (ne, nw, nu) = jax.lax.scan(
        interval, (Y0, err0, g0, c0, Y0[:, -N:]), (jnp.arange(ks.shape[0]), ks)
    )
    return _Raw(
        e_follower=jnp.concatenate([ne0[None], ne]),
        observer=jnp.concatenate([nw0[None], nw]),
        input_norm=jnp.concatenate([nu0[None], nu]),
        feedback_max=gmax,
        gain_max=cmax,
        gains_final=Y[:, -N:],
        gains_tail=ctail,
        step_error=err,
    )


@eqx.filter_jit
def _jacobians(system, params, Y0, graphs):
    def one(v, graph):
        def f(u):
            y = unflatten_adaptive(system, u)
            p = _run_params(params, graph)
            return flatten_adaptive(adaptive_vector_field(0.0, y, (system, p)))

        return jax.jacfwd(f)(v)

    # one run at a time: each run's Jacobian is the same program's whatever the batch (a
    # vmapped Jacobian differed in the last bits between batch sizes)
    if graphs is None:
        return jax.lax.map(lambda v: one(v, None), Y0)
    return jax.lax.map(lambda vg: one(*vg), (Y0, graphs))


def initial_stability_limit(
    system, params: AdaptiveParams, Y0, graphs=None, *, method: str = "dop853"
) -> np.ndarray:
    """Per run, the largest step of ``method`` stable for the loop's Jacobian at its initial state.

    The Jacobian of :func:`formjax.adaptive.adaptive_vector_field` (state and gains) at ``t = 0``;
    its eigenvalues with negative real part bound the step, those on or right of the
    imaginary axis (the exosystem, the gains' own slow modes) do not. This is a property of
    the integration, not of the protocol: no follower computes it.

    Args:
        system: the network (its dimensions; its graph where ``graphs`` is None).
        params: the adaptive parameters.
        Y0: ``(B, D + N)`` initial states (:func:`flatten_adaptive`).
        graphs: ``(B, N + 1, N + 1)`` adjacency per run, or None.
        method: ``"dop853"`` or ``"rk4"`` (whose stability polynomial is used).

    Returns:
        ``(B,)`` step limits (inf where no mode decays, 0 where the Jacobian is not finite).
    """
    tab = tableau(_check_method(method))
    B = np.shape(Y0)[0]
    size = _padded_size(B, B)  # padded like the kernel's blocks: few compilations
    G = None if graphs is None else jnp.asarray(_pad(graphs, size))
    J = np.asarray(jax.device_get(_jacobians(system, params, jnp.asarray(_pad(Y0, size)), G)))
    J = J[:B]
    finite = np.all(np.isfinite(J), axis=(1, 2))
    lam = np.linalg.eigvals(np.where(finite[:, None, None], J, 0.0))
    return np.where(finite, stability_limits(lam, tab), 0.0)


def _check_method(method):
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}")
    return method


class AdaptiveStepChoice(NamedTuple):
    """How the step was chosen (see :func:`choose_adaptive_step`).

    Attributes:
        dt: the step, ``obs_dt / k``.
        stability_limit: the smallest initial stability limit over the pilot runs.
        pilot_error: relative difference of the pilot's metrics at dt and dt / 2.
        pilot_step_error: the pilot's Richardson estimate at dt: the largest over its runs
            but the ``PILOT_FAIL_FRACTION`` share it may leave to refinement.
        pilot_runs: the run indices of the pilot.
        tried: every dt tried, largest first.
        method: the integrator (``"dop853"`` or ``"rk4"``).
    """

    dt: float
    stability_limit: float
    pilot_error: float
    pilot_step_error: float
    pilot_runs: tuple[int, ...]
    tried: tuple[float, ...]
    method: str = "dop853"

    def to_dict(self) -> dict:
        """Plain types (for JSON)."""
        return {
            k: (list(v) if isinstance(v, tuple) else v if isinstance(v, str) else float(v))
            for k, v in self._asdict().items()
        }


def _pad(a, size):
    if a is None:
        return None
    a = np.asarray(a)
    extra = size - a.shape[0]
    return a if extra == 0 else np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])


def warmup_intervals(options) -> int:
    """Observation intervals of the start-up phase: ``options.warmup`` s, ending before the tail."""
    n_obs = round(options.horizon / options.obs_dt)
    tail_start = n_obs - round(options.tail / options.obs_dt)
    return max(0, min(round(options.warmup / options.obs_dt), tail_start))


def _steps_per_interval(options, dt) -> np.ndarray:
    """Steps in each observation interval: ``warmup_factor`` times more in the start-up."""
    n_obs = round(options.horizon / options.obs_dt)
    k = round(options.obs_dt / dt)
    ks = np.full(n_obs, k)
    ks[: warmup_intervals(options)] = k * int(options.warmup_factor)
    return ks


def _padded_size(B: int, chunk: int) -> int:
    """Runs per compiled call for a block of ``B <= chunk`` runs.

    The smallest SMALL_BLOCK * 2^j >= B (few shapes, so few compilations: the pilot and
    small refinement blocks share one), or B rounded up to PAD where that would exceed
    ``chunk``.
    """
    size = SMALL_BLOCK
    while size < B:
        size *= 2
    return size if size <= chunk else -(-B // PAD) * PAD


def _launch(system, params, Y0, graphs, dt, options, rtol, atol, method, size, device):
    """Start the kernel on one padded block (asynchronous); returns its device arrays."""
    put = (lambda a: a) if device is None else (lambda a: jax.device_put(a, device))
    return _kernel(
        system,
        params,
        put(jnp.asarray(_pad(Y0, size))),
        None if graphs is None else put(jnp.asarray(_pad(graphs, size))),
        put(jnp.asarray(_steps_per_interval(options, dt), jnp.int32)),
        put(jnp.asarray(round((options.horizon - options.tail) / options.obs_dt), jnp.int32)),
        put(jnp.asarray(options.obs_dt)),
        put(jnp.asarray(rtol)),
        put(jnp.asarray(atol)),
        method,
    )


def _collect(raw, B) -> _Raw:
    """NumPy outputs of the first B (real) runs of a block."""
    raw = _Raw(*(np.asarray(a) for a in jax.device_get(raw)))
    over_time = {"e_follower", "observer", "input_norm"}  # (n_obs + 1, B, ...)
    return _Raw(**{f: a[:, :B] if f in over_time else a[:B] for f, a in raw._asdict().items()})


def _simulate(system, params, Y0, graphs, dt, options, rtol, atol, method="dop853", chunk=256):
    """The kernel on one padded block (one device); NumPy outputs of the real runs only."""
    size = _padded_size(Y0.shape[0], max(int(chunk), Y0.shape[0]))
    raw = _launch(system, params, Y0, graphs, dt, options, rtol, atol, method, size, None)
    return _collect(raw, Y0.shape[0])


def _metrics(raw: _Raw, options) -> dict[str, np.ndarray]:
    grid = observation_grid(options.horizon, options.obs_dt)
    rows = []
    for b in range(raw.observer.shape[1]):
        rows.append(
            metrics_from_samples(
                grid,
                raw.e_follower[:, b, :, None],
                raw.observer[:, b, None, None],
                raw.input_norm[:, b, None, None],
                **options.metric_keywords(),
            )
        )
    return {key: np.asarray([r[key] for r in rows]) for key in rows[0]}


#: the pilot accepts a step that at most this fraction of its runs fail their own check
#: (those runs, in the full batch, are integrated again at half the step)
PILOT_FAIL_FRACTION = 0.25


def _pilot_error(a: dict, b: dict, ra: _Raw, rb: _Raw) -> tuple[float, float]:
    """(metrics' relative difference at dt and dt / 2, Richardson estimate at dt).

    The estimate returned is the pilot's ``1 - PILOT_FAIL_FRACTION`` quantile over the
    runs (the largest one when the pilot is small), so a step that suits nearly every run
    is kept and the few runs it does not suit are refined. Runs that fail at both steps (a
    diverging loop, not a step problem) are left out; a run that fails at one step only
    makes the step unacceptable (inf).
    """
    fa, fb = a["failed"], b["failed"]
    ok = ~fa & ~fb
    if np.any(fa != fb) or not ok.any():
        return math.inf, math.inf
    pairs = [
        (a["ultimate_bound"], b["ultimate_bound"]),
        (ra.gains_final, rb.gains_final),
        (ra.gain_max, rb.gain_max),
    ]
    errs = [np.max((np.abs(x - y) / np.maximum(np.abs(y), 1e-300))[ok]) for x, y in pairs]
    est = np.sort(np.where(np.isnan(ra.step_error[ok]), np.inf, ra.step_error[ok]))
    allowed = int(PILOT_FAIL_FRACTION * est.size)  # runs the step may leave to refinement
    return float(np.max(errs)), float(est[est.size - 1 - allowed])


def choose_adaptive_step(
    system,
    params,
    Y0,
    graphs=None,
    *,
    options=None,
    pilot_runs=None,
    step_rtol=1e-5,
    step_atol=1e-5,
    method: str = "dop853",
    limits=None,
) -> AdaptiveStepChoice:
    """The largest ``dt = obs_dt / k`` (k even) that is stable and accurate on a pilot batch.

    ``system, params, Y0, graphs, options, step_rtol, step_atol, method`` are those of
    :func:`run_adaptive_batch` (a :class:`~formjax.FormationSystem`, the
    :class:`~formjax.adaptive.AdaptiveParams`, ``(B, D + N)`` states, optional per-run graphs, the
    :class:`~formjax.EngineOptions`, the integrator).

    The pilot is ``pilot_runs`` runs spread evenly over the batch (default
    ``options.pilot_runs``). Start from the largest dt below the smallest initial
    stability limit of the pilot (:func:`initial_stability_limit`, times
    ``options.safety``); halve it until the pilot's ultimate bounds, final gains and
    largest gains at dt and dt / 2 agree to ``options.rtol`` and the pilot runs' own
    Richardson estimates are at most 1, all but a share ``PILOT_FAIL_FRACTION`` of them
    (the runs a step does not suit are integrated again at dt / 2 by
    :func:`run_adaptive_batch`; pilot runs that fail at both steps, a diverging loop, are
    left out; one that fails at one step only rejects the step). A rejected dt's
    dt / 2 run is the next try's dt run (integrated once).

    ``limits``: the batch's ``(B,)`` initial stability limits when already computed.

    Raises:
        StepSizeError: when the step would need more than ``options.max_steps`` steps.
    """
    options = EngineOptions() if options is None else options
    _check_method(method)
    Y0 = np.asarray(Y0)
    B = Y0.shape[0]
    P = min(B, options.pilot_runs if pilot_runs is None else int(pilot_runs))
    idx = np.unique(np.linspace(0, B - 1, P).round().astype(int))
    Yp = Y0[idx]
    Gp = None if graphs is None else np.asarray(graphs)[idx]
    if limits is None:
        limits = initial_stability_limit(system, params, Yp, Gp, method=method)
    else:
        limits = np.asarray(limits)[idx]
    limit = float(limits.min())
    k_max = options.max_steps * options.obs_dt / options.horizon
    k = 2
    while options.obs_dt / k > options.safety * limit:
        k *= 2
    tried, runs = [], {}

    def pilot(h):
        if h not in runs:
            raw = _simulate(system, params, Yp, Gp, h, options, step_rtol, step_atol, method)
            runs[h] = (raw, _metrics(raw, options))
        return runs[h]

    while k <= k_max:
        dt = options.obs_dt / k
        tried.append(dt)
        (ra, ma), (rb, mb) = pilot(dt), pilot(dt / 2)
        err, step_err = _pilot_error(ma, mb, ra, rb)
        if err <= options.rtol and step_err <= 1.0:
            return AdaptiveStepChoice(
                dt, limit, err, step_err, tuple(idx.tolist()), tuple(tried), method
            )
        k *= 2
    raise StepSizeError(
        f"no {tableau(method).name} step obs_dt / k within `options.max_steps` = "
        f"{options.max_steps} steps meets rtol = {options.rtol} on the pilot runs "
        f"{idx.tolist()} (initial stability limit {limit:.3g} s, steps tried "
        f"{[f'{t:.3g}' for t in tried]}); the loop is too stiff for a fixed step: integrate "
        "these runs with formjax.simulate_adaptive (adaptive steps)"
    )


class AdaptiveBatchResult(NamedTuple):
    """Per-run results of :func:`run_adaptive_batch`.

    Attributes:
        metrics: the columns of :func:`formjax.metrics.metrics_from_samples` per run, plus
            ``gain_final`` (max_i c_i(T)), ``gain_max`` (max over the grid and i of c_i),
            ``feedback_max`` (the same for g_i = c_i + rho_i), ``gain_tail_change``
            (max_i |c_i(T) - c_i(T - tail)|), ``step_error`` (the
            largest Richardson estimate), ``stability_limit`` (initial stability limit),
            ``dt`` (the step the run ended with, see ``refine``), ``refused`` and
            ``inaccurate``; ``failed`` includes both flags.
        gains_final: ``(B, N)`` c_i(T).
        step: the :class:`AdaptiveStepChoice` (or the given dt, unchecked on a pilot).
    """

    metrics: dict
    gains_final: np.ndarray
    step: AdaptiveStepChoice


def _devices(devices):
    if devices is None:
        return [None]
    if isinstance(devices, list | tuple):  # the devices themselves (formjax.run_study's)
        return list(devices)
    if isinstance(devices, str) and devices == "all":
        return list(jax.local_devices())
    if isinstance(devices, bool) or int(devices) < 1 or int(devices) > jax.local_device_count():
        raise ValueError(
            f"`devices` must be None, 'all' or 1..{jax.local_device_count()} (jax.devices() has "
            f"{jax.local_device_count()}; more CPU devices: jax.config.update("
            f"'jax_num_cpu_devices', n) before JAX starts), got {devices!r}"
        )
    return list(jax.local_devices())[: int(devices)]


def _check_dt(options, dt) -> None:
    k = options.obs_dt / float(dt)
    if not (float(dt) > 0 and abs(k - round(k)) < 1e-9 * k and round(k) % 2 == 0):
        raise ValueError(
            f"`dt` must be obs_dt / k with k even (obs_dt = {options.obs_dt}), got {dt}"
        )


def run_adaptive_batch(
    system: FormationSystem,
    params: AdaptiveParams,
    Y0,
    graphs=None,
    *,
    options: EngineOptions | None = None,
    dt: float | None = None,
    chunk: int = 256,
    step_rtol: float = 1e-5,
    step_atol: float = 1e-5,
    stiff_runs: str = "flag",
    refine: int = 2,
    method: str = "dop853",
    devices=None,
    progress: bool = False,
    on_block: Callable[[int, int], None] | None = None,
) -> AdaptiveBatchResult:
    """Integrate a batch of adaptive runs at one checked fixed step and compute their metrics.

    Args:
        system: the network (dimensions and formation; its graph where ``graphs`` is None).
        params: the adaptive parameters (shared by the runs).
        Y0: ``(B, D + N)`` initial states (rows of :func:`flatten_adaptive`).
        graphs: None, or ``(B, N + 1, N + 1)`` adjacency matrices (leader first, row i
            lists whom i hears), one graph per run, as traced data.
        options: horizon, tail, observation grid and metric settings, and the step
            choice's rtol / pilot_runs / max_steps / safety (:class:`formjax.EngineOptions`).
        dt: a step ``obs_dt / k`` (k even) to use instead of :func:`choose_adaptive_step`
            (still checked per run by the Richardson estimate and the stability limit).
        chunk: the most runs per compiled call (a multiple of 8); the batch is cut into
            equal blocks of at most ``chunk`` runs, so one shape serves them all.
        step_rtol, step_atol: tolerances of each run's Richardson estimate.
        stiff_runs: ``"flag"`` (a run whose initial stability limit is below the step it
            ends with is flagged ``refused`` and counted as failed) or ``"raise"`` (when a
            run's limit is below every step that ``refine`` may reach).
        refine: how many times the runs that fail their own Richardson check, or whose
            initial stability limit is below their step, are integrated again at half the
            step (in small padded blocks; the ``dt`` column says which step each run ended
            with); a run still failing is flagged ``inaccurate`` (or ``refused``).
        method: ``"dop853"`` (the eighth-order Dormand-Prince formula, 12 stages; the
            default: about three times fewer evaluations than RK4 at the same accuracy on
            these loops) or ``"rk4"`` (classical, 4 stages). The Richardson estimate uses
            the method's order p: ``(y_dt - y_2dt) / (2^p - 1)``.
        devices: None (the default device), ``"all"`` (every local device, e.g. the CPU
            devices of ``jax_num_cpu_devices``), a count, or a list of devices: the blocks
            are dealt out to the devices round-robin and run concurrently. Each run's
            numbers do not depend on the device or the block it lands in.
        progress: a tqdm bar over blocks.
        on_block: called as ``on_block(blocks_done, blocks_total)`` after each block of the
            first pass (the refinements are not counted).

    Raises:
        ValueError: on a bad dt, chunk, stiff_runs, method, devices or shapes.
        StepSizeError: no step meets the accuracy target, or (``stiff_runs="raise"``) a
            run needs a smaller step than the one chosen.
    """
    options = EngineOptions() if options is None else options
    Y0 = np.asarray(Y0, dtype=float)
    N = system.n_followers
    width = sum(int(np.prod(s)) for s in _shapes(system))
    if Y0.ndim != 2 or Y0.shape[1] != width:
        raise ValueError(f"`Y0` must have shape (B, D + N) = (B, {width}), got {Y0.shape}")
    if graphs is not None:
        graphs = np.asarray(graphs, dtype=float)
        if graphs.shape != (Y0.shape[0], N + 1, N + 1):
            raise ValueError(
                f"`graphs` must have shape (B, N + 1, N + 1) = {(Y0.shape[0], N + 1, N + 1)}, "
                f"got {graphs.shape}"
            )
    if stiff_runs not in ("flag", "raise"):
        raise ValueError(f"`stiff_runs` must be 'flag' or 'raise', got {stiff_runs!r}")
    if int(chunk) < 1 or int(chunk) % PAD:
        raise ValueError(f"`chunk` must be a positive multiple of {PAD}, got {chunk}")
    _check_method(method)
    devs = _devices(devices)
    if dt is not None:
        _check_dt(options, dt)
    limits = initial_stability_limit(system, params, Y0, graphs, method=method)
    if dt is None:
        step = choose_adaptive_step(
            system, params, Y0, graphs, options=options, step_rtol=step_rtol,
            step_atol=step_atol, method=method, limits=limits,
        )  # fmt: skip
    else:
        nan = math.nan
        step = AdaptiveStepChoice(float(dt), nan, nan, nan, (), (float(dt),), method)
    # a run whose initial stability limit is below every step that refinement may reach
    refine = max(int(refine), 0)
    if stiff_runs == "raise" and np.any(limits < step.dt / 2**refine):
        bad = limits < step.dt / 2**refine
        raise StepSizeError(
            f"{int(bad.sum())} of {bad.size} runs need a {tableau(method).name} step below "
            f"{limits.min():.3g} s at t = 0 (dt = {step.dt:.3g}, refined at most to "
            f"{step.dt / 2**refine:.3g}); integrate them with formjax.simulate_adaptive, or "
            "use stiff_runs='flag'"
        )

    def integrate(idx, h, bar, report=None):
        n_blocks = -(-idx.size // int(chunk))
        per = -(-idx.size // n_blocks)  # equal blocks: one padded shape for all of them
        size = _padded_size(per, int(chunk))
        blocks = list(enumerate(range(0, idx.size, per)))
        if bar:
            from tqdm.auto import tqdm

            blocks = tqdm(blocks, desc="adaptive batch", unit="block")
        pending, parts = collections.deque(), []
        for i, a in blocks:  # dispatch ahead (asynchronous): the devices run concurrently
            sel = idx[a : a + per]
            G = None if graphs is None else graphs[sel]
            raw = _launch(
                system, params, Y0[sel], G, h, options, step_rtol, step_atol, method, size,
                devs[i % len(devs)],
            )  # fmt: skip
            pending.append((sel, raw))
            if len(pending) >= 2 * len(devs):
                parts.append(finish(*pending.popleft()))
                if report is not None:
                    report(len(parts), n_blocks)
        for p in pending:
            parts.append(finish(*p))
            if report is not None:
                report(len(parts), n_blocks)
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def finish(sel, raw):
        raw = _collect(raw, sel.size)
        cols = _metrics(raw, options)
        cols.update(
            gain_final=raw.gains_final.max(axis=1),
            gain_max=raw.gain_max,
            feedback_max=raw.feedback_max,
            gain_tail_change=np.abs(raw.gains_final - raw.gains_tail).max(axis=1),
            step_error=raw.step_error,
            gains=raw.gains_final,
        )
        return cols

    metrics = integrate(np.arange(Y0.shape[0]), step.dt, progress, on_block)
    metrics["dt"] = np.full(Y0.shape[0], step.dt)

    def unfit():  # fails its own Richardson check, or its step is beyond its stability limit
        return ~(metrics["step_error"] <= 1.0) | (limits < metrics["dt"])

    h = step.dt
    for _ in range(refine):  # those runs again at half the step, where that can help
        h = h / 2
        redo = np.flatnonzero(unfit() & (limits >= h))
        if options.horizon / h > options.max_steps:
            break
        if redo.size == 0:
            continue
        again = integrate(redo, h, False)
        for key, v in again.items():
            metrics[key][redo] = v
        metrics["dt"][redo] = h
    gains = metrics.pop("gains")
    refused = limits < metrics["dt"]
    inaccurate = ~(metrics["step_error"] <= 1.0)
    metrics.update(
        stability_limit=limits,
        refused=refused,
        inaccurate=inaccurate,
        failed=metrics["failed"] | refused | inaccurate,
    )
    return AdaptiveBatchResult(metrics, gains, step)


def _shapes(system):
    N, n, _, s = system.dims
    return [(n,), (N, n), (N, s), (N, s), (N,)]


# --------------------------------------------------------------------------------------
# studies: the chunks of formjax.run_study for adaptive params
# --------------------------------------------------------------------------------------

#: the most runs of one compiled call of an adaptive study (``run_adaptive_batch``'s chunk)
STUDY_BLOCK = 256


def study_block(chunk: int, n_devices: int) -> int:
    """Runs of one compiled call in an adaptive study: ``SMALL_BLOCK x 2^j``, the smallest
    that holds a chunk's share of one device, at most :data:`STUDY_BLOCK` (so every
    device gets a block, and the shapes are those of the pilot and the refinements)."""
    share = -(-int(chunk) // max(1, int(n_devices)))
    block = SMALL_BLOCK
    while block < min(share, STUDY_BLOCK):
        block *= 2
    return block


class AdaptiveIntegration(NamedTuple):
    """How :func:`formjax.run_study` integrates the runs of an adaptive study: the
    settings of :func:`run_adaptive_batch` (recorded in the study's manifest)."""

    method: str = "dop853"
    refine: int = 2
    step_rtol: float = 1e-5
    step_atol: float = 1e-5


_SAMPLERS: dict = {}


def _study_states(system, initial, size: int):
    """The jitted ``f(c0, key, start)`` that draws ``size`` runs from run id ``start`` on
    (the system and the distribution are constants of the program, as in the static
    chunk program), cached by their fingerprints."""
    cache_key = (system_key(system), fingerprint(initial), int(size))
    f = _SAMPLERS.get(cache_key)
    if f is None:

        def draw(c0, key, start):
            states, adj, extra = sample_runs(system, initial, key, _run_ids(start, size))
            Y0 = jax.vmap(lambda y: flatten_adaptive(adaptive_state(y, c0)))(states)
            return Y0, adj, extra

        if len(_SAMPLERS) > 16:
            _SAMPLERS.clear()
        f = _SAMPLERS[cache_key] = jax.jit(draw)
    return f


def study_initial_states(system, params: AdaptiveParams, initial, seed: int, first: int, n: int):
    """Runs ``first .. first + n - 1`` of the study ``seed``, drawn as every study draws
    them (:func:`formjax.engine.sample_runs`), with ``c_i(0) = c0``: ``(Y0 (n, D + N),
    graphs (n, N + 1, N + 1) or None, sampled columns)`` as NumPy arrays."""
    size = -(-int(n) // PAD) * PAD
    c0 = jnp.asarray(params.c0)
    out = _study_states(system, initial, size)(c0, jax.random.PRNGKey(seed), _start(first))
    Y0, adj, extra = jax.device_get(out)
    return (
        np.asarray(Y0)[:n],
        None if adj is None else np.asarray(adj)[:n],
        {k: np.asarray(v)[:n] for k, v in extra.items()},
    )


def resolve_adaptive_options(
    options: EngineOptions,
    system: FormationSystem,
    params: AdaptiveParams,
    initial,
    seed: int,
    integration: AdaptiveIntegration,
) -> EngineOptions:
    """The step of an adaptive study, chosen once before its chunks.

    :func:`choose_adaptive_step` on the study's first ``options.pilot_runs`` runs (the
    same runs whatever the run count, so a grown or resumed study keeps its step), or an
    explicit ``options.dt`` (``obs_dt / k``, k even), which only the runs' own checks test.
    Returns ``options`` with that ``dt`` and its :class:`formjax.engine.StepChoice` as
    ``accuracy`` (``estimated_error``: the pilot's relative difference of the metrics at
    dt and dt / 2).
    """
    method = _check_method(integration.method)
    if options.dt is not None:
        _check_dt(options, options.dt)
        note = "explicit dt: each run checks its own step (Richardson), refined or flagged"
        dt = float(options.dt)
        choice = StepChoice(method, dt, "explicit", options.rtol, math.nan, 0, (), note)
        return dataclasses.replace(options, accuracy=choice)
    Y0, graphs, _ = study_initial_states(system, params, initial, seed, 0, options.pilot_runs)
    step = choose_adaptive_step(
        system, params, Y0, graphs, options=options, step_rtol=integration.step_rtol,
        step_atol=integration.step_atol, method=method,
    )  # fmt: skip
    # the rejected steps' errors are not kept by the choice, only the accepted one's
    tried = (*((t, math.nan) for t in step.tried[:-1]), (step.dt, step.pilot_error))
    note = (
        f"{tableau(method).name} step obs_dt / {round(options.obs_dt / step.dt)}; smallest "
        f"initial stability limit of the pilot {step.stability_limit:.4g} s; the pilot's "
        f"Richardson estimate {step.pilot_step_error:.3g} (each run passes at <= 1)"
    )
    choice = StepChoice(
        method, step.dt, "accuracy", options.rtol, step.pilot_error, len(step.pilot_runs), tried,
        note,
    )  # fmt: skip
    return dataclasses.replace(options, dt=step.dt, accuracy=choice)


def adaptive_columns(
    system, params, options, initial, integration, seed, first, n, devices, block, on_block=None
) -> tuple[dict, float]:
    """Columns of runs ``first .. first + n - 1`` of an adaptive study (one chunk of
    :func:`formjax.run_study`) at the study's step ``options.dt``, and the seconds spent
    compiling: the static study's columns and sampled columns (a run whose graph fails
    Assumption 4 is failed) plus those of :func:`run_adaptive_batch`."""
    before = _compile_seconds()
    Y0, graphs, extra = study_initial_states(system, params, initial, seed, first, n)
    res = run_adaptive_batch(
        system, params, Y0, graphs, options=options, dt=options.dt, chunk=block,
        step_rtol=integration.step_rtol, step_atol=integration.step_atol,
        refine=integration.refine, method=integration.method, devices=devices,
        on_block=on_block,
    )  # fmt: skip
    cols = {"run": np.arange(first, first + n, dtype=np.int64), **res.metrics, **extra}
    if "graph_ok" in extra:
        cols["failed"] = cols["failed"] | ~extra["graph_ok"]
        cols["settled"] = cols["settled"] & extra["graph_ok"]
    return cols, _compile_seconds() - before


def adaptive_accuracy(metrics: dict, dt: float) -> dict:
    """The runs an adaptive study's step did not suit: ``refined`` (ended at a smaller
    step than ``dt``), ``refused`` (step beyond the run's stability limit) and
    ``inaccurate`` (own check failed after refinement); the last two are failed runs."""
    return {
        "refined": int(np.sum(np.asarray(metrics["dt"]) < dt)),
        "refused": int(np.sum(metrics["refused"])),
        "inaccurate": int(np.sum(metrics["inaccurate"])),
    }


_COMPILE_EVENTS = frozenset(
    {
        "/jax/core/compile/jaxpr_trace_duration",
        "/jax/core/compile/jaxpr_to_mlir_module_duration",
        "/jax/core/compile/backend_compile_duration",
    }
)
_COMPILED = [0.0, False]  # seconds so far, listener registered


def _compile_seconds() -> float:
    """Seconds this process has spent tracing and compiling since the first call."""
    if not _COMPILED[1]:

        def listen(event, seconds, **_):
            if event in _COMPILE_EVENTS:
                _COMPILED[0] += seconds

        jax.monitoring.register_event_duration_secs_listener(listen)
        _COMPILED[1] = True
    return _COMPILED[0]
