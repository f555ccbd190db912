"""What a study's fingerprint sees: behaviour, never names alone, never addresses.

:func:`describe` turns the static problem data of a study (the
:class:`~formjax.FormationSystem` with its model, nonlinearity and formation, and anything
they hold) into plain JSON values, walking every field of every dataclass / equinox
module, so a field added later is covered without a line here. A function enters by what
decides what it computes:

- any function: ``module:qualname``, its default arguments and the values it closes over;
- a user function (defined outside formjax and the array libraries it is built on): also
  the SHA-256 of its source (of its bytecode when no source exists), the SHA-256 of its
  module's file, and the plain values (numbers, strings, arrays) of the module globals it
  reads, which catches a constant changed at run time;
- the callers add a guard, :func:`nonlinearity_probe` and :func:`formation_probe`: the
  function's values on a fixed set of states or times, computed in float64 and rounded
  to 10 significant digits before hashing (so round-off between devices does not count).

No ``repr`` of an object and no ``id`` ever enters: a description is the same in every
process that loads the same code. Arrays with more than :data:`LIST_MAX` entries are
described by shape, dtype and the SHA-256 of their float64 bytes, which keeps a manifest
small for a large network.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import sys
import types
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "LIST_MAX",
    "describe",
    "fingerprint",
    "formation_probe",
    "nonlinearity_probe",
    "system_key",
]

#: arrays with more entries than this are described by their hash, not listed
LIST_MAX = 4096
#: top-level packages whose functions are identified by name (their versions are recorded
#: beside the fingerprint); a function from anywhere else is user code
LIBRARY_ROOTS = frozenset(
    {"formjax", "jax", "jaxlib", "numpy", "scipy", "equinox", "builtins", "math", "operator"}
)
_MAX_DEPTH = 12


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _name(obj) -> str:
    mod = getattr(obj, "__module__", None) or "?"
    qual = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", None) or "?"
    return f"{mod}:{qual}"


def _is_user(obj) -> bool:
    mod = getattr(obj, "__module__", None) or ""
    return mod.split(".")[0] not in LIBRARY_ROOTS


def _array(x) -> Any:
    a = np.asarray(x)
    if a.dtype == object:
        return [describe(v) for v in a.tolist()]
    if a.size <= LIST_MAX:
        return a.tolist()
    data = np.ascontiguousarray(a, dtype=np.float64 if a.dtype.kind in "biuf" else None)
    return {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": _sha256(data.tobytes())}


def _code_digest(code: types.CodeType) -> str:
    """SHA-256 of a code object's instructions, constants and names (nested code included)."""
    h = hashlib.sha256(code.co_code)
    for c in code.co_consts:
        h.update(_code_digest(c).encode() if isinstance(c, types.CodeType) else repr(c).encode())
    h.update(" ".join(code.co_names).encode())
    return h.hexdigest()


def _module_sha256(obj) -> str | None:
    mod = sys.modules.get(getattr(obj, "__module__", None) or "")
    path = getattr(mod, "__file__", None)
    if not path or not os.path.isfile(path):
        return None
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _user_code(obj) -> dict:
    """Source and module-file hashes of a user function or class."""
    out: dict[str, Any] = {}
    try:
        out["source_sha256"] = _sha256(inspect.getsource(obj).encode("utf-8"))
    except (OSError, TypeError):
        code = getattr(obj, "__code__", None)
        if code is not None:
            out["bytecode_sha256"] = _code_digest(code)
    module = _module_sha256(obj)
    if module is not None:
        out["module_sha256"] = module
    return out


def _plain(v) -> bool:
    """A number, string or array (a value a function may read), not a module or function."""
    if v is None or isinstance(v, bool | int | float | str | complex | np.generic | np.ndarray):
        return True
    return type(v).__module__.startswith("jax") and hasattr(v, "shape") and hasattr(v, "dtype")


