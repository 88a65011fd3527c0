"""Bayesian neural network trained by probabilistic backpropagation (PBP).

Implementation of Hernández-Lobato & Adams, "Probabilistic Backpropagation for
Scalable Learning of Bayesian Neural Networks" (ICML 2015), written from the method.

Model (standardized units): ``y = f(x; W) + eps``, ``eps ~ N(0, 1/gamma)``; every layer
computes ``W_l [z; 1] / sqrt(n_in + 1)`` (bias as a constant extra input), hidden
layers apply ReLU, the output layer is linear. Prior: ``w ~ N(0, 1/lambda)`` for every
weight and bias, ``lambda ~ Gamma(alpha_lambda, beta_lambda)``,
``gamma ~ Gamma(alpha_gamma, beta_gamma)`` (shape/rate).

Posterior approximation: ``q = prod_i N(w_i | m_i, v_i) Gamma(gamma | a_g, b_g)
Gamma(lambda | a_l, b_l)``.

Training:

1. One ADF pass over the prior factors ``N(w_i | 0, 1/lambda)`` from a flat ``q(w)``:
   each factor turns ``q(w_i)`` into the prior marginal of ``w_i`` projected on a
   Gaussian, ``N(0, b_l / (a_l - 1))``, and leaves ``q(lambda)`` unchanged (integrating
   ``w_i`` out of the factor gives 1). The means are then drawn at random,
   ``m_i ~ N(0, 1/(n_in + 1))`` (seeded), to break the symmetry between hidden units.
2. Per epoch, one ADF pass over the likelihood factors in a seeded random order. For
   an example ``(x, y)`` the output distribution is propagated by moment matching
   (exact ReLU moments, :mod:`bayesmpc.learning.relu_moments`) to ``N(mL, vL)`` and the
   Student-t from integrating out ``gamma`` is replaced by the Gaussian with the same
   variance: ``Z = N(y | mL, b_g/(a_g - 1) + vL)``. Then ``m <- m + v dlogZ/dm``,
   ``v <- v - v^2 ((dlogZ/dm)^2 - 2 dlogZ/dv)`` and ``(a_g, b_g)`` are moment matched
   with ``Z1``, ``Z2`` (``Z`` with ``a_g`` raised by one and two):
   ``a_g <- 1/(Z Z2/Z1^2 (a_g+1)/a_g - 1)``,
   ``b_g <- 1/(Z2/Z1 (a_g+1)/b_g - Z1/Z a_g/b_g)``.
3. After every epoch, one sequential EP sweep over the prior factors: each weight's
   approximate prior factor (Gaussian in ``w_i`` times a Gamma-shaped factor in
   ``lambda``) is removed from ``q``, the exact factor is included and ``q`` is moment
   matched with the same formulas as in 2. (``lambda`` in place of ``gamma``). As for
   the likelihood, the normalizer
   ``int N(w | 0, 1/lambda) N(w | m_c, v_c) Gamma(lambda | a_c, b_c) dw dlambda`` (a
   Student-t convolved with the cavity) is replaced by the Gaussian with the same
   variance, ``Z = N(0 | m_c, v_c + b_c/(a_c - 1))``. The approximate factor is then
   re-estimated as ``q_new / q_cavity``. A cavity with ``a_c <= 1`` or a precision
   that is only a rounding residue (below ``MIN_CAVITY_PRECISION`` times the
   posterior precision) is skipped.

Every update is rejected per weight (old value kept) if it produces a non-positive
variance or NaN/inf; a Gamma update is rejected if its shape is not > 1 (noise) or
> 0 (prior) or its rate not > 0; rejections are counted (``summary()``).

The per-example ADF update is a single CasADi function (log Z, its gradient and the
update built in SX once per architecture); ``Function.fold`` runs a block of examples
in one call, and ``jit=True`` compiles it to C (recorded in the model file).

Predictions use the same moment propagation; the latent variance is ``vL`` and the
noise variance is ``E_q[1/gamma] = b_g / (a_g - 1)`` (the variance used in ``Z``),
times ``y_scale**2`` in original units.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cache
from typing import Any, ClassVar, Self

import casadi as ca
import numpy as np

from bayesmpc.learning.base import Regressor
from bayesmpc.learning.relu_moments import (
    relu_moments,
    relu_moments_sym,
    relu_moments_with_derivatives_sym,
)
from bayesmpc.learning.scaling import Standardizer
from bayesmpc.validation import check_bool, check_int, check_positive

_LOG_2PI = math.log(2.0 * math.pi)
#: Examples per call of the folded ADF function.
BLOCK = 256

#: Smallest cavity precision, relative to the posterior precision, of a prior EP update.
MIN_CAVITY_PRECISION = 1e-8

#: Compiler flags of the JIT-compiled ADF update (``PBPNetwork(jit=True)``).
JIT_FLAGS = ("-O1",)

#: Version of the PBP model state; 1 (no ``state_version``) predates the ``jit`` setting.
STATE_VERSION = 2


# -- architecture ------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """Layer shapes of a network; weights of all layers stacked in one flat vector.

    Layer ``l`` has a matrix of shape ``(n_out, n_in + 1)`` (last column: bias), stored
    column-major (CasADi's reshape order) at ``offsets[l]:offsets[l + 1]``.
    """

    n_inputs: int
    hidden: tuple[int, ...]

    @property
    def shapes(self) -> list[tuple[int, int]]:
        """``(n_out, n_in)`` per layer, without the bias column."""
        sizes = [self.n_inputs, *self.hidden, 1]
        return [(sizes[i + 1], sizes[i]) for i in range(len(sizes) - 1)]

    @property
    def offsets(self) -> list[int]:
        """Start of each layer in the flat weight vector, plus the total at the end."""
        out = [0]
        for n_out, n_in in self.shapes:
            out.append(out[-1] + n_out * (n_in + 1))
        return out

    @property
    def n_weights(self) -> int:
        """Total number of weights and biases."""
        return self.offsets[-1]

    def fan_in(self) -> np.ndarray:
        """``n_in + 1`` of the layer each flat weight belongs to, shape (n_weights,)."""
        return np.concatenate(
            [np.full(n_out * (n_in + 1), n_in + 1.0) for n_out, n_in in self.shapes]
        )


# -- moment propagation ------------------------------------------------------------------
def forward_np(
    m: np.ndarray, v: np.ndarray, X: np.ndarray, layout: Layout
) -> tuple[np.ndarray, np.ndarray]:
    """Output mean and variance, shape (n,), for standardized inputs ``X`` (n, d)."""
    zm = np.asarray(X, dtype=float)
    zv: np.ndarray | None = None  # inputs are deterministic
    ones = np.ones((zm.shape[0], 1))
    last = len(layout.shapes) - 1
    for layer, ((n_out, n_in), lo) in enumerate(zip(layout.shapes, layout.offsets, strict=False)):
        M = m[lo : lo + n_out * (n_in + 1)].reshape((n_out, n_in + 1), order="F")
        V = v[lo : lo + n_out * (n_in + 1)].reshape((n_out, n_in + 1), order="F")
        zm1 = np.hstack([zm, ones])
        ma = zm1 @ M.T / math.sqrt(n_in + 1)
        va = (zm1 * zm1) @ V.T
        if zv is not None:
            zv1 = np.hstack([zv, np.zeros_like(ones)])
            va = va + zv1 @ (M * M).T + zv1 @ V.T
        va = va / (n_in + 1)
        if layer == last:
            return ma[:, 0], va[:, 0]
        zm, zv = relu_moments(ma, va)
    raise AssertionError("unreachable")


def forward_sym(m: Any, v: Any, x: Any, layout: Layout) -> tuple[Any, Any]:
    """Symbolic output mean and variance for a standardized (d, 1) input.

    ``m`` and ``v`` are flat (n_weights, 1) SX or DM; ``x`` is SX or DM.
    """
    mean, var, _ = _forward_sym(m, v, x, layout, gradient=False)
    return mean, var


def forward_sym_with_gradient(m: Any, v: Any, x: ca.SX, layout: Layout) -> tuple[Any, Any, Any]:
    """:func:`forward_sym` and the gradient (d, 1) of the output mean with respect to
    ``x``, propagated forward with the moments by their closed-form derivatives
    (:func:`~bayesmpc.learning.relu_moments.relu_moments_with_derivatives_sym`): the mean of a
    layer depends on the means and variances of the one before."""
    mean, var, grad = _forward_sym(m, v, x, layout, gradient=True)
    return mean, var, grad


def _forward_sym(m: Any, v: Any, x: Any, layout: Layout, gradient: bool) -> tuple[Any, Any, Any]:
    zm = x
    zv = None
    d = x.shape[0]
    dzm = ca.DM.eye(d) if gradient else None  # d(mean)/dx and d(var)/dx of each layer
    dzv = None
    last = len(layout.shapes) - 1
    for layer, ((n_out, n_in), lo) in enumerate(zip(layout.shapes, layout.offsets, strict=False)):
        hi = lo + n_out * (n_in + 1)
        M = ca.reshape(m[lo:hi], n_out, n_in + 1)
        V = ca.reshape(v[lo:hi], n_out, n_in + 1)
        zm1 = ca.vertcat(zm, 1)
        ma = ca.mtimes(M, zm1) / math.sqrt(n_in + 1)
        va = ca.mtimes(V, zm1 * zm1)
        if dzm is not None:
            Mw, Vw = M[:, :n_in], V[:, :n_in]
            dma = ca.mtimes(Mw, dzm) / math.sqrt(n_in + 1)
            dva = 2.0 * ca.mtimes(Vw, ca.repmat(zm, 1, d) * dzm)
        if zv is not None:
            zv1 = ca.vertcat(zv, 0)
            va = va + ca.mtimes(M * M, zv1) + ca.mtimes(V, zv1)
            if dzm is not None:
                dva = dva + ca.mtimes(Mw * Mw + Vw, dzv)
        va = va / (n_in + 1)
        if dzm is not None:
            dva = dva / (n_in + 1)
        if layer == last:
            return ma, va, (dma.T if dzm is not None else None)
        if dzm is None:
            zm, zv = relu_moments_sym(ma, va)
        else:
            zm, zv, dE_dm, dE_dv, dV_dm, dV_dv = relu_moments_with_derivatives_sym(ma, va)
            dzm = ca.repmat(dE_dm, 1, d) * dma + ca.repmat(dE_dv, 1, d) * dva
            dzv = ca.repmat(dV_dm, 1, d) * dma + ca.repmat(dV_dv, 1, d) * dva
    raise AssertionError("unreachable")


def _log_normal(y: Any, mean: Any, var: Any) -> Any:
    return -0.5 * (_LOG_2PI + ca.log(var) + (y - mean) ** 2 / var)


def _finite(*xs: Any) -> Any:
    """Symbolic 'all finite' (false for NaN and +-inf)."""
    ok = 1
    for x in xs:
        ok = ca.logic_and(ok, ca.fabs(x) < ca.inf)
    return ok


def _gamma_match(log_z: Any, log_z1: Any, log_z2: Any, a: Any, b: Any) -> tuple[Any, Any]:
    """Shape and rate of the Gamma matching the tilted ``E[.]`` and ``E[.^2]``.

    ``log_z1``/``log_z2`` are the log normalizers with the shape raised by 1 and 2.
    """
    a_new = 1.0 / (ca.exp(log_z2 - 2.0 * log_z1 + log_z) * (a + 1.0) / a - 1.0)
    b_new = 1.0 / (ca.exp(log_z2 - log_z1) * (a + 1.0) / b - ca.exp(log_z1 - log_z) * a / b)
    return a_new, b_new


def _moment_update(m: Any, v: Any, g_m: Any, g_v: Any) -> tuple[Any, Any]:
    """PBP/ADF Gaussian update from the gradients of log Z."""
    return m + v * g_m, v - v * v * (g_m * g_m - 2.0 * g_v)


# -- compiled kernels ----------------------------------------------------------------------
class Kernels:
    """CasADi functions for one architecture (built once per architecture, cached).

    * ``log_z(m, v, x, y, a_g, b_g) -> log Z`` of one example (standardized units).
    * ``step(state, data) -> state``: one ADF update,
      ``state = [m; v; a_g; b_g; n_rejected_weights; n_rejected_gamma]``,
      ``data = [x; y]``.
    * ``prior_step(lam, w) -> (lam, w)``: one EP update of one prior factor,
      ``lam = [a_l; b_l; n_rejected]``, ``w = [m; v; tau; nu; ta; tb]`` (weight moments and the
      approximate factor's precision, precision times mean, and its Gamma shape
      and rate contributions).
    """

    def __init__(self, layout: Layout, jit_options: dict[str, Any] | None = None) -> None:
        self.layout = layout
        self.log_z = _build_log_z(layout)
        self.step = _build_step(layout, jit_options or {})  # folds call the (compiled) step
        self.prior_step = _build_prior_step()
        self._folds: dict[int, ca.Function] = {}
        self._sweep: ca.Function | None = None

    def fold(self, n: int) -> ca.Function:
        """``step`` applied to ``n`` examples given as the columns of ``data``."""
        if n not in self._folds:
            self._folds[n] = self.step.fold(n)
        return self._folds[n]

    def prior_sweep(self) -> ca.Function:
        """``prior_step`` applied sequentially to every weight (columns of ``w``)."""
        if self._sweep is None:
            self._sweep = self.prior_step.fold(self.layout.n_weights)
        return self._sweep


def _build_log_z(layout: Layout) -> ca.Function:
    P = layout.n_weights
    m, v = ca.SX.sym("m", P), ca.SX.sym("v", P)
    x, y = ca.SX.sym("x", layout.n_inputs), ca.SX.sym("y")
    a, b = ca.SX.sym("a_g"), ca.SX.sym("b_g")
    mean, var = forward_sym(m, v, x, layout)
    lz = _log_normal(y, mean, b / (a - 1.0) + var)
    return ca.Function(
        "pbp_log_z", [m, v, x, y, a, b], [lz], ["m", "v", "x", "y", "a_g", "b_g"], ["log_z"]
    )


def _build_step(layout: Layout, options: dict[str, Any]) -> ca.Function:
    P, d = layout.n_weights, layout.n_inputs
    state, data = ca.SX.sym("state", 2 * P + 4), ca.SX.sym("data", d + 1)
    m, v, a, b = state[:P], state[P : 2 * P], state[2 * P], state[2 * P + 1]
    n_rej_w, n_rej_g = state[2 * P + 2], state[2 * P + 3]
    x, y = data[:d], data[d]
    mean, var = forward_sym(m, v, x, layout)
    lz = _log_normal(y, mean, b / (a - 1.0) + var)
    lz1 = _log_normal(y, mean, b / a + var)
    lz2 = _log_normal(y, mean, b / (a + 1.0) + var)
    g = ca.gradient(lz, ca.vertcat(m, v))
    m_new, v_new = _moment_update(m, v, g[:P], g[P:])
    ok = ca.logic_and(v_new > 0, _finite(m_new, v_new))
    a_new, b_new = _gamma_match(lz, lz1, lz2, a, b)
    ok_g = ca.logic_and(ca.logic_and(a_new > 1, b_new > 0), _finite(a_new, b_new))
    out = ca.vertcat(
        ca.if_else(ok, m_new, m),
        ca.if_else(ok, v_new, v),
        ca.if_else(ok_g, a_new, a),
        ca.if_else(ok_g, b_new, b),
        n_rej_w + P - ca.sum1(ok),
        n_rej_g + 1 - ok_g,
    )
    return ca.Function(
        "pbp_adf_step", [state, data], [out], ["state", "data"], ["state_next"], options
    )


def _build_prior_step() -> ca.Function:
    lam, w = ca.SX.sym("lam", 3), ca.SX.sym("w", 6)
    a, b, n_rej = lam[0], lam[1], lam[2]
    m, v, tau, nu, ta, tb = (w[i] for i in range(6))
    tau_c = 1.0 / v - tau
    v_c = 1.0 / tau_c
    m_c = v_c * (m / v - nu)
    a_c, b_c = a - ta, b - tb
    # a cavity precision that is a rounding residue of 1/v - tau would make the update
    # v_c - v_c^2 (...) meaningless (cancellation), so it counts as invalid
    valid_cavity = ca.logic_and(ca.logic_and(tau_c > MIN_CAVITY_PRECISION / v, a_c > 1), b_c > 0)
    # evaluate at a harmless point when the cavity is invalid, so nothing is NaN
    v_c = ca.if_else(valid_cavity, v_c, 1.0)
    m_c = ca.if_else(valid_cavity, m_c, 0.0)
    a_c = ca.if_else(valid_cavity, a_c, 3.0)
    b_c = ca.if_else(valid_cavity, b_c, 1.0)
    # Z = N(0 | m_c, v_c + E[1/lambda]): the Student-t marginal of the prior factor
    # replaced by the Gaussian with the same variance, as for the likelihood factors
    mc_s, vc_s = ca.SX.sym("mc"), ca.SX.sym("vc")
    g = ca.gradient(_log_normal(0.0, mc_s, vc_s + b_c / (a_c - 1.0)), ca.vertcat(mc_s, vc_s))
    g = ca.substitute(g, ca.vertcat(mc_s, vc_s), ca.vertcat(m_c, v_c))
    lz, lz1, lz2 = (_log_normal(0.0, m_c, v_c + b_c / (a_c + k - 1.0)) for k in range(3))
    m_new, v_new = _moment_update(m_c, v_c, g[0], g[1])
    a_new, b_new = _gamma_match(lz, lz1, lz2, a_c, b_c)
    tau_new = 1.0 / v_new - tau_c
    nu_new = m_new / v_new - m_c / v_c
    ok = ca.logic_and(valid_cavity, ca.logic_and(v_new > 0, ca.logic_and(a_new > 0, b_new > 0)))
    ok = ca.logic_and(ok, _finite(m_new, v_new, a_new, b_new, tau_new, nu_new))
    lam_out = ca.vertcat(ca.if_else(ok, ca.vertcat(a_new, b_new), lam[:2]), n_rej + 1 - ok)
    w_out = ca.if_else(ok, ca.vertcat(m_new, v_new, tau_new, nu_new, a_new - a_c, b_new - b_c), w)
    return ca.Function(
        "pbp_prior_step", [lam, w], [lam_out, w_out], ["lam", "w"], ["lam_next", "w_next"]
    )


def kernels(n_inputs: int, hidden: tuple[int, ...], jit: bool = False) -> Kernels:
    """The (cached) CasADi kernels for a network with ``n_inputs`` and ``hidden``.

    ``jit=True`` compiles the ADF update to C with the system compiler (flags
    :data:`JIT_FLAGS`): seconds to tens of seconds per architecture (once per process),
    after which an update runs about 5x faster than in CasADi's virtual machine, with
    identical results.
    """
    return _kernels(n_inputs, tuple(hidden), bool(jit))


@cache
def _kernels(n_inputs: int, hidden: tuple[int, ...], jit: bool) -> Kernels:
    options = (
        {
            "jit": True,
            "compiler": "shell",
            "jit_options": {"flags": list(JIT_FLAGS), "verbose": False},
        }
        if jit
        else {}
    )
    return Kernels(Layout(n_inputs, hidden), options)


# -- the regressor ---------------------------------------------------------------------------
def check_gamma_shape(name: str, value: float) -> float:
    """Check a Gamma hyperprior shape: a number > 1, so that the prior variance is finite."""
    value = check_positive(name, value)
    if value <= 1.0:
        raise ValueError(
            f"{name} must be > 1 (the prior variance b/(a-1) must be finite), got {value}"
        )
    return value


def check_hidden(hidden: Any) -> tuple[int, ...]:
    """Check hidden-layer widths: a non-empty sequence of integers >= 1."""
    try:
        widths = tuple(hidden)
    except TypeError as exc:
        raise TypeError(f"hidden must be a tuple of layer widths, got {hidden!r}") from exc
    if not widths:
        raise ValueError("hidden must contain at least one layer width, got ()")
    return tuple(check_int(f"hidden[{i}]", w, minimum=1) for i, w in enumerate(widths))


class PBPNetwork(Regressor):
    """ReLU Bayesian neural network fitted by probabilistic backpropagation.

    Settings: ``hidden`` (widths of the hidden ReLU layers), ``n_epochs`` (ADF passes
    over the data, each followed by an EP sweep over the prior factors), Gamma
    shape/rate of the weight prior precision (``prior_weight_*``) and of the noise
    precision (``prior_noise_*``, standardized units), ``seed`` (initial means and the
    order of the examples), ``jit`` (compile the training update to C: faster for long
    runs, identical results; recorded in the model file). Features and targets are standardized internally; inputs
    and targets are in original units, and :meth:`predict` returns the mean in target
    units and the variance in target units squared.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import PBPNetwork
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1.0, 1.0, (200, 1))
    >>> y = np.sin(3.0 * X[:, 0]) + 0.05 * rng.standard_normal(200)
    >>> bnn = PBPNetwork(hidden=(20,), n_epochs=20, seed=0).fit(X, y)
    >>> mean, var = bnn.predict(np.array([[0.5], [3.0]]))  # inside, far outside the data
    >>> bool(abs(mean[0] - np.sin(1.5)) < 0.1), bool(var[1] > 10 * var[0])
    (True, True)
    """

    kind: ClassVar[str] = "bnn"

    def __init__(
        self,
        *,
        hidden: tuple[int, ...] = (50,),
        n_epochs: int = 40,
        prior_weight_shape: float = 6.0,
        prior_weight_rate: float = 6.0,
        prior_noise_shape: float = 6.0,
        prior_noise_rate: float = 6.0,
        seed: int = 0,
        jit: bool = False,
    ) -> None:
        super().__init__()
        self.jit = check_bool("jit", jit)
        self.hidden = check_hidden(hidden)
        self.n_epochs = check_int("n_epochs", n_epochs, minimum=1)
        self.prior_weight_shape = check_gamma_shape("prior_weight_shape", prior_weight_shape)
        self.prior_weight_rate = check_positive("prior_weight_rate", prior_weight_rate)
        self.prior_noise_shape = check_gamma_shape("prior_noise_shape", prior_noise_shape)
        self.prior_noise_rate = check_positive("prior_noise_rate", prior_noise_rate)
        self.seed = check_int("seed", seed, minimum=0)
        # fitted state
        self._x_scaler: Standardizer | None = None
        self._y_scaler: Standardizer | None = None
        self._m = np.zeros(0)
        self._v = np.zeros(0)
        self._factors = np.zeros((4, 0))  # tau, nu, ta, tb of the prior factors
        self._noise_gamma = (math.nan, math.nan)
        self._weight_gamma = (math.nan, math.nan)
        self._fit_seconds = math.nan
        self._n_train = 0
        self._rejected = {"weight": 0, "noise": 0, "prior": 0}

    # -- settings ----------------------------------------------------------------------
    def _settings(self) -> dict[str, Any]:
        return {
            "hidden": list(self.hidden),
            "n_epochs": self.n_epochs,
            "prior_weight_shape": self.prior_weight_shape,
            "prior_weight_rate": self.prior_weight_rate,
            "prior_noise_shape": self.prior_noise_shape,
            "prior_noise_rate": self.prior_noise_rate,
            "seed": self.seed,
            "jit": self.jit,
        }

    @property
    def layout(self) -> Layout:
        """Layer shapes of the fitted network."""
        return Layout(self.n_features, self.hidden)

    # -- training ------------------------------------------------------------------------
    def _initial_posterior(self, layout: Layout, rng: np.random.Generator) -> None:
        """Result of the ADF pass over the prior factors, with randomized means."""
        a0, b0 = self.prior_weight_shape, self.prior_weight_rate
        P = layout.n_weights
        self._v = np.full(P, b0 / (a0 - 1.0))
        self._m = rng.standard_normal(P) / np.sqrt(layout.fan_in())
        self._factors = np.vstack([1.0 / self._v, np.zeros((3, P))])
        self._weight_gamma = (a0, b0)
        self._noise_gamma = (self.prior_noise_shape, self.prior_noise_rate)

    def _adf_epoch(self, k: Kernels, data: np.ndarray) -> None:
        """One ADF pass over the columns of ``data`` (rows: standardized x, y)."""
        P = k.layout.n_weights
        state = np.concatenate([self._m, self._v, self._noise_gamma, [0.0, 0.0]])
        n = data.shape[1]
        for start in range(0, n, BLOCK):
            block = data[:, start : start + BLOCK]
            state = np.asarray(k.fold(block.shape[1])(state, block)).ravel()
        self._m, self._v = state[:P].copy(), state[P : 2 * P].copy()
        self._noise_gamma = (float(state[2 * P]), float(state[2 * P + 1]))
        self._rejected["weight"] += round(float(state[2 * P + 2]))
        self._rejected["noise"] += round(float(state[2 * P + 3]))

    def _ep_prior_sweep(self, k: Kernels) -> None:
        """One sequential EP sweep over the prior factors of all weights."""
        w = np.vstack([self._m, self._v, self._factors])
        lam, w_new = k.prior_sweep()(np.array([*self._weight_gamma, 0.0]), w)
        w_new = np.asarray(w_new)
        lam = np.asarray(lam).ravel()
        self._m, self._v, self._factors = w_new[0].copy(), w_new[1].copy(), w_new[2:].copy()
        self._weight_gamma = (float(lam[0]), float(lam[1]))
        self._rejected["prior"] += round(float(lam[2]))

    def _fit(self, X: np.ndarray, y: np.ndarray) -> None:
        t0 = time.perf_counter()
        self._x_scaler = Standardizer.fit(X, "X")
        self._y_scaler = Standardizer.fit(y[:, None], "y")
        data = np.vstack([self._x_scaler.transform(X).T, self._y_scaler.transform(y[:, None]).T])
        k = kernels(X.shape[1], self.hidden, self.jit)
        rng = np.random.default_rng(self.seed)
        self._initial_posterior(k.layout, rng)
        for _ in range(self.n_epochs):
            self._adf_epoch(k, data[:, rng.permutation(data.shape[1])])
            self._ep_prior_sweep(k)
        self._n_train = X.shape[0]
        self._fit_seconds = time.perf_counter() - t0

    # -- prediction ------------------------------------------------------------------------
    def _predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self._x_scaler is not None and self._y_scaler is not None
        mean, var = forward_np(self._m, self._v, self._x_scaler.transform(X), self.layout)
        ys = self._y_scaler.scale[0]
        return mean * ys + self._y_scaler.mean[0], var * ys**2

    def _casadi_expr(self, x: ca.SX) -> tuple[ca.SX, ca.SX]:
        assert self._x_scaler is not None and self._y_scaler is not None
        xs = self._x_scaler.transform_sym(x)
        mean, var = forward_sym(ca.DM(self._m), ca.DM(self._v), xs, self.layout)
        ys = float(self._y_scaler.scale[0])
        return mean * ys + float(self._y_scaler.mean[0]), var * ys**2

    def _casadi_expr_with_gradient(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """Mean, variance and the mean's gradient by forward propagation
        (:func:`forward_sym_with_gradient`), about 3x cheaper than differentiating
        the moments' expression."""
        assert self._x_scaler is not None and self._y_scaler is not None
        xs = self._x_scaler.transform_sym(x)
        mean, var, grad = forward_sym_with_gradient(ca.DM(self._m), ca.DM(self._v), xs, self.layout)
        ys = float(self._y_scaler.scale[0])
        sd = ca.DM(np.asarray(self._x_scaler.scale, dtype=float))
        return mean * ys + float(self._y_scaler.mean[0]), var * ys**2, grad * ys / sd

    # -- fitted attributes -------------------------------------------------------------------
    @property
    def noise_variance_standardized(self) -> float:
        """``E_q[1/gamma] = b_g/(a_g - 1)``, standardized label units squared."""
        self._require_fitted()
        a, b = self._noise_gamma
        return b / (a - 1.0)

    @property
    def noise_variance(self) -> float:
        """``E_q[1/gamma]`` in original label units squared."""
        self._require_fitted()
        assert self._y_scaler is not None
        return float(self.noise_variance_standardized * self._y_scaler.scale[0] ** 2)

    @property
    def noise_gamma(self) -> tuple[float, float]:
        """Posterior (shape, rate) of the noise precision, standardized units."""
        self._require_fitted()
        return self._noise_gamma

    @property
    def weight_prior_gamma(self) -> tuple[float, float]:
        """Posterior (shape, rate) of the weight prior precision lambda."""
        self._require_fitted()
        return self._weight_gamma

    @property
    def weight_means(self) -> np.ndarray:
        """Posterior means of all weights (flat, see :class:`~bayesmpc.learning.pbp.Layout`)."""
        self._require_fitted()
        return self._m.copy()

    @property
    def weight_variances(self) -> np.ndarray:
        """Posterior variances of all weights (flat, see :class:`~bayesmpc.learning.pbp.Layout`)."""
        self._require_fitted()
        return self._v.copy()

    @property
    def fit_seconds(self) -> float:
        """Wall-clock training time in seconds (nan after loading)."""
        self._require_fitted()
        return self._fit_seconds

    def _summary(self) -> dict[str, Any]:
        a_l, b_l = self._weight_gamma
        return {
            "architecture": [self.n_features, *self.hidden, 1],
            "activation": "relu",
            "n_weights": int(self._m.size),
            "n_epochs": self.n_epochs,
            "n_train": self._n_train,
            "hyperpriors": {
                "weight_precision": [self.prior_weight_shape, self.prior_weight_rate],
                "noise_precision": [self.prior_noise_shape, self.prior_noise_rate],
            },
            "noise_gamma": list(self._noise_gamma),
            "noise_variance_standardized": self.noise_variance_standardized,
            "noise_variance": self.noise_variance,
            "weight_prior_gamma": [a_l, b_l],
            "weight_prior_variance": b_l / (a_l - 1.0) if a_l > 1 else math.inf,
            "seed": self.seed,
            "fit_seconds": self._fit_seconds,
            "rejected_updates": self._rejected_summary(),
        }

    def _rejected_summary(self) -> dict[str, Any]:
        """Counts (and fractions) of rejected updates during training."""
        n_steps = self._n_train * self.n_epochs
        P = int(self._m.size)
        r = self._rejected
        return {
            "weight": r["weight"],
            "weight_fraction": r["weight"] / max(1, n_steps * P),
            "noise": r["noise"],
            "noise_fraction": r["noise"] / max(1, n_steps),
            "prior": r["prior"],
            "prior_fraction": r["prior"] / max(1, self.n_epochs * P),
        }

    # -- persistence ---------------------------------------------------------------------------
    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        assert self._x_scaler is not None and self._y_scaler is not None
        meta = {
            "state_version": STATE_VERSION,
            "settings": self._settings(),
            "noise_gamma": list(self._noise_gamma),
            "weight_prior_gamma": list(self._weight_gamma),
            "n_train": self._n_train,
            "rejected": dict(self._rejected),
            "fit_seconds": self._fit_seconds if math.isfinite(self._fit_seconds) else None,
        }
        arrays = {
            "weight_means": self._m,
            "weight_variances": self._v,
            "prior_factors": self._factors,
            **self._x_scaler.to_arrays("x"),
            **self._y_scaler.to_arrays("y"),
        }
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        version = meta.get("state_version", 1)
        if version not in (1, STATE_VERSION):
            raise ValueError(f"state_version {version!r}, expected 1 or {STATE_VERSION}")
        s = meta["settings"]
        obj = cls(
            hidden=tuple(int(h) for h in s["hidden"]),
            n_epochs=int(s["n_epochs"]),
            prior_weight_shape=float(s["prior_weight_shape"]),
            prior_weight_rate=float(s["prior_weight_rate"]),
            prior_noise_shape=float(s["prior_noise_shape"]),
            prior_noise_rate=float(s["prior_noise_rate"]),
            seed=int(s["seed"]),
            jit=False if version == 1 else s["jit"],  # version 1 had no jit setting
        )
        obj._x_scaler = Standardizer.from_arrays(arrays, "x")
        obj._y_scaler = Standardizer.from_arrays(arrays, "y")
        layout = Layout(int(meta["n_features"]), obj.hidden)
        m, v = arrays["weight_means"], arrays["weight_variances"]
        if m.shape != (layout.n_weights,) or v.shape != m.shape:
            raise ValueError(
                f"weight arrays have shapes {m.shape} and {v.shape}, the architecture needs "
                f"({layout.n_weights},)"
            )
        if obj._x_scaler.mean.shape != (layout.n_inputs,):
            raise ValueError("feature scaler does not match n_features")
        obj._m, obj._v = m.astype(float), v.astype(float)
        obj._factors = arrays["prior_factors"].astype(float)
        obj._noise_gamma = tuple(float(a) for a in meta["noise_gamma"])  # type: ignore[assignment]
        obj._weight_gamma = tuple(float(a) for a in meta["weight_prior_gamma"])  # type: ignore[assignment]
        obj._n_train = int(meta["n_train"])
        obj._rejected = {k: int(v) for k, v in meta.get("rejected", obj._rejected).items()}
        fs = meta.get("fit_seconds")
        obj._fit_seconds = math.nan if fs is None else float(fs)
        return obj
