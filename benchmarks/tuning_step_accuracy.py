"""How accurate is the tuner's loss and gradient at the step it simulates with? (float64)

    python benchmarks/tuning_step_accuracy.py [--runs 32] [--horizon 30] [--tail 10]

The empirical objective of :mod:`formjax.tuning` (soft ultimate bound of ``--runs`` fixed
runs of the paper's example, design gamma 0.005, at the paper's point c = 6, kappa = 0.03,
p1 = 400) is evaluated with forward-mode gradients on:

- RK4 at its stability rule (``step="stability"``: no accuracy estimate; the tuner's
  default for nominal loops before it took the study's step choice), then at that step
  halved three times;
- the tuner's default: the study's step choice (the exponential kernel at the step it
  picks), and the exponential kernel at half of that step.

Each line gives the loss, d loss / d c and d loss / d kappa, their relative differences
from the reference (the finest RK4 step), and the seconds of the first (compiling) and of a
second evaluation. RK4 converges at fourth order: each halving divides its error by about 16,
so the reference's own error is about a sixteenth of the row above it.
"""

from __future__ import annotations

import argparse
import dataclasses
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=32)
    p.add_argument("--horizon", type=float, default=30.0)
    p.add_argument("--tail", type=float, default=10.0)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from formjax import paper_example
    from formjax.engine import EngineOptions
    from formjax.tuning import EmpiricalObjective

    ex = paper_example()
    x = np.array([6.0, 0.03, 400.0, 1e-2])
    base = EngineOptions(horizon=args.horizon, tail=args.tail)

    def evaluate(options):
        obj = EmpiricalObjective(
            ex.system, design_gamma=0.005, runs=args.runs, seed=3, options=options
        )
        t0 = time.perf_counter()
        v, g, _ = obj.value_and_grad(x, "forward")
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        v, g, _ = obj.value_and_grad(x, "forward")
        warm = time.perf_counter() - t0
        return obj.dt, float(v), np.asarray(g)[:2], first, warm

    rows = []
    stability = evaluate(dataclasses.replace(base, integrator="rk4", step="stability"))
    rows.append(("rk4, stability rule", *stability))
    h = stability[0]
    for k in (1, 2, 3):
        rows.append(
            (
                f"rk4, stability step / {2**k}",
                *evaluate(dataclasses.replace(base, integrator="rk4", dt=h / 2**k)),
            )
        )
    exp_auto = evaluate(base)  # the tuner's default: the study's step choice
    rows.append(("step choice (default)", *exp_auto))
    rows.append(
        (
            "exp, chosen step / 2",
            *evaluate(dataclasses.replace(base, integrator="exp", dt=exp_auto[0] / 2)),
        )
    )
    ref = rows[3]
    print(
        f"paper example, {args.runs} runs, horizon {args.horizon} s, tail {args.tail} s; "
        f"reference: {ref[0]} (dt {ref[1]:.5g} s)"
    )
    print(
        f"{'kernel and step':32s} {'dt [s]':>9s} {'loss':>14s} {'rel err':>9s} "
        f"{'dL/dc':>12s} {'rel err':>9s} {'dL/dkappa':>12s} {'rel err':>9s} "
        f"{'first [s]':>9s} {'warm [s]':>8s}"
    )
    for name, dt, v, g, first, warm in rows:
        ev = abs(v / ref[2] - 1.0)
        eg = np.abs(g / ref[3] - 1.0)
        print(
            f"{name:32s} {dt:9.5g} {v:14.10f} {ev:9.2e} {g[0]:12.5e} {eg[0]:9.2e} "
            f"{g[1]:12.5e} {eg[1]:9.2e} {first:9.1f} {warm:8.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
