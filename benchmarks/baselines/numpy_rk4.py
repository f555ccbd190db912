"""Hand-vectorised NumPy: classical RK4 with a fixed step over the whole batch at once.

The right-hand side follows the equations agent-wise, with the batch as the leading
axis: ``X (R, N, n)``, ``L1 @ X`` broadcasting over runs. Formation terms depend on t
only and are computed once per stage for all runs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["batch_rhs", "fixed_step_bounds", "rk4_bounds"]


def batch_rhs(p):
    """``f(t, Y)`` for ``Y (R, dim)``, returning ``(R, dim)``."""
    N, n, s = p.N, p.n, p.s
    A_T, BF_T, S_T, St_T = p.A.T, (p.B @ p.F).T, p.S.T, p.S_true.T
    LoT, KT, FT, BT = p.Lo.T, p.K.T, p.F.T, p.B.T
    G_T = (p.S @ p.Lo - p.Lo @ p.A).T
    H_T = (p.Lo @ p.B @ p.K).T
    L1, L2, c, g = p.L1, p.L2, p.c, p.gamma
    ox, ow, oe = n, n + N * n, n + N * n + N * s

    def f(t, Y):
        R = Y.shape[0]
        lead = Y[:, :ox]
        X = Y[:, ox:ow].reshape(R, N, n)
        W = Y[:, ow:oe].reshape(R, N, s)
        E = Y[:, oe:].reshape(R, N, s)
        d, dd = p.formation(t)
        v = (dd - d @ A_T) @ p.Bbar.T  # (N, m), same for every run
        Z = L1 @ (X - d) + L2[:, None] * lead[:, None, :]
        Wh = E + Z @ LoT
        U = c * (Z @ KT) + v - Wh @ FT
        out = np.empty_like(Y)
        out[:, :ox] = lead @ A_T + g * np.sin(lead)
        out[:, ox:ow] = (X @ A_T + U @ BT + g * np.sin(X) + W @ BF_T).reshape(R, -1)
        out[:, ow:oe] = (W @ St_T).reshape(R, -1)
        out[:, oe:] = (E @ S_T + Z @ G_T - c * (L1 @ Z) @ H_T).reshape(R, -1)
        return out

    return f


def _err(p, t, Y, F=None):
    """Formation error e (R, N n) at t, and its rate from F = f(t, Y) when given."""
    d, dd = p.formation(t)
    n, N = p.n, p.N
    e = Y[:, n : n + N * n] - d.ravel() - np.tile(Y[:, :n], N)
    if F is None:
        return e
    return e, F[:, n : n + N * n] - dd.ravel() - np.tile(F[:, :n], N)


def fixed_step_bounds(p, y0s, h, step, f, t_start=0.0, shift=None):
    """Drive a one-step method ``step(t, Y, h, fY) -> (Y_new, f(Y_new))`` and observe.

    Steps of size h from 0 to the horizon (h a divisor or a multiple of obs_dt). When
    h > obs_dt, the grid points inside a step are filled by cubic Hermite interpolation
    of the formation error e = x - d - x0 itself (from e and e' at both ends; d and d' are
    exact), 4th-order accurate like the integrators and much more accurate than
    interpolating x, whose size is that of the formation rather than of e.
    ``y0s`` are the states at ``t_start`` (default 0). ``shift(t, Y, F) -> (y, f)`` maps
    the integrated variables to the closed loop's state (for a change of variables such as
    subtracting a particular solution). Returns the ultimate bound of each run.
    """
    T, dt_obs = p.horizon, p.obs_dt
    n_steps = round((T - t_start) / h)
    if abs(n_steps * h - (T - t_start)) > 1e-9:
        raise ValueError(f"step {h} does not divide the horizon {T}")
    ratio = h / dt_obs
    q = round(ratio) if ratio >= 1 else round(1 / ratio)
    if abs(q * (dt_obs if ratio >= 1 else h) - (h if ratio >= 1 else dt_obs)) > 1e-9:
        raise ValueError(f"step {h} must be a multiple or a divisor of obs_dt = {dt_obs}")
    t_obs0 = T - p.tail
    Y = np.array(y0s, dtype=np.float64)
    fY = f(t_start, Y)
    best = np.full(len(Y), -np.inf)

    def err(t, Y, F=None):
        if shift is not None:
            want_rate = F is not None
            Y, F = shift(t, Y, np.zeros_like(Y) if F is None else F)
            if not want_rate:
                F = None
        return _err(p, t, Y, F)

    def upd(e):
        np.maximum(best, np.sqrt(np.einsum("ri,ri->r", e, e)), out=best)

    if t_obs0 <= t_start + 1e-9:
        upd(err(t_start, Y))
    for k in range(n_steps):
        t = t_start + k * h
        Yn, fn = step(t, Y, h, fY)
        tn = t_start + (k + 1) * h
        if tn >= t_obs0 - 1e-9:
            if ratio > 1 + 1e-9:
                e0, de0 = err(t, Y, fY)
                e1, de1 = err(tn, Yn, fn)
                for j in range(1, q):
                    if t + j * dt_obs < t_obs0 - 1e-9:
                        continue
                    th = j / q
                    h00 = 2 * th**3 - 3 * th**2 + 1
                    h10 = th**3 - 2 * th**2 + th
                    h01 = -2 * th**3 + 3 * th**2
                    h11 = th**3 - th**2
                    upd(h00 * e0 + h10 * h * de0 + h01 * e1 + h11 * h * de1)
                upd(e1)
            elif round((tn - t_obs0) / h) % q == 0:
                upd(err(tn, Yn))
        Y, fY = Yn, fn
    return best


def rk4_bounds(p, y0s, h):
    """Ultimate bounds of ``y0s (R, dim)`` with classical RK4 at step h."""
    f = batch_rhs(p)

    def step(t, Y, h, k1):
        k2 = f(t + h / 2, Y + (h / 2) * k1)
        k3 = f(t + h / 2, Y + (h / 2) * k2)
        k4 = f(t + h, Y + h * k3)
        Yn = Y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return Yn, f(t + h, Yn)

    return fixed_step_bounds(p, y0s, h, step, f)
