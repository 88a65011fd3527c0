"""bayesmpc: learning-supported stochastic model predictive control on CasADi.

A known nominal model plus a learned mismatch model with uncertainty (Gaussian process
or Bayesian neural network by probabilistic backpropagation), inside a stochastic MPC
that propagates that uncertainty and tightens chance constraints.

The names in ``__all__`` are the pieces a user composes; they are imported on first
use (``import bayesmpc`` stays cheap):

>>> import bayesmpc
>>> "MPC" in bayesmpc.__all__
True

An MPC's weights, bounds, horizon, chance constraints and solver are one settings
object, :class:`MPCSettings` (its solver a nested :class:`SolverSettings`):

>>> from bayesmpc import MPCSettings, SolverSettings
>>> s = MPCSettings(horizon=20, Q=(1.0,), R=(0.1,), solver=SolverSettings(name="rti"))
>>> s.solver.name, s.probability
('rti', 0.95)
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # systems
    "System": "bayesmpc.systems.base",
    "discretize": "bayesmpc.systems.base",
    "discretize_linear": "bayesmpc.systems.base",
    "reference_integrator": "bayesmpc.systems.base",
    # learned mismatch models
    "Regressor": "bayesmpc.learning.base",
    "Standardizer": "bayesmpc.learning.scaling",
    "ExactGP": "bayesmpc.learning.gp",
    "SparseGP": "bayesmpc.learning.sparse_gp",
    "PBPNetwork": "bayesmpc.learning.pbp",
    "IndependentOutputs": "bayesmpc.learning.multi_output",
    "GPSettings": "bayesmpc.learning.settings",
    "SparseGPSettings": "bayesmpc.learning.settings",
    "PBPSettings": "bayesmpc.learning.settings",
    "ModelSettings": "bayesmpc.learning.settings",
    "known_kinds": "bayesmpc.learning.registry",
    "build_regressor": "bayesmpc.learning.registry",
    "load_models": "bayesmpc.learning.bundles",
    "ModelFiles": "bayesmpc.learning.bundles",
    "support_from_training": "bayesmpc.learning.support",
    # accuracy and calibration of learned models
    "rmse": "bayesmpc.learning.metrics",
    "gaussian_nll": "bayesmpc.learning.metrics",
    "interval_coverage": "bayesmpc.learning.metrics",
    "calibration_curve": "bayesmpc.learning.metrics",
    "miscalibration_area": "bayesmpc.learning.metrics",
    # disturbance models
    "DisturbanceModel": "bayesmpc.disturbances.base",
    "Forecast": "bayesmpc.disturbances.base",
    "ConstantForecast": "bayesmpc.disturbances.base",
    "KnownFuture": "bayesmpc.disturbances.base",
    "GaussianProcessForecast": "bayesmpc.disturbances.gp_forecast",
    "TimeKernel": "bayesmpc.disturbances.gp_forecast",
    # control
    "HybridModel": "bayesmpc.control.hybrid",
    "state_features": "bayesmpc.control.hybrid",
    "CovariancePropagation": "bayesmpc.control.propagation",
    "vech_indices": "bayesmpc.control.propagation",
    "TrackingOCP": "bayesmpc.control.ocp",
    "coarse_grid": "bayesmpc.control.coarse",
    "repeat_step": "bayesmpc.control.coarse",
    "MPC": "bayesmpc.control.mpc",
    "RELAXED_STATUS": "bayesmpc.control.mpc",
    "MPCSettings": "bayesmpc.control.settings",
    "SolverSettings": "bayesmpc.control.settings",
    "SOLVERS": "bayesmpc.control.solvers",
    "lqr_gain": "bayesmpc.control.feedback",
    "linearize": "bayesmpc.control.feedback",
    # simulation and evaluation
    "simulate": "bayesmpc.simulation.closed_loop",
    "Trajectory": "bayesmpc.simulation.trajectory",
    "gaussian_noise": "bayesmpc.simulation.noise",
    "classify_violations": "bayesmpc.simulation.diagnosis",
    "standardized_errors": "bayesmpc.simulation.diagnosis",
    "calibration_counts": "bayesmpc.simulation.diagnosis",
    "merge_counts": "bayesmpc.simulation.diagnosis",
    "calibration_summary": "bayesmpc.simulation.diagnosis",
    "LeastViolationPlanner": "bayesmpc.simulation.oracle",
    # Monte Carlo on Dask
    "run_monte_carlo": "bayesmpc.montecarlo.engine",
    "MonteCarloRun": "bayesmpc.montecarlo.engine",
    "MonteCarloIncompleteError": "bayesmpc.montecarlo.engine",
    "read_runs": "bayesmpc.montecarlo.runlog",
    "finished_runs": "bayesmpc.montecarlo.runlog",
    "fingerprint": "bayesmpc.montecarlo.runlog",
    "callable_name": "bayesmpc.montecarlo.runlog",
    "clopper_pearson_interval": "bayesmpc.montecarlo.intervals",
    "proportion": "bayesmpc.montecarlo.intervals",
    "CONFIDENCE": "bayesmpc.montecarlo.intervals",
    "wilson_interval": "bayesmpc.montecarlo.intervals",
    "run_bootstrap_interval": "bayesmpc.montecarlo.intervals",
    "median_summary": "bayesmpc.montecarlo.crossover",
    "bootstrap_crossover": "bayesmpc.montecarlo.crossover",
    # figures and reports
    "styled_figure": "bayesmpc.report.figures",
    "save_figure": "bayesmpc.report.figures",
    "calibration_figure": "bayesmpc.report.figures",
    "std_heatmaps_figure": "bayesmpc.report.figures",
    "step_response_figure": "bayesmpc.report.figures",
    "campaign_figure": "bayesmpc.report.figures",
    "tradeoff_figure": "bayesmpc.report.figures",
    "Block": "bayesmpc.report.document",
    "Table": "bayesmpc.report.document",
    "Figure": "bayesmpc.report.document",
    "fmt": "bayesmpc.report.document",
    "write_document": "bayesmpc.report.document",
    # artifacts
    "write_json": "bayesmpc.io",
    "read_json": "bayesmpc.io",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    """Import an exported name on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'bayesmpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
