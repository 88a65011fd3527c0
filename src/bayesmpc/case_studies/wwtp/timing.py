"""Computation-time study (spec section 8): stochastic-MPC step time versus GP size.

The study times the stochastic MPC with learned models trained on growing data, in
both formulations of the learned mean (``mpc.learned_mean``):

- ``exact``: the learned model inlined in every stage of the NLP (the paper's
  formulation): the solver evaluates the learned mean and its derivatives at every
  iteration, so the step cost grows with the GP's training points n;
- ``linearized`` (bayesmpc's default): the learned mean and its Jacobian evaluated
  once per step along the shifted plan; the NLP itself then costs what the nominal
  MPC costs.

In both, the zero-order tightening evaluates the learned variance along the plan once
per step: O(n²) per stage for an exact GP.

**Models.** For every size in ``gp_sizes`` an exact GP per output is conditioned on
the first ``n`` points of one seeded random permutation of the TRAINING split (nested
subsets, no distance thinning) with the case study's fixed noise variances and, by
default (``gp_hyperparameters = "case-study"``), the lengthscales and signal variance
of the case-study GP in ``run_dir/gp``, as the paper's study does; with ``"fit"`` they
maximize the log marginal likelihood of each subset, from ``gp_restarts`` + 1 starts
(the step cost depends on n, not on the hyperparameters). For every size in
``sparse_sizes`` the same is done with the sparse (VFE) GP; size 0 means the whole
training split, for which the sparse GP already trained in ``run_dir/sparse-gp`` is
reused when it was trained with the same settings on the same number of points. The
BNN of ``run_dir/bnn`` is the reference whose cost does not depend on the data size.
Sizes above the training split are skipped.

**Timed window.** Every (model, formulation) is built once and runs the same window of
the closed loop (:mod:`bayesmpc.case_studies.wwtp.timing_window`): from the band start, with
the plant at the reference steady state, ``warmup`` untimed steps, then ``steps``
timed ones, all controllers advanced in lockstep so that the machine's load falls on
all of them alike. A step's time is that of the controller's whole ``make_step``
(set-up, learned terms, back-offs, solver): its CPU time (``clock = "cpu"``, less
sensitive to other load than the wall time) or its wall time; both are recorded. The
controllers run without JIT by default (``jit``): compiling an exact GP of hundreds
of points takes longer than the whole study.

**Statistics.** Per (model, formulation): the median step time with a percentile-
bootstrap interval, quartiles and p90 (:func:`~bayesmpc.montecarlo.crossover.
median_summary`). Per formulation: the crossover size, the number of GP points from
which on the exact GP's median step costs more than the BNN's, interpolated in log-log
scale, with its bootstrap interval over the step times of every size and of the BNN
(:func:`~bayesmpc.montecarlo.crossover.bootstrap_crossover`), or the statement that
there is none within the sizes measured.

``jobs > 1`` deals the models out to that many worker processes
(:class:`concurrent.futures.ProcessPoolExecutor`, ``spawn``), each timing its share in
lockstep. It shortens the wall time, but the processes compete for the cores: keep
``jobs = 1`` (the default) for numbers to quote.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bayesmpc import read_json, write_json
from bayesmpc.io import to_jsonable
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_choice, check_int, check_probability

if TYPE_CHECKING:
    from bayesmpc import MPC, IndependentOutputs
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

TIMING_FILE = "timing.json"
FIGURE_STEM = "figures/timing"
FORMULATIONS = ("exact", "linearized")
CLOCKS = ("cpu", "wall")
GP_HYPERPARAMETERS = ("case-study", "fit")
GROUPS = ("gp", "sparse_gp", "bnn")
KIND_OF = {"gp": "gp", "sparse_gp": "sparse-gp", "bnn": "bnn"}
_SUBSET_STREAM = 20_000
_BOOTSTRAP_STREAM = 20_001


@dataclass(frozen=True)
class TimingSettings(Settings):
    """Settings of the computation-time study (spec section 8)."""

    gp_sizes: tuple[int, ...] = setting(
        (10, 25, 50, 100, 200, 350, 500, 750, 1000, 1500),
        "training-set sizes of the exact GPs, points, increasing (random nested subsets of "
        "the train split)",
    )
    sparse_sizes: tuple[int, ...] = setting(
        (0,), "training-set sizes of the sparse GPs, points (0 = the whole train split)"
    )
    formulations: tuple[str, ...] = setting(
        FORMULATIONS,
        "learned-mean formulations timed: exact (inlined in the NLP) and/or linearized",
    )
    steps: int = setting(
        15, "timed closed-loop steps per model and formulation (from the band start)"
    )
    warmup: int = setting(
        2, "closed-loop steps run before the timed ones and not timed (the cold start)"
    )
    clock: str = setting(
        "cpu", "step time used for the medians and the crossover: cpu (process time) or wall"
    )
    jit: bool = setting(
        False,
        "compile the study's controllers with the C compiler (compile time grows with the "
        "GP size: minutes for hundreds of points)",
    )
    gp_hyperparameters: str = setting(
        "case-study",
        "hyperparameters of the study's exact GPs: case-study (those of run_dir/gp, fixed; "
        "the GP is only conditioned on each subset) or fit (maximum marginal likelihood "
        "per subset)",
    )
    gp_restarts: int = setting(
        0,
        "optimizer restarts of the study's exact GPs with gp_hyperparameters = fit; the step "
        "cost depends on n, not on the local optimum",
    )
    bnn: bool = setting(True, "also time the stochastic MPC with the trained BNN (run_dir/bnn)")
    bootstrap: int = setting(
        2000, "bootstrap resamples of the step times (intervals of medians and crossovers)"
    )
    confidence: float = setting(0.95, "confidence level of the bootstrap intervals")

    def validate(self) -> None:
        for n in self.gp_sizes:
            check_int("gp_sizes entry", n, minimum=2)
        if any(b <= a for a, b in zip(self.gp_sizes, self.gp_sizes[1:], strict=False)):
            raise ValueError(f"gp_sizes must be strictly increasing, got {list(self.gp_sizes)}")
        for n in self.sparse_sizes:
            if check_int("sparse_sizes entry", n, minimum=0) == 1:
                raise ValueError("sparse_sizes entries must be 0 (all points) or >= 2, got 1")
        if not self.formulations or len(set(self.formulations)) != len(self.formulations):
            raise ValueError(
                f"formulations must name exact and/or linearized once each, got "
                f"{list(self.formulations)}"
            )
        for f in self.formulations:
            check_choice("formulations entry", f, FORMULATIONS)
        check_int("steps", self.steps, minimum=3)
        check_int("warmup", self.warmup, minimum=0)
        check_choice("clock", self.clock, CLOCKS)
        check_choice("gp_hyperparameters", self.gp_hyperparameters, GP_HYPERPARAMETERS)
        check_int("gp_restarts", self.gp_restarts, minimum=0)
        check_int("bootstrap", self.bootstrap, minimum=100)
        check_probability("confidence", self.confidence)
        if not self.gp_sizes and not self.sparse_sizes and not self.bnn:
            raise ValueError("the timing study needs gp_sizes, sparse_sizes or bnn")


# -- models and whole closed loops (also for benchmarks) -----------------------------------
def _closed_loop_settings(config: CaseStudyConfig, controller: str, steps: int):
    return config.closed_loop.replace(days=steps * config.wwtp.dt, controllers=(controller,))


def _fit_bundle(
    kind: str,
    X: np.ndarray,
    Y: np.ndarray,
    config: CaseStudyConfig,
    hyperparameters: Sequence[Mapping[str, Any]] | None = None,
) -> tuple[IndependentOutputs, float]:
    """One ``kind`` model per output on (X, Y); returns the bundle and the fit time (s).

    ``hyperparameters`` (exact GPs only): per output, ``lengthscales`` and
    ``signal_variance`` (standardized units) to keep fixed; the GP is then only
    conditioned on the data. Without them they maximize the marginal likelihood.
    """
    from bayesmpc import ExactGP, IndependentOutputs
    from bayesmpc.case_studies.wwtp.train import OUTPUTS, make_regressor

    s = config.training
    models = []
    tic = time.perf_counter()
    for j in range(len(OUTPUTS)):
        if kind == "gp":  # exactly the given points: no distance subset
            fixed = {}
            if hyperparameters is not None:
                fixed = {
                    "optimize": False,
                    "initial_lengthscales": hyperparameters[j]["lengthscales"],
                    "initial_signal_variance": hyperparameters[j]["signal_variance"],
                }
            gp = s.gp.replace(subset_threshold=0.0, n_restarts=config.timing.gp_restarts)
            model = ExactGP(**{**gp.for_output(j), **fixed}, seed=s.seed)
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
    """Build ``smpc-<kind>`` on ``bundle`` and run the whole closed loop from start-up.

    The closed-loop settings as they are (not the study's window or formulations); the
    timing summary of the run. For benchmarks that time a whole closed loop.
    ``step_times`` adds ``step_ms`` and ``step_cpu_ms``: the wall time and the process's
    CPU time (which other load on the machine inflates less) of every step, ms, in order.
    """
    from bayesmpc.case_studies.wwtp.closed_loop import build_controller, run_episode

    name = f"smpc-{kind}"
    cl = _closed_loop_settings(config, name, steps)
    tic = time.perf_counter()
    controller = build_controller(name, {kind: bundle}, config.wwtp, config.mpc, cl)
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


# -- the study's controllers -------------------------------------------------------------
def study_controller(
    kind: str, bundle: IndependentOutputs, config: CaseStudyConfig, learned_mean: str
) -> tuple[MPC, dict[str, float]]:
    """``smpc-<kind>`` on ``bundle`` with ``learned_mean``, as the study builds it.

    The case study's MPC with the study's two overrides: ``learned_mean`` (the study
    times both formulations) and ``timing.jit`` for ``mpc.solver.jit`` (compiling an
    exact GP of hundreds of points takes longer than the study). Returns the
    controller and its build times (s): ``{"build_s": wall, "build_cpu_s": CPU}``.
    """
    from bayesmpc.case_studies.wwtp.closed_loop import build_controller

    check_choice("learned_mean", learned_mean, FORMULATIONS)
    name = f"smpc-{kind}"
    cl = config.closed_loop.replace(controllers=(name,))
    mpc = config.mpc.replace(
        learned_mean=learned_mean, solver=config.mpc.solver.replace(jit=config.timing.jit)
    )
    tic, cpu = time.perf_counter(), time.process_time()
    controller = build_controller(name, {kind: bundle}, config.wwtp, mpc, cl)
    return controller, {
        "build_s": time.perf_counter() - tic,
        "build_cpu_s": time.process_time() - cpu,
    }


def model_for_task(
    task: Mapping[str, Any], config: CaseStudyConfig
) -> tuple[IndependentOutputs, dict]:
    """The task's model bundle (fitted or loaded) and the start of its study entry."""
    from bayesmpc import IndependentOutputs

    kind = KIND_OF[task["group"]]
    if task.get("model_dir"):
        bundle = IndependentOutputs.load(task["model_dir"])
        fit_s = _saved_fit_seconds(Path(task["model_dir"]))
        n_points = int(task["n_points"])
    else:
        X, Y = np.asarray(task["X"]), np.asarray(task["Y"])
        bundle, fit_s = _fit_bundle(kind, X, Y, config, task.get("hyperparameters"))
        n_points = int(X.shape[0])
    return bundle, {
        "n_points": n_points,
        "requested_points": task["requested"],
        "fit_s": fit_s,
        "reused_model": bool(task.get("model_dir")),
        "fixed_hyperparameters": task.get("hyperparameters") is not None,
    }


def run_group(tasks: Sequence[dict[str, Any]], progress: bool = False) -> list[dict[str, Any]]:
    """Models of the study (also the worker function): fit or load each, build it in
    every formulation, then time all of them in lockstep over the window
    (:func:`~bayesmpc.case_studies.wwtp.timing_window.run_lockstep`).

    A task: ``group`` ("gp", "sparse_gp" or "bnn"), ``order``, ``config`` (plain
    dict, the same for all), ``seed``, ``requested`` (size asked for), and either
    ``X``/``Y`` (the training subset, with optional fixed GP ``hyperparameters``, see
    :func:`_fit_bundle`) or ``model_dir`` (a saved bundle to reuse) with ``n_points``.
    Returns per task ``{"group", "order", "entry"}``; ``entry["formulations"][f]``
    holds the build times (s) and the window's per-step times of formulation ``f``
    (:meth:`~bayesmpc.case_studies.wwtp.timing_window.WindowRun.result`).
    """
    from tqdm.auto import tqdm

    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
    from bayesmpc.case_studies.wwtp.timing_window import Realization, WindowRun, run_lockstep

    if not tasks:
        return []
    config = CaseStudyConfig.from_dict(tasks[0]["config"])
    realization = Realization(config, tasks[0]["seed"])
    forms = config.timing.formulations
    entries, runs, builds = [], [], []
    bar = tqdm(
        total=len(tasks) * len(forms), desc="timing: build", unit="controller", disable=not progress
    )
    try:
        for task in tasks:
            bar.set_postfix_str(f"{task['group']} n={task['requested']}")
            bundle, entry = model_for_task(task, config)
            entries.append(entry)
            for f in forms:
                controller, build = study_controller(KIND_OF[task["group"]], bundle, config, f)
                runs.append(WindowRun(controller, realization))
                builds.append(build)
                bar.update()
    finally:
        bar.close()
    run_lockstep(runs, progress)
    out = []
    for t, (task, entry) in enumerate(zip(tasks, entries, strict=True)):
        entry["formulations"] = {
            f: {**builds[t * len(forms) + j], **runs[t * len(forms) + j].result()}
            for j, f in enumerate(forms)
        }
        out.append({"group": task["group"], "order": task["order"], "entry": entry})
    return out


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One model of the study on its own: :func:`run_group` of ``[task]``."""
    return run_group([task])[0]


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
    if summary.get("n_train_points") != n_train:
        return None
    if summary.get("settings") != to_jsonable(config.training.for_kind("sparse-gp")):
        return None
    return folder


def case_study_hyperparameters(run_dir: Path) -> list[dict[str, Any]]:
    """Per output, the lengthscales and signal variance of the case-study GP (``run_dir/gp``)."""
    from bayesmpc.case_studies.wwtp.train import OUTPUTS

    path = run_dir / "gp" / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"no trained GP summary {path}: train the GP (`bayesmpc train --model gp`) or set "
            'timing.gp_hyperparameters = "fit"'
        )
    outputs = read_json(path)["outputs"]
    return [
        {
            "lengthscales": list(outputs[o]["lengthscales"]),
            "signal_variance": float(outputs[o]["signal_variance"]),
        }
        for o in OUTPUTS
    ]


def _bnn_points(run_dir: Path) -> int | None:
    summary = run_dir / "bnn" / "summary.json"
    return int(read_json(summary)["n_train_points"]) if summary.is_file() else None


def plan_tasks(
    run_dir: Path, config: CaseStudyConfig, seed: int
) -> tuple[list[dict[str, Any]], int]:
    """Every model of the study as a picklable task dict, in measurement order.

    Returns the tasks and the size of the training split. Exact-GP sizes above the
    training split are left out.
    """
    from bayesmpc.case_studies.wwtp.train import training_arrays

    t = config.timing
    X, Y = training_arrays(run_dir, "train")
    n_train = X.shape[0]
    if n_train < 2:
        raise ValueError(f"the training split of {run_dir} has {n_train} point(s); need >= 2")
    perm = np.random.default_rng([seed, _SUBSET_STREAM]).permutation(n_train)
    base = {"config": config.to_dict(), "seed": seed}
    hyper = case_study_hyperparameters(run_dir) if t.gp_hyperparameters == "case-study" else None
    tasks: list[dict[str, Any]] = []
    for order, n in enumerate(s for s in t.gp_sizes if s <= n_train):
        idx = np.sort(perm[:n])
        task = {**base, "group": "gp", "order": order, "requested": n, "X": X[idx], "Y": Y[idx]}
        tasks.append({**task, "hyperparameters": hyper} if hyper is not None else task)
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
    """All tasks in one lockstep group, or in ``jobs`` groups (sizes dealt out in turn)
    in as many worker processes."""
    if jobs == 1 or len(tasks) <= 1:
        return run_group(tasks, progress)
    groups = [tasks[i::jobs] for i in range(min(jobs, len(tasks)))]
    results = []
    with ProcessPoolExecutor(max_workers=len(groups), mp_context=get_context("spawn")) as pool:
        for future in as_completed([pool.submit(run_group, g) for g in groups]):
            results += future.result()
    return results


def summarize(
    groups: Mapping[str, list[dict[str, Any]]], settings: TimingSettings, seed: int
) -> dict[str, Any]:
    """Add the step-time statistics to every entry; returns the crossovers per formulation.

    Every ``entry["formulations"][f]`` gets ``median_step_ms``, ``interval_ms`` (the
    bootstrap interval of the median), ``q25_ms``, ``q75_ms``, ``p90_step_ms`` and
    ``mean_step_ms`` of the ``settings.clock`` times, and ``median_wall_ms``. The
    crossover of formulation ``f`` is :func:`~bayesmpc.montecarlo.crossover.
    bootstrap_crossover` of the exact GPs against the BNN (``None`` without both).
    Seeded by ``seed``: the same step times give the same intervals.
    """
    from bayesmpc import bootstrap_crossover, median_summary

    key = f"{settings.clock}_ms"
    for g, group in enumerate(GROUPS):
        for order, entry in enumerate(groups.get(group, [])):
            for f, formulation in enumerate(settings.formulations):
                r = entry["formulations"][formulation]
                rng = np.random.default_rng([seed, _BOOTSTRAP_STREAM, g, order, f])
                s = median_summary(r[key], settings.bootstrap, settings.confidence, rng)
                r.update(
                    median_step_ms=s["median"],
                    interval_ms=s["interval"],
                    q25_ms=s["q25"],
                    q75_ms=s["q75"],
                    p90_step_ms=s["p90"],
                    mean_step_ms=s["mean"],
                    median_wall_ms=float(np.median(r["wall_ms"])),
                )
    crossovers: dict[str, Any] = {}
    gp, bnn = groups.get("gp", []), (groups.get("bnn") or [None])[0]
    for f, formulation in enumerate(settings.formulations):
        if not gp or bnn is None:
            crossovers[formulation] = None
            continue
        rng = np.random.default_rng([seed, _BOOTSTRAP_STREAM, len(GROUPS), f])
        crossovers[formulation] = {
            "reference": "bnn",
            **bootstrap_crossover(
                [e["n_points"] for e in gp],
                [e["formulations"][formulation][key] for e in gp],
                bnn["formulations"][formulation][key],
                settings.bootstrap,
                settings.confidence,
                rng,
            ),
        }
    return crossovers


def timing_study(
    run_dir: str | os.PathLike,
    config: CaseStudyConfig,
    seed: int = 0,
    progress: bool = True,
    jobs: int = 1,
) -> dict[str, Any]:
    """Run the study of the module doc; writes ``run_dir/timing.json`` and the figure.

    Returns ``{"gp": [entry...], "sparse_gp": [entry...], "bnn": entry | None,
    "crossover": {formulation: ...}, ...}``: an entry has ``n_points``, ``fit_s`` (s)
    and ``formulations`` (see :func:`run_task` and :func:`summarize`).
    """
    from bayesmpc.case_studies.wwtp.timing_figure import save_timing_figure

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"run_dir {run_dir} is not a directory")
    jobs = check_int("jobs", jobs, minimum=1)
    tic = time.perf_counter()
    tasks, n_train = plan_tasks(run_dir, config, seed)
    done = _run_tasks(tasks, jobs, progress)
    groups: dict[str, list[dict[str, Any]]] = {g: [] for g in GROUPS}
    for r in sorted(done, key=lambda r: (r["group"], r["order"])):
        groups[r["group"]].append(r["entry"])
    t, wwtp = config.timing, config.wwtp
    crossover = summarize(groups, t, seed)
    from bayesmpc.case_studies.wwtp.timing_window import window_start

    k0 = window_start(config)
    result = {
        "settings": t.to_dict(),
        "seed": seed,
        "controller": "smpc (stochastic MPC, chance-constrained band)",
        "solver": config.mpc.solver.name,
        "horizon": config.mpc.horizon,
        "formulations": list(t.formulations),
        "clock": t.clock,
        "jit": t.jit,
        "window": {
            "start_step": k0,
            "start_d": k0 * wwtp.dt,
            "warmup_steps": t.warmup,
            "timed_steps": t.steps,
            "initial_state": list(wwtp.x_ref),
        },
        "n_train": n_train,
        "skipped_gp_sizes": [n for n in t.gp_sizes if n > n_train],
        "sparse_n_inducing": config.training.sparse_gp.n_inducing,
        "jobs": jobs,
        "gp": groups["gp"],
        "sparse_gp": groups["sparse_gp"],
        "bnn": groups["bnn"][0] if groups["bnn"] else None,
        "crossover": crossover,
        "units": {
            "cpu_ms": "ms",
            "wall_ms": "ms",
            "median_step_ms": "ms",
            "fit_s": "s",
            "build_s": "s",
            "n_points": "training points",
            "crossover size": "training points",
        },
        "wall_s": time.perf_counter() - tic,
    }
    save_timing_figure(result, run_dir / FIGURE_STEM)
    write_json(run_dir / TIMING_FILE, result)
    return result


def results_summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """The study's part of ``results.json``: per model and formulation the median step
    time and its interval (ms), and the crossovers (see ``docs/results-schema.md``)."""

    def short(entry: Mapping[str, Any]) -> dict[str, Any]:
        runs = entry["formulations"]
        return {
            "n_points": entry["n_points"],
            "median_step_ms": {f: r["median_step_ms"] for f, r in runs.items()},
            "interval_ms": {f: r["interval_ms"] for f, r in runs.items()},
        }

    crossover = {
        f: None if c is None else {k: c[k] for k in ("status", "size", "interval")}
        for f, c in result["crossover"].items()
    }
    return {
        "formulations": list(result["formulations"]),
        "clock": result["clock"],
        "gp": [short(e) for e in result["gp"]],
        "sparse_gp": [short(e) for e in result["sparse_gp"]],
        "bnn": short(result["bnn"]) if result.get("bnn") else None,
        "crossover": crossover,
    }
