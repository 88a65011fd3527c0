"""GP speed: subset fit time, and CasADi mean+variance evaluation time, exact vs sparse.

(a) Fit time of an ExactGP with hyperparameter optimization on the distance-threshold
    subset (threshold 0.2, standardized inputs) of a 2-D data set of 2,800 points.
(b) Median time per call of the CasADi mean+variance function of exact GPs on 100,
    350, 1,000 and 2,800 points and of a sparse GP (50 inducing points, 2,800
    points), called numerically on DM inputs: the SX Function from ``to_casadi``,
    an MX Function wrapping it (as an MX-based MPC calls it), and that MX wrapper
    expanded to SX. Ratios are against the sparse GP in the same run.

The data set is a stand-in (the case-study generator is not used): points
concentrated around a few clusters along curves in 2-D. Results go to
benchmarks/results/gp.json and gp.md. Run:

    python benchmarks/bench_gp.py [--quick] [--blas-threads N]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
DATA_NOTE = (
    "stand-in data set (not the case-study generator): 2,800 points in 2-D, "
    "70% around 3 clusters along each of 4 smooth curves (operating points), 30% "
    "spread along the curves (transitions); label = smooth function + 1% noise"
)
EVAL_NOTE = (
    "exact GPs for evaluation timing use FIXED hyperparameters (those of the subset "
    "fit, no optimization) on random subsets of the data; the sparse GP is fitted "
    "with optimization (hyperparameters and inducing inputs)"
)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="exact GPs of 100 and 350 points, shorter timings"
    )
    parser.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="BLAS threads for NumPy/SciPy (set before they load; default 1)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the data (default 0)")
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="case-study data directory (from generate-data): fit GP_X on its training "
        "split instead of the stand-in data",
    )
    parser.add_argument(
        "--output-dir", type=Path, default=RESULTS, help=f"where to write gp.json/gp.md ({RESULTS})"
    )
    return parser.parse_args()


def stand_in_data(n: int, seed: int) -> tuple[Any, Any]:
    """``n`` 2-D points clustered along 4 curves, and a smooth label with small noise."""
    import numpy as np

    rng = np.random.default_rng(seed)
    curves = [
        lambda t: np.column_stack([2000 + 1500 * t, 20 + 15 * np.sin(5 * t)]),
        lambda t: np.column_stack([2500 + 800 * np.cos(5 * t), 60 - 30 * t]),
        lambda t: np.column_stack([1500 + 2000 * t**2, 45 + 10 * np.sin(5 * t)]),
        lambda t: np.column_stack([3800 - 1200 * t, 10 + 40 * t * (1 - t)]),
    ]
    per_curve = np.full(len(curves), n // len(curves))
    per_curve[: n % len(curves)] += 1
    pts = []
    for curve, k in zip(curves, per_curve, strict=True):
        # 70 % around 3 clusters (operating points), 30 % spread along the curve
        centers = rng.uniform(0.05, 0.95, 3)
        t = np.clip(centers[rng.integers(0, 3, k)] + 0.06 * rng.standard_normal(k), 0, 1)
        moving = rng.random(k) < 0.3
        t[moving] = rng.random(int(moving.sum()))
        pts.append(curve(t) + rng.standard_normal((k, 2)) * [60.0, 2.0])
    X = np.vstack(pts)[rng.permutation(n)]
    f = np.sin(X[:, 0] / 500.0) * np.cos(X[:, 1] / 15.0) + 0.01 * X[:, 1]
    return X, f + 0.01 * np.std(f) * rng.standard_normal(n)


def median_call_seconds(fn: Any, arg: Any, budget_s: float, max_calls: int) -> tuple[float, int]:
    """Median wall time of ``fn(arg)`` over as many calls as fit in ``budget_s``."""
    fn(arg)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_calls and (len(times) < 5 or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        fn(arg)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), len(times)


def time_casadi(model: Any, budget_s: float, max_calls: int, x0: Any) -> dict[str, Any]:
    """Build and time the three CasADi call variants of ``model``."""
    import casadi as ca

    t0 = time.perf_counter()
    f = model.to_casadi()
    build = time.perf_counter() - t0
    x = ca.MX.sym("x", model.n_features)
    wrapper = ca.Function("wrapper", [x], f(x))
    t0 = time.perf_counter()
    expanded = wrapper.expand()
    expand_s = time.perf_counter() - t0
    out: dict[str, Any] = {
        "build_seconds": build,
        "expand_seconds": expand_s,
        "n_instructions": int(f.n_instructions()),
    }
    arg = ca.DM(x0)
    for name, fn in (("sx_call", f), ("mx_wrapper_call", wrapper), ("expanded_call", expanded)):
        med, calls = median_call_seconds(fn, arg, budget_s, max_calls)
        out[f"{name}_us"] = med * 1e6
        out[f"{name}_calls"] = calls
    return out


def markdown(result: dict[str, Any]) -> str:
    """A small Markdown report of ``result``."""
    a = result["subset_fit"]
    lines = [
        "# GP benchmark",
        "",
        f"{result['data']}.",
        "",
        f"(a) ExactGP on the distance subset (threshold {a['threshold']}): "
        f"{a['n_subset']} of {a['n_total']} points, fit {a['fit_seconds']:.2f} s "
        f"({a['n_restarts']} restarts, learned noise).",
        "",
        f"(b) CasADi mean+variance per call (median); {result['evaluation_note']}.",
        "",
        "| model | points | SX instr. | build s | SX call µs | MX wrapper µs | expanded µs "
        "| SX ratio vs sparse |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in result["evaluation"]:
        lines.append(
            f"| {row['model']} | {row['n_train']} | {row['n_instructions']} "
            f"| {row['build_seconds']:.2f} | {row['sx_call_us']:.1f} "
            f"| {row['mx_wrapper_call_us']:.1f} | {row['expanded_call_us']:.1f} "
            f"| {row['sx_ratio_vs_sparse']:.1f} |"
        )
    lines += [
        "",
        f"BLAS threads {result['blas_threads']}, load average before/after "
        f"{result['load_average_before']} / {result['load_average_after']}, "
        f"{result['machine']}.",
        "",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
    import casadi as ca
    import numpy as np

    from bayesmpc.learning.gp import ExactGP
    from bayesmpc.learning.sparse_gp import SparseGP

    load_before = [round(v, 2) for v in os.getloadavg()]
    threshold = 0.2
    if args.data is not None:
        from bayesmpc.case_studies.wwtp.train import training_arrays

        X, Y = training_arrays(args.data)
        y = Y[:, 0]
        note = f"case-study training split of {args.data} (GP_X, label d_X)"
    else:
        X, y = stand_in_data(2800, args.seed)
        note = DATA_NOTE
    n_total = X.shape[0]
    print(note)

    noise = 0.1 if args.data is not None else None  # the spec's fixed noise for GP_X
    subset_gp = ExactGP(
        subset_threshold=threshold, n_restarts=3, seed=args.seed, noise_variance=noise
    ).fit(X, y)
    subset_fit = {
        "n_total": n_total,
        "threshold": threshold,
        "n_subset": subset_gp.n_train,
        "fit_seconds": subset_gp.fit_seconds,
        "n_restarts": 3,
        "hyperparameters": {
            "lengthscales": subset_gp.lengthscales.tolist(),
            "signal_variance": subset_gp.signal_variance,
            "noise_variance_standardized": subset_gp.noise_variance_standardized,
        },
        "log_marginal_likelihood": subset_gp.log_marginal_likelihood,
    }
    print(
        f"(a) subset fit: {subset_gp.n_train} of {n_total} points kept at threshold "
        f"{threshold}, fit {subset_gp.fit_seconds:.2f} s"
    )

    # the largest size is "all the data": 2,800 stand-in points or the whole training split
    sizes = tuple(
        sorted({min(n, n_total) for n in ((100, 350) if args.quick else (100, 350, 1000, 2800))})
    )
    budget, max_calls = (0.5, 500) if args.quick else (3.0, 2000)
    x0 = X.mean(axis=0)
    rng = np.random.default_rng(args.seed + 1)

    sparse = SparseGP(n_inducing=50, n_restarts=0, seed=args.seed).fit(X, y)
    print(f"sparse GP (m=50, n={n_total}) fit {sparse.fit_seconds:.2f} s")
    rows = [
        {
            "model": "sparse (m=50)",
            "n_train": n_total,
            "fit_seconds": sparse.fit_seconds,
            **time_casadi(sparse, budget, max_calls, x0),
        }
    ]
    print(f"(b) {EVAL_NOTE}")
    for n in sizes:
        idx = np.sort(rng.choice(n_total, size=n, replace=False))
        model = ExactGP(
            optimize=False,
            noise_variance=subset_gp.noise_variance_standardized,
            initial_lengthscales=subset_gp.lengthscales,
            initial_signal_variance=subset_gp.signal_variance,
        ).fit(X[idx], y[idx])
        row = {
            "model": "exact",
            "n_train": n,
            "fit_seconds": model.fit_seconds,
            **time_casadi(model, budget, max_calls, x0),
        }
        rows.append(row)
        del model
    ref = rows[0]
    for row in rows:
        for key in ("sx_call", "mx_wrapper_call", "expanded_call"):
            row[f"{key.split('_call')[0]}_ratio_vs_sparse"] = row[f"{key}_us"] / ref[f"{key}_us"]
        print(
            f"  {row['model']:>14} n={row['n_train']:>5}: build {row['build_seconds']:6.2f} s, "
            f"SX {row['sx_call_us']:9.1f} µs, MX wrapper {row['mx_wrapper_call_us']:9.1f} µs, "
            f"expanded {row['expanded_call_us']:9.1f} µs, SX ratio vs sparse "
            f"{row['sx_ratio_vs_sparse']:6.1f}"
        )
    return {
        "benchmark": "gp",
        "quick": args.quick,
        "data": note,
        "evaluation_note": EVAL_NOTE,
        "subset_fit": subset_fit,
        "evaluation": rows,
        "blas_threads": args.blas_threads,
        "load_average_before": load_before,
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, NumPy {np.__version__}, CasADi {ca.__version__}",
    }


def main() -> None:
    args = parse_args()
    if args.blas_threads < 1:
        raise SystemExit("--blas-threads must be >= 1")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.blas_threads)
    from bayesmpc.io import atomic_write_text, write_json

    result = run(args)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    write_json(args.output_dir / "gp.json", result)
    atomic_write_text(args.output_dir / "gp.md", markdown(result))
    print(f"wrote {args.output_dir / 'gp.json'} and {args.output_dir / 'gp.md'}")


if __name__ == "__main__":
    main()
