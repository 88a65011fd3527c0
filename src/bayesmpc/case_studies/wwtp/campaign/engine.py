"""The campaign's episodes on the generic Monte Carlo engine (:mod:`bayesmpc.montecarlo`).

A campaign task is ``{"controller": name, "run": i}``; the engine runs
:func:`campaign_task` for each, with :class:`CampaignParams` (the model files by value,
the configuration and the episode function) sent to every worker once. The workers
import :func:`campaign_task` and the episode functions by name (Dask pickles functions
by reference), so they must stay importable at their module paths.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bayesmpc import callable_name, fingerprint
from bayesmpc.case_studies.wwtp.campaign.constants import EpisodeFn
from bayesmpc.case_studies.wwtp.campaign.payload import (
    ModelPayload,
    cached_controller,
    worker_config,
    worker_models,
)
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

# ---------------------------------------------------------------------- worker side


def _section(config: CaseStudyConfig, cls: type, default: Any) -> Any:
    """The ``cls`` section of ``config``, or ``default`` if it has none."""
    for value in vars(config).values():
        if isinstance(value, cls):
            return value
    return default


def _closed_loop_settings(config: CaseStudyConfig) -> Any:
    """The closed-loop section of ``config``."""
    from bayesmpc.case_studies.wwtp.closed_loop import ClosedLoopSettings

    return _section(config, ClosedLoopSettings, ClosedLoopSettings())


def _mpc_settings(config: CaseStudyConfig) -> Any:
    """The MPC section of ``config``: its probability is the campaign's target."""
    from bayesmpc import MPCSettings
    from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS

    return _section(config, MPCSettings, MPC_SETTINGS)


def _episode(
    name: str, models: dict[str, Any], config_dict: dict[str, Any], seed: int, run: int
) -> tuple[CaseStudyConfig, Any, dict[str, Any]]:
    """One closed loop of ``name``: (configuration, trajectory or ``None``, summary).

    The summary gets ``X_near_edge`` (biomass X at t = k dt, mg/L, k = 0..n) and
    ``dt_d`` (d) for the campaign figure.
    """
    from bayesmpc.case_studies.wwtp import closed_loop

    config = worker_config(config_dict)
    cl = _closed_loop_settings(config)
    controller = cached_controller(
        name,
        models,
        config_dict,
        lambda: closed_loop.build_controller(name, models, config.wwtp, _mpc_settings(config), cl),
    )
    out = closed_loop.run_episode(controller, name, config.wwtp, cl, seed, run)
    traj, summary = out if isinstance(out, tuple) else (None, out)
    summary = dict(summary)
    if traj is not None and "X_near_edge" not in summary:
        summary["X_near_edge"] = np.asarray(traj.x)[:, 0].tolist()
    summary.setdefault("dt_d", float(config.wwtp.dt))
    return config, traj, summary


def closed_loop_episode(
    name: str, models: dict[str, Any], config_dict: dict[str, Any], seed: int, run: int
) -> dict[str, Any]:
    """The default episode: one closed loop of ``name`` from ``closed_loop``; its summary
    with ``X_near_edge`` (biomass X at t = k dt, mg/L) and ``dt_d`` (d) for the figure."""
    return _episode(name, models, config_dict, seed, run)[2]


def transitions_episode(
    name: str, models: dict[str, Any], config_dict: dict[str, Any], seed: int, run: int
) -> dict[str, Any]:
    """:func:`closed_loop_episode` plus the loop's ``transitions`` (column -> values).

    The columns are those of the training data set (``data.COLUMNS`` but ``split``):
    the labels are the residuals of the nominal model along the loop, so the rows can
    be added to the training data (``bayesmpc refine``).
    """
    from bayesmpc.case_studies.wwtp.data import transitions

    config, traj, summary = _episode(name, models, config_dict, seed, run)
    summary["transitions"] = transitions(traj, _nominal_step(config.wwtp), run).to_dict("list")
    return summary


@functools.lru_cache(maxsize=4)
def _nominal_step(wwtp: Any) -> Any:
    """The nominal model's step of plant settings ``wwtp``, built once per worker."""
    from bayesmpc.case_studies.wwtp.case_study import nominal_step

    return nominal_step(wwtp)


# Dask pickles the default episode by reference: the package re-exports it under this name.
closed_loop_episode.__module__ = "bayesmpc.case_studies.wwtp.campaign"

LEGACY_EPISODE_NAMES = {
    "bayesmpc.case_studies.wwtp.campaign.closed_loop_episode": (
        "bayesmpc.experiments.campaign.closed_loop_episode"
    ),
}
"""Episode names as campaigns fingerprinted them before the case study became a package.

The fingerprint names the episode function by ``module.qualname``; the default episode
is fingerprinted under its earlier name so that the ``runs.jsonl`` of earlier campaigns
stays resumable (the summaries record its current name).
"""


@dataclass(frozen=True)
class CampaignParams:
    """What every worker of a campaign gets once: model files, configuration, episode."""

    payload: ModelPayload
    config_dict: dict[str, Any]
    episode_fn: EpisodeFn


def campaign_task(task: Mapping[str, Any], seed: int, params: CampaignParams) -> dict[str, Any]:
    """The engine's episode for one ``{"controller", "run"}`` task of a campaign."""
    return params.episode_fn(
        task["controller"],
        worker_models(params.payload),
        params.config_dict,
        seed,
        task["run"],
    )


def run_key(controller: str, run: int) -> str:
    """The unique key of one closed loop of a campaign (the engine's key of its task)."""
    return f"{controller}/{run}"


def campaign_fingerprint(
    config_dict: Mapping[str, Any], models_digest: str, episode_fn: EpisodeFn
) -> str:
    """Identity of a campaign's inputs besides the seed: config, models, episode function.

    The episode's settings (``functools.partial`` arguments) are not included.
    """
    name = callable_name(episode_fn)
    episode = LEGACY_EPISODE_NAMES.get(name, name)
    return fingerprint(config=config_dict, models=models_digest, episode=episode)
