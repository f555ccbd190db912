"""Uncertainty models against references formjax did not produce.

The reference closed loop below is written from the paper's equations (5), (6), (1), (2)
for the Section 5 example (ring formation in closed form, Bbar = pinv(B)), with the
perturbed plant, the saturation and the run's graph on each switching interval; it is
integrated by diffrax (Dopri8) or scipy (DOP853) at tight tolerances. The studies'
per-run realisations are rebuilt from the study key with :func:`run_inputs`, so the
comparison also checks that runs are reproducible from their keys.
"""

import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import formjax as fj
from formjax import uncertainty as U
from formjax.metrics import metrics_from_samples
from formjax.montecarlo import _manifest, _start
from formjax.scenario import paper_scenario_path

H, TAIL, DT, OBS = 4.0, 2.0, 0.00625, 0.05
# integrator "rk4": run_study keeps parametric studies on the fixed-step kernel under test
# here (with "auto" they run on the batched engine, tests/test_parametric_exp.py)
OPT = fj.EngineOptions(horizon=H, tail=TAIL, dt=DT, check_dt=False, integrator="rk4")
INITIAL = fj.InitialConditions(graphs=fj.RandomDigraph(n_followers=4, mean_in_degree=2.0))
N_OBS = round(H / OBS)
GRID = np.arange(N_OBS + 1) * OBS
COMPARED = ("ultimate_bound", "peak_error", "final_error", "peak_observer_error", "control_energy")


def ref_rhs(xp, t, y, a, dA, dB, S_true, gamma, u_max, P):
    """The perturbed, saturated loop for the paper example; returns (y', e, w_til, u)."""
    A, B, F, S, K, Lo, c = P
    x0, x = y[:2], y[2:10].reshape(4, 2)
    w, eta = y[10:18].reshape(4, 2), y[18:].reshape(4, 2)
    ang = t + xp.arange(4) * (math.pi / 2)
    d = xp.stack([xp.sin(ang) - xp.cos(ang), 2 * xp.sin(ang)], axis=-1)
    dd = xp.stack([xp.cos(ang) + xp.sin(ang), 2 * xp.cos(ang)], axis=-1)
    lap = xp.diag(xp.sum(a, axis=1)) - a
    L1, l2 = lap[1:, 1:], lap[1:, 0]
    z = L1 @ (x - d) + l2[:, None] * x0[None, :]
    w_hat = eta + z @ Lo.T
    u = c * z @ K.T + (dd - d @ A.T) @ np.linalg.pinv(np.asarray(B)).T - w_hat @ F.T
    us = xp.clip(u, -u_max, u_max)
    dx = (
        xp.einsum("iab,ib->ia", A[None] + dA, x)
        + xp.einsum("iab,ib->ia", B[None] + dB, us + w @ F.T)
        + gamma * xp.sin(x)
    )
    deta = eta @ S.T + z @ (S @ Lo - Lo @ A).T - c * (L1 @ z) @ (Lo @ B @ K).T
    dy = xp.concatenate(
        [A @ x0 + gamma * xp.sin(x0), dx.ravel(), (w @ S_true.T).ravel(), deta.ravel()]
    )
    return dy, x - d - x0[None, :], w_hat - w, us


def consts(paper):
    s, p = paper.system, paper.params
    return tuple(np.asarray(m, float) for m in (s.A, s.B, s.F, s.S, p.K, p.observer_gain, p.c))


def flat(y):
    return np.concatenate([np.ravel(np.asarray(v)) for v in (y.leader, y.x, y.w, y.eta)])


