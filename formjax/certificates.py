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
    "gain_blocks",
    "gains_certificate",
    "sprocedure_matrix",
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
    hi = -2.0 * abscissa  # V decays at most at twice the slowest linear rate
    lo = 0.0
    if prog.solve(hi * 1e-6) is None:
        return empty
    lo = hi * 1e-6
    for _ in range(30):
        mid = np.sqrt(lo * hi) if lo > 0 else hi / 2
        if prog.solve(mid) is not None:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.001:
            break
    ne = E.shape[0]

    def verify(a, sol):
        return verify_sprocedure(Acl, G, E, *sol, a, gamma, n, multiplier)

    # the certified rate: the largest bisected alpha whose solution passes the re-check
    rate = 0.0
    a = lo
    for _ in range(20):
        sol = prog.solve(a)
        if sol is not None and verify(a, sol)[0]:
            rate = a
            break
        a *= 0.97
    candidates = []
    tried = list(lo * np.geomspace(0.02, 0.999, n_alpha))
    tried += [float(a) for a in np.atleast_1d(extra_alphas) if 0 < a < lo]
    for a in tried:
        sol = prog.solve(a)
        if sol is not None:
            candidates.append((sol[2] / a, a, sol))
    candidates.sort(key=lambda c: c[0])
    chosen = None
    for _, a, sol in candidates:
        ok, lmi_eig, ef, tau, P = verify(a, sol)
        if ok:
            chosen = (a, sol[2], lmi_eig, ef, tau, P)
            break
    if chosen is None:
        return dataclasses.replace(empty, decay_rate=rate)
    a, sigma, lmi_eig, e_factor, tau, P = chosen
    rate = max(rate, a)  # a verified certificate at alpha = a certifies that rate too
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
