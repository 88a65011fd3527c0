"""Sparse GP regression with inducing points: the VFE approximation of Titsias (2009).

M. Titsias, "Variational learning of inducing variables in sparse Gaussian
processes", AISTATS 2009. The hyperparameters and (optionally) the ``m`` inducing
inputs ``Z`` maximize the collapsed variational lower bound

``F = log N(y | 0, Qff + sn2 I) - tr(Kff - Qff) / (2 sn2)``, ``Qff = Kfu Kuu^-1 Kuf``,

with analytic gradients. The predictive distribution is the optimal variational
posterior: mean ``k_u(x)^T Sigma^-1 Kuf y / sn2`` and latent variance
``sf2 - k_u^T Kuu^-1 k_u + k_u^T Sigma^-1 k_u`` with ``Sigma = Kuu + Kuf Kfu / sn2``.
Both use precomputed m-vectors and lower-triangular m x m matrices, so a prediction
costs O(m) (mean) and O(m^2) (variance), numerically and in CasADi.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import casadi as ca
import numpy as np
from scipy.cluster.vq import ClusterError, kmeans2
from scipy.linalg import cho_solve, solve_triangular

from bayesmpc.learning.gp import _GPBase, lower_triangular_dm, minimize_restarts
from bayesmpc.learning.kernels import se_ard, se_ard_grad_x1, se_ard_sx, se_ard_with_log_grads
from bayesmpc.validation import check_bool, check_int, check_positive

_LOG_2PI = math.log(2.0 * math.pi)
#: Default jitter added to Kuu, relative to the signal variance.
DEFAULT_JITTER = 1e-8


@dataclass(frozen=True)
class VFEGradient:
    """Gradient of the VFE bound with respect to log-hyperparameters and inducing inputs."""

    log_lengthscales: np.ndarray
    log_signal_variance: float
    log_noise_variance: float
    inducing: np.ndarray


def _chol_kuu(Kuu: np.ndarray, sf2: float, jitter: float) -> tuple[np.ndarray, float]:
    """Cholesky of ``Kuu + j*sf2*I`` with ``j`` from ``jitter`` up, x10 until it works."""
    eye = np.eye(Kuu.shape[0])
    rel = jitter
    while rel <= 1e-2:
        try:
            return np.linalg.cholesky(Kuu + rel * sf2 * eye), rel
        except np.linalg.LinAlgError:
            rel *= 10.0
    raise np.linalg.LinAlgError("Kuu is not positive definite even with jitter 1e-2 * sf2")


def vfe_bound(
    X: np.ndarray,
    y: np.ndarray,
    Z: np.ndarray,
    lengthscales: np.ndarray,
    signal_variance: float,
    noise_variance: float,
    *,
    jitter: float = DEFAULT_JITTER,
    return_grad: bool = False,
) -> float | tuple[float, VFEGradient]:
    """Titsias' collapsed bound for inputs ``X`` (n, d), targets ``y`` (n,), inducing ``Z`` (m, d).

    Units are those of the data (the GP classes pass standardized data). ``jitter``
    (times ``signal_variance``) is added to Kuu and raised adaptively if needed.
    """
    lengthscales = np.asarray(lengthscales, dtype=float)
    sf2, sn2 = float(signal_variance), float(noise_variance)
    n, m = y.shape[0], Z.shape[0]
    if return_grad:
        Kuu_f, dKuu = se_ard_with_log_grads(Z, Z, lengthscales, sf2)
        Kuf, dKuf = se_ard_with_log_grads(Z, X, lengthscales, sf2)
    else:
        Kuu_f = se_ard(Z, Z, lengthscales, sf2)
        Kuf = se_ard(Z, X, lengthscales, sf2)
    Lu, rel = _chol_kuu(Kuu_f, sf2, jitter)
    V = solve_triangular(Lu, Kuf, lower=True)  # Lu^-1 Kuf, the only O(n m^2) solve
    VVt = V @ V.T
    LB = np.linalg.cholesky(np.eye(m) + VVt / sn2)
    Vy = V @ y
    c = solve_triangular(LB, Vy, lower=True) / sn2
    yy = float(y @ y)
    trace_q = float(np.sum(V * V))  # tr(Qff)
    bound = float(
        -0.5 * n * _LOG_2PI
        - np.log(np.diag(LB)).sum()
        - 0.5 * n * math.log(sn2)
        - 0.5 * yy / sn2
        + 0.5 * (c @ c)
        - 0.5 * (n * sf2 - trace_q) / sn2
    )
    if not return_grad:
        return bound
    # Sigma = Kuu + Kuf Kfu / sn2 = Lu B Lu^T, B = LB LB^T; mu = Sigma^-1 Kuf y.
    eye = np.eye(m)
    Kuu = Kuu_f + rel * sf2 * eye
    Lu_inv = solve_triangular(Lu, eye, lower=True)
    B_inv = cho_solve((LB, True), eye)
    Kuu_inv = Lu_inv.T @ Lu_inv
    Sigma_inv = Lu_inv.T @ B_inv @ Lu_inv
    mu = Lu_inv.T @ (B_inv @ Vy)
    f_mu = Kuf.T @ mu
    # (Kuu^-1 - Sigma^-1) Kuf = Lu^-T (I - B^-1) V
    G_uf = (Lu_inv.T @ (eye - B_inv)) @ V / sn2 + np.outer(mu, y - f_mu / sn2) / sn2**2
    KPK = Lu_inv.T @ VVt @ Lu_inv  # Kuu^-1 Kuf Kfu Kuu^-1
    G_uu = 0.5 * (Kuu_inv - Sigma_inv - np.outer(mu, mu) / sn2**2 - KPK / sn2)
    d_sn2 = (
        0.5 * np.sum(B_inv * VVt) / sn2**2  # tr(Sigma^-1 Kuf Kfu) / sn2^2
        - 0.5 * n / sn2
        + 0.5 * yy / sn2**2
        - (y @ f_mu) / sn2**3
        + 0.5 * (f_mu @ f_mu) / sn2**4
        + 0.5 * (n * sf2 - trace_q) / sn2**2
    )
    grad = VFEGradient(
        log_lengthscales=np.einsum("ab,jab->j", G_uf, dKuf) + np.einsum("ab,jab->j", G_uu, dKuu),
        log_signal_variance=float(np.sum(G_uf * Kuf) + np.sum(G_uu * Kuu) - 0.5 * n * sf2 / sn2),
        log_noise_variance=float(sn2 * d_sn2),
        inducing=se_ard_grad_x1(Z, X, Kuf, G_uf, lengthscales)
        + 2.0 * se_ard_grad_x1(Z, Z, Kuu_f, G_uu, lengthscales),
    )
    return bound, grad


def kmeans_inducing(Xs: np.ndarray, m: int, seed: int) -> np.ndarray:
    """Initial inducing inputs: k-means centroids of ``Xs`` (all rows if ``m >= n``).

    Uses :func:`scipy.cluster.vq.kmeans2` (k-means++ initialization, seeded). If
    ``Xs`` has at most ``m`` distinct rows, those rows are returned (fewer than
    ``m``); if k-means leaves a cluster empty, ``m`` distinct rows drawn at random.
    """
    if m >= Xs.shape[0]:
        return Xs.copy()
    _, first = np.unique(Xs, axis=0, return_index=True)
    if first.size <= m:
        return Xs[np.sort(first)].copy()
    rng = np.random.default_rng(seed)
    try:
        centroids, _ = kmeans2(Xs, m, iter=20, minit="++", missing="raise", rng=rng)
    except ClusterError:
        centroids = Xs[np.sort(rng.choice(first, size=m, replace=False))]
    return np.asarray(centroids, dtype=float)


class SparseGP(_GPBase):
    """Sparse variational GP regressor (VFE / Titsias 2009, SE-ARD kernel).

    Keyword-only settings: those of :class:`bayesmpc.learning.gp.ExactGP` except
    ``subset_threshold``, plus

    - ``n_inducing``: number of inducing inputs ``m`` (>= 1; all training inputs
      if ``m >= n``), initialized by k-means in standardized feature space;
    - ``optimize_inducing``: optimize the inducing inputs jointly with the
      hyperparameters (``True``) or keep the k-means ones;
    - ``jitter``: jitter added to Kuu relative to the signal variance.

    :attr:`log_marginal_likelihood` holds the final value of the VFE bound. Units as
    in :class:`ExactGP`: original units in, target units (squared for variances) out.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import SparseGP
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> sgp = SparseGP(n_inducing=8, optimize_inducing=False, n_restarts=0)
    >>> sgp = sgp.fit(X, np.sin(2 * np.pi * X[:, 0]))
    >>> mean, var = sgp.predict(np.array([[0.25], [3.0]]))
    >>> round(float(mean[0]), 2), bool(var[1] > 1e3 * var[0])
    (1.0, True)
    """

    kind: ClassVar[str] = "sparse-gp"

    def __init__(
        self,
        *,
        n_inducing: int = 50,
        optimize_inducing: bool = True,
        jitter: float = DEFAULT_JITTER,
        **settings: Any,
    ) -> None:
        super().__init__(**settings)
        self.n_inducing = check_int("n_inducing", n_inducing, minimum=1)
        self.optimize_inducing = check_bool("optimize_inducing", optimize_inducing)
        self.jitter = check_positive("jitter", jitter)
        self._Z = np.zeros((0, 0))
        self._alpha_u = np.zeros(0)
        self._Lu_inv = np.zeros((0, 0))
        self._C = np.zeros((0, 0))

    def _settings(self) -> dict[str, Any]:
        return {
            **super()._settings(),
            "n_inducing": self.n_inducing,
            "optimize_inducing": self.optimize_inducing,
            "jitter": self.jitter,
        }

    @property
    def inducing_inputs(self) -> np.ndarray:
        """Inducing inputs in standardized feature units, shape (m, d)."""
        self._require_fitted()
        return self._Z.copy()

    def _fit(self, X: np.ndarray, y: np.ndarray) -> None:
        t0 = time.perf_counter()
        Xs, ys = self._standardize(X, y)
        d = Xs.shape[1]
        Z0 = kmeans_inducing(Xs, self.n_inducing, self.seed)
        hyper_starts = self._hyper_starts(d)
        n_hyp = hyper_starts[0].size if self.optimize else 0

        def unpack(theta: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
            ls, sf2, sn2 = self._split_hypers(
                theta[:n_hyp] if self.optimize else hyper_starts[0], d
            )
            Z = theta[n_hyp:].reshape(-1, d) if self.optimize_inducing else Z0
            return ls, sf2, sn2, Z

        if self.optimize or self.optimize_inducing:

            def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
                ls, sf2, sn2, Z = unpack(theta)
                F, g = vfe_bound(Xs, ys, Z, ls, sf2, sn2, jitter=self.jitter, return_grad=True)
                parts = []
                if self.optimize:
                    parts += [g.log_lengthscales, [g.log_signal_variance]]
                    if self.learns_noise:
                        parts.append([g.log_noise_variance])
                if self.optimize_inducing:
                    parts.append(g.inducing.ravel())
                return -F, -np.concatenate(parts)

            hyp = hyper_starts if self.optimize else [np.zeros(0)]
            zpart = Z0.ravel() if self.optimize_inducing else np.zeros(0)
            starts = [np.concatenate([h, zpart]) for h in hyp]
            bounds = (self._hyper_bounds(d) if self.optimize else []) + (
                [(None, None)] * zpart.size
            )
            theta, _ = minimize_restarts(objective, starts, bounds, self.max_iter)
        else:
            theta = np.zeros(0)
        ls, sf2, sn2, Z = unpack(theta)
        self._lengthscales, self._sf2, self._sn2 = ls, sf2, sn2
        self._condition(Xs, ys, np.array(Z, dtype=float))
        self._fit_seconds = time.perf_counter() - t0

    def _condition(self, Xs: np.ndarray, ys: np.ndarray, Z: np.ndarray) -> None:
        """Precompute ``alpha_u``, ``Lu^{-1}`` and ``C = LB^{-1} Lu^{-1}`` and the bound."""
        sf2, sn2 = self._sf2, self._sn2
        m = Z.shape[0]
        eye = np.eye(m)
        Lu, rel = _chol_kuu(se_ard(Z, Z, self._lengthscales, sf2), sf2, self.jitter)
        Kuf = se_ard(Z, Xs, self._lengthscales, sf2)
        V = solve_triangular(Lu, Kuf, lower=True)
        LB = np.linalg.cholesky(eye + V @ V.T / sn2)
        self._Lu_inv = solve_triangular(Lu, eye, lower=True)
        self._C = solve_triangular(LB, self._Lu_inv, lower=True)
        self._alpha_u = self._C.T @ (self._C @ (Kuf @ ys)) / sn2
        self._Z = Z
        self._jitter = rel * sf2
        self._n_train = Xs.shape[0]
        self._lml = float(
            vfe_bound(Xs, ys, Z, self._lengthscales, sf2, sn2, jitter=self.jitter)  # type: ignore[arg-type]
        )

    def _kernel_points(self) -> tuple[np.ndarray, np.ndarray]:
        return self._Z, self._alpha_u

    def _variance_std(self, Ks: np.ndarray) -> np.ndarray:
        W1 = Ks @ self._Lu_inv.T
        W2 = Ks @ self._C.T
        return self._sf2 - np.einsum("ij,ij->i", W1, W1) + np.einsum("ij,ij->i", W2, W2)

    def _casadi_std(self, xs: ca.SX) -> tuple[ca.SX, ca.SX]:
        k = se_ard_sx(xs, self._Z, self._lengthscales, self._sf2)
        w1 = ca.mtimes(lower_triangular_dm(self._Lu_inv), k)
        w2 = ca.mtimes(lower_triangular_dm(self._C), k)
        return ca.dot(k, ca.DM(self._alpha_u)), self._sf2 - ca.dot(w1, w1) + ca.dot(w2, w2)

    def _summary(self) -> dict[str, Any]:
        return {
            **self._common_summary(),
            "n_inducing": int(self._Z.shape[0]),
            "optimize_inducing": self.optimize_inducing,
        }

    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        meta, arrays = self._common_state()
        arrays.update(Z=self._Z, alpha_u=self._alpha_u, Lu_inv=self._Lu_inv, C=self._C)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        obj = cls._common_from_state(meta, arrays)
        obj._Z = np.asarray(arrays["Z"], dtype=float)
        obj._alpha_u = np.asarray(arrays["alpha_u"], dtype=float)
        obj._Lu_inv = np.asarray(arrays["Lu_inv"], dtype=float)
        obj._C = np.asarray(arrays["C"], dtype=float)
        m = obj._Z.shape[0]
        if obj._alpha_u.shape != (m,) or obj._Lu_inv.shape != (m, m) or obj._C.shape != (m, m):
            raise ValueError(f"inducing arrays do not match {m} inducing inputs")
        return obj
