"""``formjax tune --scenario FILE`` when the file has ``[uncertainty]`` or a random topology.

The study's uncertainty enters the loss (robust tuning): the design scalars are tuned once
on the uncertain runs and once on the nominal loop (same statistic, same start), and the
start, the nominal-tuned and the robust-tuned designs (and the scenario's own gains) are
compared on the same held-out uncertain runs, with bootstrap intervals of the CVaR and
Clopper-Pearson intervals of the exceedance probability.
"""

from __future__ import annotations

import dataclasses
import os
import time

from . import _args


def applies(setup) -> bool:
    """True when the scenario samples uncertainty or a random topology per run."""
    sc = setup.scenario
    graphs = getattr(setup.initial, "graphs", None)
    return sc is not None and (getattr(sc, "uncertainty", None) is not None or graphs is not None)


def precheck(args) -> None:
    """Refuse a saturated ``[uncertainty]`` from the file's text alone (pure Python).

    Runs before the scenario is built and before JAX is imported, so this refusal costs
    no computation. Anything the text does not settle (a packaged scenario name, a file
    that does not parse, a ``u_max`` that is not a number) is left to the full load and
    :func:`check`.
    """
    import math
    import os
    import tomllib

    from .._errors import saturation_refusal

    path = getattr(args, "scenario", None)
    if path is None or not os.path.isfile(path):
        return
    try:
        with open(path, "rb") as f:
            source = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError):
        return
    table = source.get("uncertainty")
    u_max = table.get("u_max") if isinstance(table, dict) else None
    if isinstance(u_max, int | float) and not isinstance(u_max, bool) and math.isfinite(u_max):
        if u_max > 0 and getattr(args, "mode", "empirical") == "empirical":
            raise _args.ArgError("--scenario", f"[uncertainty]: {saturation_refusal(u_max)}")


def check(args, setup) -> None:
    """Refusals that need the scenario (before anything is computed)."""
    from ..tuning import check_differentiable

    _args.require(args.mode == "empirical", "--mode", "robust tuning needs --mode empirical")
    try:
        check_differentiable(getattr(setup.scenario, "uncertainty", None))
    except ValueError as err:
        raise _args.ArgError("--scenario", f"[uncertainty]: {err}") from None


def risk_settings(args) -> dict:
    """The objective's risk keywords from the command line."""
    weight = args.effort_weight if args.effort_weight is not None else args.energy_weight
    return {
        "statistic": args.objective or args.statistic,
        "alpha": args.alpha,
        "threshold": args.threshold,
        "risk_temperature": args.risk_temperature,
        "energy_weight": weight,
        "effort_budget": args.effort_budget,
    }


def _line(name, st) -> str:
    out = (
        f"  {name:18s} CVaR_{st['alpha']:g} {st['cvar']:.6g} [{st['cvar_lo']:.6g}, "
        f"{st['cvar_hi']:.6g}]  mean {st['mean']:.6g}  energy {st['control_energy']:.6g}"
    )
    if "exceedance" in st:
        out += (
            f"  P(b > {st['threshold']:g}) {st['exceedance']:.4g} "
            f"[{st['exceedance_lo']:.4g}, {st['exceedance_hi']:.4g}]"
        )
    return out + f"  failed {st['failed']}"


def table_rows(held) -> list[dict]:
    """One row per design of the held-out comparison (for CSV / the report)."""
    rows = []
    for name in held.names:
        rows.append({"design": name, **held.stats[name]})
    return rows


