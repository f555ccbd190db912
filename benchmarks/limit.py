"""The limit: operation counts per right-hand-side evaluation and step, and the achieved
fraction of this machine's measured peak.

Counts are of *useful* operations of the sparse closed loop (the structural non-zeros of
the linear part M, found by formjax's engine from the system's matrices): one multiply and
one add per non-zero, one add per row for the forcing g(t), and gamma * sin on the n (N + 1)
agent states. Work on time-only terms (d(t), v(t), g(t)) is shared by all runs and is not
counted per run. sin is counted as one transcendental call and, separately, at the ~45
flops of the engine's polynomial (Cody-Waite reduction, degree-15/16 Taylor polynomials and
the quadrant select). The peak is *measured*: independent 8-wide FMA chains in C (the
kernel's ``fj_fma_peak``), on 1 and 2 threads; 2 flops per FMA lane.
"""

from __future__ import annotations

import numpy as np

__all__ = ["count_ops", "limit_report"]

SIN_FLOPS = 45


def count_ops(p):
    """Operation counts per run for one RHS evaluation, one RK4 step and one observation."""
    import jax

    from formjax.engine import linear_form

    lf = jax.device_get(linear_form(p.system, p.params))
    nnz_M = int(np.count_nonzero(np.asarray(lf.M)))
    nnz_e = int(np.count_nonzero(np.asarray(lf.Me)))
    D = p.dim
    n_sin = p.n * (p.N + 1)
    rhs_flops = 2 * nnz_M + D + 2 * n_sin  # matvec, + g, gamma * sin (mul) + add
    stage_flops = 2 * D  # y + a h k for the next stage
    step_flops = 4 * rhs_flops + 3 * stage_flops + 5 * D  # and the final weighted sum
    obs_flops = 2 * nnz_e + 2 * p.N * p.n + 1
    return dict(
        state_size=D,
        nnz_M=int(nnz_M),
        density_M=nnz_M / D**2,
        rhs_flops=int(rhs_flops),
        rhs_sin_calls=int(n_sin),
        rhs_flops_with_sin=int(rhs_flops + SIN_FLOPS * n_sin),
        rk4_step_flops=int(step_flops),
        rk4_step_sin_calls=int(4 * n_sin),
        rk4_step_flops_with_sin=int(step_flops + 4 * SIN_FLOPS * n_sin),
        observation_flops=int(obs_flops),
        sin_flops_assumed=SIN_FLOPS,
    )


def limit_report(bench, ckernel):
    """Counts, measured peak and achieved fractions for the accurate RK4 entries."""
    p = bench.p
    ops = count_ops(p)
    out = dict(ops=ops)
    if ckernel is not None:
        peaks = {}
        for th in (1, 2):
            peaks[th] = max(ckernel.fma_peak(20_000_000, threads=th) for _ in range(3))
        out["peak_gflops_measured"] = {str(k): v / 1e9 for k, v in peaks.items()}
        out["peak_method"] = (
            "C microbenchmark: 12 independent chains of 8-wide FMAs per thread "
            "(gcc -O3 -march=native -mprefer-vector-width=512), best of 3"
        )
    else:
        peaks = None
    rows = []
    for e in bench.entries:
        if not e.get("accurate") or e.get("family") not in ("formjax", "c", "numba"):
            continue
        if "dt=0.025" not in e["name"]:
            continue
        steps = round(p.horizon / 0.025)
        n_obs = round(p.tail / p.obs_dt) + 1
        flops_run = steps * ops["rk4_step_flops_with_sin"] + n_obs * ops["observation_flops"]
        gf = flops_run * e["runs_per_s"] / 1e9
        row = dict(name=e["name"], gflops=gf, threads=e.get("threads"))
        if peaks:
            th = e.get("threads") or 2
            row["fraction_of_peak"] = gf * 1e9 / peaks[min(th, 2)]
        rows.append(row)
    out["achieved"] = rows
    out["flops_per_run"] = int(round(p.horizon / 0.025) * ops["rk4_step_flops_with_sin"])
    return out


if __name__ == "__main__":
    from benchmarks.problem import make_problem

    print(count_ops(make_problem()))
    _ = np
