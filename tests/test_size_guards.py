"""One size guard before every dense step: a network above the limits is refused with one line
naming its size and the limit, before anything is built; the error system's spectrum comes
from eig(L1) and small blocks; a large graph is an edge list in the manifest."""

import copy
import tomllib

import jax
import numpy as np
import pytest

import formjax as fj
from formjax import _size
from formjax import scenario as fsc
from formjax.graph import random_spanning_digraph
from formjax.sampling import RandomDigraph

TOO_MANY = _size.MAX_FOLLOWERS + 1
SIZE_LINE = rf"N = {TOO_MANY:,} exceeds the limit {_size.MAX_FOLLOWERS:,}"


def _source(name):
    with open(fsc.scenario_path(name), "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize(
    "build",
    [
        lambda: fj.Graph(np.zeros((TOO_MANY + 1, TOO_MANY + 1))),
        lambda: random_spanning_digraph(TOO_MANY),
        lambda: RandomDigraph(TOO_MANY),
    ],
    ids=["Graph", "random_spanning_digraph", "RandomDigraph"],
)
def test_a_graph_above_the_limit_is_refused(build):
    with pytest.raises(fj.ProblemSizeError, match=SIZE_LINE) as info:
        build()
    assert "\n" not in str(info.value)


def test_scenario_check_on_5000_followers_is_refused_at_once(tmp_path, capsys):
    """Before: the dense error system and its eigenvalues (15 minutes, 7 GB, no output)."""
    from formjax.cli import main

    src = _source("double_integrator")
    src["graph"] = {"random": {"followers": 5000, "seed": 1}}
    path = tmp_path / "big.toml"
    path.write_text(fsc.scenario_to_toml(src))
    assert main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "graph.random.followers" in err and "N = 5,000 exceeds the limit" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize("name", ["paper", "double_integrator"])
def test_structured_spectrum_equals_the_dense_error_system(name):
    """eig(L1) and the blocks A + c lam B K, S - lam L B F give the eigenvalues of the
    dense stacked matrix (14)/(16)."""
    sc = fj.load_scenario(fsc.scenario_path(name))
    dense = np.linalg.eigvals(fj.error_system_matrix(sc.system, sc.params))
    got = sc.error_system_eigenvalues()
    assert got.shape == dense.shape
    key = lambda z: (round(z.real, 6), round(z.imag, 6))  # noqa: E731
    np.testing.assert_allclose(sorted(got, key=key), sorted(dense, key=key), atol=1e-9)


def test_dense_error_system_and_lmi_guards(monkeypatch, paper):
    """The limits are read when the step runs: the paper's N (n + s) = 16 above a lowered
    limit is refused by name."""
    monkeypatch.setattr(_size, "MAX_DENSE_STATE", 8)
    with pytest.raises(fj.ProblemSizeError, match=r"dense error system .* = 16 exceeds .* 8"):
        fj.error_system_matrix(paper.system, paper.params)
    monkeypatch.setattr(_size, "MAX_LMI_STATE", 8)
    p = paper.params
    with pytest.raises(fj.ProblemSizeError, match=r"certificate \(an LMI\).* = 16 exceeds"):
        fj.gains_certificate(paper.system, p.c, p.K, p.observer_gain)


def test_large_graph_is_compact_in_the_manifest():
    """The manifest names a large graph's arrays by hash (not 25 million numbers)."""
    from formjax import _io
    from formjax.montecarlo import _scenario

    n = 70
    g = random_spanning_digraph(n, extra_edge_prob=0.05, seed=2)
    sc = fj.load_scenario(fsc.scenario_path("double_integrator"))
    src = copy.deepcopy(sc.source)
    src["graph"] = {"adjacency": g.adjacency.tolist()}
    src["formation"] = {"family": "offsets", "offsets": [[-i, 0.0] for i in range(n)]}
    big = fj.load_scenario(src)
    text = _io.dumps_json(_io.to_jsonable(_scenario(big.system, big.params)))
    assert '"sha256"' in text and len(text) < 4 * n * n, len(text)  # not the N^2 numbers


# --- the memory guard counts the exponential kernel's tables --------------------------------


