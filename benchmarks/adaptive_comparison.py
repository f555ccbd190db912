"""Static against adaptive coupling gains over thousands of runs (issue 14 item 4, Remark 4).

Both protocols run on batched kernels: the static one on the engine
(:func:`formjax.study_columns`, its own step choice), the adaptive one on
:func:`formjax.adaptive_engine.run_adaptive_batch` (checked fixed-step RK4 with the gains in
the batched state). The same initial states, and on random digraphs the same graph per
run, are simulated under every protocol.

1. The paper's example (gamma = 0.03, published K and L): static c = 6, static c = c_min
   (Lemma 1 with the paper's Q) and the adaptive law from c0 = 1 with sigma = 0.05.
2. Random digraphs with 6 followers, one graph per run (:class:`formjax.RandomDigraph`,
   mean in-degree 2, redrawn until Assumption 4 holds): static c = 6 and the adaptive law.
   Each run's c_min (Lemma 1, the lemma's Q) is reported beside it, not simulated: the
   static engine shares one c over a batch.
3. The rho law of Li et al. 2015 on the paper's graph: the batched kernel refuses it from
   these initial errors (the step it would need); it is counted through
   :func:`formjax.simulate_adaptive` (adaptive steps) instead.

Run from a source checkout (float64; the script sets jax_enable_x64, and with
``--devices 2`` jax_num_cpu_devices = 2 so both engines split their blocks over two CPU
devices)::

    PYTHONPATH=$PWD python benchmarks/adaptive_comparison.py            # 2000 + 2000 runs
    PYTHONPATH=$PWD python benchmarks/adaptive_comparison.py --parts random --devices 2
    PYTHONPATH=$PWD python benchmarks/adaptive_comparison.py --small    # a quick check

Prints the Markdown tables; writes ``benchmarks/results/adaptive_comparison.json`` (the
parts run replace theirs, the others are kept).
"""

import argparse
import json
import os
import pathlib
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
if "--devices" in sys.argv:  # before JAX starts its CPU backend
    jax.config.update("jax_num_cpu_devices", int(sys.argv[sys.argv.index("--devices") + 1]))

import numpy as np  # noqa: E402

import formjax as fj  # noqa: E402
from formjax import adaptive as ad  # noqa: E402
from formjax._io import write_json  # noqa: E402
from formjax.metrics import metrics_from_samples, observation_grid  # noqa: E402

# B^T P = -K for the published K, and A^T P + P A - 2 P B B^T P < 0 (adaptive_params checks)
P_RHO = np.array([[0.5, -0.0333], [-0.0333, 0.6113]])
RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "adaptive_comparison.json"


def c_min_of(adjacency) -> float:
    """Lemma 1's bound 2 q_max / p0 (the lemma's Q) of one sampled graph."""
    return float(fj.lemma1(fj.Graph(np.asarray(adjacency)).L1, "lemma").c_min)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2000, help="runs on the paper's graph")
    ap.add_argument("--graph-runs", type=int, default=2000, help="runs on random digraphs")
    ap.add_argument("--rho-runs", type=int, default=128, help="rho-law runs via diffrax")
    ap.add_argument("--parts", default="paper,random,rho", help="comma-separated parts to run")
    ap.add_argument("--devices", type=int, default=1, help="CPU devices for both engines")
    ap.add_argument("--small", action="store_true", help="64 / 64 / 8 runs, 20 s horizon")
    a = ap.parse_args()
    if a.small:
        a.runs, a.graph_runs, a.rho_runs = 64, 64, 8
    parts = set(a.parts.split(","))
    if not parts <= {"paper", "random", "rho"}:
        ap.error(f"--parts must name paper, random or rho, got {a.parts!r}")
    options = fj.EngineOptions(horizon=20.0, tail=5.0) if a.small else fj.EngineOptions()
    devices = "all" if a.devices > 1 else None
    warnings.simplefilter("ignore", fj.UnstableLoopWarning)
    ex = fj.paper_example()
    K, L = ex.params.K, ex.params.observer_gain
    out = json.loads(RESULTS.read_text()) if RESULTS.exists() and not a.small else {}
    out["options"] = {"horizon": options.horizon, "tail": options.tail}
    cpu = {"devices": jax.local_device_count(), "load_average": list(os.getloadavg())}
    for part in sorted(parts):
        out[part] = {"command": " ".join(["python", *sys.argv]), "started_load": cpu}
    if "paper" in parts:
        paper_part(a, options, devices, ex, K, L, out)
    if "random" in parts:
        random_part(a, options, devices, ex, K, L, out)
    if "rho" in parts:
        rho_part(a, options, ex, K, L, out)
    if not a.small:
        write_json(RESULTS, out)
        print(f"wrote {RESULTS}")


def flags_of(name, res, out):
    for proto, col in res.metrics.items():
        flags = {f: int(np.sum(col[f])) for f in ("refused", "inaccurate") if f in col}
        if flags:
            refined = int(np.sum(col["dt"] < np.max(col["dt"])))
            print(f"{name}, {proto}: {flags}, refined to a smaller step: {refined}")
            out[name].setdefault("flags", {})[proto] = {**flags, "refined": refined}


