"""An exponential integrator exploiting the semilinear structure: ETDRK4 (Cox-Matthews).

The closed loop is ``y' = M y + N(t, y)`` with a constant linear part M (every linear
term of (1), (2), (5), (6); its stiff modes reach -58.5 in the example), and
``N(t, y) = gamma sin(x) + g(t)``: a small Lipschitz term plus known forcing from the
formation. ETDRK4 integrates the linear part exactly with the matrix functions
``exp(M h)``, ``phi_k(M h)`` (computed once, by ``scipy.linalg.expm`` of an augmented
block matrix), so the step is limited by the accuracy on N only, not by the stiff modes
that bound every explicit Runge-Kutta step (RK4 needs h <= 0.0476 s to be stable).

Batched in NumPy: every stage is a ``(R, D) @ (D, D)`` product (BLAS GEMM). Output on the
observation grid by cubic Hermite interpolation between steps (4th order, like the
integrator), see :func:`benchmarks.baselines.numpy_rk4.fixed_step_bounds`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .numpy_rk4 import fixed_step_bounds
from .reference import linear_form

__all__ = ["ExpIntegrator", "phi_functions"]


def phi_functions(Mh: np.ndarray, k: int = 3) -> list[np.ndarray]:
    """``[exp(Mh), phi_1(Mh), ..., phi_k(Mh)]`` via the exponential of an augmented matrix."""
    D = Mh.shape[0]
    big = np.zeros(((k + 1) * D, (k + 1) * D))
    big[:D, :D] = Mh
    for j in range(k):
        big[j * D : (j + 1) * D, (j + 1) * D : (j + 2) * D] = np.eye(D)
    E = scipy.linalg.expm(big)
    return [E[:D, j * D : (j + 1) * D] for j in range(k + 1)]


class _Stepper:
    """ETDRK4 matrices for one step size."""

    def __init__(self, M, h):
        E, p1, p2, p3 = phi_functions(M * h)
        E2, q1, _, _ = phi_functions(M * (h / 2))
        f1 = p1 - 3 * p2 + 4 * p3
        f2 = p2 - 2 * p3
        f3 = -p2 + 4 * p3
        # transposed for row-major batches Y (R, D): Y @ X.T
        self.E_T, self.E2_T = E.T.copy(), E2.T.copy()
        self.Q_T = ((h / 2) * q1).T.copy()
        self.F1_T, self.F2_T, self.F3_T = (h * f1).T.copy(), (h * f2).T.copy(), (h * f3).T.copy()


class ExpIntegrator:
    """ETDRK4 for the problem ``p``: step ``h`` (a multiple or divisor of obs_dt), after a
    start-up phase ``[0, warmup[0]]`` with the smaller step ``warmup[1]``.

    The start-up phase resolves the initial transient, where sin(x) changes at the rate of
    the fast modes (x(0) in [-20, 20]) and N is far from polynomial over a long step; its
    error would otherwise persist through the slow observer modes (time constant 11.5 s).
    """

    def __init__(self, p, h, warmup=None, exact_forcing=True):
        self.p, self.h, self.warmup = p, h, warmup
        M, Dz, Dv, sin_idx = linear_form(p)
        self.M, self.Dz, self.Dv, self.sin_idx = M, Dz, Dv, sin_idx
        self.M_T = M.T.copy()
        self.exact_forcing = exact_forcing
        if exact_forcing:
            self._particular()
        self.main = _Stepper(M, h)
        self.start = _Stepper(M, warmup[1]) if warmup and warmup[0] > 0 else None

    def forcing(self, t):
        p = self.p
        d, dd = p.formation(t)
        v = (dd - d @ p.A.T) @ p.Bbar.T
        return self.Dz @ d.ravel() + self.Dv @ v.ravel()

    def _particular(self):
        """Exact periodic response to the forcing: the ring formation makes
        ``f(t) = fs sin(w t) + fc cos(w t)``, so ``y_p = ps sin(w t) + pc cos(w t)`` with
        ``-w pc = M ps + fs`` and ``w ps = M pc + fc`` (iw is not an eigenvalue of M)."""
        w = self.p.omega
        fc = self.forcing(0.0)
        fs = self.forcing(np.pi / (2 * w))
        t3 = 0.37
        if not np.allclose(
            self.forcing(t3), fs * np.sin(w * t3) + fc * np.cos(w * t3), rtol=1e-12, atol=1e-12
        ):
            raise ValueError("the forcing is not a single harmonic; use exact_forcing=False")
        D = self.M.shape[0]
        big = np.block([[self.M, w * np.eye(D)], [-w * np.eye(D), self.M]])
        sol = np.linalg.solve(big, -np.concatenate([fs, fc]))
        self.ps, self.pc = sol[:D], sol[D:]

    def particular(self, t):
        w = self.p.omega
        return self.ps * np.sin(w * t) + self.pc * np.cos(w * t)

    def N(self, t, Y):
        idx = self.sin_idx
        if self.exact_forcing:
            out = np.zeros_like(Y)
            out[:, idx] = self.p.gamma * np.sin(Y[:, idx] + self.particular(t)[idx])
            return out
        out = np.broadcast_to(self.forcing(t), Y.shape).copy()
        out[:, idx] += self.p.gamma * np.sin(Y[:, idx])
        return out

    def steps_per_run(self):
        if self.start is None:
            return round(self.p.horizon / self.h)
        t1, h1 = self.warmup
        return round(t1 / h1) + round((self.p.horizon - t1) / self.h)

    def rhs_evals_per_run(self):
        """Evaluations of N per run (4 per step, plus one at t = 0)."""
        return 4 * self.steps_per_run() + 1

    def bounds(self, y0s):
        """Ultimate bounds of ``y0s (R, dim)``."""
        cache = {}
        U = np.array(y0s, dtype=np.float64)
        if self.exact_forcing:
            U = U - self.particular(0.0)
        t0 = 0.0
        if self.start is not None:
            t1, h1 = self.warmup
            if t1 >= self.p.horizon - self.p.tail:
                raise ValueError("the start-up phase must end before the tail window")
            cache["N"] = self.N(0.0, U)
            for k in range(round(t1 / h1)):
                U = self._step(self.start, k * h1, U, h1, cache)
                cache["N"] = self.N((k + 1) * h1, U)
            t0 = t1

        def f(t, Y):
            Nv = self.N(t, Y)
            cache["N"] = Nv
            return Y @ self.M_T + Nv

        def step(t, U, h, fU):
            Un = self._step(self.main, t, U, h, cache)
            return Un, f(t + h, Un)

        shift = None
        if self.exact_forcing:
            w = self.p.omega

            def shift(t, Y, F):  # back to the full state y = y_tilde + y_p
                yp = self.particular(t)
                dyp = w * (self.ps * np.cos(w * t) - self.pc * np.sin(w * t))
                return Y + yp, F + dyp

        return fixed_step_bounds(self.p, U, self.h, step, f, t_start=t0, shift=shift)

    def _step(self, s, t, U, h, cache):
        Nu = cache["N"]
        EU = U @ s.E2_T
        a = EU + Nu @ s.Q_T
        Na = self.N(t + h / 2, a)
        b = EU + Na @ s.Q_T
        Nb = self.N(t + h / 2, b)
        c = a @ s.E2_T + (2 * Nb - Nu) @ s.Q_T
        Nc = self.N(t + h, c)
        return U @ s.E_T + Nu @ s.F1_T + (Na + Nb) @ (2 * s.F2_T) + Nc @ s.F3_T


def set_blas_threads(n: int) -> int | None:
    """Best effort: set NumPy's OpenBLAS thread count (returns the previous count, or None).

    Tiny GEMMs ((R, 26) @ (26, 26)) gain little from a second BLAS thread and suffer badly
    from its spin-waiting when the machine is loaded, so the entry can run single-threaded.
    """
    import ctypes
    import glob
    import os

    libs = glob.glob(
        os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so")
    )
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
            prev = lib.scipy_openblas_get_num_threads64_()
            lib.scipy_openblas_set_num_threads64_(int(n))
            return prev
        except (OSError, AttributeError):
            continue
    return None
