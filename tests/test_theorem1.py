"""Theorem 1 is written once (formjax.theorem1): perturb one definition, every consumer moves.

The identities used are exact consequences of the formulas, not of formjax's code: r1
enters Theorem 1 only through ``2 gamma^2 r1`` (in (12), (24) and the bound), so doubling
r1 at gamma is the same as keeping r1 at ``gamma sqrt 2``; (13), M1 (25) and L (11)
depend on r2 as written in the paper, rebuilt here by hand.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax
from formjax import theorem1 as t1
from formjax.synthesis import (
    check_certificate,
    feasibility_map,
    largest_certifiable_gamma,
    necessary_conditions,
    synthesize,
)
from formjax.synthesis_autodiff import differentiable_synthesis
from formjax.tuning import CertifiedObjective

DESIGN = dict(c=6.0, kappa=0.03, p1=400.0, kappa1=1e-4)
GAMMA = 0.004


@pytest.fixture(scope="module")
def system():
    return formjax.paper_example(gamma=GAMMA).system


def _consumers(system, gamma):
    """Every consumer's Theorem 1 numbers at (DESIGN, gamma), by their public entry points."""
    des = synthesize(system, gamma=gamma, **DESIGN)
    cert = check_certificate(system, des.W, des.M, des.scalars, des.lemma)
    conds = necessary_conditions(system, des.scalars, des.lemma)
    fm = feasibility_map(system, c=6.0, gamma=gamma, kappa=[0.03], p1=[300.0], kappa1=1e-4)
    lim = largest_certifiable_gamma(system, c=6.0, kappa_grid=np.logspace(-2.5, -1, 3))
    f = differentiable_synthesis(system)
    th = jnp.array([6.0, 0.03, 400.0, gamma, 1e-4])
    out = f(th)
    dK = jax.jacfwd(lambda t: f(t)["e_bound"])(th)
    obj = CertifiedObjective(system, gamma=gamma)
    loss = obj.loss_and_aux(jnp.array([6.0, 0.03, 400.0, 1e-4]))[0]
    return {
        "design_r1": des.r1,
        "design_K": des.K,
        "design_bound": des.bound.e_bound,
        "cert_lmi12": cert.lmi12_max_eig,
        "cert_P1": cert.P1_margin,
        "cond12": conds[0].value,
        "map_margin12": fm.margin12[0, 0],
        "gamma_max": lim.gamma_max,
        "autodiff_r1": float(out["r1"]),
        "autodiff_K": np.asarray(out["K"]),
        "autodiff_bound": float(out["e_bound"]),
        "autodiff_dbound": np.asarray(dK),
        "tuner_loss": float(loss),
    }


def test_doubling_r1_moves_every_consumer_together(system, monkeypatch):
    base = _consumers(system, GAMMA)
    orig = t1.r1
    monkeypatch.setattr(t1, "r1", lambda **kw: 2.0 * orig(**kw))
    patched = _consumers(system, GAMMA)
    monkeypatch.setattr(t1, "r1", orig)
    # every value moved ...
    for k in base:
        assert not np.allclose(patched[k], base[k], rtol=1e-6, atol=0), k
    # ... and by exactly the amount the formulas say: r1 -> 2 r1 equals gamma -> gamma sqrt 2
    ref = _consumers(system, GAMMA * np.sqrt(2.0))
    for k in base:
        if k in ("design_r1", "autodiff_r1"):
            assert patched[k] == pytest.approx(2.0 * base[k], rel=1e-12), k
        elif k == "gamma_max":
            assert patched[k] == pytest.approx(base[k] / np.sqrt(2.0), rel=1e-6), k
        elif k == "autodiff_dbound":
            # d/dgamma differs by the chain rule factor; the other entries are equal
            a, b = patched[k], ref[k]
            np.testing.assert_allclose(a[[0, 1, 2, 4]], b[[0, 1, 2, 4]], rtol=1e-5)
            np.testing.assert_allclose(a[3], np.sqrt(2.0) * b[3], rtol=1e-5)
        elif k == "map_margin12":
            assert patched[k] == pytest.approx(ref[k], rel=1e-4, abs=1e-8), k
        else:
            np.testing.assert_allclose(patched[k], ref[k], rtol=1e-7, err_msg=k)


