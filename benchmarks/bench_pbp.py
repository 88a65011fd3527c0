#!/usr/bin/env python
"""Benchmarks of the PBP Bayesian neural network (:class:`bayesmpc.learning.pbp.PBPNetwork`).

(a) Case-study training time per output: 2 inputs, one hidden layer of 50 ReLU units,
    10 epochs, 2,240 points of a smooth 2-D toy model mismatch (a stand-in for the
    case study's data), noise hyperpriors Gamma(40, 40) and Gamma(6, 6).

(b) UCI regression with the standard PBP protocol: the given train/test splits (all of
    them unless ``--splits``), one hidden layer of 50 units for every data set, 40
    epochs, Gamma(6, 6) priors, features and target standardized on each training
    split. Reported: mean and standard error over splits of the test RMSE and of the
    test log-likelihood (mean Gaussian log density with the predictive mean and the
    variance including noise), both in original units. Results are written after
    every data set to ``<out-dir>/uci_pbp.json`` and ``uci_pbp.md``; a rerun skips the
    data sets already there unless ``--force``.

Run ``python benchmarks/bench_pbp.py --help`` for the options.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from bayesmpc.io import atomic_write_text, read_json, write_json
from bayesmpc.learning import pbp
from bayesmpc.learning.pbp import PBPNetwork

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "uci"
DEFAULT_OUT = REPO / "benchmarks" / "results"
DATASETS = (
    "bostonHousing",
    "concrete",
    "energy",
    "kin8nm",
    "power-plant",
    "wine-quality-red",
    "yacht",
)
#: PBP results of Hernández-Lobato & Adams (2015), as (rmse, se, loglik, se), two
#: decimals, as recalled: not re-checked against the paper (no offline copy).
PUBLISHED = {
    "bostonHousing": (3.01, 0.18, -2.57, 0.09),
    "concrete": (5.67, 0.09, -3.16, 0.02),
    "energy": (1.80, 0.05, -2.04, 0.02),
    "kin8nm": (0.10, 0.00, 0.90, 0.01),
    "power-plant": (4.12, 0.03, -2.84, 0.01),
    "wine-quality-red": (0.64, 0.01, -0.97, 0.01),
    "yacht": (1.02, 0.05, -1.63, 0.02),
}


# -- (a) case study ----------------------------------------------------------------------
def toy_mismatch(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Stand-in for the case study: a smooth 2-D model mismatch with two outputs.

    Inputs: an angle-like state in [-1.5, 1.5] rad and a rate-like state in [-2, 2]
    rad/s. Outputs: unmodelled friction/coupling terms (~0.1 rad/s^2) with 2% noise.
    """
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-2.0, 2.0, n)])
    d1 = 0.08 * np.sin(2.0 * X[:, 0]) * np.tanh(X[:, 1]) - 0.03 * X[:, 1]
    d2 = 0.05 * np.cos(X[:, 0]) * X[:, 1] ** 2 / 4.0 + 0.02 * X[:, 0]
    Y = np.column_stack([d1, d2])
    return X, Y + 0.002 * rng.standard_normal(Y.shape)


def case_study(epochs: int = 10, n: int = 2240) -> list[dict[str, Any]]:
    """Train one network per output and noise hyperprior; returns timing rows."""
    X, Y = toy_mismatch(n, seed=0)
    Xt, Yt = toy_mismatch(2000, seed=1)
    rows = []
    for shape, rate in ((40.0, 40.0), (6.0, 6.0)):
        for j in range(Y.shape[1]):
            model = PBPNetwork(
                hidden=(50,),
                n_epochs=epochs,
                prior_noise_shape=shape,
                prior_noise_rate=rate,
                seed=j,
            ).fit(X, Y[:, j])
            mean, _ = model.predict(Xt)
            rows.append(
                {
                    "noise_prior": [shape, rate],
                    "output": j,
                    "fit_seconds": model.fit_seconds,
                    "test_rmse": float(np.sqrt(np.mean((mean - Yt[:, j]) ** 2))),
                    "target_sd": float(Yt[:, j].std()),
                }
            )
    return rows


