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

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import positive_scalar
from ._errors import InfeasibleLMIError, OutOfRangeError, saturation_refusal
from .design import SProcedureDesign, sprocedure_design
from .dynamics import FormationSystem, Params
from .engine import BatchEngine, EngineOptions, flatten_state, rk4_stability_limit
from .graph import Lemma1
from .metrics import included_runs
from .model import formation_sup_norm
from .montecarlo import study_columns
from .sampling import GRAPH_STREAM, InitialConditions, _start, run_key, sample_run
from .simulate import check_params
from .synthesis import Theorem1Design, _lemma, necessary_conditions, synthesize
from .synthesis_autodiff import differentiable_synthesis
from .theorem1 import theorem1_scalars
from .uncertainty import Uncertainty, _chunk_fn, resolve_options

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

#: the design scalars, in the order of the physical vector ``x``
DESIGN_NAMES = ("c", "kappa", "p1", "kappa1")
#: the largest Adam learning rate :func:`tune` accepts (a factor e^10 per step at most)
MAX_LEARNING_RATE = 10.0
_MODES = ("forward", "reverse")
#: the risk statistics over runs of :class:`EmpiricalObjective` (see :func:`risk_statistic`)
RISK_STATISTICS = ("mean", "cvar", "exceedance")


@dataclasses.dataclass(frozen=True)
class DesignPoint:
    """The scalars of Theorem 1 that the tuner moves.

    Attributes:
        c: coupling gain of (5) (must exceed ``c_min = 2 q_max / p0``, Lemma 1).
        kappa: Young's-inequality weight of Theorem 1 (> 0).
        p1: observer scale of (11) (> 0).
        kappa1: margin of ``V'`` in (12)-(13) (> 0).
    """

    c: float
    kappa: float
    p1: float
    kappa1: float

    def __post_init__(self):
        for name in DESIGN_NAMES:
            positive_scalar(name, getattr(self, name))

    def as_array(self) -> np.ndarray:
        """``x = [c, kappa, p1, kappa1]`` (float64)."""
        return np.array([getattr(self, k) for k in DESIGN_NAMES], dtype=np.float64)

    @classmethod
    def from_array(cls, x) -> DesignPoint:
        x = np.asarray(x, dtype=np.float64)
        return cls(*(float(v) for v in x))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _check_tuned(tuned: Sequence[str]) -> tuple[str, ...]:
    if isinstance(tuned, str):
        tuned = tuple(t.strip() for t in tuned.split(",") if t.strip())
    tuned = tuple(tuned)
    bad = [t for t in tuned if t not in DESIGN_NAMES]
    if bad or not tuned or len(set(tuned)) != len(tuned):
        raise ValueError(
            f"`tuned` must be a non-empty list of distinct names from {DESIGN_NAMES}, got {tuned!r}"
        )
    return tuned


# --------------------------------------------------------------------------------------
# objectives
# --------------------------------------------------------------------------------------


class _Chain:
    """Shared part of both objectives: Theorem 1 as a JAX function of ``x``."""

    def __init__(self, system, *, design_gamma, q, eps0):
        if not isinstance(system, FormationSystem):
            raise TypeError(f"`system` must be a FormationSystem, got {type(system).__name__}")
        self.system = system
        self.lemma: Lemma1 = _lemma(system, q)
        self.design_gamma = positive_scalar("design_gamma", design_gamma)
        self.eps0 = formation_sup_norm(system.formation) if eps0 is None else float(eps0)
        self._synth = differentiable_synthesis(system, q=self.lemma, eps0=self.eps0)

    @property
    def c_min(self) -> float:
        """``2 q_max / p0`` of Lemma 1 (the proof of Theorem 1 needs c >= it)."""
        return float(self.lemma.c_min)

    def gains(self, x):
        """``(K, observer_gain, e_bound)`` of Theorem 1 at ``x = [c, kappa, p1, kappa1]``."""
        x = jnp.asarray(x)
        th = jnp.stack([x[0], x[1], x[2], jnp.asarray(self.design_gamma, x.dtype), x[3]])
        out = self._synth(th)
        return out["K"], out["observer_gain"], out["e_bound"]

    def _scalar_kw(self, point: DesignPoint) -> dict:
        return dict(
            c=point.c, kappa=point.kappa, p1=point.p1, gamma=self.design_gamma, kappa1=point.kappa1
        )

    def scalars(self, point: DesignPoint):
        """Theorem 1's scalars (r1, r2, r3, ...) at ``point`` and the design gamma."""
        return theorem1_scalars(self.system, self.lemma, **self._scalar_kw(point))

    def design(self, point: DesignPoint) -> Theorem1Design:
        """Theorem 1 solved in NumPy with its independent certificate (raises if none)."""
        if not point.c >= self.c_min:
            raise InfeasibleLMIError(
                f"c = {point.c:g} is below Lemma 1's bound c_min = 2 q_max/p0 = {self.c_min:.5g}"
            )
        return synthesize(
            self.system,
            **self._scalar_kw(point),
            q=self.lemma,
            eps0=self.eps0,
        )


