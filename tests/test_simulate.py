"""simulate(): accuracy against references formjax did not produce, jit behaviour, failures.

References (tests/_paper_reference.py, no formjax code): ``scipy.linalg.expm`` of the
linear error system (gamma = 0) assembled agent by agent from the paper's (14) and (16),
and scipy's DOP853 on a NumPy right-hand side of (1), (2), (5), (6) with explicit
neighbour sums over the adjacency.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from _paper_reference import A0, B0, F0, K0, L0, PAPER_ADJ, S0, linear_error_matrix, numpy_rhs
from scipy.integrate import solve_ivp

import formjax
from formjax.simulate import (
    STATUS_MAX_STEPS,
    STATUS_NONFINITE,
    STATUS_OK,
    Trajectory,
    simulate,
)


def _flat(y):
    return np.concatenate([np.asarray(y.leader), *(np.asarray(a).ravel() for a in y[1:])])


def _flat_traj(ys):
    T = ys.x.shape[0]
    return np.concatenate([np.asarray(a).reshape(T, -1) for a in ys], axis=1)


@pytest.fixture(scope="module")
def y0():
    ex = formjax.paper_example()
    return formjax.sample_run(jax.random.PRNGKey(7), 0, ex.system, ex.initial)


def test_linear_case_matches_expm(paper, y0):
    """gamma = 0: (e, w_til) = expm(M t) (e0, w_til0), relative error <= 1e-6 over 20 s."""
    system = paper.system
    params = system.make_params(6.0, K0, L0, gamma=0.0)
    ts = np.linspace(0.0, 20.0, 41)
    traj = simulate(system, params, y0, 20.0, saveat=ts)
    assert bool(traj.ok)
    M = linear_error_matrix(PAPER_ADJ, A0, B0, F0, S0, 6.0, K0, L0)
    N = 4
    # initial e and w_til from the definitions, with the paper's d_i(0)
    ang = np.arange(N) * np.pi / 2
    d0 = np.stack([np.sin(ang) - np.cos(ang), 2 * np.sin(ang)], axis=1)
    e0 = np.asarray(y0.x) - d0 - np.asarray(y0.leader)[None, :]
    lap = np.diag(PAPER_ADJ[1:].sum(axis=1)) - PAPER_ADJ[1:, 1:]
    z0 = lap @ e0
    wt0 = np.asarray(y0.eta) + z0 @ L0.T - np.asarray(y0.w)
    ref = np.array(
        [scipy.linalg.expm(M * t) @ np.concatenate([e0.ravel(), wt0.ravel()]) for t in ts]
    )
    got = np.concatenate(
        [
            np.asarray(traj.formation_error).reshape(len(ts), -1),
            np.asarray(traj.observer_error).reshape(len(ts), -1),
        ],
        axis=1,
    )
    err = np.linalg.norm(got - ref, axis=1)
    scale = np.linalg.norm(ref, axis=1)
    assert np.max(err / scale) <= 1e-6
    # the e block alone, too (it is much smaller than w_til early on)
    e_err = np.linalg.norm(got[:, : N * 2] - ref[:, : N * 2], axis=1)
    assert np.max(e_err) <= 1e-6 * np.max(np.linalg.norm(ref[:, : N * 2], axis=1))


def test_nonlinear_case_matches_scipy_dop853(paper, y0):
    """gamma = 0.03: the full state agrees with DOP853 (rtol 1e-10) to 1e-6."""
    system = paper.system
    params = paper.params
    T = 10.0
    ts = np.linspace(0.0, T, 41)  # 41 save times everywhere: one compilation serves all
    rhs = numpy_rhs(PAPER_ADJ, A0, B0, F0, S0, 6.0, K0, L0, 0.03)
    ref = solve_ivp(rhs, (0.0, T), _flat(y0), method="DOP853", rtol=1e-10, atol=1e-10, t_eval=ts)
    assert ref.success
    traj = simulate(system, params, y0, T, saveat=ts)
    assert bool(traj.ok)
    got = _flat_traj(traj.ys)
    scale = np.maximum(1.0, np.max(np.abs(ref.y.T), axis=0))
    assert np.max(np.abs(got - ref.y.T) / scale) <= 1e-6


def test_linear_formation_error_decays(paper, y0):
    """Remark 2: with gamma = 0 the formation error decays below 1e-6 of its initial size."""
    params = paper.system.make_params(6.0, K0, L0, gamma=0.0)
    traj = simulate(paper.system, params, y0, 150.0, n_save=41)
    assert bool(traj.ok)
    e0 = float(traj.error_norm[0])
    assert e0 > 1.0
    assert float(traj.tail_max(10.0)) < 1e-6 * e0


def test_trajectory_outputs_and_tail(paper, y0):
    traj = simulate(paper.system, paper.params, y0, 4.0, n_save=41)
    assert isinstance(traj, Trajectory)
    assert traj.ts.shape == (41,)
    assert traj.ys.x.shape == (41, 4, 2)
    assert traj.formation_error.shape == (41, 4, 2)
    assert traj.observer_error.shape == (41, 4, 2)
    assert traj.control_input.shape == (41, 4, 1)
    assert int(traj.status) == STATUS_OK and traj.message == "ok"
    assert int(traj.num_steps) > 0
    e = np.asarray(traj.formation_error).reshape(41, -1)
    np.testing.assert_allclose(np.asarray(traj.error_norm), np.linalg.norm(e, axis=1))
    # tail max over the last 1 s equals a direct max over ts >= 3
    mask = np.asarray(traj.ts) >= 3.0 - 1e-12
    assert float(traj.tail_max(1.0)) == pytest.approx(np.linalg.norm(e, axis=1)[mask].max())
    w_til = np.asarray(traj.observer_error).reshape(41, -1)
    assert float(traj.tail_max(1.0, "observer_error_norm")) == pytest.approx(
        np.linalg.norm(w_til, axis=1)[mask].max()
    )
    with pytest.raises(ValueError, match="quantity"):
        traj.tail_max(1.0, "u")
    # control input from its definition (5): u = c K z + v - F w_hat
    k = 10
    t = float(traj.ts[k])
    x = np.asarray(traj.ys.x[k])
    ang = t + np.arange(4) * np.pi / 2
    d = np.stack([np.sin(ang) - np.cos(ang), 2 * np.sin(ang)], axis=1)
    dd = np.stack([np.cos(ang) + np.sin(ang), 2 * np.cos(ang)], axis=1)
    lap = np.diag(PAPER_ADJ[1:].sum(axis=1)) - PAPER_ADJ[1:, 1:]
    z = lap @ (x - d - np.asarray(traj.ys.leader[k])[None, :])
    w_hat = np.asarray(traj.ys.eta[k]) + z @ L0.T
    v = (dd - d @ A0.T) @ np.linalg.pinv(B0).T
    u = 6.0 * z @ K0.T + v - w_hat @ F0.T
    np.testing.assert_allclose(np.asarray(traj.control_input[k]), u, rtol=1e-10, atol=1e-10)


def test_argument_errors(paper, y0):
    with pytest.raises(formjax.ShapeError, match=r"state.x must have shape \(4, 2\)"):
        simulate(paper.system, paper.params, y0._replace(x=jnp.zeros((3, 2))), 1.0)
    with pytest.raises(ValueError, match="n_save"):
        simulate(paper.system, paper.params, y0, 1.0, n_save=1)
    with pytest.raises(ValueError, match="max_steps"):
        simulate(paper.system, paper.params, y0, 1.0, max_steps=0)
    with pytest.raises(ValueError, match="saveat"):
        simulate(paper.system, paper.params, y0, 1.0, saveat=[0.0, 2.0])
    with pytest.raises(ValueError, match="t1"):
        simulate(paper.system, paper.params, y0, -1.0)


def test_params_shapes_checked_before_the_solve(paper, y0):
    K_wrong = np.asarray(paper.params.K).T  # (n, m) instead of (m, n)
    with pytest.raises(
        formjax.ShapeError, match=r"`params.K` must have shape \(m, n\) = \(1, 2\), got \(2, 1\)"
    ):
        simulate(paper.system, paper.params._replace(K=K_wrong), y0, 1.0)
    bad_L = np.zeros((2, 3))
    with pytest.raises(formjax.ShapeError, match=r"`params.observer_gain` .* got \(2, 3\)"):
        simulate(paper.system, paper.params._replace(observer_gain=bad_L), y0, 1.0)
    with pytest.raises(TypeError, match="`params` must be a formjax Params"):
        simulate(paper.system, tuple(paper.params), y0, 1.0)


def _late_drift(t, p):
    """The paper's ring; after 70 s follower 1 drifts along x1 alone (violates (26))."""
    ang = t + p["phases"]
    d = jnp.stack([jnp.sin(ang) - jnp.cos(ang), 2.0 * jnp.sin(ang)], axis=-1)
    return d.at[0, 0].add(jnp.where(t > 70.0, (t - 70.0) ** 2, 0.0))


