"""Batched learned terms (NumPy matrix operations over all stages) against the SX path.

Oracles: the SX expression of each model (``to_casadi``) and CasADi's own Jacobian of it,
column by column; central finite differences of ``predict``; and the plan terms of a
propagation without the batched form.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from bayesmpc import ExactGP, IndependentOutputs, PBPNetwork, SparseGP
from bayesmpc.control.coarse import coarsened
from bayesmpc.control.hybrid import HybridModel, state_features
from bayesmpc.control.propagation import BatchedPlanTerms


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


def _sx_terms(model, Zn: np.ndarray) -> list[np.ndarray]:
    """Mean, Jacobian (column-major) and variance of ``to_casadi`` at each column."""
    x = ca.SX.sym("x", Zn.shape[0])
    m, v = model.to_casadi()(x)
    one = ca.Function("one", [x], [m, ca.vec(ca.jacobian(m, x)), v])
    cols = [[np.array(a).ravel() for a in one(Zn[:, k])] for k in range(Zn.shape[1])]
    return [np.column_stack([c[i] for c in cols]) for i in range(3)]


@pytest.fixture(scope="module")
def sparse_gp() -> SparseGP:
    rng = np.random.default_rng(7)
    X = rng.uniform([0.0, 10.0], [5.0, 60.0], size=(60, 2))
    y = np.sin(X[:, 0]) + 0.02 * X[:, 1] + 0.05 * rng.normal(size=60)
    return SparseGP(n_inducing=8, n_restarts=0).fit(X, y)


@pytest.fixture(scope="module")
def bnn() -> PBPNetwork:
    rng = np.random.default_rng(5)
    X = rng.normal(size=(30, 2))
    return PBPNetwork(hidden=(5,), n_epochs=2).fit(X, X[:, 1] ** 2)


def test_gp_gradients_equal_their_sx_expression_and_jacobian(gp_bundle, sparse_gp) -> None:
    Zn = _columns(9)
    for model in (*gp_bundle.models, sparse_gp):
        mean, grad, var = model.predict_with_gradient(Zn.T)
        m_sx, g_sx, v_sx = _sx_terms(model, Zn)
        np.testing.assert_allclose(mean, m_sx[0], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(grad.T, g_sx, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(var, v_sx[0], rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose((mean, var), model.predict(Zn.T), rtol=1e-12, atol=1e-12)


def test_gp_gradient_matches_finite_differences(gp_bundle) -> None:
    gp, X = gp_bundle.models[1], _columns(4).T
    _, grad, _ = gp.predict_with_gradient(X)
    for j, h in enumerate((1e-5, 1e-4)):
        step = np.zeros(2)
        step[j] = h
        fd = (gp.predict(X + step)[0] - gp.predict(X - step)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-5, atol=1e-7)


def test_the_generic_gradient_is_the_mapped_sx_expression(bnn) -> None:
    assert not bnn.fast_batch
    Zn = _columns(4) / 30.0
    got = bnn.predict_with_gradient(Zn.T)
    want = _sx_terms(bnn, Zn)
    np.testing.assert_allclose(got[0], want[0][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[1].T, want[1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[2], want[2][0], rtol=1e-12, atol=1e-12)


def test_predict_with_gradient_checks_its_input(bnn) -> None:
    with pytest.raises(ValueError, match="X"):
        bnn.predict_with_gradient(np.zeros((3, 5)))


def test_bundle_batch_stacks_outputs_and_column_major_jacobians(gp_bundle) -> None:
    Zn = _columns(5)
    got = gp_bundle.batch_terms(Zn)
    for g, w in zip(got, _sx_terms(gp_bundle, Zn), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-10)


def test_gps_take_the_numpy_form_from_batch_min_points_on(gp_bundle, sparse_gp, monkeypatch):
    import bayesmpc.learning.gp as gp_module

    for limit, fast in ((40, True), (41, False)):  # gp_bundle: 40 points per output
        monkeypatch.setattr(gp_module, "BATCH_MIN_POINTS", limit)
        assert gp_bundle.fast_batch is fast
    monkeypatch.setattr(gp_module, "BATCH_MIN_POINTS", 8)  # its inducing inputs
    assert sparse_gp.fast_batch


def test_a_bundle_is_fast_only_if_every_output_is(gp_bundle, bnn, monkeypatch) -> None:
    import bayesmpc.learning.gp as gp_module

    monkeypatch.setattr(gp_module, "BATCH_MIN_POINTS", 1)
    assert gp_bundle.fast_batch
    assert not IndependentOutputs([gp_bundle.models[0], bnn], ("a", "b")).fast_batch


def _hybrid(bundle: IndependentOutputs, batch: bool) -> HybridModel:
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    f = ca.vertcat(x[0] + 0.1 * x[1] * u[0] - 0.01 * p[0], 0.9 * x[1] + u[0] * x[0] ** 2 / 50)
    return HybridModel(
        nominal=ca.Function("f", [x, u, p], [f]),
        mismatch=bundle.to_casadi(),
        B=np.array([[1.0, 0.0], [0.3, 1.0]]),
        sigma_w=np.array([0.1, 0.2]),
        feature_map=state_features(2, 1),
        mismatch_batch=bundle.batch_terms if batch else None,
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
    assert isinstance(props[1].plan_terms(N), BatchedPlanTerms)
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


def test_bundle_gradient_function_stacks_outputs_and_keeps_the_cautious_variance(bnn) -> None:
    """Means, variances and the (n_outputs × n_features) Jacobian of the bundle; with
    caution, the variance of the cautious mismatch (the mean is not inflated)."""
    from bayesmpc.learning.support import DataSupport

    bundle = IndependentOutputs([bnn, bnn], ("a", "b"))
    X = np.random.default_rng(8).normal(size=(30, 2))
    bundle.support = DataSupport.from_inputs(X, inflation=[0.5, 2.0])
    x = ca.SX.sym("x", 2)
    for caution in (False, True):
        mean, var = bundle.to_casadi(caution=caution)(x)
        want = ca.Function("w", [x], [mean, var, ca.jacobian(mean, x)])
        got = bundle.to_casadi_with_gradient(caution=caution)
        for xi in (np.array([0.3, -0.2]), np.array([4.0, 3.0])):
            for g, w in zip(got(xi), want(xi), strict=True):
                np.testing.assert_allclose(np.array(g), np.array(w), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("multiplicity", [1, 3])
def test_plan_terms_with_the_mismatch_gradient_equal_differentiated_ones(bnn, multiplicity) -> None:
    bundle = IndependentOutputs([bnn, bnn], ("a", "b"))
    K = np.array([[0.2, -0.1]])
    props = []
    for grad in (None, bundle.to_casadi_with_gradient()):
        hm = dataclasses.replace(_hybrid(bundle, batch=False), mismatch_gradient=grad)
        props.append(coarsened(hm.propagation(K=K), multiplicity))
    assert props[1].mismatch_gradient is not None
    N = 5
    rng = np.random.default_rng(9)
    X, U = _columns(N) / 30.0, rng.uniform(0.0, 2.0, size=(1, N))
    P = rng.uniform(5000.0, 6000.0, size=(1, N))
    reference, closed = (prop.plan_terms(N)(X, U, P) for prop in props)
    for got, want in zip(closed, reference, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "gradient",
    [
        "not a function",
        ca.Function("g", [ca.SX.sym("z", 2)], [ca.SX.zeros(2), ca.SX.zeros(2)]),
        ca.Function("g", [ca.SX.sym("z", 2)], [ca.SX.zeros(2), ca.SX.zeros(2), ca.SX.zeros(2)]),
    ],
)
def test_mismatch_gradient_must_give_mean_var_and_jacobian(gp_bundle, gradient) -> None:
    with pytest.raises(ValueError, match="mismatch_gradient must be a CasADi function"):
        dataclasses.replace(_hybrid(gp_bundle, batch=False), mismatch_gradient=gradient)


def test_batch_terms_check_the_shape_but_pass_non_finite_plans_through(gp_bundle) -> None:
    with pytest.raises(ValueError, match=r"Z must have shape \(2, N\)"):
        gp_bundle.batch_terms(np.zeros((3, 4)))
    Z = _columns(3)
    Z[0, 1] = np.nan
    mean, _, _ = gp_bundle.batch_terms(Z)
    assert np.isnan(mean[:, 1]).all() and np.isfinite(mean[:, [0, 2]]).all()


def test_from_learned_wires_the_fast_forms(gp_bundle, bnn, monkeypatch) -> None:
    """The BNN gets its closed-form gradient and no batch; a GP from BATCH_MIN_POINTS on
    gets the batch, but not with caution (the batch has no data-support inflation)."""
    import bayesmpc.learning.gp as gp_module
    from bayesmpc.learning.support import DataSupport

    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p")
    nominal = ca.Function("f", [x, u, p], [0.9 * x])
    args = (np.eye(2), [0.1, 0.1], state_features(2, 1))
    bnns = IndependentOutputs([bnn, bnn], ("a", "b"))
    model = HybridModel.from_learned(nominal, bnns, *args)
    assert model.mismatch_batch is None and model.mismatch_gradient is not None
    assert model.mismatch_mean is not None
    monkeypatch.setattr(gp_module, "BATCH_MIN_POINTS", 1)
    batched = HybridModel.from_learned(nominal, gp_bundle, *args)
    # the plan terms take the batch, so the SX gradient form is not built
    assert batched.mismatch_batch is not None and batched.mismatch_gradient is None
    z = np.array([1.0, 30.0])
    want = 0.9 * z + np.array(gp_bundle.predict(z[None, :])[0]).ravel()
    got = np.array(batched.mean_step()(z, 0.0, 0.0)).ravel()
    np.testing.assert_allclose(got, want, rtol=1e-10)
    support = DataSupport.from_inputs(_columns(30).T, inflation=[0.5, 2.0])
    supported = IndependentOutputs(gp_bundle.models, ("a", "b"), support=support)
    cautious = HybridModel.from_learned(nominal, supported, *args, caution=True)
    assert cautious.mismatch_batch is None
    z = np.array([1.0, 30.0])
    want = np.array(supported.to_casadi(caution=True)(z)[1])
    np.testing.assert_allclose(np.array(cautious.mismatch(z)[1]), want)
    np.testing.assert_allclose(np.array(cautious.mismatch_gradient(z)[1]), want)


def _fresh_gp(n: int, seed: int) -> ExactGP:
    rng = np.random.default_rng(seed)
    X = rng.uniform([0.0, 10.0], [5.0, 60.0], size=(n, 2))
    return ExactGP(n_restarts=0).fit(X, np.sin(X[:, 0]) + 0.01 * X[:, 1])


def test_mean_form_equals_predict(gp_bundle, sparse_gp, bnn) -> None:
    """``to_casadi_mean`` is the mean of ``predict`` (GP: kernel vector times weights; BNN:
    that of its moments), and the bundle's stacks the outputs'."""
    Z = _columns(5)
    for model in (gp_bundle.models[0], sparse_gp):
        got = np.array(model.to_casadi_mean().map(5)(Z)).ravel()
        np.testing.assert_allclose(got, model.predict(Z.T)[0], rtol=1e-10, atol=1e-12)
    bnn_z = np.random.default_rng(8).normal(size=(2, 5))
    got = np.array(bnn.to_casadi_mean().map(5)(bnn_z)).ravel()
    np.testing.assert_allclose(got, bnn.predict(bnn_z.T)[0], rtol=1e-10, atol=1e-12)
    got = np.array(gp_bundle.to_casadi_mean().map(5)(Z))
    np.testing.assert_allclose(got, gp_bundle.predict(Z.T)[0].T, rtol=1e-10, atol=1e-12)


def test_large_gp_casadi_form_is_mx_and_expands_to_the_same(monkeypatch) -> None:
    """From BATCH_MIN_POINTS kernel points on a GP's ``to_casadi`` is built from MX matrix
    operations (not its O(n²) scalar variance); evaluated as it is, or expanded inside
    an SX expression, it equals ``predict``."""
    import bayesmpc.learning.gp as gp_module

    small = _fresh_gp(30, 11)
    assert small.to_casadi().class_name() == "SXFunction"
    monkeypatch.setattr(gp_module, "BATCH_MIN_POINTS", 30)
    big = _fresh_gp(30, 11)
    fn = big.to_casadi()
    assert fn.class_name() == "MXFunction"
    Z = _columns(4)
    mean, var = big.predict(Z.T)
    for k in range(Z.shape[1]):
        m, v = fn(Z[:, k])
        assert float(m) == pytest.approx(mean[k], rel=1e-10)
        assert float(v) == pytest.approx(var[k], rel=1e-8)
    x = ca.SX.sym("x", 2)
    inlined = ca.Function("inlined", [x], [*fn(x)])
    assert inlined.class_name() == "SXFunction"
    m, v = inlined(Z[:, 0])
    assert float(m) == pytest.approx(mean[0], rel=1e-10)
    assert float(v) == pytest.approx(var[0], rel=1e-8)
    bundle = IndependentOutputs([big, small], ("a", "b"))
    assert bundle.to_casadi().class_name() == "MXFunction"
    np.testing.assert_allclose(
        np.array(bundle.to_casadi()(Z[:, 1])[1]).ravel(),
        bundle.predict(Z[:, 1][None, :])[1].ravel(),
        rtol=1e-8,
    )


def test_mismatch_mean_of_the_wrong_shape_is_rejected(gp_bundle) -> None:
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p")
    nominal = ca.Function("f", [x, u, p], [0.9 * x])
    z = ca.SX.sym("z", 2)
    one_output = ca.Function("m", [z], [z[0]])
    with pytest.raises(ValueError, match="mismatch_mean must be a CasADi function"):
        HybridModel(
            nominal,
            gp_bundle.to_casadi(),
            np.eye(2),
            [0.1, 0.1],
            state_features(2, 1),
            mismatch_mean=one_output,
        )
