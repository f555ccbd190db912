"""``formjax synthesize``: Theorem 1 (or another design method) with its proof."""

from __future__ import annotations

import time

import numpy as np

from . import _args
from ._scenario import note_ignored_tables, system_from_args

HELP = "Theorem 1 gain synthesis (LMIs (12)-(13), Clarabel) with certificates and bounds"
DESCRIPTION = (
    "Solve the LMIs (12)-(13) of Theorem 1 for the paper's Section 5 example (or --scenario) "
    "and report the "
    "gains with an independent certificate and the certified ultimate bound. Without "
    "--kappa/--p1 it reports Lemma 1 for the three Q choices, the largest gamma Theorem 1 "
    "can certify, the best certified design at --gamma when one exists (else why none "
    "does), and the sharper S-procedure certificate of the published gains (of the "
    "scenario's gains with --scenario). With --scan it "
    "maps the LMI margins over a (kappa, p1) grid and draws them. With --method s-procedure "
    "it walks gamma up from the start gains (the scenario's, or the published) by "
    "continuation and reports the certified bound along the way, the design at --gamma or "
    "at the largest gamma it certifies, and why it stopped. Exit status 1 when explicit "
    "--kappa/--p1, or the continuation, give no certified design at --gamma."
)


def check(args) -> None:
    """Checks that involve several options."""
    _args.require(
        (args.kappa is None) == (args.p1 is None),
        "--kappa" if args.kappa is None else "--p1",
        "give both --kappa and --p1, or neither",
    )
    _args.require(args.grid <= 400, "--grid", f"must be an integer in [1, 400], got {args.grid}")
    _args.require(
        args.window <= args.horizon,
        "--window",
        f"must be <= --horizon = {args.horizon:g}, got {args.window:g}",
    )
    if args.simulate:  # the runs go through the batched engine
        _args.require_engine_grid(
            args.horizon, args.window, horizon_opt="--horizon", tail_opt="--window"
        )


def _num(x) -> str:
    return "n/a (no included run)" if x is None else f"{x:.5g}"


def _fmt(a) -> str:
    return np.array2string(np.asarray(a), precision=5, suppress_small=False, separator=", ")


def _design_report(des, out) -> dict:
    sc, cert, b = des.scalars, des.certificate, des.bound
    out(
        f"  scalars: c = {sc.c:g}, kappa = {sc.kappa:.5g}, p1 = {sc.p1:.5g}, "
        f"kappa1 = {sc.kappa1:.5g}, gamma = {sc.gamma:g}"
    )
    out(f"  r1 = {sc.r1:.5g}, r2 = {sc.r2:.5g}, r3 = {sc.r3:.5g}  (||L1||_2 = {sc.norm_L1:.5g})")
    out(
        f"  solver status: (12) {des.status[0]}, (13) {des.status[1]}; "
        f"solve time {des.solve_time * 1e3:.1f} ms"
    )
    out(f"  K = {_fmt(des.K)}")
    out(f"  L = {_fmt(des.observer_gain)}")
    out(
        "  independent certificate (NumPy): "
        f"lambda_max (12) = {cert.lmi12_max_eig:.3e}, (13) = {cert.lmi13_max_eig:.3e}, "
        f"P1 + kappa1/q_min I: {cert.P1_margin:.3e}, M1 + kappa1/q_min I: {cert.M1_margin:.3e}"
    )
    out(
        f"    max Re eig(A + c lam B K) = {cert.closed_loop_max_real:.4g}, "
        f"max Re eig(S - lam L B F) = {cert.observer_max_real:.4g}; "
        f"verdict: {'CERTIFIED' if cert.ok else 'REJECTED'}"
    )
    out(
        f"  certified ultimate bound: limsup ||e|| <= {b.e_bound:.5g} "
        f"(conservative form {b.notes_e_bound:.5g}, docs/theory.md), eps0 = {b.eps0:.5g}, "
        f"V decay rate {b.decay_rate:.3g} /s"
    )
    return des.to_dict()


