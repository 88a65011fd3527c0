"""A Gaussian process in time, conditioned on a window of the measured history.

Each parameter channel ``j`` is an independent GP in time with the kernel

    k(τ, τ') = c + s² exp(−(τ − τ')² / (2 ℓ²))

(a constant term of variance ``c`` plus a squared-exponential term of variance ``s²``
and length scale ``ℓ``), a constant prior mean ``m`` and a measurement-noise variance
``r``. Given the measured values ``y`` at the history times ``t_h`` the forecast at
times ``t_*`` is the Gaussian conditional

    μ_* = m + K_{*h} (K_hh + r I)⁻¹ (y − m),   Σ_* = K_** − K_{*h} (K_hh + r I)⁻¹ K_{h*}.

Hyperparameters come from :meth:`GaussianProcessForecast.fit` (maximum marginal
likelihood on recorded series) or are given directly.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.optimize import minimize

from bayesmpc.disturbances.base import Forecast
from bayesmpc.validation import as_finite_array, check_int, check_nonnegative, check_positive


@dataclass(frozen=True)
class TimeKernel:
    """Hyperparameters of one channel: ``k(τ,τ') = offset + variance·exp(−Δ²/2ℓ²)``.

    ``mean`` and ``noise`` (a variance) are in the channel's units (squared for
    variances); ``variance`` and ``offset`` in the channel's units squared;
    ``lengthscale`` is in the system's time unit.

    Example
    -------
    A channel in kPa with a 100 kPa prior standard deviation and a 2 h lengthscale:

    >>> from bayesmpc import TimeKernel
    >>> k = TimeKernel(variance=1e4, lengthscale=2.0, mean=5500.0)
    >>> k([0.0], [0.0, 2.0]).round(1).tolist()  # covariances in kPa²
    [[10000.0, 6065.3]]
    """

    variance: float
    lengthscale: float
    mean: float = 0.0
    offset: float = 0.0
    noise: float = 1e-6

    def __post_init__(self) -> None:
        check_positive("variance", self.variance)
        check_positive("lengthscale", self.lengthscale)
        check_nonnegative("offset", self.offset)
        check_positive("noise", self.noise)
        if not math.isfinite(self.mean):
            raise ValueError(f"mean must be finite, got {self.mean}")

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Covariance matrix between times ``a`` (n,) and ``b`` (m,)."""
        d = np.subtract.outer(np.asarray(a, float), np.asarray(b, float))
        return self.offset + self.variance * np.exp(-0.5 * (d / self.lengthscale) ** 2)

    def to_dict(self) -> dict[str, float]:
        """Plain dict of the hyperparameters."""
        return {
            "variance": self.variance,
            "lengthscale": self.lengthscale,
            "mean": self.mean,
            "offset": self.offset,
            "noise": self.noise,
        }


