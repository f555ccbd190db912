"""Robust tuning: the risk statistics, pathwise gradients under uncertainty (common random
numbers) against central differences, the refusals, the held-out statistics and the CLI.

Sizes are tiny (4 runs, a few seconds of horizon): the gradients are checked, not the
tuned designs' quality (that is benchmarks/robust_tuning.py).
"""

from __future__ import annotations

import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from formjax import Uncertainty, paper_example
from formjax.engine import EngineOptions
from formjax.statistics import (
    _BOOTSTRAP,
    bootstrap_cvar,
    cvar,
    paired_bootstrap_cvar_difference,
)
from formjax.tuning import (
    EmpiricalObjective,
    GainScaleObjective,
    check_differentiable,
    check_risk,
    finite_difference_gradient,
    risk_statistic,
)

STATS = ("mean", "cvar", "exceedance")
X_THEOREM1 = np.array([6.0, 0.03, 400.0, 1e-2])


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-300)


# -- the statistics ----------------------------------------------------------------------


def test_smooth_cvar_lies_between_cvar_and_its_smoothing_bound():
    b = np.random.default_rng(0).gamma(2.0, 1.0, 200)
    for alpha in (0.5, 0.9, 0.95):
        exact = cvar(b, alpha)  # sort-based reference, NumPy
        assert float(risk_statistic(jnp.asarray(b), "cvar", alpha=alpha, temperature=0.0)) == (
            pytest.approx(exact, rel=1e-14)
        )
        T = 0.01
        smooth = float(risk_statistic(jnp.asarray(b), "cvar", alpha=alpha, temperature=T))
        # RU minimum over t is below the exact top-k mean for a non-integer (1-a) R only
        # through the fractional run; it never exceeds the bound with T log 2 / (1 - a)
        ru = min(t + np.mean(np.maximum(b - t, 0)) / (1 - alpha) for t in np.sort(b))
        assert ru - 1e-12 <= smooth <= ru + T * math.log(2) / (1 - alpha) + 1e-12


def test_exceedance_statistic_counts_and_smooths():
    b = jnp.asarray([0.1, 0.2, 0.3, 0.4])
    assert float(risk_statistic(b, "exceedance", threshold=0.25, temperature=0.0)) == 0.5
    s = float(risk_statistic(b, "exceedance", threshold=0.25, temperature=0.01))
    ref = np.mean(1 / (1 + np.exp(-(np.asarray(b) - 0.25) / 0.01)))
    assert s == pytest.approx(ref, rel=1e-13)


def test_smooth_cvar_gradient_matches_central_differences():
    b0 = np.random.default_rng(1).normal(1.0, 0.3, 64)
    f = jax.jit(lambda v: risk_statistic(v, "cvar", alpha=0.9, temperature=0.05))
    g = np.asarray(jax.grad(f)(jnp.asarray(b0)))
    idx = [0, 7, 33]
    fd = finite_difference_gradient(f, b0, rel_step=1e-5, indices=idx)
    assert np.all(_rel(g[idx], fd) < 1e-6), (g[idx], fd)
    assert g.sum() == pytest.approx(1.0, rel=1e-9)  # CVaR is translation-equivariant


def test_bootstrap_cvar_interval_contains_the_estimate():
    x = np.random.default_rng(2).exponential(1.0, 2000)
    est, lo, hi = bootstrap_cvar(x, 0.95, n_boot=400, seed=0)
    assert est == pytest.approx(cvar(x, 0.95)) and lo < est < hi
    # the exponential's CVaR_0.95 is 1 + log(20)
    assert lo < 1 + math.log(20) < hi


