"""S-procedure design on the paper's example (issue 14 item 1): designed (c K, L), their
certified bound, a 10,000-run study of each design, and the largest certified gamma.

Run from a source checkout: ``PYTHONPATH=$PWD python benchmarks/sprocedure_design.py``.
Writes ``benchmarks/results/sprocedure_design.json``.
"""

import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import formjax as fj  # noqa: E402
from formjax._io import write_json  # noqa: E402
from formjax.design import largest_sprocedure_gamma, place_gains, sprocedure_design  # noqa: E402

warnings.simplefilter("ignore", fj.UnstableLoopWarning)
RUNS = int(sys.argv[1]) if len(sys.argv) > 1 else 10_000
ITER = int(sys.argv[2]) if len(sys.argv) > 2 else 12
OBS_POLES = (-1.0, -1.5)


def start_gains(ex):
    """Published K and c; an observer placed faster than the published one (whose slow
    mode S - lam L B F near -0.086 caps the certified decay rate whatever L's scale)."""
    _, _, L = place_gains(ex.system, [-1.0, -2.0], list(OBS_POLES), c=float(ex.params.c))
    return float(ex.params.c), np.asarray(ex.params.K), L


def main():
    out = {"runs": RUNS, "iterations": ITER, "observer_poles_start": list(OBS_POLES)}
    for gamma in (0.03, 0.05):
        ex = fj.paper_example(gamma=gamma)
        t0 = time.perf_counter()
        pub = fj.gains_certificate(ex.system, ex.params.c, ex.params.K, ex.params.observer_gain)
        d = sprocedure_design(ex.system, *start_gains(ex), gamma=gamma, iterations=ITER)
        t_design = time.perf_counter() - t0
        study = fj.run_study(ex.system, d.params(ex.system), runs=RUNS, certified_bound=d.e_bound)
        s = study.summary
        ub = np.asarray(study.metrics["ultimate_bound"])
        rec = {
            "gamma": gamma,
            "published_certificate": pub.e_bound,
            "design": d.to_dict(),
            "certified_bound": d.e_bound,
            "design_time_s": t_design,
            "observed_max": float(np.nanmax(ub)),
            "observed_p50": float(np.nanmedian(ub)),
            "observed_p99": float(np.nanpercentile(ub, 99)),
            "failed": int(np.sum(np.asarray(study.metrics["failed"]))),
            "runs_above_certificate": int(np.sum(ub > d.e_bound)),
            "certified_over_observed": d.e_bound / float(np.nanmax(ub)),
            "summary_certified_over_observed": s.get("certified_over_observed"),
        }
        print({k: v for k, v in rec.items() if k != "design"}, flush=True)
        out[f"gamma_{gamma}"] = rec
    ex = fj.paper_example()
    t0 = time.perf_counter()
    lim = largest_sprocedure_gamma(
        ex.system, *start_gains(ex), lo=0.03, hi=1.0, steps=8, iterations=max(ITER // 2, 2)
    )
    out["largest_gamma"] = {**lim.to_dict(), "time_s": time.perf_counter() - t0}
    print("largest certified gamma", lim.gamma_max, lim.tried, flush=True)
    write_json("benchmarks/results/sprocedure_design.json", out)


if __name__ == "__main__":
    main()
