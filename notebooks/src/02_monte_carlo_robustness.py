# Source of notebooks/02_monte_carlo_robustness.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 02 · Monte Carlo: how large is the ultimate bound, and what moves it?
#
# A single simulation (notebook 01) shows one initial state and one draw of the
# disturbances. The paper's claim is about *all* of them: the formation error is
# uniformly ultimately bounded. Here we simulate thousands of closed loops of the
# Section 5 example with the published gains and look at the distribution of the
# ultimate bound, the maximum of ||e(t)|| over the last 20 s of a 60 s run, next to
# the bound that can be *proved* for these gains. Then we move what the design assumed:
#
# * the Lipschitz constant gamma of the nonlinearity;
# * the disturbance frequency, which the observer's internal model S takes as known
#   (we simulate disturbances at other frequencies, S_true != S);
# * the graph: a random digraph with three times as many followers.
#
# The runs go through formjax's batched fixed-step engine (many runs side by side in one
# compiled program; for networks of this size its exponential integrator, which treats the
# stiff linear part exactly, and RK4 for large ones); run i always starts from
# `fold_in(PRNGKey(seed), i)`, so any run can be reproduced alone and the results do not
# depend on how the runs are chunked. Default sizes take about a minute on a two-core CPU;
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size.

# %% [markdown]
# **Float64** is switched on in the first code cell (formjax leaves JAX's global
# configuration alone): the bounds of different runs differ in the fourth significant
# digit, well inside what float32 would blur after 2400 integration steps.

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import os
import time

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import formjax as fj
import formjax.plotting  # the figures (imports matplotlib; `import formjax` alone does not)

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
RUNS = 64 if SMALL else 4096  # runs of the main study
SWEEP_RUNS = 16 if SMALL else 256  # runs per point of the sweeps (the same runs at each)
GRAPH_RUNS = 16 if SMALL else 256  # runs on the larger random graph
HORIZON, TAIL = (10.0, 5.0) if SMALL else (60.0, 20.0)  # simulated time, tail window (s)
CHUNK = 16 if SMALL else 256  # runs per chunk: = SWEEP_RUNS, so one program serves all
N_ALPHA = 2 if SMALL else 6  # decay rates tried by each gains certificate
GAMMAS = [0.01, 0.05] if SMALL else [0.005, 0.01, 0.02, 0.03, 0.05, 0.08]
FREQ = [0.5, 1.0, 2.0] if SMALL else [0.0, 0.25, 0.5, 0.75, 0.9, 1.0, 1.1, 1.5, 2.0, 3.0]
N_BIG = 6 if SMALL else 12  # followers of the random graph
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print("small sizes" if SMALL else "default sizes", f"({RUNS} runs, {HORIZON:g} s)")

# %% [markdown]
# ## 1. The bound that can be proved
#
# Theorem 1 certifies nothing at gamma = 0.03 (notebook 01), but the fixed-gain
# certificate `fj.gains_certificate` does: an S-procedure on the stacked error system
# (14), (16) proves V' <= -alpha V + sigma ||d||^2 for a quadratic V, hence
# limsup ||e|| <= sqrt(sigma / alpha) sup ||d(t)||, for *every* initial state and every
# disturbance of the exosystem. That is the number the simulations will be held
# against.

# %%
ex = fj.paper_example()  # gamma = 0.03, published c, K, L
system, params = ex.system, ex.params
K, L = np.asarray(params.K), np.asarray(params.observer_gain)
cert = fj.gains_certificate(system, 6.0, K, L, n_alpha=N_ALPHA)
print(
    f"published gains, gamma = 0.03: certificate {cert.ok}, certified limsup ||e|| <= "
    f"{cert.e_bound:.4g} (decay rate {cert.decay_rate:.4g}, eps0 = {cert.eps0:.4g})"
)

# %% [markdown]
# ## 2. Thousands of runs
#
# Each run draws the followers' initial positions uniformly in [-20, 20]^2 and a
# disturbance per follower with amplitude 0.5-1.5 and a random phase; the leader starts
# at the origin. `fj.run_study` integrates them in chunks and returns per-run
# metrics and summary statistics. Failed runs (diverging or non-finite) are counted and
# excluded, never averaged in; *unsettled* runs, whose error was still shrinking when
# the tail window began, are kept and counted.

