"""formjax with JAX's default float32 (x64 off), in a subprocess so this session keeps x64.

The library changes no global JAX config; the test suite, the CLI and the benchmarks turn
x64 on. Without it, the paper's example must still build (tolerances follow the dtype)
and every float64 workflow must say, once, that it computes in float32 and how to fix it.
"""

import os
import subprocess
import sys
import textwrap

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
    """
)


def test_paper_example_and_run_study_without_x64():
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "x64-off checks passed" in proc.stdout
