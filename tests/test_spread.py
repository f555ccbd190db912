"""A metric whose spread over the runs is within its numerical error is one value, and the
summary, the table and the plot say so in words (no histogram of a single bar)."""

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from formjax.cli.montecarlo import _table
from formjax.montecarlo import summarize
from formjax.plotting.montecarlo import plot_bound_distribution
from formjax.statistics import SPREAD_FLOOR, metric_kind, spread, spread_report


def _study(n=64, seed=0, tail_same=True):
    """Columns shaped like a study's: the tail metrics equal to round-off when
    ``tail_same`` (as on a periodic orbit), the transient ones spread out."""
    rng = np.random.default_rng(seed)
    ub = 0.0305 * (1 + (1e-15 if tail_same else 0.05) * rng.standard_normal(n))
    cols = {
        "run": np.arange(n),
        "failed": np.zeros(n, bool),
        "settled": np.ones(n, bool),
        "ultimate_bound": ub,
        "previous_window_max": ub * (1 + 1e-16),
        "final_error": 0.02 * (1 + (1e-15 if tail_same else 0.1) * rng.standard_normal(n)),
        "settling_time": rng.choice([6.0, 7.5, 9.0, 12.5], n),
        "peak_error": rng.uniform(19, 39, n),
        "control_energy": rng.uniform(7e3, 9e4, n),
        "ultimate_bound_1": ub * 0.8,
        # a follower whose bound still has a spread
        "ultimate_bound_2": 0.02 * (1 + 0.01 * rng.standard_normal(n)),
        "disturbance_amplitude": np.full(n, 1.0),  # a sampled input, never judged
    }
    cols["failed"][3] = True
    cols["ultimate_bound"][3] = np.nan
    return cols


def test_kinds():
    assert metric_kind("ultimate_bound") == metric_kind("ultimate_bound_12") == "tail"
    assert metric_kind("final_observer_error") == "tail"
    assert metric_kind("peak_error") == metric_kind("settling_time") == "transient"
    assert metric_kind("disturbance_amplitude") is None
    assert metric_kind("ultimate_bound_x") is None


def test_spread_against_the_numerical_error():
    v = 0.03 * (1 + np.array([0.0, 2e-7, -3e-7]))
    assert not spread(v).one_value  # 5e-7 relative is far above the floor
    sp = spread(v, numerical_error=5e-6)  # but within the engine's estimated error
    assert sp.one_value and sp.tolerance == 5e-6
    assert sp.relative_spread == pytest.approx(5e-7, rel=1e-6)
    assert sp.error == pytest.approx(5e-6 * sp.value)
    assert spread(v, numerical_error=float("nan")).tolerance == SPREAD_FLOOR
    assert not spread([0.03]).one_value  # one run says nothing about a spread
    assert spread([0.0, 0.0]).one_value and spread([0.0, 0.0]).relative_spread == 0.0
    with pytest.raises(ValueError, match="no finite entry"):
        spread([np.nan, np.inf])


def test_report_names_the_tail_metrics_only():
    rep = spread_report(_study(), numerical_error=5e-6)
    assert set(rep["one_value"]) == {
        "ultimate_bound",
        "previous_window_max",
        "final_error",
        "ultimate_bound_1",
    }
    note = rep["note"]
    assert note.startswith("every run ends on the same periodic orbit")
    assert "uncertainty models" in note and "[uncertainty]" in note
    for name in ("peak_error", "settling_time", "control_energy", "ultimate_bound_2"):
        assert name not in note and not rep["metrics"][name]["one_value"]
    assert "disturbance_amplitude" not in rep["metrics"]
    assert spread_report(_study(tail_same=False))["note"] is None


def test_summary_and_table_say_so():
    s = summarize(_study(), numerical_error=5e-6)
    assert s["spread"]["note"].startswith("every run ends on the same periodic orbit")
    ub = s["metrics"]["ultimate_bound"]
    assert ub["one_value"] and ub["n"] == 63 and ub["relative_spread"] < 1e-12
    assert not s["metrics"]["peak_error"]["one_value"]
    lines = _table(s).splitlines()
    row = {ln.split()[0]: ln for ln in lines[1:] if ln and not ln.startswith(("note", " "))}
    assert "one value in all 63 runs" in row["ultimate_bound"]
    assert "one value" not in row["peak_error"] and "one value" not in row["settling_time"]
    assert "one value" not in row["ultimate_bound_2"]
    assert any(ln.startswith("note: every run ends on the same periodic orbit") for ln in lines)
    plain = _table(summarize(_study(tail_same=False)))
    assert "one value" not in plain and "note:" not in plain


