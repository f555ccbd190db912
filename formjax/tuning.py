"""Gradient-based tuning of the design scalars (c, kappa, p1) of Theorem 1 with optax.

The chain that is differentiated, end to end::

    (c, kappa, p1[, kappa1])
        -> Theorem 1 at a *design* gamma: LMIs (12)-(13) solved by Clarabel, K = -B^T W^{-1}
           (10) and L = p1 M^{-1} (B F)^T (11), differentiated by the implicit function
           theorem on the programs' optimality conditions
           (:func:`formjax.synthesis.differentiable_synthesis`)
        -> certified loss: Theorem 1's ultimate bound of ||e|| (``UltimateBound.e_bound``);
        -> empirical loss: the closed loop (1), (2), (5), (6) with (c, K, L) simulated at
           the *plant's* gamma over a fixed set of runs (common random numbers) by the
           batched engine (:class:`formjax.engine.BatchEngine`), a smooth surrogate of
           each run's tail-window maximum of ||e||, and a smooth statistic over runs.

c enters twice: in the dynamics (protocol (5), observer (6)) and in r2 of (13).
kappa and p1 act through the synthesis only (on K via r1 and (12), on L via (13)).

**Design gamma vs plant gamma.** For the paper's example (gamma = 0.03) the LMIs
(12)-(13) have no solution for any (kappa, p1) (see :func:`formjax.largest_certifiable_gamma`:
about 0.0104 at c = 6 with the paper's Q), so the gains cannot come from Theorem 1 at the
plant's gamma. The empirical mode therefore synthesises (K, L) at a separate, certifiable
``design_gamma`` (default 0.005) and simulates the plant at its own gamma; the synthesis
then is a smooth, low-dimensional parameterisation of the gains, and the certificate it
carries covers the plant only when ``plant_gamma <= design_gamma`` (a design certified
for a Lipschitz constant certifies every smaller one). In the certified mode the two are
the same and must be certifiable.

**What tuning can achieve on the example (measured, see ``formjax tune``).** At
gamma = 0.03 the simulated ultimate bound of every Theorem 1 design tried lies at about
0.0303 and moves by well under 1 % over c in [6, 24], gains K or L scaled by 3, and the
feasible (kappa, p1) region. A floor of about gamma is expected: phi(x_i) - phi(x_0)
enters the first state component, which B cannot reach directly, so the protocol can
only counter it through x2, and ||e|| stays of the order of
gamma ||sin(d_i1(t))|| whatever the gains. The empirical loss is therefore nearly flat
and tuning gains fractions of a percent there. The published gains (0.0353) lie 16 %
above that floor. The certified bound of Theorem 1 is far more sensitive (it drops by
20-30 % in a few steps), and its minimum over (c, kappa, p1) lies on the boundary of
the set where (13) is feasible, where the backtracking below holds the iterates.

**Soft tail maximum.** The ultimate bound of a run is ``max ||e(t_j)||`` over the
``n + 1`` grid points of the tail window (:mod:`formjax.metrics`). Its smooth surrogate
is the log-mean-exp at temperature T (computed inside the engine),

    soft_T = T log( (1 / (n + 1)) sum_j exp(||e(t_j)|| / T) ),

which satisfies ``mean_j ||e(t_j)|| <= soft_T <= max_j ||e(t_j)||`` and
``max - T log(n + 1) <= soft_T``, and tends to the hard maximum as T -> 0; its gradient is
the softmax-weighted average of the gradients of ``||e(t_j)||`` instead of the gradient
at the single arg-max (which jumps between grid points as the design moves). The default
``T = 1e-3`` (in units of ||e||) is about 3 % of the example's bound (~0.03); for the
example the surrogate lies 3-4 % below the hard maximum and the two give gradients of the
same sign and similar size (``formjax tune`` prints and stores the comparison).

**Statistic over runs.** ``"mean"`` or ``"cvar"`` (the mean of the worst
``ceil((1 - alpha) R)`` runs, conditional value at risk at level alpha); optionally plus
``energy_weight * mean(control energy)``. A failed run (non-finite, or beyond the
engine's divergence bound) makes the loss NaN, never averaged away; the tuner then
rejects the step.

**Constraints and coordinates.** The optimiser works in unconstrained coordinates
``z = (log(c - c_min), log kappa, log p1[, log kappa1])`` with ``c_min = 2 q_max / p0``
of Lemma 1, so ``c > c_min``, kappa > 0, p1 > 0 always hold. Each candidate step is
checked before it is accepted: Theorem 1 re-solved in NumPy with its independent
certificate (:func:`formjax.synthesize`; ``InfeasibleLMIError`` or a failed check means
reject), then a finite loss and gradient. A rejected step is halved (backtracking) up to
``max_backtracks`` times; it is never silently accepted. In the certified mode every
accepted iterate therefore carries a certificate that holds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from ._checks import positive_scalar
from ._errors import InfeasibleLMIError, OutOfRangeError
from .design import SProcedureDesign, sprocedure_design
from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .metrics import included_runs
from .montecarlo import study_columns
from .sampling import InitialConditions
from .synthesis import Theorem1Design, necessary_conditions
from .tuning_heldout import HeldOutResult as HeldOutResult
from .tuning_heldout import evaluate_designs as evaluate_designs
from .tuning_objectives import _MODES, _check_tuned, serving_step
from .tuning_objectives import DESIGN_NAMES as DESIGN_NAMES
from .tuning_objectives import RISK_STATISTICS as RISK_STATISTICS
from .tuning_objectives import CertifiedObjective as CertifiedObjective
from .tuning_objectives import DesignPoint as DesignPoint
from .tuning_objectives import EmpiricalObjective as EmpiricalObjective
from .tuning_objectives import GainScaleObjective as GainScaleObjective
from .tuning_objectives import check_differentiable as check_differentiable
from .tuning_objectives import check_risk as check_risk
from .tuning_objectives import finite_difference_gradient as finite_difference_gradient
from .tuning_objectives import initial_block as initial_block
from .tuning_objectives import risk_statistic as risk_statistic
from .tuning_objectives import surrogate_check as surrogate_check

__all__ = [
    "DESIGN_NAMES",
    "RISK_STATISTICS",
    "CertifiedObjective",
    "DesignPoint",
    "EmpiricalObjective",
    "GainScaleObjective",
    "HeldOutResult",
    "TuningResult",
    "evaluate_designs",
    "finite_difference_gradient",
    "risk_statistic",
    "surrogate_check",
    "tune",
    "tune_gains",
    "tune_sprocedure",
]

#: the largest Adam learning rate :func:`tune` accepts (a factor e^10 per step at most)
MAX_LEARNING_RATE = 10.0


# --------------------------------------------------------------------------------------
# coordinates
# --------------------------------------------------------------------------------------


def _to_z(point: DesignPoint, c_min: float, tuned) -> np.ndarray:
    vals = []
    for name in tuned:
        v = getattr(point, name)
        if name == "c":
            if not v > c_min:
                raise ValueError(
                    f"`c` = {v:g} must exceed Lemma 1's bound c_min = 2 q_max/p0 = {c_min:.5g}"
                )
            v = v - c_min
        vals.append(math.log(v))
    return np.array(vals, dtype=np.float64)


def _from_z(z, base: DesignPoint, c_min: float, tuned) -> DesignPoint:
    d = base.to_dict()
    for name, zi in zip(tuned, np.asarray(z, dtype=np.float64), strict=True):
        d[name] = float(np.exp(zi)) + (c_min if name == "c" else 0.0)
    return DesignPoint(**d)


def _grad_z(grad_x, point: DesignPoint, c_min: float, tuned) -> np.ndarray:
    """Chain rule to z: dx/dz = x (or x - c_min for c)."""
    g = np.asarray(grad_x, dtype=np.float64)
    out = []
    for name in tuned:
        i = DESIGN_NAMES.index(name)
        v = getattr(point, name) - (c_min if name == "c" else 0.0)
        out.append(g[i] * v)
    return np.array(out)


# --------------------------------------------------------------------------------------
# the tuning loop
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class TuningResult:
    """What :func:`tune` returns.

    Attributes:
        mode: ``"empirical"`` or ``"certified"``.
        history: one dict per step (step 0 is the initial design): loss, the design
            scalars, the certified bound (Theorem 1 at the design gamma, and whether it
            covers the plant), the empirical bound, certificate check, backtracks.
        initial, final, best: the initial, last accepted and lowest-loss design points.
        best_design: Theorem 1 solved at ``best`` with its certificate (NumPy).
        settings: the options used.
        stopped: why the loop ended (``"steps"`` or the reason of an early stop).
        wall_time: seconds.
    """

    mode: str
    history: list[dict]
    initial: DesignPoint
    final: DesignPoint
    best: DesignPoint
    best_design: Theorem1Design
    settings: dict
    stopped: str
    wall_time: float

    def columns(self) -> dict[str, list]:
        """The history as columns (for Parquet / pandas)."""
        keys = list(self.history[0])
        for h in self.history[1:]:
            keys += [k for k in h if k not in keys]
        return {k: [h.get(k) for h in self.history] for k in keys}

    @property
    def boundary_events(self) -> dict:
        """How often the feasibility boundary intervened: NaN implicit gradients, their
        finite-difference replacements, infeasible candidates and projected steps."""
        return dict(self.settings.get("boundary_events", {}))

    @property
    def losses(self) -> np.ndarray:
        return np.array([h["loss"] for h in self.history], dtype=np.float64)

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "history": self.history,
            "initial": self.initial.to_dict(),
            "final": self.final.to_dict(),
            "best": self.best.to_dict(),
            "best_design": self.best_design.to_dict(),
            "settings": self.settings,
            "stopped": self.stopped,
            "wall_time_s": self.wall_time,
        }

    def plot(self, **kw):
        """Loss and parameter paths, see :func:`formjax.plotting.plot_tuning_history`."""
        from .plotting.tuning import plot_tuning_history

        return plot_tuning_history(self, **kw)


def _study_settings(objective) -> dict:
    """The study an objective simulates, for the history's settings (JSON-ready)."""
    names = (
        "runs",
        "seed",
        "temperature",
        "statistic",
        "alpha",
        "threshold",
        "risk_temperature",
        "energy_weight",
        "effort_budget",
        "dt",
    )
    out = {k: getattr(objective, k) for k in names}
    unc = objective.uncertainty
    out["uncertainty"] = None if unc is None else unc.to_dict()
    g = objective.graphs
    out["random_graphs"] = None if g is None else repr(g)
    out["valid_runs"] = len(objective.valid)
    return out


