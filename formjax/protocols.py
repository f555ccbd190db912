"""Monte Carlo comparison of the paper's static protocol (5)-(6) with the adaptive one.

:func:`compare_protocols` integrates the same initial states (and, with a random digraph
per run, the same graphs) under each protocol: the static one on the batched engine
(:func:`formjax.study_columns`), the adaptive variants of :mod:`formjax.adaptive` on
:func:`formjax.adaptive_engine.run_adaptive_batch`, and returns their per-run metrics side
by side (:class:`ProtocolComparison`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import positive_scalar
from ._errors import ShapeError
from .adaptive import AdaptiveParams, adaptive_state
from .adaptive_engine import _devices, flatten_adaptive, run_adaptive_batch
from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .graph import lemma1
from .montecarlo import study_columns
from .sampling import InitialConditions, graph_key, sample_run

__all__ = ["ProtocolComparison", "compare_protocols"]


@dataclasses.dataclass(frozen=True)
class ProtocolComparison:
    """Per-run metrics of the static and adaptive protocols over graphs and runs.

    Attributes:
        protocols: the protocol names, in order (static ones first, then the adaptive
            variants).
        metrics: ``{protocol: {column: (R,) array}}``, R = graphs x runs per graph; the
            columns of :func:`formjax.metrics.metrics_from_samples` (``ultimate_bound``,
            ``settling_time``, ``failed``, ...) plus ``gain_final`` and ``gain_max``
            (max over followers of c_i(T) and of max_t c_i(t); the constant c for a
            static protocol) and ``graph``, the graph index of each run.
        gains_final: ``{adaptive variant: (R, N) array}`` of c_i(T).
        static_gains: ``{protocol: (G,) array}``, the static c used on each graph.
        settings: horizon, tail, tolerances, sizes.
        graphs: with a graph per run (``initial.graphs``), the ``(R, N + 1, N + 1)``
            adjacency matrices every protocol used; else None.
    """

    protocols: tuple[str, ...]
    metrics: dict
    gains_final: dict
    static_gains: dict
    settings: dict
    graphs: np.ndarray | None = None

    def summary(self) -> list[dict]:
        """One row per protocol: counts and quantiles over the runs that did not fail."""
        rows = []
        for name in self.protocols:
            m = self.metrics[name]
            ok = ~m["failed"]
            row = {"protocol": name, "runs": int(ok.size), "failed": int((~ok).sum())}
            for col in ("ultimate_bound", "settling_time", "gain_final", "gain_max"):
                v = m[col][ok]
                for q, label in ((50, "median"), (95, "p95")):
                    row[f"{col}_{label}"] = float(np.percentile(v, q)) if v.size else np.nan
                row[f"{col}_max"] = float(v.max()) if v.size else np.nan
            rows.append(row)
        return rows

    def markdown(self) -> str:
        """The summary as a Markdown table (for a README)."""
        head = (
            "| protocol | runs | failed | ultimate bound median / p95 / max | "
            "settling time (s) median / p95 | gain c_i(T) median / max | max_t c_i(t) |\n"
            "|---|---:|---:|---|---|---|---:|\n"
        )
        lines = []
        for r in self.summary():
            lines.append(
                f"| {r['protocol']} | {r['runs']} | {r['failed']} | "
                f"{r['ultimate_bound_median']:.4g} / {r['ultimate_bound_p95']:.4g} / "
                f"{r['ultimate_bound_max']:.4g} | {r['settling_time_median']:.3g} / "
                f"{r['settling_time_p95']:.3g} | {r['gain_final_median']:.3g} / "
                f"{r['gain_final_max']:.3g} | {r['gain_max_max']:.3g} |"
            )
        return head + "\n".join(lines) + "\n"


def _graph_seed(seed: int, g: int, n_graphs: int) -> int:
    """Seed of graph g's runs: ``seed`` itself for one graph, else one drawn from (seed, g)."""
    if n_graphs == 1:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), g]).generate_state(1)[0])


