"""formjax's batched engine as a benchmark entry (1 device in-process, N devices in a child).

Uses the public engine API (:class:`formjax.engine.BatchEngine`, :class:`EngineOptions`):
blocks of runs laid out batch-last ``(D, B)``, jitted once, applied chunk by chunk. With
several devices the chunk is sharded over a 1-D mesh along the batch axis (the engine is
run-wise independent, so XLA partitions it without communication). Host devices must be
requested before JAX starts, so the multi-device entry runs :func:`main` in a child
process with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["FormjaxEntry", "balanced_chunk", "exp_options", "run_child"]


def exp_options(p, **extra):
    """:class:`EngineOptions` of the exponential kernel as ``ratio.py`` and the C ETDRK4
    kernel run it on problem ``p``: dt = 0.25 s, no start-up phase, Hermite output between
    step ends (``extra``: further fields, e.g. ``soft_temperature``)."""
    from formjax.engine import EngineOptions

    return EngineOptions(
        horizon=p.horizon,
        tail=p.tail,
        obs_dt=p.obs_dt,
        dt=0.25,
        integrator="exp",
        warmup=0.0,
        dense_output="hermite",
        **extra,
    )


def balanced_chunk(runs, devices=1, max_chunk=2048, pad=8):
    """Runs per device per call: at most ``max_chunk``, as even as possible over the calls
    (so 10,000 runs on 2 devices compute 3 x 2 x 1672 runs rather than 3 x 4096)."""
    n_calls = -(-runs // (max_chunk * devices))
    per = -(-runs // (n_calls * devices))
    return -(-per // pad) * pad


class FormjaxEntry:
    """Ultimate bounds with formjax's engine.

    Args:
        p: the :class:`benchmarks.problem.Problem`.
        dt: RK4 step (None: the engine's default choice).
        dtype: "float64" or "float32".
        chunk: runs per device per call.
        devices: number of local devices to shard each call over.
        engine_options: extra :class:`EngineOptions` fields.
    """

    def __init__(self, p, dt=None, dtype="float64", chunk=2048, devices=1, **engine_options):
        import jax
        import jax.numpy as jnp
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        from formjax.engine import BatchEngine, EngineOptions

        self.p = p
        opts = EngineOptions(
            horizon=p.horizon, tail=p.tail, obs_dt=p.obs_dt, dt=dt, **engine_options
        )
        self.options = opts.resolve(p.system, p.params, check=dt is None)
        self.dt = self.options.dt
        self.engine = BatchEngine(p.system, self.options)
        self.dtype = jnp.dtype(dtype)
        self.devices = devices
        self.chunk = chunk * devices
        params = jax.tree_util.tree_map(
            lambda a: (
                jnp.asarray(a, self.dtype)
                if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
                else a
            ),
            p.params,
        )
        self.params = params
        devs = jax.devices()[:devices]
        if len(devs) < devices:
            raise RuntimeError(f"asked for {devices} devices, JAX sees {len(jax.devices())}")
        self.mesh = Mesh(np.array(devs), ("runs",))
        self.in_sharding = NamedSharding(self.mesh, PartitionSpec(None, "runs"))
        rep = NamedSharding(self.mesh, PartitionSpec())

        def run(params, Y0):
            return self.engine.run(params, Y0).ultimate_bound

        self._fn = jax.jit(
            run,
            in_shardings=(rep, self.in_sharding),
            out_shardings=NamedSharding(self.mesh, PartitionSpec("runs")),
        )
        self._compiled = None
        self.compile_seconds = None

    def compile(self):
        """Lower and compile for the chunk shape; returns seconds."""
        import jax

        t = time.perf_counter()
        shape = jax.ShapeDtypeStruct(
            (self.p.dim, self.chunk), self.dtype, sharding=self.in_sharding
        )
        self._compiled = self._fn.lower(self.params, shape).compile()
        self.compile_seconds = time.perf_counter() - t
        return self.compile_seconds

    def bounds(self, y0s):
        """Ultimate bounds of ``y0s (R, dim)`` (the last chunk is padded by repeating run 0)."""
        import jax

        if self._compiled is None:
            self.compile()
        R = len(y0s)
        outs = []
        for lo in range(0, R, self.chunk):
            blk = np.asarray(y0s[lo : lo + self.chunk], dtype=self.dtype).T
            k = blk.shape[1]
            if k < self.chunk:
                blk = np.concatenate([blk, np.repeat(blk[:, :1], self.chunk - k, axis=1)], axis=1)
            Y = jax.device_put(blk, self.in_sharding)
            outs.append((self._compiled(self.params, Y), k))
        return np.concatenate([np.asarray(o)[:k] for o, k in outs]).astype(np.float64)

    def rhs_evals_per_run(self):
        """Evaluations of the vector field (RK4) or of the nonlinearity (ETDRK4) per run."""
        eng = self.engine
        return sum(4 * round(ph.n_blocks * self.options.envelope_dt / ph.dt) for ph in eng.phases)


class StudyEntry:
    """``formjax.montecarlo.run_study``: the user-facing path (sampling in the program, all
    metrics, statistics), in memory (no Parquet)."""

    def __init__(self, p, devices=1, chunk=None):
        self.p, self.devices, self.chunk = p, devices, chunk

    def bounds_for(self, runs, seed=0):
        from formjax.montecarlo import run_study

        res = run_study(
            self.p.system,
            self.p.params,
            runs=runs,
            seed=seed,
            chunk=self.chunk,
            devices=self.devices,
        )
        self.dt = res.options.dt
        self.accuracy = res.summary.get("accuracy")
        return np.asarray(res.metrics["ultimate_bound"], dtype=np.float64)


def run_child(
    devices,
    runs,
    *,
    dt=None,
    dtype="float64",
    chunk=2048,
    check_runs=50,
    seed=0,
    timeout=900,
    mode="engine",
    engine_options=None,
):
    """Run :func:`main` in a child process with ``devices`` host devices; returns its dict."""
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    env["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={devices}").strip()
    root = Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.formjax_entry",
        json.dumps(
            dict(
                devices=devices,
                runs=runs,
                dt=dt,
                dtype=dtype,
                chunk=chunk,
                check_runs=check_runs,
                mode=mode,
                seed=seed,
                engine_options=engine_options or {},
            )
        ),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=root, timeout=timeout)
    if res.returncode != 0:
        raise RuntimeError(f"formjax child failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    """Child entry point: time formjax on ``runs`` runs; print one JSON line."""
    cfg = json.loads((argv or sys.argv[1:])[0])
    from benchmarks.memory import PeakMemory
    from benchmarks.problem import make_problem

    p = make_problem()
    if cfg.get("mode") == "study":
        import jax

        st = StudyEntry(p, devices=cfg["devices"])  # run_study sizes its chunks
        t = time.perf_counter()
        check = st.bounds_for(cfg["check_runs"], cfg["seed"])
        comp = time.perf_counter() - t  # compile + 50 runs
        with PeakMemory() as mem:
            t = time.perf_counter()
            b = st.bounds_for(cfg["runs"], cfg["seed"])
            wall = time.perf_counter() - t
        print(
            json.dumps(
                dict(
                    compile=comp,
                    wall=wall,
                    check=check.tolist(),
                    bounds_head=b[:50].tolist(),
                    peak_mb=mem.peak_mb,
                    dt=st.dt,
                    rhs_evals=4 * round(p.horizon / st.dt),
                    accuracy=st.accuracy,
                    devices=len(jax.devices()),
                )
            )
        )
        return
    ent = FormjaxEntry(
        p,
        dt=cfg["dt"],
        dtype=cfg["dtype"],
        devices=cfg["devices"],
        chunk=balanced_chunk(cfg["runs"], cfg["devices"], cfg["chunk"]),
        **cfg.get("engine_options", {}),
    )
    comp = ent.compile()
    check = ent.bounds(p.initial_states(cfg["check_runs"], cfg["seed"]))
    y0s = p.initial_states(cfg["runs"], cfg["seed"])
    ent.bounds(y0s[: ent.chunk])  # warm-up
    with PeakMemory() as mem:
        t = time.perf_counter()
        b = ent.bounds(y0s)
        wall = time.perf_counter() - t
    print(
        json.dumps(
            dict(
                compile=comp,
                wall=wall,
                check=check.tolist(),
                bounds_head=b[:50].tolist(),
                peak_mb=mem.peak_mb,
                dt=ent.dt,
                rhs_evals=ent.rhs_evals_per_run(),
            )
        )
    )


if __name__ == "__main__":
    main()