def test_paired_cvar_difference_sees_a_shift_the_separate_intervals_miss():
    rng = np.random.default_rng(3)
    x = rng.exponential(1.0, 2000)
    y = 0.9 * x + 0.01 * rng.standard_normal(x.size)  # the same runs, 10 % lower, correlated
    est, lo, hi = paired_bootstrap_cvar_difference(x, y, 0.95, n_boot=400, seed=0)
    assert est == pytest.approx(cvar(y, 0.95) - cvar(x, 0.95)) and lo < est < hi < 0
    # the separate intervals overlap: only the pairing resolves the difference
    _, xlo, _ = bootstrap_cvar(x, 0.95, n_boot=400, seed=0)
    _, _, yhi = bootstrap_cvar(y, 0.95, n_boot=400, seed=0)
    assert yhi > xlo
    # the same sample against itself: exactly zero; independent samples: the interval
    # straddles zero
    assert paired_bootstrap_cvar_difference(x, x, 0.95, n_boot=50) == (0.0, 0.0, 0.0)
    z = rng.exponential(1.0, 2000)
    _, lo, hi = paired_bootstrap_cvar_difference(x, z, 0.95, n_boot=400, seed=0)
    assert lo < 0 < hi
    with pytest.raises(ValueError, match="paired"):
        paired_bootstrap_cvar_difference(x, x[:10], 0.95)
    with pytest.raises(TypeError, match="n_bot"):
        paired_bootstrap_cvar_difference(x, x, 0.95, n_bot=10)
    # its defaults are bootstrap_cvar's
    sig = inspect.signature(bootstrap_cvar).parameters
    assert {k: sig[k].default for k in _BOOTSTRAP} == _BOOTSTRAP


# -- refusals ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(alpha=1.5), r"`alpha` must lie in \(0, 1\)"),
        (dict(alpha=0.0), r"`alpha` must lie in \(0, 1\)"),
        (dict(threshold=-0.1), "`threshold` must be"),
        (dict(effort_weight=-1.0), "`energy_weight` must be"),
        (dict(statistic="exceedance"), "`threshold` is required"),
        (dict(statistic="median"), "`statistic` must be one of"),
    ],
)
def test_bad_risk_options_are_refused(kw, match):
    args = dict(statistic="cvar", alpha=0.9, threshold=None, effort_weight=0.0)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        check_risk(args["statistic"], args["alpha"], args["threshold"], args["effort_weight"])


def test_saturation_is_refused_before_anything_is_compiled():
    with pytest.raises(ValueError, match="cannot differentiate through actuator saturation"):
        check_differentiable(Uncertainty(u_max=2.0))
    with pytest.raises(ValueError, match="cannot differentiate through actuator saturation"):
        EmpiricalObjective(paper_example().system, uncertainty=Uncertainty(u_max=2.0))
    check_differentiable(Uncertainty(failure_rate=0.2, process_noise=0.1))  # accepted


# -- pathwise gradients vs central differences -----------------------------------------------


def _value_and_jacobian(per_run_params):
    """``fn(x, threshold, t_exc) -> (risks, ok, jacobian, soft bounds)``: every statistic
    (and the mean energy) of the per-run soft bounds and their Jacobian, one compile."""

    def risks(x, threshold, t_exc):
        soft, energy, finite, _ = per_run_params(x)
        out = [risk_statistic(soft, s, alpha=0.7, temperature=0.05) for s in STATS[:2]]
        out.append(risk_statistic(soft, "exceedance", threshold=threshold, temperature=t_exc))
        v = jnp.stack([*out, jnp.mean(energy)])
        return v, (v, jnp.all(finite), soft)

    def both(x, threshold, t_exc):
        jac, (v, ok, soft) = jax.jacfwd(risks, has_aux=True)(x, threshold, t_exc)
        return v, ok, jac, soft

    return jax.jit(both)