@pytest.fixture(scope="module")
def diffrax_piecewise(paper):
    """A jitted run of the reference loop over the obs grid, graph constant per interval."""
    P = tuple(jnp.asarray(m) for m in consts(paper))

    def run(y0, seq, dA, dB, S_true, gamma, u_max):
        def interval(y, j):
            args = (seq[j], dA, dB, S_true, gamma, u_max)
            term = diffrax.ODETerm(lambda t, y, a: ref_rhs(jnp, t, y, *a, P)[0])
            sol = diffrax.diffeqsolve(
                term,
                diffrax.Dopri8(),
                j * OBS,
                (j + 1) * OBS,
                OBS / 4,
                y,
                args=args,
                stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-12),
                max_steps=4096,
            )
            y1 = sol.ys[-1]
            _, e, wt, u = ref_rhs(jnp, (j + 1) * OBS, y1, *args, P)
            return y1, (e, wt, u)

        _, e0, wt0, u0 = ref_rhs(jnp, 0.0, y0, seq[0], dA, dB, S_true, gamma, u_max, P)
        _, (e, wt, u) = jax.lax.scan(interval, y0, jnp.arange(N_OBS))
        return tuple(jnp.concatenate([a[None], b]) for a, b in ((e0, e), (wt0, wt), (u0, u)))

    return jax.jit(run)


def realisation(paper, unc, seed, run):
    key = jax.random.PRNGKey(seed)
    values = unc.values(paper.params)
    y0, real, ok, _ = U.run_inputs(paper.system, INITIAL, values, key, _start(run), OBS)
    return y0, real, bool(ok)


def study(paper, unc, seed=5):
    res = fj.run_study(
        paper.system,
        paper.params,
        runs=8,
        seed=seed,
        initial=INITIAL,
        options=OPT,
        uncertainty=unc,
        devices=1,
    )
    return res.metrics


def reference_metrics(e, wt, u):
    return metrics_from_samples(GRID, e, wt, u, horizon=H, tail=TAIL)


def check_runs(paper, unc, metrics, reference, runs, rtol):
    for r in runs:
        y0, real, ok = realisation(paper, unc, 5, r)
        assert ok and not metrics["failed"][r]
        ref = reference_metrics(*reference(r, y0, real))
        for name in COMPARED:
            np.testing.assert_allclose(metrics[name][r], ref[name], rtol=rtol, err_msg=name)


# RK4 at dt = 0.00625 against Dopri8 at 1e-11. Measured when writing the test (run 0 of
# the link-failure study): the kernel's ultimate bound is 5.770483 / 5.769988 / 5.769970
# at dt = 0.0125 / 0.00625 / 0.003125 and Dopri8 gives 5.769969, i.e. 3e-6 relative at
# this dt (RK4's fourth order: the differences shrink 27x per halving); rtol 5e-5 leaves
# a 15x margin and still catches a graph sequence off by one interval (~1e-2)


def test_link_failures_random_topology_and_weights_match_diffrax(paper, diffrax_piecewise):
    unc = fj.Uncertainty(failure_rate=0.5, recovery_rate=2.0, edge_weights=(0.5, 1.5))
    m = study(paper, unc)
    downs = []

    def reference(r, y0, real):
        seq = U.link_sequence(real, N_OBS)
        exists = np.asarray(real.adjacency) > 0
        down = np.mean(np.sum(exists[None] & (np.asarray(seq) == 0), axis=(1, 2)) / exists.sum())
        downs.append(float(down))
        np.testing.assert_allclose(m["link_down_fraction"][r], downs[-1], rtol=1e-12)
        return diffrax_piecewise(
            jnp.asarray(flat(y0)), seq, real.dA, real.dB, real.S_true, real.gamma, jnp.inf
        )

    runs = [r for r in range(8) if m["graph_ok"][r]][:2]
    check_runs(paper, unc, m, reference, runs, 5e-5)
    assert max(downs) > 0.05  # links did fail on these runs
    # the runs' graphs differ from the nominal one and from each other
    adj = [np.asarray(realisation(paper, unc, 5, r)[1].adjacency) for r in runs]
    assert not np.allclose(adj[0], adj[1])
    assert np.all((adj[0] == 0) | ((adj[0] >= 0.5) & (adj[0] <= 1.5)))


