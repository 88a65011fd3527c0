"""Episode functions for the Monte Carlo engine tests, importable by Dask workers."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np


def noisy_mean(task: int, seed: int, params: dict[str, Any]) -> dict[str, Any]:
    """The mean of ``params["n"]`` standard normals drawn from ``(seed, task)``.

    Leaves a marker file per call in ``params["marker_dir"]`` (if given); raises for the
    task ``params["fail"]`` and returns a list (not a dict) for ``params["not_a_dict"]``.
    """
    if params.get("marker_dir"):
        folder = Path(params["marker_dir"])
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{task}__{uuid.uuid4().hex}").touch()
    if task == params.get("fail"):
        raise RuntimeError(f"episode {task} broke")
    if task == params.get("not_a_dict"):
        return [task]  # type: ignore[return-value]
    x = np.random.default_rng([seed, task]).standard_normal(params["n"])
    return {"mean": np.mean(x), "nan": float("nan"), "x0": x[:2]}


def calls(marker_dir: str | Path) -> list[int]:
    """The tasks of every recorded call, sorted."""
    folder = Path(marker_dir)
    return sorted(int(p.name.split("__")[0]) for p in folder.iterdir()) if folder.is_dir() else []


def echo_case(task: dict[str, Any], seed: int, params: Any) -> dict[str, Any]:
    """The task's ``case`` field back, and the seed."""
    return {"case": task["case"], "seed": seed}
