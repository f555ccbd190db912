# Source of notebooks/01_paper_example.ipynb (build with: python notebooks/_build.py)

# %% [markdown]
# # 01 · The paper's example, reproduced and checked
#
# Wang, Zuo, Gong et al. (*Sci China Inf Sci* 2017, 60(7):070202) design a formation
# controller for N agents with Lipschitz nonlinear dynamics, each hit by its own
# sinusoidal disturbance, and a disturbance observer that estimates and cancels it.
# Their Section 5 runs the design on four followers and one leader. This notebook
# rebuilds that example with formjax and goes one step further than the paper: it asks
# what Theorem 1 actually *proves* about the example.
#
# The story in five parts:
#
# 1. the communication graph and Lemma 1 (and a discrepancy in the printed numbers);
# 2. the published gains and the linear part of the closed loop;
# 3. one simulation and the equivalents of the paper's Figs. 2-6;
# 4. Theorem 1 at the paper's own gamma = 0.03: the LMIs have no solution;
# 5. what *can* be certified: the largest certifiable gamma, and a sharper certificate
#    for the published gains themselves.
#
# Everything here uses the public API (`import formjax as fj`). The default sizes run
# in well under two minutes on a laptop CPU; setting the environment variable
# `FORMJAX_NOTEBOOK_SMALL=1` shrinks every size (the test suite does this).

# %% [markdown]
# **Float64.** formjax never changes JAX's global configuration. The error of the
# closed loop settles around 1e-2 while the initial state is of size 20 and the
# observer's estimation error starts in the thousands, so single precision would blur
# exactly the numbers we care about. The first code cell therefore turns on 64-bit
# floats, before any JAX array is created.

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
HORIZON = 30.0 if SMALL else 80.0  # simulated seconds; the slow observer modes need >= 60
TAIL = 10.0 if SMALL else 20.0  # window at the end over which max ||e|| is read
SAVE_DT = 0.05 if SMALL else 0.01  # spacing of the saved time grid
GRID = (6, 7) if SMALL else (26, 31)  # (kappa, p1) points of the feasibility map
N_ALPHA = 2 if SMALL else 12  # decay rates tried by the gains certificate
T_START = time.perf_counter()
print(f"formjax {fj.__version__}, jax {jax.__version__}, float64: {jax.config.jax_enable_x64}")
print("small sizes" if SMALL else "default sizes", f"(horizon {HORIZON:g} s)")

# %% [markdown]
# ## 1. The example, the graph and Lemma 1
#
# Each agent has state x_i in R^2 and obeys
# x_i' = A x_i + B u_i + phi(x_i) + B F w_i (Eq. (1)) with
# phi(x) = gamma [sin x_1; sin x_2], and its disturbance w_i' = S w_i (Eq. (2)) is a
# sinusoid of frequency 0.1 rad/s with unknown amplitude and phase. The followers must
# hold the offsets d_i(t) of a ring that rotates around the leader.
#
# `fj.paper_example()` builds all of it. The printed paper is garbled in places (see
# `docs/theory.md`, Section 8); those places are options: A's second row (`a_row2`),
# gamma (0.03 in the text, 0.05 in two figure captions) and the choice of Lemma 1's Q
# (`q_choice`). We use the defaults: A = [[-1, 1], [0, 0]], gamma = 0.03, and the paper's Q.

# %%
ex = fj.paper_example()
system, params = ex.system, ex.params
print("options:", ex.options)
print("A =", np.asarray(system.A).tolist(), " B =", np.asarray(system.B).ravel().tolist())
print("F =", np.asarray(system.F).tolist(), " S =", np.asarray(system.S).tolist())
graph = fj.paper_graph()
print("adjacency (row i = what agent i hears, agent 0 = leader):")
print(graph.adjacency.astype(int))
print("L1 =")
print(graph.L1.astype(int))
print("eig(L1) =", np.round(np.linalg.eigvals(graph.L1), 4))

