"""Running or resuming a campaign: input checks, the plan, ``campaign.json``, the CLI.

:func:`run_campaign` validates its inputs before any cluster starts, reads the model
files and the finished runs of ``run_dir/campaign/runs.jsonl``, computes only the
missing ``(controller, run)`` pairs on the cluster and writes the aggregated summary to
``run_dir/campaign.json`` with its figure.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bayesmpc import MonteCarloIncompleteError, callable_name, run_monte_carlo, write_json
from bayesmpc.case_studies.wwtp.campaign.constants import (
    CAMPAIGN_DIR,
    CONFIDENCE,
    RUNS_FILE,
    EpisodeFn,
)
from bayesmpc.case_studies.wwtp.campaign.engine import (
    CampaignParams,
    _closed_loop_settings,
    _mpc_settings,
    campaign_fingerprint,
    campaign_task,
    closed_loop_episode,
    run_key,
)
from bayesmpc.case_studies.wwtp.campaign.payload import ModelPayload, read_model_files
from bayesmpc.case_studies.wwtp.campaign.summary import (
    INTERVALS_DOC,
    _write_figure,
    format_summary,
    summarize_controller,
)
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.errors import ComputationError
from bayesmpc.validation import check_int

CLI_HELP = (
    "Monte Carlo campaign: N closed loops per controller on a Dask cluster (a local one of "
    "--workers processes, or an existing one via --scheduler), resumable, aggregated into "
    "RUN/campaign.json with 95 % Wilson and Clopper-Pearson intervals and a figure."
)


CampaignIncompleteError = MonteCarloIncompleteError
"""Some runs could not be completed; the finished ones are recorded (rerun to resume)."""


# ---------------------------------------------------------------------- validation


def _known_controllers() -> tuple[str, ...]:
    from bayesmpc.case_studies.wwtp.closed_loop import CONTROLLERS

    return tuple(CONTROLLERS)


def required_kind(controller: str) -> str | None:
    """The model kind a controller needs (``hybrid-gp`` → ``gp``); ``None`` for nominal and
    for the references that learn nothing (``clairvoyant``, ``smpc-true``)."""
    from bayesmpc.case_studies.wwtp.closed_loop import model_kind

    return model_kind(controller)


def _check_controllers(
    controllers: Sequence[str] | str | None,
    config: CaseStudyConfig,
    payload: ModelPayload,
    run_dir: Path,
) -> tuple[str, ...]:
    known = _known_controllers()
    if controllers is None:
        controllers = tuple(_closed_loop_settings(config).controllers)
    if isinstance(controllers, str):
        controllers = [c.strip() for c in controllers.split(",") if c.strip()]
    controllers = tuple(dict.fromkeys(controllers))
    if not controllers:
        raise ValueError("controllers must name at least one controller")
    for name in controllers:
        if name not in known:
            raise ValueError(
                f"unknown controller {name!r} in controllers; expected one of {', '.join(known)}"
            )
    missing = sorted({k for c in controllers if (k := required_kind(c)) and k not in payload.files})
    if missing:
        found = ", ".join(payload.files) or "none"
        raise FileNotFoundError(
            f"run_dir {run_dir} has no trained model(s) {', '.join(missing)} "
            f"(expected {run_dir}/<kind>/model.json; found: {found}); "
            f"run `bayesmpc train --model {','.join(missing)} --out {run_dir}`"
        )
    return controllers


def _validate(
    run_dir: str | os.PathLike, runs: int, workers: int, seed: int, scheduler: str | None
) -> Path:
    check_int("runs", runs, minimum=1)
    check_int("workers", workers, minimum=1)
    check_int("seed", seed, minimum=0)
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be an address such as tcp://host:8786, got {scheduler!r}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"run_dir {run_dir} is not an existing directory")
    return run_dir


# ---------------------------------------------------------------------- campaign


@dataclass(frozen=True)
class _Plan:
    """The validated inputs of one campaign."""

    run_dir: Path
    runs: int
    controllers: tuple[str, ...]
    seed: int
    config: CaseStudyConfig
    config_dict: dict[str, Any]
    payload: ModelPayload
    episode_fn: EpisodeFn
    fingerprint: str
    name: str = CAMPAIGN_DIR

    @property
    def runs_path(self) -> Path:
        return self.run_dir / self.name / RUNS_FILE

    @property
    def summary_path(self) -> Path:
        return self.run_dir / f"{self.name}.json"

    @property
    def wanted(self) -> list[tuple[str, int]]:
        """All (controller, run) pairs, run-major so a partial campaign stays balanced."""
        return [(c, i) for i in range(self.runs) for c in self.controllers]


def _plan(
    run_dir: str | os.PathLike,
    runs: int,
    controllers: Sequence[str] | str | None,
    seed: int,
    workers: int,
    scheduler: str | None,
    config: CaseStudyConfig | None,
    episode_fn: EpisodeFn | None,
    name: str = CAMPAIGN_DIR,
) -> _Plan:
    from bayesmpc.case_studies.wwtp.refine import check_not_learning_seed

    run_dir = _validate(run_dir, runs, workers, seed, scheduler)
    check_not_learning_seed(run_dir, seed, "seed")
    check_campaign_name(name)
    config = config if config is not None else CaseStudyConfig()
    if not isinstance(config, CaseStudyConfig):
        raise TypeError(f"config must be a CaseStudyConfig, got {type(config).__name__}")
    episode_fn = episode_fn if episode_fn is not None else closed_loop_episode
    if not callable(episode_fn):
        raise TypeError(f"episode_fn must be callable, got {type(episode_fn).__name__}")
    payload = read_model_files(run_dir)
    names = _check_controllers(controllers, config, payload, run_dir)
    config_dict = config.to_dict()
    fingerprint = campaign_fingerprint(config_dict, payload.digest, episode_fn)
    return _Plan(
        run_dir, runs, names, seed, config, config_dict, payload, episode_fn, fingerprint, name
    )


def check_campaign_name(name: str) -> str:
    """``name`` if it is a relative path inside the run directory, else ``ValueError``."""
    parts = Path(name).parts if isinstance(name, str) else ()
    if not parts or Path(name).is_absolute() or ".." in parts:
        raise ValueError(
            f"name must be a relative path inside the run directory (e.g. 'campaign'), got {name!r}"
        )
    return name


def run_campaign(
    run_dir: str | os.PathLike,
    runs: int,
    controllers: Sequence[str] | str | None,
    seed: int,
    workers: int = 2,
    scheduler: str | None = None,
    config: CaseStudyConfig | None = None,
    progress: bool = True,
    episode_fn: EpisodeFn | None = None,
    name: str = CAMPAIGN_DIR,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run (or resume) a campaign and write ``run_dir/<name>.json`` and its figure.

    ``runs`` closed loops (run indices ``0..runs-1``) per controller (``None``: the
    configured ones; a comma-separated string is accepted); ``workers`` local worker
    processes unless ``scheduler`` (an address) names an existing cluster.
    ``episode_fn`` replaces the closed-loop episode (tests, synthetic benchmarks); it
    must be importable on the workers. ``name`` (default ``campaign``) names the summary
    ``run_dir/<name>.json`` and the folder ``run_dir/<name>/`` of the runs file and the
    figure. ``extra`` entries are added to the summary (e.g. the calibration used).
    Returns the summary written; it records the learning seeds of refined models.
    Raises ``ValueError`` if ``seed`` is a learning seed of the models (``RUN/refine.json``,
    ``bayesmpc refine``) and :class:`CampaignIncompleteError` if some runs failed (the
    others are recorded).
    """
    from bayesmpc.case_studies.wwtp.refine import learning_seeds

    plan = _plan(run_dir, runs, controllers, seed, workers, scheduler, config, episode_fn, name)
    mc = run_monte_carlo(
        campaign_task,
        [{"controller": c, "run": i} for c, i in plan.wanted],
        plan.runs_path,
        seed=seed,
        params=CampaignParams(plan.payload, plan.config_dict, plan.episode_fn),
        workers=workers,
        scheduler=scheduler,
        fingerprint=plan.fingerprint,
        progress=progress,
        desc="campaign",
    )
    done = mc.records
    for c in plan.controllers:
        results = [done[run_key(c, i)]["result"] for i in range(runs)]
        n_steps = sum(int(r.get("n_steps", 0)) for r in results)
        if n_steps and sum(int(r.get("failures", 0)) for r in results) >= n_steps:
            raise ComputationError(
                f"every one of the {n_steps} MPC solves of controller {c!r} in {runs} runs "
                f"failed; the runs are in {plan.runs_path}, no {plan.summary_path.name} was written"
            )
    summary = {
        "kind": "campaign",
        "created": datetime.now(UTC).isoformat(),
        "seed": seed,
        "runs": runs,
        "controllers": list(plan.controllers),
        "target_violation_rate": _mpc_settings(plan.config).target_rate,
        "confidence": CONFIDENCE,
        "intervals": INTERVALS_DOC,
        "wall_time_s": mc.wall_time_s,
        "computed_runs": mc.computed,
        "resumed_runs": mc.resumed,
        "stale_records": mc.stale,
        "n_workers": mc.n_workers,
        "scheduler": mc.scheduler,
        "episode": callable_name(plan.episode_fn),
        "fingerprint": plan.fingerprint,
        "models": plan.payload.kind_digests,
        "learning_seeds": list(learning_seeds(plan.run_dir)),
        "runs_file": f"{plan.name}/{RUNS_FILE}",
        "results": {
            c: summarize_controller(
                [done[run_key(c, i)]["result"] for i in range(runs)],
                target=_mpc_settings(plan.config).target_rate,
            )
            for c in plan.controllers
        },
        "config": plan.config_dict,
        **(extra or {}),
    }
    summary["figures"] = _write_figure(plan.run_dir, summary, done, plan.config, plan.name)
    write_json(plan.summary_path, summary)
    return summary


