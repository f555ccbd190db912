"""Robust vs nominal tuning on the paper's example under link failures (float64, CPU).

Usage::

    python benchmarks/robust_tuning.py [--case links|random-topology|topology] [--runs 512]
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
(N = 6 followers, mean in-degree 2; the example's ring formation with 6 followers);
``topology``: that random digraph per run without link failures (each run a fixed loop of
its own: the static engine's per-run graphs on the exponential kernel, in training and
held out).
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
from formjax.statistics import paired_bootstrap_cvar_difference  # noqa: E402
from formjax.tuning import GainScaleObjective, evaluate_designs, tune_gains  # noqa: E402


def _problem(case: str):
    if case == "links":
        ex = paper_example()
        initial = ex.initial
    elif case in ("random-topology", "topology"):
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
        raise SystemExit(f"--case must be 'links', 'random-topology' or 'topology', got {case!r}")
    unc = None if case == "topology" else Uncertainty(failure_rate=0.2, recovery_rate=1.0)
    return ex, initial, unc


def _timed(fn, repeat=2):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return out, best


def _threshold(system, pub, initial, unc, options, alpha):
    """The exceedance threshold: the published gains' p95 on 256 runs of seed 7."""
    pre = evaluate_designs(
        system,
        {"published": pub},
        runs=256,
        seed=7,
        initial=initial,
        uncertainty=unc,
        options=options,
        alpha=alpha,
    )
    return pre.stats["published"]["p95"]


def _evaluate(a, system, pub, initial, unc, options, K0, L0) -> int:
    """Held-out phase for some designs: one JSON per design with its per-run bounds.

    Every design sees the same runs (seed 1); the step is the smaller of the published
    gains' and the design's RK4-stable steps (recorded), so designs evaluated in separate
    processes are compared on identical realisations.
    """
    from formjax.uncertainty import resolve_options

    tuned = {}
    for path in filter(None, a.from_.split(",")):
        with open(path) as f:
            d = json.load(f)
        tuned.update(d.get("designs", {}))
        for name, t in d.get("tuning", {}).items():
            if name in tuned or not t.get("history"):
                continue
            # a tuning still running (or cut off): its lowest-loss iterate so far
            acc = [h for h in t["history"] if h.get("accepted", True)]
            h = min(acc, key=lambda r: r["loss"])
            tuned[name] = {
                "c": h["c"],
                "observer_scale": h["observer_scale"],
                "partial": f"best of steps 0..{acc[-1]['step']} (of {d['args']['steps']})",
            }
            print(f"{name}: tuning unfinished in {path}: {tuned[name]}", flush=True)
    free = dataclasses.replace(options, integrator="rk4", step="stability", check_dt=False)

    def dt_of(p):
        if unc is None:  # the study's step choice (the exponential kernel's step)
            return options.resolve(system, p, initial=initial).dt
        return resolve_options(free, system, p, unc, initial=initial).dt

    threshold = _threshold(system, pub, initial, unc, options, a.alpha)
    for name in a.evaluate.split(","):
        if name == "published":
            p = pub
        elif name in tuned:
            b = tuned[name]
            p = system.make_params(b["c"], K0, b["observer_scale"] * L0, gamma=pub.gamma)
        else:
            raise SystemExit(f"--evaluate {name!r}: not 'published' and not found in --from")
        dt = min(dt_of(pub), dt_of(p))
        t0 = time.perf_counter()
        held = evaluate_designs(
            system,
            {name: p},
            runs=a.heldout,
            seed=1,
            initial=initial,
            uncertainty=unc,
            options=dataclasses.replace(options, dt=dt),
            alpha=a.alpha,
            threshold=threshold,
        )
        doc = {
            "case": a.case,
            "design": name,
            "gains": {"c": float(pub.c), "observer_scale": 1.0} if name == "published" else b,
            "args": vars(a),
            "heldout": held.to_dict(),
            "ultimate_bound": held.ultimate_bound[name].tolist(),
            "heldout_s": time.perf_counter() - t0,
            "load_average": os.getloadavg(),
        }
        os.makedirs(a.out, exist_ok=True)
        path = os.path.join(a.out, f"robust_tuning_{a.case}{a.suffix}_heldout_{name}.json")
        with open(path, "w") as f:
            json.dump(doc, f, indent=1, default=float)
        s = held.stats[name]
        print(
            f"{name}: CVaR_{a.alpha:g} {s['cvar']:.5g} [{s['cvar_lo']:.5g}, {s['cvar_hi']:.5g}]"
            f"  energy {s['control_energy']:.5g}  failed {s['failed']}  ({doc['heldout_s']:.0f} s)"
            f"  wrote {path}",
            flush=True,
        )
    return 0