def test_one_value_plot_has_no_histogram_and_says_why():
    cols = _study()
    cols["ultimate_bound"] = np.full(64, 0.030471)
    cols["ultimate_bound"][::2] += 5e-17  # every run's bound agrees to 5e-17
    with pytest.raises(ValueError, match="Too many bins"):  # what a histogram does with it
        np.histogram(cols["ultimate_bound"], bins=60)
    fig = plot_bound_distribution(cols, certified_bound=0.031, numerical_error=5e-6)
    try:
        h, e = fig.axes[:2]
        assert not h.patches  # no bars
        assert "one value" in h.get_title()
        assert any("same periodic orbit" in t.get_text() for t in e.texts)
        assert any(np.allclose(ln.get_xdata(), 0.031) for ln in h.lines)  # the certificate
    finally:
        plt.close(fig)
    fig = plot_bound_distribution(_study(tail_same=False))
    try:
        assert fig.axes[0].patches and not fig.axes[1].texts
    finally:
        plt.close(fig)


def _converging(n=64, seed=1, floor=0.0, tau=11.5):
    """A study whose runs decay onto one orbit at time constant ``tau`` (windows [20, 40]
    and [40, 60] s): run i's tail maximum is ``B (1 + floor z_i + a_i exp(-t / tau))`` at the
    window's start t, so the spread over the runs shrinks by exp(-20 / tau) per window when
    ``floor`` is 0 and keeps ``floor`` (a steady-state difference) otherwise."""
    cols = _study(n, seed, tail_same=False)
    rng = np.random.default_rng(seed)
    a, z = rng.uniform(0.2, 1.0, n), rng.standard_normal(n)

    def tail_max(b, t):
        return b * (1 + floor * z + a * np.exp(-t / tau))

    cols["failed"][3] = False
    cols["ultimate_bound"] = tail_max(0.0305, 40.0)
    cols["previous_window_max"] = tail_max(0.0305, 20.0)
    cols["final_error"] = tail_max(0.02, 60.0)
    cols["ultimate_bound_1"] = tail_max(0.024, 40.0)
    cols["ultimate_bound_2"] = tail_max(0.021, 40.0)
    return cols


def test_a_spread_that_shrinks_window_by_window_is_a_converging_transient():
    cols = _converging()
    rep = spread_report(cols, numerical_error=5e-6, window=(20.0, 60.0), one_loop=True)
    conv = rep["convergence"]
    assert conv["ratio"] == pytest.approx(np.exp(-20 / 11.5), rel=1e-9)
    assert conv["unexplained"] < 1e-6  # the tail maxima lie on a line in the previous ones
    ub = cols["ultimate_bound"]
    rel = np.ptp(ub) / np.median(ub)
    assert conv["tail_spread"] == pytest.approx(rel, rel=1e-12)
    # the number of windows is the first at which the model's spread is within 5e-6
    k = conv["windows"]
    assert rel * conv["ratio"] ** k <= 5e-6 < rel * conv["ratio"] ** (k - 1)
    assert conv["horizon"] == 60.0 + 20.0 * k
    assert set(rep["converging"]) == {
        "ultimate_bound",
        "final_error",
        "ultimate_bound_1",
        "ultimate_bound_2",
    }
    assert rep["one_value"] == []  # nothing is one value yet
    note = rep["note"]
    assert note.startswith("every run approaches the same periodic orbit")
    assert f"--horizon {60 + 20 * k:g} or longer" in note and "[uncertainty]" in note
    for name in ("peak_error", "settling_time", "control_energy", "previous_window_max"):
        assert name not in note
    # the summary carries it; the plot's title says it under the histogram it keeps
    s = summarize(cols, numerical_error=5e-6, window=(20.0, 60.0), one_loop=True)
    assert s["spread"]["converging"] == rep["converging"]
    assert any(ln.startswith("note: every run approaches") for ln in _table(s).splitlines())
    # runs of an uncertain loop need not share an orbit: no verdict on them
    assert spread_report(cols, numerical_error=5e-6)["convergence"] is None
    fig = plot_bound_distribution(cols, numerical_error=5e-6, convergence=conv)
    try:
        assert fig.axes[0].patches and "converging to one orbit" in fig.axes[0].get_title()
    finally:
        plt.close(fig)


def test_a_steady_spread_or_a_growing_one_is_no_convergence():
    # runs that differ in their steady state by 1 %, under a transient that is 5 times
    # larger in the previous window: the spread still shrinks (ratio about 0.4), but the
    # previous window's maxima do not explain the tail's
    cols = _converging(floor=0.01)
    ub, prev = cols["ultimate_bound"], cols["previous_window_max"]
    assert np.ptp(ub) / np.ptp(prev) < 0.5
    rep = spread_report(cols, numerical_error=5e-6, one_loop=True)
    assert rep["convergence"] is None and rep["converging"] == [] and rep["note"] is None
    # a spread that grows (the tail's runs drift apart) is no transient dying out
    cols = _converging(tau=-40.0)
    assert spread_report(cols, numerical_error=5e-6, one_loop=True)["convergence"] is None
    fig = plot_bound_distribution(cols)
    try:
        assert "converging" not in fig.axes[0].get_title()
    finally:
        plt.close(fig)


