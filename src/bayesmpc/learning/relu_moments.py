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
    """``(R, A, B)`` from the continued fraction of ``depth``; NumPy arrays and CasADi.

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
    return (u * D + N) / den, D / den, N / den


def _combine(m, s, v, t, pos, P, S, where):
    """Mean and variance from the tail moments; ``where`` is np.where or ca.if_else."""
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
    _, A_hi, B_hi = _cf_ratios(np.clip(u, SWITCH, _U_MAX))
    P = phi * np.where(small, A_lo, A_hi)
    S = phi * np.where(small, B_lo, B_hi)
    return _combine(m, s, v, t, t > 0, P, S, np.where)


def relu_moments_sym(mean: ca.SX | ca.MX, var: ca.SX | ca.MX) -> tuple[ca.SX, ca.SX]:
    """Symbolic :func:`relu_moments` (elementwise, differentiable, for ``var > 0``): the
    first two outputs of :func:`relu_moments_with_derivatives_sym`."""
    mean_r, var_r, *_ = relu_moments_with_derivatives_sym(mean, var)
    return mean_r, var_r


def relu_moments_with_derivatives_sym(mean: ca.SX | ca.MX, var: ca.SX | ca.MX) -> tuple:
    """``(E, V, dE/dm, dE/dv, dV/dm, dV/dv)``: the symbolic mean ``E`` and variance ``V``
    of ``max(0, a)``, ``a ~ N(m, v)`` (:func:`relu_moments`), and their derivatives.

    For ``u = |t| < SWITCH`` the tail moments come from ``Q = (1 − erf(u/√2)) / 2`` as
    ``P = φ − u Q`` and ``S = Q − u P`` (the same values as ``φ A`` and ``φ B``, without
    the ``exp(u²/2)`` of ``R``); beyond, from the continued fraction, with ``Q = φ R``.
    Both branches are evaluated at clamped arguments so that neither produces NaN or
    inf, which keeps reverse-mode derivatives finite.

    With ``t = m / s`` Stein's lemma gives ``dE/dm = Φ(t)``, ``dE/dv = φ(t) / (2 s)``,
    ``d E[max(0, a)²]/dm = 2 E`` and ``d E[max(0, a)²]/dv = Φ(t)``, hence
    ``dV/dm = 2 E (1 − Φ(t))`` and ``dV/dv = Φ(t) − E φ(t) / s``: exact, and far
    cheaper than differentiating the moments' careful expression. ``Φ`` is built from
    the same ``Q`` (accurate in absolute terms, which is what a derivative needs), so
    the moments and their derivatives share one ``sqrt``, ``exp`` and ``erf`` per unit.
    """
    s = ca.sqrt(var)
    t = mean / s
    pos = t > 0
    u = ca.if_else(pos, t, -t)  # |t| with derivative +-1 on each side, also at t = 0
    small = u < SWITCH
    u_phi = ca.fmin(u, _U_MAX)
    phi = ca.exp(-0.5 * u_phi * u_phi) / _SQRT_2PI
    u_lo = ca.if_else(small, u, SWITCH)
    Q_lo = 0.5 * (1.0 - ca.erf(u_lo / _SQRT2))
    P_lo = phi - u_lo * Q_lo
    S_lo = Q_lo - u_lo * P_lo
    R_hi, A_hi, B_hi = _cf_ratios(ca.fmin(ca.if_else(small, SWITCH, u), _U_MAX), SYMBOLIC_CF_DEPTH)
    P = ca.if_else(small, P_lo, phi * A_hi)
    S = ca.if_else(small, S_lo, phi * B_hi)
    Q = ca.if_else(small, Q_lo, phi * R_hi)  # P(a' > |m|) for a' ~ N(0, v)
    E, V = _combine(mean, s, var, t, pos, P, S, ca.if_else)
    cdf = ca.if_else(pos, 1.0 - Q, Q)  # Φ(t)
    return E, V, cdf, phi / (2.0 * s), 2.0 * E * (1.0 - cdf), cdf - E * phi / s
