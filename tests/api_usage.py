"""Which uses of bayesmpc a script makes beyond its public API (for the example tests)."""

from __future__ import annotations

import ast

import bayesmpc as bm


def public_api_violations(source: str) -> list[str]:
    """Uses of bayesmpc other than ``import bayesmpc as bm`` and ``bm.<name in __all__>``."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bayesmpc"):
            bad.append(f"from {node.module} import ...")
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names if a.name.startswith("bayesmpc.")]
        is_bm = isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "bm"
        if is_bm and node.attr not in bm.__all__:
            bad.append(f"bm.{node.attr}")
    return bad
