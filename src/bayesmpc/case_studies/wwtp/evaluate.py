"""Evaluation stage (spec section 7): test-set metrics, figures and an open-loop step.

``evaluate_run(run_dir)`` evaluates every trained mismatch model found in
``run_dir/<kind>/model.json`` for ``kind`` in ("gp", "sparse-gp", "bnn") on the
TEST split of the data set and writes into ``run_dir``:

``metrics.json``
    ``{model: {output: M}, "standardized": {model: {output: M}},
    "original": {model: {output: M}}, "open_loop": {...}, "meta": {...}}`` where
    ``M = {"rmse", "nll", "miscalibration_area", "coverage_90", "n_test"}``.
    The top-level model entries are the standardized ones (a copy of
    ``"standardized"``), so ``metrics["gp"]["X"]["rmse"]`` works. *Standardized*
    means labels, predictive means and variances mapped with a
    :class:`~bayesmpc.learning.scaling.Standardizer` fitted on the TRAIN split's
    labels (``z = (d - mean) / scale``, variance / scale^2); *original* is mg/L
    (RMSE) and nats of densities in mg/L (NLL). Calibration area and coverage do
    not depend on the units. NLL, calibration and coverage use the predictive
    variance *including* the observation noise (``include_noise=True``), because the
    test labels are noisy; the heat maps show the latent (epistemic) standard
    deviation. ``coverage_90`` is the fraction of test labels inside the central
    90 % predictive interval.
``calibration.csv``
    The calibration curves (model, output, expected, observed).
``open_loop.csv`` and ``metrics["open_loop"]``
    A noise-free open-loop step response of the true plant (Contois, CVODES), the
    nominal model (Monod, RK4) and nominal + learned mean
    ``x+ = f(x, u, S_f) + mean_d(x)`` for every model, all from the true plant's
    steady state at ``F = step_from`` with the input stepped to ``step_to`` at
    ``t = 0`` and held for ``step_days``; ``S_f`` constant. Per system and state:
    the final value, the final error versus the plant (system - plant, mg/L) and
    the RMSE versus the plant over all samples t = 0, dt, ..., step_days (mg/L):
    ``{"setup": {...}, "systems": {system: {state: {"final", "final_error",
    "rmse"}}}}`` with systems "plant", "nominal" and "nominal+<kind>".
``open_loop_steps.csv`` and ``metrics["open_loop_steps"]``
    Multi-step predictive distributions (see :func:`step_band_study`): for every
    ``step_targets`` F, the plant, the nominal model and, per model, the hybrid mean
    and state standard deviations propagated exactly as the stochastic MPC does
    (``HybridModel.mean_step`` and ``HybridModel.propagation().function()``), without
    and with the data-support caution; coverage of the plant by the ``band_level``
    band, and whether F lies outside the training data's steady-state F range.
``metrics["leave_one_run_out"]`` and ``calibration_loro.csv``
    Leave-one-run-out test metrics next to the random split (see
    :func:`leave_one_run_out`) of the ``leave_one_run_out_models`` (the exact GP by
    default), when ``leave_one_run_out`` is on.
``figures/``
    ``calibration``, ``std_heatmaps`` (each model's own training points: the exact
    GP's subset; the sparse GP's inducing inputs; the edge of the data support),
    ``std_heatmaps_zoom`` (around the steady states), ``step_response``,
    ``step_bands_X``, ``step_bands_S`` and ``step_targets``, each as PNG and SVG.

Models trained before the data support existed get it here, computed from the
training split and written to ``run_dir/<kind>/support.{json,npz}``.

The plant, nominal model and sampling interval are those recorded in the data
set's ``dataset.json`` (the residuals the models learned are defined by them); the
configuration supplies the :class:`EvaluationSettings`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import pandas as pd
from scipy.optimize import fsolve

from bayesmpc import (
    HybridModel,
    IndependentOutputs,
    Standardizer,
    calibration_curve,
    gaussian_nll,
    interval_coverage,
    known_kinds,
    miscalibration_area,
    read_json,
    rmse,
    support_from_training,
    write_json,
)
from bayesmpc.case_studies.wwtp.case_study import UNITS, nominal_step, plant_step
from bayesmpc.case_studies.wwtp.data import load_dataset
from bayesmpc.case_studies.wwtp.plant import WWTPSettings, contois_plant
from bayesmpc.case_studies.wwtp.train import (
    FEATURES,
    OUTPUTS,
    TrainingSettings,
    ensure_support,
    load_models,
    make_regressor,
    training_arrays,
)
from bayesmpc.errors import ArtifactError, ConfigError, MissingInputError
from bayesmpc.io import atomic_write_text
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import (
    check_choice,
    check_int,
    check_nonnegative,
    check_positive,
    check_probability,
)

if TYPE_CHECKING:
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

MODEL_KINDS = known_kinds()
MODEL_LABELS = {"gp": "GP", "sparse-gp": "sparse GP", "bnn": "BNN"}
COVERAGE_LEVEL = 0.9
_STATE_NAMES = {"X": "biomass", "S": "substrate"}
METRIC_KEYS = ("rmse", "nll", "miscalibration_area", "coverage_90", "n_test")


@dataclass(frozen=True)
class EvaluationSettings(Settings):
    """Settings of the evaluation stage (spec section 7)."""

    step_from: float = setting(
        0.714286, "input F before the step, L/d; the initial state is the plant's steady state"
    )
    step_to: float = setting(0.9, "input F from t = 0 on, L/d")
    step_days: float = setting(20.0, "length of the open-loop step response, d")
    step_influent: float = setting(
        5500.0, "constant influent substrate S_f of the step response, mg/L"
    )
    step_targets: tuple[float, ...] = setting(
        (0.6, 0.8, 0.9, 1.0),
        "inputs F of the multi-step predictive-band study, L/d (each from step_from)",
    )
    steady_after: float = setting(
        30.0,
        "training samples from this time on (d) count as steady state; their F range "
        "decides whether a step target lies inside the data",
    )
    band_level: float = setting(0.95, "central probability of the predictive bands")
    leave_one_run_out: bool = setting(
        True,
        "also evaluate leave-one-run-out: refit each model of leave_one_run_out_models "
        "without one closed-loop run, test on that whole run (one refit per run and model)",
    )
    leave_one_run_out_models: tuple[str, ...] = setting(
        ("gp",),
        "models refitted per held-out run: the exact GP by default (a refit takes a fraction "
        "of a second); each refit of sparse-gp or bnn costs what training it costs, so the "
        "full check (gp, sparse-gp, bnn) adds about 6 trainings of each",
    )
    heatmap_resolution: int = setting(120, "grid points per axis of the std heat maps")
    heatmap_padding: float = setting(
        0.05, "heat-map region: data range padded by this fraction per side (not below 0)"
    )

    def validate(self) -> None:
        for name in ("step_from", "step_to", "step_days", "step_influent"):
            check_positive(name, getattr(self, name))
        check_int("heatmap_resolution", self.heatmap_resolution, minimum=2)
        if self.leave_one_run_out and not self.leave_one_run_out_models:
            raise ValueError(
                "leave_one_run_out_models must name at least one model "
                "(or set leave_one_run_out = false)"
            )
        for kind in self.leave_one_run_out_models:
            check_choice("leave_one_run_out_models entry", kind, MODEL_KINDS)
        if len(set(self.leave_one_run_out_models)) != len(self.leave_one_run_out_models):
            raise ValueError(
                f"leave_one_run_out_models names a model twice: {list(self.leave_one_run_out_models)}"
            )
        if not self.step_targets:
            raise ValueError("step_targets must name at least one input F")
        for value in self.step_targets:
            check_positive("step_targets", value)
        check_nonnegative("steady_after", self.steady_after)
        check_probability("band_level", self.band_level)
        if not 0 <= self.heatmap_padding < 1:
            raise ValueError(f"heatmap_padding must lie in [0, 1), got {self.heatmap_padding}")


# -- test-set metrics ----------------------------------------------------------------------
def output_metrics(y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> dict[str, Any]:
    """The :data:`METRIC_KEYS` of one output (units of ``y``)."""
    return {
        "rmse": rmse(y, mean),
        "nll": gaussian_nll(y, mean, var),
        "miscalibration_area": miscalibration_area(*calibration_curve(y, mean, var)),
        "coverage_90": interval_coverage(y, mean, var, COVERAGE_LEVEL),
        "n_test": int(y.size),
    }


def split_metrics(
    models: dict[str, IndependentOutputs],
    X_test: np.ndarray,
    Y_test: np.ndarray,
    scaler: Standardizer,
) -> tuple[dict, dict, dict]:
    """(standardized, original, calibration curves), each ``{model: {output: ...}}``."""
    standardized: dict = {}
    original: dict = {}
    curves: dict = {}
    Z_test = scaler.transform(Y_test)
    for kind, bundle in models.items():
        mean, var = bundle.predict(X_test, include_noise=True)
        z_mean, z_var = scaler.transform(mean), var / scaler.scale**2
        standardized[kind], original[kind], curves[kind] = {}, {}, {}
        for j, name in enumerate(OUTPUTS):
            standardized[kind][name] = output_metrics(Z_test[:, j], z_mean[:, j], z_var[:, j])
            original[kind][name] = output_metrics(Y_test[:, j], mean[:, j], var[:, j])
            curves[kind][name] = calibration_curve(Y_test[:, j], mean[:, j], var[:, j])
    return standardized, original, curves


def model_training_settings(run_dir: str | os.PathLike, kind: str) -> TrainingSettings:
    """The training settings recorded in ``run_dir/<kind>/summary.json`` (default if absent).

    A summary of an older bayesmpc (flat ``gp_*``/``sparse_*``/``bnn_*`` keys) is an
    ``ArtifactError`` that asks for retraining.
    """
    path = Path(run_dir) / kind / "summary.json"
    if not path.is_file():
        return TrainingSettings()
    try:
        return TrainingSettings.from_dict(read_json(path).get("settings", {}))
    except ConfigError as exc:
        raise ArtifactError(
            f"{path} does not record training settings this bayesmpc reads ({exc}); "
            f"retrain the model (`bayesmpc train --model {kind}`)"
        ) from exc


def leave_one_run_out(
    data_dir: str | os.PathLike,
    kinds: Sequence[str],
    settings: dict[str, TrainingSettings],
    scaler: Standardizer,
) -> tuple[dict[str, Any], dict]:
    """Leave-one-run-out metrics: ``(metrics, calibration curves)``.

    For every closed-loop run ``r`` of the data set and every model kind, one model per
    output is fitted on the TRAIN-split samples of the other runs (the random-split
    training set minus run ``r``) with that model's recorded settings, and tested on
    every sample of run ``r``. The held-out predictions of all runs are pooled:
    ``metrics = {"standardized": {kind: {output: M}}, "original": {...},
    "caution": {"standardized": ..., "original": ...}, "per_run_rmse":
    {kind: {output: {run: rmse}}}, "support_deficit": {run: mean deficit}, "setup"}``
    with ``M`` as in the random split (standardized by the full training split's
    label statistics ``scaler``). ``caution`` uses the variance inflated by the data
    support of each fold's training inputs (:mod:`bayesmpc.learning.support`).
    """
    table, _ = load_dataset(data_dir)
    labels = [f"d_{o}" for o in OUTPUTS]
    runs = sorted(int(r) for r in table["run"].unique())
    if len(runs) < 2:
        raise ValueError("leave-one-run-out needs at least two runs in the data set")
    pooled: dict[str, dict[str, list]] = {k: {"y": [], "m": [], "v": [], "vc": []} for k in kinds}
    per_run: dict[str, dict[str, dict[str, float]]] = {k: {o: {} for o in OUTPUTS} for k in kinds}
    deficits: dict[str, float] = {}
    for r in runs:
        train = table[(table["run"] != r) & (table["split"] == "train")]
        test = table[table["run"] == r]
        X_tr, Y_tr = train[list(FEATURES)].to_numpy(float), train[labels].to_numpy(float)
        X_te, Y_te = test[list(FEATURES)].to_numpy(float), test[labels].to_numpy(float)
        support = None
        for kind in kinds:
            ts = settings[kind]
            if support is None:
                support = support_from_training(X_tr, Y_tr, lengthscale=ts.support_lengthscale)
                deficits[str(r)] = float(np.mean(support.deficit(X_te)))
            models = [
                make_regressor(kind, j, ts).fit(X_tr, Y_tr[:, j]) for j in range(len(OUTPUTS))
            ]
            bundle = IndependentOutputs(models, OUTPUTS)
            mean, var = bundle.predict(X_te, include_noise=True)
            acc = pooled[kind]
            acc["y"].append(Y_te)
            acc["m"].append(mean)
            acc["v"].append(var)
            acc["vc"].append(support.inflate(var, X_te))
            for j, o in enumerate(OUTPUTS):
                per_run[kind][o][str(r)] = rmse(Y_te[:, j], mean[:, j])
    out: dict[str, Any] = {"standardized": {}, "original": {}}
    out["caution"] = {"standardized": {}, "original": {}}
    curves: dict = {}
    for kind in kinds:
        Y, M, V, VC = (np.vstack(pooled[kind][key]) for key in ("y", "m", "v", "vc"))
        Z, ZM = scaler.transform(Y), scaler.transform(M)
        s2 = scaler.scale**2
        for section, var in ((out, V), (out["caution"], VC)):
            section["standardized"][kind] = {
                o: output_metrics(Z[:, j], ZM[:, j], var[:, j] / s2[j])
                for j, o in enumerate(OUTPUTS)
            }
            section["original"][kind] = {
                o: output_metrics(Y[:, j], M[:, j], var[:, j]) for j, o in enumerate(OUTPUTS)
            }
        curves[kind] = {
            o: calibration_curve(Y[:, j], M[:, j], V[:, j]) for j, o in enumerate(OUTPUTS)
        }
    out["per_run_rmse"] = per_run
    out["support_deficit"] = deficits
    out["setup"] = {
        "runs": runs,
        "models": list(kinds),
        "train": "TRAIN-split samples of the other runs",
        "test": "every sample of the held-out run",
        "pooled": "metrics over the held-out predictions of all runs",
        "standardized": "with the full training split's label statistics, as the random split",
        "per_run_rmse": "original units, mg/L",
        "support_deficit": "mean data-support deficit of the held-out run (fold's training inputs)",
    }
    return out, curves


def calibration_table(curves: dict) -> pd.DataFrame:
    """Long table (model, output, expected, observed) of the calibration curves."""
    rows = [
        {"model": kind, "output": name, "expected": e, "observed": o}
        for kind, per_output in curves.items()
        for name, (expected, observed) in per_output.items()
        for e, o in zip(expected, observed, strict=True)
    ]
    return pd.DataFrame(rows, columns=["model", "output", "expected", "observed"])


# -- heat maps -----------------------------------------------------------------------------
def heatmap_grid(points: np.ndarray, resolution: int, padding: float) -> tuple[np.ndarray, ...]:
    """1-D grids over each column of ``points`` padded by ``padding`` of its range, >= 0."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = padding * (hi - lo)
    lo, hi = np.maximum(lo - pad, 0.0), hi + pad
    return tuple(np.linspace(a, b, resolution) for a, b in zip(lo, hi, strict=True))


