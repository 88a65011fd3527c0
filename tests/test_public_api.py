"""The front door: every exported name resolves, is documented, and is what it says."""

from __future__ import annotations

import importlib

import pytest

import bayesmpc


@pytest.mark.parametrize("name", [n for n in bayesmpc.__all__ if n != "__version__"])
def test_every_export_resolves_and_is_documented(name):
    obj = getattr(bayesmpc, name)
    assert obj.__doc__ and obj.__doc__.strip(), f"{name} has no docstring"
    module = importlib.import_module(bayesmpc._EXPORTS[name])
    assert getattr(module, name) is obj


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        _ = bayesmpc.Nope