def _verdict_and_table(st, names, alpha, threshold, bounds=None):
    """The verdict and the table; with ``bounds`` (design -> per-run bounds on the same
    runs) also the paired-bootstrap interval of each CVaR difference to the robust design."""
    rob = st["robust-tuned"]
    verdict = {
        "robust_interval_below_published": rob["cvar_hi"] < st["published"]["cvar_lo"],
        "robust_interval_below_nominal_tuned": rob["cvar_hi"] < st["nominal-tuned"]["cvar_lo"],
        "robust_energy_at_most_published": rob["control_energy"]
        <= st["published"]["control_energy"],
    }
    for other in ("published", "nominal-tuned"):
        o = st[other]
        verdict[f"cvar_intervals_overlap_robust_{other}"] = not (
            rob["cvar_hi"] < o["cvar_lo"] or o["cvar_hi"] < rob["cvar_lo"]
        )
    lines = [
        f"| design | CVaR_{alpha:g} [95 % CI] | mean | energy [95 % CI] | "
        f"P(b > {threshold:.4g}) [CP 95 %] | failed |",
        "|---|---|---|---|---|---|",
    ]
    for name in names:
        s = st[name]
        lines.append(
            f"| {name} | {s['cvar']:.5g} [{s['cvar_lo']:.5g}, {s['cvar_hi']:.5g}] | "
            f"{s['mean']:.5g} | {s['control_energy']:.5g} [{s['control_energy_lo']:.5g}, "
            f"{s['control_energy_hi']:.5g}] | {s['exceedance']:.4g} [{s['exceedance_lo']:.4g}, "
            f"{s['exceedance_hi']:.4g}] | {s['failed']} |"
        )
    if bounds is not None:
        lines.append("")
        lines.append(f"| paired difference (same runs) | CVaR_{alpha:g} [95 % CI] |")
        lines.append("|---|---|")
        for other in ("published", "nominal-tuned"):
            r, o = np.asarray(bounds["robust-tuned"]), np.asarray(bounds[other])
            both = np.isfinite(r) & np.isfinite(o)
            d = paired_bootstrap_cvar_difference(o[both], r[both], alpha, seed=0)
            verdict[f"paired_cvar_difference_robust_minus_{other}"] = list(d)
            verdict[f"robust_below_{other}_paired"] = d[2] < 0
            lines.append(f"| robust-tuned - {other} | {d[0]:.5g} [{d[1]:.5g}, {d[2]:.5g}] |")
    return verdict, "\n".join(lines)


