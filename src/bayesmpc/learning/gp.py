"""Exact Gaussian-process regression with a squared-exponential ARD kernel.

Features and labels are standardized internally (statistics of the training data);
the GP has zero mean in standardized label space. Hyperparameters (lengthscales,
signal variance and, unless fixed, noise variance, all in standardized units) are
found by maximizing the log marginal likelihood with analytic gradients (L-BFGS-B
on log-parameters) from several seeded starts.

The CasADi form of the latent variance uses ``sf2 - |w|^2`` with ``w = L^{-1} k``,
where the inverse Cholesky factor ``L^{-1}`` is precomputed and embedded as a
*lower-triangular sparse* constant: that is n(n+1)/2 multiply-adds per call, half
of the n^2 of the dense quadratic form ``k^T K^{-1} k``, with no solve per call.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Self

import casadi as ca
import numpy as np
from scipy.linalg import cho_solve, solve_triangular
from scipy.optimize import minimize

from bayesmpc.learning.base import Regressor
from bayesmpc.learning.kernels import se_ard, se_ard_sx, se_ard_with_log_grads
from bayesmpc.learning.scaling import Standardizer
from bayesmpc.learning.subset import distance_subset
from bayesmpc.validation import (
    as_finite_array,
    check_bool,
    check_bounds,
    check_int,
    check_positive,
)

_LOG_2PI = math.log(2.0 * math.pi)
#: Relative floor of the latent variance (times the signal variance).
VARIANCE_FLOOR = 1e-12
#: Default starting noise variance (standardized units) when the noise is learned.
DEFAULT_NOISE_START = 0.1
#: Box (standardized units) from which random restarts are drawn log-uniformly,
#: intersected with the bounds: lengthscale, signal variance, noise variance.
_RESTART_BOX = {"lengthscale": (0.1, 10.0), "signal": (0.1, 10.0), "noise": (1e-4, 1.0)}
_PREDICT_CHUNK = 2048


# -- linear algebra helpers ------------------------------------------------------------
def cholesky_jitter(K: np.ndarray, max_relative: float = 1e-4) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of ``K + jitter*I`` with the smallest jitter that works.

    Tries no jitter first, then ``1e-10, 1e-9, ... max_relative`` times the mean
    diagonal. Returns ``(L, jitter)``; raises ``np.linalg.LinAlgError`` if all fail.
    """
    try:
        return np.linalg.cholesky(K), 0.0
    except np.linalg.LinAlgError:
        pass
    scale = float(np.mean(np.diag(K)))
    rel = 1e-10
    eye = np.eye(K.shape[0])
    while rel <= max_relative * (1 + 1e-9):
        try:
            return np.linalg.cholesky(K + rel * scale * eye), rel * scale
        except np.linalg.LinAlgError:
            rel *= 10.0
    raise np.linalg.LinAlgError(
        f"kernel matrix is not positive definite even with jitter {max_relative} x mean diagonal"
    )


def lower_triangular_dm(M: np.ndarray) -> ca.DM:
    """The lower triangle of a square array as a CasADi DM with lower-triangular sparsity."""
    n = M.shape[0]
    iu = np.triu_indices(n)
    return ca.DM(ca.Sparsity.lower(n), M.T[iu])


