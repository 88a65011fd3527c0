"""The trust study of issue 15 on a trained run: records what `bayesmpc evaluate` measures.

Runs the evaluation stage (``evaluate_run``, default settings but the full leave-one-run-out
check: every model refitted per held-out run) on ``--run DIR`` and writes
``benchmarks/results/trust.json``: the random-split and leave-one-run-out metrics, the
multi-step predictive-band study over the step targets, and the data-support settings of
each model; the study's figures are copied to ``docs/figures/trust_*.png``. Run:

    cp -r RUN /tmp/run && python benchmarks/trust_eval.py --run /tmp/run
"""

from __future__ import annotations

import argparse
import platform
import shutil
import time
from pathlib import Path

from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.evaluate import MODEL_KINDS, evaluate_run, load_models
from bayesmpc.io import read_json, write_json

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FIGURES = ("step_targets", "step_bands_X", "step_bands_S", "std_heatmaps", "std_heatmaps_zoom")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument(
        "--no-evaluate",
        action="store_true",
        help="read the run's metrics.json (written by `bayesmpc evaluate --run DIR`) instead",
    )
    args = parser.parse_args()
    tic = time.perf_counter()
    config = CaseStudyConfig()
    config = config.replace(
        evaluation=config.evaluation.replace(leave_one_run_out_models=MODEL_KINDS)
    )
    metrics = (
        read_json(args.run / "metrics.json") if args.no_evaluate else evaluate_run(args.run, config)
    )
    seconds = time.perf_counter() - tic
    models = load_models(args.run)
    write_json(
        RESULTS / "trust.json",
        {
            "command": "python benchmarks/trust_eval.py --run DIR"
            + (
                " --no-evaluate (metrics.json of `bayesmpc evaluate --run DIR`)"
                if args.no_evaluate
                else ""
            ),
            "machine": platform.machine(),
            "evaluate_seconds": seconds,
            "random_split": {k: metrics["standardized"][k] for k in metrics["meta"]["models"]},
            "random_split_original": metrics["original"],
            "leave_one_run_out": metrics.get("leave_one_run_out"),
            "open_loop_steps": metrics["open_loop_steps"],
            "support": {k: b.support.to_dict() for k, b in models.items() if b.support is not None},
        },
    )
    for name in FIGURES:
        shutil.copyfile(
            args.run / "figures" / f"{name}.png", ROOT / "docs" / "figures" / f"trust_{name}.png"
        )
    print(f"wrote {RESULTS / 'trust.json'} and docs/figures/trust_*.png ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
