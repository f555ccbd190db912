"""The adaptive-gain (fully distributed) protocol: references, locality, bounded gains."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import formjax as fj
from formjax import adaptive as ad
from formjax import adaptive_engine as ae
from formjax.dynamics import vector_field
from formjax.metrics import metrics_from_samples, observation_grid

# B^T P = -K for the published K, and A^T P + P A - 2 P B B^T P < 0 (checked by adaptive_params)
P_PAPER = np.array([[0.5, -0.0333], [-0.0333, 0.6113]])


def _params(system, paper, **kw):
    return ad.adaptive_params(system, paper.params.K, paper.params.observer_gain, **kw)


def _random_state(system, key, scale=3.0):
    N, n, _, s = system.dims
    k = jax.random.split(key, 5)
    return ad.AdaptiveState(
        leader=scale * jax.random.normal(k[0], (n,)),
        x=scale * jax.random.normal(k[1], (N, n)),
        w=jax.random.normal(k[2], (N, s)),
        eta=scale * jax.random.normal(k[3], (N, s)),
        c=1.0 + jax.random.uniform(k[4], (N,)),
    )


# --- an independent NumPy implementation, one agent at a time ---------------------------


def _numpy_rhs(t, y, adj, A, B, F, S, K, Lo, g, Gamma, sigma, c0, P, rho, phases):
    N = adj.shape[0] - 1
    n, s = A.shape[0], S.shape[0]
    x0 = y[:n]
    x = y[n : n + N * n].reshape(N, n)
    w = y[n + N * n : n + N * (n + s)].reshape(N, s)
    eta = y[n + N * (n + s) : n + N * (n + 2 * s)].reshape(N, s)
    c = y[n + N * (n + 2 * s) :]
    ang = t + phases
    d = np.stack([np.sin(ang) - np.cos(ang), 2 * np.sin(ang)], axis=1)
    dd = np.stack([np.cos(ang) + np.sin(ang), 2 * np.cos(ang)], axis=1)
    Bbar = np.linalg.pinv(B)
    pos = np.vstack([x0, x - d])  # x_j - d_j, leader first (d_0 = 0)
    z = np.zeros((N, n))
    for i in range(N):
        for j in range(N + 1):
            z[i] += adj[i + 1, j] * (pos[i + 1] - pos[j])
    gains = np.array([c[i] + rho * z[i] @ P @ z[i] for i in range(N)])
    dx, dw, deta, dc = (np.zeros_like(a) for a in (x, w, eta, c))
    for i in range(N):
        v = Bbar @ (dd[i] - A @ d[i])
        u = gains[i] * K @ z[i] + v - F @ (eta[i] + Lo @ z[i])
        dx[i] = A @ x[i] + B @ u + g * np.sin(x[i]) + B @ F @ w[i]
        dw[i] = S @ w[i]
        # sum_j l_ij u_fb_j over followers: own degree times own input minus the neighbours'
        nb = adj[i + 1].sum() * gains[i] * K @ z[i]
        for j in range(N):
            nb = nb - adj[i + 1, j + 1] * gains[j] * K @ z[j]
        deta[i] = S @ eta[i] + (S @ Lo - Lo @ A) @ z[i] - Lo @ B @ nb
        dc[i] = max(z[i] @ Gamma @ z[i], 0.0) - sigma * (c[i] - c0)
    dleader = A @ x0 + g * np.sin(x0)
    return np.concatenate([dleader, dx.ravel(), dw.ravel(), deta.ravel(), dc])


def test_against_numpy_loops_and_scipy_dop853(paper, key):
    sys_ = paper.system
    p = _params(sys_, paper, sigma=0.1, c0=1.5, P=P_PAPER, rho_weight=1.0, gamma_weight=2.0)
    y0 = ad.adaptive_state(fj.sample_run(key, 3, sys_, paper.initial), 1.5)
    y0 = y0._replace(x=y0.x / 4.0)  # a moderate start keeps the reference solve short
    args = (
        np.asarray(sys_.adjacency),
        *(np.asarray(a) for a in (sys_.A, sys_.B, sys_.F, sys_.S, p.K, p.observer_gain)),
        float(p.gamma),
        np.asarray(p.Gamma),
        0.1,
        1.5,
        P_PAPER,
        1.0,
        np.asarray(sys_.formation.params["phases"]),
    )
    flat0 = np.concatenate([np.ravel(np.asarray(a)) for a in y0])
    # the vector fields agree pointwise at the initial state
    f_fj = ad.adaptive_vector_field(0.3, y0, (sys_, p))
    f_fj = np.concatenate([np.ravel(np.asarray(a)) for a in f_fj])
    f_np = _numpy_rhs(0.3, flat0, *args)
    np.testing.assert_allclose(f_fj, f_np, rtol=1e-12, atol=1e-10)
    T = 1.0
    ref = solve_ivp(_numpy_rhs, (0.0, T), flat0, method="DOP853", rtol=1e-10, atol=1e-10, args=args)
    assert ref.success
    traj = ad.simulate_adaptive(sys_, p, y0, T, n_save=2, rtol=1e-10, atol=1e-10)
    assert bool(traj.ok)
    got = np.concatenate([np.ravel(np.asarray(a[-1])) for a in traj.ys])
    np.testing.assert_allclose(got, ref.y[:, -1], rtol=0, atol=1e-7 * np.abs(ref.y).max())


def test_frozen_gains_reduce_to_the_static_protocol(paper, key):
    """sigma = Gamma = rho = 0 and c_i = c: the static vector field, exactly."""
    sys_ = paper.system
    p = _params(sys_, paper, Gamma=np.zeros((2, 2)), sigma=0.0, c0=6.0)
    y = _random_state(sys_, key)._replace(c=jnp.full((4,), 6.0))
    got = ad.adaptive_vector_field(1.1, y, (sys_, p))
    want = vector_field(1.1, y.base, (sys_, paper.params))
    for a, b in zip(got.base, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(got.c, 0.0)


def test_observer_error_obeys_16_whatever_the_gains(paper, key):
    """(16): w_til' = (I (x) S - L1 (x) L B F) w_til + (L1 (x) L) eps, with adaptive gains."""
    sys_ = paper.system
    p = _params(sys_, paper, sigma=0.2, P=P_PAPER, rho_weight=1.0)
    L1, S, B, F = (np.asarray(a) for a in (sys_.L1, sys_.S, sys_.B, sys_.F))
    Lo = np.asarray(p.observer_gain)
    for k in range(3):
        y = _random_state(sys_, jax.random.fold_in(key, k))
        t = 0.7 * k
        f = ad.adaptive_vector_field(t, y, (sys_, p))

        _, rate = jax.jvp(
            lambda tt, yy: sys_.observer_error(tt, yy.base, p.static(0.0)),
            (jnp.asarray(t), y),
            (jnp.asarray(1.0), f),
        )
        eps = np.asarray(sys_.phi(y.x, p.gamma) - sys_.phi(y.leader, p.gamma)[None, :])
        wt = np.asarray(sys_.observer_error(t, y.base, p.static(0.0)))
        want = wt @ S.T - L1 @ wt @ (Lo @ B @ F).T + L1 @ eps @ Lo.T
        np.testing.assert_allclose(rate, want, rtol=1e-10, atol=1e-9)