# %%
# at small sizes (a smoke run) one fixed step; at default sizes the engine picks the step
# that meets its accuracy target for each study
STEP = {"dt": 0.1, "check_dt": False} if SMALL else {}
options = fj.EngineOptions(horizon=HORIZON, tail=TAIL, **STEP)
t0 = time.perf_counter()
study = fj.run_study(
    system, params, runs=RUNS, seed=0, options=options, chunk=CHUNK, certified_bound=cert.e_bound
)
s = study.summary
ub = s["metrics"]["ultimate_bound"]
print(
    f"{RUNS} runs in {time.perf_counter() - t0:.1f} s (compile {s['timing']['compile_s']:.1f} s, "
    f"{s['timing']['runs_per_s']:.0f} runs/s, {study.options.integrator} integrator, "
    f"dt = {s['dt']:g} s)"
)
print(f"failed: {s['failures']}, unsettled: {s['unsettled']}")
print(
    f"ultimate bound: min {ub['min']:.5f}, median {ub['p50']:.5f}, p99 {ub['p99']:.5f}, "
    f"max {ub['max']:.5f}"
)
print(
    f"runs above the certified bound: {100 * s['fraction_above_certified']:.2f} %; "
    f"certified / largest observed = {s['certified_over_observed']:.2f}"
)

# %%
fig = fj.plotting.plot_bound_distribution(study.metrics, certified_bound=cert.e_bound)
fig.suptitle(f"Ultimate bound over {RUNS} runs (published gains, gamma = 0.03)")
plt.show()

# %% [markdown]
# Two things stand out. No run comes near the certified bound: the proof holds with a
# margin of about five. And the distribution is extremely narrow: the bounds of all
# runs agree to within two per cent, although the initial errors range from about 10
# to 50 (first panel below). After the transient, what is left hardly remembers where a
# run started. The second panel shows the same for the disturbance: the bound barely
# grows with the disturbance's amplitude, because the observer estimates and cancels
# it (its error dynamics (16) do not involve w at all; the faint trend that remains is
# the tail of the slow observer transient, whose size scales with the amplitude).

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
ok = ~np.asarray(study.metrics["failed"], bool)
axes[0].scatter(
    np.asarray(study.metrics["peak_error"])[ok],
    np.asarray(study.metrics["ultimate_bound"])[ok],
    s=3,
    alpha=0.4,
)
axes[0].set_xlabel("peak $\\|e(t)\\|$ (essentially the initial error)")
axes[0].set_ylabel("ultimate bound")
fj.plotting.plot_bound_vs_amplitude(study.metrics, ax=axes[1])
amp = np.asarray(study.metrics["disturbance_amplitude"])[ok]
r = np.corrcoef(amp, np.asarray(study.metrics["ultimate_bound"])[ok])[0, 1]
axes[1].set_title(f"correlation {r:.2f}")
plt.show()

# %% [markdown]
# What does set the bound? With the leader at the origin the followers must circle it,
# and the nonlinearity phi(x_i) - phi(x_0) = gamma sin(x_i) along the ring is a forcing
# that the protocol does not cancel (the observer only models the exosystem). So the
# bound should scale with gamma.
#
# ## 3. Sensitivity to gamma
#
# `fj.sweep` repeats the study over a grid of one scenario parameter with the
# same runs at every point, so differences between points are the parameter's effect
# alone. For each gamma we also ask for the certificate of the published gains.

# %%
t0 = time.perf_counter()
sw_gamma = fj.sweep(
    system, params, {"gamma": GAMMAS}, runs=SWEEP_RUNS, options=options, chunk=CHUNK
)
certified = []
for g in GAMMAS:
    cg = fj.gains_certificate(system, 6.0, K, L, gamma=g, n_alpha=N_ALPHA)
    certified.append(cg.e_bound if cg.ok else np.nan)
certified = np.array(certified)
print(
    f"sweep over {len(GAMMAS)} values of gamma x {SWEEP_RUNS} runs + certificates in "
    f"{time.perf_counter() - t0:.1f} s"
)
print(f"{'gamma':>6s} {'median':>9s} {'max':>9s} {'certified':>10s} {'failed':>6s}")
for i, g in enumerate(GAMMAS):
    print(
        f"{g:6.3f} {sw_gamma.stats['p50'][i]:9.5f} {sw_gamma.stats['max'][i]:9.5f} "
        f"{certified[i]:10.4g} {sw_gamma.stats['failures'][i]:6d}"
    )
fig = fj.plotting.plot_sweep(sw_gamma, certified=certified)
fig.axes[0].set_title("Ultimate bound against gamma (published gains)")
plt.show()

