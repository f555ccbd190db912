"""Certificates beyond the paper: a sharper proof for given gains.

:func:`gains_certificate`: for *fixed* (c, K, L) (e.g. the published ones) an LMI on the
stacked error system (14), (16) with an S-procedure multiplier per follower for the
Lipschitz term, giving a certified decay rate and ultimate bound of ||e||. It runs in
NumPy float64 with cvxpy (Clarabel by default) and re-checks the solver's answer in
NumPy. (Lemma 1's optimised Q, :func:`formjax.graph.optimized_q`, lives with the graph.)
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
from .dynamics import error_system_matrix
from .graph import optimized_q  # noqa: F401  (formjax.certificates.optimized_q, kept)
from .model import formation_sup_norm

__all__ = [
    "GainsCertificate",
    "SteadyStateCertificate",
    "formation_input",
    "formation_period",
    "gain_blocks",
    "gains_certificate",
    "sprocedure_matrix",
    "steady_response",
    "steady_state_certificate",
    "steady_sup",
    "verify_sprocedure",
]

_SOLVED = _cvx.SOLVED


# --------------------------------------------------------------------------------------
# the sharper certificate for given gains
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GainsCertificate:
    """A certificate for fixed gains (c, K, L) on the stacked error system (14), (16).

    Attributes:
        ok: True if a certificate was found and re-checked in NumPy.
        decay_rate: the largest certified alpha with ``V' <= -alpha V + sigma ||d||^2``
            (so ||z|| decays at least like ``exp(-alpha t / 2)`` up to the bound).
        alpha: the alpha used for the bound.
        e_bound: certified ``limsup ||e(t)|| <= sqrt(sigma eps0^2 / alpha)``.
        sigma: the forcing gain of ``||d||^2``.
        tau: per-follower S-procedure multipliers.
        P: the Lyapunov matrix of ``V = z^T P z``, z = (e, w_til), normalised so
            ``||e||^2 <= V``.
        lmi_max_eig: largest eigenvalue of the S-procedure matrix recomputed in NumPy
            (must be < 0).
        normalisation_min_eig: smallest eigenvalue of ``[[P, E^T], [E, I]]`` (>= 0).
        eps0: ``sup ||d(t)||`` used.
        gamma: Lipschitz constant used.
        linear_abscissa: largest real part of the error-system matrix.
        lmi_margin: strictness margin imposed on the S-procedure LMI in the solver.
        multiplier: ``"per-agent"`` or ``"stacked"``.
    """

    ok: bool
    decay_rate: float
    alpha: float
    e_bound: float
    sigma: float
    tau: np.ndarray
    P: np.ndarray
    lmi_max_eig: float
    normalisation_min_eig: float
    eps0: float
    gamma: float
    linear_abscissa: float
    lmi_margin: float
    multiplier: str

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["tau"] = self.tau.tolist()
        d.pop("P")
        return d


def gain_blocks(system, c, K, observer_gain):
    """``(Acl, G, E)`` of ``z' = Acl z + G eps``, ``e = E z`` for the gains (NumPy).

    Acl is :func:`formjax.error_system_matrix` (the one definition of (14)/(16)),
    ``G = [I; L1 (x) L]`` and ``E = [I, 0]``. Affine in ``(c K, L)``.
    """
    gains = types.SimpleNamespace(c=float(c), K=np.atleast_2d(K), observer_gain=observer_gain)
    Acl = error_system_matrix(system, gains)
    N, n, _, s = system.dims
    G = np.vstack([np.eye(N * n), np.kron(np.asarray(system.L1), np.asarray(observer_gain))])
    E = np.hstack([np.eye(N * n), np.zeros((N * n, N * s))])
    return Acl, G, E


def _blocks(system, c, K, observer_gain, gamma):
    params = system.make_params(c, K, observer_gain, gamma=gamma)
    Acl, G, E = gain_blocks(system, params.c, params.K, params.observer_gain)
    return Acl, G, E, system.dims[0], system.dims[1]


def sprocedure_matrix(Acl, G, E, P, tau, sigma, alpha, gamma, n, multiplier="per-agent", xp=None):
    """The S-procedure matrix in ``(z, eps, d)``; it must be <= 0.

    ``V' + alpha V - sigma ||d||^2 + sum_i tau_i (gamma^2 ||e_i + d_i||^2 - ||eps_i||^2)``
    as a quadratic form, with ``V = z^T P z``, ``z' = Acl z + G eps`` and
    ``e = E z``. With ``multiplier="stacked"`` tau has one entry and the constraint is
    Lemma 5's ``||eps||^2 <= 2 gamma^2 (||e||^2 + ||d||^2)`` instead. Written once for
    every backend (``xp``: :data:`formjax.theorem1.NUMPY`, the default, or
    :func:`formjax.theorem1.cvxpy_backend`): the certificate's solver, its NumPy re-check
    and the S-procedure design all build it here.
    """
    xp = t1.NUMPY if xp is None else xp
    ne = E.shape[0]
    if multiplier == "per-agent":
        spread, g2 = np.kron(np.eye(ne // n), np.ones((n, 1))), gamma**2
    else:
        spread, g2 = np.ones((ne, 1)), 2 * gamma**2
    if xp is t1.NUMPY:
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    T = xp.diag(spread @ tau)
    Z = np.zeros((G.shape[1], ne))
    m11 = Acl.T @ P + P @ Acl + alpha * P + g2 * (E.T @ T @ E)
    return xp.block(
        [
            [m11, P @ G, g2 * (E.T @ T)],
            [G.T @ P, -T, Z],
            [g2 * (T @ E), Z.T, g2 * T - sigma * np.eye(ne)],
        ]
    )


def _sym_expr(X):
    return (X + X.T) / 2


def verify_sprocedure(Acl, G, E, P, tau, sigma, alpha, gamma, n, multiplier="per-agent"):
    """NumPy re-check of one S-procedure solution: ``(ok, lmi max eig, e factor, tau, P)``.

    ``ok`` needs the S-procedure matrix negative definite, P positive definite and
    sigma >= 0; the e factor ``lambda_max(E P^-1 E^T)`` is recomputed so that
    ``||e||^2 <= factor V`` holds exactly (the solver's normalisation makes it <= 1 only
    up to round-off).
    """
    P = (P + P.T) / 2
    tau = np.maximum(np.atleast_1d(tau), 0.0)  # multipliers must be >= 0; clip round-off
    mat = sprocedure_matrix(Acl, G, E, P, tau, sigma, alpha, gamma, n, multiplier)
    lmi_eig = float(np.linalg.eigvalsh((mat + mat.T) / 2)[-1])
    p_min = float(np.linalg.eigvalsh(P)[0])
    ok = lmi_eig < 0 and p_min > 0 and sigma >= 0
    ef = float(np.linalg.eigvalsh(E @ np.linalg.solve(P, E.T))[-1]) if p_min > 0 else np.inf
    return ok, lmi_eig, ef, tau, P


def _alpha_search(prog, verify, hi, n_alpha, extra_alphas=(), rtol=1e-3):
    """The certified decay rate and the alpha of the smallest certified bound.

    Only solutions that pass the NumPy re-check ``verify`` count, in the bisection for
    the largest alpha (the decay rate) as in the bound: a solver's claim of feasibility
    near the edge (an inaccurate answer, or a fallback solver's) moves nothing. The bound
    ``sigma e_factor / alpha`` is minimised over a log grid of alphas below the rate,
    then refined: by golden-section steps (in log alpha) around the best grid point, or,
    when the best is the rate itself, by alphas approaching it from below (the minimum
    then sits within a fraction of a percent of the rate).

    Returns ``(rate, (alpha, sigma, lmi_eig, e_factor, tau, P))`` or None.
    """
    cache = {}

    def certified(a):
        a = float(a)
        if a not in cache:
            sol = prog.solve(a)
            chk = None if sol is None else verify(a, sol)
            cache[a] = None if chk is None or not chk[0] else (sol[2] * chk[2] / a, a, sol, chk)
        return cache[a]

    # the rate usually sits close to its bound hi (= -2 x the linear abscissa): probe
    # downwards first, then bisect between the last failure and the first success
    lo = None
    for frac in (1 - rtol, 0.99, 0.9, 0.5, 0.1, 1e-2, 1e-4, 1e-6):
        if certified(hi * frac) is not None:
            lo = hi * frac
            break
        top = hi * frac
    if lo is None:
        return None
    hi = top if lo < hi * (1 - rtol) else hi
    for _ in range(40):  # geometric bisection on the certified alpha
        mid = np.sqrt(lo * hi)
        if certified(mid) is not None:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1 + rtol:
            break
    rate = lo
    grid = list(lo * np.geomspace(0.02, 1.0, max(int(n_alpha), 2)))
    grid += [float(a) for a in np.atleast_1d(extra_alphas) if 0 < a < lo]
    grid = sorted(set(grid))
    vals = [certified(a) for a in grid]
    vals_b = [np.inf if v is None else v[0] for v in vals]
    k = int(np.argmin(vals_b))
    if k == len(grid) - 1:
        # the bound still falls at the rate: approach the edge from below
        # (a solver's accuracy fades within a few 0.1 % of the edge: denser there)
        for frac in (0.01, 0.005, 0.002, 0.0015, 0.001, 0.0005):
            certified(lo * (1 - frac))
    else:
        # golden section on log alpha in the bracket around the best grid point
        x_lo, x_hi = np.log(grid[max(k - 1, 0)] if k > 0 else grid[0] / 2), np.log(grid[k + 1])
        g = (np.sqrt(5) - 1) / 2
        x1, x2 = x_hi - g * (x_hi - x_lo), x_lo + g * (x_hi - x_lo)

        def value(x):
            v = certified(np.exp(x))
            return np.inf if v is None else v[0]

        f1, f2 = value(x1), value(x2)
        for _ in range(6):
            if f1 <= f2:
                x_hi, x2, f2 = x2, x1, f1
                x1 = x_hi - g * (x_hi - x_lo)
                f1 = value(x1)
            else:
                x_lo, x1, f1 = x1, x2, f2
                x2 = x_lo + g * (x_hi - x_lo)
                f2 = value(x2)
    best = min((v for v in cache.values() if v is not None), key=lambda v: v[0])
    _, a, sol, (_, lmi_eig, ef, tau, P) = best
    return max(rate, a), (a, sol[2], lmi_eig, ef, tau, P)


class _GainsProgram:
    """min sigma s.t. the S-procedure matrix <= -lmi_margin I and ||e||^2 <= V, alpha fixed."""

    def __init__(self, Acl, G, E, n, gamma, multiplier, lmi_margin, solver=None):
        import cvxpy as cp

        nz, ne = Acl.shape[0], E.shape[0]
        self.solver = solver
        self.P = cp.Variable((nz, nz), symmetric=True)
        self.tau = cp.Variable(ne // n if multiplier == "per-agent" else 1, nonneg=True)
        self.sigma = cp.Variable(nonneg=True)
        self.alpha = cp.Parameter(nonneg=True)
        big = sprocedure_matrix(
            Acl,
            G,
            E,
            self.P,
            self.tau,
            self.sigma,
            self.alpha,
            gamma,
            n,
            multiplier,
            xp=t1.cvxpy_backend(),
        )
        norm = cp.bmat([[self.P, E.T], [E, np.eye(ne)]])
        self.prob = cp.Problem(
            cp.Minimize(self.sigma),
            [_sym_expr(big) << -lmi_margin * np.eye(big.shape[0]), _sym_expr(norm) >> 0],
        )

    def solve(self, alpha):
        self.alpha.value = alpha
        status = _cvx.solve(self.prob, self.solver)
        if status not in _SOLVED or self.sigma.value is None:
            return None
        return (
            np.array(self.P.value),
            np.atleast_1d(np.array(self.tau.value)),
            float(self.sigma.value),
        )


def gains_certificate(
    system,
    c,
    K,
    observer_gain,
    *,
    gamma: float | None = None,
    eps0: float | None = None,
    multiplier: str = "per-agent",
    n_alpha: int = 12,
    lmi_margin: float = 1e-7,
    solver: str | None = None,
    extra_alphas=(),
) -> GainsCertificate:
    """Certified decay rate and ultimate bound for fixed gains (beyond the paper).

    With ``z = (e, w_til)`` the error system (14), (16) is ``z' = Acl z + G eps``,
    ``G = [I; L1 (x) L]`` (:func:`formjax.error_system_matrix`), and
    ``eps_i = phi(x_i) - phi(x_0)`` obeys ``||eps_i|| <= gamma ||x_i - x_0|| =
    gamma ||e_i + d_i||`` (Lemma 5 before its last step). Seek ``P``, ``tau_i >= 0``,
    ``sigma >= 0`` with, for all ``(z, eps, d)``,

        2 z^T P (Acl z + G eps) + alpha z^T P z - sigma ||d||^2
            + sum_i tau_i (gamma^2 ||e_i + d_i||^2 - ||eps_i||^2) <= 0,

    an LMI in (P, tau, sigma) for fixed alpha (:func:`sprocedure_matrix`). Along
    solutions the bracket is >= 0, so ``V' <= -alpha V + sigma ||d||^2`` and
    ``limsup V <= sigma eps0^2 / alpha``. The normalisation
    ``[[P, E^T], [E, I]] >= 0`` means ``E P^{-1} E^T <= I``, i.e. ``||e||^2 <= V``, so
    ``limsup ||e|| <= sqrt(sigma / alpha) eps0``. For each alpha we minimise sigma;
    the decay rate is the largest feasible alpha (bisection) and the bound is
    minimised over a log grid of alpha below it. Every reported number comes from a
    solution re-checked in NumPy: the S-procedure matrix must be negative definite and
    P positive definite; the bound uses the recomputed ``lambda_max(E P^-1 E^T)``
    rather than trusting the normalisation.

    Args:
        system: the FormationSystem; c, K, observer_gain: the gains to certify.
        gamma: Lipschitz constant (default the model's).
        eps0: ``sup ||d(t)||``; default from the formation.
        multiplier: ``"per-agent"`` (sharper) or ``"stacked"`` (Lemma 5's bound).
        n_alpha: number of alphas tried for the bound.
        lmi_margin: the solver must make the S-procedure matrix <= -lmi_margin I, so
            that its NumPy recomputation is strictly negative despite round-off.
        solver: cvxpy solver (default Clarabel, SCS as the fallback).
        extra_alphas: further alphas (below the certified rate) to try for the bound.

    Returns:
        A :class:`GainsCertificate`; ``ok=False`` (with infinite bound) when none exists.
    """
    if multiplier not in ("per-agent", "stacked"):
        raise ValueError(f"`multiplier` must be 'per-agent' or 'stacked', got {multiplier!r}")
    gamma = (
        float(system.model.gamma)
        if gamma is None
        else positive_scalar("gamma", gamma, allow_zero=True)
    )
    eps0 = (
        formation_sup_norm(system.formation)
        if eps0 is None
        else positive_scalar("eps0", eps0, allow_zero=True)
    )
    Acl, G, E, N, n = _blocks(system, c, K, observer_gain, gamma)
    abscissa = float(np.max(np.linalg.eigvals(Acl).real))
    empty = GainsCertificate(
        ok=False,
        decay_rate=0.0,
        alpha=0.0,
        e_bound=np.inf,
        sigma=np.inf,
        tau=np.full(N if multiplier == "per-agent" else 1, np.nan),
        P=np.full(Acl.shape, np.nan),
        lmi_max_eig=np.inf,
        normalisation_min_eig=-np.inf,
        eps0=eps0,
        gamma=gamma,
        linear_abscissa=abscissa,
        lmi_margin=lmi_margin,
        multiplier=multiplier,
    )
    if abscissa >= 0:
        return empty
    prog = _GainsProgram(Acl, G, E, n, gamma, multiplier, lmi_margin, solver)
    found = _alpha_search(
        prog, lambda a, sol: verify_sprocedure(Acl, G, E, *sol, a, gamma, n, multiplier),
        -2.0 * abscissa, n_alpha, extra_alphas,
    )  # fmt: skip
    if found is None:
        return empty
    rate, chosen = found
    ne = E.shape[0]
    a, sigma, lmi_eig, e_factor, tau, P = chosen
    nrm_eig = float(np.linalg.eigvalsh(np.block([[P, E.T], [E, np.eye(ne)]]))[0])
    ok = True
    return GainsCertificate(
        ok=bool(ok),
        decay_rate=float(rate),
        alpha=float(a),
        e_bound=float(np.sqrt(sigma * e_factor / a) * eps0) if ok else np.inf,
        sigma=float(sigma),
        tau=tau,
        P=P,
        lmi_max_eig=lmi_eig,
        normalisation_min_eig=nrm_eig,
        eps0=float(eps0),
        gamma=float(gamma),
        linear_abscissa=abscissa,
        lmi_margin=lmi_margin,
        multiplier=multiplier,
    )


# --------------------------------------------------------------------------------------
# the steady-state certificate: the formation's periodic response plus a residual
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SteadyStateCertificate:
    """``limsup ||e|| <= steady_sup + residual.e_bound`` for a periodic formation.

    Attributes:
        ok: True when the residual's S-procedure certificate holds (re-checked in NumPy).
        e_bound: the certified ``limsup ||e(t)||``.
        steady_sup: an upper bound of ``sup_t ||e_p(t)||``, the periodic response of the
            linear error system to the formation's input ``phi(d(t))`` (grid maximum
            plus the grid and truncation terms below).
        grid_max: the maximum of ``||e_p||`` on the evaluation grid.
        grid_term: the bound on the rise of ``||e_p||`` between grid points.
        truncation_term: the bound on the neglected harmonics.
        residual: the :class:`GainsCertificate` of ``e - e_p`` (its ``eps0`` is
            ``steady_sup``).
        period: the formation's period; samples: points per period of ``phi(d(t))``.
        steady_e: ``||e_p(t)||`` on the grid (for plots).
    """

    ok: bool
    e_bound: float
    steady_sup: float
    grid_max: float
    grid_term: float
    truncation_term: float
    residual: GainsCertificate
    period: float
    samples: int
    steady_e: np.ndarray

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["residual"] = self.residual.to_dict()
        d.pop("steady_e")
        return d


def formation_period(formation) -> float:
    """The period of d(t) for formations with an ``omega`` parameter: ``2 pi / |omega|``."""
    par = formation.params
    if isinstance(par, dict) and "omega" in par and float(np.abs(par["omega"])) > 0:
        return float(2 * np.pi / abs(float(par["omega"])))
    raise ValueError("`period` is required: the formation has no `omega` parameter to read it from")


def formation_input(system, *, gamma, period, samples=256):
    """FFT coefficients (FFT order, ``(samples, N n)``) of ``phi(d(t))`` over one period.

    The leader is at rest at the origin, so the input of (14)/(16) at e = 0 is
    ``eps = phi(d(t))``. The periodicity of d(t) is checked on the grid.
    """
    import jax

    T, M = float(period), int(samples)
    ts = np.arange(M + 1) * (T / M)
    d = np.asarray(jax.vmap(lambda t: system.formation(t))(ts), dtype=np.float64)
    scale = max(float(np.max(np.abs(d))), 1.0)
    if np.max(np.abs(d[-1] - d[0])) > 1e-9 * scale:
        raise ValueError(f"`period`: the formation d(t) is not {T:g}-periodic")
    nl = jax.vmap(jax.vmap(system.model.nonlinearity))
    w = float(gamma) * np.asarray(nl(d[:M]), dtype=np.float64).reshape(M, -1)
    return np.fft.fft(w, axis=0) / M


def steady_response(system, c, K, observer_gain, *, gamma, period, samples=256, what=None):
    """Fourier coefficients of ``e_p``, the periodic solution of the linear error system
    ``z' = Acl z + G phi(d(t))`` (the leader at rest at the origin, ``phi(0) = 0``).

    Returns ``(coef (samples, N n) complex, omega)`` with ``e_p(t) = sum_k coef_k
    exp(i k omega t)``, k in FFT order; ``what``: :func:`formation_input` (computed
    when not given).
    """
    Acl, G, E = gain_blocks(system, c, K, observer_gain)
    if what is None:
        what = formation_input(system, gamma=gamma, period=period, samples=samples)
    M = what.shape[0]
    k = np.fft.fftfreq(M, d=1.0 / M)
    omega = 2 * np.pi / float(period)
    nz = Acl.shape[0]
    lhs = 1j * (k * omega)[:, None, None] * np.eye(nz) - Acl  # one system per harmonic
    coef = np.linalg.solve(lhs, (what @ G.T)[:, :, None])[:, :, 0] @ E.T
    return coef, omega


def steady_sup(system, c, K, observer_gain, *, gamma, period, samples=256, refine=16, what=None):
    """An upper bound of ``sup_t ||e_p(t)||`` (see :func:`steady_state_certificate`).

    Returns ``(bound, grid maximum, grid term, truncation term, ||e_p|| on the grid)``.
    """
    coef, omega = steady_response(
        system, c, K, observer_gain, gamma=gamma, period=period, samples=samples, what=what
    )
    M = coef.shape[0]
    k = np.fft.fftfreq(M, d=1.0 / M)
    keep = np.abs(k) < M / 4  # the highest quarter estimates the truncation error
    trunc = float(np.sum(np.linalg.norm(coef[~keep], axis=1)))
    # e_p on a refined grid: zero-padded inverse FFT of the kept harmonics
    R = M * int(refine)
    padded = np.zeros((R, coef.shape[1]), dtype=np.complex128)
    kk = k[keep].astype(int)
    padded[kk % R] = coef[keep]
    ep = np.fft.ifft(padded, axis=0) * R
    if np.max(np.abs(ep.imag)) > 1e-9 * max(np.max(np.abs(ep.real)), 1e-300):
        raise ValueError("the periodic response is not real: the formation input is complex")
    norms = np.linalg.norm(ep.real, axis=1)
    rate = float(np.sum(np.abs(kk) * omega * np.linalg.norm(coef[keep], axis=1)))
    grid_term = 0.5 * (period / R) * rate
    steady = float(norms.max() + grid_term + trunc)
    return steady, float(norms.max()), float(grid_term), trunc, norms


def _rescaled(system, c, K, observer_gain, gamma, cert, eps0):
    """``cert`` re-checked in NumPy on these gains, its bound rescaled to ``eps0``."""
    if not cert.ok or cert.gamma != gamma:
        return dataclasses.replace(cert, ok=False, e_bound=np.inf, eps0=eps0)
    Acl, G, E = gain_blocks(system, c, K, observer_gain)
    n = system.dims[1]
    ok, lmi_eig, ef, _, _ = verify_sprocedure(
        Acl, G, E, cert.P, cert.tau, cert.sigma, cert.alpha, gamma, n, cert.multiplier
    )
    bound = float(np.sqrt(cert.sigma * ef / cert.alpha) * eps0) if ok else np.inf
    return dataclasses.replace(cert, ok=ok, e_bound=bound, eps0=float(eps0), lmi_max_eig=lmi_eig)


def steady_state_certificate(
    system,
    c,
    K,
    observer_gain,
    *,
    gamma: float | None = None,
    period: float | None = None,
    samples: int = 256,
    refine: int = 16,
    residual_of: GainsCertificate | None = None,
    **certificate_kw,
) -> SteadyStateCertificate:
    """A certified ultimate bound that uses the formation itself (beyond the paper).

    :func:`gains_certificate` treats ``phi(d(t))`` as an unknown input of size
    ``gamma ||d||``; here it is known. With the leader at rest at the origin,
    ``eps_i = phi(e_i + d_i) = w_i(t) + delta_i`` with ``w_i = phi(d_i(t))`` periodic and
    ``||delta_i|| <= gamma ||e_i||``. The linear error system's periodic response
    ``z_p`` to ``w`` (one linear solve per harmonic) gives ``e_p``; the rest
    ``z - z_p`` obeys ``z' = Acl z + G delta`` with ``||delta_i|| <= gamma ||(e - e_p)_i
    + e_p,i||``: the S-procedure certificate of :func:`gains_certificate` with ``e_p`` in
    the place of d. So ``limsup ||e|| <= sup ||e_p|| + sqrt(sigma ef / alpha) sup ||e_p||``.

    ``sup ||e_p||`` is bounded from above: the maximum on a grid of ``samples * refine``
    points, plus ``h/2 sum_k |k| omega ||coef_k||`` (the most ``||e_p||`` can rise
    between grid points of spacing h), plus the sum of the highest quarter of the
    harmonics' norms as the truncation term (the coefficients of the smooth ``phi(d)``
    decay geometrically; the term is below 1e-15 for the paper's ring).

    Args:
        system, c, K, observer_gain: the loop; gamma: Lipschitz constant (default the
            model's; also the scale of ``phi = gamma * nonlinearity``).
        period: the period of d(t) (default ``2 pi / omega`` of the formation).
        samples: points per period for ``phi(d(t))`` (a power of 2 is fastest).
        refine: grid refinement for the maximum of ``||e_p||``.
        residual_of: a :class:`GainsCertificate` already found for these gains and
            gamma: its (P, tau, sigma, alpha) are re-checked in NumPy on these gains and
            rescaled to ``eps0 = steady_sup`` instead of solving again (the bound is
            linear in eps0).
        certificate_kw: passed to :func:`gains_certificate` (n_alpha, solver, ...).
    """
    gamma = (
        float(system.model.gamma)
        if gamma is None
        else positive_scalar("gamma", gamma, allow_zero=True)
    )
    period = formation_period(system.formation) if period is None else period
    period = positive_scalar("period", period)
    if not (isinstance(samples, int | np.integer) and samples >= 8):
        raise ValueError(f"`samples` must be an integer >= 8, got {samples!r}")
    if not (isinstance(refine, int | np.integer) and refine >= 1):
        raise ValueError(f"`refine` must be an integer >= 1, got {refine!r}")
    steady, grid_max, grid_term, trunc, norms = steady_sup(
        system, c, K, observer_gain, gamma=gamma, period=period, samples=samples, refine=refine
    )
    if residual_of is None:
        residual = gains_certificate(
            system, c, K, observer_gain, gamma=gamma, eps0=steady, **certificate_kw
        )
    else:
        residual = _rescaled(system, c, K, observer_gain, gamma, residual_of, steady)
    ok = bool(residual.ok)
    return SteadyStateCertificate(
        ok=ok,
        e_bound=float(steady + residual.e_bound) if ok else np.inf,
        steady_sup=steady,
        grid_max=grid_max,
        grid_term=float(grid_term),
        truncation_term=trunc,
        residual=residual,
        period=float(period),
        samples=int(samples),
        steady_e=norms,
    )
