"""The disturbance models: conditional Gaussians against independent oracles."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from bayesmpc.disturbances import (
    ConstantForecast,
    DisturbanceModel,
    GaussianProcessForecast,
    KnownFuture,
    TimeKernel,
)
from bayesmpc.disturbances.gp_forecast import conditional, scaled


def _kernel() -> TimeKernel:
    return TimeKernel(variance=4.0, lengthscale=1.5, mean=10.0, offset=0.25, noise=0.01)


def test_conditional_matches_sklearn_posterior():
    k = _kernel()
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, 6.0, 12))
    y = 10.0 + rng.normal(0.0, 2.0, t.size)
    ts = np.linspace(5.0, 9.0, 7)
    mean, cov = conditional(k, t, y, ts)
    oracle = GaussianProcessRegressor(
        kernel=ConstantKernel(0.25, "fixed") + ConstantKernel(4.0, "fixed") * RBF(1.5, "fixed"),
        alpha=0.01,
        optimizer=None,
    ).fit(t[:, None], y - 10.0)
    m_ref, c_ref = oracle.predict(ts[:, None], return_cov=True)
    np.testing.assert_allclose(mean, m_ref + 10.0, atol=1e-9)
    np.testing.assert_allclose(cov, c_ref, atol=1e-9)


def test_conditional_matches_the_closed_form_gaussian():
    """Joint Gaussian of (history, future) conditioned by the Schur complement."""
    k = _kernel()
    t, ts = np.array([0.0, 0.5, 1.0]), np.array([1.5, 3.0])
    y = np.array([9.0, 10.5, 11.0])
    allt = np.concatenate([t, ts])
    C = k(allt, allt)
    C[:3, :3] += 0.01 * np.eye(3)
    A, Bm, D = C[:3, :3], C[:3, 3:], C[3:, 3:]
    mean, cov = conditional(k, t, y, ts)
    np.testing.assert_allclose(mean, 10.0 + Bm.T @ np.linalg.solve(A, y - 10.0), atol=1e-12)
    np.testing.assert_allclose(cov, D - Bm.T @ np.linalg.solve(A, Bm), atol=1e-12)


def test_forecast_uses_window_and_stride_and_stacks_channels():
    gp = GaussianProcessForecast([_kernel(), scaled(_kernel(), 2.0)], window=6, stride=2)
    assert isinstance(gp, DisturbanceModel)
    for i in range(10):
        gp.observe(0.1 * i, np.array([10.0 + i, 5.0 - i]))
    t, y = gp.history()
    np.testing.assert_allclose(t, [0.5, 0.7, 0.9])  # the last 6, every 2nd from the newest
    assert y.shape == (3, 2)
    f = gp.forecast(np.array([1.0, 1.2, 1.4]))
    assert f.mean.shape == (3, 2) and f.cov.shape == (6, 6)
    m0, c0 = conditional(_kernel(), t, y[:, 0], np.array([1.0, 1.2, 1.4]))
    np.testing.assert_allclose(f.mean[:, 0], m0)
    np.testing.assert_allclose(f.cov[0::2, 0::2], c0)
    assert np.all(f.cov[0::2, 1::2] == 0.0)  # independent channels
    gp.observe(0.9, np.array([0.0, 0.0]))  # same time again: replaces the last sample
    assert gp.history()[1][-1].tolist() == [0.0, 0.0]
    gp.reset()
    assert gp.history()[0].size == 0
    f = gp.forecast(np.array([0.0, 1.0]))  # no history: the prior
    np.testing.assert_allclose(f.mean[:, 0], 10.0)


def test_fit_recovers_the_hyperparameters_of_sampled_paths():
    true = TimeKernel(variance=9.0, lengthscale=2.0, mean=3.0, noise=1e-2)
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 40.0, 120)
    C = true(t, t) + 1e-2 * np.eye(t.size)
    L = np.linalg.cholesky(C)
    series = [(t, 3.0 + L @ rng.standard_normal(t.size)) for _ in range(8)]
    k = GaussianProcessForecast.fit(series, lengthscale=1.0, noise=1e-2)
    assert k.lengthscale == pytest.approx(2.0, rel=0.15)
    assert k.variance == pytest.approx(9.0, rel=0.35)
    assert k.mean == pytest.approx(3.0, abs=1.5)
    ratio = GaussianProcessForecast([k], window=20, stride=1).forecast_variance_ratio(
        series, np.array([0.5, 1.0, 2.0])
    )
    assert 0.6 < ratio < 1.5  # calibrated on data from its own kind


def test_constant_and_known_future():
    c = ConstantForecast(1)
    c.observe(0.0, np.array([7.0]))
    f = c.forecast(np.arange(3.0))
    assert f.mean.ravel().tolist() == [7.0, 7.0, 7.0] and not f.uncertain
    k = KnownFuture(1)
    k.set_signal(lambda t: 2 * t)
    np.testing.assert_allclose(k.forecast(np.array([1.0, 2.0])).mean.ravel(), [2.0, 4.0])


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: TimeKernel(variance=0.0, lengthscale=1.0), ValueError, "variance"),
        (lambda: TimeKernel(variance=1.0, lengthscale=-1.0), ValueError, "lengthscale"),
        (lambda: TimeKernel(variance=1.0, lengthscale=1.0, noise=0.0), ValueError, "noise"),
        (lambda: GaussianProcessForecast([]), TypeError, "kernels"),
        (lambda: GaussianProcessForecast([_kernel()], window=0), ValueError, "window"),
        (lambda: GaussianProcessForecast([_kernel()], cache=0), ValueError, "cache"),
        (lambda: GaussianProcessForecast.fit([], lengthscale=1.0), ValueError, "series"),
        (lambda: ConstantForecast(1).forecast(np.zeros(2)), RuntimeError, "observe"),
        (lambda: KnownFuture(1).forecast(np.zeros(2)), RuntimeError, "set_signal"),
        (lambda: KnownFuture(1).set_signal(3), TypeError, "callable"),
        (lambda: scaled(_kernel(), 0.0), ValueError, "factor"),
    ],
)
def test_bad_input_is_named(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_time_must_not_decrease():
    gp = GaussianProcessForecast([_kernel()])
    gp.observe(1.0, np.array([1.0]))
    with pytest.raises(ValueError, match="must not decrease"):
        gp.observe(0.5, np.array([1.0]))
    with pytest.raises(ValueError, match="p"):
        gp.observe(2.0, np.array([1.0, 2.0]))


def test_gains_of_a_growing_history_are_kept_for_the_next_loop():
    gp = GaussianProcessForecast([_kernel()], window=12, stride=1, cache=13)
    runs = []
    for _ in range(2):  # two closed loops on the same grid
        gp.reset()
        means = []
        for k in range(12):
            gp.observe(0.5 * k, np.array([float(k % 3)]))
            means.append(gp.forecast(0.5 * (k + np.arange(1, 4))).mean)
        runs.append(np.array(means))
    assert len(gp._gains) == 12  # one pattern per history length, none evicted
    np.testing.assert_array_equal(runs[0], runs[1])
