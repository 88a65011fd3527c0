"""Assembly of the wastewater case study from the general building blocks."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from bayesmpc import (
    MPC,
    MPCSettings,
    SolverSettings,
    TrackingOCP,
    Trajectory,
    discretize,
    reference_integrator,
    simulate,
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
BAND_STATES = (0,)
"""The soft (chance) constrained states: the biomass X, whose band is the funnel."""

MPC_SETTINGS = MPCSettings(
    horizon=32,
    Q=(10.0, 10.0),
    Qt=(10.0, 10.0),
    R=(1.0,),
    Rc=(5.0e3,),
    x_lb=(0.0, 0.0),
    x_ub=(math.inf, math.inf),
    u_lb=(0.0,),
    u_ub=(2.0,),
    x_scale=(1000.0, 100.0),
    u_scale=(1.0,),
    probability=0.99,
    soft_penalty=1.0e10,
    solver=SolverSettings(name="rti", jit=True),
)
"""The case study's MPC (``[mpc]`` of its configuration): the spec's weights, bounds and
horizon, the biomass band as a 99 % chance constraint with the exact penalty 1e10 per
scaled unit (1e7 per mg/L and step: above the cost of any plan that keeps the band, so
the band is left only where no plan over the horizon keeps it; 1e7 traded the band for
tracking cost), solved by the real-time iteration with compiled learned terms."""


def nominal_step(settings: WWTPSettings) -> ca.Function:
    """Nominal Monod model discretized by RK4: f(x, u, S_f) -> x_next."""
    return discretize(monod_model(settings.plant), settings.dt, "rk4", settings.rk4_substeps)


def plant_model_step(settings: WWTPSettings) -> ca.Function:
    """True Contois plant discretized like the nominal model (RK4): a controller's model."""
    return discretize(contois_plant(settings.plant), settings.dt, "rk4", settings.rk4_substeps)


def plant_step(settings: WWTPSettings) -> ca.Function:
    """True Contois plant integrated by CVODES over one sampling interval."""
    return reference_integrator(contois_plant(settings.plant), settings.dt)


def simulate_plant(
    settings: WWTPSettings,
    controller,
    influent,
    noise: np.ndarray,
    steps: int,
    plant: ca.Function | None = None,
    **kwargs,
) -> Trajectory:
    """``steps`` closed-loop steps of ``controller`` on the noisy Contois plant from ``x0``.

    ``influent(t)`` is S_f (mg/L) at time t (d), ``noise`` the (steps, 2) additive
    process noise (mg/L); ``plant`` the plant step (default :func:`plant_step`, built
    anew); states are clipped at zero. ``kwargs`` go to :func:`bayesmpc.simulate`.
    """
    return simulate(
        plant if plant is not None else plant_step(settings),
        controller,
        np.array(settings.x0),
        steps,
        settings.dt,
        disturbance=lambda t: np.array([influent(t)]),
        noise=noise,
        state_min=np.zeros(2),
        names=NAMES,
        **kwargs,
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
    mpc: MPCSettings = MPC_SETTINGS,
) -> MPC:
    """The nominal tracking MPC (also the training-data generator).

    Weights, bounds, scales and IPOPT options from ``mpc``; its own ``horizon`` (of
    one-interval stages) and ``solver``, which the data generation sets
    (``DataSettings.horizon`` and ``solver``).
    """
    own = mpc.replace(horizon=horizon, coarse_stages=0, solver=mpc.solver.replace(name=solver))
    return MPC.from_settings(
        TrackingOCP.from_settings(nominal_step(settings), own),
        own,
        settings.dt,
        np.array(settings.x_ref if x_ref is None else x_ref),
        np.array(settings.u_ref if u_ref is None else u_ref),
    )