# --- locality: each follower uses its neighbours' data only ------------------------------


@eqx.filter_jit
def _jacobian(system, params, y):
    return jax.jacfwd(lambda yy: ad.adaptive_vector_field(0.4, yy, (system, params)))(y)


def _dependency(system, params, y):
    """dep[field][i, j]: does follower i's derivative depend on follower j's ``field``?"""
    jac = _jacobian(system, params, y)
    N = system.n_followers
    dep = {}
    for name in ("x", "w", "eta", "c"):
        total = np.zeros((N, N))
        for out in ("x", "w", "eta", "c"):
            block = np.abs(np.asarray(getattr(getattr(jac, out), name)))
            o = int(np.prod(np.shape(getattr(y, out))[1:]))
            i = int(np.prod(np.shape(getattr(y, name))[1:]))
            total += block.reshape(N, o, N, i).sum(axis=(1, 3))
        dep[name] = total > 0
    return dep


@pytest.mark.parametrize("seed", [1, 5])
@pytest.mark.parametrize("rho_weight", [0.0, 1.0])
def test_follower_update_uses_only_neighbour_data(paper, key, seed, rho_weight):
    graph = fj.random_spanning_digraph(6, extra_edge_prob=0.15, seed=seed)
    system = fj.FormationSystem(
        paper.system.model, graph, ad.random_graph_systems(paper.system.model, 6, 1)[0].formation
    )
    p = _params(system, paper, sigma=0.05, P=P_PAPER, rho_weight=rho_weight)
    y = _random_state(system, jax.random.fold_in(key, seed))
    dep = _dependency(system, p, y)
    a1 = np.asarray(graph.adjacency)[1:, 1:] > 0  # follower i hears follower j
    eye = np.eye(6, dtype=bool)
    one_hop = eye | a1
    two_hop = one_hop | ((a1.astype(int) @ a1.astype(int)) > 0)
    # a follower's gain c_j reaches follower i only through i's observer: j an in-neighbour
    assert not np.any(dep["c"] & ~one_hop)
    assert np.all(dep["c"][a1])  # and every in-neighbour's gain is used
    # w_j, eta_j enter only through follower j's own input: i's rates see only its own
    assert not np.any((dep["w"] | dep["eta"]) & ~eye)
    # states: z_i needs the in-neighbours, the observer their z_j: two hops at most
    assert not np.any(dep["x"] & ~two_hop)
    assert np.all(dep["x"][a1])
    if np.any(two_hop & ~one_hop):
        assert np.any(dep["x"] & ~one_hop)  # Remark 2: the observer does reach two hops


