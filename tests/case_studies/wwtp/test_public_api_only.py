"""The WWTP case study imports the core through ``bayesmpc`` only, not its internal modules.

Every ``import`` / ``from … import`` of every file of ``bayesmpc.case_studies.wwtp`` is
read with ``ast``. An import of a module of the core's subpackages (``bayesmpc.control.…``,
``bayesmpc.learning.…``, …) fails the test unless it is in :data:`NOT_YET_PUBLIC`, which
is empty: a name the case study needs is exported from ``bayesmpc`` (docstring with an
example, API reference) or lives in the case study. Besides ``bayesmpc`` itself, the case
study may import only the infrastructure modules that ``docs/api.rst`` documents
(settings, validation, files, errors, stages, locks, interrupts, background work).
"""

from __future__ import annotations

import ast
from pathlib import Path

import bayesmpc.case_studies.wwtp as wwtp

INTERNAL = ("control", "learning", "simulation", "montecarlo", "disturbances", "systems", "report")
"""The core's subpackages: their modules are internal, ``bayesmpc`` is the front door."""

NOT_YET_PUBLIC: frozenset[tuple[str, str]] = frozenset()
"""Names the case study may still take from internals: none (issue 12)."""


def _is_internal(module: str) -> bool:
    """``bayesmpc.<subpackage>`` and its modules (a subpackage's namespace is internal)."""
    parts = module.split(".")
    return len(parts) >= 2 and parts[0] == "bayesmpc" and parts[1] in INTERNAL


def internal_imports(root: Path) -> set[tuple[str, str, str]]:
    """``(file, module, name)`` of every import of an internal module under ``root``."""
    found: set[tuple[str, str, str]] = set()
    for path in sorted(root.rglob("*.py")):
        where = path.relative_to(root).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if _is_internal(node.module):
                    found |= {(where, node.module, a.name) for a in node.names}
                elif node.module == "bayesmpc":  # `from bayesmpc import control` is one too
                    found |= {
                        (where, f"bayesmpc.{a.name}", "*") for a in node.names if a.name in INTERNAL
                    }
            elif isinstance(node, ast.Import):
                found |= {(where, a.name, "*") for a in node.names if _is_internal(a.name)}
    return found


def test_the_case_study_imports_no_new_internal_name() -> None:
    root = Path(wwtp.__file__).parent
    new = sorted((f, m, n) for f, m, n in internal_imports(root) if (m, n) not in NOT_YET_PUBLIC)
    assert not new, (
        "the WWTP case study imports bayesmpc internals; import them from bayesmpc "
        f"(export them first) or move them into the case study: {new}"
    )


def test_the_list_of_names_not_yet_public_only_shrinks() -> None:
    root = Path(wwtp.__file__).parent
    used = {(m, n) for _, m, n in internal_imports(root)}
    stale = sorted(NOT_YET_PUBLIC - used)
    assert not stale, f"no longer imported, remove from NOT_YET_PUBLIC: {stale}"


def test_the_checker_sees_every_import_form(tmp_path: Path) -> None:
    (tmp_path / "a.py").write_text(
        "import bayesmpc.control.mpc\n"
        "from bayesmpc.learning.gp import ExactGP\n"
        "from bayesmpc import control, MPC\n"
        "def f():\n    from bayesmpc.report.figures import save_figure\n"
        "from bayesmpc.io import write_json\n"
        "from bayesmpc.montecarlo import RunLog\n"
        "import bayesmpc.simulation\n"
    )
    assert internal_imports(tmp_path) == {
        ("a.py", "bayesmpc.control.mpc", "*"),
        ("a.py", "bayesmpc.learning.gp", "ExactGP"),
        ("a.py", "bayesmpc.control", "*"),
        ("a.py", "bayesmpc.report.figures", "save_figure"),
        ("a.py", "bayesmpc.montecarlo", "RunLog"),
        ("a.py", "bayesmpc.simulation", "*"),
    }


def test_the_case_study_imports_only_documented_top_level_modules() -> None:
    import re

    root = Path(wwtp.__file__).parent
    api = (Path(__file__).resolve().parents[3] / "docs" / "api.rst").read_text()
    documented = set(re.findall(r"^\.\. automodule:: (bayesmpc\.\w+)$", api, re.MULTILINE))
    imported: set[tuple[str, str]] = set()
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            modules = (
                [node.module]
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                else [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            for module in modules:
                parts = module.split(".")
                core = parts[0] == "bayesmpc" and len(parts) >= 2
                if core and parts[1] != "case_studies" and parts[1] not in INTERNAL:
                    imported.add((path.relative_to(root).as_posix(), ".".join(parts[:2])))
    undocumented = sorted((f, m) for f, m in imported if m not in documented)
    assert documented >= {"bayesmpc.settings", "bayesmpc.errors"}, documented
    assert not undocumented, (
        "the case study imports core modules that docs/api.rst does not document "
        f"(export the names from bayesmpc or document the module): {undocumented}"
    )