def _over_budget(objective, aux) -> str | None:
    """The rejection reason when a candidate's mean control energy exceeds the budget."""
    budget = getattr(objective, "effort_budget", None)
    if budget is None:
        return None
    energy = float(np.asarray(aux["control_energy"]))
    if energy > budget:
        return f"effort: mean control energy {energy:.6g} above effort_budget = {budget:.6g}"
    return None


def _aux_floats(aux) -> dict:
    return {k: float(np.asarray(v)) for k, v in aux.items()}


def tune(
    objective: CertifiedObjective | EmpiricalObjective,
    x0: DesignPoint,
    *,
    steps: int = 20,
    tuned: Sequence[str] | str = ("c", "kappa", "p1"),
    optimizer=None,
    learning_rate: float = 0.1,
    grad_mode: str = "forward",
    max_backtracks: int = 8,
    max_stalls: int = 3,
    min_lmi_margin: float = 0.0,
    eval_runs: int = 0,
    eval_seed: int = 12345,
    certify_every: int = 0,
    callback: Callable[[dict], None] | None = None,
) -> TuningResult:
    """Minimise an objective over the design scalars with optax, keeping every iterate valid.

    Each step: gradient at the current design (forward or reverse mode), mapped to the
    unconstrained coordinates ``z`` (module docstring), one optax update, then the
    candidate is checked: Theorem 1 re-solved in NumPy with its independent certificate,
    the step still serving it (:func:`formjax.tuning_objectives.serving_step`: else the step
    is chosen again for the candidate and the engine recompiled), and a
    finite loss and gradient. A failing candidate is pulled back halfway towards the
    current design, up to ``max_backtracks`` times; if all fail the loop stops (it never
    accepts an unchecked design). The optimizer state advances only on acceptance; a
    pulled-back step also shrinks a trust factor applied to later steps (it recovers by
    1.5x per step up to 1), so an optimum on the boundary of the LMI-feasible set is
    approached without repeated rejections.

    Args:
        objective: a :class:`CertifiedObjective` or :class:`EmpiricalObjective`.
        x0: the initial design (must be feasible and certified at the design gamma).
        steps: number of optimiser steps (>= 0).
        tuned: which of ``c, kappa, p1, kappa1`` move (the others stay at x0's values).
        optimizer: an optax ``GradientTransformation`` (default ``optax.adam(learning_rate)``).
        learning_rate: Adam's step size in z (log-coordinates: ~10 % per step at 0.1).
        grad_mode: ``"forward"`` (jacfwd) or ``"reverse"`` (grad with checkpointing).
        max_backtracks: halvings of a rejected candidate within one step.
        max_stalls: the loop stops after this many steps whose candidates were all
            rejected (such a step keeps the design, is recorded with
            ``accepted=False``, resets the optimiser state and divides the trust factor
            that scales later steps by 16).
        min_lmi_margin: reject a candidate unless the largest eigenvalues of (12) and
            (13), recomputed in NumPy, are below ``-min_lmi_margin`` (default 0: the
            certificate alone). The certified optimum lies on the boundary of (13), so
            without a margin the tuned design is certified with a thin slack (about the
            solver's ``margin`` of 1e-6); a positive value keeps the iterates inside.
        eval_runs: if > 0, each accepted design's hard ultimate bound is also measured on
            this many runs (seed ``eval_seed``) at the plant's gamma (history
            ``empirical_bound``; the empirical objective reports its training runs' bound
            anyway).
        certify_every: when the plant's gamma exceeds the design gamma (Theorem 1 does not
            cover the plant), every ``certify_every``-th record also gets the S-procedure
            certificate of its gains at the plant's gamma on the nominal graph
            (:func:`formjax.gains_certificate`, a few SDPs); 0: none. A record says
            ``certified: True`` only with a certificate that holds for the plant.
        callback: called with each step's history record.

    Returns:
        A :class:`TuningResult`.

    Raises:
        InfeasibleLMIError: if x0 is not certified at the design gamma.
        OutOfRangeError: a ``learning_rate`` above :data:`MAX_LEARNING_RATE`.
        ValueError: on bad arguments (naming them).
    """
    import optax

    if not isinstance(objective, CertifiedObjective | EmpiricalObjective):
        raise TypeError(
            "`objective` must be a CertifiedObjective or an EmpiricalObjective, "
            f"got {type(objective).__name__}"
        )
    if not isinstance(x0, DesignPoint):
        raise TypeError(f"`x0` must be a DesignPoint, got {type(x0).__name__}")
    if not (isinstance(steps, int | np.integer) and steps >= 0):
        raise ValueError(f"`steps` must be an integer >= 0, got {steps!r}")
    if not (isinstance(max_backtracks, int | np.integer) and max_backtracks >= 0):
        raise ValueError(f"`max_backtracks` must be an integer >= 0, got {max_backtracks!r}")
    if not (isinstance(certify_every, int | np.integer) and certify_every >= 0):
        raise ValueError(f"`certify_every` must be an integer >= 0, got {certify_every!r}")
    if grad_mode not in _MODES:
        raise ValueError(f"`grad_mode` must be 'forward' or 'reverse', got {grad_mode!r}")
    tuned = _check_tuned(tuned)
    tuned_idx = tuple(sorted(DESIGN_NAMES.index(t) for t in tuned))
    learning_rate = positive_scalar("learning_rate", learning_rate)
    if learning_rate > MAX_LEARNING_RATE:
        raise OutOfRangeError(
            f"`learning_rate` = {learning_rate:g} is too large: a step moves each tuned scalar's "
            f"logarithm by about the learning rate, so it multiplies the scalar by up to "
            f"e^{learning_rate:g}; use at most {MAX_LEARNING_RATE:g} (0.1 is about 10 % per step)"
        )
    min_lmi_margin = positive_scalar("min_lmi_margin", min_lmi_margin, allow_zero=True)
    opt = optax.adam(learning_rate) if optimizer is None else optimizer
    c_min = objective.c_min
    z = _to_z(x0, c_min, tuned)
    t_start = time.perf_counter()

    try:
        objective.design(x0)
    except InfeasibleLMIError as exc:
        raise InfeasibleLMIError(
            f"the initial design {x0} is not certified by Theorem 1 at the design gamma "
            f"{objective.design_gamma:g}:\n{exc}"
        ) from None

    evaluator = None
    if eval_runs:
        evaluator = _Evaluator(objective, int(eval_runs), int(eval_seed))

    boundary = {"nan_gradient": 0, "fd_fallback": 0, "infeasible_candidates": 0, "projected": 0}

    def loss_at(x) -> float:
        try:
            return float(objective.value_and_grad(x, grad_mode, indices=tuned_idx)[0])
        except (InfeasibleLMIError, ValueError):
            return float("nan")

    def _feasible_side_gradient(x, f0, rel: float = 1e-4):
        """Central differences where both sides are feasible, else the feasible side."""
        g = np.full(4, np.nan)
        for i in tuned_idx:
            h = rel * abs(x[i])
            fp, fm = (loss_at(x + sgn * h * np.eye(4)[i]) for sgn in (1.0, -1.0))
            if np.isfinite(fp) and np.isfinite(fm):
                g[i] = (fp - fm) / (2 * h)
            elif np.isfinite(fp) or np.isfinite(fm):
                g[i] = (fp - f0) / h if np.isfinite(fp) else (f0 - fm) / h
        return g

    def boundary_normal(point: DesignPoint) -> np.ndarray:
        """Outward normal, in z, of the (13) boundary: grad of log of its necessary value."""

        def val(zz):
            p = _from_z(zz, point, c_min, tuned)
            sc = objective.scalars(p)
            return np.log(necessary_conditions(objective.system, sc, objective.lemma)[1].value)

        z0 = _to_z(point, c_min, tuned)
        h = 1e-6
        return np.array([(val(z0 + h * e) - val(z0 - h * e)) / (2 * h) for e in np.eye(z0.size)])

    def attempt(point: DesignPoint):
        """Check a candidate; return (record pieces) or a rejection reason."""
        try:
            des = objective.design(point)
        except InfeasibleLMIError as exc:
            return None, "LMI: " + str(exc).splitlines()[0][:160]
        if not des.certificate.ok:  # synthesize raises first; kept as a second guard
            return None, f"certificate failed: {des.certificate.failures()}"
        worst = max(des.certificate.lmi12_max_eig, des.certificate.lmi13_max_eig)
        if not worst < -min_lmi_margin:
            return None, f"LMI slack {-worst:.3g} below min_lmi_margin = {min_lmi_margin:g}"
        recompiled = False
        if isinstance(objective, EmpiricalObjective):
            recompiled = objective.ensure_dt(
                objective.params(point.as_array(), des.K, des.observer_gain)
            )
        loss, grad, aux = objective.value_and_grad(point.as_array(), grad_mode, indices=tuned_idx)
        loss, grad = float(loss), np.asarray(grad, dtype=np.float64)
        if np.isfinite(loss) and not np.all(np.isfinite(grad[list(tuned_idx)])):
            # the implicit derivative does not exist here (an LMI at the edge of
            # feasibility): finite differences of the loss on the feasible side instead
            boundary["nan_gradient"] += 1
            grad = _feasible_side_gradient(point.as_array(), loss)
            boundary["fd_fallback"] += int(np.all(np.isfinite(grad[list(tuned_idx)])))
        if not (np.isfinite(loss) and np.all(np.isfinite(grad[list(tuned_idx)]))):
            return None, f"non-finite loss or gradient (loss = {loss}, failed runs = " + (
                f"{int(aux['failed'])})" if "failed" in aux else "n/a)"
            )
        why = _over_budget(objective, aux)
        if why:
            return None, why
        return (des, loss, grad, _aux_floats(aux), recompiled), None

    def record(step, point, des, loss, grad, aux, backtracks, recompiled, accepted=True):
        covers = objective.plant_gamma <= objective.design_gamma * (1 + 1e-12)
        rec = {
            "step": int(step),
            "loss": loss,
            **point.to_dict(),
            **{
                f"grad_{k}": float(g) if np.isfinite(g) else None
                for k, g in zip(DESIGN_NAMES, grad, strict=True)
            },
            "design_gamma": objective.design_gamma,
            "plant_gamma": objective.plant_gamma,
            "design_certified_bound": float(des.bound.e_bound),
            "certified_bound": float(des.bound.e_bound) if covers else None,
            # Theorem 1 on the nominal graph; it covers the plant only at plant <= design gamma
            "certified": bool(covers and des.certificate.ok),
            "certified_by": "theorem1" if covers and des.certificate.ok else None,
            "certificate_ok": bool(des.certificate.ok),
            "lmi12_max_eig": float(des.certificate.lmi12_max_eig),
            "lmi13_max_eig": float(des.certificate.lmi13_max_eig),
            "K": np.asarray(des.K).ravel().tolist(),
            "observer_gain": np.asarray(des.observer_gain).ravel().tolist(),
            "backtracks": int(backtracks),
            "recompiled": bool(recompiled),
            "accepted": bool(accepted),
        }
        for k, v in aux.items():
            if k != "loss":
                rec[k] = v
        if not covers and certify_every and step % int(certify_every) == 0:
            from .certificates import gains_certificate

            gc = gains_certificate(
                objective.system,
                point.c,
                des.K,
                des.observer_gain,
                gamma=objective.plant_gamma,
            )
            rec["sprocedure_certified"] = bool(gc.ok)
            rec["sprocedure_bound"] = float(gc.e_bound) if gc.ok else None
            if gc.ok:
                rec["certified"], rec["certified_by"] = True, "s-procedure"
                rec["certified_bound"] = float(gc.e_bound)
        rec["empirical_bound"] = aux.get("hard_bound_mean")
        if evaluator is not None:
            rec["empirical_bound"] = evaluator(point, des)
        rec["time_s"] = time.perf_counter() - t_start
        return rec

    first, why = attempt(x0)
    if first is None:
        raise InfeasibleLMIError(f"the initial design {x0} cannot be evaluated: {why}")
    des, loss, grad, aux, recompiled = first
    history = [record(0, x0, des, loss, grad, aux, 0, recompiled)]
    if callback is not None:
        callback(history[-1])
    opt_state = opt.init(jnp.asarray(z))
    point, best, best_loss, best_des = x0, x0, loss, des
    stopped, trust, stalls = "steps", 1.0, 0
    for step in range(1, int(steps) + 1):
        gz = jnp.asarray(_grad_z(grad, point, c_min, tuned))
        updates, new_state = opt.update(gz, opt_state, jnp.asarray(z))
        updates = np.asarray(updates, dtype=np.float64)
        scale, reasons = trust, []
        res, projected = None, False
        for direction in ("gradient", "projected"):
            if direction == "projected":
                if not any(r.startswith("LMI") for r in reasons):
                    break
                # projected step: drop the component of the update that leaves the set
                # where (13) can hold, and lean slightly inwards
                nrm = boundary_normal(point)
                nn = float(nrm @ nrm)
                if not (np.isfinite(nn) and nn > 0):
                    break
                updates = updates - max(0.0, float(updates @ nrm)) / nn * nrm
                updates = updates - 0.05 * np.linalg.norm(updates) * nrm / np.sqrt(nn)
                scale, projected = trust, True
            for n_back in range(int(max_backtracks) + 1):  # noqa: B007 (used after the loop)
                cand_z = z + scale * updates
                with np.errstate(over="ignore", invalid="ignore"):
                    overflow = not np.all(np.isfinite(np.exp(cand_z)))
                if overflow:  # a custom optimizer's step beyond the floating-point range
                    res, why = (
                        None,
                        (
                            f"the step overflows the design scalars (z = {np.round(cand_z, 3)}, "
                            "the log of each scalar): the optimizer's steps are far too large"
                        ),
                    )
                else:
                    res, why = attempt(_from_z(cand_z, point, c_min, tuned))
                if res is not None:
                    cand = _from_z(cand_z, point, c_min, tuned)
                    break
                reasons.append(why)
                boundary["infeasible_candidates"] += int(why.startswith("LMI"))
                scale *= 0.5
            if res is not None:
                boundary["projected"] += int(projected)
                break
        if res is None:
            # every pulled-back candidate failed: the design stays where it is (recorded
            # as a rejected step), the optimiser restarts with a 16x smaller trust factor
            stalls += 1
            rec = dict(history[-1], step=step, accepted=False, backtracks=int(max_backtracks))
            rec["rejections"] = reasons
            rec["time_s"] = time.perf_counter() - t_start
            history.append(rec)
            if callback is not None:
                callback(rec)
            if stalls >= max_stalls:
                stopped = (
                    f"step {step}: {stalls} steps without an acceptable design after "
                    f"{max_backtracks} backtracks each (last reason: {reasons[-1]})"
                )
                break
            trust /= 16.0
            opt_state = opt.init(jnp.asarray(z))
            continue
        des, loss, grad, aux, recompiled = res
        z, opt_state, point = cand_z, new_state, cand
        # a pulled-back step shrinks the trust factor, which then recovers by 1.5x a step
        trust = min(1.0, 1.5 * scale)
        rec = record(step, point, des, loss, grad, aux, n_back, recompiled)
        rec["step_scale"] = scale
        rec["projected_step"] = projected
        if reasons:
            rec["rejections"] = reasons
        history.append(rec)
        if callback is not None:
            callback(rec)
        if loss < best_loss:
            best, best_loss, best_des = point, loss, des
    settings = {
        "mode": objective.mode,
        "tuned": list(tuned),
        "steps": int(steps),
        "learning_rate": learning_rate,
        "optimizer": "adam" if optimizer is None else repr(optimizer),
        "grad_mode": grad_mode,
        "max_backtracks": int(max_backtracks),
        "max_stalls": int(max_stalls),
        "min_lmi_margin": min_lmi_margin,
        "design_gamma": objective.design_gamma,
        "plant_gamma": objective.plant_gamma,
        "c_min": c_min,
        "q_choice": objective.lemma.choice,
        "eps0": objective.eps0,
        "coordinates": "z = (log(c - c_min), log kappa, log p1, log kappa1)",
        "boundary_events": dict(boundary),
    }
    if isinstance(objective, EmpiricalObjective):
        settings.update(_study_settings(objective))
        window = objective.base_options
        settings.update(horizon=window.horizon, tail=window.tail)
        settings["recompilations"] = objective.recompilations
    wall = time.perf_counter() - t_start
    # mode, history, initial, final, best, best_design, settings, stopped, wall_time
    return TuningResult(objective.mode, history, x0, point, best, best_des, settings, stopped, wall)


