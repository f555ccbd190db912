"""Statistics robustness studies report: exceedance probabilities, bootstrap intervals, CVaR.

- :func:`exceedance`: the probability that a run's ultimate bound exceeds a threshold, with
  the exact (Clopper-Pearson) binomial interval. Failed (diverged) runs count as exceeding
  by default: a run that diverged certainly left any finite bound (they are also reported).
- :func:`bootstrap_quantiles`: percentile-bootstrap intervals on reported quantiles,
  seeded and vectorised over resamples (in blocks, so memory stays bounded).
- :func:`spread` / :func:`spread_report`: whether a metric's spread over the runs is below
  its numerical error, so the study measured one value rather than a distribution (and the
  words that say so in the summary, the printed table and the plot).

Scenario sweeps, which report these statistics per swept value, are in
:mod:`formjax.scenario_sweeps`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from .spread import SPREAD_FLOOR, Spread, metric_kind, spread, spread_report

__all__ = [
    "SPREAD_FLOOR",
    "Exceedance",
    "Spread",
    "bootstrap_cvar",
    "bootstrap_quantiles",
    "clopper_pearson",
    "cvar",
    "exceedance",
    "metric_kind",
    "paired_bootstrap_cvar_difference",
    "spread",
    "spread_report",
]


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial interval for a proportion ``k / n``.

    ``lo = Beta^-1(alpha/2; k, n - k + 1)`` (0 when k = 0) and
    ``hi = Beta^-1(1 - alpha/2; k + 1, n - k)`` (1 when k = n), alpha = 1 - confidence.

    Raises:
        ValueError: unless ``0 <= k <= n``, ``n >= 1`` and ``0 < confidence < 1``.

    Example:
        >>> lo, hi = clopper_pearson(0, 100)
        >>> lo, round(hi, 4)
        (0.0, 0.0362)
    """
    from scipy.stats import beta

    k, n = _count("k", k), _count("n", n)
    if n < 1 or k > n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k = {k}, n = {n}")
    if not 0 < confidence < 1:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}")
    alpha = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def _count(name, v) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
        raise ValueError(f"`{name}` must be a non-negative integer, got {v!r}")
    return int(v)


@dataclasses.dataclass(frozen=True)
class Exceedance:
    """P(metric > threshold) over a study's runs, with its exact interval.

    Attributes:
        threshold: the user's threshold.
        metric: the per-run column compared (default ``ultimate_bound``).
        exceed: runs above the threshold (failed runs included when ``failed="exceed"``).
        runs: runs counted (all, or the non-failed ones with ``failed="exclude"``).
        failures: failed runs in the study (always reported).
        probability: ``exceed / runs``.
        interval: Clopper-Pearson ``(lo, hi)`` at ``confidence``.
        confidence: the interval's level.
        failed: how failed runs were counted (``"exceed"`` or ``"exclude"``).
    """

    threshold: float
    metric: str
    exceed: int
    runs: int
    failures: int
    probability: float
    interval: tuple[float, float]
    confidence: float
    failed: str

    def to_dict(self) -> dict:
        """JSON-friendly fields."""
        return dataclasses.asdict(self)


def _metrics(metrics_or_result) -> Mapping[str, np.ndarray]:
    m = getattr(metrics_or_result, "metrics", metrics_or_result)
    if not isinstance(m, Mapping):
        raise TypeError(
            f"expected a StudyResult or its per-run `metrics` dict, got {type(m).__name__}"
        )
    return m


