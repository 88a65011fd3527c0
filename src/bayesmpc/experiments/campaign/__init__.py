"""Monte Carlo campaigns of closed loops on Dask distributed.

A campaign runs ``runs`` independent closed loops for each controller. Run ``i`` of
every controller shares the noise and influent realization derived from
``(seed, i)`` (common random numbers). Tasks are ``(controller, run)`` pairs executed
on a :class:`distributed.LocalCluster` of ``workers`` processes, or on an existing
cluster given by its scheduler address; the code path after connecting is the same.

The modules, one concept each:

``payload``
    Transport and reuse: the model files by value and the per-worker caches.
``runlog``
    Nothing is lost: the append-only ``run_dir/campaign/runs.jsonl`` and the
    campaign fingerprint that decides which records a rerun reuses.
``intervals``
    Wilson score and Clopper–Pearson intervals of binomial proportions.
``summary``
    Aggregation: the per-controller results of ``run_dir/campaign.json``, the text
    table and the figure.
``engine``
    The Dask side: the cluster, task submission and retries, the episode adapters.
``runner``
    :func:`run_campaign` (validation, planning, resume) and the ``bayesmpc campaign``
    command.
``constants``
    The confidence level, the file layout and the episode type.
"""

from __future__ import annotations

from bayesmpc.experiments.campaign.constants import (
    CAMPAIGN_DIR,
    CONFIDENCE,
    RUNS_FILE,
    SUMMARY_FILE,
    EpisodeFn,
)
from bayesmpc.experiments.campaign.engine import (
    MAX_ROUNDS,
    TASK_RETRIES,
    WORKER_ENV,
    closed_loop_episode,
    open_client,
    run_task,
)
from bayesmpc.experiments.campaign.intervals import (
    clopper_pearson_interval,
    proportion,
    wilson_interval,
)
from bayesmpc.experiments.campaign.payload import (
    ModelPayload,
    cached_controller,
    load_models_from_files,
    read_model_files,
    worker_config,
    worker_models,
)
from bayesmpc.experiments.campaign.runlog import (
    RunLog,
    campaign_fingerprint,
    finished_runs,
    read_runs,
    run_key,
)
from bayesmpc.experiments.campaign.runner import (
    CLI_HELP,
    CampaignIncompleteError,
    cli_main,
    required_kind,
    run_campaign,
)
from bayesmpc.experiments.campaign.summary import (
    INTERVALS_DOC,
    format_summary,
    summarize_controller,
)

__all__ = [
    "CAMPAIGN_DIR",
    "CLI_HELP",
    "CONFIDENCE",
    "INTERVALS_DOC",
    "MAX_ROUNDS",
    "RUNS_FILE",
    "SUMMARY_FILE",
    "TASK_RETRIES",
    "WORKER_ENV",
    "CampaignIncompleteError",
    "EpisodeFn",
    "ModelPayload",
    "RunLog",
    "cached_controller",
    "campaign_fingerprint",
    "cli_main",
    "clopper_pearson_interval",
    "closed_loop_episode",
    "finished_runs",
    "format_summary",
    "load_models_from_files",
    "open_client",
    "proportion",
    "read_model_files",
    "read_runs",
    "required_kind",
    "run_campaign",
    "run_key",
    "run_task",
    "summarize_controller",
    "wilson_interval",
    "worker_config",
    "worker_models",
]
