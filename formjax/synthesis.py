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

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
from ._errors import InfeasibleLMIError
from .graph import Lemma1, lemma1, optimized_q
from .model import formation_sup_norm
from .synthesis_checks import Certificate as Certificate
from .synthesis_checks import NecessaryCondition as NecessaryCondition
from .synthesis_checks import UltimateBound as UltimateBound
from .synthesis_checks import _plant
from .synthesis_checks import check_certificate as check_certificate
from .synthesis_checks import closed_loop_abscissae as closed_loop_abscissae
from .synthesis_checks import necessary_conditions as necessary_conditions
from .synthesis_checks import ultimate_bound as ultimate_bound
from .synthesis_lmis import _SOLVED as _SOLVED
from .synthesis_lmis import _affine_in_p1, _margin_programs, _sym
from .synthesis_lmis import _programs as _programs
from .synthesis_lmis import affine_terms as affine_terms
from .synthesis_lmis import lmi12_matrix as lmi12_matrix
from .synthesis_lmis import lmi13_matrix as lmi13_matrix
from .theorem1 import Theorem1Scalars, theorem1_scalars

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

_OBJECTIVE = "(12): min -logdet(-LMI12) - logdet W; (13): min -logdet(-LMI13) - logdet M + tr(M)/r2"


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


# --------------------------------------------------------------------------------------
# the design
# --------------------------------------------------------------------------------------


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
        q: ``"paper"``, ``"lemma"``, ``"optimized"`` or a :class:`~formjax.graph.Lemma1`.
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
