"""How far ahead must a controller see to keep the band? A receding-horizon oracle.

``feasibility_oracle.py`` shows that a plan over the *whole* run keeps every band step.
A controller sees only its horizon. This benchmark runs the clairvoyant least-violation
planner (:class:`bayesmpc.simulation.oracle.LeastViolationPlanner`: true Contois plant,
true future S_f, RK4 with 4 substeps) in receding horizon: at every step it plans ``H``
steps ahead, minimizing only the band violation (no tracking cost), and applies the first
input to the true plant, without process noise. Band steps it still leaves are those no
controller seeing ``H`` steps ahead can keep, however good its model.

Realizations: the runs of ``--seed`` (the influent of campaign run ``(seed, run)``) whose
S_f falls below the steady-state limit at some band step (the runs where the band can be
lost at all, ``feasibility_oracle.py``'s first criterion), at most ``--max-runs`` of them.
Each closed loop starts at the reference state ``x_ref`` ``--lead`` days before the band
(t = 30 d).

Prints and records ``benchmarks/results/receding_oracle.json``. Run:

    python benchmarks/receding_oracle.py --seed 2 --horizons 32,64 --max-runs 12
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import casadi as ca
import numpy as np
from feasibility_oracle import (
    least_violation_planner,
    oracle_step,
    steady_state_max_biomass_per_sf,
)
from tqdm.auto import tqdm

from bayesmpc.case_studies.wwtp.closed_loop import realization
from bayesmpc.case_studies.wwtp.plant import WWTPSettings, funnel_bounds
from bayesmpc.io import write_json
from bayesmpc.simulation.oracle import LeastViolationPlanner

RESULTS = Path(__file__).resolve().parent / "results"


def hard_runs(wwtp: WWTPSettings, seed: int, runs: int, days: float) -> list[int]:
    """Runs of ``seed`` whose S_f is below the steady-state limit at some band step."""
    n = round(days / wwtp.dt)
    t = wwtp.dt * np.arange(1, n + 1)
    lo, _ = funnel_bounds(wwtp, t)
    band = t >= wwtp.funnel.start_time
    c = steady_state_max_biomass_per_sf(wwtp)
    out = []
    for run in range(runs):
        influent, _ = realization(wwtp, seed, run, n)
        if np.any((c * influent(t) < lo)[band]):
            out.append(run)
    return out


def receding_violations(
    wwtp: WWTPSettings,
    planner: LeastViolationPlanner,
    step: ca.Function,
    seed: int,
    run: int,
    days: float,
    lead: float,
) -> tuple[int, int]:
    """Band violations and failed solves of the receding oracle on one realization."""
    H, dt = planner.steps, wwtp.dt
    n = round(days / dt)
    influent, _ = realization(wwtp, seed, run, n)
    k0 = round((wwtp.funnel.start_time - lead) / dt)
    x = np.array(wwtp.x_ref)
    guess = np.full((H, 1), wwtp.u_ref[0])
    violations = failed = 0
    for k in range(k0, n):
        t = dt * np.arange(k, k + H + 1)
        lo, hi = funnel_bounds(wwtp, t[1:])
        band = t[1:] >= wwtp.funnel.start_time
        plan = planner.solve(
            x,
            influent(t[:-1])[:, None],
            np.where(band, lo, -np.inf),
            np.where(band, hi, np.inf),
            guess,
        )
        failed += not plan.success
        guess = np.vstack([plan.u[1:], plan.u[-1:]])
        x = np.array(step(x, plan.u[0], [influent(t[0])])).ravel()
        if band[0] and not lo[0] - 1e-3 <= x[0] <= hi[0] + 1e-3:
            violations += 1
    return violations, failed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=2, help="campaign seed of the realizations")
    parser.add_argument("--runs", type=int, default=50, help="runs 0..runs-1 searched")
    parser.add_argument("--max-runs", type=int, default=12, help="at most this many hard runs")
    parser.add_argument("--horizons", default="32,64", help="oracle horizons H, steps")
    parser.add_argument("--days", type=float, default=50.0, help="closed-loop length, d")
    parser.add_argument(
        "--lead", type=float, default=16.0, help="start this long before the band, d"
    )
    args = parser.parse_args()
    wwtp = WWTPSettings()
    horizons = [int(h) for h in args.horizons.split(",")]
    tic = time.perf_counter()
    runs = hard_runs(wwtp, args.seed, args.runs, args.days)[: args.max_runs]
    n_band = round((args.days - wwtp.funnel.start_time) / wwtp.dt) + 1
    rows = []
    step = oracle_step(wwtp)
    for H in horizons:
        planner = least_violation_planner(wwtp, H)
        per_run, failed = {}, 0
        for run in tqdm(runs, desc=f"receding oracle H={H}", unit="run"):
            v, f = receding_violations(wwtp, planner, step, args.seed, run, args.days, args.lead)
            per_run[str(run)], failed = v, failed + f
        total = sum(per_run.values())
        rows.append(
            {
                "horizon_steps": H,
                "horizon_days": H * wwtp.dt,
                "violations": total,
                "violation_fraction_of_these_runs": total / (n_band * len(runs)),
                "runs_with_violations": sum(v > 0 for v in per_run.values()),
                "per_run": per_run,
                "failed_solves": failed,
            }
        )
        print(
            f"H = {H} ({H * wwtp.dt:g} d): {total} band violations on {len(runs)} hard runs "
            f"({rows[-1]['runs_with_violations']} runs with any), {failed} failed solves",
            flush=True,
        )
    out = {
        "command": (
            f"python benchmarks/receding_oracle.py --seed {args.seed} --runs {args.runs} "
            f"--max-runs {args.max_runs} --horizons {args.horizons} --lead {args.lead:g}"
        ),
        "machine": platform.platform(),
        "seed": args.seed,
        "runs": runs,
        "band_steps_per_run": n_band,
        "start": f"x_ref at {wwtp.funnel.start_time - args.lead:g} d",
        "noise": "none",
        "rows": rows,
        "wall_time_s": time.perf_counter() - tic,
    }
    write_json(RESULTS / "receding_oracle.json", out)
    print(f"wrote {RESULTS / 'receding_oracle.json'}")


if __name__ == "__main__":
    main()
