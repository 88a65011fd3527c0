"""The ``Regressor`` protocol shared by every learned mismatch model.

A regressor maps an input vector (original units) to a Gaussian predictive
distribution of one scalar output (original units): a mean and a variance. It is
fitted once and immutable afterwards; there are no train/eval modes.
"""

from __future__ import annotations

import abc
import os
from typing import TYPE_CHECKING, Any, ClassVar, Self

import casadi as ca
import numpy as np

from bayesmpc.validation import as_finite_array

if TYPE_CHECKING:
    from bayesmpc.learning.settings import ModelSettings


class NotFittedError(RuntimeError):
    """A regressor was used before :meth:`Regressor.fit`."""


GRADIENT_MAPS_KEPT = 4
"""How many input counts' mapped gradient functions a regressor keeps (a plan needs one
per segment length of its stage grid)."""


def symbol_type(fn: ca.Function) -> type:
    """``ca.MX`` if ``fn`` is built from MX (a large GP's form), else ``ca.SX``.

    A caller that wraps ``fn`` in a new function builds it from these symbols, so that an
    MX form stays unexpanded (expanding it to scalars is what a large GP avoids).
    """
    return ca.MX if fn.class_name() == "MXFunction" else ca.SX


def check_training_data(X: Any, y: Any, min_points: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Validate training inputs ``X`` (n, d) and targets ``y`` (n,) with clear errors."""
    X = as_finite_array("X", X, ndim=2)
    y = as_finite_array("y", y, ndim=1)
    if X.shape[0] != y.shape[0]:
        raise ValueError(f"X and y must have the same length, got {X.shape[0]} and {y.shape[0]}")
    if X.shape[0] < min_points:
        raise ValueError(f"need at least {min_points} training points, got {X.shape[0]}")
    return X, y


class Regressor(abc.ABC):
    """Single-output probabilistic regressor.

    Subclasses set ``kind`` (the artifact kind, e.g. ``"gp"``) and implement
    :meth:`_fit`, :meth:`_predict`, :meth:`_casadi_expr`, :meth:`_summary`,
    :meth:`_state` and :meth:`_from_state`. Inputs and outputs are in original units
    (variances in output units squared); standardization is internal.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import ExactGP, Regressor
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> gp: Regressor = ExactGP(n_restarts=0).fit(X, 3.0 * X[:, 0])
    >>> mean, var = gp.predict(np.array([[0.5]]))
    >>> gp.kind, round(float(mean[0]), 2), var.shape
    ('gp', 1.5, (1,))
    """

    kind: ClassVar[str]

    def __init__(self) -> None:
        self._fitted = False
        self._n_features: int | None = None
        self._casadi_cache: dict[bool | str, Any] = {}

    # -- public API -------------------------------------------------------------------
    @classmethod
    def from_settings(cls, settings: ModelSettings, output: int = 0, seed: int = 0) -> Self:
        """An unfitted regressor of output ``output`` (0-based) from its kind's settings object.

        ``settings`` must be the settings class of this kind
        (:func:`~bayesmpc.learning.registry.settings_class`), e.g. ``GPSettings`` for
        :class:`~bayesmpc.learning.gp.ExactGP`; ``TypeError`` otherwise.
        """
        from bayesmpc.learning.registry import settings_class

        expected = settings_class(cls.kind)
        if not isinstance(settings, expected):
            raise TypeError(
                f"settings must be a {expected.__name__} for a {cls.__name__}, "
                f"got {type(settings).__name__}"
            )
        return cls(**settings.for_output(output), seed=seed)

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has been called."""
        return self._fitted

    @property
    def n_features(self) -> int:
        """Number of input features."""
        self._require_fitted()
        assert self._n_features is not None
        return self._n_features

    @property
    @abc.abstractmethod
    def noise_variance(self) -> float:
        """Observation noise variance in original output units squared."""

    def fit(self, X: Any, y: Any) -> Self:
        """Fit on inputs ``X`` of shape (n, d) and targets ``y`` of shape (n,); returns self.

        A regressor is fitted once: calling ``fit`` again raises ``RuntimeError``.
        """
        if self._fitted:
            raise RuntimeError(f"this {type(self).__name__} is already fitted; create a new one")
        X, y = check_training_data(X, y, min_points=self.min_points)
        self._fit(X, y)
        self._n_features = X.shape[1]
        self._fitted = True
        return self

    def predict(self, X: Any, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance, each of shape (n,), for inputs ``X`` of shape (n, d).

        ``include_noise=False`` returns the latent (epistemic) variance; ``True`` adds
        :attr:`noise_variance`.
        """
        self._require_fitted()
        X = as_finite_array("X", X, ndim=2, shape=(None, self.n_features))
        mean, var = self._predict(X)
        if include_noise:
            var = var + self.noise_variance
        return mean, var

    def to_casadi(self, include_noise: bool = False) -> ca.Function:
        """CasADi function ``x (d,1) -> (mean (1,1), var (1,1))`` equal to :meth:`predict`.

        It is built from SX (a GP from ``gp.BATCH_MIN_POINTS`` points on: MX matrix
        operations, see :meth:`to_casadi_mean`), works on SX and MX arguments and is
        differentiable.
        """
        self._require_fitted()
        if include_noise not in self._casadi_cache:
            x = self._casadi_symbol_type().sym("x", self.n_features)
            mean, var = self._casadi_expr(x)
            if include_noise:
                var = var + self.noise_variance
            self._casadi_cache[include_noise] = ca.Function(
                f"{self.kind.replace('-', '_')}_predict", [x], [mean, var], ["x"], ["mean", "var"]
            )
        return self._casadi_cache[include_noise]

    def _casadi_symbol_type(self) -> type:
        """``ca.SX`` or ``ca.MX``: the symbols :meth:`to_casadi` is built from (SX by
        default: fastest to evaluate; a model whose scalar expression is too large to
        build up front takes MX matrix operations, which an SX caller expands)."""
        return ca.SX

    def to_casadi_mean(self) -> ca.Function:
        """CasADi function ``x (d,1) -> mean (1,1)``: the mean of :meth:`to_casadi` alone.

        What an NLP with the learned mean inlined needs. For a GP it costs O(n d) to
        build, where the variance's expression costs O(n²).
        """
        self._require_fitted()
        if "mean" not in self._casadi_cache:
            x = ca.SX.sym("x", self.n_features)
            self._casadi_cache["mean"] = ca.Function(
                f"{self.kind.replace('-', '_')}_mean",
                [x],
                [self._casadi_mean_expr(x)],
                ["x"],
                ["mean"],
            )
        return self._casadi_cache["mean"]

    def _casadi_mean_expr(self, x: ca.SX) -> ca.SX:
        """Symbolic mean; by default that of :meth:`_casadi_expr`."""
        return self._casadi_expr(x)[0]

    def to_casadi_with_gradient(self, include_noise: bool = False) -> ca.Function:
        """CasADi function ``x (d,1) -> (mean, var, grad (d,1))``: :meth:`to_casadi`
        and the gradient of its mean.

        The BNN derives the gradient in closed form alongside its moments, much cheaper
        than CasADi's differentiation of the moments' expression; other models
        differentiate :meth:`to_casadi`.
        """
        self._require_fitted()
        key = f"gradient_{bool(include_noise)}"
        if key not in self._casadi_cache:
            x = ca.SX.sym("x", self.n_features)
            mean, var, grad = self._casadi_expr_with_gradient(x)
            if include_noise:
                var = var + self.noise_variance
            self._casadi_cache[key] = ca.Function(
                f"{self.kind.replace('-', '_')}_predict_gradient",
                [x],
                [mean, var, grad],
                ["x"],
                ["mean", "var", "grad"],
            )
        return self._casadi_cache[key]

    def _casadi_expr_with_gradient(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """Symbolic mean, latent variance and mean gradient (d, 1); by default CasADi's
        derivative of :meth:`_casadi_expr`."""
        mean, var = self._casadi_expr(x)
        return mean, var, ca.jacobian(mean, x).T

    def predict_with_gradient(self, X: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latent mean (n,), its gradient (n, d) and latent variance (n,) at inputs ``X``
        (n, d), original units (gradient: output units per input unit).

        Equal to :meth:`to_casadi` and its Jacobian row by row, evaluated in one batch: the
        MPC evaluates the learned terms along its whole plan with it at every step
        (:class:`~bayesmpc.HybridModel`'s ``mismatch_batch``) when :attr:`fast_batch`.
        The exact and sparse GPs compute it with NumPy (matrix products), much faster
        than their scalar CasADi expression for hundreds of points; other models get
        the mapped CasADi expression and its Jacobian.

        Example
        -------
        >>> import numpy as np
        >>> from bayesmpc import ExactGP
        >>> X = np.linspace(0.0, 1.0, 20)[:, None]
        >>> gp = ExactGP(n_restarts=0).fit(X, 3.0 * X[:, 0])
        >>> mean, grad, var = gp.predict_with_gradient(np.array([[0.5]]))
        >>> round(float(mean[0]), 2), round(float(grad[0, 0]), 1), var.shape
        (1.5, 3.0, (1,))
        """
        self._require_fitted()
        X = as_finite_array("X", X, ndim=2, shape=(None, self.n_features))
        return self._predict_with_gradient(X)

    def _predict_with_gradient(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Generic :meth:`predict_with_gradient`: :meth:`to_casadi_with_gradient`, mapped
        (the maps of the last ``GRADIENT_MAPS_KEPT`` input counts are kept)."""
        maps = self._casadi_cache.setdefault("gradient_maps", {})
        n = X.shape[0]
        if n not in maps:
            if len(maps) >= GRADIENT_MAPS_KEPT:
                del maps[next(iter(maps))]  # the oldest
            maps[n] = self.to_casadi_with_gradient().map(n)
        mean, var, grad = maps[n](X.T)
        return np.array(mean).ravel(), np.array(grad).T, np.array(var).ravel()

    def summary(self) -> dict[str, Any]:
        """JSON-ready description of the fitted model (hyperparameters, sizes)."""
        self._require_fitted()
        return {"kind": self.kind, "n_features": self.n_features, **self._summary()}

    def save(self, path: str | os.PathLike, describes: dict[str, Any] | None = None) -> None:
        """Save to ``<path>.json`` + ``<path>.npz`` (safe, versioned; no pickle).

        ``describes`` (e.g. ``{"output": "X", "features": [...], "label": "d_X"}``) is
        recorded in the header and checked by :meth:`load`'s ``expect``.
        """
        from bayesmpc.io import save_artifact

        self._require_fitted()
        meta, arrays = self._state()
        save_artifact(
            path,
            self.kind,
            {"n_features": self.n_features, **meta},
            arrays,
            describes={"kind": self.kind, **(describes or {})},
        )

    @classmethod
    def load(cls, path: str | os.PathLike, expect: dict[str, Any] | None = None) -> Self:
        """Load a model written by :meth:`save`; raises ``ArtifactError`` on a bad file.

        ``expect`` items must equal what the file says it describes (format 2 files).
        """
        from bayesmpc.io import ArtifactError, load_artifact

        meta, arrays = load_artifact(path, cls.kind, expect=expect)
        try:
            obj = cls._from_state(meta, arrays)
            obj._n_features = int(meta["n_features"])
        except (KeyError, ValueError, TypeError, IndexError, AttributeError) as exc:
            raise ArtifactError(f"{path}: inconsistent {cls.kind} model file: {exc}") from exc
        obj._fitted = True
        return obj

    # -- to implement -----------------------------------------------------------------
    min_points: ClassVar[int] = 2

    @property
    def fast_batch(self) -> bool:
        """Whether :meth:`predict_with_gradient` (matrix products for the GPs) is faster
        along an MPC plan than the compiled per-stage CasADi expression."""
        return False

    @abc.abstractmethod
    def _fit(self, X: np.ndarray, y: np.ndarray) -> None:
        """Fit on validated inputs (n, d) and targets (n,) in original units."""

    @abc.abstractmethod
    def _predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and latent variance in original units."""

    @abc.abstractmethod
    def _casadi_expr(self, x: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Symbolic mean and latent variance for a (d,1) SX input in original units."""

    @abc.abstractmethod
    def _summary(self) -> dict[str, Any]:
        """JSON-ready hyperparameters and sizes, merged into :meth:`summary`."""

    @abc.abstractmethod
    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(JSON metadata, arrays) that fully describe the fitted model."""

    @classmethod
    @abc.abstractmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        """The fitted model that :meth:`_state` described."""

    def _require_fitted(self) -> None:
        if not self._fitted:
            raise NotFittedError(f"this {type(self).__name__} is not fitted; call fit(X, y) first")
