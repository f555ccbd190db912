"""The table of docs/performance.md: formjax against C, NumPy and scipy, measured in one go.

Usage (from the repository root)::

    python benchmarks/performance_table.py [--runs 1024] [--reps 3] [--check 8]
        [--write docs/performance.md]

The paper's example (4 followers, published gains, gamma = 0.03), 60 s horizon, ultimate
bound over the tail window [40, 60] s. Every entry computes the same runs
(``formjax.sample_run(PRNGKey(0), i, system)``) on one thread or one XLA device; the
entries are timed in turn, ``--reps`` times, so that each comparison is made within
seconds. Accuracy: each entry's bounds on the first ``--check`` runs against scipy DOP853
at rtol = atol = 1e-11 (the closed loop written a second time, ``baselines/reference.py``).
The slow entries (NumPy, scipy) are timed on fewer runs and reported per run. Also timed:
``formjax --help`` in a fresh process. The load average before and after is printed, and
``--write`` replaces the part of the page between its ``<!-- table -->`` markers.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

START, END = "<!-- table -->", "<!-- /table -->"


def _rates(entries, reps):
    """``name -> (runs, call)``: runs/s by wall time and per CPU-second, per repetition."""
    wall = {k: [] for k in entries}
    cpu = {k: [] for k in entries}
    for _ in range(reps):
        for k, (n, f) in entries.items():
            t, c = time.perf_counter(), time.process_time()
            f()
            wall[k].append(n / (time.perf_counter() - t))
            cpu[k].append(n / max(time.process_time() - c, 1e-9))
    return wall, cpu


def _help_seconds(reps=3):
    """Wall seconds of ``python -m formjax --help`` in a fresh process (best of ``reps``)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "formjax", "--help"], env=env, capture_output=True, check=True
        )
        best = min(best, time.perf_counter() - t)
    return best


def _machine():
    model = platform.processor() or platform.machine()
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
    except OSError:
        commit = "?"
    return model, os.cpu_count(), commit


def _rate(x):
    return f"{x:,.0f}" if x >= 100 else f"{x:.3g}"


