"""Exceedance probabilities (Clopper-Pearson against scipy), bootstrap intervals, sweeps."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.stats

import formjax as fj
from formjax.scenario import paper_scenario_path
from formjax.scenario_sweeps import _same_structure, sweep_scenario
from formjax.statistics import bootstrap_quantiles, clopper_pearson, exceedance


@pytest.mark.parametrize(
    ("k", "n", "conf"),
    [
        (0, 1, 0.95),
        (1, 1, 0.95),
        (0, 50, 0.95),
        (50, 50, 0.9),
        (3, 17, 0.95),
        (7, 10, 0.99),
        (123, 10_000, 0.95),
        (9_999, 10_000, 0.5),
        (1, 2, 0.8),
    ],
)
def test_clopper_pearson_matches_scipy_binomtest(k, n, conf):
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
    lo, hi = clopper_pearson(k, n, conf)
    assert lo == pytest.approx(ref.low, abs=1e-12)
    assert hi == pytest.approx(ref.high, abs=1e-12)


def test_clopper_pearson_rejects_bad_counts():
    with pytest.raises(ValueError, match="need 0 <= k <= n"):
        clopper_pearson(5, 4)
    with pytest.raises(ValueError, match="`k` must be a non-negative integer"):
        clopper_pearson(1.5, 4)
    with pytest.raises(ValueError, match="`confidence` must be in"):
        clopper_pearson(1, 4, 1.0)


def _metrics():
    rng = np.random.default_rng(7)
    ub = rng.lognormal(mean=-2.0, sigma=0.5, size=400)
    failed = np.zeros(400, bool)
    failed[[3, 50, 51]] = True
    ub[failed] = np.nan
    return {"ultimate_bound": ub, "failed": failed}


def test_exceedance_counts_and_failed_runs():
    m = _metrics()
    thr = 0.2
    above = int(np.sum(np.nan_to_num(m["ultimate_bound"], nan=-1.0) > thr))
    ex = exceedance(m, thr)  # failed runs exceed by default
    assert (ex.exceed, ex.runs, ex.failures) == (above + 3, 400, 3)
    ref = scipy.stats.binomtest(above + 3, 400).proportion_ci(method="exact")
    assert ex.interval == pytest.approx((ref.low, ref.high), abs=1e-12)
    assert ex.probability == (above + 3) / 400
    ex2 = exceedance(m, thr, failed="exclude")
    assert (ex2.exceed, ex2.runs) == (above, 397)
    # a StudyResult works the same as its metrics
    res = fj.StudyResult(metrics=m, summary={}, options=fj.EngineOptions())
    assert exceedance(res, thr) == ex
    with pytest.raises(ValueError, match="`threshold` must be finite"):
        exceedance(m, math.nan)
    with pytest.raises(ValueError, match="`settling_time` is not a per-run column"):
        exceedance(m, 1.0, metric="settling_time")


def test_bootstrap_is_seeded_blocked_and_calibrated():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(2000)
    a = bootstrap_quantiles(x, (50, 95), n_boot=1000, seed=3)
    assert a == bootstrap_quantiles(x, (50, 95), n_boot=1000, seed=3, block=7)
    assert a != bootstrap_quantiles(x, (50, 95), n_boot=1000, seed=4)
    est, lo, hi = a[50.0]
    assert est == np.percentile(x, 50) and lo < est < hi
    # width of the median's interval: asymptotically 2 z sqrt(pi / 2 / n) for N(0, 1)
    width = 2 * 1.959964 * math.sqrt(math.pi / 2 / x.size)
    assert hi - lo == pytest.approx(width, rel=0.2)
    # and scipy's percentile bootstrap (its own resampling) agrees on the interval
    ref = scipy.stats.bootstrap(
        (x,), np.median, n_resamples=1000, method="percentile", random_state=0
    ).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.25 * width)
    assert hi == pytest.approx(ref.high, abs=0.25 * width)
    with pytest.raises(ValueError, match="drop failed runs first"):
        bootstrap_quantiles([1.0, np.nan])


def test_sweep_structure_reuse_and_validation_before_running():
    sc = fj.load_scenario(paper_scenario_path())
    g = sc.with_values({"model.gamma": 0.05})
    a = sc.with_values({"model.A": [[-1.0, 1.0], [1.0, 0.0]]})
    assert _same_structure(sc.system, g.system)
    assert not _same_structure(sc.system, a.system)
    no_tree = [
        [0.0] * 5,
        [0.0, 0.0, 1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 1.0],
        [1.0, 1.0, 0.0, 0.0, 0.0],
    ]
    with pytest.raises(fj.SpanningTreeError, match=r"scenario key `graph\.adjacency`"):
        sweep_scenario(sc, {"graph.adjacency": [sc.source["graph"]["adjacency"], no_tree]})
    with pytest.raises(ValueError, match="give `fields="):
        sweep_scenario(sc, field="model.gamma")


def test_sweep_rows_equal_direct_studies():
    import matplotlib.pyplot as plt

    from formjax.plotting.sweep import plot_scenario_sweep, plot_scenario_sweeps

    sc = fj.load_scenario(paper_scenario_path())
    # an explicit, unchecked step: both values and the direct study run one chunk program
    # (the sweep's subject is its table, not the step choice)
    opts = fj.EngineOptions(horizon=4.0, tail=2.0, dt=0.25, check_dt=False)
    sc = dataclasses.replace(sc, options=opts)

    def gamma(s, v):  # a callable field: same system object, new params
        return dataclasses.replace(s, params=s.params._replace(gamma=np.float64(v)))

    table = sweep_scenario(
        sc, {gamma: [0.0, 0.05]}, runs=16, seed=2, threshold=0.5, quantiles=(50, 95), n_boot=200
    )
    assert list(table["field"]) == ["gamma", "gamma"] and list(table["value"]) == [0.0, 0.05]
    ref = fj.run_study(
        sc.system, gamma(sc, 0.05).params, runs=16, seed=2, options=sc.options, initial=sc.initial
    )
    ub = ref.metrics["ultimate_bound"][~ref.metrics["failed"]]
    row = table.iloc[1]
    assert row["runs"] == 16 and row["failures"] == int(ref.metrics["failed"].sum())
    assert row["p50"] == np.percentile(ub, 50) and row["max"] == ub.max()
    assert row["mean"] == pytest.approx(ub.mean(), rel=1e-14)
    assert row["p_exceed"] == np.mean(ub > 0.5)
    fig = plot_scenario_sweep(table)
    assert fig.axes[0].get_xlabel() == "gamma" and len(fig.axes) == 2  # bound + exceedance
    figs = plot_scenario_sweeps(table)
    assert list(figs) == ["gamma"]
    plt.close("all")
