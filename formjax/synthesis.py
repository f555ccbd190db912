"""Theorem 1 of Wang et al. (2017): gain synthesis from the LMIs (12)-(13), with proof.

The LMIs are solved with cvxpy and the Clarabel interior-point solver in NumPy float64,
outside JAX. Every design is returned together with an *independent* certificate that is
recomputed in NumPy from the returned matrices (the solver's status is never trusted on
its own) and with the certified ultimate bound on the formation error.

Reconstruction used (``shared/paper/NOTES.md``, Theorem 1), with ``X = F^T B^T B F``::

    r1 = q_max (p1 ||L1||_2^2 + 1) / kappa
    r2 = 2 p1 / c - q_max / (kappa q_min)
    r3 = q_max p1 kappa lambda_max(X) / q_min

    (12)  [[A W + W A^T - 2 B B^T + 2 kappa I,  W                               ],
           [W,                                 -(q_min / (2 gamma^2 r1 + kappa1)) I]] < 0
    (13)  M S + S^T M - r2 X + (r3 + kappa1 / q_min) I < 0

    K = -B^T P, P = W^{-1}   (10)        L = p1 M^{-1} (B F)^T   (11)

``lambda_max(L1)`` of the paper is read as the spectral norm ``||L1||_2`` (the largest
singular value): L1 of a directed graph is not symmetric, and the proof bounds
``||(Q^{1/2} L1 (x) I) eps||^2 <= q_max ||L1||_2^2 ||eps||^2``, which needs the norm.
The proof also uses ``c p0 / q_max >= 2``, i.e. ``c >= 2 q_max / p0`` (Lemma 1); it is
checked.

The two LMIs share no matrix variable: (12) is in W only and (13) in M only; the
scalars couple them. Each is solved as its own strictly convex program

replaced by log-det (analytic-centre) objectives, see :class:`_Programs`:

    (12)  minimise -log det(-(12)) - log det W
    (13)  minimise -log det(-(13)) - log det M + tr(M) / r2

strictly convex, so the solution is unique and smooth in (c, kappa, p1, gamma, kappa1).
``margin`` (default 1e-6) keeps the inequalities numerically strict; the real robustness
margin is kappa1.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Any

import numpy as np

from ._checks import as_matrix, positive_scalar
from ._errors import InfeasibleLMIError
from .graph import Lemma1, lemma1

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
    "differentiable_synthesis",
    "feasibility_map",
    "formation_sup_norm",
    "largest_certifiable_gamma",
    "lmi12_matrix",
    "lmi13_matrix",
    "necessary_conditions",
    "synthesize",
    "theorem1_scalars",
    "ultimate_bound",
]

_SOLVED = ("optimal", "optimal_inaccurate")
_OBJECTIVE = "(12): min -logdet(-LMI12) - logdet W; (13): min -logdet(-LMI13) - logdet M + tr(M)/r2"


# --------------------------------------------------------------------------------------
# problem data
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Plant:
    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    S: np.ndarray
    L1: np.ndarray

    @property
    def X(self) -> np.ndarray:
        BF = self.B @ self.F
        return BF.T @ BF


def _plant(system) -> _Plant:
    """Accept a FormationSystem (or anything with A, B, F, S, L1 attributes)."""
    try:
        mats = [
            np.asarray(getattr(system, k), dtype=np.float64) for k in ("A", "B", "F", "S", "L1")
        ]
    except AttributeError:
        raise TypeError(
            "`system` must be a FormationSystem (or have attributes A, B, F, S, L1), "
            f"got {type(system).__name__}"
        ) from None
    return _Plant(*mats)


def _lemma(system_or_L1, q) -> Lemma1:
    if isinstance(q, Lemma1):
        return q
    L1 = system_or_L1.L1 if hasattr(system_or_L1, "L1") else system_or_L1
    if isinstance(q, str):
        if q == "optimized":
            from .certificates import optimized_q

            return optimized_q(np.asarray(L1))
        return lemma1(np.asarray(L1), q)
    raise TypeError(f"`q` must be 'paper', 'lemma', 'optimized' or a Lemma1, got {q!r}")


@dataclasses.dataclass(frozen=True)
class Theorem1Scalars:
    """The scalars of Theorem 1 (after Eq. (13)) for one choice of (c, kappa, p1, ...).

    Attributes:
        c, kappa, p1, gamma, kappa1: the design scalars.
        q_min, q_max: extreme entries of Lemma 1's Q.
        norm_L1: ``||L1||_2``, the spectral norm (read for lambda_max(L1), see module doc).
        lam_X: ``lambda_max(F^T B^T B F)``.
        r1, r2, r3: as defined after (13) / (18).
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
        return self.q_min / (2.0 * self.gamma**2 * self.r1 + self.kappa1)

    @property
    def rho(self) -> float:
        """``q_max / q_min``."""
        return self.q_max / self.q_min


def theorem1_scalars(system, lemma: Lemma1, *, c, kappa, p1, gamma, kappa1) -> Theorem1Scalars:
    """r1, r2, r3 of Theorem 1 for the given scalars.

    Args:
        system: a FormationSystem (A, B, F, S, L1 are read from it).
        lemma: Lemma 1's result (q_min, q_max).
        c, kappa, p1, kappa1: positive design scalars; gamma >= 0 the Lipschitz constant.

    Raises:
        ValueError: on non-positive scalars (naming the argument).
    """
    pl = _plant(system)
    c = positive_scalar("c", c)
    kappa = positive_scalar("kappa", kappa)
    p1 = positive_scalar("p1", p1)
    kappa1 = positive_scalar("kappa1", kappa1)
    gamma = positive_scalar("gamma", gamma, allow_zero=True)
    nL1 = float(np.linalg.norm(pl.L1, 2))
    lam_X = float(np.linalg.eigvalsh(pl.X)[-1])
    qmin, qmax = float(lemma.q_min), float(lemma.q_max)
    return Theorem1Scalars(
        c=c,
        kappa=kappa,
        p1=p1,
        gamma=gamma,
        kappa1=kappa1,
        q_min=qmin,
        q_max=qmax,
        norm_L1=nL1,
        lam_X=lam_X,
        r1=qmax * (p1 * nL1**2 + 1.0) / kappa,
        r2=2.0 * p1 / c - qmax / (kappa * qmin),
        r3=qmax * p1 * kappa * lam_X / qmin,
    )


