"""Tuning (issue 5): gradients of both losses vs central finite differences, forward vs
reverse mode, the optax loop's constraints and certificates, held-out evaluation, CLI.

The empirical objective here is deliberately small (4 runs, 4 s horizon, dense linear
form) so that it compiles once for the module; the finite differences call the same
loss at perturbed points, which re-solves the LMIs (12)-(13) there.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from formjax import InfeasibleLMIError, State, paper_example, synthesize
from formjax.engine import EngineOptions, flatten_state
from formjax.synthesis import check_certificate, theorem1_scalars
from formjax.tuning import (
    CertifiedObjective,
    DesignPoint,
    EmpiricalObjective,
    evaluate_designs,
    finite_difference_gradient,
    tune,
)

POINTS = [
    np.array([6.0, 0.03, 400.0, 1e-2]),
    np.array([6.5, 0.028, 450.0, 1e-2]),
    np.array([5.8, 0.032, 420.0, 1e-2]),
]
SMALL = EngineOptions(horizon=4.0, tail=2.0)


@pytest.fixture(scope="module")
def emp():
    ex = paper_example()  # the plant at gamma = 0.03; (K, L) from Theorem 1 at 0.005
    return EmpiricalObjective(ex.system, design_gamma=0.005, runs=4, seed=3, options=SMALL)


@pytest.fixture(scope="module")
def cert():
    return CertifiedObjective(paper_example(gamma=0.005).system)


@pytest.fixture(scope="module")
def emp_value(emp):
    return jax.jit(lambda x: emp.loss_and_aux(x)[0])


def _rel(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)) / np.maximum(np.abs(np.asarray(b)), 1e-300)


@pytest.mark.parametrize("i", range(3))
def test_empirical_gradient_matches_central_differences(emp, emp_value, i):
    x = POINTS[i]
    loss, grad, aux = emp.value_and_grad(x, "forward")
    assert np.isfinite(float(loss)) and int(aux["failed"]) == 0
    # the soft tail maximum lies between the tail mean and the hard maximum
    assert float(aux["soft_bound"]) <= float(aux["hard_bound"]) + 1e-15
    fd = finite_difference_gradient(emp_value, x, rel_step=1e-4)
    assert np.all(_rel(np.asarray(grad)[:3], fd) < 1e-4), (np.asarray(grad)[:3], fd)


@pytest.mark.parametrize("i", range(3))
def test_empirical_forward_and_reverse_agree(emp, i):
    lf, gf, _ = emp.value_and_grad(POINTS[i], "forward")
    lr, gr, _ = emp.value_and_grad(POINTS[i], "reverse")
    assert float(lf) == pytest.approx(float(lr), rel=1e-13)
    np.testing.assert_allclose(np.asarray(gr), np.asarray(gf), rtol=1e-8, atol=0)
    # forward mode restricted to the tuned scalars (what tune() uses)
    _, gs, _ = emp.value_and_grad(POINTS[i], "forward", indices=(0, 1, 2))
    np.testing.assert_allclose(np.asarray(gs)[:3], np.asarray(gf)[:3], rtol=1e-12)
    assert np.isnan(np.asarray(gs)[3])


@pytest.mark.parametrize("i", range(3))
def test_certified_gradient_matches_central_differences(cert, i):
    x = POINTS[i]
    val = jax.jit(lambda y: cert.loss_and_aux(y)[0])
    loss, gf, _ = cert.value_and_grad(x, "forward")
    _, gr, _ = cert.value_and_grad(x, "reverse")
    np.testing.assert_allclose(np.asarray(gr), np.asarray(gf), rtol=1e-9)
    # steps below ~1e-4 hit the noise floor of re-solving (about 1e-9 relative in the bound)
    fd = finite_difference_gradient(val, x, rel_step=2e-4, indices=(0, 1, 2, 3))
    assert np.all(_rel(gf, fd) < 1e-4), (gf, fd)
    # the loss is the NumPy synthesis' certified bound at that point
    des = synthesize(
        cert.system, c=x[0], kappa=x[1], p1=x[2], kappa1=x[3], gamma=0.005, q=cert.lemma
    )
    assert float(loss) == pytest.approx(des.bound.e_bound, rel=1e-8)


def test_gradient_finite_when_a_run_starts_with_zero_error(emp):
    """A run starting exactly on the formation has ||e(0)|| = 0 (the norm's kink)."""
    sys_ = emp.system
    N, n, _, s = sys_.dims
    d0 = sys_.formation(0.0, sys_.formation.params)
    y = State(leader=jnp.zeros(n), x=d0, w=jnp.zeros((N, s)), eta=jnp.zeros((N, s)))
    col = flatten_state(sys_, y)
    assert float(jnp.linalg.norm(sys_.formation_error(0.0, y, paper_example().params))) == 0.0
    Y0 = emp.Y0.at[:, 0].set(col)
    for mode in ("forward", "reverse"):
        loss, grad, _ = emp.value_and_grad(POINTS[0], mode, Y0=Y0)
        assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(grad))), mode


