"""Sweeps: the same Monte Carlo study over a grid of scenario parameters.

Every grid point reuses one compiled chunk program (the parameters are traced) and the
same runs, so differences between points are the parameter's effect; each point is one
:func:`formjax.montecarlo.study_columns` call, summarised into a :class:`SweepResult`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .metrics import included_runs
from .montecarlo import _check_positive_int, study_columns
from .sampling import InitialConditions
from .store import MAX_RUN_ID

__all__ = ["SweepResult", "sweep"]


@dataclasses.dataclass
class SweepResult:
    """A grid study: ``stats[name]`` has the grid's shape.

    Attributes:
        names: the grid's axis names.
        values: their value arrays (one per axis).
        stats: ``p5, p50, p95, max, mean`` of the ultimate bound (NaN where every run
            failed) and ``failures`` on the grid; ``excluded`` counts every run left out
            of the statistics (failed, growing, leader lost).
        runs: runs per grid point (the same runs at every point).
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    stats: dict[str, np.ndarray]
    runs: int = 0

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the grid."""
        return tuple(len(v) for v in self.values)

    @property
    def median(self) -> np.ndarray:
        """Median ultimate bound at each grid point."""
        return self.stats["p50"]

    @property
    def failures(self) -> np.ndarray:
        """Failed runs at each grid point."""
        return self.stats["failures"]

    def argmin(self, stat: str = "p50") -> dict[str, Any]:
        """The grid point with the smallest statistic, as ``{name: value}``."""
        ix = np.unravel_index(np.nanargmin(self.stats[stat]), self.shape)
        return {k: v[i] for k, v, i in zip(self.names, self.values, ix, strict=True)}

    def plot(self, **kw):
        """The bound against the grid (:func:`formjax.plotting.plot_sweep`)."""
        from .plotting.montecarlo import plot_sweep

        return plot_sweep(self, **kw)


def _grid_points(params, grid):
    """``(names, values, points)``: ``points`` maps a grid index to its Params."""
    if callable(params) and not hasattr(params, "_fields"):
        if not isinstance(grid, dict) or not grid:
            raise ValueError("with a callable, `grid` must be {name: values} (one or more)")
        names = tuple(grid)
        values = tuple(np.asarray(grid[k]) for k in names)

        def point(ix):
            return params(**{k: v[i] for k, v, i in zip(names, values, ix, strict=True)})

        return names, values, point
    if not hasattr(params, "_fields"):
        raise TypeError(
            f"`params` must be Params or a callable returning Params, got {type(params).__name__}"
        )
    if grid is None:
        leaves = jax.tree_util.tree_leaves(params)
        sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
        if len(sizes) != 1 or None in sizes:
            raise ValueError(
                "a Params grid needs every leaf with the same leading grid axis, got leading "
                f"sizes {sorted(map(str, sizes))}; or pass grid={{field: values}} or a callable"
            )
        size = sizes.pop()
        return (
            ("point",),
            (np.arange(size),),
            lambda ix: jax.tree_util.tree_map(lambda x: x[ix[0]], params),
        )
    if not isinstance(grid, dict) or not grid:
        raise ValueError(f"`grid` must be {{name: values}} with one or more names, got {grid!r}")
    for k in grid:
        if k not in params._fields:
            raise ValueError(
                f"`grid` names {k!r}, which is not a field of Params {params._fields}; for "
                "anything else pass a callable, e.g. sweep(system, lambda s: "
                "params._replace(S_true=s * S), {'s': values}, ...)"
            )
    names = tuple(grid)
    values = tuple(np.asarray(grid[k], float) for k in names)

    def point(ix):
        return params._replace(
            **{k: np.float64(v[i]) for k, v, i in zip(names, values, ix, strict=True)}
        )

    return names, values, point


def sweep(
    system: FormationSystem,
    params: Params | Callable[..., Params],
    grid: dict[str, Sequence[Any]] | None = None,
    *,
    runs: int,
    seed: int = 0,
    initial: InitialConditions | None = None,
    options: EngineOptions | None = None,
    chunk: int | None = None,
) -> SweepResult:
    """The same study over a grid of scenarios.

    Every grid point reuses one compiled chunk program (the parameters are traced) and
    the same runs (same seed), so differences between points are the parameter's effect.
    dt is resolved once for the stiffest grid point.

    Args:
        params: one of
            - a callable returning Params, with ``grid = {name: values}`` (the product of the
              axes is swept; the callable gets the names as keywords);
            - Params with ``grid = {field: values}`` for scalar fields of Params
              (e.g. ``{"gamma": [...], "c": [...]}``);
            - Params whose every leaf has a leading grid axis, with ``grid=None``.
        runs, seed, initial, options, chunk: as in :func:`formjax.montecarlo.run_study`.

    Example:
        >>> S = ex.system.S  # doctest: +SKIP
        >>> sweep(ex.system, lambda k: ex.params._replace(S_true=k * S),
        ...       {"k": [0.5, 1, 2]}, runs=64)  # doctest: +SKIP
    """
    runs = _check_positive_int("runs", runs, MAX_RUN_ID)
    names, values, point = _grid_points(params, grid)
    shape = tuple(len(v) for v in values)
    indices = list(np.ndindex(*shape))
    pts = {ix: jax.tree_util.tree_map(jnp.asarray, point(ix)) for ix in indices}
    base = EngineOptions() if options is None else options
    if base.dt is None:
        base = dataclasses.replace(base, dt=min(base.resolve(system, p).dt for p in pts.values()))
    stats = {k: np.full(shape, np.nan) for k in ("p5", "p50", "p95", "max", "mean")}
    stats["failures"] = np.zeros(shape, int)
    stats["excluded"] = np.zeros(shape, int)
    for ix, p in pts.items():
        cols = study_columns(
            system,
            p,
            runs=runs,
            seed=seed,
            initial=initial,
            options=base,
            chunk=chunk,
        )
        ub, fail = cols["ultimate_bound"], cols["failed"]
        stats["failures"][ix] = int(fail.sum())
        keep = included_runs(cols)
        stats["excluded"][ix] = int((~keep).sum())
        good = ub[keep]
        if good.size:
            stats["p5"][ix], stats["p50"][ix], stats["p95"][ix] = np.percentile(good, [5, 50, 95])
            stats["max"][ix], stats["mean"][ix] = good.max(), good.mean()
    return SweepResult(names=names, values=values, stats=stats, runs=runs)
