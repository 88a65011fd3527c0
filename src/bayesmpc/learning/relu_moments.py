"""Exact mean and variance of ``max(0, a)`` for a Gaussian ``a ~ N(m, v)``.

With ``s = sqrt(v)`` and ``t = m / s`` the moments are

    E[max(0, a)]   = max(m, 0) + s * P(|t|)
    Var[max(0, a)] = v * (S(|t|) - P(|t|)**2)                     for t <= 0
                   = v * (1 - S(|t|) - 2 t P(|t|) - P(|t|)**2)    for t > 0

where, for ``u >= 0``, ``phi`` is the standard normal density, ``R(u) = Q(u) / phi(u)``
the Mills ratio (``Q`` the upper tail probability), ``A(u) = 1 - u R(u)``,
``B(u) = R(u) - u A(u)``, ``P = phi * A`` and ``S = phi * B``. ``P`` and ``S`` are the
first and second moments of ``max(0, Z - u)`` for ``Z ~ N(0, 1)``; the case ``t > 0``
follows from ``max(0, a) - max(0, -a) = a``, so every term above is non-negative and
small next to the leading one: there is no catastrophic cancellation for any ``t``.

``A`` and ``B`` themselves cancel badly for large ``u`` when computed from ``R``
(``A ~ 1/u**2``, ``B ~ 2/u**3``). For ``u >= SWITCH`` they are therefore taken from
Laplace's continued fraction ``R = 1/(u + rho_1)``, ``rho_n = n/(u + rho_{n+1})``,
which gives ``A = R rho_1`` and ``B = A rho_2`` as products of positive numbers. The
fraction is evaluated backwards from depth ``CF_DEPTH`` (NumPy) or ``SYMBOLIC_CF_DEPTH``
(CasADi) with the fixed point of the recurrence as tail estimate; at ``u = SWITCH`` its
relative error is below 1e-14 (depth 40) and 2e-11 (depth 24), and it falls quickly
with ``u``. For ``u < SWITCH`` the NumPy version uses
``scipy.special.erfcx`` (relative error ~1e-15) and the CasADi version ``erf``
(CasADi has no ``erfc``; relative error of the moments below 2e-12 there, because
``Q(u) >= Q(SWITCH) = 1.3e-3``). Beyond ``|t| ~ 38.6`` the density underflows and the
negative-side moments are exactly 0, the correctly rounded value.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from scipy.special import erfcx

SWITCH = 3.0
"""``|m|/s`` from which on the continued fraction replaces the erfc formula."""

CF_DEPTH = 40
"""Depth of the backward continued-fraction evaluation (NumPy version)."""

SYMBOLIC_CF_DEPTH = 24
"""Depth in the CasADi version, whose expression is evaluated (and differentiated) at
every stage of every MPC step: relative error of ``A`` and ``B`` at ``u = SWITCH`` below
3e-12 and 2e-11 (falling quickly with ``u``), for 40 % fewer operations per hidden unit
than depth 40."""

_U_MAX = 1e6  # phi and the continued fraction are evaluated at min(u, _U_MAX); phi = 0 there
_SQRT2 = math.sqrt(2.0)
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_SQRT_HALF_PI = math.sqrt(0.5 * math.pi)


def _cf_ratios(u, depth: int = CF_DEPTH):
    """``(A, B)`` from the continued fraction of ``depth``; NumPy arrays and CasADi.

    Each backward step ``rho_n = n / (u + rho_{n+1})`` is carried as a ratio
    ``rho = N / D`` of positive numbers, ``N' = n D`` and ``D' = u D + N``, starting from
    the fixed point of ``rho = (depth + 1) / (u + rho)`` written without cancellation:
    the same value as dividing at every step, with two divisions in all instead of one
    per step (a chain of divisions is what a compiled expression of the moments waits
    on). Every operation adds or multiplies positive numbers, so rounding stays at a
    few ulp per step; ``D`` grows like ``u**depth``, below 1e260 for ``u <= 1e6`` and
    ``depth <= 40``.
    """
    n = depth + 1
    N, D = 2.0 * n, u + (u * u + 4.0 * n) ** 0.5  # rho_{depth+1} = N / D
    for k in range(depth, 1, -1):
        N, D = k * D, u * D + N
    # rho_2 = N / D, rho_1 = 1 / (u + rho_2), R = 1 / (u + rho_1); A = R rho_1, B = A rho_2
    den = u * (u * D + N) + D
    return D / den, N / den


def _combine(m, s, v, t, pos, phi, A, B, where):
    """Mean and variance from the tail functions; ``where`` is np.where or ca.if_else."""
    P = phi * A
    S = phi * B
    mean = where(pos, m, 0.0) + s * P
    var = v * where(pos, 1.0 - S - 2.0 * t * P - P * P, S - P * P)
    return mean, var


def relu_moments(mean: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of ``max(0, a)``, ``a ~ N(mean, var)``, elementwise.

    ``mean`` and ``var`` broadcast against each other; ``var`` must be > 0. Output
    units are those of ``a`` (mean) and ``a**2`` (variance).
    """
    m = np.asarray(mean, dtype=float)
    v = np.asarray(var, dtype=float)
    if np.any(~(v > 0)):
        raise ValueError("var must be > 0 everywhere")
    s = np.sqrt(v)
    t = m / s
    u = np.abs(t)
    small = u < SWITCH
    u_phi = np.minimum(u, _U_MAX)  # phi(u) = 0 there anyway; avoids overflow of u*u
    phi = np.exp(-0.5 * u_phi * u_phi) / _SQRT_2PI
    u_lo = np.where(small, u, SWITCH)
    R_lo = _SQRT_HALF_PI * erfcx(u_lo / _SQRT2)
    A_lo = 1.0 - u_lo * R_lo
    B_lo = R_lo - u_lo * A_lo
    A_hi, B_hi = _cf_ratios(np.clip(u, SWITCH, _U_MAX))
    A = np.where(small, A_lo, A_hi)
    B = np.where(small, B_lo, B_hi)
    return _combine(m, s, v, t, t > 0, phi, A, B, np.where)


