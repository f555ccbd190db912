"""Runs/s of a link-failure + process-noise study on 1 and 2 XLA CPU devices, in one process.

    PYTHONPATH=$PWD python benchmarks/uncertain_devices.py [--runs 1024] [--reps 2]

The paper's example (``formjax.paper_example()``), 60 s horizon, 20 s tail, with
``Uncertainty(failure_rate=0.2, recovery_rate=1.0, process_noise=0.02, rtol=0.05)``: each
link down a sixth of the time, noise of 0.02 units of x per sqrt(s) on every follower
state (the loop of ``gradient_cost.py``), integrated by the fixed-step kernel of
:mod:`formjax.uncertainty`. The tolerance is that of ``robustness_figures.py``'s noise
model: with noise the step check compares pathwise ultimate bounds (strong order 1), and
the default ``rtol`` of 1e-3 is out of reach of the chooser's three halvings at this noise
level (``--rtol`` sets it). The step is chosen once, as ``run_study`` chooses it (RK4
stability rule, then step doubling on the pilot runs), and printed; every timed study then
uses that step without the pilot, so the times are those of the runs. Each case (1 device,
2 devices) is called once first (compilation) and then timed ``--reps`` times, the cases
interleaved.

Prints, per case: runs/s by wall time, the cores kept busy (process CPU time / wall time)
and runs per CPU-second (the work per run, which the load bends less than the wall time);
the median 2-device / 1-device speed-up by wall time and the ratio of runs per CPU-second.
Checks that both cases give bitwise the same per-run columns. Nothing is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

UNCERTAINTY = dict(failure_rate=0.2, recovery_rate=1.0, process_noise=0.02)


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1024, help="runs per timed study")
    ap.add_argument("--reps", type=int, default=2, help="timed studies per case")
    ap.add_argument("--horizon", type=float, default=60.0, help="seconds")
    ap.add_argument("--rtol", type=float, default=0.05, help="the step check's tolerance")
    ap.add_argument("--tail", type=float, default=20.0, help="seconds (a multiple of 0.05)")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_num_cpu_devices", 2)
    import numpy as np

    import formjax as fj
    from formjax.uncertainty import resolve_options

    ex = fj.paper_example()
    unc = fj.Uncertainty(**UNCERTAINTY, rtol=a.rtol)
    base = fj.EngineOptions(horizon=a.horizon, tail=a.tail)
    print(
        f"paper example, {a.horizon:g} s horizon, {a.runs} runs x {a.reps} reps, "
        f"Uncertainty({', '.join(f'{k}={v}' for k, v in UNCERTAINTY.items())}, rtol={a.rtol:g}), "
        f"{jax.default_backend()} ({len(jax.local_devices())} devices), load {_load()}",
        flush=True,
    )
    t0 = time.perf_counter()
    chosen = resolve_options(base, ex.system, ex.params, unc)
    acc = chosen.accuracy
    print(
        f"step: {acc.integrator}, dt = {acc.dt:.6g} s ({acc.rule}, estimated error "
        f"{acc.estimated_error:.3g} vs rtol {acc.rtol:g}, tried "
        f"{', '.join(f'{dt:.4g}' for dt, _ in acc.tried)}; "
        f"{time.perf_counter() - t0:.1f} s with the pilot)",
        flush=True,
    )
    options = dataclasses.replace(base, dt=chosen.dt, check_dt=False)

    def study(devices):
        return fj.run_study(
            ex.system, ex.params, runs=a.runs, options=options, uncertainty=unc, devices=devices
        )

    cases = {"1 device": 1, "2 devices": 2}
    ref = {}
    for name, d in cases.items():  # compilation
        t = study(d).summary["timing"]
        print(
            f"{name:10s} compiled in {t['compile_s']:.1f} s (chunk {t['chunk']}, block "
            f"{t['block']})",
            flush=True,
        )
    walls = {name: [] for name in cases}
    cpus = {name: [] for name in cases}
    for _ in range(a.reps):
        for name, d in cases.items():
            t, c = time.perf_counter(), time.process_time()
            res = study(d)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            walls[name].append(wall)
            cpus[name].append(cpu)
            print(
                f"{name:10s} {a.runs / wall:8.1f} runs/s wall, {cpu / wall:4.2f} cores busy, "
                f"{a.runs / cpu:8.1f} runs per CPU-second (load {_load()})",
                flush=True,
            )
            for k, v in res.metrics.items():
                if k not in ref:
                    ref[k] = np.asarray(v)
                elif not np.array_equal(np.asarray(v), ref[k]):
                    raise SystemExit(f"{name}: column {k!r} differs from the first case")
    wall = {name: float(np.median(w)) for name, w in walls.items()}
    cpu = {name: float(np.median(c)) for name, c in cpus.items()}
    for name in cases:
        print(
            f"{name:10s} median {a.runs / wall[name]:8.1f} runs/s wall, "
            f"{a.runs / cpu[name]:8.1f} runs per CPU-second"
        )
    print(f"2-device / 1-device speed-up by wall time: {wall['1 device'] / wall['2 devices']:.2f}x")
    print(f"runs per CPU-second, 2 devices / 1 device: {cpu['1 device'] / cpu['2 devices']:.2f}")
    print(f"load {_load()}; every per-run column bitwise equal on 1 and 2 devices")
    return 0


if __name__ == "__main__":
    sys.exit(main())
