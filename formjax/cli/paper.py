"""``formjax paper``: reproduce Section 5 of the paper (figures and summary.json)."""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from ._scenario import add_scenario_argument, system_from_args

HELP = "reproduce Section 5 of the paper: Figs. 2-6 as PNGs and summary.json"
DESCRIPTION = (
    "Simulates the numerical example of Section 5 (4 followers, 1 leader, the published gains "
    "c = 6, K and L) from one random initial state, writes PNG figures equivalent to the "
    "paper's Figs. 2-6 and summary.json (Lemma 1's Q, p0 and the c bound for both choices of Q, "
    "eig(L1), the closed-loop eigenvalues of the error system (14)/(16), the final and "
    "tail-window maximum of ||e||, the solver and every option used), and prints a short "
    "summary. The options expose the ambiguities of the printed paper (see NOTES.md)."
)

SOLVERS = ("tsit5", "dopri5", "dopri8", "kvaerno5")
CITATION = (
    "Wang, Zuo, Gong et al., Formation control with disturbance rejection for a class of "
    "Lipschitz nonlinear systems, Sci China Inf Sci 2017, 60(7):070202"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``formjax paper``."""
    parser.add_argument(
        "--out",
        default="paper_out",
        metavar="DIR",
        help="output directory for the PNG figures and summary.json (created if missing)",
    )
    parser.add_argument(
        "--a-row2",
        choices=("zero", "one"),
        default="zero",
        help="the garbled second row of A: 'zero' gives A = [[-1, 1], [0, 0]] (most likely "
        "reading), 'one' gives A = [[-1, 1], [1, 0]]",
    )
    parser.add_argument(
        "--gamma",
        type=float,
        default=0.03,
        help="Lipschitz constant g of phi(x) = g [sin x1; sin x2]: 0.03 in the text, 0.05 in "
        "the captions of Figs. 4-5",
    )
    parser.add_argument(
        "--q-choice",
        choices=("paper", "lemma"),
        default="paper",
        help="Lemma 1's Q: 'paper' is Q = diag(1/q) (reproduces the printed Q, p0 = 0.2573, "
        "c >= 5.55), 'lemma' is the lemma's own Q = diag(q) with q = (L1^T)^-1 1; "
        "Q enters only the reported c bound, not the simulation; summary.json reports "
        "both choices, labelled",
    )
    parser.add_argument(
        "--c",
        type=float,
        default=6.0,
        help="coupling gain c of protocol (5); the paper uses 6",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="PRNG seed of the random initial state: x_i(0) uniform in [-20, 20]^2, the "
        "leader at the origin, one random disturbance (amplitude 0.5-1.5, random phase) per "
        "follower, eta_i(0) = 0",
    )
    parser.add_argument(
        "--horizon",
        type=float,
        default=80.0,
        help="simulated time in seconds; it must be long enough for the tail window to "
        "start after the slow observer modes have decayed (tau ~ 11.5 s, so >= 60 s)",
    )
    parser.add_argument(
        "--tail",
        type=float,
        default=20.0,
        help="length in seconds of the final window over which max ||e(t)|| is reported "
        "(the empirical ultimate bound)",
    )
    parser.add_argument(
        "--plot-until",
        type=float,
        default=20.0,
        help="end of the time axis of the figures in seconds (the paper shows 0-20 s; "
        "snapshots are taken at 0, 1/4, 1/2, 3/4 and all of it)",
    )
    parser.add_argument(
        "--zoom",
        type=float,
        default=5.0,
        help="end of the zoomed panel of the formation-error figures in seconds",
    )
    parser.add_argument(
        "--save-dt",
        type=float,
        default=0.01,
        help="spacing in seconds of the saved time grid (figures and the tail maximum)",
    )
    parser.add_argument(
        "--solver",
        choices=SOLVERS,
        default="tsit5",
        help="diffrax solver with PID step-size control (tsit5 is accurate and fastest here)",
    )
    parser.add_argument(
        "--rtol", type=float, default=1e-8, help="relative tolerance of the step-size controller"
    )
    parser.add_argument(
        "--atol", type=float, default=1e-8, help="absolute tolerance of the step-size controller"
    )
    parser.add_argument("--max-steps", type=int, default=200_000, help="step budget of the solver")
    parser.add_argument("--dpi", type=int, default=150, help="resolution of the PNG figures")
    parser.add_argument(
        "--no-figures",
        action="store_true",
        help="write summary.json only (no PNGs, no matplotlib)",
    )
    add_scenario_argument(parser)


def _solver(name: str):
    import diffrax

    return {
        "tsit5": diffrax.Tsit5,
        "dopri5": diffrax.Dopri5,
        "dopri8": diffrax.Dopri8,
        "kvaerno5": diffrax.Kvaerno5,
    }[name]()


def _lemma_dict(lem) -> dict:
    return {
        "choice": lem.choice,
        "Q_construction": "diag(1/q)" if lem.choice == "paper" else "diag(q)",
        "Q_diag": [float(v) for v in lem.q],
        "p0": float(lem.p0),
        "q_min": float(lem.q_min),
        "q_max": float(lem.q_max),
        "c_bound": float(lem.c_min),
        "c_bound_formula": "c >= 2 q_max / p0",
    }


def _complex_list(z) -> dict:
    z = np.asarray(z, dtype=complex)
    order = np.lexsort((z.imag, z.real))
    z = z[order]
    return {"real": [float(v) for v in z.real], "imag": [float(v) for v in z.imag]}


def _check(args) -> None:
    if not args.horizon > 0:
        raise SystemExit(f"formjax paper: --horizon must be > 0, got {args.horizon}")
    if not 0 < args.tail <= args.horizon:
        raise SystemExit(f"formjax paper: --tail must be in (0, horizon], got {args.tail}")
    if not 0 < args.plot_until <= args.horizon:
        raise SystemExit(
            f"formjax paper: --plot-until must be in (0, horizon = {args.horizon}], "
            f"got {args.plot_until}"
        )
    if not 0 < args.save_dt <= args.horizon:
        raise SystemExit(f"formjax paper: --save-dt must be in (0, horizon], got {args.save_dt}")
    if args.gamma < 0:
        raise SystemExit(f"formjax paper: --gamma must be >= 0, got {args.gamma}")


def run(args) -> int:
    """Run the Section 5 reproduction; returns 0 when the simulation succeeded."""
    _check(args)
    t_start = time.perf_counter()
    import jax
    import jax.numpy as jnp

    from ..dynamics import error_system_matrix
    from ..examples import PAPER_K, PAPER_OBSERVER_GAIN
    from ..graph import lemma1
    from ..sampling import sample_run
    from ..simulate import simulate

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ex = system_from_args(args)
    system = ex.system
    if not args.scenario:
        params = system.make_params(args.c, PAPER_K, PAPER_OBSERVER_GAIN)
    else:  # the file's gains; --c applies to the paper's example
        params, args.c = ex.params, float(ex.params.c)
    other = "lemma" if args.q_choice == "paper" else "paper"
    lem, lem_other = lemma1(system.L1, args.q_choice), lemma1(system.L1, other)

    M = error_system_matrix(system, params)
    eig_err = np.linalg.eigvals(M)
    eig_L1 = np.linalg.eigvals(np.asarray(system.L1))

    y0 = sample_run(jax.random.PRNGKey(args.seed), 0, system, ex.initial)
    n_save = round(args.horizon / args.save_dt) + 1
    ts = jnp.linspace(0.0, args.horizon, n_save)
    t_sim = time.perf_counter()
    traj = simulate(
        system,
        params,
        y0,
        args.horizon,
        saveat=ts,
        solver=_solver(args.solver),
        rtol=args.rtol,
        atol=args.atol,
        max_steps=args.max_steps,
    )
    jax.block_until_ready(traj.ys)
    t_sim = time.perf_counter() - t_sim

    e_norm = np.asarray(traj.error_norm)
    w_norm = np.asarray(traj.observer_error_norm)
    tail_max = float(traj.tail_max(args.tail))
    figures = []
    if not args.no_figures:
        figures = _figures(traj, out, args)

    slow = float(np.max(eig_err.real))
    summary = {
        "paper": CITATION,
        "options": {
            k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"
        },
        "lemma1": _lemma_dict(lem),
        "lemma1_other_choice": _lemma_dict(lem_other),
        "c": float(args.c),
        "c_satisfies_bound": {
            lem.choice: bool(args.c >= lem.c_min),
            lem_other.choice: bool(args.c >= lem_other.c_min),
        },
        "gains": {
            "K": np.asarray(params.K).tolist(),
            "observer_gain_L": np.asarray(params.observer_gain).tolist(),
        },
        "A": np.asarray(system.A).tolist(),
        "eig_L1": _complex_list(eig_L1),
        "error_system_eigenvalues": {
            **_complex_list(eig_err),
            "ordering": "(e_1..e_N, w_til_1..w_til_N), linear part of (14)/(16)",
            "min_real": float(np.min(eig_err.real)),
            "max_real": slow,
            "slowest_time_constant_s": float(-1.0 / slow) if slow < 0 else None,
            "hurwitz": bool(slow < 0),
        },
        "simulation": {
            "ok": bool(traj.ok),
            "status": traj.message,
            "horizon_s": float(args.horizon),
            "saved_points": n_save,
            "num_steps": int(traj.num_steps),
            "num_rejected_steps": int(traj.num_rejected_steps),
            "solver": {
                "name": type(_solver(args.solver)).__name__,
                "stepsize_controller": "PIDController",
                "rtol": args.rtol,
                "atol": args.atol,
                "max_steps": args.max_steps,
            },
            "seed": args.seed,
            "initial_state": {
                "leader": np.asarray(y0.leader).tolist(),
                "x": np.asarray(y0.x).tolist(),
                "w": np.asarray(y0.w).tolist(),
                "eta": np.asarray(y0.eta).tolist(),
            },
            "e_norm_initial": float(e_norm[0]),
            "e_norm_final": float(e_norm[-1]),
            "tail_window_s": [float(args.horizon - args.tail), float(args.horizon)],
            "e_norm_tail_max": tail_max,
            "w_til_norm_initial": float(w_norm[0]),
            "w_til_norm_final": float(w_norm[-1]),
            "simulation_wall_s": round(t_sim, 3),
        },
        "figures": figures,
        "total_wall_s": None,
    }
    summary["total_wall_s"] = round(time.perf_counter() - t_start, 3)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _print_summary(summary, out)
    return 0 if traj.ok else 1


def _figures(traj, out: pathlib.Path, args) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ..plotting.paper import (
        plot_formation_errors,
        plot_observer_errors,
        plot_snapshots,
        plot_trajectories,
    )

    T = args.plot_until
    names = []

    def save(fig, name):
        fig.savefig(out / name, dpi=args.dpi)
        plt.close(fig)
        names.append(name)

    fig, axes = plt.subplots(1, 2, figsize=(12.0, 5.5), layout="constrained")
    plot_trajectories(traj, t_max=T, ax=axes[0])
    plot_trajectories(
        traj,
        t_min=T / 2,
        t_max=T,
        ax=axes[1],
        title=f"Steady formation, t = {T / 2:g} to {T:g} s",
    )
    fig.suptitle(f"Fig. 2: trajectories in the $x_1$-$x_2$ plane (gamma = {args.gamma:g})")
    save(fig, "fig2_trajectories.png")

    fig = plot_snapshots(traj, tuple(T * k / 4 for k in range(5)))
    fig.suptitle(
        "Fig. 3: formation snapshots (numbers: followers; hollow: desired $x_0 + d_i$; "
        "\u2605: leader)"
    )
    save(fig, "fig3_snapshots.png")

    for comp, num in ((0, 4), (1, 5)):
        fig = plot_formation_errors(traj, comp, t_max=T, zoom=min(args.zoom, T))
        fig.suptitle(f"Fig. {num}: formation errors of state {comp + 1} (gamma = {args.gamma:g})")
        save(fig, f"fig{num}_formation_error_state{comp + 1}.png")

    fig = plot_observer_errors(traj, t_max=T)
    fig.suptitle("Fig. 6: disturbance-estimation errors $\\hat w_i - w_i$")
    save(fig, "fig6_disturbance_estimation_error.png")
    return names


def _print_summary(s: dict, out: pathlib.Path) -> None:
    lem, oth, sim = s["lemma1"], s["lemma1_other_choice"], s["simulation"]
    ev = s["error_system_eigenvalues"]
    eig_l1 = ", ".join(
        f"{r:.4g}" if abs(i) < 1e-12 else f"{r:.4g}{i:+.4g}j"
        for r, i in zip(s["eig_L1"]["real"], s["eig_L1"]["imag"], strict=True)
    )
    lines = [
        "formjax paper: Section 5 of " + s["paper"],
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
        f"  wrote {out / 'summary.json'}"
        + (f" and {len(s['figures'])} figures" if s["figures"] else ""),
        f"  total time {s['total_wall_s']:.1f} s",
    ]
    print("\n".join(lines))
