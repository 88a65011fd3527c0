"""The least-violation planner on an integrator whose reachable set is known in closed form."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from bayesmpc.simulation.oracle import LeastViolationPlanner


def _integrator() -> ca.Function:
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    return ca.Function("int", [x, u, p], [x + u + p])


def test_unavoidable_steps_are_exactly_the_unreachable_ones():
    """x⁺ = x + u + p, |u| ≤ 1, x_0 = 0, p = 0: after k steps x ≤ k. A band x ≥ 3 from
    step 1 on is out of reach at steps 1 and 2 (by 2 and 1), reachable from step 3."""
    n = 6
    planner = LeastViolationPlanner(
        _integrator(), n, 0, [-1.0], [1.0], [-50.0], [50.0], [1.0], [1.0]
    )
    lo = np.full(n, 3.0)
    plan = planner.solve(np.zeros(1), np.zeros((n, 1)), lo, np.full(n, np.inf))
    assert plan.success
    np.testing.assert_allclose(plan.violation, [2.0, 1.0, 0, 0, 0, 0], atol=1e-5)
    assert plan.unavoidable.tolist() == [True, True, False, False, False, False]


def test_known_future_disturbance_is_used():
    n = 4
    planner = LeastViolationPlanner(
        _integrator(), n, 0, [-1.0], [1.0], [-50.0], [50.0], [1.0], [1.0]
    )
    p = np.full((n, 1), -2.0)  # a push of -2 per step beats the input's +1: x_k = -k at best
    plan = planner.solve(np.zeros(1), p, np.full(n, 0.0), np.full(n, np.inf))
    np.testing.assert_allclose(plan.violation, [1.0, 2.0, 3.0, 4.0], atol=1e-5)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="soft_state"):
        LeastViolationPlanner(_integrator(), 3, 2, [-1.0], [1.0], [-1.0], [1.0], [1.0], [1.0])
    planner = LeastViolationPlanner(_integrator(), 3, 0, [-1.0], [1.0], [-9.0], [9.0], [1.0], [1.0])
    with pytest.raises(ValueError, match="params"):
        planner.solve(np.zeros(1), np.zeros((2, 1)), np.zeros(3), np.ones(3))