class _Evaluator:
    """Hard ultimate bound (mean over runs) of a design at the plant's gamma.

    The runs go through the one Monte Carlo loop (:func:`formjax.montecarlo.study_columns`);
    the step is chosen again only when a design makes it fail its rule (:func:`serving_step`).
    """

    def __init__(self, objective, runs, seed):
        self.objective = objective
        self.system = objective.system
        self.initial = getattr(objective, "initial", InitialConditions())
        self.options = getattr(objective, "base_options", EngineOptions())
        self.runs, self.seed = runs, seed
        self.step = None

    def __call__(self, point, des) -> float:
        p = self.system.make_params(
            point.c, des.K, des.observer_gain, gamma=self.objective.plant_gamma
        )
        o = dataclasses.replace(self.options, soft_temperature=None, checkpoint=False)
        self.step = serving_step(self.system, p, o, self.step, initial=self.initial)
        cols = study_columns(
            self.system,
            p,
            runs=self.runs,
            seed=self.seed,
            initial=self.initial,
            options=self.step,
        )
        ub, failed = cols["ultimate_bound"], ~included_runs(cols)  # failed or growing
        return float(np.mean(ub)) if not failed.any() else float("nan")


def tune_sprocedure(
    system: FormationSystem,
    start: Params,
    *,
    gamma: float | None = None,
    iterations: int = 8,
    **kw,
) -> SProcedureDesign:
    """Certified tuning with the S-procedure certificate: (c K, L) minimising its bound.

    The certificate of :func:`formjax.gains_certificate` is not a smooth function of the
    gains (an SDP's optimal value), so instead of gradient steps this runs the alternating
    LMIs of :func:`formjax.design.sprocedure_design` from the gains in ``start`` (e.g. the
    published ones); every accepted iterate carries a certificate re-checked in NumPy.
    """
    if not isinstance(start, Params):
        raise TypeError(f"`start` must be Params (c, K, observer_gain), got {type(start).__name__}")
    return sprocedure_design(
        system,
        float(start.c),
        start.K,
        start.observer_gain,
        gamma=gamma,
        iterations=iterations,
        **kw,
    )