def lmi12_matrix(A, B, W, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (12) for a given W (NumPy)."""
    n = A.shape[0]
    top = A @ W + W @ A.T - 2.0 * B @ B.T + 2.0 * sc.kappa * np.eye(n)
    return np.block([[top, W], [W, -sc.beta * np.eye(n)]])


def lmi13_matrix(S, B, F, M, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (13) for a given M (NumPy)."""
    BF = B @ F
    s = S.shape[0]
    return M @ S + S.T @ M - sc.r2 * BF.T @ BF + (sc.r3 + sc.kappa1 / sc.q_min) * np.eye(s)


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
        a = (2.0 * sc.gamma**2 * sc.r1 + sc.kappa1) / sc.q_min
        val = 2.0 * sc.kappa * a / lam if lam > 0 else np.inf
        lhs = 2 * sc.gamma**2 * sc.rho * (sc.p1 * sc.norm_L1**2 + 1)
        lhs += sc.kappa * sc.kappa1 / sc.q_min
        explicit = f"2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) + kappa kappa1/q_min = {lhs:.4g}"
        out.append(
            NecessaryCondition(
                lmi="(12)",
                text=(
                    "(12) needs 2 kappa (2 gamma^2 r1 + kappa1)/q_min < lambda_min(N^T A A^T N) "
                    f"(N spans ker B^T; here {lam:.4g}), i.e. "
                    f"2 gamma^2 (q_max/q_min)(p1 ||L1||^2 + 1) < 1 up to the kappa1 term "
                    f"when lambda_min = 2; normalised value {val:.4g} (must be < 1); {explicit}"
                ),
                value=float(val),
                holds=bool(val < 1.0),
                advice=(
                    "decrease p1 or gamma, or use a Q with smaller q_max/q_min, or a smaller kappa1"
                ),
            )
        )
    mu = _exo_gain(pl.S, pl.B @ pl.F)
    need = sc.r3 + sc.kappa1 / sc.q_min
    val13 = need / (sc.r2 * mu) if sc.r2 * mu > 0 else np.inf
    out.append(
        NecessaryCondition(
            lmi="(13)",
            text=(
                f"(13) needs r2 mu > r3 + kappa1/q_min with mu = min over eigenvectors of S of "
                f"|B F v|^2 = {mu:.4g}: r2 = {sc.r2:.4g}, r3 = {sc.r3:.4g}; normalised value "
                f"(r3 + kappa1/q_min)/(r2 mu) = {val13:.4g} (must be < 1)"
            ),
            value=float(val13),
            holds=bool(val13 < 1.0),
            advice=(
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

    def failures(self) -> list[str]:
        """Names of the checks that failed."""
        bad = []
        for name in (
            "lmi12_max_eig",
            "lmi13_max_eig",
            "P1_margin",
            "M1_margin",
            "closed_loop_max_real",
            "observer_max_real",
        ):
            if not getattr(self, name) < 0:
                bad.append(name)
        for name in ("W_min_eig", "M_min_eig"):
            if not getattr(self, name) > 0:
                bad.append(name)
        if not self.c_ok:
            bad.append("c_ok")
        return bad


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
    W = np.asarray(W, dtype=np.float64)
    M = np.asarray(M, dtype=np.float64)
    Wsym, Msym = (W + W.T) / 2, (M + M.T) / 2
    e12 = float(np.linalg.eigvalsh(_sym(lmi12_matrix(pl.A, pl.B, Wsym, sc)))[-1])
    e13 = float(np.linalg.eigvalsh(_sym(lmi13_matrix(pl.S, pl.B, pl.F, Msym, sc)))[-1])
    wmin = float(np.linalg.eigvalsh(Wsym)[0])
    mmin = float(np.linalg.eigvalsh(Msym)[0])
    n = pl.A.shape[0]
    if wmin > 0:
        P = np.linalg.inv(Wsym)
        P1 = (
            P @ pl.A
            + pl.A.T @ P
            + 2 * sc.kappa * P @ P
            - 2 * P @ pl.B @ pl.B.T @ P
            + 2 * sc.gamma**2 * sc.r1 / sc.q_min * np.eye(n)
        )
        p1m = float(np.linalg.eigvalsh(_sym(P1))[-1] + sc.kappa1 / sc.q_min)
    else:
        P, p1m = None, np.inf
    M1 = Msym @ pl.S + pl.S.T @ Msym - sc.r2 * pl.X + sc.r3 * np.eye(pl.S.shape[0])
    m1m = float(np.linalg.eigvalsh(_sym(M1))[-1] + sc.kappa1 / sc.q_min)
    if K is None:
        K = -pl.B.T @ P if P is not None else np.full((pl.B.shape[1], n), np.nan)
    if observer_gain is None:
        observer_gain = sc.p1 * np.linalg.solve(Msym, (pl.B @ pl.F).T) if mmin > 0 else np.nan
    cl, ob = closed_loop_abscissae(pl, sc.c, np.asarray(K), np.asarray(observer_gain))
    c_ok = bool(sc.c >= lemma.c_min * (1 - 1e-12))
    cert = dict(
        lmi12_max_eig=e12,
        lmi13_max_eig=e13,
        W_min_eig=wmin,
        M_min_eig=mmin,
        P1_margin=p1m,
        M1_margin=m1m,
        closed_loop_max_real=cl,
        observer_max_real=ob,
        c_ok=c_ok,
    )
    ok = (
        e12 < 0
        and e13 < 0
        and wmin > 0
        and mmin > 0
        and p1m < 0
        and m1m < 0
        and cl < 0
        and ob < 0
        and c_ok
    )
    return Certificate(**cert, ok=bool(ok))


def closed_loop_abscissae(pl, c, K, observer_gain) -> tuple[float, float]:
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


def _sym(X):
    return (X + X.T) / 2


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
        notes_e_bound: the (more conservative) formula of NOTES.md, which divides by
            ``q_min min(lambda_min P, lambda_min M)`` for e as well.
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
    """The certified ultimate bound of Theorem 1, re-derived.

    Derivation. With ``V = e^T (Q (x) P) e + w^T (Q (x) M) w`` (17) (w the observer
    error w_til), the proof's chain (18)-(23) gives, when (12)-(13) hold (i.e.
    ``P1 <= -(kappa1/q_min) I`` and ``M1 <= -(kappa1/q_min) I``, and Q >= q_min I),

        V' <= e^T (Q (x) P1) e + w^T (Q (x) M1) w + 2 gamma^2 r1 ||d||^2
           <= -kappa1 (||e||^2 + ||w||^2) + 2 gamma^2 r1 ||d||^2.

    Sandwich: ``q_min lambda_min(P) ||e||^2 <= e^T (Q (x) P) e <= q_max lambda_max(P) ||e||^2``
    and likewise for M, so ``V <= lam_hi (||e||^2 + ||w||^2)`` with
    ``lam_hi = q_max max(lambda_max P, lambda_max M)``. Hence, with ``||d(t)|| <= eps0``
    (Assumption 2),

        V' <= -(kappa1 / lam_hi) V + 2 gamma^2 r1 eps0^2,

    and by comparison ``limsup V <= V_inf := 2 gamma^2 r1 eps0^2 lam_hi / kappa1``.
    Since ``V >= q_min lambda_min(P) ||e||^2``,

        limsup ||e|| <= sqrt( 2 gamma^2 r1 eps0^2 lam_hi / (kappa1 q_min lambda_min(P)) ).

    NOTES.md divides by ``lam_lo = q_min min(lambda_min P, lambda_min M)``; that is also
    valid but weaker (``lam_lo <= q_min lambda_min P``). We return the sharper one and
    keep the NOTES.md value in ``notes_e_bound`` for comparison. (``||.||`` is the
    stacked Euclidean norm over the N followers, and eps0 bounds the stacked ``||d(t)||``,
    which is what enters through Lemma 5, Eq. (19).)

    Args:
        P, M: the Lyapunov matrices (P = W^{-1}).
        sc: the scalars (gamma, r1, kappa1, q_min, q_max).
        eps0: ``sup_t ||d(t)||`` (stacked), see :func:`formation_sup_norm`.
    """
    eps0 = positive_scalar("eps0", eps0, allow_zero=True)
    eP = np.linalg.eigvalsh(_sym(np.asarray(P)))
    eM = np.linalg.eigvalsh(_sym(np.asarray(M)))
    lam_hi = sc.q_max * max(eP[-1], eM[-1])
    lam_lo_e = sc.q_min * eP[0]
    lam_lo_w = sc.q_min * eM[0]
    V_inf = 2.0 * sc.gamma**2 * sc.r1 * eps0**2 * lam_hi / sc.kappa1
    return UltimateBound(
        e_bound=float(np.sqrt(V_inf / lam_lo_e)),
        w_bound=float(np.sqrt(V_inf / lam_lo_w)),
        V_bound=float(V_inf),
        decay_rate=float(sc.kappa1 / lam_hi),
        eps0=float(eps0),
        lam_hi=float(lam_hi),
        lam_lo_e=float(lam_lo_e),
        lam_lo_w=float(lam_lo_w),
        notes_e_bound=float(np.sqrt(V_inf / min(lam_lo_e, lam_lo_w))),
    )


def formation_sup_norm(
    formation, *, t_max: float | None = None, samples: int = 4001, params=None
) -> float:
    """``eps0 = sup_t ||d(t)||`` (stacked over followers) on a time grid (Assumption 2).

    The grid spans ``[0, t_max]`` (default ``20 pi``, several periods of the paper's
    ring). A grid maximum is a lower estimate of the supremum; for the paper's ring
    ``||d(t)|| = 2 sqrt(3)`` is constant, so the grid value is exact there.
    """
    import jax
    import jax.numpy as jnp

    t_max = 20 * np.pi if t_max is None else positive_scalar("t_max", t_max)
    ts = jnp.linspace(0.0, t_max, int(samples))
    d = jax.vmap(lambda t: formation(t, params))(ts)
    return float(np.max(np.sqrt(np.sum(np.asarray(d) ** 2, axis=(1, 2)))))


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------


def _sym_basis(n: int) -> list[np.ndarray]:
    """Basis E_k of symmetric n x n matrices matching ``np.triu_indices(n)``."""
    out = []
    for i, j in zip(*np.triu_indices(n), strict=True):
        E = np.zeros((n, n))
        E[i, j] = E[j, i] = 1.0
        out.append(E)
    return out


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
            G = G0 + np.tensordot(x, Gs, axes=1)
            sign, ld = np.linalg.slogdet(G)
            if sign <= 0 or not np.all(np.linalg.eigvalsh((G + G.T) / 2) > 0):
                return np.inf
            tot -= ld
        return tot

    x = np.asarray(x0, dtype=np.float64).copy()
    fx = value(x)
    if not np.isfinite(fx):
        return x
    for _ in range(steps):
        g = lin.astype(np.float64).copy()
        H = np.zeros((x.size, x.size))
        for G0, Gs in terms:
            G = G0 + np.tensordot(x, Gs, axes=1)
            Gi = np.linalg.inv(G)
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


class _Programs:
    """cvxpy programs with the scalars as Parameters (compiled once per plant, DPP).

    (12): ``min -log det(-F12(W)) - log det(W)``, the analytic centre of the (bounded)
    feasible set of (12). (13): ``min -log det(-F13(M)) - log det(M) + theta tr(M)``
    with ``theta = 1 / r2``; the trace term is needed because the feasible set of (13)
    is unbounded (for a skew S, M + t I stays feasible). Both objectives are strictly
    convex and smooth on the interior, so the solution is unique and varies smoothly
    with the scalars, and it lies well inside the LMIs (the certificate margins are
    not at solver tolerance).
    """

    def __init__(self, pl: _Plant, margin: float):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        self.margin = margin
        self.W = cp.Variable((n, n), symmetric=True)
        self.two_kappa = cp.Parameter(nonneg=True)
        self.beta = cp.Parameter(nonneg=True)
        top = pl.A @ self.W + self.W @ pl.A.T - 2.0 * pl.B @ pl.B.T + self.two_kappa * np.eye(n)
        blk = cp.bmat([[top, self.W], [self.W, -self.beta * np.eye(n)]])
        blk = (blk + blk.T) / 2
        self.p12 = cp.Problem(
            cp.Minimize(-cp.log_det(-blk - margin * np.eye(2 * n)) - cp.log_det(self.W)),
            [self.W >> margin * np.eye(n)],
        )
        self.M = cp.Variable((s, s), symmetric=True)
        self.r2 = cp.Parameter()
        self.c13 = cp.Parameter()
        self.theta = cp.Parameter(nonneg=True)
        lhs = self.M @ pl.S + pl.S.T @ self.M - self.r2 * pl.X + self.c13 * np.eye(s)
        lhs = (lhs + lhs.T) / 2
        self.p13 = cp.Problem(
            cp.Minimize(
                -cp.log_det(-lhs - margin * np.eye(s))
                - cp.log_det(self.M)
                + self.theta * cp.trace(self.M)
            ),
            [self.M >> margin * np.eye(s)],
        )

        self.pl = pl

    def _terms(self, sc: Theorem1Scalars):
        """The affine maps of both objectives in the triu coordinates of W and M."""
        pl, m = self.pl, self.margin
        n, s = pl.A.shape[0], pl.S.shape[0]
        I2, In, Is = np.eye(2 * n), np.eye(n), np.eye(s)
        EW, EM = _sym_basis(n), _sym_basis(s)
        # -(12) - margin I, affine in W
        G0 = (
            np.block(
                [
                    [2.0 * pl.B @ pl.B.T - 2.0 * sc.kappa * In, np.zeros((n, n))],
                    [np.zeros((n, n)), sc.beta * In],
                ]
            )
            - m * I2
        )
        Gs = np.array([-np.block([[pl.A @ E + E @ pl.A.T, E], [E, np.zeros((n, n))]]) for E in EW])
        t12 = [(G0, Gs), (np.zeros((n, n)), np.array(EW))]
        H0 = sc.r2 * pl.X - (sc.r3 + sc.kappa1 / sc.q_min) * Is - m * Is
        Hs = np.array([-(E @ pl.S + pl.S.T @ E) for E in EM])
        t13 = [(H0, Hs), (np.zeros((s, s)), np.array(EM))]
        lin13 = np.array([np.trace(E) for E in EM]) / max(abs(sc.r2), 1e-12)  # as theta
        return (t12, np.zeros(len(EW))), (t13, lin13)

    def solve(self, sc: Theorem1Scalars, polish: bool = True, **solver_opts):
        import cvxpy as cp

        self.two_kappa.value = 2.0 * sc.kappa
        self.beta.value = sc.beta
        self.r2.value = sc.r2
        self.c13.value = sc.r3 + sc.kappa1 / sc.q_min
        self.theta.value = 1.0 / max(abs(sc.r2), 1e-12)
        out = []
        for prob, var in ((self.p12, self.W), (self.p13, self.M)):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    prob.solve(solver=cp.CLARABEL, **solver_opts)
                status = prob.status
            except cp.error.SolverError as exc:
                status = f"solver_error: {exc}"
            out.append((status, None if var.value is None else np.array(var.value)))
        if polish:
            for k, (terms, lin) in enumerate(self._terms(sc)):
                status, X = out[k]
                if status in _SOLVED and X is not None:
                    nn = X.shape[0]
                    iu = np.triu_indices(nn)
                    x = _polish(terms, lin, X[iu])
                    Y = np.zeros((nn, nn))
                    Y[iu] = x
                    out[k] = (status, Y + Y.T - np.diag(np.diag(Y)))
        return out


_CACHE: dict[Any, _Programs] = {}


def _programs(pl: _Plant, margin: float) -> _Programs:
    key = (
        pl.A.tobytes(),
        pl.B.tobytes(),
        pl.F.tobytes(),
        pl.S.tobytes(),
        pl.A.shape,
        pl.B.shape,
        pl.S.shape,
        pl.F.shape,
        float(margin),
    )
    if key not in _CACHE:
        if len(_CACHE) > 16:
            _CACHE.clear()
        _CACHE[key] = _Programs(pl, margin)
    return _CACHE[key]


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

    @property
    def r1(self) -> float:
        return self.scalars.r1

    @property
    def r2(self) -> float:
        return self.scalars.r2

    @property
    def r3(self) -> float:
        return self.scalars.r3

    def params(self, system, **kw):
        """``system.make_params(c, K, observer_gain, ...)`` for simulation."""
        return system.make_params(self.c, self.K, self.observer_gain, **kw)

    def to_dict(self) -> dict:
        """JSON-friendly summary."""
        d = {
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
            "certificate": dataclasses.asdict(self.certificate),
            "bound": dataclasses.asdict(self.bound),
            "solve_time_s": self.solve_time,
            "objective": self.objective,
        }
        return d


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
) -> Theorem1Design:
    """Solve the LMIs (12)-(13) of Theorem 1 and return the gains with their proof.

    Objective: the two LMIs share no variable, so two programs are solved with
    Clarabel: ``min -log det(-(12)(W)) - log det W`` (the analytic centre of (12)) and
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

    Returns:
        A :class:`Theorem1Design` whose ``certificate.ok`` is True.

    Raises:
        InfeasibleLMIError: naming the LMI that failed, with the necessary conditions
            and their values and what to change.

    Example:
        >>> from formjax import paper_example
        >>> ex = paper_example(gamma=0.005)
        >>> des = synthesize(ex.system, c=6.0, kappa=0.03, p1=400.0, kappa1=1e-4)
        >>> des.certificate.ok
        True
    """
    pl = _plant(system)
    lem = _lemma(system, q)
    if gamma is None:
        gamma = float(system.model.gamma)
    margin = positive_scalar("margin", margin)
    sc = theorem1_scalars(system, lem, c=c, kappa=kappa, p1=p1, gamma=gamma, kappa1=kappa1)
    conds = necessary_conditions(system, sc, lem)
    if not conds[-1].holds:
        raise InfeasibleLMIError(_explain(["c"], conds, sc))
    progs = _programs(pl, margin)
    t0 = time.perf_counter()
    (st12, W), (st13, M) = progs.solve(sc)
    elapsed = time.perf_counter() - t0
    failed = [
        name
        for name, st, v in (("(12)", st12, W), ("(13)", st13, M))
        if st not in _SOLVED or v is None
    ]
    if failed:
        raise InfeasibleLMIError(_explain(failed, conds, sc, statuses={"(12)": st12, "(13)": st13}))
    W, M = _sym(W), _sym(M)
    P = np.linalg.inv(W)
    P = _sym(P)
    K = -pl.B.T @ P
    Lo = sc.p1 * np.linalg.solve(M, (pl.B @ pl.F).T)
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
    return Theorem1Design(
        K=K,
        observer_gain=Lo,
        c=sc.c,
        P=P,
        W=W,
        M=M,
        scalars=sc,
        lemma=lem,
        status=(st12, st13),
        certificate=cert,
        bound=bound,
        solve_time=elapsed,
        objective=_OBJECTIVE,
    )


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


def _check_square(name, X, n):
    return as_matrix(name, X, (n, n))


# --------------------------------------------------------------------------------------
# feasibility map and the largest certifiable gamma
# --------------------------------------------------------------------------------------


class _MarginPrograms:
    """max t s.t. (12) <= -t I (W >= 0) and max t s.t. (13) <= -t I (M >= 0), DPP."""

    def __init__(self, pl: _Plant):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        self.W = cp.Variable((n, n), symmetric=True)
        self.t12 = cp.Variable()
        self.two_kappa = cp.Parameter(nonneg=True)
        self.beta = cp.Parameter(nonneg=True)
        top = pl.A @ self.W + self.W @ pl.A.T - 2.0 * pl.B @ pl.B.T + self.two_kappa * np.eye(n)
        blk = cp.bmat([[top, self.W], [self.W, -self.beta * np.eye(n)]])
        blk = (blk + blk.T) / 2
        self.p12 = cp.Problem(
            cp.Maximize(self.t12), [blk << -self.t12 * np.eye(2 * n), self.W >> 0]
        )
        self.M = cp.Variable((s, s), symmetric=True)
        self.t13 = cp.Variable()
        self.r2 = cp.Parameter()
        self.c13 = cp.Parameter()
        lhs = self.M @ pl.S + pl.S.T @ self.M - self.r2 * pl.X + self.c13 * np.eye(s)
        lhs = (lhs + lhs.T) / 2
        # the margin of (13) is bounded by the eigenvector argument only when r2 mu > 0;
        # the cap keeps the program bounded otherwise
        self.p13 = cp.Problem(
            cp.Maximize(self.t13),
            [lhs << -self.t13 * np.eye(s), self.M >> 0, self.t13 <= 1e6],
        )
        # min beta s.t. (12) <= -margin I: the largest a = 1/beta that (12) tolerates
        self.Wb = cp.Variable((n, n), symmetric=True)
        self.bvar = cp.Variable()
        self.two_kappa_b = cp.Parameter(nonneg=True)
        topb = (
            pl.A @ self.Wb + self.Wb @ pl.A.T - 2.0 * pl.B @ pl.B.T + self.two_kappa_b * np.eye(n)
        )
        blkb = cp.bmat([[topb, self.Wb], [self.Wb, -self.bvar * np.eye(n)]])
        blkb = (blkb + blkb.T) / 2
        self.pb = cp.Problem(
            cp.Minimize(self.bvar), [blkb << -1e-9 * np.eye(2 * n), self.Wb >> 1e-9 * np.eye(n)]
        )
        # min p1 s.t. (13) <= -margin I for fixed kappa, c (jointly affine in M and p1)
        self.Mp = cp.Variable((s, s), symmetric=True)
        self.p1var = cp.Variable(nonneg=True)
        self.cr2 = cp.Parameter()  # 2 / c - (kappa1 and Q terms enter below)
        self.cr2_0 = cp.Parameter()  # q_max / (kappa q_min)
        self.cr3 = cp.Parameter()  # q_max kappa lam_X / q_min
        self.ck1 = cp.Parameter()  # kappa1 / q_min
        r2 = self.cr2 * self.p1var - self.cr2_0
        lhsp = (
            self.Mp @ pl.S
            + pl.S.T @ self.Mp
            - r2 * pl.X
            + (self.cr3 * self.p1var + self.ck1) * np.eye(s)
        )
        lhsp = (lhsp + lhsp.T) / 2
        self.pp = cp.Problem(
            cp.Minimize(self.p1var), [lhsp << -1e-9 * np.eye(s), self.Mp >> 1e-9 * np.eye(s)]
        )

    def margins(self, sc: Theorem1Scalars) -> tuple[float, float]:
        import cvxpy as cp

        self.two_kappa.value = 2.0 * sc.kappa
        self.beta.value = sc.beta
        self.r2.value = sc.r2
        self.c13.value = sc.r3 + sc.kappa1 / sc.q_min
        self.p12.solve(solver=cp.CLARABEL)
        self.p13.solve(solver=cp.CLARABEL)
        m12 = float(self.t12.value) if self.p12.status in _SOLVED else np.nan
        m13 = float(self.t13.value) if self.p13.status in _SOLVED else np.nan
        return m12, m13

    def beta_min(self, kappa: float) -> float:
        import cvxpy as cp

        self.two_kappa_b.value = 2.0 * kappa
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            self.pb.solve(solver=cp.CLARABEL)
        return float(self.bvar.value) if self.pb.status in _SOLVED else np.inf

    def p1_min(self, sc: Theorem1Scalars) -> float:
        import cvxpy as cp

        self.cr2.value = 2.0 / sc.c
        self.cr2_0.value = sc.q_max / (sc.kappa * sc.q_min)
        self.cr3.value = sc.q_max * sc.kappa * sc.lam_X / sc.q_min
        self.ck1.value = sc.kappa1 / sc.q_min
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            self.pp.solve(solver=cp.CLARABEL)
        return float(self.p1var.value) if self.pp.status in _SOLVED else np.inf


_MCACHE: dict[Any, _MarginPrograms] = {}


def _margin_programs(pl: _Plant) -> _MarginPrograms:
    key = (pl.A.tobytes(), pl.B.tobytes(), pl.F.tobytes(), pl.S.tobytes(), pl.A.shape, pl.S.shape)
    if key not in _MCACHE:
        if len(_MCACHE) > 16:
            _MCACHE.clear()
        _MCACHE[key] = _MarginPrograms(pl)
    return _MCACHE[key]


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
) -> FeasibilityMap:
    """Margins of (12) and (13) over a log grid of (kappa, p1) for fixed c and gamma.

    The margin of an LMI ``F < 0`` is the largest t with ``F <= -t I`` for some W >= 0
    (resp. M >= 0); the LMI is feasible iff its margin is positive. Since (12) and (13)
    share no variable, jointly feasible means both margins positive.

    Args:
        system: the FormationSystem.
        c, gamma, kappa1, q: as in :func:`synthesize` (gamma defaults to the model's).
        kappa: grid of kappa (default ``logspace(-4, 1, 26)``).
        p1: grid of p1 (default ``logspace(-2, 4, 31)``).
    """
    pl = _plant(system)
    lem = _lemma(system, q)
    gamma = float(system.model.gamma) if gamma is None else gamma
    kap = np.logspace(-4, 1, 26) if kappa is None else np.asarray(kappa, dtype=np.float64).ravel()
    pp = np.logspace(-2, 4, 31) if p1 is None else np.asarray(p1, dtype=np.float64).ravel()
    progs = _margin_programs(pl)
    m12 = np.full((pp.size, kap.size), np.nan)
    m13 = np.full((pp.size, kap.size), np.nan)
    for i, p in enumerate(pp):
        for j, k in enumerate(kap):
            sc = theorem1_scalars(system, lem, c=c, kappa=k, p1=p, gamma=gamma, kappa1=kappa1)
            m12[i, j], m13[i, j] = progs.margins(sc)
    return FeasibilityMap(kap, pp, m12, m13, float(c), float(gamma), float(kappa1), lem.choice)


@dataclasses.dataclass(frozen=True)
class GammaLimit:
    """The largest gamma for which Theorem 1 certifies the system (for fixed c, Q).

    Attributes:
        gamma_max: sup of the certifiable gamma (over kappa > 0, p1 > 0).
        kappa, p1: where it is attained (p1 = the smallest p1 making (13) feasible).
        kappa_grid, gamma_of_kappa: the profile ``gamma*(kappa)``.
        c, kappa1, q_choice: fixed data.
    """

    gamma_max: float
    kappa: float
    p1: float
    kappa_grid: np.ndarray
    gamma_of_kappa: np.ndarray
    c: float
    kappa1: float
    q_choice: str


def largest_certifiable_gamma(
    system, *, c: float = 6.0, kappa1: float = 1e-6, q: str | Lemma1 = "paper", kappa_grid=None
) -> GammaLimit:
    """The largest Lipschitz constant gamma that Theorem 1 can certify.

    Exact reduction (no (kappa, p1, gamma) grid needed): for fixed kappa, (12) depends
    on (p1, gamma) only through ``a = (2 gamma^2 r1 + kappa1)/q_min`` and gets harder as
    a grows, so it holds iff ``a < 1 / beta_min(kappa)`` with
    ``beta_min = min beta s.t. [[A W + W A^T - 2 B B^T + 2 kappa I, W], [W, -beta I]] < 0``
    (an SDP). (13) does not involve gamma and is jointly affine in (M, p1), so its
    feasible p1 form an interval whose left end ``p1_min(kappa)`` is an SDP too. r1
    grows with p1, so the best p1 is p1_min and

        gamma*(kappa)^2 = (q_min / beta_min(kappa) - kappa1) / (2 r1(kappa, p1_min(kappa))).

    gamma_max is the maximum of gamma*(kappa) over a log grid of kappa refined by a
    bounded scalar search.
    """
    from scipy.optimize import minimize_scalar

    pl = _plant(system)
    lem = _lemma(system, q)
    progs = _margin_programs(pl)
    kg = np.logspace(-4, 1, 41) if kappa_grid is None else np.asarray(kappa_grid, float).ravel()

    def profile(k):
        sc = theorem1_scalars(system, lem, c=c, kappa=k, p1=1.0, gamma=0.0, kappa1=kappa1)
        p1m = progs.p1_min(sc)
        bmin = progs.beta_min(k)
        if not np.isfinite(p1m) or not np.isfinite(bmin) or bmin <= 0:
            return 0.0, p1m
        r1 = sc.q_max * (p1m * sc.norm_L1**2 + 1.0) / k
        g2 = (sc.q_min / bmin - kappa1) / (2.0 * r1)
        return float(np.sqrt(max(g2, 0.0))), p1m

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
    p1_best = profile(k_best)[1]
    return GammaLimit(
        float(g_best), float(k_best), float(p1_best), kg, vals, float(c), float(kappa1), lem.choice
    )


def best_design(
    system,
    *,
    c: float = 6.0,
    gamma: float | None = None,
    q: str | Lemma1 = "paper",
    eps0: float | None = None,
    max_evals: int = 300,
) -> Theorem1Design:
    """A certified Theorem 1 design with the smallest certified bound found.

    Starts inside the feasible set (kappa from :func:`largest_certifiable_gamma`,
    p1 between the smallest p1 that (13) allows and the largest that (12) allows at
    this gamma, kappa1 a small fraction of the remaining slack of (12)) and then
    minimises ``bound.e_bound`` over ``(log kappa, log p1, log kappa1)`` with
    Nelder-Mead, re-solving (12)-(13) at each point (infeasible points score +inf).

    Raises:
        InfeasibleLMIError: if gamma exceeds the largest certifiable gamma.
    """
    from scipy.optimize import minimize

    lem = _lemma(system, q)
    gamma = float(system.model.gamma) if gamma is None else positive_scalar("gamma", gamma)
    lim = largest_certifiable_gamma(system, c=c, kappa1=1e-9, q=lem)
    if not gamma < lim.gamma_max:
        sc = theorem1_scalars(
            system, lem, c=c, kappa=lim.kappa, p1=max(lim.p1, 1e-9), gamma=gamma, kappa1=1e-9
        )
        raise InfeasibleLMIError(
            f"gamma = {gamma:g} is not certifiable by Theorem 1 at c = {c:g} with Q "
            f"'{lem.choice}': the largest certifiable gamma is {lim.gamma_max:.5g} "
            f"(at kappa = {lim.kappa:.4g}, p1 = {lim.p1:.4g}).\n"
            + _explain(["(12)", "(13)"], necessary_conditions(system, sc, lem), sc)
        )
    eps0 = formation_sup_norm(system.formation) if eps0 is None else eps0
    pl = _plant(system)
    progs = _margin_programs(pl)
    kappa = lim.kappa
    sc0 = theorem1_scalars(system, lem, c=c, kappa=kappa, p1=1.0, gamma=gamma, kappa1=1e-9)
    p1_lo = progs.p1_min(sc0)
    cap12 = sc0.q_min / progs.beta_min(kappa)  # (12) holds iff 2 gamma^2 r1 + kappa1 < cap12
    nl2 = sc0.norm_L1**2
    p1_hi = (cap12 * kappa / (2 * gamma**2 * sc0.q_max) - 1.0) / nl2

    def score(z):
        k, p, k1 = np.exp(z)
        try:
            d = synthesize(system, c=c, kappa=k, p1=p, gamma=gamma, kappa1=k1, q=lem, eps0=eps0)
        except InfeasibleLMIError:
            return np.inf
        return np.log(d.bound.e_bound)

    # starts: p1 at several points of its feasible interval; kappa1 half of what both
    # LMIs leave (the slack of (12) in a, and the margin of (13) at kappa1 = 0)
    best, best_val = None, np.inf
    span = [0.5] if not p1_hi > p1_lo else [0.1, 0.3, 0.5, 0.7]
    for frac in span:
        p1 = p1_lo * (p1_hi / p1_lo) ** frac if p1_hi > p1_lo else p1_lo * 1.001
        sc = theorem1_scalars(system, lem, c=c, kappa=kappa, p1=p1, gamma=gamma, kappa1=1e-12)
        slack12 = cap12 - 2 * gamma**2 * sc.r1
        t13 = progs.margins(sc)[1]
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
    zb = res.x if np.isfinite(res.fun) and res.fun <= score(best) else best
    k, p, k1 = np.exp(zb)
    return synthesize(system, c=c, kappa=k, p1=p, gamma=gamma, kappa1=k1, q=lem, eps0=eps0)


# --------------------------------------------------------------------------------------
# differentiable synthesis (for tuning): implicit differentiation of the optimality
# conditions of the strictly convex programs
# --------------------------------------------------------------------------------------


def _vec2sym(v, n):
    import jax.numpy as jnp

    iu = np.triu_indices(n)
    S = jnp.zeros((n, n), dtype=v.dtype).at[iu].set(v)
    return S + S.T - jnp.diag(jnp.diag(S))


def differentiable_synthesis(system, *, q: str | Lemma1 = "paper", eps0=None, margin=1e-6):
    """Theorem 1 as a differentiable JAX function of (c, kappa, p1, gamma, kappa1).

    Returns ``f(theta) -> dict(K, observer_gain, e_bound, W, M)`` with
    ``theta = jnp.array([c, kappa, p1, gamma, kappa1])``. The forward pass solves the two
    programs of :func:`synthesize` with Clarabel (through ``jax.pure_callback``),
    polished to the exact minimiser by Newton's method on the host. Derivatives come from the
    implicit function theorem applied to the optimality condition of each program:
    both objectives are smooth and strictly convex on the interior of the LMI sets and
    their minimisers are interior points (log-det barriers), so the minimiser
    ``w*(theta)`` satisfies ``grad_w f(w*, theta) = 0`` and

        dw*/dtheta = -[hess_ww f]^{-1} d(grad_w f)/dtheta,

    implemented as a ``jax.custom_jvp`` (forward mode; reverse mode works by JAX's
    transposition of the linear tangent map). Infeasible theta give NaN outputs.
    (The constraints ``W >= margin I``, ``M >= margin I`` are inactive at the
    minimiser, which the derivation assumes; the outputs K, L and the bound are then
    smooth functions of theta wherever the extreme eigenvalues in the bound are simple.)

    Example:
        >>> import jax, jax.numpy as jnp
        >>> from formjax import paper_example
        >>> f = differentiable_synthesis(paper_example(gamma=0.005).system)
        >>> th = jnp.array([6.0, 0.03, 400.0, 0.005, 1e-4])
        >>> dK = jax.jacfwd(lambda t: f(t)["K"])(th)  # (1, 2, 5)
    """
    import jax
    import jax.numpy as jnp

    pl = _plant(system)
    lem = _lemma(system, q)
    eps0 = formation_sup_norm(system.formation) if eps0 is None else float(eps0)
    n, s = pl.A.shape[0], pl.S.shape[0]
    A, B, F, S, X = (jnp.asarray(a) for a in (pl.A, pl.B, pl.F, pl.S, pl.X))
    BF = B @ F
    nL2 = float(np.linalg.norm(pl.L1, 2)) ** 2
    lam_X = float(np.linalg.eigvalsh(pl.X)[-1])
    qmin, qmax = float(lem.q_min), float(lem.q_max)
    nw, nm = n * (n + 1) // 2, s * (s + 1) // 2

    def scalars(th):
        c, kappa, p1, gamma, kappa1 = th[0], th[1], th[2], th[3], th[4]
        r1 = qmax * (p1 * nL2 + 1.0) / kappa
        r2 = 2.0 * p1 / c - qmax / (kappa * qmin)
        r3 = qmax * p1 * kappa * lam_X / qmin
        beta = qmin / (2.0 * gamma**2 * r1 + kappa1)
        return r1, r2, r3, beta

    def logdet(Xm):
        sign, ld = jnp.linalg.slogdet(Xm)
        return jnp.where(sign > 0, ld, -jnp.inf)

    def f12(w, th):
        _, _, _, beta = scalars(th)
        W = _vec2sym(w, n)
        top = A @ W + W @ A.T - 2.0 * B @ B.T + 2.0 * th[1] * jnp.eye(n)
        blk = jnp.block([[top, W], [W, -beta * jnp.eye(n)]])
        return -logdet(-blk - margin * jnp.eye(2 * n)) - logdet(W)

    def f13(m, th):
        _, r2, r3, _ = scalars(th)
        M = _vec2sym(m, s)
        lhs = M @ S + S.T @ M - r2 * X + (r3 + th[4] / qmin) * jnp.eye(s)
        return -logdet(-lhs - margin * jnp.eye(s)) - logdet(M) + jnp.trace(M) / r2

    def host(th):
        th = np.asarray(th, dtype=np.float64)
        iu_n, iu_s = np.triu_indices(n), np.triu_indices(s)
        try:
            sc = theorem1_scalars(
                system, lem, c=th[0], kappa=th[1], p1=th[2], gamma=th[3], kappa1=th[4]
            )
            (st12, W), (st13, M) = _programs(pl, margin).solve(sc)
        except (ValueError, InfeasibleLMIError):
            st12 = st13 = "error"
            W = M = None
        w = W[iu_n] if st12 in _SOLVED and W is not None else np.full(nw, np.nan)
        m = M[iu_s] if st13 in _SOLVED and M is not None else np.full(nm, np.nan)
        return w.astype(np.float64), m.astype(np.float64)

    @jax.custom_jvp
    def solve(th):
        shapes = (
            jax.ShapeDtypeStruct((nw,), jnp.float64),
            jax.ShapeDtypeStruct((nm,), jnp.float64),
        )
        w, m = jax.pure_callback(host, shapes, th, vmap_method="sequential")
        return w, m

    @solve.defjvp
    def _solve_jvp(primals, tangents):
        (th,), (dth,) = primals, tangents
        w, m = solve(th)
        out = []
        for fun, x in ((f12, w), (f13, m)):
            H = jax.hessian(fun)(x, th)
            cross = jax.jvp(lambda t, x=x, fun=fun: jax.grad(fun)(x, t), (th,), (dth,))[1]
            out.append(-jnp.linalg.solve(H, cross))
        return (w, m), tuple(out)

    def f(theta):
        th = jnp.asarray(theta, dtype=jnp.float64)
        w, m = solve(th)
        W, M = _vec2sym(w, n), _vec2sym(m, s)
        P = jnp.linalg.inv(W)
        r1, _, _, _ = scalars(th)
        K = -B.T @ P
        Lo = th[2] * jnp.linalg.solve(M, BF.T)
        eP, eM = jnp.linalg.eigvalsh(P), jnp.linalg.eigvalsh(M)
        lam_hi = qmax * jnp.maximum(eP[-1], eM[-1])
        V_inf = 2.0 * th[3] ** 2 * r1 * eps0**2 * lam_hi / th[4]
        return {
            "K": K,
            "observer_gain": Lo,
            "e_bound": jnp.sqrt(V_inf / (qmin * eP[0])),
            "W": W,
            "M": M,
        }

    return f
