"""Batched learned terms (matrix operations over all stages) against the per-stage SX path.

Oracle: the existing SX expression of each model (``to_casadi``) and CasADi's own Jacobian
of it, column by column; and the plan terms of a propagation without the batched form.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from bayesmpc import ExactGP, IndependentOutputs, PBPNetwork
from bayesmpc.control.coarse import coarsened
from bayesmpc.control.hybrid import HybridModel, state_features


@pytest.fixture(scope="module")
def gp_bundle() -> IndependentOutputs:
    rng = np.random.default_rng(3)
    X = rng.uniform([0.0, 10.0], [5.0, 60.0], size=(40, 2))  # two features, other units
    y0 = np.sin(X[:, 0]) + 0.01 * X[:, 1] + 0.05 * rng.normal(size=40)
    y1 = 100.0 + 30.0 * np.cos(0.1 * X[:, 1]) + rng.normal(size=40)
    models = [ExactGP(n_restarts=0).fit(X, y) for y in (y0, y1)]
    return IndependentOutputs(models, ("a", "b"))


def _columns(N: int) -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.uniform([-1.0, 0.0], [6.0, 70.0], size=(N, 2)).T  # (2, N), some outside


def test_exact_gp_batch_equals_its_sx_expression_and_jacobian(gp_bundle) -> None:
    Zn = _columns(9)
    Z = ca.MX.sym("Z", 2, Zn.shape[1])
    for gp in gp_bundle.models:
        mean, grad, var = (np.array(v) for v in ca.Function("b", [Z], list(gp.casadi_batch(Z)))(Zn))
        x = ca.SX.sym("x", 2)
        m, v = gp.to_casadi()(x)
        one = ca.Function("one", [x], [m, ca.jacobian(m, x).T, v])
        for k in range(Zn.shape[1]):
            m_k, g_k, v_k = (np.array(a).ravel() for a in one(Zn[:, k]))
            np.testing.assert_allclose(mean[:, k], m_k, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(grad[:, k], g_k, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(var[:, k], v_k, rtol=1e-8, atol=1e-12)


def test_bundle_batch_stacks_outputs_and_column_major_jacobians(gp_bundle) -> None:
    Zn = _columns(5)
    Z = ca.MX.sym("Z", 2, 5)
    mean, jac, var = (
        np.array(v) for v in ca.Function("b", [Z], list(gp_bundle.casadi_batch(Z)))(Zn)
    )
    x = ca.SX.sym("x", 2)
    m, v = gp_bundle.to_casadi()(x)
    one = ca.Function("one", [x], [m, ca.vec(ca.jacobian(m, x)), v])
    for k in range(5):
        m_k, j_k, v_k = (np.array(a).ravel() for a in one(Zn[:, k]))
        np.testing.assert_allclose(mean[:, k], m_k, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(jac[:, k], j_k, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(var[:, k], v_k, rtol=1e-8, atol=1e-12)


def test_a_model_without_batched_form_gives_none() -> None:
    rng = np.random.default_rng(5)
    X = rng.normal(size=(30, 2))
    gp = ExactGP(n_restarts=0).fit(X, X[:, 0])
    bnn = PBPNetwork(hidden=(5,), n_epochs=2).fit(X, X[:, 1])
    assert bnn.casadi_batch(ca.MX.sym("Z", 2, 3)) is None
    assert IndependentOutputs([gp, bnn], ("a", "b")).casadi_batch(ca.MX.sym("Z", 2, 3)) is None


def _hybrid(bundle: IndependentOutputs, batch: bool) -> HybridModel:
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    f = ca.vertcat(x[0] + 0.1 * x[1] * u[0] - 0.01 * p[0], 0.9 * x[1] + u[0] * x[0] ** 2 / 50)
    return HybridModel(
        nominal=ca.Function("f", [x, u, p], [f]),
        mismatch=bundle.to_casadi(),
        B=np.array([[1.0, 0.0], [0.3, 1.0]]),
        sigma_w=np.array([0.1, 0.2]),
        feature_map=state_features(2, 1),
        mismatch_batch=bundle.casadi_batch if batch else None,
    )


@pytest.mark.parametrize("multiplicity", [1, 3])
def test_batched_plan_terms_equal_the_per_stage_ones(gp_bundle, multiplicity) -> None:
    """Mean, Jacobian, features, variance, closed-loop and parameter Jacobians, with
    feedback, also for a coarse stage (the batched mismatch is scaled like the other)."""
    K = np.array([[0.2, -0.1]])
    props = [
        coarsened(_hybrid(gp_bundle, batch).propagation(K=K), multiplicity)
        for batch in (False, True)
    ]
    N = 6
    rng = np.random.default_rng(6)
    X = _columns(N)
    U = rng.uniform(0.0, 2.0, size=(1, N))
    P = rng.uniform(5000.0, 6000.0, size=(1, N))
    reference, batched = (prop.plan_terms(N)(X, U, P) for prop in props)
    assert "batch" in props[1].plan_terms(N).function.name()
    for got, want in zip(batched, reference, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10)


def test_mismatch_batch_must_be_callable(gp_bundle) -> None:
    with pytest.raises(TypeError, match="mismatch_batch must be a callable"):
        HybridModel(
            nominal=ca.Function(
                "f", [ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p")], [ca.SX.zeros(2)]
            ),
            mismatch=gp_bundle.to_casadi(),
            B=np.eye(2),
            sigma_w=np.ones(2),
            feature_map=state_features(2, 1),
            mismatch_batch="batched",
        )