# -- (b) UCI -----------------------------------------------------------------------------
def _read_int_list(path: Path) -> np.ndarray:
    return np.atleast_1d(np.loadtxt(path, dtype=np.int64))


def load_uci(folder: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """Features, target and the number of splits of one UCI data set folder."""
    for name in ("data.txt", "index_features.txt", "index_target.txt", "n_splits.txt"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"missing {folder / name}")
    data = np.loadtxt(folder / "data.txt")
    features = _read_int_list(folder / "index_features.txt")
    target = int(_read_int_list(folder / "index_target.txt")[0])
    n_splits = int(_read_int_list(folder / "n_splits.txt")[0])
    return data[:, features], data[:, target], n_splits


def gaussian_loglik(y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> float:
    """Mean Gaussian log density (nats) of ``y`` under N(mean, var)."""
    return float(np.mean(-0.5 * np.log(2 * math.pi * var) - 0.5 * (y - mean) ** 2 / var))


def run_split(
    X: np.ndarray,
    y: np.ndarray,
    train: np.ndarray,
    test: np.ndarray,
    epochs: int,
    seed: int,
    jit: bool = False,
) -> dict[str, float]:
    """Fit on one split (PBP's update compiled to C if ``jit``) and score the test part."""
    Xtr = X[train]
    keep = Xtr.std(axis=0) > 0  # a constant training column carries no information
    model = PBPNetwork(hidden=(50,), n_epochs=epochs, seed=seed, jit=jit).fit(
        Xtr[:, keep], y[train]
    )
    mean, var = model.predict(X[test][:, keep], include_noise=True)
    return {
        "rmse": float(np.sqrt(np.mean((mean - y[test]) ** 2))),
        "loglik": gaussian_loglik(y[test], mean, var),
        "train_seconds": model.fit_seconds,
        "dropped_columns": int((~keep).sum()),
    }


def _mean_se(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values)
    se = float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else math.nan
    return float(a.mean()), se


def run_dataset(
    folder: Path, epochs: int, max_splits: int | None, jit: bool = False
) -> dict[str, Any]:
    """All (or the first ``max_splits``) splits of one data set, aggregated."""
    X, y, n_splits = load_uci(folder)
    if max_splits is not None:
        n_splits = min(n_splits, max_splits)
    pbp.kernels(int(X.shape[1]), (50,), jit)  # build (and compile, with JIT) outside the timing
    rows = []
    for i in tqdm(range(n_splits), desc=folder.name, unit="split", file=sys.stdout):
        train = _read_int_list(folder / f"index_train_{i}.txt")
        test = _read_int_list(folder / f"index_test_{i}.txt")
        rows.append(run_split(X, y, train, test, epochs, seed=i, jit=jit))
    rmse, rmse_se = _mean_se([r["rmse"] for r in rows])
    ll, ll_se = _mean_se([r["loglik"] for r in rows])
    return {
        "rmse": rmse,
        "rmse_se": rmse_se,
        "loglik": ll,
        "loglik_se": ll_se,
        "n_splits": n_splits,
        "train_seconds": float(np.mean([r["train_seconds"] for r in rows])),
    }


def _fmt(x: float, se: float, digits: int) -> str:
    se_text = "n/a" if not math.isfinite(se) else f"{se:.{digits}f}"
    return f"{x:.{digits}f} ± {se_text}"


def markdown(results: dict[str, dict[str, Any]], epochs: int) -> str:
    """The Markdown table of ``results`` with the published PBP numbers."""
    lines = [
        "# PBP on the UCI regression benchmarks",
        "",
        f"bayesmpc `PBPNetwork`: one hidden layer of 50 ReLU units, {epochs} epochs, "
        "Gamma(6, 6) priors, standardization on each training split. Mean ± standard "
        "error over splits; RMSE and test log-likelihood (nats, predictive variance "
        "including noise) in original units. `s/split`: mean training time per split.",
        "",
        "| data set | splits | RMSE | log-lik | s/split | published RMSE | published log-lik |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in sorted(results):
        r = results[name]
        digits = 3 if abs(r["rmse"]) < 1 else 2
        pub = PUBLISHED.get(name)
        pub_rmse = _fmt(pub[0], pub[1], 2) if pub else ""
        pub_ll = _fmt(pub[2], pub[3], 2) if pub else ""
        lines.append(
            f"| {name} | {r['n_splits']} | {_fmt(r['rmse'], r['rmse_se'], digits)} | "
            f"{_fmt(r['loglik'], r['loglik_se'], 3)} | {r['train_seconds']:.1f} | "
            f"{pub_rmse} | {pub_ll} |"
        )
    lines += [
        "",
        "Published: Hernández-Lobato & Adams (2015), PBP column, as recalled (two decimals);",
        "not re-checked against the paper's PDF, which was not available offline.",
        "",
    ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", nargs="+", default=list(DATASETS), help="UCI data set names")
    p.add_argument("--splits", type=int, default=None, help="use only the first N splits")
    p.add_argument("--epochs", type=int, default=40, help="epochs for UCI (default 40)")
    p.add_argument("--data-dir", type=Path, default=DEFAULT_DATA, help="UCI data root")
    p.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help="where results go")
    p.add_argument("--force", action="store_true", help="rerun data sets already in the file")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: 2 splits and 5 epochs (unless given), results to uci_pbp_quick.*",
    )
    p.add_argument("--no-jit", action="store_true", help="do not compile the UCI kernels")
    p.add_argument("--skip-case-study", action="store_true")
    p.add_argument("--skip-uci", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.splits = 2 if args.splits is None else args.splits
        if "--epochs" not in (argv if argv is not None else sys.argv[1:]):
            args.epochs = 5
    if args.epochs < 1 or (args.splits is not None and args.splits < 1):
        p.error("--epochs and --splits must be >= 1")
    unknown = sorted(set(args.datasets) - set(DATASETS))
    if unknown and not all((args.data_dir / u).is_dir() for u in unknown):
        p.error(f"unknown data sets {unknown}; known: {', '.join(DATASETS)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not args.skip_case_study:
        print("(a) case-study stand-in: 2 inputs, (50,), 10 epochs, 2240 points", flush=True)
        for row in case_study():
            print(
                f"  noise prior Gamma{tuple(row['noise_prior'])} output {row['output']}: "
                f"{row['fit_seconds']:.2f} s, test RMSE {row['test_rmse']:.4f} "
                f"(target sd {row['target_sd']:.4f})",
                flush=True,
            )
    if args.skip_uci:
        return 0
    stem = "uci_pbp_quick" if args.quick else "uci_pbp"
    json_path = args.out_dir / f"{stem}.json"
    md_path = args.out_dir / f"{stem}.md"
    results: dict[str, dict[str, Any]] = read_json(json_path) if json_path.is_file() else {}
    for name in args.datasets:
        if name in results and not args.force:
            print(f"{name}: already in {json_path}, skipped (use --force)", flush=True)
            continue
        t0 = time.perf_counter()
        results[name] = run_dataset(
            args.data_dir / name, args.epochs, args.splits, jit=not args.no_jit
        )
        r = results[name]
        print(
            f"{name}: RMSE {_fmt(r['rmse'], r['rmse_se'], 4)}, "
            f"log-lik {_fmt(r['loglik'], r['loglik_se'], 4)}, {r['n_splits']} splits, "
            f"{time.perf_counter() - t0:.0f} s total",
            flush=True,
        )
        write_json(json_path, results)
        atomic_write_text(md_path, markdown(results, args.epochs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