def _check_against_fd(fn, x, free, rel_step=1e-4):
    """The exceedance threshold at the second-smallest run, temperature the runs' spread
    (so its sigmoid is not flat); then the Jacobian against central differences."""
    soft0 = np.sort(np.asarray(fn(jnp.asarray(x), 0.0, 1.0)[3]))
    thr, t_exc = float(soft0[1]), float(np.std(soft0))
    _, ok, jac, _ = fn(jnp.asarray(x), thr, t_exc)
    assert bool(ok)
    jac = np.asarray(jac)
    for i in free:
        h = rel_step * abs(x[i])
        xp, xm = np.array(x, float), np.array(x, float)
        xp[i] += h
        xm[i] -= h
        vp, vm = (np.asarray(fn(jnp.asarray(y), thr, t_exc)[0]) for y in (xp, xm))
        fd = (vp - vm) / (2 * h)
        assert np.all(_rel(jac[:, i], fd) < 1e-4), (i, jac[:, i], fd)
        assert np.all(np.abs(jac[:, i]) > 0), (i, jac[:, i])  # no statistic is flat here
    return thr, t_exc


def test_risk_gradients_theorem1_path_uncertain_loop():
    """c, kappa, p1 through Theorem 1 at the design gamma, the plant under link failures
    and process noise; every statistic against central differences."""
    ex = paper_example()
    unc = Uncertainty(failure_rate=0.5, recovery_rate=1.0, process_noise=0.02)
    obj = EmpiricalObjective(
        ex.system, runs=4, seed=5, uncertainty=unc, options=EngineOptions(horizon=2.0, tail=1.0)
    )
    K, L, _ = obj.gains(X_THEOREM1)
    obj.ensure_dt(obj.params(X_THEOREM1, np.asarray(K), np.asarray(L)))

    def per_run(x):
        K, L, _ = obj.gains(x)
        return obj.per_run(obj.params(x, K, L))

    fn = _value_and_jacobian(per_run)
    _check_against_fd(fn, X_THEOREM1, free=(0, 1, 2))


def test_risk_gradients_gain_scale_path_nominal_loop():
    """c and the observer scale with fixed gain shapes, nominal loop (static engine)."""
    ex = paper_example()
    obj = GainScaleObjective(
        ex.system,
        ex.params.K,
        ex.params.observer_gain,
        runs=4,
        seed=5,
        options=EngineOptions(horizon=4.0, tail=2.0),
    )
    x = np.array([6.0, 1.0])
    obj.ensure_dt(obj.params(x))
    fn = _value_and_jacobian(lambda y: obj.per_run(obj.params(y)))
    thr, t_exc = _check_against_fd(fn, x, free=(0, 1))
    # the objective's own jitted path gives the same gradient as the composed one
    obj.statistic, obj.alpha, obj.risk_temperature = "cvar", 0.7, 0.05
    _, g, _ = obj.value_and_grad(x, "forward")
    np.testing.assert_allclose(
        np.asarray(g), np.asarray(fn(jnp.asarray(x), thr, t_exc)[2])[1], rtol=1e-10
    )


def test_random_topology_runs_on_the_static_engine_with_a_study_s_graphs():
    """A graph per run and no other uncertainty: the training runs are the static engine's
    per-run graphs on the exponential kernel (the step a study chooses), each run a study's
    run (same graph, same bound), and every statistic's gradient in (c, s) matches central
    differences; reverse mode, which cannot differentiate the per-run matrix functions, is
    refused before anything runs."""
    from formjax import InitialConditions, RandomDigraph
    from formjax.montecarlo import run_study

    ex = paper_example()
    initial = InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2.0))
    options = EngineOptions(horizon=4.0, tail=2.0)
    obj = GainScaleObjective(
        ex.system, ex.params.K, ex.params.observer_gain, runs=6, seed=5, initial=initial,
        options=options,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"reverse.*per-run matrix functions"):
        obj.value_and_grad(np.array([6.0, 1.0]), "reverse")
    assert obj.step is None  # refused before the step was chosen
    x = np.array([6.0, 1.0])
    obj.ensure_dt(obj.params(x))
    assert obj.step.integrator == "exp" and obj.step.accuracy.met
    fn = _value_and_jacobian(lambda y: obj.per_run(obj.params(y)))
    _check_against_fd(fn, x, free=(0, 1))
    # the runs are the study's runs 0..5 of seed 5: its graphs and, at its step, its bounds
    study = run_study(
        ex.system, ex.params, runs=6, seed=5, initial=initial, options=obj.step, chunk=8
    ).metrics
    hard = np.asarray(jax.jit(lambda y: obj.per_run(obj.params(y))[3])(x))  # one program
    ok = np.asarray(study["graph_ok"], bool)
    np.testing.assert_array_equal(np.sort(obj.valid), np.flatnonzero(ok))
    np.testing.assert_allclose(hard, np.asarray(study["ultimate_bound"])[ok], rtol=1e-12)


