# Source of notebooks/03_gradient_tuning.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 03 · Tuning the design by gradient descent through the LMIs and the simulation
#
# Theorem 1 leaves the designer a handful of scalars: the coupling gain c, the
# Young's-inequality weight kappa, the observer scale p1 and the margin kappa1. The
# paper picks them by hand. Here we let a gradient method pick c and kappa, with the
# whole chain differentiated end to end:
#
#     (c, kappa, p1, kappa1)
#       -> LMIs (12)-(13) solved by Clarabel      -> K = -B^T W^-1 (10),  L = p1 M^-1 (BF)^T (11)
#       -> closed loop simulated over fixed runs   -> tail-window maximum of ||e|| per run
#       -> loss = mean over runs (+ a control-energy term)
#
# The LMI solutions are differentiated by the implicit function theorem on the
# optimality conditions of the (strictly convex) programs, and the simulation by JAX's
# forward mode through a fixed-step integrator. Before trusting such a gradient we
# check it against central finite differences; after tuning we compare the designs on
# fresh runs that the tuner never saw.
#
# At the default sizes the notebook runs in about a minute on a two-core CPU, much of
# it compiling the differentiated simulation once; `FORMJAX_NOTEBOOK_SMALL=1` shrinks
# every size.

# %% [markdown]
# **Float64**, turned on in the first code cell (formjax never does it for you): the
# finite-difference check below compares derivatives to about eight digits, which
# single precision cannot resolve.

# %%
import jax

jax.config.update("jax_enable_x64", True)  # float64 everywhere (formjax never sets it)

import os
import time

import matplotlib.pyplot as plt
import numpy as np

import formjax as fj
import formjax.plotting  # the figures (imports matplotlib; `import formjax` alone does not)

SMALL = os.environ.get("FORMJAX_NOTEBOOK_SMALL", "") not in ("", "0")
RUNS = 4 if SMALL else 16  # training runs (common random numbers)
HORIZON, TAIL = (4.0, 2.0) if SMALL else (60.0, 20.0)  # simulated time, tail window (s)
STEPS = 2 if SMALL else 10  # optimiser steps
HELDOUT = 16 if SMALL else 256  # fresh runs for the comparison
N_ALPHA = 2 if SMALL else 12  # decay rates tried by the gains certificate
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print(
    "small sizes" if SMALL else "default sizes",
    f"({RUNS} training runs, {HORIZON:g} s, {STEPS} steps)",
)

# %% [markdown]
# ## 1. The objective
#
# Notebook 01 showed that Theorem 1 cannot certify the plant's gamma = 0.03. The gains
# are therefore synthesised at a smaller *design* gamma (0.005, certifiable) and the
# plant is simulated at its own gamma = 0.03. The synthesis then serves as a smooth,
# low-dimensional parameterisation of (K, L), and every design the tuner accepts still
# carries a valid Theorem 1 certificate, but for gamma = 0.005 only.
#
# The loss for one design is the mean over the training runs of a *soft* tail maximum
# of ||e(t)|| (a log-mean-exp at temperature 1e-3, which is smooth where the hard
# maximum jumps between grid points), plus a small weight times the mean control
# energy, the integral of ||u(t)||^2. Why the energy term: on this example the ultimate
# bound barely depends on c and kappa within the certifiable region (it changes by
# well under one per cent), while the control energy changes several-fold. Without a
# price on effort the optimum is flat; with it, the tuner trades a little accuracy for
# much less effort. The weight 1e-8 makes the energy a few per cent of the loss at the
# start.
#
# The training runs are fixed (common random numbers, run i from `fold_in(key, i)`), so
# the loss is a deterministic function of the design.

