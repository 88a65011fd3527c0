"""Data support: where a learned mismatch model has seen training inputs, and caution elsewhere.

A regressor's own predictive variance says how uncertain it is *given its model
class*. A GP's variance grows away from its data; a PBP network's hardly does, so it
can be confidently wrong at an operating point it never visited. :class:`DataSupport`
measures the distance of an input to the training inputs, independently of the
regressor, and inflates the predictive variance there. It wraps any mismatch function
``z -> (mean, var)`` (e.g. :meth:`IndependentOutputs.to_casadi`) as a CasADi function,
so the stochastic MPC's covariance propagation, and therefore its back-offs, see it.

Closed form
-----------
With the training inputs standardized (training mean and standard deviation per
feature), reduced to the centres ``c_1 .. c_m`` by :func:`distance_subset` with
threshold ``resolution`` (every training input lies within ``resolution`` of a
centre), and ``r_i(z) = |z - c_i|²`` in standardized units:

* smooth squared distance (log-mean-exp soft-min with temperature ``τ``)::

      d²(z) = -τ log( (1/m) Σ_i exp(-r_i(z) / τ) )

  It is smooth, and ``min_i r_i ≤ d² ≤ min_i r_i + τ log m``: it never reports an
  input closer to the data than the nearest centre (so the caution it gives is never
  below that of the hard minimum), and it exceeds the hard minimum by at most
  ``τ log m``. The temperature is chosen as ``τ = 2 ℓ² ε / log m`` with
  ``ε = at_data`` so that the deficit *at* a centre is at most ``1 - exp(-ε) ≈ ε``.
* support deficit, 0 on the data and 1 far from it::

      δ(z) = 1 - exp(-d²(z) / (2 ℓ²))

* cautious variance, per output ``j``::

      var'_j(z) = var_j(z) + c_j δ(z)

  with ``c_j`` the variance of output ``j``'s training labels (original units):
  far from the data the model is taken to know no more about the mismatch than its
  spread over the training set, which is the prior variance a GP on the same
  (standardized) labels would revert to. The mean is unchanged.

The term is added rather than taken as a maximum, so it stays smooth and never
lowers the model's own variance; for a GP far from its data this counts the prior
variance twice (at most doubling it), which errs on the cautious side.

Persistence: :meth:`DataSupport.save` writes ``<path>.json`` + ``<path>.npz`` (no
pickle); :func:`support_from_training` builds one from training inputs and labels.
"""

from __future__ import annotations

import math
import os
from typing import Any, Self

import casadi as ca
import numpy as np

from bayesmpc.learning.scaling import Standardizer
from bayesmpc.learning.subset import distance_subset
from bayesmpc.validation import as_finite_array, check_positive

KIND = "data-support"
#: Default length scale ℓ of the deficit, standardized feature units.
DEFAULT_LENGTHSCALE = 0.05
#: Default deficit bound at a centre (ε), sets the soft-min temperature.
DEFAULT_AT_DATA = 0.05
#: Default centre resolution, as a fraction of ℓ.
DEFAULT_RESOLUTION_FRACTION = 0.5


