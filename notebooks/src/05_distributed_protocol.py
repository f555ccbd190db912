# Source of notebooks/05_distributed_protocol.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 05 · A fully distributed protocol: adaptive coupling gains (Remark 4)
#
# The paper's protocol (5) multiplies every follower's feedback by one coupling gain c,
# and Theorem 1 needs c >= 2 q_max / p0 from Lemma 1: a number computed from the whole
# Laplacian, which no single follower knows. Remark 4 points to the remedy of the
# adaptive-consensus literature: let each follower integrate its own gain c_i(t) from
# what it hears. `formjax.adaptive` implements the node-based law of Li, Wen, Duan and
# Ren (IEEE TAC 2015, directed graphs; with `rho_weight = 0` the simpler law of Li, Ren,
# Liu and Xie, Automatica 2013):
#
#     u_i   = (c_i + rho_i) K z_i + v_i - F w_hat_i,      rho_i = rho_weight z_i^T P z_i
#     c_i'  = max(z_i^T Gamma z_i - delta, 0) - sigma (c_i - c0),   Gamma = K^T K
#
# plus the paper's disturbance observer (6), whose cancellation term now uses each
# in-neighbour's own gain c_j. The leakage sigma (the sigma-modification of robust
# adaptive control) is needed here and not in the cited papers: the Lipschitz term and
# the formation leave a residual z_i that never vanishes, so a pure integrator would
# creep upwards for ever.
#
# What is proven and what is only observed is listed in the module docstring: the
# observer error keeps the static error equation (16) exactly, and the gains satisfy an
# explicit bound whenever the relative states are bounded; boundedness of the whole
# adaptive loop is *observed* below, not certified.
#
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size (the test suite runs it that way).

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import json
import os
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import formjax as fj
from formjax import adaptive as ad
from formjax import adaptive_engine as ae
from formjax.plotting import adaptive as adplot

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
HORIZON, TAIL = (5.0, 2.5) if SMALL else (60.0, 20.0)  # simulated time, tail window (s)
RUNS = 8 if SMALL else 1024  # runs on the paper's graph
GRAPH_RUNS = 8 if SMALL else 1024  # runs on random digraphs, a graph per run
# shared by both batched engines; small sizes use fixed, unchecked steps (a smoke test: the
# step choice on a pilot batch is what the default sizes run)
OPTIONS = fj.EngineOptions(
    horizon=HORIZON, tail=TAIL, dt=0.025 if SMALL else None, check_dt=not SMALL
)
ADAPTIVE_DT = 0.0125 if SMALL else None  # still checked on every run (Richardson estimate)
# the adaptive kernel's integrator: DOP853 (fewer steps) at default sizes; RK4 at small
# sizes, where compiling the 12-stage step would cost more than the integration
METHOD = "rk4" if SMALL else "dop853"
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print("small sizes" if SMALL else "default sizes", f"({RUNS} runs, {HORIZON:g} s)")

# %% [markdown]
# ## 1. One run on the paper's example
#
# Same K and observer gain L as the published design; only the coupling gain changes.
# Every gain starts at c0 = 1, well below the paper's c = 6 and below Lemma 1's bound
# 5.55 (with the paper's Q) or 3.01 (with the lemma's own Q). `P` is a matrix with
# B^T P = -K and A^T P + P A - 2 P B B^T P < 0 (agent data only); `adaptive_params`
# checks both.

# %%
ex = fj.paper_example()
system, params = ex.system, ex.params
K, L = params.K, params.observer_gain
P = np.array([[0.5, -0.0333], [-0.0333, 0.6113]])
lemma_paper, lemma_own = fj.lemma1(system.L1, "paper"), fj.lemma1(system.L1, "lemma")
variants = {
    "sigma = 0 (pure integrator)": ad.adaptive_params(system, K, L, sigma=0.0, c0=1.0),
    "sigma = 0.05": ad.adaptive_params(system, K, L, sigma=0.05, c0=1.0),
    "sigma = 0.05, + rho (Li 2015)": ad.adaptive_params(
        system, K, L, sigma=0.05, c0=1.0, P=P, rho_weight=1.0
    ),
}
y0 = fj.sample_run(jax.random.PRNGKey(0), 0, system, ex.initial)
runs = {
    name: ad.simulate_adaptive(system, p, y0, HORIZON, n_save=1201) for name, p in variants.items()
}
static = fj.simulate(system, params, y0, HORIZON, n_save=1201)
for name, tr in runs.items():
    c = np.asarray(tr.ys.c)
    print(
        f"{name:32s} ok={bool(tr.ok)}  tail max ||e|| = {float(tr.tail_max(TAIL)):.4f}  "
        f"c_i(T) = {np.round(c[-1], 3)}  max_t c_i = {c.max():.3f}"
    )
static_tail = float(static.tail_max(TAIL))
print(f"{'static, c = 6':32s} ok={bool(static.ok)}  tail max ||e|| = {static_tail:.4f}")