# %% [markdown]
# Followers 1 and 4 hear the leader; every follower is reached from the leader along
# directed edges (Assumption 4), so L1 is a nonsingular M-matrix and its eigenvalues
# have positive real parts.
#
# **Lemma 1** supplies a positive diagonal Q with Q L1 + L1^T Q >= p0 I, and the proof
# of Theorem 1 needs the coupling gain c >= 2 q_max / p0. The lemma's own construction
# is Q = diag(q) with q = (L1^T)^{-1} 1. The numbers printed in Section 5
# (Q = diag(0.3846, 0.3571, 0.5556, 0.7143), p0 = 0.2573, c >= 5.5523) come out only
# with the *reciprocal* choice Q = diag(1/q). Both choices happen to work on this graph;
# they give different bounds on c. formjax offers both (`"paper"` and `"lemma"`), plus
# the Q that minimises the bound on c (`fj.optimized_q`, an SDP), and says which one a
# result used.

# %%
choices = {
    "paper: Q = diag(1/q)": fj.lemma1(graph.L1, "paper"),
    "lemma: Q = diag(q)": fj.lemma1(graph.L1, "lemma"),
    "optimized Q": fj.optimized_q(graph.L1),
}
print(f"{'choice':22s} {'diag(Q)':34s} {'p0':>8s} {'q_max/q_min':>11s} {'c_min':>8s}")
for name, lem in choices.items():
    q = ", ".join(f"{v:.4f}" for v in lem.q)
    print(f"{name:22s} ({q})  {lem.p0:8.4f} {lem.q_max / lem.q_min:11.3f} {lem.c_min:8.4f}")
print("q = (L1^T)^-1 1 =", np.linalg.solve(graph.L1.T, np.ones(4)))
print("the paper prints Q = diag(0.3846, 0.3571, 0.5556, 0.7143), p0 = 0.2573, c >= 5.5523")

# %% [markdown]
# The paper's row reproduces the printed Q and p0 to all printed digits. The bound
# 5.5530 differs from the printed 5.5523 in the fourth decimal, as the printed value
# follows from the rounded Q and p0 (2 x 0.7143 / 0.2573 = 5.5523). With either Q the
# paper's c = 6 satisfies the bound; the lemma's own Q would allow c down to 3.01.

# %% [markdown]
# ## 2. The published gains and the linear closed loop
#
# The paper's gains are c = 6, K = [0.0333, -0.6113] and the observer gain
# L = [[0, 21.6926], [0, 1.6114]] (formjax calls it `observer_gain`, to keep it apart
# from the Laplacian). Subtracting the leader, the formation error e_i = x_i - d_i - x_0
# and the estimation error w_til_i = w_hat_i - w_i obey Eqs. (14) and (16): a linear
# system plus the Lipschitz term. `fj.error_system_matrix` gives its linear part; its
# eigenvalues tell how fast errors die out before any nonlinearity acts.

# %%
print("c =", float(params.c), " K =", np.asarray(params.K).tolist())
print("observer gain L =", np.asarray(params.observer_gain).tolist())
Acl = np.asarray(fj.error_system_matrix(system, params))
eig = np.linalg.eigvals(Acl)
slow = eig[np.argmax(eig.real)]
print(
    f"error system (14)/(16): {Acl.shape[0]} states, eigenvalues with real parts from "
    f"{eig.real.min():.4g} to {eig.real.max():.4g}"
)
print(f"slowest mode {slow:.4g}: time constant {-1 / slow.real:.3g} s")

# %% [markdown]
# The linear part is stable, with a wide spread: the fastest mode decays in about
# 1/58 s, the slowest in about 11.6 s. The slow modes belong to the observer (one per
# follower, from S - lambda L B F with lambda an eigenvalue of L1): the estimate of a
# 0.1 rad/s disturbance converges slowly, so the formation error reaches its final size
# only after about a minute. That is why the simulation below runs for 80 s and reads
# the ultimate bound from the last 20 s.

# %% [markdown]
# ## 3. One simulation: Figs. 2-6
#
# The initial positions are uniform in [-20, 20]^2, the leader starts at the origin
# (it stays there: phi(0) = 0 and u_0 = 0), each follower gets its own disturbance
# (amplitude 0.5-1.5, random phase), and the observers start at eta_i(0) = 0.
# `fj.sample_run(key, i, ...)` draws run i from `fold_in(key, i)`, so every run of a
# Monte Carlo study can be reproduced on its own. `fj.simulate` integrates the closed
# loop with diffrax (Tsit5, rtol = atol = 1e-8) and never raises from inside the
# solver: a failure shows up in `traj.status`.

