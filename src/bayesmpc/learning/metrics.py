"""Accuracy and calibration metrics of Gaussian predictive distributions.

Every function takes one output at a time: targets ``y``, predictive means ``mean``
and predictive variances ``var`` as 1-D arrays of the same length ``n >= 1`` (any
units, as long as they agree; ``var`` in those units squared). Mismatched shapes,
NaN or infinite values and non-positive variances raise ``ValueError`` naming the
argument.

Calibration follows Kuleshov, Fenner and Ermon (2018), "Accurate uncertainties for
deep learning using calibrated regression": for each expected confidence level
``p`` the *observed* frequency is the fraction of test points whose predictive CDF
value ``F_i(y_i) = Phi((y_i - mean_i) / sqrt(var_i))`` is ``<= p``. A calibrated
model has observed = expected; the miscalibration area is the area between that
curve and the diagonal.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from bayesmpc.validation import as_finite_array, check_probability

DEFAULT_LEVELS = np.linspace(0.0, 1.0, 101)
"""The default expected confidence levels 0, 0.01, ..., 1 (101 levels).

The end points are included so that the trapezoid of :func:`~bayesmpc.miscalibration_area`
spans the whole unit interval (the observed frequency is 0 at p = 0 and 1 at p = 1
for continuous predictive distributions).
"""


def _check_1d(name: str, value: Any) -> np.ndarray:
    arr = as_finite_array(name, value)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one output), got an array of shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} must not be empty")
    return arr


def _check_same_shape(**arrays: np.ndarray) -> None:
    shapes = {name: a.shape for name, a in arrays.items()}
    if len(set(shapes.values())) != 1:
        listed = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
        raise ValueError(f"arrays must have the same shape, got {listed}")


def _check_predictive(
    y: Any, mean: Any, var: Any | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    y_arr, mean_arr = _check_1d("y", y), _check_1d("mean", mean)
    if var is None:
        _check_same_shape(y=y_arr, mean=mean_arr)
        return y_arr, mean_arr, None
    var_arr = _check_1d("var", var)
    _check_same_shape(y=y_arr, mean=mean_arr, var=var_arr)
    bad = np.flatnonzero(var_arr <= 0)
    if bad.size:
        raise ValueError(
            f"var must be > 0 everywhere; {bad.size} entries are not "
            f"(first at index {bad[0]}: {var_arr[bad[0]]})"
        )
    return y_arr, mean_arr, var_arr


def rmse(y: Any, mean: Any) -> float:
    """Root-mean-square error between targets ``y`` and predictions ``mean`` (units of y).

    Example
    -------
    >>> from bayesmpc import rmse
    >>> rmse([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 6.0])
    1.0
    """
    y_arr, mean_arr, _ = _check_predictive(y, mean)
    return float(np.sqrt(np.mean((y_arr - mean_arr) ** 2)))


def gaussian_nll(y: Any, mean: Any, var: Any) -> float:
    """Mean over points of ``-log N(y_i; mean_i, var_i)`` (nats; depends on the units of y).

    ``var`` in the units of y squared, > 0 everywhere.

    Example
    -------
    >>> import math
    >>> from bayesmpc import gaussian_nll
    >>> nll = gaussian_nll([0.0, 0.0], [0.0, 0.0], [1.0, 1.0])
    >>> math.isclose(nll, 0.5 * math.log(2 * math.pi))
    True
    >>> gaussian_nll([0.0], [0.0], [0.0])
    Traceback (most recent call last):
    ...
    ValueError: var must be > 0 everywhere; 1 entries are not (first at index 0: 0.0)
    """
    y_arr, mean_arr, var_arr = _check_predictive(y, mean, var)
    assert var_arr is not None
    nll = 0.5 * (math.log(2.0 * math.pi) + np.log(var_arr) + (y_arr - mean_arr) ** 2 / var_arr)
    return float(np.mean(nll))


def predictive_cdf(y: Any, mean: Any, var: Any) -> np.ndarray:
    """The predictive CDF value ``F_i(y_i)`` of every point, in [0, 1]."""
    y_arr, mean_arr, var_arr = _check_predictive(y, mean, var)
    assert var_arr is not None
    return ndtr((y_arr - mean_arr) / np.sqrt(var_arr))


def _check_levels(levels: Any) -> np.ndarray:
    arr = _check_1d("levels", levels)
    if np.any((arr < 0) | (arr > 1)):
        raise ValueError("levels must lie in [0, 1]")
    if arr.size > 1 and np.any(np.diff(arr) <= 0):
        raise ValueError("levels must be strictly increasing")
    return arr


def calibration_curve(
    y: Any, mean: Any, var: Any, levels: Any | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Expected confidence levels and observed frequencies (Kuleshov et al. 2018).

    ``observed[k]`` is the fraction of points with ``F_i(y_i) <= levels[k]``.
    ``levels`` defaults to :data:`~bayesmpc.learning.metrics.DEFAULT_LEVELS` (0, 0.01, ..., 1); custom levels
    must be strictly increasing within [0, 1]. Returns ``(expected, observed)``, both
    probabilities (dimensionless).

    Example
    -------
    >>> from bayesmpc import calibration_curve
    >>> y, mean, var = [-1.0, 0.0, 1.0, 2.0], [0.0] * 4, [1.0] * 4
    >>> expected, observed = calibration_curve(y, mean, var, levels=[0.25, 0.5, 0.75])
    >>> observed.tolist()  # F(y) = 0.16, 0.5, 0.84, 0.98
    [0.25, 0.5, 0.5]
    """
    expected = DEFAULT_LEVELS.copy() if levels is None else _check_levels(levels)
    cdf = np.sort(predictive_cdf(y, mean, var))
    observed = np.searchsorted(cdf, expected, side="right") / cdf.size
    return expected, observed


