"""Closed-loop comparison of nominal, hybrid and stochastic MPC on the wastewater plant.

Every controller sees the same noise sequence and the same influent realization for a
given ``(seed, run)`` (common random numbers), starts from the spec's initial state and
runs the biomass band as a soft constraint (chance constraint in the stochastic MPCs).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.control.hybrid import HybridModel, state_features
from bayesmpc.control.mpc import MPC
from bayesmpc.experiments.case_study import (
    NAMES,
    band_bounds,
    nominal_step,
    plant_step,
    tracking_ocp,
)
from bayesmpc.learning.multi_output import IndependentOutputs
from bayesmpc.learning.registry import known_kinds
from bayesmpc.settings import Settings, setting
from bayesmpc.simulation.closed_loop import simulate
from bayesmpc.simulation.noise import gaussian_noise
from bayesmpc.simulation.trajectory import Trajectory
from bayesmpc.systems.wwtp import Influent, WWTPSettings, funnel_bounds
from bayesmpc.validation import check_int, check_positive, check_probability

KIND_OF = {"gp": "gp", "sparse-gp": "sparse-gp", "bnn": "bnn"}
CONTROLLERS = (
    "nominal",
    *(f"hybrid-{k}" for k in known_kinds()),
    *(f"smpc-{k}" for k in known_kinds()),
)
DEFAULT_CONTROLLERS = ("nominal", "hybrid-gp", "hybrid-bnn", "smpc-gp", "smpc-bnn")


@dataclass(frozen=True)
class ClosedLoopSettings(Settings):
    """The closed-loop experiment of spec section 8."""

    days: float = setting(50.0, "length of the closed loop, d")
    horizon: int = setting(32, "MPC horizon N, steps")
    probability: float = setting(0.99, "chance-constraint probability of the biomass band")
    soft_penalty: float = setting(
        1.0e7, "exact (L1) penalty per unit slack of the band, in units of x_scale"
    )
    cost_trace: bool = setting(False, "add the trace terms of the expected quadratic cost")
    controllers: tuple[str, ...] = setting(DEFAULT_CONTROLLERS, "controllers compared")
    max_iter: int = setting(100, "IPOPT iteration limit per step")
    learned_mean: str = setting(
        "linearized",
        "learned mean in the NLP: exact (inlined) or linearized (first-order along the last plan)",
    )
    passes: int = setting(
        1,
        "linearize-and-solve passes per step (linearized mean / zero-order tightening); "
        "each pass re-evaluates the learned terms at the last solution",
    )
    jit: bool = setting(
        True, "compile the learned model's per-stage terms with the C compiler (~10 s per model)"
    )
    hessian: str = setting(
        "exact", "IPOPT Hessian: exact (second derivatives by AD) or limited-memory (L-BFGS)"
    )
    tightening: str = setting(
        "zero-order",
        "chance-constraint tightening: zero-order (back-offs along the last plan) or full",
    )
    solver: str = setting(
        "rti",
        "MPC solver: rti / rti-<qp> (real-time iteration: one Gauss-Newton SQP step per MPC "
        "step, a few in strong transients, IPOPT on its failed or poor steps) or ipopt",
    )

    def validate(self) -> None:
        check_positive("days", self.days)
        check_int("horizon", self.horizon, minimum=1)
        check_probability("probability", self.probability)
        from bayesmpc.control.ocp import TIGHTENINGS
        from bayesmpc.control.solvers import HESSIANS

        if self.tightening not in TIGHTENINGS:
            raise ValueError(f"tightening must be one of {TIGHTENINGS}, got {self.tightening!r}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        check_int("passes", self.passes, minimum=1)
        from bayesmpc.control.solvers import check_solver

        check_solver(self.solver)
        if self.learned_mean not in ("exact", "linearized"):
            raise ValueError(
                f"learned_mean must be 'exact' or 'linearized', got {self.learned_mean!r}"
            )
        for name in self.controllers:
            if name not in CONTROLLERS:
                raise ValueError(
                    f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}"
                )


def load_models(run_dir: str | os.PathLike) -> dict[str, IndependentOutputs]:
    """Every trained model bundle found in ``run_dir`` (``run_dir/<kind>/model.json``)."""
    run_dir = Path(run_dir)
    return {
        k: IndependentOutputs.load(run_dir / k)
        for k in known_kinds()
        if (run_dir / k / "model.json").is_file()
    }


def _model_for(name: str, models: dict[str, IndependentOutputs]) -> IndependentOutputs:
    kind = name.split("-", 1)[1]
    if kind not in models:
        raise ValueError(
            f"controller {name!r} needs a trained {kind!r} model; run `bayesmpc train --model {kind}`"
        )
    return models[kind]


def hybrid_model(wwtp: WWTPSettings, bundle: IndependentOutputs) -> HybridModel:
    """The case study's hybrid model: B = I, features = states, Σ^w = diag(noise_std²)."""
    return HybridModel(
        nominal=nominal_step(wwtp),
        mismatch=bundle.to_casadi(include_noise=False),
        B=np.eye(2),
        sigma_w=np.array(wwtp.noise_std) ** 2,
        feature_map=state_features(2, 1),
    )


