"""The clairvoyant feasibility oracle: the least constraint violation any input could achieve.

Given a plant model, its initial state, the whole future parameter (disturbance)
sequence and the bounds, :class:`LeastViolationPlanner` solves one NLP over the whole
run: choose every input within its bounds so that the total (L1) violation of the soft
band ``lo_k ≤ x_{k,i} ≤ hi_k`` is as small as possible, knowing the future exactly and
without noise. Where even this plan leaves the band, no causal controller could have
kept it (up to the noise and the oracle's own discretization): those violations are
*unavoidable*, and a chance constraint can promise nothing there. The remaining steps
are where a controller's violation rate is to be judged.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from bayesmpc.validation import as_finite_array, check_int

VIOLATION_TOLERANCE = 1e-3
"""Oracle violations below this (state units) count as feasible (solver tolerance)."""


@dataclass(frozen=True)
class LeastViolationPlan:
    """The oracle's plan: states (n+1, nx), inputs (n, nu), violation of x_{k+1} (n,)."""

    x: np.ndarray
    u: np.ndarray
    violation: np.ndarray
    success: bool

    @property
    def unavoidable(self) -> np.ndarray:
        """Whether no input sequence could have kept the band at x_{k+1}, per step (n,)."""
        return self.violation > VIOLATION_TOLERANCE


class LeastViolationPlanner:
    """One NLP over ``steps`` steps of ``step(x, u, p) -> x⁺``, built once, solved per run.

    ``soft_state`` is the index of the banded state; ``u_lb``/``u_ub`` and
    ``x_lb``/``x_ub`` the hard bounds; ``x_scale``/``u_scale`` typical magnitudes (all
    in the states' and inputs' units). A small penalty ``rate_weight`` on input changes
    makes the plan unique. Violations are in the banded state's units.

    Example
    -------
    From 0, an integrator ``x⁺ = x + u`` with ``|u| ≤ 0.5`` reaches the band
    ``1.5 ≤ x`` only at the third step; no input can avoid missing it by 1 and 0.5
    at the first two:

    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import LeastViolationPlanner
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    >>> step = ca.Function("f", [x, u, p], [x + u])
    >>> oracle = LeastViolationPlanner(step, steps=3, soft_state=0, u_lb=[-0.5], u_ub=[0.5],
    ...                                x_lb=[-10.0], x_ub=[10.0], x_scale=[1.0], u_scale=[1.0])
    >>> plan = oracle.solve([0.0], np.zeros((3, 0)), lo=np.full(3, 1.5), hi=np.full(3, np.inf))
    >>> plan.violation.round(3).tolist(), plan.unavoidable.tolist()
    ([1.0, 0.5, 0.0], [True, True, False])
    """

    def __init__(
        self,
        step: ca.Function,
        steps: int,
        soft_state: int,
        u_lb: np.ndarray,
        u_ub: np.ndarray,
        x_lb: np.ndarray,
        x_ub: np.ndarray,
        x_scale: np.ndarray,
        u_scale: np.ndarray,
        rate_weight: float = 1e-6,
    ) -> None:
        self.steps = check_int("steps", steps, minimum=1)
        nx, nu, npar = step.size1_in(0), step.size1_in(1), step.size1_in(2)
        if not 0 <= soft_state < nx:
            raise ValueError(f"soft_state must be a state index in [0, {nx}), got {soft_state}")
        self.nx, self.nu, self.npar, self.soft_state = nx, nu, npar, soft_state
        n = self.steps
        xs = np.asarray(x_scale, float).ravel()
        us = np.asarray(u_scale, float).ravel()
        X = ca.SX.sym("X", nx, n + 1)
        U = ca.SX.sym("U", nu, n)
        S = ca.SX.sym("S", n)  # violation of x_{k+1}, in the soft state's units / scale
        P = ca.SX.sym("P", npar, n)
        x0 = ca.SX.sym("x0", nx)
        stepped = step.map(n)(ca.diag(xs) @ X[:, :-1], ca.diag(us) @ U, P)
        defects = (stepped - ca.diag(xs) @ X[:, 1:]) / ca.repmat(ca.DM(xs), 1, n)
        soft = X[soft_state, 1:].T * xs[soft_state]
        dU = ca.diff(ca.horzcat(U[:, :1], U), 1, 1)
        cost = ca.sum1(S) + rate_weight * ca.sumsqr(dU)
        g = ca.vertcat(
            X[:, 0] - x0 / ca.DM(xs),
            ca.vec(defects),
            soft / xs[soft_state] + S,  # >= lo / scale
            soft / xs[soft_state] - S,  # <= hi / scale
        )
        w = ca.vertcat(ca.vec(X), ca.vec(U), S)
        nlp = {"x": w, "p": ca.vertcat(x0, ca.vec(P)), "f": cost, "g": g}
        opts = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 500, "tol": 1e-8},
        }
        self._solver = ca.nlpsol("least_violation", "ipopt", nlp, opts)
        self._xs, self._us = xs, us
        lbx = np.concatenate(
            [
                np.tile(np.asarray(x_lb, float) / xs, n + 1),
                np.tile(np.asarray(u_lb, float) / us, n),
                np.zeros(n),
            ]
        )
        ubx = np.concatenate(
            [
                np.tile(np.asarray(x_ub, float) / xs, n + 1),
                np.tile(np.asarray(u_ub, float) / us, n),
                np.full(n, np.inf),
            ]
        )
        self._lbx, self._ubx = lbx, ubx
        self._n_eq = nx + nx * n

    def solve(
        self,
        x0: np.ndarray,
        params: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        u_guess: np.ndarray | None = None,
    ) -> LeastViolationPlan:
        """The least-violation plan from ``x0`` with parameters ``params`` (n, np) in force
        over each step and the band ``lo``/``hi`` (n,) on ``x_{k+1}`` (±inf: no bound)."""
        n, nx, nu = self.steps, self.nx, self.nu
        x0 = as_finite_array("x0", x0, shape=(nx,))
        params = as_finite_array("params", params, shape=(n, self.npar))
        lo = np.asarray(lo, float).reshape(n)
        hi = np.asarray(hi, float).reshape(n)
        scale = self._xs[self.soft_state]
        lbg = np.concatenate(
            [
                np.zeros(self._n_eq),
                np.where(np.isfinite(lo), lo / scale, -np.inf),
                np.full(n, -np.inf),
            ]
        )
        ubg = np.concatenate(
            [
                np.zeros(self._n_eq),
                np.full(n, np.inf),
                np.where(np.isfinite(hi), hi / scale, np.inf),
            ]
        )
        u0 = np.zeros((n, nu)) if u_guess is None else np.asarray(u_guess, float).reshape(n, nu)
        w0 = np.concatenate([np.tile(x0 / self._xs, n + 1), (u0 / self._us).ravel(), np.zeros(n)])
        sol = self._solver(
            x0=w0,
            p=np.concatenate([x0, params.ravel()]),
            lbx=self._lbx,
            ubx=self._ubx,
            lbg=lbg,
            ubg=ubg,
        )
        w = np.array(sol["x"]).ravel()
        X = w[: nx * (n + 1)].reshape(n + 1, nx) * self._xs
        U = w[nx * (n + 1) : nx * (n + 1) + nu * n].reshape(n, nu) * self._us
        viol = np.maximum(lo - X[1:, self.soft_state], 0.0) + np.maximum(
            X[1:, self.soft_state] - hi, 0.0
        )
        viol = np.where(np.isfinite(viol), viol, 0.0)
        return LeastViolationPlan(X, U, viol, bool(self._solver.stats().get("success", False)))