def _merge(a, system) -> int:
    """The comparison from per-design held-out files: table, verdict, JSON and figure."""
    from formjax.tuning import HeldOutResult

    parts = []
    for path in a.merge.split(","):
        with open(path) as f:
            parts.append(json.load(f))
    names = [p["design"] for p in parts]
    h0 = parts[0]["heldout"]
    if any(p["heldout"]["runs"] != h0["runs"] or p["heldout"]["seed"] != h0["seed"] for p in parts):
        raise SystemExit("--merge: the held-out files differ in runs or seed")
    st = {p["design"]: p["heldout"]["stats"][p["design"]] for p in parts}
    held = HeldOutResult(
        names=names,
        ultimate_bound={p["design"]: np.asarray(p["ultimate_bound"], float) for p in parts},
        failed={n: st[n]["failed"] for n in names},
        stats=st,
        runs=h0["runs"],
        seed=h0["seed"],
        dt=min(p["heldout"]["dt"] for p in parts),
        horizon=h0["horizon"],
        tail=h0["tail"],
        plant_gamma=h0["plant_gamma"],
    )
    threshold = st[names[0]]["threshold"]
    verdict, table = _verdict_and_table(st, names, a.alpha, threshold, held.ultimate_bound)
    print(table)
    print(json.dumps(verdict))
    stem = os.path.join(a.out, f"robust_tuning_{a.case}{a.suffix}_comparison")
    doc = {
        "case": a.case,
        "designs": {p["design"]: p["gains"] for p in parts},
        "dt": {p["design"]: p["heldout"]["dt"] for p in parts},
        "heldout_s": {p["design"]: p["heldout_s"] for p in parts},
        "heldout": {"names": names, "stats": st, "runs": h0["runs"], "seed": h0["seed"]},
        "verdict": verdict,
        "table": table,
    }
    with open(stem + ".json", "w") as f:
        json.dump(doc, f, indent=1, default=float)
    import matplotlib

    matplotlib.use("Agg")
    from formjax.plotting.tuning import plot_risk_comparison

    plot_risk_comparison(held).savefig(stem + ".png", dpi=110)
    print(f"wrote {stem}.json, {stem}.png")
    return 0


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
    ap.add_argument("--cost", action="store_true", help="also time one loss and one gradient")
    ap.add_argument("--suffix", default="", help="appended to the output file names")
    ap.add_argument(
        "--designs",
        default="robust-tuned,nominal-tuned",
        help="which designs to tune (a subset splits the work over processes)",
    )
    ap.add_argument(
        "--evaluate",
        default=None,
        help="held-out phase only: comma-separated designs (published, robust-tuned, "
        "nominal-tuned) evaluated on the --heldout runs, the tuned ones read from --from",
    )
    ap.add_argument("--from", dest="from_", default="", help="tuning JSON files (comma-separated)")
    ap.add_argument(
        "--merge", default=None, help="comma-separated held-out JSON files: table, verdict, figure"
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "local" / "robust_tuning"))
    a = ap.parse_args(argv)
    ex, initial, unc = _problem(a.case)
    system, pub = ex.system, ex.params
    options = EngineOptions(horizon=a.horizon, tail=a.tail)
    risk = dict(statistic="cvar", alpha=a.alpha, runs=a.runs, seed=0, options=options)
    K0, L0 = np.asarray(pub.K), np.asarray(pub.observer_gain)
    x0 = np.array([float(pub.c), 1.0])
    t_all = time.perf_counter()
    if a.merge:
        return _merge(a, system)
    if a.evaluate:
        return _evaluate(a, system, pub, initial, unc, options, K0, L0)

    # nominal: the system's own graph, no link failures (for random-topology its ring)
    studies = {
        "robust-tuned": dict(initial=initial, uncertainty=unc),
        "nominal-tuned": dict(initial=InitialConditions()),
    }
    wanted = a.designs.split(",")
    if not wanted or any(w not in studies for w in wanted):
        raise SystemExit(
            f"--designs must name robust-tuned and/or nominal-tuned, got {a.designs!r}"
        )
    studies = {k: v for k, v in studies.items() if k in wanted}
    os.makedirs(a.out, exist_ok=True)
    stem = os.path.join(a.out, f"robust_tuning_{a.case}{a.suffix}")
    doc = {
        "case": a.case,
        "args": vars(a),
        "uncertainty": None if unc is None else unc.to_dict(),
        "random_graphs": repr(getattr(initial, "graphs", None)),
        "status": "started",
        "load_average_start": os.getloadavg(),
        "timing": {},
        "tuning": {},
    }

    def save():
        doc["wall_time_s"] = time.perf_counter() - t_all
        with open(stem + ".json.tmp", "w") as f:
            json.dump(doc, f, indent=1, default=float)
        os.replace(stem + ".json.tmp", stem + ".json")

    save()
    results, timing = {}, doc["timing"]
    for name, study in studies.items():
        probe = GainScaleObjective(system, K0, L0, **risk, **study)
        e0 = float(probe.value_and_grad(x0)[2]["control_energy"])  # published gains' energy
        obj = GainScaleObjective(system, K0, L0, effort_budget=e0 * (1 + 1e-12), **risk, **study)
        obj.ensure_dt(obj.params(x0))
        t0 = time.perf_counter()
        timing[name] = {"energy_budget": e0, "dt": obj.dt}
        if a.cost:
            loss_fn = jax.jit(lambda x, o=obj: o.loss_and_aux(x)[0])
            _, t_loss = _timed(lambda f=loss_fn: f(x0))  # best of two: the second is compiled
            _, t_fwd = _timed(lambda o=obj: o.value_and_grad(x0, "forward")[1])
            timing[name].update(
                loss_s=t_loss,
                value_and_grad_forward_s=t_fwd,
                gradient_cost_forward_passes=t_fwd / t_loss,
            )
        history = []
        doc["tuning"][name] = {"history": history}

        def bar(rec, name=name, history=history):
            history.append(rec)
            k = rec["step"]
            done = k / a.steps if a.steps else 1.0
            width = 30
            fill = "#" * round(width * done)
            per = rec["time_s"] / k if k else float("nan")
            eta = per * (a.steps - k) if k else float("nan")
            print(
                f"[{name}] |{fill:<{width}}| step {k:2d}/{a.steps}  loss {rec['loss']:.6g}  "
                f"c {rec['c']:.5g}  s {rec['observer_scale']:.5g}  "
                f"energy {rec['control_energy']:.6g}  {rec['time_s']:.0f} s  ETA {eta:.0f} s  "
                f"load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
            doc["status"] = f"tuning {name}: step {k}/{a.steps}"
            save()

        res = tune_gains(obj, x0, steps=a.steps, learning_rate=a.lr, certify_every=0, callback=bar)
        step_times = [h["time_s"] for h in res["history"]]
        per_step = np.diff(step_times).tolist()
        timing[name].update(
            tuning_s=time.perf_counter() - t0,
            seconds_per_step=float(np.mean(per_step)) if per_step else None,
            load_average_end=os.getloadavg(),
        )
        results[name] = res
        doc["tuning"][name] = {k: v for k, v in res.items() if k != "best_certificate"}
        doc["status"] = f"tuned {name}"
        save()
        print(f"[{name}] {res['stopped']}; best {res['best']}; certified {res['best_certified']}")

    doc["designs"] = {n: results[n]["best"] for n in results}
    if a.heldout == 0 or len(results) < 2:
        doc["status"] = "tuned (no held-out phase in this process)"
        save()
        return 0
    designs = {"published": pub}
    for name, res in results.items():
        b = res["best"]
        designs[name] = system.make_params(b["c"], K0, b["observer_scale"] * L0, gamma=pub.gamma)
    doc["status"] = f"held-out evaluation: {a.heldout} runs x {len(designs)} designs"
    save()
    print(doc["status"], flush=True)
    t_held = time.perf_counter()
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
    timing["heldout_s"] = time.perf_counter() - t_held
    verdict, table = _verdict_and_table(
        held.stats, held.names, a.alpha, threshold, held.ultimate_bound
    )
    print(table)
    print(json.dumps(verdict))
    doc.update(heldout=held.to_dict(), verdict=verdict, table=table, status="done")
    doc["load_average_end"] = os.getloadavg()
    save()
    import matplotlib

    matplotlib.use("Agg")
    from formjax.plotting.tuning import plot_risk_comparison

    fig = plot_risk_comparison(held)
    fig.savefig(stem + ".png", dpi=110)
    path = stem + ".json"
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
