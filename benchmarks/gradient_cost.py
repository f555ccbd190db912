"""Cost of one gradient of the risk loss, in forward passes of the loss (float64, CPU).

Usage::

    python benchmarks/gradient_cost.py [--runs 64] [--horizon 60] [--repeat 3] [--out FILE]

For the gain-scale objective (:class:`formjax.tuning.GainScaleObjective`, x = (c, s), the
smooth CVaR_0.95 of the soft tail maximum) on the paper's example, in one process, on two
loops: ``nominal`` (fixed graph, exact plant: the static engine) and ``links+noise`` (link
failures 0.2/s, recovery 1.0/s, process and measurement noise: the uncertain kernel).
Each entry is the best of ``--repeat`` timed calls after a compiling one, divided by the
best time of the jitted loss alone, both by wall time and by the process's CPU time (all
threads; the steadier of the two on a shared machine, and the one the cheapest mode is
chosen by):

* ``forward``: ``jax.jacfwd`` of (loss, mean energy), 2 tangents (what
  :func:`formjax.tuning.tune_gains` uses by default: the energy's gradient comes with it;
  the jitted program, without the per-call step-stability check, timed apart as
  ``step_check_s``);
* ``forward-loss``: the gradient of the loss alone by forward mode (jvp, 2 tangents);
* ``linearize``: ``jax.linearize`` once, then the linear map on both tangents;
* ``reverse``: ``jax.value_and_grad`` with the time loop checkpointed per block
  (static engine: envelope blocks; uncertain kernel: observation intervals);
* ``reverse+energy``: reverse mode for both the loss and the energy (``jax.jacrev``, two
  backward sweeps), the reverse counterpart of ``forward``.

The cheapest mode with the energy's gradient is printed per loop, and the ratio that
the acceptance point "a gradient costs at most 4 forward passes" is judged on.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from formjax import Uncertainty, paper_example  # noqa: E402
from formjax.engine import EngineOptions  # noqa: E402
from formjax.tuning import GainScaleObjective  # noqa: E402


def _best(fn, repeat):
    """Best wall and best process CPU time (all threads) of ``repeat`` calls after a
    compiling one. On a shared machine the CPU time is the steadier measure of the work."""
    jax.block_until_ready(fn())  # compile
    wall = cpu = np.inf
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall = min(wall, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return wall, cpu


def measure(obj, x0, repeat: int, modes) -> dict:
    x0 = jnp.asarray(x0, jnp.float64)
    obj.ensure_dt(obj.params(np.asarray(x0)))

    def loss(x, checkpoint=False):
        return obj.loss_and_aux(x, checkpoint=checkpoint)[0]

    def both(x, checkpoint=False):
        ls, aux = obj.loss_and_aux(x, checkpoint=checkpoint)
        return jnp.stack([ls, aux["control_energy"]])

    eye = jnp.eye(2, dtype=jnp.float64)

    def fwd_loss(x):
        return jax.vmap(lambda v: jax.jvp(loss, (x,), (v,))[1])(eye)

    def lin(x):
        y, f = jax.linearize(loss, x)
        return y, jax.vmap(f)(eye)

    fns = {
        "loss": jax.jit(loss),
        # the jitted program of value_and_grad (its per-call step check is timed apart)
        "forward": lambda x: obj._fns["forward"](x)[1],
        "forward-loss": jax.jit(fwd_loss),
        "linearize": jax.jit(lin),
        "reverse": jax.jit(jax.value_and_grad(lambda x: loss(x, True))),
        "reverse+energy": jax.jit(jax.jacrev(lambda x: both(x, True))),
    }
    obj.value_and_grad(x0, "forward")  # builds obj._fns["forward"]
    t = time.perf_counter()
    obj.ensure_dt(obj.params(np.asarray(x0)))
    out = {"dt": obj.dt, "runs": obj.runs, "step_check_s": time.perf_counter() - t}
    t_loss, c_loss = _best(lambda: fns["loss"](x0), repeat)
    out["loss_s"], out["loss_cpu_s"] = t_loss, c_loss
    for name in modes:
        t, c = _best(lambda f=fns[name]: f(x0), repeat)
        out[f"{name}_s"], out[f"{name}_cpu_s"] = t, c
        out[f"{name}_passes"] = t / t_loss
        out[f"{name}_passes_cpu"] = c / c_loss
        print(
            f"  {name:15s} wall {t:8.3f} s = {t / t_loss:5.2f} passes;  "
            f"CPU {c:8.3f} s = {c / c_loss:5.2f} passes",
            flush=True,
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--tail", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--modes", default="forward,forward-loss,linearize,reverse,reverse+energy")
    ap.add_argument("--loops", default="nominal,links+noise")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    a = ap.parse_args(argv)
    ex = paper_example()
    pub = ex.params
    K0, L0 = np.asarray(pub.K), np.asarray(pub.observer_gain)
    x0 = np.array([float(pub.c), 1.0])
    options = EngineOptions(horizon=a.horizon, tail=a.tail)
    risk = dict(statistic="cvar", alpha=0.95, runs=a.runs, seed=0, options=options)
    loops = {
        "nominal": {},
        "links+noise": dict(
            uncertainty=Uncertainty(
                failure_rate=0.2, recovery_rate=1.0, process_noise=0.02, measurement_noise=0.01
            )
        ),
    }
    modes = [m for m in a.modes.split(",") if m]
    doc = {"args": vars(a), "load_average_start": os.getloadavg(), "loops": {}}
    for name in a.loops.split(","):
        print(f"{name} ({a.runs} runs, horizon {a.horizon:g} s):", flush=True)
        obj = GainScaleObjective(ex.system, K0, L0, **risk, **loops[name])
        res = measure(obj, x0, a.repeat, modes)
        with_energy = {
            m: res[f"{m}_passes_cpu"] for m in ("forward", "reverse+energy") if m in modes
        }
        if with_energy:
            cheapest = min(with_energy, key=with_energy.get)
            res["cheapest_with_energy"] = cheapest
            print(
                f"  cheapest with the energy's gradient: {cheapest} "
                f"({with_energy[cheapest]:.2f} forward passes, CPU time)",
                flush=True,
            )
        doc["loops"][name] = res
    doc["load_average_end"] = os.getloadavg()
    print(f"load average {doc['load_average_start']} -> {doc['load_average_end']}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(doc, f, indent=1)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
