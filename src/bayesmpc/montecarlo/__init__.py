"""Monte Carlo runs of any episode function on Dask distributed, and their intervals.

``run_monte_carlo(episode, tasks, out, seed=, params=, workers=, scheduler=)`` runs a
module-level ``episode(task, seed, params) -> dict`` for every task on a
:class:`distributed.LocalCluster` (or an existing cluster by its address) with retries,
appends every finished task durably to the JSON-lines run log ``out`` and, rerun,
computes only what is missing. The WWTP campaign (``bayesmpc campaign``) and the crane
benchmark (``examples/crane.py``) both run on it.

The modules, one concept each:

``engine``
    The Dask side (cluster, submission, retries, resubmission) and :func:`run_monte_carlo`.
``runlog``
    Nothing is lost: the append-only run log and the fingerprint that decides which
    records a rerun reuses.
``intervals``
    Wilson score, Clopper–Pearson and run-level bootstrap intervals of proportions.
"""

from __future__ import annotations

from bayesmpc.montecarlo.engine import (
    MAX_ROUNDS,
    TASK_RETRIES,
    WORKER_ENV,
    MonteCarloIncompleteError,
    MonteCarloRun,
    open_client,
    run_monte_carlo,
    run_task,
    task_key,
)
from bayesmpc.montecarlo.intervals import (
    CONFIDENCE,
    clopper_pearson_interval,
    proportion,
    run_bootstrap_interval,
    wilson_interval,
)
from bayesmpc.montecarlo.runlog import (
    RunLog,
    callable_name,
    fingerprint,
    finished_runs,
    read_runs,
)

__all__ = [
    "CONFIDENCE",
    "MAX_ROUNDS",
    "TASK_RETRIES",
    "WORKER_ENV",
    "MonteCarloIncompleteError",
    "MonteCarloRun",
    "RunLog",
    "callable_name",
    "clopper_pearson_interval",
    "fingerprint",
    "finished_runs",
    "open_client",
    "proportion",
    "read_runs",
    "run_bootstrap_interval",
    "run_monte_carlo",
    "run_task",
    "task_key",
    "wilson_interval",
]
