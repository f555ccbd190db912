"""Design by continuation in gamma: when the start gains do not certify at the target
gamma, :func:`continuation_design` walks gamma up from where they do, re-designing the
gains at each stage with the S-procedure LMI, to the target or the largest gamma it
certifies (with the reason it stopped).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np

from . import _cvx
from . import theorem1 as t1
from ._checks import positive_scalar
from ._errors import InfeasibleLMIError
from .certificates import (
    GainsCertificate,
    gain_blocks,
    sprocedure_matrix,
    verify_sprocedure,
)
from .design_sprocedure import (
    SProcedureDesign,
    _best_alpha,
    _bisect,
    _Feasibility,
    _GainStep,
    sprocedure_design,
)
from .model import formation_sup_norm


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
