"""Theorem 1 synthesis, its certificates and bounds, the optimised Q, the CLI.

References formjax did not produce: the LMIs and closed-loop matrices are rebuilt here
from the paper's formulas with explicit Kronecker products; the largest certifiable gamma
is compared with a closed form derived by hand from the necessary conditions; the
certified bounds are tested against simulated trajectories (Lyapunov function along the
run, and the tail of ||e||).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax
from formjax import InfeasibleLMIError
from formjax.certificates import gains_certificate, optimized_q
from formjax.synthesis import (
    best_design,
    check_certificate,
    feasibility_map,
    largest_certifiable_gamma,
    synthesize,
)

A0 = np.array([[-1.0, 1.0], [0.0, 0.0]])
B0 = np.array([[0.0], [1.0]])
F0 = np.array([[1.0, 1.0]])
S0 = np.array([[0.0, -0.1], [0.1, 0.0]])
L1_PAPER = np.array([[2, 0, -1, 0], [-1, 1, 0, 0], [0, -1, 2, -1], [-1, 0, 0, 2]], float)
DESIGN = dict(c=6.0, kappa=0.03, p1=400.0, kappa1=1e-4)


@pytest.fixture(scope="module")
def ex005():
    return formjax.paper_example(gamma=0.005)


@pytest.fixture(scope="module")
def design(ex005):
    return synthesize(ex005.system, gamma=0.005, **DESIGN)


def _scalars_by_hand(c, kappa, p1, gamma, kappa1, q):
    qmin, qmax = q.min(), q.max()
    n2 = np.linalg.svd(L1_PAPER, compute_uv=False)[0] ** 2
    lamX = np.linalg.eigvalsh((B0 @ F0).T @ (B0 @ F0)).max()
    r1 = qmax * (p1 * n2 + 1) / kappa
    r2 = 2 * p1 / c - qmax / (kappa * qmin)
    r3 = qmax * p1 * kappa * lamX / qmin
    return r1, r2, r3, qmin, qmax


def test_design_certificate_recomputed_independently(design):
    q = 1.0 / np.linalg.solve(L1_PAPER.T, np.ones(4))  # the paper's Q = diag(1/q)
    r1, r2, r3, qmin, _ = _scalars_by_hand(6.0, 0.03, 400.0, 0.005, 1e-4, q)
    assert design.r1 == pytest.approx(r1, rel=1e-12)
    assert design.r2 == pytest.approx(r2, rel=1e-12)
    assert design.r3 == pytest.approx(r3, rel=1e-12)
    W, M = design.W, design.M
    lmi12 = np.block(
        [
            [A0 @ W + W @ A0.T - 2 * B0 @ B0.T + 2 * 0.03 * np.eye(2), W],
            [W, -qmin / (2 * 0.005**2 * r1 + 1e-4) * np.eye(2)],
        ]
    )
    BF = B0 @ F0
    lmi13 = M @ S0 + S0.T @ M - r2 * BF.T @ BF + (r3 + 1e-4 / qmin) * np.eye(2)
    assert np.linalg.eigvalsh(lmi12).max() < 0
    assert np.linalg.eigvalsh(lmi13).max() < 0
    assert np.linalg.eigvalsh(W).min() > 0 and np.linalg.eigvalsh(M).min() > 0
    assert design.certificate.lmi12_max_eig == pytest.approx(np.linalg.eigvalsh(lmi12).max())
    np.testing.assert_allclose(design.K, -B0.T @ np.linalg.inv(W), rtol=1e-12)
    np.testing.assert_allclose(design.observer_gain, 400.0 * np.linalg.solve(M, BF.T), rtol=1e-12)
    # closed loop: the stacked linear error system (14), (16) built here is Hurwitz
    K, Lo = design.K, design.observer_gain
    top = np.hstack(
        [np.kron(np.eye(4), A0) + 6.0 * np.kron(L1_PAPER, B0 @ K), -np.kron(np.eye(4), BF)]
    )
    bot = np.hstack([np.zeros((8, 8)), np.kron(np.eye(4), S0) - np.kron(L1_PAPER, Lo @ BF)])
    abscissa = np.linalg.eigvals(np.vstack([top, bot])).real.max()
    assert abscissa < 0
    assert max(design.certificate.closed_loop_max_real, design.certificate.observer_max_real) == (
        pytest.approx(abscissa, rel=1e-8)
    )
    assert design.certificate.ok
    assert design.status == ("optimal", "optimal")


def test_ultimate_bound_formula(design):
    b, sc = design.bound, design.scalars
    eP, eM = np.linalg.eigvalsh(design.P), np.linalg.eigvalsh(design.M)
    lam_hi = sc.q_max * max(eP.max(), eM.max())
    V_inf = 2 * sc.gamma**2 * sc.r1 * 12.0 * lam_hi / sc.kappa1  # eps0^2 = 12 (2 sqrt 3)^2
    assert b.eps0 == pytest.approx(2 * np.sqrt(3), rel=1e-12)
    assert b.e_bound == pytest.approx(np.sqrt(V_inf / (sc.q_min * eP.min())), rel=1e-9)
    assert b.notes_e_bound >= b.e_bound


def test_results_reproducible(ex005, design):
    again = synthesize(ex005.system, gamma=0.005, **DESIGN)
    np.testing.assert_allclose(again.W, design.W, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(again.M, design.M, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(again.K, design.K, rtol=1e-6)
    np.testing.assert_allclose(again.observer_gain, design.observer_gain, rtol=1e-6)
    assert again.solve_time < 2.0


def test_solution_varies_smoothly(ex005, design):
    near = synthesize(ex005.system, gamma=0.005, **{**DESIGN, "p1": 400.0 * (1 + 1e-4)})
    rel = (
        np.abs(near.observer_gain - design.observer_gain).max() / np.abs(design.observer_gain).max()
    )
    assert 0 < rel < 1e-2


def test_perturbed_solution_rejected(ex005, design):
    sc, lem = design.scalars, design.lemma
    v = np.array([1.0, -1.0]) / np.sqrt(2)
    bad_W = design.W + 50.0 * np.outer(v, v)
    cert = check_certificate(ex005.system, bad_W, design.M, sc, lem)
    assert not cert.ok and cert.lmi12_max_eig > 0 and "lmi12_max_eig" in cert.failures()
    bad_M = design.M * 1e-3
    cert = check_certificate(ex005.system, design.W, bad_M, sc, lem)
    assert not cert.ok and cert.lmi13_max_eig > 0 and "lmi13_max_eig" in cert.failures()
    # gains that destabilise the loop are rejected even with valid LMI matrices
    cert = check_certificate(ex005.system, design.W, design.M, sc, lem, K=-design.K)
    assert not cert.ok and cert.closed_loop_max_real > 0


def test_infeasible_12_explains_itself(paper):
    q = 1.0 / np.linalg.solve(L1_PAPER.T, np.ones(4))
    n2 = np.linalg.svd(L1_PAPER, compute_uv=False)[0] ** 2
    rho = q.max() / q.min()
    value = 2 * 0.03**2 * rho * (400 * n2 + 1) + 0.03 * 1e-3 / q.min()
    with pytest.raises(InfeasibleLMIError, match=r"LMI \(12\) infeasible") as info:
        synthesize(paper.system, c=6.0, kappa=0.03, p1=400.0, gamma=0.03, kappa1=1e-3)
    msg = str(info.value)
    assert r"2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1)" in msg
    assert f"= {value:.4g}" in msg and "[FAILS] (12)" in msg
    assert "decrease p1 or gamma" in msg


def test_infeasible_13_explains_itself(ex005):
    with pytest.raises(InfeasibleLMIError, match=r"LMI \(13\) infeasible.*") as info:
        synthesize(ex005.system, c=6.0, kappa=0.03, p1=10.0, gamma=0.005, kappa1=1e-4)
    msg = str(info.value)
    assert "[FAILS] (13) needs r2 mu > r3" in msg and "increase p1" in msg


def test_c_below_lemma1_bound_rejected(ex005):
    with pytest.raises(InfeasibleLMIError, match=r"c >= 2 q_max/p0 = 5.55"):
        synthesize(ex005.system, c=5.0, kappa=0.03, p1=400.0, kappa1=1e-4)


def test_bad_scalar_named(ex005):
    with pytest.raises(ValueError, match="`kappa` must be finite and > 0"):
        synthesize(ex005.system, c=6.0, kappa=-1.0, p1=400.0)


def test_largest_gamma_matches_closed_form(paper):
    # By hand for this A, B, F, S: (12) <=> 2 gamma^2 rho (p1 ||L1||^2 + 1) < 1 (tight),
    # (13) <=> p1 > rho / (kappa (2/c - 2 rho kappa)), smallest at kappa = 1/(2 c rho):
    # p1 > 2 c^2 rho^2. So gamma_max^2 = 1 / (2 rho (2 c^2 rho^2 ||L1||^2 + 1)).
    n2 = np.linalg.svd(L1_PAPER, compute_uv=False)[0] ** 2
    for c, q in ((6.0, "paper"), (6.0, "optimized")):
        lim = largest_certifiable_gamma(paper.system, c=c, q=q, kappa1=1e-9)
        lem = optimized_q(L1_PAPER) if q == "optimized" else formjax.lemma1(L1_PAPER, q)
        rho = lem.q_max / lem.q_min
        closed = 1 / np.sqrt(2 * rho * (2 * c**2 * rho**2 * n2 + 1))
        assert lim.gamma_max == pytest.approx(closed, rel=1e-4)
        assert lim.kappa == pytest.approx(1 / (2 * c * rho), rel=1e-2)
    assert largest_certifiable_gamma(paper.system, c=6.0, q="paper").gamma_max < 0.03


def test_feasibility_map_at_paper_gamma(paper):
    grid = dict(kappa=np.logspace(-3, 0, 7), p1=np.logspace(0, 4, 9))
    fm = feasibility_map(paper.system, c=6.0, gamma=0.03, **grid)
    assert not fm.any_feasible
    assert np.any(fm.margin12 > 0) and np.any(fm.margin13 > 0)  # each alone is feasible
    # where (12) holds p1 is small, where (13) holds p1 is large
    assert fm.p1[np.nonzero(fm.margin12 > 0)[0]].max() < fm.p1[np.nonzero(fm.margin13 > 0)[0]].min()
    fm7 = feasibility_map(paper.system, c=6.0, gamma=0.007, kappa=[0.01, 0.03, 0.1], p1=[200, 400])
    assert fm7.any_feasible
    import matplotlib.pyplot as plt

    fig = fm.plot()
    assert len(fig.axes) >= 3
    plt.close(fig)


def test_three_q_choices_satisfy_lemma1():
    # all three on the paper's graph; on random graphs the lemma's and the optimised Q
    # always work, while the reciprocal ("paper") Q may fail Lemma 1, which lemma1 reports
    graphs = [L1_PAPER] + [formjax.random_spanning_digraph(6, seed=s).L1 for s in range(3)]
    rng = np.random.default_rng(0)
    for k, L1 in enumerate(graphs):
        ratios = {}
        for name in ("lemma", "paper", "optimized"):
            if name == "paper" and k > 0:
                q = 1.0 / np.linalg.solve(L1.T, np.ones(L1.shape[0]))
                if np.linalg.eigvalsh(np.diag(q) @ L1 + L1.T @ np.diag(q)).min() <= 0:
                    with pytest.raises(formjax.AssumptionError, match="Lemma 1 fails"):
                        formjax.lemma1(L1, "paper")
                    continue
            lem = optimized_q(L1) if name == "optimized" else formjax.lemma1(L1, name)
            Q = np.diag(lem.q)
            eig = np.linalg.eigvalsh(Q @ L1 + L1.T @ Q)
            assert eig.min() > 0 and np.all(lem.q > 0)
            assert lem.p0 == pytest.approx(eig.min(), rel=1e-12)
            ratios[name] = lem.p0 / lem.q_max
        assert ratios["optimized"] >= max(v for k2, v in ratios.items() if k2 != "optimized") * (
            1 - 1e-6
        )
        # no random diagonal Q beats the optimised ratio
        for q in rng.uniform(0.05, 1.0, size=(300, L1.shape[0])):
            Q = np.diag(q)
            r = np.linalg.eigvalsh(Q @ L1 + L1.T @ Q).min() / q.max()
            assert r <= ratios["optimized"] * (1 + 1e-6)
    assert optimized_q(L1_PAPER).c_min < formjax.lemma1(L1_PAPER, "lemma").c_min


def _lyapunov_envelope_holds(V, ts, rate, V_inf):
    envelope = V[0] * np.exp(-rate * ts) + V_inf * (1 - np.exp(-rate * ts))
    return np.all(V <= envelope * (1 + 1e-6) + 1e-9)


def _runs(system, params, n_runs, t1):
    from formjax.simulate import simulate

    key = jax.random.PRNGKey(3)
    init = formjax.InitialConditions()
    y0 = jax.vmap(lambda i: formjax.sample_run(key, i, system, init))(jnp.arange(n_runs))
    return jax.jit(jax.vmap(lambda y: simulate(system, params, y, t1, n_save=601)))(y0)


def test_certified_design_bounds_simulation():
    ex = formjax.paper_example(gamma=0.01)
    des = best_design(ex.system, c=6.0, gamma=0.01, q="paper")
    assert des.certificate.ok
    tr = _runs(ex.system, des.params(ex.system), 6, 60.0)
    assert bool(np.all(tr.ok))
    e = np.asarray(tr.formation_error).reshape(6, tr.ts.shape[-1], -1)
    w = np.asarray(tr.observer_error).reshape(6, tr.ts.shape[-1], -1)
    Q = des.lemma.Q
    QP, QM = np.kron(Q, des.P), np.kron(Q, des.M)
    V = np.einsum("rti,ij,rtj->rt", e, QP, e) + np.einsum("rti,ij,rtj->rt", w, QM, w)
    ts = np.asarray(tr.ts[0])
    for r in range(6):
        assert _lyapunov_envelope_holds(V[r], ts, des.bound.decay_rate, des.bound.V_bound)
    assert float(np.max(tr.tail_max(20.0))) <= des.bound.e_bound


def test_gains_certificate_published_gains(paper):
    p = paper.params
    cert = gains_certificate(paper.system, p.c, p.K, p.observer_gain, n_alpha=6)
    assert cert.ok and cert.lmi_max_eig < 0
    assert 0 < cert.decay_rate <= -2 * cert.linear_abscissa * (1 + 1e-9)
    # the bound is sharper with per-agent multipliers than with Lemma 5's stacked bound
    stacked = gains_certificate(
        paper.system, p.c, p.K, p.observer_gain, multiplier="stacked", n_alpha=6
    )
    assert stacked.ok and cert.e_bound <= stacked.e_bound * (1 + 1e-6)
    # V = z^T P z along simulated runs obeys V' <= -alpha V + sigma eps0^2, and ||e|| <= sqrt(V)
    tr = _runs(paper.system, p, 4, 60.0)
    z = np.concatenate(
        [
            np.asarray(tr.formation_error).reshape(4, -1, 8),
            np.asarray(tr.observer_error).reshape(4, -1, 8),
        ],
        axis=-1,
    )
    V = np.einsum("rti,ij,rtj->rt", z, cert.P, z)
    ts = np.asarray(tr.ts[0])
    for r in range(4):
        assert _lyapunov_envelope_holds(
            V[r], ts, cert.alpha, cert.sigma * cert.eps0**2 / cert.alpha
        )
    assert np.all(np.asarray(tr.error_norm) ** 2 <= V * (1 + 1e-6) + 1e-12)
    assert float(np.max(tr.tail_max(20.0))) <= cert.e_bound


def test_gains_certificate_unstable_gains(paper):
    cert = gains_certificate(paper.system, 6.0, -paper.params.K, paper.params.observer_gain)
    assert not cert.ok and cert.e_bound == np.inf
    with pytest.raises(ValueError, match="`multiplier` must be"):
        gains_certificate(
            paper.system, 6.0, paper.params.K, paper.params.observer_gain, multiplier="x"
        )


def test_cli_report_and_json(tmp_path, capsys):
    from formjax.cli import main

    path = tmp_path / "out.json"
    assert main(["synthesize", "--no-published", "--json", str(path)]) == 0
    text = capsys.readouterr().out
    assert "NOT jointly feasible at gamma = 0.03" in text
    data = json.loads(path.read_text())
    assert data["gamma_limit"]["gamma_max"] < 0.03
    assert set(data["lemma1"]) == {"paper", "lemma", "optimized"}
    status = main(["synthesize", "--no-published", "--kappa", "0.03", "--p1", "400"])
    assert status == 1 and "INFEASIBLE" in capsys.readouterr().out
    png = tmp_path / "scan.png"
    args = ["synthesize", "--no-published", "--gamma", "0.005", "--scan", "--grid", "4"]
    assert main([*args, "--png", str(png), "--kappa", "0.03", "--p1", "400"]) == 0
    out = capsys.readouterr().out
    assert "CERTIFIED" in out and png.exists()


def test_differentiable_synthesis_matches_finite_differences(ex005, design):
    from formjax.synthesis_autodiff import differentiable_synthesis

    f = differentiable_synthesis(ex005.system)
    th = jnp.array([6.0, 0.03, 400.0, 0.005, 1e-4])

    def flat(t):
        o = f(t)
        return jnp.concatenate([o["K"].ravel(), o["observer_gain"][:, 1], o["e_bound"][None]])

    def flat_np(**kw):
        d = synthesize(ex005.system, **{**DESIGN, "gamma": 0.005, **kw})
        return np.concatenate([d.K.ravel(), d.observer_gain[:, 1], [d.bound.e_bound]])

    np.testing.assert_allclose(np.asarray(flat(th)), flat_np(), rtol=1e-9)
    J = np.asarray(jax.jit(jax.jacfwd(flat))(th))
    for k, name in enumerate(("c", "kappa", "p1")):
        h = 1e-5 * float(th[k])
        fd = (flat_np(**{name: float(th[k]) + h}) - flat_np(**{name: float(th[k]) - h})) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())
    g = jax.jit(jax.grad(lambda t: f(t)["e_bound"]))(th)  # reverse mode through the custom_jvp
    np.testing.assert_allclose(np.asarray(g), J[-1], rtol=1e-10)


def test_gains_certificate_infeasible_lmi_costs_one_solve(paper, monkeypatch):
    """Certified decay rates are closed downwards (a certified alpha certifies every smaller
    one), so when the smallest probe fails no alpha can pass: one solve, then no
    certificate. A certifiable gamma still gets its rate and bound from the full search."""
    import formjax.certificates as certs

    calls = []
    solve = certs._GainsProgram.solve

    def counted(self, alpha):
        calls.append(alpha)
        return solve(self, alpha)

    monkeypatch.setattr(certs._GainsProgram, "solve", counted)
    p = paper.params
    cert = gains_certificate(paper.system, p.c, p.K, p.observer_gain, gamma=3.0)
    assert not cert.ok and not np.isfinite(cert.e_bound)
    assert len(calls) == 1
    calls.clear()
    ok = gains_certificate(paper.system, p.c, p.K, p.observer_gain, gamma=0.03)
    assert ok.ok and 0 < ok.decay_rate and np.isfinite(ok.e_bound)
    assert len(calls) > 10 and min(calls) < 1e-5 * max(calls)  # the probe, then the search