def test_remark3_checked_over_the_whole_horizon(paper, y0):
    phases = jnp.arange(4) * jnp.pi / 2
    formation = formjax.Formation(_late_drift, {"phases": phases}, n_followers=4, n=2)
    grid = np.linspace(0.0, 60.0, 601)
    system = formjax.FormationSystem(
        paper.system.model, formjax.paper_graph(), formation, feasibility_grid=grid
    )
    assert system.feasibility_horizon == 60.0
    params = system.make_params(6.0, K0, L0)
    with pytest.raises(
        formjax.FormationFeasibilityError,
        match=r"horizon t1 = 80 s reaches beyond .* \(0 to 60 s\).*Remark 3.*follower 1",
    ):
        simulate(system, params, y0, 80.0, n_save=3)
    from formjax.simulate import check_horizon

    check_horizon(system, params, 69.0)  # feasible up to 70 s: no error


def test_one_run_does_not_recompile(y0):
    """jit of one run, and the eager entry point, compile once for new c, K, observer gain.

    The (static) nonlinearity is only called while JAX traces, so counting its calls
    counts traces.
    """
    calls = []

    def counting_sin(x):
        calls.append(1)
        return jnp.sin(x)

    model = formjax.AgentModel(A0, B0, F0, S0, counting_sin, 0.03, check_lipschitz=False)
    system = formjax.FormationSystem(model, formjax.paper_graph(), formjax.paper_formation())
    params = system.make_params(6.0, K0, L0)
    p2 = params._replace(
        c=np.float64(7.5),
        K=np.array([[0.05, -0.7]]),
        observer_gain=np.array([[0.0, 20.0], [0.0, 1.5]]),
        gamma=np.float64(0.05),
    )
    run = jax.jit(lambda system, params, y: simulate(system, params, y, 2.0, n_save=11))
    a = run(system, params, y0)
    traced = len(calls)
    assert traced > 0
    b = run(system, p2, y0)
    assert run._cache_size() == 1
    assert len(calls) == traced
    assert not np.allclose(np.asarray(a.ys.x), np.asarray(b.ys.x))

    simulate(system, params, y0, 2.0, n_save=11)
    traced = len(calls)
    simulate(system, p2, y0, 3.0, n_save=11)
    simulate(system, params._replace(observer_gain=0.5 * L0), y0, 2.0, n_save=11)
    # a system rebuilt with other values (model gamma, A's second row) reuses the compilation
    A1 = np.array([[-1.0, 1.0], [1.0, 0.0]])
    model1 = formjax.AgentModel(A1, B0, F0, S0, counting_sin, 0.05, check_lipschitz=False)
    system1 = formjax.FormationSystem(model1, formjax.paper_graph(), formjax.paper_formation())
    traced = len(calls)  # construction evaluated phi(0) once
    simulate(system1, system1.make_params(6.0, K0, L0), y0, 2.0, n_save=11)
    assert len(calls) == traced