def miscalibration_area(expected: Any, observed: Any) -> float:
    """Area between the calibration curve and the diagonal, in [0, 0.5].

    The trapezoid rule applied to ``|observed - expected|`` over ``expected``
    (at least two strictly increasing levels in [0, 1]). With the default 101 levels
    the quadrature error is below about 0.01 for any curve. Dimensionless.

    Example
    -------
    >>> from bayesmpc import miscalibration_area
    >>> miscalibration_area([0.0, 0.5, 1.0], [0.0, 0.5, 1.0])  # calibrated
    0.0
    >>> miscalibration_area([0.0, 0.5, 1.0], [0.0, 1.0, 1.0])  # overconfident: triangle
    0.25
    """
    exp_arr = _check_levels(expected)
    obs_arr = _check_1d("observed", observed)
    _check_same_shape(expected=exp_arr, observed=obs_arr)
    if exp_arr.size < 2:
        raise ValueError("expected needs at least 2 levels to integrate")
    if np.any((obs_arr < 0) | (obs_arr > 1)):
        raise ValueError("observed frequencies must lie in [0, 1]")
    gap = np.abs(obs_arr - exp_arr)
    return float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(exp_arr)))


def interval_coverage(y: Any, mean: Any, var: Any, level: float) -> float:
    """Fraction of points inside the central ``level`` predictive interval.

    The interval is ``mean_i +- z sqrt(var_i)`` with ``z = Phi^-1((1 + level) / 2)``;
    a calibrated model covers a fraction ``level`` of the points. ``level`` in (0, 1);
    returns a fraction in [0, 1].

    Example
    -------
    >>> from bayesmpc import interval_coverage
    >>> interval_coverage([0.5, -1.0, 3.0, 0.0], [0.0] * 4, [1.0] * 4, level=0.95)
    0.75
    """
    level = check_probability("level", level)
    y_arr, mean_arr, var_arr = _check_predictive(y, mean, var)
    assert var_arr is not None
    z = float(ndtri(0.5 * (1.0 + level)))
    return float(np.mean(np.abs(y_arr - mean_arr) <= z * np.sqrt(var_arr)))
