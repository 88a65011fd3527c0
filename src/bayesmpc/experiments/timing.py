"""Computation-time study (spec section 8): stochastic-MPC cost versus GP training-set size.

For every size in ``gp_sizes`` an exact GP per output is fitted on the first ``n``
points of one seeded random permutation of the TRAINING split (nested subsets, no
distance thinning; hyperparameters by maximizing the log marginal likelihood with
the case study's fixed noise variances, from ``gp_restarts`` + 1 starts) and the stochastic MPC ``smpc-gp`` runs the
closed loop with it. For every size in ``sparse_sizes`` the same is done with the
sparse (VFE) GP and ``smpc-sparse-gp``; size 0 means the whole training split, for
which the sparse GP already trained in ``run_dir/sparse-gp`` is reused when it was
trained with the same settings on the same number of points. The stochastic MPC with
the BNN of ``run_dir/bnn`` runs the same closed loop once, for comparison: its cost
does not depend on the data size.

Every closed loop is run 0 of ``seed`` (the realization of the closed-loop
comparison), from start-up, for ``steps`` steps. Times are the solver's own wall time
per step (``MPC`` solve time), summed (``total_s``) and as median and 90th percentile
(``median_step_ms``, ``p90_step_ms``); ``fit_s`` is the fitting time of both outputs.

``jobs > 1`` runs the closed loops in that many worker processes
(:class:`concurrent.futures.ProcessPoolExecutor`, ``spawn``). It shortens the wall
time but the processes compete for the cores, so step times are then measured under
load: keep ``jobs = 1`` (the default) for numbers to quote.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bayesmpc.io import read_json, write_json
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_int

if TYPE_CHECKING:
    from bayesmpc.experiments.config import CaseStudyConfig
    from bayesmpc.learning.multi_output import IndependentOutputs

TIMING_FILE = "timing.json"
FIGURE_STEM = "figures/timing"
_SUBSET_STREAM = 20_000


@dataclass(frozen=True)
class TimingSettings(Settings):
    """Settings of the computation-time study (spec section 8)."""

    gp_sizes: tuple[int, ...] = setting(
        (10, 25, 50, 100, 150, 200, 250, 300, 350),
        "training-set sizes of the exact GPs, points (random nested subsets of the train split)",
    )
    sparse_sizes: tuple[int, ...] = setting(
        (700, 1400, 0), "training-set sizes of the sparse GPs, points (0 = the whole train split)"
    )
    steps: int = setting(
        400, "closed-loop steps per run from start-up (400 = the whole 50 d closed loop)"
    )
    gp_restarts: int = setting(
        0,
        "optimizer restarts of the study's exact GPs (the case-study GP uses "
        "training.gp_restarts); the step cost depends on n, not on the local optimum",
    )
    bnn: bool = setting(True, "also time the stochastic MPC with the trained BNN (run_dir/bnn)")

    def validate(self) -> None:
        for n in self.gp_sizes:
            check_int("gp_sizes entry", n, minimum=2)
        for n in self.sparse_sizes:
            if check_int("sparse_sizes entry", n, minimum=0) == 1:
                raise ValueError("sparse_sizes entries must be 0 (all points) or >= 2, got 1")
        check_int("steps", self.steps, minimum=1)
        check_int("gp_restarts", self.gp_restarts, minimum=0)
        if not self.gp_sizes and not self.sparse_sizes and not self.bnn:
            raise ValueError("the timing study needs gp_sizes, sparse_sizes or bnn")


# -- one closed loop ------------------------------------------------------------------------
def _closed_loop_settings(config: CaseStudyConfig, controller: str, steps: int):
    return config.closed_loop.replace(days=steps * config.wwtp.dt, controllers=(controller,))


def _fit_bundle(
    kind: str, X: np.ndarray, Y: np.ndarray, config: CaseStudyConfig
) -> tuple[IndependentOutputs, float]:
    """One ``kind`` model per output on (X, Y); returns the bundle and the fit time (s)."""
    from bayesmpc.experiments.train import OUTPUTS, make_regressor
    from bayesmpc.learning.gp import ExactGP
    from bayesmpc.learning.multi_output import IndependentOutputs

    s = config.training
    models = []
    tic = time.perf_counter()
    for j in range(len(OUTPUTS)):
        if kind == "gp":  # exactly the given points: no distance subset
            model = ExactGP(
                noise_variance=s.gp_noise_variance[j],
                n_restarts=config.timing.gp_restarts,
                seed=s.seed,
            )
        else:
            model = make_regressor(kind, j, s)
        models.append(model.fit(X, Y[:, j]))
    return IndependentOutputs(models, OUTPUTS), time.perf_counter() - tic


def timed_closed_loop(
    kind: str,
    bundle: IndependentOutputs,
    config: CaseStudyConfig,
    seed: int,
    steps: int,
    step_times: bool = False,
) -> dict[str, Any]:
    """Build ``smpc-<kind>`` on ``bundle`` and run it; the timing summary of the run.

    ``step_times`` adds ``step_ms`` and ``step_cpu_ms``: the wall time and the process's
    CPU time (which other load on the machine inflates less) of every step, ms, in order.
    """
    from bayesmpc.experiments.closed_loop import build_controller, run_episode

    name = f"smpc-{kind}"
    cl = _closed_loop_settings(config, name, steps)
    tic = time.perf_counter()
    controller = build_controller(name, {kind: bundle}, config.wwtp, cl)
    build_s = time.perf_counter() - tic
    cpu: list[float] = []
    if step_times:
        controller.make_step = _cpu_timed(controller.make_step, cpu)
    traj, summary = run_episode(controller, name, config.wwtp, cl, seed, 0)
    out = {
        "total_s": summary["total_time_s"],
        "median_step_ms": summary["median_step_ms"],
        "p90_step_ms": summary["p90_step_ms"],
        "build_s": build_s,
        "violations": summary["violations"],
        "failures": summary["failures"],
    }
    if step_times:
        out["step_ms"] = (traj.solve_time_s * 1e3).tolist()
        out["step_cpu_ms"] = (np.array(cpu) * 1e3).tolist()
    return out


def _cpu_timed(step, cpu: list[float]):
    """``step`` that appends the process CPU time of each call (s) to ``cpu``."""

    def timed(*args, **kwargs):
        tic = time.process_time()
        out = step(*args, **kwargs)
        cpu.append(time.process_time() - tic)
        return out

    return timed


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One entry of the study (also the worker function): fit or load, then time.

    ``task``: ``group`` ("gp", "sparse_gp" or "bnn"), ``config`` (plain dict),
    ``seed``, ``steps``, ``requested`` (size asked for), and either ``X``/``Y`` (the
    training subset) or ``model_dir`` (a saved bundle to reuse); optional ``step_times``
    (see :func:`timed_closed_loop`).
    """
    from bayesmpc.experiments.config import CaseStudyConfig
    from bayesmpc.learning.multi_output import IndependentOutputs

    config = CaseStudyConfig.from_dict(task["config"])
    kind = {"gp": "gp", "sparse_gp": "sparse-gp", "bnn": "bnn"}[task["group"]]
    if task.get("model_dir"):
        bundle = IndependentOutputs.load(task["model_dir"])
        fit_s = _saved_fit_seconds(Path(task["model_dir"]))
        n_points = int(task["n_points"])
    else:
        X, Y = np.asarray(task["X"]), np.asarray(task["Y"])
        bundle, fit_s = _fit_bundle(kind, X, Y, config)
        n_points = int(X.shape[0])
    entry = {
        "n_points": n_points,
        "requested_points": task["requested"],
        "fit_s": fit_s,
        "reused_model": bool(task.get("model_dir")),
        "reused_run": False,
    }
    entry.update(
        timed_closed_loop(
            kind,
            bundle,
            config,
            task["seed"],
            task["steps"],
            step_times=bool(task.get("step_times")),
        )
    )
    return {"group": task["group"], "order": task["order"], "entry": entry}