# %%
y0 = fj.sample_run(jax.random.PRNGKey(0), 0, system, ex.initial)
n_save = round(HORIZON / SAVE_DT) + 1
t0 = time.perf_counter()
traj = fj.simulate(system, params, y0, HORIZON, n_save=n_save)
jax.block_until_ready(traj.ys)
print(
    f"simulated {HORIZON:g} s in {time.perf_counter() - t0:.1f} s (including compilation); "
    f"status: {traj.message}, {int(traj.num_steps)} solver steps"
)
e_norm = np.asarray(traj.error_norm)
tail_max = float(traj.tail_max(TAIL))
print(
    f"||e(0)|| = {e_norm[0]:.4g},  ||e(T)|| = {e_norm[-1]:.4g},  "
    f"max ||e|| over the last {TAIL:g} s = {tail_max:.4g}"
)
print(f"||w_hat(0) - w(0)|| = {float(traj.observer_error_norm[0]):.4g}")

# %% [markdown]
# **Fig. 2**, the paths in the x_1-x_2 plane: the followers leave their random starts
# and settle on the ring around the leader (right panel: the second half of the first
# 20 s, once the formation has formed).

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), layout="constrained")
fj.plotting.plot_trajectories(traj, t_max=20.0, ax=axes[0])
fj.plotting.plot_trajectories(
    traj, t_min=10.0, t_max=20.0, ax=axes[1], title="Steady formation, t = 10 to 20 s"
)
fig.suptitle("Fig. 2: trajectories (gamma = 0.03, published gains)")
plt.show()

# %% [markdown]
# **Fig. 3**, snapshots: the followers (filled, numbered) and their desired positions
# x_0 + d_i (hollow). After a few seconds each filled dot sits in its circle and the
# square of four followers rotates about the leader.

# %%
fig = fj.plotting.plot_snapshots(traj, (0.0, 5.0, 10.0, 15.0, 20.0))
fig.suptitle("Fig. 3: formation snapshots")
plt.show()

# %% [markdown]
# **Figs. 4 and 5**, the formation errors of the two state components, over 20 s and
# zoomed to the first 5 s. The large initial errors vanish within a few seconds; what
# is left is small and decays with the slow observer modes.

# %%
fig = fj.plotting.plot_formation_errors(traj, 0, t_max=20.0, zoom=5.0)
fig.suptitle("Fig. 4: formation errors of state 1")
fig = fj.plotting.plot_formation_errors(traj, 1, t_max=20.0, zoom=5.0)
fig.suptitle("Fig. 5: formation errors of state 2")
plt.show()

# %% [markdown]
# **Fig. 6**, the disturbance-estimation errors w_hat_i - w_i. They start in the
# hundreds (the paper's Fig. 6 peaks near 3000; the size depends on the random initial
# state), because the estimate w_hat_i = eta_i + L z_i contains the large initial
# disagreement z_i(0) through the observer gain (L has entries near 22).
# The lower row zooms in from t = 1 s: the decay from there on is the slow observer
# mode.

# %%
fig = fj.plotting.plot_observer_errors(traj, t_max=20.0)
fig.suptitle("Fig. 6: disturbance-estimation errors")
plt.show()

# %% [markdown]
# ## 4. Theorem 1 at the paper's gamma: no certificate
#
# Theorem 1 turns the design into two linear matrix inequalities, (12) in W (giving
# K = -B^T W^{-1}, Eq. (10)) and (13) in M (giving L = p1 M^{-1} (B F)^T, Eq. (11)),
# for chosen scalars kappa > 0, p1 > 0 and a margin kappa1 > 0. If both hold, the
# formation error is uniformly ultimately bounded with an explicit bound.
#
# The paper does not report solving them for its example, and with gamma = 0.03 and
# c = 6 they cannot be solved. `fj.synthesize` says so with the reason: (12) needs p1
# small (its necessary condition 2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) < 1 caps p1
# near 35), while (13) needs r2 > r3, which with these numbers needs p1 of a few
# hundred.

