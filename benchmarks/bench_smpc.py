"""Hybrid and stochastic MPC speed on the case study (N = 32, 400 steps).

Suite ``formulations`` prints and records (benchmarks/results/smpc.json) median and p90
step time and the total solver time of the closed loop for hybrid-* and smpc-* with the
BNN, the exact GP on the spec's subset, an exact GP of 350 points, and the sparse GP on
the full training set; both chance-constraint tightenings for the subset GP; ratios
against smpc-bnn from the same run.

Suite ``rti`` records (benchmarks/results/rti.json) IPOPT against the real-time
iteration with each QP solver, for smpc-gp and smpc-bnn on the default settings (JIT
on): median, p90 and p99 step time (wall clock, and the process's CPU time, which other
load on a shared machine inflates less), failed steps, IPOPT fallbacks, and the closed-loop
cost with its ratio to IPOPT's on the same realization (``--runs`` realizations), plus
a breakdown of one step of IPOPT and of the first RTI solver listed (forecast, learned terms,
covariance rollout, input back-offs, bounds, the solver's compiled iterations — QP data, QP, checks — and its
Python, the rest of the step). Run:

    python benchmarks/bench_smpc.py --run DIR                # both suites
    python benchmarks/bench_smpc.py --run DIR --suite rti --runs 5
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from bayesmpc import MPCSettings
from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
from bayesmpc.case_studies.wwtp.closed_loop import (
    ClosedLoopSettings,
    build_controller,
    load_models,
    run_episode,
)
from bayesmpc.case_studies.wwtp.plant import WWTPSettings
from bayesmpc.case_studies.wwtp.train import TrainingSettings, make_regressor, training_arrays
from bayesmpc.io import write_json
from bayesmpc.learning.multi_output import IndependentOutputs

RESULTS = Path(__file__).resolve().parent / "results"


def case_mpc(**solver) -> MPCSettings:
    """The case study's MPC with some of its solver settings changed (``name``, ``jit``)."""
    return MPC_SETTINGS.replace(solver=MPC_SETTINGS.solver.replace(**solver))


def exact_gp_of_size(run: Path, n: int, seed: int = 0) -> IndependentOutputs:
    """Exact GPs (hyperparameters optimized) on a seeded random subset of n training points."""
    X, Y = training_arrays(run)
    idx = np.random.default_rng(seed).choice(len(X), size=n, replace=False)
    s = TrainingSettings(gp=TrainingSettings().gp.replace(subset_threshold=1e-9, n_restarts=1))
    models = [make_regressor("gp", j, s).fit(X[idx], Y[idx, j]) for j in range(2)]
    return IndependentOutputs(models, ("X", "S"))


RTI_SOLVERS = ("ipopt", "rti-hpipm", "rti-piqp", "rti-osqp", "rti-daqp", "rti-qpoases", "rti-qrqp")


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    return {
        "median_step_ms": float(np.median(ms)),
        "p90_step_ms": float(np.percentile(ms, 90)),
        "p99_step_ms": float(np.percentile(ms, 99)),
        "max_step_ms": float(np.max(ms)),
    }


class _Timed:
    """Wraps a callable and records the wall time of each call; every other attribute
    (``stats``, ``reset``, …) is the wrapped object's."""

    def __init__(self, fn, times: list) -> None:
        self.fn, self.times = fn, times

    def __call__(self, *args, **kwargs):
        tic = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.times.append(time.perf_counter() - tic)
        return out

    def __getattr__(self, name: str):
        return getattr(self.fn, name)


def _profile_step(controller, name, wwtp, cl) -> dict[str, float]:
    """Median ms per step of each part of one MPC step (a second closed loop, instrumented)."""
    keys = ("forecast", "plan_terms", "rollout", "input_backoffs", "bounds", "step")
    parts: dict[str, list] = {k: [] for k in keys}
    controller._stage_parameters = _Timed(controller._stage_parameters, parts["forecast"])
    controller._plan_terms = _Timed(controller._plan_terms, parts["plan_terms"])
    prop = controller.ocp.propagation
    if prop is not None:  # a frozen dataclass: the instance attribute shadows the method
        object.__setattr__(
            prop, "rollout_from_terms", _Timed(prop.rollout_from_terms, parts["rollout"])
        )
    controller._tighten_inputs = _Timed(controller._tighten_inputs, parts["input_backoffs"])
    controller._constraint_bounds = _Timed(controller._constraint_bounds, parts["bounds"])
    controller.make_step = _Timed(controller.make_step, parts["step"])
    solver = controller._solver
    primary = getattr(solver, "primary", None)
    if primary is not None:
        parts["compiled_iterations"], parts["solver_call"] = [], []
        primary._eval = _Timed(primary._eval, parts["compiled_iterations"])
        solver.primary = _Timed(primary, parts["solver_call"])
    _, s = run_episode(controller, name, wwtp, cl, seed=0, run=0)
    if prop is not None:
        object.__delattr__(prop, "rollout_from_terms")
    n = s["n_steps"]
    out = {f"{k}_ms_per_step": float(np.sum(v) * 1e3 / n) for k, v in parts.items()}
    out["step_median_ms"] = float(np.median(parts["step"]) * 1e3)
    inner = sum(out[f"{k}_ms_per_step"] for k in keys if k != "step")
    inner += out.get("solver_call_ms_per_step", 0.0)
    out["rest_ms_per_step"] = out["step_ms_per_step"] - inner
    if primary is not None:  # the RTI's Python around its compiled iterations
        out["solver_python_ms_per_step"] = (
            out["solver_call_ms_per_step"] - out["compiled_iterations_ms_per_step"]
        )
    return out


