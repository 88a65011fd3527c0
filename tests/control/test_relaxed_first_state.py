"""A step whose first predicted state no input can keep in bounds is retried without them.

The toy plant ``x⁺ = 0.1 x + 0.5 u`` with ``|x| ≤ 5`` and ``|u| ≤ 1``: measured at
x = 100, every input gives x_1 = 10 + 0.5 u > 5, yet x_2 = 0.1 x_1 + 0.5 u can be in bounds.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from bayesmpc import MPC, RELAXED_STATUS, TrackingOCP

BOUND = 5.0


def toy_mpc(solver: str = "ipopt", x_bound: float = BOUND, **kwargs) -> MPC:
    x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    step = ca.Function("f", [x, u, p], [0.1 * x + 0.5 * u])
    ocp = TrackingOCP(
        step=step, horizon=5, Q=[1.0], Qt=[1.0], R=[0.1], Rc=[0.0], x_lb=[-x_bound],
        x_ub=[x_bound], u_lb=[-1.0], u_ub=[1.0], x_scale=[1.0], u_scale=[1.0],
    )  # fmt: skip
    return MPC(ocp, dt=1.0, x_ref=[0.0], u_ref=[0.0], solver=solver, **kwargs)


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_out_of_bounds_first_state_is_retried_and_solved(solver):
    mpc = toy_mpc(solver)
    u = mpc.make_step(np.array([100.0]), np.zeros(0))
    st = mpc.stats
    assert st.success and st.relaxed and not st.fallback
    assert st.status.endswith(RELAXED_STATUS)
    # x_1 is as low as the input can make it; the rest of the plan keeps its bounds
    assert u[0] == pytest.approx(-1.0, abs=1e-6)
    assert st.predicted_x[1, 0] == pytest.approx(9.5, abs=1e-5)
    assert np.all(np.abs(st.predicted_x[2:, 0]) <= BOUND + 1e-6)


def test_first_state_in_bounds_is_solved_without_retry():
    mpc = toy_mpc()
    mpc.make_step(np.array([3.0]), np.zeros(0))
    assert mpc.stats.success and not mpc.stats.relaxed
    assert not mpc.stats.status.endswith(RELAXED_STATUS)


def test_retry_that_fails_too_falls_back_to_the_initial_input():
    """At x = 1000 even x_2 ≥ 10 - 0.5 - 0.5 is out of bounds: the step fails."""
    mpc = toy_mpc(u_init=np.array([0.25]))
    u = mpc.make_step(np.array([1000.0]), np.zeros(0))
    st = mpc.stats
    assert not st.success and st.relaxed and st.fallback
    assert u[0] == pytest.approx(0.25)


def test_unbounded_states_are_not_retried():
    """A failure without state bounds to relax (one IPOPT iteration) is not retried."""
    mpc = toy_mpc(x_bound=np.inf, max_iter=1)
    mpc.make_step(np.array([1000.0]), np.zeros(0))
    assert not mpc.stats.success and not mpc.stats.relaxed