def test_perturbed_r2_reaches_13_m1_and_observer_gain(system, monkeypatch):
    orig = t1.r2
    monkeypatch.setattr(t1, "r2", lambda **kw: 1.1 * orig(**kw))
    des = synthesize(system, gamma=GAMMA, **DESIGN)
    q = formjax.lemma1(system.L1, "paper")
    r2_hand = 1.1 * (2 * 400.0 / 6.0 - q.q_max / (0.03 * q.q_min))
    assert des.r2 == pytest.approx(r2_hand, rel=1e-12)
    S, B, F = (np.asarray(a) for a in (system.S, system.B, system.F))
    X = (B @ F).T @ (B @ F)
    M = des.M
    lmi13 = M @ S + S.T @ M - r2_hand * X + (des.r3 + 1e-4 / q.q_min) * np.eye(2)
    assert des.certificate.lmi13_max_eig == pytest.approx(np.linalg.eigvalsh(lmi13).max())
    m1 = lmi13 - 1e-4 / q.q_min * np.eye(2)
    assert des.certificate.M1_margin == pytest.approx(
        np.linalg.eigvalsh(m1).max() + 1e-4 / q.q_min, rel=1e-9
    )
    mu = 1.0  # min over eigenvectors of S of |B F v|^2 for this S, F
    cond13 = necessary_conditions(system, des.scalars, des.lemma)[1]
    assert cond13.value == pytest.approx((des.r3 + 1e-4 / q.q_min) / (r2_hand * mu), rel=1e-9)
    out = differentiable_synthesis(system)(jnp.array([6.0, 0.03, 400.0, GAMMA, 1e-4]))
    assert float(out["r2"]) == pytest.approx(r2_hand, rel=1e-12)
    np.testing.assert_allclose(np.asarray(out["observer_gain"]), des.observer_gain, rtol=1e-8)


def test_bound_definition_is_the_one_both_paths_use(system, monkeypatch):
    base = synthesize(system, gamma=GAMMA, **DESIGN).bound.e_bound
    orig = t1.bound

    def tripled(xp, *a, **kw):
        out = dict(orig(xp, *a, **kw))
        out["e_bound"] = 3.0 * out["e_bound"]
        return out

    monkeypatch.setattr(t1, "bound", tripled)
    des = synthesize(system, gamma=GAMMA, **DESIGN)
    out = differentiable_synthesis(system)(jnp.array([6.0, 0.03, 400.0, GAMMA, 1e-4]))
    assert des.bound.e_bound == pytest.approx(3.0 * base, rel=1e-9)
    assert float(out["e_bound"]) == pytest.approx(3.0 * base, rel=1e-7)


def test_generic_formulas_agree_across_backends():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    W = rng.normal(size=(3, 3))
    W = W @ W.T + np.eye(3)
    num = t1.lmi12(t1.NUMPY, A, B, W, kappa=0.3, beta=2.0)
    jx = t1.lmi12(t1.JAX, jnp.asarray(A), jnp.asarray(B), jnp.asarray(W), kappa=0.3, beta=2.0)
    cvx = t1.lmi12(t1.cvxpy_backend(), A, B, W, kappa=0.3, beta=2.0)
    np.testing.assert_allclose(np.asarray(jx), num, rtol=1e-14)
    np.testing.assert_allclose(cvx.value, num, rtol=1e-14)
    # (12) written out by hand
    top = A @ W + W @ A.T - 2 * B @ B.T + 0.6 * np.eye(3)
    np.testing.assert_allclose(num, np.block([[top, W], [W, -2.0 * np.eye(3)]]), rtol=1e-14)
