"""Sphinx configuration: the API reference from the docstrings, plus the Markdown pages.

Build (warnings are errors; ``tests/test_docs_build.py`` runs the same build):
``python -m sphinx -W --keep-going -b html docs docs/_build/html``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from sphinx.pycode import ModuleAnalyzer

from bayesmpc import _EXPORTS, __version__

project = "bayesmpc"
author = "bayesmpc authors"
release = version = __version__

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "myst_parser"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "campaign/data", "campaign/ablation"]

# docstrings: reST inline markup with NumPy-style sections
napoleon_google_docstring = False
napoleon_numpy_docstring = True
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_default_options = {"members": True}
autodoc_type_aliases = {"BoundsFn": "bayesmpc.control.mpc.BoundsFn"}

# Every cross-reference must resolve. The one exception: third-party and standard-library
# types in signatures, whose inventories would have to be downloaded (intersphinx), and
# the build runs offline.
EXTERNAL = r"(numpy|np|casadi|ca|pandas|pd|matplotlib|collections|typing|os|pathlib)(\..*)?"
nitpicky = True
nitpick_ignore_regex = [(r"py:.*", EXTERNAL)]


def _exported_data_docstring(app, what, name, obj, options, lines) -> None:
    """An exported constant or type alias (``bayesmpc.CONFIDENCE``) cannot carry its
    docstring; take the one after its assignment in the module that defines it."""
    short = name.removeprefix("bayesmpc.")
    if what == "data" and name == f"bayesmpc.{short}" and short in _EXPORTS:
        docs = ModuleAnalyzer.for_module(_EXPORTS[short]).find_attr_docs()
        found = docs.get(("", short))
        if found:
            lines[:] = list(found)


def setup(app) -> None:
    app.connect("autodoc-process-docstring", _exported_data_docstring)


# Markdown pages: anchors for the section links
myst_heading_anchors = 3

html_theme = "alabaster"
html_title = f"bayesmpc {__version__}"
html_theme_options = {"page_width": "1200px", "sidebar_width": "240px"}