# %% [markdown]
# The observed bound grows in proportion to gamma, close to 1.18 gamma, as the forcing
# argument predicts. (At the smallest gamma the tail window still sees a little of the
# slow observer transient, time constant 11.6 s: a 60 s run measures a finite-horizon
# maximum, while the certificate bounds the limit.) The certified bound grows linearly
# too, at about five times the observed value, and a certificate exists up to the
# largest gamma tried: the published gains are provably robust far beyond what
# Theorem 1 can show (gamma ~ 0.01).
#
# ## 4. A disturbance frequency the observer does not know
#
# The observer (6) runs an internal copy of the exosystem, eta' = S eta + ..., with
# S a rotation at 0.1 rad/s. If the true disturbances oscillate at another frequency,
# the observer error no longer decays to zero, and the theory (Assumption 1 and
# Eq. (16)) has nothing to say. We simulate disturbances w_i' = S_true w_i with
# S_true = k S for a range of k (k = 0: constant disturbances) while the observer keeps S.

# %%
t0 = time.perf_counter()
sw_freq = fj.sweep(
    system,
    lambda k: params._replace(S_true=k * np.asarray(system.S)),  # any params-valued callable
    {"k": FREQ},
    runs=SWEEP_RUNS,
    options=options,
    chunk=CHUNK,
)
print(
    f"sweep over {len(FREQ)} true frequencies x {SWEEP_RUNS} runs in "
    f"{time.perf_counter() - t0:.1f} s"
)
print(f"{'k':>5s} {'omega':>6s} {'median':>9s} {'p95':>9s} {'max':>9s} {'failed':>6s}")
for i, k in enumerate(FREQ):
    print(
        f"{k:5.2f} {0.1 * k:6.3f} {sw_freq.stats['p50'][i]:9.5f} "
        f"{sw_freq.stats['p95'][i]:9.5f} {sw_freq.stats['max'][i]:9.5f} "
        f"{sw_freq.stats['failures'][i]:6d}"
    )
fig = fj.plotting.plot_sweep(sw_freq)
ax = fig.axes[0]
ax.axvline(1.0, color="k", lw=0.8, ls=":")
ax.axhline(
    cert.e_bound, color="C3", ls="--", lw=1, label=f"certified for S_true = S: {cert.e_bound:.3g}"
)
ax.set_xlabel("S_true / S  (true disturbance frequency / 0.1 rad/s)")
ax.set_title("Ultimate bound with a mismatched disturbance model (gamma = 0.03)")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# At k = 1 the spread across runs is tiny, as in section 2. Away from it the residual
# grows, and so does the spread: now the bound depends on each run's disturbance
# amplitude, since an unmodelled disturbance is only partly cancelled. The loss is
# graceful: doubling or halving the frequency raises the median bound by a fifth or
# less, no run fails over the whole range tried, and even constant disturbances
# (k = 0) are largely rejected. The
# high-gain observer tracks slow signals it does not model, but the certificate, which
# assumes S_true = S, no longer applies, and the bound is not guaranteed.
#
# ## 5. A larger random graph
#
# `fj.random_spanning_digraph` draws a digraph in which every follower descends from
# the leader (Assumption 4). On such graphs the paper's reciprocal Q = diag(1/q)
# usually fails Lemma 1, while the lemma's own Q = diag((L1^T)^-1 1) always works, so
# we use `lemma1(L1, "lemma")`, and raise c above its bound 2 q_max / p0 where
# needed. The followers sit on a ring again, now with phases spread evenly,
# th_i = 2 pi (i - 1) / N, and the published K and L are reused.

# %%
graph = fj.random_spanning_digraph(N_BIG, extra_edge_prob=0.15, leader_links=2, seed=0)
lem = fj.lemma1(graph.L1, "lemma")
try:
    fj.lemma1(graph.L1, "paper")
    paper_q = "also works"
except fj.AssumptionError:
    paper_q = "fails Lemma 1 (Q L1 + L1^T Q is not positive definite)"
c_big = max(6.0, float(np.ceil(lem.c_min)))
print(
    f"{N_BIG} followers, {int(graph.adjacency.sum())} edges, "
    f"{int(graph.adjacency[:, 0].sum())} followers hear the leader"
)
print(
    f"Lemma 1 with the lemma's Q: p0 = {lem.p0:.4g}, c_min = {lem.c_min:.4g} -> c = {c_big:g}; "
    f"the paper's Q {paper_q}"
)


def ring(t, p):
    """d_i(t) of Section 5 with phases p["phases"]; it satisfies Remark 3 for any phase."""
    a = p["omega"] * t + p["phases"]
    return p["radius"] * jnp.stack([jnp.sin(a) - jnp.cos(a), 2.0 * jnp.sin(a)], axis=-1)


