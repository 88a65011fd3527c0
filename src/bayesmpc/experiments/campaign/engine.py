"""The Dask side of a campaign: the cluster, task submission and retries, the episodes.

Tasks are ``(controller, run)`` pairs executed on a :class:`distributed.LocalCluster`
of ``workers`` processes, or on an existing cluster given by its scheduler address;
the code path after connecting is the same. Tasks are submitted with ``retries=2``; a
worker that dies mid-run has its task rescheduled elsewhere by the scheduler (up to
``distributed.scheduler.allowed-failures`` times, default 3) and, should that give
up, the client resubmits it in a further round.

The workers import :func:`run_task` and the episode functions by name (Dask pickles
functions by reference), so they must stay importable at their module paths.
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from bayesmpc.errors import SchedulerUnreachableError
from bayesmpc.experiments.campaign.constants import EpisodeFn
from bayesmpc.experiments.campaign.payload import (
    ModelPayload,
    cached_controller,
    worker_config,
    worker_models,
)
from bayesmpc.experiments.campaign.runlog import RunLog, _clean, run_key
from bayesmpc.experiments.config import CaseStudyConfig

if TYPE_CHECKING:
    from bayesmpc.experiments.campaign.runner import _Plan

TASK_RETRIES = 2
MAX_ROUNDS = 3
"""Submission rounds: a task lost with its worker more often than the scheduler allows
(``KilledWorker``) or cancelled with lost data is resubmitted in the next round."""

WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# ---------------------------------------------------------------------- worker side


def _closed_loop_settings(config: CaseStudyConfig) -> Any:
    from bayesmpc.experiments.closed_loop import ClosedLoopSettings

    for value in vars(config).values():
        if isinstance(value, ClosedLoopSettings):
            return value
    return ClosedLoopSettings()


def closed_loop_episode(
    name: str, models: dict[str, Any], config_dict: dict[str, Any], seed: int, run: int
) -> dict[str, Any]:
    """The default episode: one closed loop of ``name`` from ``closed_loop``.

    Adds ``X_near_edge`` (biomass X at t = k dt, mg/L, k = 0..n) and ``dt_d`` (d) to
    the episode summary for the campaign figure.
    """
    from bayesmpc.experiments import closed_loop

    config = worker_config(config_dict)
    cl = _closed_loop_settings(config)
    controller = cached_controller(
        name,
        models,
        config_dict,
        lambda: closed_loop.build_controller(name, models, config.wwtp, cl),
    )
    out = closed_loop.run_episode(controller, name, config.wwtp, cl, seed, run)
    traj, summary = out if isinstance(out, tuple) else (None, out)
    summary = dict(summary)
    if traj is not None and "X_near_edge" not in summary:
        summary["X_near_edge"] = np.asarray(traj.x)[:, 0].tolist()
    summary.setdefault("dt_d", float(config.wwtp.dt))
    return summary


# The campaign fingerprint names the episode function by ``module.qualname``: the default
# episode keeps the name it had before the campaign module became a package, so the
# runs.jsonl of earlier campaigns stays resumable. The package re-exports it under that
# name, which is also the reference Dask pickles it by.
closed_loop_episode.__module__ = "bayesmpc.experiments.campaign"


def run_task(
    name: str,
    run: int,
    seed: int,
    payload: ModelPayload,
    config_dict: dict[str, Any],
    episode_fn: EpisodeFn,
) -> dict[str, Any]:
    """Worker side of one ``(controller, run)`` task: plain dict out."""
    started, tic = time.time(), time.perf_counter()
    result = episode_fn(name, worker_models(payload), config_dict, seed, run)
    if not isinstance(result, Mapping):
        raise TypeError(f"episode function returned {type(result).__name__}, expected a dict")
    return {
        "result": _clean(result),
        "task_seconds": time.perf_counter() - tic,
        "started_unix": started,
        "pid": os.getpid(),
    }


# ------------------------------------------------------------------------ cluster


SCHEDULER_TIMEOUT_S = float(os.environ.get("BAYESMPC_SCHEDULER_TIMEOUT", "30"))
"""Seconds to wait for a scheduler given by address (``BAYESMPC_SCHEDULER_TIMEOUT``)."""


def _probe_scheduler(address: str) -> None:
    """Fail fast (``SchedulerUnreachableError``) when nothing listens at a tcp:// address."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address)
    if parts.scheme != "tcp":
        return
    try:
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise SchedulerUnreachableError(f"bad scheduler address {address!r}: {exc}") from exc
    if not host or port is None:
        raise SchedulerUnreachableError(
            f"scheduler address {address!r} needs a host and a port, e.g. tcp://host:8786"
        )
    try:
        with socket.create_connection((host, port), timeout=min(SCHEDULER_TIMEOUT_S, 10.0)):
            pass
    except OSError as exc:
        raise SchedulerUnreachableError(
            f"cannot reach the Dask scheduler at {address}: {exc.strerror or exc}"
        ) from exc


