"""numba: RK4 with a fixed step, ``prange`` over runs, one run's whole time loop per task.

Written as a careful engineer would: the right-hand side is an inlined loop nest over
agents with the small matrices precombined (B F, S Lo - Lo A, Lo B K), zero entries of
the Laplacian skipped, the time-only forcing d(t), v(t) tabulated once for all runs on the
half-step grid, per-thread scratch arrays allocated once per run, and the metric kept as a
running maximum (nothing stored). ``fastmath=True`` lets LLVM contract to FMAs and
vectorise within a run; sin is libm's.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["NumbaBlocksRK4", "NumbaRK4"]


@numba.njit(fastmath=True)
def _rhs(y, f, z, lz, wh, u, dt, vt, A, B, BF, St, S, Lo, K, F, G, H, L1, L2, c, gamma, N, n, m, s):
    ox = n
    ow = n + N * n
    oe = ow + N * s
    for i in range(N):
        for a in range(n):
            acc = L2[i] * y[a]
            for j in range(N):
                lij = L1[i, j]
                if lij != 0.0:
                    acc += lij * (y[ox + j * n + a] - dt[j * n + a])
            z[i, a] = acc
    for i in range(N):
        for a in range(n):
            acc = 0.0
            for j in range(N):
                lij = L1[i, j]
                if lij != 0.0:
                    acc += lij * z[j, a]
            lz[i, a] = acc
    for i in range(N):
        for k in range(s):
            acc = y[oe + i * s + k]
            for a in range(n):
                acc += Lo[k, a] * z[i, a]
            wh[k] = acc
        for q in range(m):
            acc = vt[i * m + q]
            for a in range(n):
                acc += c * K[q, a] * z[i, a]
            for k in range(s):
                acc -= F[q, k] * wh[k]
            u[q] = acc
        for a in range(n):
            acc = gamma * np.sin(y[ox + i * n + a])
            for b in range(n):
                acc += A[a, b] * y[ox + i * n + b]
            for q in range(m):
                acc += B[a, q] * u[q]
            for k in range(s):
                acc += BF[a, k] * y[ow + i * s + k]
            f[ox + i * n + a] = acc
        for k in range(s):
            aw = 0.0
            ae = 0.0
            for l in range(s):
                aw += St[k, l] * y[ow + i * s + l]
                ae += S[k, l] * y[oe + i * s + l]
            for a in range(n):
                ae += G[k, a] * z[i, a] - c * H[k, a] * lz[i, a]
            f[ow + i * s + k] = aw
            f[oe + i * s + k] = ae
    for a in range(n):
        acc = gamma * np.sin(y[a])
        for b in range(n):
            acc += A[a, b] * y[b]
        f[a] = acc


@numba.njit(parallel=True, fastmath=True)
def _bounds(
    Y0,
    h,
    n_steps,
    obs_start,
    obs_every,
    dtab,
    vtab,
    A,
    B,
    BF,
    St,
    S,
    Lo,
    K,
    F,
    G,
    H,
    L1,
    L2,
    c,
    gamma,
    N,
    n,
    m,
    s,
):
    R, dim = Y0.shape
    out = np.empty(R)
    for r in numba.prange(R):
        y = Y0[r].copy()
        k = np.empty(dim)
        acc = np.empty(dim)
        yt = np.empty(dim)
        z = np.empty((N, n))
        lz = np.empty((N, n))
        wh = np.empty(s)
        u = np.empty(m)
        best = -np.inf
        if obs_start == 0:
            ss = 0.0
            for i in range(N):
                for a in range(n):
                    e = y[n + i * n + a] - dtab[0, i * n + a] - y[a]
                    ss += e * e
            best = max(best, np.sqrt(ss))
        for st in range(n_steps):
            j0 = 2 * st
            _rhs(
                y,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0],
                vtab[j0],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                acc[i] = y[i] + (h / 6) * k[i]
                yt[i] = y[i] + (h / 2) * k[i]
            _rhs(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 1],
                vtab[j0 + 1],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                acc[i] += (h / 3) * k[i]
                yt[i] = y[i] + (h / 2) * k[i]
            _rhs(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 1],
                vtab[j0 + 1],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                acc[i] += (h / 3) * k[i]
                yt[i] = y[i] + h * k[i]
            _rhs(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 2],
                vtab[j0 + 2],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                y[i] = acc[i] + (h / 6) * k[i]
            kk = st + 1
            if kk >= obs_start and (kk - obs_start) % obs_every == 0:
                ss = 0.0
                for i in range(N):
                    for a in range(n):
                        e = y[n + i * n + a] - dtab[j0 + 2, i * n + a] - y[a]
                        ss += e * e
                best = max(best, np.sqrt(ss))
        out[r] = best
    return out


class NumbaRK4:
    """numba RK4 for one problem; ``threads`` sets numba's thread count per call."""

    def __init__(self, p):
        self.p = p
        self.mats = (
            p.A,
            p.B,
            p.B @ p.F,
            p.S_true,
            p.S,
            p.Lo,
            p.K,
            p.F,
            p.S @ p.Lo - p.Lo @ p.A,
            p.Lo @ p.B @ p.K,
            p.L1,
            p.L2,
        )
        self.mats = tuple(np.ascontiguousarray(a, dtype=np.float64) for a in self.mats)

    def tables(self, h, n_steps):
        p = self.p
        ts = 0.5 * h * np.arange(2 * n_steps + 1)
        d, dd = p.formation(ts[:, None])
        v = (dd - d @ p.A.T) @ p.Bbar.T
        return d.reshape(len(ts), -1).copy(), v.reshape(len(ts), -1).copy()

    def bounds(self, y0s, h, threads=None):
        p = self.p
        if threads is not None:
            numba.set_num_threads(threads)
        n_steps = round(p.horizon / h)
        every = round(p.obs_dt / h)
        start = round((p.horizon - p.tail) / h)
        dtab, vtab = self.tables(h, n_steps)
        return _bounds(
            np.ascontiguousarray(y0s, dtype=np.float64),
            h,
            n_steps,
            start,
            every,
            dtab,
            vtab,
            *self.mats,
            p.c,
            p.gamma,
            p.N,
            p.n,
            p.m,
            p.s,
        )


