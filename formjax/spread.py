"""Whether a per-run metric has a distribution at all: its spread over the runs against its
numerical error.

On a fixed plant and graph the tail window often forgets the sampled initial states and
disturbance phases, so every run ends on the same periodic orbit and the tail metrics agree
to round-off. :func:`spread` says when a metric's relative spread is within its numerical
error, and :func:`spread_report` turns that into the words a study's summary, table and plot
carry. Pure NumPy: the study loop (:mod:`formjax.montecarlo`) and the statistics module both
use it, so it imports neither.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["SPREAD_FLOOR", "Spread", "metric_kind", "spread", "spread_report"]

# the smallest relative spread over the runs taken as real (below it, float64 round-off of
# long simulations): the tolerance of :func:`spread` when no accuracy estimate is larger
SPREAD_FLOOR = 1e-9

# per-run result columns by the part of the run they measure (formjax.metrics)
_TAIL = ("ultimate_bound", "previous_window_max", "final_error", "final_observer_error")
_TRANSIENT = ("settling_time", "peak_error", "peak_observer_error", "control_energy")


def metric_kind(name: str) -> str | None:
    """``"tail"`` for the metrics of the end of a run (the tail window and the final time:
    ``ultimate_bound``, ``ultimate_bound_<i>``, ``previous_window_max``, ``final_*``),
    ``"transient"`` for those of the whole run (peaks, settling time, control energy),
    None for anything else (sampled inputs such as ``disturbance_amplitude``)."""
    if name in _TAIL or (name.startswith("ultimate_bound_") and name[15:].isdigit()):
        return "tail"
    return "transient" if name in _TRANSIENT else None


@dataclasses.dataclass(frozen=True)
class Spread:
    """How much a metric varies over the runs, against its numerical error.

    Attributes:
        value: the median over the runs.
        relative_spread: ``(max - min) / |median|`` (0 when every run agrees exactly).
        tolerance: the relative numerical error it is compared with: the larger of
            :data:`SPREAD_FLOOR` and the engine's estimated relative error.
        one_value: ``relative_spread <= tolerance`` over at least two runs: the runs do not
            differ in this metric beyond the accuracy of the computation, so its
            distribution is one value.
        error: the half-width to draw and quote with ``value`` when ``one_value``:
            the larger of half the spread and ``tolerance * |value|``.
        runs: the runs counted (finite values of successful runs).
    """

    value: float
    relative_spread: float
    tolerance: float
    one_value: bool
    error: float
    runs: int

    def to_dict(self) -> dict:
        """JSON-friendly fields."""
        return dataclasses.asdict(self)


def _tolerance(numerical_error) -> float:
    est = np.nan if numerical_error is None else float(numerical_error)
    return max(SPREAD_FLOOR, est) if np.isfinite(est) else SPREAD_FLOOR


def spread(values, numerical_error: float | None = None) -> Spread:
    """Whether ``values`` (one metric over the runs) are one value within numerical error.

    Args:
        values: the metric of each successful run; non-finite entries are dropped.
        numerical_error: the computation's estimated relative error (a study's
            ``summary["accuracy"]["estimated_error"]``); None or NaN: :data:`SPREAD_FLOOR`.

    Raises:
        ValueError: when no finite value is left.

    Example:
        >>> spread([0.0305, 0.0305, 0.0305 * (1 + 1e-14)]).one_value
        True
        >>> spread([0.0305, 0.0310]).one_value
        False
    """
    v = np.asarray(values, np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("`values` has no finite entry: no spread to measure")
    tol = _tolerance(numerical_error)
    med = float(np.median(v))
    width = float(v.max() - v.min())
    rel = 0.0 if width == 0 else width / max(abs(med), np.finfo(np.float64).tiny)
    one = bool(v.size >= 2 and rel <= tol)
    return Spread(med, rel, tol, one, max(width / 2, tol * abs(med)), int(v.size))


def spread_report(
    metrics: Mapping[str, Any], numerical_error: float | None = None
) -> dict[str, Any]:
    """The study-level verdict on the spread of every result metric, with the words.

    Args:
        metrics: per-run columns (``failed`` and the metric columns); failed runs, the
            other excluded runs (:func:`formjax.metrics.included_runs`) and non-finite
            values are left out.
        numerical_error: as in :func:`spread`.

    Returns:
        ``{"tolerance", "numerical_error", "metrics": {name: Spread.to_dict()}, "one_value":
        [names], "note"}``: ``one_value`` lists the tail and transient metrics that are one
        value; ``note`` says in words what that means (None when every metric has a
        distribution). When tail metrics are one value, every run has ended on the same
        steady-state response (a periodic orbit): the sampled initial states and
        disturbance phases were forgotten before the tail window, and only the
        uncertainty models (``[uncertainty]`` of a scenario) can make the runs differ there.
    """
    from .metrics import included_runs

    ok = included_runs(metrics)  # not failed, not growing, leader not lost
    per: dict[str, Spread] = {}
    for name, col in metrics.items():
        if metric_kind(name) is None:
            continue
        v = np.asarray(col, np.float64)[ok]
        if np.isfinite(v).any():
            per[name] = spread(v, numerical_error)
    one = [n for n, sp in per.items() if sp.one_value]
    tail = [n for n in one if metric_kind(n) == "tail"]
    other = [n for n in one if metric_kind(n) != "tail"]
    sentences = []
    if tail:
        worst = max(per[n].relative_spread for n in tail)
        tol = per[tail[0]].tolerance
        sentences.append(
            f"every run ends on the same periodic orbit: {_names(tail)} "
            f"{'is' if len(tail) == 1 else 'are'} the same in all {per[tail[0]].runs} runs "
            f"(relative spread {worst:.2g}, within the numerical error {tol:.2g}), so the "
            "initial states and disturbance phases are forgotten within the tail and the "
            "study measures one value, not a distribution; robustness has to come from the "
            "uncertainty models (--scenario with an [uncertainty] table: link failures, "
            "noise, plant and parameter errors)"
        )
    if other:
        sentences.append(
            f"{_names(other)} {'is' if len(other) == 1 else 'are'} the same in every run: "
            "the sampled initial states and disturbances do not change "
            f"{'it' if len(other) == 1 else 'them'}"
        )
    return {
        "tolerance": _tolerance(numerical_error),
        "numerical_error": None if numerical_error is None else float(numerical_error),
        "metrics": {n: sp.to_dict() for n, sp in per.items()},
        "one_value": one,
        "note": "; ".join(sentences) + "." if sentences else None,
    }


def _names(names: Sequence[str]) -> str:
    """``a, b and c``, with the per-follower bounds folded into one entry."""
    followers = [n for n in names if n.startswith("ultimate_bound_")]
    rest = [n for n in names if n not in followers]
    if followers:
        rest.append("ultimate_bound_" + ", _".join(n[len("ultimate_bound_") :] for n in followers))
    return rest[0] if len(rest) == 1 else ", ".join(rest[:-1]) + " and " + rest[-1]