def test_exp_tables_grow_with_horizon_over_step(paper):
    from formjax.engine import EngineOptions, exp_table_bytes

    def size(h, dt):
        return exp_table_bytes(paper.system, EngineOptions(horizon=h, tail=1.0, dt=dt))

    assert 1.9 < size(40.0, 0.05 / 8) / size(20.0, 0.05 / 8) < 2.01
    assert 1.9 < size(20.0, 0.05 / 16) / size(20.0, 0.05 / 8) < 2.01
    rk4 = EngineOptions(horizon=20.0, tail=1.0, dt=0.05 / 8, integrator="rk4")
    assert exp_table_bytes(paper.system, rk4) == 0


def test_study_whose_tables_do_not_fit_is_refused_before_compiling(paper, monkeypatch):
    import formjax.chunks as chunks
    import formjax.resources as resources
    from formjax.engine import EngineOptions

    monkeypatch.setattr(resources, "_memory_available", lambda: 300 * 2**20)
    monkeypatch.setattr(chunks, "chunk_runner", lambda *a, **k: pytest.fail("compiled"))
    opts = EngineOptions(horizon=60.0, tail=20.0, dt=0.05 / 64, check_dt=False)
    with pytest.raises(fj.ResourceError, match=r"integrator tables and compiler \d+\.\d\d GiB"):
        fj.run_study(paper.system, paper.params, runs=16, options=opts)


def test_step_choice_refuses_a_candidate_whose_tables_do_not_fit(paper, monkeypatch):
    """With dt automatic the pilot of each candidate step is checked before it compiles."""
    import formjax.engine as eng
    from formjax.engine import EngineOptions

    monkeypatch.setattr(_size, "memory_budget", lambda: 2**20)
    monkeypatch.setattr(eng, "_pilot_bounds", lambda *a, **k: pytest.fail("compiled"))
    opts = EngineOptions(horizon=10.0, tail=2.0, rtol=1.5e-5)  # a key of its own (cache)
    with pytest.raises(fj.ResourceError, match=r"step choice needs a step of 0\.5 s or less"):
        eng.choose_step(paper.system, paper.params, opts)


# --- the compiled block: bounded, never sized from the runs ---------------------------------


def test_compiled_block_is_bounded_and_independent_of_the_runs(paper, monkeypatch):
    """`--runs 16` with the CLI's default --chunk 2048 compiles one block of the scenario's
    size (a few hundred runs of the paper's 26 states on the CPU), not 2,048 runs."""
    import formjax.chunks as chunks
    from formjax.engine import EngineOptions, state_size

    assert chunks._chunk_size(500, 256) == 512 and chunks._chunk_size(10_000, 256) == 2048
    assert chunks._chunk_size(20, 8) == 24 and chunks._chunk_size(5000, 8) == 1672
    opts = EngineOptions(horizon=1.0, tail=0.5, dt=0.25, check_dt=False)
    dev = jax.local_devices()[:1]
    blocks = {
        chunks._chunk_and_block(paper.system, opts, fj.InitialConditions(), paper.params, dev, c, r)
        for c, r in [(None, 16), (None, 1000), (None, 10_000), (2048, 16), (2048, 5000)]
    }
    (block,) = {b for _, b in blocks}  # one compiled size whatever the runs and chunk
    per_device = chunks.CPU_BLOCK_ENTRIES // state_size(paper.system)
    assert block % 8 == 0 and per_device / 2 < block <= per_device
    # an explicit chunk below the block caps it (rounded up to 8 x devices)
    assert chunks._chunk_and_block(
        paper.system, opts, fj.InitialConditions(), paper.params, dev, 20, 100
    ) == (24, 24)
    built = []

    class Stop(Exception):
        pass

    def record(system, options, initial, chunk, *a, **k):
        built.append(chunk)
        raise Stop

    monkeypatch.setattr(chunks, "_compiled_runner", record)
    opts = EngineOptions(horizon=1.0, tail=0.5, dt=0.25, check_dt=False)
    with pytest.raises(Stop):
        fj.run_study(paper.system, paper.params, runs=16, chunk=2048, options=opts, devices=1)
    assert built == [block]


def test_oversized_scenario_file_is_refused_before_parsing(monkeypatch):
    monkeypatch.setattr(fsc, "MAX_SCENARIO_BYTES", 100)
    with pytest.raises(fsc.ScenarioError, match=r"bytes, more than the limit 100 of a scenario"):
        fj.load_scenario(fsc.scenario_path("double_integrator"))
