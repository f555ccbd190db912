"""``formjax tune``: gradient-based tuning of (c, kappa, p1) for the paper's example."""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from ._scenario import add_scenario_argument, engine_options, system_from_args, write_tuned_scenario

HELP = "tune c, kappa, p1 of Theorem 1 by gradient descent (optax Adam), with held-out check"
DESCRIPTION = (
    "Tune the coupling gain c and Theorem 1's kappa and p1 (optionally kappa1) of the paper's "
    "Section 5 example by Adam on a differentiable loss. Empirical mode: a smooth statistic "
    "of the simulated tail-window maximum of ||e|| over fixed runs, with (K, L) synthesised "
    "by Theorem 1 at --design-gamma (the plant's gamma 0.03 is not certifiable) and the plant "
    "simulated at --gamma. Certified mode: Theorem 1's certified ultimate bound at a "
    "certifiable --gamma; every accepted iterate is re-certified. Writes history.json and "
    "history.parquet, design.json (the tuned design with its certificate), heldout.json "
    "(fresh runs: initial vs tuned vs the published gains), surrogate.json (soft vs hard "
    "tail maximum) and two PNGs."
)


def add_arguments(parser) -> None:
    """Options of ``formjax tune``."""
    parser.add_argument("--steps", type=int, default=10, help="optimiser steps")
    parser.add_argument("--mode", choices=("empirical", "certified"), default="empirical")
    parser.add_argument("--out", default="tune_out", metavar="DIR", help="output directory")
    parser.add_argument(
        "--gamma",
        type=float,
        default=None,
        help="plant gamma (default 0.03 empirical, 0.005 certified)",
    )
    parser.add_argument(
        "--design-gamma",
        type=float,
        default=0.005,
        help="gamma at which (12)-(13) are solved in empirical mode (must be certifiable)",
    )
    parser.add_argument("--a-row2", choices=("zero", "one"), default="zero")
    parser.add_argument("--q-choice", choices=("paper", "lemma", "optimized"), default="paper")
    parser.add_argument("--c", type=float, default=6.0, help="initial c")
    parser.add_argument("--kappa", type=float, default=0.03, help="initial kappa")
    parser.add_argument("--p1", type=float, default=400.0, help="initial p1")
    parser.add_argument("--kappa1", type=float, default=1e-2, help="initial (or fixed) kappa1")
    parser.add_argument(
        "--tune", default="c,kappa,p1", help="comma-separated scalars to tune (c,kappa,p1,kappa1)"
    )
    parser.add_argument(
        "--min-lmi-margin",
        type=float,
        default=0.0,
        help="reject iterates whose LMI (12) or (13) slack is below this (0: certificate only)",
    )
    parser.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (log coords)")
    parser.add_argument("--grad", choices=("forward", "reverse"), default="forward")
    parser.add_argument("--runs", type=int, default=16, help="training runs (empirical)")
    parser.add_argument("--heldout", type=int, default=256, help="held-out runs")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training runs")
    parser.add_argument("--heldout-seed", type=int, default=1, help="seed of the held-out runs")
    parser.add_argument("--eval-runs", type=int, default=16, help="per-step runs (certified)")
    parser.add_argument("--horizon", type=float, default=60.0, help="simulated time (s)")
    parser.add_argument("--tail", type=float, default=20.0, help="tail window (s)")
    parser.add_argument("--temperature", type=float, default=1e-3, help="soft-max T")
    parser.add_argument("--statistic", choices=("mean", "cvar"), default="mean")
    parser.add_argument("--alpha", type=float, default=0.9, help="CVaR level")
    parser.add_argument("--energy-weight", type=float, default=0.0, help="control-energy weight")
    parser.add_argument(
        "--linear", choices=("dense", "sparse"), default="dense", help="engine's linear form"
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    add_scenario_argument(parser)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _write_parquet(path, columns) -> str | None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        return "pyarrow missing"
    cols = {}
    for k, v in columns.items():
        if k == "rejections":
            v = [None if r is None else json.dumps(r) for r in v]
        cols[k] = v
    pq.write_table(pa.table(cols), path)
    return None


def _surrogate(objective, x) -> dict:
    """Soft vs hard tail maximum at x: values, the soft gradient and FD of the hard one."""
    import jax

    from ..tuning import finite_difference_gradient

    _, grad, aux = objective.value_and_grad(x, "forward")
    hard = jax.jit(lambda y: objective.loss_and_aux(y)[1]["hard_bound"])
    fd_hard = finite_difference_gradient(hard, x, rel_step=1e-4)
    return {
        "temperature": objective.temperature,
        "soft": float(aux["soft_bound"]),
        "hard": float(aux["hard_bound"]),
        "relative_gap": float(1 - float(aux["soft_bound"]) / float(aux["hard_bound"])),
        "grad_soft_c_kappa_p1": np.asarray(grad)[:3].tolist(),
        "grad_hard_fd_c_kappa_p1": fd_hard.tolist(),
    }


def run(args) -> int:
    from ..tuning import (
        CertifiedObjective,
        DesignPoint,
        EmpiricalObjective,
        evaluate_designs,
        tune,
    )

    if args.steps < 0:
        raise SystemExit("formjax tune: --steps must be >= 0")
    gamma = args.gamma if args.gamma is not None else (0.03 if args.mode == "empirical" else 0.005)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ex = system_from_args(args, gamma=gamma)
    gamma, system = float(ex.params.gamma), ex.system
    options = engine_options(
        args, ex.options, horizon=args.horizon, tail=args.tail, always={"linear": args.linear}
    )
    t0 = time.perf_counter()
    if args.mode == "empirical":
        obj = EmpiricalObjective(
            system,
            design_gamma=args.design_gamma,
            plant_gamma=gamma,
            runs=args.runs,
            seed=args.seed,
            initial=ex.initial,
            options=options,
            temperature=args.temperature,
            statistic=args.statistic,
            alpha=args.alpha,
            energy_weight=args.energy_weight,
            q=args.q_choice,
        )
    else:
        obj = CertifiedObjective(system, gamma=gamma, q=args.q_choice)
    x0 = DesignPoint(args.c, args.kappa, args.p1, args.kappa1)

    def progress(rec):
        flag = "" if rec.get("accepted", True) else "  (rejected, design kept)"
        print(
            f"step {rec['step']:3d}  loss {rec['loss']:.6g}  c {rec['c']:.5g}  "
            f"kappa {rec['kappa']:.5g}  p1 {rec['p1']:.5g}  kappa1 {rec['kappa1']:.4g}  "
            f"backtracks {rec['backtracks']}  [{time.perf_counter() - t0:.1f} s]{flag}",
            flush=True,
        )

    print(
        f"formjax tune: mode {args.mode}, plant gamma {gamma:g}, design gamma "
        f"{obj.design_gamma:g}, tuning {args.tune}, {args.steps} steps, grad {args.grad}"
    )
    res = tune(
        obj,
        x0,
        steps=args.steps,
        tuned=args.tune,
        learning_rate=args.lr,
        grad_mode=args.grad,
        min_lmi_margin=args.min_lmi_margin,
        eval_runs=args.eval_runs if args.mode == "certified" else 0,
        callback=progress,
    )
    print(f"stopped: {res.stopped}; best loss {min(res.losses):.6g} (initial {res.losses[0]:.6g})")

    surrogate = None
    if args.mode == "empirical":
        surrogate = _surrogate(obj, res.initial.as_array())
        (out / "surrogate.json").write_text(json.dumps(_jsonable(surrogate), indent=2))
        print(
            f"soft tail max (T = {surrogate['temperature']:g}) {surrogate['soft']:.6g} vs hard "
            f"{surrogate['hard']:.6g} ({100 * surrogate['relative_gap']:.2f} % below); "
            f"gradients soft {np.round(surrogate['grad_soft_c_kappa_p1'], 8).tolist()} "
            f"vs hard (FD) {np.round(surrogate['grad_hard_fd_c_kappa_p1'], 8).tolist()}"
        )

    des0 = obj.design(res.initial)
    designs = {
        "initial": des0.params(system, gamma=gamma),
        "tuned": res.best_design.params(system, gamma=gamma),
    }
    designs["published (paper)"] = ex.params
    held = evaluate_designs(
        system,
        designs,
        runs=args.heldout,
        seed=args.heldout_seed,
        initial=ex.initial,
        options=options,
    )
    covers = gamma <= obj.design_gamma * (1 + 1e-12)
    certified = {
        "initial": des0.bound.e_bound if covers else None,
        "tuned": res.best_design.bound.e_bound if covers else None,
    }
    print(f"held-out runs: {held.runs} (seed {held.seed}), ultimate bound over [T - tau, T]:")
    for name in held.names:
        st = held.stats[name]
        print(
            f"  {name:18s} mean {st.get('mean', float('nan')):.6g}  p95 "
            f"{st.get('p95', float('nan')):.6g}  max {st.get('max', float('nan')):.6g}  "
            f"failed {st['failed']}"
        )
    imp = held.improvement("initial", "tuned")
    print(f"tuned vs initial: mean held-out bound {100 * imp:.2f} % lower")
    if covers:
        print(
            f"certified bound (Theorem 1, gamma {obj.design_gamma:g}): initial "
            f"{certified['initial']:.6g} -> tuned {certified['tuned']:.6g}"
        )
    else:
        print(
            f"no certified bound for the plant: gamma {gamma:g} > design gamma "
            f"{obj.design_gamma:g} (Theorem 1 cannot certify gamma {gamma:g})"
        )
    accepted = [h for h in res.history if h.get("accepted", True)]
    all_cert = all(h["certificate_ok"] for h in accepted)
    print(f"every accepted iterate certified at the design gamma: {all_cert} ({len(accepted)})")

    (out / "history.json").write_text(json.dumps(_jsonable(res.to_dict()), indent=2))
    err = _write_parquet(out / "history.parquet", res.columns())
    design = {
        "design": res.best_design.to_dict(),
        "design_point": res.best.to_dict(),
        "design_gamma": obj.design_gamma,
        "plant_gamma": gamma,
        "certificate_covers_plant": covers,
        "note": (
            "certificate and bound hold for the plant"
            if covers
            else "certificate and bound are Theorem 1's at the design gamma; they do not "
            "cover the simulated plant, whose gamma is larger"
        ),
    }
    (out / "design.json").write_text(json.dumps(_jsonable(design), indent=2))
    write_tuned_scenario(args, ex, res.best_design, out / "scenario.toml")
    summary = {
        "heldout": held.to_dict(),
        "improvement_mean": imp,
        "improvement_p95": held.improvement("initial", "tuned", "p95"),
        "certified_bound": certified,
        "all_accepted_iterates_certified": all_cert,
        "wall_time_s": time.perf_counter() - t0,
    }
    (out / "heldout.json").write_text(json.dumps(_jsonable(summary), indent=2))
    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from ..plotting.tuning import plot_bound_comparison, plot_tuning_history

        fig = plot_tuning_history(res)
        fig.savefig(out / "tuning_history.png", dpi=120)
        plt.close(fig)
        fig = plot_bound_comparison(held, certified=certified if covers else None)
        fig.savefig(out / "bound_before_after.png", dpi=120)
        plt.close(fig)
    files = sorted(p.name for p in out.iterdir())
    print(f"wrote {out}/: {', '.join(files)}" + (f" (parquet: {err})" if err else ""))
    return 0