def compare_protocols(
    systems: FormationSystem | Sequence[FormationSystem],
    params: Params,
    adaptive: AdaptiveParams | dict[str, AdaptiveParams],
    *,
    runs_per_graph: int,
    seed: int = 0,
    static_gains: Sequence[float | str] = (6.0, "c_min"),
    q_choice: str = "lemma",
    initial: InitialConditions | None = None,
    options=None,
    dt: float | None = None,
    chunk: int = 256,
    method: str = "dop853",
    devices=None,
    progress: bool = False,
) -> ProtocolComparison:
    """Monte Carlo comparison of the static protocol with the adaptive one, batched.

    Every graph g gets ``runs_per_graph`` runs; its run j starts from
    ``sample_run(PRNGKey(seed_g), j, system, initial)`` under every protocol (``seed_g`` is
    ``seed`` for one graph, else drawn from ``(seed, g)``). With ``initial.graphs`` (a
    :class:`formjax.RandomDigraph`) and one system, every run draws its own graph instead,
    from :func:`formjax.sampling.graph_key` ``(PRNGKey(seed), j)``, the same for every
    protocol; a draw without a spanning tree (``graph_ok`` False) is a failed run.

    The static protocol runs on the batched engine (:func:`formjax.study_columns`, one
    study per graph and gain, with the engine's own step choice); the adaptive variants on
    :func:`formjax.adaptive_engine.run_adaptive_batch` (checked fixed-step RK4, the gains in
    the batched state, all graphs in one compiled program as traced adjacency matrices).
    Both compute the metrics of :mod:`formjax.metrics` on the same observation grid.

    Args:
        systems: one system or several with equal dimensions (e.g. from
            :func:`formjax.adaptive.random_graph_systems`) and the same formation.
        params: static gains K, observer gain, gamma (its ``c`` is not used).
        adaptive: the adaptive parameters (same K and observer gain for a fair test), or
            a dict ``{name: AdaptiveParams}`` to compare several variants.
        runs_per_graph: runs on each graph.
        seed: integer seed of the initial states.
        static_gains: the static coupling gains to compare: numbers, or ``"c_min"`` for
            each graph's Lemma 1 bound ``2 q_max / p0`` (with ``q_choice``).
        q_choice: the Q of Lemma 1 for ``"c_min"`` (``"lemma"`` is valid on any graph).
        initial: initial-condition distribution (default :class:`InitialConditions`),
            optionally with a graph per run (``graphs``).
        options: :class:`formjax.EngineOptions` (horizon, tail, grid, metric settings,
            step-choice targets) shared by both engines; default ``EngineOptions()``.
        dt: the adaptive kernel's step (e.g. an earlier choice's); None chooses it on a
            pilot. Either way every run checks its own step.
        chunk: runs per compiled adaptive call (a multiple of 8).
        method: the adaptive kernel's integrator, ``"dop853"`` or ``"rk4"``.
        devices: None (one device), ``"all"`` or a count: local devices for both
            engines (e.g. the CPU devices of ``jax_num_cpu_devices``).
        progress: tqdm bars.

    Returns:
        A :class:`ProtocolComparison`. Failed runs (non-finite, diverged, or an adaptive
        run whose own step check failed) are counted, never averaged in.
    """
    systems = [systems] if isinstance(systems, FormationSystem) else list(systems)
    if not systems:
        raise ValueError("`systems` must hold at least one FormationSystem")
    dims = systems[0].dims
    for k, s in enumerate(systems):
        if s.dims != dims:
            raise ShapeError(f"`systems[{k}]` has dims {s.dims}, systems[0] has {dims}")
    if isinstance(adaptive, AdaptiveParams):
        adaptive = {"adaptive": adaptive}
    N, n = dims[0], dims[1]
    for name, f in [("params", params.formation)] + [(k, a.formation) for k, a in adaptive.items()]:
        shape = tuple(jnp.shape(systems[0].formation(0.0, f)))
        if shape != (N, n):
            raise ShapeError(
                f"the formation parameters of `{name}` give d(0) of shape {shape}, the systems "
                f"need ({N}, {n}); build them with systems[0].make_params / adaptive_params"
            )
    if isinstance(runs_per_graph, bool) or int(runs_per_graph) < 1:
        raise ValueError(f"`runs_per_graph` must be a positive integer, got {runs_per_graph!r}")
    initial = InitialConditions() if initial is None else initial
    per_run = getattr(initial, "graphs", None) is not None
    if per_run and len(systems) > 1:
        raise ValueError("with `initial.graphs` (a graph per run) pass one system, not a list")
    if per_run and any(isinstance(g, str) for g in static_gains):
        raise ValueError(
            "`static_gains` 'c_min' needs one graph per study; with `initial.graphs` every run "
            "has its own graph: give numbers"
        )
    options = EngineOptions() if options is None else options
    if devices is None:
        n_devices = 1
    else:
        n_devices = jax.local_device_count() if devices == "all" else devices
        _devices(n_devices)  # the one-line error on a bad count
    runs = int(runs_per_graph)
    names, cs = [], []
    for g in static_gains:
        if isinstance(g, str):
            if g != "c_min":
                raise ValueError(f"`static_gains` entries must be numbers or 'c_min', got {g!r}")
            names.append(f"static, c = c_min ({q_choice} Q)")
            cs.append(np.array([lemma1(s.L1, q_choice).c_min for s in systems]))
        else:
            names.append(f"static, c = {float(g):g}")
            cs.append(np.full(len(systems), positive_scalar("static_gains", g)))
    seeds = [_graph_seed(seed, g, len(systems)) for g in range(len(systems))]
    graph_of_run = np.repeat(np.arange(len(systems)), runs)
    metrics: dict[str, dict] = {}
    wall = {"static": time.perf_counter()}
    for name, c in zip(names, cs, strict=True):
        parts = []
        for g, system in enumerate(systems):
            cols = study_columns(
                system,
                params._replace(c=np.float64(c[g])),
                runs=runs,
                seed=seeds[g],
                initial=initial,
                options=options,
                devices=n_devices,
            )
            cols["gain_final"] = cols["gain_max"] = np.full(runs, c[g])
            parts.append(cols)
        metrics[name] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    @jax.jit
    def initial_states(key, c0):
        def one(j):
            y = sample_run(key, j, systems[0], initial)
            amp = jnp.sqrt(jnp.max(jnp.sum(y.w**2, -1)))
            if not per_run:
                return flatten_adaptive(adaptive_state(y, c0)), amp, None, None
            a, ok = initial.graphs.sample(graph_key(key, j))
            return flatten_adaptive(adaptive_state(y, c0)), amp, a, ok

        return jax.vmap(one)(jnp.arange(runs))

    wall["static"] = time.perf_counter() - wall["static"]
    wall["adaptive"] = time.perf_counter()
    graphs, graph_ok = None, np.ones(len(graph_of_run), bool)
    if len(systems) > 1:
        graphs = np.stack([np.asarray(systems[g].adjacency, float) for g in graph_of_run])
    finals, steps = {}, {}
    for name, ap in adaptive.items():
        Y0, amp, adj, ok = zip(
            *(initial_states(jax.random.PRNGKey(s), jnp.asarray(ap.c0, float)) for s in seeds),
            strict=True,
        )
        if per_run:
            graphs, graph_ok = np.asarray(adj[0]), np.asarray(ok[0])
        res = run_adaptive_batch(
            systems[0],
            ap,
            np.concatenate(Y0),
            graphs,
            options=options,
            dt=dt,
            chunk=chunk,
            method=method,
            devices=n_devices,
            progress=progress,
        )
        metrics[name] = {**res.metrics, "disturbance_amplitude": np.concatenate(amp)}
        if per_run:
            metrics[name]["graph_ok"] = graph_ok
            metrics[name]["failed"] = metrics[name]["failed"] | ~graph_ok
        finals[name], steps[name] = res.gains_final, res.step.to_dict()
    wall["adaptive"] = time.perf_counter() - wall["adaptive"]
    for m in metrics.values():
        m["graph"] = np.arange(runs) if per_run else graph_of_run
        m["failed"] = np.asarray(m["failed"], bool)
    return ProtocolComparison(
        graphs=graphs if per_run else None,
        protocols=tuple(metrics),
        metrics=metrics,
        gains_final=finals,
        static_gains=dict(zip(names, cs, strict=True)),
        settings={
            "n_graphs": runs if per_run else len(systems),
            "runs_per_graph": runs,
            "seeds": seeds,
            "horizon": options.horizon,
            "tail": options.tail,
            "obs_dt": options.obs_dt,
            "static": "formjax.study_columns (the engine's own step choice)",
            "adaptive": f"formjax.adaptive_engine.run_adaptive_batch (checked {method})",
            "adaptive_steps": steps,
            "wall_s": wall,
        },
    )
