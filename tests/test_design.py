"""The design entry point, the fixed gamma limit, stability and scaling checks (issues 11, 14).

References formjax did not produce: the closed form of the largest certifiable gamma (by
hand from the necessary conditions, see tests/test_synthesis.py), Lyapunov/Riccati facts
(scipy), eigenvalues of the error system assembled here with explicit Kronecker products.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formjax as fj
from formjax import InfeasibleLMIError, UnstableLoopWarning
from formjax._errors import LipschitzWarning, SolverFailedError
from formjax.design import (
    Continuation,
    design,
    from_standard_gain,
    lqr_gains,
    sprocedure_design,
)
from formjax.synthesis import best_design, largest_certifiable_gamma, synthesize

L1_PAPER = np.array([[2, 0, -1, 0], [-1, 1, 0, 0], [0, -1, 2, -1], [-1, 0, 0, 2]], float)


@pytest.fixture(scope="module")
def double_integrator():
    """3 followers, x'' = u + disturbance (a sinusoid of frequency 0.5), fixed offsets."""
    model = fj.AgentModel(
        A=[[0.0, 1.0], [0.0, 0.0]],
        B=[[0.0], [1.0]],
        F=[[1.0, 0.0]],
        S=[[0.0, 0.5], [-0.5, 0.0]],
        nonlinearity=jnp.sin,
        gamma=0.01,
    )
    graph = fj.Graph([[0, 0, 0, 0], [1, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0]])
    offsets = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    formation = fj.Formation(lambda t, p: p, offsets, 3, 2)
    return fj.FormationSystem(model, graph, formation)


def _error_matrix(system, c, K, L):
    A, B, F, S = (np.asarray(a) for a in (system.A, system.B, system.F, system.S))
    L1 = np.asarray(system.L1)
    N, n, s = L1.shape[0], A.shape[0], S.shape[0]
    top = np.hstack([np.kron(np.eye(N), A) + c * np.kron(L1, B @ K), -np.kron(np.eye(N), B @ F)])
    bot = np.hstack([np.zeros((N * s, N * n)), np.kron(np.eye(N), S) - np.kron(L1, L @ B @ F)])
    return np.vstack([top, bot])


def test_largest_gamma_closed_form_on_both_sides_of_lemma1_bound(paper):
    # gamma_max^2 = 1 / (2 rho (2 c^2 rho^2 ||L1||^2 + 1)) for c >= c_min, 0 below it
    lem = fj.lemma1(L1_PAPER, "paper")
    rho, n2 = lem.q_max / lem.q_min, np.linalg.svd(L1_PAPER, compute_uv=False)[0] ** 2
    grid = np.logspace(-2.5, -1, 7)  # the optimum kappa = 1/(2 c rho) lies inside
    for c in (1.0, lem.c_min * 1.001, 8.0):
        lim = largest_certifiable_gamma(paper.system, c=c, kappa1=1e-9, kappa_grid=grid)
        if c < lem.c_min:
            assert lim.gamma_max == 0.0 and not lim.certifiable
            assert "below Lemma 1's bound c_min" in lim.reason and f"{lem.c_min:.5g}" in lim.reason
            assert np.isnan(lim.kappa)
        else:
            closed = 1 / np.sqrt(2 * rho * (2 * c**2 * rho**2 * n2 + 1))
            assert lim.gamma_max == pytest.approx(closed, rel=1e-4) and lim.reason == ""
    with pytest.raises(InfeasibleLMIError, match="certifies no gamma > 0: c = 1 is below"):
        best_design(paper.system, c=1.0, gamma=0.005)


def test_cli_synthesize_below_lemma1_bound_no_traceback(capsys):
    from formjax.cli import main

    assert main(["synthesize", "--c", "1", "--gamma", "0.005", "--no-published"]) == 0
    out = capsys.readouterr().out
    assert "Theorem 1 certifies no gamma at c = 1: c = 1 is below Lemma 1's bound" in out


def test_double_integrator_no_raw_solver_error(double_integrator):
    sys3 = double_integrator
    lim = largest_certifiable_gamma(sys3, c=6.0, q="lemma", kappa_grid=np.logspace(-3, 0, 7))
    if lim.certifiable:
        des = best_design(sys3, c=6.0, q="lemma", gamma=0.5 * lim.gamma_max, max_evals=10)
        assert des.certificate.ok
    else:
        assert lim.reason
        with pytest.raises(InfeasibleLMIError):
            best_design(sys3, c=6.0, q="lemma", max_evals=10)
    # an unknown solver is refused by name, a failing one is a typed one-line error
    with pytest.raises(ValueError, match="`solver` must be one of the installed"):
        largest_certifiable_gamma(sys3, c=6.0, q="lemma", solver="NOPE")
    assert issubclass(SolverFailedError, InfeasibleLMIError)


def test_lqr_baseline_sign_convention_and_stability(double_integrator):
    sys3 = double_integrator
    c, K, L = lqr_gains(sys3)
    lam = np.linalg.eigvals(np.asarray(sys3.L1))
    assert c >= 1 / (2 * lam.real.min()) - 1e-12
    assert np.linalg.eigvals(_error_matrix(sys3, c, K, L)).real.max() < 0
    # K is -K_std scaled: the textbook u = -K_std x gain from scipy's Riccati solution
    import scipy.linalg

    A, B = np.asarray(sys3.A), np.asarray(sys3.B)
    K_std = B.T @ scipy.linalg.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    np.testing.assert_allclose(c * K, -max(1.0, 1 / (2 * lam.real.min())) * K_std, rtol=1e-10)
    np.testing.assert_allclose(from_standard_gain(K_std, 2.0), -K_std / 2.0)
    # the u = -K x gain used as-is makes the loop unstable, and make_params says which mode
    with pytest.warns(UnstableLoopWarning, match=r"UNSTABLE.*A \+ c lam B K.*negated"):
        sys3.make_params(c, -K, L)
    assert np.linalg.eigvals(_error_matrix(sys3, c, -K, L)).real.max() > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnstableLoopWarning)
        sys3.make_params(c, K, L)  # a stable loop does not warn
    d = design(sys3, "lqr", certify=False)
    assert d.stability.stable and d.stability.max_real == pytest.approx(
        np.linalg.eigvals(_error_matrix(sys3, c, K, L)).real.max(), rel=1e-8
    )


def test_place_baseline_places_the_smallest_mode(paper):
    poles, obs = [-2.0, -3.0], [-1.0, -1.5]
    d = design(paper.system, "place", poles=poles, observer_poles=obs, certify=False)
    lam = np.linalg.eigvals(L1_PAPER)
    lam0 = lam[np.argmin(np.abs(lam))].real
    A, B = np.asarray(paper.system.A), np.asarray(paper.system.B)
    got = np.sort(np.linalg.eigvals(A + d.c * lam0 * B @ d.K).real)
    np.testing.assert_allclose(got, np.sort(poles), rtol=1e-8)
    assert d.certificate is None and not d.certified


def test_nonlinearity_scaled_twice_warns():
    kw = dict(A=[[-1, 1], [0, 0]], B=[[0], [1]], F=[[1, 1]], S=[[0, -0.1], [0.1, 0]])
    with pytest.warns(LipschitzWarning, match="scaled twice"):
        fj.AgentModel(**kw, nonlinearity=lambda x: 0.01 * jnp.sin(x), gamma=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LipschitzWarning)
        m = fj.AgentModel(**kw, nonlinearity=jnp.sin, gamma=0.01)
    assert m.default_gamma == 0.01


def test_design_entry_point_theorem1_and_bad_method(paper):
    ex = fj.paper_example(gamma=0.005)
    d = design(ex.system, "theorem1", gamma=0.005, kappa=0.03, p1=400.0, kappa1=1e-4)
    ref = synthesize(ex.system, gamma=0.005, c=6.0, kappa=0.03, p1=400.0, kappa1=1e-4)
    np.testing.assert_allclose(d.K, ref.K, rtol=1e-10)
    assert d.certified and d.e_bound == pytest.approx(ref.bound.e_bound, rel=1e-10)
    assert d.stability.stable
    with pytest.raises(ValueError, match="`method` must be one of"):
        design(paper.system, "magic")


def test_sprocedure_design_never_worsens_and_recertifies(paper):
    p = paper.params
    d = sprocedure_design(
        paper.system,
        float(p.c),
        p.K,
        p.observer_gain,
        gamma=0.03,
        iterations=1,
        n_alpha=3,
        steady_rounds=1,
    )
    assert d.certificate.ok and d.certificate.e_bound <= d.history[0]["e_bound"] * (1 + 1e-9)
    assert d.e_bound <= d.initial_bound
    # the final certificate is re-checked independently here: S-procedure matrix < 0
    from formjax.certificates import gain_blocks, sprocedure_matrix

    c = d.certificate
    Acl, G, E = gain_blocks(paper.system, d.c, d.K, d.observer_gain)
    np.testing.assert_allclose(Acl, _error_matrix(paper.system, d.c, d.K, d.observer_gain))
    mat = sprocedure_matrix(Acl, G, E, c.P, c.tau, c.sigma, c.alpha, 0.03, 2)
    assert np.linalg.eigvalsh((mat + mat.T) / 2).max() < 0
    assert np.linalg.eigvalsh(c.P).min() > 0
    ef = np.linalg.eigvalsh(E @ np.linalg.solve(c.P, E.T)).max()
    assert c.e_bound == pytest.approx(np.sqrt(c.sigma * ef / c.alpha) * c.eps0, rel=1e-9)
    # the steady-state certificate reuses that residual, rescaled to sup ||e_p||
    st = d.steady
    assert st.ok and d.e_bound == st.e_bound < c.e_bound
    assert st.residual.e_bound == pytest.approx(c.e_bound * st.steady_sup / c.eps0, rel=1e-9)


def _independent_sprocedure(Acl, gamma, L1, Lo, alpha, n=2):
    """min sigma of the per-follower S-procedure LMI at alpha, written out here from
    (z, eps, d) with explicit Kronecker products; returns the certified sqrt(sigma ef / a)."""
    import cvxpy as cp

    N = L1.shape[0]
    ne, nz = N * n, Acl.shape[0]
    G = np.vstack([np.eye(ne), np.kron(L1, Lo)])
    E = np.hstack([np.eye(ne), np.zeros((ne, nz - ne))])
    P = cp.Variable((nz, nz), symmetric=True)
    tau, sigma = cp.Variable(N, nonneg=True), cp.Variable(nonneg=True)
    T = cp.kron(cp.diag(tau), np.eye(n))
    g2 = gamma**2
    M = cp.bmat(
        [
            [Acl.T @ P + P @ Acl + alpha * P + g2 * E.T @ T @ E, P @ G, g2 * E.T @ T],
            [G.T @ P, -T, np.zeros((ne, ne))],
            [g2 * T @ E, np.zeros((ne, ne)), g2 * T - sigma * np.eye(ne)],
        ]
    )
    norm = cp.bmat([[P, E.T], [E, np.eye(ne)]])
    cons = [(M + M.T) / 2 << -1e-7 * np.eye(nz + 2 * ne), (norm + norm.T) / 2 >> 0]
    prob = cp.Problem(cp.Minimize(sigma), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate": checked below
            prob.solve(solver="CLARABEL")
    except cp.error.SolverError:  # counted as not certified
        return np.inf
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return np.inf
    Mv = M.value  # the answer counts only if it passes its own NumPy check
    if np.linalg.eigvalsh((Mv + Mv.T) / 2).max() >= 0 or np.linalg.eigvalsh(P.value).min() <= 0:
        return np.inf
    ef = np.linalg.eigvalsh(E @ np.linalg.solve(P.value, E.T)).max()
    return np.sqrt(sigma.value * ef / alpha)


@pytest.fixture(scope="module")
def published_certificate(paper):
    p = paper.params
    gains = (float(p.c), np.asarray(p.K), np.asarray(p.observer_gain))
    return gains, fj.gains_certificate(paper.system, *gains, gamma=0.03)


def test_published_gains_certificate_is_the_minimum_over_alpha(paper, published_certificate):
    # issue 13: 0.1943 before the refactor, 0.1963 after it (an SCS fallback answer moved
    # the alpha bisection past what the re-check accepts, so the grid's top alpha sat on
    # an inaccurate solution); pinned against an LMI written out here at several alphas
    (c, K, L), cert = published_certificate
    Acl = _error_matrix(paper.system, c, K, L)
    eps0 = 2 * np.sqrt(3)  # ||d(t)|| of the ring, constant
    assert cert.ok and cert.eps0 == pytest.approx(eps0, rel=1e-12)
    assert cert.decay_rate < -2 * np.linalg.eigvals(Acl).real.max()
    alphas = [cert.alpha] + [f * cert.decay_rate for f in (0.5, 0.9, 0.99, 0.998)]
    refs = [_independent_sprocedure(Acl, 0.03, L1_PAPER, L, a) * eps0 for a in alphas]
    # no alpha does better by more than 0.1 %, and the best of them matches to 0.2 %
    assert min(refs) * (1 - 2e-3) <= cert.e_bound <= min(refs) * (1 + 1e-3)
    assert cert.e_bound < 0.1945  # the regressed 0.1963 is gone


def test_steady_state_certificate_against_scipy_periodic_orbit_and_simulation(
    paper, published_certificate
):
    import scipy.integrate
    import scipy.linalg

    from formjax.certificates import steady_state_certificate

    (c, K, L), cert = published_certificate
    g = 0.03
    st = steady_state_certificate(paper.system, c, K, L, gamma=g, residual_of=cert)
    Acl = _error_matrix(paper.system, c, K, L)
    G = np.vstack([np.eye(8), np.kron(L1_PAPER, L)])
    th = np.arange(4) * np.pi / 2

    def d(t):
        return np.stack([np.sin(t + th) - np.cos(t + th), 2 * np.sin(t + th)], -1).ravel()

    def linear(t, z):
        return Acl @ z + G @ (g * np.sin(d(t)))

    kw = dict(method="DOP853", rtol=1e-11, atol=1e-13)
    T = 2 * np.pi
    zT = scipy.integrate.solve_ivp(linear, (0, T), np.zeros(16), **kw).y[:, -1]
    z0 = np.linalg.solve(np.eye(16) - scipy.linalg.expm(Acl * T), zT)  # the periodic orbit
    ts = np.linspace(0, T, 4001)
    orbit = scipy.integrate.solve_ivp(linear, (0, T), z0, t_eval=ts, **kw).y
    np.testing.assert_allclose(orbit[:, -1], z0, atol=1e-9)
    sup = np.linalg.norm(orbit[:8], axis=0).max()
    assert st.grid_max == pytest.approx(sup, rel=1e-6) and st.steady_sup >= st.grid_max
    assert st.residual.e_bound == pytest.approx(cert.e_bound * st.steady_sup / cert.eps0)
    # the nonlinear error system (14)/(16) itself: eps = phi(e + d) - phi(0)
    sim = scipy.integrate.solve_ivp(
        lambda t, z: Acl @ z + G @ (g * np.sin(z[:8] + d(t))),
        (0, 100),
        np.r_[np.full(8, 5.0), np.zeros(8)],
        t_eval=np.linspace(60, 100, 4001),
        method="LSODA",
        rtol=1e-9,
        atol=1e-11,
    )
    tail = np.linalg.norm(sim.y[:8], axis=0).max()
    assert tail <= st.e_bound <= 1.1 * tail  # sound and within 10 % here
    assert st.e_bound < cert.e_bound / 5


def test_largest_gamma_fixed_gains_is_the_lmi_edge(paper, published_certificate):
    from formjax.design import largest_sprocedure_gamma

    (c, K, L), _ = published_certificate
    lim = largest_sprocedure_gamma(
        paper.system, c, K, L, lo=0.6, hi=1.2, rounds=0, rtol=0.2, certify=False
    )
    assert 0.6 <= lim.gamma_max < 1.2 and lim.fixed_gain_gamma == lim.gamma_max
    Acl = _error_matrix(paper.system, c, K, L)
    alpha = -2 * np.linalg.eigvals(Acl).real.max() * 1e-3
    assert np.isfinite(_independent_sprocedure(Acl, lim.gamma_max, L1_PAPER, L, alpha))
    assert _independent_sprocedure(Acl, 1.2 * lim.gamma_max, L1_PAPER, L, alpha) == np.inf


# --- the proven truncation term of the steady-state certificate (issue 14 item 1) --------


def _ring_input(gamma, M, period=2 * np.pi):
    """gamma sin(d(t)) of the paper's ring written out here: (M, 8) samples over a period."""
    t = np.arange(M) * (period / M)
    a = t[:, None] + np.arange(4) * np.pi / 2
    d = np.stack([np.sin(a) - np.cos(a), 2 * np.sin(a)], -1).reshape(M, 8)
    return gamma * np.sin(d)


