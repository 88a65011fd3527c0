import casadi as ca
import numpy as np
import pytest
from scipy.stats import norm

from bayesmpc.control.hybrid import HybridModel, state_features
from bayesmpc.control.mpc import MPC
from bayesmpc.control.ocp import TrackingOCP
from bayesmpc.control.propagation import sym_from_vech, vech


def linear_model(A: np.ndarray, Bu: np.ndarray) -> ca.Function:
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    return ca.Function("lin", [x, u, p], [ca.DM(A) @ x + ca.DM(Bu) @ u])


def constant_mismatch(mean: np.ndarray, var: np.ndarray, slope: np.ndarray | None = None):
    z = ca.SX.sym("z", 2)
    m = ca.DM(mean) + (ca.DM(slope) @ z if slope is not None else 0)
    return ca.Function("d", [z], [m, ca.DM(var) + 0 * z[0]], ["x"], ["mean", "var"])


def toy_ocp(hm: HybridModel, **options) -> TrackingOCP:
    """The 2-state toy tracking OCP over 10 steps used by the tests below."""
    return TrackingOCP(
        step=hm.mean_step(),
        horizon=10,
        Q=np.ones(2),
        Qt=np.ones(2),
        R=np.array([0.1]),
        Rc=np.array([0.1]),
        x_lb=-np.full(2, 10.0),
        x_ub=np.full(2, 10.0),
        u_lb=np.array([-5.0]),
        u_ub=np.array([5.0]),
        x_scale=np.ones(2),
        u_scale=np.ones(1),
        **options,
    )


def test_vech_round_trip():
    M = np.array([[2.0, 0.3], [0.3, 5.0]])
    v = vech(ca.DM(M))
    assert v.numel() == 3
    np.testing.assert_array_equal(np.array(sym_from_vech(v, 2)), M)


def test_linear_recursion_is_exact():
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    L = np.array([[0.05, 0.0], [0.02, -0.03]])  # learned mean slope
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    sd, sw = np.array([0.3, 0.1]), np.array([0.2, 0.4])
    hm = HybridModel(
        linear_model(A, np.array([[1.0], [0.0]])),
        constant_mismatch(np.zeros(2), sd, L),
        B,
        sw,
        state_features(2, 1),
    )
    f = hm.propagation().function()
    S = np.array([[1.0, 0.2], [0.2, 2.0]])
    out = np.array(f([1.0, 2.0], 0.3, 0.0, vech(ca.DM(S)))).ravel()
    Acl = A + B @ L
    expected = Acl @ S @ Acl.T + B @ np.diag(sd + sw) @ B.T
    np.testing.assert_allclose(
        np.array(sym_from_vech(ca.DM(out), 2)), expected, rtol=1e-14, atol=1e-14
    )


def test_feedback_gain_enters_closed_loop_matrix():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    Bu = np.array([[0.0], [0.1]])
    K = np.array([[-2.0, -3.0]])
    hm = HybridModel(
        linear_model(A, Bu),
        constant_mismatch(np.zeros(2), np.zeros(2)),
        np.eye(2),
        np.array([0.1, 0.1]),
        state_features(2, 1),
    )
    S = np.eye(2)
    out = np.array(hm.propagation(K=K).function()([0, 0], 0, 0, vech(ca.DM(S)))).ravel()
    Acl = A + Bu @ K
    np.testing.assert_allclose(
        np.array(sym_from_vech(ca.DM(out), 2)), Acl @ S @ Acl.T + 0.1 * np.eye(2), atol=1e-14
    )


def test_nonlinear_variance_matches_monte_carlo():
    """x⁺ = f(x) + μ_d(x) + ε with state-dependent var: 5 steps, 10^5 samples, 5 % tolerance."""
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    fx = ca.vertcat(x[0] + 0.1 * ca.sin(x[1]), 0.9 * x[1] + 0.05 * x[0] ** 2 / (1 + x[0] ** 2))
    f = ca.Function("f", [x, u, p], [fx])
    z = ca.SX.sym("z", 2)
    md = ca.vertcat(0.05 * ca.tanh(z[0]), 0.03 * ca.cos(z[1]))
    vd = ca.vertcat(0.002 * (1 + 0.5 * ca.sin(z[0])), 0.001 * (1 + z[1] ** 2 / 10))
    d = ca.Function("d", [z], [md, vd])
    sw = np.array([0.001, 0.002])
    hm = HybridModel(f, d, np.eye(2), sw, state_features(2, 1))
    step, prop = hm.mean_step(), hm.propagation().function()
    mu, sig = np.array([0.5, 1.0]), np.zeros(3)
    rng = np.random.default_rng(0)
    n = 100_000
    X = np.tile(mu, (n, 1))
    fm = f.map(n)
    dm = d.map(n)
    for _ in range(5):
        sig = np.array(prop(mu, 0.0, 0.0, sig)).ravel()
        mu = np.array(step(mu, 0.0, 0.0)).ravel()
        m, v = (np.array(a).T for a in dm(X.T))
        X = (
            np.array(fm(X.T, np.zeros((1, n)), np.zeros((1, n)))).T
            + m
            + rng.standard_normal((n, 2)) * np.sqrt(v + sw)
        )
    cov_mc = np.cov(X.T)
    cov = np.array(sym_from_vech(ca.DM(sig), 2))
    np.testing.assert_allclose(np.diag(cov), np.diag(cov_mc), rtol=0.05)
    np.testing.assert_allclose(X.mean(axis=0), mu, atol=3e-3)


