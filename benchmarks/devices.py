"""run_study on 1 and 2 XLA CPU devices, with and without a progress callback, in one process.

    python benchmarks/devices.py [--runs 10000] [--reps 2]

Prints runs/s by wall time, the cores kept busy (process CPU time / wall time) and runs per
CPU-second for each case, the median 2-device / 1-device speed-up, and checks that every
case gives bitwise the same ultimate bounds. Each case is called once first (step choice
and compilation) and then timed ``--reps`` times, the cases interleaved.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--reps", type=int, default=2)
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_num_cpu_devices", 2)
    import numpy as np

    import formjax as fj

    ex = fj.paper_example()
    print(f"load average {os.getloadavg()}", flush=True)
    cases = {
        "2 devices": dict(devices=2),
        "1 device": dict(devices=1),
        "2 devices + progress": dict(devices=2, progress=lambda done, total, s: None),
    }
    for kw in cases.values():  # step choice and compilation
        fj.run_study(ex.system, ex.params, runs=a.runs, **kw)
    walls = {name: [] for name in cases}
    ref = None
    for _ in range(a.reps):
        for name, kw in cases.items():
            t, c = time.perf_counter(), time.process_time()
            res = fj.run_study(ex.system, ex.params, runs=a.runs, **kw)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            walls[name].append(wall)
            print(
                f"{name:22s} {a.runs / wall:7.0f} runs/s wall, {cpu / wall:4.2f} cores busy, "
                f"{a.runs / cpu:7.0f} runs per CPU-second",
                flush=True,
            )
            ub = np.asarray(res.metrics["ultimate_bound"])
            ref = ub if ref is None else ref
            if not np.array_equal(ub, ref):
                raise SystemExit(f"{name}: bounds differ from the first case")
    med = {name: float(np.median(w)) for name, w in walls.items()}
    for name, w in med.items():
        print(f"{name:22s} median {a.runs / w:7.0f} runs/s")
    print(f"2-device / 1-device speed-up: {med['1 device'] / med['2 devices']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
