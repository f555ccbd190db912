"""The batched engine (ETDRK4 and RK4 kernels): exactness across batch layouts, accuracy,
gradients, guards."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import formjax
from formjax.engine import (
    BatchEngine,
    EngineOptions,
    StepSizeError,
    expm,
    fast_sin,
    flatten_state,
    linear_form,
    rk4_stability_limit,
    state_size,
    unflatten_state,
)
from formjax.metrics import finalize, metrics_from_samples, observation_grid

SHORT = dict(horizon=2.0, tail=1.0, envelope_dt=0.5)


def _initial_block(system, dist, key, n):
    ys = [flatten_state(system, formjax.sample_run(key, i, system, dist)) for i in range(n)]
    return jnp.stack(ys, axis=1)


@pytest.fixture(scope="module")
def short_engine(paper):
    """The exponential kernel at dt = 0.25 s (a 1 s start-up phase at 0.05 s, then 0.25 s)."""
    opts = EngineOptions(**SHORT, dt=0.25).resolve(paper.system, paper.params, check=False)
    assert opts.integrator == "exp"
    return BatchEngine(paper.system, opts)


@pytest.fixture(scope="module")
def block5(paper, short_engine):
    """Five runs, the jitted short engine and its result (one compile for the module)."""
    Y0 = _initial_block(paper.system, paper.initial, jax.random.PRNGKey(20170702), 5)
    run = jax.jit(short_engine.run)
    return Y0, run, run(paper.params, Y0)


def test_expm_matches_scipy():
    rng = np.random.default_rng(3)
    for scale in (1e-3, 1.0, 40.0):
        A = rng.normal(size=(12, 12)) * scale - scale * np.eye(12)
        ref = scipy.linalg.expm(A)
        got = np.asarray(jax.jit(expm)(jnp.asarray(A)))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14 * max(1.0, np.abs(ref).max()))


def _phis_scipy(A, k):
    """phi_0..k(A) from scipy's expm of the block matrix [[A, I, 0..], [0, 0, I ..], ..]."""
    D = A.shape[0]
    big = np.zeros(((k + 1) * D, (k + 1) * D))
    big[:D, :D] = A
    for j in range(k):
        big[j * D : (j + 1) * D, (j + 1) * D : (j + 2) * D] = np.eye(D)
    E = scipy.linalg.expm(big)
    return [E[:D, j * D : (j + 1) * D] for j in range(k + 1)]


def test_phi_functions_match_scipy_and_their_derivative_finite_differences(paper):
    """The phi functions by their own scaling and squaring, against scipy's exponential of
    the block matrix: the example's M h (1-norm 12 to 1,228), a stiff random matrix, zero."""
    from formjax.engine import _phi_functions

    M = np.asarray(linear_form(paper.system, paper.params).M)
    rng = np.random.default_rng(5)
    cases = [M * h for h in (0.01, 0.125, 0.25, 1.0)]
    cases += [(rng.normal(size=(30, 30)) - 30 * np.eye(30)) * 0.5, np.zeros((4, 4))]
    f = jax.jit(lambda A: jnp.stack(_phi_functions(A, k=4)))
    for A in cases:
        got = np.asarray(f(jnp.asarray(A)))
        for g, r in zip(got, _phis_scipy(A, 4), strict=True):
            assert np.max(np.abs(g - r)) <= 1e-12 * max(1.0, np.abs(r).max())
    # forward-mode derivative in a direction, against a central difference
    A, dA = M * 0.25, rng.normal(size=M.shape) * 0.1
    _, tan = jax.jvp(f, (jnp.asarray(A),), (jnp.asarray(dA),))
    eps = 1e-6
    fd = np.asarray(f(jnp.asarray(A + eps * dA))) - np.asarray(f(jnp.asarray(A - eps * dA)))
    fd /= 2 * eps
    assert np.max(np.abs(np.asarray(tan) - fd)) <= 1e-6 * np.abs(fd).max()


# --- fast sine -------------------------------------------------------------------------


def test_fast_sin_matches_numpy_over_wide_range():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.uniform(-4, 4, 20000), rng.uniform(-1e4, 1e4, 20000), np.arange(-50, 51) * np.pi / 4]
    )
    got = np.asarray(jax.jit(fast_sin)(jnp.asarray(x)))
    assert np.max(np.abs(got - np.sin(x))) < 1e-14
    dgot = np.asarray(jax.vmap(jax.grad(fast_sin))(jnp.asarray(x[:2000])))
    assert np.max(np.abs(dgot - np.cos(x[:2000]))) < 1e-14