def test_cvar_statistic_is_mean_of_worst_runs():
    ex = paper_example()
    o = EmpiricalObjective(
        ex.system, runs=10, statistic="cvar", alpha=0.75, options=SMALL, risk_temperature=0.0
    )
    v = jnp.arange(10.0)
    assert float(o._statistic(v)) == pytest.approx(np.mean([7.0, 8.0, 9.0]))


def test_certified_tuning_decreases_bound_and_every_iterate_is_certified(cert):
    x0 = DesignPoint(6.0, 0.03, 400.0, 1e-2)
    res = tune(cert, x0, steps=6, learning_rate=0.5, tuned="c,kappa,p1")
    assert res.losses[-1] < res.losses[0]
    assert res.best_design.bound.e_bound < res.losses[0]
    # the big step size pushes candidates out of the feasible set: some are backtracked
    assert sum(h["backtracks"] for h in res.history) > 0
    for h in res.history:
        assert h["certificate_ok"]
        sc = theorem1_scalars(
            cert.system,
            cert.lemma,
            c=h["c"],
            kappa=h["kappa"],
            p1=h["p1"],
            gamma=0.005,
            kappa1=h["kappa1"],
        )
        des = synthesize(
            cert.system, c=h["c"], kappa=h["kappa"], p1=h["p1"], gamma=0.005, kappa1=h["kappa1"]
        )
        again = check_certificate(cert.system, des.W, des.M, sc, cert.lemma)
        assert again.ok and h["c"] >= cert.c_min
        assert h["certified_bound"] == pytest.approx(des.bound.e_bound, rel=1e-6)


def test_min_lmi_margin_keeps_iterates_inside(cert):
    x0 = DesignPoint(6.0, 0.03, 400.0, 1e-2)
    res = tune(cert, x0, steps=6, learning_rate=0.5, min_lmi_margin=1e-2)
    assert res.losses[-1] < res.losses[0]
    for h in res.history:
        assert max(h["lmi12_max_eig"], h["lmi13_max_eig"]) < -1e-2


def test_empirical_tuning_decreases_loss(emp):
    res = tune(emp, DesignPoint(*POINTS[0]), steps=3, learning_rate=0.1)
    assert res.stopped == "steps"
    assert res.losses[-1] < res.losses[0]
    assert all(h["certificate_ok"] for h in res.history)
    # gamma 0.03 > design gamma: the design's certificate does not cover the plant
    assert all(h["certified_bound"] is None for h in res.history)
    assert res.history[0]["design_certified_bound"] > 0
    cols = res.columns()
    assert cols["step"] == [0, 1, 2, 3] and len(cols["loss"]) == 4


