"""The documentation: the API page covers the public API, and the build has no warning.

The build is the one README.md gives (Sphinx, warnings as errors, every cross-reference
resolved), into a temporary directory.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import bayesmpc

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_api_page_documents_every_exported_name():
    text = (DOCS / "api.rst").read_text(encoding="utf-8")
    # names, not the infrastructure modules documented as modules (``automodule``)
    pattern = r"^\.\. auto(?!module)\w+:: bayesmpc\.(\w+)\s*$"
    documented = set(re.findall(pattern, text, flags=re.M))
    exported = set(bayesmpc.__all__) - {"__version__"}
    assert not exported - documented, f"add to docs/api.rst: {sorted(exported - documented)}"
    assert not documented - exported, f"not exported: {sorted(documented - exported)}"


def test_docs_build_without_warnings(tmp_path):
    out = tmp_path / "html"
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", DOCS, out],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert (out / "api.html").is_file()
