"""Training-data generation: nominal-MPC closed loops on the noisy Contois plant."""

from __future__ import annotations

import functools
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from bayesmpc import (
    SOLVERS,
    MPCSettings,
    Trajectory,
    __version__,
    gaussian_noise,
    read_json,
    write_json,
)
from bayesmpc.case_studies.wwtp.case_study import (
    MPC_SETTINGS,
    nominal_mpc,
    nominal_step,
    plant_step,
    simulate_plant,
)
from bayesmpc.case_studies.wwtp.plant import Influent, WWTPSettings
from bayesmpc.errors import DataError, MissingInputError
from bayesmpc.io import atomic_write_text
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_choice, check_int, check_positive

COLUMNS = ("run", "k", "t", "X", "S", "F", "Sf", "X_next", "S_next", "d_X", "d_S", "split")


@dataclass(frozen=True)
class DataSettings(Settings):
    """How the training data set is generated (spec section 4)."""

    runs: int = setting(6, "number of closed-loop runs")
    days: float = setting(70.0, "length of each run, d")
    horizon: int = setting(80, "nominal MPC horizon N, steps")
    test_fraction: float = setting(0.2, "fraction of transitions held out as the test set")
    solver: str = setting("ipopt", "NLP solver of the nominal MPC")

    def validate(self) -> None:
        check_int("runs", self.runs, minimum=1)
        check_positive("days", self.days)
        check_int("horizon", self.horizon, minimum=1)
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction must lie in (0, 1), got {self.test_fraction}")
        check_choice("solver", self.solver, SOLVERS)


def run_realization(wwtp: WWTPSettings, seed: int, run: int) -> dict[str, Any]:
    """References, influent and noise of run ``run`` of a campaign seeded by ``seed``."""
    rng = np.random.default_rng([seed, run, 0])
    a = wwtp.ref_spread
    x_ref = np.array(wwtp.x_ref) * rng.uniform(1 - a, 1 + a, size=2)
    influent = Influent.draw(wwtp.influent, rng)
    return {"x_ref": x_ref, "influent": influent, "noise_seed": [seed, run, 1]}


def transitions(traj: Trajectory, nominal: Any, run: int) -> pd.DataFrame:
    """One row per step of ``traj``: state, input, S_f, next state and the residual of the
    ``nominal`` step (the labels ``d_X``, ``d_S``, mg/L); the :data:`COLUMNS` but ``split``."""
    x, u, p, x_next = traj.x[:-1], traj.u, traj.p.reshape(traj.n_steps, -1), traj.x[1:]
    d = traj.residuals(nominal)
    return pd.DataFrame(
        {
            "run": run,
            "k": np.arange(traj.n_steps),
            "t": traj.t[:-1],
            "X": x[:, 0],
            "S": x[:, 1],
            "F": u[:, 0],
            "Sf": p[:, 0],
            "X_next": x_next[:, 0],
            "S_next": x_next[:, 1],
            "d_X": d[:, 0],
            "d_S": d[:, 1],
        }
    )


def default_workers(runs: int) -> int:
    """Worker processes for ``runs`` closed loops: one per CPU, at most one per run."""
    return max(1, min(runs, os.cpu_count() or 1))


@functools.lru_cache(maxsize=1)
def _loop_functions(wwtp: WWTPSettings, data: DataSettings, mpc: MPCSettings):
    """(nominal MPC, nominal step, plant step), built once per settings and process (the
    MPC takes about a second to build; its solves carry nothing from one run to the next)."""
    controller = nominal_mpc(wwtp, data.horizon, solver=data.solver, mpc=mpc)
    return controller, nominal_step(wwtp), plant_step(wwtp)


def simulate_run(
    wwtp: WWTPSettings, data: DataSettings, mpc: MPCSettings, seed: int, run: int
) -> tuple[pd.DataFrame, np.ndarray, int]:
    """Data-generating closed loop ``run``: (transitions, solve times in ms, failures).

    Depends only on its arguments (the controller is reset before the run), so runs
    can be simulated in any order and in any process.
    """
    controller, f, plant = _loop_functions(wwtp, data, mpc)
    steps = round(data.days / wwtp.dt)
    real = run_realization(wwtp, seed, run)
    controller.set_reference(real["x_ref"], np.array(wwtp.u_ref))
    controller.reset()
    noise = gaussian_noise(real["noise_seed"], steps, np.array(wwtp.noise_std))
    traj = simulate_plant(wwtp, controller, real["influent"], noise, steps, plant=plant)
    return transitions(traj, f, run), traj.solve_time_s * 1e3, traj.failures


