"""Batched fixed-step integration of the adaptive loop: the gains are part of the batched state.

One run's state is :class:`~formjax.adaptive.AdaptiveState` stacked as a vector of length
``D + N`` (leader, followers, disturbances, observer states, then the gains c_i); a batch
is ``(B, D + N)``. Each run may carry its own graph as traced data (a dense adjacency, as
:attr:`formjax.Params.graph`), so one compiled program serves every graph of one size.
The right-hand side is :func:`formjax.adaptive_vector_field` itself, vmapped over the runs
(no second copy of the loop).

Integrator: classical RK4 at a fixed step ``dt = obs_dt / k`` (k even), and every run
checks its own step. Over each observation interval the state is advanced twice from the
same start: k steps of dt (the result) and k/2 steps of 2 dt; for a fourth-order method
the difference divided by 2^4 - 1 estimates the error of the result (Richardson), in the
scaled max norm ``|diff| / (atol + rtol |y|)``. A run whose estimate exceeds 1 in any
interval is flagged ``inaccurate``. Before integrating, the RK4 stability limit of the
vector field's Jacobian at each run's initial state (eigenvalues with negative real part)
is computed; a run whose limit is below dt is ``refused`` (the rho law of Li et al. 2015
from large initial errors has eigenvalues near -2e4). The step itself is chosen by
:func:`choose_adaptive_step`: stable for the pilot runs, then step doubling on the pilot
(dt against dt / 2 over the whole horizon) until the metrics agree to ``rtol`` and every
pilot run passes its own check.

Metrics are those of :mod:`formjax.metrics`, computed by
:func:`formjax.metrics_from_samples` on the observation grid: every metric depends on the
formation error only through ``||e_i(t_j)||``, on the observer error through
``||w_til(t_j)||`` and on the input through ``||u(t_j)||``, so the kernel returns these
norms and nothing larger.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .adaptive import AdaptiveParams, AdaptiveState, adaptive_outputs, adaptive_vector_field
from .dynamics import FormationSystem
from .engine import EngineOptions, StepSizeError
from .metrics import metrics_from_samples, observation_grid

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

#: Richardson factor of a fourth-order method: err(dt) ~ (y_dt - y_2dt) / (2^4 - 1)
_RICHARDSON = 15.0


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


@eqx.filter_jit
def _kernel(system, params, Y0, graphs, ks, j0, obs_dt, rtol, atol):
    F = _batched_field(system, params, graphs)
    norms = _batched_norms(system, params, graphs)

    def rk4(t, Y, h):
        k1 = F(t, Y)
        k2 = F(t + 0.5 * h, Y + (0.5 * h) * k1)
        k3 = F(t + 0.5 * h, Y + (0.5 * h) * k2)
        k4 = F(t + h, Y + h * k3)
        return Y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def advance(t0, Y, h, steps):
        return jax.lax.fori_loop(0, steps, lambda i, Z: rk4(t0 + i * h, Z, h), Y)

    def interval(carry, jk):
        (Y, err, gmax, cmax, ctail), (j, k) = carry, jk
        t0 = j * obs_dt
        dt = obs_dt / k
        Y1 = advance(t0, Y, dt, k)
        Y2 = advance(t0, Y, 2.0 * dt, k // 2)
        scale = atol + rtol * jnp.maximum(jnp.abs(Y), jnp.abs(Y1))
        est = jnp.max(jnp.abs(Y1 - Y2) / scale, axis=1) / _RICHARDSON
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

    if graphs is None:
        return jax.vmap(lambda v: one(v, None))(Y0)
    return jax.vmap(one)(Y0, graphs)


def _rk4_limits(lam):
    """Per row of eigenvalues ``lam (B, M)``: largest h with ``|R(h lam)| <= 1`` on Re < 0."""
    decaying = lam.real < -1e-12
    radius = np.where(decaying, np.abs(lam), 0.0).max(axis=1)

    def stable(h):
        z = h[:, None] * lam
        r = np.abs(1 + z * (1 + z / 2 * (1 + z / 3 * (1 + z / 4))))
        return np.all(~decaying | (r <= 1 + 1e-12), axis=1)

    lo = np.zeros(lam.shape[0])
    hi = np.where(radius > 0, 3.0 / np.where(radius > 0, radius, 1.0), np.inf)
    finite = np.isfinite(hi)
    for _ in range(60):  # bisection on [0, 3 / |lambda|_max] (RK4 is unstable beyond 2.79)
        mid = np.where(finite, 0.5 * (lo + hi), 0.0)
        ok = stable(mid)
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    return np.where(finite, lo, np.inf)


def initial_stability_limit(system, params: AdaptiveParams, Y0, graphs=None) -> np.ndarray:
    """Per run, the largest RK4 step stable for the Jacobian of the loop at its initial state.

    The Jacobian of :func:`formjax.adaptive_vector_field` (state and gains) at ``t = 0``;
    its eigenvalues with negative real part bound the step, those on or right of the
    imaginary axis (the exosystem, the gains' own slow modes) do not. This is a property of
    the integration, not of the protocol: no follower computes it.

    Args:
        system: the network (its dimensions; its graph where ``graphs`` is None).
        params: the adaptive parameters.
        Y0: ``(B, D + N)`` initial states (:func:`flatten_adaptive`).
        graphs: ``(B, N + 1, N + 1)`` adjacency per run, or None.

    Returns:
        ``(B,)`` step limits (inf where no mode decays).
    """
    J = np.asarray(jax.device_get(_jacobians(system, params, jnp.asarray(Y0), graphs)))
    finite = np.all(np.isfinite(J), axis=(1, 2))
    lam = np.linalg.eigvals(np.where(finite[:, None, None], J, 0.0))
    return np.where(finite, _rk4_limits(lam), 0.0)


class AdaptiveStepChoice(NamedTuple):
    """How the step was chosen (see :func:`choose_adaptive_step`).

    Attributes:
        dt: the step, ``obs_dt / k``.
        stability_limit: the smallest initial RK4 limit over the pilot runs.
        pilot_error: relative difference of the pilot's metrics at dt and dt / 2.
        pilot_step_error: largest per-run Richardson estimate on the pilot at dt.
        pilot_runs: the run indices of the pilot.
        tried: every dt tried, largest first.
    """

    dt: float
    stability_limit: float
    pilot_error: float
    pilot_step_error: float
    pilot_runs: tuple[int, ...]
    tried: tuple[float, ...]

    def to_dict(self) -> dict:
        """Plain types (for JSON)."""
        return {
            k: (list(v) if isinstance(v, tuple) else float(v)) for k, v in self._asdict().items()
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
    """RK4 steps in each observation interval: ``warmup_factor`` times more in the start-up."""
    n_obs = round(options.horizon / options.obs_dt)
    k = round(options.obs_dt / dt)
    ks = np.full(n_obs, k)
    ks[: warmup_intervals(options)] = k * int(options.warmup_factor)
    return ks


def _simulate(system, params, Y0, graphs, dt, options, rtol, atol):
    """The kernel on a padded batch; NumPy outputs of the real runs only."""
    B = Y0.shape[0]
    size = -(-B // PAD) * PAD
    raw = _kernel(
        system,
        params,
        jnp.asarray(_pad(Y0, size)),
        None if graphs is None else jnp.asarray(_pad(graphs, size)),
        jnp.asarray(_steps_per_interval(options, dt), jnp.int32),
        jnp.asarray(round((options.horizon - options.tail) / options.obs_dt), jnp.int32),
        jnp.asarray(options.obs_dt),
        jnp.asarray(rtol),
        jnp.asarray(atol),
    )
    raw = _Raw(*(np.asarray(a) for a in jax.device_get(raw)))
    over_time = {"e_follower", "observer", "input_norm"}  # (n_obs + 1, B, ...)
    return _Raw(**{f: a[:, :B] if f in over_time else a[:B] for f, a in raw._asdict().items()})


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
                horizon=options.horizon,
                tail=options.tail,
                obs_dt=options.obs_dt,
                envelope_dt=options.envelope_dt,
                settle_rtol=options.settle_rtol,
                tube=options.tube,
                divergence_bound=options.divergence_bound,
            )
        )
    return {key: np.asarray([r[key] for r in rows]) for key in rows[0]}


def _pilot_error(a: dict, b: dict, ra: _Raw, rb: _Raw) -> tuple[float, float]:
    """(metrics' relative difference at dt and dt / 2, largest Richardson estimate at dt).

    Runs that fail at both steps (a diverging loop, not a step problem) are left out; a
    run that fails at one step only makes the step unacceptable (inf).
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
    return float(np.max(errs)), float(np.max(ra.step_error[ok]))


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
) -> AdaptiveStepChoice:
    """The largest ``dt = obs_dt / k`` (k even) that is stable and accurate on a pilot batch.

    ``system, params, Y0, graphs, options, step_rtol, step_atol`` are those of
    :func:`run_adaptive_batch` (a :class:`~formjax.FormationSystem`, the
    :class:`~formjax.AdaptiveParams`, ``(B, D + N)`` states, optional per-run graphs, the
    :class:`~formjax.EngineOptions`).

    The pilot is ``pilot_runs`` runs spread evenly over the batch (default
    ``options.pilot_runs``). Start from the largest dt below the smallest initial RK4
    stability limit of the pilot (:func:`initial_stability_limit`, times
    ``options.safety``); halve it until the pilot's ultimate bounds, final gains and
    largest gains at dt and dt / 2 agree to ``options.rtol`` and every pilot run's own
    Richardson estimate is at most 1 (pilot runs that fail at both steps, a diverging loop,
    are left out; one that fails at one step only rejects the step).

    Raises:
        StepSizeError: when the step would need more than ``options.max_steps`` steps.
    """
    options = EngineOptions() if options is None else options
    Y0 = np.asarray(Y0)
    B = Y0.shape[0]
    P = min(B, options.pilot_runs if pilot_runs is None else int(pilot_runs))
    idx = np.unique(np.linspace(0, B - 1, P).round().astype(int))
    Yp = Y0[idx]
    Gp = None if graphs is None else np.asarray(graphs)[idx]
    limit = float(initial_stability_limit(system, params, Yp, Gp).min())
    k_max = options.max_steps * options.obs_dt / options.horizon
    k = 2
    while options.obs_dt / k > options.safety * limit:
        k *= 2
    tried = []
    while k <= k_max:
        dt = options.obs_dt / k
        tried.append(dt)
        ra = _simulate(system, params, Yp, Gp, dt, options, step_rtol, step_atol)
        rb = _simulate(system, params, Yp, Gp, dt / 2, options, step_rtol, step_atol)
        err, step_err = _pilot_error(_metrics(ra, options), _metrics(rb, options), ra, rb)
        if err <= options.rtol and step_err <= 1.0:
            return AdaptiveStepChoice(dt, limit, err, step_err, tuple(idx.tolist()), tuple(tried))
        k *= 2
    raise StepSizeError(
        f"no RK4 step obs_dt / k within `options.max_steps` = {options.max_steps} steps meets "
        f"rtol = {options.rtol} on the pilot runs {idx.tolist()} (initial stability limit "
        f"{limit:.3g} s, steps tried {[f'{t:.3g}' for t in tried]}); the loop is too stiff for a "
        "fixed step: integrate these runs with formjax.simulate_adaptive (adaptive steps)"
    )


class AdaptiveBatchResult(NamedTuple):
    """Per-run results of :func:`run_adaptive_batch`.

    Attributes:
        metrics: the columns of :func:`formjax.metrics_from_samples` per run, plus
            ``gain_final`` (max_i c_i(T)), ``gain_max`` (max over the grid and i of c_i),
            ``feedback_max`` (the same for g_i = c_i + rho_i), ``gain_tail_change``
            (max_i |c_i(T) - c_i(T - tail)|), ``step_error`` (the
            largest Richardson estimate), ``stability_limit`` (initial RK4 limit),
            ``dt`` (the step the run ended with, see ``refine``), ``refused`` and
            ``inaccurate``; ``failed`` includes both flags.
        gains_final: ``(B, N)`` c_i(T).
        step: the :class:`AdaptiveStepChoice` (or the given dt, unchecked on a pilot).
    """

    metrics: dict
    gains_final: np.ndarray
    step: AdaptiveStepChoice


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
    progress: bool = False,
) -> AdaptiveBatchResult:
    """Integrate a batch of adaptive runs at one checked RK4 step and compute their metrics.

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
        chunk: runs per compiled call (a multiple of 8).
        step_rtol, step_atol: tolerances of each run's Richardson estimate.
        stiff_runs: ``"flag"`` (a run whose initial stability limit is below dt is
            integrated, flagged ``refused`` and counted as failed) or ``"raise"``.
        refine: how many times a run that fails its own Richardson check is integrated
            again at half the step (its ``dt`` column says which step it ended with); a
            run still failing is flagged ``inaccurate``.
        progress: a tqdm bar over chunks.

    Raises:
        ValueError: on a bad dt, chunk, stiff_runs or shapes.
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
    if dt is None:
        step = choose_adaptive_step(
            system, params, Y0, graphs, options=options, step_rtol=step_rtol, step_atol=step_atol
        )
    else:
        k = options.obs_dt / float(dt)
        if not (float(dt) > 0 and abs(k - round(k)) < 1e-9 * k and round(k) % 2 == 0):
            raise ValueError(
                f"`dt` must be obs_dt / k with k even (obs_dt = {options.obs_dt}), got {dt}"
            )
        step = AdaptiveStepChoice(float(dt), math.nan, math.nan, math.nan, (), (float(dt),))
    limits = initial_stability_limit(system, params, Y0, graphs)
    refused = limits < step.dt
    if stiff_runs == "raise" and refused.any():
        raise StepSizeError(
            f"{int(refused.sum())} of {refused.size} runs need an RK4 step below "
            f"{limits.min():.3g} s at t = 0 (dt = {step.dt:.3g}); integrate them with "
            "formjax.simulate_adaptive, or use stiff_runs='flag'"
        )

    def integrate(idx, h, bar):
        parts = []
        starts = range(0, idx.size, int(chunk))
        if bar:
            from tqdm.auto import tqdm

            starts = tqdm(starts, desc="adaptive batch", unit="chunk")
        for a in starts:
            sel = idx[a : a + int(chunk)]
            G = None if graphs is None else graphs[sel]
            raw = _simulate(system, params, Y0[sel], G, h, options, step_rtol, step_atol)
            cols = _metrics(raw, options)
            cols.update(
                gain_final=raw.gains_final.max(axis=1),
                gain_max=raw.gain_max,
                feedback_max=raw.feedback_max,
                gain_tail_change=np.abs(raw.gains_final - raw.gains_tail).max(axis=1),
                step_error=raw.step_error,
                gains=raw.gains_final,
            )
            parts.append(cols)
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    metrics = integrate(np.arange(Y0.shape[0]), step.dt, progress)
    metrics["dt"] = np.full(Y0.shape[0], step.dt)
    h = step.dt
    for _ in range(int(refine)):  # runs that fail their own check: again at half the step
        redo = np.flatnonzero(~(metrics["step_error"] <= 1.0) & ~refused)
        if redo.size == 0 or options.horizon / (h / 2) > options.max_steps:
            break
        h = h / 2
        again = integrate(redo, h, False)
        for key, v in again.items():
            metrics[key][redo] = v
        metrics["dt"][redo] = h
    gains = metrics.pop("gains")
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
