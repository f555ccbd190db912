# Source of notebooks/04_own_system_robustness.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 04 · Your own system: robustness to topology, link failures and noise
#
# A formation that is not the paper's: six followers with three states each, a leader,
# a random communication graph for every run, links that fail and recover while the
# formation flies, and Wiener noise on the states and on the relative measurements.
# Every random quantity is sampled per run inside the compiled program
# (`formjax.Uncertainty`), from the run's own key, so any run can be replayed alone.
#
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size (the test suite runs it that way); the
# small run also skips the step check, which the default run performs and prints.

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import os
import time

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import formjax as fj

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
RUNS = 8 if SMALL else 2000  # runs per study
HORIZON, TAIL = (2.0, 1.0) if SMALL else (30.0, 10.0)  # simulated time, tail window (s)
RATES = (0.0, 1.0) if SMALL else (0.0, 0.05, 0.2, 0.5, 1.0, 2.0)  # link failure rates, 1/s
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print("small sizes" if SMALL else "default sizes", f"({RUNS} runs per study, {HORIZON:g} s)")

# %% [markdown]
# ## 1. The agents
#
# Each agent is a chain of three integrators with a little damping on the last state
# (position p, velocity, acceleration; the input is the jerk), plus a Lipschitz
# nonlinearity `gamma tanh(x)` and a sinusoidal disturbance of 0.8 rad/s entering with
# the input (matched, `F = [1, 0]`). Why the paper's assumptions hold:
#
# - (A, B) is controllable: a chain of integrators driven at its end;
# - S has its eigenvalues +-0.8 i on the imaginary axis (Assumption 1) and (S, F) is
#   observable (F picks one component of a rotating vector);
# - `tanh` has Lipschitz constant 1, so phi = gamma tanh has constant gamma;
# - the formation is fixed offsets along the position axis, `d_i = (-i, 0, 0)`:
#   `A d_i = 0 = d_i'`, so Remark 3's condition holds for any B;
# - the nominal graph has a spanning tree rooted at the leader (Assumption 4); the
#   random graphs of section 3 are checked run by run and a draw without one is redrawn.
#
# `AgentModel`, `FormationSystem` and `make_params` check all of this when they are
# built and would raise (or warn, for an unstable error system) naming what failed.

# %%
A = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -0.5]]
B = [[0.0], [0.0], [1.0]]
F = [[1.0, 0.0]]
S = [[0.0, 0.8], [-0.8, 0.0]]
model = fj.AgentModel(A=A, B=B, F=F, S=S, nonlinearity=jnp.tanh, gamma=0.02)
N = 6
adj = np.zeros((N + 1, N + 1))
for i in range(1, N + 1):  # a chain behind the leader, and every other follower hears it too
    adj[i, i - 1] = 1.0
    if i % 2 == 0:
        adj[i, 0] = 1.0
graph = fj.Graph(adj)
offsets = jnp.asarray([[-float(i), 0.0, 0.0] for i in range(1, N + 1)])
formation = fj.Formation(
    lambda t, p: p["offsets"] + 0.0 * t, {"offsets": offsets}, n_followers=N, n=3
)
system = fj.FormationSystem(model, graph, formation)
c, K, L = fj.lqr_gains(system)  # the Riccati baseline, sign convention of (5) handled
params = system.make_params(c=c, K=K, observer_gain=L)
slowest = np.max(np.linalg.eigvals(fj.error_system_matrix(system, params)).real)
print("c =", round(c, 3), " K =", np.round(K, 3), " L^T =", np.round(L.T, 3))
print(f"slowest mode of the error system (14)/(16): Re lambda = {slowest:.4g}")

# %% [markdown]
# ## 2. The uncertainty models
#
# One random digraph per run (`RandomDigraph`: each follower hears each other node with
# probability 2.5 / N, redrawn until the leader reaches everyone), random edge weights in
# [0.5, 1.5], and on top of that, per model: links failing at 0.2/s and recovering at
# 1/s (a two-state Markov chain per edge, switching on the 0.05 s observation grid),
# Wiener noise of intensity 0.02 on every follower state and 0.01 on every relative
# measurement, and both together.

