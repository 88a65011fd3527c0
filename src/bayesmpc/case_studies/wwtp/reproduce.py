"""``bayesmpc reproduce``: the whole case study, stage by stage, cached and resumable.

Stages, in order, all writing into one directory ``DIR`` (which is also the data and
run directory of the single-stage commands):

==================  =====================================================================
``data``            ``dataset.csv``, ``dataset.json`` (nominal-MPC closed loops)
``train-gp``        ``gp/`` (exact GP per output on the distance-thinned training subset)
``train-sparse-gp`` ``sparse-gp/`` (sparse VFE GP per output on the whole training split)
``train-bnn``       ``bnn/`` (PBP network per output)
``evaluate``        ``metrics.json``, ``calibration.csv``, ``open_loop.csv``, figures
``closed-loop``     ``closed_loop.json``, ``closed_loop/*.csv``, ``figures/closed_loop.*``
``timing``          ``timing.json``, ``figures/timing.*`` (computation-time study)
``report``          ``report.html`` (self-contained), ``report.md``
==================  =====================================================================

Then ``results.json`` (see ``docs/results-schema.md``) is written. Each stage's cache
key covers its settings (only the configuration sections it reads, the seed) and the
content of its input files, so changing e.g. ``training.bnn.n_epochs`` redoes
``train-bnn`` and what depends on the BNN, and nothing else (each model's training
depends on its own section of ``training`` and the shared ``seed`` and
``support_lengthscale``). Records live in
``DIR/stages/<stage>.json`` (see :mod:`bayesmpc.stages`), with the
content hashes of the files each stage read and wrote: an output that was truncated,
edited or replaced since is recomputed (the changed file is kept under
``DIR/stages/replaced/``), never reused. The run-directory lock
``DIR/.bayesmpc.lock`` (:mod:`bayesmpc.rundir`) keeps two commands from writing
into the same directory at once. Before any work, ``reproduce`` checks that ``DIR``
is writable and that it holds no file a stage would overwrite that no reproduce run
wrote (e.g. the user's own ``generate-data`` output); it refuses, naming them, unless
``force`` is set.

``--quick`` applies :data:`QUICK_OVERRIDES` on top of the configuration: the same
pipeline on a small problem, in about two minutes on two cores.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from bayesmpc import __version__, known_kinds, read_json, write_json
from bayesmpc.background import Background
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.errors import ForeignDataError, RunDirectoryLockedError
from bayesmpc.rundir import run_lock
from bayesmpc.settings import merge_tables
from bayesmpc.stages import StageRunner, canonical_json

STAGES = (
    "data",
    "train-gp",
    "train-sparse-gp",
    "train-bnn",
    "evaluate",
    "closed-loop",
    "timing",
    "report",
)
MODEL_KINDS = known_kinds()
BACKGROUND_TRAINING = "sparse-gp"
"""The training stage that runs beside the others (the slowest of the three)."""
RESULTS_FILE = "results.json"
STAGE_OUTPUTS: dict[str, list[str]] = {
    "data": ["dataset.csv", "dataset.json"],
    **{f"train-{kind}": [kind] for kind in MODEL_KINDS},
    "evaluate": [
        "metrics.json",
        "calibration.csv",
        "open_loop.csv",
        *(
            f"figures/{f}.png"
            for f in (
                "calibration",
                "std_heatmaps",
                "std_heatmaps_zoom",
                "step_response",
                "step_bands_X",
                "step_targets",
            )
        ),
    ],
    "closed-loop": ["closed_loop.json", "closed_loop", "figures/closed_loop.png"],
    "timing": ["timing.json", "figures/timing.png"],
    "report": ["report.html", "report.md"],
}
"""What each stage writes (relative to ``DIR``); each is hashed in the stage's record."""

