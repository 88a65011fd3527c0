"""Same numbers before and after a refactor (issue 12: the WWTP package move, the MPC settings).

Runs the default reference closed loop (default configuration, seed 0, run 0) of each
controller with the trained models of ``--run``, and records under ``--phase``
(``before`` or ``after``) in benchmarks/results/refactor_check.json its summary, a
SHA-256 of its trajectory (states, inputs, slacks, predictions; not the solve times)
and the git commit of the code that ran. Once both phases are recorded it adds
``identical``: whether every recorded number (timings excepted, they are measurements
of the machine) and every trajectory digest agrees exactly. Run:

    PYTHONPATH=/work/main/src nice -n 10 python benchmarks/refactor_check.py --run DIR --phase before
    PYTHONPATH=src nice -n 10 python benchmarks/refactor_check.py --run DIR --phase after

The import falls back to the module paths before the move, and the controller is built
with or without the configuration's ``[mpc]`` section, so one script serves both sides.
``--out`` keeps each refactor's record in its own file (the MPC settings:
``benchmarks/results/mpc_settings_check.json``).
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

import bayesmpc
from bayesmpc.io import read_json, write_json

try:
    from bayesmpc.case_studies.wwtp import closed_loop
    from bayesmpc.case_studies.wwtp.config import load_config
except ModuleNotFoundError:  # the code before the package move
    from bayesmpc.case_studies.wwtp import closed_loop  # type: ignore[no-redef]
    from bayesmpc.case_studies.wwtp.config import load_config  # type: ignore[no-redef]

RESULT = Path(__file__).resolve().parent / "results" / "refactor_check.json"
TIMINGS = ("total_time_s", "wall_time_s", "median_step_ms", "p90_step_ms")
"""Summary fields that measure the machine, not the closed loop: not compared."""
TRAJECTORY_FIELDS = ("t", "x", "u", "slack_next", "predicted_next", "predicted_next_std")


def trajectory_digest(traj: Any) -> str:
    """SHA-256 of the trajectory's arrays in ``TRAJECTORY_FIELDS`` (float64 bytes)."""
    h = hashlib.sha256()
    for name in TRAJECTORY_FIELDS:
        h.update(name.encode() + b"\0")
        h.update(np.ascontiguousarray(getattr(traj, name), dtype=np.float64).tobytes())
    return h.hexdigest()


def code_commit() -> dict[str, Any]:
    """The git commit of the imported ``bayesmpc`` sources and whether they had edits."""
    src = Path(bayesmpc.__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=src, capture_output=True, text=True, check=True
        ).stdout.strip()

    return {
        "source": str(src),
        "commit": git("rev-parse", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--", ".")),
    }


def build_controller(name: str, models: dict[str, Any], config: Any) -> Any:
    """``closed_loop.build_controller`` of either side: with the ``[mpc]`` section or without."""
    if hasattr(config, "mpc"):
        return closed_loop.build_controller(
            name, models, config.wwtp, config.mpc, config.closed_loop
        )
    return closed_loop.build_controller(name, models, config.wwtp, config.closed_loop)


def reference_loops(run: Path, controllers: list[str], seed: int) -> dict[str, Any]:
    """Summary (timings removed) and trajectory digest of each controller's closed loop."""
    config = load_config(None)
    models = closed_loop.load_models(run)
    out: dict[str, Any] = {}
    for name in tqdm(controllers, desc="reference closed loop", unit="controller"):
        controller = build_controller(name, models, config)
        traj, summary = closed_loop.run_episode(
            controller, name, config.wwtp, config.closed_loop, seed, 0
        )
        out[name] = {
            "summary": {k: v for k, v in summary.items() if k not in TIMINGS},
            "timings": {k: summary[k] for k in TIMINGS if k in summary},
            "trajectory_sha256": trajectory_digest(traj),
        }
    return out


def comparable(record: dict[str, Any]) -> dict[str, Any]:
    """What must agree exactly: each controller's summary (no timings) and digest."""
    return {
        name: (rec["summary"], rec["trajectory_sha256"])
        for name, rec in record["controllers"].items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="run directory with trained models")
    parser.add_argument(
        "--phase", choices=("before", "after"), required=True, help="which side of the move"
    )
    parser.add_argument(
        "--controllers", default="hybrid-gp,smpc-gp", help="comma-separated controller names"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the realization")
    parser.add_argument("--out", type=Path, default=RESULT, help="result JSON (merged)")
    args = parser.parse_args()
    controllers = [c for c in args.controllers.split(",") if c]
    record = {
        "code": code_commit(),
        "run": str(args.run),
        "seed": args.seed,
        "controllers": reference_loops(args.run, controllers, args.seed),
    }
    result = read_json(args.out) if args.out.exists() else {}
    result[args.phase] = record
    out = "" if args.out == RESULT else f" --out {args.out}"
    result["command"] = (
        "python benchmarks/refactor_check.py --run DIR --phase {before,after} "
        f"--controllers {','.join(controllers)} --seed {args.seed}{out}"
    )
    result["compared"] = (
        "every summary field except the timings "
        f"({', '.join(TIMINGS)}), and the trajectory digest of {', '.join(TRAJECTORY_FIELDS)}"
    )
    if "before" in result and "after" in result:
        before, after = result["before"], result["after"]
        result["identical"] = before["seed"] == after["seed"] and comparable(before) == comparable(
            after
        )
    write_json(args.out, result)
    for name, rec in record["controllers"].items():
        s = rec["summary"]
        print(
            f"{name:12s} violations {s['violations']:4d}  cost {s['cost']:.6e}  "
            f"failures {s['failures']}  trajectory {rec['trajectory_sha256'][:16]}"
        )
    if "identical" in result:
        print(f"identical before/after: {result['identical']}")


if __name__ == "__main__":
    main()
