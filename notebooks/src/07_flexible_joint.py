# Source of notebooks/07_flexible_joint.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 07 · A flexible-joint robot arm: certified gains by continuation, then a study
#
# Five flexible-joint arms (a motor driving a link through an elastic joint) follow a
# leader arm on a directed ring, each pushed by an unknown 1 rad/s torque disturbance.
# Gravity acts on the link through `-3.33 sin(link angle)`: a Lipschitz nonlinearity
# that is not elementwise and not small. This notebook walks through the packaged
# scenario `flexible_joint`: what it contains, how `formjax.design` finds certified
# gains by walking gamma up, what the certificate says, and how the formation behaves
# under link failures and plant error.
#
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size (the test suite runs it that way): the
# ring then has two followers, the studies a handful of short runs.

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import os
import time

import matplotlib.pyplot as plt
import numpy as np

import formjax as fj

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
RUNS = 4 if SMALL else 500  # runs per study
HORIZON, TAIL = (2.0, 1.0) if SMALL else (30.0, 10.0)  # simulated time, tail window (s)
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print("small sizes" if SMALL else "default sizes", f"({RUNS} runs per study, {HORIZON:g} s)")

# %% [markdown]
# ## 1. The scenario
#
# Per arm, `x = [motor angle, motor rate, link angle, link rate]` and
#
#     x' = A x + B u + gamma [0, 0, 0, -sin x_3] + B F w,    w' = S w,    gamma = 3.33.
#
# The gravity term is the entry point `formjax.nonlinearities:flexible_joint_gravity`
# (Lipschitz constant 1), scaled by `gamma`. The formation is a fan: follower i holds
# its arm 0.2 i rad from the leader's, at rest. Remark 3 of the paper asks that a
# formation be reachable by the input: for constant offsets that means zero rates and
# motor angle = link angle (an unloaded spring), which is what the file sets. The file's
# gains are a Riccati (LQR) baseline: a stable loop, with no certificate at gamma = 3.33.