@contextlib.contextmanager
def open_client(scheduler: str | None, workers: int) -> Iterator[tuple[Any, str]]:
    """A ``distributed.Client`` and its label: the scheduler address, or ``"local"``."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        _probe_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachableError(
                f"cannot reach the Dask scheduler at {scheduler} within "
                f"{SCHEDULER_TIMEOUT_S} s: {exc}"
            ) from exc
        with client:
            try:
                client.wait_for_workers(1, timeout=120)
            except (OSError, TimeoutError) as exc:
                raise SchedulerUnreachableError(
                    f"the Dask scheduler at {scheduler} has no worker after 120 s"
                ) from exc
            yield client, str(scheduler)
        return
    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port: never collide with another cluster
            env=WORKER_ENV,
        ) as cluster,
        Client(cluster) as client,
    ):
        client.wait_for_workers(workers, timeout=120)
        yield client, "local"


def _n_workers(client: Any) -> int:
    return len(client.scheduler_info(n_workers=-1).get("workers", {}))


def _permanent(future: Any) -> bool:
    """An erred task that raised in the episode (not lost with a dead worker)."""
    from distributed import KilledWorker

    if future.status != "error":
        return False
    return not isinstance(future.exception(), KilledWorker)


def _execute(
    client: Any,
    pending: list[tuple[str, int]],
    submit_args: tuple[int, ModelPayload, dict[str, Any], EpisodeFn],
    record: Callable[[str, int, dict[str, Any]], None],
    progress: Any,
) -> dict[str, str]:
    """Run ``pending`` tasks in up to ``MAX_ROUNDS`` rounds; errors by key."""
    from distributed import as_completed

    seed, payload, config_dict, episode_fn = submit_args
    errors: dict[str, str] = {}
    tag = uuid.uuid4().hex[:8]
    for round_ in range(MAX_ROUNDS):
        if not pending:
            break
        payload_future = client.scatter(payload, broadcast=True, hash=False)
        futures = {}
        for name, run in pending:
            fut = client.submit(
                run_task,
                name,
                run,
                seed,
                payload_future,
                config_dict,
                episode_fn,
                key=f"episode-{name}-{run}-{tag}-{round_}",
                pure=False,
                retries=TASK_RETRIES,
            )
            futures[fut] = (name, run)
        retry: list[tuple[str, int]] = []
        for fut in as_completed(futures):
            name, run = futures[fut]
            out = _result_or_none(fut)
            if out is not None:
                record(name, run, {**out, "round": round_})
                errors.pop(run_key(name, run), None)
                progress.update(1)
            else:
                errors[run_key(name, run)] = _describe(fut)
                if not _permanent(fut):
                    retry.append((name, run))
            fut.release()
        del payload_future
        pending = retry
    return errors


def _result_or_none(future: Any) -> dict[str, Any] | None:
    """The task's output, or ``None`` if it erred, was cancelled or its data was lost."""
    if future.status != "finished":
        return None
    try:
        return future.result(timeout=600)
    except Exception:  # lost with a worker between finishing and fetching: retried
        return None


def _describe(future: Any) -> str:
    if future.status == "error":
        exc = future.exception()
        return f"{type(exc).__name__}: {exc}"
    if future.status == "finished":
        return "result lost before it was fetched"
    return future.status


def _compute(
    plan: _Plan,
    pending: list[tuple[str, int]],
    done: dict[str, Mapping[str, Any]],
    scheduler: str | None,
    workers: int,
    progress: bool,
) -> tuple[str, int, dict[str, str]]:
    """Run ``pending`` on the cluster, logging each result; (address, n_workers, errors)."""
    from tqdm.auto import tqdm

    total = len(plan.wanted)
    with (
        RunLog(plan.runs_path) as log,
        tqdm(
            total=total,
            initial=total - len(pending),
            disable=not progress,
            desc="campaign",
            unit="run",
        ) as bar,
    ):

        def record(name: str, run: int, out: dict[str, Any]) -> None:
            key = run_key(name, run)
            if key in done:  # never twice, even if a task were delivered again
                return
            rec = {
                "key": key,
                "controller": name,
                "run": run,
                "seed": plan.seed,
                "fingerprint": plan.fingerprint,
                "finished": datetime.now(UTC).isoformat(),
                "finished_unix": time.time(),
                **out,
            }
            log.append(rec)
            done[key] = rec

        if not pending:
            return scheduler or "local", 0, {}
        with open_client(scheduler, workers) as (client, address):
            n_workers = _n_workers(client)  # at the start: a dead worker may be restarting
            args = (plan.seed, plan.payload, plan.config_dict, plan.episode_fn)
            errors = _execute(client, pending, args, record, bar)
            return address, n_workers, errors
