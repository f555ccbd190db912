"""What a Theorem 1 design is checked against, in NumPy float64: the necessary conditions
of (12)-(13) (which explain an infeasible design), the independent certificate
recomputed from the returned matrices (:func:`check_certificate`; the solver's status is
never trusted on its own) and Theorem 1's ultimate bound (:func:`ultimate_bound`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import theorem1 as t1
from ._checks import positive_scalar
from .graph import Lemma1
from .synthesis_lmis import _sym, lmi12_matrix, lmi13_matrix
from .theorem1 import Plant, Theorem1Scalars

_plant = t1.plant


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
