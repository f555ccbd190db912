"""The accuracy reference: scipy DOP853 at rtol = atol = 1e-11.

The closed loop is rewritten here a second time, in matrix form, from the paper's
equations (independently of formjax and of :meth:`Problem.rhs`)::

    y' = M y + G gamma sin(P y) + f(t)

where M collects every linear term of (1), (2), (5), (6) (Kronecker products of the
Laplacian and the agent matrices), P picks the agent states x_i and x_0 whose sine is
taken, and f(t) is the formation forcing (d(t) enters z linearly, v_i(t) enters u_i).
All runs are stacked into one system and integrated together; at rtol = 1e-11 the
shared step size is set by the hardest run and every run is resolved to ~1e-11.
DOP853's 7th-order dense output gives ||e|| on the observation grid.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["linear_form", "reference_bounds"]


def linear_form(p):
    """(M, Dz, Dv, sin_idx) with y' = M y + gamma sin(y[sin_idx]) (added to those rows)
    + Dz @ vec(d(t)) + Dv @ vec(v(t)); Dz: the coefficient of d in z enters with -1."""
    N, n, m, s = p.N, p.n, p.m, p.s
    I = np.eye(N)
    dim = p.dim
    ol, ox, ow, oe = 0, n, n + N * n, n + N * n + N * s
    M = np.zeros((dim, dim))
    # z = (L1 (x) I_n) x - (L1 (x) I_n) d + (L2 (x) I_n) x0
    Zx = np.kron(p.L1, np.eye(n))
    Zl = np.kron(p.L2[:, None], np.eye(n))
    # w_hat = eta + (I (x) Lo) z;  u = c (I (x) K) z + v - (I (x) F) w_hat
    IK, ILo, IF, IB = (np.kron(I, a) for a in (p.K, p.Lo, p.F, p.B))
    Uz = p.c * IK - IF @ ILo  # coefficient of z in u
    Ue = -IF  # coefficient of eta in u
    # x' = (I (x) A) x + (I (x) B) u + (I (x) B F) w + phi
    M[ox:ow, ox:ow] = np.kron(I, p.A) + IB @ Uz @ Zx
    M[ox:ow, ol:ox] = IB @ Uz @ Zl
    M[ox:ow, ow:oe] = np.kron(I, p.B @ p.F)
    M[ox:ow, oe:] = IB @ Ue
    # w' = (I (x) S_true) w
    M[ow:oe, ow:oe] = np.kron(I, p.S_true)
    # eta' = (I (x) S) eta + (I (x) (S Lo - Lo A)) z - c (L1 (x) Lo B K) z
    Ez = np.kron(I, p.S @ p.Lo - p.Lo @ p.A) - p.c * np.kron(p.L1, p.Lo @ p.B @ p.K)
    M[oe:, oe:] = np.kron(I, p.S)
    M[oe:, ox:ow] = Ez @ Zx
    M[oe:, ol:ox] = Ez @ Zl
    M[ol:ox, ol:ox] = p.A
    Dz = np.zeros((dim, N * n))
    Dz[ox:ow] = -(IB @ Uz @ Zx)
    Dz[oe:] = -(Ez @ Zx)
    Dv = np.zeros((dim, N * m))
    Dv[ox:ow] = IB
    sin_idx = np.arange(0, ow)  # leader and followers' x
    return M, Dz, Dv, sin_idx


def reference_bounds(problem, y0s, rtol: float = 1e-11, atol: float = 1e-11) -> np.ndarray:
    """Ultimate bound (max ||e|| on the grid) of every run in ``y0s (R, dim)``."""
    p = problem
    M, Dz, Dv, sin_idx = linear_form(p)
    R, dim = y0s.shape
    sin_rows = np.zeros(dim, bool)
    sin_rows[sin_idx] = True

    def rhs(t, yflat):
        Y = yflat.reshape(R, dim)
        d, dd = p.formation(t)  # (N, n) each
        v = (dd - d @ p.A.T) @ p.Bbar.T
        out = Y @ M.T + (Dz @ d.ravel() + Dv @ v.ravel())[None, :]
        out[:, sin_rows] += p.gamma * np.sin(Y[:, sin_rows])
        return out.ravel()

    grid = p.obs_grid()
    sol = solve_ivp(
        rhs, (0.0, p.horizon), y0s.ravel(), method="DOP853", rtol=rtol, atol=atol, t_eval=grid
    )
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    Y = sol.y.T.reshape(len(grid), R, dim)
    return np.max(p.error_norm(grid[:, None], Y), axis=0)