def test_perturbing_a_non_neighbour_leaves_a_follower_unchanged(paper, key):
    # chain leader -> 1 -> 2 -> 3 -> 4 -> 5: follower 5 hears 4, which hears 3
    adj = np.zeros((6, 6))
    for i in range(1, 6):
        adj[i, i - 1] = 1.0
    graph = fj.Graph(adj)
    formation = ad.random_graph_systems(paper.system.model, 5, 1)[0].formation
    system = fj.FormationSystem(paper.system.model, graph, formation)
    p = _params(system, paper, sigma=0.05, P=P_PAPER, rho_weight=1.0)
    y = _random_state(system, key)
    f = ad.adaptive_vector_field(0.2, y, (system, p))
    for j in (0, 1):  # followers 1 and 2: three or more hops from follower 5
        moved = y._replace(x=y.x.at[j].add(5.0), c=y.c.at[j].add(3.0), eta=y.eta.at[j].add(2.0))
        g = ad.adaptive_vector_field(0.2, moved, (system, p))
        for name in ("x", "w", "eta", "c"):
            np.testing.assert_array_equal(getattr(f, name)[4], getattr(g, name)[4])
    moved = y._replace(c=y.c.at[3].add(3.0))  # follower 4's gain: an in-neighbour of 5
    assert not np.allclose(ad.adaptive_vector_field(0.2, moved, (system, p)).eta[4], f.eta[4])


def test_no_global_graph_quantity_on_the_adaptive_path(paper, key, monkeypatch):
    graph = fj.random_spanning_digraph(3, seed=11)
    formation = ad.random_graph_systems(paper.system.model, 3, 1)[0].formation
    system = fj.FormationSystem(paper.system.model, graph, formation)
    p = _params(system, paper, sigma=0.05, P=P_PAPER, rho_weight=1.0)
    y0 = fj.sample_run(key, 0, system, paper.initial)

    def forbidden(*a, **k):
        raise AssertionError("the adaptive path used a global graph quantity")

    import formjax.graph
    import formjax.protocols

    for mod, name in [
        (np.linalg, "eig"),
        (np.linalg, "eigvals"),
        (np.linalg, "eigvalsh"),
        (np.linalg, "eigh"),
        (jnp.linalg, "eig"),
        (jnp.linalg, "eigvals"),
        (jnp.linalg, "eigvalsh"),
        (formjax.graph, "lemma1"),
        (fj, "lemma1"),
        (formjax.protocols, "lemma1"),
    ]:
        monkeypatch.setattr(mod, name, forbidden)
    traj = ad.simulate_adaptive(system, p, y0, 2.0, n_save=3, rtol=1e-6, atol=1e-6)
    assert bool(traj.ok)