def conditional(
    kernel: TimeKernel, t_hist: np.ndarray, y_hist: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean (m,) and covariance (m, m) at ``times`` given ``y_hist`` at ``t_hist``."""
    times = np.asarray(times, dtype=float)
    if len(t_hist) == 0:
        return np.full(times.size, kernel.mean), kernel(times, times)
    K = kernel(t_hist, t_hist) + kernel.noise * np.eye(len(t_hist))
    Ks = kernel(t_hist, times)
    L = np.linalg.cholesky(K)
    V = solve_triangular(L, Ks, lower=True)
    a = solve_triangular(L, np.asarray(y_hist, float) - kernel.mean, lower=True)
    mean = kernel.mean + V.T @ a
    cov = kernel(times, times) - V.T @ V
    cov = 0.5 * (cov + cov.T)
    return mean, cov


class GaussianProcessForecast:
    """Forecast of ``len(kernels)`` independent channels by GPs in time.

    Parameters
    ----------
    kernels:
        One :class:`TimeKernel` per parameter channel.
    window:
        How many of the most recent measurements are kept (samples).
    stride:
        Condition on every ``stride``-th kept measurement, counted back from the
        newest (which is always used); thins a densely sampled history.
    cache:
        How many patterns of (history, forecast) times relative to the newest
        measurement keep their conditioning gains. On a regular grid the pattern repeats
        every step once the window is full; while the history still grows it changes
        every step, so ``window + 1`` keeps all of a closed loop's for the next one.

    Example
    -------
    Eight measurements of a rising feed pressure (kPa) every 0.125 h, then the forecast
    at 1 and 1.5 h: a mean (kPa) and its covariance (kPa²).

    >>> import numpy as np
    >>> from bayesmpc import GaussianProcessForecast, TimeKernel
    >>> gp = GaussianProcessForecast([TimeKernel(variance=1e4, lengthscale=2.0, mean=5500.0)])
    >>> for k in range(8):
    ...     gp.observe(0.125 * k, np.array([5500.0 + 10.0 * k]))
    >>> f = gp.forecast(np.array([1.0, 1.5]))
    >>> f.mean.shape, f.cov.shape
    ((2, 1), (2, 2))
    """

    def __init__(
        self, kernels: Sequence[TimeKernel], window: int = 48, stride: int = 2, cache: int = 16
    ) -> None:
        kernels = tuple(kernels)
        if not kernels or not all(isinstance(k, TimeKernel) for k in kernels):
            raise TypeError("kernels must be a non-empty sequence of TimeKernel")
        self.kernels = kernels
        self.window = check_int("window", window, minimum=1)
        self.stride = check_int("stride", stride, minimum=1)
        self.cache = check_int("cache", cache, minimum=1)
        self._t: deque[float] = deque(maxlen=self.window)
        self._y: deque[np.ndarray] = deque(maxlen=self.window)
        # (channel, relative history times, relative forecast times) -> (gain, covariance):
        # with regular sampling these repeat every step, so a forecast is a product
        self._gains: dict[tuple[int, bytes, bytes], tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n_params(self) -> int:
        """Number of forecast channels."""
        return len(self.kernels)

    def reset(self) -> None:
        """Forget the measured history."""
        self._t.clear()
        self._y.clear()

    def observe(self, t: float, p: np.ndarray) -> None:
        """Record the parameters ``p`` (n_params,) measured at time ``t`` (non-decreasing)."""
        p = as_finite_array("p", p, shape=(self.n_params,))
        if self._t and t < self._t[-1]:
            raise ValueError(f"t must not decrease: got {t} after {self._t[-1]}")
        if self._t and t == self._t[-1]:  # measured again at the same time: replace
            self._t.pop()
            self._y.pop()
        self._t.append(float(t))
        self._y.append(p)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """The (thinned) times (h,) and values (h, n_params) the forecast conditions on."""
        t = np.array(self._t)[::-1][:: self.stride][::-1]
        y = np.array(self._y).reshape(-1, self.n_params)[::-1][:: self.stride][::-1]
        return t, y

    def forecast(self, times: np.ndarray) -> Forecast:
        """Gaussian forecast at ``times`` (n,): mean (n, n_params), stage-major covariance."""
        times = np.asarray(times, dtype=float).ravel()
        t_h, y_h = self.history()
        n, q = times.size, self.n_params
        mean = np.zeros((n, q))
        cov = np.zeros((n * q, n * q))
        for j, kernel in enumerate(self.kernels):
            if len(t_h) == 0:
                mean[:, j], cov[j::q, j::q] = conditional(kernel, t_h, y_h, times)
                continue
            gain, c = self._gain(j, t_h, times)
            mean[:, j] = kernel.mean + gain @ (y_h[:, j] - kernel.mean)
            cov[j::q, j::q] = c
        return Forecast(mean, cov)

    def _gain(self, j: int, t_h: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``K_*h (K_hh + r I)⁻¹`` and the conditional covariance, cached by relative times."""
        origin = t_h[-1]
        key = (j, np.round(t_h - origin, 9).tobytes(), np.round(times - origin, 9).tobytes())
        cached = self._gains.get(key)
        if cached is not None:
            return cached
        kernel = self.kernels[j]
        K = kernel(t_h, t_h) + kernel.noise * np.eye(len(t_h))
        Ks = kernel(t_h, times)
        L = np.linalg.cholesky(K)
        V = solve_triangular(L, Ks, lower=True)
        gain = solve_triangular(L, V, lower=True, trans="T").T
        cov = kernel(times, times) - V.T @ V
        value = (gain, 0.5 * (cov + cov.T))
        if len(self._gains) >= self.cache:
            self._gains.pop(next(iter(self._gains)))
        self._gains[key] = value
        return value

    @staticmethod
    def fit(
        series: Sequence[tuple[np.ndarray, np.ndarray]],
        lengthscale: float,
        noise: float = 1e-2,
        offset: float = 0.0,
    ) -> TimeKernel:
        """Maximum-marginal-likelihood kernel of one channel from independent series.

        ``series`` is a list of ``(times, values)`` of one channel (independent runs);
        ``lengthscale`` is the initial guess (time unit). The mean, signal variance and
        length scale are optimized (L-BFGS-B over their logarithms, the mean in closed
        form inside); ``noise`` and ``offset`` stay fixed. See
        :meth:`forecast_variance_ratio` to check (and correct) the calibration of the
        forecasts this kernel makes.
        """
        if not series:
            raise ValueError("series must hold at least one (times, values) pair")
        data = [
            (
                as_finite_array("times", t, shape=(len(t),)),
                as_finite_array("values", y, shape=(len(t),)),
            )
            for t, y in series
        ]
        check_positive("lengthscale", lengthscale)
        allv = np.concatenate([y for _, y in data])
        var0 = max(float(np.var(allv)), 1e-12)

        def nll_and_mean(theta: np.ndarray) -> tuple[float, float]:
            kern = TimeKernel(
                variance=math.exp(theta[0]),
                lengthscale=math.exp(theta[1]),
                offset=offset,
                noise=noise,
            )
            facs = []
            num = den = 0.0
            for t, y in data:
                K = kern(t, t) + noise * np.eye(len(t))
                f = cho_factor(K, lower=True)
                ones = cho_solve(f, np.ones(len(t)))
                num += float(ones @ y)
                den += float(ones.sum())
                facs.append(f)
            m = num / den  # generalized-least-squares mean
            total = 0.0
            for (t, y), f in zip(data, facs, strict=True):
                r = y - m
                total += 0.5 * float(r @ cho_solve(f, r)) + float(np.log(np.diag(f[0])).sum())
                total += 0.5 * len(t) * math.log(2 * math.pi)
            return total, m

        theta0 = np.array([math.log(var0), math.log(lengthscale)])
        res = minimize(
            lambda th: nll_and_mean(th)[0],
            theta0,
            method="L-BFGS-B",
            bounds=[(math.log(var0) - 10, math.log(var0) + 10), (-10.0, 10.0)],
        )
        _, m = nll_and_mean(res.x)
        return TimeKernel(
            variance=math.exp(res.x[0]),
            lengthscale=math.exp(res.x[1]),
            mean=m,
            offset=offset,
            noise=noise,
        )

    def forecast_variance_ratio(
        self,
        series: Sequence[tuple[np.ndarray, np.ndarray]],
        times_ahead: np.ndarray,
        every: int = 8,
    ) -> float:
        """Mean squared standardized forecast error ``E[(y − μ)² / σ²]`` on recorded series.

        Rolling-origin check: along each ``(times, values)`` series (sampled like the
        controller samples), after every ``every``-th measurement once the window is full,
        forecast the values ``times_ahead`` later (time unit; interpolated linearly in the
        series) and standardize the errors. 1 means calibrated; multiplying every kernel's
        ``variance``, ``offset`` and ``noise`` by the ratio calibrates a miscalibrated
        kernel (the conditional covariance scales with them).
        """
        times_ahead = np.asarray(times_ahead, dtype=float).ravel()
        check_int("every", every, minimum=1)
        if self.n_params != 1:
            raise ValueError("forecast_variance_ratio checks one channel at a time")
        z2: list[np.ndarray] = []
        for t, y in series:
            t, y = np.asarray(t, float), np.asarray(y, float)
            self.reset()
            for i in range(len(t)):
                self.observe(t[i], y[i : i + 1])
                target = t[i] + times_ahead
                if i + 1 < self.window or i % every or target[-1] > t[-1]:
                    continue
                f = self.forecast(target)
                sd = np.sqrt(np.maximum(np.diag(f.cov), 1e-300))
                z2.append(((np.interp(target, t, y) - f.mean[:, 0]) / sd) ** 2)
        self.reset()
        if not z2:
            raise ValueError("series too short for the window and times_ahead")
        return float(np.mean(z2))


def scaled(kernel: TimeKernel, factor: float) -> TimeKernel:
    """``kernel`` with its variance, offset and noise multiplied by ``factor`` (> 0)."""
    check_positive("factor", factor)
    return TimeKernel(
        variance=kernel.variance * factor,
        lengthscale=kernel.lengthscale,
        mean=kernel.mean,
        offset=kernel.offset * factor,
        noise=kernel.noise * factor,
    )