def test_max_steps_reported_not_raised(paper, y0):
    traj = simulate(paper.system, paper.params, y0, 20.0, n_save=41, max_steps=2000)
    assert int(traj.status) == STATUS_MAX_STEPS
    assert not bool(traj.ok)
    assert "max_steps" in traj.message
    assert not np.isfinite(float(traj.tail_max(1.0)))


def test_divergence_reported_not_raised(paper, y0):
    """An unstable gain and a nan initial state are flagged, never raised (under vmap)."""

    def one(K, y):
        return simulate(
            paper.system, paper.params._replace(K=K), y, 10.0, n_save=41, max_steps=2000
        )

    Ks = jnp.stack([jnp.asarray(K0), jnp.array([[0.0, 60.0]]), jnp.asarray(K0)])
    ys = jax.tree_util.tree_map(lambda a: jnp.stack([a, a, a]), y0)
    ys = ys._replace(x=ys.x.at[2, 0, 0].set(jnp.nan))
    batch = jax.jit(jax.vmap(one))(Ks, ys)
    np.testing.assert_array_equal(np.asarray(batch.ok), [True, False, False])
    np.testing.assert_array_equal(
        np.asarray(batch.status), [STATUS_OK, STATUS_NONFINITE, STATUS_NONFINITE]
    )
    assert np.isfinite(float(batch.tail_max(2.0)[0]))
    assert not np.any(np.isfinite(np.asarray(batch.tail_max(2.0)[1:])))


def test_solver_choice_is_honoured(paper, y0):
    """Another solver with a constant step reproduces the default run."""
    ts = np.linspace(0.0, 1.0, 41)
    ref = simulate(paper.system, paper.params, y0, 1.0, saveat=ts)
    alt = simulate(
        paper.system,
        paper.params,
        y0,
        1.0,
        saveat=ts,
        solver=diffrax.Dopri5(),
        stepsize_controller=diffrax.ConstantStepSize(),
        dt0=1e-3,
    )
    assert bool(alt.ok)
    assert int(alt.num_steps) == 1000
    scale = np.max(np.abs(_flat_traj(ref.ys)))
    assert np.max(np.abs(_flat_traj(alt.ys) - _flat_traj(ref.ys))) < 1e-8 * scale


def test_forward_mode_gradient_matches_finite_differences(paper, y0):
    """d/dc of sum ||e(t_k)||^2 by jacfwd (ForwardMode adjoint) equals central differences."""

    def loss(c, adjoint=None):
        p = paper.params._replace(c=c)
        traj = simulate(paper.system, p, y0, 2.0, n_save=41, adjoint=adjoint)
        return jnp.sum(traj.error_norm**2)

    c = jnp.asarray(6.0)
    grad = float(jax.jacfwd(lambda c: loss(c, diffrax.ForwardMode()))(c))
    h = 1e-4
    fd = float((loss(c + h) - loss(c - h)) / (2 * h))  # reuses the default compilation
    assert grad == pytest.approx(fd, rel=1e-6)