# --- the same, laid out like the C kernel: blocks of runs, runs innermost -------------

_TWO_OVER_PI = 0.6366197723675814
_P1, _P2, _P3 = 1.5707963267341256, 6.077100628276286e-11, 2.0222662487959506e-21


@numba.njit(fastmath=True)
def _fast_sin(x):
    """Cody-Waite reduction by pi/2 and Taylor polynomials on [-pi/4, pi/4] (a few ulp)."""
    q = np.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - q * _P1) - q * _P2) - q * _P3
    r2 = r * r
    s = r + r * r2 * (
        -1.0 / 6
        + r2
        * (
            1.0 / 120
            + r2
            * (
                -1.0 / 5040
                + r2
                * (
                    1.0 / 362880
                    + r2
                    * (-1.0 / 39916800 + r2 * (1.0 / 6227020800.0 + r2 * (-1.0 / 1307674368000.0)))
                )
            )
        )
    )
    co = 1.0 + r2 * (
        -0.5
        + r2
        * (
            1.0 / 24
            + r2
            * (
                -1.0 / 720
                + r2
                * (
                    1.0 / 40320
                    + r2
                    * (
                        -1.0 / 3628800
                        + r2
                        * (
                            1.0 / 479001600.0
                            + r2 * (-1.0 / 87178291200.0 + r2 * (1.0 / 20922789888000.0))
                        )
                    )
                )
            )
        )
    )
    n = int(q) & 3
    v = co if (n & 1) else s
    return -v if (n & 2) else v


@numba.njit(fastmath=True)
def _rhs_block(
    y, f, z, lz, wh, u, dt, vt, A, B, BF, St, S, Lo, K, F, G, H, L1, L2, c, gamma, N, n, m, s
):
    BL = y.shape[1]
    ox = n
    ow = n + N * n
    oe = ow + N * s
    for i in range(N):
        for a in range(n):
            for r in range(BL):
                z[i, a, r] = L2[i] * y[a, r]
            for j in range(N):
                lij = L1[i, j]
                if lij != 0.0:
                    dj = dt[j * n + a]
                    for r in range(BL):
                        z[i, a, r] += lij * (y[ox + j * n + a, r] - dj)
    for i in range(N):
        for a in range(n):
            for r in range(BL):
                lz[i, a, r] = 0.0
            for j in range(N):
                lij = L1[i, j]
                if lij != 0.0:
                    for r in range(BL):
                        lz[i, a, r] += lij * z[j, a, r]
    for i in range(N):
        for k in range(s):
            for r in range(BL):
                wh[k, r] = y[oe + i * s + k, r]
            for a in range(n):
                lka = Lo[k, a]
                for r in range(BL):
                    wh[k, r] += lka * z[i, a, r]
        for q in range(m):
            vq = vt[i * m + q]
            for r in range(BL):
                u[q, r] = vq
            for a in range(n):
                cka = c * K[q, a]
                for r in range(BL):
                    u[q, r] += cka * z[i, a, r]
            for k in range(s):
                fqk = F[q, k]
                for r in range(BL):
                    u[q, r] -= fqk * wh[k, r]
        for a in range(n):
            row = ox + i * n + a
            for r in range(BL):
                f[row, r] = gamma * _fast_sin(y[row, r])
            for b in range(n):
                ab = A[a, b]
                for r in range(BL):
                    f[row, r] += ab * y[ox + i * n + b, r]
            for q in range(m):
                bq = B[a, q]
                for r in range(BL):
                    f[row, r] += bq * u[q, r]
            for k in range(s):
                bfk = BF[a, k]
                for r in range(BL):
                    f[row, r] += bfk * y[ow + i * s + k, r]
        for k in range(s):
            rw = ow + i * s + k
            re = oe + i * s + k
            for r in range(BL):
                f[rw, r] = 0.0
                f[re, r] = 0.0
            for l in range(s):
                skl = St[k, l]
                sk2 = S[k, l]
                for r in range(BL):
                    f[rw, r] += skl * y[ow + i * s + l, r]
                    f[re, r] += sk2 * y[oe + i * s + l, r]
            for a in range(n):
                gka = G[k, a]
                hka = c * H[k, a]
                for r in range(BL):
                    f[re, r] += gka * z[i, a, r] - hka * lz[i, a, r]
    for a in range(n):
        for r in range(BL):
            f[a, r] = gamma * _fast_sin(y[a, r])
        for b in range(n):
            ab = A[a, b]
            for r in range(BL):
                f[a, r] += ab * y[b, r]


