"""Per-run metrics of a closed-loop simulation, defined on a fixed observation grid.

Every metric is a function of the trajectory sampled on the **observation grid**
``t_j = j * obs_dt, j = 0..n_obs`` (``T = n_obs * obs_dt``; default ``obs_dt = 0.05`` s),
never of the integrator's step: the engine's step ``dt`` must divide ``obs_dt``, and any other
implementation (scipy, NumPy, C, ...) that samples its solution on the same grid computes
the same quantities. With ``e(t) = x(t) - d(t) - 1 x_0(t)`` the stacked formation error
((14) of the paper), ``w_til = w_hat - w`` the observer error ((16)) and ``u`` the input of
protocol (5):

ultimate_bound
    ``max ||e(t_j)||_2`` over the grid points of the tail window ``T - tau <= t_j <= T``
    (``j >= j0 = n_obs - tau / obs_dt``). This is the quantity the paper calls the uniform
    ultimate bound of e, measured on a finite horizon.
ultimate_bound_<i>
    the same for follower i alone: ``max ||e_i(t_j)||`` over the tail window.
previous_window_max
    ``max ||e(t_j)||`` over the window of the same length before the tail,
    ``max(0, j0 - (n_obs - j0)) <= j < j0``.
tail_growth
    ``max ||e||`` over the second half of the tail window divided by that over its first
    half, both from the envelope blocks that lie inside the tail (block b covers
    ``b K < j <= (b + 1) K``, see settling_time; with an odd count the middle block is in
    neither half); NaN when the tail holds fewer than two blocks or the run failed.
growing
    the run did not fail and its error grows over the tail: ``ultimate_bound >
    growth_factor * previous_window_max`` and ``tail_growth > sqrt(growth_factor)``. These
    are two estimates of one exponential growth (over a window length and over half of
    one), so an error that grows steadily at a rate above ``ln(growth_factor) / tail``
    trips both, while a burst or noise that raises only one of them does not. A growing
    run's tail maximum is no ultimate bound (the error has not reached one): growing runs
    are counted and, like failed runs, excluded from every statistic.
settled
    the run neither failed nor grows, and the tail maximum and the maximum over the window
    before it agree within a factor ``1 + settle_rtol`` either way:
    ``previous_window_max <= (1 + settle_rtol) * ultimate_bound`` (no longer shrinking) and
    ``ultimate_bound <= (1 + settle_rtol) * previous_window_max`` (not rising).
settling_time
    the end of the last envelope block (length ``envelope_dt``) in which ``||e(t_j)||``
    exceeds ``tube * ultimate_bound``; 0 if none. The envelope of block b is the max of
    ``||e(t_j)||`` over ``b K < j <= (b + 1) K`` (block 0 also includes j = 0),
    ``K = envelope_dt / obs_dt``.
peak_error
    ``max ||e(t_j)||`` over the whole grid.
peak_observer_error, final_observer_error
    ``max ||w_til(t_j)||`` over the grid and ``||w_til(T)||``.
final_error
    ``||e(T)||``.
control_energy
    trapezoidal rule of ``||u(t_j)||^2`` on the grid, ``sum_j obs_dt (|u_j|^2 + |u_{j+1}|^2) / 2``.
failed
    the final state or a running maximum is not finite, or ``||e||`` or ``||w_til||`` exceeded
    ``divergence_bound`` on the grid. Failed runs are counted and excluded from every
    statistic (:func:`formjax.montecarlo.summarize`).

:func:`metrics_from_samples` computes the same definitions from sampled trajectories in
NumPy; it is the reference other integrators are compared with.
"""

from __future__ import annotations

import math

import jax
import numpy as np

__all__ = [
    "EXCLUDING_FLAGS",
    "METRIC_COLUMNS",
    "finalize",
    "included_runs",
    "metrics_from_samples",
    "observation_grid",
    "tail_mask",
]

#: scalar per-run metrics stored in the Parquet files, in order
METRIC_COLUMNS = (
    "ultimate_bound",
    "previous_window_max",
    "settling_time",
    "peak_error",
    "final_error",
    "peak_observer_error",
    "final_observer_error",
    "control_energy",
)


#: per-run flags that keep a run out of every statistic besides ``failed`` (each counted):
#: ``growing`` (above) and ``leader_lost`` (:mod:`formjax.uncertainty`)
EXCLUDING_FLAGS = ("growing", "leader_lost")


