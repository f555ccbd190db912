"""Plots of the adaptive-gain protocol (matplotlib imported lazily; each returns the figure)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_gains", "plot_protocol_bounds", "plot_protocol_settling"]


def _axes(ax, figsize=(6, 4)):
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=figsize)
        return fig, ax
    return ax.figure, ax


def plot_gains(traj, *, static=None, ax=None, label="c"):
    """The adaptive gains c_i(t) of one run, with static gains as horizontal lines.

    Args:
        traj: a :class:`formjax.Trajectory` from :func:`formjax.simulate_adaptive`.
        static: optional ``{label: c}`` of static coupling gains to draw for reference.
        ax: axes to draw on (a new figure when None).
        label: symbol used in the legend.
    """
    fig, ax = _axes(ax)
    ts, c = np.asarray(traj.ts), np.asarray(traj.ys.c)
    for i in range(c.shape[1]):
        ax.plot(ts, c[:, i], lw=1.2, label=f"${label}_{{{i + 1}}}(t)$")
    for k, (name, value) in enumerate((static or {}).items()):
        ax.axhline(float(value), color="k", ls=("--", ":", "-.")[k % 3], lw=1, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("coupling gain")
    ax.legend(fontsize="small", ncol=2)
    return fig


def _good(comparison, name, column):
    m = comparison.metrics[name]
    return np.asarray(m[column])[~np.asarray(m["failed"])]


def plot_protocol_bounds(comparison, *, ax=None, bins=50):
    """Histograms of the ultimate bound (tail max of ||e||) for each protocol.

    Failed runs are left out and counted in the legend.
    """
    fig, ax = _axes(ax)
    allv = np.concatenate([_good(comparison, n, "ultimate_bound") for n in comparison.protocols])
    edges = np.linspace(allv.min(), allv.max(), bins + 1) if allv.size else bins
    for name in comparison.protocols:
        v = _good(comparison, name, "ultimate_bound")
        failed = int(np.sum(comparison.metrics[name]["failed"]))
        text = f"{name} (failed {failed})" if failed else name
        ax.hist(v, bins=edges, histtype="step", lw=1.4, label=text)
    ax.set_xlabel("ultimate bound: max ||e(t)|| over the tail window")
    ax.set_ylabel("runs")
    ax.legend(fontsize="small")
    return fig


def plot_protocol_settling(comparison, *, ax=None):
    """Box plots of the settling time of each protocol (failed runs left out)."""
    fig, ax = _axes(ax)
    data = [_good(comparison, n, "settling_time") for n in comparison.protocols]
    ax.boxplot(data, vert=False, showfliers=True)
    ax.set_yticks(range(1, len(data) + 1), comparison.protocols, fontsize="small")
    ax.set_xlabel("settling time (s)")
    return fig