class CertifiedObjective(_Chain):
    """Theorem 1's certified ultimate bound ``limsup ||e|| <= e_bound`` as a loss.

    ``loss(x) = e_bound(c, kappa, p1, kappa1)`` at ``gamma`` (the plant's and the design's),
    where the LMIs (12)-(13) are feasible; NaN where they are not.

    Args:
        system: the FormationSystem.
        gamma: the Lipschitz constant (must be certifiable, see
            :func:`formjax.largest_certifiable_gamma`); default the model's.
        q: Lemma 1's Q (``"paper"``, ``"lemma"``, ``"optimized"`` or a Lemma1).
        eps0: ``sup ||d(t)||``; default from the formation.
    """

    mode = "certified"

    def __init__(self, system, *, gamma=None, q="paper", eps0=None):
        gamma = float(system.model.gamma) if gamma is None else gamma
        super().__init__(system, design_gamma=gamma, q=q, eps0=eps0)
        self.plant_gamma = self.design_gamma
        self._fns: dict[str, Callable] = {}

    def loss_and_aux(self, x, Y0=None):
        """``(loss, aux)`` at the physical point x (``Y0`` is ignored)."""
        _, _, e_bound = self.gains(x)
        return e_bound, {"loss": e_bound, "design_bound": e_bound}

    def value_and_grad(self, x, mode: str = "forward", Y0=None, indices=None):
        """``(loss, grad, aux)`` at the physical point x (jitted; forward or reverse mode).

        ``indices`` (forward mode) restricts the tangents to those entries of x; the
        other gradient entries are NaN. ``Y0`` is ignored.
        """
        return _value_and_grad(self, x, mode, None, indices)


def _smooth_cvar(b, alpha: float, T):
    """Rockafellar-Uryasev CVaR with the hinge smoothed by a softplus at temperature T.

    ``min_t t + mean_r T softplus((b_r - t) / T) / (1 - alpha)``; the minimiser solves
    ``mean_r sigmoid((b_r - t) / T) = 1 - alpha`` (monotone in t, bisection on the
    stopped values). By the envelope theorem the derivative at the minimiser is the
    partial one, so t carries no gradient.
    """
    bs = jax.lax.stop_gradient(b)
    target = 1.0 - alpha

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        above = jnp.mean(jax.nn.sigmoid((bs - mid) / T)) > target
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    span = 50.0 * T
    lo, hi = jax.lax.fori_loop(0, 200, body, (jnp.min(bs) - span, jnp.max(bs) + span))
    t = jax.lax.stop_gradient(0.5 * (lo + hi))
    return t + jnp.mean(T * jax.nn.softplus((b - t) / T)) / (1.0 - alpha)


def risk_statistic(
    b,
    statistic: str,
    *,
    alpha: float = 0.95,
    threshold: float | None = None,
    temperature: float = 1e-3,
):
    """A smooth risk statistic of per-run values ``b`` (shape (R,); traceable).

    * ``"mean"``: ``(1/R) sum_r b_r``;
    * ``"cvar"``: smooth CVaR_alpha, ``min_t t + (1/((1 - alpha) R)) sum_r
      T softplus((b_r - t)/T)`` (the Rockafellar-Uryasev form with the hinge
      ``max(b - t, 0)`` smoothed); it lies in ``[CVaR, CVaR + T log 2 / (1 - alpha)]`` and
      with ``temperature = 0`` it is the mean of the worst ``ceil((1 - alpha) R)`` values;
    * ``"exceedance"``: the smoothed probability of ``b > threshold``,
      ``(1/R) sum_r sigmoid((b_r - threshold)/T)`` (``temperature = 0``: the fraction).

    Args:
        b: per-run values (e.g. the soft tail maxima of ||e||).
        statistic: one of :data:`RISK_STATISTICS`.
        alpha: CVaR level in (0, 1). threshold: exceedance threshold (>= 0).
        temperature: T of the smoothing (units of b; >= 0).

    Example:
        >>> import jax.numpy as jnp
        >>> float(risk_statistic(jnp.arange(10.0), "cvar", alpha=0.7, temperature=0.0))
        8.0
    """
    b = jnp.asarray(b)
    T = temperature  # a number, or traced (then > 0: the smoothed forms)
    exact = isinstance(T, int | float | np.floating) and float(T) == 0.0
    if statistic == "mean":
        return jnp.mean(b)
    if statistic == "cvar":
        if exact:
            k = max(1, math.ceil((1.0 - alpha) * b.shape[0] - 1e-9))
            return jnp.mean(jnp.sort(b)[-k:])
        return _smooth_cvar(b, float(alpha), T)
    if statistic == "exceedance":
        if exact:
            return jnp.mean((b > threshold).astype(b.dtype))
        return jnp.mean(jax.nn.sigmoid((b - threshold) / T))
    raise ValueError(f"`statistic` must be one of {RISK_STATISTICS}, got {statistic!r}")


def check_risk(statistic, alpha, threshold, effort_weight, effort_budget=None) -> None:
    """One-line ValueErrors for the risk options (before anything is computed)."""
    if statistic not in RISK_STATISTICS:
        raise ValueError(f"`statistic` must be one of {RISK_STATISTICS}, got {statistic!r}")
    if isinstance(alpha, bool) or not isinstance(alpha, int | float | np.floating):
        raise ValueError(f"`alpha` must be a number in (0, 1), got {alpha!r}")
    if not 0.0 < float(alpha) < 1.0:
        raise ValueError(f"`alpha` must lie in (0, 1), got {alpha!r}")
    if statistic == "exceedance":
        if threshold is None:
            raise ValueError("`threshold` is required with statistic='exceedance'")
    if threshold is not None:
        positive_scalar("threshold", threshold, allow_zero=True)
    positive_scalar("energy_weight", effort_weight, allow_zero=True)
    if effort_budget is not None:
        positive_scalar("effort_budget", effort_budget)


