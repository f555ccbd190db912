"""Benchmark of the batched Monte Carlo engine on the paper's example (float64).

    python benchmarks/bench_montecarlo.py [--devices 2] [--small 10000] [--large 1000000]
                                          [--skip-large] [--chunk 2048]

Measures, for the paper's example (60 s horizon, ultimate bound over the tail [40, 60] s):

1. accuracy first: the ultimate bound of a few runs against an independent NumPy right-hand
   side integrated by scipy's DOP853 (rtol = atol = 1e-11) on the same observation grid;
2. ``--small`` runs: compile time, wall time after compilation, runs/s;
3. ``--large`` runs with the default chunk, in a subprocess (so its peak resident memory is
   its own): wall time, runs/s and peak RSS (``ru_maxrss`` of the child).

Prints a table. Other processes on the machine make timings noisy; the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _reference_bounds(ex, Y0, t, obs_dt):
    """Ultimate bounds from DOP853 (rtol 1e-11) on an independent NumPy closed loop."""
    import numpy as np
    import scipy.integrate

    from formjax.metrics import metrics_from_samples

    s = ex.system
    A, B, F, S, L1, L2 = (np.asarray(a) for a in (s.A, s.B, s.F, s.S, s.L1, s.L2))
    c, K, Lo, gam = (np.asarray(a) for a in ex.params[:4])
    th = np.arange(4) * np.pi / 2
    Bbar = np.linalg.pinv(B)

    def parts(tt, y):
        x0, x, w, eta = y[:2], y[2:10].reshape(4, 2), y[10:18].reshape(4, 2), y[18:].reshape(4, 2)
        a = tt + th
        d = np.stack([np.sin(a) - np.cos(a), 2 * np.sin(a)], axis=1)
        dd = np.stack([np.cos(a) + np.sin(a), 2 * np.cos(a)], axis=1)
        z = L1 @ (x - d) + L2[:, None] * x0[None, :]
        w_hat = eta + z @ Lo.T
        u = c * z @ K.T + (dd - d @ A.T) @ Bbar.T - w_hat @ F.T
        return x0, x, w, eta, z, u, x - d - x0[None, :], w_hat - w

    def rhs(tt, y):
        x0, x, w, eta, z, u, _, _ = parts(tt, y)
        dx = x @ A.T + u @ B.T + gam * np.sin(x) + w @ (B @ F).T
        deta = eta @ S.T + z @ (S @ Lo - Lo @ A).T - c * (L1 @ z) @ (Lo @ B @ K).T
        return np.concatenate(
            [A @ x0 + gam * np.sin(x0), dx.ravel(), (w @ S.T).ravel(), deta.ravel()]
        )

    out = []
    for i in range(Y0.shape[1]):
        sol = scipy.integrate.solve_ivp(
            rhs, (0, t[-1]), Y0[:, i], method="DOP853", rtol=1e-11, atol=1e-11, t_eval=t
        )
        pp = [parts(tk, yk) for tk, yk in zip(sol.t, sol.y.T, strict=True)]
        m = metrics_from_samples(
            t,
            np.stack([p[6] for p in pp]),
            np.stack([p[7] for p in pp]),
            np.stack([p[5] for p in pp]),
            horizon=float(t[-1]),
            tail=20.0,
            obs_dt=obs_dt,
        )
        out.append(m["ultimate_bound"])
    return np.array(out)


LARGE = """
import sys, time, resource, json, jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[2]))
jax.config.update("jax_enable_x64", True)
import formjax
from formjax.montecarlo import run_study
ex = formjax.paper_example()
t0 = time.perf_counter()
r = run_study(ex.system, ex.params, runs=int(sys.argv[1]), devices=int(sys.argv[2]),
              chunk=int(sys.argv[3]), out=sys.argv[4])
wall = time.perf_counter() - t0
print(json.dumps({"wall": wall, "compile": r.summary["timing"]["compile_s"],
                  "loop": r.summary["timing"]["wall_s"],
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "ub": r.summary["metrics"]["ultimate_bound"], "failures": r.summary["failures"],
                  "unsettled": r.summary["unsettled"]}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--devices", type=int, default=2)
    p.add_argument("--small", type=int, default=10_000)
    p.add_argument("--large", type=int, default=1_000_000)
    p.add_argument("--chunk", type=int, default=2048)
    p.add_argument("--skip-large", action="store_true")
    p.add_argument("--accuracy-runs", type=int, default=3)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_num_cpu_devices", args.devices)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import formjax
    from formjax.engine import flatten_state
    from formjax.metrics import observation_grid
    from formjax.montecarlo import run_study

    ex = formjax.paper_example()
    rows = []
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, load average {os.getloadavg()}")

    # 1. accuracy
    first = run_study(ex.system, ex.params, runs=args.chunk, devices=args.devices, chunk=args.chunk)
    opts = first.options
    key = jax.random.PRNGKey(0)
    n_acc = args.accuracy_runs
    Y0 = np.stack(
        [
            np.asarray(flatten_state(ex.system, formjax.sample_run(key, i, ex.system)))
            for i in range(n_acc)
        ],
        axis=1,
    )
    ref = _reference_bounds(ex, Y0, observation_grid(opts.horizon, opts.obs_dt), opts.obs_dt)
    rel = np.abs(first.metrics["ultimate_bound"][:n_acc] - ref) / ref
    print(
        f"accuracy vs DOP853 (rtol 1e-11), {n_acc} runs: "
        f"max relative error {rel.max():.2e} (dt = {opts.dt})"
    )

    # 2. small study (compiled above; this call reuses the compiled program)
    t0 = time.perf_counter()
    small = run_study(ex.system, ex.params, runs=args.small, devices=args.devices, chunk=args.chunk)
    wall = time.perf_counter() - t0
    rows.append(
        (
            f"{args.small:,} runs",
            first.summary["timing"]["compile_s"],
            wall,
            args.small / wall,
            None,
        )
    )
    ub = small.summary["metrics"]["ultimate_bound"]

    # 3. large study in a child process (its own peak RSS)
    if not args.skip_large:
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ, PYTHONPATH=ROOT)
            res = subprocess.run(
                [
                    sys.executable,
                    "-c",
                    LARGE,
                    str(args.large),
                    str(args.devices),
                    str(args.chunk),
                    tmp,
                ],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
        import json

        info = json.loads(res.stdout.strip().splitlines()[-1])
        child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        rows.append(
            (
                f"{args.large:,} runs",
                info["compile"],
                info["loop"],
                args.large / info["loop"],
                child_rss,
            )
        )
        print(f"large study: failures {info['failures']}, unsettled {info['unsettled']}")

    print()
    print(f"{'study':>18} {'compile s':>10} {'wall s':>10} {'runs/s':>10} {'peak RSS MB':>12}")
    for name, comp, w, rps, rss in rows:
        rss_s = f"{rss:12.0f}" if rss is not None else f"{'-':>12}"
        print(f"{name:>18} {comp:10.2f} {w:10.2f} {rps:10.0f} {rss_s}")
    print(
        f"\n(devices {args.devices}, chunk {args.chunk}, dt {opts.dt}, float64; "
        "wall is after compilation)"
    )
    print(
        "ultimate bound over the small study: "
        + ", ".join(
            f"{k} {ub[k]:.5g}"
            for k in ("min", "p1", "p5", "p25", "p50", "p75", "p95", "p99", "max")
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
