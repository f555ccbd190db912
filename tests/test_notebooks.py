"""The notebooks: committed without outputs, in sync with their sources, and they run.

Each notebook in ``notebooks/`` is generated from ``notebooks/src/<name>.py`` by
``notebooks/_build.py``. Here every notebook is executed top to bottom in a fresh
``python3`` kernel at small sizes (``FORMJAX_NOTEBOOK_SMALL=1``); a cell that raises
fails the test with the cell's traceback.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
NAMES = sorted(p.stem for p in (NOTEBOOKS / "src").glob("[0-9][0-9]_*.py"))

nbformat = pytest.importorskip("nbformat")


def _builder():
    spec = importlib.util.spec_from_file_location("_nb_build", NOTEBOOKS / "_build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_notebooks_exist():
    assert NAMES == [
        "01_paper_example",
        "02_monte_carlo_robustness",
        "03_gradient_tuning",
        "04_own_system_robustness",
        "05_distributed_protocol",
        "06_robust_tuning",
        "07_flexible_joint",
    ]


@pytest.mark.parametrize("name", NAMES)
def test_committed_without_outputs_and_in_sync(name):
    path = NOTEBOOKS / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cells"
    for cell in code:
        assert cell.outputs == [], f"{path.name}: cell {cell.id} has outputs"
        assert cell.execution_count is None, f"{path.name}: cell {cell.id} has a count"
    build = _builder()
    expected = build.render(build.build(NOTEBOOKS / "src" / f"{name}.py"))
    assert path.read_text() == expected, (
        f"{path.name} is out of date with notebooks/src/{name}.py; run python notebooks/_build.py"
    )
    first = code[0].source
    assert 'jax.config.update("jax_enable_x64", True)' in first, "x64 must be set first"
    assert "FORMJAX_NOTEBOOK_SMALL" in first


def test_parser_splits_cells_and_tags():
    build = _builder()
    text = (
        "header dropped\n# %% [markdown]\n# # Title\n#\n# prose\n"
        '# %%\nx = 1\n\n# %% tags=["readme-figure"]\ny = 2\n'
    )
    cells = build.parse(text)
    assert [c.cell_type for c in cells] == ["markdown", "code", "code"]
    assert cells[0].source == "# Title\n\nprose"
    assert cells[1].source == "x = 1"
    assert cells[2].metadata["tags"] == ["readme-figure"]


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_at_small_sizes(name):
    pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from nbclient.exceptions import CellExecutionError

    build = _builder()
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    env = dict(os.environ)
    env["FORMJAX_NOTEBOOK_SMALL"] = "1"
    env.pop("MPLBACKEND", None)  # the kernel's own inline backend, as for a reader
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env["PYDEVD_DISABLE_FILE_VALIDATION"] = "1"
    # the kernel inherits the suite's XLA_FLAGS (tests/conftest.py: its compiler settings)
    try:
        done = build.execute(nb, timeout=300, env=env)
    except CellExecutionError as exc:  # the message holds the failing cell and traceback
        pytest.fail(f"{name}.ipynb failed at small sizes:\n{exc}", pytrace=False)
    errors = [
        o
        for c in done.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.output_type == "error"
    ]
    assert not errors
    ran = [c for c in done.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in ran)
