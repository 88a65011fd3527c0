"""Squared-exponential ARD kernel in NumPy and its CasADi symbolic form.

``k(x, x') = sf2 * exp(-0.5 * sum_j ((x_j - x'_j) / l_j)^2)`` with lengthscales
``l`` (input units) and signal variance ``sf2`` (output units squared). The NumPy
and CasADi forms use the same order of operations (scale first, then subtract), so
they agree to rounding.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def scaled_sq_diffs(X1: np.ndarray, X2: np.ndarray, lengthscales: np.ndarray) -> np.ndarray:
    """Per-dimension squared scaled differences, shape (d, n1, n2).

    Entry ``[j, a, b]`` is ``(X1[a, j] / l_j - X2[b, j] / l_j)^2``.
    """
    lengthscales = np.asarray(lengthscales, dtype=float)
    S1 = X1 / lengthscales
    S2 = X2 / lengthscales
    diff = S1.T[:, :, None] - S2.T[:, None, :]
    return diff * diff


def se_ard(
    X1: np.ndarray, X2: np.ndarray, lengthscales: np.ndarray, signal_variance: float
) -> np.ndarray:
    """Kernel matrix ``K(X1, X2)`` of shape (n1, n2) for inputs (n1, d) and (n2, d)."""
    lengthscales = np.asarray(lengthscales, dtype=float)
    S1 = X1 / lengthscales
    S2 = X2 / lengthscales
    r2 = np.zeros((S1.shape[0], S2.shape[0]))
    for j in range(S1.shape[1]):
        diff = S1[:, j, None] - S2[None, :, j]
        r2 += diff * diff
    return signal_variance * np.exp(-0.5 * r2)


def se_ard_with_log_grads(
    X1: np.ndarray, X2: np.ndarray, lengthscales: np.ndarray, signal_variance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Kernel matrix and its derivatives with respect to the log lengthscales.

    Returns ``K`` (n1, n2) and ``dK`` (d, n1, n2) with ``dK[j] = dK / d log l_j =
    K * ((x_j - x'_j) / l_j)^2``. The derivative with respect to ``log sf2`` is ``K``
    itself.
    """
    D = scaled_sq_diffs(X1, X2, lengthscales)
    K = signal_variance * np.exp(-0.5 * D.sum(axis=0))
    return K, K[None, :, :] * D


def se_ard_grad_x1(
    X1: np.ndarray, X2: np.ndarray, K: np.ndarray, G: np.ndarray, lengthscales: np.ndarray
) -> np.ndarray:
    """Contracted derivative ``sum_b G[a, b] * dK[a, b] / dX1[a, j]``, shape (n1, d).

    ``K`` must be ``se_ard(X1, X2, ...)``; ``G`` has the shape of ``K``. Used for the
    gradient of a scalar objective with respect to inducing inputs.
    """
    H = G * K
    inv_l2 = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    return -(X1 * H.sum(axis=1)[:, None] - H @ X2) * inv_l2


def se_ard_sx(
    x: ca.SX, points: np.ndarray, lengthscales: np.ndarray, signal_variance: float
) -> ca.SX:
    """Symbolic kernel vector ``k(x, points[i])``, shape (m, 1), for a (d, 1) SX ``x``.

    ``points`` is a constant (m, d) array; cost is O(m d) SX operations. An MX ``x``
    gives O(d) matrix operations instead.
    """
    lengthscales = np.asarray(lengthscales, dtype=float)
    P = points / lengthscales
    s = x / ca.DM(lengthscales)
    r2 = type(x).zeros(P.shape[0], 1)
    for j in range(P.shape[1]):
        diff = s[j] - ca.DM(P[:, j])
        r2 = r2 + diff * diff
    return signal_variance * ca.exp(-0.5 * r2)
