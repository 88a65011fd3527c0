"""The front door: every exported name resolves, is documented, and is what it says."""

from __future__ import annotations

import importlib

import pytest

import bayesmpc
from tests.exports import attribute_docstring, export_docstring


@pytest.mark.parametrize("name", [n for n in bayesmpc.__all__ if n != "__version__"])
def test_every_export_resolves_and_is_documented(name):
    obj = getattr(bayesmpc, name)
    doc = export_docstring(name)
    assert doc and doc.strip(), f"{name} has no docstring"
    module = importlib.import_module(bayesmpc._EXPORTS[name])
    assert getattr(module, name) is obj


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        _ = bayesmpc.Nope


def test_exported_data_is_documented_after_its_assignment():
    assert export_docstring("CONFIDENCE").startswith("The confidence level of every interval")
    assert export_docstring("ModelFiles").startswith("Model files by value")
    assert attribute_docstring("bayesmpc.montecarlo.intervals", "BOOTSTRAP_SAMPLES") is None
