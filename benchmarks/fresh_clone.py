"""Time the README's two commands on a fresh clone, as a newcomer runs them.

Clones the committed HEAD of this repository into a temporary folder, then runs, each in
its own fresh venv: (1) ``pip install -e . && bayesmpc reproduce --out runs/default`` and
(2) ``pip install -e '.[test]' && python -m pytest -q``, one after the other, each with an
empty cache folder (``XDG_CACHE_HOME``), as on a new machine. Records the
wall times, exit codes, the per-stage seconds of ``results.json`` and pytest's summary
line in ``benchmarks/results/fresh_clone.json``, with the computation-time study's
medians and crossovers from the main job's ``results.json``, the reference closed loops'
band violations and median steps (``closed_loop.json``) and the machine's load average
before and after. Takes about 5 min on 2 cores. Run:

    python benchmarks/fresh_clone.py
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def _timed(cmd: str, cwd: Path, env: dict[str, str]) -> tuple[int, float, str]:
    tic = time.perf_counter()
    proc = subprocess.run(
        ["bash", "-c", cmd], cwd=cwd, capture_output=True, text=True, check=False, env=env
    )
    return proc.returncode, time.perf_counter() - tic, proc.stdout + proc.stderr


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.parse_args(argv)
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    out: dict = {
        "command": "python benchmarks/fresh_clone.py",
        "commit": head,
        "load_average_at_start": os.getloadavg(),
    }
    with tempfile.TemporaryDirectory(prefix="bayesmpc-fresh-") as tmp:
        for key, install, run in (
            ("main_job", "pip install -q -e .", "bayesmpc reproduce --out runs/default --quiet"),
            ("tests", "pip install -q -e '.[test]'", "python -m pytest -q -p no:cacheprovider"),
        ):
            clone = Path(tmp) / key
            subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
            # a newcomer's machine: no compiled-code cache, no temporary folders
            env = {**os.environ, "XDG_CACHE_HOME": str(Path(tmp) / f"{key}-cache")}
            env.pop("BAYESMPC_CACHE_DIR", None)
            env.pop("BAYESMPC_TMP", None)
            venv = "python3 -m venv .venv && . .venv/bin/activate"
            rc_i, t_i, log_i = _timed(f"{venv} && {install}", clone, env)
            rc_r, t_r, log_r = _timed(f". .venv/bin/activate && {run}", clone, env)
            entry = {
                "install_s": t_i,
                "run_s": t_r,
                "total_s": t_i + t_r,
                "exit_code": rc_r if rc_i == 0 else rc_i,
                "tail": (log_i + log_r).strip().splitlines()[-3:],
            }
            results = clone / "runs" / "default" / "results.json"
            if results.is_file():
                data = json.loads(results.read_text())
                entry["stage_seconds"] = {
                    k: v.get("seconds")
                    for k, v in data.get("stages", {}).items()
                    if isinstance(v, dict)
                }
                if "timing" in data:
                    entry["timing"] = data["timing"]
            loops = clone / "runs" / "default" / "closed_loop.json"
            if loops.is_file():  # the reference closed loops: band violations, step times
                entry["closed_loop"] = {
                    name: {k: s.get(k) for k in ("violations", "median_step_ms", "failures")}
                    for name, s in json.loads(loops.read_text()).items()
                }
            out[key] = entry
            print(f"{key}: exit {entry['exit_code']}, install {t_i:.0f} s, run {t_r:.0f} s")
    out["machine"] = platform.platform()
    out["load_average_at_end"] = os.getloadavg()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "fresh_clone.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS / 'fresh_clone.json'}")
    return 0 if all(out[k]["exit_code"] == 0 for k in ("main_job", "tests")) else 1


if __name__ == "__main__":
    sys.exit(main())