def tune_gains(
    objective: GainScaleObjective,
    x0: Sequence[float],
    *,
    steps: int = 20,
    learning_rate: float = 0.05,
    grad_mode: str = "forward",
    max_backtracks: int = 6,
    certify_every: int = 1,
    callback: Callable[[dict], None] | None = None,
) -> dict:
    """Adam on ``log x`` for a :class:`GainScaleObjective` (c and the observer scale).

    A candidate is accepted when its loss and gradient are finite and its mean control
    energy is within the objective's ``effort_budget``. A candidate over the budget is
    first projected onto the budget's tangent (the energy's gradient, forward mode),
    leaning slightly inwards; any other failure halves the step, up to ``max_backtracks``
    times; if none passes the design stays and the loop stops. Every
    ``certify_every``-th accepted iterate (and the best) gets the S-procedure certificate
    on the nominal graph at the plant's gamma; a record says ``certified: True`` only when
    that certificate was computed and holds (``None``: not checked).

    Returns:
        ``{"history", "best", "best_certificate", "settings", "stopped", "wall_time_s"}``
        (``best`` the lowest-loss accepted x).
    """
    import optax

    if not isinstance(objective, GainScaleObjective):
        raise TypeError(f"`objective` must be a GainScaleObjective, got {type(objective).__name__}")
    if not (isinstance(steps, int | np.integer) and steps >= 0):
        raise ValueError(f"`steps` must be an integer >= 0, got {steps!r}")
    if not (isinstance(certify_every, int | np.integer) and certify_every >= 0):
        raise ValueError(f"`certify_every` must be an integer >= 0, got {certify_every!r}")
    learning_rate = positive_scalar("learning_rate", learning_rate)
    x = np.asarray(x0, dtype=np.float64)
    if x.shape != (2,) or not np.all(x > 0):
        raise ValueError(f"`x0` must be (c, observer_scale) with both > 0, got {x0!r}")
    t0 = time.perf_counter()
    opt = optax.adam(learning_rate)

    def attempt(xc):
        loss, grad, aux = objective.value_and_grad(xc, grad_mode)
        loss, grad = float(loss), np.asarray(grad, dtype=np.float64)
        g_energy = np.asarray(aux.pop("grad_control_energy", np.full(2, np.nan)), np.float64)
        if not (np.isfinite(loss) and np.all(np.isfinite(grad))):
            return None, f"non-finite loss or gradient (failed runs {int(aux['failed'])})"
        why = _over_budget(objective, aux)
        if why:
            return None, why
        return (loss, grad, _aux_floats(aux), g_energy), None

    def certificate(xc, i_accepted):
        if certify_every == 0 or i_accepted % certify_every:
            return None
        return objective.certify(xc)

    def record(step, xc, loss, grad, aux, backtracks, cert):
        rec = {
            "step": int(step),
            "loss": loss,
            "c": float(xc[0]),
            "observer_scale": float(xc[1]),
            "grad_c": float(grad[0]),
            "grad_observer_scale": float(grad[1]),
            "backtracks": int(backtracks),
            "accepted": True,
            "certified": None if cert is None else bool(cert.ok),
            "certified_by": "s-procedure" if cert is not None and cert.ok else None,
            "certified_bound": float(cert.e_bound) if cert is not None and cert.ok else None,
            **{k: v for k, v in aux.items() if k != "loss"},
        }
        rec["time_s"] = time.perf_counter() - t0
        if callback is not None:
            callback(rec)
        return rec

    first, why = attempt(x)
    if first is None:
        raise ValueError(f"the initial gains x0 = {x.tolist()} cannot be evaluated: {why}")
    loss, grad, aux, g_energy = first
    history = [record(0, x, loss, grad, aux, 0, certificate(x, 0))]
    z = np.log(x)
    state = opt.init(jnp.asarray(z))
    best, best_loss, n_acc, stopped = x.copy(), loss, 1, "steps"
    for step in range(1, int(steps) + 1):
        upd, new_state = opt.update(jnp.asarray(grad * x), state, jnp.asarray(z))
        upd = np.asarray(upd, dtype=np.float64)
        res, reasons, scale, projected = None, [], 1.0, False
        for n_back in range(int(max_backtracks) + 1):  # noqa: B007 (used after the loop)
            cand = np.exp(z + scale * upd)
            res, why = attempt(cand)
            if res is not None:
                break
            reasons.append(why)
            gz = g_energy * x  # the energy's gradient in z
            nn = float(gz @ gz)
            if why.startswith("effort") and not projected and np.isfinite(nn) and nn > 0:
                # project the step onto the budget's tangent, leaning slightly inwards
                upd = upd - max(0.0, float(gz @ upd)) / nn * gz
                upd = upd - 0.05 * np.linalg.norm(upd) * gz / np.sqrt(nn)
                projected = True
                continue
            scale *= 0.5
        if res is None:
            stopped = f"step {step}: no candidate passed {max_backtracks} halvings ({why})"
            break
        loss, grad, aux, g_energy = res
        z, state, x = z + scale * upd, new_state, cand
        history.append(record(step, x, loss, grad, aux, n_back, certificate(x, n_acc)))
        history[-1]["projected_step"] = projected
        if reasons:
            history[-1]["rejections"] = reasons
        n_acc += 1
        if loss < best_loss:
            best, best_loss = x.copy(), loss
    best_cert = objective.certify(best)
    settings = {
        "mode": objective.mode,
        "tuned": list(objective.names),
        "steps": int(steps),
        "learning_rate": learning_rate,
        "grad_mode": grad_mode,
        "plant_gamma": objective.plant_gamma,
        "K0": objective.K0.tolist(),
        "L0": objective.L0.tolist(),
        "coordinates": "z = (log c, log observer_scale)",
        **_study_settings(objective),
    }
    return {
        "history": history,
        "best": {"c": float(best[0]), "observer_scale": float(best[1])},
        "best_certified": bool(best_cert.ok),
        "best_certified_bound": float(best_cert.e_bound) if best_cert.ok else None,
        "best_certificate": best_cert,
        "settings": settings,
        "stopped": stopped,
        "wall_time_s": time.perf_counter() - t0,
    }
