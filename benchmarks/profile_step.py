"""Where the exponential kernel's time goes: an XLA:CPU trace of one batched run, summed by
compiled operation (thunk).

    python benchmarks/profile_step.py [--runs 2048] [--metrics all|bound] [--top 30]
                                      [--horizon 60] [--trace-dir DIR]

The paper's example (60 s by default, tail a third of the horizon), ETDRK4 at dt = 0.25 s
without a start-up phase, Hermite output (``ratio.py``'s configuration). ``--metrics bound``
keeps only the ultimate bound (XLA drops the other metrics' work), ``all`` every metric a
study writes. Prints, per thunk that runs once per step, its total time and share, then the
totals. The trace itself (for TensorBoard or Perfetto) is left in ``--trace-dir``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=2048)
    ap.add_argument("--metrics", choices=("all", "bound"), default="all")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--horizon", type=float, default=60.0, help="s (a multiple of 1.5)")
    ap.add_argument("--trace-dir", default=None, help="where the trace goes (default: a temp dir)")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks.formjax_entry import exp_options
    from benchmarks.problem import make_problem
    from formjax.engine import BatchEngine

    p = make_problem()
    if a.horizon != p.horizon:
        p = p.with_(horizon=a.horizon, tail=a.horizon / 3)
    opts = exp_options(p).resolve(p.system, p.params, check=False)
    eng = BatchEngine(p.system, opts)
    steps = round(p.horizon / opts.dt)
    tables = jax.jit(eng.prepare)(p.params)
    Y0 = jax.numpy.asarray(p.initial_states(a.runs).T)
    if a.metrics == "bound":
        fn = jax.jit(lambda prm, Y, tb: eng.run(prm, Y, tables=tb).ultimate_bound)
    else:
        fn = jax.jit(lambda prm, Y, tb: eng.run(prm, Y, tables=tb))
    jax.block_until_ready(fn(p.params, Y0, tables))
    t = time.perf_counter()
    jax.block_until_ready(fn(p.params, Y0, tables))
    untraced = time.perf_counter() - t

    out = a.trace_dir or tempfile.mkdtemp(prefix="formjax_trace_")
    with jax.profiler.trace(out):
        jax.block_until_ready(fn(p.params, Y0, tables))
    files = sorted(glob.glob(os.path.join(out, "**", "*.trace.json.gz"), recursive=True))
    if not files:
        raise SystemExit(f"no trace written under {out}")
    events = json.load(gzip.open(files[-1]))["traceEvents"]
    per = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith("end:"):
            per[e["name"]][0] += 1
            per[e["name"]][1] += e["dur"] * 1e-6
    step_ops = {k: v for k, v in per.items() if v[0] == steps}
    total = sum(v[1] for v in step_ops.values())
    print(
        f"{a.runs} runs, {steps} steps, metrics: {a.metrics}; untraced call "
        f"{untraced * 1e3:.1f} ms ({a.runs / untraced:,.0f} runs/s)"
    )
    print(f"{len(step_ops)} thunks run once per step, {total * 1e3:.1f} ms in all (traced):")
    print(f"{'thunk':40s} {'ms':>9s} {'share':>7s} {'ns/run/step':>12s}")
    for name, (_n, sec) in sorted(step_ops.items(), key=lambda kv: -kv[1][1])[: a.top]:
        ns = 1e9 * sec / (a.runs * steps)
        print(f"{name[:40]:40s} {sec * 1e3:9.2f} {sec / total:7.1%} {ns:12.1f}")
    print(f"trace: {out}")
    return dict(thunks=len(step_ops), traced_s=total, untraced_s=untraced, trace=files[-1])


if __name__ == "__main__":
    main()
