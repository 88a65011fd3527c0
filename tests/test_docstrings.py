"""Every exported name has a docstring with an example, and every example runs as shown.

The examples run as doctests with empty globals, so each one imports what it uses and a
user can paste it as it stands. A constant or type alias has its docstring after its
assignment in its module (``tests/exports.py``).
"""

from __future__ import annotations

import doctest
import importlib
import io
from types import ModuleType

import pytest

import bayesmpc
from tests.exports import export_docstring, is_data

NAMES = [n for n in bayesmpc.__all__ if n != "__version__"]
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _doctests(obj: object, name: str, module: ModuleType) -> list[doctest.DocTest]:
    """The doctests in ``obj``'s own docstring (not its members')."""
    if is_data(obj):
        doc = export_docstring(name.removeprefix("bayesmpc.")) or ""
        test = doctest.DocTestParser().get_doctest(doc, {}, name, module.__file__, 0)
        return [test] if test.examples else []
    finder = doctest.DocTestFinder(recurse=False)
    return [t for t in finder.find(obj, name, module=module, globs={}) if t.examples]


def _run(tests: list[doctest.DocTest]) -> tuple[int, str]:
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    for test in tests:
        runner.run(test, out=out.write)
    return runner.failures, out.getvalue()


@pytest.mark.parametrize("name", NAMES)
def test_export_has_an_example_that_runs(name):
    obj = getattr(bayesmpc, name)
    module = importlib.import_module(bayesmpc._EXPORTS[name])
    tests = _doctests(obj, f"bayesmpc.{name}", module)
    assert tests, f"bayesmpc.{name}: its docstring has no '>>>' example"
    failures, report = _run(tests)
    assert failures == 0, report


def test_package_docstring_example_runs():
    failures, report = _run(_doctests(bayesmpc, "bayesmpc", bayesmpc))
    assert failures == 0, report