# %%
try:
    fj.synthesize(system, c=6.0, kappa=0.03, p1=100.0, kappa1=1e-3)
except fj.InfeasibleLMIError as err:
    print(str(err))

# %% [markdown]
# One (kappa, p1) pair proves nothing about the others, so we map the margins of both
# LMIs over a grid (the margin is the largest t with LMI <= -t I; positive means
# feasible). The two LMIs share no matrix variable, so "jointly feasible" simply means
# both margins are positive at the same (kappa, p1).

# %%
fmap = fj.feasibility_map(
    system, c=6.0, kappa=np.logspace(-4, 1, GRID[0]), p1=np.logspace(-2, 4, GRID[1])
)
print(
    f"grid {fmap.kappa.size} x {fmap.p1.size}: (12) feasible at "
    f"{int((fmap.margin12 > 0).sum())} points, (13) at {int((fmap.margin13 > 0).sum())}, "
    f"both at {int(fmap.feasible.sum())}"
)
fig = fj.plotting.plot_feasibility_map(fmap)

# %% [markdown]
# The regions do not meet: (12) lives at small p1, (13) at large p1. The grid alone
# would not settle it, but `fj.largest_certifiable_gamma` does, without a grid in p1 or
# gamma: for fixed kappa, (12) holds iff a scalar combining gamma and p1 stays below a
# threshold that is itself an SDP, and (13) holds iff p1 exceeds another SDP's value.
# The largest certifiable gamma is then a one-dimensional maximisation over kappa.

# %%
limits = {name: fj.largest_certifiable_gamma(system, c=6.0, q=lem) for name, lem in choices.items()}
for name, lim in limits.items():
    print(
        f"{name:22s} largest certifiable gamma = {lim.gamma_max:.5f} "
        f"(kappa = {lim.kappa:.4g}, p1 = {lim.p1:.4g})"
    )
fig = fj.plotting.plot_gamma_profile(limits["paper: Q = diag(1/q)"])

# %% [markdown]
# With the paper's Q (and equally with the lemma's, which has the same ratio
# q_max/q_min = 2) Theorem 1 certifies the example only for gamma up to about 0.0105,
# a third of the 0.03 used in the text; an optimised Q stretches it to about 0.023,
# still short. The theorem does not certify its own example. The published gains
# stabilise the loop anyway (Section 3): a sufficient condition that fails says nothing
# about the system.
#
# Where it does apply, the bound is loose. At gamma = 0.005 the best design that
# formjax finds (`fj.best_design`, which searches kappa, p1 and kappa1 for the smallest
# certified bound) certifies limsup ||e|| below a number of order 50, while its
# simulated error settles about four orders of magnitude lower.

# %%
ex005 = fj.paper_example(gamma=0.005)
design = fj.best_design(ex005.system, gamma=0.005, max_evals=10 if SMALL else 300)
sc = design.scalars
print(
    f"best Theorem 1 design at gamma = 0.005: kappa = {sc.kappa:.4g}, p1 = {sc.p1:.4g}, "
    f"kappa1 = {sc.kappa1:.4g}; certificate ok: {design.certificate.ok}"
)
print("K =", np.round(design.K, 4).tolist(), " L =", np.round(design.observer_gain, 4).tolist())
p005 = design.params(ex005.system)
traj005 = fj.simulate(ex005.system, p005, y0, HORIZON, n_save=n_save)
print(
    f"certified limsup ||e|| <= {design.bound.e_bound:.4g};  simulated max ||e|| over the "
    f"last {TAIL:g} s: {float(traj005.tail_max(TAIL)):.4g} ({traj005.message}); ratio "
    f"{design.bound.e_bound / float(traj005.tail_max(TAIL)):.3g}"
)