# %%
ex = fj.paper_example()  # the plant: gamma = 0.03, the paper's Q
system = ex.system
options = fj.EngineOptions(horizon=HORIZON, tail=TAIL)
objective = fj.EmpiricalObjective(
    system, design_gamma=0.005, runs=RUNS, seed=0, options=options, energy_weight=1e-8
)
x0 = fj.DesignPoint(c=6.0, kappa=0.03, p1=400.0, kappa1=1e-2)
design0 = objective.design(x0)  # Theorem 1 in NumPy, with its independent certificate
print(f"start: {x0}")
print(
    f"  Theorem 1 at the design gamma 0.005: certificate ok = {design0.certificate.ok}, "
    f"K = {np.round(design0.K, 4).tolist()}, L = {np.round(design0.observer_gain, 4).tolist()}"
)
print(f"  Lemma 1 (paper's Q): c must exceed c_min = {objective.c_min:.4f}")

# %% [markdown]
# One call returns the loss, its gradient with respect to x = (c, kappa, p1, kappa1)
# and diagnostics. Forward mode pushes one tangent per scalar through the simulation, so
# we ask only for the two we tune (`indices=(0, 1)`: c and kappa; the other entries come
# back as NaN). The first call compiles the forward-mode derivative of the simulation;
# later calls at new designs, and the tuner below, reuse it.

# %%
x = x0.as_array()
t0 = time.perf_counter()
TUNED = (0, 1)  # indices of c and kappa in x
loss, grad, aux = objective.value_and_grad(x, "forward", indices=TUNED)
jax.block_until_ready(grad)
t_first = time.perf_counter() - t0
t0 = time.perf_counter()
jax.block_until_ready(objective.value_and_grad(x, "forward", indices=TUNED)[1])
t_again = time.perf_counter() - t0
print(f"first call {t_first:.1f} s (compiles), second call {t_again:.2f} s")
print(
    f"loss = {float(loss):.6g}: soft tail max {float(aux['soft_bound']):.6g} "
    f"(hard {float(aux['hard_bound']):.6g}) + 1e-8 x energy {float(aux['control_energy']):.4g}"
)
print(f"failed runs: {int(aux['failed'])}")
print("gradient d loss / d (c, kappa) =", np.asarray(grad)[:2])

# %% [markdown]
# ## 2. Gradient check
#
# Central differences, (f(x + h e_i) - f(x - h e_i)) / 2h with h = 1e-4 |x_i|, re-solve
# the LMIs and re-simulate at each perturbed design. They use the same compiled loss,
# so the comparison isolates the derivative: implicit differentiation of the SDPs and
# forward mode through the integrator on one side, plain re-evaluation on the other.
# With float64 and this step the difference quotient is good to about 1e-7 relative
# (truncation error O(h^2), round-off of order 1e-16 |L| / h). (The test suite checks
# the p1 derivative too, at several designs.)


# %%
def loss_at(y):
    return float(objective.value_and_grad(y, "forward", indices=TUNED)[0])


fd = []
for i in TUNED:
    h = 1e-4 * abs(x[i])
    up, down = x.copy(), x.copy()
    up[i] += h
    down[i] -= h
    fd.append((loss_at(up) - loss_at(down)) / (2 * h))
print(f"{'':6s} {'autodiff':>14s} {'central diff.':>14s} {'rel. error':>11s}")
for name, g, f in zip(("c", "kappa"), np.asarray(grad)[:2], fd, strict=True):
    print(f"{name:6s} {g:14.7e} {f:14.7e} {abs(g - f) / abs(f):11.2e}")

# %% [markdown]
# The derivatives agree. Since c and kappa differ in size by two orders of magnitude,
# their sensitivities compare better in relative terms, x_i dL/dx_i (the change of the
# loss for a 100 % change of x_i):

# %%
for name, xi, g in zip(("c", "kappa"), x[:2], np.asarray(grad)[:2], strict=True):
    print(f"{name:6s} x dL/dx = {xi * g:+.3e}")

