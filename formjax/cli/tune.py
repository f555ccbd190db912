"""``formjax tune``: gradient-based tuning of (c, kappa, p1) for the paper's example."""

from __future__ import annotations

import os
import time

import numpy as np

from . import _args, _robust
from ._files import save_figure
from ._progress import StepProgress, announce_compile
from ._scenario import engine_options, system_from_args, write_tuned_scenario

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


DESIGN_NAMES = ("c", "kappa", "p1", "kappa1")
MAX_LR = 10.0  # formjax.tuning.MAX_LEARNING_RATE (this module imports no JAX before run)


def check(args) -> None:
    """Checks that involve several options (pure Python, before any computation)."""
    names = [t.strip() for t in args.tune.split(",") if t.strip()]
    _args.require(
        bool(names) and set(names) <= set(DESIGN_NAMES) and len(set(names)) == len(names),
        "--tune",
        f"must list distinct names from {', '.join(DESIGN_NAMES)}, got {args.tune!r}",
    )
    _args.check_window(args, grid=True)
    _args.require(
        args.lr <= MAX_LR,
        "--lr",
        f"must be in (0, {MAX_LR:g}], got {args.lr:g} (a step moves the log of each tuned "
        f"scalar by about --lr, a factor up to e^{args.lr:g}; 0.1 is about 10 % per step)",
    )
    statistic = args.objective or args.statistic
    _args.require(
        statistic != "exceedance" or args.threshold is not None,
        "--threshold",
        "is required with --objective exceedance (a bound >= 0 in units of ||e||)",
    )


def _record_line(t0):
    def fmt(rec) -> str:
        flag = "" if rec.get("accepted", True) else "  (rejected, design kept)"
        return (
            f"step {rec['step']:3d}  loss {rec['loss']:.6g}  c {rec['c']:.5g}  "
            f"kappa {rec['kappa']:.5g}  p1 {rec['p1']:.5g}  kappa1 {rec['kappa1']:.4g}  "
            f"backtracks {rec['backtracks']}  [{time.perf_counter() - t0:.1f} s]{flag}"
        )

    return fmt