def relu_moments_sym(mean: ca.SX | ca.MX, var: ca.SX | ca.MX) -> tuple[ca.SX, ca.SX]:
    """Symbolic :func:`relu_moments` (elementwise, differentiable, for ``var > 0``).

    Both branches are evaluated at clamped arguments so that neither produces
    NaN or inf, which keeps reverse-mode derivatives finite.
    """
    s = ca.sqrt(var)
    t = mean / s
    pos = t > 0
    u = ca.if_else(pos, t, -t)  # |t| with derivative +-1 on each side, also at t = 0
    small = u < SWITCH
    u_phi = ca.fmin(u, _U_MAX)
    phi = ca.exp(-0.5 * u_phi * u_phi) / _SQRT_2PI
    u_lo = ca.if_else(small, u, SWITCH)
    R_lo = 0.5 * (1.0 - ca.erf(u_lo / _SQRT2)) * _SQRT_2PI * ca.exp(0.5 * u_lo * u_lo)
    A_lo = 1.0 - u_lo * R_lo
    B_lo = R_lo - u_lo * A_lo
    A_hi, B_hi = _cf_ratios(ca.fmin(ca.if_else(small, SWITCH, u), _U_MAX), SYMBOLIC_CF_DEPTH)
    A = ca.if_else(small, A_lo, A_hi)
    B = ca.if_else(small, B_lo, B_hi)
    return _combine(mean, s, var, t, pos, phi, A, B, ca.if_else)


def relu_moment_derivatives_sym(
    mean: ca.SX, var: ca.SX, relu_mean: ca.SX
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """``(dE/dm, dE/dv, dV/dm, dV/dv)`` of :func:`relu_moments_sym` (``E``, ``V``: the
    mean and variance of ``max(0, a)``, ``a ~ N(m, v)``), given ``relu_mean`` = E.

    With ``t = m / s`` Stein's lemma gives ``dE/dm = Φ(t)``, ``dE/dv = φ(t) / (2 s)``,
    ``d E[max(0, a)²]/dm = 2 E`` and ``d E[max(0, a)²]/dv = Φ(t)``, hence
    ``dV/dm = 2 E (1 − Φ(t))`` and ``dV/dv = Φ(t) − E φ(t) / s``: exact, and far
    cheaper than differentiating the moments' careful expression (its continued
    fraction). ``Φ`` from ``erf`` is accurate in absolute terms, which is what a
    derivative needs.
    """
    s = ca.sqrt(var)
    t = mean / s
    half = 0.5 * ca.erf(t / _SQRT2)
    cdf, tail = 0.5 + half, 0.5 - half
    t_phi = ca.fmin(ca.fabs(t), _U_MAX)
    phi = ca.exp(-0.5 * t_phi * t_phi) / _SQRT_2PI
    return cdf, phi / (2.0 * s), 2.0 * relu_mean * tail, cdf - relu_mean * phi / s