def generate_dataset(
    wwtp: WWTPSettings,
    data: DataSettings,
    seed: int,
    progress: bool = True,
    mpc: MPCSettings = MPC_SETTINGS,
    workers: int = 1,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Simulate the data-generating closed loops; returns (transitions table, summary).

    The nominal MPC takes its weights, bounds, scales and solver options from ``mpc``
    (the ``[mpc]`` section) and its horizon and solver from ``data``. ``workers > 1``
    simulates the runs in that many processes; the table is the same for any number.
    """
    workers = check_int("workers", workers, minimum=1)
    tic = time.perf_counter()
    bar = tqdm(total=data.runs, desc="generate-data", unit="run", disable=not progress)
    results: dict[int, tuple[pd.DataFrame, np.ndarray, int]] = {}
    if workers == 1 or data.runs == 1:
        for run in range(data.runs):
            results[run] = simulate_run(wwtp, data, mpc, seed, run)
            bar.update()
    else:
        with ProcessPoolExecutor(
            max_workers=min(workers, data.runs), mp_context=get_context("spawn")
        ) as pool:
            futures = {
                pool.submit(simulate_run, wwtp, data, mpc, seed, run): run
                for run in range(data.runs)
            }
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                bar.update()
    bar.close()
    ordered = [results[run] for run in range(data.runs)]
    table = pd.concat([r[0] for r in ordered], ignore_index=True)
    failures = sum(r[2] for r in ordered)
    rng = np.random.default_rng([seed, 10_000])
    n_test = round(data.test_fraction * len(table))
    split = np.full(len(table), "train", dtype=object)
    split[rng.permutation(len(table))[:n_test]] = "test"
    table["split"] = split
    solve = np.concatenate([r[1] for r in ordered])
    summary = {
        "bayesmpc_version": __version__,
        "seed": seed,
        "settings": {"wwtp": wwtp.to_dict(), "data": data.to_dict(), "mpc": mpc.to_dict()},
        "n_points": len(table),
        "n_train": int((split == "train").sum()),
        "n_test": int(n_test),
        "solver_failures": int(failures),
        "median_solve_ms": float(np.median(solve)),
        "generation_seconds": time.perf_counter() - tic,
    }
    return table[list(COLUMNS)], summary


def write_dataset(directory: str | os.PathLike, table: pd.DataFrame, summary: dict) -> None:
    """Write ``dataset.csv`` and ``dataset.json`` atomically into ``directory``.

    Timing is kept out of ``dataset.json`` (it goes to ``dataset_timing.json``) so
    that the same seed gives the same bytes.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"--out {directory} exists and is not a directory")
    directory.mkdir(parents=True, exist_ok=True)
    timing = {k: summary[k] for k in ("median_solve_ms", "generation_seconds")}
    meta = {k: v for k, v in summary.items() if k not in timing}
    atomic_write_text(directory / "dataset.csv", table.to_csv(index=False, float_format="%.17g"))
    write_json(directory / "dataset_timing.json", timing)
    write_json(directory / "dataset.json", meta)


NONNEGATIVE = ("t", "X", "S", "F", "Sf", "X_next", "S_next")
"""Columns that are physically >= 0: time, concentrations (mg/L) and the flow (L/d)."""
INTEGER = ("run", "k")
"""Columns of non-negative integers: the run index and the step within the run."""
SPLITS = ("train", "test")
MIN_TRAIN_ROWS = 2
MIN_TEST_ROWS = 1


def _show(value: object) -> str:
    if isinstance(value, float | np.floating):
        return f"{float(value):g}"
    return repr(value)


def _where(csv: Path, column: str, index: int) -> str:
    # Row numbers count data rows from 1; the file's line is one more (the header).
    return f"{csv}: column {column!r}, row {index + 1} (line {index + 2})"


