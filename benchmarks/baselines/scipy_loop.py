"""scipy ``solve_ivp`` in a Python loop over runs, as a typical engineer would write it.

The right-hand side is :meth:`Problem.rhs` (NumPy on small matrices, one run at a
time); the metric is taken on the observation grid through ``t_eval``.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["scipy_bounds"]


def scipy_bounds(p, y0s, method="RK45", rtol=1e-6, atol=1e-9):
    """Ultimate bounds of ``y0s (R, dim)``; returns ``(bounds, nfev_per_run, seconds_per_run)``."""
    grid = p.obs_grid()
    out, nfev = np.empty(len(y0s)), np.empty(len(y0s))
    t0 = time.perf_counter()
    for r, y0 in enumerate(y0s):
        sol = solve_ivp(
            p.rhs, (0.0, p.horizon), y0, method=method, rtol=rtol, atol=atol, t_eval=grid
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp ({method}) failed on run {r}: {sol.message}")
        out[r] = np.max(p.error_norm(grid, sol.y.T))
        nfev[r] = sol.nfev
    return out, nfev, (time.perf_counter() - t0) / len(y0s)