# --- bounded, converging gains ------------------------------------------------------------


def _check_run(system, p, y0, T, dt):
    # dense where r changes fast, so the sampled running max of r is its true sup
    late = np.linspace(2.0, T, round((T - 2.0) / dt) + 1)[1:]
    grid = np.concatenate([np.linspace(0.0, 2.0, 2001), late])
    traj = ad.simulate_adaptive(system, p, y0, T, saveat=grid, rtol=1e-8, atol=1e-8)
    assert bool(traj.ok), traj.message
    ts = np.asarray(traj.ts)
    c = np.asarray(traj.ys.c)
    r = np.asarray(jax.vmap(lambda t, y: ad.drive(system, t, y, p))(traj.ts, traj.ys))
    return traj, ts, c, r


def test_sigma_modification_bound_on_the_paper_example(paper, key):
    sys_ = paper.system
    p = _params(sys_, paper, sigma=0.1, c0=1.0)
    y0 = fj.sample_run(key, 0, sys_, paper.initial)
    traj, ts, c, r = _check_run(sys_, p, y0, 30.0, 0.02)
    lower, upper = ad.gain_bound(ts, r, c[0], p)
    slack = 1e-6 * upper.max()
    assert np.all(c >= lower - slack) and np.all(c <= upper + slack)
    # restarted after the transient (t >= 15 s) the same bound is tight: c0 + small
    k = np.searchsorted(ts, 15.0)
    lo_tail, up_tail = ad.gain_bound(ts[k:], r[k:], c[k], p)
    assert np.all(c[k:] >= lo_tail - slack) and np.all(c[k:] <= up_tail + slack)
    assert c.max() > 1.5 and np.all(up_tail[-1] - c[-1] < 0.05) and up_tail.max() < 2.0
    # the variation-of-constants formula holds: c(t) from the recorded drive r(t)
    sigma = float(p.sigma)
    decay = np.exp(-sigma * ts)[:, None]
    integrand = r / decay
    steps = 0.5 * np.diff(ts)[:, None] * (integrand[1:] + integrand[:-1])
    integral = np.concatenate([np.zeros((1, 4)), np.cumsum(steps, axis=0)])
    recon = 1.0 + (c[0] - 1.0) * decay + decay * integral
    np.testing.assert_allclose(recon, c, rtol=0, atol=5e-3 * c.max())
    # after the transient the gains leak back towards c0 and the error stays small
    assert np.all(np.abs(c[-1] - 1.0) < 0.5 * (c.max(axis=0) - 1.0) + 0.05)
    assert float(traj.tail_max(10.0)) < 0.1


# --- the batched kernel (formjax.adaptive_engine) ----------------------------------------

# 30 s horizon, 10 s tail; a short, finely stepped start-up (the transient from +-20 m is fast)
_OPTS = fj.EngineOptions(horizon=30.0, tail=10.0, warmup=2.0, warmup_factor=8)


