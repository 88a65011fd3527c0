"""Standardization of features and labels with training statistics only."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from bayesmpc.validation import as_finite_array


@dataclass(frozen=True)
class Standardizer:
    """Affine map ``z = (x - mean) / scale`` per column, fitted on training data.

    ``mean`` and ``scale`` (the population standard deviation) are in the columns'
    original units; ``z`` is dimensionless. A constant column (standard deviation 0)
    is rejected with ``ValueError``: a regressor cannot learn anything from it and
    dividing by zero would hide the fact.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import Standardizer
    >>> s = Standardizer.fit(np.array([[1.0, 10.0], [3.0, 30.0]]))
    >>> s.mean.tolist(), s.scale.tolist()
    ([2.0, 20.0], [1.0, 10.0])
    >>> s.transform([[3.0, 10.0]]).tolist(), s.inverse([[0.0, 1.0]]).tolist()
    ([[1.0, -1.0]], [[2.0, 30.0]])
    >>> Standardizer.fit(np.ones((3, 1)))
    Traceback (most recent call last):
    ...
    ValueError: X column(s) [0] are constant; remove them before fitting
    """

    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray, name: str = "X") -> Standardizer:
        """Fit on a 2-D array ``(n_samples, n_columns)``; ``name`` is used in errors."""
        data = as_finite_array(name, data, ndim=2)
        if data.shape[0] < 2:
            raise ValueError(f"{name} needs at least 2 rows to standardize, got {data.shape[0]}")
        mean = data.mean(axis=0)
        scale = data.std(axis=0)
        constant = np.flatnonzero(scale <= 1e-12 * np.maximum(1.0, np.abs(mean)))
        if constant.size:
            raise ValueError(
                f"{name} column(s) {constant.tolist()} are constant; remove them before fitting"
            )
        return cls(mean=mean, scale=scale)

    def transform(self, data: np.ndarray) -> np.ndarray:
        """Map original units to standardized units."""
        return (np.asarray(data, dtype=float) - self.mean) / self.scale

    def inverse(self, data: np.ndarray) -> np.ndarray:
        """Map standardized units back to original units."""
        return np.asarray(data, dtype=float) * self.scale + self.mean

    def transform_sym(self, x: ca.SX | ca.MX) -> ca.SX | ca.MX:
        """Symbolic :meth:`transform` of a column vector."""
        return (x - ca.DM(self.mean)) / ca.DM(self.scale)

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """Arrays for an artifact file."""
        return {f"{prefix}_mean": self.mean, f"{prefix}_scale": self.scale}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str) -> Standardizer:
        """Inverse of :meth:`to_arrays`."""
        return cls(mean=arrays[f"{prefix}_mean"], scale=arrays[f"{prefix}_scale"])
