"""Scenario sweeps: one study per value of a scenario field, summarised in a table.

:func:`sweep_scenario` runs :func:`~formjax.run_study` for each value of a field of a
scenario file (a dotted key such as ``"model.gamma"``, ``"gains.c"``,
``"graph.random.extra_edge_prob"``, or a callable ``(scenario, value) -> scenario``), with
the other fields at the file's values and the same seed at every point, and returns a tidy
:class:`pandas.DataFrame`: one row per swept value with the statistics of
:mod:`formjax.statistics` (bootstrap intervals on quantiles, exceedance probabilities).
:func:`formjax.plotting.sweep.plot_sweep` draws one figure per swept field.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .montecarlo import run_study
from .scenario import Scenario, load_scenario
from .statistics import bootstrap_quantiles, exceedance

__all__ = ["sweep_scenario"]


def _label(field) -> str:
    return field if isinstance(field, str) else getattr(field, "__name__", repr(field))


def sweep_scenario(
    scenario,
    fields: Mapping[str | Callable, Sequence] | None = None,
    *,
    field: str | Callable | None = None,
    values: Sequence | None = None,
    runs: int | None = None,
    seed: int | None = None,
    threshold: float | None = None,
    quantiles: Sequence[float] = (50, 95, 99),
    n_boot: int = 1000,
    confidence: float = 0.95,
    metric: str = "ultimate_bound",
    study_kw: Mapping[str, Any] | None = None,
):
    """Sweep scenario fields one at a time, one :func:`~formjax.run_study` per value.

    Args:
        scenario: a :class:`~formjax.Scenario` (or a path / dict for
            :func:`~formjax.load_scenario`).
        fields: ``{field: values}``; a field is a dotted key of the scenario file
            (``"model.gamma"``, ``"gains.c"``, ``"graph.random.extra_edge_prob"``) or a
            callable ``(scenario, value) -> Scenario``. Each field is swept with the others
            at the file's values. ``field=`` / ``values=`` sweep a single one.
        runs, seed: per point (default the scenario's, else 256 runs and seed 0). Every
            point uses the same seed, so points differ only by the swept field.
        threshold: also report P(metric > threshold) with its Clopper-Pearson interval.
        quantiles: reported quantiles, each with a bootstrap interval (``n_boot``
            resamples, ``confidence``).
        metric: the per-run column summarised.
        study_kw: more :func:`~formjax.run_study` arguments (``chunk``, ``devices``, ...).

    Returns:
        A tidy :class:`pandas.DataFrame`, one row per (field, value): ``field``, ``value``,
        ``runs``, ``failures``, ``unsettled``, ``mean``, ``std``, ``max`` (over non-failed
        runs), ``p<q>``, ``p<q>_lo``, ``p<q>_hi``, and with a threshold ``threshold``,
        ``p_exceed``, ``p_exceed_lo``, ``p_exceed_hi``.

    Raises:
        ScenarioError and the package's typed errors: for a value that makes the scenario
        invalid (e.g. a graph without a spanning tree), before any study of that field runs.
    """
    import pandas as pd

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if fields is None:
        if field is None or values is None:
            raise ValueError("give `fields={field: values}` or both `field=` and `values=`")
        fields = {field: values}
    elif field is not None or values is not None:
        raise ValueError("give either `fields` or `field=`/`values=`, not both")
    runs = runs if runs is not None else (sc.runs or 256)
    seed = seed if seed is not None else (sc.seed or 0)
    # build (and so validate) every point before the first study
    points = []
    for f, vals in fields.items():
        vals = list(np.asarray(vals).tolist() if isinstance(vals, np.ndarray) else vals)
        if not vals:
            raise ValueError(f"no values to sweep for {_label(f)!r}")
        for v in vals:
            new = f(sc, v) if callable(f) else sc.with_values({f: v})
            if not isinstance(new, Scenario):
                raise TypeError(f"{_label(f)!r} must return a Scenario, got {type(new).__name__}")
            points.append((_label(f), v, new))
    rows = []
    prev = None
    for label, v, new in points:
        system = new.system
        # same structure, new numbers: reuse the previous system (and its compiled program)
        if prev is not None and _same_structure(prev, system):
            system = prev
        prev = system
        kw = {"initial": new.initial, "options": new.options, **(study_kw or {})}
        res = run_study(system, new.params, runs=runs, seed=seed, **kw)
        rows.append(_row(label, v, res.metrics, metric, quantiles, threshold, n_boot, confidence))
    return pd.DataFrame(rows)


def _same_structure(a, b) -> bool:
    """True when two systems differ at most in the model's declared gamma (the simulated
    gamma travels in params), so one compiled program serves both."""
    import equinox as eqx

    try:
        b2 = eqx.tree_at(lambda s: s.model.gamma, b, a.model.gamma)
        return bool(eqx.tree_equal(a, b2))
    except Exception:
        return False


def _row(label, v, m, metric, quantiles, threshold, n_boot, confidence) -> dict:
    from .metrics import included_runs

    bad = ~included_runs(m)  # failed, growing or leaderless
    vals = np.asarray(m[metric], np.float64)[~bad]
    row: dict[str, Any] = {
        "field": label,
        "value": v,
        "runs": int(bad.size),
        "failures": int(bad.sum()),
        "unsettled": int(np.sum(~np.asarray(m["settled"], bool) & ~bad)) if "settled" in m else 0,
        "mean": float(vals.mean()) if vals.size else np.nan,
        "std": float(vals.std(ddof=1)) if vals.size > 1 else np.nan,
        "max": float(vals.max()) if vals.size else np.nan,
    }
    boot = (
        bootstrap_quantiles(vals, quantiles, n_boot=n_boot, confidence=confidence)
        if (vals.size)
        else {float(q): (np.nan,) * 3 for q in quantiles}
    )
    for q, (est, lo, hi) in boot.items():
        name = f"p{q:g}"
        row[name], row[f"{name}_lo"], row[f"{name}_hi"] = est, lo, hi
    if threshold is not None:
        ex = exceedance(m, threshold, metric=metric, confidence=confidence)
        row["threshold"] = ex.threshold
        row["p_exceed"] = ex.probability
        row["p_exceed_lo"], row["p_exceed_hi"] = ex.interval
    return row
