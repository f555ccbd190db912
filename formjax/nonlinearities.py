"""Named Lipschitz nonlinearities for scenario files, and entry points.

The agent's nonlinearity is ``phi(x) = gamma * nonlinearity(x)`` (Eq. (1)), where
``nonlinearity`` has Lipschitz constant at most 1 and ``phi(0) = 0``. Every function of
the registry maps ``(n,) -> (n,)`` elementwise with Lipschitz constant exactly 1, so
``gamma`` is the Lipschitz constant of phi. A user function named by an entry point
``package.module:function`` declares its own Lipschitz constant ``lipschitz``; it is
divided by it (so the scaling by gamma is applied once, never twice).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

import jax.numpy as jnp

__all__ = [
    "NONLINEARITIES",
    "Nonlinearity",
    "flexible_joint_gravity",
    "load_entry_point",
    "resolve_nonlinearity",
]


def _saturation(x):
    return jnp.clip(x, -1.0, 1.0)


def _softsign(x):
    return x / (1.0 + jnp.abs(x))


def _zero(x):
    return jnp.zeros_like(x)


def flexible_joint_gravity(x):
    """The gravity term of a flexible-joint arm, ``[0, 0, 0, -sin(x_3)]`` (Lipschitz 1).

    The state is ``x = [motor angle, motor rate, link angle, link rate]``; gravity acts
    on the link's acceleration through the sine of the link angle. Not elementwise: use
    it as the entry point ``"formjax.nonlinearities:flexible_joint_gravity"`` with
    ``lipschitz = 1`` and the arm's ``m g l / J`` as ``gamma``.

    Example:
        >>> import jax.numpy as jnp
        >>> flexible_joint_gravity(jnp.array([0.0, 0.0, jnp.pi / 2, 0.0])).tolist()
        [0.0, 0.0, 0.0, -1.0]
    """
    if x.shape[-1] != 4:
        raise ValueError(
            f"`flexible_joint_gravity` is for n = 4 states (motor angle and rate, link angle "
            f"and rate), got a state of shape {tuple(x.shape)}"
        )
    return jnp.zeros_like(x).at[..., 3].set(-jnp.sin(x[..., 2]))


# name -> (function with Lipschitz constant 1 and f(0) = 0, one-line description).
# ``jnp.sin`` itself (not a wrapper) so that the engine recognises it for its fast path.
NONLINEARITIES: dict[str, tuple[Callable, str]] = {
    "sin": (jnp.sin, "elementwise sin(x_k) (the paper's Section 5)"),
    "tanh": (jnp.tanh, "elementwise tanh(x_k)"),
    "saturation": (_saturation, "elementwise clip(x_k, -1, 1)"),
    "softsign": (_softsign, "elementwise x_k / (1 + |x_k|)"),
    "zero": (_zero, "phi = 0 (a linear plant)"),
}


@dataclasses.dataclass(frozen=True)
class Nonlinearity:
    """A resolved nonlinearity: the normalised function and where it came from.

    Attributes:
        fn: traceable ``(n,) -> (n,)`` with Lipschitz constant 1 (the agent's
            ``nonlinearity``).
        name: the registry name or the entry point.
        lipschitz: the Lipschitz constant declared for the raw function (1 for the
            registry); ``fn`` is the raw function divided by it.
    """

    fn: Callable
    name: str
    lipschitz: float


@dataclasses.dataclass(frozen=True)
class _Normalised:
    """``raw(x) / lipschitz``: hashable, so jit caches it like any static function."""

    raw: Callable
    lipschitz: float

    def __call__(self, x):
        return self.raw(x) / self.lipschitz


def load_entry_point(spec: str) -> Callable:
    """Import ``package.module:attribute`` (attribute may be dotted) and return it.

    Raises:
        ValueError: if ``spec`` is not of that form, the module cannot be imported or
            the attribute does not exist or is not callable.
    """
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise ValueError(f"expected an entry point 'package.module:function', got {spec!r}")
    mod_name, attr = spec.split(":")
    if not mod_name or not attr:
        raise ValueError(f"expected an entry point 'package.module:function', got {spec!r}")
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as err:
        raise ValueError(f"cannot import {mod_name!r} of entry point {spec!r}: {err}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"entry point {spec!r}: {obj.__name__!r} has no attribute {part!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"entry point {spec!r} is not callable, got {type(obj).__name__}")
    return obj


def resolve_nonlinearity(spec: str, lipschitz: float | None = None) -> Nonlinearity:
    """The registry function ``spec``, or the entry point ``spec`` divided by ``lipschitz``.

    Args:
        spec: a name of :data:`NONLINEARITIES` or ``"package.module:function"``.
        lipschitz: the declared Lipschitz constant of an entry point's function (> 0,
            required for entry points; not accepted with a registry name, whose constant
            is 1).

    Raises:
        ValueError: on an unknown name, a bad entry point or a missing/extra ``lipschitz``.

    Example:
        >>> resolve_nonlinearity("tanh").lipschitz
        1.0
    """
    if not isinstance(spec, str):
        raise TypeError(f"expected a string, got {type(spec).__name__}")
    if ":" not in spec:
        if spec not in NONLINEARITIES:
            raise ValueError(
                f"unknown nonlinearity {spec!r}; choose one of {sorted(NONLINEARITIES)} or an "
                "entry point 'package.module:function' with its `lipschitz` constant"
            )
        if lipschitz is not None:
            raise ValueError(
                f"`lipschitz` is only for entry points: {spec!r} has Lipschitz constant 1 "
                "(scale it with `gamma`)"
            )
        return Nonlinearity(NONLINEARITIES[spec][0], spec, 1.0)
    if lipschitz is None:
        raise ValueError(
            f"entry point {spec!r} needs its declared Lipschitz constant `lipschitz` (> 0)"
        )
    raw = load_entry_point(spec)
    lip = float(lipschitz)
    return Nonlinearity(raw if lip == 1.0 else _Normalised(raw, lip), spec, lip)