@pytest.mark.parametrize("kind", ["gaussian", "interval"])
def test_parametric_perturbation_matches_diffrax(paper, diffrax_piecewise, kind):
    unc = fj.Uncertainty(
        A_scale=0.1, B_scale=0.1, frequency=0.3, gamma=(0.0, 0.08), perturbation=kind
    )
    m = study(paper, unc)

    def reference(r, y0, real):
        if kind == "interval":
            assert np.max(np.abs(real.dA)) <= 0.1 and np.max(np.abs(real.dB)) <= 0.1
        assert np.max(np.abs(real.dA)) > 0.01 and 0 <= real.gamma <= 0.08
        seq = jnp.broadcast_to(real.adjacency, (N_OBS, 5, 5))
        return diffrax_piecewise(
            jnp.asarray(flat(y0)), seq, real.dA, real.dB, real.S_true, real.gamma, jnp.inf
        )

    runs = [r for r in range(8) if m["graph_ok"][r]][:2]
    check_runs(paper, unc, m, reference, runs, 5e-5)
    # the true disturbance frequency moved: S_true = (1 + delta) S
    assert np.ptp(m["frequency_scale"]) > 0.05 and np.ptp(m["gamma"]) > 0.01


def test_saturation_matches_scipy(paper):
    unc = fj.Uncertainty(u_max=3.0)
    m = study(paper, unc)
    P = consts(paper)
    r = next(r for r in range(8) if m["graph_ok"][r])
    y0, real, _ = realisation(paper, unc, 5, r)
    a = np.asarray(real.adjacency)
    zero = np.zeros((4, 2, 2)), np.zeros((4, 2, 1))
    args = (a, *zero, np.asarray(paper.system.S), 0.03, 3.0, P)
    sol = scipy.integrate.solve_ivp(
        lambda t, y: ref_rhs(np, t, y, *args)[0],
        (0.0, H),
        flat(y0),
        method="DOP853",
        t_eval=GRID,
        rtol=1e-12,
        atol=1e-12,
    )
    outs = [ref_rhs(np, t, y, *args) for t, y in zip(sol.t, sol.y.T, strict=True)]
    e, wt, u = (np.stack([o[i] for o in outs]) for i in (1, 2, 3))
    unclipped = ref_rhs(np, 0.0, flat(y0), *args[:4], 0.03, np.inf, P)[3]
    assert np.max(np.abs(unclipped)) > 3.0  # the limit binds
    assert np.max(np.abs(u)) <= 3.0
    ref = reference_metrics(e, wt, u)
    # a fixed step across the kinks of the clip loses RK4's order: measured when writing
    # the test, the kernel's ultimate bound of this run is 22.751307 / 22.753622 /
    # 22.753611 at dt = 0.00625 / 0.003125 / 0.0015625 and DOP853 gives 22.753496 (9.6e-5
    # relative at this dt); rtol 5e-4 leaves a 5x margin, far below what an unsaturated or
    # wrongly clipped plant changes (O(1))
    for name in COMPARED:
        np.testing.assert_allclose(m[name][r], ref[name], rtol=5e-4, err_msg=name)


# --- noise -------------------------------------------------------------------------------

NOISE_OPT = fj.EngineOptions(horizon=H, tail=TAIL, dt=OBS / 8, check_dt=False)
SIG_P, SIG_M = 0.05, 0.02


@pytest.fixture(scope="module")
def noisy_batch(paper):
    """The kernel vmapped over runs with given Brownian increments (gamma = 0 allowed)."""
    unc = fj.Uncertainty(process_noise=SIG_P, measurement_noise=SIG_M)
    values = unc.values(paper.params)

    def one(params, real, y0, inc):
        series, _, _ = U.simulate_run(
            paper.system, params, real, y0, values, NOISE_OPT, noisy=True, increments=inc
        )
        return series[0]

    return unc, values, jax.jit(jax.vmap(one, in_axes=(None, None, None, 0)))


