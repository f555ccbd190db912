"""Theorem 1 of Wang et al. (2017), written once, generic over the array backend.

Every formula of the theorem lives here and nowhere else: the scalars r1, r2, r3, the
LMIs (12) and (13), the matrices P1 (24) and M1 (25) of their Schur complements, the
gains (10)-(11), the analytic-centre barriers that the synthesis minimises and the
certified ultimate bound. The matrix functions take an array namespace ``xp`` first:
:data:`NUMPY`, :data:`JAX` or :func:`cvxpy_backend` (cvxpy expressions). Only
``@``, ``+``, ``-``, ``*``, ``.T``, ``xp.eye``, ``xp.block``, ``xp.trace`` (and, for the
gains and the bound, ``xp.linalg``, ``xp.maximum``, ``xp.sqrt``) are used, which all
three support. The synthesis (:mod:`formjax.synthesis`), its certificate check, the
LMI margins, the Newton polish and the differentiable synthesis
(:mod:`formjax.synthesis_autodiff`) are all derived from these functions; a test
perturbs one of them and sees every consumer move.

Reconstruction (``docs/theory.md``, Theorem 1), with ``X = F^T B^T B F``::

    r1 = q_max (p1 ||L1||_2^2 + 1) / kappa
    r2 = 2 p1 / c - q_max / (kappa q_min)
    r3 = q_max p1 kappa lambda_max(X) / q_min

    (12)  [[A W + W A^T - 2 B B^T + 2 kappa I,  W],
           [W,  -(q_min / (2 gamma^2 r1 + kappa1)) I]]  < 0
    (13)  M S + S^T M - r2 X + (r3 + kappa1 / q_min) I  < 0
    (24)  P1 = P A + A^T P + 2 kappa P P - 2 P B B^T P + (2 gamma^2 r1 / q_min) I
    (25)  M1 = M S + S^T M - r2 X + r3 I
    (10)  K = -B^T P,  P = W^{-1}        (11)  L = p1 M^{-1} (B F)^T

and, with ``lam_hi = q_max max(lambda_max P, lambda_max M)``, the ultimate bound
``limsup ||e|| <= sqrt(2 gamma^2 r1 eps0^2 lam_hi / (kappa1 q_min lambda_min P))``.

``lambda_max(L1)`` of the paper is read as the spectral norm ``||L1||_2``: L1 of a
directed graph is not symmetric, and the proof bounds
``||(Q^{1/2} L1 (x) I) eps||^2 <= q_max ||L1||_2^2 ||eps||^2``, which needs the norm.
"""

from __future__ import annotations

import dataclasses
import functools
import types

import jax.numpy as jnp
import numpy as np

from ._checks import positive_scalar
from .graph import Lemma1

__all__ = [
    "JAX",
    "NUMPY",
    "Plant",
    "Theorem1Scalars",
    "barrier12",
    "barrier13",
    "beta",
    "bound",
    "cvxpy_backend",
    "forcing",
    "gains",
    "lmi12",
    "lmi13",
    "margin13",
    "matrix_m1",
    "matrix_p1",
    "plant",
    "r1",
    "r2",
    "r3",
    "theorem1_scalars",
    "trace_weight",
]

_OPS = ("eye", "block", "trace", "linalg", "maximum", "minimum", "sqrt", "diag")


def _namespace(module) -> types.SimpleNamespace:
    return types.SimpleNamespace(name=module.__name__, **{k: getattr(module, k) for k in _OPS})


#: NumPy as the array backend
NUMPY = _namespace(np)
#: jax.numpy as the array backend (traceable, differentiable)
JAX = _namespace(jnp)


@functools.cache
def cvxpy_backend() -> types.SimpleNamespace:
    """cvxpy expressions as the array backend (imported on first use: cvxpy is slow)."""
    import cvxpy as cp

    return types.SimpleNamespace(
        name="cvxpy", eye=np.eye, block=cp.bmat, trace=cp.trace, diag=cp.diag
    )


# --------------------------------------------------------------------------------------
# the scalars (plain arithmetic: floats, jax tracers and cvxpy expressions alike)
# --------------------------------------------------------------------------------------


def r1(*, kappa, p1, q_max, norm_L1):
    """``r1 = q_max (p1 ||L1||_2^2 + 1) / kappa`` (after (13))."""
    return q_max * (p1 * norm_L1**2 + 1.0) / kappa


def r2(*, c, kappa, p1, q_min, q_max):
    """``r2 = 2 p1 / c - q_max / (kappa q_min)`` (after (13))."""
    return 2.0 * p1 / c - q_max / (kappa * q_min)


def r3(*, kappa, p1, q_min, q_max, lam_X):
    """``r3 = q_max p1 kappa lambda_max(F^T B^T B F) / q_min`` (after (13))."""
    return q_max * p1 * kappa * lam_X / q_min