@numba.njit(parallel=True, fastmath=True)
def _bounds_blocks(
    Y0,
    BL,
    h,
    n_steps,
    obs_start,
    obs_every,
    dtab,
    vtab,
    A,
    B,
    BF,
    St,
    S,
    Lo,
    K,
    F,
    G,
    H,
    L1,
    L2,
    c,
    gamma,
    N,
    n,
    m,
    s,
):
    R, dim = Y0.shape
    nb = (R + BL - 1) // BL
    out = np.empty(R)
    for b in numba.prange(nb):
        y = np.empty((dim, BL))
        for r in range(BL):
            rr = b * BL + r if b * BL + r < R else b * BL
            for i in range(dim):
                y[i, r] = Y0[rr, i]
        k = np.empty((dim, BL))
        acc = np.empty((dim, BL))
        yt = np.empty((dim, BL))
        z = np.empty((N, n, BL))
        lz = np.empty((N, n, BL))
        wh = np.empty((s, BL))
        u = np.empty((m, BL))
        best = np.full(BL, -np.inf)
        for st in range(n_steps + 1):
            if st >= obs_start and (st - obs_start) % obs_every == 0:
                for r in range(BL):
                    ss = 0.0
                    for i in range(N):
                        for a in range(n):
                            e = y[n + i * n + a, r] - dtab[2 * st, i * n + a] - y[a, r]
                            ss += e * e
                    best[r] = max(best[r], np.sqrt(ss))
            if st == n_steps:
                break
            j0 = 2 * st
            _rhs_block(
                y,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0],
                vtab[j0],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                for r in range(BL):
                    acc[i, r] = y[i, r] + (h / 6) * k[i, r]
                    yt[i, r] = y[i, r] + (h / 2) * k[i, r]
            _rhs_block(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 1],
                vtab[j0 + 1],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                for r in range(BL):
                    acc[i, r] += (h / 3) * k[i, r]
                    yt[i, r] = y[i, r] + (h / 2) * k[i, r]
            _rhs_block(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 1],
                vtab[j0 + 1],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                for r in range(BL):
                    acc[i, r] += (h / 3) * k[i, r]
                    yt[i, r] = y[i, r] + h * k[i, r]
            _rhs_block(
                yt,
                k,
                z,
                lz,
                wh,
                u,
                dtab[j0 + 2],
                vtab[j0 + 2],
                A,
                B,
                BF,
                St,
                S,
                Lo,
                K,
                F,
                G,
                H,
                L1,
                L2,
                c,
                gamma,
                N,
                n,
                m,
                s,
            )
            for i in range(dim):
                for r in range(BL):
                    y[i, r] = acc[i, r] + (h / 6) * k[i, r]
        for r in range(BL):
            if b * BL + r < R:
                out[b * BL + r] = best[r]
    return out


class NumbaBlocksRK4(NumbaRK4):
    """numba RK4 over blocks of runs (runs innermost, polynomial sin), like the C kernel."""

    block = 8

    def bounds(self, y0s, h, threads=None):
        p = self.p
        if threads is not None:
            numba.set_num_threads(threads)
        n_steps = round(p.horizon / h)
        every = round(p.obs_dt / h)
        start = round((p.horizon - p.tail) / h)
        dtab, vtab = self.tables(h, n_steps)
        return _bounds_blocks(
            np.ascontiguousarray(y0s, dtype=np.float64),
            self.block,
            h,
            n_steps,
            start,
            every,
            dtab,
            vtab,
            *self.mats,
            p.c,
            p.gamma,
            p.N,
            p.n,
            p.m,
            p.s,
        )