def check_differentiable(uncertainty) -> None:
    """Refuse an uncertainty model the pathwise gradient cannot go through (one line).

    The uncertain kernel is differentiable in the design along each fixed realisation:
    link chains, graphs, weights, plant draws and Brownian paths do not depend on the
    gains. Saturation is the exception where it binds: ``clip(u)`` has derivative 0
    there, so the gradient ignores how the design moves the time an input spends at the
    limit, and central differences straddle the kink; the tuner refuses it.
    """
    if uncertainty is None:
        return
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(
            f"`uncertainty` must be a formjax.Uncertainty or None, got {type(uncertainty).__name__}"
        )
    if math.isfinite(uncertainty.u_max):
        raise ValueError(saturation_refusal(uncertainty.u_max))


class _Study:
    """The runs a risk objective simulates: the study's distribution, fixed keys (CRN).

    Without an :class:`~formjax.Uncertainty` and per-run graphs the runs go through the
    static :class:`~formjax.engine.BatchEngine` on initial states drawn once; otherwise
    through the uncertain kernel (:mod:`formjax.uncertainty`), whose every random
    quantity of run i comes from ``fold_in``-derived keys of ``seed`` and i, so the same
    realisations are simulated at every design (the gradient is pathwise).
    """

    def _init_study(
        self,
        system,
        *,
        runs,
        seed,
        initial,
        uncertainty,
        options,
        temperature,
        statistic,
        alpha,
        threshold,
        risk_temperature,
        energy_weight,
        effort_budget,
    ):
        if not (isinstance(runs, int | np.integer) and runs >= 1):
            raise ValueError(f"`runs` must be an integer >= 1, got {runs!r}")
        check_risk(statistic, alpha, threshold, energy_weight, effort_budget)
        check_differentiable(uncertainty)
        self.energy_weight = positive_scalar("energy_weight", energy_weight, allow_zero=True)
        self.effort_budget = None if effort_budget is None else float(effort_budget)
        self.temperature = positive_scalar("temperature", temperature)
        self.risk_temperature = (
            self.temperature
            if risk_temperature is None
            else positive_scalar("risk_temperature", risk_temperature, allow_zero=True)
        )
        self.runs, self.seed = int(runs), int(seed)
        self.statistic, self.alpha = statistic, float(alpha)
        self.threshold = None if threshold is None else float(threshold)
        self.initial = InitialConditions() if initial is None else initial
        self.uncertainty = uncertainty
        self.graphs = getattr(self.initial, "graphs", None)
        self.uncertain = uncertainty is not None or self.graphs is not None
        base = _stability_rule(EngineOptions() if options is None else options)
        if self.uncertain:
            base = dataclasses.replace(base, integrator="rk4", check_dt=False)
        self.base_options = dataclasses.replace(
            base, soft_temperature=self.temperature, record_error_norm=False
        )
        self.Y0 = initial_block(system, self.initial, self.seed, self.runs)
        self.valid = self._valid_runs(system)
        # the uncertainty's numbers (they need only the plant's gamma), concrete
        stand_in = Params(None, None, None, self.plant_gamma, None, None)
        self._values = jax.tree_util.tree_map(np.asarray, self._unc.values(stand_in))
        self.dt: float | None = base.dt
        self._engines: dict = {}
        self._fns: dict[str, Callable] = {}
        self.recompilations = 0

    def _valid_runs(self, system) -> np.ndarray:
        """Indices of the runs whose graph satisfies Assumption 4 (all without graphs)."""
        if self.graphs is None:
            return np.arange(self.runs)
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), GRAPH_STREAM)
        from .sampling import _run_ids

        ids = _run_ids(_start(0), self.runs)
        ok = jax.vmap(lambda r: self.graphs.sample(run_key(key, r))[1])(ids)
        idx = np.flatnonzero(np.asarray(ok))
        if idx.size == 0:
            raise ValueError("no training run has a graph with a spanning tree (Assumption 4)")
        return idx

    @property
    def _unc(self) -> Uncertainty:
        return Uncertainty() if self.uncertainty is None else self.uncertainty

    def stability_limit(self, params: Params) -> float:
        """RK4 stability limit of the loop (with per-run graphs: also the complete digraph)."""
        h = rk4_stability_limit(self.system, params)
        unc = self._unc
        w_hi = 1.0 if unc.edge_weights is None else unc.edge_weights[1]
        if self.graphs is not None or w_hi > 1.0:
            N = self.system.n_followers
            full = w_hi * (1.0 - np.eye(N + 1))
            full[0] = 0.0
            h = min(h, rk4_stability_limit(self.system, params._replace(graph=full)))
        return h

    def ensure_dt(self, params: Params) -> bool:
        """Make the fixed step stable for ``params`` (concrete); True if it had to change.

        The step is static (part of the compiled program). It is chosen for the first
        design seen and re-chosen (which recompiles) only when a later design's RK4
        stability limit falls below it (a stiffer closed loop, e.g. a larger c or K).
        """
        params = jax.tree_util.tree_map(np.asarray, params)
        o = self.base_options
        if self.dt is not None and self.dt <= o.safety * self.stability_limit(params):
            return False
        free = dataclasses.replace(o, dt=None)
        if self.uncertain:
            self.dt = resolve_options(free, self.system, params, self._unc, initial=self.initial).dt
        else:
            self.dt = free.resolve(self.system, params).dt
        self._engines.clear()
        self._fns.clear()
        self.recompilations += 1
        return True

    def engine(self, checkpoint: bool = False) -> BatchEngine:
        if self.dt is None:
            raise RuntimeError("call ensure_dt(params) before using the engine")
        if checkpoint not in self._engines:
            opts = dataclasses.replace(self.base_options, dt=self.dt, checkpoint=checkpoint)
            self._engines[checkpoint] = BatchEngine(self.system, opts)
        return self._engines[checkpoint]

    def _uncertain_fn(self, checkpoint: bool = False):
        key = ("uncertain", bool(checkpoint))
        if key not in self._engines:
            if self.dt is None:
                raise RuntimeError("call ensure_dt(params) before using the engine")
            opts = dataclasses.replace(self.base_options, dt=self.dt, checkpoint=bool(checkpoint))
            fn = _chunk_fn(self.system, opts, self.initial, self._unc, self.runs)
            self._engines[key] = (fn, self._values)
        return self._engines[key]

    def simulate(self, params: Params, Y0=None, checkpoint: bool = False):
        """RawMetrics of the training runs (the uncertain kernel ignores ``Y0``).

        ``checkpoint``: rematerialise the time loop's blocks (static engine: envelope
        blocks; uncertain kernel: observation intervals) so reverse mode stores one carry
        per block.
        """
        if self.uncertain:
            fn, values = self._uncertain_fn(checkpoint)
            raw, _ = fn(params, values, jax.random.PRNGKey(self.seed), _start(0))
            return raw
        return self.engine(checkpoint).run(params, self.Y0 if Y0 is None else Y0)

    def _statistic(self, v):
        return risk_statistic(
            v,
            self.statistic,
            alpha=self.alpha,
            threshold=self.threshold,
            temperature=self.risk_temperature,
        )

    def per_run(self, params: Params, Y0=None, checkpoint: bool = False):
        """``(soft bound, control energy, finite, hard bound)`` of each valid training run."""
        raw = self.simulate(params, Y0, checkpoint)
        sel = jnp.asarray(self.valid)
        soft = raw.soft_bound[sel]
        return soft, raw.control_energy[sel], raw.finite[sel], raw.ultimate_bound[sel]

    def risk_loss(self, params: Params, Y0=None, checkpoint: bool = False):
        """``(loss, aux)``: the risk of the soft bounds plus the weighted mean control energy.

        Runs whose graph has no spanning tree are left out (fixed: the same runs at every
        design); any failed run among the rest makes the loss NaN.
        """
        soft_runs, energy_runs, finite, hard = self.per_run(params, Y0, checkpoint)
        ok = jnp.all(finite)
        soft = self._statistic(soft_runs)
        energy = jnp.mean(energy_runs)
        loss = jnp.where(ok, soft + self.energy_weight * energy, jnp.nan)
        aux = {
            "loss": loss,
            "soft_bound": soft,
            "hard_bound": risk_statistic(
                hard, self.statistic, alpha=self.alpha, threshold=self.threshold, temperature=0.0
            ),
            "hard_bound_mean": jnp.mean(hard),
            "hard_bound_max": jnp.max(hard),
            "control_energy": energy,
            "failed": jnp.sum(~finite),
        }
        return loss, aux


