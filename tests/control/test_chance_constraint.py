"""The chance constraint keeps its promise where the theory is exact: linear-Gaussian toys.

For x⁺ = a x + b u + p + w, w ~ N(0, σ²), with the reference beyond the bound, the
stochastic MPC rides its tightened bound at the first stage every step, so a step
violates exactly when w > q σ: the closed-loop violation rate must be 1 − Φ(q).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.stats import norm

from bayesmpc.control.feedback import linearize, lqr_gain
from bayesmpc.control.hybrid import HybridModel, state_features
from bayesmpc.control.mpc import MPC
from bayesmpc.control.ocp import TrackingOCP
from bayesmpc.disturbances import GaussianProcessForecast, TimeKernel
from bayesmpc.simulation.closed_loop import simulate
from bayesmpc.simulation.noise import gaussian_noise

A, B_U, SIGMA = 0.9, 0.5, 0.1


def _step() -> ca.Function:
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    return ca.Function("toy", [x, u, p], [A * x + B_U * u + p], ["x", "u", "p"], ["x_next"])


def _zero_mismatch() -> ca.Function:
    z = ca.SX.sym("z", 1)
    return ca.Function("d", [z], [0 * z, 0 * z], ["x"], ["mean", "var"])


def _smpc(
    probability: float,
    lower: float,
    allocation: str = "split",
    feedback: bool = False,
    disturbance=None,
    horizon: int = 5,
) -> MPC:
    hm = HybridModel(
        _step(), _zero_mismatch(), np.eye(1), np.array([SIGMA**2]), state_features(1, 1)
    )
    K = (
        lqr_gain(*linearize(hm.mean_step(), [0.0], [0.0], [0.0]), [1.0], [1.0])
        if feedback
        else None
    )
    ocp = TrackingOCP(
        step=hm.mean_step(),
        horizon=horizon,
        Q=[1.0],
        Qt=[1.0],
        R=[1e-2],
        Rc=[0.0],
        x_lb=[-100.0],
        x_ub=[100.0],
        u_lb=[-100.0],
        u_ub=[100.0],
        x_scale=[1.0],
        u_scale=[1.0],
        soft_states=(0,),
        soft_penalty=1e4,
        propagation=hm.propagation(K=K),
        chance_probability=np.array([probability]),
        edge_allocation=allocation,
        linearized=hm,
    )
    n = horizon + 1
    bounds = lambda t: (np.full((n, 1), lower), np.full((n, 1), 1.0))  # noqa: E731
    return MPC(ocp, 1.0, np.array([2.0]), np.zeros(1), soft_bounds=bounds, disturbance=disturbance)


def _violation_rate(mpc: MPC, steps: int, seed: int, disturbance=None) -> float:
    traj = simulate(
        _step(),
        mpc,
        np.zeros(1),
        steps,
        1.0,
        disturbance=disturbance,
        noise=gaussian_noise(seed, steps, np.array([SIGMA])),
    )
    assert traj.failures == 0
    return float(np.mean(traj.x[1:, 0] > 1.0))


def _binomial_tolerance(rate: float, n: int) -> float:
    return 4.0 * np.sqrt(rate * (1 - rate) / n)  # 4 standard errors: a false alarm ~6e-5


@pytest.mark.slow
@pytest.mark.parametrize(
    ("lower", "allocation", "expected"),
    [
        (-np.inf, "split", 0.10),  # one finite edge: it gets the whole risk 1 - p
        (-50.0, "split", 0.05),  # two finite edges: each gets (1 - p) / 2
        (-50.0, "per-edge", 0.10),  # each edge 1 - p
    ],
)
def test_closed_loop_violation_rate_matches_the_promise(lower, allocation, expected):
    steps = 3000
    rate = _violation_rate(_smpc(0.9, lower, allocation), steps, seed=7)
    assert abs(rate - expected) < _binomial_tolerance(expected, steps)


@pytest.mark.slow
def test_promise_holds_with_feedback_and_a_disturbance_forecast():
    """The measured p is known at the current step: the one-step risk is still 1 - p."""
    gp = GaussianProcessForecast([TimeKernel(variance=0.04, lengthscale=5.0)], window=20, stride=1)
    mpc = _smpc(0.9, -np.inf, feedback=True, disturbance=gp)
    steps = 3000
    rate = _violation_rate(
        mpc, steps, seed=8, disturbance=lambda t: np.array([0.2 * np.sin(t / 5)])
    )
    assert abs(rate - 0.10) < _binomial_tolerance(0.10, steps)
    sigma = mpc.stats.predicted_sigma[:, 0]
    assert sigma[0] == 0.0 and np.all(np.diff(sigma) > 0)  # the forecast widens with the stage


def test_rollout_with_correlated_parameters_matches_monte_carlo():
    """Σ_k of x⁺ = A x + E p_k + w with u = K(x − μ) folded into A, p ~ N(p̄, Σ_P) jointly."""
    from bayesmpc.control.propagation import CovariancePropagation

    n, N = 2, 6
    Acl = np.array([[0.9, 0.2], [-0.1, 0.7]])
    E = np.array([[0.3], [0.1]])
    sw = np.array([0.01, 0.02])
    t = np.arange(N, dtype=float)
    SP = 0.5 * np.exp(-0.5 * np.subtract.outer(t, t) ** 2 / 4.0) + 1e-9 * np.eye(N)
    prop = CovariancePropagation(
        nominal=ca.Function(
            "f", [ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)], [ca.SX.zeros(2)]
        ),
        mismatch=ca.Function("d", [ca.SX.sym("z", 2)], [ca.SX.zeros(2), ca.SX.zeros(2)]),
        B=np.eye(2),
        sigma_w=sw,
        feature_map=state_features(2, 1),
    )
    sigma = prop.rollout_from_terms(
        np.tile(Acl.ravel(order="F")[:, None], (1, N)),
        np.zeros((2, N)),
        np.zeros(3),
        np.tile(E.ravel(order="F")[:, None], (1, N)),
        SP,
    )
    rng = np.random.default_rng(3)
    M = 200_000
    P = rng.multivariate_normal(np.zeros(N), SP, size=M)
    x = np.zeros((M, n))
    for k in range(N):
        x = x @ Acl.T + P[:, k : k + 1] * E.T + rng.standard_normal((M, n)) * np.sqrt(sw)
    C = np.cov(x.T)
    np.testing.assert_allclose(sigma[-1], [C[0, 0], C[1, 0], C[1, 1]], rtol=0.03, atol=2e-3)


def test_rollout_with_correlated_parameters_equals_the_closed_form():
    """The O(N²) recursion of the parameters' share against G_k Σ_P G_kᵀ, x_k = … + G_k p."""
    from bayesmpc.control.propagation import CovariancePropagation

    rng = np.random.default_rng(5)
    n, q, N = 2, 2, 5
    prop = CovariancePropagation(
        nominal=ca.Function(
            "f", [ca.SX.sym("x", n), ca.SX.sym("u", 1), ca.SX.sym("p", q)], [ca.SX.zeros(n)]
        ),
        mismatch=ca.Function("d", [ca.SX.sym("z", n)], [ca.SX.zeros(n), ca.SX.zeros(n)]),
        B=np.eye(n),
        sigma_w=np.array([0.01, 0.02]),
        feature_map=state_features(n, 1),
    )
    A = rng.normal(size=(n * n, N))
    E = rng.normal(size=(n * q, N))
    var = rng.uniform(size=(n, N))
    L = rng.normal(size=(N * q, N * q))
    SP = L @ L.T
    got = prop.rollout_from_terms(A, var, np.array([0.3, 0.1, 0.2]), E, SP)
    S = np.array([[0.3, 0.1], [0.1, 0.2]])
    G = np.zeros((n, N * q))
    for k in range(N):
        Ak = A[:, k].reshape(n, n, order="F")
        S = Ak @ S @ Ak.T + np.diag(var[:, k] + prop.sigma_w)
        G = Ak @ G
        G[:, k * q : (k + 1) * q] += E[:, k].reshape(n, q, order="F")
        total = S + G @ SP @ G.T
        np.testing.assert_allclose(
            got[k + 1], [total[0, 0], total[1, 0], total[1, 1]], rtol=1e-10, atol=1e-12
        )


