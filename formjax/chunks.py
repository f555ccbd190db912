"""The compiled chunk and the one loop over chunks that every Monte Carlo study runs.

A chunk (the unit of storage and of a cluster task) is integrated as blocks of one compiled
size chosen from the state size, the memory and the devices, never from the run count, and
the compiled program is cached per scenario, so a second study compiles nothing. One loop
(:func:`_execute`) computes the chunks in this process, split over local devices, or as
tasks of a Dask cluster, for :func:`formjax.montecarlo.run_study` and its consumers.
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._sharding import over_runs, program_key
from .adaptive_engine import AdaptiveIntegration, adaptive_columns
from .cluster import map_chunks
from .dynamics import FormationSystem, Params
from .engine import SIMD_PAD, BatchEngine, EngineOptions, flatten_state, sample_runs, state_size
from .metrics import chunk_columns
from .resources import estimate_resources
from .sampling import InitialConditions, _start
from .uncertainty import block_program, time_invariant_columns

__all__ = ["CPU_BLOCK_ENTRIES", "DEFAULT_CHUNK", "chunk_runner"]

#: the most runs of one stored chunk (the default) and of one compiled block
DEFAULT_CHUNK = 2048
#: on the CPU, the state entries (runs x D) per device of one compiled block: XLA:CPU's
#: throughput no longer grows past a few hundred runs of a small system, and a smaller
#: block keeps the padding of a study's last block cheap
CPU_BLOCK_ENTRIES = 8192
# progress reports per chunk and device inside a chunk program (each is a host callback:
# one per envelope block cost 40-60 % of a 10,000-run study's time on two devices)
REPORTS_PER_CHUNK = 16


# --------------------------------------------------------------------------------------
# the compiled chunk
# --------------------------------------------------------------------------------------


def _chunk_size(runs: int, unit: int, largest: int = DEFAULT_CHUNK) -> int:
    """Runs per chunk: as few chunks of at most ``max(largest, unit)`` runs as cover
    ``runs``, balanced, rounded up to ``unit`` (the block): 500 runs in blocks of 256 give
    one chunk of 512."""
    n_chunks = -(-runs // max(largest, unit))
    per = -(-runs // n_chunks)
    return -(-per // unit) * unit


_BLOCKS: dict = {}


def _block_size(system, options, devices, key) -> int:
    """Runs of the compiled block of a study: ``8 x devices x 2^k``, the largest that
    stays within :data:`DEFAULT_CHUNK` runs, within :data:`CPU_BLOCK_ENTRIES` state entries
    per device on the CPU, and within the memory (:func:`estimate_resources`). Chosen once
    per program ``key`` in the process (a later change of the free memory does not
    recompile), and independent of the run count."""
    if key in _BLOCKS:
        return _BLOCKS[key]
    nd = len(devices)
    per_device = DEFAULT_CHUNK
    if devices[0].platform == "cpu":
        per_device = max(SIMD_PAD, CPU_BLOCK_ENTRIES // state_size(system))
    block = SIMD_PAD * nd
    while (
        2 * block <= max(DEFAULT_CHUNK, SIMD_PAD * nd)
        and 2 * block <= per_device * nd
        and not estimate_resources(
            system, options, runs=2 * block, chunk=2 * block, devices=nd
        ).problems()
    ):
        block *= 2
    if len(_BLOCKS) > 64:
        _BLOCKS.clear()
    _BLOCKS[key] = block
    return block


def _uncertain_block(system, options, devices, key, chunk: int) -> int:
    """Runs of the fixed-step kernel's compiled block (:mod:`formjax.uncertainty`): the
    smallest ``8 x devices x 2^k`` that holds ``chunk``, at most the batched engine's block
    for these sizes and devices (:func:`_block_size`). The sizes form a fixed set, so
    studies of other run counts and seeds reuse a handful of programs, and a small study
    pads at most to twice its runs (each padded run costs a whole fixed-step run)."""
    largest = _block_size(system, options, devices, (*key, "fixed-step"))
    block = SIMD_PAD * len(devices)
    while block < min(int(chunk), largest):
        block *= 2
    return min(block, largest)


_WARNED_DEVICES = False


def _warn_single_cpu_device(devices) -> None:
    """Warn once when a multi-core CPU runs on one XLA device (JAX's default).

    JAX fixes the number of CPU devices when it initialises its backend, which has
    happened by the time a study runs (the params are arrays), so the library cannot
    change it; the user's script can, first thing.
    """
    global _WARNED_DEVICES
    cores = os.cpu_count() or 1
    if _WARNED_DEVICES or len(devices) > 1 or devices[0].platform != "cpu" or cores < 2:
        return
    _WARNED_DEVICES = True
    warnings.warn(
        f"run_study uses 1 XLA CPU device but this machine has {cores} cores; to use them "
        f"all, put `jax.config.update('jax_num_cpu_devices', {cores})` at the top of the "
        "script, before any JAX computation (the CLI's --devices does this)",
        stacklevel=4,
    )


def chunk_runner(
    system: FormationSystem,
    options: EngineOptions,
    initial: InitialConditions,
    chunk: int,
    devices: Sequence[Any] | None = None,
    *,
    on_block: Callable[[int, int], None] | None = None,
    max_reports: int | None = None,
) -> Callable:
    """A jitted ``f(params, key, start) -> (RawMetrics, extra)`` for runs ``start ..
    start + chunk - 1``; ``start`` is the first run id as a ``(hi, lo)`` uint32 pair
    (:func:`_start`). ``on_block`` and ``max_reports`` are the engine's progress hook
    (:class:`BatchEngine`).

    Sampling happens inside the program (:func:`run_key` per run; with ``initial.graphs``
    every run also draws its own digraph from the key stream ``GRAPH_STREAM`` and
    Assumption 4 is checked for it). With several devices the chunk is split evenly over
    them with ``jax.shard_map``; every device runs the same kernel, whose per-run results do
    not depend on the block size, so they are those of one device. ``extra`` holds the
    sampled columns: ``disturbance_amplitude`` (max_i ||w_i(0)||) and, with per-run graphs,
    ``graph_ok`` (Assumption 4 holds) and ``graph_edges``.
    """
    engine = BatchEngine(system, options, on_block=on_block, max_reports=max_reports)
    devices = list(devices) if devices is not None else [jax.local_devices()[0]]
    nd = len(devices)
    if chunk % (nd * SIMD_PAD):
        raise ValueError(
            f"`chunk` = {chunk} must be a multiple of {nd * SIMD_PAD} (8 runs x {nd} devices)"
        )
    graphs = getattr(initial, "graphs", None)

    def local(params, key, idx):
        states, adj, extra = sample_runs(system, initial, key, idx)
        Y0 = jax.vmap(lambda y: flatten_state(system, y))(states).T
        raw = engine.run(params, Y0, adj)
        if graphs is not None:
            raw = raw._replace(finite=raw.finite & extra["graph_ok"])
        return raw, extra

    return over_runs(local, chunk, devices)


_RUNNER_CACHE: dict = {}


class _BlockRelay:
    """The progress hook compiled into in-process chunk programs: forwards the engine's
    ``(blocks_done, blocks_total)`` to whatever ``target`` the running study set (none: the
    call does nothing), so one compiled program serves every study that shows progress."""

    def __init__(self):
        self.target: Callable[[float], None] | None = None

    def __call__(self, done: int, total: int) -> None:
        target = self.target
        if target is not None:
            target(done / total)


_RELAY = _BlockRelay()


def _compiled_runner(system, options, initial, block, devices, params, relay=False, key=None):
    """The program of one ``block`` of runs, compiled once per (:func:`program_key`,
    block, relay) in the process.

    ``relay``: the program reports each envelope block to :data:`_RELAY` (a host callback;
    only studies with a progress callback ask for it, because JAX's persistent compilation
    cache does not serve programs with host callbacks). Returns ``(compiled,
    compile_seconds)``; the seconds are 0 on a cache hit.
    """
    if key is None:
        key = program_key(system, options, initial, params, devices)
    full = (key, int(block), bool(relay))
    hit = _RUNNER_CACHE.get(full)
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    hook = dict(on_block=_RELAY, max_reports=REPORTS_PER_CHUNK) if relay else {}
    fn = chunk_runner(system, options, initial, block, devices, **hook)
    compiled = fn.lower(params, jax.random.PRNGKey(0), _start(0)).compile()
    dt = time.perf_counter() - t0
    if len(_RUNNER_CACHE) > 16:
        _RUNNER_CACHE.clear()
    _RUNNER_CACHE[full] = compiled
    return compiled, dt


# --------------------------------------------------------------------------------------
# the one chunked loop
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class _Spec:
    """Everything one chunk needs: shipped as is to a cluster worker. ``block``: runs of
    the compiled program (a chunk is integrated as blocks, the last one padded)."""

    system: FormationSystem
    params: Params
    options: EngineOptions
    initial: InitialConditions
    chunk: int
    seed: int
    uncertainty: Any = None
    block: int | None = None
    scenario: tuple[str, str] | None = None  # (system_key, initial's fingerprint)
    # a time-invariant uncertain study run by the batched engine: it reports the columns
    # of the fixed-step kernel: whether the user's initial conditions drew graphs, the
    # per-run draws and the seed (time_invariant_columns)
    uncertain_columns_of: tuple | None = None
    # adaptive gains (params an AdaptiveParams): how formjax.adaptive_engine integrates
    adaptive: AdaptiveIntegration | None = None

    def compute(
        self, first: int, n: int, devices: Sequence[Any], relay: bool = False
    ) -> tuple[dict, float]:
        """Columns of runs ``first .. first + n - 1`` and the compile seconds it took;
        ``relay``: the program reports its blocks to the progress relay."""
        if self.adaptive is not None:  # the adaptive kernel of formjax.adaptive_engine
            spec = (self.system, self.params, self.options, self.initial, self.adaptive)
            hook = _RELAY if relay else None
            return adaptive_columns(*spec, self.seed, first, n, devices, self.block, hook)
        params = jax.tree_util.tree_map(jnp.asarray, self.params)
        pkey = program_key(self.system, self.options, self.initial, params, devices, self.scenario)
        key = jax.random.PRNGKey(self.seed)
        if self.uncertainty is not None:  # the fixed-step kernel of formjax.uncertainty
            block = self.block or _uncertain_block(
                self.system, self.options, devices, pkey, self.chunk
            )
            program, values, compile_s = block_program(
                self.system,
                self.options,
                self.initial,
                self.uncertainty,
                block,
                params,
                devices=devices,
                scenario=self.scenario,
            )

            def run_block(b0):
                return program(params, values, key, _start(b0))

            relay = False  # the fixed-step kernel reports nothing within a block
        else:
            block = self.block or _block_size(self.system, self.options, devices, pkey)
            program, compile_s = _compiled_runner(
                self.system, self.options, self.initial, block, devices, params, relay, pkey
            )

            def run_block(b0):
                return program(params, key, _start(b0))

        starts = range(first, first + n, block)
        outer = _RELAY.target
        outs = []
        for j, b0 in enumerate(starts):
            if relay and outer is not None:  # the block's share of the chunk's progress
                _RELAY.target = lambda f, j=j: outer((j + f) / len(starts))
            outs.append(run_block(b0))
            if relay and outer is not None:
                jax.block_until_ready(outs[-1])  # its reports have fired
                _RELAY.target = outer
        parts = [
            chunk_columns(raw, extra, self.options, b0, min(block, first + n - b0))
            for (raw, extra), b0 in zip(outs, starts, strict=True)
        ]
        cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        if self.uncertain_columns_of is not None:
            cols = time_invariant_columns(cols, self.params, *self.uncertain_columns_of)
        return cols, compile_s


def _execute(
    spec: _Spec,
    tasks: Sequence[tuple[int, int]],
    sink: Callable[[dict], None],
    *,
    devices: Sequence[Any],
    cluster=None,
    progress: Callable[[int, int, float], None] | None = None,
    done: int = 0,
    total: int | None = None,
) -> dict:
    """Compute ``tasks`` (``(first, n)`` pieces) and hand each chunk's columns to ``sink``.

    In this process (``cluster=None``) the chunks run in order on ``devices``; on a Dask
    cluster each chunk is a task (:func:`formjax.cluster.map_chunks`), and the columns come
    back here in completion order. Returns timing: wall and compile seconds, runs computed.
    """
    total = sum(n for _, n in tasks) + done if total is None else total
    t0 = time.perf_counter()
    compile_s = 0.0
    computed = 0
    if cluster is None:
        relay = progress is not None
        results: Iterable = (spec.compute(first, n, devices, relay) for first, n in tasks)
        if progress is not None:  # within a chunk: the engine reports each envelope block
            sizes = iter([n for _, n in tasks])
            results = _within_chunks(results, sizes, progress, lambda: done + computed, total, t0)
    else:
        results = map_chunks(cluster, spec, tasks)
    for cols, c_s in results:
        compile_s = max(compile_s, c_s) if cluster is not None else compile_s + c_s
        sink(cols)
        computed += cols["run"].size
        if progress is not None:
            progress(done + computed, total, time.perf_counter() - t0)
    return {"wall_s": time.perf_counter() - t0, "compile_s": compile_s, "computed": computed}


def _within_chunks(results, sizes, progress, done_before, total, t0):
    """``results`` with the engine's block reports turned into ``progress`` calls."""
    for n in sizes:

        def partial(fraction, n=n):
            progress(done_before() + int(fraction * n), total, time.perf_counter() - t0)

        _RELAY.target = partial
        try:
            item = next(results)
        finally:
            _RELAY.target = None
        yield item


def _device_list(devices) -> list:
    if devices is None:
        dev_list = list(jax.local_devices())
        _warn_single_cpu_device(dev_list)
        return dev_list
    if isinstance(devices, int | np.integer) and not isinstance(devices, bool):
        local = jax.local_devices()
        if not 1 <= devices <= len(local):
            raise ValueError(
                f"`devices` = {devices} but {len(local)} local device(s) exist; on the CPU set "
                "jax.config.update('jax_num_cpu_devices', N) before JAX starts "
                "(the CLI's --devices does)"
            )
        return local[: int(devices)]
    return list(devices)


def _round_chunk(chunk: int | None, n_devices: int, runs: int) -> int:
    """``chunk`` rounded up to 8 x devices and never above the runs so rounded (a 16-run
    study does not integrate a 2,048-run chunk); None: sized from the runs
    (:func:`_chunk_size`)."""
    unit = SIMD_PAD * n_devices
    if chunk is None:
        return _chunk_size(runs, unit)
    return -(-min(int(chunk), int(runs)) // unit) * unit


def _chunk_and_block(
    system, options, initial, params, devices, chunk, runs, scenario=None
) -> tuple:
    """``(chunk, block)`` of a study: the block from :func:`_block_size` (an explicit
    ``chunk``, rounded up to 8 x devices, caps it); the default chunk is a multiple of the
    block sized from the runs (:func:`_chunk_size`)."""
    unit = SIMD_PAD * len(devices)
    params = jax.tree_util.tree_map(jnp.asarray, params)
    key = program_key(system, options, initial, params, devices, scenario)
    block = _block_size(system, options, devices, key)
    if chunk is None:
        return _chunk_size(runs, block), block
    chunk = -(-int(chunk) // unit) * unit
    return chunk, min(block, chunk)
