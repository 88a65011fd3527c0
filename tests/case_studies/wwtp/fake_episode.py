"""A fake closed-loop episode for campaign tests, importable by Dask workers."""

from __future__ import annotations

import os
import signal
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.learning.multi_output import IndependentOutputs


def fake_episode(
    name: str,
    models: dict[str, Any],
    config_dict: dict[str, Any],
    seed: int,
    run: int,
    *,
    marker_dir: str | None = None,
    kill_run: int | None = None,
    fail_run: int | None = None,
    sleep_s: float = 0.2,
    all_solves_fail: bool = False,
) -> dict[str, Any]:
    """Deterministic results from (controller, seed, run) after a short sleep.

    Each call leaves ``marker_dir/calls/<name>__<run>__<uuid>``. With ``kill_run`` the
    first call for that run SIGKILLs its own worker process (``marker_dir/killed``
    tells later calls it already happened); run ``fail_run`` always raises. With
    ``all_solves_fail`` every step reports a failed solve.
    """
    for kind, bundle in models.items():  # the models arrived by value and loaded
        if not isinstance(bundle, IndependentOutputs):
            raise TypeError(f"model {kind!r} arrived as {type(bundle).__name__}")
    if marker_dir is not None:
        calls = Path(marker_dir) / "calls"
        calls.mkdir(parents=True, exist_ok=True)
        (calls / f"{name}__{run}__{uuid.uuid4().hex}").write_text(str(os.getpid()))
        if run == kill_run:
            try:
                fd = os.open(Path(marker_dir) / "killed", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.close(fd)
                time.sleep(0.1)  # mid-run
                os.kill(os.getpid(), signal.SIGKILL)
    if run == fail_run:
        raise RuntimeError(f"fake solver crash in run {run}")
    time.sleep(sleep_s)
    rng = np.random.default_rng([seed, run, len(name)])
    n = 40
    violations = int(rng.integers(0, 3))
    step_ms = rng.uniform(5.0, 10.0, n)
    return {
        "violations": violations,
        "max_violation": float(rng.uniform(0.1, 2.0)) if violations else 0.0,
        "cost": float(rng.uniform(100.0, 200.0)),
        "total_time_s": float(step_ms.sum() / 1e3),
        "median_step_ms": float(np.median(step_ms)),
        "p90_step_ms": float(np.percentile(step_ms, 90)),
        "failures": n if all_solves_fail else 0,
        "soft_slack_max": 0.0,
        "n_steps": n,
        "X_near_edge": (1000.0 + rng.normal(0.0, 5.0, n + 1)).tolist(),
        "models": sorted(models),
        "config_dt": config_dict["wwtp"]["dt"],
    }


def calls(marker_dir: str | os.PathLike) -> list[tuple[str, int]]:
    """(controller, run) of every recorded call."""
    folder = Path(marker_dir) / "calls"
    if not folder.is_dir():
        return []
    out = []
    for p in folder.iterdir():
        name, run, _ = p.name.split("__")
        out.append((name, int(run)))
    return sorted(out)


def gamma_episode(
    name: str, models: dict[str, Any], config_dict: dict[str, Any], seed: int, run: int
) -> dict[str, Any]:
    """A cheap episode whose unplanned violation rate falls with the back-off multiplier.

    rate(γ) = 4 % · (1 − γ/2) on 100 band steps, none planned: the target 1 % is met
    from γ = 1.5 on (by the estimate).
    """
    gamma = float(config_dict["mpc"]["backoff_multiplier"])
    k = round(100 * max(0.04 * (1 - gamma / 2), 0.0))
    return {
        "violations": k,
        "max_violation": 1.0 if k else 0.0,
        "cost": 100.0 - gamma,
        "band_cost": 50.0 + 10.0 * gamma,
        "total_time_s": 0.1,
        "median_step_ms": 1.0,
        "p90_step_ms": 2.0,
        "failures": 0,
        "soft_slack_max": 0.0,
        "n_steps": 200,
        "n_band_steps": 100,
        "violations_lower": k,
        "violations_upper": 0,
        "planned_lower": 0,
        "planned_upper": 0,
        "unplanned_lower": k,
        "unplanned_upper": 0,
        "planned_steps": 0,
        "z_calibration": {"n": 0, "sum_z": 0.0, "sum_z2": 0.0, "pit_counts": [0] * 10},
        "X_near_edge": [1000.0] * 201,
    }
