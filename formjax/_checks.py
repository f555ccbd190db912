"""Small argument-checking helpers shared by the modules (NumPy, outside jit)."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from ._errors import ShapeError

_x64_warned = False


def as_matrix(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a float64 array of the given shape (None = any size).

    Raises:
        ShapeError: naming ``name``, the expected and the received shape.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and len(shape) == 2 and shape[1] == 1:
        arr = arr[:, None]
    ok = arr.ndim == len(shape) and all(
        want is None or want == got for want, got in zip(shape, arr.shape, strict=False)
    )
    if not ok:
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"`{name}` must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{name}` must be finite, got {arr!r}")
    return arr


def positive_scalar(name: str, value, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float, checking it is positive (or non-negative)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a real number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"`{name}` must be finite and {bound}, got {v}")
    return v


def warn_if_no_x64(where: str) -> None:
    """Warn once per process when a float64 workflow runs with x64 disabled."""
    global _x64_warned
    if not _x64_warned and not jax.config.jax_enable_x64:
        _x64_warned = True
        warnings.warn(
            f"{where}: jax_enable_x64 is off, so formjax computes in float32. "
            "Call jax.config.update('jax_enable_x64', True) before any JAX work "
            "for the float64 accuracy the tests and benchmarks assume.",
            stacklevel=3,
        )
