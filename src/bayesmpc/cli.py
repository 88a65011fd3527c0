"""The ``bayesmpc`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from bayesmpc import __version__

Handler = Callable[[argparse.Namespace], int]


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


def _cmd_generate_data(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.config import load_config
    from bayesmpc.experiments.data import generate_dataset, write_dataset

    cfg = load_config(args.config)
    data = cfg.data.replace(
        **{k: v for k, v in (("runs", args.runs), ("days", args.days)) if v is not None}
    )
    table, summary = generate_dataset(cfg.wwtp, data, seed=args.seed, progress=not args.quiet)
    write_dataset(args.out, table, summary)
    print(
        f"wrote {summary['n_points']} transitions ({summary['n_train']} train, "
        f"{summary['n_test']} test) to {args.out}/dataset.csv in "
        f"{summary['generation_seconds']:.1f} s; median MPC solve "
        f"{summary['median_solve_ms']:.2f} ms, {summary['solver_failures']} failed solves"
    )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.config import load_config
    from bayesmpc.experiments.train import train_models

    cfg = load_config(args.config)
    out = args.out or args.data
    for kind in args.model.split(","):
        _, summary = train_models(args.data, kind, out, cfg.training)
        for name, info in summary["outputs"].items():
            print(
                f"{kind} {name}: {info.get('n_train', summary['n_train_points'])} points, "
                f"fit {info['fit_seconds']:.2f} s"
            )
        print(f"wrote {out}/{kind}/ (model files and summary.json)")
    return 0


def _cmd_closed_loop(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.closed_loop import compare_controllers
    from bayesmpc.experiments.config import load_config

    cfg = load_config(args.config)
    cl = cfg.closed_loop
    if args.days is not None:
        cl = cl.replace(days=args.days)
    if args.controllers:
        cl = cl.replace(controllers=tuple(args.controllers.split(",")))
    results = compare_controllers(args.run, cfg.wwtp, cl, seed=args.seed, progress=not args.quiet)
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
    from bayesmpc.experiments.config import load_config
    from bayesmpc.experiments.evaluate import evaluate_run

    cfg = load_config(args.config)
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


def _cmd_campaign(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.campaign import cli_main

    return int(cli_main(args) or 0)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.config import load_config
    from bayesmpc.experiments.reproduce import ReproduceLockedError, reproduce

    try:
        results = reproduce(
            args.out,
            load_config(args.config),
            seed=args.seed,
            quick=args.quick,
            jobs=args.jobs,
            progress=not args.quiet,
        )
    except ReproduceLockedError as exc:
        print(f"bayesmpc reproduce: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'stage':16s} {'seconds':>8s}  this run")
    for name, s in results["stages"].items():
        print(f"{name:16s} {s['seconds']:8.1f}  {'cached' if s['cached'] else 'computed'}")
    print(f"wrote {args.out}/results.json, {args.out}/report.html and {args.out}/report.md")
    return 0


def _cmd_config_show(args: argparse.Namespace) -> int:
    from bayesmpc.experiments.config import CaseStudyConfig, load_config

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
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, handler: Handler, help_: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(handler=handler)
        return p

    p = add(
        "generate-data",
        _cmd_generate_data,
        "Simulate the nominal-MPC closed loops and write the training data set.",
    )
    p.add_argument("--out", type=_out_dir, required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--runs", type=int, default=None, help="number of runs (default 6)")
    p.add_argument("--days", type=float, default=None, help="days per run (default 70)")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")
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
        "--model", required=True, help="gp, sparse-gp or bnn (comma-separated for several)"
    )
    p.add_argument("--out", type=_out_dir, default=None, help="run directory (default: --data)")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")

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
        default=None,
        help="comma-separated, default nominal,hybrid-gp,hybrid-bnn,smpc-gp,smpc-bnn",
    )
    p.add_argument("--days", type=float, default=None, help="closed-loop length, d (default 50)")
    p.add_argument("--seed", type=int, default=0, help="realization seed (default 0)")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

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
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")

    p = add(
        "campaign",
        _cmd_campaign,
        "Monte Carlo campaign on Dask: N closed loops per controller, violation rates with CIs.",
    )
    p.add_argument(
        "--run", type=_existing_dir, required=True, help="run directory with trained models"
    )
    p.add_argument("--runs", type=int, required=True, help="closed loops per controller")
    p.add_argument(
        "--controllers",
        default=None,
        help="comma-separated (default: the closed-loop settings' controllers)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        help="address of an existing Dask scheduler, e.g. tcp://host:8786 "
        "(default: start a LocalCluster)",
    )
    p.add_argument(
        "--workers", type=int, default=2, help="LocalCluster worker processes (default 2)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")

    p = add(
        "reproduce",
        _cmd_reproduce,
        "Run the whole case study (data, training, evaluation, closed loop, computation-time "
        "study, report) into one directory; finished stages are cached and a rerun resumes.",
    )
    p.add_argument("--out", type=_out_dir, required=True, help="output directory")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")
    p.add_argument("--seed", type=int, default=0, help="random seed of every stage (default 0)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="shrink every stage (about 2 min); see QUICK_OVERRIDES in experiments/reproduce.py",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="worker processes of the computation-time study (default 1; more is faster "
        "but measures step times under load)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    p = add("config", _cmd_config_show, "Show the effective configuration as TOML.")
    p.add_argument("action", choices=["show"], help="what to do (show)")
    p.add_argument("--config", default=None, help="TOML file overriding the defaults")
    p.add_argument("--docs", action="store_true", help="also list every setting with its doc")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bayesmpc`` command."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except (ValueError, FileNotFoundError, NotADirectoryError, TypeError) as exc:
        print(f"bayesmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
