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

import os
import time

import matplotlib.pyplot as plt
import numpy as np

import formjax as fj
from formjax import adaptive as ad
from formjax.plotting import adaptive as adplot

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
HORIZON, TAIL = (10.0, 5.0) if SMALL else (60.0, 20.0)  # simulated time, tail window (s)
RUNS = 8 if SMALL else 512  # runs on the paper's graph
GRAPHS, PER_GRAPH = (2, 4) if SMALL else (16, 16)  # random digraphs and runs on each
CHUNK = 8 if SMALL else 256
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
# `ad.compare_protocols` integrates the same initial states under each protocol, as a
# `jax.vmap` of the single-run diffrax solves (Tsit5, rtol = atol = 1e-6) in chunks, and
# computes the metrics of `formjax.metrics` (ultimate bound = max ||e|| over the tail
# window, settling time into a 10 % tube around it). The static protocol uses the
# paper's c = 6 and each graph's smallest certified gain c_min = 2 q_max / p0 (global
# information); the adaptive ones use none.

# %%
adaptive = {k: variants[k] for k in ("sigma = 0.05", "sigma = 0.05, + rho (Li 2015)")}
t0 = time.perf_counter()
paper_cmp = ad.compare_protocols(
    system,
    params,
    adaptive,
    runs_per_graph=RUNS,
    key=jax.random.PRNGKey(1),
    static_gains=(6.0, "c_min"),
    q_choice="paper",
    horizon=HORIZON,
    tail=TAIL,
    chunk=CHUNK,
    max_steps=20000,  # bounds the cost of a run that cannot be integrated (counted as failed)
)
print(f"paper's graph, {RUNS} runs per protocol, {time.perf_counter() - t0:.0f} s")
print(paper_cmp.markdown())

# %%
systems = ad.random_graph_systems(system.model, 6, GRAPHS, seed=7)
# without rho: from these large initial errors the cubic rho term makes the start so stiff
# that Tsit5 rejects every step on some random graphs (counted as failed; see the README)
adaptive6 = {"sigma = 0.05": ad.adaptive_params(systems[0], K, L, sigma=0.05, c0=1.0)}
t0 = time.perf_counter()
graph_cmp = ad.compare_protocols(
    systems,
    systems[0].make_params(6.0, K, L),
    adaptive6,
    runs_per_graph=PER_GRAPH,
    key=jax.random.PRNGKey(2),
    static_gains=(6.0, "c_min"),
    q_choice="lemma",
    horizon=HORIZON,
    tail=TAIL,
    chunk=CHUNK,
    max_steps=20000,  # bounds the cost of a run that cannot be integrated (counted as failed)
)
c_min = graph_cmp.static_gains["static, c = c_min (lemma Q)"]
print(f"{GRAPHS} random digraphs (N = 6) x {PER_GRAPH} runs, {time.perf_counter() - t0:.0f} s")
print(f"c_min over the graphs: {c_min.min():.2f} .. {c_min.max():.2f}")
print(graph_cmp.markdown())

# %%
fig, axes = plt.subplots(2, 2, figsize=(14, 8), layout="constrained")
adplot.plot_protocol_bounds(paper_cmp, ax=axes[0, 0])
axes[0, 0].set_title("paper's graph: ultimate bound")
adplot.plot_protocol_bounds(graph_cmp, ax=axes[0, 1])
axes[0, 1].set_title(f"{GRAPHS} random digraphs, N = 6: ultimate bound")
adplot.plot_protocol_settling(paper_cmp, ax=axes[1, 0])
adplot.plot_protocol_settling(graph_cmp, ax=axes[1, 1])
plt.show()

# %% [markdown]
# What the table says (the numbers of a few-thousand-run study are in the README):
#
# * The adaptive gains end far below the paper's c = 6 and below each graph's c_min,
#   yet the ultimate bound is only a few per cent larger: the bound is set by the
#   Lipschitz term and the observer, not by the coupling gain.
# * The price is speed: with leakage the gains relax towards c0 = 1, so the formation
#   settles more slowly than with c = 6.
# * The transient drives the gains up to several times c0 in some runs (max_t c_i(t)).
#   With the rho term of Li et al. 2015, the extra gain comes from rho_i instead and
#   c_i itself stays lower; but from large initial errors rho_i is in the thousands and
#   the explicit solver cannot get started on some runs (they show up as failed).
#
# None of this is a certificate: boundedness of the adaptive loop with the observer and
# the Lipschitz term is observed here, not proven.

# %%
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