def _globals_read(fn: types.FunctionType) -> dict:
    """Plain values of the module globals ``fn``'s code reads (nested code included)."""
    names: set[str] = set()
    stack = [fn.__code__]
    while stack:
        code = stack.pop()
        names.update(code.co_names)
        stack.extend(c for c in code.co_consts if isinstance(c, types.CodeType))
    g = fn.__globals__
    return {k: describe(g[k]) for k in sorted(names) if k in g and _plain(g[k])}


def _function(fn: types.FunctionType, seen: frozenset, depth: int) -> dict:
    out: dict[str, Any] = {"function": _name(fn)}
    if _is_user(fn):
        out.update(_user_code(fn))
        read = _globals_read(fn)
        if read:
            out["globals"] = read
    if fn.__defaults__:
        out["defaults"] = _describe(fn.__defaults__, seen, depth)
    if fn.__kwdefaults__:
        out["kwdefaults"] = _describe(fn.__kwdefaults__, seen, depth)
    if fn.__closure__:
        cells = []
        for cell in fn.__closure__:
            try:
                cells.append(_describe(cell.cell_contents, seen, depth))
            except ValueError:  # a cell not filled yet
                cells.append(None)
        out["closure"] = cells
    return out


def _fields(obj) -> dict[str, Any] | None:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # a field that records a check rather than defines the problem (e.g. the
        # sampled Lipschitz constant) says so with metadata fingerprint=False
        return {
            f.name: getattr(obj, f.name, None)
            for f in dataclasses.fields(obj)
            if f.metadata.get("fingerprint", True)
        }
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return dict(obj._asdict())
    return None


def describe(obj: Any) -> Any:
    """A JSON-ready description of ``obj`` that changes whenever its behaviour can.

    See the module docstring for what enters. Never holds a ``repr`` or an address.

    Example:
        >>> import jax.numpy as jnp
        >>> describe(jnp.sin)
        {'function': 'jax.numpy:sin'}
    """
    return _describe(obj, frozenset(), 0)


def fingerprint(obj: Any) -> str:
    """SHA-256 of :func:`describe` ``(obj)``: equal for objects that compute alike, in any
    process (a cache key that holds no identity).

    Example:
        >>> fingerprint((1, 2.5, "a")) == fingerprint([1, 2.5, "a"])
        True
    """
    text = json.dumps(describe(obj), sort_keys=True, default=str, allow_nan=True)
    return _sha256(text.encode())


def system_key(system) -> str:
    """What a compiled program of ``system`` (a :class:`~formjax.FormationSystem`) depends
    on: :func:`fingerprint` of every field, and the nonlinearity's values on the probe
    states (:func:`nonlinearity_probe`) as a guard. Two systems with one key share
    compiled programs and step choices."""
    probe = nonlinearity_probe(system.model.nonlinearity, system.model.n)
    return _sha256(f"{fingerprint(system)}:{json.dumps(probe, sort_keys=True)}".encode())