def test_heldout_evaluation_and_plots(emp, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ex = paper_example()
    des = synthesize(ex.system, c=6.0, kappa=0.03, p1=400.0, gamma=0.005, kappa1=1e-2)
    designs = {"initial": des.params(ex.system, gamma=0.03), "published": ex.params}
    held = evaluate_designs(ex.system, designs, runs=6, seed=11, options=SMALL, chunk=4)
    assert held.names == ["initial", "published"]
    assert held.stats["initial"]["n"] == 6 and held.failed["initial"] == 0
    assert np.isfinite(held.improvement("published", "initial"))
    fig = held.plot(certified={"initial": des.bound.e_bound})
    fig.savefig(tmp_path / "b.png")
    plt.close(fig)
    res = tune(emp, DesignPoint(*POINTS[0]), steps=1)
    fig = res.plot()
    assert len(fig.axes) == 4
    plt.close(fig)


def test_heldout_runs_the_study_at_its_chosen_step():
    """Without uncertainty a held-out evaluation is the study of each design at the step
    the study's step choice picks (checked on its pilot runs): the same bounds bit for bit
    as run_study given those options."""
    from formjax.montecarlo import run_study

    ex = paper_example()
    held = evaluate_designs(ex.system, {"published": ex.params}, runs=6, seed=11, options=SMALL)
    chosen = SMALL.resolve(ex.system, ex.params)
    assert chosen.integrator == "exp" and held.dt == chosen.dt
    ref = run_study(ex.system, ex.params, runs=6, seed=11, options=chosen)
    np.testing.assert_array_equal(held.ultimate_bound["published"], ref.metrics["ultimate_bound"])


def test_bad_arguments_raise_clear_errors(emp, cert):
    x0 = DesignPoint(6.0, 0.03, 400.0, 1e-2)
    with pytest.raises(ValueError, match="`steps` must be an integer >= 0"):
        tune(cert, x0, steps=-1)
    with pytest.raises(ValueError, match="`tuned` must be a non-empty list"):
        tune(cert, x0, tuned=("c", "gain"))
    with pytest.raises(ValueError, match="`grad_mode` must be 'forward' or 'reverse'"):
        tune(cert, x0, grad_mode="sideways")
    with pytest.raises(ValueError, match="`learning_rate` must be finite and > 0"):
        tune(cert, x0, learning_rate=0.0)
    with pytest.raises(TypeError, match="`objective` must be a CertifiedObjective"):
        tune("loss", x0)
    with pytest.raises(ValueError, match="`kappa` must be finite and > 0"):
        DesignPoint(6.0, -1.0, 400.0, 1e-2)
    with pytest.raises(ValueError, match=r"`c` = 5 must exceed Lemma 1's bound c_min"):
        tune(cert, DesignPoint(5.0, 0.03, 400.0, 1e-2))
    with pytest.raises(InfeasibleLMIError, match="not certified by Theorem 1 at the design gamma"):
        tune(cert, DesignPoint(6.0, 0.03, 10.0, 1e-2))
    with pytest.raises(ValueError, match="`mode` must be 'forward' or 'reverse'"):
        cert.value_and_grad(POINTS[0], "backward")
    with pytest.raises(ValueError, match=r"`x` must be \[c, kappa, p1, kappa1\]"):
        cert.value_and_grad(POINTS[0][:3])
    with pytest.raises(ValueError, match=r"`Y0` must have shape \(26, R\)"):
        emp.value_and_grad(POINTS[0], Y0=jnp.zeros((25, 4)))
    ex = paper_example()
    with pytest.raises(ValueError, match="`runs` must be an integer >= 1"):
        EmpiricalObjective(ex.system, runs=0)
    with pytest.raises(ValueError, match=r"`statistic` must be one of \('mean', 'cvar', 'exc"):
        EmpiricalObjective(ex.system, statistic="median")
    with pytest.raises(ValueError, match=r"`alpha` must lie in \(0, 1\)"):
        EmpiricalObjective(ex.system, statistic="cvar", alpha=1.5)
    with pytest.raises(ValueError, match="`design_gamma` must be finite and > 0"):
        EmpiricalObjective(ex.system, design_gamma=0.0)
    with pytest.raises(ValueError, match="`temperature` must be finite and > 0"):
        EmpiricalObjective(ex.system, temperature=-1.0)
    with pytest.raises(ValueError, match="`designs` must name at least one design"):
        evaluate_designs(ex.system, {})
    with pytest.raises(ValueError, match="same gamma"):
        evaluate_designs(
            ex.system, {"a": ex.params, "b": ex.params._replace(gamma=np.float64(0.01))}
        )
    for bad in (0, 99, 1.5, True):
        with pytest.raises(ValueError, match="`devices` must be an integer from 1"):
            evaluate_designs(ex.system, {"a": ex.params}, devices=bad)


def test_cli_certified_mode(tmp_path, monkeypatch):
    import warnings

    from formjax import chunks
    from formjax.cli import main

    # the held-out runs are on the CLI's one device, as montecarlo's default: no note
    # that a script should split the CPU (the once-per-process note re-armed here)
    monkeypatch.setattr(chunks, "_WARNED_DEVICES", False)
    out = tmp_path / "tune"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(
            [
                "tune",
                "--steps",
                "2",
                "--mode",
                "certified",
                "--heldout",
                "4",
                "--eval-runs",
                "0",
                "--horizon",
                "4",
                "--tail",
                "2",
                "--out",
                str(out),
            ]
        )
    assert not [w for w in caught if "XLA CPU device" in str(w.message)]
    assert rc == 0
    names = {p.name for p in out.iterdir()}
    assert {"history.json", "history.parquet", "design.json", "heldout.json"} <= names
    assert {"tuning_history.png", "bound_before_after.png"} <= names
    hist = json.loads((out / "history.json").read_text())
    assert hist["mode"] == "certified" and len(hist["history"]) == 3
    design = json.loads((out / "design.json").read_text())
    assert design["certificate_covers_plant"] and design["design"]["certificate"]["ok"]
    import pyarrow.parquet as pq

    assert pq.read_table(out / "history.parquet").num_rows == 3


def test_serving_step_keeps_a_step_while_its_rule_holds_and_chooses_again_otherwise():
    """The tuner's step at a new design (tuning_objectives.serving_step): the same options
    object (nothing recompiles) while the step keeps the rule it was chosen by, a fresh
    choice for that design when it does not; an explicit dt is never replaced."""
    from formjax.engine import rk4_stability_limit
    from formjax.tuning_objectives import serving_step

    ex = paper_example()
    system, p = ex.system, ex.params
    stiff = system.make_params(20.0 * float(p.c), p.K, p.observer_gain)  # a faster loop
    # the accuracy choice: its step is kept at the design it was chosen for; a step that
    # the choice itself rejected there (too coarse) is replaced by the choice
    opts = EngineOptions(horizon=20.0, tail=10.0)
    chosen = serving_step(system, p, opts, None)
    assert chosen.accuracy.rule == "accuracy" and chosen.accuracy.met
    assert serving_step(system, p, opts, chosen) is chosen
    rejected = [h for h, err in chosen.accuracy.tried if not err <= chosen.accuracy.rtol]
    assert rejected, chosen.accuracy.tried
    coarse = dataclasses.replace(chosen, dt=max(rejected))
    again = serving_step(system, p, opts, coarse)
    assert again is not coarse and again.dt == chosen.dt
    # RK4's stability rule: kept while stable, chosen again (smaller) for a stiffer loop
    rule = EngineOptions(horizon=20.0, tail=10.0, integrator="rk4", step="stability")
    st = serving_step(system, p, rule, None)
    assert serving_step(system, p, rule, st) is st
    assert st.dt > st.safety * rk4_stability_limit(system, stiff)
    st2 = serving_step(system, stiff, rule, st)
    assert st2.dt < st.dt and st2.dt <= st2.safety * rk4_stability_limit(system, stiff)
    # the user's explicit step stays, whatever the design
    fixed = dataclasses.replace(rule, dt=st.dt)
    kept = serving_step(system, p, fixed, None)
    assert serving_step(system, stiff, fixed, kept) is kept
