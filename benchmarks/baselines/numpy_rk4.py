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


def _err_norm(p, t, Y):
    d, _ = p.formation(t)
    e = Y[:, p.n : p.n + p.N * p.n].reshape(len(Y), p.N, p.n) - d - Y[:, None, : p.n]
    return np.sqrt(np.einsum("rij,rij->r", e, e))


def fixed_step_bounds(p, y0s, h, step, f):
    """Drive a one-step method ``step(t, Y, h, fY) -> (Y_new, f(Y_new))`` and observe.

    Steps of size h from 0 to the horizon; the grid points of the tail that fall inside
    a step (when h > obs_dt) are filled by cubic Hermite interpolation of the states
    from (Y, f) at both ends, which is 4th-order accurate like the integrator.
    Returns the ultimate bound of each run.
    """
    T, dt_obs = p.horizon, p.obs_dt
    n_steps = round(T / h)
    if abs(n_steps * h - T) > 1e-9:
        raise ValueError(f"step {h} does not divide the horizon {T}")
    ratio = h / dt_obs
    q = round(ratio) if ratio >= 1 else round(1 / ratio)
    t_obs0 = T - p.tail
    Y = np.array(y0s, dtype=np.float64)
    fY = f(0.0, Y)
    best = np.full(len(Y), -np.inf)
    for k in range(n_steps):
        t = k * h
        Yn, fn = step(t, Y, h, fY)
        tn = (k + 1) * h
        if tn >= t_obs0 - 1e-9:
            if ratio >= 1:
                for j in range(1, q + 1) if t >= t_obs0 - 1e-9 else [q]:
                    th = j / q
                    if j == q:
                        Yi = Yn
                    else:
                        h00 = 2 * th**3 - 3 * th**2 + 1
                        h10 = th**3 - 2 * th**2 + th
                        h01 = -2 * th**3 + 3 * th**2
                        h11 = th**3 - th**2
                        Yi = h00 * Y + h10 * h * fY + h01 * Yn + h11 * h * fn
                    best = np.maximum(best, _err_norm(p, t + j * h / q, Yi))
            elif (k + 1) % q == 0:
                best = np.maximum(best, _err_norm(p, tn, Yn))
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
