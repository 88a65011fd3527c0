"""Tests of the data-support measure on 1-D toys with closed-form answers."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from bayesmpc.io import ArtifactError
from bayesmpc.learning.scaling import Standardizer
from bayesmpc.learning.support import DataSupport, support_from_training

IDENTITY = Standardizer(mean=np.zeros(1), scale=np.ones(1))


def _closed_form_d2(x: np.ndarray, centers: np.ndarray, tau: float) -> np.ndarray:
    r = (x[:, None] - centers[None, :]) ** 2
    return -tau * np.log(np.mean(np.exp(-r / tau), axis=1))


def test_one_centre_is_the_squared_exponential_deficit():
    ell = 0.5
    s = DataSupport([[0.0]], IDENTITY, [2.0], lengthscale=ell)
    x = np.linspace(-3, 3, 61)
    expected = 1.0 - np.exp(-(x**2) / (2 * ell**2))
    np.testing.assert_allclose(s.deficit(x[:, None]), expected, rtol=1e-12, atol=1e-15)
    f = s.function()
    np.testing.assert_allclose([float(f(v)) for v in x], expected, rtol=1e-12, atol=1e-15)


def test_two_centres_log_mean_exp_and_bounds():
    centers = np.array([-1.0, 1.0])
    s = DataSupport(centers[:, None], IDENTITY, [1.0], lengthscale=0.3, temperature=0.2)
    x = np.linspace(-4, 4, 81)
    d2 = _closed_form_d2(x, centers, 0.2)
    np.testing.assert_allclose(s.distance2(x[:, None]), d2, rtol=1e-12)
    rmin = np.min((x[:, None] - centers[None, :]) ** 2, axis=1)
    assert np.all(d2 >= rmin - 1e-12)
    assert np.all(d2 <= rmin + 0.2 * math.log(2) + 1e-12)
    f = s.function()
    np.testing.assert_allclose(
        [float(f(v)) for v in x], 1 - np.exp(-d2 / (2 * 0.3**2)), rtol=1e-10, atol=1e-14
    )


def test_default_temperature_bounds_the_deficit_at_the_data():
    centers = np.linspace(0, 10, 11)[:, None]
    eps = 0.05
    s = DataSupport(centers, IDENTITY, [1.0], lengthscale=0.2, at_data=eps)
    assert s.temperature == pytest.approx(2 * 0.2**2 * eps / math.log(11))
    assert np.all(s.deficit(centers) <= 1 - math.exp(-eps) + 1e-12)
    assert s.deficit(np.array([[100.0]]))[0] == pytest.approx(1.0)


def test_wrap_adds_c_times_deficit_and_keeps_the_mean():
    z = ca.SX.sym("z", 1)
    mismatch = ca.Function("m", [z], [ca.vertcat(2 * z, -z), ca.vertcat(0.1, 0.2)])
    ell, c = 0.5, np.array([3.0, 7.0])
    s = DataSupport([[0.0]], IDENTITY, c, lengthscale=ell)
    wrapped = s.wrap(mismatch)
    for x in (0.0, 0.4, 2.0, 50.0):
        mean, var = (np.asarray(v).ravel() for v in wrapped(x))
        delta = 1 - math.exp(-(x**2) / (2 * ell**2))
        np.testing.assert_allclose(mean, [2 * x, -x])
        np.testing.assert_allclose(var, [0.1 + 3.0 * delta, 0.2 + 7.0 * delta], rtol=1e-12)
    with pytest.raises(ValueError, match="outputs"):
        DataSupport([[0.0]], IDENTITY, [1.0]).wrap(mismatch)


def test_smooth_gradient_between_centres():
    s = DataSupport([[-1.0], [1.0]], IDENTITY, [1.0], lengthscale=0.5)
    x = ca.SX.sym("x", 1)
    g = ca.Function("g", [x], [ca.jacobian(s.deficit_sym(x), x)])
    assert float(g(0.0)) == pytest.approx(0.0, abs=1e-12)  # symmetric
    assert np.isfinite(float(g(1e-3))) and np.isfinite(float(g(300.0)))
    h = 1e-6
    fd = (float(s.function()(0.5 + h)) - float(s.function()(0.5 - h))) / (2 * h)
    assert float(g(0.5)) == pytest.approx(fd, rel=1e-5)


def test_standardized_units_and_training_constructor(tmp_path):
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, (200, 1)) * 10 + 5  # mean ~10, std ~2.9
    Y = np.column_stack([rng.normal(0, 2, 200), rng.normal(0, 3, 200)])
    s = support_from_training(X, Y, lengthscale=0.1)
    np.testing.assert_allclose(s.inflation, Y.var(axis=0))
    # every training input lies within the resolution (ℓ/2) of a centre
    Z = s.scaler.transform(X)
    dmin = np.min(np.abs(Z - s.centers.T), axis=1)
    assert np.all(dmin <= 0.05 + 1e-12)
    # far outside the inputs, in original units, the deficit is 1
    assert s.deficit(np.array([[40.0]]))[0] == pytest.approx(1.0)
    s.save(tmp_path / "support")
    t = DataSupport.load(tmp_path / "support")
    x = np.linspace(0, 20, 9)[:, None]
    np.testing.assert_array_equal(t.deficit(x), s.deficit(x))
    (tmp_path / "support.npz").write_bytes(b"junk")
    with pytest.raises((ArtifactError, ValueError, OSError)):
        DataSupport.load(tmp_path / "support")
