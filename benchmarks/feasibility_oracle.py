"""How much of the band could any controller keep? Two physical bounds on the case study.

For each closed-loop realization (the influent S_f of ``(seed, run)``, as in campaigns):

1. **steady state**: at each band step, whether the largest steady-state biomass the
   Contois plant reaches at that S_f with any constant flow 0 ≤ F ≤ 2 lies below the
   lower band edge (a step no controller holds for long);
2. **clairvoyant plan**: the least-violation input sequence over the whole run from
   X_0 = 0.2, knowing the whole future S_f, without noise
   (:class:`bayesmpc.simulation.oracle.LeastViolationPlanner`, RK4 with 4 substeps):
   band steps it still violates are unavoidable for any controller.

Prints and records ``benchmarks/results/feasibility_oracle.json``. Run:

    python benchmarks/feasibility_oracle.py --seed 2 --runs 50
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
from bayesmpc.case_studies.wwtp.closed_loop import realization
from bayesmpc.case_studies.wwtp.plant import WWTPSettings, contois_plant, funnel_bounds
from bayesmpc.io import write_json
from bayesmpc.simulation.oracle import LeastViolationPlanner
from bayesmpc.systems.base import discretize

RESULTS = Path(__file__).resolve().parent / "results"


def steady_state_max_biomass_per_sf(wwtp: WWTPSettings) -> float:
    """max over 0 < F ≤ 2 of the Contois steady-state X per unit S_f (X_ss is linear in S_f)."""
    P = wwtp.plant
    F = np.linspace(1e-3, MPC_SETTINGS.u_ub[0], 4000)
    D = F / P.V
    r = (D + P.K_d) / P.mu_max_con
    g = P.Y * D / (D + P.K_d)
    x_per_sf = np.where(r < 1, g / (1 + g * P.B_c * r / (1 - r)), 0.0)
    return float(x_per_sf.max())


def oracle_step(wwtp: WWTPSettings):
    """The oracles' plant: the true Contois model, RK4 with 4 substeps per sampling interval."""
    return discretize(contois_plant(wwtp.plant), wwtp.dt, "rk4", 4)


def least_violation_planner(wwtp: WWTPSettings, steps: int) -> LeastViolationPlanner:
    """The least-violation planner over ``steps`` steps of :func:`oracle_step`, biomass band
    (the case study's MPC bounds and scales)."""
    m = MPC_SETTINGS
    return LeastViolationPlanner(
        oracle_step(wwtp), steps, 0, m.u_lb, m.u_ub, m.x_lb, m.x_ub, m.x_scale, m.u_scale
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=2, help="campaign seed of the realizations")
    parser.add_argument("--runs", type=int, default=50, help="realizations (runs 0..runs-1)")
    parser.add_argument("--days", type=float, default=50.0, help="closed-loop length, d")
    args = parser.parse_args()
    wwtp = WWTPSettings()
    n = round(args.days / wwtp.dt)
    t = wwtp.dt * np.arange(n + 1)
    lo, hi = funnel_bounds(wwtp, t[1:])
    band = t[1:] >= wwtp.funnel.start_time
    lo_b, hi_b = np.where(band, lo, -np.inf), np.where(band, hi, np.inf)
    c = steady_state_max_biomass_per_sf(wwtp)
    tic = time.perf_counter()
    planner = least_violation_planner(wwtp, n)
    build_s = time.perf_counter() - tic
    steady, unavoidable, failed, worst = [], [], 0, 0.0
    for run in tqdm(range(args.runs), desc="oracle", unit="run"):
        influent, _ = realization(wwtp, args.seed, run, n)
        sf_next = influent(t[1:])
        steady.append(int(np.sum((c * sf_next < lo)[band])))
        plan = planner.solve(
            np.array(wwtp.x0), influent(t[:-1])[:, None], lo_b, hi_b, np.full((n, 1), wwtp.u_ref[0])
        )
        failed += not plan.success
        unavoidable.append(int(np.sum(plan.unavoidable[band])))
        worst = max(worst, float(plan.violation.max()))
    n_band = int(band.sum()) * args.runs
    out = {
        "command": f"python benchmarks/feasibility_oracle.py --seed {args.seed} --runs {args.runs}",
        "machine": platform.platform(),
        "seed": args.seed,
        "runs": args.runs,
        "band_steps": n_band,
        "steady_state_max_X_per_Sf": c,
        "steady_state_infeasible_steps": int(sum(steady)),
        "steady_state_infeasible_fraction": sum(steady) / n_band,
        "runs_with_steady_state_infeasible_steps": int(sum(s > 0 for s in steady)),
        "clairvoyant_unavoidable_steps": int(sum(unavoidable)),
        "clairvoyant_unavoidable_fraction": sum(unavoidable) / n_band,
        "clairvoyant_worst_violation_mg_L": worst,
        "clairvoyant_failed_solves": failed,
        "planner_build_s": build_s,
        "wall_time_s": time.perf_counter() - tic,
    }
    print(
        f"steady state: {out['steady_state_infeasible_fraction']:.2%} of {n_band} band steps "
        f"below the lower edge at any constant F ({out['runs_with_steady_state_infeasible_steps']} "
        f"of {args.runs} runs); clairvoyant plan: {out['clairvoyant_unavoidable_fraction']:.2%} "
        f"unavoidable (worst {worst:.3f} mg/L, {failed} failed solves)"
    )
    write_json(RESULTS / "feasibility_oracle.json", out)
    print(f"wrote {RESULTS / 'feasibility_oracle.json'}")


if __name__ == "__main__":
    main()
