"""The exact zero-order-hold discretization of a linearization (discretize_linear)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.signal import cont2discrete

from bayesmpc import System, discretize_linear, linearize, reference_integrator


def affine_system(A, B, E, c) -> System:
    x, u, p = ca.SX.sym("x", A.shape[0]), ca.SX.sym("u", B.shape[1]), ca.SX.sym("p", E.shape[1])
    dxdt = ca.DM(A) @ x + ca.DM(B) @ u + ca.DM(E) @ p + ca.DM(c)
    names = [f"x{i}" for i in range(A.shape[0])]
    return System.from_expressions(
        "affine", x, u, p, dxdt, names, [f"u{i}" for i in range(B.shape[1])], ["p0"]
    )


@pytest.fixture
def matrices():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3)) - 2 * np.eye(3)
    return A, rng.normal(size=(3, 2)), rng.normal(size=(3, 1)), rng.normal(size=3)


def test_matrices_match_scipy_zoh(matrices):
    A, B, E, _ = matrices
    step = discretize_linear(affine_system(A, B, E, np.zeros(3)), 0.2)
    Ad, Bd = linearize(step, np.zeros(3), np.zeros(2), np.zeros(1))
    Ad_ref, BE_ref, *_ = cont2discrete((A, np.hstack([B, E]), np.eye(3), 0), 0.2, method="zoh")
    np.testing.assert_allclose(Ad, Ad_ref, atol=1e-12)
    np.testing.assert_allclose(Bd, BE_ref[:, :2], atol=1e-12)
    Ed = np.array(step(np.zeros(3), np.zeros(2), 1.0)).ravel()
    np.testing.assert_allclose(Ed, BE_ref[:, 2], atol=1e-12)


def test_affine_system_is_integrated_exactly_away_from_the_point(matrices):
    A, B, E, c = matrices
    system = affine_system(A, B, E, c)
    point = (np.array([0.5, -1.0, 2.0]), np.array([0.3, -0.2]), np.array([1.5]))
    step = discretize_linear(system, 0.3, *point)
    exact = reference_integrator(system, 0.3)
    x, u, p = np.array([1.0, 2.0, -0.5]), np.array([-1.0, 0.4]), np.array([0.2])
    np.testing.assert_allclose(np.array(step(x, u, p)), np.array(exact(x, u, p)), atol=1e-8)


def test_bad_input(matrices):
    system = affine_system(*matrices)
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        discretize_linear(system, 0.0)
    with pytest.raises(ValueError, match=r"x must have shape \(3,\)"):
        discretize_linear(system, 0.1, x=np.zeros(2))
