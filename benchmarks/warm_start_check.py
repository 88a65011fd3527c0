"""The warm start on coarse grids: the plan moved one interval in time against the plain
shift by one stage.

For each stochastic MPC of ``--run`` on the design of ``--config`` (the refined 8-day
design, 32 + 8 × 4 stages, by default) and each closed loop ``--runs`` of ``--seed``,
runs the loop twice, in one process and back to back: with bayesmpc's warm start
(``bayesmpc.control.warm_start``: nodes interpolated at their new times, inputs held from the
stage the new one starts in, the last fine stage kept) and with the plain shift by one
stage that it replaced (every value from the next stage, the last held). Records the
RTI iterations per step (histogram and mean), the median step time, band violations and
the closed-loop cost. Writes ``benchmarks/results/warm_start.json`` (``--out``). Run:

    python benchmarks/warm_start_check.py --run RUN-refined
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np

from bayesmpc import MPC
from bayesmpc.case_studies.wwtp.closed_loop import build_controller, load_models, run_episode
from bayesmpc.case_studies.wwtp.config import load_config
from bayesmpc.control.warm_start import plain_shift_of
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "docs/campaign/refine/coarse-8d.toml"


def loop(controller: MPC, name: str, cfg, seed: int, run: int) -> dict:
    """One closed loop and what it says about the warm start."""
    traj, summary = run_episode(controller, name, cfg.wwtp, cfg.closed_loop, seed, run)
    iterations = np.asarray(traj.iterations, dtype=int)
    return {
        "run": run,
        "iterations_histogram": np.bincount(iterations, minlength=4).tolist(),
        "iterations_mean": float(iterations.mean()),
        "median_step_ms": summary["median_step_ms"],
        "violations": summary["violations"],
        "cost": summary["cost"],
        "failures": summary["failures"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="case-study TOML")
    parser.add_argument("--controllers", default="smpc-gp,smpc-bnn", help="comma-separated")
    parser.add_argument("--seed", type=int, default=2, help="campaign seed of the loops")
    parser.add_argument("--runs", default="0,5,100", help="run indices, comma-separated")
    parser.add_argument("--out", type=Path, default=RESULTS / "warm_start.json")
    args = parser.parse_args()
    cfg = load_config(str(args.config))
    models = load_models(args.run)
    runs = [int(r) for r in args.runs.split(",")]
    rows = []
    for name in args.controllers.split(","):
        controller = build_controller(name, models, cfg.wwtp, cfg.mpc, cfg.closed_loop)
        plain = build_controller(name, models, cfg.wwtp, cfg.mpc, cfg.closed_loop)
        lay = plain.layout
        plain.__dict__["_shift_w"] = plain_shift_of((lay.x, lay.u, lay.s, lay.sigma), lay.n_w)
        plain.__dict__["_shift_lam_g"] = plain_shift_of(
            (lay.g_dyn, lay.g_soft_lo, lay.g_soft_hi), lay.n_g
        )
        for run in runs:
            for shift, mpc in (("in time", controller), ("plain", plain)):
                row = {"controller": name, "shift": shift, **loop(mpc, name, cfg, args.seed, run)}
                rows.append(row)
                print(
                    f"{name:9s} run {run:3d} {shift:8s} iterations {row['iterations_histogram']}"
                    f" mean {row['iterations_mean']:.2f}, median step {row['median_step_ms']:.2f} ms,"
                    f" violations {row['violations']}, cost {row['cost']:.4e}",
                    flush=True,
                )
    write_json(
        args.out,
        {
            "machine": platform.machine(),
            "run": str(args.run),
            "config": str(args.config),
            "seed": args.seed,
            "stage_steps": controller.ocp.steps.tolist(),
            "load_average_1min_at_end": os.getloadavg()[0],
            "rows": rows,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