# %%
initial = fj.InitialConditions(
    follower_box=2.0, graphs=fj.RandomDigraph(n_followers=N, mean_in_degree=2.5)
)
options = fj.EngineOptions(horizon=HORIZON, tail=TAIL, check_dt=not SMALL)
weights = {"edge_weights": (0.5, 1.5)}
failures = {"failure_rate": 0.2, "recovery_rate": 1.0}
noise = {"process_noise": 0.02, "measurement_noise": 0.01}
MODELS = {
    "random topology": fj.Uncertainty(**weights),
    "+ link failures": fj.Uncertainty(**weights, **failures),
    "+ noise": fj.Uncertainty(**weights, **noise),
    "+ failures + noise": fj.Uncertainty(**weights, **failures, **noise),
}
results = {}
for name, unc in MODELS.items():
    res = fj.run_study(
        system,
        params,
        runs=RUNS,
        seed=4,
        initial=initial,
        options=options,
        uncertainty=unc,
        devices=1,
    )
    results[name] = res
    acc = res.summary["accuracy"]
    print(
        f"{name:20s} failed {res.failures:4d}/{res.runs}, median bound {res.quantile(0.5):.4g}, "
        f"p99 {res.quantile(0.99):.4g}; dt {acc['dt']:.4g} s ({acc['rule']}, estimated error "
        f"{acc['estimated_error']:.2g}) {acc['note'].split(';')[-1]}"
    )

# %% [markdown]
# ## 3. How the bound's distribution moves
#
# Histograms of the ultimate bound (max ||e|| over the tail window) of the runs that did
# not fail, one per model, on a log axis. Failed runs (a non-finite or diverging
# trajectory) are counted in the legend and never enter the histogram.

# %%
fig, ax = plt.subplots(figsize=(7, 4))
for name, res in results.items():
    ub = res.ultimate_bound
    bins = np.geomspace(max(ub.min(), 1e-6), ub.max() * 1.01, 40) if ub.size else 10
    ax.hist(ub, bins=bins, histtype="step", lw=1.5, label=f"{name} ({res.failures} failed)")
ax.set_xscale("log")
ax.set_xlabel("ultimate bound (max ||e|| over the tail)")
ax.set_ylabel("runs")
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## 4. Failure fraction against the link failure rate
#
# The failure rate is swept with everything else fixed (random topology and weights);
# the recovery rate stays 1/s, so the fraction of time a link is down is about
# rate / (rate + 1). For each rate: the fraction of failed runs, and the probability that
# the bound exceeds twice the median bound of the no-failure study, with its
# Clopper-Pearson 95 % interval (`fj.exceedance`; failed runs count as exceeding).

# %%
base = results["random topology"]
threshold = 2.0 * base.quantile(0.5)
rows = []
for rate in RATES:
    unc = fj.Uncertainty(**weights, failure_rate=rate, recovery_rate=1.0)
    res = fj.run_study(
        system,
        params,
        runs=RUNS,
        seed=5,
        initial=initial,
        options=options,
        uncertainty=unc,
        devices=1,
    )
    ex = fj.exceedance(res, threshold)
    down = float(np.mean(res.metrics["link_down_fraction"]))
    rows.append(
        (
            rate,
            down,
            res.failures / res.runs,
            ex.probability,
            *ex.interval,
            res.quantile(0.5),
            res.quantile(0.95),
        )
    )
    print(
        f"rate {rate:5.2f}/s: links down {down:.1%}, failed {res.failures}/{res.runs}, "
        f"P(bound > {threshold:.3g}) = {ex.probability:.3f} [{ex.interval[0]:.3f}, "
        f"{ex.interval[1]:.3f}], median {res.quantile(0.5):.4g}"
    )
rows = np.asarray(rows)  # rate, down, failed, P, P_lo, P_hi, median, p95
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
ax1.plot(rows[:, 0], rows[:, 6], "o-", label="median")
ax1.plot(rows[:, 0], rows[:, 7], "s--", label="95 %")
ax1.set_xlabel("link failure rate (1/s)")
ax1.set_ylabel("ultimate bound")
ax1.legend()
yerr = [rows[:, 3] - rows[:, 4], rows[:, 5] - rows[:, 3]]
ax2.errorbar(
    rows[:, 0],
    rows[:, 3],
    yerr=yerr,
    fmt="o-",
    capsize=3,
    label=f"P(bound > {threshold:.3g}), 95 % CI",
)
ax2.plot(rows[:, 0], rows[:, 2], "x:", label="failed runs")
ax2.set_xlabel("link failure rate (1/s)")
ax2.set_ylabel("fraction of runs")
ax2.legend()
fig.tight_layout()

# %%
print(f"notebook ran in {time.perf_counter() - T_START:.1f} s")