def run(args, setup, options, progress_factory) -> int:
    """Tune robustly and nominally, compare on held-out uncertain runs, write the files."""
    from .._io import write_json
    from ..tuning import DesignPoint, EmpiricalObjective, evaluate_designs, tune
    from ._files import save_figure
    from ._scenario import write_tuned_scenario

    system, gamma = setup.system, float(setup.params.gamma)
    unc = setup.scenario.uncertainty
    risk = risk_settings(args)
    common = dict(
        design_gamma=args.design_gamma,
        plant_gamma=gamma,
        options=options,
        q=args.q_choice,
        temperature=args.temperature,
        **_args.pick(args, "runs", "seed"),
        **risk,
    )
    nominal_initial = dataclasses.replace(setup.initial, graphs=None)
    objectives = {
        "robust-tuned": EmpiricalObjective(
            system, initial=setup.initial, uncertainty=unc, **common
        ),
        "nominal-tuned": EmpiricalObjective(system, initial=nominal_initial, **common),
    }
    x0 = DesignPoint(args.c, args.kappa, args.p1, args.kappa1)
    settings = {"tuned": args.tune, "learning_rate": args.lr, "grad_mode": args.grad}
    settings.update(_args.pick(args, "steps", "min_lmi_margin", "certify_every"))
    print(
        f"formjax tune (robust): {risk['statistic']} over {args.runs} uncertain runs per step "
        f"(common random numbers), plant gamma {gamma:g}, design gamma {args.design_gamma:g}",
        flush=True,
    )
    t0 = time.perf_counter()
    results = {}
    for name, obj in objectives.items():
        print(f"{name}:", flush=True)
        progress = progress_factory()
        try:
            results[name] = tune(obj, x0, callback=progress, **settings)
        finally:
            if progress is not None:
                progress.close()
        res = results[name]
        print(f"  stopped: {res.stopped}; loss {res.losses[0]:.6g} -> {min(res.losses):.6g}")
    obj = objectives["robust-tuned"]
    designs = {"start": obj.design(x0).params(system, gamma=gamma)}
    for name, res in results.items():
        designs[name] = res.best_design.params(system, gamma=gamma)
    designs["scenario gains"] = setup.params
    held = evaluate_designs(
        system,
        designs,
        runs=args.heldout,
        seed=args.heldout_seed,
        initial=setup.initial,
        uncertainty=unc,
        options=options,
        alpha=args.alpha,
        threshold=args.threshold,
        devices=1,  # the CLI's one device, as montecarlo's default --devices
    )
    print(f"held-out uncertain runs: {held.runs} (seed {held.seed}), ultimate bound:")
    for name in held.names:
        st = held.stats[name]
        print(_line(name, st) if st["n"] else f"  {name:18s} every run failed ({st['failed']})")
    for name, res in results.items():
        acc = [h for h in res.history if h.get("accepted", True)]
        n_cert = sum(bool(h["certified"]) for h in acc)
        n_sp = sum("sprocedure_certified" in h for h in acc)
        print(
            f"{name}: {n_cert} of {len(acc)} accepted iterates certified for the plant on "
            f"the nominal graph (Theorem 1 at design gamma {obj.design_gamma:g} covers plant "
            f"gamma {gamma:g}: {gamma <= obj.design_gamma}; S-procedure checked on {n_sp})"
        )
    files = {
        "history.json": {name: res.to_dict() for name, res in results.items()},
        "heldout.json": {
            "heldout": held.to_dict(),
            "uncertainty": unc.to_dict() if unc is not None else None,
            "random_graphs": repr(getattr(setup.initial, "graphs", None)),
            "risk": risk,
            "wall_time_s": time.perf_counter() - t0,
        },
        "design.json": {
            name: {
                "design": res.best_design.to_dict(),
                "design_point": res.best.to_dict(),
                "certified_for_plant": gamma <= obj.design_gamma * (1 + 1e-12),
            }
            for name, res in results.items()
        },
    }
    figures = {}
    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        from ..plotting.tuning import plot_risk_comparison

        figures["heldout_comparison.png"] = plot_risk_comparison(held)
    os.makedirs(args.out, exist_ok=True)
    for name, doc in files.items():
        write_json(os.path.join(args.out, name), doc)
    _write_csv(os.path.join(args.out, "heldout_table.csv"), table_rows(held))
    for name, fig in figures.items():
        save_figure(fig, os.path.join(args.out, name), dpi=120)
    write_tuned_scenario(
        args, setup, results["robust-tuned"].best_design, os.path.join(args.out, "scenario.toml")
    )
    names = sorted([*files, "heldout_table.csv", *figures, "scenario.toml"])
    print(f"wrote {args.out}/: {', '.join(names)}")
    return 0


def _write_csv(path, rows) -> None:
    import csv
    import io

    from .._io import atomic_write_text

    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    atomic_write_text(path, buf.getvalue())
