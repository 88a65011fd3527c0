"""Tests of the exact GP: contract, scikit-learn oracle, gradients, subset, errors."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import approx_fprime

from bayesmpc.learning.gp import ExactGP, cholesky_jitter, exact_log_marginal_likelihood
from bayesmpc.learning.registry import regressor_class
from bayesmpc.learning.scaling import Standardizer
from bayesmpc.learning.subset import distance_subset
from tests.learning.contract import RegressorContract, toy_data


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    """One BLAS thread: for these small matrices threads only add overhead, and on a
    loaded 2-CPU machine multi-threaded OpenBLAS made the fits 10x slower."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        yield
        return
    with threadpool_limits(limits=1):
        yield


class TestExactGPContract(RegressorContract):
    @pytest.fixture
    def make_regressor(self):
        return lambda: ExactGP(n_restarts=1)


class TestExactGPSubsetContract(RegressorContract):
    @pytest.fixture
    def make_regressor(self):
        return lambda: ExactGP(n_restarts=0, noise_variance=0.01, subset_threshold=0.25)


def _oracle_data(n: int = 60, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(0, 10, n), rng.uniform(-5, 5, n)])
    y = np.sin(X[:, 0]) + 0.1 * X[:, 1] ** 2 + 0.1 * rng.standard_normal(n)
    return X, y


def _standardize(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, Standardizer]:
    sx, sy = Standardizer.fit(X), Standardizer.fit(y[:, None])
    return sx.transform(X), sy.transform(y[:, None])[:, 0], sy


HYPER = {"lengthscales": np.array([0.7, 1.9]), "sf2": 1.7, "sn2": 0.03}


def _fixed_gp(X: np.ndarray, y: np.ndarray) -> ExactGP:
    return ExactGP(
        optimize=False,
        noise_variance=HYPER["sn2"],
        initial_lengthscales=HYPER["lengthscales"],
        initial_signal_variance=HYPER["sf2"],
    ).fit(X, y)


def test_registry_kind():
    assert regressor_class("gp") is ExactGP


def test_matches_sklearn_with_fixed_hyperparameters():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    X, y = _oracle_data()
    Xs, ys, sy = _standardize(X, y)
    kernel = ConstantKernel(HYPER["sf2"], "fixed") * RBF(HYPER["lengthscales"], "fixed")
    sk = GaussianProcessRegressor(kernel, alpha=HYPER["sn2"], optimizer=None, normalize_y=False)
    sk.fit(Xs, ys)
    gp = _fixed_gp(X, y)

    Xt, _ = _oracle_data(40, seed=7)
    m_sk, s_sk = sk.predict(Standardizer.fit(X).transform(Xt), return_std=True)
    mean, var = gp.predict(Xt)
    scale = sy.scale[0]
    np.testing.assert_allclose((mean - sy.mean[0]) / scale, m_sk, rtol=0, atol=1e-8)
    np.testing.assert_allclose(var / scale**2, s_sk**2, rtol=0, atol=1e-8)

    lml_sk = sk.log_marginal_likelihood_value_
    assert abs(gp.log_marginal_likelihood - lml_sk) < 1e-8
    lml = exact_log_marginal_likelihood(Xs, ys, HYPER["lengthscales"], HYPER["sf2"], HYPER["sn2"])
    assert abs(lml - lml_sk) < 1e-8
    assert gp.noise_variance == pytest.approx(HYPER["sn2"] * scale**2, rel=1e-12)