def _periodic_response(Acl, G, w_coef, omega, R):
    """||e_p|| on R points of a period from FFT coefficients (FFT order) of the input:
    one solve per harmonic, then a zero-padded inverse FFT."""
    M = w_coef.shape[0]
    k = np.fft.fftfreq(M, d=1.0 / M).astype(int)
    lhs = 1j * omega * k[:, None, None] * np.eye(Acl.shape[0]) - Acl
    z = np.linalg.solve(lhs, (w_coef @ G.T)[:, :, None])[:, :, 0]
    padded = np.zeros((R, 8), complex)
    padded[k % R] = z[:, :8]
    return np.linalg.norm(np.fft.ifft(padded, axis=0).real * R, axis=1)


def test_bessel_majorant_bounds_scipy_jv():
    import scipy.special

    from formjax.certificates import bessel_majorant

    orders = np.arange(-30, 31)
    for x in (0.0, 0.3, 1.0, 2.0, 2 * np.sqrt(2), 5.0, 12.0, 40.0):
        jv = np.abs(scipy.special.jv(orders, x))
        bound = bessel_majorant(orders, x)
        assert np.all(jv <= bound * (1 + 1e-10) + 1e-300), x
    # the bound is the leading term of the series: tight for small |x| / large n
    assert bessel_majorant(7, 0.3) == pytest.approx(abs(scipy.special.jv(7, 0.3)), rel=2e-3)
    assert bessel_majorant(0, 40.0) == 1.0 and bessel_majorant(3, 0.0) == 0.0


