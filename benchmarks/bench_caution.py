"""Stochastic MPC with and without caution (data-support variance inflation), inside and
outside the training data.

For each reference (``in``: the spec's, inside the training data; ``out``: the plant's
steady state at ``--F-out``, outside the data's steady-state range), each stochastic MPC
and caution off/on, runs ``--runs`` closed loops (N = 32, the default closed-loop
settings, the same noise and influent realizations for every controller) and records
band violations, realized cost (whole loop and band period t >= 30 d), step times and the data-support deficit of the visited
states. The out-of-data reference is the ``[wwtp] x_ref`` / ``u_ref`` setting; the same
loop is ``bayesmpc closed-loop --config FILE`` with, in FILE::

    [wwtp]
    x_ref = [1058.48, 133.690]   # printed by this script for --F-out
    u_ref = [0.9]

    [closed_loop]
    caution = true

First, it times the per-step learned terms (the one mapped evaluation of mean, Jacobian
and variance along the plan) with and without caution. Writes
``benchmarks/results/caution.json``. Run:

    python benchmarks/bench_caution.py --run DIR   # DIR: data + trained models (all kinds)
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import numpy as np

from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
from bayesmpc.case_studies.wwtp.closed_loop import (
    ClosedLoopSettings,
    build_controller,
    load_models,
    run_episode,
)
from bayesmpc.case_studies.wwtp.evaluate import dataset_wwtp, plant_steady_state
from bayesmpc.case_studies.wwtp.train import ensure_support
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results"


def stage_cost(wwtp, traj, mask: np.ndarray) -> float:
    """Realized stage cost (spec weights) summed over the steps selected by ``mask``.

    The same terms as ``closed_loop_cost`` (states after each step, input, input rate),
    restricted to the band period so that the start-up does not dominate.
    """
    ex = traj.x[1:] - np.array(wwtp.x_ref)
    eu = traj.u - np.array(wwtp.u_ref)
    du = np.diff(np.vstack([np.array(wwtp.u_ref)[None, :], traj.u]), axis=0)
    m = MPC_SETTINGS
    terms = ex**2 * np.array(m.Q) + eu**2 * np.array(m.R) + du**2 * np.array(m.Rc)
    return float(np.sum(terms[mask]))


def learned_terms_cost(wwtp, models, horizon: int, calls: int = 200) -> list[dict]:
    """Time of the per-step learned terms (one mapped call over the horizon), caution off/on.

    This is what the caution adds to every MPC step with the linearized mean and
    zero-order tightening: the wrapped variance is evaluated in the same mapped call.
    """
    from bayesmpc.case_studies.wwtp.closed_loop import hybrid_model

    out = []
    X = np.tile(np.array(wwtp.x_ref)[:, None], (1, horizon))
    U = np.full((1, horizon), wwtp.u_ref[0])
    for kind, bundle in models.items():
        for jit in (False, True):
            for caution in (False, True):
                fn = hybrid_model(wwtp, bundle, caution).propagation().plan_terms(horizon, jit)
                fn(X, U, 5500.0)
                times = []
                for _ in range(calls):
                    tic = time.perf_counter()
                    fn(X, U, 5500.0)
                    times.append(time.perf_counter() - tic)
                row = {
                    "model": kind,
                    "jit": jit,
                    "caution": caution,
                    "horizon": horizon,
                    "median_ms": float(np.median(times) * 1e3),
                    "p90_ms": float(np.percentile(times, 90) * 1e3),
                    "support_centers": bundle.support.n_centers if caution else 0,
                }
                out.append(row)
                print(
                    f"learned terms {kind:10s} jit={int(jit)} caution={int(caution)} "
                    f"median {row['median_ms']:.3f} ms p90 {row['p90_ms']:.3f} ms",
                    flush=True,
                )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument("--runs", type=int, default=3, help="closed loops per case")
    parser.add_argument("--days", type=float, default=50.0, help="closed-loop length, d")
    parser.add_argument("--F-out", type=float, default=0.9, help="out-of-data reference F, L/d")
    parser.add_argument(
        "--controllers", default="smpc-gp,smpc-sparse-gp,smpc-bnn", help="comma-separated"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "caution.json")
    args = parser.parse_args()
    wwtp_in = dataset_wwtp(args.run)
    models = load_models(args.run)
    for kind, bundle in models.items():
        ensure_support(bundle, args.run / kind, args.run)
    Sf = wwtp_in.influent.base
    x_out = plant_steady_state(wwtp_in, args.F_out, Sf)
    wwtp_out = dataclasses.replace(
        wwtp_in, x_ref=tuple(float(v) for v in x_out), u_ref=(float(args.F_out),)
    )
    print(f"out-of-data reference: x_ref = {x_out.round(3).tolist()}, u_ref = {args.F_out}")
    terms = learned_terms_cost(wwtp_in, models, MPC_SETTINGS.horizon)
    references = {"in": wwtp_in, "out": wwtp_out}
    rows = []
    for ref, wwtp in references.items():
        for name in args.controllers.split(","):
            # only the stochastic MPCs use the variance, so only they have a caution case
            for caution in (False, True) if name.startswith("smpc-") else (False,):
                cl = ClosedLoopSettings(days=args.days, caution=caution)
                tic = time.perf_counter()
                controller = build_controller(name, models, wwtp, MPC_SETTINGS, cl)
                build_s = time.perf_counter() - tic
                per_run, step_ms, deficit, band_cost = [], [], [], []
                kind = name.split("-", 1)[1] if "-" in name else None
                for r in range(args.runs):
                    traj, s = run_episode(controller, name, wwtp, cl, seed=args.seed, run=r)
                    per_run.append(s)
                    step_ms.append(traj.solve_time_s * 1e3)
                    band = traj.t >= wwtp.funnel.start_time
                    band_cost.append(stage_cost(wwtp, traj, band[1:]))
                    if kind in models and models[kind].support is not None:
                        deficit.append(models[kind].support.deficit(traj.x[band]))
                ms = np.concatenate(step_ms)
                viol = [s["violations"] for s in per_run]
                n_band = [s["n_band_steps"] for s in per_run]
                row = {
                    "reference": ref,
                    "x_ref": list(wwtp.x_ref),
                    "u_ref": list(wwtp.u_ref),
                    "controller": name,
                    "caution": caution,
                    "runs": args.runs,
                    "build_s": build_s,
                    "median_step_ms": float(np.median(ms)),
                    "p90_step_ms": float(np.percentile(ms, 90)),
                    "violations": viol,
                    "violation_rate": float(np.sum(viol) / np.sum(n_band))
                    if np.sum(n_band)
                    else None,
                    "max_violation": float(max(s["max_violation"] for s in per_run)),
                    "cost": [s["cost"] for s in per_run],
                    "mean_cost": float(np.mean([s["cost"] for s in per_run])),
                    "band_cost": band_cost,
                    "mean_band_cost": float(np.mean(band_cost)),
                    "failures": int(sum(s["failures"] for s in per_run)),
                    "mean_support_deficit_band": float(np.mean(np.concatenate(deficit)))
                    if deficit and np.concatenate(deficit).size
                    else None,
                }
                rows.append(row)
                print(
                    f"{ref:3s} {name:15s} caution={int(caution)} median {row['median_step_ms']:6.2f}"
                    f" ms p90 {row['p90_step_ms']:6.2f} ms build {build_s:5.1f} s viol {viol} "
                    f"rate {row['violation_rate']} cost {row['mean_cost']:.4g} "
                    f"band cost {row['mean_band_cost']:.4g} "
                    f"deficit {row['mean_support_deficit_band']}",
                    flush=True,
                )
    write_json(
        args.out,
        {
            "machine": platform.machine(),
            "command": "python benchmarks/bench_caution.py --run DIR",
            "days": args.days,
            "runs": args.runs,
            "seed": args.seed,
            "F_out": args.F_out,
            "horizon": MPC_SETTINGS.horizon,
            "probability": MPC_SETTINGS.probability,
            "learned_terms": terms,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