class EmpiricalObjective(_Chain, _Study):
    """A smooth risk statistic of the simulated ultimate bound over fixed runs.

    For R runs drawn once from the study's distribution (common random numbers: the same
    runs at every design), the loss is

        risk_r soft_T(||e_r||, tail window)  +  energy_weight * mean_r E_r,

    risk one of :data:`RISK_STATISTICS` (:func:`risk_statistic`), ``E_r`` the control
    energy of run r (metrics of :mod:`formjax.metrics`), with (c, K, L) from Theorem 1 at
    ``design_gamma`` and the plant simulated at ``plant_gamma``. With ``uncertainty`` or
    per-run graphs (``initial.graphs``) each run also draws its link failures, weights,
    noise path, plant error and graph (see :mod:`formjax.uncertainty`).

    Args:
        system: the FormationSystem (the plant's gamma is its model's unless given).
        design_gamma: the gamma at which (12)-(13) are solved (certifiable).
        plant_gamma: the simulated gamma (default the model's).
        runs: number of training runs R.
        seed: seed of the training runs.
        initial: the initial-condition distribution (default the paper's), with its
            ``graphs`` (a :class:`~formjax.RandomDigraph`) when the topology is random.
        uncertainty: a :class:`~formjax.Uncertainty` (None: the nominal loop); saturation
            is refused (:func:`check_differentiable`).
        options: :class:`formjax.engine.EngineOptions` (horizon, tail, obs_dt; ``dt=None``
            lets each design choose within the RK4 stability limit). ``soft_temperature`` and
            ``record_error_norm`` are set by this class.
        temperature: T of the soft tail maximum (units of ||e||; default 1e-3).
        statistic: one of :data:`RISK_STATISTICS`; alpha: CVaR level in (0, 1);
            threshold: exceedance threshold (>= 0, required for ``"exceedance"``);
            risk_temperature: T of the CVaR / exceedance smoothing (default
            ``temperature``; 0: unsmoothed).
        energy_weight: weight of the mean control energy (>= 0; default 0).
        effort_budget: if set, :func:`tune` rejects a step whose mean training control
            energy exceeds it (a constraint instead of, or besides, the weight).
        q, eps0: as in :class:`CertifiedObjective`.
    """

    mode = "empirical"

    def __init__(
        self,
        system,
        *,
        design_gamma: float = 0.005,
        plant_gamma: float | None = None,
        runs: int = 32,
        seed: int = 0,
        initial: InitialConditions | None = None,
        uncertainty: Uncertainty | None = None,
        options: EngineOptions | None = None,
        temperature: float = 1e-3,
        statistic: str = "mean",
        alpha: float = 0.9,
        threshold: float | None = None,
        risk_temperature: float | None = None,
        energy_weight: float = 0.0,
        effort_budget: float | None = None,
        q="paper",
        eps0=None,
    ):
        super().__init__(system, design_gamma=design_gamma, q=q, eps0=eps0)
        self.plant_gamma = (
            float(system.model.gamma)
            if plant_gamma is None
            else positive_scalar("plant_gamma", plant_gamma, allow_zero=True)
        )
        self._init_study(
            system,
            runs=runs,
            seed=seed,
            initial=initial,
            uncertainty=uncertainty,
            options=options,
            temperature=temperature,
            statistic=statistic,
            alpha=alpha,
            threshold=threshold,
            risk_temperature=risk_temperature,
            energy_weight=energy_weight,
            effort_budget=effort_budget,
        )

    def params(self, x, K, L) -> Params:
        """Simulation :class:`Params` (c = x[0], the synthesised K, L, the plant's gamma)."""
        x = jnp.asarray(x)
        return Params(
            c=x[0],
            K=K,
            observer_gain=L,
            gamma=jnp.asarray(self.plant_gamma, x.dtype),
            S_true=jnp.asarray(self.system.S),
            formation=self.system.formation.params,
        )

    def loss_and_aux(self, x, Y0=None, checkpoint: bool = False):
        """``(loss, aux)`` at the physical point x on the runs ``Y0`` (default: training runs)."""
        K, L, e_bound = self.gains(x)
        loss, aux = self.risk_loss(self.params(x, K, L), Y0, checkpoint)
        aux["design_bound"] = e_bound
        return loss, aux

    def value_and_grad(self, x, mode: str = "forward", Y0=None, indices=None):
        """``(loss, grad, aux)`` at the physical point x (jitted; forward or reverse mode).

        ``Y0`` (shape (D, R)) replaces the training runs without recompiling when R is
        unchanged (static engine only). ``indices`` (forward mode) restricts the tangents
        to those entries of x (e.g. the tuned scalars; the cost grows with their number);
        the other gradient entries are NaN. Forward mode pushes one tangent per design
        scalar through the simulation (``jax.jacfwd``); reverse mode (``jax.grad``)
        checkpoints each envelope block of the static engine's time loop.
        """
        return _value_and_grad(self, x, mode, Y0, indices)