def validate_table(table: pd.DataFrame, csv: Path) -> pd.DataFrame:
    """Check a transitions table column by column; returns it with numeric columns as floats.

    Checks: the columns of :data:`COLUMNS`; every value of the numeric columns a
    finite number; ``run`` and ``k`` non-negative integers; the columns of
    :data:`NONNEGATIVE` >= 0; ``split`` one of :data:`SPLITS`; at least
    :data:`MIN_TRAIN_ROWS` training and :data:`MIN_TEST_ROWS` test rows. Every error
    is a ``DataError`` naming the file, the column and the (first) bad row.
    """
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        raise DataError(f"{csv} lacks column(s) {', '.join(missing)}; expected {','.join(COLUMNS)}")
    if table.columns.duplicated().any():
        dup = sorted(set(table.columns[table.columns.duplicated()]))
        raise DataError(f"{csv} has duplicate column(s) {', '.join(dup)}")
    out = table.copy()
    for column in COLUMNS:
        if column == "split":
            continue
        raw = table[column]
        values = pd.to_numeric(raw, errors="coerce").astype(float)
        bad = np.flatnonzero(~np.isfinite(values.to_numpy()))
        if bad.size:
            i = int(bad[0])
            got = raw.iloc[i]
            what = "an empty value" if pd.isna(got) else f"{_show(got)}, not a finite number"
            raise DataError(f"{_where(csv, column, i)} holds {what} ({bad.size} bad row(s))")
        if column in NONNEGATIVE or column in INTEGER:
            neg = np.flatnonzero(values.to_numpy() < 0)
            if neg.size:
                i = int(neg[0])
                raise DataError(
                    f"{_where(csv, column, i)} is {_show(values.iloc[i])}; {column} must be >= 0 "
                    f"({neg.size} negative row(s))"
                )
        if column in INTEGER:
            frac = np.flatnonzero(values.to_numpy() != np.round(values.to_numpy()))
            if frac.size:
                i = int(frac[0])
                raise DataError(
                    f"{_where(csv, column, i)} is {_show(values.iloc[i])}, not an integer"
                )
        out[column] = values.astype("int64") if column in INTEGER else values
    split = table["split"]
    unknown = np.flatnonzero(~split.isin(SPLITS).to_numpy())
    if unknown.size:
        i = int(unknown[0])
        raise DataError(
            f"{_where(csv, 'split', i)} is {split.iloc[i]!r}; expected one of "
            f"{', '.join(SPLITS)} ({unknown.size} bad row(s))"
        )
    for name, minimum in (("train", MIN_TRAIN_ROWS), ("test", MIN_TEST_ROWS)):
        n = int((split == name).sum())
        if n < minimum:
            raise DataError(f"{csv} has {n} {name!r} row(s); at least {minimum} are needed")
    return out


def load_dataset(directory: str | os.PathLike) -> tuple[pd.DataFrame, dict]:
    """Read and validate a data set written by :func:`write_dataset`.

    ``dataset.csv`` is checked by :func:`validate_table`, and its row and split counts
    against ``dataset.json`` (a truncated or edited file is caught); every error is a
    ``DataError`` naming the file, column and row.
    """
    directory = Path(directory)
    csv = directory / "dataset.csv"
    if not csv.is_file():
        raise MissingInputError(f"no dataset.csv in {directory}; run `bayesmpc generate-data`")
    try:
        table = pd.read_csv(csv, dtype={"split": str}, keep_default_na=True)
    except pd.errors.EmptyDataError as exc:
        raise DataError(f"{csv} is empty") from exc
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"{csv} is not a readable CSV table: {' '.join(str(exc).split())}") from exc
    if len(table) == 0:
        raise DataError(f"{csv} has a header but no rows")
    table = validate_table(table, csv)
    meta = read_json(directory / "dataset.json")
    if not isinstance(meta, dict):
        raise DataError(f"{directory / 'dataset.json'} is not a JSON object")
    for key, what, n in (
        ("n_points", "rows", len(table)),
        ("n_train", "'train' rows", int((table["split"] == "train").sum())),
        ("n_test", "'test' rows", int((table["split"] == "test").sum())),
    ):
        if key in meta and meta[key] != n:
            raise DataError(
                f"{csv} has {n} {what} but {directory / 'dataset.json'} records "
                f"{key} = {meta[key]!r}: the table was truncated or edited"
            )
    return table, meta
