"""Figures of Section 5 of the paper (Figs. 2-6) from a simulated :class:`Trajectory`.

All functions take an optional ``ax=`` (one Axes, or a pair for two-panel figures),
return the matplotlib Figure and never call ``plt.show()``. matplotlib is imported
inside each function, so importing formjax does not import it. Followers are numbered
1..N as in the paper; the leader is agent 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "plot_formation_errors",
    "plot_observer_errors",
    "plot_snapshots",
    "plot_trajectories",
    "section5_figures",
]


def _axes(ax, count: int = 1, figsize=(6.0, 5.0)):
    import matplotlib.pyplot as plt

    if ax is None:
        fig, axes = plt.subplots(1, count, figsize=figsize, squeeze=False, layout="constrained")
        axes = list(axes[0])
    else:
        axes = list(ax) if isinstance(ax, Sequence | np.ndarray) else [ax]
        if len(axes) != count:
            raise ValueError(
                f"`ax` must be {count} matplotlib Axes for this figure, got {len(axes)}"
            )
        fig = axes[0].figure
    return fig, axes


def _colors(n):
    import matplotlib.pyplot as plt

    cycle = plt.rcParams["axes.prop_cycle"].by_key().get("color", ["C0", "C1", "C2", "C3"])
    return [cycle[i % len(cycle)] for i in range(n)]


def _window(ts, t_min, t_max):
    ts = np.asarray(ts)
    hi = ts[-1] if t_max is None else t_max
    return (ts >= t_min - 1e-9) & (ts <= hi + 1e-9)


def plot_trajectories(traj, *, t_min: float = 0.0, t_max: float | None = 20.0, ax=None, title=None):
    """Fig. 2: the leader's and the followers' paths in the x1-x2 plane.

    Args:
        traj: a :class:`~formjax.simulate.Trajectory` of one run (n >= 2).
        t_min, t_max: the time window drawn (s); ``t_max=None`` draws to the end.
        ax: an Axes to draw into (default: a new figure).
        title: optional title (default names the window).

    Returns:
        The Figure. Circles mark the start of each path, squares its end.
    """
    fig, (ax,) = _axes(ax)
    sel = _window(traj.ts, t_min, t_max)
    x = np.asarray(traj.ys.x)[sel]
    x0 = np.asarray(traj.ys.leader)[sel]
    N = x.shape[1]
    for i, col in enumerate(_colors(N)):
        ax.plot(x[:, i, 0], x[:, i, 1], color=col, lw=1.2, label=f"follower {i + 1}")
        ax.plot(x[0, i, 0], x[0, i, 1], "o", color=col, ms=5)
        ax.plot(x[-1, i, 0], x[-1, i, 1], "s", color=col, ms=5)
    ax.plot(x0[:, 0], x0[:, 1], "k-", lw=1.5)
    ax.plot(x0[-1, 0], x0[-1, 1], "k*", ms=12, label="leader (agent 0)")
    ax.set_xlabel("$x_{i1}$")
    ax.set_ylabel("$x_{i2}$")
    ts = np.asarray(traj.ts)[sel]
    ax.set_title(title or f"Trajectories, t = {ts[0]:g} to {ts[-1]:g} s (o start, \u25a1 end)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def plot_snapshots(traj, times=(0.0, 5.0, 10.0, 15.0, 20.0), *, ax=None):
    """Fig. 3: the formation at given times, one panel per time.

    Each panel draws the followers (numbered, joined 1-2-...-N-1) at the saved time
    nearest to the requested one, their desired positions ``x_0 + d_i`` (hollow
    circles) and the leader (a star). Panels after the first share their axis limits,
    so the convergence to the rotating formation is visible.

    Args:
        traj: a Trajectory of one run.
        times: snapshot times (s), each within the saved range.
        ax: a sequence of ``len(times)`` Axes (default: a new figure in one row).

    Returns:
        The Figure.

    Raises:
        ValueError: if a requested time lies outside the saved times.
    """
    times = tuple(float(t) for t in times)
    fig, axes = _axes(ax, len(times), figsize=(3.3 * len(times), 3.8))
    ts = np.asarray(traj.ts)
    x = np.asarray(traj.ys.x)
    x0 = np.asarray(traj.ys.leader)
    target = x - np.asarray(traj.formation_error)  # x_0 + d_i
    cols = _colors(x.shape[1])
    ks = []
    for t in times:
        if not ts[0] - 1e-9 <= t <= ts[-1] + 1e-9:
            raise ValueError(f"snapshot time {t} s is outside the saved times [{ts[0]}, {ts[-1]}]")
        ks.append(int(np.argmin(np.abs(ts - t))))
    later = [k for k in ks if k != 0]
    if later:
        pts = np.concatenate([x[later].reshape(-1, 2), target[later].reshape(-1, 2)])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.15 * np.maximum(hi - lo, 1e-6)
        limits = (lo - pad, hi + pad)
    for a, k in zip(axes, ks, strict=True):
        pts = x[k]
        ring = np.vstack([pts, pts[:1]])
        a.plot(ring[:, 0], ring[:, 1], "-", color="0.5", lw=0.8)
        for i, col in enumerate(cols):
            a.plot(*target[k, i, :2], "o", mfc="none", mec=col, ms=10, mew=1.0)
            a.plot(*pts[i, :2], "o", color=col, ms=6)
            a.annotate(
                str(i + 1),
                pts[i, :2],
                textcoords="offset points",
                xytext=(5, 5),
                fontsize=9,
                color=col,
                fontweight="bold",
            )
        a.plot(x0[k, 0], x0[k, 1], "k*", ms=11)
        a.set_title(f"t = {ts[k]:g} s")
        a.set_xlabel("$x_{i1}$")
        a.grid(True, alpha=0.3)
        if k != 0 and later:
            a.set_xlim(limits[0][0], limits[1][0])
            a.set_ylim(limits[0][1], limits[1][1])
    axes[0].set_ylabel("$x_{i2}$")
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], ls="", marker="o", color=c, label=f"follower {i + 1}")
        for i, c in enumerate(cols)
    ]
    handles += [
        Line2D([], [], ls="", marker="o", mfc="none", mec="k", ms=9, label="desired $x_0 + d_i$"),
        Line2D([], [], ls="", marker="*", color="k", ms=10, label="leader"),
    ]
    axes[-1].legend(handles=handles, loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8)
    return fig


def plot_formation_errors(
    traj, component: int = 0, *, t_max: float = 20.0, zoom: float | None = 5.0, ax=None
):
    """Figs. 4 and 5: the formation errors e_i of one state component against time.

    Args:
        traj: a Trajectory of one run.
        component: 0 for state 1 (Fig. 4), 1 for state 2 (Fig. 5).
        t_max: end of the full-range panel (s).
        zoom: end of the zoomed panel (s), ``None`` for the full range only.
        ax: one Axes (``zoom=None``) or two (full range, zoom).

    Returns:
        The Figure.
    """
    n = traj.formation_error.shape[-1]
    if not 0 <= component < n:
        raise ValueError(f"`component` must be in [0, {n - 1}], got {component}")
    count = 1 if zoom is None else 2
    fig, axes = _axes(ax, count, figsize=(11.0, 4.0) if count == 2 else (6.0, 4.0))
    e = np.asarray(traj.formation_error)[..., component]
    ts = np.asarray(traj.ts)
    ends = [t_max] if zoom is None else [t_max, zoom]
    for a, end in zip(axes, ends, strict=True):
        sel = _window(ts, 0.0, end)
        for i, col in enumerate(_colors(e.shape[1])):
            a.plot(ts[sel], e[sel, i], color=col, lw=1.2, label=f"follower {i + 1}")
        a.axhline(0.0, color="k", lw=0.5)
        a.set_xlabel("t (s)")
        a.set_ylabel(f"$e_{{i{component + 1}}}$")
        a.set_title(f"Formation error of state {component + 1}, 0-{end:g} s")
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    return fig


def plot_observer_errors(traj, *, t_max: float = 20.0, zoom_from: float | None = 1.0, ax=None):
    """Fig. 6: the disturbance-estimation errors w_hat_i - w_i, one column per component.

    In the paper's example the errors start in the hundreds or thousands
    (w_hat(0) = L z(0) with z(0) large) and then decay slowly (tau ~ 11.5 s), so a
    second row repeats each panel from ``zoom_from`` seconds on with its own y range.

    Args:
        traj: a Trajectory of one run.
        t_max: end of the time window (s).
        zoom_from: start of the zoomed row (s); ``None`` for the full-range row only.
        ax: ``s`` Axes (no zoom) or ``2 s`` Axes (full-range row first), s the number
            of disturbance components.

    Returns:
        The Figure.
    """
    import matplotlib.pyplot as plt

    w = np.asarray(traj.observer_error)
    s = w.shape[-1]
    rows = 1 if zoom_from is None else 2
    if ax is None:
        fig, grid = plt.subplots(
            rows, s, figsize=(5.5 * s, 3.6 * rows), squeeze=False, layout="constrained"
        )
        axes = list(grid.ravel())
    else:
        fig, axes = _axes(ax, rows * s)
    ts = np.asarray(traj.ts)
    starts = [0.0] if zoom_from is None else [0.0, zoom_from]
    for r, t_lo in enumerate(starts):
        sel = _window(ts, t_lo, t_max)
        for k in range(s):
            a = axes[r * s + k]
            for i, col in enumerate(_colors(w.shape[1])):
                a.plot(ts[sel], w[sel, i, k], color=col, lw=1.2, label=f"follower {i + 1}")
            a.axhline(0.0, color="k", lw=0.5)
            a.set_xlabel("t (s)")
            a.set_ylabel(f"$\\hat w_{{i{k + 1}}} - w_{{i{k + 1}}}$")
            a.set_title(f"Component {k + 1}, {t_lo:g}-{t_max:g} s" + (" (zoom)" if r == 1 else ""))
            a.grid(True, alpha=0.3)
            a.legend(loc="best", fontsize=8)
    return fig


def section5_figures(traj, *, t_max: float = 20.0, zoom: float = 5.0, gamma=None) -> dict:
    """Figs. 2-6 of the paper from one run, keyed by the PNG file names ``formjax paper`` uses.

    Args:
        traj: a Trajectory of one run saved at least up to ``t_max``.
        t_max: end of the time axes (s); the snapshots are at 0, 1/4, 1/2, 3/4 and all of it.
        zoom: end of the zoomed panel of Figs. 4-5 (s, capped at ``t_max``).
        gamma: shown in the titles when given.

    Returns:
        ``{file name: Figure}``; close them after saving.
    """
    import matplotlib.pyplot as plt

    g = "" if gamma is None else f" (gamma = {float(gamma):g})"
    figs = {}
    fig, axes = plt.subplots(1, 2, figsize=(12.0, 5.5), layout="constrained")
    plot_trajectories(traj, t_max=t_max, ax=axes[0])
    plot_trajectories(
        traj,
        t_min=t_max / 2,
        t_max=t_max,
        ax=axes[1],
        title=f"Steady formation, t = {t_max / 2:g} to {t_max:g} s",
    )
    fig.suptitle(f"Fig. 2: trajectories in the $x_1$-$x_2$ plane{g}")
    figs["fig2_trajectories.png"] = fig

    fig = plot_snapshots(traj, tuple(t_max * k / 4 for k in range(5)))
    fig.suptitle(
        "Fig. 3: formation snapshots (numbers: followers; hollow: desired $x_0 + d_i$; "
        "\u2605: leader)"
    )
    figs["fig3_snapshots.png"] = fig

    for comp, num in ((0, 4), (1, 5)):
        fig = plot_formation_errors(traj, comp, t_max=t_max, zoom=min(zoom, t_max))
        fig.suptitle(f"Fig. {num}: formation errors of state {comp + 1}{g}")
        figs[f"fig{num}_formation_error_state{comp + 1}.png"] = fig

    fig = plot_observer_errors(traj, t_max=t_max)
    fig.suptitle("Fig. 6: disturbance-estimation errors $\\hat w_i - w_i$")
    figs["fig6_disturbance_estimation_error.png"] = fig
    return figs