def exceedance(
    metrics_or_result,
    threshold: float,
    *,
    metric: str = "ultimate_bound",
    confidence: float = 0.95,
    failed: str = "exceed",
) -> Exceedance:
    """Probability that a run's ``metric`` exceeds ``threshold``, with a Clopper-Pearson interval.

    Args:
        metrics_or_result: a :class:`~formjax.StudyResult` or its ``metrics`` dict (needs the
            ``failed`` column and ``metric``).
        threshold: a finite number.
        metric: the per-run column (default ``ultimate_bound``).
        confidence: the interval's level (default 0.95).
        failed: ``"exceed"`` (default: a diverged run exceeds any bound) or ``"exclude"``.

    Raises:
        ValueError: on an unknown column, a non-finite threshold, or no run to count.
    """
    m = _metrics(metrics_or_result)
    threshold = float(threshold)
    if not np.isfinite(threshold):
        raise ValueError(f"`threshold` must be finite, got {threshold!r}")
    if failed not in ("exceed", "exclude"):
        raise ValueError(f"`failed` must be 'exceed' or 'exclude', got {failed!r}")
    for col in ("failed", metric):
        if col not in m:
            raise ValueError(f"`{col}` is not a per-run column; have {sorted(m)}")
    from .metrics import included_runs

    bad = ~included_runs(m)  # failed, growing or leaderless
    vals = np.asarray(m[metric], np.float64)
    ok = ~bad & np.isfinite(vals)
    above = ok & (vals > threshold)
    if failed == "exceed":
        k, n = int(above.sum() + (~ok).sum()), int(vals.size)
    else:
        k, n = int(above.sum()), int(ok.sum())
    if n == 0:
        raise ValueError("no run to count (every run failed and failed='exclude')")
    return Exceedance(
        threshold=threshold,
        metric=metric,
        exceed=k,
        runs=n,
        failures=int(bad.sum()),
        probability=k / n,
        interval=clopper_pearson(k, n, confidence),
        confidence=float(confidence),
        failed=failed,
    )


def cvar(values, alpha: float) -> float:
    """Empirical CVaR_alpha: the mean of the worst ``ceil((1 - alpha) n)`` values.

    Raises:
        ValueError: on an empty or non-finite sample, or alpha outside (0, 1).

    Example:
        >>> cvar([1.0, 2.0, 3.0, 4.0], 0.5)
        3.5
    """
    x = _finite_sample(values)
    if not 0.0 < float(alpha) < 1.0:
        raise ValueError(f"`alpha` must lie in (0, 1), got {alpha!r}")
    k = max(1, int(np.ceil((1.0 - float(alpha)) * x.size - 1e-9)))
    return float(np.mean(np.sort(x)[-k:]))


def _finite_sample(values) -> np.ndarray:
    x = np.asarray(values, np.float64).reshape(-1)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(
            "`values` must be a non-empty finite sample (drop failed runs first), got "
            f"{x.size} values, {int(np.sum(~np.isfinite(x)))} non-finite"
        )
    return x


def _cvar_resamples(samples, alpha, confidence, n_boot, seed, block) -> np.ndarray:
    """``(n_boot, len(samples))`` CVaR_alpha of each sample on the same resampled run
    indices (``default_rng(seed)``, ``block`` resamples at a time)."""
    if not 0 < confidence < 1:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}")
    n_boot, block = _count("n_boot", n_boot), max(1, _count("block", block))
    n = samples[0].size
    k = max(1, int(np.ceil((1.0 - float(alpha)) * n - 1e-9)))
    rng = np.random.default_rng(seed)
    stats = np.empty((n_boot, len(samples)))
    for start in range(0, n_boot, block):
        m = min(block, n_boot - start)
        idx = rng.integers(0, n, size=(m, n))
        for j, x in enumerate(samples):
            top = np.partition(x[idx], n - k, axis=1)[:, -k:]
            stats[start : start + m, j] = np.mean(top, axis=1)
    return stats


# bootstrap_cvar's keyword options and defaults, shared by the paired difference
_BOOTSTRAP = {"n_boot": 2000, "confidence": 0.95, "seed": 0, "block": 256}


def _percentiles(stats, confidence) -> tuple[float, float]:
    q = (1 - confidence) / 2 * 100
    lo, hi = np.percentile(stats, [q, 100 - q])
    return float(lo), float(hi)


