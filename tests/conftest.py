"""Test configuration: float64 and strict rank promotion for the whole suite."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")


def _share_compiled_programs() -> None:
    """One persistent XLA compilation cache for this test session (tests only).

    Many tests, notebook kernels and CLI subprocesses compile identical programs; JAX's
    persistent cache lets each compile once per session. The directory is created by the
    first process (the pytest controller) and inherited by xdist workers and subprocesses
    through the environment; it is removed when the controller exits, so runs stay
    independent. Only compiled executables are cached, never results.
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import atexit
    import shutil
    import tempfile

    path = tempfile.mkdtemp(prefix="formjax-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    atexit.register(shutil.rmtree, path, ignore_errors=True)


_share_compiled_programs()


def _one_thread_per_worker() -> None:
    """One BLAS / OpenMP / Rayon thread per test process (tests only).

    The suite runs two xdist workers on two cores; a multi-threaded BLAS or convex solver
    in each then spins on the core the other worker computes on. Measured: the README's
    arm ``synthesize`` alone takes 44.6 s wall for 72.3 s of CPU with the libraries'
    default threads, and 41.7 s wall for 41.8 s of CPU with one thread. Inherited by the
    workers, subprocesses and notebook kernels through the environment; XLA's own threads
    are left as they are (the default-level subprocess runs what users run).
    """
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
        os.environ.setdefault(var, "1")


_one_thread_per_worker()

# XLA:CPU compiles the suite's programs faster than users' (the suite's time is mostly
# compilation: each test compiles programs that then run for well under a second):
# - without LLVM's backend optimisations: about 40 % less compile time;
# - with XLA:CPU's classic elemental fusion emitters instead of its MLIR fusion emitters:
#   about half the remaining compile time or less, for a run time within noise
#   (benchmarks/compile_flags.py measures the pilot programs under each flag set);
# - without FMA instructions (x86: the AVX instruction set at most): the classic emitters
#   contract a multiply-add into one FMA or not depending on how the surrounding program
#   is fused, so the same run computed by two programs (its initial state sampled inside
#   a study's program, or eagerly) could differ in its last bit. With nothing to contract,
#   the suite's bitwise comparisons of one run across programs, chunks and devices hold
#   again.
# These change the numbers only at round-off (1e-12 relative on the paper example's
# columns), identically in every process of the session (xdist workers, subprocesses, Dask
# workers and notebook kernels inherit the environment), so the suite's bitwise comparisons
# compare programs of one compiler setting. tests/test_default_compiler.py checks the
# bitwise properties with XLA's defaults, the compiler users run, in a subprocess without
# these flags; the benchmarks and the CLI never set them.
from _suite_flags import SUITE_XLA_FLAGS  # noqa: E402


def _suite_compiler() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in SUITE_XLA_FLAGS if f.split("=")[0] not in flags]
    os.environ["XLA_FLAGS"] = " ".join(filter(None, [flags, *extra]))


_suite_compiler()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


# --- scheduling on the two xdist workers (pyproject: ``-n 2 --dist loadgroup``) ----------
# Each test file is one group, so that its module-scoped fixtures compile once, except that
# each notebook (a fresh kernel compiling its own programs) and each system the README's
# "Your own system" block runs on is a group of its own. Groups are
# handed out in collection order (xdist's reordering by test count is switched off), and the
# collection puts the longest groups first, so the two workers end together. The order is
# from measured durations (slowest first); a file not listed runs after these.
_SLOW_FIRST = (
    "tests/test_engine.py",
    "tests/test_tuning.py",
    "tests/test_adaptive.py",
    "tests/test_robust_tuning.py",
    "tests/test_engine_per_run.py",
    "tests/test_design.py",
    "tests/test_validity.py",
    "tests/test_montecarlo.py",
    "test_notebook_runs_at_small_sizes[07_flexible_joint]",
    "test_readme_own_system_block_runs_verbatim[flexible_joint]",
    "tests/test_engine_graphs.py",
    "tests/test_docs.py",
    "tests/test_default_compiler.py",
    "tests/test_uncertainty.py",
    "test_notebook_runs_at_small_sizes[05_distributed_protocol]",
    "tests/test_synthesis.py",
    "tests/test_adaptive_study.py",
    "test_readme_own_system_block_runs_verbatim[double_integrator]",
    "tests/test_scenario.py",
    "tests/test_spread.py",
    "test_notebook_runs_at_small_sizes[03_gradient_tuning]",
    "tests/test_simulate.py",
    "test_notebook_runs_at_small_sizes[06_robust_tuning]",
    "test_notebook_runs_at_small_sizes[04_own_system_robustness]",
    "tests/test_time_invariant.py",
    "tests/test_parametric_exp.py",
    "tests/test_x64.py",
    "tests/test_benchmarks_smoke.py",
    "test_notebook_runs_at_small_sizes[02_monte_carlo_robustness]",
    "test_notebook_runs_at_small_sizes[01_paper_example]",
    "tests/test_random_graphs.py",
    "tests/test_cluster.py",
    "tests/test_fingerprint.py",
    "tests/test_theorem1.py",
    "tests/test_cli_startup.py",
    "tests/test_doctests.py",
    "tests/test_store.py",
)


def _group(item) -> str:
    if getattr(item, "originalname", None) in (
        "test_notebook_runs_at_small_sizes",
        "test_readme_own_system_block_runs_verbatim",
    ):
        return item.name
    return item.nodeid.split("::")[0]


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist >= 3.6 sorts by test count
        config.option.loadscopereorder = False


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    rank = {g: i for i, g in enumerate(_SLOW_FIRST)}
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=lambda item: rank.get(_group(item), len(rank)))  # stable: file order kept


@pytest.fixture
def key():
    """A fixed PRNG key."""
    return jax.random.PRNGKey(20170702)


@pytest.fixture(scope="session")
def paper():
    """The paper's example with default options (A row 2 = [0, 0], gamma = 0.03)."""
    import formjax

    return formjax.paper_example()


def tol(dtype, f64=1e-10, f32=1e-4):
    """Tolerance keyed to dtype."""
    return f64 if np.dtype(dtype) == np.float64 else f32


@pytest.fixture(autouse=True)
def _every_json_written_is_strict(request):
    """After each test, every JSON file it wrote under tmp_path parses strictly (no NaN)."""
    yield
    tmp = request.node.funcargs.get("tmp_path")
    if tmp is None:
        return
    from formjax._io import loads_json_strict

    for path in tmp.rglob("*.json"):
        try:
            loads_json_strict(path.read_text())
        except ValueError as err:
            raise AssertionError(f"{path} is not strict JSON: {err}") from None
