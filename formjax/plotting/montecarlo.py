"""Plots of Monte Carlo studies (matplotlib imported lazily; every function returns the figure)."""

from __future__ import annotations

import textwrap

import numpy as np

from ..metrics import included_runs

__all__ = [
    "plot_bound_distribution",
    "plot_bound_vs_amplitude",
    "plot_error_band",
    "plot_sweep",
]


def _axes(ax, ncols=1, figsize=(6, 4)):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax.figure, ax
    fig, ax = plt.subplots(1, ncols, figsize=figsize, constrained_layout=True)
    return fig, ax


def _good(metrics, name):
    ok = included_runs(metrics)
    return np.asarray(metrics[name], float)[ok]


def plot_bound_distribution(
    metrics, *, certified_bound=None, numerical_error=None, convergence=None, ax=None, bins=60
):
    """Histogram and ECDF of the ultimate bound over the successful runs.

    When every run's bound is the same to within the numerical error
    (:func:`formjax.statistics.spread`), there is no distribution to draw: the histogram is
    replaced by the single value with its error bar, and the second panel says in words
    what that means (the runs have forgotten their initial states within the tail). When
    the bounds still differ but their spread shrinks window by window
    (:func:`formjax.spread.convergence`), the title says the runs are converging to one orbit.

    Args:
        metrics: per-run columns (``failed`` and ``ultimate_bound`` at least).
        certified_bound: drawn as a vertical line when given (e.g. Theorem 1's bound). A
            bound far beyond the data (more than 1.5 times the largest run) is not drawn to
            scale, which would squeeze the data into a sliver: the axes keep the data's
            range and an arrow at the right edge gives the bound's value.
        numerical_error: the study's estimated relative error
            (``summary["spread"]["numerical_error"]``); None: the spread floor only.
        convergence: the study's ``summary["spread"]["convergence"]``: when given (runs
            still converging to one orbit), the histogram's title says so.
        ax: a pair of axes ``(hist, ecdf)``; new ones when None.
    """
    from ..spread import spread

    fig, axes = _axes(ax, ncols=2, figsize=(10, 4))
    h, e = axes
    ub = _good(metrics, "ultimate_bound")
    ub = ub[np.isfinite(ub)]
    n_fail = int(np.sum(metrics["failed"]))
    sp = spread(ub, numerical_error) if ub.size else None
    xs = np.sort(ub)
    if sp is not None and sp.one_value:
        h.errorbar([sp.value], [ub.size], xerr=[sp.error], fmt="o", color="C0", capsize=6)
        h.set_ylim(0, 1.25 * ub.size)
        h.set_xlim(sp.value - 4 * sp.error, sp.value + 4 * sp.error)
        h.ticklabel_format(axis="x", useOffset=False)  # the value itself, not an offset
        h.locator_params(axis="x", nbins=4)
        h.set_xlabel("ultimate bound  max ||e(t)||, t in tail window")
        h.set_ylabel("runs")
        h.set_title(f"one value: {sp.value:.6g} +- {sp.error:.2g} in all {ub.size} runs")
        e.set_axis_off()
        e.text(
            0.0,
            0.5,
            "\n".join(
                textwrap.wrap(
                    f"Every run ends on the same periodic orbit: the {ub.size} bounds agree to "
                    f"a relative spread of {sp.relative_spread:.2g}, within the numerical "
                    f"error {sp.tolerance:.2g} ({n_fail} failed runs excluded). The initial "
                    "states and disturbance phases are forgotten within the tail, so there "
                    "is no distribution to plot; robustness has to come from the "
                    "uncertainty models (--scenario with an [uncertainty] table).",
                    width=52,
                )
            ),
            transform=e.transAxes,
            va="center",
            fontsize=9,
        )
        panels = (h,)
    else:
        h.hist(ub, bins=bins, color="C0", alpha=0.8)
        h.set_xlabel("ultimate bound  max ||e(t)||, t in tail window")
        h.set_ylabel("runs")
        e.step(xs, np.arange(1, xs.size + 1) / max(xs.size, 1), where="post")
        e.set_xlabel("ultimate bound")
        e.set_ylabel("ECDF")
        title = f"{ub.size} runs ({n_fail} failed, excluded)"
        conv = convergence
        if conv is not None:  # the spread is the transient's remainder (spread_report)
            shrink = 1 / conv["ratio"]
            title += f"\nconverging to one orbit: spread shrinks {shrink:.3g}x per window"
        h.set_title(title, fontsize=10 if conv is not None else None)
        panels = (h, e)
    if certified_bound is not None and np.isfinite(certified_bound):
        top = float(xs[-1]) if xs.size else 0.0
        label = f"certified {certified_bound:.3g}"
        for a in panels:
            if xs.size == 0 or certified_bound <= 1.5 * top:
                a.axvline(certified_bound, color="C3", ls="--", label=label)
                if len(panels) == 1:
                    a.set_xlim(right=max(a.get_xlim()[1], certified_bound * 1.02))
                continue
            a.set_xlim(right=top * 1.05 + 1e-300)
            a.annotate(
                f"{label}\n({certified_bound / top:.3g} x the largest run)",
                xy=(1.0, 0.6),
                xycoords="axes fraction",
                xytext=(-40, 0),
                textcoords="offset points",
                ha="right",
                va="center",
                color="C3",
                fontsize=8,
                arrowprops={"arrowstyle": "->", "color": "C3"},
            )
        if len(panels) == 1:  # the single value: keep it clear of the left edge
            lo, hi = h.get_xlim()
            h.set_xlim(min(lo, sp.value - 0.15 * (hi - lo)), hi)
        legend_ax = panels[-1]
        if legend_ax.get_legend_handles_labels()[0]:
            legend_ax.legend(loc="lower right")
    return fig


