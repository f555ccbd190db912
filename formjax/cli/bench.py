"""``formjax bench``: run the repository's benchmark suite (``benchmarks/run_all.py``).

The benchmarks (baselines, the C kernel, the plots) live in the repository's
``benchmarks/`` folder, not in the installed package. This command finds that folder
(``--repo``, then ``$FORMJAX_REPO``, then the current directory and its parents, then
the source tree this package was imported from) and runs the script in a child Python
process, passing the options through.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HELP = "benchmark formjax against scipy, NumPy, numba, C and diffrax (needs the repository)"
DESCRIPTION = (
    "Run benchmarks/run_all.py of a formjax source checkout: every entry first proves its "
    "accuracy (ultimate bound within 1e-4 of DOP853 on 50 runs), then wall time, runs/s, "
    "ns per run per RHS evaluation, compile time, peak memory and ratios to formjax are "
    "tabulated, with scaling plots, the gradient cost and the fraction of peak. Writes "
    "results.json, table.md and PNGs to --out. The full table takes about 10 minutes on 2 "
    "quiet cores and writes benchmarks/results (the tracked reference); --quick runs 1,000 "
    "runs of the fast sections in a few minutes and writes benchmarks/local/quick (ignored "
    "by git)."
)

SCRIPT = Path("benchmarks") / "run_all.py"


def find_script(repo=None) -> Path:
    """The path of benchmarks/run_all.py.

    Raises:
        FileNotFoundError: naming the places searched, when no checkout is found.
    """
    if repo is not None:
        if (Path(repo) / SCRIPT).is_file():
            return (Path(repo) / SCRIPT).resolve()
        raise FileNotFoundError(
            f"`--repo` = {repo} has no {SCRIPT}; pass the root of a formjax source checkout"
        )
    candidates = []
    if os.environ.get("FORMJAX_REPO"):
        candidates.append(Path(os.environ["FORMJAX_REPO"]))
    cwd = Path.cwd().resolve()
    candidates.extend([cwd, *cwd.parents])
    candidates.append(Path(__file__).resolve().parents[2])
    for c in candidates:
        if (c / SCRIPT).is_file():
            return (c / SCRIPT).resolve()
    raise FileNotFoundError(
        f"the benchmarks are not part of the installed package and no {SCRIPT} was found "
        f"(searched $FORMJAX_REPO, {cwd} and its parents, and the package's source tree). "
        "Run `formjax bench` inside a clone of the formjax repository, or pass --repo DIR."
    )


def run(args) -> int:
    """Run the benchmark script; returns its exit status."""
    try:
        script = find_script(args.repo)
    except FileNotFoundError as err:
        print(f"formjax bench: error: {err}", file=sys.stderr)
        return 2
    cmd = [sys.executable, str(script)]
    if args.quick:
        cmd.append("--quick")
    if args.long:
        cmd.append("--long")
    if args.out is not None:  # else run_all.py's own: benchmarks/results or local/quick
        cmd += ["--out", os.path.abspath(args.out)]
    print("running:", " ".join(cmd), flush=True)
    return subprocess.call(cmd, cwd=script.parent.parent)
