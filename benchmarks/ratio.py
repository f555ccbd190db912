"""formjax's exponential kernel against the C kernels, in one process, interleaved.

Usage (from the repository root)::

    python benchmarks/ratio.py [--runs 2048] [--reps 3] [--dt 0.25] [--warmup 0]

On a shared machine absolute timings drift with the load; the three entries are timed in
turn, ``--reps`` times, on the same runs, and the ratios are taken per repetition, so each
ratio compares numbers measured within seconds of each other. One thread / one XLA device
each. Prints the runs/s of each entry per repetition, by wall time and per CPU-second of
the process (every entry is single-threaded, so the second is less sensitive to other
processes on the machine), and the median ratios.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def interleaved_rates(entries, runs, reps):
    """Time each of ``entries`` (name -> call computing ``runs`` runs) in turn, ``reps``
    times: ``(wall, cpu)``, each name -> runs/s per repetition, by wall time and per
    CPU-second of this process."""
    wall = {k: [] for k in entries}
    cpu = {k: [] for k in entries}
    for _ in range(reps):
        for k, f in entries.items():
            t, c = time.perf_counter(), time.process_time()
            f()
            wall[k].append(runs / (time.perf_counter() - t))
            cpu[k].append(runs / (time.process_time() - c))
    return wall, cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2048)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--dt", type=float, default=0.25)
    ap.add_argument("--warmup", type=float, default=0.0, help="formjax start-up phase (s)")
    ap.add_argument("--dense", default="auto", help="formjax dense_output")
    ap.add_argument("--c-dense", default="hermite", help="C ETDRK4 output: exact or hermite")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks.baselines.c_etdrk4 import CExpKernel
    from benchmarks.baselines.c_kernel import CKernel
    from benchmarks.formjax_entry import FormjaxEntry
    from benchmarks.problem import make_problem

    p = make_problem()
    y0s = p.initial_states(a.runs)
    fj = FormjaxEntry(
        p, dt=a.dt, chunk=a.runs, integrator="exp", warmup=a.warmup, dense_output=a.dense
    )
    t = time.perf_counter()
    fj.compile()
    print(
        f"formjax compile {time.perf_counter() - t:.2f} s "
        f"(dt = {fj.dt}, warmup {a.warmup}, {a.dense})"
    )
    crk = CKernel(p)
    cex = CExpKernel(p, a.dt, dense_output=a.c_dense)
    entries = {
        "formjax exp": lambda: fj.bounds(y0s),
        "C RK4 0.025": lambda: crk.bounds(y0s, 0.025, threads=1),
        f"C ETDRK4 {a.dt:g} {a.c_dense}": lambda: cex.bounds(y0s, threads=1),
    }
    ubs = {k: f() for k, f in entries.items()}  # warm-up call, and the bounds
    fub = ubs["formjax exp"]
    for k, ub in list(ubs.items())[1:]:
        print(f"{k}: max rel. diff. to formjax {np.max(np.abs(ub / fub - 1)):.2e}")
    rates, cpu = interleaved_rates(entries, a.runs, a.reps)
    for k in entries:
        print(
            f"{k:16s} runs/s wall "
            + " ".join(f"{x:8.0f}" for x in rates[k])
            + "   per CPU-second "
            + " ".join(f"{x:8.0f}" for x in cpu[k])
        )
    names = list(entries)
    for label, tab in (("wall", rates), ("CPU time", cpu)):
        fjr = np.asarray(tab[names[0]])
        for k in names[1:]:
            print(f"formjax / {k} ({label}): median {np.median(fjr / np.asarray(tab[k])):.2f}")


if __name__ == "__main__":
    main()
