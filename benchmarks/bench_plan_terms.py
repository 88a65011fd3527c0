"""Time of the per-step learned terms along the plan, by how they are evaluated.

For each trained model kind of ``--run`` and the MPC design of ``--config`` (default: the
case study's), times the plan terms (learned mean, its Jacobian and variance, the
features, the closed-loop and parameter Jacobians, at every stage of the horizon, coarse
stages included) of the stochastic MPC's propagation, JIT on, in three forms:

- ``sx-ad``: the learned model's SX expression inlined in a mapped, compiled stage, its
  Jacobian by CasADi's differentiation (the only form before this benchmark);
- ``sx-gradient``: the same with the Jacobian from ``mismatch_gradient`` (the BNN's
  closed-form derivatives of its moments; CasADi's derivative for the GPs);
- ``numpy-batch``: ``mismatch_batch``, NumPy matrix products over all stages (models
  with ``fast_batch``: the GPs).

``--gp-sizes`` adds exact GPs of those sizes (random subsets of the training data,
hyperparameters refitted), to find the size from which on the NumPy form is faster
(``bayesmpc.learning.gp.BATCH_MIN_POINTS``). The forms are timed in interleaved rounds on the same plans (random states around the
reference), so that a noisy machine slows all alike; each round gives the median of
``--calls`` calls, and the recorded figure is the median over ``--rounds`` rounds, with
the ratio to ``sx-ad``. The outputs of every form are checked against ``sx-ad``. The
form the closed loops use is recorded as ``used``. Writes
``benchmarks/results/plan_terms.json`` (``--out``). Run:

    python benchmarks/bench_plan_terms.py --run DIR [--config FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np
from bench_smpc import exact_gp_of_size

from bayesmpc import Regressor
from bayesmpc.case_studies.wwtp.closed_loop import build_controller, load_models
from bayesmpc.case_studies.wwtp.config import load_config
from bayesmpc.control.coarse import StagewiseTerms, scaled_batch, scaled_outputs, segments
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results"


def plan_terms_of(controller, bundle, form: str):
    """The controller's plan terms rebuilt in ``form`` from the model ``bundle``."""
    ocp = controller.ocp
    parts = []
    for m, start, stop in segments(ocp.steps):
        _, prop, lin = ocp.stage_models(m)
        prop = prop if prop is not None else lin.propagation()
        batch = scaled_batch(bundle.batch_terms, m) if form == "numpy-batch" else None
        grad = bundle.to_casadi_with_gradient() if form == "sx-gradient" else None
        prop = dataclasses.replace(
            prop, mismatch_batch=batch, mismatch_gradient=scaled_outputs(grad, m, (1, 2, 1))
        )
        parts.append((start, stop, prop.plan_terms(stop - start, jit=True)))
    return parts[0][2] if len(parts) == 1 else StagewiseTerms(parts)


def used_form(controller) -> str:
    """Which form the controller's own plan terms are."""
    _, prop, lin = controller.ocp.stage_models(1)
    prop = prop if prop is not None else lin.propagation()
    if prop.mismatch_batch is not None:
        return "numpy-batch"
    return "sx-gradient" if prop.mismatch_gradient is not None else "sx-ad"


def forms_of(bundle) -> tuple[str, ...]:
    """The forms that differ for this bundle: ``sx-gradient`` only where a model has its
    own gradient (the BNN), ``numpy-batch`` only for models with a NumPy form (the GPs)."""
    own = any(
        type(m)._casadi_expr_with_gradient is not Regressor._casadi_expr_with_gradient
        for m in bundle.models
    )
    numpy = all(hasattr(m, "_kernel_points") for m in bundle.models)
    return ("sx-ad",) + (("sx-gradient",) if own else ()) + (("numpy-batch",) if numpy else ())


def time_forms(name, label, models, cfg, rounds, calls, rng) -> list[dict]:
    """Rows of the forms of ``models[kind]`` in controller ``name`` (see the module doc)."""
    kind = name.split("-", 1)[1]
    bundle = models[kind]
    controller = build_controller(name, models, cfg.wwtp, cfg.mpc, cfg.closed_loop)
    N = controller.ocp.horizon
    x_ref = np.asarray(cfg.wwtp.x_ref, dtype=float)
    X = x_ref[:, None] * rng.uniform(0.7, 1.3, size=(x_ref.size, N))
    U = np.full((1, N), cfg.wwtp.u_ref[0]) * rng.uniform(0.5, 1.5, size=(1, N))
    P = rng.uniform(4000.0, 7000.0, size=(controller.ocp.np, N))
    fns = {f: plan_terms_of(controller, bundle, f) for f in forms_of(bundle)}
    reference = fns["sx-ad"](X, U, P)
    max_rel = {}
    for form, fn in fns.items():
        got = fn(X, U, P)
        max_rel[form] = max(
            float(np.max(np.abs(g - r) / (1e-12 + np.abs(r)), initial=0.0))
            for g, r in zip(got, reference, strict=True)
        )
    times: dict[str, list[float]] = {f: [] for f in fns}
    for _ in range(rounds):
        for form, fn in fns.items():
            samples = []
            for _ in range(calls):
                tic = time.perf_counter()
                fn(X, U, P)
                samples.append(time.perf_counter() - tic)
            times[form].append(float(np.median(samples)) * 1e3)
    base = float(np.median(times["sx-ad"]))
    used = used_form(controller)
    if used not in fns:  # a default gradient (the GPs') is the differentiated one
        used = "sx-ad"
    n_points = [int(getattr(m, "n_train", 0)) for m in bundle.models]
    rows = []
    for form, t in times.items():
        row = {
            "controller": name,
            "model": label,
            "n_points": n_points,
            "form": form,
            "used": form == used,
            "horizon": N,
            "stage_steps": controller.ocp.steps.tolist(),
            "median_ms": float(np.median(t)),
            "round_medians_ms": t,
            "ratio_to_sx_ad": float(np.median(t)) / base,
            "max_relative_difference_to_sx_ad": max_rel[form],
        }
        rows.append(row)
        print(
            f"{name:14s} {label:16s} {form:12s} {row['median_ms']:7.3f} ms  "
            f"x{row['ratio_to_sx_ad']:.2f}  max rel diff {max_rel[form]:.1e}"
            + ("  (used)" if row["used"] else ""),
            flush=True,
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument("--config", type=Path, default=None, help="case-study TOML (MPC design)")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds")
    parser.add_argument("--calls", type=int, default=50, help="calls per form and round")
    parser.add_argument(
        "--gp-sizes",
        default="",
        help="also exact GPs of these sizes (comma-separated) on random training subsets",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "plan_terms.json")
    args = parser.parse_args()
    cfg = load_config(str(args.config) if args.config else None)
    models = load_models(args.run)
    rng = np.random.default_rng(0)
    rows = []
    for kind in sorted(models):
        rows += time_forms(f"smpc-{kind}", kind, models, cfg, args.rounds, args.calls, rng)
    for n in [int(v) for v in args.gp_sizes.split(",") if v]:
        gp = {"gp": exact_gp_of_size(args.run, n)}
        rows += time_forms("smpc-gp", f"exact gp {n}", gp, cfg, args.rounds, args.calls, rng)
    write_json(
        args.out,
        {
            "machine": platform.machine(),
            "run": str(args.run),
            "config": str(args.config) if args.config else None,
            "rounds": args.rounds,
            "calls": args.calls,
            "load_average_1min_at_end": os.getloadavg()[0],
            "rows": rows,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