def run(args) -> int:
    """Run the subcommand; returns the exit status."""
    from .._errors import InfeasibleLMIError
    from .._io import write_json
    from ..certificates import gains_certificate
    from ..design import design
    from ..graph import lemma1, optimized_q
    from ..synthesis import (
        best_design,
        feasibility_map,
        gamma_limits_by_q,
        largest_certifiable_gamma,
        necessary_conditions,
        synthesize,
        theorem1_scalars,
    )
    from ..validity import annotate_report

    args._png_given = _args.given(args, "png")
    ex = system_from_args(args)
    note_ignored_tables("synthesize", ex)
    system = ex.system
    lems = {
        "paper": lemma1(system.L1, "paper"),
        "lemma": lemma1(system.L1, "lemma"),
        "optimized": optimized_q(system.L1),
    }
    lem = lems[args.q_choice]
    result: dict = {
        "options": {k: v for k, v in vars(args).items() if not k.startswith("_")},
        "lemma1": {
            k: {"q": v.q.tolist(), "p0": v.p0, "q_min": v.q_min, "q_max": v.q_max, "c_min": v.c_min}
            for k, v in lems.items()
        },
    }
    lines: list[str] = []

    def out(s=""):
        lines.append(s)
        print(s)

    what = (
        f"the paper's example (A row 2 = {args.a_row2}, "
        if ex.scenario is None
        else f"scenario {ex.scenario.name!r} ("
    )
    out(
        f"{'Theorem 1' if args.method == 'theorem1' else args.method} synthesis for {what}"
        f"gamma = {args.gamma:g}, c = {args.c:g}, Q = {args.q_choice})"
    )
    out("lambda_max(L1) is read as the spectral norm ||L1||_2 (directed graph).")
    out("Lemma 1:")
    for k, v in lems.items():
        out(
            f"  {k:9s} q = {_fmt(v.q)}  p0 = {v.p0:.4f}  q_max/q_min = {v.q_max / v.q_min:.4f}"
            f"  c_min = 2 q_max/p0 = {v.c_min:.4f}"
        )
    status = 0
    des = None  # the design whose certificate the report carries, if any

    if args.method != "theorem1":
        start = (float(ex.params.c), ex.params.K, ex.params.observer_gain)
        try:
            des = design(system, args.method, gamma=args.gamma, start=start)
        except InfeasibleLMIError as exc:
            out(f"\n{args.method} design: NO CERTIFIED DESIGN: {str(exc).splitlines()[0]}")
            result["design"] = {"infeasible": str(exc)}
            status = 1
        else:
            cont = des.details if args.method == "s-procedure" else None
            if cont is not None:
                _continuation_report(cont, args, out)
            out(f"\n{args.method} design at gamma = {des.gamma:g}:")
            out(f"  c = {des.c:g}, K = {_fmt(des.K)}, L = {_fmt(des.observer_gain)}")
            out(f"  {des.stability.describe()}")
            verdict = "CERTIFIED" if des.certified else "not certified"
            out(
                f"  S-procedure certificate: {verdict} at gamma = {des.gamma:g}, limsup ||e|| "
                f"<= {des.e_bound:.5g}; recomputed LMI max eig "
                f"{getattr(des.certificate, 'lmi_max_eig', float('nan')):.2e}"
            )
            if cont is not None and not cont.reached:
                out(
                    f"  NOT certified at the asked gamma = {args.gamma:g}: the largest gamma "
                    f"found is {cont.gamma:.5g}"
                )
                status = 1
            result["design"] = des.to_dict()
            if args.simulate and des.certified:
                result["design"]["simulation"] = _simulate(
                    ex, None, args, out, bound=des.e_bound, params=des.params(system)
                )
    elif args.kappa is not None:
        kappa1 = 1e-4 if args.kappa1 is None else args.kappa1
        out(f"\nDesign at kappa = {args.kappa:g}, p1 = {args.p1:g}, kappa1 = {kappa1:g}:")
        t0 = time.perf_counter()
        try:
            des = synthesize(
                system,
                c=args.c,
                kappa=args.kappa,
                p1=args.p1,
                gamma=args.gamma,
                kappa1=kappa1,
                q=lem,
            )
            out(f"  (total wall time {time.perf_counter() - t0:.3f} s)")
            result["design"] = _design_report(des, out)
            if args.simulate:
                result["design"]["simulation"] = _simulate(ex, des, args, out)
        except InfeasibleLMIError as exc:
            out("  INFEASIBLE: " + str(exc).replace("\n", "\n  "))
            result["design"] = {"infeasible": str(exc)}
            status = 1
    else:
        lim = largest_certifiable_gamma(system, c=args.c, q=lem, kappa1=1e-9)
        result["gamma_limit"] = lim.to_dict()
        if lim.certifiable:
            out(
                f"\nLargest gamma Theorem 1 certifies at c = {args.c:g}, Q = {args.q_choice}: "
                f"{lim.gamma_max:.5g} (supremum, approached at kappa = {lim.kappa:.4g}, "
                f"p1 = {lim.p1:.4g}; kappa1 -> 0)"
            )
        else:
            out(f"\nTheorem 1 certifies no gamma at c = {args.c:g}: {lim.reason}")
        others = [v for k, v in lems.items() if k != args.q_choice]
        for k, other in gamma_limits_by_q(system, others, c=args.c, kappa1=1e-9).items():
            out(f"  with Q = {k}: {other.gamma_max:.5g} at c = {other.c:g}")
            result["gamma_limit"][f"gamma_max_{k}"] = other.gamma_max
        if not lim.certifiable:
            result["design"] = {"infeasible": lim.reason}
        elif args.gamma < lim.gamma_max:
            out(f"\nBest certified design at gamma = {args.gamma:g} (minimising the bound):")
            des = best_design(system, c=args.c, gamma=args.gamma, q=lem)
            result["design"] = _design_report(des, out)
            if args.simulate:
                result["design"]["simulation"] = _simulate(ex, des, args, out)
        else:
            sc = theorem1_scalars(
                system,
                lem,
                c=args.c,
                kappa=lim.kappa,
                p1=1.01 * lim.p1,
                gamma=args.gamma,
                kappa1=1e-4,
            )
            out(
                f"\n(12)-(13) are NOT jointly feasible at gamma = {args.gamma:g}, c = {args.c:g} "
                f"for any (kappa, p1). Necessary conditions near the most favourable "
                f"point, kappa = {lim.kappa:.4g}, p1 = 1.01 x {lim.p1:.4g}:"
            )
            for cnd in necessary_conditions(system, sc, lem):
                out(f"  [{'holds' if cnd.holds else 'FAILS'}] {cnd.text}")
            result["design"] = {"infeasible": True}
    if args.scan:
        n = int(args.grid)
        fm = feasibility_map(
            system,
            c=args.c,
            gamma=args.gamma,
            q=lem,
            kappa=np.logspace(-4, 1, n),
            p1=np.logspace(-2, 4, n),
        )
        out(
            f"\nScan of {n} x {n} (kappa in [1e-4, 10], p1 in [1e-2, 1e4]): (12) feasible at "
            f"{int(np.sum(fm.margin12 > 0))} points, (13) at {int(np.sum(fm.margin13 > 0))}, "
            f"both at {int(np.sum(fm.feasible))}: "
            f"{'jointly feasible' if fm.any_feasible else 'NO (kappa, p1) satisfies both'}"
        )
        import matplotlib

        matplotlib.use("Agg")
        from ._files import save_figure

        save_figure(fm.plot(), args.png, dpi=120)
        out(f"  heat map written to {args.png}")
        result["scan"] = fm.to_dict()
    if not args.no_published:
        p = ex.params
        cert = gains_certificate(system, p.c, p.K, p.observer_gain, gamma=args.gamma)
        out(
            f"\nSharper certificate (S-procedure, per-agent Lipschitz multipliers) for "
            f"{_gains_name(ex)} c = {float(p.c):g}, K = {_fmt(p.K)}, "
            f"L = {_fmt(p.observer_gain)}:"
        )
        if cert.ok:
            out(
                f"  CERTIFIED at gamma = {args.gamma:g}: V decay rate {cert.decay_rate:.4g} /s "
                f"(linear abscissa {cert.linear_abscissa:.4g}), limsup ||e|| <= "
                f"{cert.e_bound:.5g} (eps0 = {cert.eps0:.5g}); recomputed LMI max eig "
                f"{cert.lmi_max_eig:.2e}"
            )
        else:
            out(f"  no certificate found at gamma = {args.gamma:g}")
        result["published_certificate"] = cert.to_dict()
        if args.simulate:
            result["published_certificate"]["simulation"] = _simulate(
                ex, None, args, out, bound=cert.e_bound
            )
    # the checks behind each certificate travel with it (formjax.validity)
    for line in annotate_report(result, system, des, None if args.no_published else ex.params):
        out(f"NOT CERTIFIED: {line}")
    if args.json:
        write_json(args.json, result)
        print(f"\nJSON written to {args.json}")
    return status


