"""Robust vs nominal tuning on the paper's example under link failures (float64, CPU).

Usage::

    python benchmarks/robust_tuning.py [--case links|random-topology] [--runs 512]
        [--steps 30] [--heldout 4000] [--horizon 60] [--tail 20] [--out DIR]

The gain-scale path (:class:`formjax.tuning.GainScaleObjective`): ``u = c K0 z`` and the
observer gain ``s L0`` with (K0, L0) the published gains, (c, s) tuned by Adam from (6, 1)
on the smooth CVaR_alpha of the soft tail maximum over ``--runs`` runs (common random
numbers), subject to the mean training control energy staying at or below the published
gains' (``effort_budget``). Twice: on the uncertain runs (robust) and on the nominal loop
(nominal). Then the published, nominal-tuned and robust-tuned gains on the same
``--heldout`` fresh uncertain runs: CVaR_alpha with 95 % bootstrap intervals, mean control
energy with its interval, exceedance of a threshold (the published gains' held-out p95)
with Clopper-Pearson intervals, and whether the robust interval lies below both others.

Cases: ``links``: link failures at 0.2/s, recovery 1.0/s, on the paper's graph;
``random-topology``: the same link model on a random Erdos-Renyi digraph per run
(N = 6 followers, mean in-degree 2; the example's ring formation with 6 followers).
Also measured: seconds per tuning step, and the cost of one gradient in forward passes
(forward mode, 2 tangents, and reverse mode, against the loss alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a source checkout without installing
    sys.path.insert(0, str(ROOT))

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from formjax import InitialConditions, RandomDigraph, Uncertainty, paper_example  # noqa: E402
from formjax.dynamics import FormationSystem  # noqa: E402
from formjax.engine import EngineOptions  # noqa: E402
from formjax.examples import paper_formation  # noqa: E402
from formjax.graph import Graph  # noqa: E402
from formjax.tuning import GainScaleObjective, evaluate_designs, tune_gains  # noqa: E402


def _problem(case: str):
    if case == "links":
        ex = paper_example()
        initial = ex.initial
    elif case == "random-topology":
        # the example's agents and gains on 6 followers; nominal graph: a ring fed by the
        # leader at followers 1 and 4 (in-degree 2 at those, 1 elsewhere)
        base = paper_example()
        adj = np.zeros((7, 7))
        for i in range(1, 7):
            adj[i, 6 if i == 1 else i - 1] = 1.0
        adj[1, 0] = adj[4, 0] = 1.0
        system = FormationSystem(base.system.model, Graph(adj), paper_formation(6))
        params = system.make_params(float(base.params.c), base.params.K, base.params.observer_gain)
        ex = base._replace(system=system, params=params) if hasattr(base, "_replace") else None
        ex = dataclasses.replace(base, system=system, params=params) if ex is None else ex
        initial = InitialConditions(graphs=RandomDigraph(6, mean_in_degree=2.0))
    else:
        raise SystemExit(f"--case must be 'links' or 'random-topology', got {case!r}")
    return ex, initial, Uncertainty(failure_rate=0.2, recovery_rate=1.0)


def _timed(fn, repeat=2):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return out, best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="links")
    ap.add_argument("--runs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--heldout", type=int, default=4000)
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--tail", type=float, default=20.0)
    ap.add_argument("--alpha", type=float, default=0.95)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--reverse", action="store_true", help="also time reverse mode")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "local" / "robust_tuning"))
    a = ap.parse_args(argv)
    ex, initial, unc = _problem(a.case)
    system, pub = ex.system, ex.params
    options = EngineOptions(horizon=a.horizon, tail=a.tail)
    risk = dict(statistic="cvar", alpha=a.alpha, runs=a.runs, seed=0, options=options)
    K0, L0 = np.asarray(pub.K), np.asarray(pub.observer_gain)
    x0 = np.array([float(pub.c), 1.0])
    t_all = time.perf_counter()

    # nominal: the system's own graph, no link failures (for random-topology its ring)
    studies = {
        "robust-tuned": dict(initial=initial, uncertainty=unc),
        "nominal-tuned": dict(initial=InitialConditions()),
    }
    results, timing = {}, {}
    for name, study in studies.items():
        probe = GainScaleObjective(system, K0, L0, **risk, **study)
        e0 = float(probe.value_and_grad(x0)[2]["control_energy"])  # published gains' energy
        obj = GainScaleObjective(system, K0, L0, effort_budget=e0 * (1 + 1e-12), **risk, **study)
        obj.ensure_dt(obj.params(x0))
        t0 = time.perf_counter()
        loss_fn = jax.jit(lambda x, o=obj: o.loss_and_aux(x)[0])
        _, t_loss = _timed(lambda f=loss_fn: f(x0))  # best of two: the second is compiled
        _, t_fwd = _timed(lambda o=obj: o.value_and_grad(x0, "forward")[1])
        t_rev = None
        if a.reverse:
            _, t_rev = _timed(lambda o=obj: o.value_and_grad(x0, "reverse")[1])
        step_times = []

        def bar(rec, name=name, step_times=step_times):
            step_times.append(rec["time_s"])
            print(
                f"[{name}] step {rec['step']:3d}  loss {rec['loss']:.6g}  c {rec['c']:.5g}  "
                f"s {rec['observer_scale']:.5g}  energy {rec['control_energy']:.6g}  "
                f"[{rec['time_s']:.1f} s]",
                flush=True,
            )

        res = tune_gains(obj, x0, steps=a.steps, learning_rate=a.lr, certify_every=0, callback=bar)
        per_step = np.diff(step_times).tolist()
        timing[name] = {
            "loss_s": t_loss,
            "value_and_grad_forward_s": t_fwd,
            "gradient_cost_forward_passes": t_fwd / t_loss,
            "value_and_grad_reverse_s": t_rev,
            "gradient_cost_reverse_passes": None if t_rev is None else t_rev / t_loss,
            "tuning_s": time.perf_counter() - t0,
            "seconds_per_step": float(np.mean(per_step)) if per_step else None,
            "energy_budget": e0,
        }
        results[name] = res
        print(f"[{name}] {res['stopped']}; best {res['best']}; certified {res['best_certified']}")

    designs = {"published": pub}
    for name, res in results.items():
        b = res["best"]
        designs[name] = system.make_params(b["c"], K0, b["observer_scale"] * L0, gamma=pub.gamma)
    pre = evaluate_designs(
        system,
        {"published": pub},
        runs=min(256, a.heldout),
        seed=7,
        initial=initial,
        uncertainty=unc,
        options=options,
        alpha=a.alpha,
    )
    threshold = pre.stats["published"]["p95"]
    held = evaluate_designs(
        system,
        designs,
        runs=a.heldout,
        seed=1,
        initial=initial,
        uncertainty=unc,
        options=options,
        alpha=a.alpha,
        threshold=threshold,
    )
    st = held.stats
    rob = st["robust-tuned"]
    verdict = {
        "robust_interval_below_published": rob["cvar_hi"] < st["published"]["cvar_lo"],
        "robust_interval_below_nominal_tuned": rob["cvar_hi"] < st["nominal-tuned"]["cvar_lo"],
        "robust_energy_at_most_published": rob["control_energy"]
        <= st["published"]["control_energy"],
    }
    lines = [
        f"| design | CVaR_{a.alpha:g} [95 % CI] | mean | energy [95 % CI] | "
        f"P(b > {threshold:.4g}) [CP 95 %] | failed |",
        "|---|---|---|---|---|---|",
    ]
    for name in held.names:
        s = st[name]
        lines.append(
            f"| {name} | {s['cvar']:.5g} [{s['cvar_lo']:.5g}, {s['cvar_hi']:.5g}] | "
            f"{s['mean']:.5g} | {s['control_energy']:.5g} [{s['control_energy_lo']:.5g}, "
            f"{s['control_energy_hi']:.5g}] | {s['exceedance']:.4g} [{s['exceedance_lo']:.4g}, "
            f"{s['exceedance_hi']:.4g}] | {s['failed']} |"
        )
    table = "\n".join(lines)
    print(table)
    print(json.dumps(verdict))
    doc = {
        "case": a.case,
        "args": vars(a),
        "uncertainty": unc.to_dict(),
        "random_graphs": repr(getattr(initial, "graphs", None)),
        "heldout": held.to_dict(),
        "verdict": verdict,
        "timing": timing,
        "tuning": {
            n: {k: v for k, v in r.items() if k != "best_certificate"} for n, r in results.items()
        },
        "wall_time_s": time.perf_counter() - t_all,
        "table": table,
    }
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, f"robust_tuning_{a.case}.json")
    with open(path, "w") as f:
        json.dump(doc, f, indent=1, default=float)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
