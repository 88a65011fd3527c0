"""Any episode function, many tasks, on Dask: retries, a durable run log, resume.

Tasks run on a :class:`distributed.LocalCluster` of ``workers`` processes, or on an
existing cluster given by its scheduler address; the code path after connecting is
the same. Each task is submitted with ``retries=2``; a worker that dies mid-task has its
task rescheduled elsewhere by the scheduler (up to
``distributed.scheduler.allowed-failures`` times, default 3) and, should that give up,
the client resubmits it in a further round (``MAX_ROUNDS``). A task whose episode
raises is not resubmitted: :class:`MonteCarloIncompleteError` names it after every
other task has finished and been recorded.

The workers import :func:`run_task` and the episode function by name (Dask pickles
functions by reference), so the episode must be a module-level function of an
importable module (not ``__main__``, not a lambda or a nested function).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bayesmpc.background import SINGLE_THREAD_ENV
from bayesmpc.errors import ComputationError, SchedulerUnreachableError
from bayesmpc.montecarlo.runlog import (
    RunLog,
    _clean,
    callable_name,
    finished_runs,
    read_runs,
)
from bayesmpc.montecarlo.runlog import (
    fingerprint as _fingerprint,
)
from bayesmpc.validation import check_int

TASK_RETRIES = 2
MAX_ROUNDS = 3
"""Submission rounds: a task lost with its worker more often than the scheduler allows
(``KilledWorker``) or cancelled with lost data is resubmitted in the next round."""

WORKER_ENV = dict(SINGLE_THREAD_ENV)
"""The environment of every local Dask worker, with one BLAS/OpenMP thread per process."""

COMM_TIMEOUTS = {
    "distributed.comm.timeouts.tcp": "300s",
    "distributed.comm.timeouts.connect": "120s",
}
"""Dask's defaults (30 s) drop the client's connection when a process of a busy machine
does not answer for 30 s (seen under a load of 12 on 2 cores with ``nice``)."""

RECORD_FIELDS = (
    "key",
    "seed",
    "fingerprint",
    "finished",
    "finished_unix",
    "result",
    "task_seconds",
    "started_unix",
    "pid",
    "round",
)
"""Fields of every run-log record besides the task's own fields."""

Task = int | Mapping[str, Any]
"""A task: a run index, or a mapping of JSON scalars such as ``{"controller": "a", "run": 3}``."""

Episode = Callable[[Any, int, Any], Mapping[str, Any]]
"""``episode(task, seed, params) -> JSON-ready dict``, a module-level function."""


class MonteCarloIncompleteError(ComputationError):
    """Some tasks failed; the finished ones are recorded (rerun the same call to resume).

    Example
    -------
    >>> from bayesmpc import MonteCarloIncompleteError
    >>> try:  # doctest: +SKIP
    ...     run = run_monte_carlo(my_module.episode, range(100), "runs/mc.jsonl")
    ... except MonteCarloIncompleteError as exc:
    ...     print("some tasks failed; rerun to retry them:", exc)
    >>> issubclass(MonteCarloIncompleteError, RuntimeError)
    True
    """


# ---------------------------------------------------------------------- worker side


def run_task(episode: Episode, task: Task, seed: int, params: Any) -> dict[str, Any]:
    """Worker side of one task: the episode's result as a plain dict, with timing."""
    started, tic = time.time(), time.perf_counter()
    result = episode(task, seed, params)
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
    import dask
    import distributed  # noqa: F401  (before the override: its defaults must outlive it)

    # distributed adds its defaults to dask.config when first imported; imported inside
    # dask.config.set, they would vanish when the override is undone.
    with dask.config.set(COMM_TIMEOUTS):
        yield from _open_client(scheduler, workers)


def _open_client(scheduler: str | None, workers: int) -> Iterator[tuple[Any, str]]:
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


def _execute(
    client: Any,
    episode: Episode,
    pending: list[tuple[str, Task]],
    seed: int,
    params: Any,
    record: Callable[[str, Task, dict[str, Any]], None],
    progress: Any,
) -> dict[str, str]:
    """Run ``pending`` (key, task) pairs in up to ``MAX_ROUNDS`` rounds; errors by key."""
    from distributed import as_completed

    errors: dict[str, str] = {}
    tag = uuid.uuid4().hex[:8]
    for round_ in range(MAX_ROUNDS):
        if not pending:
            break
        # a list of one: Dask would scatter a dict's values one by one, under their keys
        params_future = client.scatter([params], broadcast=True, hash=False)[0]
        futures = {}
        for key, task in pending:
            fut = client.submit(
                run_task,
                episode,
                task,
                seed,
                params_future,
                key=f"episode-{key.replace('/', '-')}-{tag}-{round_}",
                pure=False,
                retries=TASK_RETRIES,
            )
            futures[fut] = (key, task)
        retry: list[tuple[str, Task]] = []
        for fut in as_completed(futures):
            key, task = futures[fut]
            out = _result_or_none(fut)
            if out is not None:
                record(key, task, {**out, "round": round_})
                errors.pop(key, None)
                progress.update(1)
            else:
                errors[key] = _describe(fut)
                if not _permanent(fut):
                    retry.append((key, task))
            fut.release()
        del params_future
        pending = retry
    return errors