def bootstrap_cvar(
    values,
    alpha: float,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    block: int = 256,
) -> tuple[float, float, float]:
    """Percentile-bootstrap interval of the empirical CVaR_alpha: ``(estimate, lo, hi)``.

    Resamples with replacement ``n_boot`` times (``default_rng(seed)``, ``block`` at a
    time; each resample's CVaR is the mean of its top ``ceil((1 - alpha) n)`` values).
    """
    x = _finite_sample(values)
    est = cvar(x, alpha)
    stats = _cvar_resamples([x], alpha, confidence, n_boot, seed, block)[:, 0]
    return (est, *_percentiles(stats, confidence))


def paired_bootstrap_cvar_difference(a, b, alpha: float, **bootstrap) -> tuple[float, float, float]:
    """``CVaR_alpha(b) - CVaR_alpha(a)`` with a paired percentile-bootstrap interval:
    ``(estimate, lo, hi)``; ``bootstrap``: the keyword options of :func:`bootstrap_cvar`
    (``n_boot``, ``confidence``, ``seed``, ``block``), with its defaults.

    ``a[i]`` and ``b[i]`` are two designs' values on the same run i (common random
    numbers), so each resample draws run indices and takes both designs' values of those
    runs: the interval reflects the difference's own spread, which is narrower than two
    separate intervals when the designs' values are correlated across runs. Runs where
    either value is not finite are refused (drop them from both first).
    """
    x, y = _finite_sample(a), _finite_sample(b)
    if x.size != y.size:
        raise ValueError(f"`a` and `b` must be paired (same size), got {x.size} and {y.size}")
    opts = {**_BOOTSTRAP, **bootstrap}
    if set(opts) != set(_BOOTSTRAP):
        raise TypeError(f"unknown bootstrap options {sorted(set(opts) - set(_BOOTSTRAP))}")
    est = cvar(y, alpha) - cvar(x, alpha)
    stats = _cvar_resamples(
        [x, y], alpha, opts["confidence"], opts["n_boot"], opts["seed"], opts["block"]
    )
    return (est, *_percentiles(stats[:, 1] - stats[:, 0], opts["confidence"]))


def bootstrap_quantiles(
    values,
    q: Sequence[float] = (50, 95, 99),
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    block: int = 256,
) -> dict[float, tuple[float, float, float]]:
    """Percentile-bootstrap intervals of quantiles: ``{q: (estimate, lo, hi)}``.

    Resamples the values with replacement ``n_boot`` times (NumPy ``default_rng(seed)``,
    ``block`` resamples at a time, all quantiles of a block in one ``np.percentile`` call)
    and takes the ``(1 -/+ confidence) / 2`` percentiles of each quantile's bootstrap
    distribution. Non-finite values are rejected: drop failed runs first (and count them).

    Raises:
        ValueError: on an empty or non-finite sample, or q outside [0, 100].
    """
    x = np.asarray(values, np.float64).reshape(-1)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(
            "`values` must be a non-empty finite sample (drop failed runs first), got "
            f"{x.size} values, {int(np.sum(~np.isfinite(x)))} non-finite"
        )
    qs = np.asarray(q, np.float64).reshape(-1)
    if np.any((qs < 0) | (qs > 100)):
        raise ValueError(f"`q` must be percentiles in [0, 100], got {qs.tolist()}")
    if not 0 < confidence < 1:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}")
    n_boot, block = _count("n_boot", n_boot), max(1, _count("block", block))
    rng = np.random.default_rng(seed)
    stats = np.empty((n_boot, qs.size))
    for start in range(0, n_boot, block):
        b = min(block, n_boot - start)
        idx = rng.integers(0, x.size, size=(b, x.size))
        stats[start : start + b] = np.percentile(x[idx], qs, axis=1).T
    a = (1 - confidence) / 2 * 100
    lo, hi = np.percentile(stats, [a, 100 - a], axis=0)
    est = np.percentile(x, qs)
    return {
        float(qq): (float(e), float(low), float(high))
        for qq, e, low, high in zip(qs, est, lo, hi, strict=True)
    }