def included_runs(metrics) -> np.ndarray:
    """Mask of the runs the statistics use: not failed, not growing, leader not lost."""
    ok = ~np.asarray(metrics["failed"], bool)
    for flag in EXCLUDING_FLAGS:
        if flag in metrics:
            ok &= ~np.asarray(metrics[flag], bool)
    return ok


def observation_grid(horizon: float, obs_dt: float = 0.05) -> np.ndarray:
    """The grid ``t_j = j obs_dt``, j = 0..horizon / obs_dt (horizon must be a multiple)."""
    n = horizon / obs_dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ValueError(f"`horizon` = {horizon} must be a multiple of `obs_dt` = {obs_dt}")
    return np.arange(round(n) + 1) * obs_dt


def tail_mask(horizon: float, tail: float, obs_dt: float = 0.05) -> np.ndarray:
    """Boolean mask of the grid points in the tail window [horizon - tail, horizon]."""
    n_obs = round(horizon / obs_dt)
    j0 = n_obs - round(tail / obs_dt)
    return np.arange(n_obs + 1) >= j0


def _tail_blocks(n_obs: int, tail_start: int, obs_per_block: int, n_blocks: int) -> range:
    """Indices of the envelope blocks that lie inside the tail window (``j >= j0``)."""
    b0 = -(-(tail_start - 1) // obs_per_block) if tail_start > 0 else 0
    return range(min(b0, n_blocks), n_blocks)


def _growth_flags(env, ub, prev, failed, options):
    """``(tail_growth, growing, settled)`` per run from the envelope ``(n_blocks, B)`` and
    the tail and previous-window maxima (the definitions in the module docstring)."""
    env = np.asarray(env, float)
    blocks = _tail_blocks(options.n_obs, options.tail_start, options.obs_per_block, env.shape[0])
    half = len(blocks) // 2
    with np.errstate(invalid="ignore", divide="ignore"):
        if half >= 1:
            first = env[blocks[0] : blocks[0] + half].max(axis=0)
            last = env[blocks[-1] - half + 1 : blocks[-1] + 1].max(axis=0)
            growth = np.where(failed, np.nan, last / first)
        else:
            growth = np.full(ub.shape, np.nan)
        g = float(options.growth_factor)
        growing = ~failed & (ub > g * prev) & (growth > math.sqrt(g))
        r = 1.0 + float(options.settle_rtol)
        settled = ~failed & ~growing & (prev <= r * ub) & (ub <= r * prev)
    return growth, growing, settled


def finalize(raw, options) -> dict[str, np.ndarray]:
    """Per-run NumPy metrics (columns) from the engine's :class:`~formjax.engine.RawMetrics`.

    Adds ``failed``, ``settled``, ``growing``, ``tail_growth`` and ``settling_time`` (from
    the envelope) to the running values; the per-follower bounds become columns
    ``ultimate_bound_1..N``.
    """
    ub = np.asarray(raw.ultimate_bound)
    failed = ~np.asarray(raw.finite) | ~np.isfinite(ub)
    prev = np.asarray(raw.previous_window_max)
    env = np.asarray(raw.envelope)  # (n_blocks, B)
    growth, growing, settled = _growth_flags(env, ub, prev, failed, options)
    with np.errstate(invalid="ignore"):
        above = env > options.tube * ub[None, :]
    n_blocks = env.shape[0]
    last = np.where(above.any(axis=0), n_blocks - 1 - np.argmax(above[::-1], axis=0), -1)
    settling = (last + 1) * options.envelope_dt
    settling = np.where(failed, np.nan, settling)
    out = {
        "failed": failed,
        "settled": settled,
        "growing": growing,
        "ultimate_bound": ub,
        "previous_window_max": prev,
        "settling_time": settling,
        "peak_error": np.asarray(raw.peak_error),
        "final_error": np.asarray(raw.final_error),
        "peak_observer_error": np.asarray(raw.peak_observer_error),
        "final_observer_error": np.asarray(raw.final_observer_error),
        "control_energy": np.asarray(raw.control_energy),
    }
    out["tail_growth"] = growth
    for i, row in enumerate(np.asarray(raw.ultimate_bound_follower)):
        out[f"ultimate_bound_{i + 1}"] = row
    if raw.soft_bound is not None:
        out["soft_bound"] = np.asarray(raw.soft_bound)
    return out


def metrics_from_samples(
    t,
    e,
    w_til,
    u,
    *,
    horizon: float,
    tail: float,
    obs_dt: float = 0.05,
    envelope_dt: float = 0.5,
    settle_rtol: float = 0.05,
    growth_factor: float = 2.0,
    tube: float = 1.1,
    divergence_bound: float = 1e6,
) -> dict[str, float]:
    """The metrics of one run from its samples on the observation grid (NumPy reference).

    Args:
        t: the grid ``observation_grid(horizon, obs_dt)`` (checked).
        e: ``(n_obs + 1, N, n)`` formation errors at the grid points.
        w_til: ``(n_obs + 1, N, s)`` observer errors.
        u: ``(n_obs + 1, N, m)`` control inputs.

    Returns:
        A dict with the same keys and definitions as :func:`finalize` (scalars).
    """
    grid = observation_grid(horizon, obs_dt)
    t = np.asarray(t, float)
    if t.shape != grid.shape or np.max(np.abs(t - grid)) > 1e-9:
        raise ValueError("`t` must be the observation grid observation_grid(horizon, obs_dt)")
    e, w_til, u = (np.asarray(a, float) for a in (e, w_til, u))
    n_obs = grid.size - 1
    ne = np.linalg.norm(e.reshape(n_obs + 1, -1), axis=1)
    nf = np.linalg.norm(e, axis=2)
    nw = np.linalg.norm(w_til.reshape(n_obs + 1, -1), axis=1)
    uu = np.sum(u.reshape(n_obs + 1, -1) ** 2, axis=1)
    j0 = n_obs - round(tail / obs_dt)
    jp = max(0, j0 - (n_obs - j0))
    ub = ne[j0:].max()
    prev = ne[jp:j0].max() if j0 > jp else -np.inf
    finite = np.all(np.isfinite(ne)) and np.all(np.isfinite(nw))
    failed = not finite or ne.max() > divergence_bound or nw.max() > divergence_bound
    K = round(envelope_dt / obs_dt)
    env = ne[1:].reshape(-1, K).max(axis=1)
    env[0] = max(env[0], ne[0])
    above = np.flatnonzero(env > tube * ub)
    first_tail = -(-(j0 - 1) // K) if j0 > 0 else 0  # envelope blocks inside the tail
    tail_env = env[first_tail:]
    half = tail_env.size // 2
    growth = np.nan
    if half and not failed:
        with np.errstate(divide="ignore", invalid="ignore"):
            growth = float(np.float64(tail_env[-half:].max()) / tail_env[:half].max())
    growing = bool(not failed and ub > growth_factor * prev and growth > math.sqrt(growth_factor))
    r = 1 + settle_rtol
    out = {
        "failed": bool(failed),
        "settled": bool(not failed and not growing and prev <= r * ub and ub <= r * prev),
        "growing": growing,
        "ultimate_bound": float(ub),
        "previous_window_max": float(prev),
        "settling_time": float((above[-1] + 1) * envelope_dt if above.size else 0.0),
        "peak_error": float(ne.max()),
        "final_error": float(ne[-1]),
        "peak_observer_error": float(nw.max()),
        "final_observer_error": float(nw[-1]),
        "control_energy": float(np.sum(0.5 * obs_dt * (uu[1:] + uu[:-1]))),
        "tail_growth": float(growth),
    }
    for i in range(nf.shape[1]):
        out[f"ultimate_bound_{i + 1}"] = float(nf[j0:, i].max())
    return out


def chunk_columns(raw, extra, options, start, n_valid) -> dict[str, np.ndarray]:
    """The table columns of one computed chunk: :func:`finalize` of its raw metrics and its
    sampled ``extra`` columns, cut to the ``n_valid`` runs from run id ``start`` on."""
    cols = finalize(jax.device_get(raw), options)
    cols = {k: np.asarray(v)[:n_valid] for k, v in cols.items()}
    for name, v in extra.items():  # sampled columns (disturbance_amplitude, graph_ok, ...)
        cols[name] = np.asarray(v)[:n_valid]
    if "leader_lost" in cols:  # no follower heard the leader over the tail: not settled
        cols["settled"] = cols["settled"] & ~np.asarray(cols["leader_lost"], bool)
    return {"run": np.arange(start, start + n_valid, dtype=np.int64), **cols}
