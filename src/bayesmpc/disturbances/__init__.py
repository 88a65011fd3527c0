"""Exogenous inputs whose future over the horizon is Gaussian given their measured past.

A :class:`~bayesmpc.disturbances.base.DisturbanceModel` observes the measured value of
the model parameters ``p`` (for example an influent concentration or a wind force) at
every control step and forecasts them over the horizon as a Gaussian: a mean that
enters the prediction, and a covariance, correlated over the stages, that enters the
uncertainty propagation through ``∂f/∂p``.

- :class:`~bayesmpc.disturbances.base.ConstantForecast`: the current value held over
  the horizon, no uncertainty (what a certainty-equivalent MPC assumes).
- :class:`~bayesmpc.disturbances.gp_forecast.GaussianProcessForecast`: a Gaussian
  process in time conditioned on a window of the measured history.
- :class:`~bayesmpc.disturbances.base.KnownFuture`: the true future (for reference
  controllers that show what remains when the future is known).
"""

from bayesmpc.disturbances.base import ConstantForecast, DisturbanceModel, Forecast, KnownFuture
from bayesmpc.disturbances.gp_forecast import GaussianProcessForecast, TimeKernel

__all__ = [
    "ConstantForecast",
    "DisturbanceModel",
    "Forecast",
    "GaussianProcessForecast",
    "KnownFuture",
    "TimeKernel",
]
