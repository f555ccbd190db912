"""Wall time of ``formjax --help`` (and an argument error) in fresh interpreters.

Each command runs ``--repeat`` times in a new ``python -m formjax`` process (a warm machine:
the first run is discarded as a file-cache warm-up); the line printed per command is the
median and the largest wall time. The target is under 2 s: the help and argument errors
answer before JAX is imported (tests/test_cli_startup.py checks that structurally).

    python benchmarks/cli_startup.py [--repeat 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
COMMANDS = (
    ["--help"],
    ["montecarlo", "--help"],
    ["montecarlo", "--runs", "0"],
)


def wall_times(argv: list[str], repeat: int) -> list[float]:
    """Seconds per fresh ``python -m formjax ARGV`` process (after one discarded warm-up)."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    out = []
    for i in range(repeat + 1):
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "formjax", *argv], env=env, capture_output=True, check=False
        )
        if i:
            out.append(time.perf_counter() - t0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", help="also write the figures as JSON to this path")
    a = ap.parse_args(argv)
    rows = []
    for cmd in COMMANDS:
        ts = wall_times(cmd, max(1, a.repeat))
        rows.append(
            {
                "command": "formjax " + " ".join(cmd),
                "median_s": statistics.median(ts),
                "max_s": max(ts),
                "repeat": len(ts),
            }
        )
        r = rows[-1]
        print(
            f"{r['command']:<34s} median {r['median_s']:.2f} s, max {r['max_s']:.2f} s "
            f"({r['repeat']} runs)"
        )
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