def test_noise_linear_covariance_matches_lyapunov(paper, noisy_batch):
    _, values, run = noisy_batch
    system, params = paper.system, paper.params._replace(gamma=0.0)
    adj = jnp.asarray(system.adjacency, float)
    real = U.sample_realisation(system, values, jax.random.PRNGKey(1), adj, OBS)
    real = real._replace(gamma=jnp.asarray(0.0))
    d0 = system.formation(0.0)
    y0 = fj.State(leader=jnp.zeros(2), x=d0, w=jnp.zeros((4, 2)), eta=jnp.zeros((4, 2)))
    B_runs, k = 256, 8
    h = OBS / k
    inc = jax.random.normal(jax.random.PRNGKey(2), (B_runs, N_OBS, k, 2, 4, 2)) * math.sqrt(h)
    ne = np.asarray(run(params, real, y0, inc))
    # the error system (14)/(16) with the noise, built here with np.kron: e gets
    # SIG_P dW_p + B (cK - F L) SIG_M dW_m, w_til gets (L1 (x) L) de plus the observer's
    # (S L - L A) SIG_M dW_m - c (L1 (x) L B K) SIG_M dW_m
    A, B, F, S, K, Lo, c = consts(paper)
    L1, I4 = np.asarray(system.L1), np.eye(4)
    M = np.block(
        [
            [np.kron(I4, A) + c * np.kron(L1, B @ K), -np.kron(I4, B @ F)],
            [np.zeros((8, 8)), np.kron(I4, S) - np.kron(L1, Lo @ B @ F)],
        ]
    )
    Ge = np.hstack([SIG_P * np.eye(8), SIG_M * np.kron(I4, B @ (c * K - F @ Lo))])
    Gw = np.kron(L1, Lo) @ Ge + np.hstack(
        [np.zeros((8, 8)), SIG_M * (np.kron(I4, S @ Lo - Lo @ A) - c * np.kron(L1, Lo @ B @ K))]
    )
    G = np.vstack([Ge, Gw])
    Pinf = scipy.linalg.solve_continuous_lyapunov(M, -G @ G.T)
    tail = GRID >= H - TAIL
    expected = []
    for t in GRID[tail]:  # Cov(t) = P - e^{Mt} P e^{M^T t} from a deterministic start
        E = scipy.linalg.expm(M * t)
        expected.append(np.trace((Pinf - E @ Pinf @ E.T)[:8, :8]))
    expected = np.mean(expected)
    y = np.mean(ne[:, tail] ** 2, axis=1)  # one value per run: runs are independent
    se = np.std(y, ddof=1) / math.sqrt(B_runs)
    # 5 standard errors: a false alarm has probability < 1e-6 under the CLT; the scheme's
    # covariance bias at x = |lambda| h = 0.37 for the fastest mode is ~1 % of that mode
    # alone (x^2 / 12), far below 5 SE (about 15 % of the mean here)
    assert abs(y.mean() - expected) < 5 * se, (y.mean(), expected, se)
    assert 5 * se < 0.25 * expected  # the test has power: a 25 % error is detected
    # the stationary limit is near: the transient term is a small part of Cov(T)
    assert expected > 0.5 * np.trace(Pinf[:8, :8])


def test_batched_kernel_converges_to_diffrax_sde_on_the_same_brownian_path(paper):
    unc = fj.Uncertainty(process_noise=0.2, measurement_noise=0.05)
    values = unc.values(paper.params)
    system, params = paper.system, paper.params
    real = U.sample_realisation(
        system, values, jax.random.PRNGKey(3), jnp.asarray(system.adjacency, float), OBS
    )
    y0 = paper.initial.sample(jax.random.PRNGKey(4), system)
    T = 1.0
    ts = jnp.arange(1, round(T / OBS) + 1) * OBS
    sol, tree = U.simulate_sde(
        system,
        params,
        real,
        y0,
        values,
        T,
        key=jax.random.PRNGKey(5),
        dt=OBS / 64,
        ts=ts,
        tol=OBS / 256,
    )
    e_ref = np.asarray(
        jax.vmap(lambda t, x, l: jnp.linalg.norm(x - system.formation(t) - l[None]))(
            ts, sol.ys.x, sol.ys.leader
        )
    )
    errs = []
    for k in (2, 4):
        o = fj.EngineOptions(horizon=T, tail=T / 2, dt=OBS / k, check_dt=False)
        h = OBS / k
        t0 = (jnp.arange(round(T / OBS))[:, None] * k + jnp.arange(k)[None]) * h
        inc = jax.vmap(jax.vmap(lambda a, h=h: tree.evaluate(a, a + h)))(t0)
        series, _, _ = U.simulate_run(
            system, params, real, y0, values, o, noisy=True, increments=inc
        )
        errs.append(np.max(np.abs(np.asarray(series[0][1:]) - e_ref)))
    # strong order 1: halving the step roughly halves the pathwise error
    assert errs[1] < 0.7 * errs[0], errs
    assert errs[1] < 1e-2 * np.max(e_ref), errs


