"""Closed-loop simulation of a plant under a controller."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import casadi as ca
import numpy as np
from tqdm.auto import tqdm

from bayesmpc import interrupt
from bayesmpc.simulation.trajectory import Trajectory
from bayesmpc.validation import as_finite_array, check_int, check_positive


class Controller(Protocol):
    """Anything with ``make_step(x, p, t) -> u``; ``stats`` (optional) describes the last step."""

    def make_step(self, x: np.ndarray, p: np.ndarray, t: float) -> np.ndarray: ...


def simulate(
    plant: ca.Function,
    controller: Controller,
    x0: np.ndarray,
    steps: int,
    dt: float,
    disturbance: Callable[[float], np.ndarray] | None = None,
    noise: np.ndarray | None = None,
    state_min: np.ndarray | None = None,
    names: tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]] | None = None,
    metadata: dict[str, Any] | None = None,
    progress: bool = False,
) -> Trajectory:
    """Run ``steps`` control steps of ``plant(x, u, p) -> x_next`` under ``controller``.

    The parameters ``p = disturbance(t)`` are held over each interval [t, t + dt] and
    passed to the controller. ``noise`` (steps, nx) is added to the state after each
    interval; the state is then clipped below at ``state_min`` (e.g. zero for
    concentrations). All states are measured exactly. ``dt`` is in the plant's time
    unit, ``noise`` and ``state_min`` in state units. Any object with ``make_step`` is
    a controller (an :class:`MPC`, or the proportional law below).

    Example
    -------
    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import simulate
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
    >>> plant = ca.Function("plant", [x, u, p], [0.9 * x + 0.5 * u + p])
    >>> class Proportional:
    ...     def make_step(self, x, p, t):
    ...         return 0.2 + 0.4 * (1.0 - x)  # steady input plus feedback towards x = 1
    >>> traj = simulate(plant, Proportional(), x0=[0.0], steps=30, dt=1.0,
    ...                 disturbance=lambda t: [0.0], names=(("x",), ("u",), ("p",)))
    >>> traj.n_steps, round(float(traj.x[-1, 0]), 3)
    (30, 1.0)
    """
    steps = check_int("steps", steps, minimum=1)
    dt = check_positive("dt", dt)
    nx, nu, npar = plant.size1_in(0), plant.size1_in(1), plant.size1_in(2)
    x = as_finite_array("x0", x0, shape=(nx,))
    if noise is None:
        noise = np.zeros((steps, nx))
    noise = as_finite_array("noise", noise, shape=(steps, nx))
    lower = None if state_min is None else as_finite_array("state_min", state_min, shape=(nx,))
    disturbance = disturbance or (lambda t: np.zeros(npar))

    xs = np.zeros((steps + 1, nx))
    us, ps = np.zeros((steps, nu)), np.zeros((steps, npar))
    times = dt * np.arange(steps + 1)
    solve_time, iters, slack = np.zeros(steps), np.zeros(steps, dtype=int), np.zeros(steps)
    success = np.ones(steps, dtype=bool)
    pred, pred_std = np.full((steps, nx), np.nan), np.full((steps, nx), np.nan)
    slack_next = np.full(steps, np.nan)
    status: list[str] = []
    xs[0] = x
    for k in tqdm(range(steps), disable=not progress, desc="closed loop", leave=False):
        t = times[k]
        p = np.atleast_1d(np.asarray(disturbance(t), dtype=float))
        u = np.atleast_1d(np.asarray(controller.make_step(x, p, t), dtype=float))
        interrupt.check()  # a Ctrl-C caught inside the solver still stops the loop
        stats = getattr(controller, "stats", None)
        if stats is not None:
            solve_time[k], iters[k] = stats.solve_time_s, stats.iterations
            success[k], slack[k] = stats.success, stats.slack_max
            status.append(stats.status)
            slack_next[k] = getattr(stats, "slack_next", np.nan)
            for store, name in ((pred, "predicted_next"), (pred_std, "predicted_next_std")):
                value = np.asarray(getattr(stats, name, ()), dtype=float)
                if value.shape == (nx,):
                    store[k] = value
        x = np.array(plant(x, u, p)).ravel() + noise[k]
        if lower is not None:
            x = np.maximum(x, lower)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"plant state became non-finite at step {k}: {x}")
        xs[k + 1], us[k], ps[k] = x, u, p
    sn, un, pn = names or (
        tuple(f"x{i}" for i in range(nx)),
        tuple(f"u{i}" for i in range(nu)),
        tuple(f"p{i}" for i in range(npar)),
    )
    return Trajectory(
        t=times,
        x=xs,
        u=us,
        p=ps,
        solve_time_s=solve_time,
        success=success,
        iterations=iters,
        slack_max=slack,
        state_names=sn,
        input_names=un,
        param_names=pn,
        status=tuple(status),
        metadata=dict(metadata or {}),
        predicted_next=pred,
        predicted_next_std=pred_std,
        slack_next=slack_next,
    )
