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
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "CONTRACTION",
    "SPREAD_FLOOR",
    "UNEXPLAINED",
    "Spread",
    "convergence",
    "metric_kind",
    "spread",
    "spread_report",
]

# the smallest relative spread over the runs taken as real (below it, float64 round-off of
# long simulations): the tolerance of :func:`spread` when no accuracy estimate is larger
SPREAD_FLOOR = 1e-9

#: the runs count as converging to one orbit when the spread over the runs of the tail
#: maximum is at most this fraction of that of the window before it (a transient that
#: decays by e-fold in a window of length tau / ln 2 or faster) ...
CONTRACTION = 0.5
#: ... and the previous window's maxima explain the tail's: the residual of the tail
#: maxima's least-squares line in the previous window's spans at most this fraction of
#: their spread (a steady-state difference between the runs would stay unexplained)
UNEXPLAINED = 0.5

# per-run result columns by the part of the run they measure (formjax.metrics)
_TAIL = ("ultimate_bound", "previous_window_max", "final_error", "final_observer_error")
# the tail metrics of the formation error's steady-state orbit (the per-follower bounds too)
_ORBIT = ("ultimate_bound", "final_error")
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


def _range(v) -> float:
    v = v[np.isfinite(v)]
    return float(v.max() - v.min()) if v.size >= 2 else math.nan


def _orbit(name: str) -> bool:
    return name in _ORBIT or (name.startswith("ultimate_bound_") and name[15:].isdigit())


def convergence(metrics: Mapping[str, Any], ok, tolerance: float, window=None) -> dict | None:
    """Whether runs of one loop converge to one orbit although their tail metrics differ.

    Meant for runs that differ only in their initial states and disturbance phases (one
    plant, one graph, no noise): runs of an uncertain loop need not share an orbit at all.
    The per-run tail maximum (``ultimate_bound``) and the maximum over the window of the
    same length before it (``previous_window_max``) give the spread over the runs at two
    times one window length apart. The runs count as converging when that spread shrinks
    by :data:`CONTRACTION` or more from one window to the next and the previous window's
    maxima explain the tail's (:data:`UNEXPLAINED`): then the spread is the initial
    transient dying out, whereas runs that differ in their steady state keep their spread.
    At that rate it falls to the numerical error ``tolerance`` after ``log(tolerance / s) /
    log(ratio)`` more windows (``s`` the tail's relative spread); a transient's slowest
    modes outlast its faster ones, so that count is a lower estimate.

    Args:
        metrics: per-run columns; ok: the runs counted (boolean mask).
        tolerance: the relative error below which a spread is round-off.
        window: ``(tail, horizon)`` in seconds, to turn windows into a horizon; optional.

    Returns:
        None when the columns are missing, fewer than three runs count, a spread is zero
        or the runs do not converge; else ``{"ratio", "unexplained", "tail_spread",
        "previous_spread", "windows", "horizon"}`` (``horizon`` None without ``window``).
    """
    if "ultimate_bound" not in metrics or "previous_window_max" not in metrics:
        return None
    ub = np.asarray(metrics["ultimate_bound"], np.float64)[ok]
    prev = np.asarray(metrics["previous_window_max"], np.float64)[ok]
    both = np.isfinite(ub) & np.isfinite(prev)
    ub, prev = ub[both], prev[both]
    r_ub, r_prev = _range(ub), _range(prev)
    if ub.size < 3 or not (r_ub > 0 and r_prev > 0):
        return None
    ratio = r_ub / r_prev
    line = np.polyval(np.polyfit(prev, ub, 1), prev)
    unexplained = _range(ub - line) / r_ub
    if not (ratio <= CONTRACTION and unexplained <= UNEXPLAINED):
        return None
    med = abs(float(np.median(ub)))
    rel = r_ub / max(med, np.finfo(np.float64).tiny)
    windows = max(0, math.ceil(math.log(tolerance / rel) / math.log(ratio)))
    horizon = None
    if window is not None:
        tail, total = (float(w) for w in window)
        horizon = total + windows * tail
    return {
        "ratio": ratio,
        "unexplained": unexplained,
        "tail_spread": rel,
        "previous_spread": r_prev / max(med, np.finfo(np.float64).tiny),
        "windows": windows,
        "horizon": horizon,
    }


