"""How well do the stochastic MPCs' own plans predict X days ahead? (issue 11 diagnosis)

For each closed loop, at every band-phase step the plan's predicted X at +h intervals
(mean μ and propagated σ) is compared with the X the plant then reached (the plan's
first input is applied, later ones are re-planned, so this measures the plan, not an
open-loop simulation). Per controller and lead time it records the mean absolute
error, the mean predicted σ and the coverage of the central 90 % interval
(|z| ≤ 1.645 with z = (X − μ)/σ): 90 % if the plans' uncertainty is honest.

    python benchmarks/plan_error.py --run RUN --config docs/campaign/exact-penalty/ablation/coarse-8d.toml

writes ``benchmarks/results/plan_error.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bayesmpc.case_studies.wwtp import closed_loop
from bayesmpc.case_studies.wwtp.config import load_config
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results" / "plan_error.json"
Z90 = 1.6448536269514722


def plan_errors(name: str, models, cfg, seed: int, run: int, leads: list[int]) -> dict:
    """Per lead: (errors, predicted stds) of X over the band-phase steps of one loop."""
    wwtp, cl = cfg.wwtp, cfg.closed_loop
    ctrl = closed_loop.build_controller(name, models, wwtp, cfg.mpc, cl)
    plans: list[tuple[np.ndarray, np.ndarray]] = []
    make_step = ctrl.make_step

    def recording_step(x, p, t=0.0):
        u = make_step(x, p, t)
        if not ctrl.stats.success:  # a failed solve has no plan: skipped below
            plans.append((np.zeros(0), np.zeros(0)))
            return u
        sd = np.sqrt(np.maximum(ctrl.stats.predicted_sigma[:, 0], 0.0))
        plans.append((ctrl.stats.predicted_x[:, 0].copy(), sd))
        return u

    ctrl.make_step = recording_step
    traj, _ = closed_loop.run_episode(ctrl, name, wwtp, cl, seed, run)
    offsets = ctrl.ocp.node_offsets
    out = {}
    for h in leads:
        node = int(np.searchsorted(offsets, h))
        if node >= len(offsets) or offsets[node] != h:
            raise ValueError(f"lead {h} is not a node of the plan (nodes {offsets.tolist()})")
        err, sd = [], []
        for k, (mu, sig) in enumerate(plans):
            if traj.t[k] < wwtp.funnel.start_time or k + h >= len(traj.t) or not mu.size:
                continue
            err.append(traj.x[k + h, 0] - mu[node])
            sd.append(sig[node])
        out[h] = (np.array(err), np.array(sd))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="run directory with trained models")
    ap.add_argument("--config", default=None, help="TOML overriding the defaults")
    ap.add_argument("--seed", type=int, default=3, help="campaign seed of the realizations")
    ap.add_argument("--runs", default="42,16,24,40", help="comma-separated run indices")
    ap.add_argument("--controllers", default="smpc-gp,smpc-bnn,smpc-true")
    ap.add_argument("--leads", default="8,16,32", help="lead times, sampling intervals")
    ap.add_argument("--out", default=str(RESULTS), help="result file (JSON)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    models = closed_loop.load_models(args.run)
    runs = [int(r) for r in args.runs.split(",")]
    leads = [int(h) for h in args.leads.split(",")]
    result = {
        "seed": args.seed,
        "runs": runs,
        "config": args.config,
        "dt_d": cfg.wwtp.dt,
        "leads_steps": leads,
        "controllers": {},
    }
    for name in args.controllers.split(","):
        pooled: dict[int, list] = {h: [[], []] for h in leads}
        for run in runs:
            for h, (e, s) in plan_errors(name, models, cfg, args.seed, run, leads).items():
                pooled[h][0].append(e)
                pooled[h][1].append(s)
            print(f"{name} run {run} done", file=sys.stderr, flush=True)
        rows = {}
        for h in leads:
            e, s = np.concatenate(pooled[h][0]), np.concatenate(pooled[h][1])
            z = e / np.maximum(s, 1e-9)
            rows[str(h)] = {
                "lead_d": h * cfg.wwtp.dt,
                "n": int(e.size),
                "mean_abs_error": float(np.mean(np.abs(e))),
                "mean_error": float(np.mean(e)),
                "mean_predicted_std": float(np.mean(s)),
                "coverage_90": float(np.mean(np.abs(z) <= Z90)),
            }
            r = rows[str(h)]
            print(
                f"{name:10s} +{r['lead_d']:.0f} d: |error| {r['mean_abs_error']:6.2f} mg/L, "
                f"bias {r['mean_error']:+6.2f}, predicted std {r['mean_predicted_std']:5.2f}, "
                f"90 % coverage {100 * r['coverage_90']:5.1f} %"
            )
        result["controllers"][name] = rows
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
