"""Assembly of the wastewater case study from the general building blocks."""

from __future__ import annotations

import casadi as ca
import numpy as np

from bayesmpc import (
    MPC,
    CovariancePropagation,
    HybridModel,
    TrackingOCP,
    discretize,
    reference_integrator,
)
from bayesmpc.case_studies.wwtp.plant import (
    INPUTS,
    PARAMS,
    STATES,
    WWTPSettings,
    contois_plant,
    funnel_bounds,
    monod_model,
)

NAMES = (STATES, INPUTS, PARAMS)
UNITS = {"X": "mg/L", "S": "mg/L", "F": "L/d", "Sf": "mg/L"}


def nominal_step(settings: WWTPSettings) -> ca.Function:
    """Nominal Monod model discretized by RK4: f(x, u, S_f) -> x_next."""
    return discretize(monod_model(settings.plant), settings.dt, "rk4", settings.rk4_substeps)


def plant_model_step(settings: WWTPSettings) -> ca.Function:
    """True Contois plant discretized like the nominal model (RK4): a controller's model."""
    return discretize(contois_plant(settings.plant), settings.dt, "rk4", settings.rk4_substeps)


def plant_step(settings: WWTPSettings) -> ca.Function:
    """True Contois plant integrated by CVODES over one sampling interval."""
    return reference_integrator(contois_plant(settings.plant), settings.dt)


def tracking_ocp(
    settings: WWTPSettings,
    step: ca.Function,
    horizon: int,
    band: bool = False,
    propagation: CovariancePropagation | None = None,
    probability: float = 0.99,
    cost_trace: bool = False,
    soft_penalty: float = 1.0e4,
    tightening: str = "zero-order",
    linearized: HybridModel | None = None,
    edge_allocation: str = "split",
    backoff_multiplier: float = 1.0,
    stage_steps: tuple[int, ...] = (),
) -> TrackingOCP:
    """The case study's tracking OCP; ``band`` adds the soft biomass band constraint."""
    chance = np.array([probability]) if propagation is not None else np.zeros(0)
    return TrackingOCP(
        step=step,
        horizon=horizon,
        Q=np.array(settings.Q),
        Qt=np.array(settings.Qt),
        R=np.array(settings.R),
        Rc=np.array(settings.Rc),
        x_lb=np.array(settings.x_lb),
        x_ub=np.array(settings.x_ub),
        u_lb=np.array(settings.u_lb),
        u_ub=np.array(settings.u_ub),
        x_scale=np.array(settings.x_scale),
        u_scale=np.array(settings.u_scale),
        soft_states=(0,) if band else (),
        soft_penalty=soft_penalty,
        propagation=propagation,
        chance_probability=chance,
        edge_allocation=edge_allocation,
        backoff_multiplier=backoff_multiplier,
        cost_trace=cost_trace,
        tightening=tightening,
        linearized=linearized,
        stage_steps=stage_steps,
    )


def band_bounds(settings: WWTPSettings):
    """The biomass band as a function of stage times, for :class:`MPC`'s ``soft_bounds``.

    Before the band starts the soft constraint is inactive (±inf): only the hard box
    bounds hold, and a stochastic MPC does not tighten them.
    """

    def bounds(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = funnel_bounds(settings, times)
        active = np.asarray(times) >= settings.funnel.start_time
        lo = np.where(active, lo, -np.inf)
        hi = np.where(active, hi, np.inf)
        return lo[:, None], hi[:, None]

    return bounds


def nominal_mpc(
    settings: WWTPSettings,
    horizon: int,
    x_ref: np.ndarray | None = None,
    u_ref: np.ndarray | None = None,
    solver: str = "ipopt",
) -> MPC:
    """The nominal tracking MPC (also the training-data generator)."""
    ocp = tracking_ocp(settings, nominal_step(settings), horizon)
    return MPC(
        ocp,
        settings.dt,
        np.array(settings.x_ref if x_ref is None else x_ref),
        np.array(settings.u_ref if u_ref is None else u_ref),
        solver=solver,
    )