def _describe(obj: Any, seen: frozenset, depth: int) -> Any:
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    if isinstance(obj, complex):
        return {"re": _describe(obj.real, seen, depth), "im": _describe(obj.imag, seen, depth)}
    if isinstance(obj, np.generic | np.ndarray) or (
        hasattr(obj, "__array__") and hasattr(obj, "shape") and hasattr(obj, "dtype")
    ):
        return _array(obj)
    if depth > _MAX_DEPTH or id(obj) in seen:
        return {"type": _name(type(obj)), "note": "already described above"}
    seen, depth = seen | {id(obj)}, depth + 1
    fields = _fields(obj)
    if fields is not None:
        out: dict[str, Any] = {"type": _name(type(obj))}
        if _is_user(type(obj)):
            out.update(_user_code(type(obj)))
        out["fields"] = {k: _describe(v, seen, depth) for k, v in fields.items()}
        return out
    if isinstance(obj, list | tuple):
        return [_describe(v, seen, depth) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): _describe(v, seen, depth) for k, v in obj.items()}
    if isinstance(obj, functools.partial):
        return {
            "partial": _describe(obj.func, seen, depth),
            "args": _describe(obj.args, seen, depth),
            "keywords": _describe(obj.keywords, seen, depth),
        }
    if isinstance(obj, types.MethodType):
        return {
            "method": _describe(obj.__func__, seen, depth),
            "self": _describe(obj.__self__, seen, depth),
        }
    if isinstance(obj, types.FunctionType):
        return _function(obj, seen, depth)
    if isinstance(obj, type):
        return {"class": _name(obj), **(_user_code(obj) if _is_user(obj) else {})}
    if callable(obj) and hasattr(obj, "__qualname__") and not _is_user(obj):
        return {"function": _name(obj)}  # a library callable (jnp.sin, a NumPy ufunc)
    out = {"type": _name(type(obj))}
    if _is_user(type(obj)):
        out.update(_user_code(type(obj)))
    state = getattr(obj, "__dict__", None)
    if state:
        out["state"] = {str(k): _describe(v, seen, depth) for k, v in state.items()}
    wrapped = getattr(obj, "__wrapped__", None)
    if wrapped is not None:
        out["wraps"] = _describe(wrapped, seen, depth)
    return out


# --------------------------------------------------------------------------------------
# probes: the function's values on fixed points, as a guard
# --------------------------------------------------------------------------------------

#: times at which a formation is probed (s), spread over a long horizon
PROBE_TIMES = (0.0, 0.25, 1.3, 3.7, 9.1, 17.5, 31.0, 58.3)


def probe_states(n: int) -> np.ndarray:
    """Fixed states ``(17, n)``: zero, eight small ones and eight in ``[-20, 20]^n``."""
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    j = np.arange(1, n + 1, dtype=np.float64)[None, :]
    big = 20.0 * np.sin(0.7 * k * j + 0.3 * k + 0.1 * j)
    return np.vstack([np.zeros((1, n)), 1e-3 * big / 20.0, big])


def _values_digest(values) -> str:
    """SHA-256 of values rounded to 10 significant digits (and 1e-12 absolute)."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    rounded = [
        (f"{float(np.round(x, 12)) + 0.0:.10g}" if np.isfinite(x) else str(x)) for x in a.tolist()
    ]
    return _sha256(json.dumps([list(np.shape(values)), rounded]).encode())


def _in_float64(fn):
    """Call ``fn()`` with JAX in float64 (a scoped setting; the global one is untouched)."""
    import jax

    with jax.enable_x64(True):
        return fn()


def nonlinearity_probe(nonlinearity, n: int) -> dict:
    """Digest of ``nonlinearity`` on :func:`probe_states` (vmapped over the states, as
    the engine maps it over agents; float64); a function that cannot be evaluated there
    is recorded as such (``error``: its type)."""
    import jax
    import jax.numpy as jnp

    pts = probe_states(n)

    def run():
        return np.asarray(jax.vmap(nonlinearity)(jnp.asarray(pts)))

    try:
        values = _in_float64(run)
    except Exception as err:  # the probe guards; the model's own checks judge the function
        return {"states": int(pts.shape[0]), "error": type(err).__name__}
    return {"states": int(pts.shape[0]), "sha256": _values_digest(values)}


def formation_probe(fn, params) -> dict:
    """Digest of ``fn(t, params)`` at :data:`PROBE_TIMES` (float64)."""
    import jax
    import jax.numpy as jnp

    def run():
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x, np.float64)), params)
        return np.asarray(jax.vmap(lambda t: fn(t, p))(jnp.asarray(PROBE_TIMES)))

    try:
        values = _in_float64(run)
    except Exception as err:
        return {"times": len(PROBE_TIMES), "error": type(err).__name__}
    return {"times": len(PROBE_TIMES), "sha256": _values_digest(values)}
