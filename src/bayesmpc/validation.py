"""Argument checks that raise clear errors naming the argument and what was expected."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def as_finite_array(
    name: str, value: Any, ndim: int | None = None, shape: tuple[int | None, ...] | None = None
) -> np.ndarray:
    """Return ``value`` as a float64 array, checking dimension, shape and finiteness.

    ``shape`` entries of ``None`` match any length.
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        arr = value  # the common case in a control loop: no conversion
    else:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got an array of shape {arr.shape}")
    if shape is not None and (
        arr.ndim != len(shape)
        or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True))
    ):
        want = tuple("any" if s is None else s for s in shape)
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite; it contains NaN or infinite values")
    return arr


def check_positive(name: str, value: float) -> float:
    """Check that a scalar is finite and > 0."""
    if not isinstance(value, int | float | np.integer | np.floating) or isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return float(value)


def check_nonnegative(name: str, value: float) -> float:
    """Check that a scalar is finite and >= 0."""
    if not isinstance(value, int | float | np.integer | np.floating) or isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return float(value)


def check_int(name: str, value: Any, minimum: int = 0) -> int:
    """Check that ``value`` is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_probability(name: str, value: float, open_interval: bool = True) -> float:
    """Check 0 < value < 1 (or 0 <= value <= 1 when ``open_interval`` is False)."""
    value = float(value)
    ok = 0 < value < 1 if open_interval else 0 <= value <= 1
    if not ok or not math.isfinite(value):
        bounds = "(0, 1)" if open_interval else "[0, 1]"
        raise ValueError(f"{name} must lie in {bounds}, got {value}")
    return value


def check_choice(name: str, value: str, choices: tuple[str, ...] | list[str]) -> str:
    """Check that ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; expected one of {', '.join(choices)}")
    return value


def check_bool(name: str, value: Any) -> bool:
    """Check that ``value`` is ``True`` or ``False`` (not a number or a string)."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_bounds(name: str, value: Any) -> tuple[float, float]:
    """Check that ``value`` is a pair ``(low, high)`` with ``0 < low < high``, both finite."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"{name} must satisfy 0 < low < high (finite), got ({lo}, {hi})")
    return lo, hi