# --- devices and blocks ---------------------------------------------------------------------

DEV_UNC = fj.Uncertainty(failure_rate=0.5, recovery_rate=1.0, process_noise=0.05)
DEV_OPT = fj.EngineOptions(horizon=2.0, tail=1.0, dt=OBS / 4, check_dt=False)
TWO_DEVICES = """
import sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
import numpy as np
import formjax as fj
ex = fj.paper_example()
unc = fj.Uncertainty(failure_rate=0.5, recovery_rate=1.0, process_noise=0.05)
opt = fj.EngineOptions(horizon=2.0, tail=1.0, dt=0.05 / 4, check_dt=False)
r = fj.run_study(ex.system, ex.params, runs=256, seed=7, options=opt, uncertainty=unc,
                 devices=2)
t = r.summary["timing"]
assert (t["devices"], t["chunk"], t["block"]) == (2, 256, 256), t  # 128 runs per device
np.savez(sys.argv[1], **r.metrics)
"""


def test_uncertain_runs_do_not_depend_on_devices_or_blocks(paper, tmp_path, monkeypatch):
    """Link failures and process noise: the runs of one device in blocks of 8 (chunks of
    256 or of 8) and of two devices in one block of 256 (128 runs each) are the same bit
    for bit, every column; another seed and run count reuse the compiled block. (XLA:CPU
    rounds a reduction over many rows differently from one over few: 128 rows of 41
    observations are past that size, 8 are not.)"""
    import os
    import subprocess
    import sys

    import formjax.chunks as chunks
    import formjax.engine as fe

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "two.npz"
    env = dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu")
    two = subprocess.Popen([sys.executable, "-c", TWO_DEVICES, str(out)], env=env)

    monkeypatch.setattr(chunks, "_BLOCKS", {})  # the largest block is chosen again ...
    monkeypatch.setattr(chunks, "CPU_BLOCK_ENTRIES", 8 * fe.state_size(paper.system))  # ... as 8

    def run(**kw):
        kw = dict(dict(runs=256, seed=7), **kw)
        res = fj.run_study(
            paper.system, paper.params, options=DEV_OPT, uncertainty=DEV_UNC, devices=1, **kw
        )
        return res.metrics, res.summary["timing"]

    one, t_one = run()
    assert (t_one["chunk"], t_one["block"]) == (256, 8)
    eights, t_eights = run(runs=24, chunk=8)
    assert (t_eights["chunk"], t_eights["block"], t_eights["compile_s"]) == (8, 8, 0.0)
    _, t_other = run(runs=11, seed=12)  # another study: the same block again
    assert t_other["block"] == 8 and t_other["compile_s"] == 0.0
    assert two.wait(timeout=300) == 0
    for other in (eights, dict(np.load(out))):
        assert set(other) == set(one)
        n = other["run"].size
        for k in one:
            np.testing.assert_array_equal(other[k], one[k][:n], err_msg=k)
    # the models did act: links failed and the noise moved the runs apart
    assert one["link_down_fraction"].max() > 0.05 and not one["failed"].any()
    assert np.unique(one["ultimate_bound"]).size == 256


