"""The ``bayesmpc`` command line.

Every failure ends in one line on stderr, ``bayesmpc COMMAND: error: MESSAGE``, and
an exit code from :data:`bayesmpc.errors.EXIT_CODES` (see ``docs/reliability.md``);
``--debug`` (or ``BAYESMPC_DEBUG=1``) adds the traceback. Temporary files of a
command (JIT build folders, the scratch space of local Dask workers) live in one
cache folder (:func:`temp_root`); the folders of ended commands are removed.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from bayesmpc import __version__, known_kinds
from bayesmpc.case_studies.wwtp.calibration import CLI_HELP as CALIBRATE_HELP
from bayesmpc.case_studies.wwtp.refine import CLI_HELP as REFINE_HELP
from bayesmpc.errors import (
    EXIT_COMPUTATION,
    EXIT_FILESYSTEM,
    EXIT_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    BayesMPCError,
    InputError,
)
from bayesmpc.interrupt import handling_signals
from bayesmpc.interrupt import requested as requested_interrupt

Handler = Callable[[argparse.Namespace], int]
MODEL_KINDS = known_kinds()


def _out_dir(value: str) -> Path:
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} exists and is not a directory")
    return path


def _existing_dir(value: str) -> Path:
    path = Path(value)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is not an existing directory")
    return path


def _existing_file(value: str) -> str:
    if not Path(value).is_file():
        raise argparse.ArgumentTypeError(f"{value} is not an existing file")
    return value


def _int_at_least(minimum: int) -> Callable[[str], int]:
    def parse(value: str) -> int:
        try:
            number = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {value!r}") from None
        if number < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {number}")
        return number

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _positive_float(value: str) -> float:
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return number


def _name_list(choices: Callable[[], Sequence[str]], what: str) -> Callable[[str], tuple[str, ...]]:
    def parse(value: str) -> tuple[str, ...]:
        names = tuple(n.strip() for n in value.split(","))
        known = tuple(choices())
        if not value.strip() or any(not n for n in names):
            raise argparse.ArgumentTypeError(f"needs comma-separated {what} names, got {value!r}")
        unknown = [n for n in names if n not in known]
        if unknown:
            raise argparse.ArgumentTypeError(
                f"unknown {what} {', '.join(map(repr, unknown))}; expected {', '.join(known)}"
            )
        if len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(f"lists a {what} twice: {value!r}")
        return names

    return parse


def _controllers() -> tuple[str, ...]:
    from bayesmpc.case_studies.wwtp.closed_loop import CONTROLLERS

    return CONTROLLERS


def _add_cluster_arguments(p: argparse.ArgumentParser) -> None:
    """``--scheduler``, ``--workers`` and ``--quiet`` of the commands that run campaigns."""
    p.add_argument(
        "--scheduler",
        type=_scheduler,
        default=None,
        help="address of an existing Dask scheduler, e.g. tcp://host:8786 "
        "(default: start a LocalCluster)",
    )
    p.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=2,
        help="LocalCluster worker processes (default 2)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _stochastic_controllers() -> tuple[str, ...]:
    return tuple(c for c in _controllers() if c.startswith("smpc-"))


def _campaign_name(value: str) -> str:
    from bayesmpc.case_studies.wwtp.campaign.runner import check_campaign_name

    try:
        return check_campaign_name(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("name ")) from exc


def _scheduler(value: str) -> str:
    if "://" not in value or not value.split("://", 1)[1]:
        raise argparse.ArgumentTypeError(
            f"must be a scheduler address such as tcp://host:8786, got {value!r}"
        )
    return value


def _cmd_generate_data(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.config import load_config
    from bayesmpc.case_studies.wwtp.data import default_workers, generate_dataset, write_dataset
    from bayesmpc.rundir import run_lock

    cfg = load_config(args.config)
    data = cfg.data.replace(
        **{k: v for k, v in (("runs", args.runs), ("days", args.days)) if v is not None}
    )
    workers = args.workers if args.workers is not None else default_workers(data.runs)
    with run_lock(args.out, "generate-data"):
        table, summary = generate_dataset(
            cfg.wwtp, data, seed=args.seed, progress=not args.quiet, mpc=cfg.mpc, workers=workers
        )
        write_dataset(args.out, table, summary)
    print(
        f"wrote {summary['n_points']} transitions ({summary['n_train']} train, "
        f"{summary['n_test']} test) to {args.out}/dataset.csv in "
        f"{summary['generation_seconds']:.1f} s; median MPC solve "
        f"{summary['median_solve_ms']:.2f} ms, {summary['solver_failures']} failed solves"
    )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.config import load_config
    from bayesmpc.case_studies.wwtp.train import fit_models, save_models, training_arrays
    from bayesmpc.rundir import run_lock

    cfg = load_config(args.config)
    out = args.out or args.data
    kinds = args.model  # validated by the parser: known kinds, no duplicates
    with run_lock(out, "train", subdirs=kinds):
        X, Y = training_arrays(args.data)  # validates dataset.csv before anything is written
        fitted = [fit_models(args.data, kind, cfg.training, X=X, Y=Y) for kind in kinds]
        for bundle, summary in fitted:  # written only after every model is fitted
            kind = summary["model"]
            save_models(bundle, summary, out)
            for name, info in summary["outputs"].items():
                print(
                    f"{kind} {name}: {info.get('n_train', summary['n_train_points'])} points, "
                    f"fit {info['fit_seconds']:.2f} s"
                )
                if info.get("at_bounds"):
                    print(
                        f"  warning: {kind} {name} has hyperparameters on their optimizer "
                        f"bounds: {', '.join(info['at_bounds'])} (recorded in summary.json)",
                        file=sys.stderr,
                    )
            print(f"wrote {out}/{kind}/ (model files and summary.json)")
    return 0


def _cmd_closed_loop(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.calibration import apply_calibration
    from bayesmpc.case_studies.wwtp.closed_loop import compare_controllers
    from bayesmpc.case_studies.wwtp.config import load_config
    from bayesmpc.rundir import run_lock

    cfg = load_config(args.config)
    if not args.no_calibration:
        cfg, _ = apply_calibration(args.run, cfg)
    cl = cfg.closed_loop
    if args.days is not None:
        cl = cl.replace(days=args.days)
    if args.controllers:
        cl = cl.replace(controllers=args.controllers)
    with run_lock(args.run, "closed-loop", subdirs=("closed_loop", "figures")):
        results = compare_controllers(
            args.run, cfg.wwtp, cfg.mpc, cl, seed=args.seed, progress=not args.quiet
        )
    print(
        f"{'controller':16s} {'violations':>10s} {'max [mg/L]':>10s} {'median ms':>10s} "
        f"{'p90 ms':>8s} {'total s':>8s} {'fails':>5s}"
    )
    for name, r in results.items():
        print(
            f"{name:16s} {r['violations']:10d} {r['max_violation']:10.2f} "
            f"{r['median_step_ms']:10.2f} {r['p90_step_ms']:8.2f} {r['total_time_s']:8.2f} "
            f"{r['failures']:5d}"
        )
    print(f"wrote {args.run}/closed_loop.json, closed_loop/*.csv, figures/closed_loop.png")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.config import load_config
    from bayesmpc.case_studies.wwtp.evaluate import evaluate_run
    from bayesmpc.rundir import run_lock

    cfg = load_config(args.config)
    with run_lock(args.run, "evaluate", subdirs=("figures",)):
        metrics = evaluate_run(args.run, cfg, data_dir=args.data)
    print("test set, standardized units (NLL, calibration and coverage include noise):")
    print(
        f"{'model':10s} {'output':6s} {'RMSE':>8s} {'NLL':>8s} {'miscal.':>8s} "
        f"{'cov. 90%':>8s} {'n':>6s}"
    )
    for model in metrics["meta"]["models"]:
        for output, m in metrics[model].items():
            print(
                f"{model:10s} {output:6s} {m['rmse']:8.4f} {m['nll']:8.4f} "
                f"{m['miscalibration_area']:8.4f} {m['coverage_90']:8.3f} {m['n_test']:6d}"
            )
    print("open-loop step response vs the true plant [mg/L]:")
    print(f"{'system':18s} {'final dX':>9s} {'final dS':>9s} {'RMSE X':>8s} {'RMSE S':>8s}")

    def fmt(value: float | None, width: int) -> str:
        return f"{value:{width}.2f}" if value is not None else f"{'n/a':>{width}s}"

    for name, s in metrics["open_loop"]["systems"].items():
        if name != "plant":
            print(
                f"{name:18s} {fmt(s['X']['final_error'], 9)} {fmt(s['S']['final_error'], 9)} "
                f"{fmt(s['X']['rmse'], 8)} {fmt(s['S']['rmse'], 8)}"
            )
    steps = metrics["open_loop_steps"]
    level = steps["setup"]["band_level"]
    print(
        f"open-loop steps: X RMSE [mg/L] and coverage of the plant's X by the {level:.0%} band "
        "(without -> with caution); * = outside the data's steady-state F range"
    )
    for key, entry in steps["targets"].items():
        flag = "*" if entry["outside_data"] else " "
        parts = [f"nominal {fmt(entry['systems']['nominal']['X']['rmse'], 6)}"]
        for name, s in entry["systems"].items():
            if name != "nominal":
                x = s["X"]
                parts.append(
                    f"{name.split('+', 1)[1]} {fmt(x['rmse'], 6)} "
                    f"{x['coverage']:4.0%}->{x['coverage_caution']:4.0%}"
                )
        print(f"F = {key:4s}{flag} " + " | ".join(parts))
    if "leave_one_run_out" in metrics:
        loro = metrics["leave_one_run_out"]["standardized"]
        print("leave-one-run-out, standardized units (random split in brackets):")
        for model, per_output in loro.items():
            for output, m in per_output.items():
                r = metrics[model][output]
                print(
                    f"{model:10s} {output:6s} RMSE {m['rmse']:.4f} ({r['rmse']:.4f}) "
                    f"NLL {m['nll']:.4f} ({r['nll']:.4f}) miscal. {m['miscalibration_area']:.4f} "
                    f"({r['miscalibration_area']:.4f})"
                )
    print(
        f"wrote {args.run}/metrics.json, calibration.csv, open_loop.csv, open_loop_steps.csv "
        "and figures/"
    )
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.calibration import CALIBRATION_DIR, cli_main
    from bayesmpc.rundir import run_lock

    with run_lock(args.run, "calibrate", subdirs=(CALIBRATION_DIR,)):
        return int(cli_main(args) or 0)


def _cmd_campaign(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.campaign import cli_main
    from bayesmpc.rundir import run_lock

    with run_lock(args.run, "campaign", subdirs=(args.name,)):
        return int(cli_main(args) or 0)


def _cmd_refine(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.refine import REFINE_DIR, cli_main
    from bayesmpc.rundir import run_lock

    with run_lock(args.out, "refine", subdirs=(REFINE_DIR, *args.model)):
        return int(cli_main(args) or 0)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.config import load_config
    from bayesmpc.case_studies.wwtp.reproduce import reproduce

    results = reproduce(
        args.out,
        load_config(args.config),
        seed=args.seed,
        quick=args.quick,
        jobs=args.jobs,
        progress=not args.quiet,
        force=args.force,
        overlap=False if args.serial else None,
    )
    print(f"{'stage':16s} {'seconds':>8s}  this run")
    for name, s in results["stages"].items():
        print(f"{name:16s} {s['seconds']:8.1f}  {'cached' if s['cached'] else 'computed'}")
    print(f"wrote {args.out}/results.json, {args.out}/report.html and {args.out}/report.md")
    return 0


def _cmd_config_show(args: argparse.Namespace) -> int:
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig, load_config

    cfg = load_config(args.config)
    if args.docs:
        for name, default, doc in CaseStudyConfig.describe():
            print(f"# {name}: {doc} (default {default!r})")
        print()
    print(cfg.to_toml(), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="bayesmpc",
        description="Learning-supported stochastic MPC: the wastewater case study and tools.",
    )
    parser.add_argument("--version", action="version", version=f"bayesmpc {__version__}")
    debug_help = "print the traceback of an error (also BAYESMPC_DEBUG=1)"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, handler: Handler, help_: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(handler=handler)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        return p

    p = add(
        "generate-data",
        _cmd_generate_data,
        "Simulate the nominal-MPC closed loops and write the training data set.",
    )
    p.add_argument("--out", type=_out_dir, required=True, help="output directory")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (default 0)")
    p.add_argument("--runs", type=_int_at_least(1), default=None, help="number of runs (default 6)")
    p.add_argument("--days", type=_positive_float, default=None, help="days per run (default 70)")
    p.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=None,
        help="processes simulating the runs (default: one per CPU, at most one per run; "
        "the data are the same for any number)",
    )
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add(
        "train",
        _cmd_train,
        "Train one mismatch model per output (gp, sparse-gp or bnn) on the training split.",
    )
    p.add_argument(
        "--data", type=_existing_dir, required=True, help="data directory written by generate-data"
    )
    p.add_argument(
        "--model",
        type=_name_list(lambda: MODEL_KINDS, "model"),
        required=True,
        help="gp, sparse-gp or bnn (comma-separated for several)",
    )
    p.add_argument("--out", type=_out_dir, default=None, help="run directory (default: --data)")
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )

    p = add(
        "closed-loop",
        _cmd_closed_loop,
        "Compare nominal, hybrid and stochastic MPC in closed loop on the same realization.",
    )
    p.add_argument(
        "--run",
        type=_existing_dir,
        required=True,
        help="run directory with trained models (from train)",
    )
    p.add_argument(
        "--controllers",
        type=_name_list(_controllers, "controller"),
        default=None,
        help="comma-separated, default nominal,hybrid-gp,hybrid-bnn,smpc-gp,smpc-bnn",
    )
    p.add_argument(
        "--days", type=_positive_float, default=None, help="closed-loop length, d (default 50)"
    )
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="realization seed (default 0)")
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-calibration",
        action="store_true",
        help="ignore RUN/calibration.json (use mpc.backoff_multiplier)",
    )

    p = add(
        "evaluate",
        _cmd_evaluate,
        "Evaluate the trained models: test-set metrics, calibration, std heat maps and an "
        "open-loop step response.",
    )
    p.add_argument(
        "--run",
        type=_existing_dir,
        required=True,
        help="run directory with trained models (from train)",
    )
    p.add_argument(
        "--data",
        type=_existing_dir,
        default=None,
        help="data directory with dataset.csv (default: --run)",
    )
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )

    p = add(
        "campaign",
        _cmd_campaign,
        "Monte Carlo campaign on Dask: N closed loops per controller, violation rates with CIs.",
    )
    p.add_argument(
        "--run", type=_existing_dir, required=True, help="run directory with trained models"
    )
    p.add_argument(
        "--runs", type=_int_at_least(1), required=True, help="closed loops per controller"
    )
    p.add_argument(
        "--controllers",
        type=_name_list(_controllers, "controller"),
        default=None,
        help="comma-separated (default: the closed-loop settings' controllers)",
    )
    _add_cluster_arguments(p)
    p.add_argument(
        "--seed",
        type=_int_at_least(0),
        default=0,
        help="campaign seed (default 0); must differ from the calibration seed",
    )
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )
    p.add_argument(
        "--no-calibration",
        action="store_true",
        help="ignore RUN/calibration.json (use mpc.backoff_multiplier)",
    )
    p.add_argument(
        "--name",
        type=_campaign_name,
        default="campaign",
        help="summary RUN/NAME.json and folder RUN/NAME/ (default campaign); one per experiment",
    )

    p = add("calibrate", _cmd_calibrate, CALIBRATE_HELP)
    p.add_argument(
        "--run", type=_existing_dir, required=True, help="run directory with trained models"
    )
    p.add_argument(
        "--controllers",
        type=_name_list(_stochastic_controllers, "stochastic controller"),
        default=("smpc-gp", "smpc-bnn"),
        help="comma-separated stochastic MPCs (default smpc-gp,smpc-bnn)",
    )
    _add_cluster_arguments(p)
    p.add_argument(
        "--config",
        type=_existing_file,
        default=None,
        help="TOML file overriding the defaults ([calibration] sets seed, runs, grid, ...)",
    )

    p = add("refine", _cmd_refine, REFINE_HELP)
    p.add_argument(
        "--run",
        type=_existing_dir,
        required=True,
        help="run directory with the data set and the trained models to refine (only read)",
    )
    p.add_argument(
        "--out", type=_out_dir, required=True, help="new run directory for the refined models"
    )
    p.add_argument(
        "--model",
        type=_name_list(lambda: MODEL_KINDS, "model"),
        default=("gp", "bnn"),
        help="model kinds to refine, each by its own smpc-<kind> (default gp,bnn)",
    )
    _add_cluster_arguments(p)
    p.add_argument(
        "--config",
        type=_existing_file,
        default=None,
        help="TOML file overriding the defaults ([refine] rounds, runs, seed; [mpc] and "
        "[closed_loop] the controller design of the loops; [training] the refits)",
    )

    p = add(
        "reproduce",
        _cmd_reproduce,
        "Run the whole case study (data, training, evaluation, closed loop, computation-time "
        "study, report) into one directory; finished stages are cached and a rerun resumes.",
    )
    p.add_argument("--out", type=_out_dir, required=True, help="output directory")
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )
    p.add_argument(
        "--seed", type=_int_at_least(0), default=0, help="random seed of every stage (default 0)"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="shrink every stage (about 2 min); see QUICK_OVERRIDES in "
        "bayesmpc/case_studies/wwtp/reproduce.py",
    )
    p.add_argument(
        "--jobs",
        type=_int_at_least(1),
        default=1,
        help="worker processes of the computation-time study (default 1; more is faster "
        "but measures step times under load)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite files in --out that no reproduce run wrote (e.g. your own "
        "generate-data output); without it reproduce refuses and lists them",
    )
    p.add_argument(
        "--serial",
        action="store_true",
        help="run the stages one after another (default with 2 or more CPUs: train-sparse-gp "
        "beside the other trainings and evaluate beside closed-loop, in a second process)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    p = add("config", _cmd_config_show, "Show the effective configuration as TOML.")
    p.add_argument("action", choices=["show"], help="what to do (show)")
    p.add_argument(
        "--config", type=_existing_file, default=None, help="TOML file overriding the defaults"
    )
    p.add_argument("--docs", action="store_true", help="also list every setting with its doc")
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 2000 else text[:2000] + "…"


def exit_code_for(exc: BaseException) -> int:
    """The exit code of the ``bayesmpc`` command for an exception (``docs/reliability.md``)."""
    if isinstance(exc, BayesMPCError):
        return exc.exit_code
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    if isinstance(exc, FileNotFoundError | NotADirectoryError | IsADirectoryError):
        return EXIT_INPUT
    if isinstance(exc, OSError):  # permission denied, read-only file system, disk full
        return EXIT_FILESYSTEM
    if isinstance(exc, ValueError | TypeError):
        return EXIT_INPUT
    if isinstance(exc, OverflowError | FloatingPointError):  # in a model evaluation
        return EXIT_COMPUTATION
    return EXIT_INTERNAL


def temp_root() -> Path:
    """The one folder that holds the temporary files of bayesmpc commands.

    ``BAYESMPC_TMP`` if set, else ``$XDG_CACHE_HOME/bayesmpc/tmp`` (default
    ``~/.cache/bayesmpc/tmp``).
    """
    if os.environ.get("BAYESMPC_TMP"):
        return Path(os.environ["BAYESMPC_TMP"])
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "bayesmpc" / "tmp"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prune(root: Path) -> None:
    """Remove the folders of commands whose process has ended."""
    for entry in root.glob("run-*-*"):
        try:
            pid = int(entry.name.split("-")[1])
        except (IndexError, ValueError):
            continue
        if pid != os.getpid() and not _alive(pid):
            shutil.rmtree(entry, ignore_errors=True)


@contextlib.contextmanager
def _scoped_tempdir() -> Iterator[None]:
    """Point the command's temporary files (JIT build folders, the scratch space of local
    Dask workers) at ``temp_root()/run-<pid>-*``; folders of ended commands are removed.

    CasADi deletes its build products when the process exits; the next command removes
    the folder that is left.
    """
    try:
        root = temp_root()
        root.mkdir(parents=True, exist_ok=True)
        _prune(root)
        base = tempfile.mkdtemp(dir=root, prefix=f"run-{os.getpid()}-")
    except OSError:  # no usable cache folder: keep the system's temporary directory
        yield
        return
    saved_env, saved_dir = os.environ.get("TMPDIR"), tempfile.tempdir
    os.environ["TMPDIR"] = base
    tempfile.tempdir = base
    try:
        yield
    finally:
        tempfile.tempdir = saved_dir
        if saved_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = saved_env
        compile_module = sys.modules.get("bayesmpc.control.compile")
        jit_dir = getattr(compile_module, "_jit_directory", None)
        if jit_dir is not None and hasattr(jit_dir, "cache_clear"):
            jit_dir.cache_clear()  # the next command gets a fresh build folder
        with contextlib.suppress(OSError):
            os.rmdir(base)  # empty unless something still uses it


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bayesmpc`` command: one line on stderr and an exit code per error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not os.environ.get("MPLBACKEND"):  # figures go to files: no window, no display needed
        import matplotlib

        matplotlib.use("Agg")
    debug = bool(getattr(args, "debug", False)) or os.environ.get("BAYESMPC_DEBUG") == "1"
    prefix = f"bayesmpc {args.command}: error:"
    try:
        with _scoped_tempdir(), handling_signals():
            try:
                return int(args.handler(args))
            except Exception as exc:
                # a signal can surface as another error, e.g. a CVODES right-hand side
                # that failed with KeyboardInterrupt inside CasADi: it is still a Ctrl-C
                if requested_interrupt() is not None:
                    raise KeyboardInterrupt(requested_interrupt()) from exc
                raise
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(
            f"bayesmpc {args.command}: interrupted; finished work is kept, rerun the same "
            "command to resume",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except Exception as exc:  # the one place that turns errors into exit codes
        code = exit_code_for(exc)
        if debug:
            traceback.print_exc()
        if isinstance(exc, BayesMPCError | InputError):
            message = _one_line(exc)
        elif isinstance(exc, OSError) and exc.filename is not None:
            what = exc.strerror or type(exc).__name__
            message = f"{what}: {exc.filename}"
        elif isinstance(exc, OverflowError | FloatingPointError):
            message = f"numerical failure ({type(exc).__name__}: {_one_line(exc)})"
        elif code == EXIT_INTERNAL:
            message = f"internal error {type(exc).__name__}: {_one_line(exc)} (rerun with --debug)"
        else:
            message = _one_line(exc)
        print(f"{prefix} {message}", file=sys.stderr)
        return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
