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
    Nothing is written until every controller has run and the figure is drawn.

    Every summary records the ``seed``, ``days`` and ``settings_digest`` (of the plant
    and closed-loop settings other than the controller list) it was computed with.
    When ``closed_loop.json`` already holds other controllers:

    - computed with the same settings, they are kept and the new ones merged in;
    - computed with other settings, the new results go *beside* it, into
      ``closed_loop-<digest>.json``, ``closed_loop-<digest>/`` and
      ``figures/closed_loop-<digest>.*``, and ``closed_loop.json`` is left as it is.

    Raises ``ComputationError`` (and writes nothing) if every MPC solve of a
    controller failed: such a closed loop says nothing about the controller.
    """
    import hashlib
    import io
    import json
    from types import SimpleNamespace

    import pandas as pd
    from tqdm.auto import tqdm

    from bayesmpc.errors import ArtifactError, ComputationError
    from bayesmpc.io import (
        atomic_write_bytes,
        atomic_write_text,
        read_json,
        to_jsonable,
        write_json,
    )
    from bayesmpc.report.closed_loop_figure import closed_loop_figure

    run_dir = Path(run_dir)
    names = tuple(controllers or cl.controllers)
    for name in names:
        if name not in CONTROLLERS:
            raise ValueError(
                f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}"
            )
    check_int("seed", seed, minimum=0)
    settings = {
        "wwtp": wwtp.to_dict(),
        "closed_loop": {k: v for k, v in cl.to_dict().items() if k != "controllers"},
        "seed": seed,
    }
    digest = hashlib.sha256(json.dumps(to_jsonable(settings), sort_keys=True).encode()).hexdigest()[
        :12
    ]
    models = load_models(run_dir)
    results: dict[str, dict[str, Any]] = {}
    trajectories: dict[str, Any] = {}
    for name in tqdm(names, desc="closed loop", unit="controller", disable=not progress):
        controller = build_controller(name, models, wwtp, cl)
        traj, summary = run_episode(controller, name, wwtp, cl, seed, 0)
        if summary["n_steps"] > 0 and summary["failures"] >= summary["n_steps"]:
            raise ComputationError(
                f"every one of the {summary['n_steps']} MPC solves of controller {name!r} "
                "failed (damaged model parameters or an infeasible problem?); "
                f"nothing was written to {run_dir}"
            )
        results[name] = {**summary, "seed": seed, "days": cl.days, "settings_digest": digest}
        trajectories[name] = traj

    path = run_dir / "closed_loop.json"
    old: dict[str, Any] = {}
    if path.exists():
        try:
            old = read_json(path)
        except ArtifactError:
            old = {}
        old = old if isinstance(old, dict) else {}
    others = {k: v for k, v in old.items() if k not in results}
    compatible = {
        k: v
        for k, v in others.items()
        if isinstance(v, dict) and v.get("settings_digest") == digest
    }
    beside = bool(others) and len(compatible) < len(others)
    stem = f"closed_loop-{digest}" if beside else "closed_loop"
    kept: dict[str, Any] = {}
    for name in [] if beside else list(compatible):
        csv = run_dir / "closed_loop" / f"{name}.csv"
        if not csv.is_file():
            continue
        frame = pd.read_csv(csv)
        kept[name] = SimpleNamespace(
            t=frame["t"].to_numpy(float),
            x=frame[list(NAMES[0])].to_numpy(float),
            u=frame[list(NAMES[1])].to_numpy(float)[:-1],
        )
    fig = closed_loop_figure(wwtp, {**kept, **trajectories})  # may fail: nothing written yet
    merged = {**({} if beside else compatible), **results}
    merged = {k: merged[k] for k in [*(k for k in old if k in merged), *results] if k in merged}
    (run_dir / stem).mkdir(parents=True, exist_ok=True)
    for name, traj in trajectories.items():
        atomic_write_text(run_dir / stem / f"{name}.csv", traj.to_pandas().to_csv(index=False))
    (run_dir / "figures").mkdir(exist_ok=True)
    for ext in ("png", "svg"):
        buf = io.BytesIO()
        fig.savefig(buf, format=ext, bbox_inches="tight")
        atomic_write_bytes(run_dir / "figures" / f"{stem}.{ext}", buf.getvalue())
    import matplotlib.pyplot as plt

    plt.close(fig)
    write_json(run_dir / f"{stem}.json", dict(merged))
    return results