QUICK_OVERRIDES: dict[str, Any] = {
    # 2 runs x 20 d = 320 transitions (256 train, 64 test) instead of 6 x 70 d.
    "data": {"runs": 2, "days": 20.0},
    # A small sparse GP and 5 PBP epochs. The GP restarts stay: near the steady state
    # the labels are mostly noise and a single start lands on length scales at the bound.
    "training": {"bnn": {"n_epochs": 5}, "sparse_gp": {"n_inducing": 10}},
    # A shorter step response and coarser heat maps.
    "evaluation": {"step_days": 10.0, "heatmap_resolution": 60},
    # 8 d of closed loop (64 steps) instead of 50 d, without the C compilation of the
    # learned terms (10-25 s per controller; it saves a few ms per step).
    "closed_loop": {"days": 8.0},
    "mpc": {"solver": {"jit": False}},
    # Start-up from X0 = 0.2 takes about 20 d, and the tanh edges need t > 13 d to
    # leave room for X_ref. So the quick plant starts near the steady state, the band's
    # tanh factors are shifted close to their settled values (offsets 2.5: on [4, 8] d the
    # edges are 1020-1024 and 1060-1063 mg/L, close to the spec's on [30, 50] d) and the band
    # starts at 4 d: the quick closed loop crosses the band start at steady state.
    "wwtp": {
        "x0": (1000.0, 110.0),
        "funnel": {"start_time": 4.0, "lower_offset": 2.5, "upper_offset": 2.5},
    },
    # Three exact-GP sizes, the sparse GP of the train stage, a short window (from the
    # band start at 4 d) and fewer bootstrap resamples.
    "timing": {"gp_sizes": (10, 50, 150), "steps": 6, "warmup": 1, "bootstrap": 200},
}
"""What ``--quick`` changes, applied on top of the defaults or ``--config``."""


class ReproduceLockedError(RunDirectoryLockedError):
    """Another bayesmpc command is writing into the same directory."""


# -- configuration ------------------------------------------------------------------------
def quick_config(config: CaseStudyConfig) -> CaseStudyConfig:
    """``config`` with :data:`QUICK_OVERRIDES` applied."""
    return CaseStudyConfig.from_dict(merge_tables(config.to_dict(), QUICK_OVERRIDES))


# -- locking ------------------------------------------------------------------------------
@contextlib.contextmanager
def directory_lock(out: Path) -> Iterator[None]:
    """Hold the run-directory lock of ``out`` (raises at once if another command holds it)."""
    try:
        with run_lock(out, "reproduce"):
            yield
    except RunDirectoryLockedError as exc:
        if isinstance(exc, ReproduceLockedError):
            raise
        raise ReproduceLockedError(str(exc)) from exc


def check_foreign(runner: StageRunner) -> None:
    """Refuse (``ForeignDataError``) if ``DIR`` holds outputs no reproduce run wrote."""
    foreign = [p for name in STAGES for p in runner.foreign_outputs(name, STAGE_OUTPUTS[name])]
    results = runner.root / RESULTS_FILE
    if results.exists() and not any(runner.owns(name) for name in STAGES):
        foreign.append(results)
    if foreign:
        raise ForeignDataError(
            f"{runner.root} holds {', '.join(str(p.relative_to(runner.root)) for p in foreign)}, "
            "which no `bayesmpc reproduce` run wrote; reproduce would overwrite them. Use "
            "another --out, move them away, or pass --force to overwrite them"
        )


# -- stage bodies ---------------------------------------------------------------------------
def _data_stage(out: Path, cfg: CaseStudyConfig, seed: int, progress: bool) -> None:
    from bayesmpc.case_studies.wwtp.data import default_workers, generate_dataset, write_dataset

    table, summary = generate_dataset(
        cfg.wwtp,
        cfg.data,
        seed=seed,
        progress=progress,
        mpc=cfg.mpc,
        workers=default_workers(cfg.data.runs),  # the same data for any number of workers
    )
    write_dataset(out, table, summary)


def _train_stage(out: Path, cfg: CaseStudyConfig, kind: str) -> None:
    from bayesmpc.case_studies.wwtp.train import train_models

    train_models(out, kind, out, cfg.training)


def _evaluate_stage(out: Path, cfg: CaseStudyConfig) -> None:
    from bayesmpc.case_studies.wwtp.evaluate import evaluate_run

    evaluate_run(out, cfg)


def _closed_loop_stage(out: Path, cfg: CaseStudyConfig, seed: int, progress: bool) -> None:
    from bayesmpc.case_studies.wwtp.closed_loop import compare_controllers

    compare_controllers(out, cfg.wwtp, cfg.mpc, cfg.closed_loop, seed=seed, progress=progress)