class GainScaleObjective(_Study):
    """The risk loss over (c, observer scale) with fixed gain shapes (K0, L0).

    For designs Theorem 1 cannot certify (e.g. the paper's example at gamma = 0.03) the
    S-procedure's gains (:func:`formjax.design` with ``"s-procedure"``) are the start; the
    tuner moves ``x = (c, s)`` with ``u = c K0 z`` and the observer gain ``s L0``. Each
    iterate's proof is :func:`formjax.gains_certificate` on the nominal graph at the
    plant's gamma (:meth:`certify`); the simulated study is the same as
    :class:`EmpiricalObjective`'s (same keyword arguments).

    Args:
        system: the FormationSystem.
        K0, L0: the gain shapes (e.g. ``design(system, "s-procedure").K`` and
            ``.observer_gain``).
        plant_gamma: the simulated (and certified) gamma (default the model's).
        study: the keyword arguments of :class:`EmpiricalObjective`'s study (runs, seed,
            initial, uncertainty, options, temperature, statistic, alpha, threshold,
            risk_temperature, energy_weight, effort_budget).
    """

    mode = "gain-scale"
    names = ("c", "observer_scale")

    def __init__(self, system, K0, L0, *, plant_gamma: float | None = None, **study):
        if not isinstance(system, FormationSystem):
            raise TypeError(f"`system` must be a FormationSystem, got {type(system).__name__}")
        self.system = system
        ref = system.make_params(1.0, K0, L0)
        self.K0, self.L0 = np.asarray(ref.K), np.asarray(ref.observer_gain)
        self.plant_gamma = (
            float(system.model.gamma)
            if plant_gamma is None
            else positive_scalar("plant_gamma", plant_gamma, allow_zero=True)
        )
        defaults = dict(
            runs=32,
            seed=0,
            initial=None,
            uncertainty=None,
            options=None,
            temperature=1e-3,
            statistic="mean",
            alpha=0.9,
            threshold=None,
            risk_temperature=None,
            energy_weight=0.0,
            effort_budget=None,
        )
        bad = sorted(set(study) - set(defaults))
        if bad:
            raise TypeError(f"unexpected keyword arguments {bad}")
        self._init_study(system, **{**defaults, **study})

    def params(self, x) -> Params:
        """Simulation Params at ``x = (c, observer_scale)``."""
        x = jnp.asarray(x)
        return Params(
            c=x[0],
            K=jnp.asarray(self.K0),
            observer_gain=x[1] * jnp.asarray(self.L0),
            gamma=jnp.asarray(self.plant_gamma, x.dtype),
            S_true=jnp.asarray(self.system.S),
            formation=self.system.formation.params,
        )

    def loss_and_aux(self, x, Y0=None, checkpoint: bool = False):
        return self.risk_loss(self.params(x), Y0, checkpoint)

    def value_and_grad(self, x, mode: str = "forward"):
        """``(loss, grad, aux)`` at ``x = (c, observer_scale)`` (jitted; jacfwd or grad).

        Forward mode also returns the gradient of the mean control energy
        (``aux["grad_control_energy"]``, from the same tangents), which :func:`tune_gains`
        uses to project a step back onto the effort budget.
        """
        if mode not in _MODES:
            raise ValueError(f"`mode` must be 'forward' or 'reverse', got {mode!r}")
        x = jnp.asarray(x, dtype=jnp.float64)
        if x.shape != (2,):
            raise ValueError(f"`x` must be [c, observer_scale] of shape (2,), got {x.shape}")
        self.ensure_dt(self.params(np.asarray(x)))
        fn = self._fns.get(mode)
        if fn is None:
            if mode == "forward":

                def fwd(x):
                    # the loss and the mean control energy share the tangents
                    def both(y):
                        loss, aux = self.loss_and_aux(y)
                        return jnp.stack([loss, aux["control_energy"]]), aux

                    jac, aux = jax.jacfwd(both, has_aux=True)(x)
                    aux["grad_control_energy"] = jac[1]
                    return aux["loss"], jac[0], aux

                fn = jax.jit(fwd)
            else:

                def rev(x):
                    (loss, aux), g = jax.value_and_grad(
                        lambda y: self.loss_and_aux(y, checkpoint=True), has_aux=True
                    )(x)
                    return loss, g, aux

                fn = jax.jit(rev)
            self._fns[mode] = fn
        return fn(x)

    def certify(self, x, **kw):
        """The S-procedure certificate of the gains at x on the nominal graph (plant gamma)."""
        from .certificates import gains_certificate

        x = np.asarray(x, dtype=np.float64)
        return gains_certificate(
            self.system, float(x[0]), self.K0, x[1] * self.L0, gamma=self.plant_gamma, **kw
        )


