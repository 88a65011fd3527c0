"""Same numbers from two ``bayesmpc reproduce`` runs (e.g. before and after a refactor).

Compares two run directories of the same seed and options and records, in
``--out`` (JSON), per compared item whether it is identical: the data set
(``dataset.csv`` bytes), the model metrics (``metrics.json``), the fitted GP numbers
(``results.json: gp``), the closed-loop summaries (``closed_loop.json`` without the
timings and the settings digest, which hashes the configuration's layout) and the
closed-loop trajectories (``closed_loop/*.csv`` without the solve-time column). The
computation-time study is not compared: its numbers are measurements of the machine.
Run:

    PYTHONPATH=/work/main/src bayesmpc reproduce --quick --out BEFORE
    PYTHONPATH=src bayesmpc reproduce --quick --out AFTER
    python benchmarks/reproduce_check.py --before BEFORE --after AFTER --out FILE.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

import pandas as pd

from bayesmpc.io import write_json

TIMINGS = ("total_time_s", "wall_time_s", "median_step_ms", "p90_step_ms", "settings_digest")
"""Closed-loop summary fields not compared: timings, and the digest of the settings' layout."""


def _closed_loop(run: Path) -> dict[str, Any]:
    data = json.loads((run / "closed_loop.json").read_text())
    return {c: {k: v for k, v in s.items() if k not in TIMINGS} for c, s in data.items()}


def _trajectories(run: Path) -> dict[str, str]:
    out = {}
    for csv in sorted((run / "closed_loop").glob("*.csv")):
        frame = pd.read_csv(csv).drop(columns=["solve_time_ms"])
        out[csv.stem] = hashlib.sha256(frame.to_csv(index=False).encode()).hexdigest()
    return out


def items(run: Path) -> dict[str, Any]:
    """What is compared, read from run directory ``run``."""
    return {
        "dataset.csv": hashlib.sha256((run / "dataset.csv").read_bytes()).hexdigest(),
        "metrics.json": json.loads((run / "metrics.json").read_text()),
        "gp": json.loads((run / "results.json").read_text())["gp"],
        "closed_loop.json": _closed_loop(run),
        "closed_loop/*.csv": _trajectories(run),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="first run directory")
    parser.add_argument("--after", type=Path, required=True, help="second run directory")
    parser.add_argument("--out", type=Path, required=True, help="result JSON")
    parser.add_argument("--note", default="", help="what the two runs are")
    args = parser.parse_args()
    a, b = items(args.before), items(args.after)
    same = {k: a[k] == b[k] for k in a}
    result = {
        "command": "python benchmarks/reproduce_check.py --before BEFORE --after AFTER",
        "note": args.note,
        "compared": list(a),
        "not_compared": "timing.json and the closed-loop timings (measurements of the machine), "
        "settings_digest (a hash of the configuration's layout)",
        "identical_by_item": same,
        "identical": all(same.values()),
        "trajectory_sha256": b["closed_loop/*.csv"],
    }
    write_json(args.out, result)
    for k, v in same.items():
        print(f"{k:20s} {'identical' if v else 'DIFFERENT'}")
    print(f"identical: {result['identical']}")


if __name__ == "__main__":
    main()
