"""Closed-loop comparison of nominal, hybrid and stochastic MPC on the wastewater plant.

Every controller sees the same noise sequence and the same influent realization for a
given ``(seed, run)`` (common random numbers), starts from the spec's initial state and
runs the biomass band as a soft constraint (chance constraint in the stochastic MPCs).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from bayesmpc import (
    MPC,
    RELAXED_STATUS,
    GaussianProcessForecast,
    HybridModel,
    IndependentOutputs,
    KnownFuture,
    MPCSettings,
    TimeKernel,
    TrackingOCP,
    Trajectory,
    calibration_counts,
    classify_violations,
    gaussian_noise,
    known_kinds,
    linearize,
    lqr_gain,
    standardized_errors,
    state_features,
)
from bayesmpc.case_studies.wwtp.case_study import (
    BAND_STATES,
    NAMES,
    band_bounds,
    nominal_step,
    plant_model_step,
    simulate_plant,
)
from bayesmpc.case_studies.wwtp.plant import Influent, WWTPSettings, funnel_bounds
from bayesmpc.case_studies.wwtp.train import load_models
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_int, check_positive

KIND_OF = {"gp": "gp", "sparse-gp": "sparse-gp", "bnn": "bnn"}
CLAIRVOYANT = "clairvoyant"
"""A reference, not a controller one can build: MPC with the true plant as its model and
the true future S_f, no learning, no uncertainty, same horizon, band and penalty. What it
still violates, no MPC with this horizon avoids by better models or forecasts."""
PERFECT_MODEL = "smpc-true"
"""A reference: the stochastic MPC with the true plant as its model (nothing learned; its
uncertainty is the process noise Σ_w and the S_f forecast), same horizon, band, penalty,
forecast and back-offs. What it still violates is not the learned model's fault."""
CONTROLLERS = (
    "nominal",
    CLAIRVOYANT,
    PERFECT_MODEL,
    *(f"hybrid-{k}" for k in known_kinds()),
    *(f"smpc-{k}" for k in known_kinds()),
)
DEFAULT_CONTROLLERS = ("nominal", "hybrid-gp", "hybrid-bnn", "smpc-gp", "smpc-bnn")


FORECAST_MODELS = ("gp", "constant", "known")


@dataclass(frozen=True)
class InfluentForecastSettings(Settings):
    """The stochastic MPCs' forecast of S_f: a Gaussian process in time (disturbances).

    The defaults are the maximum-marginal-likelihood fit on the S_f series of the default
    training data (``python benchmarks/fit_influent_forecast.py --data RUN``, recorded in
    ``benchmarks/results/influent_forecast.json``).
    """

    model: str = setting(
        "gp",
        "gp (Gaussian process in time conditioned on the measured S_f history), "
        "constant (the current S_f held over the horizon, no uncertainty; the spec's reading) "
        "or known (the true future S_f: an oracle for ablations, not a controller)",
    )
    variance: float = setting(6.76e4, "signal variance of the squared-exponential kernel, (mg/L)^2")
    lengthscale: float = setting(4.26, "length scale of the kernel, d")
    mean: float = setting(5500.4, "prior mean of S_f, mg/L")
    noise: float = setting(1.0, "measurement-noise variance of S_f, (mg/L)^2")
    window: int = setting(48, "measured S_f samples kept (48 = 6 d at dt = 0.125 d)")
    stride: int = setting(2, "condition on every stride-th kept sample (newest always)")
    in_hybrid: bool = setting(
        False, "also give the certainty-equivalent hybrid MPCs the forecast mean (spec: off)"
    )

    def validate(self) -> None:
        if self.model not in FORECAST_MODELS:
            raise ValueError(f"model must be one of {FORECAST_MODELS}, got {self.model!r}")
        check_positive("variance", self.variance)
        check_positive("lengthscale", self.lengthscale)
        check_positive("noise", self.noise)
        check_int("window", self.window, minimum=1)
        check_int("stride", self.stride, minimum=1)

    def build(self) -> GaussianProcessForecast | KnownFuture | None:
        """The forecast model (``None`` for ``model = "constant"``)."""
        if self.model == "constant":
            return None
        if self.model == "known":
            return KnownFuture(1)
        kernel = TimeKernel(
            variance=self.variance, lengthscale=self.lengthscale, mean=self.mean, noise=self.noise
        )
        return GaussianProcessForecast([kernel], window=self.window, stride=self.stride)