def forcing(*, gamma, r1):
    """``2 gamma^2 r1``: the gain of ``||d(t)||^2`` in the bound on ``V'`` of the proof."""
    return 2.0 * gamma**2 * r1


def beta(*, gamma, r1, kappa1, q_min):
    """``q_min / (2 gamma^2 r1 + kappa1)``: the (2, 2) entry of (12), sign flipped."""
    return q_min / (forcing(gamma=gamma, r1=r1) + kappa1)


def margin13(*, kappa1, q_min):
    """``kappa1 / q_min``: the margin by which (24), (25) must be negative."""
    return kappa1 / q_min


def trace_weight(r2):
    """``1 / r2``: weight of ``tr(M)`` in the barrier of (13) (its feasible set is unbounded)."""
    return 1.0 / r2


# --------------------------------------------------------------------------------------
# the matrices
# --------------------------------------------------------------------------------------


def lmi12(xp, A, B, W, *, kappa, beta):
    """The left-hand side of (12) for W (must be negative definite)."""
    n = A.shape[0]
    top = A @ W + W @ A.T - 2.0 * B @ B.T + 2.0 * kappa * xp.eye(n)
    return xp.block([[top, W], [W, -beta * xp.eye(n)]])


def matrix_m1(xp, S, X, M, *, r2, r3):
    """M1 of (25): ``M S + S^T M - r2 X + r3 I``."""
    return M @ S + S.T @ M - r2 * X + r3 * xp.eye(S.shape[0])


def lmi13(xp, S, X, M, *, r2, r3, margin):
    """The left-hand side of (13): ``M1 + (kappa1/q_min) I`` (``margin`` = :func:`margin13`)."""
    return matrix_m1(xp, S, X, M, r2=r2, r3=r3 + margin)


def matrix_p1(xp, A, B, P, *, kappa, gamma, r1, q_min):
    """P1 of (24): ``P A + A^T P + 2 kappa P P - 2 P B B^T P + (2 gamma^2 r1 / q_min) I``."""
    n = A.shape[0]
    lip = forcing(gamma=gamma, r1=r1) / q_min
    return P @ A + A.T @ P + 2.0 * kappa * P @ P - 2.0 * P @ B @ B.T @ P + lip * xp.eye(n)


def gains(xp, B, F, W, M, *, p1):
    """``(P, K, L)``: ``P = W^{-1}``, ``K = -B^T P`` (10), ``L = p1 M^{-1} (B F)^T`` (11)."""
    P = xp.linalg.inv(W)
    P = (P + P.T) / 2
    return P, -B.T @ P, p1 * xp.linalg.solve(M, (B @ F).T)


def barrier12(xp, A, B, W, *, kappa, beta, margin):
    """Matrices whose ``-sum log det`` is the objective of (12): ``-(12) - margin I`` and W."""
    n = A.shape[0]
    return [-lmi12(xp, A, B, W, kappa=kappa, beta=beta) - margin * xp.eye(2 * n), W]


def barrier13(xp, S, X, M, *, r2, r3, margin13, theta, margin):
    """``(matrices, linear)`` of the objective of (13): ``-(13) - margin I``, M; ``theta tr M``."""
    s = S.shape[0]
    lhs = lmi13(xp, S, X, M, r2=r2, r3=r3, margin=margin13)
    return [-lhs - margin * xp.eye(s), M], theta * xp.trace(M)


def bound(xp, eig_P, eig_M, *, gamma, r1, kappa1, q_min, q_max, eps0):
    """The certified ultimate bound of Theorem 1 from the sorted eigenvalues of P and M.

    ``V' <= -(kappa1 / lam_hi) V + 2 gamma^2 r1 eps0^2`` gives
    ``limsup V <= V_inf = 2 gamma^2 r1 eps0^2 lam_hi / kappa1`` and, since
    ``V >= q_min lambda_min(P) ||e||^2``, ``limsup ||e|| <= sqrt(V_inf / (q_min lambda_min P))``.

    Returns:
        dict with ``e_bound, w_bound, V_bound, decay_rate, lam_hi, lam_lo_e, lam_lo_w,
        notes_e_bound`` (the last divides by ``q_min min(lambda_min P, lambda_min M)``,
        the weaker form of ``docs/theory.md``).
    """
    lam_hi = q_max * xp.maximum(eig_P[-1], eig_M[-1])
    lam_lo_e, lam_lo_w = q_min * eig_P[0], q_min * eig_M[0]
    V_inf = forcing(gamma=gamma, r1=r1) * eps0**2 * lam_hi / kappa1
    return {
        "e_bound": xp.sqrt(V_inf / lam_lo_e),
        "w_bound": xp.sqrt(V_inf / lam_lo_w),
        "V_bound": V_inf,
        "decay_rate": kappa1 / lam_hi,
        "lam_hi": lam_hi,
        "lam_lo_e": lam_lo_e,
        "lam_lo_w": lam_lo_w,
        "notes_e_bound": xp.sqrt(V_inf / xp.minimum(lam_lo_e, lam_lo_w)),
    }


