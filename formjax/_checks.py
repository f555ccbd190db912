"""Small argument-checking helpers shared by the modules (NumPy, outside jit)."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import NonFiniteError, OutOfRangeError, PrecisionError, PrecisionWarning, ShapeError

_x64_warned: set[str] = set()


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
        raise NonFiniteError(f"`{name}` must be finite, got {arr.tolist()}")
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


SEED_MIN, SEED_MAX = -(2**63), 2**63 - 1


def check_seed(seed, name: str = "seed") -> int:
    """Return ``seed`` as an int, checking it is an integer that fits a 64-bit PRNG seed.

    Raises:
        OutOfRangeError: if ``seed`` is not an integer (a bool or a float is refused) or
            lies outside ``-2^63 .. 2^63 - 1`` (``jax.random.PRNGKey`` would overflow).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise OutOfRangeError(f"`{name}` must be an integer, got {type(seed).__name__} {seed!r}")
    if not SEED_MIN <= int(seed) <= SEED_MAX:
        raise OutOfRangeError(f"`{name}` = {seed} is out of range: it must be in -2^63 .. 2^63 - 1")
    return int(seed)


def finite_scalar(name: str, value) -> float:
    """Return ``value`` as a float, checking it is a finite real number.

    Raises:
        TypeError: if it is not a real number.
        NonFiniteError: if it is NaN or infinite.
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a real number, got {value!r}") from None
    if not np.isfinite(v):
        raise NonFiniteError(f"`{name}` must be finite, got {v}")
    return v


def check_tolerance(name: str, value, dtype=None, *, ulps: float = 8.0) -> float:
    """Return ``value`` as a float, checking the dtype JAX computes in can resolve it.

    A relative tolerance below ``ulps`` units of round-off (float32: about 1e-6) cannot be
    met: an adaptive solver then shrinks its step until it stalls.

    Raises:
        PrecisionError: naming the tolerance, the dtype and the way out (float64).
    """
    v = positive_scalar(name, value)
    dt = np.dtype(float_dtype() if dtype is None else dtype)
    floor = ulps * float(np.finfo(dt).eps)
    if v < floor:
        hint = (
            "enable float64 with jax.config.update('jax_enable_x64', True) before any JAX work, or "
            if dt != np.float64
            else ""
        )
        raise PrecisionError(
            f"`{name}` = {v:g} is below what {dt.name} resolves ({ulps:g} x eps = {floor:.3g}); "
            f"{hint}pass `{name}` >= {floor:.2g}"
        )
    return v


def float_dtype() -> np.dtype:
    """The floating dtype JAX computes in now: float64 with x64 enabled, else float32."""
    return np.dtype(jnp.result_type(float))


def dtype_rtol(rtol: float, dtype=None, *, ulps: float = 64.0) -> float:
    """``rtol`` raised to ``ulps`` units of round-off of ``dtype`` (default: JAX's float).

    A tolerance written for float64 (``1e-9``) is below float32's round-off (``1.2e-7``);
    checks that compare JAX results with zero use this so float32 runs are judged by
    float32's accuracy.
    """
    eps = float(np.finfo(float_dtype() if dtype is None else dtype).eps)
    return max(float(rtol), ulps * eps)


def warn_if_no_x64(where: str) -> None:
    """Warn once per place and process when a float64 workflow runs with x64 disabled."""
    if where not in _x64_warned and not jax.config.jax_enable_x64:
        _x64_warned.add(where)
        warnings.warn(
            f"{where}: jax_enable_x64 is off, so formjax computes in float32 (JAX's default; "
            "round-off about 1e-7 instead of 1e-16). For the float64 accuracy the tests, the "
            "CLI and the benchmarks use, call jax.config.update('jax_enable_x64', True) "
            "before any JAX work (or set JAX_ENABLE_X64=1).",
            PrecisionWarning,
            stacklevel=3,
        )