# --- validation and the study hooks -------------------------------------------------------


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"failure_rate": -1.0}, "failure_rate"),
        ({"failure_rate": float("nan")}, "failure_rate"),
        ({"recovery_rate": 0.0}, "recovery_rate"),
        ({"edge_weights": (0.0, 1.0)}, "edge_weights"),
        ({"edge_weights": (2.0, 1.0)}, "edge_weights"),
        ({"edge_weights": 1.0}, "edge_weights"),
        ({"process_noise": "0.1"}, "process_noise"),
        ({"measurement_noise": float("inf")}, "measurement_noise"),
        ({"perturbation": "uniform"}, "perturbation"),
        ({"A_scale": -0.1}, "A_scale"),
        ({"B_scale": True}, "B_scale"),
        ({"frequency": -0.2}, "frequency"),
        ({"gamma": (0.1, float("nan"))}, "gamma"),
        ({"u_max": 0.0}, "u_max"),
        ({"u_max": 1.0, "measurement_noise": 0.1}, "measurement_noise"),
        ({"rtol": 0.0}, "rtol"),
    ],
)
def test_bad_spec_names_the_argument(kw, name):
    with pytest.raises(ValueError, match=f"`{name}`") as err:
        fj.Uncertainty(**kw)
    assert "\n" not in str(err.value)


def test_run_study_checks_uncertainty_and_fingerprint(paper):
    with pytest.raises(ValueError, match="`uncertainty`"):
        fj.run_study(paper.system, paper.params, runs=8, uncertainty={"failure_rate": 1.0})
    with pytest.raises(ValueError, match="`n_traces`"):
        fj.run_study(paper.system, paper.params, runs=8, n_traces=2, uncertainty=fj.Uncertainty())
    with pytest.raises(ValueError, match=r"`dt`.*stability limit"):
        U.resolve_options(
            fj.EngineOptions(horizon=H, tail=TAIL, dt=0.05),
            paper.system,
            paper.params,
            fj.Uncertainty(),
        )
    s, p, i = paper.system, paper.params, paper.initial
    prints = {
        _manifest(s, p, OPT, i, 0, 8, u)["fingerprint"]
        for u in (
            None,
            fj.Uncertainty(),
            fj.Uncertainty(failure_rate=0.1),
            fj.Uncertainty(failure_rate=0.2),
        )
    }
    assert len(prints) == 4
    assert (
        _manifest(s, p, OPT, i, 0, 8)["fingerprint"]
        == _manifest(s, p, OPT, i, 0, 16)["fingerprint"]
    )


def test_scenario_uncertainty_table_reaches_the_montecarlo_command(tmp_path, monkeypatch):
    import formjax.montecarlo
    from formjax.cli import main

    text = open(paper_scenario_path()).read()
    text += (
        "\n[uncertainty]\nfailure_rate = 0.5\nrecovery_rate = 2.0\nedge_weights = [0.5, 1.5]\n"
        'random_topology = 2.0\nprocess_noise = 0.01\nperturbation = "interval"\n'
        "A_scale = 0.1\ngamma = [0.0, 0.05]\n"
    )
    path = tmp_path / "unc.toml"
    path.write_text(text)
    sc = fj.load_scenario(path)
    want = fj.Uncertainty(
        failure_rate=0.5,
        recovery_rate=2.0,
        edge_weights=(0.5, 1.5),
        process_noise=0.01,
        perturbation="interval",
        A_scale=0.1,
        gamma=(0.0, 0.05),
    )
    assert sc.uncertainty == want and sc.study_kwargs()["uncertainty"] == want
    assert sc.initial.graphs == fj.RandomDigraph(n_followers=4, mean_in_degree=2.0)
    seen = {}

    class Stop(Exception):
        pass

    def fake_run_study(*args, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(formjax.montecarlo, "run_study", fake_run_study)
    with pytest.raises(Stop):
        main(["montecarlo", "--scenario", str(path), "--runs", "8", "--out", str(tmp_path / "o")])
    assert seen["uncertainty"] == want and seen["initial"].graphs == sc.initial.graphs
    assert seen["n_traces"] == 0