# --------------------------------------------------------------------------------------
# problem data and the scalars object
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Plant:
    """The matrices Theorem 1 reads: A, B, F, S, L1 (NumPy float64)."""

    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    S: np.ndarray
    L1: np.ndarray

    @property
    def X(self) -> np.ndarray:
        """``F^T B^T B F``."""
        BF = self.B @ self.F
        return BF.T @ BF

    @property
    def norm_L1(self) -> float:
        """``||L1||_2`` (read for lambda_max(L1), see the module docstring)."""
        return float(np.linalg.norm(self.L1, 2))

    @property
    def lam_X(self) -> float:
        """``lambda_max(F^T B^T B F)``."""
        return float(np.linalg.eigvalsh(self.X)[-1])

    def key(self) -> tuple:
        """A hashable identity (for caches of compiled programs)."""
        return tuple((a.tobytes(), a.shape) for a in (self.A, self.B, self.F, self.S))


def plant(system) -> Plant:
    """A :class:`Plant` from a FormationSystem (or anything with A, B, F, S, L1)."""
    try:
        mats = [
            np.asarray(getattr(system, k), dtype=np.float64) for k in ("A", "B", "F", "S", "L1")
        ]
    except AttributeError:
        raise TypeError(
            "`system` must be a FormationSystem (or have attributes A, B, F, S, L1), "
            f"got {type(system).__name__}"
        ) from None
    return Plant(*mats)


@dataclasses.dataclass(frozen=True)
class Theorem1Scalars:
    """The scalars of Theorem 1 for one choice of (c, kappa, p1, gamma, kappa1).

    Attributes:
        c, kappa, p1, gamma, kappa1: the design scalars.
        q_min, q_max: extreme entries of Lemma 1's Q.
        norm_L1: ``||L1||_2``; lam_X: ``lambda_max(F^T B^T B F)``.
        r1, r2, r3: as defined after (13).
    """

    c: float
    kappa: float
    p1: float
    gamma: float
    kappa1: float
    q_min: float
    q_max: float
    norm_L1: float
    lam_X: float
    r1: float
    r2: float
    r3: float

    @property
    def beta(self) -> float:
        """``q_min / (2 gamma^2 r1 + kappa1)``, the (2, 2) entry of (12) with its sign flipped."""
        return float(beta(gamma=self.gamma, r1=self.r1, kappa1=self.kappa1, q_min=self.q_min))

    @property
    def margin13(self) -> float:
        """``kappa1 / q_min``."""
        return float(margin13(kappa1=self.kappa1, q_min=self.q_min))

    @property
    def forcing(self) -> float:
        """``2 gamma^2 r1``."""
        return float(forcing(gamma=self.gamma, r1=self.r1))

    @property
    def rho(self) -> float:
        """``q_max / q_min``."""
        return self.q_max / self.q_min


def scalars_from(*, c, kappa, p1, gamma, kappa1, q_min, q_max, norm_L1, lam_X) -> dict:
    """r1, r2, r3 from the design scalars (any backend's numbers), as a dict."""
    return {
        "r1": r1(kappa=kappa, p1=p1, q_max=q_max, norm_L1=norm_L1),
        "r2": r2(c=c, kappa=kappa, p1=p1, q_min=q_min, q_max=q_max),
        "r3": r3(kappa=kappa, p1=p1, q_min=q_min, q_max=q_max, lam_X=lam_X),
    }


def theorem1_scalars(system, lemma: Lemma1, *, c, kappa, p1, gamma, kappa1) -> Theorem1Scalars:
    """r1, r2, r3 of Theorem 1 for the given scalars.

    Args:
        system: a FormationSystem (A, B, F, S, L1 are read from it) or a :class:`Plant`.
        lemma: Lemma 1's result (q_min, q_max).
        c, kappa, p1, kappa1: positive design scalars; gamma >= 0 the Lipschitz constant.

    Raises:
        ValueError: on non-positive scalars (naming the argument).
    """
    pl = system if isinstance(system, Plant) else plant(system)
    vals = {
        "c": positive_scalar("c", c),
        "kappa": positive_scalar("kappa", kappa),
        "p1": positive_scalar("p1", p1),
        "gamma": positive_scalar("gamma", gamma, allow_zero=True),
        "kappa1": positive_scalar("kappa1", kappa1),
        "q_min": float(lemma.q_min),
        "q_max": float(lemma.q_max),
        "norm_L1": pl.norm_L1,
        "lam_X": pl.lam_X,
    }
    rs = {k: float(v) for k, v in scalars_from(**vals).items()}
    return Theorem1Scalars(**vals, **rs)