# --------------------------------------------------------------------- the front door


def task_key(task: Task) -> str:
    """The unique key of a task in the run log: its values joined by ``/``.

    >>> task_key(7), task_key({"controller": "smpc-gp", "run": 3})
    ('7', 'smpc-gp/3')
    """
    fields = _task_fields(task)
    return "/".join(str(v) for v in fields.values())


def _task_fields(task: Task) -> dict[str, Any]:
    """The task's fields as stored in its record (``{"run": i}`` for a run index)."""
    if isinstance(task, bool) or not isinstance(task, int | Mapping):
        raise TypeError(
            f"tasks must be run indices (int) or mappings of JSON scalars, got {task!r}"
        )
    if isinstance(task, int):
        return {"run": check_int("task", task, minimum=0)}
    if not task:
        raise ValueError("a task mapping must have at least one field")
    out = {}
    for name, value in task.items():
        if not isinstance(name, str) or name in RECORD_FIELDS:
            raise ValueError(
                f"task field {name!r} must be a string other than {', '.join(RECORD_FIELDS)}"
            )
        if isinstance(value, bool) or not isinstance(value, str | int):
            raise TypeError(f"task field {name!r} must be a string or an integer, got {value!r}")
        out[name] = value
    return out


def _check_episode(episode: Any) -> Episode:
    """``episode`` if Dask workers can import it by name, else a ``TypeError`` saying why."""
    if not callable(episode):
        raise TypeError(f"episode must be a function, got {type(episode).__name__}")
    fn = getattr(episode, "func", episode)  # a functools.partial pickles its function by name
    module, qualname = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not module or module == "__main__" or "<" in qualname:
        raise TypeError(
            f"episode must be a module-level function of an importable module (the workers "
            f"import it by name), got {callable_name(episode)}; move it into a module"
        )
    target: Any = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part, None)
    if target is not fn:
        raise TypeError(
            f"episode {callable_name(episode)} is not importable under that name; "
            "define it at module level"
        )
    return episode


@dataclass(frozen=True)
class MonteCarloRun:
    """What :func:`run_monte_carlo` did: every task's record and how it was obtained.

    ``records`` maps each task's key to its run-log record, in task order (the episode's
    dict is ``record["result"]``); ``computed`` tasks ran now, ``resumed`` ones came from
    the run log, ``stale`` records in it (same seed, another fingerprint) were not reused.
    ``scheduler`` is the scheduler address or ``"local"``, ``n_workers`` the number of
    workers at the start (0 if nothing was computed), ``wall_time_s`` in seconds.

    Example
    -------
    >>> from bayesmpc import MonteCarloRun, run_monte_carlo
    >>> run = run_monte_carlo(my_module.episode, range(100), "runs/mc.jsonl")  # doctest: +SKIP
    >>> sum(r["violations"] for r in run.results())  # doctest: +SKIP
    7
    >>> "results" in dir(MonteCarloRun)
    True
    """

    path: Path
    seed: int
    fingerprint: str
    episode: str
    records: dict[str, dict[str, Any]]
    computed: int
    resumed: int
    stale: int
    scheduler: str
    n_workers: int
    wall_time_s: float

    def results(self) -> list[dict[str, Any]]:
        """The episode results, in task order."""
        return [rec["result"] for rec in self.records.values()]