def _value_and_grad(obj, x, mode, Y0=None, indices=None):
    if mode not in _MODES:
        raise ValueError(f"`mode` must be 'forward' or 'reverse', got {mode!r}")
    x = jnp.asarray(x, dtype=jnp.float64)
    if x.shape != (4,):
        raise ValueError(f"`x` must be [c, kappa, p1, kappa1] of shape (4,), got {x.shape}")
    empirical = isinstance(obj, EmpiricalObjective)
    if empirical:
        Y0 = obj.Y0 if Y0 is None else jnp.asarray(Y0)
        if Y0.shape[0] != obj.Y0.shape[0] or Y0.ndim != 2:
            raise ValueError(f"`Y0` must have shape ({obj.Y0.shape[0]}, R), got {Y0.shape}")
        if obj.dt is None:
            K, L, _ = obj.gains(x)
            obj.ensure_dt(obj.params(x, np.asarray(K), np.asarray(L)))
    else:
        Y0 = jnp.zeros((0,))
    idx = tuple(range(4)) if indices is None or mode == "reverse" else tuple(indices)
    if not idx or any(i not in range(4) for i in idx):
        raise ValueError(f"`indices` must be entries of 0..3, got {indices!r}")
    fn = obj._fns.get((mode, idx))
    if fn is None:
        if mode == "forward":
            sel = jnp.asarray(idx)

            def fwd(x, Y0):
                def sub(v):
                    return obj.loss_and_aux(x.at[sel].set(v), Y0)

                jac, aux = jax.jacfwd(sub, has_aux=True)(x[sel])
                grad = jnp.full((4,), jnp.nan, x.dtype).at[sel].set(jac)
                return aux["loss"], grad, aux

            fn = jax.jit(fwd)
        else:
            kw = {"checkpoint": True} if empirical else {}

            def rev(x, Y0):
                (loss, aux), g = jax.value_and_grad(
                    lambda y: obj.loss_and_aux(y, Y0, **kw), has_aux=True
                )(x)
                return loss, g, aux

            fn = jax.jit(rev)
        obj._fns[(mode, idx)] = fn
    return fn(x, Y0)


def _stability_rule(o: EngineOptions) -> EngineOptions:
    """Tuning re-chooses the step at every design, so it keeps RK4's stability rule (no
    pilot) unless the options name another integrator."""
    if o.integrator == "auto":
        return dataclasses.replace(o, integrator="rk4", step="stability")
    return o


def initial_block(system, initial: InitialConditions, seed: int, runs: int):
    """Initial states of runs ``0..runs-1`` from ``fold_in(PRNGKey(seed), i)``, shape (D, R)."""
    key = jax.random.PRNGKey(int(seed))
    idx = jnp.arange(int(runs))
    return jax.vmap(lambda i: flatten_state(system, sample_run(key, i, system, initial)))(idx).T


def finite_difference_gradient(fun, x, *, rel_step: float = 1e-5, indices=(0, 1, 2)):
    """Central differences of a scalar ``fun`` at x, step ``rel_step * |x_i|`` per entry.

    ``fun`` is called at each perturbed point (for the objectives above this re-solves the
    LMIs (12)-(13) there). Returns the gradient entries for ``indices``.
    """
    x = np.asarray(x, dtype=np.float64)
    out = []
    for i in indices:
        h = rel_step * max(abs(x[i]), 1e-12)
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        out.append((float(fun(xp)) - float(fun(xm))) / (2.0 * h))
    return np.array(out)


