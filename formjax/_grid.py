"""The engine's time grid and its checks, in pure Python (no JAX, no NumPy).

One validator for the engine options that fix the grid (horizon, tail, obs_dt,
envelope_dt, dt, max_steps): :class:`formjax.EngineOptions` runs it at construction
(whatever the source: the API, a scenario's ``[engine]`` table) and the CLI runs the same
function on its flags before anything is imported or computed, so that the same values are
legal from a file and from the command line. Every error is a ValueError whose message
starts with the name of the field in backquotes (the CLI maps it to the flag).
"""

from __future__ import annotations

import fractions
import math

__all__ = ["ENVELOPE_DT", "OBS_DT", "check_grid", "largest_step", "step_layout"]

#: the default observation step (s): every metric is defined on t_j = j OBS_DT
OBS_DT = 0.05
#: the default envelope block (s): a multiple of obs_dt that divides the horizon
ENVELOPE_DT = 0.5
#: the largest step the exponential integrator's step choice tries (s)
LONGEST_STEP = 0.5


def ratio(value: float, unit: float) -> fractions.Fraction:
    """``value / unit`` as a Fraction (both floats in seconds): exactly ``1/k`` or ``k`` when
    it is one to round-off, for any integer k (the step choice halves its candidates and
    divides them again for the start-up phase, so k is not bounded), else the nearest
    fraction with a small denominator."""
    x = value / unit
    k = round(1 / x) if 0 < x < 1 else round(x)
    if k >= 1 and abs((x * k if x < 1 else x / k) - 1) <= 1e-9:
        return fractions.Fraction(1, k) if x < 1 else fractions.Fraction(k)
    return fractions.Fraction(x).limit_denominator(4096)


def multiple(name: str, value: float, unit: float, unit_name: str) -> int:
    """``value / unit`` when it is a positive integer, else a ValueError naming ``name``."""
    k = value / unit
    if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
        raise ValueError(
            f"`{name}` = {value} must be a positive integer multiple of {unit_name} = {unit}"
        )
    return round(k)


def step_layout(dt: float, obs_dt: float, envelope_dt: float, integrator: str) -> tuple[int, int]:
    """``(steps per macro interval, grid points per macro interval)`` for step ``dt``: dt is
    ``obs_dt / k`` (any integrator) or ``k obs_dt`` dividing ``envelope_dt`` (the
    exponential integrator's long steps)."""
    r = ratio(dt, obs_dt)
    if abs(float(r) - dt / obs_dt) > 1e-9 * max(1.0, dt / obs_dt):
        raise ValueError(
            f"`dt` = {dt} must be obs_dt / k or k obs_dt for an integer k (obs_dt = {obs_dt})"
        )
    if r.numerator == 1:
        return r.denominator, 1
    if r.denominator != 1:
        raise ValueError(
            f"`dt` = {dt} must be obs_dt / k or k obs_dt for an integer k (obs_dt = "
            f"{obs_dt}), got {r.numerator}/{r.denominator} obs_dt"
        )
    if integrator == "rk4":
        raise ValueError(f"RK4 needs `dt` <= `obs_dt` = {obs_dt}, got {dt}")
    if round(envelope_dt / obs_dt) % r.numerator:
        raise ValueError(
            f"`dt` = {dt} must divide `envelope_dt` = {envelope_dt} when it exceeds obs_dt"
        )
    return 1, r.numerator


def largest_step(obs_dt: float, envelope_dt: float, integrator: str, step: str) -> float:
    """The largest step the step choice may take: for the exponential integrator (or
    ``"auto"``) a multiple of obs_dt dividing ``envelope_dt``, at most :data:`LONGEST_STEP`;
    obs_dt for RK4 and the stability rule."""
    if integrator == "rk4" or step == "stability":
        return obs_dt
    K = round(envelope_dt / obs_dt)
    steps = [m * obs_dt for m in range(1, K + 1) if K % m == 0]
    return max([h for h in steps if h <= LONGEST_STEP * (1 + 1e-9)] or [obs_dt])


def _positive(name: str, v) -> None:
    if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"`{name}` must be a finite number > 0, got {v!r}")


def check_grid(
    *,
    horizon: float,
    tail: float,
    obs_dt: float = OBS_DT,
    envelope_dt: float = ENVELOPE_DT,
    dt: float | None = None,
    integrator: str = "auto",
    step: str = "accuracy",
    max_steps: int | None = None,
) -> None:
    """Check the grid options (ValueError naming the field).

    The tail window ``[horizon - tail, horizon]`` starts after t = 0 (a tail as long as the
    horizon makes the "ultimate bound" the transient's peak); horizon and tail are
    multiples of obs_dt and ``envelope_dt`` a multiple of it dividing the horizon; an
    explicit dt has a valid layout (:func:`step_layout`); without one, ``max_steps``
    leaves room for the largest step the step choice may take (an explicit dt is held to
    ``max_steps`` when the options are resolved).
    """
    for name, v in (("horizon", horizon), ("tail", tail), ("obs_dt", obs_dt)):
        _positive(name, v)
    _positive("envelope_dt", envelope_dt)
    if dt is not None:
        _positive("dt", dt)
    if tail >= horizon:
        raise ValueError(
            f"`tail` = {tail} s must be < `horizon` = {horizon} s (the tail window "
            "[horizon - tail, horizon] must start after t = 0, or the ultimate bound is the "
            "transient's peak)"
        )
    n_obs = multiple("horizon", horizon, obs_dt, "obs_dt")
    multiple("tail", tail, obs_dt, "obs_dt")
    k = multiple("envelope_dt", envelope_dt, obs_dt, "obs_dt")
    if n_obs % k:
        raise ValueError(f"`envelope_dt` = {envelope_dt} must divide `horizon` = {horizon}")
    if dt is not None:
        step_layout(dt, obs_dt, envelope_dt, integrator)
    if dt is None and max_steps is not None:
        h = largest_step(obs_dt, envelope_dt, integrator, step)
        if round(horizon / h) > max_steps:
            raise ValueError(
                f"`max_steps` = {max_steps} allows no step over `horizon` = {horizon} s: even "
                f"the largest step the step choice may take, {h:g} s, takes "
                f"{round(horizon / h)} steps; raise `max_steps` or shorten the horizon"
            )