def paper_part(a, options, devices, ex, K, L, out):
    """1. the paper's example."""
    adaptive = {"adaptive, sigma = 0.05": ad.adaptive_params(ex.system, K, L, sigma=0.05, c0=1.0)}
    t0 = time.perf_counter()
    paper = fj.compare_protocols(
        ex.system, ex.params, adaptive, runs_per_graph=a.runs, seed=2017,
        static_gains=(6.0, "c_min"), q_choice="paper", options=options, devices=devices,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    print(f"## Paper example, {a.runs} runs per protocol ({wall:.0f} s)\n")
    print(paper.markdown())
    out["paper"].update(rows=paper.summary(), wall_s=wall, settings=paper.settings)
    out["paper"]["markdown"] = paper.markdown()
    flags_of("paper", paper, out)


def random_part(a, options, devices, ex, K, L, out):
    """2. random digraphs, a graph per run."""
    base = ad.random_graph_systems(ex.system.model, 6, 1)[0]
    initial = fj.InitialConditions(graphs=fj.RandomDigraph(6, mean_in_degree=2.0))
    adaptive6 = {"adaptive, sigma = 0.05": ad.adaptive_params(base, K, L, sigma=0.05, c0=1.0)}
    t0 = time.perf_counter()
    rand = fj.compare_protocols(
        base, base.make_params(6.0, K, L), adaptive6, runs_per_graph=a.graph_runs, seed=2018,
        static_gains=(6.0,), initial=initial, options=options, devices=devices,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    print(f"## Random digraphs (N = 6, a graph per run), {a.graph_runs} runs ({wall:.0f} s)\n")
    print(rand.markdown())
    print(f"wall time per engine (s): {rand.settings['wall_s']}")
    # each run's own Lemma 1 bound, from the graph the runs shared
    name = "adaptive, sigma = 0.05"
    ok = rand.metrics[name]["graph_ok"]
    cmin = np.full(ok.size, np.nan)
    cmin[ok] = [c_min_of(g) for g in rand.graphs[ok]]
    below = ok & (cmin > 6.0)
    print(
        f"c_min over the {ok.sum()} graphs with a spanning tree: min {np.nanmin(cmin):.3g}, "
        f"median {np.nanmedian(cmin):.3g}, max {np.nanmax(cmin):.3g}; c = 6 is below c_min on "
        f"{below.sum()} of them ({100 * below.sum() / ok.sum():.1f} %)\n"
    )
    # the two protocols on the graphs where c = 6 meets Lemma 1 and where it does not
    groups = {}
    for label, sel in (("c = 6 >= c_min", ok & ~below), ("c = 6 < c_min", below)):
        row = {"runs": int(sel.sum())}
        for proto, col in rand.metrics.items():
            good = sel & ~col["failed"]
            ub, st = col["ultimate_bound"][good], col["settling_time"][good]
            row[proto] = {
                "failed": int((sel & col["failed"]).sum()),
                "ultimate_bound_median": float(np.median(ub)) if ub.size else None,
                "ultimate_bound_p95": float(np.percentile(ub, 95)) if ub.size else None,
                "ultimate_bound_max": float(ub.max()) if ub.size else None,
                "settling_time_median": float(np.median(st)) if st.size else None,
            }
        groups[label] = row
        print(f"{label}: {json.dumps(row)}")
    static, adaptive = (rand.metrics[p]["ultimate_bound"] for p in ("static, c = 6", name))
    both = ok & ~rand.metrics["static, c = 6"]["failed"] & ~rand.metrics[name]["failed"]
    smaller = float(np.mean(adaptive[both] < static[both]))
    print(f"the adaptive run's ultimate bound is below the static one's in {100 * smaller:.1f} %")
    out["random"].update(
        rows=rand.summary(),
        markdown=rand.markdown(),
        wall_s=wall,
        settings=rand.settings,
        c_min={"min": np.nanmin(cmin), "median": np.nanmedian(cmin), "max": np.nanmax(cmin)},
        fraction_c6_below_c_min=float(below.sum() / ok.sum()),
        runs_c6_below_c_min=int(below.sum()),
        graphs_without_tree=int((~ok).sum()),
        by_lemma1=groups,
        fraction_adaptive_bound_smaller=smaller,
    )
    flags_of("random", rand, out)


def rho_part(a, options, ex, K, L, out):
    """3. the rho law: refused by the fixed-step kernel, counted through diffrax."""
    rho = ad.adaptive_params(ex.system, K, L, sigma=0.05, c0=1.0, P=P_RHO, rho_weight=1.0)
    try:
        fj.compare_protocols(
            ex.system, ex.params, {"rho": rho}, runs_per_graph=a.rho_runs, seed=2017,
            static_gains=(), options=options,
        )  # fmt: skip
        refusal = None
    except fj.StepSizeError as err:
        refusal = str(err)
    print(f"\nrho law (Li et al. 2015) on the batched kernel: {refusal or 'accepted'}")
    grid = observation_grid(options.horizon, options.obs_dt)
    t0, failed, bounds = time.perf_counter(), 0, []
    for r in range(a.rho_runs):
        y0 = fj.sample_run(jax.random.PRNGKey(2017), r, ex.system)
        tr = ad.simulate_adaptive(ex.system, rho, y0, options.horizon, saveat=grid, rtol=1e-6,
                                  atol=1e-6, max_steps=20000)  # fmt: skip
        mm = metrics_from_samples(
            grid, tr.formation_error, tr.observer_error, tr.control_input,
            horizon=options.horizon, tail=options.tail,
        )  # fmt: skip
        bad = mm["failed"] or not bool(tr.ok)
        failed += bad
        if not bad:
            bounds.append(mm["ultimate_bound"])
    wall = time.perf_counter() - t0
    print(
        f"rho law through simulate_adaptive (Tsit5, rtol = atol = 1e-6): {failed} of "
        f"{a.rho_runs} runs failed; ultimate bound median {np.median(bounds):.4g}, max "
        f"{np.max(bounds):.4g} ({wall:.0f} s)"
    )
    out["rho"].update(batched=refusal, diffrax_runs=a.rho_runs, diffrax_failed=failed, wall_s=wall)


if __name__ == "__main__":
    main()
