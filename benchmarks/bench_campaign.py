"""Campaign throughput: closed loops per minute on a LocalCluster of 1 and of 2 workers.

Each worker count runs a fresh campaign (a temporary copy of the run directory's models,
so nothing is resumed) and records the wall time including cluster start and stop, and
the compute span from the first task start to the last result. Results are merged into
benchmarks/results/campaign_throughput.json under the mode ("closed-loop" or
"synthetic"). Run:

    python benchmarks/bench_campaign.py --run RUN_DIR [--runs 3] [--controllers ...]
    python benchmarks/bench_campaign.py --synthetic   # CPU-bound stand-in episode
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.case_studies.wwtp.campaign import read_runs, run_campaign
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig, load_config
from bayesmpc.io import read_json, write_json
from bayesmpc.learning.registry import known_kinds

RESULTS = Path(__file__).resolve().parent / "results" / "campaign_throughput.json"


def synthetic_episode(
    name: str,
    models: dict[str, Any],
    config_dict: dict[str, Any],
    seed: int,
    run: int,
    *,
    steps: int = 400,
    solves_per_step: int = 200,
) -> dict[str, Any]:
    """SYNTHETIC stand-in for a closed loop: fixed CPU work (dense 40x40 solves) per step.

    Not the case study: only for measuring the campaign machinery's throughput. Shipped
    to the workers by value (this module runs as ``__main__``).
    """
    rng = np.random.default_rng([seed, run])
    A = rng.normal(size=(40, 40)) + 40 * np.eye(40)
    b = rng.normal(size=40)
    step_ms = np.empty(steps)
    X = np.empty(steps + 1)
    X[0] = 1000.0
    for k in range(steps):
        tic = time.perf_counter()
        for _ in range(solves_per_step):
            b = np.linalg.solve(A, b) + 1e-3
        step_ms[k] = (time.perf_counter() - tic) * 1e3
        X[k + 1] = X[k] + rng.normal(0.0, 2.0)
    return {
        "violations": 0,
        "max_violation": 0.0,
        "cost": float(b @ b),
        "total_time_s": float(step_ms.sum() / 1e3),
        "median_step_ms": float(np.median(step_ms)),
        "p90_step_ms": float(np.percentile(step_ms, 90)),
        "failures": 0,
        "soft_slack_max": 0.0,
        "n_steps": steps,
        "X_near_edge": X.tolist(),
    }


def _fresh_run_dir(source: Path | None) -> Path:
    """A temporary run directory with copies of the source's model folders."""
    target = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    if source is not None:
        for kind in known_kinds():
            if (source / kind / "model.json").is_file():
                shutil.copytree(source / kind, target / kind)
    return target


def measure(
    source: Path | None,
    workers: int,
    runs: int,
    controllers: str,
    config: CaseStudyConfig,
    episode_fn: Any,
) -> dict[str, Any]:
    """One fresh campaign on ``workers`` local processes; its throughput figures."""
    run_dir = _fresh_run_dir(source)
    load_before = os.getloadavg()
    try:
        tic = time.perf_counter()
        summary = run_campaign(
            run_dir,
            runs,
            controllers,
            seed=0,
            workers=workers,
            config=config,
            progress=False,
            episode_fn=episode_fn,
        )
        wall = time.perf_counter() - tic
        records = read_runs(run_dir / "campaign" / "runs.jsonl")
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    n = len(records)
    span = max(r["finished_unix"] for r in records) - min(r["started_unix"] for r in records)
    return {
        "workers": workers,
        "closed_loops": n,
        "wall_s": wall,
        "compute_span_s": span,
        "loops_per_min_wall": 60.0 * n / wall,
        "loops_per_min_compute": 60.0 * n / span,
        "mean_task_s": float(np.mean([r["task_seconds"] for r in records])),
        "median_step_ms": {
            c: r["step_time_ms"]["median_of_medians"] for c, r in summary["results"].items()
        },
        # steps on which the controller's solver failed (after any IPOPT fallback) and
        # the pooled step violation rate, per controller
        "failed_steps": {c: r["failures"] for c, r in summary["results"].items()},
        "step_violation_rate": {
            c: r["step_violation_rate"]["estimate"] for c, r in summary["results"].items()
        },
        "loadavg_1min_before": load_before[0],
        "loadavg_1min_after": os.getloadavg()[0],
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Campaign throughput (closed loops per minute) with 1 and 2 workers."
    )
    parser.add_argument(
        "--run",
        type=Path,
        default=None,
        help="trained run directory (models in RUN/<kind>/); required unless --synthetic",
    )
    parser.add_argument("--runs", type=int, default=3, help="runs per controller (default 3)")
    parser.add_argument(
        "--controllers",
        default=None,
        help="comma-separated (default nominal,smpc-gp; synthetic: nominal)",
    )
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument(
        "--days",
        type=float,
        default=None,
        help="closed-loop length, d (default: the configuration's)",
    )
    parser.add_argument("--config", default=None, help="TOML file overriding the defaults")
    parser.add_argument(
        "--synthetic",
        action="store_true",
        help="use a CPU-bound SYNTHETIC episode instead of the closed loop",
    )
    parser.add_argument("--steps", type=int, default=400, help="synthetic steps (default 400)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"results file ({RESULTS})")
    return parser


def main() -> None:
    args = _parser().parse_args()
    config = load_config(args.config)
    if args.days is not None:
        config = config.replace(closed_loop=config.closed_loop.replace(days=args.days))
    if args.synthetic:
        mode, episode_fn = "synthetic", functools.partial(synthetic_episode, steps=args.steps)
        controllers = args.controllers or "nominal"
    else:
        if args.run is None:
            raise SystemExit("bench_campaign: --run DIR is required unless --synthetic")
        try:
            import bayesmpc.case_studies.wwtp.closed_loop  # noqa: F401
        except ImportError as exc:
            raise SystemExit(
                f"bench_campaign: closed loop not available ({exc}); use --synthetic"
            ) from exc
        mode, episode_fn = "closed-loop", None
        controllers = args.controllers or "nominal,smpc-gp"
    entries = []
    for workers in (int(w) for w in args.workers.split(",")):
        entry = measure(args.run, workers, args.runs, controllers, config, episode_fn)
        entries.append(entry)
        print(
            f"{mode}: {workers} worker(s): {entry['closed_loops']} loops in "
            f"{entry['wall_s']:.1f} s wall ({entry['loops_per_min_wall']:.1f}/min), "
            f"{entry['compute_span_s']:.1f} s compute ({entry['loops_per_min_compute']:.1f}/min)"
            f", load {entry['loadavg_1min_before']:.1f}"
        )
    results = read_json(args.out) if args.out.is_file() else {}
    results[mode] = {
        "episode": "SYNTHETIC CPU-bound stand-in (not the case study)"
        if args.synthetic
        else "closed loop (bayesmpc.case_studies.wwtp.closed_loop)",
        "controllers": controllers.split(","),
        "runs_per_controller": args.runs,
        "days": None if args.synthetic else config.closed_loop.days,
        "synthetic_steps": args.steps if args.synthetic else None,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "note": "loadavg > cpu_count means other processes shared the CPUs",
        "entries": entries,
    }
    write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
