"""Linear feedback gains for the uncertainty propagation: LQR on a linearization."""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from bayesmpc.validation import as_finite_array


def linearize(
    step: ca.Function, x: np.ndarray, u: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(A, B) = (∂step/∂x, ∂step/∂u)`` of ``step(x, u, p) -> x⁺`` at a point.

    ``A`` (nx × nx) is in state units per state unit, ``B`` (nx × nu) in state units
    per input unit.

    Example
    -------
    >>> import casadi as ca
    >>> from bayesmpc import linearize
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    >>> step = ca.Function("f", [x, u, p], [x - 0.1 * x**2 + 0.5 * u])
    >>> A, B = linearize(step, [1.0], [0.0], [])
    >>> A.tolist(), B.tolist()  # 1 - 0.2 x at x = 1, and 0.5
    ([[0.8]], [[0.5]])
    """
    nx, nu, npar = step.size1_in(0), step.size1_in(1), step.size1_in(2)
    xs, us, ps = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    out = step(xs, us, ps)
    jac = ca.Function("linearization", [xs, us, ps], [ca.jacobian(out, xs), ca.jacobian(out, us)])
    A, B = jac(
        as_finite_array("x", x, shape=(nx,)),
        as_finite_array("u", u, shape=(nu,)),
        as_finite_array("p", p, shape=(npar,)),
    )
    return np.array(A), np.array(B)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete-time LQR gain ``K`` (nu × nx) for ``u = K x`` (note the sign: ``A + B K``
    is the closed loop), from the discrete algebraic Riccati equation.

    ``Q`` (nx × nx or its diagonal) and ``R`` (nu × nu or its diagonal) weigh squared
    states and inputs (cost per state or input unit squared); ``K`` is in input units
    per state unit.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import lqr_gain
    >>> K = lqr_gain(np.array([[1.0]]), np.array([[1.0]]), np.array([1.0]), np.array([1.0]))
    >>> round(float(K[0, 0]), 4)
    -0.618
    """
    A, B = np.atleast_2d(np.asarray(A, float)), np.atleast_2d(np.asarray(B, float))
    nx, nu = B.shape
    if A.shape != (nx, nx):
        raise ValueError(f"A must be {nx}x{nx} to match B ({nx}x{nu}), got {A.shape}")
    Q = np.diag(np.ravel(Q)) if np.ndim(Q) < 2 else np.asarray(Q, float)
    R = np.diag(np.ravel(R)) if np.ndim(R) < 2 else np.asarray(R, float)
    if Q.shape != (nx, nx) or R.shape != (nu, nu):
        raise ValueError(f"Q must be {nx}x{nx} and R {nu}x{nu}, got {Q.shape} and {R.shape}")
    P = solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
