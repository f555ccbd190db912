"""Per-run study columns of two checkouts, compared bit for bit (float64, 2 CPU devices).

    python benchmarks/bitwise_columns.py save FILE.npz [--runs 10000] [--graph-runs 2000]
    python benchmarks/bitwise_columns.py compare BEFORE.npz AFTER.npz

``save`` runs, with whichever ``formjax`` is importable (``PYTHONPATH=/path/to/checkout``
picks one), two studies of the paper's example at default options and seed 0: ``--runs``
nominal runs, and ``--graph-runs`` runs with a ``RandomDigraph(4, mean_in_degree=2)`` per
run; it stores every per-run column. ``compare`` lists the columns present in both files
that differ in any bit (NaNs equal), with the largest absolute change, and exits 1 if any
moved. A refactor that keeps behaviour gives "0 moved". Typical use, with the earlier
commit checked out in a worktree::

    git worktree add /tmp/before <commit>
    (cd /tmp/before && PYTHONPATH=/tmp/before python /path/to/bitwise_columns.py save /tmp/a.npz)
    PYTHONPATH=. python benchmarks/bitwise_columns.py save /tmp/b.npz
    python benchmarks/bitwise_columns.py compare /tmp/a.npz /tmp/b.npz
"""

from __future__ import annotations

import argparse
import sys


def save(path: str, runs: int, graph_runs: int) -> None:
    import jax

    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import formjax as fj

    ex = fj.paper_example()
    cols = {}
    digraphs = fj.InitialConditions(graphs=fj.RandomDigraph(4, mean_in_degree=2))
    for name, n, initial in (("nominal", runs, None), ("digraph", graph_runs, digraphs)):
        res = fj.run_study(ex.system, ex.params, runs=n, seed=0, initial=initial)
        cols.update({f"{name}/{k}": np.asarray(v) for k, v in res.metrics.items()})
        print(f"{name}: {n} runs, dt {res.options.dt} ({res.options.integrator})")
    np.savez(path, **cols)
    print(f"wrote {path}: {len(cols)} columns from {fj.__file__}")


def compare(before: str, after: str) -> int:
    import numpy as np

    a, b = np.load(before), np.load(after)
    common = sorted(set(a.files) & set(b.files))
    for k in sorted(set(a.files) ^ set(b.files)):
        print(f"only in {'the first' if k in a.files else 'the second'} file: {k}")
    moved = []
    for k in common:
        x, y = a[k], b[k]
        if x.shape != y.shape:
            moved.append((k, f"shape {x.shape} -> {y.shape}"))
        elif not np.array_equal(x, y, equal_nan=True):
            d = np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64)))
            moved.append((k, f"largest change {d:.3g}"))
    print(f"{len(common)} columns compared; {len(moved)} moved")
    for k, what in moved:
        print(f"  {k}: {what}")
    return 1 if moved else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("path")
    s.add_argument("--runs", type=int, default=10_000)
    s.add_argument("--graph-runs", type=int, default=2_000)
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    args = p.parse_args(argv)
    if args.cmd == "save":
        save(args.path, args.runs, args.graph_runs)
        return 0
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())