class DataSupport:
    """Distance-to-training-inputs measure and variance inflation (see the module doc).

    ``centers`` (m, d) are standardized with ``scaler``; ``inflation`` (n_out,) is
    ``c_j`` in original output units squared; ``lengthscale`` is ℓ and
    ``temperature`` τ, both in standardized feature units (τ in units squared).
    """

    def __init__(
        self,
        centers: Any,
        scaler: Standardizer,
        inflation: Any,
        lengthscale: float = DEFAULT_LENGTHSCALE,
        temperature: float | None = None,
        at_data: float = DEFAULT_AT_DATA,
        resolution: float | None = None,
    ) -> None:
        self.centers = as_finite_array("centers", centers, ndim=2)
        if self.centers.shape[0] < 1:
            raise ValueError("DataSupport needs at least one centre")
        if self.centers.shape[1] != np.asarray(scaler.mean).size:
            raise ValueError("centers and scaler have different numbers of features")
        self.scaler = scaler
        self.inflation = np.atleast_1d(as_finite_array("inflation", inflation))
        if self.inflation.ndim != 1 or np.any(self.inflation < 0):
            raise ValueError(f"inflation must be variances >= 0, got {self.inflation}")
        self.lengthscale = check_positive("lengthscale", lengthscale)
        self.at_data = check_positive("at_data", at_data)
        m = self.centers.shape[0]
        if temperature is None:
            temperature = 2.0 * self.lengthscale**2 * self.at_data / max(math.log(m), 1.0)
        self.temperature = check_positive("temperature", temperature)
        self.resolution = resolution
        self._casadi: ca.Function | None = None

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_inputs(
        cls,
        X: Any,
        inflation: Any,
        lengthscale: float = DEFAULT_LENGTHSCALE,
        resolution: float | None = None,
        at_data: float = DEFAULT_AT_DATA,
        scaler: Standardizer | None = None,
    ) -> Self:
        """From training inputs ``X`` (n, d), original units; ``scaler`` default: fitted on X.

        ``resolution`` (default ``ℓ/2``) is the :func:`distance_subset` threshold that
        thins ``X`` to the centres, in standardized units.
        """
        X = as_finite_array("X", X, ndim=2)
        scaler = scaler or Standardizer.fit(X, "X")
        lengthscale = check_positive("lengthscale", lengthscale)
        if resolution is None:
            resolution = DEFAULT_RESOLUTION_FRACTION * lengthscale
        Z = scaler.transform(X)
        centers = Z[distance_subset(Z, check_positive("resolution", resolution))]
        return cls(centers, scaler, inflation, lengthscale, at_data=at_data, resolution=resolution)

    @property
    def n_centers(self) -> int:
        """Number of centres ``m``."""
        return int(self.centers.shape[0])

    @property
    def n_features(self) -> int:
        """Number of input features."""
        return int(self.centers.shape[1])

    @property
    def n_outputs(self) -> int:
        """Number of outputs whose variance is inflated."""
        return int(self.inflation.size)

    # -- numeric ------------------------------------------------------------------------
    def distance2(self, X: Any) -> np.ndarray:
        """Smooth squared distance ``d²`` (n,), standardized units, for inputs (n, d)."""
        Z = self.scaler.transform(as_finite_array("X", X, ndim=2, shape=(None, self.n_features)))
        out = np.empty(Z.shape[0])
        tau, m = self.temperature, self.n_centers
        for start in range(0, Z.shape[0], 1024):
            z = Z[start : start + 1024]
            r = ((z[:, None, :] - self.centers[None, :, :]) ** 2).sum(axis=2)
            rmin = r.min(axis=1)
            s = np.exp(-(r - rmin[:, None]) / tau).sum(axis=1) / m
            out[start : start + 1024] = rmin - tau * np.log(s)
        return out

    def deficit(self, X: Any) -> np.ndarray:
        """Support deficit ``δ`` (n,) in [0, 1): 0 on the data, 1 far from it."""
        return -np.expm1(-self.distance2(X) / (2.0 * self.lengthscale**2))

    def inflate(self, var: Any, X: Any) -> np.ndarray:
        """``var`` (n, n_out) plus ``c δ``."""
        return np.asarray(var, dtype=float) + self.deficit(X)[:, None] * self.inflation[None, :]

    # -- symbolic -----------------------------------------------------------------------
    def deficit_sym(self, x: ca.SX | ca.MX) -> ca.SX | ca.MX:
        """Symbolic ``δ`` of a (d, 1) input in original units (equal to :meth:`deficit`)."""
        z = self.scaler.transform_sym(x)
        C = ca.DM(self.centers)
        diff = ca.repmat(z.T, self.n_centers, 1) - C
        r = ca.sum2(diff * diff)
        rmin = ca.mmin(r)
        tau = self.temperature
        s = ca.sum1(ca.exp(-(r - rmin) / tau)) / self.n_centers
        d2 = rmin - tau * ca.log(s)
        return 1.0 - ca.exp(-d2 / (2.0 * self.lengthscale**2))

    def function(self) -> ca.Function:
        """CasADi function ``x (d,1) -> deficit (1,1)`` (built once)."""
        if self._casadi is None:
            x = ca.SX.sym("x", self.n_features)
            self._casadi = ca.Function("support_deficit", [x], [self.deficit_sym(x)], ["x"], ["d"])
        return self._casadi

    def wrap(self, mismatch: ca.Function) -> ca.Function:
        """``z -> (mean, var + c δ(z))`` around a mismatch function ``z -> (mean, var)``."""
        nz, nd = mismatch.size1_in(0), mismatch.size1_out(0)
        if nz != self.n_features or nd != self.n_outputs:
            raise ValueError(
                f"mismatch maps {nz} features to {nd} outputs; this support has "
                f"{self.n_features} features and {self.n_outputs} outputs"
            )
        z = ca.SX.sym("z", nz)
        mean, var = mismatch(z)
        var = var + ca.DM(self.inflation) * self.function()(z)
        return ca.Function("cautious_mismatch", [z], [mean, var], ["x"], ["mean", "var"])

    # -- persistence --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (no arrays)."""
        return {
            "n_centers": self.n_centers,
            "lengthscale": self.lengthscale,
            "temperature": self.temperature,
            "at_data": self.at_data,
            "resolution": self.resolution,
            "inflation": self.inflation.tolist(),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write ``<path>.json`` + ``<path>.npz``."""
        from bayesmpc.io import save_artifact

        meta = self.to_dict()
        save_artifact(
            path,
            KIND,
            meta,
            {"centers": self.centers, "inflation": self.inflation, **self.scaler.to_arrays("x")},
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> Self:
        """Read a file written by :meth:`save`."""
        from bayesmpc.io import ArtifactError, load_artifact

        meta, arrays = load_artifact(path, KIND)
        try:
            return cls(
                arrays["centers"],
                Standardizer.from_arrays(arrays, "x"),
                arrays["inflation"],
                lengthscale=float(meta["lengthscale"]),
                temperature=float(meta["temperature"]),
                at_data=float(meta["at_data"]),
                resolution=meta.get("resolution"),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise ArtifactError(f"{path}: inconsistent data-support file: {exc}") from exc


def support_from_training(
    X: Any, Y: Any, lengthscale: float = DEFAULT_LENGTHSCALE, **kwargs: Any
) -> DataSupport:
    """Support of training inputs ``X`` (n, d) with ``c_j = Var(Y[:, j])`` (original units).

    The :class:`~bayesmpc.learning.support.DataSupport` of ``X`` whose inflation of
    output ``j`` is the variance of its targets ``Y[:, j]`` (units squared): far from
    the data a model's variance is at least the targets' spread. ``lengthscale`` ℓ is
    in standardized input units; ``kwargs`` (``resolution``, ``at_data``, ``scaler``)
    go to ``DataSupport.from_inputs``.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import support_from_training
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(0.0, 1.0, size=(50, 2))  # training inputs (n, d)
    >>> Y = 0.1 * rng.standard_normal((50, 1))  # targets (n, 1), e.g. in m
    >>> support = support_from_training(X, Y)
    >>> support.deficit([X[0], [10.0, 10.0]]).round(2).tolist()  # on the data, far away
    [0.05, 1.0]
    >>> bool(np.isclose(support.inflation[0], Y.var()))  # in m²
    True
    """
    Y = as_finite_array("Y", Y, ndim=2)
    return DataSupport.from_inputs(X, Y.var(axis=0), lengthscale=lengthscale, **kwargs)