def _reused_entry(task: dict[str, Any], run: Mapping[str, Any]) -> dict[str, Any]:
    """A study entry from an existing closed-loop summary (``run_episode`` keys)."""
    entry = {
        "n_points": int(task["n_points"]),
        "requested_points": task["requested"],
        "fit_s": _saved_fit_seconds(Path(task["model_dir"])),
        "reused_model": True,
        "total_s": run["total_time_s"],
        "median_step_ms": run["median_step_ms"],
        "p90_step_ms": run["p90_step_ms"],
        "build_s": None,
        "violations": run["violations"],
        "failures": run["failures"],
        "reused_run": True,
    }
    return {"group": task["group"], "order": task["order"], "entry": entry}


def _saved_fit_seconds(model_dir: Path) -> float | None:
    summary = model_dir / "summary.json"
    if not summary.is_file():
        return None
    outputs = read_json(summary).get("outputs", {})
    return float(sum(o.get("fit_seconds", 0.0) for o in outputs.values())) or None


# -- the study ------------------------------------------------------------------------------
def _reusable_sparse(run_dir: Path, config: CaseStudyConfig, n_train: int) -> Path | None:
    """``run_dir/sparse-gp`` if it was trained on ``n_train`` points with these settings."""
    folder = run_dir / "sparse-gp"
    if not (folder / "model.json").is_file() or not (folder / "summary.json").is_file():
        return None
    summary = read_json(folder / "summary.json")
    trained = summary.get("settings", {})
    ours = config.training.to_dict()
    if summary.get("n_train_points") != n_train:
        return None
    # Every training setting but the BNN's may matter to the sparse GP.
    if any(trained.get(k) != v for k, v in ours.items() if not k.startswith("bnn_")):
        return None
    return folder


