"""Ctrl-C and SIGTERM that always stop a command, even inside CasADi.

A Python exception raised by a signal handler while IPOPT runs is caught by CasADi
and turned into a failed solve, so a plain ``KeyboardInterrupt`` can be lost. The
``bayesmpc`` command therefore installs :func:`handling_signals`: a signal records an
interrupt request *and* raises ``KeyboardInterrupt``; long loops call :func:`check`,
which raises again if a request is pending, so the command stops at the next step.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

_requested: str | None = None


def request(reason: str) -> None:
    """Record an interrupt request (e.g. from a signal handler)."""
    global _requested
    _requested = reason


def requested() -> str | None:
    """The pending interrupt request, if any."""
    return _requested


def check() -> None:
    """Raise ``KeyboardInterrupt`` if an interrupt was requested."""
    if _requested is not None:
        raise KeyboardInterrupt(_requested)


@contextlib.contextmanager
def handling_signals() -> Iterator[None]:
    """SIGINT and SIGTERM request an interrupt and raise ``KeyboardInterrupt``.

    Installed only in the main thread, for signals whose handler is the default one
    (so test runners and other hosts keep theirs); restored afterwards.
    """
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    names = {signal.SIGINT: "interrupted (SIGINT)", signal.SIGTERM: "terminated (SIGTERM)"}
    saved = {}

    def handler(signum, _frame):
        request(names.get(signum, "interrupted"))
        raise KeyboardInterrupt(names.get(signum, "interrupted"))

    for sig, default in defaults.items():
        if signal.getsignal(sig) is default:
            saved[sig] = default
            signal.signal(sig, handler)
    _requested = None
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)
        _requested = None