def test_reverse_mode_with_checkpointed_intervals_matches_forward_on_uncertain_loop():
    """The uncertain kernel rematerialises each observation interval in reverse mode; the
    gradient is the forward-mode one (same realisations: link failures and noise)."""
    ex = paper_example()
    unc = Uncertainty(failure_rate=0.5, recovery_rate=1.0, process_noise=0.02)
    obj = GainScaleObjective(
        ex.system,
        ex.params.K,
        ex.params.observer_gain,
        runs=3,
        seed=5,
        uncertainty=unc,
        statistic="cvar",
        alpha=0.7,
        risk_temperature=0.05,
        options=EngineOptions(horizon=2.0, tail=1.0),
    )
    x = np.array([6.0, 1.0])
    lf, gf, _ = obj.value_and_grad(x, "forward")
    lr, gr, _ = obj.value_and_grad(x, "reverse")
    assert np.all(np.abs(np.asarray(gf)) > 0)
    np.testing.assert_allclose(float(lr), float(lf), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gr), np.asarray(gf), rtol=1e-9)


# -- the CLI: refusals before anything is computed ------------------------------------------


def _scenario(tmp_path, uncertainty: str):
    from formjax.scenario import paper_scenario_path

    text = open(paper_scenario_path(), encoding="utf-8").read()
    path = tmp_path / "s.toml"
    path.write_text(text + "\n[uncertainty]\n" + uncertainty + "\n", encoding="utf-8")
    return str(path)


@pytest.mark.parametrize(
    "extra, unc, match",
    [
        (
            ["--alpha", "1.5"],
            "failure_rate = 0.2",
            "argument --alpha: must be a number in the open",
        ),
        (["--effort-weight", "-1"], "failure_rate = 0.2", "argument --effort-weight: must be"),
        (["--threshold", "-0.1"], "failure_rate = 0.2", "argument --threshold: must be"),
        (["--objective", "exceedance"], "failure_rate = 0.2", "argument --threshold: is required"),
        ([], "u_max = 5.0", "cannot differentiate through actuator saturation"),
        (["--mode", "certified"], "failure_rate = 0.2", "robust tuning needs --mode empirical"),
    ],
)
def test_cli_refuses_bad_robust_input_with_exit_2(tmp_path, capsys, extra, unc, match):
    from formjax.cli import main

    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--scenario", _scenario(tmp_path, unc), "--out", str(out), *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert "ignores the scenario's [uncertainty]" not in err[0]
    assert not out.exists()  # nothing written


def test_cli_refuses_saturation_before_the_scenario_is_built(tmp_path, capsys, monkeypatch):
    from formjax.cli import main
    from formjax.cli import tune as tune_cmd

    def built(*a, **k):
        raise AssertionError("the scenario was built before the saturation refusal")

    monkeypatch.setattr(tune_cmd, "system_from_args", built)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--scenario", _scenario(tmp_path, "u_max = 5.0"), "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "argument --scenario: [uncertainty]: `uncertainty.u_max` = 5" in err[0]
    assert "cannot differentiate through actuator saturation" in err[0]
    assert not out.exists()
