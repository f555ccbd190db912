/*
 * Near-the-limit reference of formjax's exponential kernel: ETDRK4 (Cox-Matthews) on the
 * deviation U = y - y_p from a tabulated particular solution, in C.
 *
 * The scheme is formjax's (formjax/engine.py, "exp"): the same matrices, computed by
 * formjax once per study and passed in (so both integrate exactly the same discrete
 * system), the same nonlinear rows, the same exact dense output of e(t) at the grid points
 * inside a step. Only the ultimate bound is computed (the C RK4 kernel does the same).
 *
 * Layout: runs in blocks of BL, structure of arrays (every state component a vector of BL
 * doubles, the innermost loops across runs vectorise); the products Y @ W are loops over
 * W's entries with a BL-wide FMA each. OpenMP spreads blocks over the cores.
 *
 * Build: gcc -O3 -march=native -fopenmp -fPIC -shared -DDIM=26 -DNR=10 -DNE=8 -DKO=5 -DBL=8
 *   DIM = D, NR = rows of the nonlinearity (leader + followers' x), NE = N n (the
 *   formation error), KO = grid points per step.
 */
#include <math.h>
#include <omp.h>
#include <stddef.h>

#ifndef DIM
#define DIM 26
#endif
#ifndef NR
#define NR 10
#endif
#ifndef NE
#define NE 8
#endif
#ifndef NFOL
#define NFOL 4
#endif
#ifndef KO
#define KO 5
#endif
#ifndef BL
#define BL 8
#endif

#define KA (DIM + NR)
#define KN (DIM + 3 * NR)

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

/* out[j][:] = sum_i in[i][:] W[i][j] for i < K (W row-major, K x J) */
static inline void gemm(int K, int J, const double *restrict W, double in[][BL],
                        double out[][BL]) {
    for (int j = 0; j < J; j++) {
        double acc[BL];
#pragma omp simd
        for (int r = 0; r < BL; r++) acc[r] = 0.0;
        for (int i = 0; i < K; i++) {
            double w = W[i * J + j];
#pragma omp simd
            for (int r = 0; r < BL; r++) acc[r] += in[i][r] * w;
        }
#pragma omp simd
        for (int r = 0; r < BL; r++) out[j][r] = acc[r];
    }
}

static inline void nonlin(double gamma, const double *restrict yp, double z[][BL],
                          double out[][BL]) {
    for (int i = 0; i < NR; i++)
#pragma omp simd
        for (int r = 0; r < BL; r++) out[i][r] = gamma * fj_sin(z[i][r] + yp[i]);
}

int fj_dim(void) { return DIM; }

void fj_set_threads(int n) { omp_set_num_threads(n); }

/*
 * y0 (R, DIM) row-major; W_a (KA, DIM); W_new (KN, DIM); W_e (KN, KO*NE) (e part of the
 * dense output; KO == 1: W_e is C_e^T (DIM, NE)); yp (n_fine + 1, NR) with the half-step
 * of index k at k * m_half; off (n_obs + 1, NE) the e-offsets; out (R,).
 */
void fj_etdrk4(long R, const double *y0, const double *W_a, const double *W_new,
               const double *W_e, const double *yp, long m_half, const double *off,
               long n_steps, long j_tail, double gamma, double *out) {
    long n_blocks = (R + BL - 1) / BL;
#pragma omp parallel for schedule(dynamic, 4)
    for (long blk = 0; blk < n_blocks; blk++) {
        double S[KN][BL], A[KA][BL], T[DIM][BL], Nb[NR][BL], Nc[NR][BL], E[KO * NE][BL];
        double ub[BL];
        long base = blk * BL;
        for (int i = 0; i < DIM; i++)
            for (int r = 0; r < BL; r++) {
                long run = base + r < R ? base + r : R - 1;
                S[i][r] = y0[run * DIM + i];
            }
        for (int r = 0; r < BL; r++) ub[r] = -INFINITY;
        nonlin(gamma, yp, S, S + DIM); /* N(U0) */
        for (long k = 0; k < n_steps; k++) {
            const double *ym = yp + (2 * k + 1) * m_half * NR;
            const double *ye = yp + (2 * k + 2) * m_half * NR;
            /* a = [U, Nu] W_a */
            gemm(KA, DIM, W_a, S, A);
            nonlin(gamma, ym, A, A + DIM); /* Na, kept beside a */
            /* b = [U, Na] W_a */
            for (int i = 0; i < NR; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) {
                    double t = S[DIM + i][r];
                    S[DIM + i][r] = A[DIM + i][r];
                    A[DIM + i][r] = t; /* A holds [a, Nu] now, S holds [U, Na] */
                }
            gemm(KA, DIM, W_a, S, T);
            nonlin(gamma, ym, T, Nb);
            /* c = [a, 2 Nb - Nu] W_a; then S = [U, Nu, Na + Nb, Nc] */
            for (int i = 0; i < NR; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) {
                    double nu = A[DIM + i][r], na = S[DIM + i][r];
                    A[DIM + i][r] = 2.0 * Nb[i][r] - nu;
                    S[DIM + i][r] = nu;
                    S[DIM + NR + i][r] = na + Nb[i][r];
                }
            gemm(KA, DIM, W_a, A, T);
            nonlin(gamma, ye, T, Nc);
            for (int i = 0; i < NR; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) S[DIM + 2 * NR + i][r] = Nc[i][r];
            /* e at the grid points of this step, then the new state */
            if (KO > 1) gemm(KN, KO * NE, W_e, S, E);
            gemm(KN, DIM, W_new, S, T);
            if (KO == 1) gemm(DIM, NE, W_e, T, E);
            for (int q = 0; q < KO; q++) {
                long j = k * KO + q + 1;
                if (j < j_tail) continue;
                const double *o = off + j * NE;
                for (int r = 0; r < BL; r++) {
                    double ss = 0.0;
                    for (int i = 0; i < NE; i++) {
                        double e = E[q * NE + i][r] + o[i];
                        ss += e * e;
                    }
                    double n = sqrt(ss);
                    ub[r] = n > ub[r] ? n : ub[r];
                }
            }
            for (int i = 0; i < DIM; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) S[i][r] = T[i][r];
            nonlin(gamma, ye, S, S + DIM);
        }
        for (int r = 0; r < BL; r++)
            if (base + r < R) out[base + r] = ub[r];
    }
}
