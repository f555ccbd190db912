/*
 * Near-the-limit reference for the benchmark: classical RK4 with a fixed step for the
 * closed loop (1), (2), (5), (6) of the formation problem, in C.
 *
 * Layout: structure of arrays. Runs are processed in blocks of BL runs; inside a block
 * every state component is a contiguous vector of BL doubles, so the innermost loops
 * run across runs and vectorise (AVX-512: 8 doubles per instruction). A block keeps its
 * whole time loop in cache (no trajectory is stored); OpenMP spreads the blocks over
 * the cores. Dimensions are compile-time constants (-DNF=N -DNX=n -DNM=m -DNS=s), as a
 * kernel built at benchmark time for one scenario would have them.
 *
 * Forcing terms that depend on time only (the formation d(t) and the command input
 * v(t) of Remark 3) are tabulated by the caller on the half-step grid, once for all runs.
 * sin is a branch-free Cody-Waite reduction + Taylor polynomials (a few ulp), which
 * gcc inlines and vectorises.
 *
 * Build: gcc -O3 -march=native -fopenmp -fPIC -shared -DNF=4 -DNX=2 -DNM=1 -DNS=2 -DBL=16
 */
#include <math.h>
#include <omp.h>
#include <stddef.h>

#ifndef NF
#define NF 4
#endif
#ifndef NX
#define NX 2
#endif
#ifndef NM
#define NM 1
#endif
#ifndef NS
#define NS 2
#endif
#ifndef BL
#define BL 16
#endif

#define OX NX
#define OW (NX + NF * NX)
#define OE (NX + NF * NX + NF * NS)
#define DIM (NX + NF * NX + 2 * NF * NS)

typedef struct {
    double A[NX][NX], B[NX][NM], BF[NX][NS], St[NS][NS], S[NS][NS];
    double Lo[NS][NX], K[NM][NX], F[NM][NS], G[NS][NX], H[NS][NX];
    double L1[NF][NF], L2[NF];
    double c, gamma;
} fj_params;

static inline double fj_sin(double x) {
    const double two_over_pi = 0.6366197723675814;
    const double p1 = 1.5707963267341256, p2 = 6.077100628276286e-11,
                 p3 = 2.0222662487959506e-21;
    double q = nearbyint(x * two_over_pi);
    double r = ((x - q * p1) - q * p2) - q * p3;
    double r2 = r * r;
    double s = r + r * r2 * (-1.0 / 6 + r2 * (1.0 / 120 + r2 * (-1.0 / 5040 + r2 * (1.0 / 362880
               + r2 * (-1.0 / 39916800 + r2 * (1.0 / 6227020800.0 + r2 * (-1.0 / 1307674368000.0)))))));
    double co = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24 + r2 * (-1.0 / 720 + r2 * (1.0 / 40320
                + r2 * (-1.0 / 3628800 + r2 * (1.0 / 479001600.0 + r2 * (-1.0 / 87178291200.0
                + r2 * (1.0 / 20922789888000.0))))))));
    long long n = (long long)q & 3;
    double v = (n & 1) ? co : s;
    return (n & 2) ? -v : v;
}

/* f = rhs(y) for one block; dt (NF*NX) and vt (NF*NM) are d(t) and v(t). */
static inline void rhs(const fj_params *P, const double *restrict dt, const double *restrict vt,
                       double y[DIM][BL], double f[DIM][BL]) {
    double z[NF][NX][BL], lz[NF][NX][BL], wh[NF][NS][BL], u[NF][NM][BL];
    for (int i = 0; i < NF; i++)
        for (int a = 0; a < NX; a++) {
#pragma omp simd
            for (int r = 0; r < BL; r++) z[i][a][r] = P->L2[i] * y[a][r];
            for (int j = 0; j < NF; j++) {
                double l = P->L1[i][j];
                if (l == 0.0) continue;
                double dj = dt[j * NX + a];
#pragma omp simd
                for (int r = 0; r < BL; r++) z[i][a][r] += l * (y[OX + j * NX + a][r] - dj);
            }
        }
    for (int i = 0; i < NF; i++)
        for (int a = 0; a < NX; a++) {
#pragma omp simd
            for (int r = 0; r < BL; r++) lz[i][a][r] = 0.0;
            for (int j = 0; j < NF; j++) {
                double l = P->L1[i][j];
                if (l == 0.0) continue;
#pragma omp simd
                for (int r = 0; r < BL; r++) lz[i][a][r] += l * z[j][a][r];
            }
        }
    for (int i = 0; i < NF; i++) {
        for (int k = 0; k < NS; k++) {
#pragma omp simd
            for (int r = 0; r < BL; r++) {
                double acc = y[OE + i * NS + k][r];
                for (int a = 0; a < NX; a++) acc += P->Lo[k][a] * z[i][a][r];
                wh[i][k][r] = acc;
            }
        }
        for (int q = 0; q < NM; q++) {
            double vq = vt[i * NM + q];
#pragma omp simd
            for (int r = 0; r < BL; r++) {
                double acc = vq;
                for (int a = 0; a < NX; a++) acc += P->c * P->K[q][a] * z[i][a][r];
                for (int k = 0; k < NS; k++) acc -= P->F[q][k] * wh[i][k][r];
                u[i][q][r] = acc;
            }
        }
        for (int a = 0; a < NX; a++) {
#pragma omp simd
            for (int r = 0; r < BL; r++) {
                double acc = P->gamma * fj_sin(y[OX + i * NX + a][r]);
                for (int b = 0; b < NX; b++) acc += P->A[a][b] * y[OX + i * NX + b][r];
                for (int q = 0; q < NM; q++) acc += P->B[a][q] * u[i][q][r];
                for (int k = 0; k < NS; k++) acc += P->BF[a][k] * y[OW + i * NS + k][r];
                f[OX + i * NX + a][r] = acc;
            }
        }
        for (int k = 0; k < NS; k++) {
#pragma omp simd
            for (int r = 0; r < BL; r++) {
                double aw = 0.0, ae = 0.0;
                for (int l = 0; l < NS; l++) {
                    aw += P->St[k][l] * y[OW + i * NS + l][r];
                    ae += P->S[k][l] * y[OE + i * NS + l][r];
                }
                for (int a = 0; a < NX; a++)
                    ae += P->G[k][a] * z[i][a][r] - P->c * P->H[k][a] * lz[i][a][r];
                f[OW + i * NS + k][r] = aw;
                f[OE + i * NS + k][r] = ae;
            }
        }
    }
    for (int a = 0; a < NX; a++) {
#pragma omp simd
        for (int r = 0; r < BL; r++) {
            double acc = P->gamma * fj_sin(y[a][r]);
            for (int b = 0; b < NX; b++) acc += P->A[a][b] * y[b][r];
            f[a][r] = acc;
        }
    }
}