def _gains_name(ex) -> str:
    """Whose gains ``ex.params`` carries: the paper's (published) or a scenario file's."""
    return "the published gains" if ex.scenario is None else "the scenario's gains"


def _continuation_report(cont, args, out) -> None:
    """The walk of the S-procedure design by continuation in gamma, and its figure."""
    out(f"\nS-procedure design by continuation to gamma = {cont.target_gamma:g}:")
    out(f"  start: the start gains certify gamma = {cont.start_gamma:.5g}")
    for st in cont.stages[1:]:
        bound = f"limsup ||e|| <= {st['e_bound']:.5g}" if st["accepted"] else "not certified"
        out(f"  stage gamma = {st['gamma']:.5g} (+{st['step']:.2%}): {st['how']}, {bound}")
    out("  " + cont.summary())
    if getattr(args, "_png_given", False):
        import matplotlib

        matplotlib.use("Agg")
        from ._files import save_figure

        save_figure(cont.plot(), args.png, dpi=120)
        out(f"  certified bound vs gamma written to {args.png}")


def _simulate(ex, des, args, out, bound=None, params=None) -> dict:
    """Monte Carlo check: N runs through the one Monte Carlo loop (formjax.study_columns)."""
    from ..engine import EngineOptions
    from ..metrics import included_runs
    from ..montecarlo import study_columns

    system = ex.system
    if params is None:
        params = ex.params if des is None else des.params(system)
    bound = des.bound.e_bound if bound is None else bound
    t0 = time.perf_counter()
    cols = study_columns(
        system,
        params,
        runs=int(args.simulate),
        seed=0,
        initial=ex.initial,
        options=EngineOptions(horizon=args.horizon, tail=args.window),
    )
    ok = included_runs(cols)  # not failed, not growing
    en = cols["peak_error"][ok]  # max of ||e|| over the whole run, per run
    tail = cols["ultimate_bound"][ok]  # max over the last `window` seconds
    wall = time.perf_counter() - t0
    res = {
        "runs": int(args.simulate),
        "failed_runs": int(np.sum(cols["failed"])),
        "excluded_runs": int(np.sum(~ok)),  # failed or growing
        "horizon": args.horizon,
        "window": args.window,
        "tail_max_e": float(np.max(tail)) if ok.any() else None,
        "max_e_whole_run": float(np.max(en)) if ok.any() else None,
        "bound": float(bound),
        "inside_bound_whole_run": bool(ok.all() and np.all(en <= bound)),
        "inside_bound_tail": bool(ok.all() and np.all(tail <= bound)),
        "wall_s": wall,
    }
    if not np.isfinite(bound):  # no certificate: nothing to be inside of
        res["inside_bound_whole_run"] = res["inside_bound_tail"] = None
        res["note"] = "no certified bound (no certificate): no run is claimed inside it"
    who = _gains_name(ex)[4:] if des is None else "design"
    out(
        f"  simulation of the {who}, {args.simulate} runs x {args.horizon:g} s "
        f"({wall:.1f} s wall): failed runs {res['failed_runs']}, excluded (failed or "
        f"growing) {res['excluded_runs']}; max ||e|| over "
        f"[{args.horizon - args.window:g}, {args.horizon:g}] s = {_num(res['tail_max_e'])}, "
        f"over the whole run {_num(res['max_e_whole_run'])}; certified bound {bound:.5g}: "
        + (
            f"tail inside: {res['inside_bound_tail']}, whole run inside: "
            f"{res['inside_bound_whole_run']}"
            if np.isfinite(bound)
            else "no certificate, so no run is claimed inside a bound"
        )
    )
    return res