def exact_log_marginal_likelihood(
    X: np.ndarray,
    y: np.ndarray,
    lengthscales: Sequence[float] | np.ndarray,
    signal_variance: float,
    noise_variance: float,
    *,
    return_grad: bool = False,
) -> float | tuple[float, np.ndarray]:
    """Log marginal likelihood of a zero-mean SE-ARD GP on inputs ``X`` (n, d), targets ``y``.

    Units are those of ``X`` and ``y`` (the GP classes pass standardized data). With
    ``return_grad`` also returns the gradient with respect to
    ``[log l_1..log l_d, log sf2, log sn2]``. Adaptive jitter (see
    :func:`cholesky_jitter`) is added if ``K + sn2*I`` is numerically singular.
    """
    lengthscales = np.asarray(lengthscales, dtype=float)
    n = y.shape[0]
    if return_grad:
        Kf, dK = se_ard_with_log_grads(X, X, lengthscales, signal_variance)
    else:
        Kf = se_ard(X, X, lengthscales, signal_variance)
    K = Kf + noise_variance * np.eye(n)
    L, _ = cholesky_jitter(K)
    alpha = cho_solve((L, True), y)
    lml = float(-0.5 * y @ alpha - np.log(np.diag(L)).sum() - 0.5 * n * _LOG_2PI)
    if not return_grad:
        return lml
    W = np.outer(alpha, alpha) - cho_solve((L, True), np.eye(n))
    grad = np.empty(lengthscales.size + 2)
    grad[:-2] = 0.5 * np.einsum("ab,jab->j", W, dK)
    grad[-2] = 0.5 * np.sum(W * Kf)
    grad[-1] = 0.5 * noise_variance * np.trace(W)
    return lml, grad


# -- settings shared by the exact and the sparse GP ------------------------------------
def _log_uniform(
    rng: np.random.Generator, bounds: tuple[float, float], box: tuple[float, float], size: int
) -> np.ndarray:
    lo, hi = max(bounds[0], box[0]), min(bounds[1], box[1])
    if lo >= hi:
        lo, hi = bounds
    return rng.uniform(math.log(lo), math.log(hi), size)


def minimize_restarts(
    objective: Callable[[np.ndarray], tuple[float, np.ndarray]],
    starts: Sequence[np.ndarray],
    bounds: Sequence[tuple[float | None, float | None]],
    max_iter: int,
) -> tuple[np.ndarray, float]:
    """Minimize ``objective`` (value, gradient) with L-BFGS-B from each start; best wins.

    A start whose evaluation fails with ``LinAlgError`` is skipped; if all fail,
    ``RuntimeError`` is raised.
    """
    best_x, best_f = None, math.inf
    for x0 in starts:
        try:
            res = minimize(
                objective,
                x0,
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": max_iter, "ftol": 1e-12, "gtol": 1e-7},
            )
        except np.linalg.LinAlgError:
            continue
        if np.isfinite(res.fun) and res.fun < best_f:
            best_x, best_f = np.asarray(res.x, dtype=float), float(res.fun)
    if best_x is None:
        raise RuntimeError("hyperparameter optimization failed from every start")
    return best_x, best_f


BATCH_MIN_POINTS = 100
"""Kernel points (training subset or inducing inputs) from which on the GP's learned terms
along an MPC plan are evaluated with NumPy (BLAS) instead of the compiled per-stage SX
expression, whose cost grows as n² with scalar loops (``benchmarks/bench_plan_terms.py
--gp-sizes``, ``benchmarks/results/plan_terms.json``)."""


