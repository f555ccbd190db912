/*
 * Near-the-limit reference of formjax's exponential kernel: ETDRK4 (Cox-Matthews) on the
 * deviation U = y - y_p from a tabulated particular solution, in C.
 *
 * The scheme is formjax's (formjax/engine.py, "exp"): the same matrices, computed by
 * formjax once per study and passed in (so both integrate exactly the same discrete
 * system), the same nonlinear rows, the same stages formed on the nonlinear rows only, the
 * same output of e(t) at the grid points inside a step (exact dense output, or with HERM=1
 * Hermite interpolation of e and h e' at the step ends: the quintic through t - h, t,
 * t + h, the cubic through t, t + h on the first step). Only the ultimate bound is
 * computed (the C RK4 kernel does the same).
 *
 * Layout: runs in blocks of BL, structure of arrays (every state component a vector of BL
 * doubles, the innermost loops across runs vectorise); the products Y @ W are loops over
 * W's entries with a BL-wide FMA each. OpenMP spreads blocks over the cores.
 *
 * Build: gcc -O3 -march=native -fopenmp -fPIC -shared -DDIM=26 -DNR=10 -DNE=8 -DKO=5 -DBL=8
 *   DIM = D, NR = rows of the nonlinearity (leader + followers' x), NE = N n (the
 *   formation error), KO = grid points per step, HERM = 1 for Hermite output.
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

#ifndef HERM
#define HERM 0
#endif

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

/* out[j][:] = (base ? base[j][:] : 0) + sum_i in[i][:] W[i][j] for i < K (W: K x J) */
static inline void gemm(int K, int J, const double *restrict W, double in[][BL],
                        double base[][BL], double out[][BL]) {
    for (int j = 0; j < J; j++) {
        double acc[BL];
#pragma omp simd
        for (int r = 0; r < BL; r++) acc[r] = base ? base[j][r] : 0.0;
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

static inline void bound(const double *restrict o, double e[][BL], double *ub) {
    for (int r = 0; r < BL; r++) {
        double ss = 0.0;
        for (int i = 0; i < NE; i++) {
            double v = e[i][r] + o[i];
            ss += v * v;
        }
        double n = sqrt(ss);
        ub[r] = n > ub[r] ? n : ub[r];
    }
}

int fj_dim(void) { return DIM; }

void fj_set_threads(int n) { omp_set_num_threads(n); }

/*
 * y0 (R, DIM) row-major; W_lin (DIM, DIM + NR); Q_T (NR, NR); W_c (2 NR, NR);
 * W_new (3 NR, DIM); W_e: exact output (KN, KO*NE), Hermite (DIM + NR, 2 NE) = [e, h e'],
 * KO == 1: C_e^T (DIM, NE); H: Hermite only, the weights (2, 6, KO - 1) of [e, h e'] at
 * t - h, t, t + h for the first step (cubic) and the others (quintic); yp (n_fine + 1, NR)
 * with the half-step of index k at k * m_half; off (n_obs + 1, NE) the e-offsets; out (R,).
 */
void fj_etdrk4(long R, const double *y0, const double *W_lin, const double *Q_T,
               const double *W_c, const double *W_new, const double *W_e, const double *H,
               const double *yp, long m_half, const double *off, long n_steps, long j_tail,
               double gamma, double *out) {
    long n_blocks = (R + BL - 1) / BL;
#pragma omp parallel for schedule(dynamic, 4)
    for (long blk = 0; blk < n_blocks; blk++) {
        /* S = [U, N(U), N(a) + N(b), N(c)]; P = [E U, (E2 U)_r] */
        double S[KN][BL], P[DIM + NR][BL], X[NR][BL], Na[NR][BL], NB[2 * NR][BL];
        double E[KO * NE][BL], V[3][2 * NE][BL];
        double ub[BL];
        long base = blk * BL;
        for (int i = 0; i < DIM; i++)
            for (int r = 0; r < BL; r++) {
                long run = base + r < R ? base + r : R - 1;
                S[i][r] = y0[run * DIM + i];
            }
        for (int r = 0; r < BL; r++) ub[r] = -INFINITY;
        nonlin(gamma, yp, S, S + DIM); /* N(U0) */
        if (HERM) gemm(DIM + NR, 2 * NE, W_e, S, NULL, V[0]);
        for (long k = 0; k < n_steps; k++) {
            const double *ym = yp + (2 * k + 1) * m_half * NR;
            const double *ye = yp + (2 * k + 2) * m_half * NR;
            gemm(DIM, DIM + NR, W_lin, S, NULL, P);
            gemm(NR, NR, Q_T, S + DIM, P + DIM, X);
            nonlin(gamma, ym, X, Na);
            gemm(NR, NR, Q_T, Na, P + DIM, X);
            for (int i = 0; i < NR; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) NB[i][r] = S[DIM + i][r];
            nonlin(gamma, ym, X, NB + NR);
            gemm(2 * NR, NR, W_c, NB, P, X);
            nonlin(gamma, ye, X, S + DIM + 2 * NR); /* N(c) */
            for (int i = 0; i < NR; i++)
#pragma omp simd
                for (int r = 0; r < BL; r++) S[DIM + NR + i][r] = Na[i][r] + NB[NR + i][r];
            if (KO > 1 && !HERM) gemm(KN, KO * NE, W_e, S, NULL, E);
            gemm(3 * NR, DIM, W_new, S + DIM, P, S); /* U1 = E U + Ns W_new */
            nonlin(gamma, ye, S, S + DIM);
            if (KO == 1) gemm(DIM, NE, W_e, S, NULL, E);
            if (HERM && KO > 1) {
                /* V[k % 3] is the end t_k of this step's start; ring of the last three */
                int c0 = (int)(k % 3), c1 = (int)((k + 1) % 3), cm = (int)((k + 2) % 3);
                if (k == 0) cm = c0; /* t - h unknown: its weights are 0 on the first step */
                gemm(DIM + NR, 2 * NE, W_e, S, NULL, V[c1]);
                const double *w = H + (k == 0 ? 0 : 6 * (KO - 1));
                const int src[6] = {cm, cm, c0, c0, c1, c1};
                for (int q = 1; q < KO; q++) {
                    for (int i = 0; i < NE; i++)
#pragma omp simd
                        for (int r = 0; r < BL; r++) {
                            double v = w[q - 1] * V[src[0]][i][r];
                            for (int j = 1; j < 6; j++)
                                v += w[j * (KO - 1) + q - 1] * V[src[j]][(j & 1) * NE + i][r];
                            E[(q - 1) * NE + i][r] = v;
                        }
                }
                for (int i = 0; i < NE; i++)
#pragma omp simd
                    for (int r = 0; r < BL; r++) E[(KO - 1) * NE + i][r] = V[c1][i][r];
            }
            for (int q = 0; q < KO; q++) {
                long j = k * KO + q + 1;
                if (j >= j_tail) bound(off + j * NE, E + q * NE, ub);
            }
        }
        for (int r = 0; r < BL; r++)
            if (base + r < R) out[base + r] = ub[r];
    }
}
