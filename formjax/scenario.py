"""Scenario files: a whole study (agents, graph, formation, gains, sampling, engine) in TOML.

A scenario is read with the standard library's :mod:`tomllib` and validated by the small,
explicit checks below (no schema library): every table accepts a fixed set of keys, every
value is checked for type, shape and finiteness, and the package's own typed errors
(:class:`~formjax.SpanningTreeError`, :class:`~formjax.ControllabilityError`,
:class:`~formjax.FormationFeasibilityError`, ...) are re-raised with the TOML key that caused
them, e.g. ``scenario key `graph.adjacency`: Assumption 4 fails ...``. Validation happens
before anything is simulated.

Tables (see :func:`scenario_template` for a commented file)::

    name, description, runs, seed            top level (runs and seed: study defaults)
    [model]      A, B, F, S, S_true, nonlinearity, gamma, lipschitz, check_lipschitz
    [graph]      adjacency  |  [graph.random] followers, extra_edge_prob, leader_links, seed
    [formation]  family = "paper_ring" | "polygon" | "offsets" | "pkg.mod:fn", family keys
    [gains]      method = "explicit" (c, K, observer_gain) | "paper" | "theorem1" (c, gamma,
                 q, kappa, p1, kappa1)
    [initial]    the fields of formjax.InitialConditions
    [engine]     the fields of formjax.EngineOptions
    [uncertainty] the fields of formjax.Uncertainty, and random_topology (a per-run
                 formjax.RandomDigraph: a mean in-degree, or a table: model =
                 "erdos_renyi" | "geometric" | "knn", mean_in_degree, radius, k, box,
                 on_failure, max_tries)

Design methods are looked up in :data:`GAIN_METHODS` (name -> accepted keys and a builder),
so a new method is one entry there.
"""

from __future__ import annotations

import codecs
import contextlib
import copy
import dataclasses
import importlib.resources
import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ._checks import SEED_MAX
from ._errors import ControllabilityError, ExosystemAssumptionError, ObservabilityError
from ._size import MAX_FOLLOWERS, check_size
from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .examples import PAPER_C, PAPER_K, PAPER_OBSERVER_GAIN
from .formations import FORMATIONS, builder_keys, entry_point_formation
from .graph import Graph, lemma1, random_spanning_digraph
from .model import AgentModel
from .nonlinearities import resolve_nonlinearity
from .sampling import InitialConditions, RandomDigraph
from .stability import l1_eigenvalues
from .synthesis import best_design, synthesize
from .uncertainty import Uncertainty

#: bytes of a scenario file read at most (a larger one is a matrix beyond the size guard)
MAX_SCENARIO_BYTES = 32 * 2**20

__all__ = [
    "GAIN_METHODS",
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "paper_scenario_path",
    "scenario_path",
    "scenario_template",
    "scenario_to_toml",
    "set_key",
]


class ScenarioError(ValueError):
    """A scenario key is unknown, missing, of the wrong type or shape, or not finite.

    Attributes:
        key: the dotted TOML key path (``"model.gamma"``, ``"graph.adjacency"``).
    """

    def __init__(self, key: str, message: str):
        super().__init__(f"scenario key `{key}`: {message}")
        self.key = key


