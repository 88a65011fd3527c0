"""Run directories that defend themselves: one lock for every writing command, and a
writability check before any work starts.

Every command that writes into a directory (``generate-data``, ``train``,
``evaluate``, ``closed-loop``, ``campaign``, ``reproduce``) holds an exclusive
``flock`` on ``DIR/.bayesmpc.lock`` while it runs. A second writer fails at once with
:class:`~bayesmpc.errors.RunDirectoryLockedError` naming the holder (command and
process id); readers need no lock. The lock is released by the kernel when the
process dies, so a killed run never leaves a stale lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from bayesmpc.errors import OutputNotWritableError, RunDirectoryLockedError

LOCK_NAME = ".bayesmpc.lock"


def check_writable(directory: str | os.PathLike, subdirs: Iterable[str] = ()) -> Path:
    """Create ``directory`` if needed and check that it (and its existing ``subdirs``) can be
    written, by creating and removing a probe file; raises ``OutputNotWritableError``.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory} exists and is not a directory")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except PermissionError as exc:
        raise OutputNotWritableError(f"cannot create output directory {directory}: {exc}") from exc
    targets = [directory, *(directory / s for s in subdirs if (directory / s).is_dir())]
    for target in targets:
        if not os.access(target, os.W_OK | os.X_OK):
            raise OutputNotWritableError(f"output directory {target} is not writable")
        try:
            fd, probe = tempfile.mkstemp(dir=target, prefix=".bayesmpc-probe.")
        except OSError as exc:
            raise OutputNotWritableError(
                f"output directory {target} is not writable: {exc.strerror or exc}"
            ) from exc
        os.close(fd)
        os.unlink(probe)
    return directory


@contextlib.contextmanager
def run_lock(
    directory: str | os.PathLike, command: str, subdirs: Iterable[str] = ()
) -> Iterator[Path]:
    """Hold the run-directory lock of ``directory`` for ``command`` (after a writability check).

    Raises :class:`~bayesmpc.errors.RunDirectoryLockedError` at once if another process holds it.
    """
    directory = check_writable(directory, subdirs)
    path = directory / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            raise RunDirectoryLockedError(
                f"another bayesmpc command ({holder}) is writing into {directory} "
                f"(lock {path}); wait for it to finish"
            ) from exc
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{command}, pid {os.getpid()}\n".encode(), 0)
        try:
            yield directory
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
