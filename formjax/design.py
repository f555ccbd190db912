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
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize

from ._checks import as_matrix, positive_scalar
from .certificates import gains_certificate
from .design_continuation import Continuation as Continuation
from .design_continuation import continuation_design as continuation_design
from .design_sprocedure import SProcedureDesign as SProcedureDesign
from .design_sprocedure import SProcedureLimit as SProcedureLimit
from .design_sprocedure import largest_sprocedure_gamma as largest_sprocedure_gamma
from .design_sprocedure import sprocedure_design as sprocedure_design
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
        certificate: the proof object (:class:`~formjax.synthesis.Certificate` with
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
