"""Plots of scenario sweeps (:func:`formjax.scenario_sweeps.sweep_scenario`): a figure per field."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_scenario_sweep", "plot_scenario_sweeps"]


def plot_scenario_sweep(table, field: str | None = None, *, ax=None, log_y: bool = True):
    """Quantiles of the ultimate bound against one swept field, with bootstrap intervals.

    Args:
        table: the DataFrame of :func:`~formjax.scenario_sweeps.sweep_scenario`.
        field: which swept field (default: the only one in ``table``).
        ax: an axis to draw on (a new figure when None); a second y axis shows
            P(bound > threshold) with its Clopper-Pearson interval when the table has it.
        log_y: logarithmic y axis for the bound.

    Returns:
        The figure.

    Raises:
        ValueError: if ``field`` is not in the table (or several are and none is named).
    """
    import matplotlib.pyplot as plt

    fields = list(dict.fromkeys(table["field"]))
    if field is None:
        if len(fields) != 1:
            raise ValueError(f"the table sweeps {fields}; name one with `field=`")
        field = fields[0]
    if field not in fields:
        raise ValueError(f"`field` {field!r} is not in the table; swept: {fields}")
    t = table[table["field"] == field]
    x = np.asarray(t["value"], dtype=float)
    order = np.argsort(x)
    x = x[order]
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.5, 4), constrained_layout=True)
    else:
        fig = ax.figure
    qcols = [c for c in t.columns if c.startswith("p") and c[1:].replace(".", "").isdigit()]
    for i, c in enumerate(qcols):
        y = np.asarray(t[c], float)[order]
        lo = np.asarray(t[f"{c}_lo"], float)[order]
        hi = np.asarray(t[f"{c}_hi"], float)[order]
        ax.plot(x, y, "o-", color=f"C{i}", label=f"{c} (bootstrap interval)")
        ax.fill_between(x, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
    fails = np.asarray(t["failures"])[order]
    for xi, fi in zip(x, fails, strict=True):
        if fi:
            ax.annotate(f"{fi} failed", (xi, ax.get_ylim()[1]), ha="center", va="top", color="red")
    ax.set_xlabel(field)
    ax.set_ylabel("ultimate bound of ||e||")
    if log_y:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if "p_exceed" in t.columns:
        ax2 = ax.twinx()
        p = np.asarray(t["p_exceed"], float)[order]
        err = np.vstack(
            [p - np.asarray(t["p_exceed_lo"])[order], np.asarray(t["p_exceed_hi"])[order] - p]
        )
        thr = float(np.asarray(t["threshold"])[0])
        ax2.errorbar(x, p, yerr=err, fmt="s--", color="k", capsize=3, label=f"P(bound > {thr:g})")
        ax2.set_ylabel("exceedance probability (Clopper-Pearson)")
        ax2.set_ylim(-0.02, 1.02)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, fontsize=8, loc="best")
    ax.set_title(f"sweep of {field}: {int(np.asarray(t['runs'])[0])} runs per point")
    return fig


def plot_scenario_sweeps(table) -> dict:
    """One figure per swept field: ``{field: figure}``."""
    return {f: plot_scenario_sweep(table, f) for f in dict.fromkeys(table["field"])}
