"""Monte Carlo studies of the ultimate bound: one chunked loop, stores, devices, clusters.

A study integrates ``runs`` closed loops of one scenario (system + params) with the batched
engine (:mod:`formjax.engine`). Run i starts from ``InitialConditions.sample(run_key(key,
i))``, which is ``fold_in(key, i)`` for every id below 2^32 (:func:`run_key`), so a run's
result depends only on (seed, i), never on the chunk size, the number of devices, the
cluster or the order in which chunks finish. Run ids are 64-bit: the compiled program takes
its first id as a ``(hi, lo)`` pair of uint32.

A chunk (the unit of storage and of a cluster task) is integrated as a sequence of *blocks*
of one compiled size, the last padded with the runs that follow it (computed, then
dropped). The block size is a power of two times 8 x devices chosen from what determines
the program (the state size, the memory, the devices), never from the run count, and the
compiled program is cached by the study's fingerprint
(:func:`formjax._fingerprint.system_key`, the options, the initial conditions, the
dtypes, the devices): a second study of the scenario with another run count or seed
compiles nothing. Blocks, compiled programs and the loop are :mod:`formjax.chunks`.

Every consumer goes through one loop over chunks (:func:`formjax.chunks._execute`):
:func:`run_study`, :func:`formjax.sweeps.sweep`, :func:`study_columns` (held-out
evaluation in :mod:`formjax.tuning`, the synthesize command's simulation check) and the
cluster path (:mod:`formjax.cluster`, each chunk a Dask task). A chunk is split over local
XLA devices with ``jax.shard_map``. Studies of the adaptive protocol (params an
:class:`~formjax.adaptive.AdaptiveParams`) take the same loop: their chunks draw the same
runs and integrate them with :func:`formjax.adaptive_engine.adaptive_columns` (its blocks
dealt out to the devices).

Storage (``out=``) is :mod:`formjax.store`: a locked directory with ``manifest.json``
(fingerprint over everything but the run count), Parquet chunks with content hashes in an
index, verification on resume (bad chunks are recomputed and reported), run ids checked
unique and complete before ``summary.json`` is written. Before anything is allocated the
study estimates its memory, disk and time (:func:`formjax.resources.estimate_resources`)
and refuses what cannot fit unless ``allow_large=True``.

Statistics (:func:`summarize`) exclude failed runs, growing runs and runs that lost the
leader for the whole tail (each counted separately) and report unsettled runs (included,
counted); the summary's ``validity`` block carries the checks the numbers rest on
(:mod:`formjax.validity`). The JSON conventions are those of :mod:`formjax._io`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
import platform
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from ._checks import check_seed, warn_if_no_x64
from ._fingerprint import describe, fingerprint, formation_probe, nonlinearity_probe, system_key
from ._sharding import program_key
from ._size import ResourceError
from ._version import __version__
from .adaptive import AdaptiveParams
from .adaptive_engine import (
    AdaptiveIntegration,
    adaptive_accuracy,
    resolve_adaptive_options,
    study_block,
)
from .chunks import (
    _chunk_and_block,
    _device_list,
    _execute,
    _round_chunk,
    _Spec,
    _uncertain_block,
    chunk_runner,
)
from .cluster import check_cluster, connect
from .dynamics import FormationSystem, Params
from .engine import EngineOptions, error_traces
from .metrics import EXCLUDING_FLAGS, included_runs
from .model import check_true_exosystem
from .resources import ResourceEstimate, _guard, estimate_resources
from .sampling import InitialConditions, run_key
from .sampling import _start as _start
from .simulate import check_horizon, check_params
from .store import (
    MAX_RUN_ID,
    StudyLock,
    StudyStore,
    check_directory,
    check_run_ids,
    missing_ranges,
    read_manifest,
)
from .uncertainty import (
    check_uncertainty,
    resolve_options,
    runs_batched,
    time_invariant_initial,
)
from .validity import study_validity

__all__ = [
    "PERCENTILES",
    "IntegrityWarning",
    "ResourceError",
    "ResourceEstimate",
    "StudyResult",
    "chunk_runner",
    "estimate_resources",
    "included_runs",
    "load_study",
    "run_key",
    "run_study",
    "study_columns",
    "summarize",
]

PERCENTILES = (1, 5, 25, 50, 75, 95, 99)
FORMAT = "formjax-montecarlo-3"


class IntegrityWarning(UserWarning):
    """A stored chunk failed verification and is recomputed."""


# --------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------


def summarize(
    metrics: dict[str, np.ndarray],
    certified_bound: float | None = None,
    numerical_error: float | None = None,
    window: tuple[float, float] | None = None,
    one_loop: bool = False,
) -> dict:
    """Statistics of a study: failed runs are counted and excluded, never averaged in.

    Growing runs (their tail maximum is no ultimate bound) and, with link failures, runs
    that did not hear the leader over the whole tail are excluded the same way and
    counted under their own keys (``growing``, ``leader_lost``); ``excluded`` counts
    every run left out.

    Args:
        metrics: per-run columns (as returned by :func:`run_study`): at least ``failed``,
            ``settled`` and the metric columns.
        certified_bound: a certified ultimate bound (e.g. Theorem 1's) to compare with.
        numerical_error: the engine's estimated relative error of the metrics (the step
            choice's ``estimated_error``); a result metric whose spread over the runs is
            within it is reported as one value (:func:`formjax.statistics.spread_report`).
        window, one_loop: the study's ``(tail, horizon)`` in seconds and whether its runs
            share one loop (no uncertainty model, no per-run graph), for the spread note
            on runs still converging to one orbit (:func:`formjax.spread.convergence`).

    Returns:
        ``{"count", "failures", "unsettled", "metrics": {name: {mean, std, min, p1, ...,
        p99, max, n}}, "spread"}`` plus, with a certified bound, ``fraction_above_certified``
        (runs whose ultimate bound exceeds it) and ``certified_over_observed`` (certified
        bound divided by the largest observed ultimate bound) and ``certified_over_median``.
        Each result metric's entry has ``relative_spread``, ``one_value`` and ``error`` (the
        half-width to quote with the value when it is one value); ``spread`` has the
        ``tolerance``, the ``one_value`` metrics and a ``note`` in words (None when every
        metric has a distribution). A statistic that does not exist (every run failed) is
        None with a ``note`` saying why.
    """
    from .spread import spread_report

    failed = np.asarray(metrics["failed"], bool)
    ok = included_runs(metrics)
    out: dict[str, Any] = {
        "count": int(failed.size),
        "failures": int(failed.sum()),
        "unsettled": int((ok & ~np.asarray(metrics["settled"], bool)).sum()),
        "metrics": {},
    }
    for flag in EXCLUDING_FLAGS:
        if flag in metrics:
            out[flag] = int((~failed & np.asarray(metrics[flag], bool)).sum())
    out["excluded"] = int((~ok).sum())
    if not failed.all() and not ok.any():
        out["note"] = (
            "every run failed or was excluded (growing, or the leader lost): no statistic "
            "over included runs exists"
        )
    elif not ok.any():
        out["note"] = "every run failed: no statistic over successful runs exists"
    names = [k for k in metrics if k not in ("run", "failed", "settled", *EXCLUDING_FLAGS)]
    for name in names:
        v = np.asarray(metrics[name], float)[ok]
        v = v[np.isfinite(v)]  # e.g. a settling time that never came
        if v.size == 0:
            out["metrics"][name] = None
            continue
        pct = np.percentile(v, PERCENTILES)
        stats = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min())}
        stats.update({f"p{p}": float(x) for p, x in zip(PERCENTILES, pct, strict=True)})
        stats["max"] = float(v.max())
        stats["n"] = int(v.size)
        out["metrics"][name] = stats
    report = spread_report(metrics, numerical_error, window, one_loop)
    for name, sp in report.pop("metrics").items():
        if out["metrics"].get(name) is not None:
            out["metrics"][name].update(
                relative_spread=sp["relative_spread"], one_value=sp["one_value"], error=sp["error"]
            )
    out["spread"] = report
    if certified_bound is not None:
        cb = float(certified_bound)
        ub = np.asarray(metrics["ultimate_bound"], float)[ok]
        out["certified_bound"] = cb
        if ub.size and math.isfinite(cb):
            out["fraction_above_certified"] = float(np.mean(ub > cb))
            out["certified_over_observed"] = cb / float(ub.max())
            out["certified_over_median"] = cb / float(np.median(ub))
        else:
            why = "no successful run" if not ub.size else "the certified bound is not finite"
            for k in ("fraction_above_certified", "certified_over_observed"):
                out[k] = None
            out["certified_over_median"] = None
            out["certified_note"] = why
    return out


# --------------------------------------------------------------------------------------
# per-run columns in memory
# --------------------------------------------------------------------------------------


def study_columns(system: FormationSystem, params: Params, *, runs: int, **study) -> dict:
    """Per-run columns of ``runs`` runs, in memory: :func:`run_study`'s ``metrics``.

    Takes run_study's keywords (``seed``, ``initial``, ``options``, ``chunk``, ``devices``,
    ``allow_large``, ...) except ``out``; the same loop, keys and columns. An explicit dt
    in ``options`` is used as given, without the accuracy check.
    """
    if study.get("out") is not None:
        raise ValueError("`out`: study_columns keeps the columns in memory; use run_study(out=)")
    options = study.pop("options", None)
    options = EngineOptions() if options is None else options
    if options.dt is not None:
        options = dataclasses.replace(options, check_dt=False)
    return run_study(system, params, runs=runs, options=options, **study).metrics


# --------------------------------------------------------------------------------------
# manifest
# --------------------------------------------------------------------------------------


def _scenario(system: FormationSystem, params: Params) -> dict:
    """The system by behaviour (:mod:`formjax._fingerprint`): every field of the system,
    its model and formation, user functions by source and module hash, and the values of
    the nonlinearity and the formation on fixed probes."""
    return {
        "system": describe(system),
        "probes": {
            "nonlinearity": nonlinearity_probe(system.model.nonlinearity, system.model.n),
            "formation": formation_probe(system.formation.fn, params.formation),
        },
        "params": describe(params._asdict()),
    }


def _first_difference(old: dict, new: dict) -> str:
    """Where two manifests first differ, as a dotted path (``fields`` levels left out)."""

    def walk(a, b, path):
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                if k in ("fingerprint", "runs", "versions", "settings") and not path:
                    continue
                if a.get(k, ...) != b.get(k, ...):
                    return walk(a.get(k), b.get(k), path if k == "fields" else [*path, k])
        elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                if x != y:
                    return walk(x, y, [*path, str(i)])
        return ".".join(path)

    where = walk(old, _io.to_jsonable(new), [])
    return f"`{where}` differs" if where else "the manifests differ"


def _versions() -> dict:
    import pyarrow

    return {
        "formjax": __version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "pyarrow": pyarrow.__version__,
        "python": platform.python_version(),
    }


def _manifest(system, params, options, initial, seed, runs, uncertainty=None, adaptive=None):
    """The manifest; its fingerprint covers everything that determines a run but `runs`
    (computed from the arguments alone: nothing is simulated)."""
    c = params.c if adaptive is None else params.c0
    body = {
        "format": FORMAT,
        "seed": int(seed),
        "options": describe(dataclasses.asdict(options)),
        "initial": describe(dataclasses.asdict(initial)),
        "scenario": _scenario(system, params),
        "dtype": str(jnp.asarray(c).dtype),
    }
    if uncertainty is not None:  # absent for nominal studies
        body["uncertainty"] = describe(uncertainty.to_dict())
    if adaptive is not None:  # absent for the static protocol
        body["protocol"] = "adaptive"
        body["adaptive"] = adaptive._asdict()
    body = _io.to_jsonable(body)
    fingerprint = hashlib.sha256(_io.dumps_json(body, sort_keys=True).encode()).hexdigest()
    return {**body, "fingerprint": fingerprint, "runs": int(runs), "versions": _versions()}


# --------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class StudyResult:
    """The outcome of :func:`run_study`.

    Attributes:
        metrics: per-run columns (``run``, ``failed``, ``settled``, metrics, per-follower
            bounds ``ultimate_bound_i``, ``disturbance_amplitude``), in run order.
        summary: :func:`summarize` of the metrics (plus timings and the integrity report).
        options: the resolved engine options (dt included).
        traces: ``(t, ||e(t)||)`` for the first ``n_traces`` runs, or None.
        out: the output directory, or None.
    """

    metrics: dict[str, np.ndarray]
    summary: dict
    options: EngineOptions
    traces: tuple[np.ndarray, np.ndarray] | None = None
    out: str | None = None

    @property
    def runs(self) -> int:
        """Number of runs."""
        return int(self.metrics["run"].size)

    @property
    def failures(self) -> int:
        """Number of failed (diverged or non-finite) runs, excluded from the statistics."""
        return int(np.sum(self.metrics["failed"]))

    @property
    def ok(self) -> np.ndarray:
        """Mask of the runs the statistics use (not failed, not growing, leader not lost)."""
        return included_runs(self.metrics)

    @property
    def ultimate_bound(self) -> np.ndarray:
        """Tail-window maximum of ||e|| of every successful run."""
        return np.asarray(self.metrics["ultimate_bound"])[self.ok]

    def quantile(self, q: float, metric: str = "ultimate_bound") -> float:
        """A quantile of a metric over the successful runs (NaN when none succeeded)."""
        v = np.asarray(self.metrics[metric], float)[self.ok]
        return float(np.quantile(v, q)) if v.size else math.nan

    def plot(self, *, certified_bound: float | None = None, ax=None):
        """Histogram and ECDF of the ultimate bound (:func:`plot_bound_distribution`)."""
        from .plotting.montecarlo import plot_bound_distribution

        cb = self.summary.get("certified_bound") if certified_bound is None else certified_bound
        return plot_bound_distribution(self.metrics, certified_bound=cb, ax=ax)


def _check_positive_int(name, v, maximum: int | None = None):
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
        raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
    if maximum is not None and v > maximum:
        raise ValueError(f"`{name}` = {v} is out of range: it must be in 1 .. {maximum}")
    return int(v)


def run_study(
    system: FormationSystem,
    params: Params,
    *,
    runs: int,
    seed: int = 0,
    initial: InitialConditions | None = None,
    options: EngineOptions | None = None,
    chunk: int | None = None,
    devices: int | Sequence[Any] | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    certified_bound: float | None = None,
    n_traces: int = 0,
    progress: Callable[[int, int, float], None] | None = None,
    cluster=None,
    allow_large: bool = False,
    uncertainty=None,
    settings: Mapping[str, Any] | None = None,
) -> StudyResult:
    """Monte Carlo study of one scenario: ``runs`` closed loops, metrics and statistics.

    Args:
        system, params: the scenario (params are traced: no recompilation between studies).
            :class:`~formjax.adaptive.AdaptiveParams` give a study of the adaptive protocol
            (Remark 4, :mod:`formjax.adaptive`): the same runs (initial states and per-run
            graphs) integrated by :func:`formjax.adaptive_engine.run_adaptive_batch` at one
            step chosen before the chunks on the study's first ``options.pilot_runs``
            runs (each run checks its own step and is refined or flagged), with its
            columns (``gain_final``, ``gain_max``, ``dt``, ``refused``, ``inaccurate``, ...)
            besides the static ones; the summary's ``accuracy`` counts the refined,
            refused and inaccurate runs.
        runs: number of runs (1 .. 2^63 - 1).
        seed: PRNG seed (-2^63 .. 2^63 - 1); run i uses ``run_key(PRNGKey(seed), i)``.
            The step choice's pilot runs are seed 0's whatever the seed (one step per
            scenario, chosen once per process).
        initial: the initial-condition distribution (default: the paper's setting).
        options: engine options (default: 60 s horizon, 20 s tail, automatic dt).
        chunk: runs per chunk (the unit of storage, of a cluster task and of a progress
            report), rounded up to a multiple of 8 x devices; it also caps the compiled
            block. Default: sized from the runs (at most 2048, balanced, a multiple of the
            block). A chunk is integrated as blocks of one compiled size chosen per
            scenario and devices, never from the run count (a power of two times 8 x
            devices, at most 2048 runs, on the CPU about 8192 state entries per device,
            within the memory), the last block padded: a study with another run count or
            seed compiles nothing; the results do not depend on either size.
        devices: number of local devices to shard each chunk over, or a list of devices
            (default: all local devices; on a multi-core CPU with one XLA device a warning,
            once, gives the line that enables the others).
        out: directory for manifest, Parquet chunks and summary (None: keep in memory).
        resume: continue a study in ``out``: same scenario, options and seed; ``runs`` may
            be raised (only the new runs are computed) and ``chunk`` may differ. Every
            kept chunk is verified; one that fails is recomputed (an
            :class:`IntegrityWarning` says which and why).
        certified_bound: compare the observed bounds with it in the summary.
        n_traces: record ||e(t)|| on the observation grid for the first n runs (plots).
        progress: called as ``progress(done_runs, total_runs, seconds)`` after each chunk.
        cluster: a ``dask.distributed.Client``, a scheduler address or ``"local:N"`` (N
            local worker processes): each chunk becomes a task there (:mod:`formjax.cluster`);
            the results are those of a one-process study, bit for bit.
        allow_large: run even when :func:`estimate_resources` says it does not fit.
        uncertainty: a :class:`~formjax.Uncertainty`: link failures, noise, plant
            parameters, edge weights and saturation sampled per run; the runs use the
            fixed-step kernel of :mod:`formjax.uncertainty` and its step check, on the
            same devices and in blocks of ``8 x devices x 2^k`` runs, the smallest that
            holds the chunk up to the engine's block (the last one padded). Part of the
            manifest fingerprint.
        settings: JSON-ready facts about how the study was set up, recorded as
            ``"settings"`` in the manifest and the summary and not part of the fingerprint
            (the CLI records each option's value and origin: flag, scenario file or default).

    Raises:
        ShapeError: if a field of ``params`` does not match the system (as in
            :func:`~formjax.simulate`: "`params.K` must have shape (m, n) = ...").
        OutOfRangeError: a ``seed`` that is not a 64-bit integer.
        ValueError: on bad arguments, or a manifest in ``out`` that does not match.
        ResourceError: a study that does not fit the memory or disk (with the estimate).
        FileExistsError: if ``out`` holds a study (or chunk data) and ``resume`` is False.
        formjax.store.StudyLockedError: another process is writing ``out``.
    """
    runs = _check_positive_int("runs", runs, MAX_RUN_ID)
    if chunk is not None:
        chunk = _check_positive_int("chunk", chunk)
    seed = check_seed(seed)
    adaptive = AdaptiveIntegration() if isinstance(params, AdaptiveParams) else None
    check_params(system, params if adaptive is None else params.static(params.c0))
    n_traces = int(n_traces)
    if n_traces < 0:
        raise ValueError(f"`n_traces` must be >= 0, got {n_traces}")
    warn_if_no_x64("formjax.run_study")
    if adaptive is not None:
        _check_adaptive_study(uncertainty, n_traces)
    if uncertainty is not None:
        check_uncertainty(uncertainty, n_traces)
    check_cluster(cluster)  # syntax and reachability, before any computation
    initial = InitialConditions() if initial is None else initial
    if getattr(initial, "graphs", None) is not None:  # a family without spanning trees
        initial.graphs.check_feasible()
    options = EngineOptions() if options is None else options
    dev_list = _device_list(devices)
    chunk_arg, chunk = chunk, _round_chunk(chunk, len(dev_list), runs)
    if out is not None:
        out = os.fspath(out)
        if not out or (os.path.exists(out) and not os.path.isdir(out)):
            raise ValueError(f"`out` = {out!r} must be a directory path")
        # what is there must be formjax's, and a study is only continued on request,
        # both before any work
        if check_directory(out, FORMAT) is not None and not resume:
            raise FileExistsError(_HOLDS_STUDY.format(out=out))
    # the guard first: it needs sizes only, not even the stability limit behind dt
    est = estimate_resources(
        system, options, runs=runs, chunk=chunk, devices=len(dev_list), out=out
    )
    _guard(est, allow_large)
    check_horizon(system, params, options.horizon)
    check_true_exosystem(params.S_true, "params.S_true")
    block = scenario = columns_of = None
    manifest_initial, manifest_uncertainty = initial, uncertainty
    if uncertainty is not None and runs_batched(uncertainty, system, options):
        # a fixed loop of its own per run (graph, weights, plant, exosystem, gamma): the
        # batched engine's per-run graphs or loops, at the exponential kernel's step, with
        # the fixed-step kernel's columns
        had_graphs = getattr(initial, "graphs", None) is not None
        initial = time_invariant_initial(system, initial, uncertainty)
        columns_of = (had_graphs, initial.graphs, seed)
        uncertainty = None
    if adaptive is not None:  # one step for the study, from its own first runs
        options = resolve_adaptive_options(options, system, params, initial, seed, adaptive)
        block = study_block(chunk, len(dev_list))
    elif uncertainty is None:
        # the pilot is seed 0's for every seed: one step choice per scenario
        options = options.resolve(system, params, initial=initial)
        scenario = (system_key(system), fingerprint(initial))
        chunk, block = _chunk_and_block(
            system, options, initial, params, dev_list, chunk_arg, runs, scenario
        )
        # the step is known now: the exponential kernel's tables, before compiling a block
        est = estimate_resources(
            system, options, runs=runs, chunk=block, devices=len(dev_list), out=out
        )
        _guard(est, allow_large)
    else:
        options = resolve_options(options, system, params, uncertainty, initial=initial, seed=seed)
        scenario = (system_key(system), fingerprint(initial))
        pkey = program_key(system, options, initial, params, dev_list, scenario)
        block = _uncertain_block(system, options, dev_list, pkey, chunk)

    manifest = _manifest(
        system, params, options, manifest_initial, seed, runs, manifest_uncertainty, adaptive
    )
    settings = None if settings is None else _io.to_jsonable(dict(settings))
    if settings is not None:
        manifest["settings"] = settings
    spec = _Spec(
        system, params, options, initial, chunk, seed, uncertainty, block, scenario, columns_of,
        adaptive,
    )  # fmt: skip
    client, close_cluster = _open_cluster(cluster)
    where = {
        "devices": len(dev_list),
        "chunk": chunk,
        "block": block,
        "cluster": _cluster_name(client),
    }
    try:
        if out is None:
            parts: list[dict] = []
            timing = _execute(
                spec,
                missing_ranges(runs, [], chunk),
                parts.append,
                devices=dev_list,
                cluster=client,
                progress=progress,
            )
            parts.sort(key=lambda c: int(c["run"][0]))
            metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            check_run_ids(metrics["run"], runs)
            integrity = {
                "kept_chunks": 0,
                "kept_runs": 0,
                "computed_chunks": len(parts),
                "problems": [],
            }
            summary, traces = _finish(spec, metrics, certified_bound, n_traces, timing, est)
            summary["timing"].update(where)
            summary["integrity"] = integrity
            summary["settings"] = settings
        else:
            os.makedirs(out, exist_ok=True)
            with StudyLock(out):
                integrity, metrics, timing = _stored_study(
                    spec, out, manifest, resume, dev_list, client, progress
                )
                summary, traces = _finish(spec, metrics, certified_bound, n_traces, timing, est)
                summary["timing"].update(where)
                summary["integrity"] = integrity
                summary["settings"] = settings
                _io.write_json(os.path.join(out, "summary.json"), summary)
                if traces is not None:
                    buf = io.BytesIO()
                    np.savez(buf, t=traces[0], error_norm=traces[1])
                    _io.atomic_write_bytes(os.path.join(out, "traces.npz"), buf.getvalue())
    finally:
        if close_cluster is not None:
            close_cluster()
    return StudyResult(metrics=metrics, summary=summary, options=options, traces=traces, out=out)


def _check_adaptive_study(uncertainty, n_traces) -> None:
    if uncertainty is not None:
        raise ValueError(
            "`uncertainty` is not available with adaptive params (an AdaptiveParams): pass "
            "uncertainty=None, or static Params for an uncertain study"
        )
    if n_traces:
        raise ValueError("`n_traces` must be 0 with adaptive params (traces are static runs)")


_HOLDS_STUDY = (
    "`out` = {out!r} already holds a study; pass resume=True (--resume) to continue it or "
    "choose another directory"
)


def _open_cluster(cluster):
    if cluster is None:
        return None, None
    return connect(cluster)


def _cluster_name(client) -> str | None:
    if client is None:
        return None
    return str(getattr(client, "scheduler", None) and client.scheduler.address)


def _stored_study(spec, out, manifest, resume, dev_list, client, progress):
    """Resume or start the study in ``out`` (lock held): verify, plan, compute, load."""
    store = StudyStore(out)
    mpath = os.path.join(out, "manifest.json")
    old = read_manifest(out, FORMAT)
    fp, runs = manifest["fingerprint"], manifest["runs"]
    if old is not None:
        if not resume:
            raise FileExistsError(_HOLDS_STUDY.format(out=out))
        if old["fingerprint"] != fp:
            raise ValueError(
                f"cannot resume: the study in {out!r} has a different scenario, options or "
                "seed (manifest fingerprint differs): " + _first_difference(old, manifest)
            )
        if old["runs"] > runs:
            raise ValueError(
                f"`runs` = {runs} is below the {old['runs']} runs of the study in {out!r}: a "
                "study can grow, not shrink (read a subset with load_study)"
            )
    elif store.records() or any(f.endswith(".parquet") for f in os.listdir(store.chunks)):
        if not resume:
            raise FileExistsError(
                f"`out` = {out!r} holds chunk data but no manifest; pass resume=True to keep "
                "the chunks that were computed for this very study (verified), or choose "
                "another directory"
            )
    _io.write_json(mpath, manifest)
    kept, problems = store.verify(fp, runs)
    for line in problems:
        warnings.warn(line, IntegrityWarning, stacklevel=3)
    records = list(kept)
    tasks = missing_ranges(runs, kept, spec.chunk)
    kept_runs = sum(r.n for r in kept)
    timing = _execute(
        spec,
        tasks,
        lambda cols: records.append(store.write_chunk(cols, fp)),
        devices=dev_list,
        cluster=client,
        progress=progress,
        done=kept_runs,
        total=runs,
    )
    metrics = store.load(records, runs)
    integrity = {
        "kept_chunks": len(kept),
        "kept_runs": kept_runs,
        "computed_chunks": len(tasks),
        "problems": problems,
    }
    return integrity, metrics, timing


def _finish(spec, metrics, certified_bound, n_traces, timing, est):
    acc = spec.options.accuracy
    summary = summarize(
        metrics,
        certified_bound,
        None if acc is None else acc.estimated_error,
        (spec.options.tail, spec.options.horizon),
        one_loop=spec.uncertainty is None
        and spec.uncertain_columns_of is None
        and getattr(spec.initial, "graphs", None) is None,
    )
    wall = timing["wall_s"]
    compute = wall - timing["compile_s"]
    summary["timing"] = {
        "elapsed_s": wall,
        "wall_s": compute,
        "compile_s": timing["compile_s"],
        "computed_runs": timing["computed"],
        "runs_per_s": timing["computed"] / compute if compute > 0 else None,
        "estimated_s": est.seconds_total,
    }
    summary["dt"] = spec.options.dt
    if spec.options.accuracy is not None:
        summary["accuracy"] = spec.options.accuracy.to_dict()
    if spec.adaptive is not None:  # the runs the one step did not suit
        summary["accuracy"].update(adaptive_accuracy(metrics, spec.options.dt))
    summary["validity"] = study_validity(
        spec.system, spec.params, spec.options, summary.get("certified_bound")
    )
    if "graph_ok" in metrics:
        summary["graphs_excluded"] = int(np.sum(~np.asarray(metrics["graph_ok"], bool)))
    traces = None
    if n_traces:
        n = min(n_traces, int(metrics["run"].size))
        traces = _traces(spec.system, spec.params, spec.options, spec.initial, spec.seed, n)
    return summary, traces


def load_study(out: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a stored study: ``(manifest, columns)`` with the runs in order.

    Every chunk is verified against the index (hash, range, fingerprint) and the run ids
    checked complete; a study that does not verify raises (resume it to repair it).
    """
    out = os.fspath(out)
    if not os.path.isdir(out):
        raise FileNotFoundError(f"no study directory {out!r}")
    manifest = read_manifest(out, FORMAT)
    if manifest is None:
        raise FileNotFoundError(f"no manifest.json in {out!r}")
    store = StudyStore(out)
    kept, problems = store.verify(manifest["fingerprint"], int(manifest["runs"]))
    if problems:
        raise ValueError(
            f"the study in {out!r} does not verify ({problems[0]}, ...); run it again with "
            "resume=True to recompute the bad chunks"
        )
    return manifest, store.load(kept, int(manifest["runs"]))


def _traces(system, params, options, initial, seed, n):
    """||e(t_j)|| on the observation grid for runs 0..n-1, shape (n_obs + 1, n): the
    study's own runs (same keys, same per-run graphs), on the step choice's pilot program
    (:func:`formjax.engine.error_traces`), already compiled when the step was checked."""
    en = error_traces(system, params, options, initial=initial, seed=seed, n=n)
    return np.arange(en.shape[0]) * options.obs_dt, en