# %%
sc = fj.load_scenario("flexible_joint")  # the packaged file, by name
if SMALL:  # two followers on the ring: the same arm, a smaller LMI
    sc = sc.with_values(
        {
            "graph.adjacency": [[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
            "formation.offsets": [[0.2, 0.0, 0.2, 0.0], [0.4, 0.0, 0.4, 0.0]],
        }
    )
system, gamma = sc.system, float(sc.params.gamma)
print("\n".join(sc.describe()))
start = (float(sc.params.c), sc.params.K, sc.params.observer_gain)

# %% [markdown]
# ## 2. Design by continuation
#
# `design(system, "s-procedure", gamma=3.33)` starts from the file's gains, finds the
# largest gamma they certify (the S-procedure certificate of the stacked error system
# (14)/(16), one Lipschitz multiplier per follower), and walks gamma up: at each stage
# it re-designs (c K, L) and the Lyapunov matrix by alternating LMIs, and accepts the
# stage only when the new gains are certified from scratch and re-checked in NumPy.
# A failed stage halves the step, so the walk ends at the target or at the largest gamma
# it can certify, to the tolerance `gamma_rtol`, with the reason it stopped.

# %%
t0 = time.perf_counter()
des = fj.design(
    system, "s-procedure", gamma=gamma, start=start, gamma_rtol=0.1 if SMALL else 0.02,
    max_stages=2 if SMALL else 40, polish=not SMALL, iterations=4,
)  # fmt: skip
walk = des.details
print(walk.summary())
print(f"({time.perf_counter() - t0:.1f} s)")
for st in walk.stages:
    bound = f"{st['e_bound']:.4g}" if st["accepted"] else "-"
    print(f"  gamma {st['gamma']:.4g}  {st['how']:17s} certified bound {bound}")
fig = walk.plot()

# %% [markdown]
# ## 3. The certificate
#
# The design's certificate holds at `des.gamma` (the target when it was reached, else
# the largest gamma certified). It is a Lyapunov function `V = z^T P z` with
# `V' <= -alpha V + sigma ||d||^2` along every trajectory whose nonlinearity has
# Lipschitz constant at most `des.gamma`, hence `limsup ||e|| <= sqrt(sigma / alpha) sup||d||`.
# Its S-procedure matrix is rebuilt here from the gains and (P, tau, sigma, alpha) and
# its eigenvalues recomputed in NumPy. (At the very edge of certifiability a fresh
# `fj.gains_certificate` search may miss it: the feasible alphas shrink to zero there.)

# %%
from formjax.certificates import gain_blocks, verify_sprocedure

cert = des.certificate
blocks = gain_blocks(system, des.c, des.K, des.observer_gain)
ok, lmi_eig, e_factor, _, _ = verify_sprocedure(
    *blocks, cert.P, cert.tau, cert.sigma, cert.alpha, des.gamma, system.dims[1]
)
print(f"certified at gamma = {des.gamma:.4g}: {ok} (LMI largest eigenvalue {lmi_eig:.2e} < 0)")
print(f"decay rate alpha = {cert.alpha:.3g} /s, limsup ||e|| <= {des.e_bound:.4g}")
print("c K =", np.round(des.c * des.K, 3), "  L^T =", np.round(des.observer_gain.T, 3))

# %% [markdown]
# ## 4. A study under link failures and plant error
#
# The designed gains fly the plant at its own gamma (3.33) under three models: nominal,
# links that fail at 0.2/s and recover at 1/s, and a plant error (A and B perturbed by
# 5 % Gaussian entries, a fresh draw per run). Failed runs are counted, never averaged.

# %%
params = des.params(system, gamma=gamma)
options = fj.EngineOptions(horizon=HORIZON, tail=TAIL, check_dt=not SMALL)
MODELS = {
    "nominal": None,
    "link failures": fj.Uncertainty(failure_rate=0.2, recovery_rate=1.0),
    "plant error 5 %": fj.Uncertainty(A_scale=0.05, B_scale=0.05),
}
results = {}
for name, unc in MODELS.items():
    kw = {} if unc is None else {"uncertainty": unc}
    res = fj.run_study(
        system, params, runs=RUNS, seed=7, initial=sc.initial, options=options, devices=1, **kw
    )
    results[name] = res
    ub = res.ultimate_bound
    print(
        f"{name:16s} failed {res.failures}/{res.runs}; tail max ||e||: median "
        f"{np.median(ub):.4g}, max {ub.max():.4g}, spread {ub.max() - ub.min():.2g}"
    )

# %%
fig, ax = plt.subplots(figsize=(6.5, 3.8))
for name, res in results.items():
    ub = res.ultimate_bound
    ax.plot(np.sort(ub), np.linspace(0, 1, ub.size), label=f"{name} ({res.failures} failed)")
if des.gamma >= gamma:
    ax.axvline(des.e_bound, color="k", ls="--", label="certified bound")
ax.set_xscale("log")
ax.set_xlabel("tail max ||e|| per run")
ax.set_ylabel("fraction of runs")
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## 5. What the numbers mean
#
# - **The certified gamma.** If the walk reached 3.33, the bound of section 3 holds for
#   every run of the nominal plant, whatever the initial state or disturbance phase. If
#   it stopped below, the certificate covers only plants whose nonlinearity is at most
#   that Lipschitz constant; the arm at 3.33 is then simulated, not proven, and the
#   reason printed in section 2 names the LMI that failed at the next gamma and by how
#   much. The S-procedure is a sufficient condition: a stop is a limit of this proof,
#   not a proof that no gains exist.
# - **The nominal study.** The tail maximum is nearly one number over the runs: the
#   error forgets its initial state and the disturbance's phase within the tail, so the
#   spread is numerical. Its distance below the certified bound is the bound's
#   conservatism.
# - **Link failures and plant error** are what moves the distribution: they are not
#   covered by the certificate (it assumes the nominal graph and plant), so their
#   failure counts and upper quantiles are the robustness evidence.

# %%
print(f"notebook wall time {time.perf_counter() - T_START:.1f} s")