class _Tally:
    """One controller on one solver, its make_step counted: CPU time, fallbacks (and
    why), iterations; and per closed loop its step times, cost and failures."""

    def __init__(self, controller, build_s: float) -> None:
        self.controller, self.build_s = controller, build_s
        self.cpu: list[float] = []
        self.fallbacks: list[bool] = []
        self.iters: list[int] = []
        self.reasons: dict[str, int] = {}
        self.ms: list[np.ndarray] = []
        self.costs: list[float] = []
        self.ratios: list[float] = []
        self.failures = self.violations = 0
        self._step = controller.make_step
        controller.make_step = self._counted

    def _counted(self, x, p, t=0.0):
        c = self.controller
        tic = time.process_time()
        u = self._step(x, p, t)
        self.cpu.append(time.process_time() - tic)
        self.fallbacks.append(c.stats.solver_fallback)
        self.iters.append(c.stats.iterations)
        if c.stats.solver_fallback:
            reason = str(c._solver.stats().get("primary_status", ""))
            reason = reason.split(" (")[0].rstrip("0123456789.e-+ ")
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
        return u


def rti_suite(
    run: Path,
    days: float,
    runs: int,
    solvers: tuple[str, ...],
    out: Path | None = None,
    profile: bool = True,
) -> None:
    """IPOPT against the real-time iteration (see the module doc); writes rti.json.

    The closed loops are interleaved: realization r runs on every solver before r + 1,
    so that a slow phase of a shared machine falls on all solvers alike.
    """
    wwtp = WWTPSettings()
    models = load_models(run)
    cl = ClosedLoopSettings(days=days)
    rows = []
    profiles = {}
    for name in ("smpc-gp", "smpc-bnn"):
        tallies: dict[str, _Tally] = {}
        for solver in solvers:
            tic = time.perf_counter()
            controller = build_controller(name, models, wwtp, case_mpc(name=solver), cl)
            tallies[solver] = _Tally(controller, time.perf_counter() - tic)
        for r in range(runs):
            ref_cost = None
            for solver, tally in tallies.items():
                traj, s = run_episode(tally.controller, name, wwtp, cl, seed=0, run=r)
                tally.ms.append(traj.solve_time_s * 1e3)
                tally.costs.append(s["cost"])
                if solver == "ipopt":
                    ref_cost = s["cost"]
                if ref_cost is not None:
                    tally.ratios.append(s["cost"] / ref_cost)
                tally.failures += s["failures"]
                tally.violations += s["violations"]
        for solver, tally in tallies.items():
            ms_all = np.concatenate(tally.ms)
            ratios = tally.ratios
            row = {
                "controller": name,
                "solver": solver,
                "jit": MPC_SETTINGS.solver.jit,
                "runs": runs,
                "steps": int(ms_all.size),
                "build_s": tally.build_s,
                **_percentiles(ms_all),
                **{f"cpu_{k}": v for k, v in _percentiles(np.array(tally.cpu) * 1e3).items()},
                "failures": tally.failures,
                "fallbacks": int(np.sum(tally.fallbacks)),
                "fallbacks_after_first_step": int(
                    sum(np.sum(f[1:]) for f in np.array_split(np.array(tally.fallbacks), runs))
                ),
                "fallback_reasons": tally.reasons,
                "iterations_mean": float(np.mean(tally.iters)),
                "violations": tally.violations,
                "cost_run0": tally.costs[0],
                "cost_ratio_vs_ipopt_mean": float(np.mean(ratios)) if ratios else None,
                "cost_ratio_vs_ipopt_max": float(np.max(ratios)) if ratios else None,
            }
            rows.append(row)
            print(
                f"{name:9s} {solver:12s} median {row['median_step_ms']:6.2f} p90 "
                f"{row['p90_step_ms']:6.2f} p99 {row['p99_step_ms']:6.2f} ms (CPU median "
                f"{row['cpu_median_step_ms']:6.2f} p99 {row['cpu_p99_step_ms']:6.2f}) fails "
                f"{tally.failures} fallbacks {row['fallbacks']} (after step 0: "
                f"{row['fallbacks_after_first_step']}) cost ratio "
                f"{row['cost_ratio_vs_ipopt_mean'] or float('nan'):.5f} (max "
                f"{row['cost_ratio_vs_ipopt_max'] or float('nan'):.5f}) build "
                f"{tally.build_s:4.1f} s",
                flush=True,
            )
            if profile and (solver in ("ipopt", "rti") or solver in solvers[1:2]) and runs == 1:
                profiles[f"{name}/{solver}"] = _profile_step(
                    build_controller(name, models, wwtp, case_mpc(name=solver), cl),
                    name,
                    wwtp,
                    cl,
                )
                print(
                    "  profile (ms per step):",
                    {k: round(v, 3) for k, v in profiles[f"{name}/{solver}"].items()},
                    flush=True,
                )
    write_json(
        out or RESULTS / "rti.json",
        {
            "machine": platform.machine(),
            "days": days,
            "horizon": MPC_SETTINGS.horizon,
            "runs": runs,
            "interleaved": True,
            "load_average_1min_at_end": os.getloadavg()[0],
            "rows": rows,
            "profile": profiles,
        },
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument("--steps-days", type=float, default=50.0, help="closed-loop length, d")
    parser.add_argument(
        "--suite", choices=("all", "formulations", "rti"), default="all", help="what to run"
    )
    parser.add_argument("--runs", type=int, default=1, help="realizations in the rti suite")
    parser.add_argument(
        "--solvers",
        default=",".join(RTI_SOLVERS),
        help="solvers of the rti suite, comma-separated (ipopt first: the cost reference)",
    )
    parser.add_argument("--out", type=Path, default=None, help="rti suite's JSON file")
    parser.add_argument("--no-profile", action="store_true", help="rti suite: skip profiles")
    args = parser.parse_args()
    if args.suite in ("all", "rti"):
        solvers = tuple(args.solvers.split(","))
        rti_suite(args.run, args.steps_days, args.runs, solvers, args.out, not args.no_profile)
    if args.suite in ("all", "formulations"):
        formulations_suite(args.run, args.steps_days)


def formulations_suite(run: Path, days: float) -> None:
    """The formulations and models of the module doc; writes smpc.json."""
    wwtp = WWTPSettings()
    models = load_models(run)
    gp350 = {"gp": exact_gp_of_size(run, 350)}
    base = {"tightening": "zero-order", "learned_mean": "linearized", "jit": False}
    cases = [
        ("hybrid-bnn", "bnn", models, base),
        ("smpc-bnn", "bnn", models, base),
        ("smpc-bnn", "bnn", models, {**base, "jit": True}),
        ("smpc-bnn", "bnn", models, {**base, "learned_mean": "exact"}),
        ("hybrid-gp", "gp subset", models, base),
        ("smpc-gp", "gp subset", models, base),
        ("smpc-gp", "gp subset", models, {**base, "learned_mean": "exact"}),
        ("smpc-gp", "gp subset", models, {**base, "learned_mean": "exact", "tightening": "full"}),
        ("smpc-gp", "gp 350", gp350, base),
        ("smpc-gp", "gp 350", gp350, {**base, "learned_mean": "exact"}),
        ("hybrid-sparse-gp", "sparse gp full data", models, base),
        ("smpc-sparse-gp", "sparse gp full data", models, base),
    ]
    rows = []
    for name, label, mdl, opts in cases:
        cl = ClosedLoopSettings(days=days)
        ocp_opts = {k: v for k, v in opts.items() if k != "jit"}
        mpc = case_mpc(jit=opts["jit"]).replace(**ocp_opts)
        tic = time.perf_counter()
        controller = build_controller(name, mdl, wwtp, mpc, cl)
        build_s = time.perf_counter() - tic
        _, s = run_episode(controller, name, wwtp, cl, seed=0, run=0)
        kind = name.split("-", 1)[1]
        n_points = sum(getattr(m, "n_train", 0) for m in mdl[kind].models)
        row = {
            "controller": name,
            "model": label,
            **opts,
            "gp_points_per_output": n_points // 2 if "gp" in kind else None,
            "build_s": build_s,
            **{
                k: s[k]
                for k in (
                    "median_step_ms",
                    "p90_step_ms",
                    "total_time_s",
                    "failures",
                    "violations",
                    "cost",
                )
            },
        }
        rows.append(row)
        print(
            f"{name:16s} {label:20s} {opts['learned_mean']:10s} {opts['tightening']:10s} "
            f"jit={int(opts['jit'])} median {row['median_step_ms']:6.2f} ms p90 "
            f"{row['p90_step_ms']:6.2f} ms total {row['total_time_s']:5.2f} s "
            f"build {build_s:4.1f} s fails {row['failures']} viol {row['violations']} "
            f"cost {row['cost']:.4g}",
            flush=True,
        )
    ref = rows[1]["median_step_ms"]  # smpc-bnn, default formulation
    for r in rows:
        r["median_ratio_vs_smpc_bnn"] = r["median_step_ms"] / ref
    print(
        "median step time relative to smpc-bnn: "
        + ", ".join(
            f"{r['controller']}[{r['model']},{r['learned_mean']},{r['tightening']},jit={int(r['jit'])}] "
            f"{r['median_ratio_vs_smpc_bnn']:.2f}x"
            for r in rows
        )
    )
    write_json(
        RESULTS / "smpc.json",
        {
            "machine": platform.machine(),
            "rows": rows,
            "days": days,
            "horizon": MPC_SETTINGS.horizon,
        },
    )


if __name__ == "__main__":
    main()
