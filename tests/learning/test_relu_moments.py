"""Mean and variance of max(0, a), a ~ N(m, v): NumPy and CasADi versions."""

from __future__ import annotations

from decimal import Decimal, getcontext

import casadi as ca
import numpy as np
import pytest
from scipy.special import ndtr

from bayesmpc.learning.relu_moments import (
    CF_DEPTH,
    SWITCH,
    SYMBOLIC_CF_DEPTH,
    _cf_ratios,
    relu_moments,
    relu_moments_sym,
    relu_moments_with_derivatives_sym,
)

T_GRID = [-40, -30, -20, -10, -5, -3.5, -3, -2.5, -2, -1, -0.5, 0, 0.5, 1, 2, 3, 5, 10, 20, 40]


# -- an independent 450-digit reference from the definitions -------------------------------
_PREC = 450


def _pi() -> Decimal:
    """pi by Machin's formula."""

    def atan_inv(n: int) -> Decimal:
        x = Decimal(1) / n
        x2, term, total, k = x * x, x, x, 1
        while True:
            term *= -x2
            delta = term / (2 * k + 1)
            if abs(delta) < Decimal(10) ** (-_PREC - 5):
                return total
            total += delta
            k += 1

    return 16 * atan_inv(5) - 4 * atan_inv(239)


def _reference(m: float, v: float) -> tuple[float, float]:
    """E[max(0,a)] and Var[max(0,a)] from m*Phi + s*phi and the second moment, 450 digits."""
    getcontext().prec = _PREC
    pi = _pi()
    m_d, v_d = Decimal(m), Decimal(v)
    s = v_d.sqrt()
    t = m_d / s
    x = abs(t) / Decimal(2).sqrt()
    # erf(x) = 2/sqrt(pi) exp(-x^2) sum_n 2^n x^(2n+1) / (2n+1)!!  (all terms positive)
    term, total, n = x, x, 0
    while term > Decimal(10) ** (-_PREC) * total:
        n += 1
        term = term * 2 * x * x / (2 * n + 1)
        total += term
    erf = 2 / pi.sqrt() * (-x * x).exp() * total
    Phi = (1 + erf) / 2 if t >= 0 else (1 - erf) / 2
    phi = (-t * t / 2).exp() / (2 * pi).sqrt()
    e1 = m_d * Phi + s * phi
    e2 = (m_d * m_d + v_d) * Phi + m_d * s * phi
    return float(e1), float(e2 - e1 * e1)


@pytest.mark.parametrize("scale", [1.0, 0.37])
def test_matches_high_precision_reference(scale):
    """Relative error <= 1e-12 for |t| <= 38 (beyond, the negative side underflows to 0)."""
    t = np.array([*T_GRID, -38.0, -7.3, -3.0001, -2.9999, 0.01, 7.7])
    m, v = t * scale, np.full(t.shape, scale**2)
    mean, var = relu_moments(m, v)
    for i in range(t.size):
        ref_mean, ref_var = _reference(float(m[i]), float(v[i]))
        if t[i] < -38.6:  # true values < 1e-320: the density underflows
            assert mean[i] == 0.0 and var[i] == 0.0
            continue
        assert mean[i] == pytest.approx(ref_mean, rel=1e-12, abs=0.0), t[i]
        assert var[i] == pytest.approx(ref_var, rel=1e-12, abs=0.0), t[i]


@pytest.mark.parametrize("scale", [1.0, 2.5])
def test_matches_monte_carlo(scale):
    """10^6 seeded samples per mean, means from -40 sigma to +40 sigma.

    Tolerance: 6 Monte Carlo standard errors plus an absolute 1e-6 sigma (mean) and
    1e-6 sigma^2 (variance). The absolute part matters only where the mean is tiny
    (t <= -5: then not even one of the 10^6 samples is expected to be positive).
    """
    rng = np.random.default_rng(12345)
    z = rng.standard_normal(1_000_000)
    for t in T_GRID:
        m, v = t * scale, scale**2
        b = np.maximum(0.0, m + scale * z)
        mc_mean, mc_var = b.mean(), b.var()
        se_mean = np.sqrt(mc_var / b.size)
        se_var = np.sqrt(np.mean((b - mc_mean) ** 4) - mc_var**2) / np.sqrt(b.size)
        mean, var = relu_moments(np.array(m), np.array(v))
        assert abs(mean - mc_mean) <= 6 * se_mean + 1e-6 * scale, t
        assert abs(var - mc_var) <= 6 * se_var + 1e-6 * scale**2, t