# %% [markdown]
# Raising c raises the loss (a stiffer coupling costs control energy), raising kappa
# lowers it: the tuner will move them in those directions.
#
# ## 3. Tuning c and kappa
#
# `fj.tune` runs Adam on unconstrained coordinates z = (log(c - c_min), log kappa),
# so c stays above Lemma 1's bound and kappa positive. Every candidate step is checked
# before it is accepted: Theorem 1 is re-solved in NumPy with its independent
# certificate, and the loss and gradient must be finite. A candidate that fails is
# pulled back halfway (a backtrack), and a design is never accepted unchecked. p1 and
# kappa1 stay fixed.

# %%
t0 = time.perf_counter()
result = fj.tune(objective, x0, steps=STEPS, tuned=("c", "kappa"), learning_rate=0.1)
print(f"{STEPS} steps in {time.perf_counter() - t0:.1f} s; stopped: {result.stopped}")
print(
    f"{'step':>4s} {'loss':>12s} {'hard bound':>11s} {'energy':>10s} {'c':>8s} "
    f"{'kappa':>8s} {'backtracks':>10s}"
)
for h in result.history:
    print(
        f"{h['step']:4d} {h['loss']:12.7g} {h['hard_bound']:11.6g} "
        f"{h['control_energy']:10.4g} {h['c']:8.4f} {h['kappa']:8.4f} {h['backtracks']:10d}"
    )
print(
    "every accepted design certified at the design gamma:",
    all(h["certificate_ok"] for h in result.history if h.get("accepted", True)),
)
fig = fj.plotting.plot_tuning_history(result)

# %% [markdown]
# The tuner lowers c towards Lemma 1's bound and raises kappa: a larger kappa makes (12)
# ask for less, the synthesised K becomes gentler, and the control energy falls
# markedly, while the simulated ultimate bound grows by a fraction of a per cent. By
# step 10 the loss has levelled off; run longer, the tuner starts to pull candidate
# steps back, because the optimum sits near the edge of the region where (12)-(13) are
# feasible.
#
# ## 4. Held-out comparison
#
# A loss minimised on 16 runs could just fit those runs. We therefore compare the
# starting design, the tuned design and the paper's published gains on fresh runs
# (seed 1, never used in training), all simulated at the plant's gamma = 0.03 with the
# Monte Carlo engine. The three designs share one compiled program: the step size is
# fixed to the smallest that any of them needs for stability.

# %%
designs = {
    "start (Theorem 1)": design0.params(system, gamma=0.03),
    "tuned (Theorem 1)": result.best_design.params(system, gamma=0.03),
    "published (paper)": ex.params,
}
# at small sizes (a smoke run) RK4's stability rule sets the step, without the accuracy
# pilot; at default sizes the engine picks the step that meets its accuracy target
STEP = {"integrator": "rk4", "step": "stability"} if SMALL else {}
base = fj.EngineOptions(horizon=HORIZON, tail=TAIL, **STEP)
dt = min(base.resolve(system, p).dt for p in designs.values())
held = {}
t0 = time.perf_counter()
for name, p in designs.items():
    held[name] = fj.run_study(
        system, p, runs=HELDOUT, seed=1, options=fj.EngineOptions(horizon=HORIZON, tail=TAIL, dt=dt, **STEP)
    )
print(f"{HELDOUT} held-out runs per design in {time.perf_counter() - t0:.1f} s (dt = {dt:g} s)")
print(
    f"{'design':20s} {'failed':>6s} {'bound mean':>11s} {'p95':>9s} {'max':>9s} "
    f"{'energy mean':>12s}"
)
for name, st in held.items():
    m = st.summary["metrics"]
    print(
        f"{name:20s} {st.summary['failures']:6d} {m['ultimate_bound']['mean']:11.5g} "
        f"{m['ultimate_bound']['p95']:9.5g} {m['ultimate_bound']['max']:9.5g} "
        f"{m['control_energy']['mean']:12.5g}"
    )
