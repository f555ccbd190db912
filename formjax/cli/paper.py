"""``formjax paper``: reproduce Section 5 of the paper (figures and summary.json)."""

from __future__ import annotations

import argparse
import os
import sys
import time

from . import _args
from ._scenario import note_ignored_tables, settings, system_from_args

HELP = "reproduce Section 5 of the paper: Figs. 2-6 as PNGs and summary.json"
DESCRIPTION = (
    "Simulates the numerical example of Section 5 (4 followers, 1 leader, the published gains "
    "K and L) from one random initial state, writes PNG figures equivalent to the "
    "paper's Figs. 2-6 and summary.json (Lemma 1's Q, p0 and the c bound for both choices of Q, "
    "eig(L1), the closed-loop eigenvalues of the error system (14)/(16), the final and "
    "tail-window maximum of ||e||, the solver and every option used), and prints a short "
    "summary. The options expose the ambiguities of the printed paper (docs/theory.md)."
)

# options passed unchanged to formjax.examples.reproduce_section5
SECTION5_OPTIONS = (
    "a_row2",
    "gamma",
    "q_choice",
    "c",
    "seed",
    "horizon",
    "tail",
    "save_dt",
    "rtol",
    "atol",
    "max_steps",
)


def check(args: argparse.Namespace) -> None:
    """Checks that involve several options (each names the one to change)."""
    _args.check_window(args, grid=False)
    _args.require(args.dpi <= 1200, "--dpi", f"must be an integer in [1, 1200], got {args.dpi}")
    _args.require(
        args.plot_until <= args.horizon,
        "--plot-until",
        f"must be <= --horizon = {args.horizon:g}, got {args.plot_until:g}",
    )
    _args.require(
        args.save_dt <= args.tail,
        "--save-dt",
        f"must be <= --tail = {args.tail:g} (the tail window needs saved points), "
        f"got {args.save_dt:g}",
    )
    for opt in ("rtol", "atol"):  # formjax._checks.check_tolerance's floor in float64
        floor = 8 * sys.float_info.epsilon
        _args.require(
            getattr(args, opt) >= floor,
            f"--{opt}",
            f"must be >= {floor:.2g} (8 units of float64 round-off), got {getattr(args, opt):g}",
        )
    _args.require(
        args.horizon / args.save_dt <= 10_000_000,
        "--save-dt",
        f"gives {args.horizon / args.save_dt:.3g} saved points; at most 1e7 (raise --save-dt)",
    )


def _solver(name: str):
    import diffrax

    return {
        "tsit5": diffrax.Tsit5,
        "dopri5": diffrax.Dopri5,
        "dopri8": diffrax.Dopri8,
        "kvaerno5": diffrax.Kvaerno5,
    }[name]()


def run(args) -> int:
    """Run the Section 5 reproduction; returns 0 when the simulation succeeded."""
    t_start = time.perf_counter()
    from .._io import write_json
    from ..examples import reproduce_section5

    # with a scenario its gains (a typed --c replaces gains.c), gamma and seed
    setup = system_from_args(args) if args.scenario else None
    if setup is not None:
        note_ignored_tables("paper", setup)
    res = reproduce_section5(
        **_args.pick(args, *SECTION5_OPTIONS),
        solver=_solver(args.solver),
        setup=setup,
    )
    summary = {"options": {k: v for k, v in vars(args).items() if not k.startswith("_")}}
    summary["settings"] = settings(args)
    summary["scenario"] = (
        None if setup is None else {"name": setup.scenario.name, "file": args.scenario}
    )
    summary.update(res.summary())
    os.makedirs(args.out, exist_ok=True)
    summary["figures"] = [] if args.no_figures else _save_figures(res, args)
    summary["total_wall_s"] = round(time.perf_counter() - t_start, 3)
    write_json(os.path.join(args.out, "summary.json"), summary)
    _print_summary(summary, args.out)
    if not res.ok:
        print(f"formjax paper: the simulation failed: {res.trajectory.message}")
    return 0 if res.ok else 1


def _save_figures(res, args) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)

    from ..plotting.paper import section5_figures
    from ._files import save_figure

    figs = section5_figures(res.trajectory, t_max=args.plot_until, zoom=args.zoom, gamma=args.gamma)
    for name, fig in figs.items():
        save_figure(fig, os.path.join(args.out, name), dpi=args.dpi)
    return list(figs)


def _print_summary(s: dict, out: str) -> None:
    lem, oth, sim = s["lemma1"], s["lemma1_other_choice"], s["simulation"]
    ev = s["error_system_eigenvalues"]
    eig_l1 = ", ".join(
        f"{r:.4g}" if abs(i) < 1e-12 else f"{r:.4g}{i:+.4g}j"
        for r, i in zip(s["eig_L1"]["real"], s["eig_L1"]["imag"], strict=True)
    )
    sc = s["scenario"]
    lines = [
        "formjax paper: Section 5 of " + s["paper"]
        if sc is None
        else f"formjax paper: scenario {sc['name']!r} ({sc['file']})",
        f"  options: A row 2 = {s['options']['a_row2']}, gamma = {s['options']['gamma']:g}, "
        f"Q choice = {lem['choice']}, c = {s['c']:g}, seed = {s['options']['seed']}",
        f"  Lemma 1 ({lem['choice']}, Q = {lem['Q_construction']}): Q = diag("
        + ", ".join(f"{v:.4f}" for v in lem["Q_diag"])
        + f"), p0 = {lem['p0']:.4f}, c >= 2 q_max/p0 = {lem['c_bound']:.4f}",
        f"  Lemma 1 ({oth['choice']}, Q = {oth['Q_construction']}): p0 = {oth['p0']:.4f}, "
        f"c >= {oth['c_bound']:.4f}",
        f"  eig(L1) = {eig_l1}",
        f"  error system (14)/(16): eigenvalues from {ev['min_real']:.4g} to {ev['max_real']:.4g}"
        f" (slowest tau = {ev['slowest_time_constant_s']:.3g} s)"
        if ev["slowest_time_constant_s"] is not None
        else f"  error system (14)/(16) NOT Hurwitz: max real part {ev['max_real']:.4g}",
        f"  simulation: {sim['solver']['name']} rtol={sim['solver']['rtol']:g} over "
        f"{sim['horizon_s']:g} s, {sim['num_steps']} steps, status: {sim['status']}",
        f"  ||e||: initial {sim['e_norm_initial']:.4g}, final {sim['e_norm_final']:.4g}, "
        f"max over t in [{sim['tail_window_s'][0]:g}, {sim['tail_window_s'][1]:g}] s = "
        f"{sim['e_norm_tail_max']:.4g}",
        f"  wrote {os.path.join(out, 'summary.json')}"
        + (f" and {len(s['figures'])} figures" if s["figures"] else ""),
        f"  total time {s['total_wall_s']:.1f} s",
    ]
    print("\n".join(lines))