# --- the command line, end to end ---------------------------------------------------------

PAPER_TOML = (
    pathlib.Path(__file__).resolve().parents[1] / "formjax" / "scenarios" / "paper.toml"
).read_text(encoding="utf-8")
# the paper's example with fast gains (an S-procedure design of formjax.design, rounded):
# its error settles within seconds, so the tail forgets the initial states
FAST_GAINS = "c = 1.0\nK = [[-8.496, -14.26]]\nobserver_gain = [[0.0005, 16.60], [0.0285, -11.76]]"
LINK_FAILURES = "\n[uncertainty]\nfailure_rate = 0.2\nrecovery_rate = 1.0\n"
# the steps the automatic choice takes for these two studies (its pilot tries 0.5 s and
# 0.1 s, resp. 0.025 s and 0.0125 s): given explicitly, the pilot checks the step (and
# estimates the same numerical error the one-value verdict uses) without compiling the
# rejected candidates
DT_NOMINAL = "\n[engine]\ndt = 0.1\n"
DT_LINK_FAILURES = "\n[engine]\ndt = 0.0125\n"


def _paper_fast(tmp_path, extra=""):
    text = PAPER_TOML.replace(
        "c = 6.0\nK = [[0.0333, -0.6113]]\nobserver_gain = [[0.0, 21.6926], [0.0, 1.6114]]",
        FAST_GAINS,
    )
    assert FAST_GAINS in text
    path = tmp_path / "paper_fast.toml"
    path.write_text(text + extra, encoding="utf-8")
    return str(path)


def _montecarlo(scenario, out, capsys, horizon="40", tail="10"):
    from formjax._io import loads_json_strict
    from formjax.cli import main

    argv = ["montecarlo", "--scenario", scenario, "--runs", "8", "--horizon", horizon]
    argv += ["--tail", tail, "--quiet", "--traces", "0", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    summary = loads_json_strict((out / "summary.json").read_text(encoding="utf-8"))
    rows = {ln.split()[0]: ln for ln in printed.splitlines() if ln and ln[0] != " "}
    return printed, summary, rows


@pytest.mark.slow
def test_cli_paper_example_notes_the_one_value_tail(tmp_path, capsys):
    printed, s, rows = _montecarlo(_paper_fast(tmp_path, DT_NOMINAL), tmp_path / "mc", capsys)
    assert "note: every run ends on the same periodic orbit" in printed
    assert "one value in all 8 runs" in rows["ultimate_bound"]
    for name in ("peak_error", "settling_time", "control_energy"):
        assert "one value" not in rows[name], rows[name]
        assert not s["metrics"][name]["one_value"]
    assert s["metrics"]["ultimate_bound"]["one_value"]
    assert "ultimate_bound" in s["spread"]["one_value"]
    assert s["spread"]["note"].startswith("every run ends on the same periodic orbit")
    assert s["accuracy"]["rule"] == "explicit" and s["accuracy"]["estimated_error"] < 1e-5
    assert (tmp_path / "mc" / "bound_distribution.png").stat().st_size > 0


@pytest.mark.slow
def test_cli_paper_example_at_its_defaults_notes_the_converging_tail(tmp_path, capsys):
    """The paper's example as shipped (published gains, 60 s horizon, 20 s tail): the slow
    observer mode (time constant about 11.5 s) leaves a few percent of transient in the
    tail, so its bounds still differ, by a spread that shrinks about 7-fold per window."""
    from formjax._io import loads_json_strict
    from formjax.cli import main

    out = tmp_path / "mc"
    argv = ["montecarlo", "--runs", "8", "--dt", "0.25", "--quiet", "--traces", "0"]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    s = loads_json_strict((out / "summary.json").read_text(encoding="utf-8"))["spread"]
    assert "note: every run approaches the same periodic orbit" in printed
    assert {"ultimate_bound", "final_error"} <= set(s["converging"])
    assert s["convergence"]["ratio"] < 0.25 and s["convergence"]["horizon"] > 60
    note = s["note"]
    for name in ("peak_error", "settling_time", "control_energy"):
        assert name not in note


@pytest.mark.slow
def test_cli_link_failures_keep_their_distribution(tmp_path, capsys):
    scenario = _paper_fast(tmp_path, LINK_FAILURES + DT_LINK_FAILURES)
    printed, s, _ = _montecarlo(scenario, tmp_path / "mc", capsys, horizon="20", tail="5")
    assert "note:" not in printed and "one value" not in printed
    assert s["spread"]["note"] is None and s["spread"]["one_value"] == []
    assert s["metrics"]["ultimate_bound"]["relative_spread"] > 1e-3