def _bnn_points(run_dir: Path) -> int | None:
    summary = run_dir / "bnn" / "summary.json"
    return int(read_json(summary)["n_train_points"]) if summary.is_file() else None


def plan_tasks(
    run_dir: Path, config: CaseStudyConfig, seed: int
) -> tuple[list[dict[str, Any]], int]:
    """Every closed loop of the study as a picklable task dict, in measurement order.

    Returns the tasks and the size of the training split.
    """
    from bayesmpc.experiments.train import training_arrays

    t = config.timing
    X, Y = training_arrays(run_dir, "train")
    n_train = X.shape[0]
    if n_train < 2:
        raise ValueError(f"the training split of {run_dir} has {n_train} point(s); need >= 2")
    perm = np.random.default_rng([seed, _SUBSET_STREAM]).permutation(n_train)
    base = {"config": config.to_dict(), "seed": seed, "steps": t.steps}
    tasks: list[dict[str, Any]] = []
    for order, n in enumerate(t.gp_sizes):
        idx = np.sort(perm[: min(n, n_train)])
        tasks.append(
            {**base, "group": "gp", "order": order, "requested": n, "X": X[idx], "Y": Y[idx]}
        )
    reuse = _reusable_sparse(run_dir, config, n_train)
    for order, n in enumerate(t.sparse_sizes):
        task = {**base, "group": "sparse_gp", "order": order, "requested": n}
        if (n == 0 or n >= n_train) and reuse is not None:
            task.update(model_dir=str(reuse), n_points=n_train)
        else:
            idx = np.sort(perm[: n_train if n == 0 else min(n, n_train)])
            task.update(X=X[idx], Y=Y[idx])
        tasks.append(task)
    if t.bnn:
        n_bnn = _bnn_points(run_dir)
        if n_bnn is None or not (run_dir / "bnn" / "model.json").is_file():
            raise FileNotFoundError(
                f"no trained BNN in {run_dir / 'bnn'}; train it (`bayesmpc train --model bnn`) "
                "or set timing.bnn = false"
            )
        tasks.append(
            {
                **base,
                "group": "bnn",
                "order": 0,
                "requested": n_bnn,
                "model_dir": str(run_dir / "bnn"),
                "n_points": n_bnn,
            }
        )
    return tasks, n_train


def _run_tasks(tasks: list[dict[str, Any]], jobs: int, progress: bool) -> list[dict[str, Any]]:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(tasks), desc="timing study", unit="closed loop", disable=not progress)
    results = []
    try:
        if jobs == 1:
            for task in tasks:
                bar.set_postfix_str(f"{task['group']} n={task['requested']}")
                results.append(run_task(task))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
                for future in as_completed([pool.submit(run_task, t) for t in tasks]):
                    results.append(future.result())
                    bar.update()
    finally:
        bar.close()
    return results