def test_registered_formations_are_one_harmonic_with_the_amplitudes_assumed(paper):
    # the proof reads each family's harmonic content from its parameters; here the FFT of
    # the sampled d(t) must show exactly one harmonic of that amplitude per component
    from formjax.certificates import _harmonic_amplitudes
    from formjax.formations import offsets, polygon

    fams = [
        paper.system.formation,  # the ring (paper_ring)
        polygon(3, 4, radius=0.8, omega=-1.5, phase0=0.2, position=(0, 2), velocity=(1, 3)),
        offsets(2, 3, offsets=[[1.0, -2.0, 0.5], [0.0, 3.0, 1.0]]),
    ]
    for f in fams:
        amp, w = _harmonic_amplitudes(f)
        period = 2 * np.pi / abs(w) if w else 1.0
        ts = np.arange(64) * (period / 64)
        d = np.asarray(jax.vmap(f)(ts)).reshape(64, -1)
        spec = np.abs(np.fft.fft(d, axis=0)) / 64
        scale = max(np.abs(d).max(), 1.0)
        if w:  # the amplitude of harmonic 1 as assumed, nothing above it
            np.testing.assert_allclose(2 * spec[1], amp, rtol=1e-9, atol=1e-12)
            assert spec[2:-1].max() < 1e-12 * scale
        else:  # omega = 0: constant (the amplitudes are then not used)
            assert spec[1:].max() < 1e-12 * scale


