"""formjax: differentiable, batched simulation of leader-follower formation control
with disturbance observers for Lipschitz nonlinear multi-agent systems
(Wang, Zuo, Gong et al., Sci China Inf Sci 2017, 60(7):070202).

The library never changes JAX's global configuration; enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` (the CLI, tests and benchmarks do).

The public names (``formjax.simulate``, ``formjax.run_study``, ...) are defined in
:mod:`formjax._api` and imported on first use, so that ``import formjax.cli`` (the
``formjax`` command's help and argument errors) does not import JAX.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING

from ._version import __version__

if TYPE_CHECKING:  # what type checkers and editors see: the eager namespace
    from ._api import *  # noqa: F403


# public names that are also submodule names: formjax.simulate is the function, as
# formjax.design is (tests/test_cli_startup.py keeps this list complete)
_SHADOWED = frozenset({"design", "simulate"})


def _namespace():
    # (not named _api: importing formjax._api binds that name in this module)
    api = importlib.import_module("._api", __name__)
    for name in _SHADOWED:  # importing the submodule bound its name here
        globals()[name] = getattr(api, name)
    return api


def __getattr__(name: str):
    # only public names and __all__; a private or dunder lookup (copy, pickle, inspect
    # probing the module) must not import JAX
    if name.startswith("_") and name != "__all__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if name not in _SHADOWED and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        # a submodule (formjax.engine, `from . import theorem1`): itself, not the namespace,
        # so that submodules may import each other while the namespace is being built
        return importlib.import_module(f".{name}", __name__)
    api = _namespace()
    try:
        value = getattr(api, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_namespace().__all__))