def run_monte_carlo(
    episode: Episode,
    tasks: Sequence[Task],
    out: str | os.PathLike,
    *,
    seed: int = 0,
    params: Any = None,
    workers: int = 2,
    scheduler: str | None = None,
    fingerprint: str | None = None,
    progress: bool = True,
    desc: str = "monte carlo",
) -> MonteCarloRun:
    """Run (or resume) ``episode(task, seed, params)`` for every task on Dask.

    Parameters
    ----------
    episode:
        A module-level function ``(task, seed, params) -> dict`` of JSON-ready values
        (NumPy values and NaN are converted); the workers import it by name.
    tasks:
        Run indices (``range(2000)``) or mappings of strings and integers
        (``{"controller": "smpc-gp", "run": 3}``); their keys (``task_key``) must be
        unique. The episode gets each task as given.
    out:
        The run log, a JSON-lines file (created with its folder). Each finished task is
        appended at once, durably; a rerun with the same ``seed`` and fingerprint
        computes only the tasks not in it.
    seed:
        Passed to every episode (derive the task's random numbers from ``(seed, task)``).
    params:
        Anything picklable the episode needs, sent to every worker once. It must be
        JSON-ready unless ``fingerprint`` is given, since it is part of the default
        fingerprint.
    workers, scheduler:
        ``workers`` local worker processes (one thread each), or the address of an
        existing scheduler (``tcp://host:8786``), whose workers must be able to import
        the episode's module.
    fingerprint:
        The identity of the run's inputs besides the seed; by default a hash of the
        episode's name and ``params``. Records of another fingerprint are not reused.
    progress, desc:
        Show a progress bar labelled ``desc``.

    Returns
    -------
    MonteCarloRun
        The run log's records and summaries.

    Notes
    -----
    Raises ``TypeError`` for an episode the workers
    cannot import, a bad task or non-JSON ``params`` without ``fingerprint``;
    ``ValueError`` for no tasks, duplicate task keys, bad ``workers``/``seed``/
    ``scheduler`` or a corrupt run log; ``SchedulerUnreachableError`` if the scheduler
    cannot be reached; :class:`MonteCarloIncompleteError` if some tasks failed (the
    others are recorded; rerun to retry the missing ones).

    Example
    -------
    >>> run = run_monte_carlo(my_module.episode, range(100), "runs/mc.jsonl", seed=1)  # doctest: +SKIP
    >>> len(run.results())  # doctest: +SKIP
    100
    """
    episode = _check_episode(episode)
    seed = check_int("seed", seed, minimum=0)
    check_int("workers", workers, minimum=1)
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be an address such as tcp://host:8786, got {scheduler!r}")
    if isinstance(tasks, str | bytes | Mapping) or not isinstance(tasks, Sequence):
        raise TypeError(f"tasks must be a sequence of tasks, got {type(tasks).__name__}")
    if not tasks:
        raise ValueError("tasks must hold at least one task")
    keyed: dict[str, Task] = {}
    for task in tasks:
        key = task_key(task)
        if key in keyed:
            raise ValueError(f"tasks must have unique keys; {key!r} appears twice")
        keyed[key] = task
    name = callable_name(episode)
    if fingerprint is None:
        fingerprint = _fingerprint(episode=name, params=params)
    path = Path(out)
    records = read_runs(path)
    done: dict[str, dict[str, Any]] = {
        k: dict(r) for k, r in finished_runs(records, seed, fingerprint).items() if k in keyed
    }
    stale = sum(r.get("seed") == seed and r.get("fingerprint") != fingerprint for r in records)
    pending = [(k, t) for k, t in keyed.items() if k not in done]
    tic = time.perf_counter()
    address, n_workers, errors = scheduler or "local", 0, {}
    from tqdm.auto import tqdm

    with (
        RunLog(path) as log,
        tqdm(
            total=len(keyed),
            initial=len(keyed) - len(pending),
            disable=not progress,
            desc=desc,
            unit="run",
        ) as bar,
    ):

        def record(key: str, task: Task, out: dict[str, Any]) -> None:
            if key in done:  # never twice, even if a task were delivered again
                return
            rec = {
                "key": key,
                **_task_fields(task),
                "seed": seed,
                "fingerprint": fingerprint,
                "finished": datetime.now(UTC).isoformat(),
                "finished_unix": time.time(),
                **out,
            }
            log.append(rec)
            done[key] = rec

        if pending:
            with open_client(scheduler, workers) as (client, address):
                n_workers = _n_workers(client)  # at the start: a dead worker may be restarting
                errors = _execute(client, episode, pending, seed, params, record, bar)
    if errors:
        key, why = next(iter(errors.items()))
        raise MonteCarloIncompleteError(
            f"{len(errors)} of {len(keyed)} runs failed and were not recorded "
            f"(first: {key}: {why}); the other {len(keyed) - len(errors)} are in "
            f"{path}; rerun the same command to retry the missing ones"
        )
    return MonteCarloRun(
        path=path,
        seed=seed,
        fingerprint=fingerprint,
        episode=name,
        records={k: done[k] for k in keyed},
        computed=len(pending),
        resumed=len(keyed) - len(pending),
        stale=stale,
        scheduler=address,
        n_workers=n_workers,
        wall_time_s=time.perf_counter() - tic,
    )
