"""Closed-loop trajectories: arrays plus metadata, with pandas, persistence and plots."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_ARRAYS = ("t", "x", "u", "p", "solve_time_s", "success", "iterations", "slack_max")
_DIAGNOSTICS = ("predicted_next", "predicted_next_std", "slack_next")


@dataclass(frozen=True)
class Trajectory:
    """A simulated closed loop of ``n`` steps.

    ``t`` (n+1,) in the system's time unit; ``x`` (n+1, nx) states; ``u`` (n, nu)
    inputs; ``p`` (n, np) parameters in force (disturbances); ``solve_time_s``
    (seconds), ``success``, ``iterations`` and ``slack_max`` (n,) per-step solver
    statistics. States, inputs and parameters are in the system's units.

    Example
    -------
    Usually returned by :func:`simulate`; here built by hand for two steps of a tank
    level ``h`` (m) under an inflow ``q`` (m/min), sampled every minute:

    >>> import numpy as np
    >>> from bayesmpc import Trajectory
    >>> traj = Trajectory(
    ...     t=np.array([0.0, 1.0, 2.0]), x=np.array([[1.0], [1.1], [1.15]]),
    ...     u=np.array([[0.6], [0.6]]), p=np.zeros((2, 0)), solve_time_s=np.full(2, 1e-3),
    ...     success=np.ones(2, bool), iterations=np.full(2, 4), slack_max=np.zeros(2),
    ...     state_names=("h",), input_names=("q",), param_names=(),
    ... )
    >>> traj.to_pandas()[["t", "h", "q"]].to_numpy().tolist()
    [[0.0, 1.0, 0.6], [1.0, 1.1, 0.6], [2.0, 1.15, nan]]
    >>> fig = traj.plot(units={"h": "m", "q": "m/min"}, time_unit="min")
    >>> [ax.get_ylabel() for ax in fig.axes]
    ['h [m]', 'q [m/min]']
    >>> import matplotlib.pyplot as plt
    >>> plt.close(fig)
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    p: np.ndarray
    solve_time_s: np.ndarray
    success: np.ndarray
    iterations: np.ndarray
    slack_max: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    param_names: tuple[str, ...]
    status: tuple[str, ...] = ()
    metadata: dict[str, Any] = field(default_factory=dict)
    predicted_next: np.ndarray | None = None
    predicted_next_std: np.ndarray | None = None
    slack_next: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.u.shape[0]
        if self.x.shape[0] != n + 1 or self.t.shape[0] != n + 1:
            raise ValueError(f"x and t need {n + 1} rows for {n} inputs, got {self.x.shape[0]}")
        nx = self.x.shape[1]
        for name, shape in (
            ("predicted_next", (n, nx)),
            ("predicted_next_std", (n, nx)),
            ("slack_next", (n,)),
        ):
            value = getattr(self, name)
            value = np.full(shape, np.nan) if value is None else np.asarray(value, float)
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)

    @property
    def n_steps(self) -> int:
        """Number of control steps."""
        return int(self.u.shape[0])

    @property
    def failures(self) -> int:
        """Number of failed solves."""
        return int(np.sum(~self.success.astype(bool)))

    def residuals(self, step: Any) -> np.ndarray:
        """What a model ``step`` missed: ``x_{k+1} - step(x_k, u_k, p_k)`` per step, (n, nx).

        ``step`` is a discrete model ``(x, u, p) -> x_next`` (a CasADi ``Function``,
        e.g. from :func:`discretize`) in the trajectory's units. These are the labels a
        mismatch model learns from closed-loop data (:class:`HybridModel`).

        Example: with a model that predicts no change, the residuals are the increments.

        >>> import casadi as ca
        >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
        >>> hold = ca.Function("hold", [x, u, p], [x])
        >>> traj = Trajectory(
        ...     t=np.array([0.0, 1.0, 2.0]), x=np.array([[1.0], [1.1], [1.15]]),
        ...     u=np.array([[0.6], [0.6]]), p=np.zeros((2, 0)), solve_time_s=np.full(2, 1e-3),
        ...     success=np.ones(2, bool), iterations=np.full(2, 4), slack_max=np.zeros(2),
        ...     state_names=("h",), input_names=("q",), param_names=(),
        ... )
        >>> traj.residuals(hold).round(3).tolist()
        [[0.1], [0.05]]
        """
        n = self.n_steps
        if n == 0:
            return np.zeros((0, self.x.shape[1]))
        predicted = np.array(step.map(n)(self.x[:-1].T, self.u.T, self.p.reshape(n, -1).T))
        return self.x[1:] - predicted.T.reshape(n, -1)

    def to_pandas(self):
        """One row per time point; inputs, parameters and statistics are NaN on the last row."""
        import pandas as pd

        n = self.n_steps
        data: dict[str, np.ndarray] = {"t": self.t}
        for i, name in enumerate(self.state_names):
            data[name] = self.x[:, i]

        def pad(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a.astype(float), [np.nan]])

        for i, name in enumerate(self.input_names):
            data[name] = pad(self.u[:, i])
        for i, name in enumerate(self.param_names):
            data[name] = pad(self.p[:, i])
        data["solve_time_ms"] = pad(self.solve_time_s * 1e3)
        data["success"] = pad(self.success.astype(float))
        data["iterations"] = pad(self.iterations.astype(float))
        data["slack_max"] = pad(self.slack_max)
        frame = pd.DataFrame(data)
        frame.attrs.update(self.metadata)
        assert len(frame) == n + 1
        return frame

    def save(self, path: str | os.PathLike) -> None:
        """Save to ``<path>.json`` + ``<path>.npz``."""
        from bayesmpc.io import save_artifact

        arrays = {k: getattr(self, k) for k in (*_ARRAYS, *_DIAGNOSTICS)}
        meta = {
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "param_names": list(self.param_names),
            "status": list(self.status),
            "metadata": self.metadata,
        }
        save_artifact(path, "trajectory", meta, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Trajectory:
        """Load a trajectory written by :meth:`save`."""
        from bayesmpc.io import load_artifact

        meta, arrays = load_artifact(path, "trajectory", finite=False)
        return cls(
            **{k: arrays[k] for k in _ARRAYS},
            **{k: arrays[k] for k in _DIAGNOSTICS if k in arrays},
            state_names=tuple(meta["state_names"]),
            input_names=tuple(meta["input_names"]),
            param_names=tuple(meta["param_names"]),
            status=tuple(meta["status"]),
            metadata=dict(meta["metadata"]),
        )

    def plot(self, units: dict[str, str] | None = None, time_unit: str = "d"):
        """States, inputs and parameters over time, one panel each; returns the figure."""
        from bayesmpc.report.figures import trajectory_figure

        return trajectory_figure([self], units=units or {}, time_unit=time_unit)
