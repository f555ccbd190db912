"""S-procedure design on the paper's example (issue 14 item 1): designed (c K, L), their
certificates, a 10,000-run study of each design, and the largest certified gamma.

Run from a source checkout: ``PYTHONPATH=$PWD python benchmarks/sprocedure_design.py
[RUNS] [ITERATIONS]``. Writes ``benchmarks/results/sprocedure_design.json`` and prints the
acceptance table (markdown). Bounds are deterministic; the studies do not depend on timing.
"""

import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)

import numpy as np  # noqa: E402

import formjax as fj  # noqa: E402
from formjax._io import write_json  # noqa: E402
from formjax.certificates import steady_state_certificate  # noqa: E402
from formjax.design import largest_sprocedure_gamma, place_gains, sprocedure_design  # noqa: E402
from formjax.model import formation_sup_norm  # noqa: E402

warnings.simplefilter("ignore", fj.UnstableLoopWarning)
RUNS = int(sys.argv[1]) if len(sys.argv) > 1 else 10_000
ITER = int(sys.argv[2]) if len(sys.argv) > 2 else 12
OBS_POLES = (-1.0, -1.5)
QUANTILES = (0.0, 0.5, 0.9, 0.99)


def start_gains(ex):
    """Published K and c; an observer placed faster than the published one (whose slow
    mode S - lam L B F near -0.086 caps the certified decay rate whatever L's scale)."""
    _, _, L = place_gains(ex.system, [-1.0, -2.0], list(OBS_POLES), c=float(ex.params.c))
    return float(ex.params.c), np.asarray(ex.params.K), L


def _fmt(x):
    return str(np.round(np.asarray(x, dtype=float), 4).tolist())


def main():
    out = {"runs": RUNS, "iterations": ITER, "observer_poles_start": list(OBS_POLES)}
    rows = []
    for gamma in (0.03, 0.05):
        ex = fj.paper_example(gamma=gamma)
        p = ex.params
        pub_gains = (float(p.c), np.asarray(p.K), np.asarray(p.observer_gain))
        t0 = time.perf_counter()
        pub = steady_state_certificate(ex.system, *pub_gains, gamma=gamma)
        eps0 = formation_sup_norm(ex.system.formation)
        d = sprocedure_design(
            ex.system, *start_gains(ex), gamma=gamma, iterations=ITER, steady_rounds=4
        )
        t_design = time.perf_counter() - t0
        study = fj.run_study(ex.system, d.params(ex.system), runs=RUNS, certified_bound=d.e_bound)
        ub = np.asarray(study.metrics["ultimate_bound"])
        failed = np.asarray(study.metrics["failed"]).astype(bool)
        good = ub[~failed]
        q = {f"q{int(100 * a)}": float(np.quantile(good, a)) for a in QUANTILES}
        rec = {
            "gamma": gamma,
            "published_class_certificate": float(pub.residual.e_bound * eps0 / pub.steady_sup),
            "published_steady_certificate": pub.e_bound,
            "design": d.to_dict(),
            "class_certificate": d.certificate.e_bound,
            "steady_certificate": None if d.steady is None else d.steady.e_bound,
            "steady_sup": None if d.steady is None else d.steady.steady_sup,
            "certified_bound": d.e_bound,
            "design_time_s": t_design,
            "observed": q,
            "observed_max": float(good.max()),
            "failed": int(failed.sum()),
            "runs_above_certificate": int(np.sum(good > d.e_bound)),
            "certified_over_observed": d.e_bound / float(good.max()),
        }
        print({k: v for k, v in rec.items() if k != "design"}, flush=True)
        out[f"gamma_{gamma}"] = rec
        rows.append(rec)
        write_json("benchmarks/results/sprocedure_design.json", out)
    ex = fj.paper_example()
    p = ex.params
    t0 = time.perf_counter()
    pub_lim = largest_sprocedure_gamma(
        ex.system, float(p.c), p.K, p.observer_gain, rounds=0, certify=False
    )
    lim = largest_sprocedure_gamma(ex.system, *start_gains(ex), rounds=4)
    out["largest_gamma"] = {
        **lim.to_dict(),
        "published_fixed_gains": pub_lim.gamma_max,
        "time_s": time.perf_counter() - t0,
    }
    write_json("benchmarks/results/sprocedure_design.json", out)
    print(
        "\n| gamma | design c K; L | class certificate | steady-state certificate | "
        "tail ||e|| min / p50 / p90 / p99 / max | ratio | runs above | failed |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        dd, o = r["design"], r["observed"]
        print(
            f"| {r['gamma']} | {_fmt(np.asarray(dd['K']) * dd['c'])}; {_fmt(dd['observer_gain'])} "
            f"| {r['class_certificate']:.4f} | {r['steady_certificate']:.5f} | "
            f"{o['q0']:.5f} / {o['q50']:.5f} / {o['q90']:.5f} / {o['q99']:.5f} / "
            f"{r['observed_max']:.5f} | {r['certified_over_observed']:.3f}x | "
            f"{r['runs_above_certificate']} of {RUNS} | {r['failed']} |"
        )
    print(
        f"\nlargest certified gamma: design {lim.gamma_max:.4g} (rounds {lim.rounds}), "
        f"its start gains alone {lim.fixed_gain_gamma:.4g}, published gains "
        f"{pub_lim.gamma_max:.4g}; Theorem 1: 0.01045 (c = 6), 0.0232 (optimised Q); "
        f"{out['largest_gamma']['time_s']:.0f} s"
    )


if __name__ == "__main__":
    main()
