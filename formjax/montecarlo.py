"""Monte Carlo studies of the ultimate bound: sampling, chunks, devices, storage, statistics.

A study integrates ``runs`` closed loops of one scenario (system + params) with the batched
engine (:mod:`formjax.engine`). Run i starts from ``InitialConditions.sample(fold_in(key, i))``
(:func:`formjax.sample_run`), so a run's result depends only on (seed, i), never on the chunk
size, on the number of devices or on the number of processes. Runs are processed in chunks of
``chunk`` runs (memory bounded by the chunk whatever the number of runs); a chunk is split
over the local XLA devices with ``jax.shard_map`` (on the CPU, ``jax_num_cpu_devices`` splits
the host so both cores work), and over processes of a ``jax.distributed`` job (process p
owns the chunks ``k`` with ``k % process_count == p``).

Storage (``out=``): ``manifest.json`` (scenario, options, seeds, versions) written first, one
Parquet file per chunk under ``chunks/`` written atomically (temp file + ``os.replace``),
``summary.json`` at the end. ``resume=True`` skips the chunks already on disk and gives a
result identical to an uninterrupted study.

Statistics (:func:`summarize`) exclude failed runs (counted separately) and report
unsettled runs (included, counted).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import warn_if_no_x64
from .dynamics import FormationSystem, Params
from .engine import SIMD_PAD, BatchEngine, EngineOptions, flatten_state
from .metrics import finalize
from .sampling import InitialConditions
from .simulate import check_horizon

__all__ = [
    "PERCENTILES",
    "StudyResult",
    "SweepResult",
    "chunk_runner",
    "load_study",
    "run_study",
    "summarize",
    "sweep",
]

PERCENTILES = (1, 5, 25, 50, 75, 95, 99)
DEFAULT_CHUNK = 2048


# --------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------


def summarize(metrics: dict[str, np.ndarray], certified_bound: float | None = None) -> dict:
    """Statistics of a study: failed runs are counted and excluded, never averaged in.

    Args:
        metrics: per-run columns (as returned by :func:`run_study`): at least ``failed``,
            ``settled`` and the metric columns.
        certified_bound: a certified ultimate bound (e.g. Theorem 1's) to compare with.

    Returns:
        ``{"count", "failures", "unsettled", "metrics": {name: {mean, std, min, p1, ...,
        p99, max}}}`` plus, with a certified bound, ``fraction_above_certified`` (runs whose
        ultimate bound exceeds it) and ``certified_over_observed`` (certified bound divided
        by the largest observed ultimate bound) and ``certified_over_median``.
    """
    failed = np.asarray(metrics["failed"], bool)
    ok = ~failed
    out: dict[str, Any] = {
        "count": int(failed.size),
        "failures": int(failed.sum()),
        "unsettled": int((ok & ~np.asarray(metrics["settled"], bool)).sum()),
        "metrics": {},
    }
    names = [k for k in metrics if k not in ("run", "failed", "settled")]
    for name in names:
        v = np.asarray(metrics[name], float)[ok]
        if v.size == 0:
            out["metrics"][name] = None
            continue
        pct = np.percentile(v, PERCENTILES)
        stats = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min())}
        stats.update({f"p{p}": float(x) for p, x in zip(PERCENTILES, pct, strict=True)})
        stats["max"] = float(v.max())
        out["metrics"][name] = stats
    if certified_bound is not None:
        cb = float(certified_bound)
        ub = np.asarray(metrics["ultimate_bound"], float)[ok]
        out["certified_bound"] = cb
        out["fraction_above_certified"] = float(np.mean(ub > cb)) if ub.size else math.nan
        out["certified_over_observed"] = cb / float(ub.max()) if ub.size else math.nan
        out["certified_over_median"] = cb / float(np.median(ub)) if ub.size else math.nan
    return out


# --------------------------------------------------------------------------------------
# the compiled chunk
# --------------------------------------------------------------------------------------


def _check_positive_int(name, v):
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
        raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
    return int(v)


def chunk_runner(
    system: FormationSystem,
    options: EngineOptions,
    initial: InitialConditions,
    chunk: int,
    devices: Sequence[Any] | None = None,
) -> Callable:
    """A jitted ``f(params, key, start) -> RawMetrics`` for runs ``start .. start + chunk - 1``.

    Sampling happens inside the program (``fold_in(key, i)`` per run). With several
    devices the chunk is split evenly over them with ``jax.shard_map``; every device runs
    the same element-wise kernel, so the per-run results are those of one device.
    The returned function also yields ``disturbance_amplitude`` (max_i ||w_i(0)||).
    """
    engine = BatchEngine(system, options)
    devices = list(devices) if devices is not None else [jax.local_devices()[0]]
    nd = len(devices)
    if chunk % (nd * SIMD_PAD):
        raise ValueError(
            f"`chunk` = {chunk} must be a multiple of {nd * SIMD_PAD} (8 runs x {nd} devices)"
        )
    N, n, _, s = system.dims
    w_lo = n + N * n

    def local(params, key, idx):
        y0 = jax.vmap(
            lambda i: flatten_state(system, initial.sample(jax.random.fold_in(key, i), system))
        )(idx)
        Y0 = y0.T
        raw = engine.run(params, Y0)
        w = Y0[w_lo : w_lo + N * s].reshape(N, s, -1)
        amp = jnp.max(jnp.sqrt(jnp.sum(w * w, axis=1)), axis=0)
        return raw, amp

    def f_local(params, key, start):
        idx = start + jnp.arange(chunk, dtype=jnp.int32)
        return local(params, key, idx)

    if nd == 1:
        return jax.jit(f_local)

    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("runs",))

    def batch_last(ndim):
        return P(*([None] * (ndim - 1) + ["runs"]))

    ndims = _raw_ndims(options)
    out_specs = (
        type(ndims)(*(None if d is None else batch_last(d) for d in ndims)),
        P("runs"),
    )
    smap = jax.shard_map(
        local, mesh=mesh, in_specs=(P(), P(), P("runs")), out_specs=out_specs, check_vma=False
    )

    def f(params, key, start):
        idx = start + jnp.arange(chunk, dtype=jnp.int32)
        return smap(params, key, idx)

    return jax.jit(f)


_RUNNER_CACHE: dict = {}


def _compiled_runner(system, options, initial, chunk, devices, params):
    """The chunk program compiled once per (system, options, initial, chunk, devices).

    Returns ``(compiled, compile_seconds)``; the seconds are 0 on a cache hit.
    """
    key = (
        id(system),
        options,
        tuple(dataclasses.astuple(initial)),
        chunk,
        tuple(d.id for d in devices),
    )
    hit = _RUNNER_CACHE.get(key)
    if hit is not None and hit[0] is system:
        return hit[1], 0.0
    t0 = time.perf_counter()
    fn = chunk_runner(system, options, initial, chunk, devices)
    compiled = fn.lower(params, jax.random.PRNGKey(0), jnp.int32(0)).compile()
    dt = time.perf_counter() - t0
    if len(_RUNNER_CACHE) > 8:
        _RUNNER_CACHE.clear()
    _RUNNER_CACHE[key] = (system, compiled)
    return compiled, dt


def _raw_ndims(options: EngineOptions):
    from .engine import RawMetrics

    return RawMetrics(
        ultimate_bound=1,
        ultimate_bound_follower=2,
        previous_window_max=1,
        peak_error=1,
        peak_observer_error=1,
        final_observer_error=1,
        final_error=1,
        control_energy=1,
        finite=1,
        envelope=2,
        soft_bound=1 if options.soft_temperature is not None else None,
        error_norm=2 if options.record_error_norm else None,
    )


# --------------------------------------------------------------------------------------
# storage
# --------------------------------------------------------------------------------------


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray | jax.Array):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float | int | str | bool) or x is None:
        return x
    return repr(x)


def _scenario(system: FormationSystem, params: Params) -> dict:
    return {
        "A": _jsonable(system.A),
        "B": _jsonable(system.B),
        "F": _jsonable(system.F),
        "S": _jsonable(system.S),
        "L1": _jsonable(system.L1),
        "L2": _jsonable(system.L2),
        "nonlinearity": getattr(
            system.model.nonlinearity, "__name__", repr(system.model.nonlinearity)
        ),
        "formation": getattr(system.formation.fn, "__name__", "formation"),
        "params": _jsonable(params._asdict()),
    }


def _versions() -> dict:
    import pyarrow

    from . import __version__

    return {
        "formjax": __version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "pyarrow": pyarrow.__version__,
        "python": platform.python_version(),
    }


def _write_parquet_atomic(path: str, columns: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: np.asarray(v) for k, v in columns.items()})
    tmp = f"{path}.tmp.{os.getpid()}"
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _write_json_atomic(path: str, obj) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=2, sort_keys=True)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _chunk_path(out: str, k: int) -> str:
    return os.path.join(out, "chunks", f"chunk_{k:06d}.parquet")


def load_study(out: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a stored study: ``(manifest, columns)`` with the runs in order."""
    import pyarrow.parquet as pq

    with open(os.path.join(out, "manifest.json")) as fh:
        manifest = json.load(fh)
    n_chunks = manifest["n_chunks"]
    tables = [pq.read_table(_chunk_path(out, k)) for k in range(n_chunks)]
    cols = {
        name: np.concatenate([t[name].to_numpy() for t in tables])
        for name in tables[0].column_names
    }
    return manifest, cols


# --------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class StudyResult:
    """The outcome of :func:`run_study`.

    Attributes:
        metrics: per-run columns (``run``, ``failed``, ``settled``, metrics, per-follower
            bounds ``ultimate_bound_i``, ``disturbance_amplitude``), in run order.
        summary: :func:`summarize` of the metrics (plus timings).
        options: the resolved engine options (dt included).
        traces: ``(t, ||e(t)||)`` for the first ``n_traces`` runs, or None.
        out: the output directory, or None.
    """

    metrics: dict[str, np.ndarray]
    summary: dict
    options: EngineOptions
    traces: tuple[np.ndarray, np.ndarray] | None = None
    out: str | None = None


def _columns(raw, amp, options, start, n_valid) -> dict[str, np.ndarray]:
    cols = finalize(jax.device_get(raw), options)
    cols = {k: np.asarray(v)[:n_valid] for k, v in cols.items()}
    cols["disturbance_amplitude"] = np.asarray(amp)[:n_valid]
    return {"run": np.arange(start, start + n_valid, dtype=np.int64), **cols}


def run_study(
    system: FormationSystem,
    params: Params,
    *,
    runs: int,
    seed: int = 0,
    initial: InitialConditions | None = None,
    options: EngineOptions | None = None,
    chunk: int = DEFAULT_CHUNK,
    devices: int | Sequence[Any] | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    certified_bound: float | None = None,
    n_traces: int = 0,
    progress: Callable[[int, int, float], None] | None = None,
) -> StudyResult:
    """Monte Carlo study of one scenario: ``runs`` closed loops, metrics and statistics.

    Args:
        system, params: the scenario (params are traced: no recompilation between studies).
        runs: number of runs (> 0).
        seed: PRNG seed; run i uses ``fold_in(PRNGKey(seed), i)``.
        initial: the initial-condition distribution (default: the paper's setting).
        options: engine options (default: 60 s horizon, 20 s tail, automatic dt).
        chunk: runs per compiled chunk (default 2048, about 1k per device on two devices;
            larger working sets fall out of the L2 cache). Rounded up to a multiple of
            8 x devices.
        devices: number of local devices to shard each chunk over, or a list of devices
            (default: one).
        out: directory for manifest, Parquet chunks and summary (None: keep in memory).
        resume: continue a study in ``out`` (same scenario, options, seed, runs, chunk).
        certified_bound: compare the observed bounds with it in the summary.
        n_traces: record ||e(t)|| on the observation grid for the first n runs (plots).
        progress: called as ``progress(done_runs, total_runs, seconds)`` after each chunk.

    Raises:
        ValueError: on bad arguments, or a manifest in ``out`` that does not match.
        FileExistsError: if ``out`` holds a study and ``resume`` is False.
    """
    runs = _check_positive_int("runs", runs)
    chunk = _check_positive_int("chunk", chunk)
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool):
        raise ValueError(f"`seed` must be an integer, got {seed!r}")
    initial = InitialConditions() if initial is None else initial
    options = (EngineOptions() if options is None else options).resolve(system, params)
    warn_if_no_x64("formjax.run_study")
    check_horizon(system, params, options.horizon)
    if devices is None:
        dev_list = [jax.local_devices()[0]]
    elif isinstance(devices, int | np.integer):
        local = jax.local_devices()
        if not 1 <= devices <= len(local):
            raise ValueError(
                f"`devices` = {devices} but {len(local)} local device(s) exist; on the CPU set "
                "jax.config.update('jax_num_cpu_devices', N) before JAX starts "
                "(the CLI's --devices does)"
            )
        dev_list = local[: int(devices)]
    else:
        dev_list = list(devices)
    unit = SIMD_PAD * len(dev_list)
    chunk = -(-chunk // unit) * unit
    n_chunks = -(-runs // chunk)
    pid, nproc = jax.process_index(), jax.process_count()

    manifest = {
        "format": "formjax-montecarlo-1",
        "runs": runs,
        "seed": int(seed),
        "chunk": chunk,
        "n_chunks": n_chunks,
        "options": _jsonable(dataclasses.asdict(options)),
        "initial": _jsonable(dataclasses.asdict(initial)),
        "scenario": _scenario(system, params),
    }
    fingerprint = hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()
    manifest["fingerprint"] = fingerprint
    manifest["versions"] = _versions()
    manifest["processes"] = nproc
    manifest["devices"] = len(dev_list)

    if out is not None:
        out = os.fspath(out)
        os.makedirs(os.path.join(out, "chunks"), exist_ok=True)
        mpath = os.path.join(out, "manifest.json")
        if os.path.exists(mpath):
            with open(mpath) as fh:
                old = json.load(fh)
            if not resume and pid == 0:
                raise FileExistsError(
                    f"`out` = {out!r} already holds a study; pass resume=True (--resume) to "
                    "continue it or choose another directory"
                )
            if old.get("fingerprint") != fingerprint:
                raise ValueError(
                    f"cannot resume: the study in {out!r} has a different scenario, options, "
                    "seed, runs or chunk (manifest fingerprint differs)"
                )
        elif pid == 0:
            _write_json_atomic(mpath, manifest)

    params = jax.tree_util.tree_map(jnp.asarray, params)
    run_chunk, compile_s = _compiled_runner(system, options, initial, chunk, dev_list, params)
    key = jax.random.PRNGKey(int(seed))
    t_start = time.perf_counter()
    results: dict[int, dict[str, np.ndarray]] = {}
    done_runs = 0
    mine = [k for k in range(n_chunks) if k % nproc == pid]
    for k in range(n_chunks):
        n_valid = min(chunk, runs - k * chunk)
        if k not in mine:
            continue
        path = _chunk_path(out, k) if out is not None else None
        if path is not None and os.path.exists(path):
            done_runs += n_valid  # finished before an interruption: not recomputed
            continue
        raw, amp = run_chunk(params, key, jnp.int32(k * chunk))
        cols = _columns(raw, amp, options, k * chunk, n_valid)
        if path is not None:
            _write_parquet_atomic(path, cols)
        else:
            results[k] = cols
        done_runs += n_valid
        if progress is not None:
            progress(done_runs, runs, time.perf_counter() - t_start)
    wall = time.perf_counter() - t_start

    if out is not None:
        if nproc > 1 and pid != 0:
            return StudyResult(metrics={}, summary={}, options=options, out=out)
        _wait_for_chunks(out, n_chunks)
        _, metrics = load_study(out)
    else:
        if nproc > 1:
            raise ValueError("a multi-process study needs `out` (a shared directory)")
        metrics = {
            name: np.concatenate([results[k][name] for k in range(n_chunks)]) for name in results[0]
        }

    summary = summarize(metrics, certified_bound)
    summary["timing"] = {
        "wall_s": wall,
        "compile_s": compile_s,
        "runs_per_s": done_runs / wall if wall > 0 else math.nan,
        "devices": len(dev_list),
        "chunk": chunk,
    }
    summary["dt"] = options.dt

    traces = None
    if n_traces:
        traces = _traces(system, params, options, initial, key, min(int(n_traces), runs))
    if out is not None:
        _write_json_atomic(os.path.join(out, "summary.json"), _jsonable(summary))
        if traces is not None:
            np.savez(os.path.join(out, "traces.npz"), t=traces[0], error_norm=traces[1])
    return StudyResult(metrics=metrics, summary=summary, options=options, traces=traces, out=out)


def _wait_for_chunks(out: str, n_chunks: int, timeout: float = 3600.0) -> None:
    t0 = time.time()
    while True:
        missing = [k for k in range(n_chunks) if not os.path.exists(_chunk_path(out, k))]
        if not missing:
            return
        if time.time() - t0 > timeout:
            raise TimeoutError(f"chunks {missing[:5]} never appeared in {out!r}")
        time.sleep(0.05)


def _traces(system, params, options, initial, key, n):
    """||e(t_j)|| on the observation grid for runs 0..n-1, shape (n_obs + 1, n)."""
    opts = dataclasses.replace(options, record_error_norm=True)
    engine = BatchEngine(system, opts)

    @jax.jit
    def f(params, key):
        y0 = jax.vmap(
            lambda i: flatten_state(system, initial.sample(jax.random.fold_in(key, i), system))
        )(jnp.arange(n))
        return engine.run(params, y0.T).error_norm

    en = np.asarray(f(params, key))
    return np.arange(en.shape[0]) * options.obs_dt, en


# --------------------------------------------------------------------------------------
# sweeps
# --------------------------------------------------------------------------------------


def _setter(system: FormationSystem, name: str) -> Callable[[Params, float], Params]:
    if name in ("gamma", "c"):
        return lambda p, v: p._replace(**{name: np.float64(v)})
    if name == "S_true_scale":
        S = np.asarray(system.S)
        return lambda p, v: p._replace(S_true=float(v) * S)
    if name == "observer_gain_scale":
        return lambda p, v: p._replace(observer_gain=float(v) * np.asarray(p.observer_gain))
    raise ValueError(
        f"unknown sweep parameter {name!r}; choose from 'gamma', 'c', 'S_true_scale' (true "
        "disturbance frequency relative to the observer's S), 'observer_gain_scale'"
    )


@dataclasses.dataclass
class SweepResult:
    """A grid study: ``stats[name]`` has the grid's shape (one or two parameters).

    Attributes:
        names: the swept parameter names.
        values: their value arrays.
        stats: ``p5, p50, p95, max, mean`` of the ultimate bound and ``failures`` on the grid.
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    stats: dict[str, np.ndarray]


def sweep(
    system: FormationSystem,
    params: Params,
    grid: dict[str, Sequence[float]],
    *,
    runs: int,
    seed: int = 0,
    initial: InitialConditions | None = None,
    options: EngineOptions | None = None,
    chunk: int | None = None,
) -> SweepResult:
    """The same study over a grid of one or two scenario parameters.

    Every grid point reuses one compiled chunk program (the parameters are traced) and
    the same runs (same seed), so differences between points are the parameter's effect.
    dt is resolved once for the stiffest grid point.

    Args:
        grid: ``{name: values}`` with one or two of 'gamma', 'c', 'S_true_scale',
            'observer_gain_scale'.
    """
    if not 1 <= len(grid) <= 2:
        raise ValueError(f"`grid` must name one or two parameters, got {list(grid)}")
    runs = _check_positive_int("runs", runs)
    names = tuple(grid)
    values = tuple(np.asarray(grid[k], float) for k in names)
    setters = [_setter(system, k) for k in names]
    initial = InitialConditions() if initial is None else initial
    base = EngineOptions() if options is None else options
    points = list(np.ndindex(*(v.size for v in values)))

    def point_params(ix):
        p = params
        for st, v, i in zip(setters, values, ix, strict=True):
            p = st(p, v[i])
        return jax.tree_util.tree_map(jnp.asarray, p)

    if base.dt is None:
        dts = [base.resolve(system, point_params(ix)).dt for ix in points]
        base = dataclasses.replace(base, dt=min(dts))
    opts = base.resolve(system, params, check=False)
    chunk = -(-min(runs, chunk or DEFAULT_CHUNK) // SIMD_PAD) * SIMD_PAD
    params = jax.tree_util.tree_map(jnp.asarray, params)
    run_chunk, _ = _compiled_runner(system, opts, initial, chunk, [jax.local_devices()[0]], params)
    key = jax.random.PRNGKey(int(seed))
    shape = tuple(v.size for v in values)
    stats = {k: np.full(shape, np.nan) for k in ("p5", "p50", "p95", "max", "mean")}
    stats["failures"] = np.zeros(shape, int)
    for ix in points:
        p = point_params(ix)
        ubs, fails = [], []
        for k in range(-(-runs // chunk)):
            n_valid = min(chunk, runs - k * chunk)
            raw, amp = run_chunk(p, key, jnp.int32(k * chunk))
            cols = _columns(raw, amp, opts, k * chunk, n_valid)
            ubs.append(cols["ultimate_bound"])
            fails.append(cols["failed"])
        ub, fail = np.concatenate(ubs), np.concatenate(fails)
        stats["failures"][ix] = int(fail.sum())
        good = ub[~fail]
        if good.size:
            stats["p5"][ix], stats["p50"][ix], stats["p95"][ix] = np.percentile(good, [5, 50, 95])
            stats["max"][ix], stats["mean"][ix] = good.max(), good.mean()
    return SweepResult(names=names, values=values, stats=stats)
