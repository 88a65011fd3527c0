"""Paired closed loops of RTI option variants: band violations, cost and iterations.

Every variant runs the same realizations (campaign seed, runs 0 … R−1) of each
controller, so the differences are paired: per loop, the change in band violations
and the closed-loop cost ratio against the first variant, and the cost ratio against
IPOPT (always run, as the reference). SQP iterations per step are deterministic, so
they compare across variants exactly; step times do not (see ``bench_smpc.py`` for
timing). Loops run in worker processes (one BLAS thread each). Run:

    python benchmarks/bench_rti_options.py --run RUN_DIR \\
        --variant 'step_tol=0.1={"step_tol": 0.1}' --variant 'step_tol=0.3={"step_tol": 0.3}'

``--variant LABEL=JSON`` gives a label and the RTI options
(``bayesmpc.control.solvers.RTI_OPTIONS``; ``Infinity`` is allowed) of one variant.
Results go to ``benchmarks/results/rti_options.json`` (``--out``), written atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results" / "rti_options.json"
DEFAULT_VARIANTS = (
    ("step_tol=0.1", {"step_tol": 0.1}),
    ("step_tol=0.3", {"step_tol": 0.3}),
    ("step_tol=1", {"step_tol": 1.0}),
)
IPOPT = "ipopt"


def _loops(task: tuple[str, str, dict[str, Any] | None, str, int, list[int]]) -> dict[str, Any]:
    """Closed loops ``runs`` of ``controller`` with RTI ``options`` (None: IPOPT)."""
    label, controller, options, run_dir, seed, runs = task
    os.environ["OMP_NUM_THREADS"] = os.environ["OPENBLAS_NUM_THREADS"] = "1"
    from bayesmpc.case_studies.wwtp import closed_loop
    from bayesmpc.case_studies.wwtp.campaign.engine import _mpc_settings
    from bayesmpc.case_studies.wwtp.closed_loop import load_models
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

    cfg = CaseStudyConfig()
    mpc = _mpc_settings(cfg)
    if options is None:
        mpc = mpc.replace(solver=mpc.solver.replace(name="ipopt"))
    models = load_models(Path(run_dir))
    ctrl = closed_loop.build_controller(
        controller, models, cfg.wwtp, mpc, cfg.closed_loop, solver_options=options
    )
    out = []
    for r in runs:
        traj, s = closed_loop.run_episode(ctrl, controller, cfg.wwtp, cfg.closed_loop, seed, r)
        it = np.asarray(traj.iterations, dtype=float)
        out.append(
            {
                "run": r,
                "violations": s["violations"],
                "cost": s["cost"],
                "failures": s["failures"],
                "iterations": float(it.sum()),
                "one_iteration_steps": int(np.sum(it <= 1)),
                "steps": int(it.size),
            }
        )
    return {"label": label, "controller": controller, "loops": out}


def _summary(loops: list[dict], base: list[dict], ipopt: list[dict]) -> dict[str, Any]:
    """Totals of one variant and its paired differences to ``base`` and IPOPT."""
    v = np.array([x["violations"] for x in loops], float)
    steps = sum(x["steps"] for x in loops)
    dv = v - np.array([x["violations"] for x in base], float)
    cost = np.array([x["cost"] for x in loops])
    vs_base = cost / np.array([x["cost"] for x in base])
    vs_ipopt = cost / np.array([x["cost"] for x in ipopt])
    n = len(loops)
    return {
        "loops": n,
        "violations": int(v.sum()),
        "violation_rate_percent": 100.0 * v.sum() / steps,
        "failures": int(sum(x["failures"] for x in loops)),
        "iterations_per_step": sum(x["iterations"] for x in loops) / steps,
        "one_iteration_share": sum(x["one_iteration_steps"] for x in loops) / steps,
        "violations_minus_first_per_loop": float(dv.mean()),
        "violations_minus_first_se": float(dv.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
        "loops_differing_from_first": int(np.sum(dv != 0)),
        "cost_vs_first_mean": float(vs_base.mean()),
        "cost_vs_first_max": float(vs_base.max()),
        "cost_vs_ipopt_mean": float(vs_ipopt.mean()),
        "cost_vs_ipopt_max": float(vs_ipopt.max()),
    }


def _variant(text: str) -> tuple[str, dict[str, Any]]:
    """``LABEL=JSON`` (the label may hold ``=`` itself: the JSON starts at ``={``)."""
    start = text.find("={")
    if start <= 0:
        raise argparse.ArgumentTypeError(f"expected LABEL=JSON (a JSON object), got {text!r}")
    label, options = text[:start], text[start + 1 :]
    try:
        value = json.loads(options)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"options of {label!r} are not JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"options of {label!r} must be a JSON object")
    return label, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="trained run directory")
    ap.add_argument("--controllers", default="smpc-gp,smpc-bnn,hybrid-gp")
    ap.add_argument("--runs", type=int, default=40, help="realizations per controller")
    ap.add_argument("--seed", type=int, default=3, help="campaign seed of the realizations")
    ap.add_argument("--workers", type=int, default=2, help="worker processes")
    ap.add_argument(
        "--variant",
        type=_variant,
        action="append",
        help="LABEL=JSON of RTI options (repeatable; first = the paired base; "
        "default: step_tol 0.1, 0.3, 1)",
    )
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON file to write")
    args = ap.parse_args()
    if args.runs < 2 or args.workers < 1:
        ap.error("--runs must be >= 2 and --workers >= 1")
    variants = list(args.variant or DEFAULT_VARIANTS)
    controllers = [c for c in args.controllers.split(",") if c]
    chunks = [list(range(k, args.runs, args.workers)) for k in range(args.workers)]
    tasks = [
        (label, c, options, str(args.run), args.seed, runs)
        for c in controllers
        for label, options in [*variants, (IPOPT, None)]
        for runs in chunks
        if runs
    ]
    loops: dict[tuple[str, str], list[dict]] = {}
    tic = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_loops, t) for t in tasks]
        for done, fut in enumerate(as_completed(futures), 1):
            res = fut.result()
            loops.setdefault((res["controller"], res["label"]), []).extend(res["loops"])
            print(f"[{done}/{len(tasks)}] {res['controller']} {res['label']}", flush=True)
    rows = []
    for c in controllers:
        order = {lab: sorted(loops[(c, lab)], key=lambda x: x["run"]) for lab, _ in variants}
        ipopt = sorted(loops[(c, IPOPT)], key=lambda x: x["run"])
        base = order[variants[0][0]]
        for label, options in [*variants, (IPOPT, None)]:
            row = {"controller": c, "variant": label, "options": options}
            row.update(_summary(order.get(label, ipopt), base, ipopt))
            rows.append(row)
            print(
                f"{c:10s} {label:16s} violations {row['violations']:5d} "
                f"({row['violation_rate_percent']:.2f} %, {row['violations_minus_first_per_loop']:+.3f}"
                f" ± {row['violations_minus_first_se'] or 0:.3f}/loop vs first) "
                f"iterations/step {row['iterations_per_step']:.3f} "
                f"(1 iteration: {100 * row['one_iteration_share']:.1f} %) "
                f"cost/IPOPT {row['cost_vs_ipopt_mean']:.5f} (max {row['cost_vs_ipopt_max']:.5f}) "
                f"failures {row['failures']}"
            )
    write_json(
        args.out,
        {
            "description": __doc__.split("\n\n")[0],
            "command": "python benchmarks/bench_rti_options.py "
            + " ".join(f"'{a}'" if " " in a else a for a in sys.argv[1:]),
            "machine": platform.machine(),
            "processor": platform.processor(),
            "seed": args.seed,
            "runs": args.runs,
            "wall_s": time.perf_counter() - tic,
            "rows": rows,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
