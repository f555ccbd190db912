"""Agent model, exosystem and formation: every assumption check, triggered and matched."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from _paper_reference import A0, B0, F0, S0, ring

import formjax
from formjax.model import (
    AgentModel,
    Formation,
    check_formation_feasibility,
    estimate_lipschitz,
    input_decomposition,
)


def model(**kw):
    args = dict(A=A0, B=B0, F=F0, S=S0, nonlinearity=jnp.sin, gamma=0.03)
    args.update(kw)
    return AgentModel(**args)


def test_paper_model_dimensions():
    m = model()
    assert (m.n, m.m, m.s) == (2, 1, 2)
    x = jnp.array([0.3, -1.2])
    np.testing.assert_allclose(np.asarray(m.phi(x)), 0.03 * np.sin([0.3, -1.2]))
    np.testing.assert_allclose(np.asarray(m.phi(x, gamma=0.05)), 0.05 * np.sin([0.3, -1.2]))
    m1 = formjax.paper_model("one", gamma=0.05)
    np.testing.assert_array_equal(m1.A, [[-1.0, 1.0], [1.0, 0.0]])
    assert m1.gamma == 0.05
    with pytest.raises(ValueError, match="`a_row2` must be 'zero'"):
        formjax.paper_model("two")


@pytest.mark.parametrize(
    ("kw", "pattern"),
    [
        ({"A": np.zeros((2, 3))}, r"`A` must be square \(n, n\), got \(2, 3\)"),
        ({"B": np.zeros((3, 1))}, r"`B` must have shape \(2, \?\), got \(3, 1\)"),
        ({"F": np.zeros((2, 2))}, r"`F` must have shape \(1, 2\), got \(2, 2\)"),
        ({"S": np.zeros((2, 3))}, r"`S` must be square \(s, s\), got \(2, 3\)"),
    ],
)
def test_shape_errors(kw, pattern):
    with pytest.raises(formjax.ShapeError, match=pattern):
        model(**kw)


def test_controllability():
    with pytest.raises(formjax.ControllabilityError, match=r"\(A, B\) must be controllable"):
        model(A=np.diag([-1.0, -2.0]), B=[[1.0], [0.0]])


def test_observability():
    with pytest.raises(formjax.ObservabilityError, match=r"\(S, BF\) must be observable"):
        model(F=[[0.0, 0.0]])
    # a second, invisible oscillator: S block-diagonal, F only sees the first block
    S = np.zeros((4, 4))
    S[:2, :2] = S0
    S[2:, 2:] = 2 * S0
    with pytest.raises(formjax.ObservabilityError, match="rank 2 < s = 4"):
        model(S=S, F=[[1.0, 1.0, 0.0, 0.0]])


def test_assumption1_imaginary_axis():
    S = np.array([[0.1, -1.0], [1.0, 0.1]])
    with pytest.raises(formjax.ExosystemAssumptionError, match=r"Assumption 1.*imaginary axis"):
        model(S=S)


def test_assumption1_distinct():
    # a ramp (Jordan block at 0): observable through BF, on the axis, but repeated
    S = np.array([[0.0, 1.0], [0.0, 0.0]])
    with pytest.raises(formjax.ExosystemAssumptionError, match=r"Assumption 1.*distinct"):
        model(S=S, F=[[1.0, 0.0]])


def test_nonlinearity_checks():
    with pytest.raises(formjax.NonlinearityError, match=r"phi\(0\) = 0 is required"):
        model(nonlinearity=jnp.cos)
    with pytest.raises(formjax.NonlinearityError, match=r"must map shape \(2,\) to \(2,\)"):
        model(nonlinearity=lambda x: x[:1])
    with pytest.raises(formjax.NonlinearityError, match=r"traced array of shape \(2,\) failed"):
        model(nonlinearity=lambda x: x @ jnp.ones((3, 3)))
    with pytest.raises(formjax.NonlinearityError, match=r"np.sin is a NumPy ufunc.*use jnp.sin"):
        model(nonlinearity=np.sin)
    with pytest.raises(formjax.NonlinearityError, match="`nonlinearity` must be JAX-traceable"):
        model(nonlinearity=lambda x: np.tanh(np.asarray(x)))
    with pytest.raises(formjax.NonlinearityError, match="`nonlinearity` must be JAX-traceable"):
        model(nonlinearity=lambda x: x if float(x[0]) > 0 else -x)
    with pytest.raises(TypeError, match="`nonlinearity` must be callable"):
        model(nonlinearity=1.0)
    with pytest.raises(ValueError, match="`gamma` must be finite and >= 0"):
        model(gamma=-0.1)


def test_lipschitz_warning():
    with pytest.warns(formjax.LipschitzWarning, match=r"above the declared gamma = 0.1"):
        model(nonlinearity=lambda x: 3.0 * jnp.sin(x), gamma=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model()  # sin is 1-Lipschitz: no warning
        model(nonlinearity=lambda x: 3.0 * jnp.sin(x), gamma=0.1, check_lipschitz=False)


def test_estimate_lipschitz_is_a_lower_bound():
    est = estimate_lipschitz(jnp.sin, 2)
    assert 0.99 < est <= 1.0 + 1e-9
    lin = np.array([[2.0, 1.0], [0.0, 3.0]])
    est = estimate_lipschitz(lambda x: jnp.asarray(lin) @ x, 2)
    assert est == pytest.approx(np.linalg.norm(lin, 2), rel=1e-6)


def test_input_decomposition():
    for B in (B0, np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])):
        bbar, btil = input_decomposition(B)
        np.testing.assert_allclose(bbar @ B, np.eye(B.shape[1]), atol=1e-12)
        np.testing.assert_allclose(btil @ B, 0.0, atol=1e-12)
        assert abs(np.linalg.det(np.vstack([bbar, btil]))) > 1e-6


def test_formation_value_and_rate():
    f = formjax.paper_formation()
    for t in (0.0, 1.1, 7.0):
        d, dd = f.value_and_rate(t)
        rd, rdd = ring(t)
        np.testing.assert_allclose(np.asarray(d), rd, atol=1e-14)
        np.testing.assert_allclose(np.asarray(dd), rdd, atol=1e-14)
        # Assumption 2: ||d(t)|| = 2 sqrt(3) for the paper's ring
        assert np.linalg.norm(np.asarray(d)) == pytest.approx(2 * np.sqrt(3))
    with pytest.raises(
        formjax.ShapeError, match=r"shape \(n_followers, n\) = \(4, 2\) .* got \(2, 4\)"
    ):
        Formation(lambda t, p: jnp.zeros((2, 4)), None, n_followers=4, n=2)


def test_formation_must_be_traceable_and_may_be_unhashable():
    def branches(t, p):  # Python control flow on t
        return jnp.zeros((4, 2)) + (1.0 if t > 1.0 else 0.0)

    with pytest.raises(ValueError, match="`formation` must be JAX-traceable in t"):
        Formation(branches, None, n_followers=4, n=2)

    class Ring:  # an unhashable callable runs the same checks op by op
        __hash__ = None

        def __call__(self, t, p):
            return formjax.examples.ring_formation(t, p)

    params = formjax.paper_formation().params
    built = Formation(Ring(), params, n_followers=4, n=2)
    ref = Formation(formjax.examples.ring_formation, params, n_followers=4, n=2)
    for a, b in zip(built.value_and_rate(0.7), ref.value_and_rate(0.7), strict=True):
        np.testing.assert_array_equal(a, b)

    class Sin:
        __hash__ = None

        def __call__(self, x):
            return jnp.sin(x)

    est = formjax.model.estimate_lipschitz
    assert est(Sin(), 2) == est(jnp.sin, 2) and 0.999 < est(jnp.sin, 2) <= 1.0


def test_non_finite_formation_is_rejected():
    from formjax._errors import NonFiniteError

    params = dict(formjax.paper_formation().params, radius=jnp.asarray(np.nan))
    with pytest.raises(NonFiniteError, match=r"`formation` must be finite: d\(0\) = \[\[nan"):
        Formation(formjax.examples.ring_formation, params, n_followers=4, n=2)
    # finite at t = 0, infinite later: the Remark 3 grid check names the time
    late = Formation(lambda t, p: jnp.full((4, 2), jnp.log(5.0 - t)), None, n_followers=4, n=2)
    with pytest.raises(NonFiniteError, match=r"not finite at t = 5"):
        check_formation_feasibility(model(), late, np.linspace(0.0, 10.0, 11))


def _partly_infeasible(t, p):
    """Followers 1, 3, 4 on the paper's ring; follower 2 at [sin t, 0] (not trackable)."""
    ang = t + p["phases"]
    d = jnp.stack([jnp.sin(ang) - jnp.cos(ang), 2.0 * jnp.sin(ang)], axis=-1)
    bad = jnp.stack([jnp.sin(t), 0.0 * t])
    return d.at[1].set(bad)


def test_remark3_feasibility_error_names_worst_follower_and_time():
    f = Formation(_partly_infeasible, {"phases": jnp.arange(4) * jnp.pi / 2}, n_followers=4, n=2)
    m = model()
    ts = np.linspace(0.0, 10.0, 1001)
    # residual of follower 2: Btil (A d - d') with Btil = +-[1, 0]: -sin t - cos t
    resid = np.abs(-np.sin(ts) - np.cos(ts))
    t_worst = ts[np.argmax(resid)]
    with pytest.raises(
        formjax.FormationFeasibilityError,
        match=rf"Remark 3.*reaches 1.41 .*follower 2 at t = {t_worst:.4g} s",
    ):
        check_formation_feasibility(m, f, ts)
    with pytest.raises(formjax.AssumptionError, match="Remark 3"):
        formjax.FormationSystem(m, formjax.paper_graph(), f)
    report = check_formation_feasibility(m, f, ts, raise_on_failure=False)
    assert report.worst_follower == 2
    assert report.max_residual == pytest.approx(resid.max(), rel=1e-12)
    assert report.worst_time == pytest.approx(t_worst)
    ok = check_formation_feasibility(m, formjax.paper_formation(), ts)
    assert ok.max_residual < 1e-12
