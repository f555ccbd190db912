"""Every docstring example in the package runs (x64 on, as conftest sets)."""

import doctest
import importlib
import pkgutil

import pytest

import formjax

MODULES = sorted(
    m.name
    for m in pkgutil.walk_packages(formjax.__path__, prefix="formjax.")
    if m.name != "formjax.__main__"
)


def _examples(name):
    return [t for t in doctest.DocTestFinder().find(importlib.import_module(name)) if t.examples]


@pytest.mark.parametrize("name", [m for m in MODULES if _examples(m)])
def test_docstring_examples(name):
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in _examples(name):
        runner.run(test)
    assert runner.failures == 0, f"{runner.failures} failing example(s) in {name}"
