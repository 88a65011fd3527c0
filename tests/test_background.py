"""Background work: a task in a spawned worker process, waited on by a thread."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from bayesmpc.background import Background, BackgroundStoppedError


def _fail(message: str) -> None:
    raise ValueError(message)


def _pid() -> int:
    return os.getpid()


@pytest.mark.parametrize("enabled", [True, False])
def test_a_task_returns_its_value_and_runs_in_the_worker_when_enabled(enabled):
    with Background(enabled=enabled) as bg:
        bg.start("root", lambda: bg.call(math.sqrt, 2.0))
        assert bg.join("root") == pytest.approx(math.sqrt(2.0))
        bg.start("pid", lambda: bg.call(_pid))
        assert (bg.join("pid") != os.getpid()) == enabled


@pytest.mark.parametrize("enabled", [True, False])
def test_a_task_error_is_raised_by_join(enabled):
    with Background(enabled=enabled) as bg:
        bg.start("bad", lambda: bg.call(_fail, "from the worker"))
        with pytest.raises(ValueError, match="from the worker"):
            bg.join("bad")


def test_close_abandons_a_running_task_and_stops_the_worker():
    bg = Background(poll_s=0.05)
    bg.start("sleep", lambda: bg.call(time.sleep, 60.0))
    time.sleep(0.5)
    tic = time.perf_counter()
    bg.close()
    assert time.perf_counter() - tic < 30
    with pytest.raises(BackgroundStoppedError):
        bg.call(math.sqrt, 4.0)


def test_bad_use_is_a_clear_error():
    with pytest.raises(TypeError, match="enabled must be a bool"):
        Background(enabled="yes")
    with Background(enabled=False) as bg:
        bg.start("a", lambda: 1)
        with pytest.raises(ValueError, match="already started"):
            bg.start("a", lambda: 2)
        with pytest.raises(KeyError, match="no background task named 'b'"):
            bg.join("b")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal: Linux")
def test_a_worker_whose_parent_died_while_it_started_exits_at_once():
    """The initializer arms the parent-death signal; a parent already gone by then (its pid
    is no longer the worker's parent) makes the worker exit instead of run as an orphan."""
    code = (
        "import os, sys\n"
        "from bayesmpc.background import _die_with_parent\n"
        "_die_with_parent(int(sys.argv[1]))\n"
        "print('alive')\n"
    )
    own_parent = os.getpid()  # the subprocess's parent is this test process
    alive = subprocess.run(
        [sys.executable, "-c", code, str(own_parent)], capture_output=True, text=True
    )
    assert alive.returncode == 0 and alive.stdout.strip() == "alive"
    gone = subprocess.run(
        [sys.executable, "-c", code, str(own_parent + 1_000_000)], capture_output=True, text=True
    )
    assert gone.returncode == 1 and gone.stdout == ""