def latent_std_maps(
    models: dict[str, IndependentOutputs], gx: np.ndarray, gy: np.ndarray
) -> dict[str, dict[str, np.ndarray]]:
    """``{output: {model: std}}`` with std of shape (len(gy), len(gx)), mg/L, latent only."""
    XX, YY = np.meshgrid(gx, gy)
    grid = np.column_stack([XX.ravel(), YY.ravel()])
    maps: dict[str, dict[str, np.ndarray]] = {name: {} for name in OUTPUTS}
    for kind, bundle in models.items():
        _, var = bundle.predict(grid, include_noise=False)
        for j, name in enumerate(OUTPUTS):
            maps[name][kind] = np.sqrt(np.maximum(var[:, j], 0.0)).reshape(XX.shape)
    return maps


# -- open-loop step response ---------------------------------------------------------------
def plant_steady_state(wwtp: WWTPSettings, F: float, Sf: float) -> np.ndarray:
    """Non-washout steady state (X, S) of the true plant at constant F (L/d), S_f (mg/L)."""
    system = contois_plant(wwtp.plant)
    rhs = system.rhs
    xs, us, ps = system.symbols()
    jac = ca.Function("plant_rhs_jacobian", [xs, us, ps], [ca.jacobian(rhs(xs, us, ps), xs)])

    def residual(x: np.ndarray) -> np.ndarray:
        return np.asarray(rhs(x, F, Sf), dtype=float).ravel()

    def jacobian(x: np.ndarray) -> np.ndarray:
        return np.asarray(jac(x, F, Sf), dtype=float)

    x, _, _, msg = fsolve(residual, np.array(wwtp.x_ref), fprime=jacobian, full_output=True)
    # Scale of the rates: the dilution of the influent, D S_f in mg/(L d).
    if x[0] <= 0 or np.max(np.abs(residual(x))) > 1e-9 * F / wwtp.plant.V * Sf:
        raise ValueError(f"no positive steady state of the plant at F={F}, S_f={Sf}: {msg}")
    return x


