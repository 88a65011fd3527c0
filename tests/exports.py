"""The docstring of an exported name, for the tests of the front door.

A class or function carries its docstring; a constant or a type alias cannot, so its
docstring is the string literal right after its assignment in its module (the
convention Sphinx reads).
"""

from __future__ import annotations

import ast
import importlib
import inspect
import itertools

import bayesmpc


def is_data(obj: object) -> bool:
    """Whether ``obj`` is data (a constant, a type alias), not a class, routine or module."""
    return not (inspect.isclass(obj) or inspect.isroutine(obj) or inspect.ismodule(obj))


def attribute_docstring(module: str, name: str) -> str | None:
    """The string literal after the module-level assignment of ``name`` in ``module``."""
    source = inspect.getsource(importlib.import_module(module))
    body = ast.parse(source).body
    for node, after in itertools.pairwise(body):
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        named = any(isinstance(t, ast.Name) and t.id == name for t in targets)
        if named and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            return after.value.value if isinstance(after.value.value, str) else None
    return None


def export_docstring(name: str) -> str | None:
    """The docstring of ``bayesmpc.<name>``: its own, or its module's for data."""
    obj = getattr(bayesmpc, name)
    if is_data(obj):
        return attribute_docstring(bayesmpc._EXPORTS[name], name)
    return obj.__doc__