def _toy_ocp(
    tightening: str, var: float, sw: float, prob: float = 0.9, allocation: str = "per-edge"
) -> tuple[MPC, HybridModel]:
    A = np.array([[0.95, 0.05], [0.0, 0.9]])
    hm = HybridModel(
        linear_model(A, np.array([[0.1], [0.2]])),
        constant_mismatch(np.array([0.01, 0.0]), np.array([var, var])),
        np.eye(2),
        np.array([sw, sw]),
        state_features(2, 1),
    )
    ocp = toy_ocp(
        hm,
        soft_states=(0,),
        soft_penalty=1e4,
        propagation=hm.propagation(),
        chance_probability=np.array([prob]),
        edge_allocation=allocation,
        tightening=tightening,
    )
    bounds = lambda t: (np.full((11, 1), 0.5), np.full((11, 1), 3.0))  # noqa: E731
    return MPC(ocp, 1.0, np.array([0.0, 0.0]), np.zeros(1), soft_bounds=bounds), hm


@pytest.mark.parametrize(
    ("tightening", "allocation", "quantile"),
    [
        ("zero-order", "per-edge", norm.ppf(0.9)),
        ("full", "per-edge", norm.ppf(0.9)),
        # both edges finite: each gets half the risk, P(inside) >= 0.9 by the union bound
        ("zero-order", "split", norm.ppf(0.95)),
        ("full", "split", norm.ppf(0.95)),
    ],
)
def test_tightening_is_quantile_times_std(tightening, allocation, quantile):
    mpc, _ = _toy_ocp(tightening, 0.04, 0.05, allocation=allocation)
    mpc.make_step(np.array([1.0, 0.0]), np.zeros(1))
    assert mpc.stats.success
    sigma = mpc.stats.predicted_sigma  # (N+1, 3)
    std = np.sqrt(sigma[:, 0])
    # the reference (0) is below the lower bound: the plan never crosses the tightened
    # bound, and rides exactly on it once the state has had time to come down
    x_plan = mpc.stats.predicted_x[1:, 0]
    expected = 0.5 + quantile * std[1:]
    open_band = expected <= 3.0 - quantile * std[1:]  # where the tightened band is not empty
    assert open_band[:-1].all()
    assert np.all(x_plan[open_band] >= expected[open_band] - 1e-6)
    np.testing.assert_allclose(x_plan[2:][open_band[2:]], expected[2:][open_band[2:]], atol=1e-5)
    assert std[-1] > std[1] > 0


def test_zero_variance_smpc_equals_hybrid():
    smpc, _hm = _toy_ocp("full", 0.0, 0.0)
    ocp = smpc.ocp
    from dataclasses import replace

    hybrid = MPC(
        replace(ocp, propagation=None, chance_probability=np.zeros(0)),
        1.0,
        np.zeros(2),
        np.zeros(1),
        soft_bounds=smpc.soft_bounds,
    )
    x = np.array([1.0, 0.3])
    u1, u2 = smpc.make_step(x, np.zeros(1)), hybrid.make_step(x, np.zeros(1))
    # the only difference left is the variance floor 1e-9 under the square root
    # (a back-off of 1.28 * 3.2e-5), which keeps sqrt differentiable at zero
    np.testing.assert_allclose(u1, u2, atol=1e-4)


def test_hybrid_model_shape_errors():
    with pytest.raises(ValueError, match="B must have shape"):
        HybridModel(
            linear_model(np.eye(2), np.ones((2, 1))),
            constant_mismatch(np.zeros(2), np.ones(2)),
            np.eye(3),
            np.ones(2),
            state_features(2, 1),
        )
    with pytest.raises(ValueError, match="sigma_w"):
        HybridModel(
            linear_model(np.eye(2), np.ones((2, 1))),
            constant_mismatch(np.zeros(2), np.ones(2)),
            np.eye(2),
            -np.ones(2),
            state_features(2, 1),
        )
    with pytest.raises(ValueError, match="tightening"):
        _toy_ocp("first-order", 0.1, 0.1)


def _hybrid_ocp(hm: HybridModel, linearized: bool) -> MPC:
    ocp = toy_ocp(hm, linearized=hm if linearized else None)
    return MPC(ocp, 1.0, np.array([0.5, 0.0]), np.zeros(1))