def _timing_stage(out: Path, cfg: CaseStudyConfig, seed: int, progress: bool, jobs: int) -> None:
    from bayesmpc.case_studies.wwtp.timing import timing_study

    timing_study(out, cfg, seed=seed, progress=progress, jobs=jobs)


def _closed_loop_kinds(cfg: CaseStudyConfig) -> list[str]:
    from bayesmpc.case_studies.wwtp.closed_loop import model_kind

    kinds = {model_kind(name) for name in cfg.closed_loop.controllers}
    return [k for k in MODEL_KINDS if k in kinds]


# -- results --------------------------------------------------------------------------------
def collect_results(
    out: Path, cfg: CaseStudyConfig, seed: int, runner: StageRunner
) -> dict[str, Any]:
    """The ``results.json`` dict (every key of ``docs/results-schema.md``)."""
    from bayesmpc.case_studies.wwtp.train import OUTPUTS

    data = read_json(out / "dataset.json")
    gp = read_json(out / "gp" / "summary.json")["outputs"]
    from bayesmpc.case_studies.wwtp.timing import results_summary

    return {
        "version": __version__,
        "config": cfg.to_dict(),
        "seed": seed,
        "stages": {  # in pipeline order, whichever finished first
            name: {"seconds": r.seconds, "cached": r.cached}
            for name in STAGES
            if (r := runner.results.get(name)) is not None
        },
        "data": {k: data[k] for k in ("n_points", "n_train", "n_test")},
        "gp": {
            o: {
                "n_subset": gp[o]["n_train"],
                "lengthscales": gp[o]["lengthscales"],
                "signal_variance": gp[o]["signal_variance"],
                "noise_variance": gp[o]["noise_variance"],
            }
            for o in OUTPUTS
        },
        "metrics": read_json(out / "metrics.json"),
        "closed_loop": read_json(out / "closed_loop.json"),
        "timing": results_summary(read_json(out / "timing.json")),
    }


def _stable_digest(results: Mapping[str, Any]) -> str:
    """Digest of ``results`` without the per-invocation ``cached`` flags."""
    stable = dict(results)
    stable["stages"] = {k: v["seconds"] for k, v in results["stages"].items()}
    return hashlib.sha256(canonical_json(stable).encode()).hexdigest()