MPC_KEYS: dict[str, str] = {
    **{
        k: f"[mpc] {k}"
        for k in (
            "horizon",
            "coarse_stages",
            "coarse_factor",
            "probability",
            "edge_allocation",
            "backoff_multiplier",
            "soft_penalty",
            "cost_trace",
            "learned_mean",
            "tightening",
        )
    },
    **{k: f"[mpc.solver] {k}" for k in ("max_iter", "passes", "jit", "hessian")},
    "solver": "[mpc.solver] name",
}
"""Keys that earlier versions had in ``[closed_loop]`` and where each went."""


@dataclass(frozen=True)
class ClosedLoopSettings(Settings):
    """The closed-loop experiment of spec section 8: its length, the controllers compared
    and how the case study builds them around the ``[mpc]`` settings (the MPC's own
    weights, horizon, chance constraints and solver)."""

    moved_keys: ClassVar[Mapping[str, str]] = MPC_KEYS

    days: float = setting(50.0, "length of the closed loop, d")
    calibrated: tuple[tuple[str, float], ...] = setting(
        (),
        "per-controller gamma from `bayesmpc calibrate` ((name, gamma) pairs); read from "
        "RUN/calibration.json by closed-loop and campaign, overriding mpc.backoff_multiplier",
    )
    feedback: bool = setting(
        True,
        "stochastic MPCs propagate with the LQR feedback u = u_bar + K (x - mu) "
        "(LQR on the hybrid model at the reference, weights Q and R + Rc)",
    )
    forecast: InfluentForecastSettings = setting(
        InfluentForecastSettings(), "forecast of the influent S_f over the horizon"
    )
    controllers: tuple[str, ...] = setting(DEFAULT_CONTROLLERS, "controllers compared")
    caution: bool = setting(
        False, "inflate the learned variance away from the training inputs (learning/support.py)"
    )

    def validate(self) -> None:
        check_positive("days", self.days)
        for entry in self.calibrated:
            if len(entry) != 2 or entry[0] not in CONTROLLERS or float(entry[1]) < 0:
                raise ValueError(
                    f"calibrated must hold (controller, gamma >= 0) pairs, got {entry!r}"
                )
        for name in self.controllers:
            if name not in CONTROLLERS:
                raise ValueError(
                    f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}"
                )

    def multiplier(self, name: str, default: float) -> float:
        """The back-off multiplier gamma of controller ``name`` (``default`` if not calibrated)."""
        return float(dict(self.calibrated).get(name, default))


def model_kind(name: str) -> str | None:
    """The trained model kind controller ``name`` needs (``hybrid-gp`` → ``gp``); ``None``
    for nominal and for the references that learn nothing (``clairvoyant``, ``smpc-true``)."""
    kind = name.split("-", 1)[1] if "-" in name else None
    return kind if kind in known_kinds() else None


def _model_for(name: str, models: dict[str, IndependentOutputs]) -> IndependentOutputs:
    kind = model_kind(name)
    if kind is None:
        raise ValueError(f"controller {name!r} uses no trained model")
    if kind not in models:
        raise ValueError(
            f"controller {name!r} needs a trained {kind!r} model; run `bayesmpc train --model {kind}`"
        )
    return models[kind]


def hybrid_model(
    wwtp: WWTPSettings, bundle: IndependentOutputs, caution: bool = False
) -> HybridModel:
    """The case study's hybrid model: B = I, features = states, Σ^w = diag(noise_std²)."""
    return HybridModel.from_learned(
        nominal_step(wwtp),
        bundle,
        B=np.eye(2),
        sigma_w=np.array(wwtp.noise_std) ** 2,
        feature_map=state_features(2, 1),
        caution=caution,
    )


