"""Monte Carlo campaigns of closed loops on Dask distributed.

A campaign runs ``runs`` independent closed loops for each controller. Run ``i`` of
every controller shares the noise and influent realization derived from
``(seed, i)`` (common random numbers). Tasks are ``(controller, run)`` pairs executed
on a :class:`distributed.LocalCluster` of ``workers`` processes, or on an existing
cluster given by its scheduler address; the code path after connecting is the same.

The cluster, retries, the run log ``run_dir/campaign/runs.jsonl`` (append-only,
resumable) and the intervals are the generic Monte Carlo engine's
(:mod:`bayesmpc.montecarlo`); this package adds what a campaign of the case study is.
The modules, one concept each:

``payload``
    Transport and reuse: the model files by value and the per-worker caches.
``summary``
    Aggregation: the per-controller results of ``run_dir/campaign.json``, the text
    table and the figure.
``engine``
    The campaign's tasks on the generic engine: the default episode, the task
    adapter, the task key and the campaign fingerprint.
``runner``
    :func:`run_campaign` (validation, planning, resume) and the ``bayesmpc campaign``
    command.
``constants``
    The confidence level, the file layout and the episode type.
"""

from __future__ import annotations

from bayesmpc import (
    clopper_pearson_interval,
    finished_runs,
    proportion,
    read_runs,
    wilson_interval,
)
from bayesmpc.case_studies.wwtp.campaign.constants import (
    CAMPAIGN_DIR,
    CONFIDENCE,
    RUNS_FILE,
    SUMMARY_FILE,
    EpisodeFn,
)
from bayesmpc.case_studies.wwtp.campaign.engine import (
    CampaignParams,
    campaign_fingerprint,
    campaign_task,
    closed_loop_episode,
    run_key,
)
from bayesmpc.case_studies.wwtp.campaign.payload import (
    ModelPayload,
    cached_controller,
    read_model_files,
    worker_config,
    worker_models,
)
from bayesmpc.case_studies.wwtp.campaign.runner import (
    CLI_HELP,
    CampaignIncompleteError,
    cli_main,
    required_kind,
    run_campaign,
)
from bayesmpc.case_studies.wwtp.campaign.summary import (
    INTERVALS_DOC,
    format_summary,
    summarize_controller,
)

__all__ = [
    "CAMPAIGN_DIR",
    "CLI_HELP",
    "CONFIDENCE",
    "INTERVALS_DOC",
    "RUNS_FILE",
    "SUMMARY_FILE",
    "CampaignIncompleteError",
    "CampaignParams",
    "EpisodeFn",
    "ModelPayload",
    "cached_controller",
    "campaign_fingerprint",
    "campaign_task",
    "cli_main",
    "clopper_pearson_interval",
    "closed_loop_episode",
    "finished_runs",
    "format_summary",
    "proportion",
    "read_model_files",
    "read_runs",
    "required_kind",
    "run_campaign",
    "run_key",
    "summarize_controller",
    "wilson_interval",
    "worker_config",
    "worker_models",
]
