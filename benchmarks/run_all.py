"""formjax against what a user would pick instead, at equal accuracy, in one process (issue 7).

Usage (from the repository root)::

    python benchmarks/run_all.py [--quick] [--long] [--out benchmarks/results]

or ``formjax bench [--quick] [--long] [--out DIR]``. The paper's example (4 followers,
published gains, gamma = 0.03), 60 s horizon, ultimate bound = max ||e(t_j)|| on the grid
t_j = j * 0.05 s in the tail window [40, 60] s (formjax.metrics' definition). Every entry
integrates the same runs (``formjax.sample_run(PRNGKey(0), i, system)``) and first proves
its accuracy on runs 0..49: its ultimate bounds within 1e-4 relative of scipy DOP853 at
rtol = atol = 1e-11. An entry that fails the gate is still timed but marked, and never
used for a ratio.

Writes ``results.json``, ``table.md`` and the plots ``scaling_*.png`` to ``--out``.
Other processes on the machine add noise; the load average is recorded before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.memory import PeakMemory  # noqa: E402
from benchmarks.problem import make_problem  # noqa: E402

ACCURACY = 1e-4
CHECK_RUNS = 50
RK4_DT = 0.025  # largest obs_dt / k meeting ACCURACY for RK4 (obs_dt = 0.05: k = 1 is unstable)


def log(*a):
    print(*a, flush=True)


def machine_info():
    info = {"python": platform.python_version(), "platform": platform.platform()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        keep = (
            "Model name",
            "CPU(s)",
            "Thread(s) per core",
            "Core(s) per socket",
            "L1d cache",
            "L2 cache",
            "L3 cache",
            "Flags",
        )
        for line in out.splitlines():
            k, _, v = line.partition(":")
            if k.strip() in keep:
                v = v.strip()
                if k.strip() == "Flags":
                    v = " ".join(f for f in v.split() if f.startswith(("avx", "fma")))
                info[k.strip()] = v
    except OSError:
        pass
    import diffrax
    import jax
    import numba
    import scipy

    info.update(
        jax=jax.__version__,
        numpy=np.__version__,
        scipy=scipy.__version__,
        numba=numba.__version__,
        diffrax=diffrax.__version__,
    )
    try:
        info["gcc"] = subprocess.run(
            ["gcc", "--version"], capture_output=True, text=True
        ).stdout.splitlines()[0]
    except (OSError, IndexError):
        info["gcc"] = None
    try:
        info["formjax_commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
    except OSError:
        pass
    return info


class Bench:
    """Collects entries; each has an accuracy check and a timing."""

    def __init__(self, p, ref, check, runs):
        self.p, self.ref, self.check, self.runs = p, ref, check, runs
        self.entries = []
        self._batches = {}

    def batch(self, n):
        if n not in self._batches:
            self._batches[n] = self.p.initial_states(n)
        return self._batches[n]

    def add(
        self,
        name,
        family,
        fn,
        *,
        timed_runs=None,
        rhs_evals=None,
        setup=None,
        check_fn=None,
        notes="",
        threads=None,
    ):
        """Run one entry.

        fn(y0s) -> bounds; setup() -> compile seconds (optional, run first);
        check_fn(y0s) -> bounds used for the accuracy gate (default fn);
        rhs_evals: right-hand-side evaluations per run (int or callable after the run).
        """
        rec = dict(name=name, family=family, notes=notes, threads=threads)
        log(f"--- {name}")
        try:
            compile_s = None
            if setup is not None:
                compile_s = setup()
            t = time.perf_counter()
            got = (check_fn or fn)(self.check)
            first = time.perf_counter() - t
            err = float(np.max(np.abs(got / self.ref - 1.0)))
            rec.update(accuracy=err, accurate=bool(err <= ACCURACY))
            n = timed_runs or self.runs
            y0s = self.batch(n) if n != len(self.check) else self.check
            if n == len(self.check) and check_fn is None:
                wall = first  # the check runs are the timed subset (scipy)
                peak = None
            else:
                with PeakMemory() as mem:
                    t = time.perf_counter()
                    fn(y0s)
                    wall = time.perf_counter() - t
                peak = mem.peak_mb
            ev = rhs_evals() if callable(rhs_evals) else rhs_evals
            rec.update(
                timed_runs=n,
                wall_s=wall,
                per_run_ms=1e3 * wall / n,
                runs_per_s=n / wall,
                extrapolated_s=wall / n * self.runs,
                compile_s=compile_s,
                peak_mb=peak,
                rhs_evals_per_run=ev,
                ns_per_run_rhs=None if not ev else 1e9 * wall / n / ev,
            )
            if compile_s is None and check_fn is None and setup is None:
                # first call includes compilation for jit-based entries without setup()
                rec["first_call_s"] = first
            log(
                f"    accuracy {err:.2e} ({'ok' if rec['accurate'] else 'FAILS'}), "
                f"{n} runs in {wall:.3f} s, {rec['runs_per_s']:.1f} runs/s, "
                f"{rec['ns_per_run_rhs'] or float('nan'):.1f} ns/run/RHS, compile {compile_s}"
            )
        except Exception as exc:
            rec.update(error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
            log("    ERROR", rec["error"])
            traceback.print_exc(limit=1)
        self.entries.append(rec)
        return rec


# ------------------------------------------------------------------------------------------
# entries
# ------------------------------------------------------------------------------------------


EXP_DT = 0.25  # the ETDRK4 step of the main entries (passes the 1e-4 gate)
EXP_FAST = dict(integrator="exp", warmup=0.0)  # the scheme of the C ETDRK4 kernel


def _child_entry(b, name, devices, f64_bounds, **kw):
    log(f"--- {name} (child process)")
    rec = dict(name=name, family="formjax", threads=devices)
    try:
        r = run_child_(devices, b.runs, **kw)
        err = float(np.max(np.abs(np.array(r["check"]) / b.ref - 1)))
        rec.update(
            accuracy=err,
            accurate=err <= ACCURACY,
            timed_runs=b.runs,
            wall_s=r["wall"],
            per_run_ms=1e3 * r["wall"] / b.runs,
            runs_per_s=b.runs / r["wall"],
            extrapolated_s=r["wall"],
            compile_s=r["compile"],
            peak_mb=r["peak_mb"],
            rhs_evals_per_run=r["rhs_evals"],
            ns_per_run_rhs=1e9 * r["wall"] / b.runs / r["rhs_evals"],
            notes=f"child process, {devices} XLA CPU device(s), dt={r['dt']:g}"
            + (f"; step by accuracy: {r['accuracy']}" if r.get("accuracy") else ""),
        )
        if f64_bounds is not None and kw.get("mode", "engine") == "engine":
            rec["same_as_1_device"] = bool(np.array_equal(np.array(r["check"]), f64_bounds))
        log(f"    accuracy {err:.2e}, {b.runs} runs in {r['wall']:.3f} s")
    except Exception as exc:
        rec["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:300]}"
        log("    ERROR", rec["error"])
    b.entries.append(rec)
    return rec


def run_child_(devices, runs, **kw):
    from benchmarks.formjax_entry import run_child

    return run_child(devices, runs, **kw)


def formjax_entries(b: Bench, args):
    from benchmarks.formjax_entry import FormjaxEntry, balanced_chunk

    p = b.p
    chunk = balanced_chunk(b.runs)
    e = FormjaxEntry(p, dt=EXP_DT, chunk=chunk, **EXP_FAST)
    rec = b.add(
        f"formjax ETDRK4 dt={EXP_DT:g}, f64, 1 device",
        "formjax",
        e.bounds,
        setup=e.compile,
        rhs_evals=e.rhs_evals_per_run(),
        threads=1,
        notes="integrator='exp', no start-up phase (the C ETDRK4 kernel's scheme)",
    )
    f64_bounds = e.bounds(b.check) if "error" not in rec else None
    ed = FormjaxEntry(p, dt=None, chunk=chunk)
    b.add(
        f"formjax default (step by accuracy: {ed.options.integrator} dt={ed.dt:g}), f64, 1 device",
        "formjax",
        ed.bounds,
        setup=ed.compile,
        rhs_evals=ed.rhs_evals_per_run(),
        threads=1,
        notes=f"EngineOptions() defaults (rtol 1e-5, start-up phase); {ed.options.accuracy}",
    )
    er = FormjaxEntry(p, dt=RK4_DT, chunk=chunk, integrator="rk4")
    b.add(
        f"formjax RK4 dt={RK4_DT:g}, f64, 1 device",
        "formjax",
        er.bounds,
        setup=er.compile,
        rhs_evals=er.rhs_evals_per_run(),
        threads=1,
        notes="integrator='rk4' (the structured kernel of large networks)",
    )
    # 1 and 2 devices in child processes under the same conditions (the 2/1 speed-up)
    for devices in (1, 2):
        _child_entry(
            b,
            f"formjax ETDRK4 dt={EXP_DT:g}, f64, {devices} device{'s' * (devices > 1)}",
            devices,
            f64_bounds,
            dt=EXP_DT,
            mode="engine",
            engine_options=EXP_FAST,
        )
    _child_entry(b, "formjax run_study default, f64, 2 devices", 2, None, dt=None, mode="study")
    name32 = f"formjax ETDRK4 dt={EXP_DT:g}, f32, 1 device"
    try:
        e32 = FormjaxEntry(p, dt=EXP_DT, dtype="float32", chunk=chunk, **EXP_FAST)
        rec = b.add(
            name32,
            "formjax-f32",
            e32.bounds,
            setup=e32.compile,
            rhs_evals=e32.rhs_evals_per_run(),
            threads=1,
            notes="float32 state and params",
        )
        if f64_bounds is not None and "error" not in rec:
            rec["vs_f64"] = float(np.max(np.abs(e32.bounds(b.check) / f64_bounds - 1)))
            rec["notes"] += f"; max rel. diff. to f64 {rec['vs_f64']:.1e}"
    except Exception as exc:
        b.entries.append(
            dict(
                name=name32,
                family="formjax-f32",
                error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}",
            )
        )
        log("    f32 ERROR", b.entries[-1]["error"])


def scipy_entries(b: Bench, args):
    from benchmarks.baselines.scipy_loop import scipy_bounds

    # --quick: the gate and the timing on the first 10 check runs only (said in the notes)
    sub = 10 if args.quick else CHECK_RUNS
    full_check, full_ref = b.check, b.ref
    b.check, b.ref = full_check[:sub], full_ref[:sub]

    for method, rtol, atol in (("RK45", 1e-5, 1e-8), ("LSODA", 1e-7, 1e-10)):
        nfev = {}

        def fn(y0s, method=method, rtol=rtol, atol=atol, nfev=nfev):
            out, nf, _ = scipy_bounds(b.p, y0s, method, rtol, atol)
            nfev["mean"] = float(nf.mean())
            return out

        b.add(
            f"scipy solve_ivp {method} rtol={rtol:g} atol={atol:g} (loop)",
            "scipy",
            fn,
            timed_runs=CHECK_RUNS,
            rhs_evals=lambda nfev=nfev: nfev["mean"],
            threads=1,
            notes=f"timed on the {CHECK_RUNS} check runs, total extrapolated",
        )


def numpy_entry(b: Bench, args):
    from benchmarks.baselines.numpy_rk4 import rk4_bounds

    n = min(b.runs, 2000)
    b.add(
        f"NumPy batch RK4 dt={RK4_DT:g}",
        "numpy",
        lambda y: rk4_bounds(b.p, y, RK4_DT),
        timed_runs=n,
        rhs_evals=4 * round(b.p.horizon / RK4_DT) + 1,
        threads=None,
        notes=f"timed on {n} runs (whole batch at once), extrapolated",
    )


def numba_entries(b: Bench, args):
    from benchmarks.baselines.numba_rk4 import NumbaBlocksRK4, NumbaRK4

    ev = 4 * round(b.p.horizon / RK4_DT)
    for cls, label, n in (
        (NumbaRK4, "per-run loop, libm sin", min(b.runs, 2000)),
        (NumbaBlocksRK4, "blocks of 8 runs, polynomial sin", b.runs),
    ):
        k = cls(b.p)

        def setup(k=k):
            t = time.perf_counter()
            k.bounds(b.check[:2], RK4_DT)
            return time.perf_counter() - t

        for th in (1, 2):
            b.add(
                f"numba RK4 dt={RK4_DT:g} ({label}), {th} thread{'s' * (th > 1)}",
                "numba",
                lambda y, k=k, th=th: k.bounds(y, RK4_DT, threads=th),
                setup=setup if th == 1 else None,
                timed_runs=n,
                rhs_evals=ev,
                threads=th,
                notes="prange over " + ("runs" if cls is NumbaRK4 else "blocks"),
            )


def c_exp_entries(b: Bench, args):
    from benchmarks.baselines import c_etdrk4

    why = c_etdrk4.available()
    if why:
        b.entries.append(dict(name="C ETDRK4 kernel", family="c", skipped=why))
        return
    holder = {}

    def setup():
        t = time.perf_counter()
        holder["k"] = c_etdrk4.CExpKernel(b.p, EXP_DT, build_dir=tempfile.mkdtemp(prefix="fjc_"))
        return time.perf_counter() - t

    for th in (1, 2):
        b.add(
            f"C kernel ETDRK4 dt={EXP_DT:g} (formjax's matrices, OpenMP), {th} thread"
            + "s" * (th > 1),
            "c",
            lambda y, th=th: holder["k"].bounds(y, threads=th),
            setup=setup if th == 1 else None,
            rhs_evals=4 * round(b.p.horizon / EXP_DT),
            threads=th,
            notes="the same discrete scheme as formjax's 'exp' kernel, ultimate bound only",
        )


def c_entries(b: Bench, args):
    from benchmarks.baselines import c_kernel

    why = c_kernel.available()
    if why:
        log(f"--- C kernel skipped: {why}")
        b.entries.append(dict(name="C kernel", family="c", skipped=why))
        return None
    holder = {}

    def setup():
        t = time.perf_counter()
        # a fresh build folder, so the compile time is measured, not cached
        holder["k"] = c_kernel.CKernel(b.p, block=8, build_dir=tempfile.mkdtemp(prefix="fjc_"))
        return time.perf_counter() - t

    ev = 4 * round(b.p.horizon / RK4_DT)
    for th in (1, 2):
        b.add(
            f"C kernel RK4 dt={RK4_DT:g} (SoA, AVX-512, OpenMP), {th} thread{'s' * (th > 1)}",
            "c",
            lambda y, th=th: holder["k"].bounds(y, RK4_DT, threads=th),
            setup=setup if th == 1 else None,
            rhs_evals=ev,
            threads=th,
            notes="gcc " + " ".join(c_kernel.FLAGS[:4]),
        )
    return holder.get("k")


def diffrax_entries(b: Bench, args):
    from benchmarks.baselines.diffrax_plain import DiffraxPlain

    n = min(b.runs, 1000)
    # largest constant step obs_dt / k that meets the gate (checked on 5 runs first)
    dt_const = RK4_DT
    for cand in (b.p.obs_dt, b.p.obs_dt / 2):
        d = DiffraxPlain(b.p, controller="constant", dt=cand, chunk=5)
        got = d.bounds(b.check[:5])
        if np.all(np.isfinite(got)) and np.max(np.abs(got / b.ref[:5] - 1)) < ACCURACY / 2:
            dt_const = cand
            break
    for kw, label in (
        (dict(controller="constant", dt=dt_const), f"Tsit5 constant dt={dt_const:g}"),
        (dict(controller="pid", rtol=1e-5, atol=1e-8), "Tsit5 PID rtol=1e-5 atol=1e-8"),
    ):
        d = DiffraxPlain(b.p, chunk=min(n, 1000), **kw)

        def setup(d=d):
            t = time.perf_counter()
            d.bounds(b.check[:1])  # compiles for chunk 1, used by the check
            d.bounds(b.batch(n)[: d.chunk])
            return time.perf_counter() - t

        b.add(
            f"diffrax vmap(diffeqsolve) {label}",
            "diffrax",
            d.bounds,
            setup=setup,
            timed_runs=n,
            rhs_evals=lambda d=d: 6 * d.last_steps,
            threads=None,
            notes=f"timed on {n} runs, extrapolated; compile column includes one run",
        )


def expint_entries(b: Bench, args):
    from benchmarks.baselines.expint import ExpIntegrator, set_blas_threads

    prev = set_blas_threads(1)
    try:
        for h, exact, threads in (
            (0.25, True, 1),
            (0.25, True, 2),
            (0.2, True, 1),
            (0.05, False, 1),
        ):
            e = ExpIntegrator(b.p, h, exact_forcing=exact)
            what = "harmonic forcing exact" if exact else "forcing in N"
            set_blas_threads(threads)
            b.add(
                f"ETDRK4 h={h:g}, {what} (NumPy, {threads} BLAS thread{'s' * (threads > 1)})",
                "expint",
                e.bounds,
                rhs_evals=e.rhs_evals_per_run(),
                threads=threads,
                timed_runs=min(b.runs, 2000),
                notes=f"{e.steps_per_run()} steps; linear part exact via phi-functions of M h; "
                "Hermite output of e on the grid",
            )
    finally:
        if prev is not None:
            set_blas_threads(prev)


# ------------------------------------------------------------------------------------------
# table
# ------------------------------------------------------------------------------------------


def ratios(entries):
    ok = [e for e in entries if e.get("family") == "formjax" and e.get("accurate")]
    best = max(ok, key=lambda e: e["runs_per_s"]) if ok else None
    for e in entries:
        if best is not None and e.get("runs_per_s"):
            e["formjax_speedup"] = best["runs_per_s"] / e["runs_per_s"]
    return best


def fmt(v, spec):
    return "" if v is None else format(v, spec)


def table_md(entries, runs):
    head = (
        "| entry | accuracy (max rel. err, 50 runs) | timed runs | wall (s) | runs/s | "
        f"total for {runs} runs (s) | ns/run/RHS | compile (s) | peak RSS (MB) | "
        "formjax speed-up |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for e in entries:
        if "skipped" in e:
            rows.append(f"| {e['name']} | skipped: {e['skipped']} | | | | | | | | |")
            continue
        if "error" in e:
            rows.append(f"| {e['name']} | error: {e['error'][:120]} | | | | | | | | |")
            continue
        acc = f"{e['accuracy']:.1e}" + ("" if e["accurate"] else " **FAILS**")
        rows.append(
            f"| {e['name']} | {acc} | {e['timed_runs']} | {e['wall_s']:.3f} | "
            f"{e['runs_per_s']:.1f} | {e['extrapolated_s']:.1f} | "
            f"{fmt(e.get('ns_per_run_rhs'), '.1f')} | {fmt(e.get('compile_s'), '.2f')} | "
            f"{fmt(e.get('peak_mb'), '.0f')} | {fmt(e.get('formjax_speedup'), '.3g')} |"
        )
    return head + "\n".join(rows) + "\n"


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="1,000 runs, the fast sections only (formjax, C, NumPy, ETDRK4 in NumPy, "
        "gradient), written to benchmarks/local/quick (untracked); a few minutes",
    )
    ap.add_argument("--long", action="store_true", help="add 1,000,000 runs and larger graphs")
    ap.add_argument(
        "--out",
        default=None,
        help="output directory (default: benchmarks/results, the tracked reference run; "
        "with --quick benchmarks/local/quick, which git ignores)",
    )
    ap.add_argument("--runs", type=int, default=None, help="runs of the main table (10,000)")
    ap.add_argument(
        "--only",
        nargs="*",
        default=None,
        help="sections: formjax scipy numpy numba c diffrax expint scaling gradient limit generic",
    )
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.out is None:
        args.out = str(ROOT / "benchmarks" / ("local/quick" if args.quick else "results"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    full = [
        "formjax",
        "scipy",
        "numpy",
        "numba",
        "c",
        "diffrax",
        "expint",
        "scaling",
        "gradient",
        "limit",
        "generic",
    ]
    quick = ["formjax", "numpy", "c", "expint", "gradient", "generic"]
    sections = set(args.only or (quick if args.quick else full))
    runs = args.runs or (1000 if args.quick else 10_000)
    info = machine_info()
    info["loadavg_start"] = os.getloadavg()
    info["command"] = "python benchmarks/run_all.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    log(json.dumps(info, indent=1))

    p = make_problem()
    check = p.initial_states(CHECK_RUNS)
    from benchmarks.baselines.reference import reference_bounds

    t = time.perf_counter()
    ref = reference_bounds(p, check)
    t_ref = time.perf_counter() - t
    log(
        f"reference DOP853 rtol=atol=1e-11 on {CHECK_RUNS} runs: {t_ref:.1f} s; bounds "
        f"{ref.min():.6f}..{ref.max():.6f}"
    )
    b = Bench(p, ref, check, runs)
    ckernel = None
    if "formjax" in sections:
        formjax_entries(b, args)
    if "c" in sections:
        ckernel = c_entries(b, args)
        c_exp_entries(b, args)
    if "numba" in sections:
        numba_entries(b, args)
    if "numpy" in sections:
        numpy_entry(b, args)
    if "diffrax" in sections:
        diffrax_entries(b, args)
    if "expint" in sections:
        try:
            expint_entries(b, args)
        except ImportError as exc:
            log("expint unavailable:", exc)
    if "scipy" in sections:
        scipy_entries(b, args)
    best = ratios(b.entries)
    results = dict(
        machine=info,
        runs=runs,
        accuracy_target=ACCURACY,
        check_runs=CHECK_RUNS,
        reference=dict(
            method="DOP853",
            rtol=1e-11,
            atol=1e-11,
            seconds=t_ref,
            bounds_min=float(ref.min()),
            bounds_max=float(ref.max()),
        ),
        entries=b.entries,
        formjax_best=best and best["name"],
    )
    extra = {}
    if "limit" in sections:
        from benchmarks.limit import limit_report

        extra["limit"] = limit_report(b, ckernel)
    if "gradient" in sections:
        from benchmarks.gradient import gradient_report

        extra["gradient"] = gradient_report(p, quick=args.quick)
    if "generic" in sections:
        from benchmarks.generic_forcing import generic_report

        # the first runs of the main table; the ring's reference is the one above
        extra["generic_forcing"] = generic_report(
            runs=min(runs, 2048), check=8, ring_ref=ref[:8], log=log
        )
    if "scaling" in sections:
        from benchmarks.scaling import scaling_report

        extra["scaling"] = scaling_report(p, out, quick=args.quick, long=args.long)
    results.update(extra)
    results["goals"] = goals(b.entries, extra)
    info["loadavg_end"] = os.getloadavg()
    results["total_seconds"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    md = table_md(b.entries, runs)
    (out / "table.md").write_text(md)
    (out / "report.md").write_text(report_md(results, md))
    log("\n" + md)
    log(json.dumps(results["goals"], indent=1))
    log(f"total {results['total_seconds']:.0f} s; results in {out}")
    return 0


def report_md(res, table):
    """The Markdown report of one run: machine, table, goals, limit, gradient, scaling."""
    m = res["machine"]
    L = [f"Command: `{m['command']}` ({res['total_seconds']:.0f} s in all).", ""]
    L.append(
        f"Machine: {m.get('Model name')}, {m.get('CPU(s)')} CPUs "
        f"({m.get('Core(s) per socket')} cores, {m.get('Thread(s) per core')} thread/core), "
        f"L2 {m.get('L2 cache')}; {m.get('Flags')}. Load average at start "
        f"{m['loadavg_start'][0]:.2f}, at end {m['loadavg_end'][0]:.2f} (2 CPUs: other "
        "processes were competing when this is above ~1)."
    )
    L.append(
        f"Versions: JAX {m['jax']}, NumPy {m['numpy']}, SciPy {m['scipy']}, numba "
        f"{m['numba']}, diffrax {m['diffrax']}, {m.get('gcc')}, Python {m['python']}, "
        f"formjax commit {m.get('formjax_commit')}."
    )
    r = res["reference"]
    L += [
        "",
        f"Reference: DOP853 rtol = atol = 1e-11 on runs 0..{res['check_runs'] - 1} "
        f"({r['seconds']:.1f} s); ultimate bounds {r['bounds_min']:.6f} .. {r['bounds_max']:.6f}. "
        f"Gate: max relative error <= {res['accuracy_target']:g}.",
        "",
        table,
        "",
    ]
    L.append(
        f"Goals (float64, best accurate formjax entry: {res['goals'].get('formjax entry used')}):"
    )
    L.append("")
    for k, v in res["goals"].items():
        if isinstance(v, dict):
            vals = ", ".join(
                f"{a} = {b:.4g}" if isinstance(b, float) else f"{a} = {b}" for a, b in v.items()
            )
            L.append(f"- {k}: {vals}")
    if "limit" in res:
        lim = res["limit"]
        o = lim["ops"]
        L += [
            "",
            "The limit (per run): state size "
            f"{o['state_size']}, {o['nnz_M']} structural non-zeros in M; one RHS evaluation "
            f"= {o['rhs_flops']} flops + {o['rhs_sin_calls']} sin calls "
            f"({o['rhs_flops_with_sin']} flops counting sin at {o['sin_flops_assumed']}); one "
            f"RK4 step = {o['rk4_step_flops']} flops + {o['rk4_step_sin_calls']} sin "
            f"({o['rk4_step_flops_with_sin']} flops with sin); {lim['flops_per_run']:.3g} flops "
            "per 60 s run.",
        ]
        if "peak_gflops_measured" in lim:
            pk = lim["peak_gflops_measured"]
            L.append(
                f"Measured peak: {pk['1']:.1f} GFLOP/s on 1 thread, {pk['2']:.1f} on 2 "
                f"({lim['peak_method']})."
            )
        for row in lim["achieved"]:
            fr = row.get("fraction_of_peak")
            L.append(
                f"- {row['name']}: {row['gflops']:.2f} GFLOP/s"
                + ("" if fr is None else f" = {100 * fr:.1f} % of peak")
            )
    if "gradient" in res:
        g = res["gradient"]
        L += [
            "",
            f"Gradient of the mean soft ultimate bound over {g['runs']} runs w.r.t. "
            f"(c, gamma), dt = {g['dt']:g}: forward pass {g['forward']['seconds']:.3f} s; "
            f"reverse mode {g['reverse']['seconds']:.3f} s "
            f"(x{g['reverse']['ratio_to_forward']:.2f}); "
            f"forward mode {g['forward_mode']['seconds']:.3f} s "
            f"(x{g['forward_mode']['ratio_to_forward']:.2f}); one jvp per parameter "
            f"{g['forward_mode_per_direction']['seconds']:.3f} s "
            f"(x{g['forward_mode_per_direction']['ratio_to_forward']:.2f}); modes agree to "
            f"{g['modes_agree_rel']:.1e}. Compile: forward {g['forward']['compile_s']:.1f} s, "
            f"reverse {g['reverse']['compile_s']:.1f} s, forward mode "
            f"{g['forward_mode']['compile_s']:.1f} s.",
        ]
    gf = res.get("generic_forcing")
    if gf and "skipped" not in gf:
        err = ", ".join(f"{k} {v:.1e}" for k, v in gf["max_rel_err_vs_dop853"].items())
        L += [
            "",
            f"Generic forcing (`benchmarks/generic_forcing.py`: the ring's radius ramps 1 -> 2 "
            f"with a tanh profile, {gf['runs']} runs, {gf['reps']} interleaved repetitions, 1 "
            f"thread each): formjax ETDRK4 / C RK4 = {gf['formjax_over_c_rk4_ramp_wall']:.2f} "
            f"(wall), {gf['formjax_over_c_rk4_ramp_cpu']:.2f} (CPU); on the ring "
            f"{gf['formjax_over_c_rk4_ring_wall']:.2f} / {gf['formjax_over_c_rk4_ring_cpu']:.2f}; "
            f"formjax ramp / ring {gf['formjax_ramp_over_ring_wall']:.2f}. Max relative error "
            f"vs DOP853 on {gf['check_runs']} runs: {err}.",
        ]
    if "scaling" in res:
        sc = res["scaling"]
        L += ["", f"Single run (formjax engine, jitted, 1 run): {sc['single_run_ms']:.2f} ms.", ""]
        for key, var in (("runs", "runs"), ("followers", "N"), ("horizon", "T")):
            d = sc.get(key)
            if not d:
                continue
            series = [
                k for k, v in d.items() if isinstance(v, dict) and k not in ("dt", "runs") and v
            ]
            L.append(
                f"runs/s vs {var}: "
                + "; ".join(
                    f"{s_}: " + ", ".join(f"{x}: {d[s_][x]:.3g}" for x in sorted(d[s_], key=float))
                    for s_ in series
                )
            )
            L.append("")
        L.append(
            "![runs](scaling_runs.png) ![followers](scaling_followers.png) "
            "![horizon](scaling_horizon.png)"
        )
    return "\n".join(L) + "\n"


def goals(entries, extra):
    """The issue's goals, each with the achieved figure and met / not met."""

    def best(pred):
        c = [e for e in entries if e.get("accurate") and pred(e)]
        return max(c, key=lambda e: e["runs_per_s"]) if c else None

    fj = best(lambda e: e["family"] == "formjax")
    out = {}
    gf = extra.get("generic_forcing", {})
    if "formjax_over_c_rk4_ramp_wall" in gf:
        r = gf["formjax_over_c_rk4_ramp_wall"]
        out["generic forcing vs C RK4 1 thread (>= 1.5x)"] = dict(
            ratio=r, cpu_ratio=gf["formjax_over_c_rk4_ramp_cpu"], met=gf["accurate"] and r >= 1.5
        )
    if fj is None:
        return {"error": "no accurate formjax entry", **out}
    for key, pred, target in (
        ("vs scipy loop (>= 1000x)", lambda e: e["family"] == "scipy", 1000),
        ("vs NumPy batch (>= 10x)", lambda e: e["family"] == "numpy", 10),
        ("vs numba 2 threads (>= 2x)", lambda e: e["family"] == "numba" and e["threads"] == 2, 2),
        (
            "vs C RK4 kernel 2 threads (>= 3x)",
            lambda e: e["family"] == "c" and e["threads"] == 2 and " RK4 " in e["name"],
            3,
        ),
        (
            "vs C ETDRK4 kernel 2 threads (>= 1/1.5x)",
            lambda e: e["family"] == "c" and e["threads"] == 2 and "ETDRK4" in e["name"],
            1 / 1.5,
        ),
    ):
        other = best(pred)
        if other:
            r = fj["runs_per_s"] / other["runs_per_s"]
            out[key] = dict(ratio=r, met=r >= target, against=other["name"])
    one = best(
        lambda e: e["family"] == "formjax" and "child" in e.get("notes", "") and e["threads"] == 1
    )
    two = best(
        lambda e: (
            e["family"] == "formjax"
            and "child" in e.get("notes", "")
            and e["threads"] == 2
            and "run_study" not in e["name"]
        )
    )
    if one and two:
        out["2 devices / 1 device"] = dict(ratio=two["runs_per_s"] / one["runs_per_s"])
    out["compile (< 10 s)"] = dict(
        seconds=fj.get("compile_s"), met=fj.get("compile_s") is not None and fj["compile_s"] < 10
    )
    sc = extra.get("scaling", {})
    if "single_run_ms" in sc:
        out["single run (< 2 ms)"] = dict(ms=sc["single_run_ms"], met=sc["single_run_ms"] < 2)
    if sc.get("million_runs_s") is not None:
        out["1,000,000 runs (< 60 s)"] = dict(
            seconds=sc["million_runs_s"], met=sc["million_runs_s"] < 60
        )
    else:
        est = 1e6 / fj["runs_per_s"]
        out["1,000,000 runs (< 60 s)"] = dict(
            extrapolated_seconds=est,
            met=est < 60,
            note="extrapolated from the main table; run --long",
        )
    out["formjax entry used"] = fj["name"]
    return out


if __name__ == "__main__":
    sys.exit(main())
