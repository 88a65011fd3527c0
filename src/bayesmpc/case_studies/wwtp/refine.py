"""Closed-loop data aggregation: each learned stochastic MPC gathers its own training data.

The mismatch models are first fitted on the nominal MPC's closed loops (spec section 4),
so they know the plant only where that controller went. A stochastic MPC that looks days
ahead plans through states the nominal MPC never visited (a substrate reserve built up
before an influent dip), where the learned mean is wrong and its variance too small: its
plans leave the band they promised to keep (``docs/chance-constraints.md``).

``bayesmpc refine`` closes that loop, in rounds (the idea of data aggregation, DAgger,
and of episodic learning-based MPC). Per model kind and round ``r = 1 … rounds``:

1. ``smpc-<kind>`` with the latest models runs ``runs`` closed loops on *learning*
   realizations (campaign seed ``seed + r - 1``) on the campaign engine (Dask; resumable);
2. the loops' transitions, labelled with the residual of the nominal model, join the
   training split of the base data set;
3. the kind's models are refitted on all of it (``[training]`` settings of the config).

Layout of the output run directory ``OUT`` (the base run directory is only read):

- ``OUT/<kind>/``: the refined models (what later commands use), with ``summary.json``;
- ``OUT/dataset.{csv,json}``: the base data set (its test split still evaluates models);
- ``OUT/refine/<kind>/round-<r>/``: the models that ran round ``r`` (round 1: a copy of
  the base models), its campaign (``episodes.json``, ``episodes/runs.jsonl``) and its
  ``transitions.csv``;
- ``OUT/refine.json``: settings, learning seeds and per-round statistics.

The learning seeds are recorded so that ``bayesmpc campaign`` and ``bayesmpc calibrate``
refuse them: an evaluation never reuses the realizations the models learned from.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from bayesmpc import read_json, write_json
from bayesmpc.io import atomic_write_text, to_jsonable
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_int

if TYPE_CHECKING:
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

REFINE_FILE = "refine.json"
REFINE_DIR = "refine"
EPISODES = "episodes"

CLI_HELP = (
    "Closed-loop data aggregation: run each learned stochastic MPC (smpc-<kind>) on "
    "learning realizations, add its transitions to the training data and refit, for "
    "[refine] rounds; writes the refined models into a new run directory OUT."
)


@dataclass(frozen=True)
class RefineSettings(Settings):
    """How ``bayesmpc refine`` aggregates closed-loop data (rounds, loops, seeds)."""

    rounds: int = setting(2, "rounds of closed loops and refitting per model kind")
    runs: int = setting(12, "closed loops of smpc-<kind> per round")
    seed: int = setting(
        500,
        "campaign seed of round 1's learning realizations (round r: seed + r - 1); "
        "campaigns and calibration refuse these seeds",
    )

    def validate(self) -> None:
        check_int("rounds", self.rounds, minimum=1)
        check_int("runs", self.runs, minimum=1)
        check_int("seed", self.seed, minimum=0)

    @property
    def seeds(self) -> tuple[int, ...]:
        """The campaign seed of each round."""
        return tuple(self.seed + r for r in range(self.rounds))


def learning_seeds(run_dir: str | os.PathLike) -> tuple[int, ...]:
    """The learning seeds recorded in ``RUN/refine.json`` (empty if the models are not refined)."""
    path = Path(run_dir) / REFINE_FILE
    if not path.is_file():
        return ()
    return tuple(int(s) for s in read_json(path).get("seeds", ()))


def check_not_learning_seed(run_dir: str | os.PathLike, seed: int, what: str) -> None:
    """``ValueError`` if ``seed`` is one of ``run_dir``'s learning seeds (``what``: e.g. ``--seed``)."""
    seeds = learning_seeds(run_dir)
    if seed in seeds:
        raise ValueError(
            f"{what} {seed} is a learning seed of the refined models in {run_dir} "
            f"(refine.json: seeds {list(seeds)}); use a seed whose realizations the models "
            "did not learn from"
        )


def _copy_models(src: Path, dst: Path, kind: str) -> None:
    """``src/<kind>/`` to ``dst/<kind>/`` (replacing it)."""
    if (dst / kind).exists():
        shutil.rmtree(dst / kind)
    shutil.copytree(src / kind, dst / kind)


