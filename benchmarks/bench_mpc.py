"""Nominal MPC speed: one solve at N = 80 and N = 32, and the whole `generate-data`.

Prints the figures and records them in benchmarks/results/mpc.json. Run:

    python benchmarks/bench_mpc.py [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from bayesmpc.case_studies.wwtp.case_study import NAMES, nominal_mpc, plant_step
from bayesmpc.case_studies.wwtp.data import DataSettings, generate_dataset
from bayesmpc.case_studies.wwtp.plant import WWTPSettings
from bayesmpc.io import write_json
from bayesmpc.simulation.closed_loop import simulate
from bayesmpc.simulation.noise import gaussian_noise

RESULTS = Path(__file__).resolve().parent / "results"


def solve_times(settings: WWTPSettings, horizon: int, solver: str, steps: int) -> dict:
    """Per-solve times of a closed loop from start-up (warm starts as in real use)."""
    mpc = nominal_mpc(settings, horizon, solver=solver)
    noise = gaussian_noise(0, steps, np.array(settings.noise_std))
    traj = simulate(
        plant_step(settings),
        mpc,
        np.array(settings.x0),
        steps,
        settings.dt,
        disturbance=lambda t: np.array([5500.0]),
        noise=noise,
        state_min=np.zeros(2),
        names=NAMES,
    )
    ms = traj.solve_time_s * 1e3
    return {
        "horizon": horizon,
        "solver": solver,
        "steps": steps,
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "max_ms": float(ms.max()),
        "failures": traj.failures,
        "median_iterations": float(np.median(traj.iterations)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, one run of data")
    parser.add_argument(
        "--solvers", default="ipopt", help="comma-separated solvers to compare (default ipopt)"
    )
    args = parser.parse_args()
    settings = WWTPSettings()
    steps = 80 if args.quick else 560
    rows = []
    for solver in args.solvers.split(","):
        for horizon in (80, 32):
            row = solve_times(settings, horizon, solver, steps if solver == "ipopt" else 80)
            rows.append(row)
            print(
                f"{solver:16s} N={horizon:3d}: median {row['median_ms']:7.2f} ms, "
                f"p90 {row['p90_ms']:7.2f} ms, failures {row['failures']}/{row['steps']}"
            )
    data = DataSettings(runs=1 if args.quick else 6)
    tic = time.perf_counter()
    _, summary = generate_dataset(settings, data, seed=0, progress=False)
    wall = time.perf_counter() - tic
    print(f"generate-data ({data.runs} runs x {data.days:g} d): {wall:.1f} s wall")
    result = {
        "machine": platform.processor() or platform.machine(),
        "quick": args.quick,
        "solves": rows,
        "generate_data": {"runs": data.runs, "wall_s": wall, "n_points": summary["n_points"]},
    }
    write_json(RESULTS / ("mpc_quick.json" if args.quick else "mpc.json"), result)


if __name__ == "__main__":
    main()