# %% tags=["readme-figure"]
fig, axes = plt.subplots(1, 3, figsize=(15, 4), layout="constrained", sharey=True)
refs = {"paper c = 6": 6.0, f"c_min (paper Q) = {lemma_paper.c_min:.2f}": lemma_paper.c_min}
for ax, (name, tr) in zip(axes, runs.items(), strict=True):
    adplot.plot_gains(tr, static=refs, ax=ax)
    ax.set_title(name)
plt.show()

# %% [markdown]
# The gains rise while the followers are far from the formation and the relative states
# z_i are large, then stop. Without leakage (left) they stay where the transient left
# them and, because the residual z_i never vanishes, keep creeping up, very slowly. With
# leakage they relax back towards c0 once the formation is reached.
#
# The bound that leakage buys, derived in `ad.gain_bound` from the variation-of-constants
# formula of the gain equation, holds along the run: min(c_i(0), c0) <= c_i(t) <=
# c0 + (c_i(0) - c0) e^{-sigma t} + (1 - e^{-sigma t}) max_{s<=t} r_i(s) / sigma with
# r_i = max(z_i^T Gamma z_i - delta, 0). Restarted after the transient it is tight.

# %%
p = variants["sigma = 0.05"]
tr = runs["sigma = 0.05"]
ts, c = np.asarray(tr.ts), np.asarray(tr.ys.c)
r = np.asarray(jax.vmap(lambda t, y: ad.drive(system, t, y, p))(tr.ts, tr.ys))
k = np.searchsorted(ts, HORIZON / 3)
lower, upper = ad.gain_bound(ts[k:], r[k:], c[k], p)
holds = bool(np.all((c[k:] >= lower - 1e-9) & (c[k:] <= upper + 1e-9)))
print(f"restarted at t = {ts[k]:.1f} s: the bound holds: {holds}")
print(f"upper bound at T: {np.round(upper[-1], 4)}, gains at T: {np.round(c[-1], 4)}")

# %% [markdown]
# ## 2. Many runs and random graphs: static against adaptive
#
# `fj.compare_protocols` integrates the same initial states under each protocol on
# batched kernels: the static protocol on the engine (`fj.study_columns`, with its own
# step choice), the adaptive one on `formjax.adaptive_engine.run_adaptive_batch`, where
# the gains are part of the batched state and every run may carry its own graph as
# traced data. That kernel takes fixed steps of the eighth-order Dormand-Prince formula
# (DOP853's; classical RK4 with `method="rk4"`), checked twice: the step is chosen on a
# pilot batch (stable at the pilot runs' initial states, and the metrics at dt and dt / 2
# agree), then every run checks its own (a Richardson estimate per observation
# interval). A run that fails its check, or whose initial state needs a smaller step, is
# integrated again at half the step, twice at most, and flagged and counted as failed if
# that does not help. Both compute the metrics of `formjax.metrics` (ultimate bound = max ||e||
# over the tail window, settling time into a 10 % tube around it). The static protocol
# uses the paper's c = 6 and the smallest certified gain c_min = 2 q_max / p0 (global
# information); the adaptive one uses none.

# %%
adaptive = {"sigma = 0.05": variants["sigma = 0.05"]}
t0 = time.perf_counter()
paper_cmp = fj.compare_protocols(
    system,
    params,
    adaptive,
    runs_per_graph=RUNS,
    seed=1,
    static_gains=(6.0, "c_min"),
    q_choice="paper",
    options=OPTIONS,
    dt=ADAPTIVE_DT,
    method=METHOD,
)
print(f"paper's graph, {RUNS} runs per protocol, {time.perf_counter() - t0:.0f} s")
print(paper_cmp.markdown())
print("adaptive step:", paper_cmp.settings["adaptive_steps"]["sigma = 0.05"]["dt"], "s")

# %% [markdown]
# The rho law is not in the batched comparison: from these initial errors its gains
# g_i = c_i + z_i^T P z_i start in the thousands, and the Jacobian of the loop has
# eigenvalues near -2e4, so a fixed explicit step would have to be tiny. The kernel computes
# that limit for every run before integrating and refuses the runs it cannot take (or
# the whole study, when no step within `max_steps` is stable). Section 1 integrates
# the rho law with adaptive steps instead.

# %%
Y0 = np.stack(
    [
        np.asarray(
            ae.flatten_adaptive(
                ad.adaptive_state(fj.sample_run(jax.random.PRNGKey(1), j, system), 1.0)
            )
        )
        for j in range(RUNS)
    ]
)
rho = variants["sigma = 0.05, + rho (Li 2015)"]
limit = ae.initial_stability_limit(system, rho, Y0, method=METHOD)
step = paper_cmp.settings["adaptive_steps"]["sigma = 0.05"]["dt"]
print(
    f"rho law: {METHOD} stable at t = 0 only below {limit.min():.2g} s on the worst run "
    f"(median {np.median(limit):.2g} s); {np.sum(limit < step)} of {RUNS} runs would be "
    f"refused at the step {step:g} s"
)

