"""Theorem 1 of Wang et al. (2017): gain synthesis from the LMIs (12)-(13), with proof.

Every formula of the theorem comes from :mod:`formjax.theorem1` (written once, generic
over NumPy / jax.numpy / cvxpy); this module solves, checks and explains. The LMIs are
solved with cvxpy (Clarabel by default, SCS as a fallback) in NumPy float64, outside JAX.
Every design is returned together with an *independent* certificate recomputed in NumPy
from the returned matrices (the solver's status is never trusted on its own) and with the
certified ultimate bound on the formation error. The proof also uses ``c p0 / q_max >= 2``,
i.e. ``c >= 2 q_max / p0`` (Lemma 1); it is checked.

The two LMIs share no matrix variable: (12) is in W only and (13) in M only; the scalars
couple them. Each is solved as its own strictly convex program (log-det barriers, the
analytic centre, :func:`formjax.theorem1.barrier12` / ``barrier13``)::

    (12)  minimise -log det(-(12)) - log det W
    (13)  minimise -log det(-(13)) - log det M + tr(M) / r2

so the solution is unique and smooth in (c, kappa, p1, gamma, kappa1). ``margin``
(default 1e-6) keeps the inequalities numerically strict; the real robustness margin is
kappa1. See ``docs/theory.md``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
from ._errors import InfeasibleLMIError
from .graph import Lemma1, lemma1, optimized_q
from .model import formation_sup_norm
from .theorem1 import Plant, Theorem1Scalars, theorem1_scalars

__all__ = [
    "Certificate",
    "FeasibilityMap",
    "GammaLimit",
    "NecessaryCondition",
    "Theorem1Design",
    "Theorem1Scalars",
    "UltimateBound",
    "best_design",
    "check_certificate",
    "feasibility_map",
    "formation_sup_norm",
    "gamma_limits_by_q",
    "largest_certifiable_gamma",
    "lmi12_matrix",
    "lmi13_matrix",
    "necessary_conditions",
    "synthesize",
    "theorem1_scalars",
    "ultimate_bound",
]

_SOLVED = _cvx.SOLVED
_OBJECTIVE = "(12): min -logdet(-LMI12) - logdet W; (13): min -logdet(-LMI13) - logdet M + tr(M)/r2"
_plant = t1.plant


def _lemma(system_or_L1, q, solver: str | None = None) -> Lemma1:
    """Lemma 1's Q from a name (``"paper"``, ``"lemma"``, ``"optimized"``) or a Lemma1."""
    if isinstance(q, Lemma1):
        return q
    L1 = system_or_L1.L1 if hasattr(system_or_L1, "L1") else system_or_L1
    if isinstance(q, str):
        if q == "optimized":
            return optimized_q(np.asarray(L1), solver=solver)
        return lemma1(np.asarray(L1), q)
    raise TypeError(f"`q` must be 'paper', 'lemma', 'optimized' or a Lemma1, got {q!r}")


def _sym(X):
    return (X + X.T) / 2


def _kw12(sc: Theorem1Scalars) -> dict:
    return {"kappa": sc.kappa, "beta": sc.beta}


def _kw13(sc: Theorem1Scalars) -> dict:
    return {"r2": sc.r2, "r3": sc.r3, "margin": sc.margin13}