def test_linearized_mean_is_exact_for_affine_mismatch():
    A = np.array([[0.95, 0.05], [0.0, 0.9]])
    L = np.array([[0.02, -0.01], [0.03, 0.01]])
    hm = HybridModel(
        linear_model(A, np.array([[0.1], [0.2]])),
        constant_mismatch(np.array([0.01, -0.02]), np.array([0.1, 0.1]), L),
        np.eye(2),
        np.zeros(2),
        state_features(2, 1),
    )
    exact, lin = _hybrid_ocp(hm, False), _hybrid_ocp(hm, True)
    x = np.array([1.0, -0.5])
    for _ in range(3):
        u1, u2 = exact.make_step(x, np.zeros(1)), lin.make_step(x, np.zeros(1))
        np.testing.assert_allclose(u1, u2, atol=1e-7)
        x = np.array(hm.mean_step()(x, u1, 0.0)).ravel()


def test_linearized_mean_tracks_exact_for_nonlinear_mismatch():
    """Linearized once per step along the shifted plan, the closed loop stays close."""
    z = ca.SX.sym("z", 2)
    d = ca.Function(
        "d", [z], [ca.vertcat(0.05 * ca.sin(z[0]), 0.02 * z[1] ** 2), ca.DM([0.1, 0.1]) + 0 * z[0]]
    )
    A = np.array([[0.95, 0.05], [0.0, 0.9]])
    hm = HybridModel(
        linear_model(A, np.array([[0.1], [0.2]])), d, np.eye(2), np.zeros(2), state_features(2, 1)
    )
    exact, lin = _hybrid_ocp(hm, False), _hybrid_ocp(hm, True)
    xe = xl = np.array([1.0, -0.5])
    step = hm.mean_step()
    for _ in range(15):
        xe = np.array(step(xe, exact.make_step(xe, np.zeros(1)), 0.0)).ravel()
        xl = np.array(step(xl, lin.make_step(xl, np.zeros(1)), 0.0)).ravel()
    np.testing.assert_allclose(xl, xe, atol=2e-3)


def test_rollout_function_equals_the_matrix_recursion():
    """The compiled covariance rollout of the zero-order tightening, against NumPy."""
    rng = np.random.default_rng(0)
    hm = HybridModel(
        nominal=linear_model(np.eye(2), np.ones((2, 1))),
        mismatch=constant_mismatch(np.zeros(2), np.ones(2)),
        B=np.array([[1.0, 0.2], [0.0, 1.0]]),
        sigma_w=np.array([0.1, 0.3]),
        feature_map=state_features(2, 1),
    )
    prop = hm.propagation()
    N = 7
    A = rng.normal(size=(4, N))
    var = rng.uniform(0.0, 1.0, size=(2, N))
    S = np.array([[0.5, 0.1], [0.1, 0.2]])
    expected = [[S[0, 0], S[1, 0], S[1, 1]]]
    for k in range(N):
        Ak = A[:, k].reshape(2, 2, order="F")
        S = Ak @ S @ Ak.T + (hm.B * (var[:, k] + hm.sigma_w)) @ hm.B.T
        expected.append([S[0, 0], S[1, 0], S[1, 1]])
    for jit in (False, True):  # the MPC compiles it when its jit is on
        got = prop.rollout_from_terms(A, var, np.array([0.5, 0.1, 0.2]), jit=jit)
        np.testing.assert_allclose(got, np.array(expected), rtol=1e-12)
    assert prop.rollout_function(N, jit=True) is not prop.rollout_function(N, jit=False)


def test_known_model_propagates_noise_and_feedback_exactly():
    A = np.array([[1.0, 0.1], [0.0, 0.9]])
    Bu = np.array([[0.0], [0.1]])
    Bw, sw = np.array([[0.0], [1.0]]), np.array([0.04])
    K = np.array([[-2.0, -1.0]])
    model = HybridModel.known(linear_model(A, Bu), Bw, sw)
    S = np.array([[0.3, 0.1], [0.1, 0.2]])
    x, u, p = np.array([1.0, -1.0]), np.array([0.5]), np.zeros(1)
    got = np.array(model.propagation(K=K).function()(x, u, p, vech(ca.DM(S)))).ravel()
    Acl = A + Bu @ K
    want = np.array(vech(ca.DM(Acl @ S @ Acl.T + Bw @ np.diag(sw) @ Bw.T))).ravel()
    np.testing.assert_allclose(got, want, atol=1e-14)
    np.testing.assert_allclose(
        np.array(model.mean_step()(x, u, p)).ravel(), A @ x + Bu @ u, atol=1e-14
    )
    with pytest.raises(ValueError, match="sigma_w must be 1 variances"):
        HybridModel.known(linear_model(A, Bu), Bw, np.array([-1.0]))