def test_finite_nonnegative_and_limits():
    t = np.concatenate([np.linspace(-60, 60, 12001), [-1e8, 1e8, -1e300, 1e300]])
    for v in (1e-12, 1.0, 1e6):
        m = t * np.sqrt(v)
        mean, var = relu_moments(m, np.full_like(m, v))
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
        assert np.all(mean >= 0) and np.all(var >= 0)
        assert np.all(var <= v * (1 + 1e-15))  # ReLU is 1-Lipschitz
        assert np.all(mean >= np.maximum(m, 0))  # Jensen
    mean, var = relu_moments(np.array([0.0, 40.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(mean, [1 / np.sqrt(2 * np.pi), 40.0], rtol=1e-15)
    np.testing.assert_allclose(var, [0.5 - 1 / (2 * np.pi), 1.0], rtol=1e-15)


def _sym_function():
    m, v = ca.SX.sym("m"), ca.SX.sym("v")
    mean, var = relu_moments_sym(m, v)
    out = ca.vertcat(mean, var)
    return ca.Function("relu", [m, v], [out, ca.jacobian(out, ca.vertcat(m, v))])


def test_symbolic_equals_numpy():
    """Agreement to 1e-10 relative (measured ~1e-12) over |m/s| <= 40 and several scales."""
    f = _sym_function()
    t = np.concatenate([np.linspace(-40, 40, 4001), [SWITCH, -SWITCH, 0.0]])
    for s in (1e-3, 1.0, 30.0):
        m = t * s
        v = np.full_like(m, s * s)
        out, _ = f.map(m.size)(m, v)
        out = np.array(out)
        mean, var = relu_moments(m, v)
        np.testing.assert_allclose(out[0], mean, rtol=1e-10, atol=0)
        np.testing.assert_allclose(out[1], var, rtol=1e-10, atol=0)


def test_symbolic_derivatives():
    """dE/dm = Phi(t), dE/dv = phi(t)/(2s); variance derivatives match finite differences."""
    f = _sym_function()
    s = 1.3
    t = np.concatenate([np.linspace(-38, 38, 761), [0.0, SWITCH, -SWITCH]])
    m = t * s
    v = np.full_like(m, s * s)
    _, J = f.map(m.size)(m, v)
    J = np.array(J).reshape(2, m.size, 2)  # (output, point, input)
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J[0, :, 0], ndtr(t), rtol=1e-11, atol=1e-300)
    phi = np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi)
    np.testing.assert_allclose(J[0, :, 1], phi / (2 * s), rtol=1e-10, atol=1e-300)
    mid = np.abs(t) < 8
    h = 1e-6
    dvar_dm = (relu_moments(m + h, v)[1] - relu_moments(m - h, v)[1]) / (2 * h)
    dvar_dv = (relu_moments(m, v + h)[1] - relu_moments(m, v - h)[1]) / (2 * h)
    np.testing.assert_allclose(J[1, mid, 0], dvar_dm[mid], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(J[1, mid, 1], dvar_dv[mid], rtol=1e-6, atol=1e-9)


def test_symbolic_derivatives_finite_at_extremes():
    f = _sym_function()
    for m in (-1e8, -1e3, -40.0, 0.0, 40.0, 1e3, 1e8):
        out, J = f(m, 1.0)
        assert np.all(np.isfinite(np.array(out))) and np.all(np.isfinite(np.array(J))), m


def test_works_on_mx():
    m, v = ca.MX.sym("m", 3), ca.MX.sym("v", 3)
    g = ca.Function("g", [m, v], list(relu_moments_sym(m, v)))
    mv, vv = np.array([-5.0, 0.3, 4.0]), np.array([0.5, 2.0, 1.0])
    mean, var = relu_moments(mv, vv)
    out = g(mv, vv)
    np.testing.assert_allclose(np.array(out[0]).ravel(), mean, rtol=1e-10)
    np.testing.assert_allclose(np.array(out[1]).ravel(), var, rtol=1e-10)


@pytest.mark.parametrize("v", [0.0, -1.0, np.nan])
def test_nonpositive_variance_rejected(v):
    with pytest.raises(ValueError, match="var"):
        relu_moments(np.array([0.0]), np.array([v]))


def test_closed_form_derivatives_equal_differentiating_the_moments():
    """Stein's-lemma derivatives against CasADi's derivative of the careful expression,
    over |m/s| <= 38 and several scales (and finite at the extremes)."""
    m, v = ca.SX.sym("m"), ca.SX.sym("v")
    mean, var = relu_moments_sym(m, v)
    ad = ca.Function("ad", [m, v], [ca.jacobian(ca.vertcat(mean, var), ca.vertcat(m, v))])
    closed = ca.Function("cf", [m, v], [ca.vertcat(*relu_moments_with_derivatives_sym(m, v)[2:])])
    t = np.concatenate([np.linspace(-38, 38, 761), [0.0, SWITCH, -SWITCH]])
    for s in (1e-3, 1.3, 30.0):
        mv, vv = t * s, np.full_like(t, s * s)
        J = np.array(ad.map(t.size)(mv, vv)).reshape(2, t.size, 2)  # (output, point, input)
        got = np.array(closed.map(t.size)(mv, vv))  # rows: dE/dm, dE/dv, dV/dm, dV/dv
        want = np.vstack([J[0, :, 0], J[0, :, 1], J[1, :, 0], J[1, :, 1]])
        scale = np.max(np.abs(want), axis=1, keepdims=True)
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12 * float(np.max(scale)))
    for mx in (-1e8, -40.0, 0.0, 40.0, 1e8):
        assert np.all(np.isfinite(np.array(closed(mx, 1.0)))), mx


@pytest.mark.parametrize("depth", [CF_DEPTH, SYMBOLIC_CF_DEPTH])
def test_continued_fraction_as_ratio_equals_dividing_at_every_step(depth):
    """The ratio form (two divisions) against the fraction divided step by step, from
    u = SWITCH to the clamp 1e6 (where the ratio's terms are largest), and its
    asymptotes A ~ 1/u², B ~ 2/u³."""
    u = np.concatenate([np.linspace(SWITCH, 60.0, 500), np.geomspace(60.0, 1e6, 200)])
    n = depth + 1
    rho = 2.0 * n / (u + np.sqrt(u * u + 4.0 * n))
    for k in range(depth, 1, -1):
        rho = k / (u + rho)
    rho1 = 1.0 / (u + rho)
    want_A = rho1 / (u + rho1)
    R, A, B = _cf_ratios(u, depth)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))
    np.testing.assert_allclose(R, 1.0 / (u + rho1), rtol=1e-14, atol=0)
    np.testing.assert_allclose(A, want_A, rtol=1e-14, atol=0)
    np.testing.assert_allclose(B, want_A * rho, rtol=1e-14, atol=0)
    np.testing.assert_allclose(A[-1] * 1e12, 1.0, rtol=1e-10)
    np.testing.assert_allclose(B[-1] * 1e18, 2.0, rtol=1e-10)