# --------------------------------------------------------------------------------------
# small explicit validation
# --------------------------------------------------------------------------------------


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _number(path: str, v, *, integer: bool = False, minimum: float | None = None) -> float:
    if integer:
        if not isinstance(v, int) or isinstance(v, bool):
            raise ScenarioError(path, f"expected an integer, got {type(v).__name__} {v!r}")
    elif not _is_number(v):
        raise ScenarioError(path, f"expected a number, got {type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise ScenarioError(path, f"must be finite, got {v!r}")
    if minimum is not None and v < minimum:
        raise ScenarioError(path, f"must be >= {minimum:g}, got {v!r}")
    return v


def _matrix(path: str, v) -> np.ndarray:
    """A 2-D list of numbers (rows), finite."""
    if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
        raise ScenarioError(
            path, f"expected a matrix as a list of rows, e.g. [[1.0, 0.0]], got {v!r}"
        )
    widths = {len(r) for r in v}
    if len(widths) != 1 or 0 in widths:
        raise ScenarioError(path, f"rows must be non-empty, of one length, got {sorted(widths)}")
    for i, row in enumerate(v):
        for j, x in enumerate(row):
            if not _is_number(x):
                raise ScenarioError(path, f"entry [{i}][{j}] must be a number, got {x!r}")
    arr = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ScenarioError(path, f"must be finite, entry {bad} is {arr[tuple(bad)]}")
    return arr


def _vector(path: str, v, length: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not all(_is_number(x) for x in v):
        raise ScenarioError(path, f"expected a list of numbers, got {v!r}")
    arr = np.asarray(v, dtype=np.float64)
    if length is not None and arr.shape != (length,):
        raise ScenarioError(path, f"expected {length} numbers, got {len(v)}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(path, f"must be finite, got {v!r}")
    return arr


def _string(path: str, v) -> str:
    if not isinstance(v, str):
        raise ScenarioError(path, f"expected a string, got {type(v).__name__} {v!r}")
    return v


def _boolean(path: str, v) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(path, f"expected true or false, got {v!r}")
    return v


def _table(path: str, v) -> dict:
    if not isinstance(v, Mapping):
        raise ScenarioError(path, f"expected a table, got {type(v).__name__} {v!r}")
    return dict(v)


def _check_keys(path: str, table: Mapping, allowed, required=()) -> None:
    for k in table:
        if k not in allowed:
            raise ScenarioError(
                _join(path, k), f"unknown key; `{path or 'top level'}` accepts {sorted(allowed)}"
            )
    for k in required:
        if k not in table:
            raise ScenarioError(_join(path, k), "is required")


_ARG_NAME = re.compile(r"`(\w+)`")


@contextlib.contextmanager
def _at(path: str | Mapping[str, str], by_type: Mapping[type, str] | None = None):
    """Re-raise errors of the package with the scenario key in front.

    ``path`` is a key, or a map from the argument name quoted in the error (`A`, `K`) to
    the key (its ``""`` entry the fallback); ``by_type`` maps error types to keys first.
    The error keeps its type (a SpanningTreeError stays one) and gains a ``key`` attribute.
    """
    try:
        yield
    except ScenarioError:
        raise
    except (ValueError, TypeError) as err:
        typed = [k for t, k in (by_type or {}).items() if isinstance(err, t)]
        if typed:
            key = typed[0]
        elif isinstance(path, Mapping):
            m = _ARG_NAME.search(str(err))
            key = path.get(m.group(1), path[""]) if m else path[""]
        else:
            key = path
        if type(err) in (ValueError, TypeError):
            raise ScenarioError(key, str(err)) from err
        try:
            new = type(err)(f"scenario key `{key}`: {err}")
        except Exception:
            new = ScenarioError(key, str(err))
        new.key = key  # type: ignore[attr-defined]
        raise new from err


# --------------------------------------------------------------------------------------
# the sections
# --------------------------------------------------------------------------------------


def _model(t: dict) -> AgentModel:
    p = "model"
    _check_keys(
        p,
        t,
        {"A", "B", "F", "S", "S_true", "nonlinearity", "gamma", "lipschitz", "check_lipschitz"},
        ("A", "B", "F", "S"),
    )
    mats = {k: _matrix(f"{p}.{k}", t[k]) for k in ("A", "B", "F", "S")}
    spec = _string(f"{p}.nonlinearity", t.get("nonlinearity", "sin"))
    lip = t.get("lipschitz")
    if lip is not None:
        lip = _number(f"{p}.lipschitz", lip)
        if lip <= 0:
            raise ScenarioError(f"{p}.lipschitz", f"must be > 0, got {lip!r}")
    with _at(f"{p}.nonlinearity" if lip is None else f"{p}.lipschitz"):
        nl = resolve_nonlinearity(spec, lip)
    if "gamma" in t:
        gamma = _number(f"{p}.gamma", t["gamma"], minimum=0.0)
    elif ":" in spec:
        gamma = nl.lipschitz  # phi is the user's function itself
    else:
        raise ScenarioError(f"{p}.gamma", "is required with a registry nonlinearity")
    check = _boolean(f"{p}.check_lipschitz", t.get("check_lipschitz", True))
    keys = {k: f"{p}.{k}" for k in ("A", "B", "F", "S", "gamma")}
    keys.update({"nonlinearity": f"{p}.nonlinearity", "": f"{p}.nonlinearity"})
    by_type = {
        ControllabilityError: f"{p}.A, {p}.B",
        ObservabilityError: f"{p}.S, {p}.F",
        ExosystemAssumptionError: f"{p}.S",
    }
    with _at(keys, by_type):
        return AgentModel(nonlinearity=nl.fn, gamma=gamma, check_lipschitz=check, **mats)


def _graph(t: dict) -> Graph:
    p = "graph"
    _check_keys(p, t, {"adjacency", "random"})
    if ("adjacency" in t) == ("random" in t):
        raise ScenarioError(p, "give exactly one of `adjacency` (a matrix) or [graph.random]")
    if "adjacency" in t:
        adj = _matrix(f"{p}.adjacency", t["adjacency"])
        with _at(f"{p}.adjacency"):
            return Graph(adj)
    r = _table(f"{p}.random", t["random"])
    q = f"{p}.random"
    _check_keys(q, r, {"followers", "extra_edge_prob", "leader_links", "seed"}, ("followers",))
    n = int(_number(f"{q}.followers", r["followers"], integer=True, minimum=1))
    with _at(f"{q}.followers"):
        check_size("the random graph", "N", n, MAX_FOLLOWERS)  # before anything is built
    prob = _number(f"{q}.extra_edge_prob", r.get("extra_edge_prob", 0.2), minimum=0.0)
    if prob > 1:
        raise ScenarioError(f"{q}.extra_edge_prob", f"must be in [0, 1], got {prob!r}")
    links = int(_number(f"{q}.leader_links", r.get("leader_links", 1), integer=True, minimum=1))
    seed = int(_number(f"{q}.seed", r.get("seed", 0), integer=True, minimum=0))
    with _at(q):
        return random_spanning_digraph(n, extra_edge_prob=prob, leader_links=links, seed=seed)


def _formation(t: dict, n_followers: int, n: int):
    p = "formation"
    family = _string(f"{p}.family", t.get("family", ""))
    keys = {k: v for k, v in t.items() if k != "family"}
    if ":" in family:
        _check_keys(p, keys, {"params"})
        params = _table(f"{p}.params", keys.get("params", {}))
        for k, v in params.items():
            if _is_number(v):
                _number(f"{p}.params.{k}", v)
            elif isinstance(v, list) and v and isinstance(v[0], list):
                _matrix(f"{p}.params.{k}", v)
            else:
                _vector(f"{p}.params.{k}", v)
        with _at({"": f"{p}.family", "formation": f"{p}.family"}):
            return entry_point_formation(n_followers, n, function=family, params=params)
    if family not in FORMATIONS:
        raise ScenarioError(
            f"{p}.family",
            f"unknown formation {family!r}; choose one of {sorted(FORMATIONS)} or an entry "
            "point 'package.module:function'",
        )
    builder = FORMATIONS[family]
    allowed, required = builder_keys(builder)
    _check_keys(p, keys, allowed, required)
    for k, v in keys.items():
        if _is_number(v):
            _number(f"{p}.{k}", v)
        elif isinstance(v, list) and v and isinstance(v[0], list):
            keys[k] = _matrix(f"{p}.{k}", v)
        else:
            _vector(f"{p}.{k}", v)
    with _at({"": f"{p}.family", **{k: f"{p}.{k}" for k in allowed}}):
        return builder(n_followers, n, **keys)


# --- gains: one entry per design method ------------------------------------------------


def _gains_explicit(system: FormationSystem, t: dict, p: str) -> Params:
    K = _matrix(f"{p}.K", t["K"])
    L = _matrix(f"{p}.observer_gain", t["observer_gain"])
    c = _number(f"{p}.c", t["c"], minimum=0.0)
    with _at({"": p, "c": f"{p}.c", "K": f"{p}.K", "observer_gain": f"{p}.observer_gain"}):
        return system.make_params(c, K, L)


def _gains_paper(system: FormationSystem, t: dict, p: str) -> Params:

    with _at(f"{p}.method"):
        return system.make_params(PAPER_C, PAPER_K, PAPER_OBSERVER_GAIN)


def _gains_theorem1(system: FormationSystem, t: dict, p: str) -> Params:

    c = _number(f"{p}.c", t.get("c", 6.0), minimum=0.0)
    gamma = t.get("gamma")
    gamma = None if gamma is None else _number(f"{p}.gamma", gamma, minimum=0.0)
    q = _string(f"{p}.q", t.get("q", "lemma"))
    if q not in ("paper", "lemma", "optimized"):
        raise ScenarioError(f"{p}.q", f"must be 'paper', 'lemma' or 'optimized', got {q!r}")
    scal = {k: _number(f"{p}.{k}", t[k]) for k in ("kappa", "p1", "kappa1") if k in t}
    if ("kappa" in scal) != ("p1" in scal):
        raise ScenarioError(f"{p}.kappa", "give both `kappa` and `p1` (or neither: best design)")
    with _at({"": p, "gamma": f"{p}.gamma", "c": f"{p}.c", "q": f"{p}.q"}), _solver_errors(p):
        if "kappa" in scal:
            des = synthesize(system, c=c, gamma=gamma, q=q, **scal)
        else:
            if "kappa1" in scal:
                raise ScenarioError(f"{p}.kappa1", "only with `kappa` and `p1`")
            des = best_design(system, c=c, gamma=gamma, q=q)
    return des.params(system)


@contextlib.contextmanager
def _solver_errors(p: str):
    try:
        yield
    except Exception as err:  # a raw cvxpy SolverError must not reach the user as a traceback
        if type(err).__module__.startswith("cvxpy"):
            raise ScenarioError(f"{p}.method", f"the LMI solver failed: {err}") from err
        raise


_THEOREM1_KEYS = {"c", "gamma", "q", "kappa", "p1", "kappa1"}

#: method -> (accepted keys, required keys, builder(system, table, key_path) -> Params).
#: Add a design method (e.g. ``formjax.design(system, method="lqr")``) as one entry here.
GAIN_METHODS: dict[str, tuple[set, set, Callable[[FormationSystem, dict, str], Params]]] = {
    "explicit": ({"c", "K", "observer_gain"}, {"c", "K", "observer_gain"}, _gains_explicit),
    "paper": (set(), set(), _gains_paper),
    "theorem1": (_THEOREM1_KEYS, set(), _gains_theorem1),
}


def _gains(t: dict, system: FormationSystem) -> Params:
    p = "gains"
    method = _string(f"{p}.method", t.get("method", "explicit"))
    if method not in GAIN_METHODS:
        raise ScenarioError(
            f"{p}.method", f"unknown method {method!r}; choose one of {sorted(GAIN_METHODS)}"
        )
    allowed, required, build = GAIN_METHODS[method]
    rest = {k: v for k, v in t.items() if k != "method"}
    _check_keys(p, rest, allowed, required)
    return build(system, rest, p)


# --- sampling and engine ------------------------------------------------------------------


_SCALAR_TYPES = ("bool", "int", "float", "str")


def _dataclass_table(path: str, t: dict, cls, fields, hints: Mapping[str, str] | None = None):
    """Keys of ``t`` checked against the dataclass/Module fields (type from the default).

    A field whose default is None takes its kind from the annotation (``bool | None``); one
    that holds an object (``RandomDigraph | None``) cannot be written in TOML and is refused
    with ``hints[name]`` (where the file sets it instead)."""
    defaults = {f.name: f.default for f in fields}
    kinds = {f.name: str(f.type).split("|")[0].strip() for f in fields}
    flags = {k for k, kind in kinds.items() if kind == "bool"}
    _check_keys(path, t, set(defaults))
    for k in t:
        if defaults[k] is None and kinds[k] not in _SCALAR_TYPES:
            where = (hints or {}).get(k, "")
            raise ScenarioError(
                f"{path}.{k}",
                f"takes a {kinds[k]} object, which a scenario file cannot hold, got "
                f"{type(t[k]).__name__} {t[k]!r}" + (f"; {where}" if where else ""),
            )
    out = {}
    for k, v in t.items():
        d, kp = defaults[k], f"{path}.{k}"
        if isinstance(d, bool) or k in flags:
            out[k] = _boolean(kp, v)
        elif isinstance(d, str):
            out[k] = _string(kp, v)
        elif isinstance(d, tuple):
            out[k] = tuple(float(x) for x in _vector(kp, v, len(d)))
        elif isinstance(d, int):
            out[k] = _number(kp, v, integer=True)
        else:
            out[k] = float(_number(kp, v))
    with _at({"": path, **{k: f"{path}.{k}" for k in defaults}}):
        return cls(**out)


def _initial(t: dict) -> InitialConditions:
    fields = dataclasses.fields(InitialConditions)
    hints = {"graphs": "draw a graph per run with `uncertainty.random_topology` instead"}
    return _dataclass_table("initial", t, InitialConditions, fields, hints)


def _engine(t: dict) -> EngineOptions:
    return _dataclass_table("engine", t, EngineOptions, dataclasses.fields(EngineOptions))


def _uncertainty(t: dict, n_followers: int):
    """``[uncertainty]``: ``(Uncertainty, RandomDigraph or None)``."""

    p = "uncertainty"
    names = {f.name for f in dataclasses.fields(Uncertainty)}
    _check_keys(p, t, names | {"random_topology"})
    out: dict[str, Any] = {}
    for k, v in t.items():
        kp = f"{p}.{k}"
        if k in ("edge_weights", "gamma"):
            out[k] = tuple(float(x) for x in _vector(kp, v, 2))
        elif k == "perturbation":
            out[k] = _string(kp, v)
        elif k != "random_topology":
            out[k] = float(_number(kp, v))
    with _at({"": p, **{k: f"{p}.{k}" for k in names}}):
        unc = Uncertainty(**out)
    graphs = None
    if "random_topology" in t:
        graphs = _random_topology(f"{p}.random_topology", t["random_topology"], n_followers)
    return unc, graphs


_TOPOLOGY_KEYS = {"model", "mean_in_degree", "radius", "k", "box", "on_failure", "max_tries"}


def _random_topology(kp: str, v, n_followers: int) -> RandomDigraph:
    """``random_topology``: a mean in-degree (Erdős–Rényi), or a table naming the family."""
    if not isinstance(v, Mapping):
        deg = float(_number(kp, v))
        with _at({"": kp}):
            graphs = RandomDigraph(n_followers=n_followers, mean_in_degree=deg)
        with _at(kp):
            graphs.check_feasible()  # a family without spanning trees: refused up front
        return graphs
    t = _table(kp, v)
    _check_keys(kp, t, _TOPOLOGY_KEYS)
    out: dict[str, Any] = {}
    for k, x in t.items():
        q = f"{kp}.{k}"
        if k in ("model", "on_failure"):
            out[k] = _string(q, x)
        elif k in ("k", "max_tries"):
            out[k] = int(_number(q, x, integer=True))
        elif k == "box":
            out[k] = tuple(float(b) for b in _vector(q, x))
        else:
            out[k] = float(_number(q, x))
    with _at({"": kp, **{k: f"{kp}.{k}" for k in _TOPOLOGY_KEYS}}):
        graphs = RandomDigraph(n_followers=n_followers, **out)
    with _at(kp):
        graphs.check_feasible()  # a family without spanning trees: refused up front
    return graphs


# --------------------------------------------------------------------------------------
# the public API
# --------------------------------------------------------------------------------------

_TOP = {"name", "description", "runs", "seed", "model", "graph", "formation", "gains"}
_TOP |= {"initial", "engine", "uncertainty"}


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario.

    Attributes:
        name: the scenario's name (file stem when not given).
        system: the :class:`~formjax.FormationSystem` (model, graph, formation).
        params: the gains and gamma as :class:`~formjax.Params`.
        initial: the :class:`~formjax.InitialConditions` distribution.
        options: :class:`~formjax.EngineOptions` from ``[engine]``, or None (the defaults).
        runs, seed: study defaults from the top level, or None.
        source: the parsed TOML as a dict (a deep copy; edit it and reload to vary).
        path: the file read, or None.
        uncertainty: the :class:`~formjax.Uncertainty` of ``[uncertainty]``, or None.
    """

    name: str
    system: FormationSystem
    params: Params
    initial: InitialConditions
    options: EngineOptions | None
    runs: int | None
    seed: int | None
    source: dict
    path: str | None = None
    uncertainty: Any = None

    def study_kwargs(self) -> dict:
        """``run_study`` keyword arguments this scenario fixes (initial, options, runs, seed,
        uncertainty)."""
        kw: dict[str, Any] = {"initial": self.initial, "options": self.options}
        if self.uncertainty is not None:
            kw["uncertainty"] = self.uncertainty
        if self.runs is not None:
            kw["runs"] = self.runs
        if self.seed is not None:
            kw["seed"] = self.seed
        return kw

    def error_system_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the linear part of the error system (14)/(16) with these gains.

        After a Schur transformation of L1 the stacked matrix is block triangular, so its
        spectrum is that of the blocks ``A + c lam B K`` and ``S - lam L B F`` over the
        eigenvalues lam of L1 (:mod:`formjax.stability`): one ``N x N`` eigenvalue problem
        and 2N small ones, never the dense ``N (n + s)`` matrix."""
        sysm, p = self.system, self.params
        A, B, F, S, L1 = (np.asarray(a, float) for a in (sysm.A, sysm.B, sysm.F, sysm.S, sysm.L1))
        K, Lo, c = np.asarray(p.K, float), np.asarray(p.observer_gain, float), float(p.c)
        lam = l1_eigenvalues(L1)[:, None, None]
        formation = np.linalg.eigvals(A[None] + c * lam * (B @ K)[None])
        observer = np.linalg.eigvals(S[None] - lam * (Lo @ B @ F)[None])
        return np.concatenate([formation.ravel(), observer.ravel()])

    def error_system_abscissa(self) -> float:
        """Largest real part of :meth:`error_system_eigenvalues` (< 0: a stable loop)."""
        return float(np.max(self.error_system_eigenvalues().real))

    def describe(self) -> list[str]:
        """Summary lines: dimensions, nonlinearity, graph and Lemma 1, gains, the error
        system's slowest mode (or its unstable one), engine options that are not defaults."""

        system, params = self.system, self.params
        N, n, m, s = system.dims
        adj = np.asarray(system.adjacency)
        eig = self.error_system_eigenvalues()
        worst = eig[int(np.argmax(eig.real))]
        lem = lemma1(system.L1, "lemma")
        nl = system.model.nonlinearity
        stab = (
            f"slowest eigenvalue real part {worst.real:.4g} (time constant {-1 / worst.real:.3g} s)"
            if worst.real < 0
            else f"NOT stable: eigenvalue {complex(worst):.4g} (Re >= 0)"
        )
        return [
            f"scenario {self.name!r}" + (f" ({self.path})" if self.path else ""),
            f"  N = {N} followers, n = {n}, m = {m}, s = {s}; nonlinearity "
            f"{self.source['model'].get('nonlinearity', 'sin')} "
            f"({getattr(nl, '__name__', type(nl).__name__)}), gamma = {float(params.gamma):g}",
            f"  graph: {int(np.count_nonzero(adj))} edges, "
            f"{int(np.count_nonzero(adj[1:, 0]))} follower(s) hear the leader; Lemma 1 "
            f"(Q = diag(q)): p0 = {lem.p0:.4g}, c >= 2 q_max/p0 = {lem.c_min:.4g}",
            f"  formation: {self.source['formation'].get('family')}; gains: "
            f"{self.source['gains'].get('method', 'explicit')}, c = {float(params.c):g}, "
            f"K = {np.asarray(params.K).round(5).tolist()}",
            f"  error system (14)/(16): {stab}",
            f"  engine: {_changed_options(self.options)}; runs = {self.runs}, seed = {self.seed}",
        ]

    def with_values(self, values: Mapping[str, Any]) -> Scenario:
        """A new scenario with dotted keys of the source replaced (``{"model.gamma": 0.05}``)."""
        src = copy.deepcopy(self.source)
        for k, v in values.items():
            set_key(src, k, v)
        return load_scenario(src, name=self.name)


def _changed_options(options) -> str:
    if options is None:
        return "defaults"
    base = EngineOptions()
    diff = [
        f"{f.name} = {getattr(options, f.name)!r}"
        for f in dataclasses.fields(options)
        if getattr(options, f.name) != getattr(base, f.name)
    ]
    return ", ".join(diff) + " (others default)" if diff else "defaults"


def set_key(source: dict, dotted: str, value) -> None:
    """Set ``source[a][b][c] = value`` for ``dotted = "a.b.c"``, creating tables as needed.

    Raises:
        ScenarioError: if a key on the way is not a table.
    """
    if not isinstance(dotted, str) or not dotted or any(not p for p in dotted.split(".")):
        raise ScenarioError(str(dotted), "expected a dotted key path such as 'model.gamma'")
    parts = dotted.split(".")
    t = source
    for i, part in enumerate(parts[:-1]):
        nxt = t.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(".".join(parts[: i + 1]), "is not a table")
        t = nxt
    t[parts[-1]] = value.tolist() if isinstance(value, np.ndarray) else value


def load_scenario(
    path_or_dict: str | os.PathLike | Mapping, *, name: str | None = None
) -> Scenario:
    """Read and validate a scenario file (or an already parsed dict).

    Args:
        path_or_dict: a TOML file, or a dict with the same structure.
        name: overrides the scenario's ``name``.

    Returns:
        A :class:`Scenario`.

    Raises:
        ScenarioError: unknown, missing, mistyped, misshaped or non-finite keys; the
            message starts with ``scenario key `<dotted.path>`:``.
        AssumptionError: the package's typed errors (SpanningTreeError,
            ControllabilityError, FormationFeasibilityError, ...) with the key in front.
        FileNotFoundError: if the file does not exist.

    Example:
        >>> sc = load_scenario(paper_scenario_path())
        >>> sc.system.dims
        (4, 2, 1, 2)
    """
    path = None
    if isinstance(path_or_dict, Mapping):
        source = copy.deepcopy(dict(path_or_dict))
    else:
        path = os.fspath(path_or_dict)
        if os.path.isfile(path) and os.path.getsize(path) > MAX_SCENARIO_BYTES:
            raise ScenarioError(
                "(file)",
                f"{path} has {os.path.getsize(path):,} bytes, more than the limit "
                f"{MAX_SCENARIO_BYTES:,} of a scenario file (a dense adjacency of a network "
                f"above {MAX_FOLLOWERS:,} followers is refused anyway; use [graph.random])",
            )
        text = read_scenario_text(path)
        try:
            source = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ScenarioError("(file)", f"{path} is not valid TOML: {err}") from None
    _check_keys("", source, _TOP, ("model", "graph", "formation", "gains"))
    nm = name or source.get("name")
    nm = (
        _string("name", nm)
        if nm is not None
        else (os.path.splitext(os.path.basename(path))[0] if path else "scenario")
    )
    if "description" in source:
        _string("description", source["description"])
    runs = source.get("runs")
    runs = None if runs is None else int(_number("runs", runs, integer=True, minimum=1))
    seed = source.get("seed")
    seed = None if seed is None else int(_number("seed", seed, integer=True, minimum=0))
    for key, v in (("runs", runs), ("seed", seed)):
        if v is not None and v > SEED_MAX:  # both index a 64-bit run key
            raise ScenarioError(key, f"must be at most 2^63 - 1, got {v}")
    tables = {k: _table(k, source[k]) for k in ("model", "graph", "formation", "gains")}
    initial = _initial(_table("initial", source.get("initial", {})))
    options = _engine(_table("engine", source["engine"])) if "engine" in source else None
    model = _model(tables["model"])
    s_true = tables["model"].get("S_true")
    s_true = None if s_true is None else _matrix("model.S_true", s_true)
    graph = _graph(tables["graph"])
    formation = _formation(tables["formation"], graph.n_followers, model.n)
    with _at("formation"):
        system = FormationSystem(model, graph, formation)
    params = _gains(tables["gains"], system)
    if s_true is not None:  # the exosystem that really generates w; the observer uses S
        with _at("model.S_true"):
            params = system.make_params(
                params.c, params.K, params.observer_gain, gamma=params.gamma, S_true=s_true
            )
    unc = None
    if "uncertainty" in source:
        unc, graphs = _uncertainty(_table("uncertainty", source["uncertainty"]), graph.n_followers)
        if graphs is not None:
            initial = dataclasses.replace(initial, graphs=graphs)
    src = copy.deepcopy(source)
    return Scenario(nm, system, params, initial, options, runs, seed, src, path, unc)


_BOMS = (
    (codecs.BOM_UTF32_LE, "UTF-32"),
    (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"),
    (codecs.BOM_UTF16_BE, "UTF-16"),
)


def read_scenario_text(path: str) -> str:
    """The text of a scenario file: UTF-8, with or without a byte-order mark.

    Raises:
        ScenarioError: (key ``(file)``) naming the file and the encoding problem: a UTF-16
            or UTF-32 file, or bytes that are not UTF-8 (Latin-1, Windows-1252), with the
            line and the byte; or a path that is not a readable file.
        FileNotFoundError: if the file does not exist.
    """
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise
    except OSError as err:
        why = err.strerror or type(err).__name__
        raise ScenarioError("(file)", f"cannot read {path}: {why}") from None
    save = "save it as UTF-8 (TOML files are UTF-8)"
    for bom, name in _BOMS:  # UTF-32 LE first: its mark begins with UTF-16 LE's
        if data.startswith(bom):
            raise ScenarioError("(file)", f"{path} is {name} text (byte-order mark); {save}")
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    if data.count(0) > len(data) // 4:  # every other byte zero: UTF-16 without a mark
        raise ScenarioError("(file)", f"{path} looks like UTF-16 text (no byte-order mark); {save}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ScenarioError(
            "(file)",
            f"{path} is not UTF-8: byte 0x{data[err.start]:02X} on line {line} (offset "
            f"{err.start}; Latin-1 or Windows-1252?); {save}",
        ) from None


def scenario_path(name: str) -> str:
    """Path of a scenario shipped in ``formjax/scenarios`` (e.g. ``"double_integrator"``)."""
    res = importlib.resources.files("formjax") / "scenarios" / f"{name}.toml"
    if not res.is_file():
        shipped = sorted(
            p.name[:-5]
            for p in (importlib.resources.files("formjax") / "scenarios").iterdir()
            if p.name.endswith(".toml")
        )
        raise ValueError(f"no packaged scenario {name!r}; shipped: {shipped}")
    return os.fspath(res)


def paper_scenario_path() -> str:
    """Path of the packaged ``paper.toml`` (the Section 5 example, equal to ``paper_example()``)."""
    return scenario_path("paper")


def scenario_template(preset: str = "paper") -> str:
    """A commented TOML scenario: ``"paper"`` (Section 5) or ``"blank"`` (every key explained,
    a small double integrator to edit)."""
    if preset not in ("paper", "blank"):
        raise ValueError(f"`preset` must be 'paper' or 'blank', got {preset!r}")
    with open(scenario_path(preset), encoding="utf-8") as fh:
        return fh.read()


# --------------------------------------------------------------------------------------
# writing (tune writes its tuned scenario with this)
# --------------------------------------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        x = float(v)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, np.ndarray):
        return _toml_value(v.tolist())
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} to TOML")


def scenario_to_toml(source: Mapping, header: str = "") -> str:
    """TOML text of a scenario dict (numbers written exactly: ``float`` repr round-trips)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []

    def emit(prefix: str, t: Mapping):
        scalars = {k: v for k, v in t.items() if not isinstance(v, Mapping)}
        subs = {k: v for k, v in t.items() if isinstance(v, Mapping)}
        if prefix and (scalars or not subs):
            lines.extend(["", f"[{prefix}]"])
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in subs.items():
            emit(_join(prefix, k), v)

    emit("", source)
    return "\n".join(lines).lstrip("\n") + "\n"