@pytest.fixture(scope="module")
def batch(paper):
    """8 runs: 4 on the paper's graph and 2 on each of two random 4-follower digraphs.

    Every kernel call in this module has this shape (8 runs, or one run padded to 8; N = 4;
    30 s), so the kernel compiles once.
    """
    graphs = [paper.system.graph] + [
        fj.random_spanning_digraph(4, extra_edge_prob=0.3, seed=s) for s in (21, 22)
    ]
    systems = [fj.FormationSystem(paper.system.model, g, paper.system.formation) for g in graphs]
    p = _params(paper.system, paper, sigma=0.05, c0=1.0)
    key = jax.random.PRNGKey(14)
    runs = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (2, 0), (2, 1)]
    y0 = [ad.adaptive_state(fj.sample_run(key, 4 * g + j, systems[g]), 1.0) for g, j in runs]
    Y0 = np.stack([np.asarray(ae.flatten_adaptive(y)) for y in y0])
    A = np.stack([np.asarray(systems[g].adjacency, float) for g, _ in runs])
    res = ae.run_adaptive_batch(paper.system, p, Y0, A, options=_OPTS)
    return {"systems": systems, "p": p, "Y0": Y0, "A": A, "runs": runs, "y0": y0, "res": res}


def test_batched_kernel_matches_diffrax_single_runs(batch):
    """Metrics of the checked RK4 batch against simulate_adaptive (rtol = atol = 1e-10)."""
    res, grid = batch["res"], observation_grid(_OPTS.horizon)
    assert not res.metrics["failed"].any() and res.step.pilot_error <= _OPTS.rtol
    for b in (1, 6):  # the paper's graph and a random one
        g, _ = batch["runs"][b]
        tr = ad.simulate_adaptive(
            batch["systems"][g], batch["p"], batch["y0"][b], _OPTS.horizon, saveat=grid,
            rtol=1e-10, atol=1e-10,
        )  # fmt: skip
        want = metrics_from_samples(
            grid, tr.formation_error, tr.observer_error, tr.control_input,
            horizon=_OPTS.horizon, tail=_OPTS.tail,
        )  # fmt: skip
        c = np.asarray(tr.ys.c)
        for name in ("ultimate_bound", "peak_error", "final_error", "control_energy"):
            np.testing.assert_allclose(res.metrics[name][b], want[name], rtol=1e-4)
        assert res.metrics["settling_time"][b] == want["settling_time"]
        np.testing.assert_allclose(res.gains_final[b], c[-1], rtol=1e-4)
        np.testing.assert_allclose(res.metrics["gain_max"][b], c.max(), rtol=1e-4)