def lmi12_matrix(A, B, W, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (12) for a given W (NumPy), see :func:`formjax.theorem1.lmi12`."""
    return t1.lmi12(t1.NUMPY, np.asarray(A), np.asarray(B), W, **_kw12(sc))


def lmi13_matrix(S, B, F, M, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (13) for a given M (NumPy), see :func:`formjax.theorem1.lmi13`."""
    BF = np.asarray(B) @ np.asarray(F)
    return t1.lmi13(t1.NUMPY, np.asarray(S), BF.T @ BF, M, **_kw13(sc))


# --------------------------------------------------------------------------------------
# necessary conditions (for the explanation of infeasibility)
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NecessaryCondition:
    """A necessary condition for one LMI, as ``value < 1`` (holds) or not.

    Attributes:
        lmi: ``"(12)"``, ``"(13)"`` or ``"c"``.
        text: the condition in words with the symbols of the paper.
        value: the left-hand side, normalised so that the condition reads ``value < 1``.
        holds: whether it holds.
        advice: what to change when it fails.
    """

    lmi: str
    text: str
    value: float
    holds: bool
    advice: str


def _null_basis(B: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the null space of B^T (directions the input cannot reach)."""
    u, sv, _ = np.linalg.svd(B)
    rank = int(np.sum(sv > 1e-12 * max(1.0, sv.max(initial=0.0))))
    return u[:, rank:]


def _exo_gain(S: np.ndarray, BF: np.ndarray) -> float:
    """``mu = min over eigenvectors v of S of |B F v|^2 / |v|^2`` (used by (13))."""
    _, vec = np.linalg.eig(S)
    vals = [np.linalg.norm(BF @ v) ** 2 / np.linalg.norm(v) ** 2 for v in vec.T]
    return float(min(vals))


def _condition(lmi: str, text: str, value: float, advice: str) -> NecessaryCondition:
    return NecessaryCondition(lmi, text, float(value), bool(value < 1.0), advice)


def necessary_conditions(system, sc: Theorem1Scalars, lemma: Lemma1) -> list[NecessaryCondition]:
    """Necessary conditions of (12), (13) and of the proof's use of Lemma 1.

    Derivations (``v`` a unit vector):

    * (12): its (1,1) block after the Schur complement is
      ``A W + W A^T - 2 B B^T + 2 kappa I + a W^2 < 0`` with
      ``a = (2 gamma^2 r1 + kappa1) / q_min``. For ``v`` with ``B^T v = 0`` and
      ``u = W v``: ``2 (A^T v)^T u + a |u|^2 + 2 kappa < 0``; the left side is at
      least ``2 kappa - |A^T v|^2 / a``, so (12) needs
      ``2 kappa a < min_v |A^T v|^2 = lambda_min(N^T A A^T N)`` (N a basis of
      ker B^T). For the paper's example (``|A^T e_1|^2 = 2``) this is
      ``2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) + kappa kappa1 / q_min < 1``.
    * (13): for a (complex) eigenvector ``v`` of S with eigenvalue ``i omega``,
      ``v^* (M S + S^T M) v = 0``, so (13) needs
      ``r2 |B F v|^2 > r3 + kappa1 / q_min`` for every eigenvector; with
      ``mu = min_v |B F v|^2`` this reads ``(r3 + kappa1/q_min) / (r2 mu) < 1`` and
      ``r2 > 0`` (for the example mu = 1: ``r2 > r3``).
    * c: the proof uses ``c p0 / q_max >= 2`` (Lemma 1, Eq. (5)).
    """
    pl = _plant(system)
    out = []
    N = _null_basis(pl.B)
    if N.shape[1] > 0:
        lam = float(np.linalg.eigvalsh(N.T @ pl.A @ pl.A.T @ N)[0])
        a = 1.0 / sc.beta
        val = 2.0 * sc.kappa * a / lam if lam > 0 else np.inf
        lhs = sc.kappa * a  # = 2 gamma^2 rho (p1 ||L1||^2 + 1) + kappa kappa1 / q_min
        explicit = f"2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) + kappa kappa1/q_min = {lhs:.4g}"
        out.append(
            _condition(
                "(12)",
                (
                    "(12) needs 2 kappa (2 gamma^2 r1 + kappa1)/q_min < lambda_min(N^T A A^T N) "
                    f"(N spans ker B^T; here {lam:.4g}), i.e. "
                    f"2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) < 1 up to the kappa1 term "
                    f"when lambda_min = 2; normalised value {val:.4g} (must be < 1); {explicit}"
                ),
                val,
                "decrease p1 or gamma, or use a Q with smaller q_max/q_min, or a smaller kappa1",
            )
        )
    mu = _exo_gain(pl.S, pl.B @ pl.F)
    need = sc.r3 + sc.margin13
    val13 = need / (sc.r2 * mu) if sc.r2 * mu > 0 else np.inf
    out.append(
        _condition(
            "(13)",
            (
                f"(13) needs r2 mu > r3 + kappa1/q_min with mu = min over eigenvectors of S of "
                f"|B F v|^2 = {mu:.4g}: r2 = {sc.r2:.4g}, r3 = {sc.r3:.4g}; normalised value "
                f"(r3 + kappa1/q_min)/(r2 mu) = {val13:.4g} (must be < 1)"
            ),
            val13,
            (
                "increase p1 (r2 - r3 grows with p1 only while "
                "kappa < 2 / (c (q_max/q_min) lambda_max(X))), choose kappa near "
                "1 / (c (q_max/q_min) lambda_max(X)), or lower c towards c_min"
            ),
        )
    )
    val_c = lemma.c_min / sc.c
    out.append(
        NecessaryCondition(
            lmi="c",
            text=f"the proof needs c >= 2 q_max/p0 = {lemma.c_min:.4g}; here c = {sc.c:.4g}",
            value=float(val_c),
            holds=bool(val_c <= 1.0),
            advice=f"raise c to at least {lemma.c_min:.4g} or use a Q with a larger p0/q_max",
        )
    )
    return out


# --------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------
# certificates
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Certificate:
    """Independent NumPy check of a Theorem 1 design.

    Attributes:
        lmi12_max_eig: largest eigenvalue of the left side of (12) (must be < 0).
        lmi13_max_eig: largest eigenvalue of the left side of (13) (must be < 0).
        W_min_eig, M_min_eig: smallest eigenvalues of W and M (must be > 0).
        P1_margin: ``lambda_max(P1) + kappa1/q_min`` with P1 of (24) built from
            P = W^{-1} directly (must be < 0; equivalent to (12) by Schur).
        M1_margin: ``lambda_max(M1) + kappa1/q_min`` with M1 of (25) (must be < 0).
        closed_loop_max_real: ``max_lam max Re eig(A + c lam B K)`` over the
            eigenvalues lam of L1 (must be < 0).
        observer_max_real: ``max_lam max Re eig(S - lam L B F)`` (must be < 0).
        c_ok: ``c >= 2 q_max / p0``.
        ok: all of the above.
    """

    lmi12_max_eig: float
    lmi13_max_eig: float
    W_min_eig: float
    M_min_eig: float
    P1_margin: float
    M1_margin: float
    closed_loop_max_real: float
    observer_max_real: float
    c_ok: bool
    ok: bool

    _NEGATIVE = (
        "lmi12_max_eig",
        "lmi13_max_eig",
        "P1_margin",
        "M1_margin",
        "closed_loop_max_real",
        "observer_max_real",
    )

    def failures(self) -> list[str]:
        """Names of the checks that failed."""
        bad = [name for name in self._NEGATIVE if not getattr(self, name) < 0]
        bad += [name for name in ("W_min_eig", "M_min_eig") if not getattr(self, name) > 0]
        return bad + ([] if self.c_ok else ["c_ok"])

    @property
    def worst_lmi_slack(self) -> float:
        """``-max(lambda_max (12), lambda_max (13))``: positive when both LMIs hold."""
        return -max(self.lmi12_max_eig, self.lmi13_max_eig)


def _max_eig(X) -> float:
    return float(np.linalg.eigvalsh(_sym(X))[-1])


def check_certificate(
    system, W, M, sc: Theorem1Scalars, lemma: Lemma1, K=None, observer_gain=None
) -> Certificate:
    """Recompute every condition of Theorem 1 in NumPy from the matrices alone.

    Args:
        system: the FormationSystem.
        W, M: the LMI solution (W = P^{-1}).
        sc: the scalars used.
        lemma: Lemma 1's Q.
        K, observer_gain: the gains to check in closed loop; default to (10), (11).

    Returns:
        A :class:`Certificate`; ``.ok`` is True only if every check passes.
    """
    pl = _plant(system)
    Wsym = _sym(np.asarray(W, dtype=np.float64))
    Msym = _sym(np.asarray(M, dtype=np.float64))
    wmin = float(np.linalg.eigvalsh(Wsym)[0])
    mmin = float(np.linalg.eigvalsh(Msym)[0])
    p1m = np.inf
    m1m = _max_eig(t1.matrix_m1(t1.NUMPY, pl.S, pl.X, Msym, r2=sc.r2, r3=sc.r3)) + sc.margin13
    if wmin > 0 and mmin > 0:
        P, K0, L0 = t1.gains(t1.NUMPY, pl.B, pl.F, Wsym, Msym, p1=sc.p1)
        P1 = t1.matrix_p1(
            t1.NUMPY, pl.A, pl.B, P, kappa=sc.kappa, gamma=sc.gamma, r1=sc.r1, q_min=sc.q_min
        )
        p1m = _max_eig(P1) + sc.margin13
    else:
        K0 = np.full((pl.B.shape[1], pl.A.shape[0]), np.nan)
        L0 = np.full((pl.S.shape[0], pl.A.shape[0]), np.nan)
    K = K0 if K is None else K
    observer_gain = L0 if observer_gain is None else observer_gain
    cl, ob = closed_loop_abscissae(pl, sc.c, np.asarray(K), np.asarray(observer_gain))
    cert = {
        "lmi12_max_eig": _max_eig(lmi12_matrix(pl.A, pl.B, Wsym, sc)),
        "lmi13_max_eig": _max_eig(lmi13_matrix(pl.S, pl.B, pl.F, Msym, sc)),
        "W_min_eig": wmin,
        "M_min_eig": mmin,
        "P1_margin": p1m,
        "M1_margin": m1m,
        "closed_loop_max_real": cl,
        "observer_max_real": ob,
        "c_ok": bool(sc.c >= lemma.c_min * (1 - 1e-12)),
    }
    ok = all(cert[k] < 0 for k in Certificate._NEGATIVE) and wmin > 0 and mmin > 0
    return Certificate(**cert, ok=bool(ok and cert["c_ok"]))


def closed_loop_abscissae(pl: Plant, c, K, observer_gain) -> tuple[float, float]:
    """Largest real parts of A + c lam B K and S - lam L B F over the eigenvalues of L1."""
    lams = np.linalg.eigvals(pl.L1)
    if not np.all(np.isfinite(K)) or not np.all(np.isfinite(observer_gain)):
        return np.inf, np.inf
    cl = max(float(np.max(np.linalg.eigvals(pl.A + c * lam * pl.B @ K).real)) for lam in lams)
    ob = max(
        float(np.max(np.linalg.eigvals(pl.S - lam * observer_gain @ pl.B @ pl.F).real))
        for lam in lams
    )
    return cl, ob


# --------------------------------------------------------------------------------------
# the ultimate bound
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class UltimateBound:
    """The certified ultimate bound of a Theorem 1 design.

    Attributes:
        e_bound: ``limsup ||e(t)||`` (stacked Euclidean norm over all followers).
        w_bound: ``limsup ||w_til(t)||``.
        V_bound: ``limsup V(t)``.
        decay_rate: rate ``kappa1 / lam_hi`` of ``V' <= -rate V + 2 gamma^2 r1 eps0^2``.
        eps0: ``sup_t ||d(t)||`` used.
        lam_hi: ``q_max max(lambda_max P, lambda_max M)``.
        lam_lo_e, lam_lo_w: ``q_min lambda_min(P)``, ``q_min lambda_min(M)``.
        notes_e_bound: the (more conservative) formula of docs/theory.md, which divides
            by ``q_min min(lambda_min P, lambda_min M)`` for e as well.
    """

    e_bound: float
    w_bound: float
    V_bound: float
    decay_rate: float
    eps0: float
    lam_hi: float
    lam_lo_e: float
    lam_lo_w: float
    notes_e_bound: float


def ultimate_bound(P, M, sc: Theorem1Scalars, eps0: float) -> UltimateBound:
    """The certified ultimate bound of Theorem 1 (:func:`formjax.theorem1.bound`).

    Derivation. With ``V = e^T (Q (x) P) e + w^T (Q (x) M) w`` (17) (w the observer
    error w_til), the proof's chain (18)-(23) gives, when (12)-(13) hold (i.e.
    ``P1 <= -(kappa1/q_min) I`` and ``M1 <= -(kappa1/q_min) I``, and Q >= q_min I),
    ``V' <= -kappa1 (||e||^2 + ||w||^2) + 2 gamma^2 r1 ||d||^2``. With
    ``V <= lam_hi (||e||^2 + ||w||^2)`` and ``||d(t)|| <= eps0`` (Assumption 2),
    ``V' <= -(kappa1 / lam_hi) V + 2 gamma^2 r1 eps0^2``, so
    ``limsup V <= 2 gamma^2 r1 eps0^2 lam_hi / kappa1`` and, as
    ``V >= q_min lambda_min(P) ||e||^2``, the bound on ``||e||`` follows. docs/theory.md
    divides by ``q_min min(lambda_min P, lambda_min M)``: also valid, weaker; kept in
    ``notes_e_bound``.

    Args:
        P, M: the Lyapunov matrices (P = W^{-1}).
        sc: the scalars (gamma, r1, kappa1, q_min, q_max).
        eps0: ``sup_t ||d(t)||`` (stacked), see :func:`formation_sup_norm`.
    """
    eps0 = positive_scalar("eps0", eps0, allow_zero=True)
    eP = np.linalg.eigvalsh(_sym(np.asarray(P)))
    eM = np.linalg.eigvalsh(_sym(np.asarray(M)))
    names = ("gamma", "r1", "kappa1", "q_min", "q_max")
    vals = t1.bound(t1.NUMPY, eP, eM, eps0=eps0, **{k: getattr(sc, k) for k in names})
    return UltimateBound(eps0=float(eps0), **{k: float(v) for k, v in vals.items()})


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------


def _sym_basis(n: int) -> np.ndarray:
    """Basis E_k of symmetric n x n matrices matching ``np.triu_indices(n)``."""
    out = []
    for i, j in zip(*np.triu_indices(n), strict=True):
        E = np.zeros((n, n))
        E[i, j] = E[j, i] = 1.0
        out.append(E)
    return np.array(out)


def _from_triu(x, n: int) -> np.ndarray:
    return np.tensordot(np.asarray(x), _sym_basis(n), axes=1)


def affine_terms(barrier, n: int):
    """The affine maps of a barrier of :mod:`formjax.theorem1` in triu coordinates.

    ``barrier(X) -> (matrices, linear)`` (NumPy) is affine in the symmetric ``(n, n)``
    X; its maps ``G0 + sum_k x_k Gk`` and linear coefficients are read off by evaluating
    it at 0 and at the basis matrices (so the polish uses the one definition).
    """
    zero, lin0 = barrier(np.zeros((n, n)))
    basis = _sym_basis(n)
    vals = [barrier(E) for E in basis]
    terms = [(G0, np.array([v[0][i] - G0 for v in vals])) for i, G0 in enumerate(zero)]
    lin = np.array([float(v[1]) - float(lin0) for v in vals])
    return terms, lin


def _polish(terms, lin, x0, steps: int = 8):
    """Newton's method for ``f(x) = -sum log det(G0 + sum_k x_k Gk) + lin . x``.

    ``terms`` is a list of ``(G0, [G1, ..., Gp])`` affine matrix maps. Gradient
    ``-tr(G^-1 Gk)``, Hessian ``tr(G^-1 Gk G^-1 Gl)``; a backtracking line search keeps
    every G positive definite. Used to drive the interior-point solution to the exact
    minimiser (Clarabel stops at ~1e-4 relative accuracy in the argument of these flat
    log-det objectives), so results are reproducible and smooth in the scalars.
    """

    def value(x):
        tot = float(lin @ x)
        for G0, Gs in terms:
            G = _sym(G0 + np.tensordot(x, Gs, axes=1))
            if not np.all(np.linalg.eigvalsh(G) > 0):
                return np.inf
            tot -= np.linalg.slogdet(G)[1]
        return tot

    x = np.asarray(x0, dtype=np.float64).copy()
    fx = value(x)
    if not np.isfinite(fx):
        return x
    for _ in range(steps):
        g = lin.astype(np.float64).copy()
        H = np.zeros((x.size, x.size))
        for G0, Gs in terms:
            Gi = np.linalg.inv(G0 + np.tensordot(x, Gs, axes=1))
            GiGs = np.einsum("ij,kjl->kil", Gi, Gs)
            g -= np.einsum("kii->k", GiGs)
            H += np.einsum("kij,lji->kl", GiGs, GiGs)
        try:
            step = np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        t = 1.0
        while t > 1e-6:
            cand = x - t * step
            fc = value(cand)
            if fc <= fx:
                break
            t /= 2
        else:
            break
        x, fx = cand, fc
        if float(g @ step) < 1e-24:
            break
    return x


def _psd(expr):
    """A cvxpy expression symmetrised (cvxpy needs symmetric operands for ``>>``)."""
    return (expr + expr.T) / 2


def _neg_logdet(cp, mats):
    return sum(-cp.log_det(_psd(G)) for G in mats)


class _Programs:
    """The two analytic-centre programs as cvxpy problems with the scalars as Parameters
    (compiled once per plant, DPP), built from :func:`formjax.theorem1.barrier12` and
    ``barrier13``. Both objectives are strictly convex and smooth on the interior, so the
    solution is unique, varies smoothly with the scalars and lies well inside the LMIs.
    """

    def __init__(self, pl: Plant, margin: float):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        cvx = t1.cvxpy_backend()
        self.pl, self.margin = pl, margin
        self.W = cp.Variable((n, n), symmetric=True)
        self.M = cp.Variable((s, s), symmetric=True)
        names = ("kappa", "beta", "r2", "r3", "margin13", "theta")
        self.par = {k: cp.Parameter(name=k) for k in names}
        b12, b13 = self._barrier_functions(cvx, self.par)
        mats12, _ = b12(self.W)
        mats13, lin13 = b13(self.M)
        self.p12 = cp.Problem(cp.Minimize(_neg_logdet(cp, mats12)), [self.W >> margin * np.eye(n)])
        self.p13 = cp.Problem(
            cp.Minimize(_neg_logdet(cp, mats13) + lin13), [self.M >> margin * np.eye(s)]
        )

    @staticmethod
    def values(sc: Theorem1Scalars) -> dict:
        """The parameter values for the scalars ``sc``."""
        return {
            "kappa": sc.kappa,
            "beta": sc.beta,
            "r2": sc.r2,
            "r3": sc.r3,
            "margin13": sc.margin13,
            "theta": float(t1.trace_weight(max(abs(sc.r2), 1e-12))),
        }

    def _barrier_functions(self, xp, v):
        """``W -> (matrices, linear)`` of (12) and ``M -> (matrices, linear)`` of (13) in the
        backend ``xp``, with the scalars ``v`` (cvxpy Parameters or numbers, by name)."""
        pl, m = self.pl, self.margin
        kw13 = {k: v[k] for k in ("r2", "r3", "margin13", "theta")}

        def b12(W):
            return t1.barrier12(xp, pl.A, pl.B, W, kappa=v["kappa"], beta=v["beta"], margin=m), 0.0

        def b13(M):
            return t1.barrier13(xp, pl.S, pl.X, M, **kw13, margin=m)

        return b12, b13

    def barriers(self, sc: Theorem1Scalars):
        """NumPy barriers of (12), (13) at ``sc`` (for the polish and the autodiff)."""
        return self._barrier_functions(t1.NUMPY, self.values(sc))

    def solve(self, sc: Theorem1Scalars, polish: bool = True, solver: str | None = None):
        """``[(status12, W), (status13, M)]`` (the matrix is None when not solved)."""
        for k, v in self.values(sc).items():
            self.par[k].value = v
        out = []
        for prob, var in ((self.p12, self.W), (self.p13, self.M)):
            status = _cvx.solve(prob, solver)
            out.append((status, None if var.value is None else np.array(var.value)))
        if polish:
            for k, barrier in enumerate(self.barriers(sc)):
                status, X = out[k]
                if status in _SOLVED and X is not None:
                    nn = X.shape[0]
                    x = _polish(*affine_terms(barrier, nn), X[np.triu_indices(nn)])
                    out[k] = (status, _from_triu(x, nn))
        return out


_CACHE: dict[Any, Any] = {}


def _cached(cls, pl: Plant, *args):
    key = (cls.__name__, pl.key(), *args)
    if key not in _CACHE:
        if len(_CACHE) > 32:
            _CACHE.clear()
        _CACHE[key] = cls(pl, *args)
    return _CACHE[key]


def _programs(pl: Plant, margin: float) -> _Programs:
    return _cached(_Programs, pl, float(margin))


@dataclasses.dataclass(frozen=True)
class Theorem1Design:
    """A gain design from Theorem 1 with its proof.

    Attributes:
        K: ``(m, n)`` feedback gain ``-B^T P`` (10).
        observer_gain: ``(s, n)`` observer gain ``p1 M^{-1} (B F)^T`` (11).
        c: the coupling gain.
        P, W, M: Lyapunov matrices (P = W^{-1}).
        scalars: :class:`Theorem1Scalars` (r1, r2, r3 among them).
        lemma: Lemma 1's Q.
        status: solver status of (12) and (13), e.g. ``("optimal", "optimal")``.
        certificate: the independent :class:`Certificate`.
        bound: the certified :class:`UltimateBound`.
        solve_time: wall time of the two solves (s).
        objective: the objective used (a string).
    """

    K: np.ndarray
    observer_gain: np.ndarray
    c: float
    P: np.ndarray
    W: np.ndarray
    M: np.ndarray
    scalars: Theorem1Scalars
    lemma: Lemma1
    status: tuple[str, str]
    certificate: Certificate
    bound: UltimateBound
    solve_time: float
    objective: str

    # Theorem 1's r1, r2, r3, read from the scalars
    r1 = property(lambda self: self.scalars.r1)
    r2 = property(lambda self: self.scalars.r2)
    r3 = property(lambda self: self.scalars.r3)

    @property
    def e_bound(self) -> float:
        """The certified ``limsup ||e||``."""
        return self.bound.e_bound

    def params(self, system, **kw):
        """``system.make_params(c, K, observer_gain, ...)`` for simulation."""
        return system.make_params(self.c, self.K, self.observer_gain, **kw)

    def to_dict(self) -> dict:
        """JSON-friendly summary."""
        return {
            "K": self.K.tolist(),
            "observer_gain": self.observer_gain.tolist(),
            "c": self.c,
            "P": self.P.tolist(),
            "W": self.W.tolist(),
            "M": self.M.tolist(),
            "scalars": dataclasses.asdict(self.scalars),
            "q_choice": self.lemma.choice,
            "q": self.lemma.q.tolist(),
            "p0": self.lemma.p0,
            "c_min": self.lemma.c_min,
            "status": list(self.status),
            "certificate": {
                k: v for k, v in dataclasses.asdict(self.certificate).items() if k[0] != "_"
            },
            "bound": dataclasses.asdict(self.bound),
            "solve_time_s": self.solve_time,
            "objective": self.objective,
        }


def synthesize(
    system,
    *,
    c: float = 6.0,
    kappa: float,
    p1: float,
    gamma: float | None = None,
    kappa1: float = 1e-3,
    q: str | Lemma1 = "paper",
    eps0: float | None = None,
    margin: float = 1e-6,
    solver: str | None = None,
) -> Theorem1Design:
    """Solve the LMIs (12)-(13) of Theorem 1 and return the gains with their proof.

    Objective: the two LMIs share no variable, so two programs are solved:
    ``min -log det(-(12)(W)) - log det W`` (the analytic centre of (12)) and
    ``min -log det(-(13)(M)) - log det M + tr(M)/r2``; both strictly convex, so the
    solution is unique and smooth in the scalars.

    Args:
        system: a :class:`~formjax.FormationSystem`.
        c: coupling gain (must satisfy ``c >= 2 q_max / p0``).
        kappa: Young's-inequality weight, > 0.
        p1: observer scale of (11), > 0.
        gamma: Lipschitz constant; default the model's.
        kappa1: margin of V' (> 0).
        q: ``"paper"``, ``"lemma"``, ``"optimized"`` or a :class:`~formjax.Lemma1`.
        eps0: ``sup ||d(t)||`` for the bound; default from the system's formation.
        margin: numerical strictness of the LMIs.
        solver: cvxpy solver (default Clarabel; SCS is tried when it fails).

    Returns:
        A :class:`Theorem1Design` whose ``certificate.ok`` is True.

    Raises:
        InfeasibleLMIError: naming the LMI that failed, with the necessary conditions
            and their values and what to change.
        SolverFailedError: (a subclass) when every solver failed numerically.

    Example:
        >>> import jax; jax.config.update("jax_enable_x64", True)
        >>> from formjax import paper_example
        >>> ex = paper_example(gamma=0.005)
        >>> des = synthesize(ex.system, c=6.0, kappa=0.03, p1=400.0, kappa1=1e-4)
        >>> des.certificate.ok
        True
    """
    pl = _plant(system)
    lem = _lemma(system, q, solver)
    if gamma is None:
        gamma = float(system.model.gamma)
    margin = positive_scalar("margin", margin)
    sc = theorem1_scalars(pl, lem, c=c, kappa=kappa, p1=p1, gamma=gamma, kappa1=kappa1)
    conds = necessary_conditions(system, sc, lem)
    if not conds[-1].holds:
        raise InfeasibleLMIError(_explain(["c"], conds, sc))
    t0 = time.perf_counter()
    (st12, W), (st13, M) = _programs(pl, margin).solve(sc, solver=solver)
    elapsed = time.perf_counter() - t0
    for name, st in (("(12)", st12), ("(13)", st13)):
        _cvx.raise_for(st, f"Theorem 1, LMI {name}")
    failed = [
        name
        for name, st, v in (("(12)", st12, W), ("(13)", st13, M))
        if st not in _SOLVED or v is None
    ]
    if failed:
        raise InfeasibleLMIError(_explain(failed, conds, sc, statuses={"(12)": st12, "(13)": st13}))
    W, M = _sym(W), _sym(M)
    P, K, Lo = t1.gains(t1.NUMPY, pl.B, pl.F, W, M, p1=sc.p1)
    cert = check_certificate(system, W, M, sc, lem, K, Lo)
    if not cert.ok:
        raise InfeasibleLMIError(
            "the solver returned a solution but the independent certificate rejects it "
            f"(failed checks: {cert.failures()}; {cert}); the LMIs are at the edge of "
            "feasibility: move (kappa, p1) inside the feasible region or lower gamma"
        )
    if eps0 is None:
        eps0 = formation_sup_norm(system.formation)
    bound = ultimate_bound(P, M, sc, eps0)
    # the fields in order: K, observer_gain, c, P, W, M, scalars, lemma, status, certificate, ...
    proof = (sc, lem, (st12, st13), cert, bound)
    return Theorem1Design(K, Lo, sc.c, P, W, M, *proof, solve_time=elapsed, objective=_OBJECTIVE)


def _explain(failed, conds, sc, statuses=None) -> str:
    lines = [
        f"Theorem 1 has no solution: LMI {' and '.join(failed)} infeasible at c = {sc.c:g}, "
        f"kappa = {sc.kappa:g}, p1 = {sc.p1:g}, gamma = {sc.gamma:g}, kappa1 = {sc.kappa1:g} "
        f"(r1 = {sc.r1:.4g}, r2 = {sc.r2:.4g}, r3 = {sc.r3:.4g}, q_max/q_min = {sc.rho:.4g})."
    ]
    if statuses:
        lines.append("Solver status: " + ", ".join(f"{k}: {v}" for k, v in statuses.items()) + ".")
    lines.append("Necessary conditions:")
    for cnd in conds:
        flag = "holds" if cnd.holds else "FAILS"
        lines.append(f"  [{flag}] {cnd.text}")
        if not cnd.holds or cnd.lmi in failed:
            lines.append(f"      -> {cnd.advice}")
    lines.append(
        "Note: (12) needs p1 small and (13) needs p1 large; for the paper's example they are "
        "compatible only for gamma well below 0.03 (see formjax.largest_certifiable_gamma)."
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# feasibility map and the largest certifiable gamma
# --------------------------------------------------------------------------------------


def _affine_in_p1(fn, **kw) -> tuple[float, float]:
    """``(a0, a1)`` with ``fn(p1=x, **kw) = a0 + a1 x`` (r1, r2, r3 are affine in p1)."""
    a0 = float(fn(p1=0.0, **kw))
    a1 = float(fn(p1=1.0, **kw)) - a0
    if not np.isclose(float(fn(p1=2.0, **kw)), a0 + 2.0 * a1, rtol=1e-9, atol=1e-12):
        raise RuntimeError(f"{fn.__name__} is not affine in p1")  # a broken definition
    return a0, a1


class _MarginPrograms:
    """LMI margins and the two SDPs behind the largest certifiable gamma (cvxpy, DPP).

    * margins: max t s.t. (12) <= -t I (W >= 0), and max t s.t. (13) <= -t I (M >= 0);
    * beta_min(kappa): min beta s.t. (12) < 0 (the largest ``1/beta`` (12) tolerates);
    * p1_min: min p1 s.t. (13) < 0 for fixed (c, kappa, kappa1), where r2, r3 are affine
      in p1 with coefficients read off :func:`formjax.theorem1.r2` / ``r3``.
    """

    def __init__(self, pl: Plant):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        cvx = t1.cvxpy_backend()
        self.par = {
            k: cp.Parameter(name=k)
            for k in ("kappa", "beta", "r2", "r3", "margin13", "a0", "a1", "b0", "b1")
        }
        p = self.par
        W, self.t12 = cp.Variable((n, n), symmetric=True), cp.Variable()
        lhs12 = t1.lmi12(cvx, pl.A, pl.B, W, kappa=p["kappa"], beta=p["beta"])
        self.p12 = cp.Problem(
            cp.Maximize(self.t12), [_psd(lhs12) << -self.t12 * np.eye(2 * n), W >> 0]
        )
        M, self.t13 = cp.Variable((s, s), symmetric=True), cp.Variable()
        lhs13 = t1.lmi13(cvx, pl.S, pl.X, M, r2=p["r2"], r3=p["r3"], margin=p["margin13"])
        # the cap keeps the program bounded when r2 mu <= 0
        self.p13 = cp.Problem(
            cp.Maximize(self.t13),
            [_psd(lhs13) << -self.t13 * np.eye(s), M >> 0, self.t13 <= 1e6],
        )
        Wb, self.bvar = cp.Variable((n, n), symmetric=True), cp.Variable()
        lhsb = t1.lmi12(cvx, pl.A, pl.B, Wb, kappa=p["kappa"], beta=self.bvar)
        self.pb = cp.Problem(
            cp.Minimize(self.bvar), [_psd(lhsb) << -1e-9 * np.eye(2 * n), Wb >> 1e-9 * np.eye(n)]
        )
        Mp, self.p1var = cp.Variable((s, s), symmetric=True), cp.Variable(nonneg=True)
        r2p = p["a0"] + p["a1"] * self.p1var
        r3p = p["b0"] + p["b1"] * self.p1var
        lhsp = t1.lmi13(cvx, pl.S, pl.X, Mp, r2=r2p, r3=r3p, margin=p["margin13"])
        self.pp = cp.Problem(
            cp.Minimize(self.p1var), [_psd(lhsp) << -1e-9 * np.eye(s), Mp >> 1e-9 * np.eye(s)]
        )

    def _set(self, **kw):
        for k, v in kw.items():
            self.par[k].value = float(v)

    def margins(self, sc: Theorem1Scalars, solver=None) -> tuple[float, float]:
        self._set(kappa=sc.kappa, beta=sc.beta, r2=sc.r2, r3=sc.r3, margin13=sc.margin13)
        st12, st13 = _cvx.solve(self.p12, solver), _cvx.solve(self.p13, solver)
        m12 = float(self.t12.value) if st12 in _SOLVED else np.nan
        m13 = float(self.t13.value) if st13 in _SOLVED else np.nan
        return m12, m13

    def beta_min(self, kappa: float, solver=None) -> float:
        self._set(kappa=kappa)
        st = _cvx.solve(self.pb, solver)
        return float(self.bvar.value) if st in _SOLVED else np.inf

    def p1_min(self, sc: Theorem1Scalars, solver=None) -> float:
        a0, a1 = _affine_in_p1(t1.r2, c=sc.c, kappa=sc.kappa, q_min=sc.q_min, q_max=sc.q_max)
        b0, b1 = _affine_in_p1(
            t1.r3, kappa=sc.kappa, q_min=sc.q_min, q_max=sc.q_max, lam_X=sc.lam_X
        )
        self._set(a0=a0, a1=a1, b0=b0, b1=b1, margin13=sc.margin13)
        st = _cvx.solve(self.pp, solver)
        return float(self.p1var.value) if st in _SOLVED else np.inf


def _margin_programs(pl: Plant) -> _MarginPrograms:
    return _cached(_MarginPrograms, pl)


@dataclasses.dataclass(frozen=True)
class FeasibilityMap:
    """LMI margins of (12) and (13) on a (kappa, p1) grid.

    Attributes:
        kappa: ``(nk,)`` grid of kappa; p1: ``(np,)`` grid of p1.
        margin12, margin13: ``(np, nk)`` largest t with LMI <= -t I (positive: feasible).
        feasible: ``(np, nk)`` both margins positive.
        c, gamma, kappa1: the fixed scalars; q_choice: Lemma 1's Q used.
    """

    kappa: np.ndarray
    p1: np.ndarray
    margin12: np.ndarray
    margin13: np.ndarray
    c: float
    gamma: float
    kappa1: float
    q_choice: str

    @property
    def feasible(self) -> np.ndarray:
        return (self.margin12 > 0) & (self.margin13 > 0)

    @property
    def any_feasible(self) -> bool:
        return bool(np.any(self.feasible))

    def plot(self, **kw):
        """Heat map, see :func:`formjax.plotting.plot_feasibility_map`."""
        from .plotting.synthesis import plot_feasibility_map

        return plot_feasibility_map(self, **kw)

    def to_dict(self) -> dict:
        return {
            "kappa": self.kappa.tolist(),
            "p1": self.p1.tolist(),
            "margin12": np.where(np.isfinite(self.margin12), self.margin12, None).tolist(),
            "margin13": np.where(np.isfinite(self.margin13), self.margin13, None).tolist(),
            "feasible": self.feasible.tolist(),
            "any_feasible": self.any_feasible,
            "c": self.c,
            "gamma": self.gamma,
            "kappa1": self.kappa1,
            "q_choice": self.q_choice,
        }


def feasibility_map(
    system,
    *,
    c: float = 6.0,
    gamma: float | None = None,
    kappa1: float = 1e-6,
    q: str | Lemma1 = "paper",
    kappa=None,
    p1=None,
    solver: str | None = None,
) -> FeasibilityMap:
    """Margins of (12) and (13) over a log grid of (kappa, p1) for fixed c and gamma.

    The margin of an LMI ``F < 0`` is the largest t with ``F <= -t I`` for some W >= 0
    (resp. M >= 0); the LMI is feasible iff its margin is positive. Since (12) and (13)
    share no variable, jointly feasible means both margins positive.

    Args:
        system: the FormationSystem.
        c, gamma, kappa1, q, solver: as in :func:`synthesize` (gamma defaults to the model's).
        kappa: grid of kappa (default ``logspace(-4, 1, 26)``).
        p1: grid of p1 (default ``logspace(-2, 4, 31)``).
    """
    pl = _plant(system)
    lem = _lemma(system, q, solver)
    gamma = float(system.model.gamma) if gamma is None else gamma
    kap = np.logspace(-4, 1, 26) if kappa is None else np.asarray(kappa, dtype=np.float64).ravel()
    pp = np.logspace(-2, 4, 31) if p1 is None else np.asarray(p1, dtype=np.float64).ravel()
    progs = _margin_programs(pl)
    m12 = np.full((pp.size, kap.size), np.nan)
    m13 = np.full((pp.size, kap.size), np.nan)
    for i, p in enumerate(pp):
        for j, k in enumerate(kap):
            sc = theorem1_scalars(pl, lem, c=c, kappa=k, p1=p, gamma=gamma, kappa1=kappa1)
            m12[i, j], m13[i, j] = progs.margins(sc, solver)
    return FeasibilityMap(kap, pp, m12, m13, float(c), float(gamma), float(kappa1), lem.choice)


@dataclasses.dataclass(frozen=True)
class GammaLimit:
    """The largest gamma for which Theorem 1 certifies the system (for fixed c, Q).

    Attributes:
        gamma_max: sup of the certifiable gamma (over kappa > 0, p1 > 0); 0 when
            nothing is certifiable (see ``reason``).
        kappa, p1: where it is attained (p1 = the smallest p1 making (13) feasible);
            NaN when gamma_max = 0.
        kappa_grid, gamma_of_kappa: the profile ``gamma*(kappa)``.
        c, kappa1, q_choice: fixed data.
        c_min: Lemma 1's bound ``2 q_max / p0`` (the proof needs c >= c_min).
        reason: why gamma_max is 0 (empty when it is positive).
    """

    gamma_max: float
    kappa: float
    p1: float
    kappa_grid: np.ndarray
    gamma_of_kappa: np.ndarray
    c: float
    kappa1: float
    q_choice: str
    c_min: float = np.nan
    reason: str = ""

    @property
    def certifiable(self) -> bool:
        """Whether some gamma > 0 is certifiable."""
        return self.gamma_max > 0

    def to_dict(self) -> dict:
        """JSON-friendly summary (without the profile); kappa and p1 None when NaN."""
        keys = ("gamma_max", "kappa", "p1", "c", "c_min", "kappa1", "q_choice", "reason")
        out = {k: getattr(self, k) for k in keys}
        for k in ("kappa", "p1"):
            out[k] = out[k] if np.isfinite(out[k]) else None
        return out

    def plot(self, **kw):
        """The profile gamma*(kappa), see :func:`formjax.plotting.plot_gamma_profile`."""
        from .plotting.synthesis import plot_gamma_profile

        return plot_gamma_profile(self, **kw)


def _gamma_for_forcing(target: float, r1: float) -> float:
    """The gamma with ``forcing(gamma, r1) = target`` (the forcing is quadratic in gamma)."""
    unit = float(t1.forcing(gamma=1.0, r1=r1))
    return float(np.sqrt(max(target, 0.0) / unit)) if unit > 0 else 0.0


def largest_certifiable_gamma(
    system,
    *,
    c: float = 6.0,
    kappa1: float = 1e-6,
    q: str | Lemma1 = "paper",
    kappa_grid=None,
    solver: str | None = None,
) -> GammaLimit:
    """The largest Lipschitz constant gamma that Theorem 1 can certify.

    Every condition of the theorem is respected: ``c >= c_min = 2 q_max / p0`` (Lemma 1;
    below it nothing is certifiable and gamma_max = 0 with the reason), (12) and (13).
    Exact reduction (no (kappa, p1, gamma) grid needed): for fixed kappa, (12) depends
    on (p1, gamma) only through ``1/beta = (2 gamma^2 r1 + kappa1)/q_min`` and gets harder
    as it grows, so it holds iff ``beta > beta_min(kappa)``, an SDP. (13) does not involve
    gamma and is jointly affine in (M, p1), so its feasible p1 form an interval whose left
    end ``p1_min(kappa)`` is an SDP too. r1 grows with p1, so the best p1 is p1_min and
    ``2 gamma*(kappa)^2 r1(kappa, p1_min) = q_min / beta_min(kappa) - kappa1``.
    gamma_max is the maximum of gamma*(kappa) over a log grid of kappa refined by a
    bounded scalar search.

    Raises:
        SolverFailedError: when the solver fails on every kappa of the grid.
    """
    pl = _plant(system)
    lem = _lemma(system, q, solver)
    c = positive_scalar("c", c)
    kappa1 = positive_scalar("kappa1", kappa1)
    kg = np.logspace(-4, 1, 41) if kappa_grid is None else np.asarray(kappa_grid, float).ravel()
    common = dict(kappa_grid=kg, c=float(c), kappa1=float(kappa1), q_choice=lem.choice)
    if not c >= lem.c_min * (1 - 1e-12):
        return GammaLimit(
            0.0,
            np.nan,
            np.nan,
            gamma_of_kappa=np.zeros_like(kg),
            c_min=float(lem.c_min),
            reason=(
                f"c = {c:g} is below Lemma 1's bound c_min = 2 q_max/p0 = {lem.c_min:.5g} "
                f"(Q '{lem.choice}'): the proof of Theorem 1 needs c >= c_min, so no gamma > 0 "
                "is certified; raise c or use q='optimized'"
            ),
            **common,
        )
    progs = _margin_programs(pl)

    def profile(k):
        sc = theorem1_scalars(pl, lem, c=c, kappa=k, p1=1.0, gamma=0.0, kappa1=kappa1)
        p1m = progs.p1_min(sc, solver)
        bmin = progs.beta_min(k, solver)
        if not np.isfinite(p1m) or not np.isfinite(bmin) or bmin <= 0:
            return 0.0, p1m
        r1 = t1.r1(kappa=k, p1=p1m, q_max=sc.q_max, norm_L1=sc.norm_L1)
        return _gamma_for_forcing(sc.q_min / bmin - kappa1, r1), p1m

    vals = np.array([profile(k)[0] for k in kg])
    j = int(np.argmax(vals))
    k_best, g_best = kg[j], vals[j]
    if g_best > 0:
        lo, hi = np.log(kg[max(j - 1, 0)]), np.log(kg[min(j + 1, kg.size - 1)])
        res = minimize_scalar(
            lambda lk: -profile(np.exp(lk))[0],
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-4},
        )
        if -res.fun > g_best:
            k_best, g_best = float(np.exp(res.x)), float(-res.fun)
        return GammaLimit(
            float(g_best),
            float(k_best),
            float(profile(k_best)[1]),
            gamma_of_kappa=vals,
            c_min=float(lem.c_min),
            **common,
        )
    return GammaLimit(
        0.0,
        np.nan,
        np.nan,
        gamma_of_kappa=vals,
        c_min=float(lem.c_min),
        reason=(
            f"for no kappa in [{kg[0]:.3g}, {kg[-1]:.3g}] are (12) and (13) jointly feasible "
            f"at c = {c:g}, kappa1 = {kappa1:g}, even at gamma = 0"
        ),
        **common,
    )


def gamma_limits_by_q(
    system,
    q=("paper", "lemma", "optimized"),
    *,
    c: float = 6.0,
    kappa1: float = 1e-9,
    solver: str | None = None,
) -> dict[str, GammaLimit]:
    """:func:`largest_certifiable_gamma` for several of Lemma 1's Q choices, each at an
    admissible coupling gain.

    A choice whose bound ``c_min = 2 q_max / p0`` exceeds ``c`` certifies nothing at ``c``,
    which says nothing about the choice itself, so each choice is evaluated at
    ``max(c, c_min)`` (the returned GammaLimit's ``c``).

    Args:
        system: the FormationSystem.
        q: the choices: names (``"paper"``, ``"lemma"``, ``"optimized"``) or Lemma1 objects.
        c: the coupling gain to use where it is admissible.
        kappa1: the LMIs' margin (small: the supremum as kappa1 -> 0).
        solver: cvxpy solver name (default Clarabel).

    Returns:
        ``{choice: GammaLimit}`` in the order given.
    """
    out = {}
    for choice in q:
        lem = _lemma(system, choice, solver)
        out[lem.choice] = largest_certifiable_gamma(
            system, c=max(float(c), float(lem.c_min)), kappa1=kappa1, q=lem, solver=solver
        )
    return out


def best_design(
    system,
    *,
    c: float = 6.0,
    gamma: float | None = None,
    q: str | Lemma1 = "paper",
    eps0: float | None = None,
    max_evals: int = 300,
    solver: str | None = None,
) -> Theorem1Design:
    """A certified Theorem 1 design with the smallest certified bound found.

    Starts inside the feasible set (kappa from :func:`largest_certifiable_gamma`,
    p1 between the smallest p1 that (13) allows and the largest that (12) allows at
    this gamma, kappa1 a small fraction of the remaining slack of (12)) and then
    minimises ``bound.e_bound`` over ``(log kappa, log p1, log kappa1)`` with
    Nelder-Mead, re-solving (12)-(13) at each point (infeasible points score +inf).

    Raises:
        InfeasibleLMIError: if gamma exceeds the largest certifiable gamma (or c is
            below Lemma 1's bound).
    """
    pl = _plant(system)
    lem = _lemma(system, q, solver)
    gamma = float(system.model.gamma) if gamma is None else positive_scalar("gamma", gamma)
    lim = largest_certifiable_gamma(system, c=c, kappa1=1e-9, q=lem, solver=solver)
    if not lim.certifiable:
        raise InfeasibleLMIError(f"Theorem 1 certifies no gamma > 0: {lim.reason}")
    if not gamma < lim.gamma_max:
        sc = theorem1_scalars(
            pl, lem, c=c, kappa=lim.kappa, p1=max(lim.p1, 1e-9), gamma=gamma, kappa1=1e-9
        )
        raise InfeasibleLMIError(
            f"gamma = {gamma:g} is not certifiable by Theorem 1 at c = {c:g} with Q "
            f"'{lem.choice}': the largest certifiable gamma is {lim.gamma_max:.5g} "
            f"(at kappa = {lim.kappa:.4g}, p1 = {lim.p1:.4g}).\n"
            + _explain(["(12)", "(13)"], necessary_conditions(system, sc, lem), sc)
        )
    eps0 = formation_sup_norm(system.formation) if eps0 is None else eps0
    progs = _margin_programs(pl)
    kappa = lim.kappa
    sc0 = theorem1_scalars(pl, lem, c=c, kappa=kappa, p1=1.0, gamma=gamma, kappa1=1e-9)
    p1_lo = progs.p1_min(sc0, solver)
    cap12 = sc0.q_min / progs.beta_min(kappa, solver)  # (12) holds iff forcing + kappa1 < cap12
    # r1 is affine in p1: the largest p1 with forcing(gamma, r1(p1)) < cap12
    a0, a1 = _affine_in_p1(t1.r1, kappa=kappa, q_max=sc0.q_max, norm_L1=sc0.norm_L1)
    p1_hi = (cap12 / float(t1.forcing(gamma=gamma, r1=1.0)) - a0) / a1

    fixed = dict(c=c, gamma=gamma, q=lem, eps0=eps0, solver=solver)

    def score(z):
        k, p, k1 = np.exp(z)
        try:
            d = synthesize(system, kappa=k, p1=p, kappa1=k1, **fixed)
        except InfeasibleLMIError:
            return np.inf
        return np.log(d.bound.e_bound)

    # starts: p1 at several points of its feasible interval; kappa1 half of what both
    # LMIs leave (the slack of (12) in 1/beta, and the margin of (13) at kappa1 = 0)
    best, best_val = None, np.inf
    span = [0.5] if not p1_hi > p1_lo else [0.1, 0.3, 0.5, 0.7]
    for frac in span:
        p1 = p1_lo * (p1_hi / p1_lo) ** frac if p1_hi > p1_lo else p1_lo * 1.001
        sc = theorem1_scalars(pl, lem, c=c, kappa=kappa, p1=p1, gamma=gamma, kappa1=1e-12)
        slack12 = cap12 - sc.forcing
        t13 = progs.margins(sc, solver)[1]
        k1 = 0.5 * min(slack12, sc.q_min * t13) if np.isfinite(t13) else 0.0
        for shrink in (1.0, 0.1, 0.01):
            if k1 * shrink <= 0:
                break
            z0 = np.log([kappa, p1, k1 * shrink])
            val = score(z0)
            if np.isfinite(val):
                if val < best_val:
                    best, best_val = z0, val
                break
    if best is None:
        raise InfeasibleLMIError(
            f"could not find a feasible start at gamma = {gamma:g} (largest certifiable "
            f"gamma {lim.gamma_max:.5g}); choose gamma further below it"
        )
    res = minimize(
        score,
        best,
        method="Nelder-Mead",
        options={"maxfev": int(max_evals), "xatol": 1e-3, "fatol": 1e-4},
    )
    zb = res.x if np.isfinite(res.fun) and res.fun <= best_val else best
    k, p, k1 = np.exp(zb)
    return synthesize(
        system, c=c, kappa=k, p1=p, gamma=gamma, kappa1=k1, q=lem, eps0=eps0, solver=solver
    )