# -- orchestration --------------------------------------------------------------------------
def reproduce(
    out: str | os.PathLike,
    config: CaseStudyConfig | None = None,
    seed: int = 0,
    quick: bool = False,
    jobs: int = 1,
    progress: bool = True,
    after_stage: Callable[[str], None] | None = None,
    force: bool = False,
    overlap: bool | None = None,
) -> dict[str, Any]:
    """Run every stage into ``out`` (skipping cached ones); returns the results dict.

    ``force`` lets stages overwrite files in ``out`` that no reproduce run wrote;
    without it such files make ``reproduce`` refuse before any work
    (:class:`~bayesmpc.errors.ForeignDataError`, naming them).

    ``overlap`` (default: when there are two or more CPUs) runs two stages in a second
    process beside the main one: ``train-sparse-gp`` beside the other two trainings, and
    ``evaluate`` beside ``closed-loop``, which builds (compiles) every controller before it
    runs any loop, so its step times are mostly measured after ``evaluate`` has finished.
    The computation-time study runs alone. The results do not depend on ``overlap``.

    ``after_stage(name)`` is called after each stage has finished and been recorded
    (a hook for progress reporting and tests); a background stage is reported when it
    is joined.
    """
    from tqdm.auto import tqdm

    from bayesmpc.case_studies.wwtp.report import write_report
    from bayesmpc.validation import check_int

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} exists and is not a directory")
    check_int("seed", seed)
    check_int("jobs", jobs, minimum=1)
    if not isinstance(force, bool):
        raise TypeError(f"force must be a bool, got {type(force).__name__}")
    if overlap is None:
        overlap = (os.cpu_count() or 1) >= 2
    if not isinstance(overlap, bool):
        raise TypeError(f"overlap must be a bool or None, got {type(overlap).__name__}")
    cfg = config or CaseStudyConfig()
    if quick:
        cfg = quick_config(cfg)
    bar = tqdm(total=len(STAGES), desc="reproduce", unit="stage", disable=not progress)
    runner = StageRunner(
        out, log=lambda msg: tqdm.write(f"[reproduce] {msg}") if progress else None, force=force
    )
    c = cfg.to_dict()
    data_in = [out / "dataset.csv", out / "dataset.json"]

    def run(name: str, settings: dict, fn: Callable[[], Any], inputs=(), outputs=()) -> None:
        assert list(outputs) == STAGE_OUTPUTS[name], name
        runner.run(name, settings, fn, inputs=inputs, outputs=outputs)

    def finished(name: str) -> None:
        bar.update()
        if after_stage is not None:
            after_stage(name)

    def step(name: str, settings: dict, fn: Callable[[], Any], inputs=(), outputs=()) -> None:
        bar.set_postfix_str(name)
        run(name, settings, fn, inputs, outputs)
        finished(name)

    def beside(name: str, settings: dict, fn: Callable[..., Any], args: tuple, inputs, outputs):
        """Start stage ``name`` beside the main thread: ``fn(*args)`` in the worker."""
        bg.start(name, lambda: run(name, settings, lambda: bg.call(fn, *args), inputs, outputs))

    def join(name: str) -> None:
        bg.join(name)
        finished(name)

    with directory_lock(out), Background(enabled=overlap) as bg:
        if not force:
            check_foreign(runner)
        try:
            step(
                "data",
                {"wwtp": c["wwtp"], "mpc": c["mpc"], "data": c["data"], "seed": seed},
                lambda: _data_stage(out, cfg, seed, progress),
                outputs=STAGE_OUTPUTS["data"],
            )
            for kind in (
                BACKGROUND_TRAINING,
                *(k for k in MODEL_KINDS if k != BACKGROUND_TRAINING),
            ):
                name = f"train-{kind}"
                settings = {"model": kind, "training": cfg.training.for_kind(kind)}
                if kind == BACKGROUND_TRAINING:
                    beside(
                        name, settings, _train_stage, (out, cfg, kind), data_in, STAGE_OUTPUTS[name]
                    )
                else:
                    fn = functools.partial(_train_stage, out, cfg, kind)
                    step(name, settings, fn, data_in, STAGE_OUTPUTS[name])
            join(f"train-{BACKGROUND_TRAINING}")
            beside(
                "evaluate",
                {"evaluation": c.get("evaluation", {})},
                _evaluate_stage,
                (out, cfg),
                [*data_in, *(out / k for k in MODEL_KINDS)],
                STAGE_OUTPUTS["evaluate"],
            )
            cl = dict(c["closed_loop"])
            step(
                "closed-loop",
                {"wwtp": c["wwtp"], "mpc": c["mpc"], "closed_loop": cl, "seed": seed},
                lambda: _closed_loop_stage(out, cfg, seed, progress),
                inputs=[out / k for k in _closed_loop_kinds(cfg)],
                outputs=STAGE_OUTPUTS["closed-loop"],
            )
            join("evaluate")  # the computation-time study runs alone
            cl_timing = {k: v for k, v in cl.items() if k not in ("controllers", "days")}
            step(
                "timing",
                {
                    "wwtp": c["wwtp"],
                    "mpc": c["mpc"],
                    "training": c["training"],
                    "closed_loop": cl_timing,
                    "timing": c["timing"],
                    "seed": seed,
                },
                lambda: _timing_stage(out, cfg, seed, progress, jobs),
                inputs=[*data_in, *(out / k for k in MODEL_KINDS)],
                outputs=STAGE_OUTPUTS["timing"],
            )
            results = collect_results(out, cfg, seed, runner)
            step(
                "report",
                {"quick": quick},
                lambda: write_report(out, results, quick=quick),
                inputs=[_stable_digest(results), out / "timing.json", out / "figures"],
                outputs=STAGE_OUTPUTS["report"],
            )
            results["stages"]["report"] = {
                "seconds": runner.results["report"].seconds,
                "cached": runner.results["report"].cached,
            }
            write_json(out / RESULTS_FILE, results)
        finally:
            bar.close()
    return results