def _textbook_run(system, p, y0, graph, dt, method):
    """One run, one interval at a time: k steps of dt and k / 2 of 2 dt from the same start,
    the stage sums in NumPy (RK4 by hand; DOP853 from scipy's tableau), the vector field
    jitted per evaluation with XLA's own sine. Returns c(T) and the largest Richardson
    estimate (1e-5 tolerances)."""
    from scipy.integrate._ivp import dop853_coefficients as co

    pg = p._replace(graph=jnp.asarray(graph))
    f = jax.jit(
        lambda t, v: ae.flatten_adaptive(
            ad.adaptive_vector_field(t, ae.unflatten_adaptive(system, v), (system, pg))
        )
    )
    field = lambda t, v: np.asarray(f(t, v))  # noqa: E731
    if method == "rk4":
        A, b, c, order = (
            np.diag([0.5, 0.5, 1.0], -1),
            np.array([1, 2, 2, 1]) / 6,
            [0, 0.5, 0.5, 1],
            4,
        )
    else:
        A, b, c, order = co.A[:12, :12], co.B, co.C[:12], 8

    def step(t, y, h):
        ks = []
        for i in range(len(b)):
            ks.append(field(t + c[i] * h, y + h * sum(A[i, j] * ks[j] for j in range(i))))
        return y + h * sum(b[i] * ks[i] for i in range(len(b)))

    obs, y, worst = _OPTS.obs_dt, np.asarray(y0, float), 0.0
    n_warm = round(_OPTS.warmup / obs)
    for j in range(round(_OPTS.horizon / obs)):
        k = round(obs / dt) * (_OPTS.warmup_factor if j < n_warm else 1)
        h, y1, y2 = obs / k, y.copy(), y.copy()
        for i in range(k):
            y1 = step(j * obs + i * h, y1, h)
        for i in range(k // 2):
            y2 = step(j * obs + i * 2 * h, y2, 2 * h)
        scale = 1e-5 + 1e-5 * np.maximum(np.abs(y), np.abs(y1))
        worst = max(worst, float(np.max(np.abs(y1 - y2) / scale)) / (2.0**order - 1))
        y = y1
    return y[-system.n_followers :], worst


@pytest.mark.parametrize("method", ["dop853", "rk4"])
def test_kernel_steps_are_the_textbook_formulas(batch, paper, method):
    """The kernel's one-loop step doubling, stage sums and in-loop sine against a plain
    interval-by-interval integration: c(T) to 1e-12, the Richardson estimate (a difference of
    nearly equal states) to 1e-6. RK4 is the previous kernel's method."""
    b, dt = 6, (_OPTS.obs_dt / 2 if method == "dop853" else _OPTS.obs_dt / 4)
    res = ae.run_adaptive_batch(
        paper.system, batch["p"], batch["Y0"][b : b + 1], batch["A"][b : b + 1], options=_OPTS,
        dt=dt, method=method, refine=0,
    )  # fmt: skip
    c_T, worst = _textbook_run(paper.system, batch["p"], batch["Y0"][b], batch["A"][b], dt, method)
    np.testing.assert_allclose(res.gains_final[0], c_T, rtol=1e-12)
    np.testing.assert_allclose(res.metrics["step_error"][0], worst, rtol=1e-6)  # a difference
    assert res.step.method == method


def test_batch_is_bitwise_a_loop_of_single_runs(batch):
    res = batch["res"]
    for b in (0, 5):
        one = ae.run_adaptive_batch(
            batch["systems"][0], batch["p"], batch["Y0"][b : b + 1], batch["A"][b : b + 1],
            options=_OPTS, dt=res.step.dt,
        )  # fmt: skip
        np.testing.assert_array_equal(one.gains_final[0], res.gains_final[b])
        for name in ("ultimate_bound", "settling_time", "control_energy", "gain_max"):
            np.testing.assert_array_equal(one.metrics[name][0], res.metrics[name][b])
    # and a permuted batch of the same size gives each run the same bits
    perm = np.random.default_rng(0).permutation(8)
    again = ae.run_adaptive_batch(
        batch["systems"][0], batch["p"], batch["Y0"][perm], batch["A"][perm], options=_OPTS,
        dt=res.step.dt,
    )  # fmt: skip
    np.testing.assert_array_equal(again.gains_final, res.gains_final[perm])


def test_gains_converge_and_stay_bounded_through_the_batched_kernel(batch, paper):
    """The example's graph (4 runs) and two random digraphs (2 runs each), both gain laws."""
    res = batch["res"]  # sigma = 0.05: bounded, and relaxing back towards c0 after the rise
    m = res.metrics
    assert np.all(m["gain_max"] > 1.2) and np.all(m["gain_max"] < 30.0)
    assert np.all(m["gain_final"] < m["gain_max"]) and np.all(res.gains_final >= 1.0 - 1e-12)
    assert np.all(m["ultimate_bound"] < 0.1)
    # sigma = 0: c_i' >= 0, so the gains only rise (their maximum is the final value) and
    # level off: over the last 10 s they move by less than 1e-3 of their rise
    p0 = _params(paper.system, paper, sigma=0.0, c0=1.0)
    pure = ae.run_adaptive_batch(
        paper.system, p0, batch["Y0"], batch["A"], options=_OPTS, dt=res.step.dt
    )
    m0 = pure.metrics
    assert not m0["failed"].any()
    np.testing.assert_array_equal(m0["gain_max"], m0["gain_final"])
    rise = m0["gain_final"] - 1.0
    assert np.all(rise > 0.2) and np.all(m0["gain_tail_change"] < 1e-3 * rise)
    assert np.all(m0["ultimate_bound"] < 0.1)


def test_step_check_refuses_stiff_runs_and_flags_inaccurate_ones(batch, paper):
    res = batch["res"]
    # the rho law from +-20 m: g_i(0) = c_i + z_i^T P z_i in the hundreds or thousands
    rho = _params(paper.system, paper, sigma=0.05, c0=1.0, P=P_PAPER, rho_weight=1.0)
    lim = ae.initial_stability_limit(paper.system, rho, batch["Y0"], batch["A"])
    assert np.any(lim < res.step.dt)
    with pytest.raises(fj.StepSizeError, match="runs need a DOP853 step below"):
        ae.run_adaptive_batch(
            paper.system, rho, batch["Y0"], batch["A"], options=_OPTS, dt=res.step.dt,
            stiff_runs="raise",
        )  # fmt: skip
    flagged = ae.run_adaptive_batch(
        paper.system, rho, batch["Y0"], batch["A"], options=_OPTS, dt=res.step.dt
    )
    m = flagged.metrics
    # refused: the limit is below every step the refinement reached; the others refined
    np.testing.assert_array_equal(m["refused"], lim < res.step.dt / 4)
    np.testing.assert_array_equal(m["refused"], lim < m["dt"])
    assert np.all(m["failed"][m["refused"]]) and np.any(m["refused"])
    # a step too coarse for its own Richardson check at tight tolerances: flagged
    tight = dict(options=_OPTS, step_rtol=1e-9, step_atol=1e-9)
    coarse = ae.run_adaptive_batch(
        paper.system, batch["p"], batch["Y0"], batch["A"], dt=_OPTS.obs_dt / 2, refine=0, **tight
    )
    assert np.all(coarse.metrics["inaccurate"]) and np.all(coarse.metrics["failed"])
    assert not np.any(coarse.metrics["refused"])
    # with refinement every failing run is integrated again at dt / 2 (in its own small
    # block); the flags are those of the refined runs, and a refined run's numbers are
    # those of the run integrated at that step directly (bitwise)
    refined = ae.run_adaptive_batch(
        paper.system, batch["p"], batch["Y0"], batch["A"], dt=_OPTS.obs_dt / 2, refine=1, **tight
    )
    m = refined.metrics
    assert np.all(m["dt"] == _OPTS.obs_dt / 4) and not np.any(m["refused"])
    np.testing.assert_array_equal(m["inaccurate"], ~(m["step_error"] <= 1.0))
    assert np.all(m["step_error"] < coarse.metrics["step_error"] / 100)  # order 8: ~ / 256
    b = 3
    alone = ae.run_adaptive_batch(
        paper.system, batch["p"], batch["Y0"][b : b + 1], batch["A"][b : b + 1],
        dt=float(m["dt"][b]), refine=0, **tight,
    )  # fmt: skip
    np.testing.assert_array_equal(alone.gains_final[0], refined.gains_final[b])
    np.testing.assert_array_equal(alone.metrics["step_error"][0], m["step_error"][b])


# --- batched comparison ---------------------------------------------------------------------


def test_compare_protocols_pairs_runs_and_uses_the_kernel(batch, paper):
    systems = batch["systems"][1:]
    static = paper.params
    res = fj.compare_protocols(
        systems, static, batch["p"], runs_per_graph=4, seed=5, static_gains=(), options=_OPTS,
        dt=batch["res"].step.dt,
    )  # fmt: skip
    assert res.protocols == ("adaptive",)
    m = res.metrics["adaptive"]
    np.testing.assert_array_equal(m["graph"], np.repeat([0, 1], 4))
    # run j of graph g starts from sample_run(PRNGKey(seed_g), j): rebuild and rerun them
    seeds = res.settings["seeds"]
    keys = [jax.random.PRNGKey(s) for s in seeds]
    y0 = [fj.sample_run(keys[g], j, systems[g]) for g in range(2) for j in range(4)]
    amp = [float(np.sqrt(np.max(np.sum(np.asarray(y.w) ** 2, axis=-1)))) for y in y0]
    np.testing.assert_allclose(m["disturbance_amplitude"], amp, rtol=1e-14)
    Y0 = np.stack([np.asarray(ae.flatten_adaptive(ad.adaptive_state(y, 1.0))) for y in y0])
    A = np.stack([np.asarray(systems[g].adjacency, float) for g in np.repeat([0, 1], 4)])
    dt = res.settings["adaptive_steps"]["adaptive"]["dt"]
    assert dt == batch["res"].step.dt
    direct = ae.run_adaptive_batch(paper.system, batch["p"], Y0, A, options=_OPTS, dt=dt)
    np.testing.assert_array_equal(m["ultimate_bound"], direct.metrics["ultimate_bound"])
    np.testing.assert_array_equal(res.gains_final["adaptive"], direct.gains_final)
    table = res.markdown()
    assert table.count("\n") == 2 + 1 and "| adaptive | 8 | 0 |" in table


# --- bad input --------------------------------------------------------------------------------


def test_errors_name_the_argument(paper):
    sys_ = paper.system
    K, Lo = paper.params.K, paper.params.observer_gain
    with pytest.raises(ValueError, match="`rho_weight` > 0 needs `P`"):
        ad.adaptive_params(sys_, K, Lo, rho_weight=1.0)
    with pytest.raises(fj.AssumptionError, match=r"K = -B\^T P"):
        ad.adaptive_params(sys_, K, Lo, rho_weight=1.0, P=np.eye(2))
    bad = np.array([[5.0, -0.0333], [-0.0333, 0.6113]])
    with pytest.raises(fj.AssumptionError, match="A\\^T P \\+ P A - 2 P B B\\^T P < 0"):
        ad.adaptive_params(sys_, K, Lo, rho_weight=1.0, P=bad)
    with pytest.raises(ValueError, match="`sigma` must be finite and >= 0"):
        ad.adaptive_params(sys_, K, Lo, sigma=-1.0)
    with pytest.raises(fj.ShapeError, match="`Gamma` must have shape"):
        ad.adaptive_params(sys_, K, Lo, Gamma=np.eye(3))
    p = ad.adaptive_params(sys_, K, Lo, sigma=0.0)
    with pytest.raises(ValueError, match="sigma` must be > 0 for a gain bound"):
        ad.gain_bound(np.zeros(2), np.zeros((2, 4)), np.ones(4), p)
    y0 = ad.adaptive_state(fj.sample_run(jax.random.PRNGKey(0), 0, sys_), 1.0)
    with pytest.raises(fj.ShapeError, match=r"state.c must have shape \(4,\)"):
        ad.simulate_adaptive(sys_, p, y0._replace(c=jnp.ones(3)), 1.0)
    other = ad.random_graph_systems(sys_.model, 3, 1)
    with pytest.raises(fj.ShapeError, match="formation parameters of `params`"):
        fj.compare_protocols(other, paper.params, p, runs_per_graph=1)
    with pytest.raises(ValueError, match="'c_min' needs one graph per study"):
        fj.compare_protocols(
            sys_, paper.params, p, runs_per_graph=1,
            initial=fj.InitialConditions(graphs=fj.RandomDigraph(4)),
        )  # fmt: skip
    Y0 = np.zeros((3, 30))
    with pytest.raises(ValueError, match=r"`Y0` must have shape \(B, D \+ N\) = \(B, 30\)"):
        ae.run_adaptive_batch(sys_, p, Y0[:, :29])
    with pytest.raises(ValueError, match=r"`graphs` must have shape \(B, N \+ 1, N \+ 1\)"):
        ae.run_adaptive_batch(sys_, p, Y0, np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match="`dt` must be obs_dt / k with k even"):
        ae.run_adaptive_batch(sys_, p, Y0, dt=0.03)
    with pytest.raises(ValueError, match="`stiff_runs` must be 'flag' or 'raise'"):
        ae.run_adaptive_batch(sys_, p, Y0, stiff_runs="ignore")
    with pytest.raises(ValueError, match="`chunk` must be a positive multiple of 8"):
        ae.run_adaptive_batch(sys_, p, Y0, chunk=12)
