"""The one table of model kinds: kind -> regressor class and settings class.

A model file names its kind; the class comes from this table only, so nothing in a
file can make bayesmpc import or execute arbitrary code. Every kind has one settings
class (:mod:`bayesmpc.learning.settings`) from which its regressor is built.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bayesmpc.learning.base import Regressor
    from bayesmpc.learning.settings import ModelSettings

_SETTINGS = "bayesmpc.learning.settings"
_KINDS: dict[str, tuple[tuple[str, str], tuple[str, str]]] = {
    "gp": (("bayesmpc.learning.gp", "ExactGP"), (_SETTINGS, "GPSettings")),
    "sparse-gp": (("bayesmpc.learning.sparse_gp", "SparseGP"), (_SETTINGS, "SparseGPSettings")),
    "bnn": (("bayesmpc.learning.pbp", "PBPNetwork"), (_SETTINGS, "PBPSettings")),
}


def known_kinds() -> tuple[str, ...]:
    """Model kinds bayesmpc can train and load, in the registry's order.

    Example
    -------
    >>> from bayesmpc import known_kinds
    >>> known_kinds()
    ('gp', 'sparse-gp', 'bnn')
    """
    return tuple(_KINDS)


def _entry(kind: str, which: int) -> type:
    if kind not in _KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {', '.join(_KINDS)}")
    module, name = _KINDS[kind][which]
    return getattr(importlib.import_module(module), name)


def regressor_class(kind: str) -> type[Regressor]:
    """The class for ``kind``; ``ValueError`` for an unknown kind."""
    return _entry(kind, 0)


def settings_class(kind: str) -> type[ModelSettings]:
    """The settings class of ``kind`` (e.g. ``GPSettings`` for ``"gp"``); ``ValueError``
    for an unknown kind."""
    return _entry(kind, 1)


def build_regressor(
    kind: str, settings: ModelSettings | None = None, output: int = 0, seed: int = 0
) -> Regressor:
    """An unfitted ``kind`` regressor for output ``output`` from ``settings`` (default:
    the kind's default settings) and ``seed``.

    ``kind`` is one of :func:`known_kinds`; ``ValueError`` otherwise. ``settings`` must
    be that kind's settings class (``TypeError`` otherwise); ``output`` (0-based) picks
    its per-output values.

    Example
    -------
    >>> from bayesmpc import GPSettings, build_regressor
    >>> gp = build_regressor("gp", GPSettings(n_restarts=0), seed=1)
    >>> type(gp).__name__, gp.is_fitted
    ('ExactGP', False)
    >>> build_regressor("svm")
    Traceback (most recent call last):
    ...
    ValueError: unknown model kind 'svm'; expected one of gp, sparse-gp, bnn
    """
    cls = regressor_class(kind)
    return cls.from_settings(settings_class(kind)() if settings is None else settings, output, seed)
