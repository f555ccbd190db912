"""Named formation families ``d(t)`` for scenario files (Assumptions 2-3, Remark 3).

Each builder returns a :class:`~formjax.Formation` whose numeric parameters (radius,
angular rate, phases, offsets) travel in ``params.formation`` so they can be swept or
differentiated; the structure (which state components hold positions) is static.
Feasibility (condition (26) of Remark 3) is checked when the
:class:`~formjax.FormationSystem` is built, not here.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from ._checks import as_matrix
from ._errors import ShapeError
from .examples import ring_formation
from .model import Formation
from .nonlinearities import load_entry_point

__all__ = ["FORMATIONS", "entry_point_formation", "offsets", "paper_ring", "polygon"]


def _phases(phases, n_followers: int, default) -> jnp.ndarray:
    ph = np.asarray(default if phases is None else phases, dtype=np.float64).reshape(-1)
    if ph.shape != (n_followers,):
        raise ShapeError(f"`phases` must have shape ({n_followers},), got {ph.shape}")
    if not np.all(np.isfinite(ph)):
        raise ValueError(f"`phases` must be finite, got {ph.tolist()}")
    return jnp.asarray(ph)


def _finite(name: str, value) -> jnp.ndarray:
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"`{name}` must be finite, got {value!r}")
    return jnp.asarray(v)


def paper_ring(
    n_followers: int, n: int, *, radius: float = 1.0, omega: float = 1.0, phases=None
) -> Formation:
    """Section 5's rotating ring ``d_i = r [sin(a_i) - cos(a_i); 2 sin(a_i)]``,
    ``a_i = omega t + phases_i`` (default phases ``(i - 1) pi / 2``); needs n = 2."""
    if n != 2:
        raise ShapeError(f"the 'paper_ring' formation needs n = 2 states, the model has n = {n}")
    params = {
        "phases": _phases(phases, n_followers, np.arange(n_followers) * np.pi / 2),
        "radius": _finite("radius", radius),
        "omega": _finite("omega", omega),
    }
    return Formation(ring_formation, params, n_followers=n_followers, n=n)


@dataclasses.dataclass(frozen=True)
class _Polygon:
    """d_i: positions on a rotating circle in components ``position``, their rates in
    ``velocity`` (if any), zero elsewhere."""

    n: int
    position: tuple[int, int]
    velocity: tuple[int, int] | None

    def __call__(self, t, params):
        ang = params["omega"] * t + params["phases"]
        r = params["radius"]
        pos = r * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
        d = jnp.zeros((ang.shape[0], self.n), dtype=pos.dtype)
        d = d.at[:, list(self.position)].set(pos)
        if self.velocity is not None:
            w = params["omega"]
            vel = r * w * jnp.stack([-jnp.sin(ang), jnp.cos(ang)], axis=-1)
            d = d.at[:, list(self.velocity)].set(vel)
        return d


def _index_pair(name: str, value, n: int) -> tuple[int, int]:
    try:
        pair = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be two state indices, got {value!r}") from None
    if len(pair) != 2 or pair[0] == pair[1] or not all(0 <= v < n for v in pair):
        raise ValueError(f"`{name}` must be two distinct state indices in [0, {n}), got {value!r}")
    return pair  # type: ignore[return-value]


def polygon(
    n_followers: int,
    n: int,
    *,
    radius: float = 1.0,
    omega: float = 0.0,
    phase0: float = 0.0,
    position=(0, 1),
    velocity=None,
) -> Formation:
    """A regular N-gon of circumradius ``radius`` rotating at ``omega`` rad/s.

    Follower i sits at angle ``omega t + phase0 + 2 pi (i - 1) / N`` in the plane of the
    state components ``position``; ``velocity`` (optional) names the components that
    hold the positions' rates (e.g. ``[2, 3]`` for a planar double integrator
    ``x = [p; v]``), so a rotating polygon stays feasible for such plants.
    """
    pos = _index_pair("position", position, n)
    vel = None if velocity is None else _index_pair("velocity", velocity, n)
    if vel is not None and set(vel) & set(pos):
        raise ValueError(f"`velocity` {list(vel)} overlaps `position` {list(pos)}")
    base = _finite("phase0", phase0) + 2 * np.pi * np.arange(n_followers) / n_followers
    params = {
        "phases": jnp.asarray(base),
        "radius": _finite("radius", radius),
        "omega": _finite("omega", omega),
    }
    return Formation(_Polygon(n, pos, vel), params, n_followers=n_followers, n=n)


def _fixed_offsets(t, params):
    return params["offsets"] + 0.0 * t


def offsets(n_followers: int, n: int, *, offsets) -> Formation:
    """Fixed offsets ``d_i(t) = offsets[i - 1]``, an ``(N, n)`` array."""
    arr = as_matrix("offsets", offsets, (n_followers, n))
    return Formation(_fixed_offsets, {"offsets": jnp.asarray(arr)}, n_followers=n_followers, n=n)


def entry_point_formation(n_followers: int, n: int, *, function: str, params=None) -> Formation:
    """A user formation ``function(t, params) -> (N, n)`` named ``package.module:function``;
    the numbers of ``params`` (a table) become JAX arrays."""
    fn = load_entry_point(function)
    p = {}
    for k, v in (params or {}).items():
        arr = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"`params.{k}` must be finite, got {v!r}")
        p[k] = jnp.asarray(arr)
    return Formation(fn, p, n_followers=n_followers, n=n)


# family name -> builder(n_followers, n, **keys); the keyword names are the accepted keys.
FORMATIONS: dict[str, Callable[..., Formation]] = {
    "paper_ring": paper_ring,
    "polygon": polygon,
    "offsets": offsets,
}


def builder_keys(builder: Callable) -> tuple[list[str], list[str]]:
    """(all keyword names, required keyword names) of a formation builder."""
    sig = inspect.signature(builder)
    kw = [p for p in sig.parameters.values() if p.kind is inspect.Parameter.KEYWORD_ONLY]
    return [p.name for p in kw], [p.name for p in kw if p.default is inspect.Parameter.empty]
