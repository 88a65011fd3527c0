"""qrqp's iteration cap before the backup QP: time per RTI iteration on replayed QPs.

Runs the default RTI (qrqp backed by PIQP) over closed loops of each controller,
records the inputs of every compiled RTI iteration (the same QPs for every variant),
then replays them on RTI solvers that differ only in qrqp's ``max_iter``: a QP that
qrqp does not solve within the cap goes to the backup, as in a real step. Variants
alternate QP by QP and each QP's time is the minimum of ``--repeats`` replays, so
the machine's slow phases hit every cap alike. Records, per controller and cap, the
backup solves and the mean, median, p90, p99 and maximum time of one iteration (QP
data, QP, KKT check, backup if needed). Run:

    python benchmarks/bench_qrqp_cap.py --run RUN_DIR [--caps 8,12,16,25,40] [--runs 5]

Results go to ``benchmarks/results/qrqp_cap.json`` (``--out``), written atomically.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.case_studies.wwtp import closed_loop
from bayesmpc.case_studies.wwtp.campaign.engine import _mpc_settings
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.control.ocp import transcribe
from bayesmpc.control.rti import QRQP_BACKED_MAX_ITER, RTISolver
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results" / "qrqp_cap.json"


def captured_iterations(controller: str, run_dir: Path, seed: int, runs: int) -> tuple:
    """The controller, and the inputs of every compiled RTI iteration over ``runs`` loops."""
    cfg = CaseStudyConfig()
    models = closed_loop.load_models(run_dir)
    mpc = closed_loop.build_controller(
        controller, models, cfg.wwtp, _mpc_settings(cfg), cfg.closed_loop
    )
    rti = mpc._solver.primary  # the benchmark reads the RTI's buffers: private on purpose
    inputs: list[list[np.ndarray]] = []
    evaluate = rti._eval

    def recording() -> None:
        inputs.append([a.copy() for a in rti._in])
        evaluate()

    rti._eval = recording
    for r in range(runs):
        closed_loop.run_episode(mpc, controller, cfg.wwtp, cfg.closed_loop, seed, r)
    rti._eval = evaluate
    return mpc, inputs


def replay(solvers: dict[int, RTISolver], inputs: list, repeats: int) -> dict[int, dict]:
    """Per cap: backups and the time (ms) of each iteration, min over ``repeats``."""
    times = {c: np.full((repeats, len(inputs)), np.inf) for c in solvers}
    backups = dict.fromkeys(solvers, 0)
    for rep in range(repeats):
        for i, inp in enumerate(inputs):
            for c, s in solvers.items():
                for buf, value in zip(s._in, inp, strict=True):
                    buf[:] = value
                tic = time.perf_counter()
                _, _, backed_up = s._iteration(s._eval)  # as RTISolver.__call__ iterates
                times[c][rep, i] = time.perf_counter() - tic
                backups[c] += backed_up and rep == 0
    out = {}
    for c in solvers:
        ms = times[c].min(axis=0) * 1e3
        out[c] = {
            "max_iter": c,
            "backup_solves": backups[c],
            "mean_ms": float(ms.mean()),
            "median_ms": float(np.median(ms)),
            "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="trained run directory")
    ap.add_argument("--controllers", default="smpc-gp,smpc-bnn")
    ap.add_argument("--caps", default="8,12,16,25,40", help="qrqp max_iter values")
    ap.add_argument("--runs", type=int, default=5, help="closed loops captured per controller")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed of the loops")
    ap.add_argument("--repeats", type=int, default=2, help="replays of every QP (min taken)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON file to write")
    args = ap.parse_args()
    caps = [int(c) for c in args.caps.split(",") if c]
    if not caps or min(caps) < 1 or args.runs < 1 or args.repeats < 1:
        ap.error("--caps must be integers >= 1, --runs and --repeats >= 1")
    rows: list[dict[str, Any]] = []
    for controller in [c for c in args.controllers.split(",") if c]:
        mpc, inputs = captured_iterations(controller, args.run, args.seed, args.runs)
        nlp, layout = transcribe(mpc.ocp)
        solvers = {
            c: RTISolver(nlp, layout, jit=True, qp_options={"max_iter": c}, name="mpc_rti_qrqp")
            for c in caps
        }
        print(f"{controller}: replaying {len(inputs)} RTI iterations", flush=True)
        for c, row in replay(solvers, inputs, args.repeats).items():
            rows.append({"controller": controller, "iterations_replayed": len(inputs), **row})
            print(
                f"  cap {c:4d}: backups {row['backup_solves']:4d} mean {row['mean_ms']:.3f} "
                f"median {row['median_ms']:.3f} p90 {row['p90_ms']:.3f} "
                f"p99 {row['p99_ms']:.3f} max {row['max_ms']:.2f} ms per iteration"
            )
    write_json(
        args.out,
        {
            "description": __doc__.split("\n\n")[0],
            "command": "python benchmarks/bench_qrqp_cap.py " + " ".join(sys.argv[1:]),
            "machine": platform.machine(),
            "default_cap": QRQP_BACKED_MAX_ITER,
            "seed": args.seed,
            "runs": args.runs,
            "repeats": args.repeats,
            "rows": rows,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