def build(runs, reps, check, slow_runs, command, log=print):
    """Measure every entry; returns the Markdown text (conditions, table, notes)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import formjax
    from benchmarks.baselines.numpy_rk4 import rk4_bounds
    from benchmarks.baselines.reference import reference_bounds
    from benchmarks.baselines.scipy_loop import scipy_bounds
    from benchmarks.formjax_entry import FormjaxEntry, StudyEntry, exp_options
    from benchmarks.problem import make_problem

    load0 = os.getloadavg()
    t_all = time.perf_counter()
    p = make_problem()
    y0s = p.initial_states(runs)
    ref = reference_bounds(p, y0s[:check])
    log(f"reference DOP853 on {check} runs done")

    ex = exp_options(p)
    fexp = FormjaxEntry(
        p, dt=ex.dt, chunk=runs, integrator="exp", warmup=0.0, dense_output="hermite"
    )
    fdef = FormjaxEntry(p, dt=None, chunk=runs)
    study = StudyEntry(p, devices=1, chunk=runs)
    entries = {
        f"formjax engine, exponential integrator dt = {fexp.dt:g} s": (
            runs,
            lambda: fexp.bounds(y0s),
        ),
        f"formjax engine, defaults ({fdef.options.integrator}, dt = {fdef.dt:g} s by accuracy)": (
            runs,
            lambda: fdef.bounds(y0s),
        ),
        "formjax `run_study` (samples, every metric, statistics)": (
            runs,
            lambda: study.bounds_for(runs),
        ),
    }
    compile_s = {"exponential integrator": fexp.compile(), "defaults": fdef.compile()}
    try:
        from benchmarks.baselines.c_etdrk4 import CExpKernel
        from benchmarks.baselines.c_kernel import CKernel

        crk, cex = CKernel(p), CExpKernel(p, fexp.dt, dense_output="hermite")
        entries["C RK4 dt = 0.025 s (AVX-512 across runs)"] = (
            runs,
            lambda: crk.bounds(y0s, 0.025, threads=1),
        )
        entries[f"C ETDRK4 dt = {fexp.dt:g} s (formjax's scheme in C)"] = (
            runs,
            lambda: cex.bounds(y0s, threads=1),
        )
    except Exception as exc:  # no compiler: the table says so
        log(f"C kernels unavailable: {type(exc).__name__}: {exc}")
    ys = y0s[:slow_runs]
    entries["NumPy RK4 dt = 0.025 s, whole batch vectorised"] = (
        slow_runs,
        lambda: rk4_bounds(p, ys, 0.025),
    )
    yc = y0s[: max(2, slow_runs // 64)]
    entries["scipy `solve_ivp` LSODA rtol = 1e-7, loop over runs"] = (
        len(yc),
        lambda: scipy_bounds(p, yc, "LSODA", 1e-7, 1e-10)[0],
    )

    accuracy = {}
    for name, (_n, f) in entries.items():  # warm-up call (compiles), and the accuracy
        got = np.asarray(f())[:check]
        k = min(len(got), check)
        accuracy[name] = float(np.max(np.abs(got[:k] / ref[:k] - 1.0)))
        log(f"{name}: accuracy {accuracy[name]:.1e}")
    wall, cpu = _rates(entries, reps)
    help_s = _help_seconds()
    load1 = os.getloadavg()
    model, ncpu, commit = _machine()

    first = next(iter(entries))
    base = float(np.median(wall[first]))
    rows = [
        "| entry | runs timed | max rel. error (first runs vs DOP853) | runs/s, wall (median) | "
        "runs per CPU-second | formjax exp. integrator / entry |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, (n, _) in entries.items():
        w, c = float(np.median(wall[name])), float(np.median(cpu[name]))
        rows.append(
            f"| {name} | {n} | {accuracy[name]:.1e} | {_rate(w)} | {_rate(c)} | {base / w:.3g} |"
        )
    total = time.perf_counter() - t_all
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        START,
        f"Command: `{command}` ({total:.0f} s in all), {date}, formjax {formjax.__version__} "
        f"(commit {commit}), JAX {jax.__version__}, NumPy {np.__version__}, Python "
        f"{platform.python_version()}.",
        "",
        f"Machine: {model}, {ncpu} CPUs; load average {load0[0]:.1f} at the start and "
        f"{load1[0]:.1f} at the end (above {ncpu} means other processes shared the cores, "
        "and every wall-clock rate is lower than on a quiet machine; the ratios, measured "
        "within seconds of each other, are the stabler figures).",
        "",
        "\n".join(rows),
        "",
        f"One XLA device or one thread per entry, {runs} runs of 60 s (the slow entries on "
        f"the first runs), median of {reps} repetition(s). Compile: "
        + ", ".join(f"{s:.1f} s ({k})" for k, s in compile_s.items())
        + f". `formjax --help` in a fresh process: {help_s:.2f} s (best of 3).",
        END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1024, help="runs of the fast entries (>= 8)")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (>= 1)")
    ap.add_argument("--check", type=int, default=8, help="runs checked against DOP853 (>= 1)")
    ap.add_argument("--slow-runs", type=int, default=64, help="runs of the NumPy entry")
    ap.add_argument("--write", default=None, help="page whose table is replaced (markers)")
    a = ap.parse_args(argv)
    for name in ("runs", "reps", "check", "slow_runs"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if a.check > min(a.runs, a.slow_runs):
        ap.error(f"--check ({a.check}) must not exceed --runs and --slow-runs")
    if a.write is not None:
        text = Path(a.write).read_text()
        if START not in text or END not in text:
            ap.error(f"--write: {a.write} has no {START} ... {END} markers")
    argv = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/performance_table.py", *argv])
    md = build(a.runs, a.reps, a.check, a.slow_runs, command)
    print(md)
    if a.write is not None:
        head, rest = text.split(START, 1)
        tail = rest.split(END, 1)[1]
        Path(a.write).write_text(head + md.rstrip("\n") + tail)
        print(f"wrote the table into {a.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