def refine_models(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    kinds: tuple[str, ...],
    config: CaseStudyConfig | None = None,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Refine the ``kinds`` models of ``run_dir`` by closed-loop data; write ``out_dir``.

    See the module doc for the rounds and the layout. Resumes: finished loops are read
    from their round's run log, not rerun, and a refit whose saved model records the
    same training data and settings (``summary.json``: ``refine.data_digest``) is not
    repeated.
    Returns the summary written to ``out_dir/refine.json``.
    """
    from bayesmpc.case_studies.wwtp.campaign.constants import RUNS_FILE
    from bayesmpc.case_studies.wwtp.campaign.engine import transitions_episode
    from bayesmpc.case_studies.wwtp.campaign.runner import run_campaign
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
    from bayesmpc.case_studies.wwtp.train import (
        FEATURES,
        OUTPUTS,
        fit_models,
        save_models,
        training_arrays,
    )

    config = config if config is not None else CaseStudyConfig()
    settings: RefineSettings = config.refine
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"run_dir {run_dir} is not an existing directory")
    if out_dir.resolve() == run_dir.resolve():
        raise ValueError(
            f"out_dir must differ from run_dir ({run_dir}): the base models are kept as they are"
        )
    kinds = tuple(dict.fromkeys(kinds))
    for kind in kinds:
        if not (run_dir / kind / "model.json").is_file():
            raise FileNotFoundError(
                f"no trained {kind!r} model in {run_dir}; run `bayesmpc train --model {kind}`"
            )
    X0, Y0 = training_arrays(run_dir)  # validates the base data set first
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in ("dataset.csv", "dataset.json"):
        shutil.copy2(run_dir / name, out_dir / name)
    features, labels = list(FEATURES), [f"d_{o}" for o in OUTPUTS]

    per_kind: dict[str, Any] = {}
    for kind in kinds:
        controller = f"smpc-{kind}"
        gathered: list[pd.DataFrame] = []
        rounds: list[dict[str, Any]] = []
        for r, seed in enumerate(settings.seeds, start=1):
            round_dir = out_dir / REFINE_DIR / kind / f"round-{r}"
            round_dir.mkdir(parents=True, exist_ok=True)
            if r == 1:
                _copy_models(run_dir, round_dir, kind)
            campaign = run_campaign(
                round_dir,
                settings.runs,
                [controller],
                seed,
                workers=workers,
                scheduler=scheduler,
                config=config,
                progress=progress,
                episode_fn=transitions_episode,
                name=EPISODES,
            )
            table = _transitions(round_dir / EPISODES / RUNS_FILE, campaign, controller)
            atomic_write_text(round_dir / "transitions.csv", table.to_csv(index=False))
            gathered.append(table)
            extra = pd.concat(gathered, ignore_index=True)
            X = np.vstack([X0, extra[features].to_numpy(float)])
            Y = np.vstack([Y0, extra[labels].to_numpy(float)])
            last = r == settings.rounds
            target = out_dir if last else round_dir.parent / f"round-{r + 1}"
            digest = _fit_digest(X, Y, config.training.for_kind(kind))
            if _fitted_digest(target / kind) != digest:  # else: resumed, same data and settings
                bundle, summary = fit_models(run_dir, kind, config.training, X=X, Y=Y)
                summary["refine"] = {
                    "rounds": r,
                    "seeds": list(settings.seeds[:r]),
                    "data_digest": digest,
                }
                save_models(bundle, summary, target)
            result = campaign["results"][controller]
            rounds.append(
                {
                    "round": r,
                    "seed": seed,
                    "runs": settings.runs,
                    "transitions": len(table),
                    "step_violation_rate": result["step_violation_rate"]["estimate"],
                    "failed_solves": result["failures"],
                    "campaign": (round_dir / f"{EPISODES}.json").relative_to(out_dir).as_posix(),
                    "n_train_points_after": int(X.shape[0]),
                }
            )
        per_kind[kind] = {"controller": controller, "rounds": rounds}

    record = {
        "kind": "refine",
        "base_run": str(run_dir),
        "settings": settings.to_dict(),
        "seeds": list(settings.seeds),
        "config": config.to_dict(),
        "models": per_kind,
    }
    write_json(out_dir / REFINE_FILE, record)
    return record


def _fit_digest(X: np.ndarray, Y: np.ndarray, settings: dict[str, Any]) -> str:
    """SHA-256 of a refit's inputs: training features, labels and the kind's settings."""
    h = hashlib.sha256()
    for part in (np.ascontiguousarray(X, float), np.ascontiguousarray(Y, float)):
        h.update(str(part.shape).encode())
        h.update(part.tobytes())
    h.update(json.dumps(to_jsonable(settings), sort_keys=True).encode())
    return h.hexdigest()


def _fitted_digest(model_dir: Path) -> str | None:
    """The ``data_digest`` a saved refit records (``None``: no model or not a refit)."""
    path = model_dir / "summary.json"
    if not (model_dir / "model.json").is_file() or not path.is_file():
        return None
    return (read_json(path).get("refine") or {}).get("data_digest")


def _transitions(runs_path: Path, campaign: dict[str, Any], controller: str) -> pd.DataFrame:
    """The transitions of ``controller``'s loops of ``campaign`` (its summary) in its run log."""
    from bayesmpc.case_studies.wwtp.campaign import finished_runs, read_runs, run_key

    records = finished_runs(read_runs(runs_path), campaign["seed"], campaign["fingerprint"])
    frames = [
        pd.DataFrame(records[run_key(controller, run)]["result"]["transitions"])
        for run in range(campaign["runs"])
    ]
    return pd.concat(frames, ignore_index=True)


def cli_main(args: Any) -> int:
    """``bayesmpc refine``: refine the models and print one line per round."""
    from bayesmpc.case_studies.wwtp.config import load_config

    record = refine_models(
        args.run,
        args.out,
        tuple(args.model),
        config=load_config(args.config),
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.quiet,
    )
    for kind, info in record["models"].items():
        for r in info["rounds"]:
            print(
                f"{kind} round {r['round']} (seed {r['seed']}): {r['runs']} loops of "
                f"{info['controller']}, {r['transitions']} transitions, step violation rate "
                f"{100 * r['step_violation_rate']:.2f} %; refitted on "
                f"{r['n_train_points_after']} points"
            )
    print(f"wrote {args.out}/{{{','.join(record['models'])}}}/ and {args.out}/{REFINE_FILE}")
    return 0
