"""Work beside the main thread: a task runs in a spawned worker process, waited on by a thread.

A pipeline whose stages are independent can run one of them in the background while the
main thread runs another (``bayesmpc reproduce`` evaluates the models while the closed
loops compile). :class:`Background` owns one worker process, started lazily with the
``spawn`` method (a fresh interpreter: no state inherited from the parent) and one
BLAS thread (:data:`SINGLE_THREAD_ENV`). On Linux the
worker is killed when its parent dies, so a killed pipeline leaves no orphan writing into
its directory (the worker is started by the thread that first calls :meth:`Background.start`
or :meth:`Background.call`, which should be the one that owns the ``Background``). Without
background work (``enabled=False``) every task runs inline, in the
calling thread, so both modes run the same code.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

_PR_SET_PDEATHSIG = 1

SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The environment of a worker process beside others, with one BLAS/OpenMP thread each, so
that two processes on two cores do not each start a thread per core."""


class BackgroundStoppedError(RuntimeError):
    """A background task was abandoned because its :class:`Background` was closed."""


def _die_with_parent(parent_pid: int | None = None) -> None:
    """Worker initializer: on Linux, have the kernel kill this process when its parent dies.

    ``parent_pid`` is the pid of the process that started the worker: a parent killed
    while the worker was still starting (before this ran) is already gone, and the
    worker exits at once instead of running a queued task as an orphan.
    """
    if sys.platform.startswith("linux"):
        # without prctl the worker may outlive a killed parent
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the death signal was armed
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us


class Background:
    """Run tasks beside the main thread, one at a time, in one worker process.

    ``start(name, task)`` runs ``task()`` in a thread; a task hands its heavy part to the
    worker with :meth:`call` (a picklable module-level function and its arguments) and
    waits for it there. ``join(name)`` waits for the task and re-raises its exception;
    :meth:`close` abandons whatever still runs and terminates the worker. Use it as a
    context manager.

    Example
    -------
    >>> import math
    >>> from bayesmpc.background import Background
    >>> with Background(enabled=False) as bg:  # inline: the same calls, no process
    ...     bg.start("root", lambda: bg.call(math.sqrt, 2.0))
    ...     round(bg.join("root"), 6)
    1.414214
    """

    def __init__(self, enabled: bool = True, poll_s: float = 0.2) -> None:
        if not isinstance(enabled, bool):
            raise TypeError(f"enabled must be a bool, got {type(enabled).__name__}")
        self.enabled = enabled
        self.poll_s = float(poll_s)
        self._pool: Any = None
        self._stop = threading.Event()
        self._tasks: dict[str, tuple[threading.Thread, dict[str, Any]]] = {}

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` in the worker process (inline when disabled); blocks until done."""
        if not self.enabled:
            return fn(*args)
        label = getattr(fn, "__name__", repr(fn))
        if self._stop.is_set():
            raise BackgroundStoppedError(f"{label!r} not started: closed")
        pending = self._worker().apply_async(fn, args)
        while not pending.ready():
            if self._stop.is_set():
                raise BackgroundStoppedError(f"{label!r} abandoned: closed")
            pending.wait(self.poll_s)
        return pending.get()

    def _worker(self) -> Any:
        """The worker pool, started on first use.

        Started by the calling thread, which :meth:`start` makes the owner's: Linux's
        parent-death signal follows the thread that started the worker, not the process.
        """
        if self._pool is None:
            context = multiprocessing.get_context("spawn")
            saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
            os.environ.update(SINGLE_THREAD_ENV)  # inherited by the spawned worker
            try:
                self._pool = context.Pool(1, initializer=_die_with_parent, initargs=(os.getpid(),))
            finally:
                for key, value in saved.items():
                    if value is None:
                        os.environ.pop(key, None)
                    else:
                        os.environ[key] = value
        return self._pool

    def start(self, name: str, task: Callable[[], Any]) -> None:
        """Run ``task()`` beside the caller (inline, at once, when disabled)."""
        if name in self._tasks:
            raise ValueError(f"a background task named {name!r} was already started")
        if self.enabled and not self._stop.is_set():
            self._worker()  # in the caller's thread, which outlives the task's
        outcome: dict[str, Any] = {}

        def run() -> None:
            try:
                outcome["value"] = task()
            except BaseException as exc:  # re-raised by join in the caller's thread
                outcome["error"] = exc

        thread = threading.Thread(target=run, name=f"background-{name}", daemon=True)
        self._tasks[name] = (thread, outcome)
        if self.enabled:
            thread.start()
        else:
            run()

    def join(self, name: str) -> Any:
        """Wait for task ``name``; its return value, or its exception raised here."""
        if name not in self._tasks:
            raise KeyError(f"no background task named {name!r}")
        thread, outcome = self._tasks.pop(name)
        if self.enabled:
            thread.join()
        if "error" in outcome:
            raise outcome["error"]
        return outcome.get("value")

    def close(self) -> None:
        """Abandon running tasks and terminate the worker (idempotent)."""
        self._stop.set()
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
        for thread, _ in self._tasks.values():
            if thread.is_alive():
                thread.join()
        self._tasks.clear()