def plot_error_band(t, error_norm, *, ax=None):
    """Median and 5-95 % band of ||e(t)|| over a subsample of runs (log scale).

    Args:
        t: ``(T,)`` observation times.
        error_norm: ``(T, runs)`` values of ||e(t)||.
    """
    fig, ax = _axes(ax)
    en = np.asarray(error_norm, float)
    lo, med, hi = np.nanpercentile(en, [5, 50, 95], axis=1)
    ax.fill_between(t, lo, hi, alpha=0.3, label="5-95 %")
    ax.plot(t, med, label="median")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("||e(t)||")
    ax.set_title(f"formation error over {en.shape[1]} runs")
    ax.legend()
    return fig


def plot_bound_vs_amplitude(metrics, *, ax=None):
    """Ultimate bound against the largest disturbance amplitude max_i ||w_i(0)|| of each run."""
    fig, ax = _axes(ax)
    ok = included_runs(metrics)
    ax.scatter(
        np.asarray(metrics["disturbance_amplitude"])[ok],
        np.asarray(metrics["ultimate_bound"])[ok],
        s=3,
        alpha=0.4,
    )
    ax.set_xlabel("disturbance amplitude  max_i ||w_i(0)||")
    ax.set_ylabel("ultimate bound")
    return fig


def plot_sweep(result, *, ax=None, certified=None):
    """Ultimate bound against the swept parameter(s) of a :class:`~formjax.sweeps.SweepResult`.

    One parameter: median with the 5-95 % band and the maximum. Two parameters: a
    heat map of the median (log colour scale).
    """
    fig, ax = _axes(ax)
    st = result.stats
    if len(result.names) == 1:
        x = result.values[0]
        ax.fill_between(x, st["p5"], st["p95"], alpha=0.3, label="5-95 %")
        ax.plot(x, st["p50"], marker="o", label="median")
        ax.plot(x, st["max"], ls=":", label="max")
        if certified is not None:
            ax.plot(x, certified, color="C3", ls="--", label="certified")
        ax.set_xlabel(result.names[0])
        ax.set_ylabel("ultimate bound")
        ax.set_yscale("log")
        ax.legend()
    else:
        from matplotlib.colors import LogNorm

        x, y = result.values
        med = np.where(st["p50"] > 0, st["p50"], np.nan)
        im = ax.pcolormesh(y, x, med, shading="auto", norm=LogNorm())
        fig.colorbar(im, ax=ax, label="median ultimate bound")
        ax.set_xlabel(result.names[1])
        ax.set_ylabel(result.names[0])
    return fig
