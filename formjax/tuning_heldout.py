"""Held-out evaluation of tuned designs: hard ultimate bounds of several designs on the
same fresh runs (:func:`evaluate_designs`), never the runs a design was tuned on.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .montecarlo import study_columns
from .sampling import InitialConditions
from .simulate import check_params
from .tuning_objectives import _stability_rule, check_risk
from .uncertainty import Uncertainty, resolve_options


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
    devices: int | None = None,
    uncertainty: Uncertainty | None = None,
    alpha: float = 0.95,
    threshold: float | None = None,
    n_boot: int = 2000,
    confidence: float = 0.95,
) -> HeldOutResult:
    """The hard ultimate bound of each design on the same fresh Monte Carlo sample.

    All designs share one compiled engine and the same runs ``fold_in(PRNGKey(seed), i)``;
    use a seed the tuning did not see. The step is the smallest that the study's step choice
    (:meth:`EngineOptions.resolve`: kernel and step checked on its pilot runs) picks for any
    design, on one kernel (RK4 when the designs' choices differ). With ``uncertainty`` or
    per-run graphs (``initial.graphs``) each run has its own graph; with ``uncertainty`` the
    runs go through the uncertain kernel at the smallest step RK4's stability rule gives
    any design, with the same realisations for every design. Runs whose graph has no
    spanning tree are left out (counted in ``stats[...]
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
        devices: XLA devices each chunk is sharded over (:func:`formjax.run_study`'s
            ``devices``; None: every local device, with run_study's note when a multi-core
            CPU runs on one).
    """
    if not designs:
        raise ValueError("`designs` must name at least one design")
    if not (isinstance(runs, int | np.integer) and runs >= 1):
        raise ValueError(f"`runs` must be an integer >= 1, got {runs!r}")
    if devices is not None and not (
        isinstance(devices, int | np.integer)
        and not isinstance(devices, bool)
        and 1 <= devices <= len(jax.local_devices())
    ):
        raise ValueError(
            f"`devices` must be an integer from 1 to the {len(jax.local_devices())} local "
            f"device(s), got {devices!r}"
        )
    for p in designs.values():
        check_params(system, p)
    gammas = {float(np.asarray(p.gamma)) for p in designs.values()}
    if len(gammas) != 1:
        raise ValueError(f"all designs must be simulated at the same gamma, got {sorted(gammas)}")
    initial = InitialConditions() if initial is None else initial
    o = EngineOptions() if options is None else options
    o = dataclasses.replace(o, soft_temperature=None, checkpoint=False)
    check_risk("cvar", alpha, threshold, 0.0)
    if uncertainty is not None:
        o = dataclasses.replace(_stability_rule(o), integrator="rk4")
        if o.dt is None:
            unc = Uncertainty() if uncertainty is None else uncertainty
            free = dataclasses.replace(o, check_dt=False)
            steps = [
                resolve_options(free, system, p, unc, initial=initial) for p in designs.values()
            ]
            o = dataclasses.replace(o, dt=min(c.dt for c in steps))
    else:
        # the study's own step choice (kernel and step checked against rtol on its pilot
        # runs) for each design; all designs then share the smallest step of one kernel
        steps = [o.resolve(system, p, initial=initial) for p in designs.values()]
        if len({c.integrator for c in steps}) > 1:
            rk4 = dataclasses.replace(o, integrator="rk4")
            steps = [rk4.resolve(system, p, initial=initial) for p in designs.values()]
        o = dataclasses.replace(o, integrator=steps[0].integrator, dt=min(c.dt for c in steps))
    dt = o.dt
    study = {} if uncertainty is None else {"uncertainty": uncertainty}
    if devices is not None:
        study["devices"] = devices
    ub, fails, energy, invalid = {}, {}, {}, {}
    for name, p in designs.items():
        cols = study_columns(
            system,
            p,
            runs=int(runs),
            seed=int(seed),
            initial=initial,
            options=o,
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