class _GPBase(Regressor):
    """Shared settings, standardization, attributes and persistence of the GP classes."""

    def __init__(
        self,
        *,
        noise_variance: float | None = None,
        n_restarts: int = 3,
        seed: int = 0,
        optimize: bool = True,
        initial_lengthscales: Sequence[float] | float | None = None,
        initial_signal_variance: float | None = None,
        lengthscale_bounds: tuple[float, float] = (1e-2, 1e2),
        signal_variance_bounds: tuple[float, float] = (1e-3, 1e4),
        noise_variance_bounds: tuple[float, float] = (1e-6, 10.0),
        max_iter: int = 500,
    ) -> None:
        super().__init__()
        self._noise_setting = (
            None if noise_variance is None else check_positive("noise_variance", noise_variance)
        )
        self.n_restarts = check_int("n_restarts", n_restarts, minimum=0)
        self.seed = check_int("seed", seed, minimum=0)
        self.optimize = check_bool("optimize", optimize)
        self.max_iter = check_int("max_iter", max_iter, minimum=1)
        self.lengthscale_bounds = check_bounds("lengthscale_bounds", lengthscale_bounds)
        self.signal_variance_bounds = check_bounds("signal_variance_bounds", signal_variance_bounds)
        self.noise_variance_bounds = check_bounds("noise_variance_bounds", noise_variance_bounds)
        if initial_lengthscales is None:
            self.initial_lengthscales: np.ndarray | None = None
        else:
            ls = as_finite_array("initial_lengthscales", initial_lengthscales)
            ls = np.atleast_1d(ls)
            if ls.ndim != 1 or np.any(ls <= 0):
                raise ValueError(
                    f"initial_lengthscales must be a positive number or 1-D sequence, got {ls}"
                )
            self.initial_lengthscales = ls
        self.initial_signal_variance = (
            None
            if initial_signal_variance is None
            else check_positive("initial_signal_variance", initial_signal_variance)
        )
        if not self.optimize and self._noise_setting is None:
            raise ValueError("noise_variance must be given (a number > 0) when optimize=False")
        if self.optimize:
            self._check_within(
                "initial_signal_variance", self.initial_signal_variance, self.signal_variance_bounds
            )
            self._check_within(
                "initial_lengthscales", self.initial_lengthscales, self.lengthscale_bounds
            )
        # fitted state
        self._x_scaler: Standardizer | None = None
        self._y_scaler: Standardizer | None = None
        self._lengthscales = np.zeros(0)
        self._sf2 = math.nan
        self._sn2 = math.nan
        self._jitter = 0.0
        self._lml = math.nan
        self._fit_seconds = math.nan
        self._n_train = 0

    @staticmethod
    def _check_within(name: str, value: Any, bounds: tuple[float, float]) -> None:
        if value is not None and np.any(
            (np.asarray(value) < bounds[0]) | (np.asarray(value) > bounds[1])
        ):
            raise ValueError(f"{name} must lie within the bounds {bounds}, got {value}")

    # -- settings persistence ----------------------------------------------------------
    def _settings(self) -> dict[str, Any]:
        return {
            "noise_variance": self._noise_setting,
            "n_restarts": self.n_restarts,
            "seed": self.seed,
            "optimize": self.optimize,
            "initial_lengthscales": None
            if self.initial_lengthscales is None
            else self.initial_lengthscales.tolist(),
            "initial_signal_variance": self.initial_signal_variance,
            "lengthscale_bounds": list(self.lengthscale_bounds),
            "signal_variance_bounds": list(self.signal_variance_bounds),
            "noise_variance_bounds": list(self.noise_variance_bounds),
            "max_iter": self.max_iter,
        }

    # -- hyperparameter vectors ---------------------------------------------------------
    @property
    def learns_noise(self) -> bool:
        """Whether the noise variance is a hyperparameter (``noise_variance=None``)."""
        return self._noise_setting is None

    def _hyper_bounds(self, d: int) -> list[tuple[float, float]]:
        b = [tuple(math.log(v) for v in self.lengthscale_bounds)] * d
        b.append(tuple(math.log(v) for v in self.signal_variance_bounds))
        if self.learns_noise:
            b.append(tuple(math.log(v) for v in self.noise_variance_bounds))
        return b  # type: ignore[return-value]

    def _hyper_starts(self, d: int) -> list[np.ndarray]:
        """First start from the initial values (default 1, 1, 0.1); the rest log-uniform."""
        ls = np.ones(d) if self.initial_lengthscales is None else self.initial_lengthscales
        if ls.size == 1:
            ls = np.full(d, float(ls[0]))
        if ls.size != d:
            raise ValueError(
                f"initial_lengthscales must have {d} entries (one per feature), got {ls.size}"
            )
        sf2 = 1.0 if self.initial_signal_variance is None else self.initial_signal_variance
        first = [*np.log(ls), math.log(sf2)]
        if self.learns_noise:
            lo, hi = self.noise_variance_bounds
            first.append(math.log(min(max(DEFAULT_NOISE_START, lo), hi)))
        starts = [np.array(first)]
        rng = np.random.default_rng(self.seed)
        for _ in range(self.n_restarts):
            parts = [
                _log_uniform(rng, self.lengthscale_bounds, _RESTART_BOX["lengthscale"], d),
                _log_uniform(rng, self.signal_variance_bounds, _RESTART_BOX["signal"], 1),
            ]
            if self.learns_noise:
                parts.append(
                    _log_uniform(rng, self.noise_variance_bounds, _RESTART_BOX["noise"], 1)
                )
            starts.append(np.concatenate(parts))
        return starts

    def _split_hypers(self, theta: np.ndarray, d: int) -> tuple[np.ndarray, float, float]:
        ls = np.exp(theta[:d])
        sf2 = float(np.exp(theta[d]))
        sn2 = float(np.exp(theta[d + 1])) if self.learns_noise else float(self._noise_setting)
        return ls, sf2, sn2

    def _standardize(self, X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._x_scaler = Standardizer.fit(X, "X")
        self._y_scaler = Standardizer.fit(y[:, None], "y")
        return self._x_scaler.transform(X), self._y_scaler.transform(y[:, None])[:, 0]

    # -- fitted attributes ----------------------------------------------------------------
    @property
    def lengthscales(self) -> np.ndarray:
        """Fitted lengthscales, standardized feature units, shape (d,)."""
        self._require_fitted()
        return self._lengthscales.copy()

    @property
    def signal_variance(self) -> float:
        """Fitted signal variance, standardized label units squared."""
        self._require_fitted()
        return self._sf2

    @property
    def noise_variance_standardized(self) -> float:
        """Noise variance in standardized label units squared (learned or fixed)."""
        self._require_fitted()
        return self._sn2

    @property
    def noise_variance(self) -> float:
        """Noise variance in original label units squared."""
        self._require_fitted()
        assert self._y_scaler is not None
        return float(self._sn2 * self._y_scaler.scale[0] ** 2)

    @property
    def log_marginal_likelihood(self) -> float:
        """Final objective value on the standardized training data (nats)."""
        self._require_fitted()
        return self._lml

    @property
    def feature_standardizer(self) -> Standardizer:
        """The standardization of the features (training statistics of all inputs)."""
        self._require_fitted()
        assert self._x_scaler is not None
        return self._x_scaler

    @property
    def n_train(self) -> int:
        """Number of training points actually used."""
        self._require_fitted()
        return self._n_train

    @property
    def fit_seconds(self) -> float:
        """Wall-clock duration of :meth:`fit`, seconds."""
        self._require_fitted()
        return self._fit_seconds

    # -- prediction in original units ----------------------------------------------------
    @property
    def fast_batch(self) -> bool:
        """Whether the NumPy :meth:`predict_with_gradient` is the faster form along a plan:
        from ``bayesmpc.learning.gp.BATCH_MIN_POINTS`` kernel points on."""
        return self._kernel_points()[0].shape[0] >= BATCH_MIN_POINTS

    def _casadi_symbol_type(self) -> type:
        """MX from :attr:`fast_batch` sizes on: the variance's scalar expression has O(n²)
        operations (seconds to build at 1,000 points), which a plan evaluated by
        :meth:`predict_with_gradient` never needs; MX builds it as a few matrix
        operations, expanded only by a caller that inlines it."""
        return ca.MX if self.fast_batch else ca.SX

    def _kernel_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The points the prediction's kernel vector is taken against (standardized, (n,
        d)) and the weights of the mean, ``mean = k(x, points) @ weights``."""
        raise NotImplementedError

    def _variance_std(self, Ks: np.ndarray) -> np.ndarray:
        """Latent variance (standardized) from the kernel rows ``Ks`` (m, n) of m inputs."""
        raise NotImplementedError

    def _predict_std(self, Xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points, weights = self._kernel_points()
        Ks = se_ard(Xs, points, self._lengthscales, self._sf2)
        return Ks @ weights, self._variance_std(Ks)

    def _predict_with_gradient(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """NumPy :meth:`predict_with_gradient`: with ``k_i = σ_f² exp(−½ Σ_j (x_j −
        p_ij)²/ℓ_j²)`` the mean ``Σ_i a_i k_i`` has the gradient ``Σ_i a_i k_i (p_i −
        x)/ℓ²`` (standardized units, then scaled to original ones)."""
        assert self._x_scaler is not None and self._y_scaler is not None
        Xs = self._x_scaler.transform(X)
        points, weights = self._kernel_points()
        Ks = se_ard(Xs, points, self._lengthscales, self._sf2)
        mean = Ks @ weights
        ell2 = np.asarray(self._lengthscales, dtype=float) ** 2
        grad = ((Ks * weights) @ points - Xs * mean[:, None]) / ell2
        var = np.maximum(self._variance_std(Ks), VARIANCE_FLOOR * self._sf2)
        ys = float(self._y_scaler.scale[0])
        sd = np.asarray(self._x_scaler.scale, dtype=float)
        mean, var = self._unscale(mean, var)
        return mean, grad * (ys / sd), var

    def _casadi_std(self, xs: ca.SX) -> tuple[ca.SX, ca.SX]:
        raise NotImplementedError

    def _predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self._x_scaler is not None and self._y_scaler is not None
        Xs = self._x_scaler.transform(X)
        means, variances = [], []
        for start in range(0, Xs.shape[0], _PREDICT_CHUNK):
            m, v = self._predict_std(Xs[start : start + _PREDICT_CHUNK])
            means.append(m)
            variances.append(np.maximum(v, VARIANCE_FLOOR * self._sf2))
        m = np.concatenate(means) if means else np.zeros(0)
        v = np.concatenate(variances) if variances else np.zeros(0)
        return self._unscale(m, v)

    def _unscale(self, mean: Any, var: Any = None) -> Any:
        """Standardized mean (and variance) in the output's units: NumPy or CasADi.

        Returns the mean alone if ``var`` is ``None``, else ``(mean, var)``.
        """
        assert self._y_scaler is not None
        ym, ys = float(self._y_scaler.mean[0]), float(self._y_scaler.scale[0])
        return mean * ys + ym if var is None else (mean * ys + ym, var * (ys * ys))

    def _casadi_mean_expr(self, x: ca.SX) -> ca.SX:
        assert self._x_scaler is not None
        points, weights = self._kernel_points()
        k = se_ard_sx(self._x_scaler.transform_sym(x), points, self._lengthscales, self._sf2)
        return self._unscale(ca.dot(k, ca.DM(weights)))

    def _casadi_expr(self, x: ca.SX) -> tuple[ca.SX, ca.SX]:
        assert self._x_scaler is not None
        m, v = self._casadi_std(self._x_scaler.transform_sym(x))
        return self._unscale(m, ca.fmax(v, VARIANCE_FLOOR * self._sf2))

    # -- summary and persistence -----------------------------------------------------------
    def _common_summary(self) -> dict[str, Any]:
        return {
            "n_train": self._n_train,
            "lengthscales": self._lengthscales.tolist(),
            "signal_variance": self._sf2,
            "noise_variance": self._sn2,
            "noise_variance_original": self.noise_variance,
            "noise_learned": self.learns_noise,
            "jitter": self._jitter,
            "log_marginal_likelihood": self._lml,
            "fit_seconds": self._fit_seconds,
            "at_bounds": self.hyperparameters_at_bounds(),
        }

    def hyperparameters_at_bounds(self, rtol: float = 1e-3) -> list[str]:
        """Names of fitted hyperparameters that sit on their optimizer bound.

        A hyperparameter on its bound means the likelihood wanted it further out: the
        model's uncertainty is then set by the bound, not by the data. ``bayesmpc train``
        prints and records these.
        """
        self._require_fitted()
        out = []

        def near(value: float, bounds: tuple[float, float]) -> bool:
            return any(abs(math.log(value) - math.log(b)) < rtol for b in bounds)

        for i, ls in enumerate(self._lengthscales):
            if near(float(ls), self.lengthscale_bounds):
                out.append(f"lengthscale[{i}]")
        if near(self._sf2, self.signal_variance_bounds):
            out.append("signal_variance")
        if self.learns_noise and near(self._sn2, self.noise_variance_bounds):
            out.append("noise_variance")
        return out

    def _common_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        assert self._x_scaler is not None and self._y_scaler is not None
        meta = {
            "settings": self._settings(),
            "signal_variance": self._sf2,
            "noise_variance": self._sn2,
            "jitter": self._jitter,
            "log_marginal_likelihood": self._lml,
            "fit_seconds": self._fit_seconds,
            "n_train": self._n_train,
        }
        arrays = {
            **self._x_scaler.to_arrays("x"),
            **self._y_scaler.to_arrays("y"),
            "lengthscales": self._lengthscales,
        }
        return meta, arrays

    @classmethod
    def _common_from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        obj = cls(**meta["settings"])
        obj._x_scaler = Standardizer.from_arrays(arrays, "x")
        obj._y_scaler = Standardizer.from_arrays(arrays, "y")
        obj._lengthscales = np.asarray(arrays["lengthscales"], dtype=float)
        obj._sf2 = float(meta["signal_variance"])
        obj._sn2 = float(meta["noise_variance"])
        obj._jitter = float(meta["jitter"])
        obj._lml = float(meta["log_marginal_likelihood"])
        obj._fit_seconds = float(meta["fit_seconds"])
        obj._n_train = int(meta["n_train"])
        return obj


class ExactGP(_GPBase):
    """Exact GP regressor (SE-ARD kernel, zero mean on standardized labels).

    Keyword-only settings (standardized units where a unit applies):

    - ``noise_variance``: fixed noise variance (> 0), or ``None`` to learn it;
    - ``n_restarts``: optimizer restarts *in addition* to the first start (>= 0);
      the first starts from ``initial_*`` (default lengthscales 1, signal variance
      1, noise 0.1), the others log-uniformly from [0.1, 10] (lengthscales, signal
      variance) and [1e-4, 1] (noise), intersected with the bounds;
    - ``seed``: seed of the restart draws;
    - ``optimize``: ``False`` keeps ``initial_*`` and ``noise_variance`` fixed;
    - ``subset_threshold``: if set, fit on :func:`~bayesmpc.learning.subset.distance_subset` of the
      standardized inputs with this threshold (standardization uses all points);
    - ``lengthscale_bounds`` [1e-2, 1e2], ``signal_variance_bounds`` [1e-3, 1e4],
      ``noise_variance_bounds`` [1e-6, 10]: box for the optimizer;
    - ``max_iter``: L-BFGS-B iterations per start.

    Inputs and targets are in their own (original) units; :meth:`predict` returns the
    mean in target units and the variance in target units squared.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import ExactGP
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> gp = ExactGP(n_restarts=0).fit(X, np.sin(2 * np.pi * X[:, 0]))
    >>> mean, var = gp.predict(np.array([[0.25], [3.0]]))  # inside, far outside the data
    >>> round(float(mean[0]), 3), bool(var[1] > 1e3 * var[0])
    (1.0, True)
    """

    kind: ClassVar[str] = "gp"

    def __init__(self, *, subset_threshold: float | None = None, **settings: Any) -> None:
        super().__init__(**settings)
        self.subset_threshold = (
            None
            if subset_threshold is None
            else check_positive("subset_threshold", subset_threshold)
        )
        self._X_train = np.zeros((0, 0))
        self._alpha = np.zeros(0)
        self._L_inv = np.zeros((0, 0))
        self._n_total = 0

    def _settings(self) -> dict[str, Any]:
        return {**super()._settings(), "subset_threshold": self.subset_threshold}

    @property
    def training_inputs(self) -> np.ndarray:
        """Inputs the GP is conditioned on (its subset, if any), original units, (n, d)."""
        self._require_fitted()
        return self.feature_standardizer.inverse(self._X_train)

    def _fit(self, X: np.ndarray, y: np.ndarray) -> None:
        t0 = time.perf_counter()
        Xs, ys = self._standardize(X, y)
        self._n_total = X.shape[0]
        if self.subset_threshold is not None:
            idx = distance_subset(Xs, self.subset_threshold)
            if idx.size < 2:
                raise ValueError(
                    f"subset_threshold={self.subset_threshold} keeps only {idx.size} point(s); "
                    "use a smaller threshold"
                )
            Xs, ys = Xs[idx], ys[idx]
        d = Xs.shape[1]
        starts = self._hyper_starts(d)
        if self.optimize:

            def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
                ls, sf2, sn2 = self._split_hypers(theta, d)
                lml, grad = exact_log_marginal_likelihood(Xs, ys, ls, sf2, sn2, return_grad=True)
                return -lml, -grad[: theta.size]

            theta, _ = minimize_restarts(objective, starts, self._hyper_bounds(d), self.max_iter)
        else:
            theta = starts[0]
        self._lengthscales, self._sf2, self._sn2 = self._split_hypers(theta, d)
        self._condition(Xs, ys)
        self._fit_seconds = time.perf_counter() - t0

    def _condition(self, Xs: np.ndarray, ys: np.ndarray) -> None:
        """Store training inputs, ``alpha = K^{-1} y``, ``L^{-1}`` and the final LML."""
        n = ys.shape[0]
        K = se_ard(Xs, Xs, self._lengthscales, self._sf2) + self._sn2 * np.eye(n)
        L, self._jitter = cholesky_jitter(K)
        self._X_train = Xs
        self._alpha = cho_solve((L, True), ys)
        self._L_inv = solve_triangular(L, np.eye(n), lower=True)
        self._n_train = n
        self._lml = float(-0.5 * ys @ self._alpha - np.log(np.diag(L)).sum() - 0.5 * n * _LOG_2PI)

    def _kernel_points(self) -> tuple[np.ndarray, np.ndarray]:
        return self._X_train, self._alpha

    def _variance_std(self, Ks: np.ndarray) -> np.ndarray:
        W = Ks @ self._L_inv.T
        return self._sf2 - np.einsum("ij,ij->i", W, W)

    def _casadi_std(self, xs: ca.SX) -> tuple[ca.SX, ca.SX]:
        k = se_ard_sx(xs, self._X_train, self._lengthscales, self._sf2)
        w = ca.mtimes(lower_triangular_dm(self._L_inv), k)
        return ca.dot(k, ca.DM(self._alpha)), self._sf2 - ca.dot(w, w)

    def _summary(self) -> dict[str, Any]:
        return {
            **self._common_summary(),
            "n_total": self._n_total,
            "subset_threshold": self.subset_threshold,
        }

    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        meta, arrays = self._common_state()
        meta["n_total"] = self._n_total
        arrays.update(X_train=self._X_train, alpha=self._alpha, L_inv=self._L_inv)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        obj = cls._common_from_state(meta, arrays)
        obj._n_total = int(meta["n_total"])
        obj._X_train = np.asarray(arrays["X_train"], dtype=float)
        obj._alpha = np.asarray(arrays["alpha"], dtype=float)
        obj._L_inv = np.asarray(arrays["L_inv"], dtype=float)
        n = obj._n_train
        if obj._X_train.shape[0] != n or obj._alpha.shape != (n,) or obj._L_inv.shape != (n, n):
            raise ValueError(f"training arrays do not match n_train={n}")
        return obj
