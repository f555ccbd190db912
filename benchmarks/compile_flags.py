"""XLA:CPU compile time and run time of the step choice's pilot programs, per flag set.

Each flag set runs in a fresh interpreter (XLA reads ``XLA_FLAGS`` once per process). The
paper example's pilot programs at dt = 0.5, 0.25 and 0.1 s (16 runs, 10 s horizon, the
exponential kernel) are lowered and compiled; the line printed per flag set is the summed
compile time, the run time of the last program (median of 3 calls) and whether its
ultimate bounds are bitwise those of XLA's defaults. The flag sets are XLA's defaults, the
test suite's (tests/_suite_flags.py) and the steps between them.

    python benchmarks/compile_flags.py [--repeat 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
FLAG_SETS = {
    "defaults": "",
    "no fusion emitters": "--xla_cpu_use_fusion_emitters=false",
    "O0": "--xla_backend_optimization_level=0",
    "O0, no fusion emitters": "--xla_backend_optimization_level=0 "
    "--xla_cpu_use_fusion_emitters=false",
    "the suite's (O0, no fusion emitters, AVX)": "--xla_backend_optimization_level=0 "
    "--xla_cpu_use_fusion_emitters=false --xla_cpu_max_isa=AVX",
}

PROBE = """
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import formjax
from formjax.engine import BatchEngine, EngineOptions, _pilot_outputs

ex = formjax.paper_example()
compile_s, ub = 0.0, None
for dt in (0.5, 0.25, 0.1):
    o = EngineOptions(horizon=10.0, tail=4.0, dt=dt, integrator="exp", record_error_norm=True)
    eng = BatchEngine(ex.system, o)
    Y0 = jnp.asarray(np.random.default_rng(0).normal(size=(eng.D, 16)))
    low = jax.jit(lambda p, y, eng=eng: _pilot_outputs(eng.run(p, y))).lower(ex.params, Y0)
    t0 = time.perf_counter()
    program = low.compile()
    compile_s += time.perf_counter() - t0
    ub = np.asarray(program(ex.params, Y0)[0])
runs = []
for _ in range(3):
    t0 = time.perf_counter()
    jax.block_until_ready(program(ex.params, Y0))
    runs.append(time.perf_counter() - t0)
print(json.dumps({"compile_s": compile_s, "run_ms": 1e3 * statistics.median(runs),
                  "ub": ub.tolist()}))
"""


def measure(flags: str) -> dict:
    """One fresh interpreter compiling and running the pilot programs under ``flags``."""
    env = {
        **os.environ,
        "XLA_FLAGS": flags,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="fresh processes per flag set")
    ap.add_argument("--json", help="write the measurements to this file")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    rows, ref = {}, None
    for name, flags in FLAG_SETS.items():
        got = [measure(flags) for _ in range(args.repeat)]
        ref = got[0]["ub"] if ref is None else ref
        row = {
            "flags": flags,
            "compile_s": [round(g["compile_s"], 3) for g in got],
            "run_ms": [round(g["run_ms"], 2) for g in got],
            "bitwise_as_defaults": all(g["ub"] == ref for g in got),
        }
        rows[name] = row
        print(
            f"{name:44s} compile {min(row['compile_s']):6.2f}-{max(row['compile_s']):.2f} s  "
            f"run {min(row['run_ms']):6.1f}-{max(row['run_ms']):.1f} ms  "
            f"bitwise as defaults: {row['bitwise_as_defaults']}",
            flush=True,
        )
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