def test_feedback_gives_input_back_offs():
    mpc = _smpc(0.9, -np.inf, feedback=True)
    mpc.ocp.u_lb[:] = -1.0  # a binding-capable input bound
    mpc._lbx, mpc._ubx = mpc._static_variable_bounds()
    mpc.make_step(np.zeros(1), np.zeros(1))
    K = mpc.ocp.propagation.K
    sigma = mpc.stats.predicted_sigma[:, 0]
    std_u = np.abs(K[0, 0]) * np.sqrt(sigma[:-1])
    u_plan = mpc.stats.predicted_u[:, 0]
    # the plan's inputs respect the bounds tightened by q·std_u (q for the two-sided input box)
    q = norm.ppf(1 - 0.1 / 2)
    assert np.all(u_plan >= -1.0 + q * std_u - 1e-6)
    assert np.all(u_plan <= 100.0 - q * std_u + 1e-6)


def test_lqr_gain_scalar_closed_form():
    # a = b = q = r = 1: P = golden ratio, K = -P / (1 + P) = -0.618...
    K = lqr_gain(np.array([[1.0]]), np.array([[1.0]]), np.array([1.0]), np.array([1.0]))
    golden = (1 + 5**0.5) / 2
    assert K[0, 0] == pytest.approx(-golden / (1 + golden), rel=1e-10)
    with pytest.raises(ValueError, match="A must be"):
        lqr_gain(np.eye(2), np.ones((3, 1)), [1.0], [1.0])
    with pytest.raises(ValueError, match="Q must be"):
        lqr_gain(np.eye(2), np.ones((2, 1)), [1.0], [1.0])


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"chance_probability": np.array([1.0])}, "chance_probability"),
        ({"edge_allocation": "both"}, "edge_allocation"),
        ({"backoff_multiplier": -1.0}, "backoff_multiplier"),
    ],
)
def test_bad_chance_settings_are_named(changes, match):
    from dataclasses import replace

    ocp = _smpc(0.9, -np.inf).ocp
    with pytest.raises(ValueError, match=match):
        replace(ocp, **changes)


def test_full_tightening_refuses_a_disturbance_model():
    from dataclasses import replace

    mpc = _smpc(0.9, -np.inf)
    gp = GaussianProcessForecast([TimeKernel(variance=1.0, lengthscale=1.0)])
    with pytest.raises(ValueError, match="zero-order"):
        MPC(replace(mpc.ocp, tightening="full", linearized=None), 1.0, [2.0], [0.0], disturbance=gp)
    with pytest.raises(TypeError, match="disturbance"):
        MPC(mpc.ocp, 1.0, [2.0], [0.0], disturbance=object())
