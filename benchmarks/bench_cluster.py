"""Cluster path vs in-process path: a Monte Carlo study on two local Dask workers.

    python benchmarks/bench_cluster.py [--runs 100000] [--chunk 2048] [--workers 2]

Runs the paper's example (60 s horizon, float64) twice, each in a fresh subprocess:

1. in process, chunks of ``--chunk x --workers`` runs split over ``--workers`` host devices
   (``jax_num_cpu_devices``), i.e. ``--chunk`` runs per device;
2. on a local Dask cluster of ``--workers`` worker processes (one device, one thread
   each), every chunk of ``--chunk`` runs one task (``run_study(cluster=...)``).

Compilation is excluded from both: the in-process study compiles before its loop, and the
cluster workers are warmed up by a small study with the same scenario first (each worker
compiles once). Prints runs/s of both, their ratio, and the overhead per task:
``(wall_cluster - wall_inprocess) x workers / tasks``, plus Dask's round trip for an empty
task, and, less sensitive to other load on the machine, the workers' compute per task
(Dask's task stream) against the in-process time per chunk and the worker time spent outside
any task. Checks that both paths give the same per-run table (bitwise). Timings are noisy when
other processes share the machine; the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

COMMON = """
import json, sys, time, hashlib
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
import formjax
from formjax.montecarlo import run_study
runs, chunk, workers = map(int, sys.argv[1:4])
ex = formjax.paper_example()

def digest(m):
    return {k: hashlib.sha256(np.ascontiguousarray(m[k]).tobytes()).hexdigest() for k in m}
"""

INPROCESS = (
    """
import sys
import jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[3]))
"""
    + COMMON
    + """
# the same work per device as one cluster task: `chunk` runs on each device
r = run_study(ex.system, ex.params, runs=runs, chunk=chunk * workers, devices=workers,
              initial=ex.initial)
t = r.summary["timing"]
print(json.dumps({"wall_s": t["wall_s"], "compile_s": t["compile_s"], "chunk": t["chunk"],
                  "digest": digest(r.metrics)}))
"""
)

CLUSTER = (
    COMMON
    + """
import distributed
cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
client = distributed.Client(cluster)
from formjax import cluster as fc
# warm-up: the same scenario until every worker has compiled the chunk program
for _ in range(5):
    run_study(ex.system, ex.params, runs=2 * workers * chunk, chunk=chunk, initial=ex.initial,
              cluster=client)
    if all(n == 1 for n in client.run(lambda: len(fc._WORKER_SPECS)).values()):
        break
t0 = time.perf_counter()
for _ in range(200):
    client.submit(int, 0, pure=False).result()
roundtrip = (time.perf_counter() - t0) / 200
with distributed.get_task_stream(client) as ts:
    r = run_study(ex.system, ex.params, runs=runs, chunk=chunk, initial=ex.initial,
                  cluster=client)
# seconds the workers spent computing the study's tasks (Dask's own record)
busy = [ss["stop"] - ss["start"] for task in ts.data if task["key"].startswith("formjax")
        for ss in task["startstops"] if ss["action"] == "compute"]
t = r.summary["timing"]
print(json.dumps({"wall_s": t["elapsed_s"], "compile_s": t["compile_s"], "chunk": t["chunk"],
                  "roundtrip_s": roundtrip, "busy_s": sum(busy), "tasks": len(busy),
                  "digest": digest(r.metrics)}))
client.close(); cluster.close()
"""
)


def _child(code, args):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode:
        sys.exit(f"child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=2048)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs")
    args = (a.runs, a.chunk, a.workers)
    inp = _child(INPROCESS, args)
    clu = _child(CLUSTER, args)
    tasks = -(-a.runs // clu["chunk"])
    r_in, r_cl = a.runs / inp["wall_s"], a.runs / clu["wall_s"]
    overhead = (clu["wall_s"] - inp["wall_s"]) * a.workers / tasks
    print(
        f"in process, {a.workers} devices: {a.runs} runs in {inp['wall_s']:.2f} s "
        f"({r_in:,.0f} runs/s; compile {inp['compile_s']:.1f} s, chunk {inp['chunk']})"
    )
    print(
        f"Dask, {a.workers} local workers: {a.runs} runs in {clu['wall_s']:.2f} s "
        f"({r_cl:,.0f} runs/s; {tasks} tasks of {clu['chunk']} runs)"
    )
    # per task: a worker's compute (Dask's task stream) against one device's share of an
    # in-process chunk of the same runs, and the worker time spent outside any task
    per_in = inp["wall_s"] / -(-a.runs // inp["chunk"])
    per_task = clu["busy_s"] / max(1, clu["tasks"])
    idle = (clu["wall_s"] * a.workers - clu["busy_s"]) / max(1, clu["tasks"])
    print(
        f"cluster / in-process throughput {r_cl / r_in:.3f} (goal >= 0.85); overhead per task "
        f"{overhead * 1e3:.1f} ms; Dask round trip of an empty task "
        f"{clu['roundtrip_s'] * 1e3:.2f} ms"
    )
    print(
        f"per task of {clu['chunk']} runs: worker compute {per_task:.3f} s ({clu['tasks']} "
        f"tasks) vs {per_in:.3f} s per in-process chunk of {inp['chunk']} runs on "
        f"{a.workers} devices; worker time outside tasks {idle * 1e3:.1f} ms per task"
    )
    differ = sorted(k for k in inp["digest"] if inp["digest"][k] != clu["digest"].get(k))
    print(
        f"per-run tables bitwise equal: {not differ}"
        + (f" (columns differ: {differ})" * bool(differ))
    )
    if differ:
        sys.exit(1)


if __name__ == "__main__":
    main()