def step_response(
    wwtp: WWTPSettings, settings: EvaluationSettings, models: dict[str, IndependentOutputs]
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Noise-free step responses: (times (n+1,), initial state (2,), {system: states (n+1, 2)}).

    Systems: ``"plant"``, ``"nominal"`` and ``"nominal+<kind>"`` per model.
    """
    n = round(settings.step_days / wwtp.dt)
    if n < 1:
        raise ValueError(f"step_days {settings.step_days} is shorter than dt {wwtp.dt}")
    x0 = plant_steady_state(wwtp, settings.step_from, settings.step_influent)
    u, p = settings.step_to, settings.step_influent
    plant, f = plant_step(wwtp), nominal_step(wwtp)

    def nominal(x: np.ndarray) -> np.ndarray:
        return np.asarray(f(x, u, p), dtype=float).ravel()

    steps = {"plant": lambda x: np.asarray(plant(x, u, p), dtype=float).ravel(), "nominal": nominal}
    for kind, bundle in models.items():
        steps[f"nominal+{kind}"] = lambda x, b=bundle: nominal(x) + b.predict(x[None, :])[0][0]
    trajectories = {}
    for name, step in steps.items():
        xs = np.empty((n + 1, 2))
        xs[0] = x0
        for k in range(n):
            xs[k + 1] = step(xs[k]) if np.all(np.isfinite(xs[k])) else np.nan
        trajectories[name] = xs
    return np.arange(n + 1) * wwtp.dt, x0, trajectories


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def open_loop_metrics(
    t: np.ndarray, x0: np.ndarray, trajectories: dict[str, np.ndarray], settings: EvaluationSettings
) -> dict[str, Any]:
    """``{"setup": ..., "systems": {system: {state: {"final", "final_error", "rmse"}}}}``, mg/L.

    Non-finite values (a diverged model) are written as ``null``.
    """
    ref = trajectories["plant"]
    systems = {}
    for name, xs in trajectories.items():
        err = xs - ref
        systems[name] = {
            s: {
                "final": _finite_or_none(xs[-1, j]),
                "final_error": _finite_or_none(err[-1, j]),
                "rmse": _finite_or_none(np.sqrt(np.mean(err[:, j] ** 2))),
            }
            for j, s in enumerate(OUTPUTS)
        }
    setup = {
        "initial_state": dict(zip(OUTPUTS, x0.tolist(), strict=True)),
        "F_before": settings.step_from,
        "F_after": settings.step_to,
        "Sf": settings.step_influent,
        "days": float(t[-1]),
        "n_steps": len(t) - 1,
        "units": {"states": UNITS["X"], "F": UNITS["F"], "time": "d"},
        "final_error": "system - plant at the last sample",
        "rmse": "over all samples t = 0 .. days versus the plant",
    }
    return {"setup": setup, "systems": systems}


def open_loop_table(
    t: np.ndarray, trajectories: dict[str, np.ndarray], settings: EvaluationSettings
) -> pd.DataFrame:
    """Columns t [d], F [L/d], Sf [mg/L] and ``<state>_<system>`` [mg/L]."""
    table = {
        "t": t,
        "F": np.full(t.size, settings.step_to),
        "Sf": np.full(t.size, settings.step_influent),
    }
    for name, xs in trajectories.items():
        for j, s in enumerate(OUTPUTS):
            table[f"{s}_{name}"] = xs[:, j]
    return pd.DataFrame(table)


# -- multi-step predictive distributions --------------------------------------------------
def predictive_rollout(
    hm: HybridModel, x0: np.ndarray, u: float, p: float, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (n+1, nx) and covariance ``vech`` (n+1, nx(nx+1)/2) of ``n`` open-loop steps.

    Exactly the stochastic MPC's prediction: the mean by ``hm.mean_step()`` and the
    covariance by the linearized recursion ``hm.propagation().function()`` along that
    mean, from Σ_0 = 0 (the initial state is known).
    """
    step, prop = hm.mean_step(), hm.propagation().function()
    nx = x0.size
    means, sig = np.empty((n + 1, nx)), np.zeros((n + 1, nx * (nx + 1) // 2))
    means[0] = x0
    for k in range(n):
        x = means[k]
        if not np.all(np.isfinite(x)):
            means[k + 1], sig[k + 1] = np.nan, np.nan
            continue
        means[k + 1] = np.asarray(step(x, u, p), dtype=float).ravel()
        sig[k + 1] = np.asarray(prop(x, u, p, sig[k]), dtype=float).ravel()
    return means, sig


def state_std(sigma_vech: np.ndarray, nx: int) -> np.ndarray:
    """Standard deviation of each state (n, nx) from covariance ``vech`` rows (n, n_vech)."""
    from bayesmpc import vech_indices

    idx = vech_indices(nx)
    cols = [idx.index((i, i)) for i in range(nx)]
    return np.sqrt(np.maximum(sigma_vech[:, cols], 0.0))


def band_coverage(plant: np.ndarray, mean: np.ndarray, std: np.ndarray, level: float) -> float:
    """Fraction of samples k = 1..n where the plant lies in ``mean ± Φ⁻¹((1+level)/2) std``."""
    from scipy.stats import norm

    q = float(norm.ppf(0.5 + level / 2))
    err, half = np.abs(plant[1:] - mean[1:]), q * std[1:]
    ok = np.isfinite(err) & (err <= half * (1 + 1e-12))
    return float(np.mean(ok))


def steady_state_range(data_dir: str | os.PathLike, after: float) -> tuple[float, float]:
    """Range (L/d) of F over the TRAIN split's samples with t >= ``after`` (d).

    A data set shorter than ``after`` (a quick run) falls back to every training sample.
    """
    table, _ = load_dataset(data_dir)
    train = table[table["split"] == "train"]
    part = train[train["t"] >= after]
    if part.empty:
        part = train
    return float(part["F"].min()), float(part["F"].max())


def step_band_study(
    wwtp: WWTPSettings,
    settings: EvaluationSettings,
    models: dict[str, IndependentOutputs],
    F_range: tuple[float, float],
    horizon: int = 32,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Open-loop steps to every ``settings.step_targets``, with each hybrid model's band.

    ``horizon`` (the closed-loop MPC horizon, steps) adds ``std_at_horizon`` (and
    ``_caution``): the state standard deviation after that many steps, the one behind
    the stochastic MPC's last back-off, ``Φ⁻¹(p) std``.

    Returns ``(metrics, table)``. ``metrics = {"setup": ..., "targets": {F: entry}}``
    where ``entry`` has ``F``, ``outside_data``, ``plant_steady_state``,
    ``support_deficit`` (of the plant's steady state, per model) and ``systems``:
    ``{"nominal": {state: {"rmse", "final_error"}}, "nominal+<kind>": {state: {"rmse",
    "final_error", "coverage", "coverage_caution", "coverage_latent",
    "coverage_caution_latent", "mean_std", "mean_std_caution", "final_std",
    "final_std_caution"}}}`` (mg/L; coverage over t = dt .. step_days; ``_latent``:
    the band without the process noise Σ^w, i.e. the learned model's own uncertainty).
    ``table`` holds every trajectory in long form.
    """
    from bayesmpc.case_studies.wwtp.closed_loop import hybrid_model

    n = round(settings.step_days / wwtp.dt)
    t = np.arange(n + 1) * wwtp.dt
    level = settings.band_level
    targets: dict[str, Any] = {}
    rows = []
    for F in settings.step_targets:
        sub = EvaluationSettings(**{**settings.to_dict(), "step_to": float(F)})
        _, x0, traj = step_response(wwtp, sub, {})
        plant, nominal = traj["plant"], traj["nominal"]
        xs_ss = plant_steady_state(wwtp, float(F), settings.step_influent)
        systems: dict[str, Any] = {
            "nominal": {
                s: {
                    "rmse": _finite_or_none(np.sqrt(np.mean((nominal[:, j] - plant[:, j]) ** 2))),
                    "final_error": _finite_or_none(nominal[-1, j] - plant[-1, j]),
                }
                for j, s in enumerate(OUTPUTS)
            }
        }
        deficits = {}
        base = {"target_F": float(F), "t": t}
        rows.append(
            pd.DataFrame(
                {
                    **base,
                    "system": "plant",
                    "caution": False,
                    **{f"{s}_mean": plant[:, j] for j, s in enumerate(OUTPUTS)},
                    **{f"{s}_std": 0.0 for s in OUTPUTS},
                }
            )
        )
        rows.append(
            pd.DataFrame(
                {
                    **base,
                    "system": "nominal",
                    "caution": False,
                    **{f"{s}_mean": nominal[:, j] for j, s in enumerate(OUTPUTS)},
                    **{f"{s}_std": 0.0 for s in OUTPUTS},
                }
            )
        )
        for kind, bundle in models.items():
            entry: dict[str, dict[str, Any]] = {s: {} for s in OUTPUTS}
            for caution, noise in ((False, True), (True, True), (False, False), (True, False)):
                hm = hybrid_model(wwtp, bundle, caution=caution)
                if not noise:
                    hm = replace(hm, sigma_w=np.zeros_like(hm.sigma_w))
                mean, sig = predictive_rollout(hm, x0, float(F), settings.step_influent, n)
                std = state_std(sig, len(OUTPUTS))
                tag = ("_caution" if caution else "") + ("" if noise else "_latent")
                if not noise:
                    for j, s in enumerate(OUTPUTS):
                        entry[s][f"coverage{tag}"] = band_coverage(
                            plant[:, j], mean[:, j], std[:, j], level
                        )
                    continue
                for j, s in enumerate(OUTPUTS):
                    err = mean[:, j] - plant[:, j]
                    entry[s]["rmse"] = _finite_or_none(np.sqrt(np.mean(err**2)))
                    entry[s]["final_error"] = _finite_or_none(err[-1])
                    entry[s][f"coverage{tag}"] = band_coverage(
                        plant[:, j], mean[:, j], std[:, j], level
                    )
                    entry[s][f"mean_std{tag}"] = _finite_or_none(np.mean(std[1:, j]))
                    entry[s][f"final_std{tag}"] = _finite_or_none(std[-1, j])
                    entry[s][f"std_at_horizon{tag}"] = _finite_or_none(std[min(horizon, n), j])
                rows.append(
                    pd.DataFrame(
                        {
                            **base,
                            "system": f"nominal+{kind}",
                            "caution": caution,
                            **{f"{s}_mean": mean[:, j] for j, s in enumerate(OUTPUTS)},
                            **{f"{s}_std": std[:, j] for j, s in enumerate(OUTPUTS)},
                        }
                    )
                )
            systems[f"nominal+{kind}"] = entry
            if bundle.support is not None:
                deficits[kind] = float(bundle.support.deficit(xs_ss[None, :])[0])
        targets[f"{float(F):g}"] = {
            "F": float(F),
            "outside_data": not (F_range[0] <= F <= F_range[1]),
            "plant_steady_state": dict(zip(OUTPUTS, xs_ss.tolist(), strict=True)),
            "support_deficit": deficits,
            "systems": systems,
        }
    setup = {
        "F_before": settings.step_from,
        "Sf": settings.step_influent,
        "days": float(t[-1]),
        "n_steps": n,
        "band_level": level,
        "horizon_steps": min(horizon, n),
        "steady_state_F_range": list(F_range),
        "steady_after_days": settings.steady_after,
        "units": {"states": UNITS["X"], "F": UNITS["F"], "time": "d"},
        "band": (
            "mean by HybridModel.mean_step, covariance by HybridModel.propagation() "
            "(the stochastic MPC's linearized recursion, incl. process noise Σ^w), Σ_0 = 0"
        ),
        "coverage": "fraction of samples t = dt .. days with the noise-free plant in the band",
        "caution": "variance inflated by the data support (bayesmpc.learning.support)",
        "outside_data": "target F outside the F range of the training samples at t >= steady_after",
        "support_deficit": "deficit (0 on the data .. 1 far) of the plant's steady state at F",
    }
    return {"setup": setup, "targets": targets}, pd.concat(rows, ignore_index=True)


# -- orchestration -------------------------------------------------------------------------
def dataset_wwtp(data_dir: str | os.PathLike) -> WWTPSettings:
    """The case-study settings recorded in a data set's ``dataset.json``."""
    _, meta = load_dataset(data_dir)
    try:
        return WWTPSettings.from_dict(meta["settings"]["wwtp"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{Path(data_dir) / 'dataset.json'} lacks settings.wwtp") from exc


def _calibration_plot(curves: dict, standardized: dict, fig_dir: Path) -> list[Path]:
    from bayesmpc import calibration_figure, save_figure

    panels = {
        f"d_{o}": {
            MODEL_LABELS[k]: (*curves[k][o], standardized[k][o]["miscalibration_area"])
            for k in curves
        }
        for o in OUTPUTS
    }
    n_test = next(iter(standardized.values()))[OUTPUTS[0]]["n_test"]
    fig = calibration_figure(
        panels,
        titles={f"d_{o}": f"residual d_{o} ({_STATE_NAMES[o]})" for o in OUTPUTS},
        title=f"Calibration on the test set (n = {n_test}, predictive variance incl. noise)",
    )
    return save_figure(fig, fig_dir / "calibration")


def trained_points(bundle: IndependentOutputs, X_train: np.ndarray) -> tuple[np.ndarray, str]:
    """(points in original units, label) a model was fitted on: the exact GP's subset, else all."""
    first = bundle.models[0]
    if first.kind == "gp":
        Xg = first.training_inputs
        return Xg, f"exact GP's training subset ({len(Xg)} points)"
    return X_train, f"training points ({len(X_train)})"


def inducing_points(bundle: IndependentOutputs) -> np.ndarray | None:
    """The sparse GP's inducing inputs of its first output (original units), else None."""
    first = bundle.models[0]
    if first.kind != "sparse-gp":
        return None
    return first.feature_standardizer.inverse(first.inducing_inputs)


def _heatmap_plot(
    models: dict[str, IndependentOutputs],
    X_all: np.ndarray,
    X_train: np.ndarray,
    settings: EvaluationSettings,
    fig_dir: Path,
    zoom: np.ndarray | None = None,
) -> list[Path]:
    """Heat maps over the data's range, or over a zoom around the points ``zoom`` (n, 2)."""
    from bayesmpc import save_figure, std_heatmaps_figure

    if zoom is None:
        gx, gy = heatmap_grid(X_all, settings.heatmap_resolution, settings.heatmap_padding)
    else:
        steady = X_all[
            (X_all[:, 0] >= zoom[:, 0].min() - 100) & (X_all[:, 1] <= zoom[:, 1].max() + 50)
        ]
        gx, gy = heatmap_grid(
            np.vstack([zoom, steady]), settings.heatmap_resolution, settings.heatmap_padding
        )
    maps = latent_std_maps(models, gx, gy)
    points, markers, contour = {}, {}, {}
    XX, YY = np.meshgrid(gx, gy)
    grid = np.column_stack([XX.ravel(), YY.ravel()])
    for kind, bundle in models.items():
        label = MODEL_LABELS[kind]
        points[label] = trained_points(bundle, X_train)
        inducing = inducing_points(bundle)
        if zoom is not None:
            markers[label] = (zoom, "plant steady states of the step targets")
        elif inducing is not None:
            markers[label] = (inducing, "sparse GP inducing inputs")
        if bundle.support is not None:
            field = bundle.support.deficit(grid).reshape(XX.shape)
            contour[label] = (field, 0.5, "data-support deficit δ = 0.5 (caution boundary)")
    fig = std_heatmaps_figure(
        gx,
        gy,
        {f"d_{o}": {MODEL_LABELS[k]: maps[o][k] for k in models} for o in OUTPUTS},
        points,
        xlabel=f"biomass X [{UNITS['X']}]",
        ylabel=f"substrate S [{UNITS['S']}]",
        units=UNITS["X"],
        markers=markers,
        contour=contour,
        title="Predictive standard deviation (latent, without noise)"
        + ("" if zoom is None else ": zoom on the steady states"),
    )
    return save_figure(fig, fig_dir / ("std_heatmaps" if zoom is None else "std_heatmaps_zoom"))


def _step_plot(
    t: np.ndarray,
    trajectories: dict[str, np.ndarray],
    settings: EvaluationSettings,
    fig_dir: Path,
) -> list[Path]:
    from bayesmpc import save_figure, step_response_figure

    labels = {"plant": "true plant (Contois)", "nominal": "nominal (Monod)"}
    labels.update({f"nominal+{k}": f"nominal + {v} mean" for k, v in MODEL_LABELS.items()})
    fig = step_response_figure(
        t,
        {labels[name]: xs for name, xs in trajectories.items()},
        state_labels=(f"biomass X [{UNITS['X']}]", f"substrate S [{UNITS['S']}]"),
        u_before=settings.step_from,
        u_after=settings.step_to,
        u_label=f"flow F [{UNITS['F']}]",
        note=(
            f"F: {settings.step_from:.3g} → {settings.step_to:.3g} {UNITS['F']} at t = 0; "
            f"$S_f$ = {settings.step_influent:g} {UNITS['Sf']} constant; no noise"
        ),
    )
    return save_figure(fig, fig_dir / "step_response")


def _band_plots(
    steps: dict,
    table: pd.DataFrame,
    models: dict[str, IndependentOutputs],
    settings: EvaluationSettings,
    F_range: tuple[float, float],
    fig_dir: Path,
) -> list[Path]:
    from bayesmpc import save_figure
    from bayesmpc.case_studies.wwtp.step_figures import step_bands_figure, step_targets_figure

    paths = []
    for state in OUTPUTS:
        fig = step_bands_figure(
            table,
            state,
            list(models),
            MODEL_LABELS,
            steps["targets"],
            settings.band_level,
            ylabel=f"{_STATE_NAMES[state]} {state} [{UNITS[state]}]",
            F_unit=UNITS["F"],
        )
        paths += save_figure(fig, fig_dir / f"step_bands_{state}")
    fig = step_targets_figure(
        steps["targets"],
        list(models),
        MODEL_LABELS,
        F_range,
        "X",
        UNITS["X"],
        settings.band_level,
        F_unit=UNITS["F"],
    )
    return paths + save_figure(fig, fig_dir / "step_targets")


def evaluate_run(
    run_dir: str | os.PathLike,
    config: CaseStudyConfig | None = None,
    models: Sequence[str] | None = None,
    data_dir: str | os.PathLike | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Evaluate the trained models of ``run_dir`` and write the files listed in the module doc.

    ``models`` restricts the kinds (default: every kind present); ``data_dir`` is the
    data set directory (default ``run_dir``); ``config`` supplies
    ``config.evaluation`` (default settings if None). Returns the metrics dict.
    """
    run_dir = Path(run_dir)
    data_dir = Path(data_dir) if data_dir is not None else run_dir
    settings = getattr(config, "evaluation", None) or EvaluationSettings()
    bundles = load_models(run_dir, models)
    if not bundles:
        raise MissingInputError(
            f"no trained model in {run_dir} (looked for {', '.join(MODEL_KINDS)}/model.json); "
            "run `bayesmpc train` first"
        )
    wwtp = dataset_wwtp(data_dir)
    X_train, Y_train = training_arrays(data_dir, "train")
    X_test, Y_test = training_arrays(data_dir, "test")
    if X_test.shape[0] == 0:
        raise ValueError(f"the data set in {data_dir} has no test split")
    scaler = Standardizer.fit(Y_train, name="training labels")
    standardized, original, curves = split_metrics(bundles, X_test, Y_test, scaler)
    for kind, bundle in bundles.items():
        ensure_support(bundle, run_dir / kind, data_dir)
    step = step_response(wwtp, settings, bundles)
    F_range = steady_state_range(data_dir, settings.steady_after)
    horizon = getattr(getattr(config, "mpc", None), "horizon", 32)
    steps, steps_table = step_band_study(wwtp, settings, bundles, F_range, horizon)
    loro = loro_curves = None
    loro_kinds = [k for k in bundles if k in settings.leave_one_run_out_models]
    if settings.leave_one_run_out and loro_kinds:
        loro, loro_curves = leave_one_run_out(
            data_dir,
            loro_kinds,
            {k: model_training_settings(run_dir, k) for k in loro_kinds},
            scaler,
        )
    metrics: dict[str, Any] = {
        **standardized,
        "standardized": standardized,
        "original": original,
        "open_loop": open_loop_metrics(step[0], step[1], step[2], settings),
        "open_loop_steps": steps,
        **({"leave_one_run_out": loro} if loro is not None else {}),
        "meta": {
            "models": list(bundles),
            "outputs": list(OUTPUTS),
            "metrics": list(METRIC_KEYS),
            "include_noise": True,
            "coverage_level": COVERAGE_LEVEL,
            "label_standardizer": {
                "outputs": [f"d_{o}" for o in OUTPUTS],
                "mean": scaler.mean,
                "scale": scaler.scale,
                "units": UNITS["X"],
            },
            "original_units": {"rmse": UNITS["X"], "nll": f"nats, densities per {UNITS['X']}"},
            "evaluation_settings": settings.to_dict(),
        },
    }
    atomic_write_text(run_dir / "calibration.csv", calibration_table(curves).to_csv(index=False))
    if loro_curves is not None:
        atomic_write_text(
            run_dir / "calibration_loro.csv", calibration_table(loro_curves).to_csv(index=False)
        )
    atomic_write_text(
        run_dir / "open_loop.csv",
        open_loop_table(step[0], step[2], settings).to_csv(index=False, float_format="%.10g"),
    )
    atomic_write_text(
        run_dir / "open_loop_steps.csv", steps_table.to_csv(index=False, float_format="%.10g")
    )
    if figures:
        fig_dir = run_dir / "figures"
        _band_plots(steps, steps_table, bundles, settings, F_range, fig_dir)
        _calibration_plot(curves, standardized, fig_dir)
        X_all = np.vstack([X_train, X_test])
        _heatmap_plot(bundles, X_all, X_train, settings, fig_dir)
        targets = np.array(
            [list(e["plant_steady_state"].values()) for e in steps["targets"].values()]
        )
        _heatmap_plot(bundles, X_all, X_train, settings, fig_dir, zoom=targets)
        _step_plot(step[0], step[2], settings, fig_dir)
    write_json(run_dir / "metrics.json", metrics)
    return metrics
