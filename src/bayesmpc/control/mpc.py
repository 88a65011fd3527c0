"""Receding-horizon controllers built on one transcribed NLP, re-solved every step.

:class:`MPC` serves the nominal, the hybrid (certainty-equivalent) and the stochastic
MPC alike: they differ only in the :class:`~bayesmpc.control.ocp.TrackingOCP` they
solve. The NLP is built once; each step sets parameters and bounds, warm-starts from
the shifted previous solution and never rebuilds anything.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from bayesmpc.control.coarse import StagewiseTerms, segments
from bayesmpc.control.compile import BufferedFunction, maybe_jit
from bayesmpc.control.ocp import TrackingOCP, transcribe
from bayesmpc.control.propagation import vech_indices
from bayesmpc.control.solvers import build_solver
from bayesmpc.control.warm_start import Shift, shift_of
from bayesmpc.disturbances.base import DisturbanceModel
from bayesmpc.validation import as_finite_array, check_int, check_positive

if TYPE_CHECKING:
    from bayesmpc.control.settings import MPCSettings

RELAXED_STATUS = "; x_1 bounds relaxed"
"""Appended to a step's solver status (``MPC.stats.status``, ``Trajectory.status``) when
:meth:`MPC.make_step` retried it without the state bounds of the first predicted state.

Example
-------
``x⁺ = 0.1 x + 0.5 u`` with ``|x| ≤ 5`` and ``|u| ≤ 1``, measured at x = 100: no input
keeps x_1 = 10 + 0.5 u in bounds, but the rest of the plan can be, so the retry solves
and applies u = -1 (as far down as it goes).

>>> import casadi as ca
>>> import numpy as np
>>> from bayesmpc import MPC, RELAXED_STATUS, TrackingOCP
>>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
>>> step = ca.Function("f", [x, u, p], [0.1 * x + 0.5 * u])
>>> ocp = TrackingOCP(step=step, horizon=5, Q=[1.0], Qt=[1.0], R=[0.1], Rc=[0.0],
...                   x_lb=[-5.0], x_ub=[5.0], u_lb=[-1.0], u_ub=[1.0], x_scale=[1.0],
...                   u_scale=[1.0])
>>> mpc = MPC(ocp, dt=1.0, x_ref=[0.0], u_ref=[0.0])
>>> u0 = mpc.make_step(np.array([100.0]), np.zeros(0))
>>> mpc.stats.success, mpc.stats.relaxed, mpc.stats.status.endswith(RELAXED_STATUS)
(True, True, True)
>>> round(float(u0[0]), 3)
-1.0
"""

BoundsFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""Map times (d) of the horizon's stages to (lower, upper) bounds of the soft states."""


@dataclass
class StepStats:
    """What happened in the last ``make_step``.

    ``success`` (the applied input came from a solved plan), solver ``status`` and
    ``iterations``, the step's wall time ``solve_time_s`` (s); ``fallback`` (a failed
    step applied the shifted last plan or ``u_init``), ``solver_fallback`` (an RTI step
    re-solved by IPOPT), ``relaxed`` (retried without x_1's state bounds; see
    :data:`~bayesmpc.RELAXED_STATUS`); the soft states' slacks and the plan.
    """

    success: bool = True
    status: str = ""
    iterations: int = 0
    solve_time_s: float = 0.0
    fallback: bool = False
    solver_fallback: bool = False  # an RTI step re-solved by IPOPT
    relaxed: bool = False  # retried with x_1's state bounds removed (success: did it solve)
    slack_max: float = 0.0
    slack_next: float = float("nan")
    predicted_next: np.ndarray = field(default_factory=lambda: np.zeros(0))
    predicted_next_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    predicted_x: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    predicted_u: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    predicted_sigma: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


