"""Plots of a tuning run (matplotlib imported lazily): paths and bounds before/after."""

from __future__ import annotations

import numpy as np

from .synthesis import figure_and_axes

__all__ = ["plot_bound_comparison", "plot_risk_comparison", "plot_tuning_history"]


def _column(history, key):
    return np.array(
        [np.nan if h.get(key) is None else float(h[key]) for h in history], dtype=np.float64
    )


def plot_tuning_history(result, *, fig=None, axes=None):
    """Loss and design-scalar paths of a :class:`formjax.tuning.TuningResult`.

    Panels: the loss (with, for the empirical mode, the hard tail maximum next to its
    soft surrogate), then c, kappa and p1 (and kappa1 when it was tuned) against the
    step. Rejected steps (the design kept, ``accepted=False``) are marked with crosses.

    Args:
        result: the TuningResult (or anything with ``history`` and ``settings``).
        fig: optional figure to draw into; axes: optional sequence of axes (one per panel).

    Returns:
        The matplotlib figure.
    """
    import matplotlib.pyplot as plt

    hist = result.history
    tuned = list(result.settings.get("tuned", ["c", "kappa", "p1"]))
    names = [n for n in ("c", "kappa", "p1", "kappa1") if n in tuned]
    n_panels = 1 + len(names)
    if axes is None:
        if fig is None:
            fig = plt.figure(figsize=(3.4 * n_panels, 3.2))
        axes = fig.subplots(1, n_panels)
    else:
        fig = axes[0].figure
    axes = np.atleast_1d(axes)
    steps = _column(hist, "step")
    acc = np.array([bool(h.get("accepted", True)) for h in hist])
    ax = axes[0]
    ax.plot(steps, _column(hist, "loss"), "o-", ms=3, label="loss")
    if any("hard_bound" in h for h in hist):
        ax.plot(steps, _column(hist, "hard_bound"), "s--", ms=3, label="hard tail max")
    if (~acc).any():
        ax.plot(steps[~acc], _column(hist, "loss")[~acc], "x", color="k", label="rejected")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{result.mode} loss")
    ax.legend(fontsize=7)
    for ax, name in zip(axes[1:], names, strict=True):
        ax.plot(steps, _column(hist, name), "o-", ms=3)
        if name == "c" and "c_min" in result.settings:
            ax.axhline(result.settings["c_min"], color="r", lw=0.8, ls=":", label="c_min")
            ax.legend(fontsize=7)
        if name != "c":
            ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(name)
    fig.tight_layout()
    return fig


def plot_bound_comparison(heldout, *, certified=None, ax=None):
    """Empirical CDFs of the held-out ultimate bound of each design (before/after).

    Args:
        heldout: a :class:`formjax.tuning.HeldOutResult`.
        certified: optional name -> certified bound, drawn as vertical lines when it is
            within a factor 10 of the largest observed bound (else noted in the legend).
        ax: optional axes.

    Returns:
        The matplotlib figure.
    """
    fig, ax = figure_and_axes(ax, (5.5, 3.8))
    top = 0.0
    for name in heldout.names:
        u = np.sort(heldout.ultimate_bound[name][np.isfinite(heldout.ultimate_bound[name])])
        if u.size == 0:
            continue
        top = max(top, float(u[-1]))
        y = np.arange(1, u.size + 1) / u.size
        mean = heldout.stats[name]["mean"]
        ax.step(u, y, where="post", label=f"{name} (mean {mean:.4g})")
    for name, b in (certified or {}).items():
        if b is None or not np.isfinite(b):
            continue
        if b <= 10 * top:
            ax.axvline(b, ls=":", lw=1, label=f"certified {name}: {b:.3g}")
        else:
            ax.plot([], [], " ", label=f"certified {name}: {b:.3g} (off scale)")
    ax.set_xlabel("ultimate bound  max ||e(t)|| over the tail window")
    ax.set_ylabel("fraction of runs")
    ax.set_title(
        f"held-out runs: {heldout.runs} (seed {heldout.seed}), gamma = {heldout.plant_gamma:g}"
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_risk_comparison(heldout, *, axes=None):
    """Held-out risk of several designs: ECDFs of the bound, and CVaR with its interval.

    Left: the empirical CDF of each design's ultimate bound (the CVaR level and, when the
    evaluation had a threshold, the threshold marked). Right: each design's CVaR_alpha
    with its bootstrap interval, and its exceedance probability with the Clopper-Pearson
    interval when present.

    Args:
        heldout: a :class:`formjax.tuning.HeldOutResult` from ``evaluate_designs``.
        axes: optional pair of axes.

    Returns:
        The matplotlib figure.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    else:
        fig = axes[0].figure
    ax, bx = axes
    names = [n for n in heldout.names if heldout.stats[n].get("n", 0)]
    plot_bound_comparison(heldout, ax=ax)
    threshold = next((heldout.stats[n].get("threshold") for n in names), None)
    if threshold is not None:
        ax.axvline(threshold, color="k", lw=0.8, ls="--", label=f"threshold {threshold:g}")
        ax.legend(fontsize=7)
    y = np.arange(len(names))
    cv = np.array([heldout.stats[n]["cvar"] for n in names])
    lo = np.array([heldout.stats[n]["cvar_lo"] for n in names])
    hi = np.array([heldout.stats[n]["cvar_hi"] for n in names])
    alpha = heldout.stats[names[0]]["alpha"] if names else float("nan")
    bx.errorbar(cv, y, xerr=[cv - lo, hi - cv], fmt="o", capsize=4, label=f"CVaR_{alpha:g}")
    labels = []
    for n in names:
        st = heldout.stats[n]
        lab = n
        if "exceedance" in st:
            lab += (
                f"\nP(b > {st['threshold']:g}) = {st['exceedance']:.3g} "
                f"[{st['exceedance_lo']:.3g}, {st['exceedance_hi']:.3g}]"
            )
        labels.append(lab)
    bx.set_yticks(y, labels, fontsize=7)
    bx.set_xlabel(f"CVaR_{alpha:g} of the bound (bootstrap interval)")
    bx.invert_yaxis()
    fig.tight_layout()
    return fig
