"""bayesmpc leaves matplotlib's backend to the user (a notebook keeps its inline backend).

Each check runs in a fresh interpreter, since a backend, once chosen, stays chosen.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _run(code: str, backend: str | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("MPLBACKEND", "DISPLAY")}
    env.pop("WAYLAND_DISPLAY", None)
    env["PYTHONPATH"] = os.pathsep.join([SRC, env.get("PYTHONPATH", "")])
    if backend is not None:
        env["MPLBACKEND"] = backend
    done = subprocess.run(
        [sys.executable, "-W", "error", "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_importing_figures_keeps_a_chosen_backend():
    # "svg" stands for any backend chosen before the import, e.g. a notebook's inline one
    code = (
        "import matplotlib; matplotlib.use('svg'); import bayesmpc.report.figures; "
        "print(matplotlib.get_backend())"
    )
    assert _run(code) == "svg"
    code = "import bayesmpc.report.figures, matplotlib; print(matplotlib.get_backend())"
    assert _run(code, backend="pdf") == "pdf"


def test_figures_are_written_without_a_display(tmp_path):
    # no MPLBACKEND and no display: matplotlib falls back to Agg by itself
    code = (
        "import matplotlib; from bayesmpc.report.figures import save_figure, styled_figure; "
        "fig, ax = styled_figure(); ax.plot([0, 1], [0, 1]); "
        f"paths = save_figure(fig, {str(tmp_path / 'line')!r}); "
        "print(matplotlib.get_backend().lower(), *(p.stat().st_size > 0 for p in paths))"
    )
    assert _run(code) == "agg True True"
