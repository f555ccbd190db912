"""``formjax paper``: files, summary.json contents and --help."""

import json

import numpy as np
import pytest

from formjax.cli import build_parser, main

FIGURES = {
    "fig2_trajectories.png",
    "fig3_snapshots.png",
    "fig4_formation_error_state1.png",
    "fig5_formation_error_state2.png",
    "fig6_disturbance_estimation_error.png",
}


def _paper_parser():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices["paper"]


def test_paper_writes_figures_and_summary(tmp_path, capsys):
    out = tmp_path / "p"
    argv = ["paper", "--out", str(out), "--horizon", "6", "--tail", "2", "--plot-until", "4"]
    argv += ["--zoom", "2", "--save-dt", "0.05", "--dpi", "40", "--seed", "3"]
    assert main(argv) == 0
    assert FIGURES <= {p.name for p in out.iterdir()}
    s = json.loads((out / "summary.json").read_text())
    for key in (
        "lemma1",
        "lemma1_other_choice",
        "eig_L1",
        "error_system_eigenvalues",
        "simulation",
        "options",
        "gains",
        "figures",
    ):
        assert key in s
    assert s["lemma1"]["choice"] == "paper" and s["lemma1_other_choice"]["choice"] == "lemma"
    np.testing.assert_allclose(s["lemma1"]["Q_diag"], [0.3846, 0.3571, 0.5556, 0.7143], atol=1e-4)
    assert s["lemma1"]["p0"] == pytest.approx(0.2573, abs=1e-4)
    assert s["lemma1"]["c_bound"] == pytest.approx(5.553, abs=1e-3)
    assert s["lemma1_other_choice"]["c_bound"] == pytest.approx(3.011, abs=1e-3)
    ev = s["error_system_eigenvalues"]
    assert len(ev["real"]) == 16 and ev["hurwitz"]
    assert ev["min_real"] == pytest.approx(-58.5, abs=0.05)
    assert ev["max_real"] == pytest.approx(-0.086, abs=1e-3)
    assert len(s["eig_L1"]["real"]) == 4
    sim = s["simulation"]
    assert sim["ok"] and sim["status"] == "ok"
    assert sim["solver"]["name"] == "Tsit5"
    assert sim["tail_window_s"] == [4.0, 6.0]
    assert 0 < sim["e_norm_final"] <= sim["e_norm_tail_max"] < sim["e_norm_initial"]
    assert s["options"]["seed"] == 3 and s["options"]["a_row2"] == "zero"
    assert set(s["figures"]) == FIGURES
    printed = capsys.readouterr().out
    assert "p0 = 0.2573" in printed and "summary.json" in printed


def test_paper_options_reach_the_summary(tmp_path):
    out = tmp_path / "q"
    # same horizon and save grid as above: the compiled solve is reused
    argv = ["paper", "--out", str(out), "--horizon", "6", "--tail", "1", "--plot-until", "2"]
    argv += ["--save-dt", "0.05", "--no-figures", "--q-choice", "lemma", "--a-row2", "one"]
    argv += ["--gamma", "0.05"]
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert not any(p.suffix == ".png" for p in out.iterdir())
    assert s["lemma1"]["choice"] == "lemma" and s["lemma1"]["Q_construction"] == "diag(q)"
    assert s["A"] == [[-1.0, 1.0], [1.0, 0.0]]
    assert s["options"]["gamma"] == 0.05
    assert s["figures"] == []
    # where each value came from: typed, or the command's default (no scenario file)
    assert s["settings"]["gamma"] == {"value": 0.05, "source": "flag"}
    assert s["settings"]["seed"] == {"value": 0, "source": "default"}
    assert s["scenario"] is None


def test_paper_plots_take_axes_and_close(paper):
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from formjax import sample_run, simulate
    from formjax.plotting import (
        plot_formation_errors,
        plot_observer_errors,
        plot_snapshots,
        plot_trajectories,
    )

    y0 = sample_run(jax.random.PRNGKey(1), 0, paper.system, paper.initial)
    traj = simulate(paper.system, paper.params, y0, 4.0, n_save=41)
    fig, axes = plt.subplots(2, 3)
    try:
        assert plot_trajectories(traj, t_max=4.0, ax=axes[0, 0]) is fig
        assert plot_formation_errors(traj, 1, t_max=4.0, zoom=None, ax=axes[0, 1]) is fig
        assert plot_observer_errors(traj, t_max=4.0, zoom_from=None, ax=axes[1, :2]) is fig
        assert plot_snapshots(traj, (0.0, 2.0), ax=[axes[0, 2], axes[1, 2]]) is fig
        assert axes[0, 0].get_xlabel() and axes[0, 1].get_xlabel() == "t (s)"
        labels = [t.get_text() for t in axes[0, 1].get_legend().get_texts()]
        assert labels == [f"follower {i}" for i in range(1, 5)]
        with pytest.raises(ValueError, match="`ax` must be 2 matplotlib Axes"):
            plot_formation_errors(traj, 0, ax=axes[0, 0])
        with pytest.raises(ValueError, match="outside the saved times"):
            plot_snapshots(traj, (0.0, 9.0))
        with pytest.raises(ValueError, match="`component` must be in"):
            plot_formation_errors(traj, 2)
    finally:
        plt.close("all")
    for f in (plot_trajectories(traj), plot_snapshots(traj, (0.0, 4.0))):
        assert len(f.axes) >= 1
        plt.close(f)
