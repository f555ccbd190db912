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
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.special

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
from .dynamics import error_system_matrix
from .examples import ring_formation
from .formations import _fixed_offsets, _Polygon
from .graph import optimized_q  # noqa: F401  (formjax.certificates.optimized_q, kept)
from .model import formation_sup_norm
from .nonlinearities import _Normalised

__all__ = [
    "GainsCertificate",
    "SteadyStateCertificate",
    "bessel_majorant",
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

    # feasibility is monotone in alpha (a certified alpha certifies every smaller one), so
    # the smallest probe decides first whether any alpha can be certified: an infeasible
    # LMI costs one solve, not one per probe (each a numerical failure and a fallback there)
    fracs = (1 - rtol, 0.99, 0.9, 0.5, 0.1, 1e-2, 1e-3, 1e-4, 1e-6)
    if certified(hi * fracs[-1]) is None:
        return None
    # the rate usually sits close to its bound hi (= -2 x the linear abscissa): probe
    # downwards first, then bisect between the last failure and the first success
    lo = None
    for frac in fracs:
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
    rate_rtol: float = 1e-3,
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
        rate_rtol: relative tolerance of the bisection on the certified decay rate (a
            coarser one costs fewer LMI solves; the bound is still minimised over alpha).

    Returns:
        A :class:`GainsCertificate`; ``ok=False`` (with infinite bound) when none exists.
    """
    if multiplier not in ("per-agent", "stacked"):
        raise ValueError(f"`multiplier` must be 'per-agent' or 'stacked', got {multiplier!r}")
    from ._size import MAX_LMI_STATE, check_size

    N_, n_, _, s_ = system.dims
    check_size("the S-procedure certificate (an LMI)", "N (n + s)", N_ * (n_ + s_), MAX_LMI_STATE)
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
        -2.0 * abscissa, n_alpha, extra_alphas, rtol=positive_scalar("rate_rtol", rate_rtol),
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
        grid_max: the maximum of ``||e_p||`` on the evaluation grid (of the kept
            harmonics, ``|k| < samples / 4``).
        grid_term: the bound on the rise of that between grid points.
        truncation_term: the term added for the neglected harmonics and the aliasing of
            the kept ones: ``truncation_bound`` when ``rigorous``, else
            ``truncation_estimate``.
        rigorous: True when ``steady_sup`` is proven (in exact arithmetic; the
            round-off of the FFT, the solves and the grid evaluation is not bounded):
            the nonlinearity is formjax's elementwise sin and every component of d(t)
            is one harmonic of the period (the registered ``paper_ring``, ``polygon``
            and ``offsets`` families), and the error system has a Lyapunov bound of its
            transfer matrix. False: the truncation term is only an estimate, and so is
            ``e_bound``.
        truncation_bound: the proven bound (inf when ``rigorous`` is False).
        truncation_estimate: the a-posteriori estimate, the norms of the computed
            harmonics ``|k| >= samples / 4`` summed (not a proof).
        transfer_bound: the proven ``sup ||E (i nu - Acl)^-1 G||`` used (inf if none).
        not_rigorous_because: why the bound is not proven ("" when it is).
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
    rigorous: bool
    truncation_bound: float
    truncation_estimate: float
    transfer_bound: float
    not_rigorous_because: str
    residual: GainsCertificate
    period: float
    samples: int
    steady_e: np.ndarray

    def summary(self) -> str:
        """One line: the bound and whether it is proven."""
        kind = "proven" if self.rigorous else f"estimated ({self.not_rigorous_because})"
        return (
            f"limsup ||e|| <= {self.e_bound:.6g} (sup ||e_p|| <= {self.steady_sup:.6g} + "
            f"residual {self.residual.e_bound:.3g}); truncation {self.truncation_term:.3g}, "
            f"{kind}"
        )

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

    Returns ``(bound, grid maximum, grid term, truncation term, ||e_p|| on the grid)``;
    the truncation term is the proven bound where :func:`steady_state_certificate` can
    prove one (``rigorous``), else the estimate. ``what``: :func:`formation_input` of the
    same system, gamma and period (computed when not given).
    """
    parts = _steady_parts(system, c, K, observer_gain, gamma, period, samples, refine, what)
    return parts.bound, parts.grid_max, parts.grid_term, parts.truncation, parts.norms


class _SteadyParts(NamedTuple):
    bound: float
    grid_max: float
    grid_term: float
    truncation: float  # the term added: the proven one if rigorous, else the estimate
    estimate: float
    proven: float  # inf where nothing is proven
    transfer_bound: float
    reason: str  # why the truncation is not proven ("" when it is)
    norms: np.ndarray


def _steady_parts(system, c, K, observer_gain, gamma, period, samples, refine, what):
    Acl, G, E = gain_blocks(system, c, K, observer_gain)
    if what is None:
        what = formation_input(system, gamma=gamma, period=period, samples=samples)
    coef, omega = steady_response(
        system, c, K, observer_gain, gamma=gamma, period=period, what=what
    )
    M = coef.shape[0]
    k = np.fft.fftfreq(M, d=1.0 / M)
    keep = np.abs(k) < M / 4
    estimate = float(np.sum(np.linalg.norm(coef[~keep], axis=1)))
    # e_kept, the trigonometric polynomial of the kept harmonics, on a refined grid
    R = M * int(refine)
    padded = np.zeros((R, coef.shape[1]), dtype=np.complex128)
    kk = k[keep].astype(int)
    padded[kk % R] = coef[keep]
    ep = np.fft.ifft(padded, axis=0) * R
    if np.max(np.abs(ep.imag)) > 1e-9 * max(np.max(np.abs(ep.real)), 1e-300):
        raise ValueError("the periodic response is not real: the formation input is complex")
    norms = np.linalg.norm(ep.real, axis=1)
    # ||e_kept(t)|| rises at most h/2 sup||e_kept'|| away from the nearest grid point
    rate = float(np.sum(np.abs(kk) * omega * np.linalg.norm(coef[keep], axis=1)))
    grid_term = 0.5 * (float(period) / R) * rate
    # sup ||e_p - e_kept|| <= sup_nu ||H(i nu)|| (input tail beyond the kept harmonics
    # + the aliasing of the kept FFT coefficients); both proven or neither
    proven, hinf, reason = np.inf, np.inf, ""
    tails = _input_tails(system, gamma, period, M)
    if isinstance(tails, str):
        reason = tails
    else:
        hinf = _transfer_bound(Acl, G, E)
        if np.isfinite(hinf):
            proven = float(hinf * (tails[0] + tails[1]))
        else:
            reason = "no Lyapunov bound of the error system's transfer matrix (not Hurwitz)"
    trunc = proven if np.isfinite(proven) else estimate
    bound = float(norms.max() + grid_term + trunc)
    return _SteadyParts(
        bound, float(norms.max()), float(grid_term), trunc, estimate, proven, hinf, reason, norms
    )


# the input phi(d(t)) of the registered single-harmonic case: Jacobi-Anger / Bessel bounds


def _harmonic_amplitudes(formation):
    """``(A, omega)``: for the registered families each component of d(t) is
    ``c_l + A_l cos(omega t + psi_l)`` (A: (N n,)); a string (the reason) otherwise."""
    fn, par = formation.fn, formation.params
    N, n = formation.n_followers, formation.n
    if fn is _fixed_offsets:
        return np.zeros(N * n), 0.0
    if not (isinstance(par, dict) and {"radius", "omega"} <= set(par)):
        return "the formation is not one of the registered families with one harmonic"
    r, w = np.asarray(par["radius"], dtype=np.float64), np.asarray(par["omega"], np.float64)
    if r.ndim or w.ndim:
        return "the formation's `radius` and `omega` are not scalars"
    r, w = abs(float(r)), float(w)
    if fn is ring_formation:  # r (sin a - cos a) = sqrt(2) r sin(a - pi/4); 2 r sin a
        amp = np.tile([np.sqrt(2.0) * r, 2.0 * r], N)
    elif isinstance(fn, _Polygon):
        amp = np.zeros((N, n))
        amp[:, list(fn.position)] = r
        if fn.velocity is not None:
            amp[:, list(fn.velocity)] = r * abs(w)
        amp = amp.ravel()
    else:
        return "the formation is not one of the registered families with one harmonic"
    return amp * (1 + 1e-12), w  # inflated against the round-off of these products


def _sin_scale(nonlinearity):
    """``s`` with ``nonlinearity = s sin`` elementwise (formjax's registered sin), else None."""
    if nonlinearity is jnp.sin:
        return 1.0
    if isinstance(nonlinearity, _Normalised) and nonlinearity.raw is jnp.sin:
        return 1.0 / float(nonlinearity.lipschitz)
    return None


def bessel_majorant(order, x):
    """``min(1, (|x|/2)^|n| / |n|!) >= |J_n(x)|`` for integer n and real x.

    From Poisson's integral ``J_n(x) = (x/2)^n / (sqrt(pi) Gamma(n + 1/2))
    int_0^pi cos(x cos t) sin^{2n} t dt`` (n >= 0) with ``|cos| <= 1`` and
    ``int_0^pi sin^{2n} = sqrt(pi) Gamma(n + 1/2) / n!``; ``|J_n| <= 1`` from
    ``J_n(x) = (1/pi) int_0^pi cos(n t - x sin t) dt``; ``J_-n = (-1)^n J_n``.
    Evaluated in log space, floored at 1e-300 so that underflow never rounds it to 0.
    """
    m = np.abs(np.asarray(order, dtype=np.float64))
    ax = np.abs(np.asarray(x, dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        logb = m * np.log(ax / 2) - scipy.special.gammaln(m + 1)
    logb = np.where(m == 0, 0.0, np.minimum(logb, 0.0))
    return np.where((ax == 0) & (m > 0), 0.0, np.exp(np.maximum(logb, np.log(1e-300))))


def _input_tails(system, gamma, period, M):
    """Proven ``(sum_{|k| >= ceil(M/4)} ||w_k||, sum_{|k| > M - ceil(M/4)} ||w_k||)`` of
    the exact Fourier coefficients w_k of ``w = gamma phi(d(t))`` (harmonics of
    ``2 pi / period``), or the reason why none can be proven.

    For ``nonlinearity = s sin`` and ``d_l = c_l + A_l cos(q theta + psi_l)``, theta =
    ``2 pi t / period``, Jacobi-Anger gives ``|w_{l, m q}| <= gamma s |J_m(A_l)|`` and
    ``w_{l, k} = 0`` for k not a multiple of q. The first sum is the neglected harmonics,
    the second bounds the aliasing of the kept FFT coefficients: ``w_hat_k - w_k =
    sum_{j != 0} w_{k + j M}`` and ``|k + j M| > M - ceil(M/4)`` for kept k.
    """
    s = _sin_scale(system.model.nonlinearity)
    if s is None:
        return "the nonlinearity is not formjax's elementwise sin (jax.numpy.sin)"
    got = _harmonic_amplitudes(system.formation)
    if isinstance(got, str):
        return got
    amp, w = got
    K1 = -(-M // 4)  # the first neglected |k|
    if w == 0 or not np.any(amp > 0):
        return 0.0, 0.0  # d is constant: w has only its mean, which the FFT holds exactly
    q = float(period) * abs(w) / (2 * np.pi)
    if round(q) < 1 or abs(q - round(q)) > 1e-9 * q:
        return f"`period` {float(period):g} is not a multiple of 2 pi / |omega| of the formation"
    q, amax = round(q), float(amp.max())
    scale = float(gamma) * abs(s)

    def tail(k0):  # sum over |k| >= k0 of ||w_k||, with k = m q
        m0 = -(-k0 // q)
        # past m1 every term is < 1 and the ratio of consecutive terms is <= 1/2:
        # sqrt(sum_l b_l(m+1)^2) <= amax / (2 (m + 1)) sqrt(sum_l b_l(m)^2)
        m1 = max(m0 + 8, int(np.ceil(np.e * amax / 2)) + 1, int(np.ceil(amax)))
        ms = np.arange(m0, m1 + 1)
        b = np.linalg.norm(bessel_majorant(ms[:, None], amp[None, :]), axis=1)
        return 2 * scale * float(np.sum(b[:-1]) + 2 * b[-1])  # +-m; the remainder

    return tail(K1), tail(M - K1 + 1)


def _transfer_bound(Acl, G, E, fractions=(0.25, 0.5, 0.75, 0.9)):
    """A proven ``sup_{Re s >= 0} ||E (s I - Acl)^-1 G||`` (inf where none is found).

    For P > 0 with ``Acl^T P + P Acl <= -2 alpha P`` (checked in NumPy) and
    ``(s - Acl) x = G y``: ``Re <x, (s - Acl) x>_P >= alpha |x|_P^2``, so ``|x|_P <=
    |G y|_P / alpha`` and ``||E x|| <= ||E P^-1/2|| ||P^1/2 G|| ||y|| / alpha``. P solves
    the Lyapunov equation at alpha = each fraction of the decay margin; the smallest
    bound is kept.
    """
    margin = -float(np.max(np.linalg.eigvals(Acl).real))
    if not margin > 0:
        return np.inf
    I = np.eye(Acl.shape[0])
    best = np.inf
    for f in fractions:
        alpha = f * margin
        shifted = Acl + alpha * I
        try:
            P = scipy.linalg.solve_continuous_lyapunov(shifted.T, -I)
        except (np.linalg.LinAlgError, ValueError):
            continue
        P = (P + P.T) / 2
        lyap = Acl.T @ P + P @ Acl + 2 * alpha * P
        slack = 1e3 * np.finfo(float).eps * np.linalg.norm(Acl, 2) * np.linalg.norm(P, 2)
        if np.linalg.eigvalsh(P)[0] <= 0 or np.linalg.eigvalsh((lyap + lyap.T) / 2)[-1] > -slack:
            continue
        out = np.linalg.eigvalsh(E @ np.linalg.solve(P, E.T))[-1]
        inp = np.linalg.eigvalsh(G.T @ P @ G)[-1]
        best = min(best, float(np.sqrt(out * inp) / alpha))
    return best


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

    ``sup ||e_p||`` is bounded from above by three terms. ``e_kept``, the harmonics
    ``|k| < samples / 4`` of the FFT solution, is maximised on a grid of ``samples *
    refine`` points, plus ``h/2 sum_k |k| omega ||coef_k||`` (the most ``||e_kept||``
    can rise between grid points of spacing h). Then ``sup ||e_p - e_kept||`` (the
    neglected harmonics and the aliasing of the kept FFT coefficients):

    - **proven** (``rigorous=True``) when ``nonlinearity`` is formjax's sin and each
      component of d(t) is ``c + A cos(q 2 pi t / period + psi)`` (the registered
      families): by Jacobi-Anger the exact coefficients obey ``|w_{l, m q}| <= gamma
      |J_m(A_l)| <= gamma (A_l/2)^|m| / |m|!``, summed beyond the kept band and beyond
      ``M - samples/4`` (aliasing), times a Lyapunov bound of ``sup ||E (i nu -
      Acl)^-1 G||``;
    - **estimated** (``rigorous=False``) otherwise: the norms of the computed
      harmonics ``|k| >= samples / 4`` summed. The whole ``e_bound`` is then an
      estimate, not a proof; ``not_rigorous_because`` says why.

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
    parts = _steady_parts(system, c, K, observer_gain, gamma, period, samples, refine, None)
    steady = parts.bound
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
        grid_max=parts.grid_max,
        grid_term=parts.grid_term,
        truncation_term=parts.truncation,
        rigorous=not parts.reason,
        truncation_bound=parts.proven,
        truncation_estimate=parts.estimate,
        transfer_bound=parts.transfer_bound,
        not_rigorous_because=parts.reason,
        residual=residual,
        period=float(period),
        samples=int(samples),
        steady_e=parts.norms,
    )
