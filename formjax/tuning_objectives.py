"""The objectives :func:`formjax.tuning.tune` minimises: Theorem 1 as a JAX function of the
design scalars, and the certified, empirical and gain-scale losses built on it.

:class:`CertifiedObjective` is Theorem 1's ultimate bound; :class:`EmpiricalObjective`
simulates the closed loop over fixed runs (common random numbers) and takes a smooth
risk statistic (:func:`risk_statistic`) of each run's soft tail maximum of ||e||;
:class:`GainScaleObjective` scales fixed gains instead of re-solving the LMIs. The
chain, the soft tail maximum and the statistics are described in :mod:`formjax.tuning`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import positive_scalar
from ._errors import InfeasibleLMIError, saturation_refusal
from .dynamics import FormationSystem, Params
from .engine import (
    BatchEngine,
    EngineOptions,
    flatten_state,
    rk4_stability_limit,
    step_error,
    step_rtol,
)
from .graph import Lemma1
from .model import formation_sup_norm
from .sampling import InitialConditions, _start, sample_run
from .synthesis import Theorem1Design, _lemma, synthesize
from .synthesis_autodiff import differentiable_synthesis
from .theorem1 import theorem1_scalars
from .uncertainty import Uncertainty, _chunk_fn, resolve_options

#: the design scalars, in the order of the physical vector ``x``
DESIGN_NAMES = ("c", "kappa", "p1", "kappa1")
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

    Without an :class:`~formjax.Uncertainty` the runs go through the static
    :class:`~formjax.engine.BatchEngine` on initial states (and, with ``initial.graphs``,
    per-run graphs) drawn once, as a study draws its runs, at the step a study would
    choose; with one, through the uncertain kernel (:mod:`formjax.uncertainty`), whose
    every random quantity of run i comes from ``fold_in``-derived keys of ``seed`` and i.
    Either way the same realisations are simulated at every design (the gradient is
    pathwise).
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
        # an uncertainty goes through the uncertain kernel (its runs' graphs too); per-run
        # graphs alone through the static engine, each run on its own fixed graph
        self.uncertain = uncertainty is not None
        base = EngineOptions() if options is None else options
        if self.uncertain:
            base = dataclasses.replace(_stability_rule(base), integrator="rk4", check_dt=False)
        self.base_options = dataclasses.replace(
            base, soft_temperature=self.temperature, record_error_norm=False
        )
        # the step the runs are integrated with (options resolved at an earlier design)
        self.step: EngineOptions | None = None
        self.Y0 = initial_block(system, self.initial, self.seed, self.runs)
        self.graph_draws, self.valid = self._training_graphs()
        # the uncertainty's numbers (they need only the plant's gamma), concrete
        stand_in = Params(None, None, None, self.plant_gamma, None, None)
        self._values = jax.tree_util.tree_map(np.asarray, self._unc.values(stand_in))
        self.dt: float | None = base.dt
        self._engines: dict = {}
        self._fns: dict[str, Callable] = {}
        self.recompilations = 0

    def _training_graphs(self):
        """``(graphs, valid)``: the training runs' adjacencies ``(R, N + 1, N + 1)`` as a
        study draws them (:func:`formjax.sampling.sample_graph`; None without per-run
        graphs) and the indices of the runs whose graph satisfies Assumption 4 (all
        without graphs)."""
        if self.graphs is None:
            return None, np.arange(self.runs)
        from .sampling import _run_ids, sample_graph

        key = jax.random.PRNGKey(self.seed)
        ids = _run_ids(_start(0), self.runs)
        adj, ok = jax.vmap(lambda r: sample_graph(self.graphs, key, r))(ids)
        idx = np.flatnonzero(np.asarray(ok))
        if idx.size == 0:
            raise ValueError("no training run has a graph with a spanning tree (Assumption 4)")
        return jnp.asarray(adj), idx

    @property
    def has_step(self) -> bool:
        """Whether the runs' step is set: chosen by :meth:`ensure_dt` (the uncertain kernel:
        or given in the options)."""
        return self.dt is not None if self.uncertain else self.step is not None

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
        """Make the step serve ``params`` (concrete); True if it had to change.

        The step (and, without uncertainty, the kernel) is static, part of the compiled
        program. It is chosen for the first design seen, as a study chooses it, and
        re-chosen (which recompiles) only when a later design makes it fail its rule: the
        uncertain kernel's RK4 step when the design's stability limit falls below it (a
        stiffer loop, e.g. a larger c or K); the static engine's step choice when the
        step's estimated error at the design exceeds ``rtol`` (:func:`serving_step`).
        """
        params = jax.tree_util.tree_map(np.asarray, params)
        o = self.base_options
        if self.uncertain:
            if self.dt is not None and self.dt <= o.safety * self.stability_limit(params):
                return False
            free = dataclasses.replace(o, dt=None)
            self.dt = resolve_options(free, self.system, params, self._unc, initial=self.initial).dt
        else:
            step = serving_step(self.system, params, o, self.step, initial=self.initial)
            if step is self.step:
                return False
            self.step, self.dt = step, step.dt
        self._engines.clear()
        self._fns.clear()
        self.recompilations += 1
        return True

    def engine(self, checkpoint: bool = False) -> BatchEngine:
        if self.step is None:
            raise RuntimeError("call ensure_dt(params) before using the engine")
        if checkpoint not in self._engines:
            opts = dataclasses.replace(self.step, checkpoint=checkpoint)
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
        return self.engine(checkpoint).run(params, self.Y0 if Y0 is None else Y0, self.graph_draws)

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
        options: :class:`formjax.engine.EngineOptions` (horizon, tail, obs_dt). ``dt=None``:
            the nominal loop takes the study's step choice (kernel and step by accuracy,
            re-checked at every design, :func:`serving_step`); the uncertain kernel RK4
            within each design's stability limit. ``soft_temperature`` and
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
        _check_reverse(self, mode)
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


def _check_reverse(obj, mode: str) -> None:
    """Reverse mode is refused, before any computation, where it cannot go: runs with their
    own graphs on the exponential kernel."""
    if mode != "reverse" or obj.graph_draws is None:
        return
    opts = obj.base_options if obj.step is None else obj.step
    if opts.integrator_for(obj.system, True) == "exp":
        raise ValueError(
            "`mode` = 'reverse' cannot differentiate the per-run matrix functions of runs "
            "with their own graphs on the exponential kernel (their scaling-and-squaring "
            "count is a run's own); use mode='forward' (the default, cheaper for a few "
            "parameters) or options with integrator='rk4'"
        )


def _value_and_grad(obj, x, mode, Y0=None, indices=None):
    if mode not in _MODES:
        raise ValueError(f"`mode` must be 'forward' or 'reverse', got {mode!r}")
    x = jnp.asarray(x, dtype=jnp.float64)
    if x.shape != (4,):
        raise ValueError(f"`x` must be [c, kappa, p1, kappa1] of shape (4,), got {x.shape}")
    empirical = isinstance(obj, EmpiricalObjective)
    if empirical:
        _check_reverse(obj, mode)
        Y0 = obj.Y0 if Y0 is None else jnp.asarray(Y0)
        if Y0.shape[0] != obj.Y0.shape[0] or Y0.ndim != 2:
            raise ValueError(f"`Y0` must have shape ({obj.Y0.shape[0]}, R), got {Y0.shape}")
        if obj.graph_draws is not None and Y0.shape[1] != obj.runs:
            raise ValueError(
                f"`Y0` must have the {obj.runs} training runs' columns (each run has its own "
                f"graph), got {Y0.shape[1]}"
            )
        if not obj.has_step:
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


def serving_step(
    system, params: Params, options: EngineOptions, current: EngineOptions | None, *, initial=None
) -> EngineOptions:
    """The resolved options to integrate ``params`` (concrete) with: ``current`` itself
    (options resolved for an earlier design, so nothing recompiles) while its step still
    serves, else ``options`` resolved afresh for ``params`` (:meth:`EngineOptions.resolve`).

    A step serves while it keeps the rule it was chosen by: RK4's stability rule while it
    is at most ``safety`` times the design's stability limit; a step chosen by accuracy
    (or an explicit one) while its estimated error at ``params`` (step doubling on the
    pilot, :func:`formjax.engine.step_error`) is at most ``rtol``, and RK4 stays within its
    stability limit. An explicit ``options.dt`` is never replaced.
    """
    if current is None or options.dt is not None:
        # the user's explicit step is kept (checked, with a warning on a miss, at the
        # first design; a later design it cannot integrate fails its runs and is refused)
        return options.resolve(system, params, initial=initial) if current is None else current
    stable = current.integrator != "rk4" or (
        current.dt <= current.safety * rk4_stability_limit(system, params)
    )
    if stable and current.accuracy.rule == "stability":
        return current
    if (
        stable
        and step_error(system, params, current, initial=initial)[0] <= step_rtol(current.rtol)[0]
    ):
        return current
    return options.resolve(system, params, initial=initial)


def _stability_rule(o: EngineOptions) -> EngineOptions:
    """The uncertain kernel re-chooses its step at every design, so it keeps RK4's
    stability rule (no pilot) unless the options name another integrator."""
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
    # the entries it reports: the program a tuning of (c, kappa, p1) compiled serves it
    _, grad, aux = objective.value_and_grad(x, "forward", indices=(0, 1, 2))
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
