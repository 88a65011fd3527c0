"""The disturbance-model protocol and the constant (certainty-equivalent) forecast."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from bayesmpc.validation import as_finite_array, check_int


@dataclass(frozen=True)
class Forecast:
    """A Gaussian forecast of ``n_p`` parameters at ``n`` future times.

    ``mean`` is (n, n_p); ``cov`` is the (n·n_p, n·n_p) covariance of ``mean.ravel()``
    (stage-major: entry ``k * n_p + j`` is parameter ``j`` at stage ``k``), in the
    parameters' units squared.

    Example
    -------
    One parameter (an inflow in m/min) at two stages, 0.1 m/min standard deviation at
    the second one:

    >>> import numpy as np
    >>> from bayesmpc import Forecast
    >>> f = Forecast(mean=np.array([[1.0], [1.0]]), cov=np.diag([0.0, 0.01]))
    >>> f.uncertain
    True
    """

    mean: np.ndarray
    cov: np.ndarray

    @property
    def uncertain(self) -> bool:
        """Whether the covariance is not identically zero."""
        return bool(np.any(self.cov != 0.0))


@runtime_checkable
class DisturbanceModel(Protocol):
    """Forecasts model parameters over the horizon from their measured past.

    ``observe(t, p)`` records the measured parameters at time ``t`` (system time unit);
    ``forecast(times)`` returns the Gaussian :class:`Forecast` of the parameters at
    ``times`` given everything observed; ``reset()`` forgets the history (a new
    closed loop starts). Pass one as ``MPC(..., disturbance=...)``; any object with
    these three methods qualifies.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import ConstantForecast, DisturbanceModel, Forecast
    >>> class Ramp:  # the last measurement plus 0.1 per time unit, certain
    ...     def reset(self):
    ...         self.last = (0.0, np.zeros(1))
    ...     def observe(self, t, p):
    ...         self.last = (t, np.asarray(p, float))
    ...     def forecast(self, times):
    ...         t0, p0 = self.last
    ...         mean = p0 + 0.1 * (np.asarray(times)[:, None] - t0)
    ...         return Forecast(mean, np.zeros((mean.size, mean.size)))
    >>> isinstance(Ramp(), DisturbanceModel), isinstance(ConstantForecast(1), DisturbanceModel)
    (True, True)
    >>> ramp = Ramp()
    >>> ramp.reset()
    >>> ramp.observe(0.0, [1.0])
    >>> ramp.forecast(np.array([1.0, 2.0])).mean.ravel().tolist()
    [1.1, 1.2]
    """

    def reset(self) -> None: ...

    def observe(self, t: float, p: np.ndarray) -> None: ...

    def forecast(self, times: np.ndarray) -> Forecast: ...


class ConstantForecast:
    """The last measured value held over the whole horizon, with zero covariance.

    Example
    -------
    A feed pressure of 5500 kPa measured at t = 0 h, forecast at 0 and 0.125 h:

    >>> import numpy as np
    >>> from bayesmpc import ConstantForecast
    >>> f = ConstantForecast(1)
    >>> f.observe(0.0, np.array([5500.0]))
    >>> f.forecast(np.array([0.0, 0.125])).mean.ravel().tolist()
    [5500.0, 5500.0]
    """

    def __init__(self, n_params: int) -> None:
        self.n_params = check_int("n_params", n_params, minimum=0)
        self._last: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the last measurement."""
        self._last = None

    def observe(self, t: float, p: np.ndarray) -> None:
        """Record the parameters measured at time ``t``."""
        self._last = as_finite_array("p", p, shape=(self.n_params,))

    def forecast(self, times: np.ndarray) -> Forecast:
        """The last measurement at every time in ``times``; zero covariance."""
        if self._last is None:
            raise RuntimeError("ConstantForecast.forecast called before any observe()")
        n = np.asarray(times, dtype=float).size
        size = n * self.n_params
        return Forecast(np.tile(self._last, (n, 1)), np.zeros((size, size)))


class KnownFuture:
    """A perfect forecast: the parameters are a known function of time, with zero covariance.

    Not something a real controller has; it makes reference controllers (a
    perfect-information MPC) that show what limits remain when the future is known.
    ``signal(times) -> (n,) or (n, n_params)`` (times in the system's time unit, values
    in the parameters' units) is set with :meth:`set_signal` before a closed loop starts.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import KnownFuture
    >>> future = KnownFuture(1)
    >>> future.set_signal(lambda t: 5500.0 + 100.0 * np.sin(t))
    >>> f = future.forecast(np.array([0.0, np.pi / 2]))
    >>> f.mean.ravel().tolist(), f.uncertain
    ([5500.0, 5600.0], False)
    """

    def __init__(self, n_params: int) -> None:
        self.n_params = check_int("n_params", n_params, minimum=1)
        self._signal = None

    def set_signal(self, signal) -> None:
        """The function of time ``signal(times)`` giving the true parameters."""
        if not callable(signal):
            raise TypeError(f"signal must be callable, got {type(signal).__name__}")
        self._signal = signal

    def reset(self) -> None:
        """Nothing to forget: the future is known."""

    def observe(self, t: float, p: np.ndarray) -> None:
        """Measurements add nothing to a known future."""

    def forecast(self, times: np.ndarray) -> Forecast:
        """The true parameters at ``times``; zero covariance."""
        if self._signal is None:
            raise RuntimeError("KnownFuture.forecast called before set_signal()")
        times = np.asarray(times, dtype=float).ravel()
        mean = np.asarray(self._signal(times), dtype=float).reshape(times.size, self.n_params)
        size = mean.size
        return Forecast(mean, np.zeros((size, size)))