def test_optimum_matches_sklearn():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    X, y = _oracle_data()
    Xs, ys, _ = _standardize(X, y)
    sn2 = 0.02
    kernel = ConstantKernel(1.0, (1e-3, 1e2)) * RBF([1.0, 1.0], (1e-2, 1e2))
    sk = GaussianProcessRegressor(
        kernel, alpha=sn2, normalize_y=False, n_restarts_optimizer=4, random_state=0
    ).fit(Xs, ys)
    gp = ExactGP(
        noise_variance=sn2,
        n_restarts=4,
        lengthscale_bounds=(1e-2, 1e2),
        signal_variance_bounds=(1e-3, 1e2),
    ).fit(X, y)
    np.testing.assert_allclose(
        np.log(gp.lengthscales), np.log(sk.kernel_.k2.length_scale), rtol=0, atol=1e-3
    )
    assert np.log(gp.signal_variance) == pytest.approx(
        np.log(sk.kernel_.k1.constant_value), abs=1e-3
    )
    assert gp.log_marginal_likelihood == pytest.approx(sk.log_marginal_likelihood_value_, abs=1e-3)
    assert gp.log_marginal_likelihood >= sk.log_marginal_likelihood_value_ - 1e-6


def test_lml_gradient_matches_finite_differences():
    X, y = _oracle_data(40)
    Xs, ys, _ = _standardize(X, y)
    theta0 = np.log([0.8, 1.5, 1.3, 0.05])

    def f(t: np.ndarray) -> float:
        return exact_log_marginal_likelihood(Xs, ys, np.exp(t[:2]), np.exp(t[2]), np.exp(t[3]))

    _, grad = exact_log_marginal_likelihood(
        Xs, ys, np.exp(theta0[:2]), np.exp(theta0[2]), np.exp(theta0[3]), return_grad=True
    )
    h = 1e-6
    fd = np.array([(f(theta0 + h * e) - f(theta0 - h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(grad, approx_fprime(theta0, f, 1e-7), rtol=1e-4, atol=1e-4)


def test_learned_noise_is_reasonable():
    rng = np.random.default_rng(4)
    X = rng.uniform(-2, 2, (150, 1))
    y = np.sin(2 * X[:, 0]) + 0.1 * rng.standard_normal(150)
    gp = ExactGP(n_restarts=2).fit(X, y)
    assert 0.1**2 / 2 < gp.noise_variance < 0.1**2 * 2
    assert gp.noise_variance == pytest.approx(
        gp.noise_variance_standardized * np.std(y) ** 2, rel=1e-12
    )
    _, var_noisy = gp.predict(X[:3], include_noise=True)
    assert np.all(var_noisy > gp.noise_variance)


def test_subset_fit_uses_distance_subset_of_standardized_inputs():
    X, y = toy_data(200)
    gp = ExactGP(n_restarts=0, noise_variance=0.01, subset_threshold=0.3).fit(X, y)
    idx = distance_subset(Standardizer.fit(X).transform(X), 0.3)
    assert gp.n_train == idx.size < 200
    summary = gp.summary()
    assert summary["n_train"] == idx.size and summary["n_total"] == 200
    assert summary["subset_threshold"] == 0.3
    # labels are standardized with the full y
    assert gp.noise_variance == pytest.approx(0.01 * np.std(y) ** 2, rel=1e-12)


def test_summary_contents():
    X, y = toy_data()
    gp = ExactGP(n_restarts=0).fit(X, y)
    s = gp.summary()
    for key in (
        "n_train",
        "lengthscales",
        "signal_variance",
        "noise_variance",
        "noise_variance_original",
        "log_marginal_likelihood",
        "fit_seconds",
        "subset_threshold",
    ):
        assert key in s
    assert s["kind"] == "gp" and s["n_train"] == gp.n_train == 80
    assert s["noise_variance"] == gp.noise_variance_standardized
    assert s["noise_variance_original"] == gp.noise_variance
    assert s["fit_seconds"] == gp.fit_seconds > 0
    assert np.isfinite(gp.log_marginal_likelihood)
    import json

    json.dumps(s)


def test_loaded_model_has_same_casadi_function(tmp_path):
    X, y = toy_data()
    gp = ExactGP(n_restarts=0).fit(X, y)
    gp.save(tmp_path / "gp")
    loaded = ExactGP.load(tmp_path / "gp")
    assert loaded.summary() == gp.summary()
    x0 = np.array([1010.0, 80.0])
    assert [float(v) for v in gp.to_casadi()(x0)] == [float(v) for v in loaded.to_casadi()(x0)]


def test_jacobian_matches_finite_differences_at_several_points():
    X, y = toy_data()
    gp = ExactGP(n_restarts=0).fit(X, y)
    f = gp.to_casadi(include_noise=True)
    x = ca.SX.sym("x", 2)
    jac = ca.Function("dfdx", [x], [ca.jacobian(ca.vertcat(*f(x)), x)])
    h = np.array([1e-3, 1e-4])
    for x0 in toy_data(5, seed=9)[0]:
        J = np.array(jac(x0))
        for j in range(2):
            e = np.zeros(2)
            e[j] = h[j]
            fd = (
                np.array(ca.vertcat(*f(x0 + e))).ravel() - np.array(ca.vertcat(*f(x0 - e))).ravel()
            ) / (2 * h[j])
            np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-8)


def test_variance_floor_keeps_variance_positive():
    X = np.linspace(0, 1, 30)[:, None]
    y = np.sin(3 * X[:, 0])
    gp = ExactGP(
        optimize=False, noise_variance=1e-6, initial_lengthscales=3.0, initial_signal_variance=1.0
    ).fit(X, y)
    _, var = gp.predict(X)
    assert np.all(var > 0)
    v = np.array([float(gp.to_casadi()(xi)[1]) for xi in X])
    assert np.all(v > 0)


def test_cholesky_jitter_adds_jitter_only_when_needed():
    K = np.ones((3, 3))
    L, jitter = cholesky_jitter(K)
    assert jitter > 0
    np.testing.assert_allclose(L @ L.T, K + jitter * np.eye(3), atol=1e-12)
    _, jitter = cholesky_jitter(np.eye(3))
    assert jitter == 0.0
    with pytest.raises(np.linalg.LinAlgError):
        cholesky_jitter(-np.eye(2))


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"noise_variance": -0.1}, ValueError, "noise_variance"),
        ({"noise_variance": 0.0}, ValueError, "noise_variance"),
        ({"noise_variance": "x"}, TypeError, "noise_variance"),
        ({"n_restarts": -1}, ValueError, "n_restarts"),
        ({"n_restarts": 1.5}, TypeError, "n_restarts"),
        ({"seed": -1}, ValueError, "seed"),
        ({"max_iter": 0}, ValueError, "max_iter"),
        ({"subset_threshold": 0.0}, ValueError, "subset_threshold"),
        ({"subset_threshold": -1.0}, ValueError, "subset_threshold"),
        ({"optimize": "yes"}, TypeError, "optimize"),
        ({"optimize": False}, ValueError, "noise_variance must be given"),
        ({"lengthscale_bounds": (1.0, 0.5)}, ValueError, "lengthscale_bounds"),
        ({"signal_variance_bounds": (0.0, 1.0)}, ValueError, "signal_variance_bounds"),
        ({"noise_variance_bounds": (1e-3,)}, ValueError, "noise_variance_bounds"),
        ({"initial_lengthscales": [1.0, -1.0]}, ValueError, "initial_lengthscales"),
        ({"initial_lengthscales": 1e3}, ValueError, "within the bounds"),
        ({"initial_signal_variance": 0.0}, ValueError, "initial_signal_variance"),
        ({"initial_signal_variance": 1e6}, ValueError, "within the bounds"),
    ],
)
def test_bad_settings(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        ExactGP(**kwargs)


def test_bad_fit_configurations():
    X, y = toy_data()
    with pytest.raises(ValueError, match="keeps only 1"):
        ExactGP(noise_variance=0.1, subset_threshold=100.0).fit(X, y)
    with pytest.raises(ValueError, match="2 entries"):
        ExactGP(initial_lengthscales=[1.0, 1.0, 1.0]).fit(X, y)
    with pytest.raises(ValueError, match="constant"):
        ExactGP().fit(X, np.ones(80))