def timing_study(
    run_dir: str | os.PathLike,
    config: CaseStudyConfig,
    seed: int = 0,
    progress: bool = True,
    jobs: int = 1,
    bnn_run: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the study of the module doc; writes ``run_dir/timing.json`` and the figure.

    ``bnn_run``: the summary of an ``smpc-bnn`` closed loop that *is* the study's BNN
    run (same BNN, settings, seed and number of steps, e.g. from the closed-loop
    comparison); it is reused instead of running that closed loop again.

    Returns ``{"gp": [entry...], "sparse_gp": [entry...], "bnn": entry | None, ...}``
    where an entry has ``n_points``, ``total_s`` (s), ``median_step_ms``,
    ``p90_step_ms`` (ms), ``fit_s`` (s) and ``build_s`` (s, building the controller;
    ``None`` for a reused run).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"run_dir {run_dir} is not a directory")
    jobs = check_int("jobs", jobs, minimum=1)
    tic = time.perf_counter()
    tasks, n_train = plan_tasks(run_dir, config, seed)
    reused = []
    if bnn_run is not None:
        if int(bnn_run.get("n_steps", config.timing.steps)) != config.timing.steps:
            raise ValueError(
                f"bnn_run has {bnn_run.get('n_steps')} steps, the study {config.timing.steps}"
            )
        bnn_task = next((t for t in tasks if t["group"] == "bnn"), None)
        if bnn_task is not None:
            tasks.remove(bnn_task)
            reused.append(_reused_entry(bnn_task, bnn_run))
    done = [*reused, *_run_tasks(tasks, jobs, progress)]
    groups: dict[str, list[dict[str, Any]]] = {"gp": [], "sparse_gp": [], "bnn": []}
    for r in sorted(done, key=lambda r: (r["group"], r["order"])):
        groups[r["group"]].append(r["entry"])
    t = config.timing
    result = {
        "settings": t.to_dict(),
        "seed": seed,
        "controller": "smpc (stochastic MPC, chance-constrained band)",
        "steps": t.steps,
        "days": t.steps * config.wwtp.dt,
        "horizon": config.closed_loop.horizon,
        "band_start_d": config.wwtp.funnel.start_time,
        "n_train": n_train,
        "sparse_n_inducing": config.training.sparse_n_inducing,
        "jobs": jobs,
        "gp": groups["gp"],
        "sparse_gp": groups["sparse_gp"],
        "bnn": groups["bnn"][0] if groups["bnn"] else None,
        "units": {
            "total_s": "s",
            "median_step_ms": "ms",
            "p90_step_ms": "ms",
            "fit_s": "s",
            "build_s": "s",
            "n_points": "training points",
        },
        "wall_s": time.perf_counter() - tic,
    }
    save_timing_figure(result, run_dir / FIGURE_STEM)
    write_json(run_dir / TIMING_FILE, result)
    return result


# -- figure ---------------------------------------------------------------------------------
def save_timing_figure(result: dict[str, Any], stem: str | os.PathLike) -> list[Path]:
    """Total solver time of the closed loop versus training points (log x); PNG and SVG.

    The y axis is logarithmic when the times span more than a factor of 20.
    """
    from bayesmpc.report.figures import save_figure, styled_figure

    fig, ax = styled_figure(figsize=(7.0, 4.6))
    times = []
    for group, label, style in (
        ("gp", "exact GP (random subsets)", {"marker": "o", "color": "C0"}),
        (
            "sparse_gp",
            f"sparse GP ({result['sparse_n_inducing']} inducing points)",
            {"marker": "s", "color": "C2"},
        ),
    ):
        entries = sorted(result[group], key=lambda e: e["n_points"])
        if entries:
            times += [e["total_s"] for e in entries]
            ax.plot(
                [e["n_points"] for e in entries],
                [e["total_s"] for e in entries],
                lw=1.5,
                label=label,
                **style,
            )
    bnn = result.get("bnn")
    if bnn:
        times.append(bnn["total_s"])
        ax.axhline(
            bnn["total_s"],
            color="C3",
            ls="--",
            lw=1.5,
            label=f"BNN (PBP, trained on {bnn['n_points']} points; independent of n)",
        )
    from matplotlib.ticker import FixedLocator, FuncFormatter, LogLocator, NullFormatter

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    ax.set_xscale("log")
    sizes = sorted({e["n_points"] for g in ("gp", "sparse_gp") for e in result[g]})
    if sizes:
        ax.xaxis.set_major_locator(FixedLocator(_spread(sizes)))
        ax.xaxis.set_minor_locator(FixedLocator(sizes))
        ax.xaxis.set_major_formatter(plain)
        ax.xaxis.set_minor_formatter(NullFormatter())
    positive = [t for t in times if t > 0]
    if positive and max(positive) / min(positive) > 20:
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_ylabel("total solver time of the closed loop [s] (log scale)")
    else:
        ax.set_ylim(bottom=0)
        ax.set_ylabel("total solver time of the closed loop [s]")
    ax.set_xlabel("training points n of the learned model (log scale)")
    ax.set_title(
        f"Stochastic MPC: {result['steps']} steps ({result['days']:g} d), "
        f"horizon N = {result['horizon']}",
        fontsize=10,
    )
    fig.legend(loc="outside lower center", ncol=2, fontsize=9)
    return save_figure(fig, stem)


def _spread(values: list[int], min_decades: float = 0.11) -> list[int]:
    """The values to label on a log axis: each at least ``min_decades`` from the last."""
    kept: list[int] = []
    for v in values:
        if v > 0 and (not kept or np.log10(v) - np.log10(kept[-1]) >= min_decades):
            kept.append(v)
    return kept