# --- the linear form is the system's vector field ----------------------------------------


def test_linear_form_reproduces_vector_field(paper, key):
    system, params = paper.system, paper.params
    lf = linear_form(system, params)
    D = state_size(system)
    assert lf.M.shape == (D, D) == (26, 26)
    from formjax.engine import _offsets

    for i, t in enumerate([0.0, 1.3, 17.0]):
        y = jax.random.normal(jax.random.fold_in(key, i), (D,)) * 10
        g, ge, gw, gu = _offsets(system, params, jnp.asarray(t))
        st = unflatten_state(system, y)
        f = flatten_state(system, system.vector_field(t, st, params))
        n_nl = 10  # leader and 4 followers, n = 2
        phi = jnp.concatenate([params.gamma * jnp.sin(y[:n_nl]), jnp.zeros(D - n_nl)])
        np.testing.assert_allclose(lf.M @ y + g + phi, f, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(
            lf.Me @ y + ge, jnp.ravel(system.formation_error(t, st, params)), atol=1e-12
        )
        np.testing.assert_allclose(
            lf.Mw @ y + gw, jnp.ravel(system.observer_error(t, st, params)), atol=1e-10
        )
        np.testing.assert_allclose(
            lf.Mu @ y + gu, jnp.ravel(system.control_input(t, st, params)), atol=1e-10
        )


# --- batch == vmap(single) == loop(single), bitwise -----------------------------------------


def test_batch_equals_vmap_and_loop_of_single_runs_bitwise(paper, short_engine, block5):
    """Bitwise: the kernel does the same operations for every run whatever the batch."""
    eng = short_engine
    Y0, run, batch = block5
    vm = jax.jit(jax.vmap(eng.run_single, in_axes=(None, 1), out_axes=-1))(paper.params, Y0)
    single = jax.jit(eng.run_single)
    loop = [single(paper.params, Y0[:, i]) for i in range(Y0.shape[1])]
    for name in batch._fields:
        if getattr(batch, name) is None:
            continue
        b = np.asarray(getattr(batch, name))
        np.testing.assert_array_equal(b, np.asarray(getattr(vm, name)), err_msg=name)
        looped = np.stack([np.asarray(getattr(r, name)) for r in loop], axis=-1)
        np.testing.assert_array_equal(b, looped, err_msg=name)
    # a different block size gives the same runs bitwise too
    part = run(paper.params, Y0[:, 2:])
    for name in ("ultimate_bound", "final_observer_error", "envelope"):
        np.testing.assert_array_equal(
            np.asarray(getattr(batch, name))[..., 2:], getattr(part, name), err_msg=name
        )


def test_progress_hook_reports_every_block_and_changes_no_number(paper, short_engine, block5):
    """``on_block`` is called after each envelope block, in order, and the results are
    bitwise those of the engine without it (the hook reads no result)."""
    Y0, _, batch = block5
    calls = []
    eng = BatchEngine(
        paper.system, short_engine.options, on_block=lambda d, t: calls.append((d, t))
    )
    out = jax.jit(eng.run)(paper.params, Y0)
    jax.effects_barrier()
    total = sum(ph.n_blocks for ph in eng.phases)
    assert total == round(SHORT["horizon"] / SHORT["envelope_dt"])
    assert sorted(calls) == [(i, total) for i in range(1, total + 1)]
    for name in batch._fields:
        if getattr(batch, name) is not None:
            np.testing.assert_array_equal(getattr(batch, name), getattr(out, name), err_msg=name)
    # at most max_reports calls, evenly spaced, the last after the last block
    few = []
    eng3 = BatchEngine(
        paper.system, short_engine.options, on_block=lambda d, t: few.append(d), max_reports=3
    )
    out3 = jax.jit(eng3.run)(paper.params, Y0)
    jax.effects_barrier()
    stride = -(-total // 3)
    assert sorted(few) == sorted({*range(stride, total + 1, stride), total}), few
    np.testing.assert_array_equal(out3.ultimate_bound, batch.ultimate_bound)


def test_rk4_kernel_layouts_agree_and_are_bitwise_in_the_batch(paper, block5):
    """RK4 on the dense linear form, on the vmapped field with per-run graphs (the
    structured kernel) and with the graph as an edge list agree; each is bitwise across
    block sizes; RK4 agrees with ETDRK4."""
    from formjax.dynamics import EdgeWeights

    Y0, _, ref = block5
    eng = BatchEngine(paper.system, EngineOptions(**SHORT, dt=0.025, integrator="rk4"))
    run = jax.jit(eng.run)
    adj = np.asarray(paper.system.adjacency)
    rec, snd = np.nonzero(adj)
    edges = paper.params._replace(graph=EdgeWeights(rec, snd, jnp.asarray(adj[rec, snd])))
    per_run = jnp.broadcast_to(jnp.asarray(adj), (5, *adj.shape))
    outs = {
        "linear form": (run(paper.params, Y0), lambda i: run(paper.params, Y0[:, i])),
        "edge list": (run(edges, Y0), None),
        "per-run graphs": (
            run(paper.params, Y0, per_run),
            lambda i: run(paper.params, Y0[:, i], per_run[i]),
        ),
    }
    for name, (out, part) in outs.items():
        np.testing.assert_allclose(
            out.ultimate_bound, outs["linear form"][0].ultimate_bound, rtol=1e-12, err_msg=name
        )
        if part is not None:
            sub = part(slice(1, 4))
            np.testing.assert_array_equal(out.ultimate_bound[1:4], sub.ultimate_bound)
            np.testing.assert_array_equal(out.envelope[:, 1:4], sub.envelope)
    lin = outs["linear form"][0]
    np.testing.assert_allclose(lin.ultimate_bound, ref.ultimate_bound, rtol=1e-5)
    # RK4 at |dt lambda| = 1.5 is the less accurate one in the transient
    np.testing.assert_allclose(lin.control_energy, ref.control_energy, rtol=1e-2)


# --- accuracy against an independent high-accuracy reference ----------------------------


def _reference_rhs(ex):
    """The closed loop (1), (2), (5), (6) of the paper written directly in NumPy."""
    s = ex.system
    A, B, F, S, L1, L2 = (np.asarray(a) for a in (s.A, s.B, s.F, s.S, s.L1, s.L2))
    c, K, Lo, gam = (np.asarray(a) for a in ex.params[:4])
    gam = float(gam)
    th = np.arange(4) * np.pi / 2
    Bbar = np.linalg.pinv(B)

    def d_and_rate(t):
        a = t + th
        d = np.stack([np.sin(a) - np.cos(a), 2 * np.sin(a)], axis=1)
        dd = np.stack([np.cos(a) + np.sin(a), 2 * np.cos(a)], axis=1)
        return d, dd

    def outputs(t, y):
        x0, x, w, eta = y[:2], y[2:10].reshape(4, 2), y[10:18].reshape(4, 2), y[18:].reshape(4, 2)
        d, dd = d_and_rate(t)
        z = L1 @ (x - d) + L2[:, None] * x0[None, :]
        w_hat = eta + z @ Lo.T
        u = c * z @ K.T + (dd - d @ A.T) @ Bbar.T - w_hat @ F.T
        return x0, x, w, eta, z, u, x - d - x0[None, :], w_hat - w

    def rhs(t, y):
        x0, x, w, eta, z, u, _, _ = outputs(t, y)
        dx = x @ A.T + u @ B.T + gam * np.sin(x) + w @ (B @ F).T
        dw = w @ S.T
        deta = eta @ S.T + z @ (S @ Lo - Lo @ A).T - c * (L1 @ z) @ (Lo @ B @ K).T
        dx0 = A @ x0 + gam * np.sin(x0)
        return np.concatenate([dx0, dx.ravel(), dw.ravel(), deta.ravel()])

    return rhs, outputs


def _affine_reference(ex):
    """The reference closed loop as ``y' = M y + g(t) + gamma sin(y[:10])`` (padded), with M
    and g read off the direct writing above at gamma = 0 (it is affine in y and its forcing
    is one harmonic of d(t) = sin/cos(t + theta_i)), checked against it at random points:
    the same independent reference, about 20 times cheaper per evaluation."""
    import types

    rhs, outputs = _reference_rhs(ex)
    rhs0, _ = _reference_rhs(
        types.SimpleNamespace(system=ex.system, params=ex.params._replace(gamma=np.float64(0)))
    )
    D = 26
    g0 = rhs0(0.0, np.zeros(D))
    M = np.stack([rhs0(0.0, np.eye(D)[k]) - g0 for k in range(D)], axis=1)
    gc = (g0 - rhs0(np.pi, np.zeros(D))) / 2
    gs = rhs0(np.pi / 2, np.zeros(D)) - (g0 - gc)
    gk = g0 - gc
    gam = float(ex.params.gamma)

    def fast(t, y):
        out = M @ y + gk + gs * np.sin(t) + gc * np.cos(t)
        out[:10] += gam * np.sin(y[:10])
        return out

    rng = np.random.default_rng(1)
    for t in (0.7, 13.1):
        y = rng.normal(size=D) * 3
        np.testing.assert_allclose(fast(t, y), rhs(t, y), rtol=1e-12, atol=1e-11)
    return fast, outputs


def _reference_metrics(ex, y0, horizon, tail, obs_dt=0.05):
    """Metrics of one run from DOP853 at rtol = atol = 1e-12, on each observation grid of
    ``obs_dt`` (a tuple: one solve, a dict of metrics per grid; a float: its metrics)."""
    rhs, outputs = _affine_reference(ex)
    grids = obs_dt if isinstance(obs_dt, tuple) else (obs_dt,)
    t = observation_grid(horizon, min(grids))
    sol = scipy.integrate.solve_ivp(
        rhs, (0, horizon), np.asarray(y0), method="DOP853", rtol=1e-12, atol=1e-12, t_eval=t
    )
    assert sol.success
    outs = [outputs(tk, yk) for tk, yk in zip(sol.t, sol.y.T, strict=True)]
    res = {}
    for dt in grids:
        sub = slice(None, None, round(dt / min(grids)))
        res[dt] = metrics_from_samples(
            t[sub],
            np.stack([o[6] for o in outs])[sub],
            np.stack([o[7] for o in outs])[sub],
            np.stack([o[5] for o in outs])[sub],
            horizon=horizon,
            tail=tail,
            obs_dt=dt,
            envelope_dt=max(0.5, dt),
        )
    return res if isinstance(obs_dt, tuple) else res[obs_dt]


def test_ultimate_bound_matches_dop853_reference(paper, key):
    """ETDRK4 at dt = 0.25 s (ten times RK4's step) passes the 1e-4 gate on every metric."""
    opts = EngineOptions(dt=0.25).resolve(paper.system, paper.params, check=False)
    assert opts.integrator == "exp" and opts.horizon == 60.0 and opts.tail == 20.0
    eng = BatchEngine(paper.system, opts)
    Y0 = _initial_block(paper.system, paper.initial, key, 2)
    got = finalize(jax.jit(eng.run)(paper.params, Y0), opts)
    for i in range(Y0.shape[1]):
        ref = _reference_metrics(paper, Y0[:, i], 60.0, 20.0)
        for name in ("ultimate_bound", "ultimate_bound_3", "previous_window_max", "final_error"):
            assert got[name][i] == pytest.approx(ref[name], rel=1e-4), name
        # the linear part is exact, so the transient's metrics are accurate too
        for name in ("peak_error", "peak_observer_error", "control_energy"):
            assert got[name][i] == pytest.approx(ref[name], rel=1e-4), name
        assert got["settling_time"][i] == pytest.approx(ref["settling_time"], abs=0.51)
        assert got["settled"][i] == ref["settled"] and not got["failed"][i]


def _pilot_states(ex, n, seed=0):
    key = jax.random.PRNGKey(seed)
    return _initial_block(ex.system, formjax.InitialConditions(), key, n)


@pytest.fixture(scope="module")
def ref30(paper):
    """DOP853 metrics of the study's first two runs (seed 0), 30 s, tail 10 s, on the
    0.05 s and the 0.5 s grids (one solve per run)."""
    Y0 = _pilot_states(paper, 2)
    return Y0, [_reference_metrics(paper, Y0[:, i], 30.0, 10.0, (0.05, 0.5)) for i in range(2)]


_RUNNERS: dict = {}


def _runner(system, opts):
    """The jitted engine of ``opts`` (how its step was chosen aside), one per module: the
    gains and gamma are arguments, so the cases that choose the same step share it."""
    import dataclasses

    key = dataclasses.replace(opts, accuracy=None)
    if key not in _RUNNERS:
        _RUNNERS[key] = jax.jit(BatchEngine(system, key).run)
    return _RUNNERS[key]


@pytest.mark.parametrize("stiffer", [False, True])
def test_automatic_step_meets_its_tolerance(paper, stiffer, ref30):
    """The step chosen by accuracy gives the ultimate bound to rtol against DOP853, on the
    example and on a stiffer, more nonlinear variant (observer gain x 2, gamma x 10)."""
    import types

    params = paper.params
    if stiffer:
        params = params._replace(observer_gain=2.0 * params.observer_gain, gamma=np.float64(0.3))
    ex = types.SimpleNamespace(system=paper.system, params=params)
    rtol = 1e-5
    opts = EngineOptions(horizon=30.0, tail=10.0, rtol=rtol, pilot_runs=8).resolve(
        paper.system, params
    )
    acc = opts.accuracy
    assert acc.rule == "accuracy" and acc.dt == opts.dt and acc.estimated_error <= rtol
    Y0, refs = ref30
    got = _runner(paper.system, opts)(params, Y0).ultimate_bound
    for i in range(2):
        if stiffer:
            ref = _reference_metrics(ex, Y0[:, i], 30.0, 10.0)["ultimate_bound"]
        else:
            ref = refs[i][0.05]["ultimate_bound"]
        assert abs(float(got[i]) / ref - 1) <= rtol, (i, opts.dt)


def test_coarse_observation_grid_is_right(paper, ref30):
    """obs_dt = 0.5 s: the bound on that grid (a max over fewer points) to rtol. The
    bounds are the pilot's own compiled engine at the chosen step (the same kernel and
    metric, no other program compiled), on its 8 runs, the first two against DOP853."""
    from formjax.engine import _pilot_bounds

    opts = EngineOptions(horizon=30.0, tail=10.0, obs_dt=0.5, pilot_runs=8).resolve(
        paper.system, paper.params
    )
    Y0, refs = ref30
    Y8 = _pilot_states(paper, 8)
    np.testing.assert_array_equal(Y8[:, :2], Y0)
    got, ok = _pilot_bounds(paper.system, paper.params, opts, opts.dt, Y8, None)
    assert ok.all()
    for i in range(2):
        ref = refs[i][0.5]["ultimate_bound"]
        assert abs(float(got[i]) / ref - 1) <= opts.rtol


def test_large_gamma_is_right_or_refused(paper):
    """gamma = 1000: refused with the reason, or right to rtol. The budget (1,000 steps on
    the 30 s horizon of the tests above, whose pilot programs it reuses: gamma is an
    argument of the program) is one the example's own gamma meets, so a refusal is
    gamma's doing."""
    import types

    params = paper.params._replace(gamma=np.float64(1000.0))
    base = EngineOptions(horizon=30.0, tail=10.0, pilot_runs=8, max_steps=1_000)
    nominal = base.resolve(paper.system, paper.params)
    assert nominal.accuracy.estimated_error <= base.rtol
    try:
        opts = base.resolve(paper.system, params)
    except StepSizeError as err:
        assert "gamma = 1000" in str(err) and "max_steps" in str(err)
        return
    ex = types.SimpleNamespace(system=paper.system, params=params)
    Y0 = _pilot_states(ex, 2)
    got = jax.jit(BatchEngine(paper.system, opts).run)(params, Y0).ultimate_bound
    for i in range(2):
        ref = _reference_metrics(ex, Y0[:, i], 30.0, 10.0)["ultimate_bound"]
        assert abs(float(got[i]) / ref - 1) <= opts.rtol


# --- gradients -------------------------------------------------------------------------------


def test_gradients_forward_reverse_and_finite_differences(paper, key):
    opts = EngineOptions(horizon=0.5, tail=0.25, soft_temperature=0.002, checkpoint=True, dt=0.05)
    opts = opts.resolve(paper.system, paper.params, check=False)
    assert opts.integrator == "exp"  # matrix functions differentiated inside the program
    eng = BatchEngine(paper.system, opts)
    Y0 = _initial_block(paper.system, paper.initial, key, 2)

    def loss(c, gamma):
        p = paper.params._replace(c=c, gamma=gamma)
        return jnp.mean(eng.run(p, Y0).soft_bound)

    c0, g0 = jnp.asarray(6.0), jnp.asarray(0.03)
    rev = jax.jit(jax.grad(loss, argnums=(0, 1)))(c0, g0)
    # forward mode along each axis; its primal output is the loss at the shifted points of
    # the central differences (one program for both)
    jvp = jax.jit(lambda c, g, dc, dg: jax.jvp(loss, (c, g), (dc, dg)))
    one, zero = jnp.asarray(1.0), jnp.asarray(0.0)
    fwd = (jvp(c0, g0, one, zero)[1], jvp(c0, g0, zero, one)[1])
    np.testing.assert_allclose(rev, fwd, rtol=1e-9)
    hc, hg = 1e-5, 1e-6

    def lj(c, g):
        return jvp(c, g, zero, zero)[0]

    fd_c = (lj(c0 + hc, g0) - lj(c0 - hc, g0)) / (2 * hc)
    fd_g = (lj(c0, g0 + hg) - lj(c0, g0 - hg)) / (2 * hg)
    np.testing.assert_allclose(rev, (fd_c, fd_g), rtol=1e-5)
    assert np.all(np.isfinite(rev))


def test_new_params_do_not_recompile(paper, block5):
    Y0, f, _ = block5
    n = f._cache_size()
    f(paper.params._replace(c=np.float64(7.0), gamma=np.float64(0.05)), Y0)
    assert f._cache_size() == n


# --- failure flag and guards -------------------------------------------------------------------


def test_diverging_run_is_flagged_failed(key):
    ex = formjax.paper_example(a_row2="one")  # A = [[-1, 1], [1, 0]] has eigenvalue 0.618
    params = ex.params._replace(c=np.float64(0.0))
    opts = EngineOptions(horizon=40.0, tail=10.0, dt=0.25).resolve(ex.system, params, check=False)
    eng = BatchEngine(ex.system, opts)
    out = finalize(jax.jit(eng.run)(params, _initial_block(ex.system, ex.initial, key, 2)), opts)
    assert out["failed"].all() and not out["settled"].any()
    assert np.isnan(out["settling_time"]).all()


def test_stability_guard_and_automatic_dt(paper):
    h_max = rk4_stability_limit(paper.system, paper.params)
    # fastest mode of the example: about -58.5 (real), RK4's real limit 2.785
    assert 0.04 < h_max < 2.8 / 58.0
    with pytest.raises(ValueError, match=r"exceeds 0\.95 x the RK4 stability limit"):
        EngineOptions(dt=0.05, integrator="rk4").resolve(paper.system, paper.params)
    # the fastest mode (-58.5) is an observer mode S - lambda L B F: scale the observer gain
    fast = paper.params._replace(observer_gain=2.0 * paper.params.observer_gain)
    h_fast = rk4_stability_limit(paper.system, fast)
    assert h_fast < 0.7 * h_max
    auto = EngineOptions(integrator="rk4", step="stability").resolve(paper.system, fast)
    assert auto.accuracy.rule == "stability"
    k = round(0.05 / auto.dt)
    assert auto.dt <= 0.6 * h_fast < 0.05 / (k - 1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(tail=80.0), "`tail` = 80.0 s must be < `horizon`"),
        (dict(dt=0.0), "`dt` must be a finite number > 0"),
        (dict(dt=-0.01), "`dt` must be a finite number > 0"),
        (dict(dt=0.03), r"`dt` = 0\.03 must be obs_dt / k or k obs_dt"),
        (dict(dt=0.1, integrator="rk4"), r"RK4 needs `dt` <= `obs_dt`"),
        (dict(dt=0.2), r"`dt` = 0\.2 must divide `envelope_dt`"),
        (dict(integrator="euler"), "`integrator` must be one of 'auto', 'exp', 'rk4'"),
        (dict(integrator="exp", step="stability"), "`step` = 'stability' is RK4's rule"),
        (dict(rtol=0.0), "`rtol` must be a finite number > 0"),
        (dict(horizon=60.01), "`horizon` = 60.01 must be a positive integer multiple"),
        (dict(laplacian="lu"), "`laplacian` must be one of 'auto', 'dense', 'sparse'"),
        (dict(horizon=-1.0), "`horizon` must be a finite number > 0"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EngineOptions(**kwargs)


def test_bad_initial_block_shape(short_engine, paper):
    with pytest.raises(ValueError, match=r"`Y0` must have shape \(D, B\) = \(26, B\)"):
        short_engine.run(paper.params, jnp.zeros((25, 3)))


def test_float32_mode_runs_in_float32_and_agrees_with_float64(paper, block5):
    def cast(dtype):
        return jax.tree_util.tree_map(
            lambda a: (
                jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a
            ),
            paper.params,
        )

    Y0, run, o64 = block5
    o32 = run(cast(jnp.float32), Y0.astype(jnp.float32))
    assert o32.ultimate_bound.dtype == jnp.float32
    np.testing.assert_allclose(o32.ultimate_bound, o64.ultimate_bound, rtol=1e-3)