# %% [markdown]
# ## 5. A certificate for the published gains
#
# Theorem 1 is a *synthesis* result: it certifies the gains it produces. For gains that
# are already fixed, a sharper proof is available. `fj.gains_certificate` works on the
# stacked error system z = (e, w_til), z' = Acl z + G eps, and looks for one quadratic
# Lyapunov function V = z^T P z and a multiplier per follower for the Lipschitz bound
# ||eps_i|| <= gamma ||e_i + d_i|| (an S-procedure). If the resulting LMI holds, then
# V' <= -alpha V + sigma ||d||^2, which gives a decay rate alpha and
# limsup ||e|| <= sqrt(sigma / alpha) eps0 with eps0 = sup ||d(t)|| = 2 sqrt(3).
# Every number it reports is re-checked in NumPy, not taken from the solver.

# %%
K_pub, L_pub = np.asarray(params.K), np.asarray(params.observer_gain)
cert = fj.gains_certificate(system, 6.0, K_pub, L_pub, n_alpha=N_ALPHA)
print(f"published gains, gamma = 0.03: certificate found: {cert.ok}")
print(
    f"  certified decay rate alpha = {cert.decay_rate:.4g}  (||z|| ~ exp(-alpha t / 2); "
    f"the slowest linear mode has rate {-2 * eig.real.max():.4g} in these units)"
)
print(f"  certified limsup ||e|| <= {cert.e_bound:.4g}   (eps0 = {cert.eps0:.4g})")
print(
    f"  simulated max ||e|| over the last {TAIL:g} s = {tail_max:.4g}  "
    f"(ratio {cert.e_bound / tail_max:.1f})"
)
print(f"  S-procedure LMI max eigenvalue (NumPy) = {cert.lmi_max_eig:.3g} (< 0 required)")
cert05 = fj.gains_certificate(system, 6.0, K_pub, L_pub, gamma=0.05, n_alpha=N_ALPHA)
print(
    f"same gains at gamma = 0.05 (the captions' value): ok = {cert05.ok}, "
    f"limsup ||e|| <= {cert05.e_bound:.4g}"
)

# %% [markdown]
# So the published design *is* provably fine at gamma = 0.03 (and at 0.05): the error
# decays at a certified rate matching the slowest observer mode, and its ultimate bound
# is certified within a factor of about five of what one simulation shows. The figure
# below puts the pieces together: the paths of Fig. 2, and ||e(t)|| on a log scale
# against the certified bound.

# %% tags=["readme-figure"]
fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), layout="constrained")
fj.plotting.plot_trajectories(
    traj, t_max=20.0, ax=axes[0], title="Paths, 0-20 s (o start, \u25a1 end)"
)
ax = axes[1]
ts = np.asarray(traj.ts)
ax.semilogy(ts, e_norm, lw=1.2, label="simulated $\\|e(t)\\|$")
ax.axhline(
    cert.e_bound,
    color="C3",
    ls="--",
    label=f"certified ultimate bound {cert.e_bound:.3g} (published gains)",
)
ax.axhline(tail_max, color="k", ls=":", label=f"max over the last {TAIL:g} s: {tail_max:.3g}")
ax.axvspan(HORIZON - TAIL, HORIZON, color="0.9")
ax.set_xlabel("t (s)")
ax.set_ylabel("$\\|e(t)\\|$ (all followers)")
ax.set_title("Formation error against its certified bound")
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=9)
fig.suptitle("The paper's example (gamma = 0.03, c = 6, published K and L)")
plt.show()

# %% [markdown]
# ## What this notebook showed
#
# * The graph and the printed Lemma 1 numbers are reproduced, with the printed Q being
#   the reciprocal of the lemma's construction (both valid here).
# * The published gains give a stable linear error system whose slowest (observer)
#   mode has a time constant of about 11.6 s; the simulation reproduces Figs. 2-6.
# * Theorem 1's LMIs (12)-(13) are infeasible at gamma = 0.03, c = 6 for every
#   (kappa, p1): the theorem certifies the example only up to gamma ~ 0.0105 (0.023 with
#   an optimised Q), and where it applies its bound is loose by orders of magnitude.
# * A certificate for the fixed published gains (S-procedure on the stacked error
#   system) does hold at gamma = 0.03 and bounds the ultimate error within a small
#   factor of simulation.
#
# Notebook 02 measures the distribution of the ultimate bound over thousands of random
# runs; notebook 03 tunes the design scalars by gradient descent through the LMIs and
# the simulation.

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.1f} s")
