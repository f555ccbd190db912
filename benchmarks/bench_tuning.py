"""One tuning step of `formjax.tuning` on many runs: forward vs reverse mode (float64, CPU).

Usage::

    python benchmarks/bench_tuning.py [--runs 1000]

Prints the time of the loss alone, of value + gradient in each mode (after compilation,
best of two), of one full `tune` step (optax update, NumPy re-synthesis and certificate,
value + gradient) and the peak resident memory. The design is the empirical-mode default
(c = 6, kappa = 0.03, p1 = 400, kappa1 = 0.01); the gradient is along (c, kappa, p1).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import sys
import time

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a source checkout without installing
    sys.path.insert(0, str(ROOT))

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from formjax import paper_example  # noqa: E402
from formjax.engine import EngineOptions  # noqa: E402
from formjax.tuning import DesignPoint, EmpiricalObjective, tune  # noqa: E402


def _timed(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    args = ap.parse_args()
    print(f"jax {jax.__version__}, load average {os.getloadavg()}")
    ex = paper_example()
    obj = EmpiricalObjective(ex.system, runs=args.runs, options=EngineOptions())
    x = np.array([6.0, 0.03, 400.0, 1e-2])
    idx = (0, 1, 2)
    loss = jax.jit(lambda y: obj.loss_and_aux(y)[0])
    obj.value_and_grad(x, "forward", indices=idx)  # resolves dt and warms the synthesis
    _, t_first = _timed(lambda: loss(x))
    _, t_loss = _timed(lambda: loss(x))
    print(f"{args.runs} runs, dt={obj.dt}")
    print(f"loss only: first call {t_first:.1f} s, then {t_loss:.2f} s")
    for mode in ("forward", "reverse"):
        (val, grad, _), t_c = _timed(lambda m=mode: obj.value_and_grad(x, m, indices=idx))
        best = min(
            _timed(lambda m=mode: obj.value_and_grad(x, m, indices=idx))[1] for _ in range(2)
        )
        res = tune(obj, DesignPoint(*x), steps=1, grad_mode=mode)
        step = res.history[1]["time_s"] - res.history[0]["time_s"]
        print(
            f"{mode:>8}: first call {t_c:.1f} s, value+grad {best:.2f} s "
            f"({best / t_loss:.1f}x the loss), full tune step {step:.2f} s, "
            f"loss {float(val):.6g}, grad {np.asarray(grad)[:3]}"
        )
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB")


if __name__ == "__main__":
    main()
