"""The closed-loop vector field: independent references, the identities (14)/(16), jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _paper_reference import (
    A0,
    B0,
    F0,
    K0,
    L0,
    PAPER_ADJ,
    S0,
    laplacian_block,
    linear_error_matrix,
    numpy_rhs,
    ring,
)

import formjax
from formjax.dynamics import vector_field
from formjax.simulate import simulate


def _random_state(rng, N=4, n=2, s=2, leader=True):
    return formjax.State(
        leader=jnp.asarray(rng.normal(size=n) if leader else np.zeros(n)),
        x=jnp.asarray(rng.uniform(-20, 20, size=(N, n))),
        w=jnp.asarray(rng.normal(size=(N, s))),
        eta=jnp.asarray(rng.normal(size=(N, s)) * 10),
    )


def _flat(y):
    return np.concatenate([np.asarray(a).ravel() for a in y])


@pytest.mark.parametrize("a_row2", ["zero", "one"])
def test_vector_field_matches_numpy_reference(a_row2):
    """f(t, y) equals a NumPy right-hand side written from (1), (2), (5), (6)."""
    ex = formjax.paper_example(a_row2=a_row2, gamma=0.05)
    A = A0.copy()
    if a_row2 == "one":
        A[1, 0] = 1.0
    rhs = numpy_rhs(PAPER_ADJ, A, B0, F0, S0, 6.0, K0, L0, 0.05)
    rng = np.random.default_rng(1)
    f = jax.jit(vector_field)
    for t in (0.0, 0.7, 13.1):
        y = _random_state(rng)
        got = _flat(f(t, y, (ex.system, ex.params)))
        np.testing.assert_allclose(got, rhs(t, _flat(y)), rtol=1e-12, atol=1e-10)


def test_graph_blocks_and_relative_state(paper):
    """L1 from its definition; z_i = sum_j a_ij [(x_i - d_i) - (x_j - d_j)] = (L1 e)_i (5)."""
    system = paper.system
    np.testing.assert_array_equal(np.asarray(system.L1), laplacian_block(PAPER_ADJ))
    rng = np.random.default_rng(2)
    y = _random_state(rng)
    t = 1.3
    d, _ = ring(t)
    xs = np.vstack([np.asarray(y.leader), np.asarray(y.x)])
    ds = np.vstack([np.zeros(2), d])
    z = np.array(
        [
            sum(PAPER_ADJ[i, j] * ((xs[i] - ds[i]) - (xs[j] - ds[j])) for j in range(5))
            for i in range(1, 5)
        ]
    )
    np.testing.assert_allclose(np.asarray(system.relative_state(t, y, paper.params)), z, atol=1e-12)
    e = np.asarray(system.formation_error(t, y, paper.params))
    np.testing.assert_allclose(e, np.asarray(y.x) - d - np.asarray(y.leader)[None, :], atol=1e-12)
    np.testing.assert_allclose(laplacian_block(PAPER_ADJ) @ e, z, atol=1e-10)


def test_command_input_satisfies_condition_9(paper):
    """Remark 3: B v_i + A d_i - d_i' = 0 for the paper's ring formation."""
    for t in (0.0, 0.4, 2.0, 17.5):
        v = np.asarray(paper.system.command_input(t, paper.params))
        d, dd = ring(t)
        np.testing.assert_allclose(v @ B0.T + d @ A0.T - dd, 0.0, atol=1e-12)


def test_error_system_matrix_against_blockwise_reference(paper):
    """error_system_matrix equals (14)/(16) assembled block by block (docs/theory.md)."""
    M = formjax.error_system_matrix(paper.system, paper.params)
    ref = linear_error_matrix(PAPER_ADJ, A0, B0, F0, S0, 6.0, K0, L0)
    np.testing.assert_allclose(M, ref, atol=1e-14)
    eig = np.linalg.eigvals(ref)
    assert eig.real.min() == pytest.approx(-58.5, abs=0.05)
    assert eig.real.max() == pytest.approx(-0.086, abs=0.001)


def test_identities_14_and_16_along_a_trajectory(paper):
    """de/dt and dw_til/dt computed by the model equal the right-hand sides of (14) and (16).

    The model's derivatives are the total time derivatives of formation_error and
    observer_error along the vector field (a JVP with tangent (1, f)); the right-hand
    sides are written from the equations with eps_i = phi(x_i) - phi(x_0).
    """
    system, params = paper.system, paper.params
    y0 = formjax.sample_run(jax.random.PRNGKey(3), 0, system, paper.initial)
    y0 = y0._replace(leader=jnp.array([0.4, -0.3]))  # a moving leader exercises eps
    traj = simulate(system, params, y0, 8.0, n_save=41)
    assert bool(traj.ok)

    def total_derivative(fn, t, y):
        dy = system.vector_field(t, y, params)
        return jax.jvp(lambda tt, yy: fn(tt, yy, params), (t, y), (jnp.ones_like(t), dy))[1]

    lap = laplacian_block(PAPER_ADJ)
    g = 0.03
    worst_e = worst_w = 0.0
    for k in range(0, 41, 4):
        t = traj.ts[k]
        y = jax.tree_util.tree_map(lambda a, k=k: a[k], traj.ys)
        de = np.asarray(total_derivative(system.formation_error, t, y))
        dwt = np.asarray(total_derivative(system.observer_error, t, y))
        e = np.asarray(traj.formation_error[k])
        wt = np.asarray(traj.observer_error[k])
        x, x0 = np.asarray(y.x), np.asarray(y.leader)
        eps = g * np.sin(x) - g * np.sin(x0)[None, :]
        rhs14 = e @ A0.T + 6.0 * (lap @ e) @ (B0 @ K0).T + eps - wt @ (B0 @ F0).T
        rhs16 = wt @ S0.T - (lap @ wt) @ (L0 @ B0 @ F0).T + (lap @ eps) @ L0.T
        worst_e = max(worst_e, np.max(np.abs(de - rhs14)) / max(1.0, np.max(np.abs(rhs14))))
        worst_w = max(worst_w, np.max(np.abs(dwt - rhs16)) / max(1.0, np.max(np.abs(rhs16))))
    assert worst_e < 1e-10
    assert worst_w < 1e-10


def test_jitted_vector_field_does_not_recompile(paper):
    traces = []

    def counted(t, y, args):
        traces.append(1)
        return vector_field(t, y, args)

    f = jax.jit(counted)
    y = _random_state(np.random.default_rng(4))
    a = f(0.5, y, (paper.system, paper.params))
    for p in (
        paper.params._replace(c=np.float64(9.0)),
        paper.params._replace(K=np.array([[0.1, -1.0]])),
        paper.params._replace(observer_gain=np.array([[0.0, 10.0], [0.0, 1.0]])),
        paper.params._replace(gamma=np.float64(0.05)),
    ):
        b = f(0.5, y, (paper.system, p))
        assert not np.allclose(_flat(a), _flat(b))
    assert len(traces) == 1
    assert f._cache_size() == 1


def test_make_params_and_state_errors(paper):
    system = paper.system
    with pytest.raises(formjax.ShapeError, match=r"`K` must have shape \(1, 2\), got \(2, 1\)"):
        system.make_params(6.0, np.zeros((2, 1)), L0)
    with pytest.raises(formjax.ShapeError, match=r"`observer_gain` must have shape \(2, 2\)"):
        system.make_params(6.0, K0, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="`c` must be finite and >= 0"):
        system.make_params(-1.0, K0, L0)
    with pytest.raises(ValueError, match="`gamma` must be finite"):
        system.make_params(6.0, K0, L0, gamma=np.inf)
    with pytest.raises(formjax.ShapeError, match=r"`S_true` must have shape \(2, 2\)"):
        system.make_params(6.0, K0, L0, S_true=np.eye(3))
    y = _random_state(np.random.default_rng(5))
    with pytest.raises(formjax.ShapeError, match=r"state.eta must have shape \(4, 2\)"):
        system.check_state(y._replace(eta=jnp.zeros((4, 3))))


def test_system_construction_errors():
    model = formjax.paper_model()
    with pytest.raises(formjax.ShapeError, match="3 followers, the graph has 4"):
        formjax.FormationSystem(model, formjax.paper_graph(), formjax.paper_formation(3))


def test_observer_initial_state(paper):
    y = _random_state(np.random.default_rng(6))
    target = jnp.asarray(np.random.default_rng(7).normal(size=(4, 2)))
    eta0 = paper.system.observer_initial_state(0.0, y.x, y.leader, paper.params, target)
    w_hat = paper.system.observer_error(0.0, y._replace(eta=eta0), paper.params) + y.w
    np.testing.assert_allclose(np.asarray(w_hat), np.asarray(target), atol=1e-12)