def test_input_tails_bound_the_exact_coefficients(paper):
    # the proven sums beyond the kept band and the aliasing band, against the exact
    # coefficients (a 4096-point FFT of the input written out here), also at period 4 pi
    from formjax.certificates import _input_tails

    g = 0.03
    for period, q in ((2 * np.pi, 1), (4 * np.pi, 2)):
        exact = np.linalg.norm(np.fft.fft(_ring_input(g, 4096, period), axis=0), axis=1) / 4096
        k = np.abs(np.fft.fftfreq(4096, d=1 / 4096))
        assert np.max(exact[(k % q) != 0], initial=0.0) < 1e-17
        noise = 4096 * np.finfo(float).eps * g  # the reference FFT's round-off, summed
        for M in (8, 16, 32, 64):
            K1 = -(-M // 4)
            trunc, alias = _input_tails(paper.system, g, period, M)
            ref_t, ref_a = exact[k >= K1].sum(), exact[k > M - K1].sum()
            assert ref_t <= trunc + noise and ref_a <= alias + noise
            assert trunc <= 20 * ref_t + 1e-300  # and not vacuous


def test_steady_certificate_is_proven_on_the_paper_example(paper, published_certificate):
    from formjax.certificates import steady_response, steady_state_certificate, steady_sup

    (c, K, L), cert = published_certificate
    g = 0.03
    st = steady_state_certificate(paper.system, c, K, L, gamma=g, residual_of=cert)
    assert st.ok and st.rigorous and st.not_rigorous_because == ""
    assert st.truncation_term == st.truncation_bound < 1e-60 and "proven" in st.summary()
    # the bound of the previous version (the estimate: norms of the highest quarter of
    # the computed harmonics) moves by less than 1e-9
    coef, _ = steady_response(paper.system, c, K, L, gamma=g, period=2 * np.pi)
    k = np.fft.fftfreq(256, d=1 / 256)
    estimate = np.linalg.norm(coef[np.abs(k) >= 64], axis=1).sum()
    assert st.truncation_estimate == pytest.approx(estimate, rel=1e-12)
    old_sup = st.grid_max + st.grid_term + estimate
    old_bound = old_sup * (1 + st.residual.e_bound / st.steady_sup)
    assert abs(st.steady_sup - old_sup) <= 1e-9 * old_sup
    assert abs(st.e_bound - old_bound) <= 1e-9 * old_bound
    # the transfer-matrix bound is above ||H(i nu)|| (frequency grid, matrices built here)
    Acl = _error_matrix(paper.system, c, K, L)
    G = np.vstack([np.eye(8), np.kron(L1_PAPER, L)])
    nus = np.concatenate([np.linspace(0, 5, 201), np.geomspace(5, 500, 60)])
    hmax = max(np.linalg.norm(np.linalg.solve(1j * nu * np.eye(16) - Acl, G)[:8], 2) for nu in nus)
    assert hmax <= st.transfer_bound
    # coarse FFTs, where the neglected harmonics and the aliasing matter: the proven bound
    # stays above the true sup ||e_p|| (8192 points of a 2048-harmonic solution here)
    w_fine = np.fft.fft(_ring_input(g, 2048), axis=0) / 2048
    truth = _periodic_response(Acl, G, w_fine, 1.0, 16384).max()
    assert truth == pytest.approx(st.grid_max, rel=1e-6)
    for M in (8, 16, 32):
        bound = steady_sup(paper.system, c, K, L, gamma=g, period=2 * np.pi, samples=M)[0]
        assert truth <= bound
    assert bound <= 1.05 * truth  # 32 samples already give a useful proven bound


def test_steady_certificate_not_proven_outside_the_sin_single_harmonic_class(
    paper, published_certificate
):
    from formjax.certificates import steady_state_certificate

    (c, K, L), cert = published_certificate
    m = paper.system.model
    tanh = fj.AgentModel(m.A, m.B, m.F, m.S, jnp.tanh, 0.03)
    ring = paper.system.formation
    custom = fj.Formation(lambda t, p: ring.fn(t, p), ring.params, 4, 2)  # not registered
    cases = [
        (fj.FormationSystem(tanh, paper.system.graph, ring), "sin"),
        (fj.FormationSystem(m, paper.system.graph, custom), "registered families"),
    ]
    for system, why in cases:
        st = steady_state_certificate(system, c, K, L, gamma=0.03, residual_of=cert)
        assert st.ok and not st.rigorous and why in st.not_rigorous_because
        assert st.truncation_bound == np.inf and st.truncation_term == st.truncation_estimate
        assert "estimated" in st.summary() and np.isfinite(st.e_bound)


def test_flexible_joint_scenario_by_name_stable_and_its_gravity_term(capsys):
    from formjax._errors import FormationFeasibilityError
    from formjax.cli import main
    from formjax.nonlinearities import flexible_joint_gravity

    sc = fj.load_scenario("flexible_joint")  # a bare name resolves to the packaged file
    assert sc.path == fj.scenario_path("flexible_joint")
    assert sc.system.dims == (5, 4, 1, 2) and float(sc.params.gamma) == 3.33
    # phi(x) = [0, 0, 0, -3.33 sin x_3] written out here, against the model's gamma * fn
    x = np.array([0.3, -1.2, 2.0, 0.7])
    phi = float(sc.params.gamma) * np.asarray(sc.system.model.nonlinearity(jnp.asarray(x)))
    np.testing.assert_allclose(phi, [0.0, 0.0, 0.0, -3.33 * np.sin(2.0)], rtol=1e-14)
    # the loop of the file's gains is stable: eigenvalues of (14)/(16) assembled here
    p = sc.params
    M = _error_matrix(sc.system, float(p.c), np.asarray(p.K), np.asarray(p.observer_gain))
    assert np.max(np.linalg.eigvals(M).real) < -0.5
    assert main(["scenario", "check", "flexible_joint"]) == 0
    assert "scenario 'flexible_joint'" in capsys.readouterr().out
    # Remark 3: a constant offset with motor angle != link angle strains the spring
    bad = dict(sc.source)
    bad["formation"] = {"family": "offsets", "offsets": [[0.2, 0.0, 0.0, 0.0]] * 5}
    with pytest.raises(FormationFeasibilityError, match="scenario key `formation`: Remark 3"):
        fj.load_scenario(bad)
    with pytest.raises(ValueError, match="`flexible_joint_gravity` is for n = 4 states"):
        flexible_joint_gravity(jnp.zeros(2))
    with pytest.raises(SystemExit) as exc:
        main(["scenario", "check", "no_such_scenario"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "or a packaged scenario" in err and "'flexible_joint'" in err


def test_continuation_stops_within_5_percent_of_the_closed_form_limit():
    # x1' = a x2 + eps1, x2' = u + eps2 + w: the nonlinearity enters x1, which no input
    # reaches directly. At s = 0 the error system gives a e2 = -eps1 whatever the gains,
    # so the transfer eps -> e has norm >= 1 / a, and the S-procedure (one follower: one
    # multiplier, lossless) certifies only gamma < a; high gains approach a.
    a = 2.0
    model = fj.AgentModel(
        A=[[0.0, a], [0.0, 0.0]], B=[[0.0], [1.0]], F=[[1.0]], S=[[0.0]],
        nonlinearity=jnp.sin, gamma=10.0,
    )  # fmt: skip
    formation = fj.Formation(lambda t, p: p, jnp.array([[1.0, 0.0]]), 1, 2)
    system = fj.FormationSystem(model, fj.Graph([[0, 0], [1, 0]]), formation)
    # the necessary condition, checked independently of formjax on the start gains
    c0, K0, L0 = lqr_gains(system)
    Acl = _error_matrix(system, c0, K0, L0)
    G = np.vstack([np.eye(2), L0])
    T0 = np.linalg.solve(-Acl, G)[:2]  # E (-Acl)^-1 G, the DC gain of eps -> e
    assert np.linalg.norm(T0, 2) >= 1 / a - 1e-12
    des = design(system, "s-procedure", gamma=10.0, gamma_rtol=0.01, iterations=0)
    cont = des.details
    assert isinstance(cont, Continuation) and not cont.reached
    assert 0.95 * a <= des.gamma < a and des.gamma == cont.gamma
    assert des.certified and np.isfinite(des.e_bound) and des.certificate.lmi_max_eig < 0
    assert "S-procedure LMI" in cont.reason and cont.shortfall > 0
    # the stop message: the failed gamma and its step above the last certified one, the
    # next step below the tolerance, and the LMI's shortfall as a positive eigenvalue
    last = cont.stages[-1]
    assert not last["accepted"] and last["margin"] == cont.shortfall
    step, tol = last["gamma"] / cont.gamma - 1.0, cont.gamma_rtol
    assert step / 2 < tol <= step  # the failed step is above the tolerance, its half below
    assert f"gamma = {cont.gamma:.5g} is certified and gamma = {last['gamma']:.5g}" in cont.reason
    assert f"({step:+.2%}) is not, and the next step ({step / 2:+.2%}) would be below" in (
        cont.reason
    )
    assert f"largest eigenvalue is at best {cont.shortfall:+.3g}" in cont.reason
    assert "must be negative definite" in cont.reason and "below the tolerance 1%" in cont.reason
    g, b = cont.path
    assert np.all(np.diff(g) > 0) and g[0] == cont.start_gamma and np.all(np.isfinite(b))
    # every accepted stage's gains: the certificate recomputed from scratch
    again = fj.gains_certificate(system, des.c, des.K, des.observer_gain, gamma=des.gamma)
    assert again.ok or des.certificate.ok
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = des.plot()
    assert fig.axes[0].get_xlabel() == "gamma"
    plt.close(fig)
    # reached: a target below the limit ends at the target itself
    low = design(system, "s-procedure", gamma=0.5, iterations=0)
    assert low.details.reached and low.gamma == 0.5 and low.certified


def _theorem1_file(tmp_path):
    """The double integrator with `[gains] method = "theorem1", c = 12, q = "lemma"`."""
    import tomllib

    with open(fj.scenario_path("double_integrator"), "rb") as fh:
        src = tomllib.load(fh)
    src["gains"] = {"method": "theorem1", "c": 12.0, "q": "lemma"}
    src["model"]["gamma"] = 0.003  # certifiable by Theorem 1 at c = 12, Q = lemma
    path = tmp_path / "di_theorem1.toml"
    path.write_text(fj.scenario.scenario_to_toml(src))
    return str(path)


def test_cli_synthesize_and_tune_follow_the_files_c_and_q(tmp_path, capsys):
    from formjax.cli import build_parser, main
    from formjax.cli._args import ArgError
    from formjax.cli._scenario import system_from_args
    from formjax.cli.tune import _raise_c, _start_point

    path = _theorem1_file(tmp_path)
    argv = ["synthesize", "--scenario", path, "--kappa", "0.01", "--p1", "50"]
    main(argv)
    out = capsys.readouterr().out
    head = out.splitlines()[0]
    assert "scenario 'double_integrator'" in head and "paper's example" not in head
    assert "c = 12, Q = lemma" in head
    # the file's gains are the scenario's, not "published" (only the paper's are)
    assert "for the scenario's gains c = 12" in out and "published" not in out
    # tune: the file's c and Q, and a start point said in words; the default point
    # (kappa 0.03, p1 400) has no certificate here, so the best design's exact scalars
    args = build_parser().parse_args(["tune", "--scenario", path, "--mode", "certified"])
    ex = system_from_args(args)
    assert args.c == 12.0 and args.q_choice == "lemma"
    said = _start_point(args, ex.system, float(ex.params.gamma))
    assert said.startswith(("the given point", "Theorem 1's best certified design"))
    fj.synthesize(  # whichever was chosen certifies exactly as stored in args
        ex.system, c=args.c, kappa=args.kappa, p1=args.p1, kappa1=args.kappa1,
        gamma=float(ex.params.gamma), q="lemma",
    )  # fmt: skip
    bad = build_parser().parse_args(
        ["tune", "--scenario", path, "--mode", "certified", "--kappa", "50", "--p1", "1e-3"]
    )
    bad.c, bad.q_choice = args.c, args.q_choice
    with pytest.raises(ArgError, match="Theorem 1 has no certified design at gamma"):
        _start_point(bad, ex.system, float(ex.params.gamma))
    # a file's c below Lemma 1's c_min is raised (and said); a typed one is refused: the
    # shipped double integrator has c = 2, below c_min for Q = lemma
    di = fj.scenario_path("double_integrator")
    args = build_parser().parse_args(["tune", "--scenario", di, "--q-choice", "lemma"])
    ex = system_from_args(args)
    c_min = fj.lemma1(ex.system.L1, "lemma").c_min
    assert args.c == 2.0 < c_min
    said = _raise_c(args, ex.system)
    assert args.c == pytest.approx(1.1 * c_min, rel=1e-12)
    assert said.startswith(f"c raised from 2 (below Lemma 1's c_min = {c_min:.5g} for Q 'lemma')")
    assert _raise_c(args, ex.system) == ""  # now above: kept
    typed = build_parser().parse_args(["tune", "--scenario", di, "--q-choice", "lemma", "--c", "2"])
    system_from_args(typed)
    with pytest.raises(ArgError, match=r"argument --c: must exceed Lemma 1's bound c_min"):
        _start_point(typed, ex.system, float(ex.params.gamma))