ring_params = {
    "phases": jnp.asarray(2 * np.pi * np.arange(N_BIG) / N_BIG),
    "radius": jnp.asarray(1.0),
    "omega": jnp.asarray(1.0),
}
formation = fj.Formation(ring, ring_params, n_followers=N_BIG, n=2)
big = fj.FormationSystem(fj.paper_model(gamma=0.03), graph, formation)
big_params = big.make_params(c_big, K, L)
eig = np.linalg.eigvals(np.asarray(fj.error_system_matrix(big, big_params)))
print(
    f"error system: {eig.size} states, real parts from {eig.real.min():.4g} to {eig.real.max():.4g}"
)

t0 = time.perf_counter()
study_big = fj.run_study(
    big,
    big_params,
    runs=GRAPH_RUNS,
    seed=0,
    chunk=CHUNK,
    options=fj.EngineOptions(horizon=HORIZON, tail=TAIL, **STEP),
)
sb = study_big.summary
print(
    f"{GRAPH_RUNS} runs in {time.perf_counter() - t0:.1f} s "
    f"({study_big.options.integrator} integrator, dt = {sb['dt']:g} s), "
    f"failed: {sb['failures']}, unsettled: {sb['unsettled']}"
)
ubb = sb["metrics"]["ultimate_bound"]
print(
    f"ultimate bound: median {ubb['p50']:.5f}, max {ubb['max']:.5f} "
    f"(per follower, this is {ubb['p50'] / np.sqrt(N_BIG):.5f} x sqrt(N); "
    f"paper graph {ub['p50'] / 2:.5f} x sqrt(4))"
)

# %% [markdown]
# The larger network also converges in every run. Its stacked bound is larger, mainly
# because there are more followers: divided by sqrt(N) it is comparable to the paper's
# graph. The error system's fastest mode is faster here (larger Laplacian eigenvalues
# times a larger c), which forces a smaller step.
#
# The figure below collects the study: the distribution of the ultimate bound against
# its certificate, and the two sensitivities.

# %% tags=["readme-figure"]
fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
v = np.sort(np.asarray(study.metrics["ultimate_bound"])[ok])
axes[0].hist(v, bins=50, color="C0", alpha=0.85)
axes[0].set_xlabel(f"ultimate bound  max $\\|e(t)\\|$, last {TAIL:g} s")
axes[0].set_ylabel("runs")
axes[0].set_title(
    f"{RUNS} runs, gamma = 0.03: all within [{v[0]:.4f}, {v[-1]:.4f}]\n"
    f"certified bound {cert.e_bound:.3f} ({cert.e_bound / v[-1]:.1f} x the largest)"
)
x = np.asarray(GAMMAS)
axes[1].fill_between(x, sw_gamma.stats["p5"], sw_gamma.stats["p95"], alpha=0.3, label="5-95 %")
axes[1].plot(x, sw_gamma.stats["p50"], "o-", label="median (simulated)")
axes[1].plot(x, certified, "s--", color="C3", label="certified (gains certificate)")
axes[1].set_yscale("log")
axes[1].set_xlabel("gamma")
axes[1].set_ylabel("ultimate bound")
axes[1].set_title("Sensitivity to the Lipschitz constant")
axes[1].legend(fontsize=9)
k = np.asarray(FREQ)
axes[2].fill_between(k, sw_freq.stats["p5"], sw_freq.stats["p95"], alpha=0.3, label="5-95 %")
axes[2].plot(k, sw_freq.stats["p50"], "o-", label="median")
axes[2].plot(k, sw_freq.stats["max"], ":", label="max")
axes[2].axvline(1.0, color="k", lw=0.8, ls=":")
axes[2].set_xlabel("true / modelled disturbance frequency")
axes[2].set_ylabel("ultimate bound")
axes[2].set_title("Disturbance frequency unknown to the observer")
axes[2].legend(fontsize=9)
for ax in axes:
    ax.grid(True, alpha=0.3)
plt.show()

# %% [markdown]
# ## What this notebook showed
#
# * Over thousands of random initial states and disturbances the ultimate bound of the
#   published design is nearly a constant of the system, about 0.035 at gamma = 0.03,
#   and the fixed-gain certificate bounds it with a margin of about five.
# * The bound grows linearly with gamma: it is set by the nonlinearity acting along
#   the formation, which the protocol does not cancel, not by the disturbances, which
#   the observer does cancel.
# * A disturbance frequency the observer does not model degrades the bound gracefully
#   (no failures from constant disturbances to three times the modelled frequency), but
#   outside the theory: no certificate covers S_true != S.
# * On a random 12-follower digraph the paper's Q fails Lemma 1 and the lemma's own Q
#   gives the coupling gain; the same K and L then keep every run bounded.

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.1f} s")
