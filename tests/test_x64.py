"""formjax with JAX's default float32 (x64 off), in a subprocess so this session keeps x64.

The library changes no global JAX config; the test suite, the CLI and the benchmarks turn
x64 on. Without it, the paper's example must still build, simulate and run a Monte Carlo
study (tolerances follow the dtype), a float64 tolerance is refused naming float64, and
every float64 workflow must say, once, that it computes in float32 and how to fix it.
"""

import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent(
    """
    import doctest, warnings
    import jax
    assert not jax.config.jax_enable_x64
    import formjax as fj
    from formjax._errors import PrecisionWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ex = fj.paper_example()
        fj.paper_example()
    mine = [w for w in caught if issubclass(w.category, PrecisionWarning)]
    assert len(mine) == 1, [str(w.message) for w in caught]
    text = str(mine[0].message)
    assert "FormationSystem" in text and "float32" in text, text
    assert "jax.config.update('jax_enable_x64', True)" in text, text
    assert ex.system.A.dtype.name == "float64"  # NumPy problem data stay float64
    assert round(float(ex.lemma.c_min), 2) == 5.55

    # the docstring example of paper_example passes without x64 too
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in doctest.DocTestFinder().find(fj.examples.paper_example):
        runner.run(test)
    assert runner.failures == 0 and runner.tries > 0

    # run_study warns before any computation (devices=99 then fails its own check)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fj.run_study(ex.system, ex.params, runs=8, devices=99)
        except ValueError as err:
            assert "`devices`" in str(err)
        else:
            raise AssertionError("devices=99 was accepted")
    mine = [w for w in caught if issubclass(w.category, PrecisionWarning)]
    assert len(mine) == 1 and "run_study" in str(mine[0].message), caught
    print("x64-off checks passed")

    # the paper's example simulated in float32: default tolerances follow the dtype, and a
    # float64 tolerance is refused up front, naming the way to float64
    import json, math
    import numpy as np
    from formjax._errors import PrecisionError
    warnings.simplefilter("ignore", PrecisionWarning)
    y0 = fj.sample_run(jax.random.PRNGKey(0), 0, ex.system, ex.initial)
    from formjax.simulate import simulate
    traj = simulate(ex.system, ex.params, y0, HORIZON, n_save=401)
    assert traj.error_norm.dtype.name == "float32"
    assert int(traj.status) == 0, traj.message
    try:
        simulate(ex.system, ex.params, y0, HORIZON, rtol=1e-8)
    except PrecisionError as err:
        assert "below what float32 resolves" in str(err) and "jax_enable_x64" in str(err), err
    else:
        raise AssertionError("rtol=1e-8 was accepted in float32")

    # a 256-run study: the step choice's tolerance is raised to float32's round-off floor
    opts = fj.EngineOptions(horizon=20.0, tail=5.0)
    res = fj.run_study(ex.system, ex.params, runs=256, options=opts)
    s = res.summary
    assert s["count"] == 256 and s["failures"] == 0, s
    acc = s["accuracy"]
    assert acc["rtol"] >= math.sqrt(np.finfo(np.float32).eps) > opts.rtol, acc
    assert acc["estimated_error"] <= acc["rtol"] and "float32" in acc["note"], acc
    assert np.all(np.isfinite(res.ultimate_bound)) and res.ultimate_bound.size >= 200
    leaves = [np.asarray(a, dtype=np.float64).tolist() for a in y0]
    out = {"y0": leaves, "tail_max": float(traj.tail_max(TAIL))}
    print("RESULT " + json.dumps(out))
    """
)
HORIZON, TAIL = 40.0, 10.0
SCRIPT = SCRIPT.replace("HORIZON", repr(HORIZON)).replace("TAIL)", f"{TAIL!r})")


def test_paper_example_and_run_study_without_x64():
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "x64-off checks passed" in proc.stdout

    # the float32 run against a float64 reference (this process has x64) from the same y0
    import json

    import formjax as fj
    from formjax.simulate import simulate

    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    got = json.loads(line[len("RESULT ") :])
    ex = fj.paper_example()
    y0 = fj.State(*(np.asarray(a) for a in got["y0"]))
    ref = simulate(ex.system, ex.params, y0, HORIZON, n_save=401, rtol=1e-10, atol=1e-10)
    assert bool(ref.ok)
    # float32's accuracy, not float64's: ||e|| is a difference of states some 30 times
    # larger, so its round-off is about 1e-4 relative after a few thousand steps
    want = float(ref.tail_max(TAIL))
    assert abs(got["tail_max"] - want) <= 1e-3 * want, (got["tail_max"], want)