# ---------------------------------------------------------------------------- CLI


def cli_main(args: argparse.Namespace) -> int:
    """``bayesmpc campaign``: run or resume a campaign and print the per-controller table.

    With ``RUN/calibration.json`` present the calibrated back-off multipliers are used
    (unless ``--no-calibration``) and the calibration seed is refused.
    """
    from bayesmpc.case_studies.wwtp.calibration import apply_calibration
    from bayesmpc.case_studies.wwtp.config import load_config

    config = load_config(args.config)
    calibration = None
    if not getattr(args, "no_calibration", False):
        config, calibration = apply_calibration(args.run, config)
    if calibration is not None and args.seed == calibration["seed"]:
        raise ValueError(
            f"--seed {args.seed} is the calibration seed of {Path(args.run) / calibration['file']}; "
            "an evaluation campaign needs a seed whose runs were not used to calibrate"
        )
    summary = run_campaign(
        args.run,
        args.runs,
        args.controllers,
        seed=args.seed,
        workers=args.workers,
        scheduler=args.scheduler,
        config=config,
        progress=not getattr(args, "quiet", False),
        name=getattr(args, "name", CAMPAIGN_DIR),
        extra={"calibration": calibration},
    )
    print(format_summary(summary))
    name = getattr(args, "name", CAMPAIGN_DIR)
    print(f"wrote {Path(args.run) / f'{name}.json'} and {Path(args.run) / name}/")
    return 0
