"""Smoke tests of the benchmark baselines (benchmarks/ in the repository, not the package).

The C kernel and both numba kernels must reproduce the NumPy RK4 reference run by run
(same algorithm, same step), the independent right-hand sides must equal formjax's vector
field, and the exponential integrator must agree with DOP853, on 4 runs over 2 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
if not (ROOT / "benchmarks" / "run_all.py").is_file():
    pytest.skip("benchmarks/ is not present (installed package only)", allow_module_level=True)
sys.path.insert(0, str(ROOT))

import formjax  # noqa: E402
from benchmarks.baselines import c_kernel  # noqa: E402
from benchmarks.baselines.numpy_rk4 import rk4_bounds  # noqa: E402
from benchmarks.baselines.reference import linear_form, reference_bounds  # noqa: E402
from benchmarks.problem import make_problem  # noqa: E402

H = 0.025


@pytest.fixture(scope="module")
def short():
    p = make_problem().with_(horizon=2.0, tail=1.0)
    return p, p.initial_states(4)


@pytest.fixture(scope="module")
def numpy_ref(short):
    p, y0 = short
    return rk4_bounds(p, y0, H)


def test_rhs_forms_match_formjax(short):
    _check_rhs_forms(*short, np.random.default_rng(0).uniform(0, 10, 3))


def test_generic_formation_rhs_forms_match_formjax():
    # the tanh-ramped ring of benchmarks/generic_forcing.py: its NumPy closed form (the
    # C kernel's tables and the DOP853 reference) against formjax's autodiff rate
    from benchmarks.generic_forcing import ramp_problem

    p = ramp_problem(horizon=2.0, tail=1.0)
    _check_rhs_forms(p, np.zeros((3, p.dim)), [0.7, 44.2, 46.1])


def _check_rhs_forms(p, y0, times):
    rng = np.random.default_rng(0)
    M, Dz, Dv, sin_idx = linear_form(p)
    for k, t in enumerate(times):
        y = y0[k] + rng.normal(size=p.dim)
        t = float(t)
        st = formjax.State(*(np.asarray(a) for a in p.split(y)))
        want = np.concatenate(
            [np.ravel(a) for a in formjax.dynamics.vector_field(t, st, (p.system, p.params))]
        )
        np.testing.assert_allclose(p.rhs(t, y), want, rtol=1e-12, atol=1e-11)
        d, dd = p.formation(t)
        v = (dd - d @ p.A.T) @ p.Bbar.T
        lin = M @ y + Dz @ d.ravel() + Dv @ v.ravel()
        lin[sin_idx] += p.gamma * np.sin(y[sin_idx])
        np.testing.assert_allclose(lin, want, rtol=1e-12, atol=1e-10)


def test_numpy_rk4_close_to_dop853(short, numpy_ref):
    p, y0 = short
    ref = reference_bounds(p, y0)
    np.testing.assert_allclose(numpy_ref, ref, rtol=1e-4)


def test_c_kernel_matches_numpy(short, numpy_ref):
    why = c_kernel.available()
    if why:
        pytest.skip(f"C kernel not tested: {why}")
    p, y0 = short
    k = c_kernel.CKernel(p, block=8)
    got = k.bounds(y0, H, threads=2)
    np.testing.assert_allclose(got, numpy_ref, rtol=1e-11)
    # a batch that is not a multiple of the block width, one thread
    np.testing.assert_allclose(k.bounds(y0[:3], H, threads=1), numpy_ref[:3], rtol=1e-11)


def test_numba_kernels_match_numpy(short, numpy_ref):
    from benchmarks.baselines.numba_rk4 import NumbaBlocksRK4, NumbaRK4

    p, y0 = short
    np.testing.assert_allclose(NumbaRK4(p).bounds(y0, H, threads=2), numpy_ref, rtol=1e-11)
    np.testing.assert_allclose(
        NumbaBlocksRK4(p).bounds(y0[:3], H, threads=2), numpy_ref[:3], rtol=1e-11
    )


def test_exponential_integrator_close_to_dop853(short):
    from benchmarks.baselines.expint import ExpIntegrator

    p, y0 = short
    ref = reference_bounds(p, y0)
    for exact in (True, False):
        got = ExpIntegrator(p, 0.05, exact_forcing=exact).bounds(y0)
        np.testing.assert_allclose(got, ref, rtol=1e-4)


def test_bench_command_reports_missing_checkout(tmp_path, monkeypatch):
    from formjax.cli import bench as _cmd_bench

    assert _cmd_bench.find_script() == ROOT / "benchmarks" / "run_all.py"
    with pytest.raises(FileNotFoundError, match=r"has no benchmarks/run_all\.py"):
        _cmd_bench.find_script(tmp_path)


def test_profile_step_sums_the_per_step_thunks(tmp_path, capsys):
    from benchmarks.profile_step import main

    out = main(
        [
            "--runs",
            "8",
            "--metrics",
            "bound",
            "--horizon",
            "3",
            "--top",
            "3",
            "--trace-dir",
            str(tmp_path),
        ]
    )
    assert out["thunks"] >= 3 and 0 < out["traced_s"]
    assert Path(out["trace"]).is_file() and str(tmp_path) in out["trace"]
    assert "thunks run once per step" in capsys.readouterr().out
