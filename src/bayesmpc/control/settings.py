"""The settings of a tracking MPC: one object for the OCP, one nested for its solver.

:class:`MPCSettings` holds what :class:`~bayesmpc.TrackingOCP` needs from the user
(weights, bounds, scales, horizon and stage grid, chance-constraint design);
:class:`SolverSettings` what :class:`~bayesmpc.MPC` needs to solve it. Both are frozen
``Settings`` dataclasses (validated on construction, TOML/JSON round trip).
The sizes of the per-state and per-input fields are checked against the system when an
OCP is built from them (:meth:`MPCSettings.state_vectors`, ``TrackingOCP.from_settings``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bayesmpc.control.coarse import coarse_grid
from bayesmpc.control.ocp import EDGE_ALLOCATIONS, TIGHTENINGS
from bayesmpc.control.solvers import HESSIANS, SOLVERS
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import (
    check_bool,
    check_choice,
    check_int,
    check_nonnegative,
    check_positive,
    check_probability,
)

LEARNED_MEANS = ("linearized", "exact")
"""How a hybrid model's learned mean enters the NLP: ``linearized`` (first order along
the shifted last plan, evaluated once per step) or ``exact`` (inlined in every stage)."""

STATE_FIELDS = ("Q", "Qt", "x_lb", "x_ub", "x_scale")
"""Fields of :class:`MPCSettings` with one entry per state (nx)."""
INPUT_FIELDS = ("R", "Rc", "u_lb", "u_ub", "u_scale")
"""Fields of :class:`MPCSettings` with one entry per input (nu)."""


@dataclass(frozen=True)
class SolverSettings(Settings):
    """How :class:`~bayesmpc.MPC` solves its OCP at every step.

    Example
    -------
    >>> from bayesmpc import SolverSettings
    >>> s = SolverSettings(name="rti", jit=True)
    >>> s.name, s.max_iter, s.passes
    ('rti', 100, 1)
    >>> SolverSettings(name="fast")
    Traceback (most recent call last):
    ...
    ValueError: unknown solver name 'fast'; expected one of ipopt, rti, ...
    """

    name: str = setting(
        "ipopt",
        "ipopt (the NLP solved to convergence) or rti / rti-<qp> (real-time iteration: one "
        "Gauss-Newton SQP step per MPC step, a few in strong transients, IPOPT on its failed "
        "or poor steps); bayesmpc.SOLVERS lists them",
    )
    max_iter: int = setting(100, "IPOPT iteration limit per solve (also the RTI's fallback)")
    tol: float = setting(1e-6, "IPOPT convergence tolerance, in the NLP's scaled units")
    hessian: str = setting(
        "exact", "IPOPT Hessian: exact (second derivatives by AD) or limited-memory (L-BFGS)"
    )
    jit: bool = setting(
        False, "compile the learned model's per-stage terms with the C compiler (~10 s once)"
    )
    passes: int = setting(
        1,
        "linearize-and-solve passes per step (linearized mean / zero-order tightening); "
        "each pass re-evaluates the learned terms at the last solution",
    )

    def validate(self) -> None:
        check_choice("solver name", self.name, SOLVERS)
        check_int("max_iter", self.max_iter, minimum=1)
        check_positive("tol", self.tol)
        check_choice("hessian", self.hessian, HESSIANS)
        check_bool("jit", self.jit)
        check_int("passes", self.passes, minimum=1)


@dataclass(frozen=True)
class MPCSettings(Settings):
    """What a tracking MPC needs from its user: the OCP and, nested, its solver.

    Per-state fields (``Q``, ``Qt``, ``x_lb``, ``x_ub``, ``x_scale``) hold nx entries and
    per-input fields (``R``, ``Rc``, ``u_lb``, ``u_ub``, ``u_scale``) nu entries, in the
    system's units: weights in cost per unit squared, bounds and scales in state and
    input units. ``Q`` and ``R`` are required; an empty tuple elsewhere means its
    documented default (``Qt = Q``, ``Rc = 0``, no bounds, unit scales). Build the OCP
    with :meth:`TrackingOCP.from_settings <bayesmpc.TrackingOCP.from_settings>` and the
    controller with :meth:`MPC.from_settings <bayesmpc.MPC.from_settings>`.

    Example
    -------
    >>> from bayesmpc import MPCSettings, SolverSettings
    >>> s = MPCSettings(horizon=12, coarse_stages=2, coarse_factor=4, Q=(1.0,), R=(0.1,),
    ...                 u_lb=(-1.0,), u_ub=(1.0,), probability=0.9,
    ...                 solver=SolverSettings(name="rti"))
    >>> s.stage_steps
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 4, 4)
    >>> {k: v.tolist() for k, v in s.state_vectors(1).items()}
    {'Q': [1.0], 'Qt': [1.0], 'x_lb': [-inf], 'x_ub': [inf], 'x_scale': [1.0]}
    >>> s.state_vectors(2)
    Traceback (most recent call last):
    ...
    ValueError: MPCSettings.Q must have nx = 2 entries (one per state), got 1
    >>> MPCSettings.from_dict({"solver": {"name": "rti", "jit": True}}).solver.jit
    True
    """

    horizon: int = setting(20, "stages N of the plan (each one sampling interval unless coarse)")
    coarse_stages: int = setting(
        0,
        "how many of the last stages span coarse_factor sampling intervals each, input held "
        "(bayesmpc.coarse_grid): the plan then sees (N - c + c * coarse_factor) dt ahead",
    )
    coarse_factor: int = setting(4, "sampling intervals per coarse stage")
    Q: tuple[float, ...] = setting(
        (), "diagonal stage weight on the states (nx), cost per state unit squared; required"
    )
    Qt: tuple[float, ...] = setting(
        (), "diagonal terminal weight on the states (nx), cost per unit squared; empty: Q"
    )
    R: tuple[float, ...] = setting(
        (), "diagonal weight on the input deviation u - u_ref (nu), cost per unit squared; required"
    )
    Rc: tuple[float, ...] = setting(
        (), "diagonal weight on the input rate u_k - u_{k-1} (nu), cost per unit squared; empty: 0"
    )
    x_lb: tuple[float, ...] = setting((), "hard state lower bounds (nx), state units; empty: none")
    x_ub: tuple[float, ...] = setting((), "hard state upper bounds (nx), state units; empty: none")
    u_lb: tuple[float, ...] = setting((), "hard input lower bounds (nu), input units; empty: none")
    u_ub: tuple[float, ...] = setting((), "hard input upper bounds (nu), input units; empty: none")
    x_scale: tuple[float, ...] = setting(
        (), "typical state magnitudes (nx), state units: the NLP solves in x / x_scale; empty: 1"
    )
    u_scale: tuple[float, ...] = setting(
        (), "typical input magnitudes (nu), input units: the NLP solves in u / u_scale; empty: 1"
    )
    probability: float = setting(
        0.95,
        "chance-constraint probability p of every soft state's band (stochastic MPC): the "
        "back-offs, and the violation rate 1 - p a campaign checks",
    )
    edge_allocation: str = setting(
        "split",
        "two-sided band: split (each edge gets (1-p)/2, so P(inside) >= p by the union bound) "
        "or per-edge (each edge 1-p)",
    )
    backoff_multiplier: float = setting(
        1.0, "gamma: the back-offs are gamma * q * sigma (1 = the Gaussian theory)"
    )
    tightening: str = setting(
        "zero-order",
        "chance-constraint tightening: zero-order (back-offs along the last plan) or full "
        "(the covariance recursion inside the NLP)",
    )
    soft_penalty: float = setting(
        1.0e4, "exact (L1) penalty per unit slack of a soft constraint, slack in units of x_scale"
    )
    soft_quadratic: float = setting(
        1.0e2, "quadratic penalty per squared unit slack, slack in units of x_scale"
    )
    cost_trace: bool = setting(False, "add the trace terms of the expected quadratic cost")
    learned_mean: str = setting(
        "linearized",
        "learned mean in the NLP: exact (inlined) or linearized (first-order along the last plan)",
    )
    solver: SolverSettings = setting(SolverSettings(), "how the OCP is solved at every step")

    def validate(self) -> None:
        check_int("horizon", self.horizon, minimum=1)
        check_int("coarse_stages", self.coarse_stages, minimum=0)
        if self.coarse_stages >= self.horizon:
            raise ValueError(
                f"coarse_stages must be < horizon ({self.horizon}): the first stage is one "
                f"sampling interval, got {self.coarse_stages}"
            )
        check_int("coarse_factor", self.coarse_factor, minimum=1)
        for name in ("Q", "Qt", "R", "Rc"):
            for i, w in enumerate(getattr(self, name)):
                check_nonnegative(f"{name}[{i}]", w)
        for name in ("x_scale", "u_scale"):
            for i, w in enumerate(getattr(self, name)):
                check_positive(f"{name}[{i}]", w)
        for lb, ub in (("x_lb", "x_ub"), ("u_lb", "u_ub")):
            lo, hi = getattr(self, lb), getattr(self, ub)
            if any(math.isnan(v) for v in (*lo, *hi)):
                raise ValueError(f"{lb} and {ub} must not contain nan")
            if lo and hi and len(lo) != len(hi):
                raise ValueError(f"{lb} and {ub} must have the same length, got {lo} and {hi}")
            if lo and hi and any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{lb} must be <= {ub} entry by entry, got {lo} and {hi}")
        check_probability("probability", self.probability)
        check_choice("edge_allocation", self.edge_allocation, EDGE_ALLOCATIONS)
        check_nonnegative("backoff_multiplier", self.backoff_multiplier)
        check_choice("tightening", self.tightening, TIGHTENINGS)
        check_nonnegative("soft_penalty", self.soft_penalty)
        check_nonnegative("soft_quadratic", self.soft_quadratic)
        check_bool("cost_trace", self.cost_trace)
        check_choice("learned_mean", self.learned_mean, LEARNED_MEANS)
        if not isinstance(self.solver, SolverSettings):
            raise TypeError(f"solver must be a SolverSettings, got {type(self.solver).__name__}")

    @property
    def stage_steps(self) -> tuple[int, ...]:
        """Sampling intervals per stage (``TrackingOCP.stage_steps``)."""
        return coarse_grid(
            self.horizon - self.coarse_stages, self.coarse_stages, self.coarse_factor
        )

    @property
    def target_rate(self) -> float:
        """The violation rate per soft state the chance constraint promises, 1 − probability."""
        return 1.0 - self.probability

    def state_vectors(self, nx: int) -> dict[str, np.ndarray]:
        """The per-state fields as arrays (nx,), empty ones filled with their defaults.

        Raises ``ValueError`` naming the field if its size is not ``nx``.
        """
        check_int("nx", nx, minimum=1)
        fill = {
            "Qt": self.Q,
            "x_lb": (-np.inf,) * nx,
            "x_ub": (np.inf,) * nx,
            "x_scale": (1.0,) * nx,
        }
        return {name: self._vector(name, fill, nx, "nx", "state") for name in STATE_FIELDS}

    def input_vectors(self, nu: int) -> dict[str, np.ndarray]:
        """The per-input fields as arrays (nu,), empty ones filled with their defaults.

        Raises ``ValueError`` naming the field if its size is not ``nu``.
        """
        check_int("nu", nu, minimum=1)
        fill = {
            "Rc": (0.0,) * nu,
            "u_lb": (-np.inf,) * nu,
            "u_ub": (np.inf,) * nu,
            "u_scale": (1.0,) * nu,
        }
        return {name: self._vector(name, fill, nu, "nu", "input") for name in INPUT_FIELDS}

    def _vector(
        self, name: str, fill: dict[str, tuple[float, ...]], size: int, what: str, item: str
    ) -> np.ndarray:
        values = getattr(self, name) or fill.get(name, ())
        if len(values) != size:
            raise ValueError(
                f"MPCSettings.{name} must have {what} = {size} entries (one per {item}), "
                f"got {len(values)}"
            )
        return np.array(values, dtype=float)