m0 = held["start (Theorem 1)"].summary["metrics"]
m1 = held["tuned (Theorem 1)"].summary["metrics"]
d_bound = m1["ultimate_bound"]["mean"] / m0["ultimate_bound"]["mean"] - 1
d_energy = m1["control_energy"]["mean"] / m0["control_energy"]["mean"] - 1
print(
    f"tuned vs start on held-out runs: mean bound {100 * d_bound:+.2f} %, "
    f"mean energy {100 * d_energy:+.1f} %"
)

# %% [markdown]
# The held-out numbers repeat what training showed, so the tuner did not fit the
# training runs: the tuned design needs less than half the control energy of the
# starting design for an ultimate bound that is larger by well under one per cent.
# Against the paper's published gains, it spends about the same energy and holds the
# formation some 13 % tighter.
#
# **What is certified?** The Theorem 1 certificates of these designs hold for
# gamma = 0.005, not for the plant. For the plant, the fixed-gain certificate of
# notebook 01 (`fj.gains_certificate`, an S-procedure on the stacked error system) can
# be asked about the tuned gains at gamma = 0.03 directly.

# %%
for name in ("tuned (Theorem 1)", "published (paper)"):
    p = designs[name]
    cert = fj.gains_certificate(
        system,
        float(p.c),
        np.asarray(p.K),
        np.asarray(p.observer_gain),
        gamma=0.03,
        n_alpha=N_ALPHA,
    )
    observed = held[name].summary["metrics"]["ultimate_bound"]["max"]
    print(
        f"{name:20s} certificate at gamma 0.03: {cert.ok}; certified limsup ||e|| <= "
        f"{cert.e_bound:.4g}, largest held-out bound {observed:.4g}"
    )

# %% [markdown]
# The figure sums up the tuning: the loss along the iterations, and on the held-out
# runs the distribution of the ultimate bound and of the control energy for the three
# designs.

# %% tags=["readme-figure"]
fig, axes = plt.subplots(1, 3, figsize=(15, 4.3), layout="constrained")
steps = [h["step"] for h in result.history]
axes[0].plot(steps, [h["loss"] for h in result.history], "o-", ms=4, label="loss")
axes[0].plot(
    steps, [h["soft_bound"] for h in result.history], "s--", ms=3, label="soft tail max (mean)"
)
axes[0].set_xlabel("step")
axes[0].set_ylabel("training loss")
axes[0].set_title(f"Adam on (c, kappa), {RUNS} training runs")
axes[0].legend(fontsize=9)
for name, st in held.items():
    ok = ~np.asarray(st.metrics["failed"], bool)
    for ax, col in ((axes[1], "ultimate_bound"), (axes[2], "control_energy")):
        v = np.sort(np.asarray(st.metrics[col])[ok])
        ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=name)
axes[1].set_xlabel("ultimate bound  max $\\|e(t)\\|$ over the tail window")
axes[2].set_xlabel("control energy  $\\int \\|u\\|^2 dt$")
axes[2].set_xscale("log")
for ax in axes[1:]:
    ax.set_ylabel("fraction of held-out runs")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=9)
axes[1].set_title(f"{HELDOUT} held-out runs, gamma = 0.03")
axes[2].set_title("control effort on the same runs")
plt.show()

# %% [markdown]
# ## What this notebook showed
#
# * The loss (soft tail maximum of the simulated error, plus control energy) is
#   differentiable with respect to the design scalars through the LMI solutions and
#   the simulation, and its gradient agrees with central finite differences.
# * Adam on (c, kappa), with every step re-certified, moves towards a smaller c and a
#   larger kappa and stops near the edge of the LMI-feasible region.
# * On fresh runs the tuned design keeps the ultimate bound nearly unchanged and needs
#   less than half the control energy of the start; at the energy of the published
#   gains it holds the formation tighter than they do.
# * Its Theorem 1 certificate covers only the design gamma, but the fixed-gain
#   certificate proves an ultimate bound for it at the plant's gamma = 0.03.

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.1f} s")
