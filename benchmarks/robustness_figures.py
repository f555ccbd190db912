"""Robustness figures on the paper's example: one figure per uncertainty model.

For each model of :class:`formjax.Uncertainty` the study is run at three strengths plus
the nominal loop (strength 0, the same kernel), and the figure shows how the
distribution of the ultimate bound moves: its empirical CDF per strength (left) and its
quantiles against the strength (right), with the fraction of failed runs. For link
failures the right panel also gives the probability that the bound exceeds twice the
nominal largest bound, with its Clopper-Pearson interval.

    python benchmarks/robustness_figures.py [--runs 500] [--horizon 60] [--out docs/figures]

Writes ``robustness_<model>.png`` and ``robustness.json`` (every number plotted, the step
and its accuracy estimate per study) to ``--out``. Sets x64 itself.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402
import matplotlib.ticker  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import formjax as fj  # noqa: E402

U = fj.Uncertainty
TOPOLOGY = fj.RandomDigraph(n_followers=4, mean_in_degree=2.0)

#: name -> (axis label, strengths, spec of a strength, per-run random topology)
MODELS = {
    "link_failures": (
        "link failure rate (1/s), recovery 1/s",
        (0.05, 0.2, 1.0),
        lambda v: U(failure_rate=v, recovery_rate=1.0),
        False,
    ),
    "noise": (
        "process noise intensity (measurement: half of it)",
        (0.001, 0.01, 0.1),
        # the step check compares pathwise tail maxima of noisy runs (strong error, order
        # 1); 5 % on those is what these distributions can afford at a usable step
        lambda v: U(process_noise=v, measurement_noise=v / 2, rtol=0.05),
        False,
    ),
    "plant": (
        "A, B perturbation (entries N(0, s^2), per follower)",
        (0.01, 0.03, 0.1),
        lambda v: U(A_scale=v, B_scale=v),
        False,
    ),
    "frequency": (
        "disturbance frequency error (relative std)",
        (0.05, 0.2, 0.5),
        lambda v: U(frequency=v),
        False,
    ),
    "gamma": (
        "gamma uniform in [0, g]",
        (0.06, 0.15, 0.3),
        lambda v: U(gamma=(0.0, v)),
        False,
    ),
    # the saturated loop's tail maximum is ill-conditioned: at dt = 0.0016 step doubling
    # still estimated a 22 % error (u_max = 20), so this model runs at a fixed dt and its
    # estimated errors are recorded (flagged) rather than chased
    "saturation": ("u_max (|u_i| <= u_max)", (20.0, 5.0, 2.0), lambda v: U(u_max=v), False),
    "topology": (
        "edge weights uniform in [1 - s, 1 + s], random digraph per run",
        (0.0, 0.3, 0.6),
        lambda v: U(edge_weights=(1.0 - v, 1.0 + v)),
        True,
    ),
}


def _finite(v):
    return float(v) if v is not None and np.isfinite(v) else None


FIXED_DT = {"saturation": 0.0125}


def study(ex, unc, runs, horizon, tail, topology, dt=None):
    initial = fj.InitialConditions(graphs=TOPOLOGY) if topology else ex.initial
    options = fj.EngineOptions(horizon=horizon, tail=tail, dt=dt)
    res = fj.run_study(
        ex.system,
        ex.params,
        runs=runs,
        seed=11,
        initial=initial,
        options=options,
        uncertainty=unc,
        devices=1,
    )
    ub = res.ultimate_bound
    acc = res.summary["accuracy"]
    row = {
        "runs": res.runs,
        "failed": res.failures,
        "median": float(np.median(ub)) if ub.size else None,
        "p95": float(np.quantile(ub, 0.95)) if ub.size else None,
        "max": float(ub.max()) if ub.size else None,
        "dt": acc["dt"],
        "estimated_error": _finite(acc["estimated_error"]),
        "accuracy_note": acc["note"],
        "wall_s": res.summary["timing"]["elapsed_s"],
    }
    return res, row


def figure(name, label, strengths, results, rows, threshold=None, exceed=None):
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10.5, 3.8))
    for v, res in zip(strengths, results, strict=True):
        ub = np.sort(res.ultimate_bound)
        tag = "nominal" if v == 0 and name != "topology" else f"{v:g}"
        ax1.step(
            ub,
            np.arange(1, ub.size + 1) / res.runs,
            where="post",
            label=f"{tag} ({res.failures} failed)",
        )
    ax1.set_xscale("log")
    ax1.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax1.set_xlabel("ultimate bound (max ||e|| over the tail)")
    ax1.set_ylabel("fraction of runs")
    ax1.legend(fontsize=8, title=label.split(" (")[0], title_fontsize=8)
    x = np.arange(len(strengths))
    for q, mk in (("median", "o-"), ("p95", "s--"), ("max", "^:")):
        ax2.plot(x, [r[q] if r[q] is not None else np.nan for r in rows], mk, label=q)
    ax2.set_yscale("log")
    ax2.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    nominal = name != "topology"  # strength 0 is the nominal loop (u_max = inf, ...)
    ax2.set_xticks(x, ["nominal" if nominal and v == 0 else f"{v:g}" for v in strengths])
    ax2.set_xlabel(label)
    ax2.set_ylabel("ultimate bound")
    if exceed is not None:
        tw = ax2.twinx()
        p = np.array([e.probability for e in exceed])
        lo = np.array([e.interval[0] for e in exceed])
        hi = np.array([e.interval[1] for e in exceed])
        tw.errorbar(
            x, p, yerr=[p - lo, hi - p], fmt="kx-", capsize=3, label=f"P(bound > {threshold:.3g})"
        )
        tw.plot(x, [r["failed"] / r["runs"] for r in rows], "r+:", label="failed fraction")
        tw.set_ylabel("fraction of runs")
        tw.set_ylim(-0.02, 1.02)
        tw.legend(fontsize=8, loc="lower right")
    ax2.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"paper example: {name.replace('_', ' ')}")
    fig.tight_layout()
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=500, help="runs per strength (default 500)")
    ap.add_argument("--horizon", type=float, default=60.0, help="horizon in s (default 60)")
    ap.add_argument("--tail", type=float, default=20.0, help="tail window in s (default 20)")
    ap.add_argument("--out", default="docs/figures", help="output folder")
    ap.add_argument("--models", nargs="*", default=list(MODELS), help="subset of the models")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    ex = fj.paper_example()
    t0 = time.perf_counter()
    nominal = study(ex, U(), a.runs, a.horizon, a.tail, False)
    report = {"runs": a.runs, "horizon": a.horizon, "tail": a.tail, "nominal": nominal[1]}
    print("nominal", nominal[1])
    for name in a.models:
        label, strengths, spec, topo = MODELS[name]
        pairs = [] if topo else [nominal]
        dt = FIXED_DT.get(name)
        pairs += [study(ex, spec(v), a.runs, a.horizon, a.tail, topo, dt) for v in strengths]
        strengths = strengths if topo else (0.0, *strengths)
        results, rows = [p[0] for p in pairs], [p[1] for p in pairs]
        threshold = exceed = None
        if name == "link_failures":
            threshold = 2.0 * nominal[1]["max"]
            exceed = [fj.exceedance(r, threshold) for r in results]
            for row, e in zip(rows, exceed, strict=True):
                row["p_exceed"], row["p_exceed_ci"] = e.probability, list(e.interval)
            for row, r in zip(rows, results, strict=True):
                row["link_down_fraction"] = float(np.mean(r.metrics["link_down_fraction"]))
        fig = figure(name, label, strengths, results, rows, threshold, exceed)
        fig.savefig(os.path.join(a.out, f"robustness_{name}.png"), dpi=120)
        plt.close(fig)
        report[name] = {"label": label, "strengths": list(strengths), "rows": rows}
        with open(os.path.join(a.out, f"robustness_{name}.json"), "w", encoding="utf-8") as fh:
            json.dump(report[name], fh, indent=1, allow_nan=False, default=str)
        for v, row in zip(strengths, rows, strict=True):
            print(
                f"{name:14s} {v:>8g}: "
                + ", ".join(
                    f"{k} {row[k]:.4g}" if isinstance(row[k], float) else f"{k} {row[k]}"
                    for k in ("failed", "median", "p95", "max", "dt", "estimated_error")
                )
            )
    report["wall_s"] = time.perf_counter() - t0
    with open(os.path.join(a.out, "robustness.json"), "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=1, allow_nan=False, default=str)
    print(f"wrote {a.out}/robustness_*.png in {report['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
