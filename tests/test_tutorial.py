"""docs/tutorial.md runs as written: its code blocks are one script of under 60 lines."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.api_usage import public_api_violations

ROOT = Path(__file__).resolve().parents[1]


def tutorial_code() -> str:
    """The tutorial's Python blocks, in order: the file ``toy.py``."""
    text = (ROOT / "docs" / "tutorial.md").read_text(encoding="utf-8")
    return "\n\n".join(re.findall(r"```python\n(.*?)```", text, flags=re.S))


def test_tutorial_is_short_and_uses_only_the_public_api():
    code = tutorial_code()
    assert len(code.splitlines()) < 60
    assert "import bayesmpc as bm" in code
    assert public_api_violations(code) == []
    compile(code, "toy.py", "exec")


@pytest.mark.slow
def test_tutorial_runs_and_resumes(tmp_path):
    (tmp_path / "toy.py").write_text(tutorial_code(), encoding="utf-8")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    for _ in range(2):  # the second run finds every closed loop in the run log
        out = subprocess.run(
            [sys.executable, "toy.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
            timeout=900,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr[-3000:]
        match = re.search(r"on (\d+) of 1200 steps, 95 % interval \((\S+), (\S+)\)", out.stdout)
        assert match, out.stdout
    assert len((tmp_path / "runs" / "toy" / "runs.jsonl").read_text().splitlines()) == 20
    assert (tmp_path / "runs" / "toy" / "gp" / "model.json").is_file()
