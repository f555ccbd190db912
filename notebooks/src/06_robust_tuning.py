# Source of notebooks/06_robust_tuning.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 06 · Robust tuning: gains chosen for the worst runs of an uncertain study
#
# Notebook 03 tuned the design on the nominal loop. Here the loss is a *risk* of the
# per-run soft ultimate bound over runs drawn from the study's own uncertainty: link
# failures (each edge fails at 0.2 per second and recovers at 1.0 per second) and a fresh
# random 6-follower digraph per run. The same runs are simulated at every step (common
# random numbers), so the gradient is pathwise; a held-out set with other keys checks
# the result. The loss is the smooth CVaR (docs/theory.md, section 7b); the mean control
# energy may not exceed the starting gains' (a constraint, checked at every step).
#
# The gain shapes (K0, L0) stay the published ones; c and an observer scale s
# (observer gain s L0) are tuned. Each iterate's S-procedure certificate on the nominal
# graph can be requested (`certify_every`); here only the final design is checked,
# since every certificate is a sequence of SDPs.
#
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size (the test suite runs it that way): the
# ring then has three followers, whose certificate is a far smaller SDP.

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import os

import matplotlib.pyplot as plt
import numpy as np

from formjax import InitialConditions, RandomDigraph, Uncertainty, paper_example
from formjax.dynamics import FormationSystem
from formjax.engine import EngineOptions
from formjax.examples import paper_formation
from formjax.graph import Graph
from formjax.plotting.tuning import plot_risk_comparison
from formjax.scenario import load_scenario
from formjax.tuning import GainScaleObjective, evaluate_designs, tune_gains

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL") == "1"
N = 3 if SMALL else 6  # followers
RUNS, STEPS, HELDOUT = (4, 1, 16) if SMALL else (64, 15, 1000)
OPTIONS = EngineOptions(horizon=4.0, tail=2.0) if SMALL else EngineOptions(horizon=40.0, tail=10.0)

# %% [markdown]
# ## The paper's agents on 6 followers, a random digraph per run, failing links
#
# The nominal graph (for Lemma 1 and the certificate) is a ring fed by the leader at
# followers 1 and 4; each run replaces it by an Erdős–Rényi digraph with mean in-degree 2
# (redrawn until it has a spanning tree rooted at the leader), whose links then fail and
# recover.

# %%
base = paper_example()
adj = np.zeros((N + 1, N + 1))
for i in range(1, N + 1):
    adj[i, N if i == 1 else i - 1] = 1.0
adj[1, 0] = adj[1 + N // 2, 0] = 1.0
system = FormationSystem(base.system.model, Graph(adj), paper_formation(N))
start = system.make_params(float(base.params.c), base.params.K, base.params.observer_gain)
initial = InitialConditions(graphs=RandomDigraph(N, mean_in_degree=2.0))
links = Uncertainty(failure_rate=0.2, recovery_rate=1.0)


def robust_tune(system, start, initial, uncertainty, alpha=0.9):
    """Tune (c, s) from the start's gains on the CVaR, energy at most the start's."""
    K0, L0 = np.asarray(start.K), np.asarray(start.observer_gain)
    study = dict(runs=RUNS, seed=0, initial=initial, uncertainty=uncertainty, options=OPTIONS)
    obj = GainScaleObjective(system, K0, L0, statistic="cvar", alpha=alpha, **study)
    x0 = np.array([float(start.c), 1.0])
    obj.effort_budget = float(obj.value_and_grad(x0)[2]["control_energy"])
    res = tune_gains(obj, x0, steps=STEPS, learning_rate=0.05, certify_every=0)
    b = res["best"]
    tuned = system.make_params(b["c"], K0, b["observer_scale"] * L0, gamma=start.gamma)
    return obj, res, tuned


obj, res, tuned = robust_tune(system, start, initial, links)
for h in res["history"]:
    print(
        f"step {h['step']:2d}  CVaR loss {h['loss']:.5g}  c {h['c']:.4g}  "
        f"s {h['observer_scale']:.4g}  energy {h['control_energy']:.5g}"
    )
print("final design certified (S-procedure, nominal graph):", res["best_certified"])

# %% [markdown]
# The held-out check: the starting (published) gains and the tuned ones on the same fresh
# uncertain runs, with the CVaR's bootstrap interval and the exceedance probability of
# the start's held-out median with its Clopper-Pearson interval.

# %% tags=["readme-figure"]
pre = evaluate_designs(
    system,
    {"start": start},
    runs=HELDOUT,
    seed=7,
    initial=initial,
    uncertainty=links,
    options=OPTIONS,
    alpha=0.9,
)
held = evaluate_designs(
    system,
    {"start": start, "robust-tuned": tuned},
    runs=HELDOUT,
    seed=1,
    initial=initial,
    uncertainty=links,
    options=OPTIONS,
    alpha=0.9,
    threshold=pre.stats["start"]["p50"],
)
for name in held.names:
    s = held.stats[name]
    print(
        f"{name:13s} CVaR_0.9 {s['cvar']:.4g} [{s['cvar_lo']:.4g}, {s['cvar_hi']:.4g}]  "
        f"energy {s['control_energy']:.4g}  failed {s['failed']}"
    )
fig = plot_risk_comparison(held)
plt.show()

# %% [markdown]
# ## A system of your own kind: the double integrator scenario
#
# The scenario library's three double integrators, with the same link-failure model on
# their own graph.

# %%
sc = load_scenario(
    os.path.join(
        os.path.dirname(__import__("formjax").__file__), "scenarios", "double_integrator.toml"
    )
)
obj2, res2, tuned2 = robust_tune(sc.system, sc.params, sc.initial, links)
held2 = evaluate_designs(
    sc.system,
    {"start": sc.params, "robust-tuned": tuned2},
    runs=HELDOUT,
    seed=1,
    initial=sc.initial,
    uncertainty=links,
    options=OPTIONS,
    alpha=0.9,
)
for name in held2.names:
    s = held2.stats[name]
    print(
        f"{name:13s} CVaR_0.9 {s['cvar']:.4g} [{s['cvar_lo']:.4g}, {s['cvar_hi']:.4g}]  "
        f"energy {s['control_energy']:.4g}  failed {s['failed']}"
    )
fig = plot_risk_comparison(held2)
plt.show()
