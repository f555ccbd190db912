"""The S-procedure design: gains (c K, L) that minimise the certified ultimate bound of the
stacked error system (14)/(16), the Lipschitz term handled by per-follower S-procedure
multipliers as in :func:`formjax.gains_certificate`.

:func:`sprocedure_design` alternates two convex steps (the certificate with the gains
fixed, the gains with the Lyapunov matrix fixed) so that the certified bound never
increases; :func:`largest_sprocedure_gamma` bisects for the largest gamma at which the
alternation finds certified gains. Both are reached through :func:`formjax.design.design`.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import scipy.linalg
import scipy.optimize

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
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