static inline void observe(const double *restrict dt, double y[DIM][BL], double best[BL]) {
#pragma omp simd
    for (int r = 0; r < BL; r++) {
        double ss = 0.0;
        for (int i = 0; i < NF; i++)
            for (int a = 0; a < NX; a++) {
                double e = y[OX + i * NX + a][r] - dt[i * NX + a] - y[a][r];
                ss += e * e;
            }
        double nrm = sqrt(ss);
        best[r] = nrm > best[r] ? nrm : best[r];
    }
}

int fj_dim(void) { return DIM; }
void fj_set_threads(int n) { omp_set_num_threads(n); }
int fj_block(void) { return BL; }
size_t fj_params_size(void) { return sizeof(fj_params); }

/*
 * Integrate R runs (y0: R x DIM, row-major) with n_steps RK4 steps of size h and write
 * max ||e|| over the steps k >= obs_start with (k - obs_start) % obs_every == 0 to out[R].
 * dtab, vtab: d and v at t = j h / 2, j = 0 .. 2 n_steps (rows of NF*NX and NF*NM).
 * R need not be a multiple of BL (the last block is padded with copies of its first run).
 */
void fj_rk4(const fj_params *P, long R, const double *y0, double h, long n_steps,
            long obs_start, long obs_every, const double *dtab, const double *vtab,
            double *out) {
    long nblocks = (R + BL - 1) / BL;
#pragma omp parallel for schedule(dynamic, 1)
    for (long b = 0; b < nblocks; b++) {
        double y[DIM][BL], k1[DIM][BL], yt[DIM][BL], acc[DIM][BL];
        double best[BL];
        long r0 = b * BL;
        for (int r = 0; r < BL; r++) {
            long rr = r0 + r < R ? r0 + r : r0;
            for (int i = 0; i < DIM; i++) y[i][r] = y0[rr * DIM + i];
            best[r] = -INFINITY;
        }
        if (obs_start == 0) observe(dtab, y, best);
        for (long k = 0; k < n_steps; k++) {
            const double *d0 = dtab + (2 * k) * NF * NX, *d1 = d0 + NF * NX, *d2 = d1 + NF * NX;
            const double *v0 = vtab + (2 * k) * NF * NM, *v1 = v0 + NF * NM, *v2 = v1 + NF * NM;
            rhs(P, d0, v0, y, k1);
            for (int i = 0; i < DIM; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) {
                    acc[i][r] = y[i][r] + (h / 6) * k1[i][r];
                    yt[i][r] = y[i][r] + (h / 2) * k1[i][r];
                }
            rhs(P, d1, v1, yt, k1);
            for (int i = 0; i < DIM; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) {
                    acc[i][r] += (h / 3) * k1[i][r];
                    yt[i][r] = y[i][r] + (h / 2) * k1[i][r];
                }
            rhs(P, d1, v1, yt, k1);
            for (int i = 0; i < DIM; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) {
                    acc[i][r] += (h / 3) * k1[i][r];
                    yt[i][r] = y[i][r] + h * k1[i][r];
                }
            rhs(P, d2, v2, yt, k1);
            for (int i = 0; i < DIM; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) y[i][r] = acc[i][r] + (h / 6) * k1[i][r];
            long kk = k + 1;
            if (kk >= obs_start && (kk - obs_start) % obs_every == 0) observe(d2, y, best);
        }
        for (int r = 0; r < BL; r++)
            if (r0 + r < R) out[r0 + r] = best[r];
    }
}

/* Peak measurement: independent FMA chains on 8-wide vectors, per thread; returns flops. */
double fj_fma_peak(long iters) {
    double total = 0.0;
#pragma omp parallel reduction(+ : total)
    {
        enum { W = 8, C = 12 };
        double a[C][W], x = 1.0 + 1e-9, yv = 1e-9;
        for (int c = 0; c < C; c++)
            for (int w = 0; w < W; w++) a[c][w] = c + w * 1e-3;
        for (long it = 0; it < iters; it++)
            for (int c = 0; c < C; c++)
#pragma omp simd
                for (int w = 0; w < W; w++) a[c][w] = a[c][w] * x + yv;
        double s = 0.0;
        for (int c = 0; c < C; c++)
            for (int w = 0; w < W; w++) s += a[c][w];
        total += (s != 12345.678) ? 2.0 * W * C * (double)iters : 0.0;
    }
    return total;
}