def run(args) -> int:
    """Tune, check on held-out runs, then write every output file (nothing on failure)."""
    _robust.precheck(args)  # a saturated [uncertainty]: refused before JAX is imported
    from .._io import write_json, write_parquet
    from ..tuning import (
        CertifiedObjective,
        DesignPoint,
        EmpiricalObjective,
        evaluate_designs,
        surrogate_check,
        tune,
    )

    gamma = args.gamma if args.gamma is not None else (0.03 if args.mode == "empirical" else 0.005)
    ex = system_from_args(args, gamma=gamma)
    robust = _robust.applies(ex)  # [uncertainty] / random topology: sampled in the loss
    if robust:
        _robust.check(args, ex)  # refusals that need the file, before anything is computed
    gamma, system = float(ex.params.gamma), ex.system
    if args.mode == "certified" and args.certificate == "s-procedure":
        return _run_sprocedure(args, ex, gamma)
    options = engine_options(args, ex.options, horizon=args.horizon, tail=args.tail)
    design_gamma = args.design_gamma if args.mode == "empirical" else gamma
    start = _start_point(args, system, design_gamma)
    t0 = time.perf_counter()
    if robust:
        return _robust.run(
            args,
            ex,
            options,
            lambda: None if args.quiet else StepProgress(args.steps, _record_line(t0)),
        )
    if args.mode == "empirical":
        obj = EmpiricalObjective(
            system,
            design_gamma=args.design_gamma,
            plant_gamma=gamma,
            initial=ex.initial,
            options=options,
            q=args.q_choice,
            **_args.pick(args, "runs", "seed", "temperature"),
            **_robust.risk_settings(args),
        )
    else:
        obj = CertifiedObjective(system, gamma=gamma, q=args.q_choice)
    x0 = DesignPoint(args.c, args.kappa, args.p1, args.kappa1)

    print(
        f"formjax tune: mode {args.mode}, plant gamma {gamma:g}, design gamma "
        f"{obj.design_gamma:g}, tuning {args.tune}, {args.steps} steps, grad {args.grad}",
        flush=True,
    )
    print(f"start: {start}", flush=True)
    settings = {"tuned": args.tune, "learning_rate": args.lr, "grad_mode": args.grad}
    settings.update(_args.pick(args, "steps", "min_lmi_margin"))
    settings["eval_runs"] = args.eval_runs if args.mode == "certified" else 0
    announce_compile("the loss and its gradient", enabled=not args.quiet)
    progress = None if args.quiet else StepProgress(args.steps, _record_line(t0))
    try:
        res = tune(obj, x0, callback=progress, **settings)
    finally:
        if progress is not None:
            progress.close()
    print(f"stopped: {res.stopped}; best loss {min(res.losses):.6g} (initial {res.losses[0]:.6g})")

    files: dict[str, object] = {}
    if args.mode == "empirical":
        surrogate = surrogate_check(obj, res.initial.as_array())
        files["surrogate.json"] = surrogate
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
        "published (paper)": ex.params,
    }
    held = evaluate_designs(
        system,
        designs,
        runs=args.heldout,
        seed=args.heldout_seed,
        initial=ex.initial,
        options=options,
        devices=1,  # the CLI's one device, as montecarlo's default --devices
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

    files["history.json"] = res.to_dict()
    files["design.json"] = {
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
    files["heldout.json"] = {
        "heldout": held.to_dict(),
        "improvement_mean": imp,
        "improvement_p95": held.improvement("initial", "tuned", "p95"),
        "certified_bound": certified,
        "all_accepted_iterates_certified": all_cert,
        "wall_time_s": time.perf_counter() - t0,
    }
    figures = {}
    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        from ..plotting.tuning import plot_bound_comparison, plot_tuning_history

        figures["tuning_history.png"] = plot_tuning_history(res)
        figures["bound_before_after.png"] = plot_bound_comparison(
            held, certified=certified if covers else None
        )

    # every result exists in memory before the first file is written
    os.makedirs(args.out, exist_ok=True)
    for name, doc in files.items():
        write_json(os.path.join(args.out, name), doc)
    write_parquet(os.path.join(args.out, "history.parquet"), _history_columns(res.columns()))
    for name, fig in figures.items():
        save_figure(fig, os.path.join(args.out, name), dpi=120)
    write_tuned_scenario(args, ex, res.best_design, os.path.join(args.out, "scenario.toml"))
    names = sorted([*files, "history.parquet", *figures, "scenario.toml"])
    print(f"wrote {args.out}/: {', '.join(names)}")
    return 0


def _start_point(args, system, design_gamma) -> str:
    """The initial (c, kappa, p1, kappa1): the given point when Theorem 1 certifies it,
    else (unless kappa/p1/kappa1 were set) the best certified design at c (its exact
    scalars, in ``args``). Returns which, in words; raises ArgError when neither exists."""
    from .._errors import InfeasibleLMIError
    from ..synthesis import best_design, synthesize

    def point():
        return (
            f"c = {args.c:g}, kappa = {args.kappa:.6g}, p1 = {args.p1:.6g}, "
            f"kappa1 = {args.kappa1:.6g}"
        )

    opt = "--design-gamma" if args.mode == "empirical" else "--gamma"
    raised = _raise_c(args, system)
    try:  # Theorem 1 in NumPy at x0 (about a second), before anything is compiled or written
        synthesize(system, gamma=design_gamma, q=args.q_choice, **_args.pick(args, *DESIGN_NAMES))
        return (
            f"{raised}the given point {point()} (certified by Theorem 1 at gamma {design_gamma:g})"
        )
    except InfeasibleLMIError as err:
        first = str(err).splitlines()[0]
        fixed = [n for n in ("kappa", "p1", "kappa1") if _args.given(args, n)]
        if fixed:
            raise _args.ArgError(
                f"--{fixed[0]}",
                f"Theorem 1 has no certified design at gamma = {design_gamma:g} and the "
                f"initial point {point()}: {first}",
            ) from None
    try:
        best = best_design(system, c=args.c, gamma=design_gamma, q=args.q_choice)
    except InfeasibleLMIError as err:
        raise _args.ArgError(
            opt,
            f"Theorem 1 has no certified design at gamma = {design_gamma:g}, c = {args.c:g} "
            f"(neither at the initial point nor at its best design): "
            f"{str(err).splitlines()[0]}",
        ) from None
    sc = best.scalars
    args.kappa, args.p1, args.kappa1 = float(sc.kappa), float(sc.p1), float(sc.kappa1)
    return (
        f"{raised}Theorem 1's best certified design at gamma {design_gamma:g} (the default "
        f"point has none), {point()}, certified bound {best.bound.e_bound:.6g}"
    )


# the start's c when the file's (or the default) is below Lemma 1's c_min: this factor
# above it (Theorem 1 needs c >= c_min, and the tuning coordinate is log(c - c_min))
C_MIN_FACTOR = 1.1


def _raise_c(args, system) -> str:
    """Lemma 1 for the start's c: a typed --c below c_min is an error; a c from the
    scenario file (or the default) below it is raised to C_MIN_FACTOR c_min. Returns
    the words saying so ("" when c is kept)."""
    from ..graph import lemma1, optimized_q

    q = args.q_choice
    lem = optimized_q(system.L1) if q == "optimized" else lemma1(system.L1, q)
    if args.c > lem.c_min:
        return ""
    if _args.given(args, "c"):
        raise _args.ArgError(
            "--c",
            f"must exceed Lemma 1's bound c_min = 2 q_max/p0 = {lem.c_min:.5g} (Q {q!r}) for "
            f"Theorem 1's proof, got {args.c:g}",
        )
    old, args.c = args.c, float(C_MIN_FACTOR * lem.c_min)
    return (
        f"c raised from {old:g} (below Lemma 1's c_min = {lem.c_min:.5g} for Q {q!r}) to "
        f"{C_MIN_FACTOR:g} c_min = {args.c:.6g}; from there "
    )


def _run_sprocedure(args, ex, gamma) -> int:
    """``tune --mode certified --certificate s-procedure``: the S-procedure design."""
    from .._io import write_json
    from ..certificates import gains_certificate
    from ..design import design
    from ..engine import EngineOptions
    from ..tuning import evaluate_designs, tune_sprocedure

    start, which = ex.params, "the scenario's gains" if ex.scenario else "the published gains"
    if not gains_certificate(ex.system, start.c, start.K, start.observer_gain, gamma=gamma).ok:
        walk = design(ex.system, "s-procedure", gamma=gamma, start=(
            float(start.c), start.K, start.observer_gain), iterations=0)  # fmt: skip
        print(walk.details.summary())
        if not walk.details.reached:
            raise _args.ArgError(
                "--gamma",
                f"no S-procedure certificate at gamma = {gamma:g} from {which}: the largest "
                f"gamma certified by continuation is {walk.gamma:.5g}",
            )
        start = walk.params(ex.system)
        which = f"the design by continuation from {which} (certified at gamma {gamma:g})"
    print(f"start: {which}")
    res = tune_sprocedure(ex.system, start, gamma=gamma, iterations=args.steps)
    for h in res.history:
        bound = "n/a" if h["e_bound"] is None else f"{h['e_bound']:.6g}"
        print(f"iteration {h['iteration']:3d}  certified bound {bound}  accepted {h['accepted']}")
    print(
        f"S-procedure design at gamma {gamma:g}: certified limsup ||e|| "
        f"{res.initial_bound:.6g} (start) -> {res.e_bound:.6g}"
    )
    designs = {"published (paper)": ex.params, "s-procedure": res.params(ex.system, gamma=gamma)}
    held = evaluate_designs(
        ex.system,
        designs,
        runs=args.heldout,
        seed=args.heldout_seed,
        initial=ex.initial,
        options=EngineOptions(horizon=args.horizon, tail=args.tail),
        devices=1,  # the CLI's one device, as montecarlo's default --devices
    )
    for name in held.names:
        st = held.stats[name]
        print(f"  {name:18s} held-out max tail ||e|| {st.get('max', float('nan')):.6g}")
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "design.json"), res.to_dict())
    write_json(os.path.join(args.out, "heldout.json"), held.to_dict())
    print(f"wrote {args.out}/: design.json, heldout.json")
    return 0


def _history_columns(columns: dict) -> dict:
    """History columns for Parquet: lists and dicts (rejections) as JSON text."""
    from .._io import dumps_json

    out = {}
    for k, v in columns.items():
        if any(isinstance(x, list | dict) for x in v):
            v = [None if x is None else dumps_json(x, indent=None).strip() for x in v]
        out[k] = v
    return out
