"""Explicit Runge-Kutta steps driven by tableaus: the one stepper of every fixed-step kernel.

A :class:`Tableau` holds Butcher's coefficients (``A`` strictly lower, nodes ``c``) and the
weights as ``b = weights / scale``, so that RK4's step is formed as
``y + (h / 6) ((k1 + 2 k2) + 2 k3 + k4)``, the order the kernels have always summed in.
:func:`step` runs the stages as one loop over a single traced copy of the vector field (a
program holds the field once, not once per stage, which keeps compile times short):

- a tableau whose stages each use only the previous one (RK4) carries that stage alone;
- any other (DOP853's 12 stages) keeps the stages in a stacked buffer and combines them
  with one contraction.

With an additive noise increment ``g`` (the Wiener term of an SDE), the drift step is split
around it, ``y+ = step(y + g / 2) + g / 2`` (Strang splitting of the two flows).

:func:`stability_limits` is the largest stable step of a tableau along rays of eigenvalues
(its stability polynomial, :meth:`Tableau.stability_coefficients`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RK4", "Tableau", "dop853", "stability_limits", "step", "tableau"]


class Tableau(NamedTuple):
    """An explicit Runge-Kutta method: ``A`` (s, s) strictly lower, nodes ``c`` (s,) and
    weights ``b = weights / scale`` (s,), of order ``order``."""

    name: str
    order: int
    A: np.ndarray
    weights: np.ndarray
    scale: float
    c: np.ndarray

    @property
    def b(self) -> np.ndarray:
        return self.weights / self.scale

    @property
    def stages(self) -> int:
        return int(self.weights.size)

    def uses_previous_stage_only(self) -> bool:
        """Whether stage i reads only stage i - 1 (then one stage is carried)."""
        return not np.any(np.tril(self.A, -2)) and not np.any(np.triu(self.A))

    def stability_coefficients(self) -> np.ndarray:
        """``R(z) = sum_k r_k z^k`` with ``r_0 = 1``, ``r_k = b^T A^(k-1) 1`` (A is nilpotent)."""
        r, v = [1.0], np.ones(self.stages)
        for _ in range(self.stages):
            r.append(float(self.b @ v))
            v = self.A @ v
        return np.asarray(r)


#: the classical fourth-order method
RK4 = Tableau(
    "RK4",
    4,
    np.diag([0.5, 0.5, 1.0], -1),
    np.array([1.0, 2.0, 2.0, 1.0]),
    6.0,
    np.array([0.0, 0.5, 0.5, 1.0]),
)


def dop853() -> Tableau:
    """The eighth-order solution of Dormand and Prince's DOP853 (Hairer, Norsett and
    Wanner, Solving ODEs I, Sec. II.10): its 12 stages without the embedded error
    estimators. The coefficients are scipy's, read at call time."""
    from scipy.integrate._ivp import dop853_coefficients as co

    s = co.N_STAGES
    return Tableau("DOP853", 8, co.A[:s, :s], co.B[:s], 1.0, co.C[:s])


def tableau(method: str) -> Tableau:
    """The tableau of ``"rk4"`` or ``"dop853"``."""
    if method == "rk4":
        return RK4
    if method == "dop853":
        return dop853()
    raise ValueError(f"`method` must be 'rk4' or 'dop853', got {method!r}")


def stability_limits(lam, tab: Tableau):
    """Per row of eigenvalues ``lam (B, M)``: the largest h with ``|R(h lam)| <= 1`` on [0, h].

    Only eigenvalues with Re < 0 count. Along the ray h lam the first exit from the
    stability region is found on a grid over [0, 2 s / |lambda|_max] (an explicit s-stage
    method is unstable beyond |z| = 2 s), then refined by bisection inside that cell.
    """
    r = tab.stability_coefficients()[::-1]
    decaying = lam.real < -1e-12
    radius = np.where(decaying, np.abs(lam), 0.0).max(axis=1)
    finite = radius > 0
    top = np.where(finite, 2.0 * tab.b.size / np.where(finite, radius, 1.0), 0.0)

    def stable(h):
        z = h[:, None] * lam
        return np.all(~decaying | (np.abs(np.polyval(r, z)) <= 1 + 1e-12), axis=1)

    lo, hi, out = np.zeros_like(top), top.copy(), np.zeros(top.shape, bool)
    for f in np.linspace(0.0, 1.0, 129)[1:]:
        bad = ~out & ~stable(f * top)
        hi = np.where(bad, f * top, hi)
        out |= bad
        lo = np.where(out, lo, f * top)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = stable(mid)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(finite, lo, np.inf)


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def step(field: Callable[[Any, Any], Any], y, h, tab: Tableau = RK4, increment=None):
    """One step of ``tab`` from ``y`` (an array or a pytree of arrays) with step ``h``.

    Args:
        field: ``field(i, y_i)``, the vector field at stage i (i traced; the caller maps
            it to the stage's time ``t + c[i] h``).
        y: the state.
        h: the step (traced or not).
        tab: the method.
        increment: None, or an additive increment (same structure as ``y``) split around
            the drift step: ``step(y + g / 2) + g / 2``.
    """
    tm = jax.tree_util.tree_map
    if increment is not None:
        half = tm(lambda g: 0.5 * g, increment)
        y = tm(jnp.add, y, half)
    dtype = jax.tree_util.tree_leaves(y)[0].dtype
    s = tab.stages
    if tab.uses_previous_stage_only():
        shift = jnp.asarray(np.concatenate([[0.0], np.diag(tab.A, -1)]), dtype) * h
        weight = jnp.asarray(tab.weights, dtype)

        def stage(i, carry):
            acc, k = carry
            k = field(i, _axpy(shift[i], k, y))
            return _axpy(weight[i], k, acc), k

        zero = tm(jnp.zeros_like, y)
        acc, _ = jax.lax.fori_loop(0, s, stage, (zero, zero))
        out = _axpy(h / tab.scale, acc, y)
    else:
        A = jnp.asarray(tab.A, dtype)
        b = jnp.asarray(tab.b, dtype)

        def stage(i, Ks):
            yi = tm(lambda yl, K: yl + h * jnp.tensordot(A[i], K, axes=1), y, Ks)
            return tm(lambda K, k: K.at[i].set(k), Ks, field(i, yi))

        Ks = tm(lambda yl: jnp.zeros((s, *jnp.shape(yl)), yl.dtype), y)
        Ks = jax.lax.fori_loop(0, s, stage, Ks)
        out = tm(lambda yl, K: yl + h * jnp.tensordot(b, K, axes=1), y, Ks)
    if increment is not None:
        out = tm(jnp.add, out, half)
    return out