def build_controller(
    name: str, models: dict[str, IndependentOutputs], wwtp: WWTPSettings, cl: ClosedLoopSettings
) -> MPC:
    """Build controller ``name`` once (its NLP is re-solved every step)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")
    propagation = linearized = None
    if name == "nominal":
        step = nominal_step(wwtp)
    else:
        hm = hybrid_model(wwtp, _model_for(name, models))
        step = hm.mean_step()
        if name.startswith("smpc-"):
            propagation = hm.propagation()
        if cl.learned_mean == "linearized":
            linearized = hm
    ocp = tracking_ocp(
        wwtp,
        step,
        cl.horizon,
        band=True,
        propagation=propagation,
        probability=cl.probability,
        cost_trace=cl.cost_trace,
        soft_penalty=cl.soft_penalty,
        tightening=cl.tightening,
        linearized=linearized,
    )
    return MPC(
        ocp,
        wwtp.dt,
        np.array(wwtp.x_ref),
        np.array(wwtp.u_ref),
        soft_bounds=band_bounds(wwtp),
        max_iter=cl.max_iter,
        hessian=cl.hessian,
        jit=cl.jit,
        passes=cl.passes,
        solver=cl.solver,
    )


def realization(wwtp: WWTPSettings, seed: int, run: int, steps: int) -> tuple[Influent, np.ndarray]:
    """Influent and noise of closed-loop run ``run`` (shared by every controller)."""
    influent = Influent.draw(wwtp.influent, np.random.default_rng([seed, run, 2]))
    noise = gaussian_noise([seed, run, 3], steps, np.array(wwtp.noise_std))
    return influent, noise


def band_violations(wwtp: WWTPSettings, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Distance (mg/L) of each biomass value outside the band (0 inside)."""
    lo, hi = funnel_bounds(wwtp, t)
    return np.maximum(lo - X, 0.0) + np.maximum(X - hi, 0.0)


def closed_loop_cost(wwtp: WWTPSettings, traj: Trajectory) -> float:
    """Realized stage cost sum of the spec (states after each step, inputs and rates)."""
    ex = traj.x[1:] - np.array(wwtp.x_ref)
    eu = traj.u - np.array(wwtp.u_ref)
    du = np.diff(np.vstack([np.array(wwtp.u_ref)[None, :], traj.u]), axis=0)
    return float(
        np.sum(ex**2 * np.array(wwtp.Q))
        + np.sum(eu**2 * np.array(wwtp.R))
        + np.sum(du**2 * np.array(wwtp.Rc))
    )


def run_episode(
    controller: MPC,
    name: str,
    wwtp: WWTPSettings,
    cl: ClosedLoopSettings,
    seed: int,
    run: int,
    progress: bool = False,
) -> tuple[Trajectory, dict[str, Any]]:
    """One closed loop of ``controller``; returns the trajectory and its summary."""
    steps = round(cl.days / wwtp.dt)
    influent, noise = realization(wwtp, seed, run, steps)
    controller.reset()
    tic = time.perf_counter()
    traj = simulate(
        plant_step(wwtp),
        controller,
        np.array(wwtp.x0),
        steps,
        wwtp.dt,
        disturbance=lambda t: np.array([influent(t)]),
        noise=noise,
        state_min=np.zeros(2),
        names=NAMES,
        metadata={"controller": name, "seed": seed, "run": run},
        progress=progress,
    )
    wall = time.perf_counter() - tic
    viol = band_violations(wwtp, traj.t[1:], traj.x[1:, 0])
    ms = traj.solve_time_s * 1e3
    summary = {
        "violations": int(np.sum(viol > 0)),
        "max_violation": float(viol.max()),
        "cost": closed_loop_cost(wwtp, traj),
        "total_time_s": float(traj.solve_time_s.sum()),
        "wall_time_s": wall,
        "median_step_ms": float(np.median(ms)),
        "p90_step_ms": float(np.percentile(ms, 90)),
        "failures": traj.failures,
        "soft_slack_max": float(traj.slack_max.max()),
        "n_steps": steps,
        "n_band_steps": int(np.sum(traj.t[1:] >= wwtp.funnel.start_time)),
    }
    return traj, summary


def compare_controllers(
    run_dir: str | os.PathLike,
    wwtp: WWTPSettings,
    cl: ClosedLoopSettings,
    seed: int = 0,
    controllers: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Run every controller on the same realization; write ``closed_loop.json``, CSVs, figure.

    Writes into ``run_dir``: ``closed_loop.json`` ({controller: summary}),
    ``closed_loop/<controller>.csv`` (the trajectory) and ``figures/closed_loop.{png,svg}``.
    """
    from tqdm.auto import tqdm

    from bayesmpc.io import atomic_write_text, write_json
    from bayesmpc.report.closed_loop_figure import closed_loop_figure

    run_dir = Path(run_dir)
    names = tuple(controllers or cl.controllers)
    for name in names:
        if name not in CONTROLLERS:
            raise ValueError(
                f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}"
            )
    models = load_models(run_dir)
    results: dict[str, dict[str, Any]] = {}
    trajectories: dict[str, Trajectory] = {}
    (run_dir / "closed_loop").mkdir(parents=True, exist_ok=True)
    for name in tqdm(names, desc="closed loop", unit="controller", disable=not progress):
        controller = build_controller(name, models, wwtp, cl)
        traj, summary = run_episode(controller, name, wwtp, cl, seed, 0)
        results[name] = summary
        trajectories[name] = traj
        atomic_write_text(
            run_dir / "closed_loop" / f"{name}.csv", traj.to_pandas().to_csv(index=False)
        )
    write_json(
        run_dir / "closed_loop.json",
        {
            **results,
        },
    )
    fig = closed_loop_figure(wwtp, trajectories)
    (run_dir / "figures").mkdir(exist_ok=True)
    for ext in ("png", "svg"):
        fig.savefig(run_dir / "figures" / f"closed_loop.{ext}", bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return results