class MPC:
    """A tracking MPC: ``make_step(x, p, t) -> u``.

    Parameters
    ----------
    ocp:
        The problem description (dynamics, weights, bounds, optional uncertainty).
    dt:
        Sampling interval in the system's time unit, used to time the soft bounds.
    x_ref, u_ref:
        References; change them with :meth:`set_reference`.
    soft_bounds:
        Optional function of the stage times giving time-varying bounds on the
        soft states (e.g. a band that is known over the whole horizon).
    solver:
        One of :data:`~bayesmpc.SOLVERS`: ``"ipopt"``, or ``"rti"`` /
        ``"rti-<qp>"`` (real-time iteration, IPOPT on its failed or poor steps).
    solver_options:
        Options of the RTI solvers (``bayesmpc.control.solvers.RTI_OPTIONS``).
    max_iter, tol, hessian:
        IPOPT iteration limit, tolerance and Hessian (``"exact"`` or ``"limited-memory"``).
    jit:
        Compile the learned model's per-stage terms with the C compiler (once, ~10 s).
    passes:
        Linearize-and-solve passes per step when the learned mean is linearized or the
        tightening is zero-order (1 = real-time style, along the shifted last plan).
    u_init:
        The input applied before the first step (for the rate penalty), and the
        safe input used when a solve fails before any plan exists.
    sigma0:
        Covariance of the initial state (nx, nx); zero (measured exactly) by default.
    disturbance:
        Forecast of the model parameters over the horizon (a
        :class:`~bayesmpc.DisturbanceModel`). It observes the measured
        ``p`` at every step; its mean sets each stage's parameters and, in a stochastic
        MPC, its covariance enters the propagation. Without one, the measured ``p`` is
        held over the horizon.

    Attributes
    ----------
    stats : ~bayesmpc.control.mpc.StepStats
        After each step: the solver statistics and the plan's first predicted state
        with its standard deviation (``predicted_next``, ``predicted_next_std``, state
        units) and slack (``slack_next``), for diagnosing violations;
        ``stats.solve_time_s`` is the step's wall time in seconds.

    Example
    -------
    A nominal MPC for ``x⁺ = 0.9 x + 0.5 u + p`` steering x from 0 to 1 (the input
    saturates at its bound 1 in the first step), then a stochastic one on the same
    model with process noise of variance 0.01 and the band 0.8 ≤ x ≤ 1.2 as a 90 %
    chance constraint: its plan carries a standard deviation of 0.1 into the next step.

    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import MPC, HybridModel, TrackingOCP, state_features
    >>> x, u, p, z = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p"), ca.SX.sym("z")
    >>> step = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
    >>> weights = dict(horizon=10, Q=[1.0], Qt=[10.0], R=[0.1], Rc=[0.0], x_lb=[-5.0],
    ...                x_ub=[5.0], u_lb=[-1.0], u_ub=[1.0], x_scale=[1.0], u_scale=[1.0])
    >>> mpc = MPC(TrackingOCP(step=step, **weights), dt=1.0, x_ref=[1.0], u_ref=[0.2])
    >>> round(float(mpc.make_step(np.array([0.0]), np.array([0.0]))[0]), 3)
    1.0
    >>> learned = ca.Function("d", [z], [0 * z, 0 * z], ["x"], ["mean", "var"])
    >>> model = HybridModel(step, learned, np.eye(1), np.array([0.01]), state_features(1, 1))
    >>> band = lambda t: (np.full((11, 1), 0.8), np.full((11, 1), 1.2))
    >>> ocp = TrackingOCP(step=model.mean_step(), **weights, soft_states=(0,),
    ...                   propagation=model.propagation(), chance_probability=[0.9])
    >>> smpc = MPC(ocp, dt=1.0, x_ref=[1.0], u_ref=[0.2], soft_bounds=band)
    >>> u0 = smpc.make_step(np.array([1.0]), np.array([0.0]))
    >>> bool(smpc.stats.success), smpc.stats.predicted_next_std.round(3).tolist()
    (True, [0.1])
    """

    def __init__(
        self,
        ocp: TrackingOCP,
        dt: float,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        *,
        soft_bounds: BoundsFn | None = None,
        solver: str = "ipopt",
        max_iter: int = 100,
        tol: float = 1e-6,
        hessian: str = "exact",
        jit: bool = False,
        passes: int = 1,
        u_init: np.ndarray | None = None,
        sigma0: np.ndarray | None = None,
        disturbance: DisturbanceModel | None = None,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if disturbance is not None and not isinstance(disturbance, DisturbanceModel):
            raise TypeError(
                "disturbance must implement reset(), observe(t, p) and forecast(times), "
                f"got {type(disturbance).__name__}"
            )
        if disturbance is not None and ocp.covariance_in_nlp:
            raise ValueError(
                "a disturbance model needs tightening='zero-order': the full tightening "
                "does not propagate the forecast covariance"
            )
        self.ocp = ocp
        self.disturbance = disturbance
        self.dt = check_positive("dt", dt)
        self._node_times = self.dt * ocp.node_offsets  # from now to x_0 … x_N, time units
        self.solver_name = solver
        self.jit = jit
        self.passes = check_int("passes", passes, minimum=1)
        nlp, self.layout = transcribe(ocp)
        self._solver = build_solver(
            nlp,
            solver,
            max_iter=max_iter,
            tol=tol,
            hessian=hessian,
            layout=self.layout,
            jit=jit,
            options=solver_options,
        )
        self.soft_bounds = soft_bounds
        self.set_reference(x_ref, u_ref)
        self._u_init = (
            np.asarray(u_init, dtype=float).ravel() if u_init is not None else self.u_ref.copy()
        )
        self._sigma0 = sigma0
        self._sigma0_v = self._sigma0_vech()
        self.reset()
        self._lbx, self._ubx = self._static_variable_bounds()
        x1 = self.layout.x[1]
        self._bounded_x1 = bool(np.any(np.isfinite(self._lbx[x1]) | np.isfinite(self._ubx[x1])))
        self._quantile_cache: dict[bytes, np.ndarray] = {}
        self._lbg = np.zeros(self.layout.n_g)
        self._ubg = np.zeros(self.layout.n_g)
        self.stats = StepStats()
        self._terms_fn = self._build_plan_terms()
        # each stage model of the first guess's rollout, called on NumPy arrays (and
        # compiled with ``jit``: a learned model's mean in CasADi's virtual machine made
        # a loop's first step several ms longer)
        self._guess_steps = {
            int(m): BufferedFunction(maybe_jit(ocp.stage_models(int(m))[0], jit))
            for m in np.unique(ocp.steps)
        }
        idx = vech_indices(ocp.nx)
        self._vech_diag = np.array([idx.index((i, i)) for i in range(ocp.nx)], dtype=int)
        self._vech_soft = self._vech_diag[list(ocp.soft_states)]
        self._input_spread = self._input_spread_weights()
        finite_u = np.isfinite(ocp.u_lb) & np.isfinite(ocp.u_ub)
        self._input_quantile = (
            None
            if self._input_spread is None
            else ocp.quantile(finite_u, probability=ocp.chance_probability[0])
        )

    @classmethod
    def from_settings(
        cls,
        ocp: TrackingOCP,
        settings: MPCSettings,
        dt: float,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        **kwargs: Any,
    ) -> MPC:
        """The MPC of ``ocp`` solved as ``settings.solver`` says (name, IPOPT's
        ``max_iter``, ``tol`` and ``hessian``, ``jit``, ``passes``).

        ``ocp`` is usually ``TrackingOCP.from_settings(step, settings, ...)``; the other
        keyword arguments (``soft_bounds``, ``u_init``, ``sigma0``, ``disturbance``,
        ``solver_options``) are those of the constructor.

        Example
        -------
        >>> import casadi as ca
        >>> import numpy as np
        >>> from bayesmpc import MPC, MPCSettings, SolverSettings, TrackingOCP
        >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
        >>> step = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
        >>> s = MPCSettings(horizon=10, Q=(1.0,), Qt=(10.0,), R=(0.1,), u_lb=(-1.0,),
        ...                 u_ub=(1.0,), solver=SolverSettings(name="rti"))
        >>> mpc = MPC.from_settings(TrackingOCP.from_settings(step, s), s, 1.0, [1.0], [0.2])
        >>> mpc.solver_name, round(float(mpc.make_step(np.array([0.0]), np.array([0.0]))[0]), 3)
        ('rti', 1.0)
        """
        for key in ("solver", "max_iter", "tol", "hessian", "jit", "passes"):
            if key in kwargs:
                raise TypeError(f"{key} comes from settings.solver; do not pass it as well")
        sol = settings.solver
        return cls(
            ocp,
            dt,
            x_ref,
            u_ref,
            solver=sol.name,
            max_iter=sol.max_iter,
            tol=sol.tol,
            hessian=sol.hessian,
            jit=sol.jit,
            passes=sol.passes,
            **kwargs,
        )

    # -- setup --------------------------------------------------------------------
    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Set the state and input references (original units)."""
        self.x_ref = as_finite_array("x_ref", x_ref, shape=(self.ocp.nx,))
        self.u_ref = as_finite_array("u_ref", u_ref, shape=(self.ocp.nu,))

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        """Forget the warm start; ``u_prev`` is the input applied before the next step."""
        self.u_prev = self._u_init.copy() if u_prev is None else np.asarray(u_prev, float).ravel()
        self._w0: np.ndarray | None = None
        self._lam_x0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None
        self._plan_u: np.ndarray | None = None
        if self.disturbance is not None:
            self.disturbance.reset()
        solver_reset = getattr(self._solver, "reset", None)  # IPOPT has none
        if solver_reset is not None:
            solver_reset()

    def _static_variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lay, ocp = self.layout, self.ocp
        lbx = np.full(lay.n_w, -np.inf)
        ubx = np.full(lay.n_w, np.inf)
        for k in range(ocp.horizon + 1):
            lbx[lay.x[k]] = ocp.x_lb / ocp.x_scale
            ubx[lay.x[k]] = ocp.x_ub / ocp.x_scale
        for k in range(ocp.horizon):
            lbx[lay.u[k]] = ocp.u_lb / ocp.u_scale
            ubx[lay.u[k]] = ocp.u_ub / ocp.u_scale
        if lay.s.size:
            lbx[lay.s.ravel()] = 0.0
        if lay.sigma.size:
            # diagonal entries of Σ are variances
            diag = [k for k, (i, j) in enumerate(vech_indices(ocp.nx)) if i == j]
            lbx[lay.sigma[:, diag].ravel()] = 0.0
        return lbx, ubx

    # -- stepping -------------------------------------------------------------------
    def make_step(self, x: np.ndarray, p: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Solve the OCP from state ``x`` with model parameters ``p`` at time ``t``; return u.

        A failed solve is tried once more with the state bounds of the first predicted
        state ``x_1`` removed (``stats.relaxed``): ``x_1`` follows from the measured
        state and the model, so when the model drives it out of bounds no input can
        help, and the rest of the plan still keeps its bounds. If that fails too the
        step does not raise: the controller applies the next input of the previous plan
        (shifted), or ``u_init`` if there is none, and records the failure in
        :attr:`stats`.
        """
        tic = time.perf_counter()
        ocp, lay = self.ocp, self.layout
        x = as_finite_array("x", x, shape=(ocp.nx,))
        p = as_finite_array("p", p, shape=(ocp.np,))
        stage_p, param_cov = self._stage_parameters(p, t)
        params = np.zeros(lay.n_p)
        params[lay.p_x0] = x
        params[lay.p_model] = stage_p.ravel()
        params[lay.p_xref] = self.x_ref
        params[lay.p_uref] = self.u_ref
        params[lay.p_uprev] = self.u_prev
        if lay.sigma.size:
            params[lay.p_sigma0] = self._sigma0_v
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[lay.x[0]] = ubx[lay.x[0]] = x / ocp.x_scale
        if lay.sigma.size:
            lbx[lay.sigma[0]] = ubx[lay.sigma[0]] = params[lay.p_sigma0] / self._sigma_scale()
        self._first_x = x
        guess = self._initial_guess(stage_p)
        guess[lay.x[0]] = x / ocp.x_scale
        lam_guess = (
            (self._shift(self._lam_x0), self._shift_g(self._lam_g0))
            if self._lam_x0 is not None and self._lam_g0 is not None
            else (None, None)
        )
        iterations = 0
        # With a linearized learned mean or zero-order tightening, each pass evaluates the
        # learned terms along the current guess and re-solves (the first pass uses the
        # shifted previous plan); otherwise one pass solves the NLP itself.
        passes = self.passes if self._terms_fn is not None else 1
        for relaxed in (False, True) if self._bounded_x1 else (False,):
            if relaxed:  # the failed solve's retry: x_1's state bounds removed
                lbx[lay.x[1]], ubx[lay.x[1]] = -np.inf, np.inf
            success, sol, st, w, sigma_plan, n_iter = self._solve_passes(
                guess, lam_guess, params, lbx, ubx, stage_p, param_cov, t, passes
            )
            iterations += n_iter
            if success:
                break
        elapsed = time.perf_counter() - tic  # the whole step: set-up, plan terms and solves
        self.stats = StepStats(
            success=success,
            status=str(st.get("return_status", "")) + (RELAXED_STATUS if relaxed else ""),
            iterations=iterations,
            solve_time_s=elapsed,
            solver_fallback=bool(st.get("fallback", False)),
            relaxed=relaxed,
        )
        if success:
            u = w[lay.u[0]] * ocp.u_scale
            self._w0 = w
            self._lam_x0 = np.array(sol["lam_x"]).ravel()
            self._lam_g0 = np.array(sol["lam_g"]).ravel()
            self._plan_u = w[lay.u] * ocp.u_scale
            self.stats.predicted_x = w[lay.x] * ocp.x_scale
            self.stats.predicted_u = self._plan_u
            if lay.s.size:  # in the soft states' own units
                soft_scale = ocp.x_scale[list(ocp.soft_states)]
                slack = w[lay.s] * soft_scale
                self.stats.slack_max = float(np.max(slack))
                self.stats.slack_next = float(np.max(slack[1]))
            if lay.sigma.size:
                self.stats.predicted_sigma = w[lay.sigma] * self._sigma_scale()
            elif sigma_plan is not None:
                self.stats.predicted_sigma = sigma_plan
            self.stats.predicted_next = self.stats.predicted_x[1]
            if self.stats.predicted_sigma.size:
                var = np.maximum(self.stats.predicted_sigma[1, self._vech_diag], 0.0)
                self.stats.predicted_next_std = np.sqrt(var)
        else:
            self.stats.fallback = True
            if self._plan_u is not None and len(self._plan_u) > 1:
                self._plan_u = np.vstack([self._plan_u[1:], self._plan_u[-1:]])
                u = self._plan_u[0]
            else:
                u = self._u_init.copy()
            self._lam_x0 = self._lam_g0 = None
            if self._w0 is not None:
                self._w0 = self._shift(self._w0)
        u = np.minimum(np.maximum(u, ocp.u_lb), ocp.u_ub)
        self.u_prev = u
        return u

    # -- helpers --------------------------------------------------------------------
    def _solve_passes(
        self,
        guess: np.ndarray,
        lam_guess: tuple[np.ndarray | None, np.ndarray | None],
        params: np.ndarray,
        lbx: np.ndarray,
        ubx: np.ndarray,
        stage_p: np.ndarray,
        param_cov: np.ndarray | None,
        t: float,
        passes: int,
    ) -> tuple[bool, dict, dict, np.ndarray, np.ndarray | None, int]:
        """Up to ``passes`` linearize-and-solve passes from ``guess``; stops at a failure.

        Returns whether the last pass succeeded, its solution and solver statistics, its
        primal vector, the plan's propagated covariance (``None`` if the NLP carries it)
        and the iteration count.
        ``params`` and the input bounds in ``lbx``/``ubx`` are updated in place.
        """
        ocp, lay = self.ocp, self.layout
        w0 = guess.copy()
        lam_x0, lam_g0 = lam_guess
        iterations = 0
        for _ in range(passes):
            std = sigma_plan = None
            terms = self._plan_terms(w0, stage_p)
            if terms is not None:
                mean_d, jac_d, z, var_d, A, E = terms
                if ocp.linearized is not None:
                    params[lay.p_lin] = np.vstack([mean_d, jac_d, z]).T.ravel()
                if ocp.propagation is not None and not ocp.covariance_in_nlp:
                    sigma_plan = ocp.propagation.rollout_from_terms(
                        A, var_d, self._sigma0_v, E, param_cov, jit=self.jit
                    )
                    std = self._soft_std(sigma_plan)
                    self._tighten_inputs(sigma_plan, lbx, ubx)
            lbg, ubg = self._constraint_bounds(t, std)
            args: dict[str, Any] = dict(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            if lam_x0 is not None:
                args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
            sol = self._solver(**args)
            st = self._solver.stats()
            iterations += int(st.get("iter_count", 0))
            w = np.array(sol["x"]).ravel()
            success = bool(st.get("success", False)) and bool(np.all(np.isfinite(w)))
            if not success:
                break
            w0 = w
            lam_x0, lam_g0 = np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel()
        return success, sol, st, w, sigma_plan, iterations

    def _sigma_scale(self) -> np.ndarray:
        assert self.ocp.propagation is not None
        return self.ocp.propagation.vech_scale(self.ocp.x_scale)

    def _stage_parameters(self, p: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Each stage's parameters (N, np) and their covariance (or ``None``).

        With a disturbance model: its forecast at the stages' start times (``t + k dt``
        without coarse stages; held over a coarse stage), given
        everything measured up to ``p`` at ``t``; without: ``p`` at every stage.
        """
        N = self.ocp.horizon
        if self.disturbance is None:
            return np.tile(p, (N, 1)), None
        self.disturbance.observe(t, p)
        fc = self.disturbance.forecast(t + self._node_times[:-1])
        mean = np.asarray(fc.mean, dtype=float).reshape(N, self.ocp.np)
        if not np.all(np.isfinite(mean)):
            raise FloatingPointError(f"disturbance forecast is not finite at t = {t}")
        return mean, np.asarray(fc.cov, dtype=float)

    def _sigma0_vech(self) -> np.ndarray:
        """vech of the initial state covariance ``sigma0`` (zeros without one)."""
        n = self.ocp.nx
        S0 = np.zeros((n, n)) if self._sigma0 is None else np.asarray(self._sigma0, float)
        return np.array([S0[i, j] for i, j in vech_indices(n)])

    def _build_plan_terms(self):
        """The mapped per-stage terms function, built (and compiled) once, or None."""
        ocp = self.ocp
        needs_sigma = ocp.propagation is not None and not ocp.covariance_in_nlp
        if ocp.linearized is None and not needs_sigma:
            return None
        if needs_sigma:  # built (and compiled) now, not in the first step
            assert ocp.propagation is not None
            for n_params in {0, ocp.np if self.disturbance is not None else 0}:
                ocp.propagation.rollout_function(ocp.horizon, n_params, self.jit)
        parts = []
        for m, start, stop in segments(ocp.steps):
            _, prop, lin = ocp.stage_models(m)
            prop = prop if prop is not None else lin.propagation()
            parts.append((start, stop, prop.plan_terms(stop - start, jit=self.jit)))
        if len(parts) == 1:
            return parts[0][2]
        return StagewiseTerms(parts)

    def _plan_terms(self, w0: np.ndarray, stage_p: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """Learned mean, Jacobian, variance and closed-loop Jacobians along the initial guess.

        Needed when the learned mean is linearized or the tightening is zero-order;
        one mapped (optionally compiled) evaluation serves both.
        """
        ocp, lay = self.ocp, self.layout
        if self._terms_fn is None:
            return None
        X = (w0[lay.x[:-1]] * ocp.x_scale).T
        U = (w0[lay.u] * ocp.u_scale).T
        return tuple(np.asarray(a) for a in self._terms_fn(X, U, stage_p.T))  # fresh arrays

    def _soft_std(self, sigma: np.ndarray) -> np.ndarray:
        """Standard deviations (N+1, ns) of the soft states from Σ_0..N (vech rows)."""
        ocp = self.ocp
        assert ocp.propagation is not None
        soft = sigma[:, self._vech_soft]
        return np.sqrt(np.maximum(soft, 0.0) + ocp.propagation.variance_floor)

    def _tighten_inputs(self, sigma: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> None:
        """Tighten the input bounds by the spread ``K Σ_k Kᵀ`` that the feedback implies.

        With a feedback gain ``u = ū + K (x − μ)`` in the propagation, the input is
        random too; its chance constraints ``P(u_lb ≤ u_k ≤ u_ub) ≥ p`` (the first soft
        state's probability and allocation) become bounds on ``ū_k``. Bounds that would
        cross are pinned at their midpoint.
        """
        ocp, lay = self.ocp, self.layout
        if self._input_spread is None:
            return
        std_u = np.sqrt(np.maximum(sigma[: ocp.horizon] @ self._input_spread, 0.0))
        q = self._input_quantile
        lo = ocp.u_lb + q * std_u
        hi = ocp.u_ub - q * std_u
        mid = 0.5 * (ocp.u_lb + ocp.u_ub)
        cross = lo > hi
        lo = np.where(cross, mid, lo)
        hi = np.where(cross, mid, hi)
        lbx[lay.u] = lo / ocp.u_scale
        ubx[lay.u] = hi / ocp.u_scale

    def _input_spread_weights(self) -> np.ndarray | None:
        """``W`` (n_vech, nu) with ``diag(K Σ Kᵀ) = vech(Σ) @ W``; ``None`` without feedback."""
        ocp = self.ocp
        K = ocp.propagation.K if ocp.propagation is not None else None
        if K is None or not ocp.ns:
            return None
        K = np.asarray(K, dtype=float)
        W = np.zeros((len(vech_indices(ocp.nx)), ocp.nu))
        for m, (i, j) in enumerate(vech_indices(ocp.nx)):
            W[m] = K[:, i] * K[:, j] * (1.0 if i == j else 2.0)
        return W

    def _constraint_bounds(
        self, t: float, std: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        lay, ocp = self.layout, self.ocp
        lbg, ubg = self._lbg, self._ubg  # dynamics: equality 0
        if ocp.ns:
            times = t + self._node_times
            if self.soft_bounds is None:
                lo = np.full((ocp.horizon + 1, ocp.ns), -np.inf)
                hi = np.full((ocp.horizon + 1, ocp.ns), np.inf)
            else:
                lo, hi = self.soft_bounds(times)
                lo = np.asarray(lo, float).reshape(ocp.horizon + 1, ocp.ns)
                hi = np.asarray(hi, float).reshape(ocp.horizon + 1, ocp.ns)
            if std is not None:  # zero-order chance-constraint tightening
                q = self._backoff_factors(np.isfinite(lo) & np.isfinite(hi))
                lo, hi = lo + q * std, hi - q * std
            scale = ocp.x_scale[list(ocp.soft_states)]
            lbg[lay.g_soft_lo] = lo / scale
            ubg[lay.g_soft_lo] = np.inf
            lbg[lay.g_soft_hi] = -np.inf
            ubg[lay.g_soft_hi] = hi / scale
        return lbg, ubg

    def _backoff_factors(self, two_sided: np.ndarray) -> np.ndarray:
        """``ocp.quantile(two_sided)``, kept per pattern of two-sided edges (a band that
        starts inside the horizon has one pattern per stage it starts at)."""
        key = two_sided.tobytes()
        q = self._quantile_cache.get(key)
        if q is None:
            q = self._quantile_cache[key] = self.ocp.quantile(two_sided)
        return q

    @cached_property
    def _shift_w(self) -> Shift:
        """The warm start's shift of primal vectors (and bound multipliers)."""
        lay = self.layout
        return shift_of(self.ocp.steps, (lay.x, lay.u, lay.s, lay.sigma), lay.n_w)

    @cached_property
    def _shift_lam_g(self) -> Shift:
        """The warm start's shift of constraint multipliers."""
        lay = self.layout
        return shift_of(self.ocp.steps, (lay.g_dyn, lay.g_soft_lo, lay.g_soft_hi), lay.n_g)

    def _shift(self, w: np.ndarray) -> np.ndarray:
        """Move a primal (or bound-multiplier) vector one sampling interval forward
        (:mod:`bayesmpc.control.warm_start`)."""
        return self._shift_w(w)

    def _shift_g(self, lam_g: np.ndarray) -> np.ndarray:
        """Move the constraint multipliers one sampling interval forward."""
        return self._shift_lam_g(lam_g)

    def _initial_guess(self, stage_p: np.ndarray) -> np.ndarray:
        """The shifted last plan; without one, the model's rollout with ``u_prev`` held.

        The rollout is clipped to the state bounds; where it is not finite the state
        is held at the measured one.
        """
        lay, ocp = self.layout, self.ocp
        if self._w0 is not None:
            return self._shift(self._w0)
        w0 = np.zeros(lay.n_w)
        x = self._first_x
        u = np.clip(self.u_prev, ocp.u_lb, ocp.u_ub)
        states = [x]
        steps = self._guess_steps
        for k, m in enumerate(ocp.steps):
            nxt = steps[int(m)](states[-1], u, stage_p[k])[0].ravel()
            states.append(np.clip(nxt, ocp.x_lb, ocp.x_ub) if np.all(np.isfinite(nxt)) else x)
        w0[lay.x.ravel()] = (np.array(states) / ocp.x_scale).ravel()
        w0[lay.u.ravel()] = np.tile(u / ocp.u_scale, ocp.horizon)
        return w0
