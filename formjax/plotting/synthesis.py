"""Plots of Theorem 1's feasibility (matplotlib imported lazily)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_continuation", "plot_feasibility_map", "plot_gamma_profile"]


def _signed_log(m: np.ndarray) -> np.ndarray:
    """sign(m) log10(1 + |m| / 1e-6): a readable scale for margins over many decades."""
    return np.sign(m) * np.log10(1.0 + np.abs(m) / 1e-6)


def figure_and_axes(ax, figsize):
    """``(fig, ax)``: a new figure of ``figsize`` when ``ax`` is None, else ax's figure."""
    import matplotlib.pyplot as plt

    if ax is None:
        return plt.subplots(figsize=figsize)
    return ax.figure, ax


def plot_feasibility_map(fmap, *, fig=None, axes=None):
    """Heat maps of the margins of (12) and (13) over the (kappa, p1) grid.

    Colour is the signed margin on a signed-log scale (positive: the LMI is feasible);
    the black contour outlines where both hold (jointly feasible) and a third panel
    shows the joint verdict.

    Args:
        fmap: a :class:`formjax.synthesis.FeasibilityMap`.
        fig: optional figure to draw into; axes: optional sequence of three axes.

    Returns:
        The matplotlib figure.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        if fig is None:
            fig = plt.figure(figsize=(13, 4.2))
        axes = fig.subplots(1, 3)
    else:
        fig = axes[0].figure
    K, P = np.meshgrid(fmap.kappa, fmap.p1)
    for ax, m, name in zip(axes[:2], (fmap.margin12, fmap.margin13), ("(12)", "(13)"), strict=True):
        z = _signed_log(np.nan_to_num(m, nan=-1.0))
        lim = max(float(np.max(np.abs(z))), 1e-12)
        pcm = ax.pcolormesh(K, P, z, cmap="RdBu", vmin=-lim, vmax=lim, shading="nearest")
        if np.any(m > 0) and np.any(~(m > 0)):
            ax.contour(K, P, (m > 0).astype(float), levels=[0.5], colors="k", linewidths=1)
        fig.colorbar(pcm, ax=ax, label="sign(t) log10(1 + |t|/1e-6)")
        ax.set_title(f"margin t of LMI {name} (blue: feasible)")
    from matplotlib.colors import ListedColormap

    region = (fmap.margin12 > 0).astype(float) + 2.0 * (fmap.margin13 > 0)
    cmap = ListedColormap(["#eeeeee", "#9ecae1", "#fdae6b", "#31a354"])
    axes[2].pcolormesh(K, P, region, cmap=cmap, vmin=-0.5, vmax=3.5, shading="nearest")
    from matplotlib.patches import Patch

    labels = ["neither", "(12) only", "(13) only", "both"]
    axes[2].legend(
        handles=[Patch(color=cmap(i), label=lab) for i, lab in enumerate(labels)],
        loc="lower right",
        fontsize=8,
    )
    verdict = "jointly feasible somewhere" if fmap.any_feasible else "no (kappa, p1) works"
    axes[2].set_title(f"(12) and (13): {verdict}")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("kappa")
        ax.set_ylabel("p1")
    fig.suptitle(
        f"Theorem 1 feasibility: c = {fmap.c:g}, gamma = {fmap.gamma:g}, "
        f"kappa1 = {fmap.kappa1:g}, Q = {fmap.q_choice}"
    )
    fig.tight_layout()
    return fig


def plot_gamma_profile(limit, *, ax=None):
    """gamma*(kappa), the largest certifiable gamma for each kappa (a GammaLimit).

    Returns:
        The matplotlib figure.
    """
    fig, ax = figure_and_axes(ax, (5, 3.5))
    g = np.where(limit.gamma_of_kappa > 0, limit.gamma_of_kappa, np.nan)
    ax.loglog(limit.kappa_grid, g, "-o", ms=3)
    ax.axhline(limit.gamma_max, color="k", ls=":", lw=1)
    ax.plot([limit.kappa], [limit.gamma_max], "r*", ms=10)
    ax.set_xlabel("kappa")
    ax.set_ylabel("largest certifiable gamma")
    ax.set_title(f"c = {limit.c:g}, Q = {limit.q_choice}: gamma_max = {limit.gamma_max:.4g}")
    fig.tight_layout()
    return fig


def plot_continuation(result, *, ax=None):
    """The certified bound against gamma along a design by continuation.

    Certified stages as a line (bound on a log axis), failed stages as crosses on the top axis edge,
    the target gamma dashed and the largest certified gamma dotted.

    Args:
        result: a :class:`formjax.design.Continuation` (``design(...).details``).
        ax: optional axes.

    Returns:
        The matplotlib figure.
    """
    fig, ax = figure_and_axes(ax, (5.5, 3.6))
    g, b = result.path
    fin = np.isfinite(b)
    ax.semilogy(g[fin], b[fin], "o-", ms=4, label="certified stage")
    span = [*g, result.target_gamma]
    if max(span) / min(span) > 10:  # a log axis only where gamma spans decades
        ax.set_xscale("log")
    failed = [s["gamma"] for s in result.stages if not s["accepted"]]
    if failed:
        top = float(np.max(b[fin])) if fin.any() else 1.0
        ax.plot(failed, [top] * len(failed), "rx", label="stage failed")
    ax.axvline(result.target_gamma, color="k", ls="--", lw=1, label="target gamma")
    if not result.reached:
        ax.axvline(result.gamma, color="C1", ls=":", lw=1.5, label="largest certified")
    ax.set_xlabel("gamma")
    ax.set_ylabel("certified limsup ||e||")
    verdict = "reached" if result.reached else f"stopped at {result.gamma:.4g}"
    ax.set_title(f"S-procedure continuation to gamma = {result.target_gamma:g}: {verdict}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
