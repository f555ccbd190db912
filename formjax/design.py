"""One entry point for gain designs, each returned with its proof: :func:`design`.

Methods:

* ``"theorem1"``: the LMIs (12)-(13) of the paper (:func:`formjax.synthesize`, or
  :func:`formjax.best_design` when kappa and p1 are not given); the proof is Theorem 1's
  certificate and bound.
* ``"s-procedure"``: gains chosen to minimise the certified ultimate bound of the stacked
  error system (14)/(16), the Lipschitz term handled by per-follower S-procedure
  multipliers as in :func:`formjax.gains_certificate` (:func:`sprocedure_design`); for a
  periodic formation the bound is the steady-state certificate
  (:func:`formjax.certificates.steady_state_certificate`). When the start does not
  certify at the target gamma, :func:`continuation_design` walks gamma up from where it
  does, re-designing the gains at each stage, to the target or the largest gamma it
  certifies (with the reason it stopped).
* ``"lqr"`` and ``"place"``: linear baselines (Riccati or pole placement), with the
  S-procedure certificate when one exists.

**Sign convention.** Protocol (5) applies ``u_i = c K z_i + ...``: the *plus* sign. The
gains of ``control.lqr`` or ``scipy.signal.place_poles`` are for ``u = -K x``; they are
converted explicitly by :func:`from_standard_gain` (``K = -K_std / c``), never silently.
Every design's Params are checked by :meth:`FormationSystem.make_params`, which warns
when a mode ``A + c lam B K`` or ``S - lam L B F`` of the error system is unstable.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize

from . import _cvx
from . import theorem1 as t1
from ._checks import as_matrix, positive_scalar
from ._errors import InfeasibleLMIError
from .certificates import (
    GainsCertificate,
    SteadyStateCertificate,
    _GainsProgram,
    formation_input,
    formation_period,
    gain_blocks,
    gains_certificate,
    sprocedure_matrix,
    steady_state_certificate,
    steady_sup,
    verify_sprocedure,
)
from .model import formation_sup_norm
from .stability import ModeStability, error_system_modes
from .synthesis import best_design, synthesize

__all__ = [
    "METHODS",
    "Continuation",
    "Design",
    "SProcedureDesign",
    "SProcedureLimit",
    "continuation_design",
    "design",
    "from_standard_gain",
    "largest_sprocedure_gamma",
    "lqr_gains",
    "place_gains",
    "sprocedure_design",
]

METHODS = ("theorem1", "s-procedure", "lqr", "place")


def from_standard_gain(K_std, c: float) -> np.ndarray:
    """The K of protocol (5) (``u = +c K z``) from a gain of the ``u = -K_std x`` convention.

    ``K = -K_std / c``, so that ``c K = -K_std``: the loop ``A + c lam B K`` of mode lam
    equals the textbook ``A - lam B K_std``.
    """
    c = positive_scalar("c", c)
    return -np.atleast_2d(np.asarray(K_std, dtype=np.float64)) / c


def _min_re_eig(L1) -> float:
    return float(np.min(np.linalg.eigvals(np.asarray(L1)).real))


def lqr_gains(system, *, c: float | None = None, Q=None, R=None, Q_obs=None):
    """Riccati baseline ``(c, K, L)`` that makes every mode of (14)/(16) stable.

    With ``P`` from ``A^T P + P A - P B R^-1 B^T P + Q = 0``, ``K_std = R^-1 B^T P`` (the
    ``u = -K_std x`` gain) and ``c >= 1 / (2 min Re lam(L1))``, every block
    ``A - c lam B K_std`` is Hurwitz (the classic consensus-region argument); the K of (5)
    is ``-K_std`` (:func:`from_standard_gain` with c = 1 folded into c). The observer gain
    is the dual: ``Y`` from ``S Y + Y S^T - Y C^T C Y + Q_obs = 0`` with ``C = B F`` and
    ``L = k Y C^T``, ``k = max(1, 1 / (2 min Re lam))``. Without c, c = k.
    """
    A, B, F, S = (np.asarray(a, dtype=np.float64) for a in (system.A, system.B, system.F, system.S))
    n, m, s = A.shape[0], B.shape[1], S.shape[0]
    Q = np.eye(n) if Q is None else as_matrix("Q", Q, (n, n))
    R = np.eye(m) if R is None else as_matrix("R", R, (m, m))
    Qo = np.eye(s) if Q_obs is None else as_matrix("Q_obs", Q_obs, (s, s))
    lam = _min_re_eig(system.L1)
    c = max(1.0, 1.0 / (2.0 * lam)) if c is None else positive_scalar("c", c)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K_std = np.linalg.solve(R, B.T @ P)
    C = B @ F
    Y = scipy.linalg.solve_continuous_are(S.T, C.T, Qo, np.eye(C.shape[0]))
    # c K = -c_needed K_std whatever c is: the argument needs 2 c_needed min Re lam >= 1
    c_needed = max(1.0, 1.0 / (2.0 * lam))
    K = from_standard_gain(K_std * c_needed, c)
    return float(c), K, c_needed * Y @ C.T


def place_gains(system, poles, observer_poles, *, c: float = 1.0):
    """Pole-placement baseline ``(c, K, L)``.

    ``K_std = place_poles(A, B, poles)`` is the ``u = -K_std x`` gain of the mode with
    the smallest ``|lam|`` of L1, ``lam_0``: ``K = -K_std / (c lam_0)``
    (:func:`from_standard_gain`), so ``A + c lam_0 B K = A - B K_std`` has exactly
    ``poles``; likewise ``L = L_std / lam_0`` with ``L_std^T = place_poles(S^T, (B F)^T,
    observer_poles)`` placing ``S - L_std' F`` (L acts only through ``L B``, so
    ``L_std = L_std' B^+``). The other modes are not placed; :func:`design` reports their
    stability.
    """
    A, B, F, S = (np.asarray(a, dtype=np.float64) for a in (system.A, system.B, system.F, system.S))
    lams = np.linalg.eigvals(np.asarray(system.L1))
    lam0 = lams[np.argmin(np.abs(lams))]
    if abs(lam0.imag) > 1e-9:
        raise ValueError(
            "`place` needs a real eigenvalue of L1 of smallest modulus, got "
            f"{complex(lam0):.4g}; use method='lqr' for this graph"
        )
    # scipy.signal takes a second to import: only pole placement pays for it
    from scipy.signal import place_poles

    K_std = place_poles(A, B, np.asarray(poles)).gain_matrix
    # L enters only through L B (s x m): place S - L_std F, then L = L_std B^+
    L_std = place_poles(S.T, F.T, np.asarray(observer_poles)).gain_matrix.T
    L_std = L_std @ np.linalg.pinv(B)
    c = positive_scalar("c", c)
    return float(c), from_standard_gain(K_std / lam0.real, c), L_std / lam0.real


# --------------------------------------------------------------------------------------
# the S-procedure design
# --------------------------------------------------------------------------------------


def _affine_basis(fun, shape):
    """``fun(X) = F0 + sum_k X_k (F_k - F0)`` for an affine ``fun`` of a ``shape`` matrix."""
    zero = fun(np.zeros(shape))
    out = []
    for k in range(int(np.prod(shape))):
        E = np.zeros(int(np.prod(shape)))
        E[k] = 1.0
        out.append([f - f0 for f, f0 in zip(fun(E.reshape(shape)), zero, strict=True)])
    return zero, out


class _GainStep:
    """For fixed P: the best ``sigma / alpha`` over (c K, L, tau, sigma, alpha), by LMIs.

    ``Acl`` and ``G`` are affine in (c K, L); their maps are read off
    :func:`formjax.certificates.gain_blocks` at a basis, so the LMI is the one
    :func:`formjax.certificates.sprocedure_matrix` builds for the certificate. With P
    fixed the matrix is affine in (c K, L, tau, sigma, alpha) jointly; the ratio
    sigma / alpha (the squared bound up to constants) is minimised by Dinkelbach steps
    ``min sigma - r alpha`` with r the last ratio.
    """

    def __init__(self, system, gamma, multiplier, lmi_margin, solver, gain_radius):
        import cvxpy as cp

        N, n, m, s = system.dims
        self.solver, self.n = solver, n
        self.Kc = cp.Variable((m, n))
        self.L = cp.Variable((s, n))
        kzero, kbasis = _affine_basis(
            lambda Kc: gain_blocks(system, 1.0, Kc, np.zeros((s, n)))[:2], (m, n)
        )
        _, lbasis = _affine_basis(
            lambda L: gain_blocks(system, 1.0, np.zeros((m, n)), L)[:2], (s, n)
        )
        Kflat, Lflat = cp.vec(self.Kc, order="C"), cp.vec(self.L, order="C")
        self.Acl = kzero[0] + sum(Kflat[k] * b[0] for k, b in enumerate(kbasis))
        self.Acl = self.Acl + sum(Lflat[k] * b[0] for k, b in enumerate(lbasis))
        self.G = kzero[1] + sum(Lflat[k] * b[1] for k, b in enumerate(lbasis))
        self.E = gain_blocks(system, 1.0, np.zeros((m, n)), np.zeros((s, n)))[2]
        self.gamma, self.multiplier, self.lmi_margin = gamma, multiplier, lmi_margin
        self.radius = gain_radius
        self.tau = cp.Variable(N if multiplier == "per-agent" else 1, nonneg=True)
        self.sigma = cp.Variable(nonneg=True)
        self.alpha = cp.Variable(nonneg=True)

    def solve(self, P, ratio, Kc0, L0, dinkelbach: int = 2):
        """``(c K, L, alpha)`` or None; ``ratio`` is the current sigma / alpha."""
        import cvxpy as cp

        big = sprocedure_matrix(
            self.Acl,
            self.G,
            self.E,
            P,
            self.tau,
            self.sigma,
            self.alpha,
            self.gamma,
            self.n,
            self.multiplier,
            xp=t1.cvxpy_backend(),
        )
        cons = [(big + big.T) / 2 << -self.lmi_margin * np.eye(big.shape[0])]
        if self.radius is not None:
            # a trust region keeps the gains near the last certified ones (the LMI is
            # only valid for this P, and the gains must stay reasonable for simulation)
            cons += [
                cp.norm(self.Kc - Kc0, "fro") <= self.radius * max(np.linalg.norm(Kc0), 1.0),
                cp.norm(self.L - L0, "fro") <= self.radius * max(np.linalg.norm(L0), 1.0),
            ]
        r = cp.Parameter(nonneg=True)
        prob = cp.Problem(cp.Minimize(self.sigma - r * self.alpha), cons)
        out = None
        for _ in range(dinkelbach):
            r.value = ratio
            status = _cvx.solve(prob, self.solver)
            if status not in _cvx.SOLVED or self.alpha.value is None or self.alpha.value <= 0:
                break
            out = (np.array(self.Kc.value), np.array(self.L.value), float(self.alpha.value))
            ratio = float(self.sigma.value) / float(self.alpha.value)
        return out


def _best_alpha(system, Kc, L, alpha0, gamma, eps0, multiplier, lmi_margin, solver, spread):
    """For fixed gains: P, tau, sigma at alphas around alpha0, each re-checked in NumPy.

    Returns ``(bound, alpha, P, tau, sigma)`` of the best verified alpha, or None.
    """
    Acl, G, E = gain_blocks(system, 1.0, Kc, L)
    hi = -2.0 * float(np.max(np.linalg.eigvals(Acl).real))
    if not hi > 0:
        return None
    n = system.dims[1]
    prog = _GainsProgram(Acl, G, E, n, gamma, multiplier, lmi_margin, solver)
    best = None
    for a in np.unique(np.minimum(alpha0 * np.asarray(spread), 0.999 * hi)):
        sol = prog.solve(a)
        if sol is None:
            continue
        ok, _, ef, tau, P = verify_sprocedure(Acl, G, E, *sol, a, gamma, n, multiplier)
        bound = float(np.sqrt(sol[2] * ef / a) * eps0)
        if ok and (best is None or bound < best[0]):
            best = (bound, float(a), P, tau, sol[2])
    return best


@dataclasses.dataclass(frozen=True)
class SProcedureDesign:
    """Gains designed to minimise the S-procedure certificate of (14)/(16).

    Attributes:
        c, K, observer_gain: the design (only c K matters in (14)/(16); c is kept as given).
        certificate: the :class:`~formjax.GainsCertificate` of the final gains, recomputed
            from scratch by :func:`formjax.gains_certificate` (the formation's input
            treated as unknown, of size ``gamma ||d||``).
        steady: the :class:`~formjax.certificates.SteadyStateCertificate` of the final
            gains (periodic formations; None otherwise): the formation's periodic
            response plus the residual certified by ``certificate``.
        history: per iteration, the certified bound of the iterate (each re-checked in
            NumPy) and whether it was accepted.
        initial_bound: the certified bound of the initial gains, of the same kind as
            :attr:`e_bound` (the smaller of the two certificates).
        gamma, eps0: the Lipschitz constant and ``sup ||d||`` used.
        wall_time: seconds.
    """

    c: float
    K: np.ndarray
    observer_gain: np.ndarray
    certificate: GainsCertificate
    history: list[dict]
    initial_bound: float
    gamma: float
    eps0: float
    wall_time: float
    steady: SteadyStateCertificate | None = None

    @property
    def e_bound(self) -> float:
        """The certified ``limsup ||e||``: the smaller of the two certificates."""
        b = float(self.certificate.e_bound)
        if self.steady is not None and self.steady.ok:
            b = min(b, float(self.steady.e_bound))
        return b

    @property
    def bounds(self) -> np.ndarray:
        """The certified bound of every accepted iterate."""
        return np.array([h["e_bound"] for h in self.history if h["accepted"]])

    def params(self, system, **kw):
        """Simulation Params of the design (gamma defaults to the design's)."""
        kw.setdefault("gamma", self.gamma)
        return system.make_params(self.c, self.K, self.observer_gain, **kw)

    def to_dict(self) -> dict:
        return {
            "c": self.c,
            "K": self.K.tolist(),
            "observer_gain": self.observer_gain.tolist(),
            "certificate": self.certificate.to_dict(),
            "steady": None if self.steady is None else self.steady.to_dict(),
            "e_bound": self.e_bound,
            "history": self.history,
            "initial_bound": self.initial_bound,
            "gamma": self.gamma,
            "eps0": self.eps0,
            "wall_time_s": self.wall_time,
        }

    def plot(self, ax=None):
        """The certified bound over the iterations (log scale)."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(5, 3.2))
        steps = [k for k, r in enumerate(self.history) if r["accepted"]]
        ax.semilogy(steps, [self.history[k]["e_bound"] for k in steps], "o-", label="class")
        st = [k for k in steps if self.history[k].get("steady_bound") is not None]
        if st:
            ax.semilogy(st, [self.history[k]["steady_bound"] for k in st], "s-", label="steady")
            ax.legend()
        ax.set_xlabel("step (alternations, then steady-state rounds)")
        ax.set_ylabel("certified limsup ||e||")
        ax.set_title(f"S-procedure design, gamma = {self.gamma:g}")
        return ax.figure


def sprocedure_design(
    system,
    c: float,
    K,
    observer_gain,
    *,
    gamma: float | None = None,
    eps0: float | None = None,
    iterations: int = 8,
    multiplier: str = "per-agent",
    gain_radius: float | None = 0.5,
    n_alpha: int = 8,
    rel_tol: float = 1e-3,
    lmi_margin: float = 1e-7,
    solver: str | None = None,
    certificate: str = "auto",
    period: float | None = None,
    steady_rounds: int = 2,
    rate_rtol: float = 1e-3,
    start_certificate: GainsCertificate | None = None,
) -> SProcedureDesign:
    """(c K, L) minimising the certified ultimate bound of (14)/(16), by alternating LMIs.

    The certificate of :func:`formjax.gains_certificate` seeks ``P, tau, sigma`` with the
    S-procedure matrix (:func:`formjax.certificates.sprocedure_matrix`) negative; it is
    bilinear in ``(P, (c K, L))``. The design alternates two convex steps, each of which
    keeps the previous point feasible, so the certified bound never increases:

    1. gains fixed: :func:`formjax.gains_certificate` (an LMI in P, tau, sigma for each
       alpha of a grid; the bound ``sqrt(sigma lambda_max(E P^-1 E^T) / alpha) eps0``);
    2. P and alpha fixed: min sigma over ``(c K, L, tau, sigma)``, an LMI because
       ``Acl`` and ``G = [I; L1 (x) L]`` are affine in ``(c K, L)`` (within a trust
       region of relative radius ``gain_radius`` around the last gains).

    Every iterate is re-certified from scratch in NumPy (step 1 with its re-check), and
    only a certified decrease is accepted. With ``certificate="steady-state"`` (the
    default ``"auto"`` when the formation is periodic) the result is the accepted iterate
    with the smallest :func:`formjax.certificates.steady_state_certificate`
    ``sup ||e_p|| (1 + r)``, r the iterate's bound / eps0 (the alternation minimises r,
    the factor of the formation's periodic response in that certificate); otherwise the
    last accepted iterate.

    Args:
        system: the FormationSystem; c, K, observer_gain: a starting design (its loop must
            be stable; e.g. the published gains or :func:`lqr_gains`).
        gamma: the Lipschitz constant to certify (default the model's).
        eps0: ``sup ||d(t)||`` (default from the formation).
        iterations: alternations (>= 0).
        multiplier: ``"per-agent"`` or ``"stacked"`` (see gains_certificate).
        gain_radius: trust-region radius relative to the gains' norm (None: none).
        n_alpha: alphas tried per certificate.
        rel_tol: stop when an iteration improves the bound by less than this fraction.
        solver: cvxpy solver (default Clarabel, SCS as the fallback).
        certificate: ``"steady-state"``, ``"class"`` (the formation's input treated as
            unknown only) or ``"auto"`` (steady-state when the period is known).
        period: the formation's period (default ``2 pi / omega`` when it has one).
        steady_rounds: with the steady-state certificate, rounds of a local search
            (Nelder-Mead within the trust region) that lower ``sup ||e_p||``, each result
            certified from scratch and accepted only when its certified bound falls.
        rate_rtol: the tolerance of each certificate's decay-rate bisection
            (:func:`formjax.gains_certificate`).
        start_certificate: a certificate of the starting gains at this gamma already in
            hand (e.g. the continuation's, re-checked in NumPy); it replaces the start's
            own :func:`formjax.gains_certificate` (its ok verdict is re-read, never assumed).

    Raises:
        InfeasibleLMIError: if the starting gains have no certificate at this gamma.
    """
    t0 = time.perf_counter()
    gamma = (
        float(system.model.gamma)
        if gamma is None
        else positive_scalar("gamma", gamma, allow_zero=True)
    )
    eps0 = formation_sup_norm(system.formation) if eps0 is None else positive_scalar("eps0", eps0)
    if not (isinstance(iterations, int | np.integer) and iterations >= 0):
        raise ValueError(f"`iterations` must be an integer >= 0, got {iterations!r}")
    c = positive_scalar("c", c)
    if certificate not in ("auto", "steady-state", "class"):
        raise ValueError(
            f"`certificate` must be 'auto', 'steady-state' or 'class', got {certificate!r}"
        )
    if certificate != "class" and period is None:
        try:
            period = formation_period(system.formation)
        except ValueError:
            if certificate == "steady-state":
                raise
            certificate = "class"
    cert_kw = dict(
        gamma=gamma,
        eps0=eps0,
        multiplier=multiplier,
        n_alpha=n_alpha,
        lmi_margin=lmi_margin,
        solver=solver,
        rate_rtol=rate_rtol,
    )
    Kc = c * np.atleast_2d(np.asarray(K, dtype=np.float64))
    L = np.asarray(observer_gain, dtype=np.float64)
    if start_certificate is not None and start_certificate.gamma != gamma:
        raise ValueError(
            f"`start_certificate` is for gamma = {start_certificate.gamma:g}, the design "
            f"for gamma = {gamma:g}"
        )
    cert = start_certificate or gains_certificate(system, 1.0, Kc, L, **cert_kw)
    if not cert.ok:
        raise InfeasibleLMIError(
            f"the starting gains have no S-procedure certificate at gamma = {gamma:g} "
            f"(linear abscissa {cert.linear_abscissa:.4g}); start from gains that certify "
            "(e.g. a smaller gamma's design) or lower gamma"
        )
    initial = float(cert.e_bound)
    history = [{"iteration": 0, "e_bound": initial, "alpha": cert.alpha, "accepted": True}]
    accepted = [(initial, Kc, L, cert.alpha)]
    step = _GainStep(system, gamma, multiplier, lmi_margin, solver, gain_radius)
    cur = (initial, Kc, L, cert.alpha, cert.P, cert.sigma)
    spread = np.geomspace(0.6, 1.6, max(int(n_alpha), 1))
    fails = 0
    for it in range(1, int(iterations) + 1):
        bound0, Kc0, L0, alpha0, P0, sigma0 = cur
        sol = step.solve(P0, sigma0 / alpha0, Kc0, L0)
        new = None
        if sol is not None:
            Kc1, L1, alpha1 = sol
            # every iterate is re-certified from its gains alone (P re-optimised, NumPy)
            new = _best_alpha(
                system, Kc1, L1, alpha1, gamma, eps0, multiplier, lmi_margin, solver, spread
            )
        better = new is not None and new[0] < bound0
        history.append(
            {
                "iteration": it,
                "e_bound": None if new is None else new[0],
                "alpha": None if new is None else new[1],
                "accepted": bool(better),
                "radius": step.radius,
            }
        )
        if better:
            cur = (new[0], Kc1, L1, new[1], new[2], new[4])
            accepted.append((new[0], Kc1, L1, new[1]))
            fails = 0 if new[0] < bound0 * (1 - rel_tol) else fails + 1
            if step.radius is not None:
                step.radius = min(2.0, 1.5 * step.radius)
        else:
            fails += 1
            if step.radius is not None:
                step.radius = 0.5 * step.radius  # a smaller trust region, then try again
        if fails >= 3:
            break
    chosen = accepted[-1]
    if certificate != "class":
        # rank the accepted iterates by the steady-state bound sup||e_p|| (1 + bound/eps0)
        def steady_rank(it):
            sup = steady_sup(system, 1.0, it[1], it[2], gamma=gamma, period=period)
            return sup[0] * (1 + it[0] / eps0)

        chosen = min(accepted, key=steady_rank)
    Kc, L = chosen[1], chosen[2]
    # the final gains' certificate from scratch (gains_certificate: its own alpha search)
    if chosen is accepted[0]:
        final = cert  # the start's own certificate (gains_certificate, from scratch)
    else:
        final = gains_certificate(system, 1.0, Kc, L, extra_alphas=[chosen[3]], **cert_kw)
    steady = None
    if certificate != "class":
        steady = steady_state_certificate(
            system, 1.0, Kc, L, gamma=gamma, period=period, residual_of=final
        )
        # the initial gains' bound of the same kind as the result's
        initial = min(
            initial,
            steady_state_certificate(
                system, 1.0, accepted[0][1], accepted[0][2], gamma=gamma, period=period,
                residual_of=cert,
            ).e_bound,
        )  # fmt: skip
        for rnd in range(int(steady_rounds)):
            # the steady-state bound is about sup ||e_p|| (1 + r): lower sup ||e_p|| by a
            # derivative-free local search, then certify the new gains from scratch
            Kc1, L1 = _lower_steady_sup(system, Kc, L, gamma, period, gain_radius or 0.5)
            cert1 = gains_certificate(system, 1.0, Kc1, L1, **cert_kw)
            st1 = None
            if cert1.ok:
                st1 = steady_state_certificate(
                    system, 1.0, Kc1, L1, gamma=gamma, period=period, residual_of=cert1
                )
            better = st1 is not None and st1.ok and st1.e_bound < steady.e_bound * (1 - rel_tol)
            history.append(
                {
                    "iteration": len(history),
                    "stage": f"steady-state round {rnd + 1}",
                    "e_bound": float(cert1.e_bound),
                    "steady_bound": None if st1 is None else float(st1.e_bound),
                    "alpha": float(cert1.alpha),
                    "accepted": bool(better),
                }
            )
            if not better:
                break
            Kc, L, final, steady = Kc1, L1, cert1, st1
    wall = time.perf_counter() - t0
    return SProcedureDesign(
        float(c), Kc / c, L, final, history, initial, gamma, eps0, wall, steady=steady
    )


def _lower_steady_sup(system, Kc, L, gamma, period, radius, max_evals=300):
    """Nelder-Mead on ``sup ||e_p||`` over (c K, L) within a relative trust region,
    keeping the loop at least half as fast as it was (linear abscissa)."""
    shapes = (Kc.shape, L.shape)
    x0 = np.concatenate([Kc.ravel(), L.ravel()])
    scale = max(float(np.linalg.norm(x0)), 1.0)

    def unpack(x):
        return x[: Kc.size].reshape(shapes[0]), x[Kc.size :].reshape(shapes[1])

    def abscissa(x):
        Acl = gain_blocks(system, 1.0, *unpack(x))[0]
        return float(np.max(np.linalg.eigvals(Acl).real))

    ab0 = abscissa(x0)
    what = formation_input(system, gamma=gamma, period=period, samples=128)

    def objective(x):
        if np.linalg.norm(x - x0) > radius * scale or abscissa(x) > 0.5 * ab0:
            return np.inf
        kc, lo = unpack(x)
        return steady_sup(system, 1.0, kc, lo, gamma=gamma, period=period, refine=2, what=what)[0]

    res = scipy.optimize.minimize(
        objective, x0, method="Nelder-Mead", options={"maxfev": max_evals, "xatol": 1e-8}
    )
    x = res.x if np.isfinite(res.fun) and res.fun < objective(x0) else x0
    return unpack(x)


@dataclasses.dataclass(frozen=True)
class SProcedureLimit:
    """The largest gamma the S-procedure design certifies (alternating bisections).

    Attributes:
        gamma_max: the largest gamma with certified gains found.
        fixed_gain_gamma: the largest gamma certified for the starting gains alone.
        design: the gains certified at ``gamma_max`` with their certificate.
        tried: ``(gamma, certified, stage)`` for every point tested (stage ``"gains
            fixed"`` or ``"P fixed"``).
        rounds: ``gamma_max`` after each alternation.
    """

    gamma_max: float
    fixed_gain_gamma: float
    design: SProcedureDesign | None
    tried: list[tuple[float, bool, str]]
    rounds: list[float]

    def to_dict(self) -> dict:
        return {
            "gamma_max": self.gamma_max,
            "fixed_gain_gamma": self.fixed_gain_gamma,
            "tried": [list(t) for t in self.tried],
            "rounds": self.rounds,
            "design": None if self.design is None else self.design.to_dict(),
        }


class _Feasibility:
    """Is there a certificate at gamma? Gains fixed (P free) or P fixed (gains free)."""

    def __init__(self, system, multiplier, lmi_margin, solver, alpha_frac, gain_radius):
        self.system, self.n = system, system.dims[1]
        self.kw = (multiplier, lmi_margin, solver)
        self.alpha_frac, self.gain_radius = alpha_frac, gain_radius
        self.tried = []

    def gains_fixed(self, Kc, L, gamma):
        """``(P, tau, sigma, alpha)`` re-checked in NumPy, or None."""
        multiplier, lmi_margin, solver = self.kw
        Acl, G, E = gain_blocks(self.system, 1.0, Kc, L)
        abscissa = float(np.max(np.linalg.eigvals(Acl).real))
        out = None
        if abscissa < 0:
            a = -2.0 * abscissa * self.alpha_frac
            prog = _GainsProgram(Acl, G, E, self.n, gamma, multiplier, lmi_margin, solver)
            sol = prog.solve(a)
            if sol is not None:
                ok = verify_sprocedure(Acl, G, E, *sol, a, gamma, self.n, multiplier)[0]
                out = (*sol, a) if ok else None
        self.tried.append((float(gamma), out is not None, "gains fixed"))
        return out

    def p_fixed(self, P, sigma, alpha, Kc, L, gamma):
        """Gains certified at gamma found with P fixed (then re-certified with P free)."""
        multiplier, lmi_margin, solver = self.kw
        step = _GainStep(self.system, gamma, multiplier, lmi_margin, solver, self.gain_radius)
        sol = step.solve(P, sigma / alpha, Kc, L, dinkelbach=1)
        out = None
        if sol is not None:
            cert = self.gains_fixed(sol[0], sol[1], gamma)
            out = None if cert is None else (sol[0], sol[1], cert)
        self.tried.append((float(gamma), out is not None, "P fixed"))
        return out


def _bisect(test, lo, hi, rtol):
    """Largest x in [lo, hi] with test(x) not None, given test(lo) = lo_val; geometric."""
    best = None
    while hi / lo > 1 + rtol:
        mid = np.sqrt(lo * hi)
        val = test(mid)
        if val is not None:
            lo, best = mid, val
        else:
            hi = mid
    return lo, best


def largest_sprocedure_gamma(
    system,
    c,
    K,
    observer_gain,
    *,
    lo: float = 1e-3,
    hi: float = 10.0,
    rounds: int = 4,
    rtol: float = 0.01,
    gain_radius: float | None = 1.0,
    multiplier: str = "per-agent",
    lmi_margin: float = 1e-7,
    alpha_frac: float = 1e-3,
    solver: str | None = None,
    certify: bool = True,
) -> SProcedureLimit:
    """The largest gamma for which the S-procedure design finds certified gains.

    A certificate exists at gamma when the S-procedure LMI is feasible at some alpha > 0
    (sigma is then finite; the bound may be large). The bilinear search alternates two
    bisections on gamma (relative tolerance ``rtol``), each point certified from scratch
    with the gains fixed and re-checked in NumPy:

    1. gains fixed: the largest gamma with a certificate (P, tau, sigma free, alpha a
       fraction ``alpha_frac`` of the linear decay rate);
    2. P of that certificate fixed: the largest gamma for which some gains (within a
       trust region of relative radius ``gain_radius``) satisfy the LMI; those gains
       are then re-certified at that gamma with P free (step 1's test).

    Each round can only raise the certified gamma; the search stops after ``rounds`` or
    when a round gains less than ``rtol``. With ``certify``, the final gains get a full
    :func:`formjax.gains_certificate` at ``gamma_max`` (its bound).
    """
    t0 = time.perf_counter()
    lo, hi = positive_scalar("lo", lo), positive_scalar("hi", hi)
    if not hi > lo:
        raise ValueError(f"`hi` must be > `lo`, got lo = {lo:g}, hi = {hi:g}")
    if not (isinstance(rounds, int | np.integer) and rounds >= 0):
        raise ValueError(f"`rounds` must be an integer >= 0, got {rounds!r}")
    c = positive_scalar("c", c)
    Kc = c * np.atleast_2d(np.asarray(K, dtype=np.float64))
    L = np.asarray(observer_gain, dtype=np.float64)
    feas = _Feasibility(system, multiplier, lmi_margin, solver, alpha_frac, gain_radius)
    cert = feas.gains_fixed(Kc, L, lo)
    if cert is None:
        return SProcedureLimit(0.0, 0.0, None, feas.tried, [])
    g, found = _bisect(functools.partial(feas.gains_fixed, Kc, L), lo, hi, rtol)
    cert = found or cert
    fixed, history = g, [g]
    for _ in range(int(rounds)):
        P, _, sigma, alpha = cert
        g1, found = _bisect(functools.partial(feas.p_fixed, P, sigma, alpha, Kc, L), g, hi, rtol)
        if found is None:
            break
        Kc, L, cert = found
        # the new gains with P free again: push gamma further
        g2, more = _bisect(functools.partial(feas.gains_fixed, Kc, L), g1, hi, rtol)
        cert = more or cert
        gained = max(g1, g2) / g
        g = max(g1, g2)
        history.append(g)
        if gained < 1 + rtol:
            break
    design_out = None
    if certify:
        gc = gains_certificate(
            system, 1.0, Kc, L, gamma=g, multiplier=multiplier, lmi_margin=lmi_margin,
            solver=solver, n_alpha=6,
        )  # fmt: skip
        design_out = SProcedureDesign(
            float(c), Kc / c, L, gc, [], float(gc.e_bound), float(g), float(gc.eps0),
            time.perf_counter() - t0,
        )  # fmt: skip
    return SProcedureLimit(float(g), float(fixed), design_out, feas.tried, history)


# --------------------------------------------------------------------------------------
# design by continuation in gamma
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Continuation:
    """The walk of :func:`continuation_design` from a small gamma towards the target.

    Attributes:
        target_gamma: the gamma asked for.
        gamma: the largest gamma certified on the way (``== target_gamma`` when reached).
        reached: whether the target itself is certified.
        design: the :class:`SProcedureDesign` at ``gamma`` (its certificate recomputed
            from scratch).
        stages: one dict per attempted stage: ``gamma``, ``accepted``, ``how`` (``"gains
            redesigned"``, ``"gains kept"`` or ``"failed"``), ``e_bound`` (the certified
            bound of the accepted gains at that gamma, inf when none), ``step`` (the
            relative step tried), ``from_gamma`` (the last certified gamma when the stage
            was tried) and ``margin`` (the smallest margin t of the re-design, as ``shortfall``;
            None when the gains were kept).
        start_gamma: the gamma the start gains certify, where the walk began.
        reason: why the walk stopped ("" when the target was reached).
        shortfall: for a stop below the target, at the failed gamma that ended the walk:
            the smallest largest eigenvalue of the (z, eps) block of the S-procedure
            matrix (:func:`formjax.certificates.sprocedure_matrix`; alpha -> 0, sigma ->
            inf, trace P = dim z) reached over the gains, P and tau tried there (> 0:
            infeasible by that much); None when reached or when no re-design ran.
        gamma_rtol: the relative tolerance of the bisection on gamma.
        wall_time: seconds.
    """

    target_gamma: float
    gamma: float
    reached: bool
    design: SProcedureDesign
    stages: list[dict]
    start_gamma: float
    reason: str
    shortfall: float | None
    gamma_rtol: float
    wall_time: float

    @property
    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """``(gamma, certified bound)`` of the accepted stages, in order."""
        acc = [s for s in self.stages if s["accepted"]]
        return np.array([s["gamma"] for s in acc]), np.array([s["e_bound"] for s in acc])

    @property
    def e_bound(self) -> float:
        return self.design.e_bound

    def summary(self) -> str:
        """One line: what was certified, and why the walk stopped."""
        n = sum(s["accepted"] for s in self.stages)
        head = (
            f"continuation from gamma = {self.start_gamma:.4g} in {n} certified stages: "
            f"gamma = {self.gamma:.5g} certified, limsup ||e|| <= {self.e_bound:.5g}"
        )
        if self.reached:
            return head + f" (the target {self.target_gamma:g} reached)"
        return head + f"; the target {self.target_gamma:g} NOT reached: {self.reason}"

    def to_dict(self) -> dict:
        return {
            "target_gamma": self.target_gamma,
            "gamma": self.gamma,
            "reached": self.reached,
            "start_gamma": self.start_gamma,
            "reason": self.reason,
            "shortfall": self.shortfall,
            "gamma_rtol": self.gamma_rtol,
            "stages": [
                {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                 for k, v in s.items()}
                for s in self.stages
            ],
            "design": self.design.to_dict(),
            "wall_time_s": self.wall_time,
        }  # fmt: skip

    def plot(self, ax=None):
        """The certified bound against gamma along the walk
        (:func:`formjax.plotting.plot_continuation`)."""
        from .plotting.synthesis import plot_continuation

        return plot_continuation(self, ax=ax)


class _Margin:
    """The S-procedure LMI's margin ``t`` (``M <= t I``, (z, eps) block: sigma -> inf)
    minimised over the gains with P fixed, or over P with the gains fixed (trace P
    fixed: M is homogeneous in (P, tau)). Both steps lower the same t, so alternating
    them re-designs the gains at one gamma; t < 0 means feasible."""

    def __init__(self, system, multiplier, solver, gain_radius):
        self.system, self.multiplier, self.solver = system, multiplier, solver
        self.radius = gain_radius
        self.n = system.dims[1]
        self._gain = None

    def _small(self, Acl, G, E, P, tau, gamma):
        big = sprocedure_matrix(
            Acl, G, E, P, tau, 0.0, 0.0, gamma, self.n, self.multiplier, xp=t1.cvxpy_backend()
        )
        k = Acl.shape[0] + G.shape[1]
        return (big[:k, :k] + big[:k, :k].T) / 2, k

    def p_step(self, Kc, L, gamma):
        """``(t, P)`` for fixed gains, or None when the solver fails."""
        import cvxpy as cp

        Acl, G, E = gain_blocks(self.system, 1.0, Kc, L)
        nz, ne = Acl.shape[0], E.shape[0]
        P = cp.Variable((nz, nz), symmetric=True)
        tau = cp.Variable(ne // self.n if self.multiplier == "per-agent" else 1, nonneg=True)
        t = cp.Variable()
        mat, k = self._small(Acl, G, E, P, tau, gamma)
        cons = [mat << t * np.eye(k), P >> 0, cp.trace(P) == nz, t >= -1e3]
        prob = cp.Problem(cp.Minimize(t), cons)
        if _cvx.solve(prob, self.solver) not in _cvx.SOLVED or P.value is None:
            return None
        return float(t.value), (P.value + P.value.T) / 2

    def gains_step(self, P, Kc0, L0, gamma):
        """``(t, c K, L)`` for fixed P within the trust region, or None."""
        import cvxpy as cp

        if self._gain is None:  # the affine maps of (c K, L), built once
            self._gain = _GainStep(self.system, 0.0, self.multiplier, 0.0, self.solver, None)
        st = self._gain
        ne = st.E.shape[0]
        tau = cp.Variable(ne // self.n if self.multiplier == "per-agent" else 1, nonneg=True)
        t = cp.Variable()
        mat, k = self._small(st.Acl, st.G, st.E, P, tau, gamma)
        cons = [mat << t * np.eye(k), t >= -1e3]
        if self.radius is not None:
            cons += [
                cp.norm(st.Kc - Kc0, "fro") <= self.radius * max(np.linalg.norm(Kc0), 1.0),
                cp.norm(st.L - L0, "fro") <= self.radius * max(np.linalg.norm(L0), 1.0),
            ]
        prob = cp.Problem(cp.Minimize(t), cons)
        if _cvx.solve(prob, self.solver) not in _cvx.SOLVED or st.Kc.value is None:
            return None
        return float(t.value), np.array(st.Kc.value), np.array(st.L.value)


def _walk_certificate(system, Kc, L, found, gamma, eps0, multiplier, lmi_margin):
    """A GainsCertificate from a feasibility certificate ``(P, tau, sigma, alpha)`` of the
    walk, re-checked in NumPy (used where the alpha search of gains_certificate, at the
    very edge of feasibility, finds none)."""
    P, tau, sigma, alpha = found
    Acl, G, E = gain_blocks(system, 1.0, Kc, L)
    n, ne = system.dims[1], E.shape[0]
    ok, lmi_eig, ef, tau, P = verify_sprocedure(
        Acl, G, E, P, tau, sigma, alpha, gamma, n, multiplier
    )
    nrm = float(np.linalg.eigvalsh(np.block([[P, E.T], [E, np.eye(ne)]]))[0])
    return GainsCertificate(
        ok=bool(ok), decay_rate=float(alpha), alpha=float(alpha),
        e_bound=float(np.sqrt(sigma * ef / alpha) * eps0) if ok else np.inf,
        sigma=float(sigma), tau=tau, P=P, lmi_max_eig=lmi_eig, normalisation_min_eig=nrm,
        eps0=float(eps0), gamma=float(gamma),
        linear_abscissa=float(np.max(np.linalg.eigvals(Acl).real)), lmi_margin=lmi_margin,
        multiplier=multiplier,
    )  # fmt: skip


def continuation_design(
    system,
    gamma: float,
    start,
    *,
    gamma_rtol: float = 0.01,
    max_stages: int = 40,
    gain_radius: float = 1.0,
    rounds: int = 3,
    multiplier: str = "per-agent",
    lmi_margin: float = 1e-7,
    alpha_frac: float = 1e-3,
    solver: str | None = None,
    polish: bool = True,
    **design_options,
) -> Continuation:
    """Walk gamma up from where the start gains certify, re-designing the gains each stage.

    The S-procedure LMI (:func:`formjax.certificates.sprocedure_matrix`) is bilinear in
    the Lyapunov matrix P and the gains (c K, L). From gains certified at gamma_k, a stage
    to gamma_{k+1} = gamma_k (1 + h):

    1. certifies the current gains at gamma_{k+1} (P free), else
    2. re-designs them: up to ``rounds`` alternations of two convex steps that lower the
       same margin t of the LMI (``M <= t I``, trace P fixed): gains (c K, L) with P
       fixed, within a trust region of relative radius ``gain_radius``, then P with the
       gains fixed; as soon as t < 0 the gains are certified from scratch (P free,
       re-checked in NumPy).

    After an accepted stage P is re-centred (the P step at the new gamma), when the next
    stage first needs it.

    An accepted stage doubles the step h (up to 4); a failed one halves it, and the walk
    stops when the step falls below ``gamma_rtol``: the last certified gamma is then the
    largest this walk reaches, to that tolerance. The walk starts at the largest gamma
    (bisected to 10 %, below ``gamma``) the start gains certify with P free; a stable
    linear loop always certifies some gamma > 0.
    The result is re-designed at the last certified gamma by :func:`sprocedure_design`
    (``design_options``; after a walk by default 3 iterations, from the walk's
    certificate, with a 5 % decay-rate bisection): every certificate on the way, and the
    final one, is re-checked in NumPy.

    Args:
        system: the FormationSystem.
        gamma: the target Lipschitz constant.
        start: ``(c, K, L)`` of a stable loop (e.g. :func:`lqr_gains`).
        gamma_rtol: relative tolerance on the largest certified gamma.
        max_stages: at most this many stages (accepted or not).
        gain_radius: the trust region of step 2, relative to the gains' norm.
        rounds: alternations per stage.
        multiplier, lmi_margin, solver: as in :func:`formjax.gains_certificate`.
        alpha_frac: the decay rate alpha of the feasibility tests, as a fraction of the
            linear decay rate (small: feasibility is easiest for small alpha).
        polish: re-design at the last certified gamma with :func:`sprocedure_design`
            (``design_options``); False keeps the walk's last gains and certificate.
        design_options: passed to :func:`sprocedure_design` for the final design.

    Returns:
        A :class:`Continuation`; its ``reason`` names the LMI that failed and by how much.

    Raises:
        InfeasibleLMIError: if the start's linear loop is not stable, or it certifies no
            gamma down to 1e-8 times the target.
    """
    t0 = time.perf_counter()
    gamma = positive_scalar("gamma", gamma)
    gamma_rtol = positive_scalar("gamma_rtol", gamma_rtol)
    if not (isinstance(max_stages, int | np.integer) and max_stages >= 1):
        raise ValueError(f"`max_stages` must be an integer >= 1, got {max_stages!r}")
    c0, K0, L0 = start
    c0 = positive_scalar("c", c0)
    Kc = c0 * np.atleast_2d(np.asarray(K0, dtype=np.float64))
    L = np.asarray(L0, dtype=np.float64)
    abscissa = float(np.max(np.linalg.eigvals(gain_blocks(system, 1.0, Kc, L)[0]).real))
    if not abscissa < 0:
        raise InfeasibleLMIError(
            f"the start gains' linear loop (14)/(16) is not stable (abscissa {abscissa:.4g}); "
            "continuation needs a stable start (e.g. formjax.design(system, 'lqr'))"
        )
    feas = _Feasibility(system, multiplier, lmi_margin, solver, alpha_frac, gain_radius)
    eps0 = formation_sup_norm(system.formation)

    def stage_certificate(kc, lo, g, found):
        """The better of the feasibility certificate ``found`` (alpha small) and one at
        alpha = a fifth of the linear decay rate, as a GainsCertificate re-checked in
        NumPy (:func:`_walk_certificate`)."""
        best = _walk_certificate(system, kc, lo, found, g, eps0, multiplier, lmi_margin)
        hi = -2.0 * float(np.max(np.linalg.eigvals(gain_blocks(system, 1.0, kc, lo)[0]).real))
        got = _best_alpha(system, kc, lo, hi, g, eps0, multiplier, lmi_margin, solver, (0.2,))
        if got is not None and got[0] < best.e_bound:
            _, a, P, tau, sigma = got
            other = _walk_certificate(
                system, kc, lo, (P, tau, sigma, a), g, eps0, multiplier, lmi_margin
            )
            best = other if other.ok and other.e_bound < best.e_bound else best
        return best

    # the start: the largest gamma below the target that the start gains certify
    g_fail, cert, g = gamma, None, gamma
    for k in range(9):
        g = gamma * 10.0**-k
        cert = feas.gains_fixed(Kc, L, g)
        if cert is not None:
            break
        g_fail = g
    if cert is None:
        raise InfeasibleLMIError(
            f"the start gains certify no gamma down to {g:.3g} (the S-procedure LMI of "
            "gains_certificate is infeasible); start from other gains"
        )
    if g < gamma:  # the walk refines from here: a coarse start is enough
        tol = max(gamma_rtol, 0.1)
        g, found = _bisect(functools.partial(feas.gains_fixed, Kc, L), g, g_fail, tol)
        cert = found or cert
    g = start_gamma = float(g)
    margin = _Margin(system, multiplier, solver, gain_radius)
    nz = gain_blocks(system, 1.0, Kc, L)[0].shape[0]
    stage_cert = stage_certificate(Kc, L, g, cert)
    stages = [
        {"gamma": g, "accepted": True, "how": "start", "step": 0.0,
         "e_bound": float(stage_cert.e_bound), "from_gamma": None, "margin": None}
    ]  # fmt: skip
    Pc = cert[0] / np.trace(cert[0]) * cert[0].shape[0]  # re-centred when first needed
    centre = True
    h, fail_at = 1.0, None
    while g < gamma and len(stages) < max_stages:
        g1 = float(min(gamma, g * (1.0 + h)))
        # re-design at g1: alternate the margin's gain step (P fixed, in the trust region;
        # first the most interior P of the last certified gains) and P step (gains fixed)
        how, Kc1, L1, cert1 = "gains kept", Kc, L, feas.gains_fixed(Kc, L, g1)
        if cert1 is None and rounds > 0 and centre:
            # the most interior P of the last certified gains at their gamma (solved
            # only when a stage needs it, not after every accepted one)
            centred, centre = margin.p_step(Kc, L, g), False
            Pc = Pc if centred is None else centred[1]
        P1 = Pc
        best_t = None  # the smallest margin t reached at g1 (> 0: the LMI infeasible)
        for _ in range(int(rounds) if cert1 is None else 0):
            got = margin.gains_step(P1, Kc1, L1, g1)
            if got is None:
                break
            how, Kc1, L1 = "gains redesigned", got[1], got[2]
            best_t = got[0] if best_t is None else min(best_t, got[0])
            if got[0] < 0 and (cert1 := feas.gains_fixed(Kc1, L1, g1)) is not None:
                break
            got = margin.p_step(Kc1, L1, g1)
            if got is None:
                break
            P1, best_t = got[1], min(best_t, got[0])
        ok = cert1 is not None
        if ok:
            stage_cert = stage_certificate(Kc1, L1, g1, cert1)
        stages.append(
            {"gamma": g1, "accepted": ok, "how": how if ok else "failed", "step": g1 / g - 1.0,
             "e_bound": float(stage_cert.e_bound) if ok else np.inf, "from_gamma": g,
             "margin": best_t}
        )  # fmt: skip
        if ok:
            g, Kc, L, cert, fail_at, centre = g1, Kc1, L1, cert1, None, True
            h = min(4.0, 2.0 * h)
        else:
            fail_at, h = g1, (g1 / g - 1.0) / 2.0
            if h < gamma_rtol:
                break
    reached = g >= gamma
    reason, shortfall = "", None
    if not reached:
        if fail_at is None or h >= gamma_rtol:
            reason = (
                f"stopped after max_stages = {max_stages} stages, before the step was "
                f"resolved to {gamma_rtol:.0%}"
            )
        else:
            last = stages[-1]
            shortfall = last["margin"]
            if shortfall is None:
                by = "no re-design ran there (rounds = 0 or the solver failed)"
            elif shortfall >= 0:
                by = (
                    "the LMI's (z, eps) block (alpha -> 0, sigma -> inf) must be negative "
                    f"definite, and its largest eigenvalue is at best {shortfall:+.3g} (trace "
                    f"P = {nz}) over the gains, P and tau tried: infeasible by that much"
                )
            else:
                by = (
                    f"the LMI's (z, eps) block reached a largest eigenvalue of "
                    f"{shortfall:+.3g} (< 0, trace P = {nz}), but the full certificate "
                    f"(alpha > 0, margin {lmi_margin:g}, ||e||^2 <= V) failed its solve or "
                    "NumPy re-check there: the edge is within solver accuracy"
                )
            reason = (
                f"gamma = {g:.5g} is certified and gamma = {fail_at:.5g} "
                f"({fail_at / g - 1:+.2%}) is not, and the next step ({h:+.2%}) would be "
                f"below the tolerance {gamma_rtol:.0%}: at {fail_at:.5g} the S-procedure LMI "
                "of gains_certificate is infeasible for the gains certified at "
                f"{g:.5g} and for {rounds} rounds of re-designing the gains (trust region "
                f"of relative radius {gain_radius:g}) and P; {by}"
            )
    design_options.setdefault("gain_radius", min(gain_radius, 0.5))
    walked = len(stages) > 1
    if walked:
        # the final re-design after a walk: a few alternations, its certificates cheaper
        # than a stand-alone design's (the walk's certificate as the start, a coarser
        # rate bisection); every certificate still re-checked in NumPy. Where the start
        # certifies the target itself, the stand-alone design as it is.
        for key, value in (("iterations", 3), ("n_alpha", 4), ("rate_rtol", 0.05),
                           ("steady_rounds", 1)):  # fmt: skip
            design_options.setdefault(key, value)
        if stage_cert.ok:
            design_options.setdefault("start_certificate", stage_cert)
    final = None
    if polish:
        try:
            final = sprocedure_design(
                system, c0, Kc / c0, L, gamma=g, multiplier=multiplier, lmi_margin=lmi_margin,
                solver=solver, **design_options,
            )  # fmt: skip
        except InfeasibleLMIError:
            pass  # at the edge the alpha search can miss the walk's own certificate
    if final is None:  # the walk's last gains with their certificate, checked in NumPy
        gc = stage_cert
        if not gc.ok:
            raise InfeasibleLMIError(
                f"the certificate of the walk's last gains at gamma = {g:.5g} fails its "
                f"NumPy re-check (largest eigenvalue {gc.lmi_max_eig:.3g})"
            )
        final = SProcedureDesign(
            float(c0), Kc / c0, L, gc, [], float(gc.e_bound), float(g), float(eps0),
            time.perf_counter() - t0,
        )  # fmt: skip
    if reached:
        stages[-1]["e_bound"] = min(stages[-1]["e_bound"], final.e_bound)
    return Continuation(
        float(gamma), float(g), bool(reached), final, stages, float(start_gamma), reason,
        shortfall, float(gamma_rtol), time.perf_counter() - t0,
    )  # fmt: skip


# --------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Design:
    """Gains with their proof, whatever the method.

    Attributes:
        method: one of :data:`METHODS`.
        c, K, observer_gain: the gains of protocol (5) and observer (6) (``u = +c K z``).
        gamma: the Lipschitz constant the proof is for.
        certified: whether a certificate holds (Theorem 1's or the S-procedure's).
        e_bound: the certified ``limsup ||e||`` (inf without a certificate).
        certificate: the proof object (:class:`~formjax.Certificate` with
            ``details.bound`` for Theorem 1, a :class:`~formjax.GainsCertificate`
            otherwise, or None).
        stability: the worst mode of the linear error system (14)/(16).
        details: the method's own result (Theorem1Design, SProcedureDesign, ...).
    """

    method: str
    c: float
    K: np.ndarray
    observer_gain: np.ndarray
    gamma: float
    certified: bool
    e_bound: float
    certificate: Any
    stability: ModeStability
    details: Any = None

    def params(self, system, **kw):
        """Simulation Params (gamma defaults to the design's)."""
        kw.setdefault("gamma", self.gamma)
        return system.make_params(self.c, self.K, self.observer_gain, **kw)

    def to_dict(self) -> dict:
        det = self.details.to_dict() if hasattr(self.details, "to_dict") else None
        return {
            "method": self.method,
            "c": self.c,
            "K": np.asarray(self.K).tolist(),
            "observer_gain": np.asarray(self.observer_gain).tolist(),
            "gamma": self.gamma,
            "certified": self.certified,
            "e_bound": self.e_bound if np.isfinite(self.e_bound) else None,
            "stability": self.stability.describe(),
            "details": det,
        }

    def plot(self, **kw):
        """The method's figure when it has one (the S-procedure's: the certified bound
        against gamma of its continuation, or its iteration history)."""
        if not hasattr(self.details, "plot"):
            raise NotImplementedError(f"method {self.method!r} has no figure")
        return self.details.plot(**kw)


def design(
    system,
    method: str = "theorem1",
    *,
    gamma: float | None = None,
    c: float | None = None,
    solver: str | None = None,
    certify: bool = True,
    start=None,
    **options,
) -> Design:
    """Design gains for ``system`` by ``method`` and return them with their proof.

    Args:
        system: the FormationSystem.
        method: ``"theorem1"``, ``"s-procedure"``, ``"lqr"`` or ``"place"``.
        gamma: the Lipschitz constant to certify (default the model's).
        c: coupling gain (default: 6 for Theorem 1, the Riccati choice for lqr, 1 for
            place, the start's c for the S-procedure).
        solver: cvxpy solver (default Clarabel, SCS tried when it fails).
        certify: for lqr / place, also compute the S-procedure certificate.
        start: for ``"s-procedure"``: ``(c, K, L)`` to start from (default the lqr
            baseline); or a :class:`Design`. Its loop must be stable.
        options: passed to the method: Theorem 1 ``kappa, p1, kappa1, q, eps0``; lqr
            ``Q, R, Q_obs``; place ``poles, observer_poles``; S-procedure the options of
            :func:`sprocedure_design`, and ``continuation`` (default True) with the
            options of :func:`continuation_design` (``gamma_rtol``, ``max_stages``, ...).

    With ``"s-procedure"`` and ``continuation`` the design walks gamma up from where the
    start certifies (:func:`continuation_design`): the result's ``gamma`` is the target
    when it was reached, else the largest gamma certified on the way; ``details`` is the
    :class:`Continuation` (its ``reason`` says why it stopped, ``plot()`` draws the
    certified bound against gamma). Without ``continuation`` the start must certify at
    gamma (:func:`sprocedure_design`).

    Raises:
        ValueError: on an unknown method (naming the choices).
        InfeasibleLMIError: when the method cannot produce a certified design (for
            Theorem 1 and the S-procedure); SolverFailedError when the solver fails.
    """
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}")
    gamma = (
        float(system.model.gamma)
        if gamma is None
        else positive_scalar("gamma", gamma, allow_zero=True)
    )
    if method == "theorem1":
        c = 6.0 if c is None else c
        if "kappa" in options or "p1" in options:
            det = synthesize(system, c=c, gamma=gamma, solver=solver, **options)
        else:
            det = best_design(system, c=c, gamma=gamma, solver=solver, **options)
        cert, bound, certified = det.certificate, det.bound.e_bound, det.certificate.ok
        cc, K, L = det.c, det.K, det.observer_gain
    elif method == "s-procedure":
        if isinstance(start, Design):
            start = (start.c, start.K, start.observer_gain)
        if start is None:
            start = lqr_gains(system)
        c0, K0, L0 = start
        if c is not None:
            K0, c0 = np.asarray(K0) * c0 / c, c
        walk = options.pop("continuation", True)
        if walk and gamma > 0:
            det = continuation_design(system, gamma, (c0, K0, L0), solver=solver, **options)
            gamma, sp = det.gamma, det.design
        else:
            det = sp = sprocedure_design(system, c0, K0, L0, gamma=gamma, solver=solver, **options)
        cert, bound, certified = sp.certificate, sp.e_bound, sp.certificate.ok
        cc, K, L = sp.c, sp.K, sp.observer_gain
    else:
        if method == "lqr":
            cc, K, L = lqr_gains(system, c=c, **options)
        else:
            cc, K, L = place_gains(system, c=1.0 if c is None else c, **options)
        det = None
        cert = gains_certificate(system, cc, K, L, gamma=gamma, solver=solver) if certify else None
        certified = bool(cert is not None and cert.ok)
        bound = float(cert.e_bound) if certified else np.inf
    stab = error_system_modes(system.A, system.B, system.F, system.S, system.L1, cc, K, L)
    return Design(
        method=method,
        c=float(cc),
        K=np.asarray(K),
        observer_gain=np.asarray(L),
        gamma=float(gamma),
        certified=bool(certified),
        e_bound=float(bound),
        certificate=cert,
        stability=stab,
        details=det,
    )