# %%
base = ad.random_graph_systems(system.model, 6, 1)[0]
initial = fj.InitialConditions(graphs=fj.RandomDigraph(6, mean_in_degree=2.0))
adaptive6 = {"sigma = 0.05": ad.adaptive_params(base, K, L, sigma=0.05, c0=1.0)}
t0 = time.perf_counter()
graph_cmp = fj.compare_protocols(
    base,
    base.make_params(6.0, K, L),
    adaptive6,
    runs_per_graph=GRAPH_RUNS,
    seed=2,
    static_gains=(6.0,),  # one c per batch: each run's c_min is reported below instead
    initial=initial,
    options=OPTIONS,
    dt=ADAPTIVE_DT,
    method=METHOD,
)
print(
    f"random digraphs (N = 6), a graph per run, {GRAPH_RUNS} runs, {time.perf_counter() - t0:.0f} s"
)
print(graph_cmp.markdown())
ok = graph_cmp.metrics["sigma = 0.05"]["graph_ok"]  # each run's graph has a spanning tree
c_min = np.array([fj.lemma1(fj.Graph(a).L1, "lemma").c_min for a in graph_cmp.graphs[ok]])
print(
    f"c_min over the graphs: {c_min.min():.2f} .. {c_min.max():.2f}; "
    f"c = 6 is below it on {np.mean(c_min > 6):.0%} of them"
)

# %% [markdown]
# ### The full-size study (the benchmark's output, not computed here)
#
# The cell above runs the comparison at this notebook's sizes. The study over thousands
# of random digraphs takes minutes, so it is a benchmark: the next cell only reads and
# shows what `benchmarks/adaptive_comparison.py --parts random` wrote to
# `benchmarks/results/adaptive_comparison.json` (the command and the machine's load are
# in the file).

# %%
BENCH = Path(fj.__file__).resolve().parents[1] / "benchmarks/results/adaptive_comparison.json"
bench = json.loads(BENCH.read_text()).get("random") if BENCH.exists() else None
if bench is None or "markdown" not in bench:
    print(f"no random-digraph study in {BENCH} yet: run the benchmark first")
else:
    print(f"benchmark output ({bench['command']}, {bench['wall_s']:.0f} s):\n")
    print(bench["markdown"])
    print(
        f"c = 6 is below the graph's Lemma 1 bound c_min on {bench['runs_c6_below_c_min']} "
        f"of the runs ({bench['fraction_c6_below_c_min']:.0%}); c_min median "
        f"{bench['c_min']['median']:.3g}, max {bench['c_min']['max']:.3g}"
    )
    for group, row in bench["by_lemma1"].items():
        cells = [
            f"{proto}: median {v['ultimate_bound_median']:.4g}, p95 {v['ultimate_bound_p95']:.4g}"
            for proto, v in row.items()
            if proto != "runs"
        ]
        print(f"{group} ({row['runs']} runs): " + "; ".join(cells))
    print("flags (adaptive kernel):", bench.get("flags"))

# %%
fig, axes = plt.subplots(2, 2, figsize=(14, 8), layout="constrained")
adplot.plot_protocol_bounds(paper_cmp, ax=axes[0, 0])
axes[0, 0].set_title("paper's graph: ultimate bound")
adplot.plot_protocol_bounds(graph_cmp, ax=axes[0, 1])
axes[0, 1].set_title(f"{GRAPH_RUNS} random digraphs, N = 6: ultimate bound")
adplot.plot_protocol_settling(paper_cmp, ax=axes[1, 0])
adplot.plot_protocol_settling(graph_cmp, ax=axes[1, 1])
plt.show()

# %% [markdown]
# What the tables say (the 2,000-run benchmark above, also in the README):
#
# * On the paper's graph, and on the random digraphs where c = 6 satisfies Lemma 1, the
#   adaptive gains end near c0 = 1, far below c = 6 and below c_min, for the same median
#   ultimate bound: the bound is set by the Lipschitz term and the observer, not by the
#   coupling gain.
# * On the poorly connected digraphs (c_min above 6, most of this family) neither
#   protocol failed, but the adaptive one is clearly worse in the tail of the
#   distribution: gains relaxing to c0 = 1 couple too weakly there, and its worst runs
#   are still far from the formation in the tail window.
# * The price is speed: with leakage the gains relax towards c0 = 1, so the formation
#   settles more slowly than with c = 6.
# * The transient drives the gains up to several times c0 in some runs (max_t c_i(t)).
#   With the rho term of Li et al. 2015, the extra gain comes from rho_i instead and
#   c_i itself stays lower; but from large initial errors rho_i is in the thousands, so
#   only an adaptive-step (or implicit) solver integrates it: the fixed-step kernel
#   refuses it, with the step it would need.
#
# None of this is a certificate: boundedness of the adaptive loop with the observer and
# the Lipschitz term is observed here, not proven.

# %%
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