def spread_report(
    metrics: Mapping[str, Any],
    numerical_error: float | None = None,
    window=None,
    one_loop: bool = False,
) -> dict[str, Any]:
    """The study-level verdict on the spread of every result metric, with the words.

    Args:
        metrics: per-run columns (``failed`` and the metric columns); failed runs, the
            other excluded runs (:func:`formjax.metrics.included_runs`) and non-finite
            values are left out.
        numerical_error: as in :func:`spread`.
        window: ``(tail, horizon)`` of the study in seconds (optional): with it, the note
            on converging runs names the horizon at which their tail would be one value.
        one_loop: the runs share one loop (plant, graph, no noise or other uncertainty)
            and differ only in initial states and disturbances; only then is their
            convergence to one orbit assessed (:func:`convergence`).

    Returns:
        ``{"tolerance", "numerical_error", "metrics": {name: Spread.to_dict()}, "one_value":
        [names], "converging", "convergence", "note"}``: ``one_value`` lists the tail and
        transient metrics that are one value; ``note`` says in words what that means (None
        when every metric has a distribution). When tail metrics are one value, every run
        has ended on the same steady-state response (a periodic orbit): the sampled initial
        states and disturbance phases were forgotten before the tail window, and only the
        uncertainty models (``[uncertainty]`` of a scenario) can make the runs differ there.
        When the formation error's tail metrics still differ but their spread shrinks
        window by window (:func:`convergence`), the runs are on their way to that orbit:
        ``converging`` lists those metrics, ``convergence`` has the measured contraction
        (None otherwise), and the note says so with the horizon that would settle it.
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
    tol = _tolerance(numerical_error)
    moving = [n for n, sp in per.items() if _orbit(n) and not sp.one_value]
    # measured on the ultimate bound: only while it still differs over the runs
    conv = (
        convergence(metrics, ok, tol, window) if "ultimate_bound" in moving and one_loop else None
    )
    converging = moving if conv is not None else []
    sentences = []
    if converging:
        where = "" if conv["horizon"] is None else f": --horizon {conv['horizon']:g} or longer"
        already = (
            f"; {_names(tail)} {'is' if len(tail) == 1 else 'are'} one value already"
            if tail
            else ""
        )
        sentences.append(
            f"every run approaches the same periodic orbit: {_names(converging)} still "
            f"differ over the runs (relative spread {conv['tail_spread']:.2g} in the tail, "
            f"{conv['previous_spread']:.2g} in the window before it), but the spread shrinks "
            f"{1 / conv['ratio']:.3g}-fold per window, so it is the initial transient dying "
            "out, not a distribution of the steady state (at that rate it reaches the "
            f"numerical error {tol:.2g} {conv['windows']} windows later at the earliest"
            f"{where}){already}; the initial states and disturbance phases are being "
            "forgotten, and robustness has to come from the uncertainty models (--scenario "
            "with an [uncertainty] table: link failures, noise, plant and parameter errors)"
        )
    elif tail:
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
        "tolerance": tol,
        "numerical_error": None if numerical_error is None else float(numerical_error),
        "metrics": {n: sp.to_dict() for n, sp in per.items()},
        "one_value": one,
        "converging": converging,
        "convergence": conv,
        "note": "; ".join(sentences) + "." if sentences else None,
    }


def _names(names: Sequence[str]) -> str:
    """``a, b and c``, with the per-follower bounds folded into one entry."""
    followers = [n for n in names if n.startswith("ultimate_bound_")]
    rest = [n for n in names if n not in followers]
    if followers:
        rest.append("ultimate_bound_" + ", _".join(n[len("ultimate_bound_") :] for n in followers))
    return rest[0] if len(rest) == 1 else ", ".join(rest[:-1]) + " and " + rest[-1]