def feedback_gain(wwtp: WWTPSettings, mpc: MPCSettings, hm: HybridModel) -> np.ndarray:
    """LQR gain (nu × nx) of the hybrid mean model linearized at the reference.

    Weights: the OCP's Q, and R + Rc on the input (the rate penalty is what keeps the
    MPC's own feedback gentle; without it the assumed feedback would be too strong).
    """
    A, B = linearize(
        hm.mean_step(), np.array(wwtp.x_ref), np.array(wwtp.u_ref), np.array([wwtp.influent.base])
    )
    u = mpc.input_vectors(B.shape[1])
    return lqr_gain(A, B, mpc.state_vectors(A.shape[0])["Q"], u["R"] + u["Rc"])


def build_controller(
    name: str,
    models: dict[str, IndependentOutputs],
    wwtp: WWTPSettings,
    mpc: MPCSettings,
    cl: ClosedLoopSettings,
    *,
    solver_options: dict[str, Any] | None = None,
) -> MPC:
    """Build controller ``name`` once (its NLP is re-solved every step).

    The OCP and solver are ``mpc``'s, with the back-off multiplier of ``cl.calibrated``
    where ``name`` is calibrated; the band is the soft (chance) constraint on X.
    ``solver_options`` are options of the RTI solvers
    (``bayesmpc.control.solvers.RTI_OPTIONS``; none for IPOPT).
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")
    propagation = hm = disturbance = None
    stochastic = name.startswith("smpc-")
    if name == "nominal":
        step = nominal_step(wwtp)
    elif name == CLAIRVOYANT:
        step = plant_model_step(wwtp)
        disturbance = KnownFuture(1)
    else:
        if name == PERFECT_MODEL:
            hm = HybridModel.known(
                plant_model_step(wwtp), B=np.eye(2), sigma_w=np.array(wwtp.noise_std) ** 2
            )
        else:
            hm = hybrid_model(wwtp, _model_for(name, models), cl.caution)
        step = hm.mean_step()
        if stochastic:
            K = feedback_gain(wwtp, mpc, hm) if cl.feedback else None
            propagation = hm.propagation(K=K)
        if stochastic or cl.forecast.in_hybrid:
            disturbance = cl.forecast.build()
    mpc = mpc.replace(backoff_multiplier=cl.multiplier(name, mpc.backoff_multiplier))
    ocp = TrackingOCP.from_settings(
        step, mpc, hybrid=hm, propagation=propagation, soft_states=BAND_STATES
    )
    return MPC.from_settings(
        ocp,
        mpc,
        wwtp.dt,
        np.array(wwtp.x_ref),
        np.array(wwtp.u_ref),
        soft_bounds=band_bounds(wwtp),
        disturbance=disturbance,
        solver_options=solver_options,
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


def closed_loop_cost(
    wwtp: WWTPSettings, ocp: TrackingOCP, traj: Trajectory, from_time: float = 0.0
) -> float:
    """Realized stage cost sum of the spec (states after each step, inputs and rates),
    with the weights ``Q``, ``R`` and ``Rc`` of the controller's ``ocp``.

    Only steps whose input is applied at ``t ≥ from_time`` (d) count: ``from_time = 0``
    is the whole run, which start-up dominates; the band's start time gives the cost
    of the band phase, where the chance constraint acts.
    """
    ex = traj.x[1:] - np.array(wwtp.x_ref)
    eu = traj.u - np.array(wwtp.u_ref)
    du = np.diff(np.vstack([np.array(wwtp.u_ref)[None, :], traj.u]), axis=0)
    stage = (
        np.sum(ex**2 * ocp.Q, axis=1)
        + np.sum(eu**2 * ocp.R, axis=1)
        + np.sum(du**2 * ocp.Rc, axis=1)
    )
    return float(np.sum(stage[traj.t[:-1] >= from_time]))


def episode_diagnosis(wwtp: WWTPSettings, traj: Trajectory) -> dict[str, Any]:
    """Violations by edge and planned/unplanned, and the calibration of the X predictions.

    Over the band steps (``t_{k+1} ≥`` the band's start): see
    :mod:`bayesmpc.simulation.diagnosis`.
    """
    t_next = traj.t[1:]
    band = t_next >= wwtp.funnel.start_time
    lo, hi = funnel_bounds(wwtp, t_next[band])
    X_next = traj.x[1:, 0][band]
    out: dict[str, Any] = classify_violations(X_next, lo, hi, traj.slack_next[band])
    z = standardized_errors(X_next, traj.predicted_next[band, 0], traj.predicted_next_std[band, 0])
    out["z_calibration"] = calibration_counts(z)
    return out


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
    if isinstance(controller.disturbance, KnownFuture):  # clairvoyant / known forecast
        controller.disturbance.set_signal(influent)
    controller.reset()
    tic = time.perf_counter()
    traj = simulate_plant(
        wwtp,
        controller,
        influent,
        noise,
        steps,
        metadata={"controller": name, "seed": seed, "run": run},
        progress=progress,
    )
    wall = time.perf_counter() - tic
    viol = band_violations(wwtp, traj.t[1:], traj.x[1:, 0])
    ms = traj.solve_time_s * 1e3
    summary = {
        "violations": int(np.sum(viol > 0)),
        "max_violation": float(viol.max()),
        "cost": closed_loop_cost(wwtp, controller.ocp, traj),
        "total_time_s": float(traj.solve_time_s.sum()),
        "wall_time_s": wall,
        "median_step_ms": float(np.median(ms)),
        "p90_step_ms": float(np.percentile(ms, 90)),
        "failures": traj.failures,
        "relaxed_steps": sum(status.endswith(RELAXED_STATUS) for status in traj.status),
        "soft_slack_max": float(traj.slack_max.max()),
        "n_steps": steps,
        "n_band_steps": int(np.sum(traj.t[1:] >= wwtp.funnel.start_time)),
        "band_cost": closed_loop_cost(wwtp, controller.ocp, traj, from_time=wwtp.funnel.start_time),
        "backoff_multiplier": controller.ocp.backoff_multiplier,
        **episode_diagnosis(wwtp, traj),
    }
    return traj, summary


def compare_controllers(
    run_dir: str | os.PathLike,
    wwtp: WWTPSettings,
    mpc: MPCSettings,
    cl: ClosedLoopSettings,
    seed: int = 0,
    controllers: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Run every controller on the same realization; write ``closed_loop.json``, CSVs, figure.

    Writes into ``run_dir``: ``closed_loop.json`` ({controller: summary}),
    ``closed_loop/<controller>.csv`` (the trajectory) and ``figures/closed_loop.{png,svg}``.
    Nothing is written until every controller has run and the figure is drawn.

    Every summary records the ``seed``, ``days`` and ``settings_digest`` (of the plant,
    MPC and closed-loop settings other than the controller list) it was computed with.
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

    from bayesmpc import read_json, write_json
    from bayesmpc.case_studies.wwtp.closed_loop_figure import closed_loop_figure
    from bayesmpc.errors import ArtifactError, ComputationError
    from bayesmpc.io import atomic_write_bytes, atomic_write_text, to_jsonable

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
        "mpc": mpc.to_dict(),
        "closed_loop": {k: v for k, v in cl.to_dict().items() if k != "controllers"},
        "seed": seed,
    }
    digest = hashlib.sha256(json.dumps(to_jsonable(settings), sort_keys=True).encode()).hexdigest()[
        :12
    ]
    models = load_models(run_dir)
    results: dict[str, dict[str, Any]] = {}
    trajectories: dict[str, Any] = {}
    # Every controller is built (and its functions compiled) before any loop runs, so
    # the loops' step times are measured after the compilations, not between them.
    built = {
        name: build_controller(name, models, wwtp, mpc, cl)
        for name in tqdm(names, desc="build", unit="controller", disable=not progress)
    }
    for name in tqdm(names, desc="closed loop", unit="controller", disable=not progress):
        traj, summary = run_episode(built[name], name, wwtp, cl, seed, 0)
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