def surrogate_check(objective: EmpiricalObjective, x) -> dict:
    """How well the soft tail maximum stands in for the hard one at the design point x.

    The empirical loss replaces the tail-window maximum of ||e|| by a temperature-weighted
    log-mean-exp (smooth in the design). This compares the two at x: their values (the
    statistic over the objective's runs), the relative gap ``1 - soft / hard`` (positive:
    the surrogate lies below), the forward-mode gradient of the soft one and central finite
    differences of the hard one (relative step 1e-4; each evaluation re-solves (12)-(13)),
    both with respect to (c, kappa, p1).

    Args:
        objective: the EmpiricalObjective being tuned.
        x: the physical design point ``(c, kappa, p1, kappa1)``.

    Returns:
        ``{"temperature", "soft", "hard", "relative_gap", "grad_soft_c_kappa_p1",
        "grad_hard_fd_c_kappa_p1"}`` (plain floats and lists, ready for JSON).
    """
    _, grad, aux = objective.value_and_grad(x, "forward")
    hard = jax.jit(lambda y: objective.loss_and_aux(y)[1]["hard_bound"])
    soft_value, hard_value = float(aux["soft_bound"]), float(aux["hard_bound"])
    return {
        "temperature": objective.temperature,
        "soft": soft_value,
        "hard": hard_value,
        "relative_gap": 1.0 - soft_value / hard_value,
        "grad_soft_c_kappa_p1": np.asarray(grad)[:3].tolist(),
        "grad_hard_fd_c_kappa_p1": finite_difference_gradient(hard, x, rel_step=1e-4).tolist(),
    }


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
    the RK4 step still stable (else the engine is recompiled with a smaller step), and a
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
    the step is re-resolved only when a design needs a smaller one (one recompilation).
    """

    def __init__(self, objective, runs, seed):
        self.objective = objective
        self.system = objective.system
        self.initial = getattr(objective, "initial", InitialConditions())
        self.options = getattr(objective, "base_options", EngineOptions())
        self.runs, self.seed = runs, seed
        self.dt = None

    def __call__(self, point, des) -> float:
        p = self.system.make_params(
            point.c, des.K, des.observer_gain, gamma=self.objective.plant_gamma
        )
        h = rk4_stability_limit(self.system, p)
        o = dataclasses.replace(self.options, soft_temperature=None, checkpoint=False)
        if self.dt is None or self.dt > o.safety * h:
            self.dt = dataclasses.replace(o, dt=None).resolve(self.system, p).dt
        cols = study_columns(
            self.system,
            p,
            runs=self.runs,
            seed=self.seed,
            initial=self.initial,
            options=dataclasses.replace(o, dt=self.dt),
        )
        ub, failed = cols["ultimate_bound"], ~included_runs(cols)  # failed or growing
        return float(np.mean(ub)) if not failed.any() else float("nan")


# --------------------------------------------------------------------------------------
# held-out evaluation
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class HeldOutResult:
    """Hard ultimate bounds of several designs on the same fresh runs.

    Attributes:
        names: the designs' names, in order.
        ultimate_bound: name -> per-run tail-window maxima of ||e|| (failed runs NaN).
        failed: name -> number of failed runs (excluded from the statistics).
        stats: name -> dict of mean, std, min, p5, p50, p95, max, n, failed.
        runs, seed, dt, horizon, tail, plant_gamma: the evaluation's settings.
    """

    names: list[str]
    ultimate_bound: dict[str, np.ndarray]
    failed: dict[str, int]
    stats: dict[str, dict]
    runs: int
    seed: int
    dt: float
    horizon: float
    tail: float
    plant_gamma: float

    def improvement(self, before: str, after: str, stat: str = "mean") -> float:
        """Relative decrease ``1 - after / before`` of a statistic (positive: lower after)."""
        return 1.0 - self.stats[after][stat] / self.stats[before][stat]

    def to_dict(self) -> dict:
        """JSON-friendly summary (everything but the per-run bounds)."""
        keys = ("names", "stats", "failed", "runs", "seed", "dt", "horizon", "tail", "plant_gamma")
        return {k: getattr(self, k) for k in keys}

    def plot(self, **kw):
        """ECDFs of the bound, see :func:`formjax.plotting.plot_bound_comparison`."""
        from .plotting.tuning import plot_bound_comparison

        return plot_bound_comparison(self, **kw)


def evaluate_designs(
    system: FormationSystem,
    designs: dict[str, Params],
    *,
    runs: int = 256,
    seed: int = 1,
    initial: InitialConditions | None = None,
    options: EngineOptions | None = None,
    chunk: int = 1024,
    uncertainty: Uncertainty | None = None,
    alpha: float = 0.95,
    threshold: float | None = None,
    n_boot: int = 2000,
    confidence: float = 0.95,
) -> HeldOutResult:
    """The hard ultimate bound of each design on the same fresh Monte Carlo sample.

    All designs share one compiled engine whose step is the smallest that every design
    needs (RK4 stability), and the same runs ``fold_in(PRNGKey(seed), i)``; use a seed
    the tuning did not see. With ``uncertainty`` or per-run graphs (``initial.graphs``)
    the runs go through the uncertain kernel with the same realisations for every design;
    runs whose graph has no spanning tree are left out (counted in ``stats[...]
    ["invalid_graph"]``). Each design's stats also carry the empirical CVaR_alpha with a
    percentile-bootstrap interval (``cvar``, ``cvar_lo``, ``cvar_hi``), the mean control
    energy with its bootstrap interval, and with a ``threshold`` the exceedance
    fraction of the bound with its Clopper-Pearson interval (failed runs count as
    exceeding).

    Args:
        system: the FormationSystem.
        designs: name -> simulation Params (e.g. ``Theorem1Design.params(system, gamma=...)``
            or the paper's published ``paper_example().params``); their gamma is the
            plant's and must be the same for all.
        runs: number of runs (>= 1); seed: their seed.
        initial: the initial-condition distribution; options: engine options.
        chunk: runs per engine call.
    """
    if not designs:
        raise ValueError("`designs` must name at least one design")
    if not (isinstance(runs, int | np.integer) and runs >= 1):
        raise ValueError(f"`runs` must be an integer >= 1, got {runs!r}")
    for p in designs.values():
        check_params(system, p)
    gammas = {float(np.asarray(p.gamma)) for p in designs.values()}
    if len(gammas) != 1:
        raise ValueError(f"all designs must be simulated at the same gamma, got {sorted(gammas)}")
    initial = InitialConditions() if initial is None else initial
    o = _stability_rule(EngineOptions() if options is None else options)
    o = dataclasses.replace(o, soft_temperature=None, checkpoint=False)
    check_risk("cvar", alpha, threshold, 0.0)
    uncertain = uncertainty is not None or getattr(initial, "graphs", None) is not None
    if uncertain:
        o = dataclasses.replace(o, integrator="rk4")
    if o.dt is None:
        if uncertain:
            unc = Uncertainty() if uncertainty is None else uncertainty
            free = dataclasses.replace(o, check_dt=False)
            dt = min(
                resolve_options(free, system, p, unc, initial=initial).dt for p in designs.values()
            )
        else:
            dt = min(dataclasses.replace(o).resolve(system, p).dt for p in designs.values())
    else:
        dt = o.dt
    study = {} if uncertainty is None else {"uncertainty": uncertainty}
    ub, fails, energy, invalid = {}, {}, {}, {}
    for name, p in designs.items():
        cols = study_columns(
            system,
            p,
            runs=int(runs),
            seed=int(seed),
            initial=initial,
            options=dataclasses.replace(o, dt=dt),
            chunk=int(chunk),
            **study,
        )
        bad_graph = ~cols["graph_ok"].astype(bool) if "graph_ok" in cols else np.zeros(runs, bool)
        invalid[name] = bad_graph
        fails[name] = cols["failed"] & ~bad_graph
        ub[name] = np.where(cols["failed"] | bad_graph, np.nan, cols["ultimate_bound"])
        energy[name] = np.where(cols["failed"] | bad_graph, np.nan, cols["control_energy"])
    from .statistics import bootstrap_cvar, clopper_pearson

    out_ub, out_failed, stats = {}, {}, {}
    for name in designs:
        u = ub[name]
        nf = int(np.sum(fails[name]))
        good = u[np.isfinite(u)]
        out_ub[name], out_failed[name] = u, nf
        n_invalid = int(np.sum(invalid[name]))
        if good.size:
            e = energy[name][np.isfinite(energy[name])]
            cv, cv_lo, cv_hi = bootstrap_cvar(
                good, alpha, n_boot=n_boot, confidence=confidence, seed=seed
            )
            _, en_lo, en_hi = _bootstrap_mean(e, n_boot, confidence, seed)
            stats[name] = {
                "n": int(good.size),
                "failed": nf,
                "invalid_graph": n_invalid,
                "mean": float(good.mean()),
                "std": float(good.std()),
                "min": float(good.min()),
                "p5": float(np.percentile(good, 5)),
                "p50": float(np.percentile(good, 50)),
                "p95": float(np.percentile(good, 95)),
                "max": float(good.max()),
                "alpha": float(alpha),
                "cvar": cv,
                "cvar_lo": cv_lo,
                "cvar_hi": cv_hi,
                "control_energy": float(e.mean()),
                "control_energy_lo": en_lo,
                "control_energy_hi": en_hi,
            }
            if threshold is not None:
                n_all = good.size + nf
                k = int(np.sum(good > threshold)) + nf
                lo, hi = clopper_pearson(k, n_all, confidence)
                stats[name].update(
                    threshold=float(threshold),
                    exceedance=k / n_all,
                    exceedance_lo=lo,
                    exceedance_hi=hi,
                )
        else:
            stats[name] = {"n": 0, "failed": nf, "invalid_graph": n_invalid}
    return HeldOutResult(
        names=list(designs),
        ultimate_bound=out_ub,
        failed=out_failed,
        stats=stats,
        runs=int(runs),
        seed=int(seed),
        dt=float(dt),
        horizon=float(o.horizon),
        tail=float(o.tail),
        plant_gamma=gammas.pop(),
    )


def _bootstrap_mean(x, n_boot, confidence, seed):
    """Percentile-bootstrap interval of a mean: ``(estimate, lo, hi)``."""
    rng = np.random.default_rng(seed)
    means = np.array([x[rng.integers(0, x.size, x.size)].mean() for _ in range(int(n_boot))])
    a = (1 - confidence) / 2 * 100
    lo, hi = np.percentile(means, [a, 100 - a])
    return float(x.mean()), float(lo), float(hi)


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
