"""One settings object per model kind: what a regressor is built from, and what a file records.

:class:`GPSettings` (exact GP), :class:`SparseGPSettings` (VFE sparse GP) and
:class:`PBPSettings` (PBP Bayesian neural network) are frozen, validated, documented
:class:`~bayesmpc.settings.Settings` that round-trip to TOML and JSON. Their defaults are
the regressors' own defaults. One object describes the model of every output of a
vector-valued mismatch: a per-output setting (the GP noise variance, the BNN noise
prior) holds one value that serves every output, or one value per output.
:meth:`ModelSettings.for_output` gives the keyword arguments of one output's regressor;
``Regressor.from_settings`` and :func:`bayesmpc.learning.registry.build_regressor` build
it (the seed is passed separately, so that one seed can serve several models).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Self

from bayesmpc.learning.pbp import check_gamma_shape, check_hidden
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import (
    check_bool,
    check_bounds,
    check_int,
    check_nonnegative,
    check_positive,
)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


@dataclass(frozen=True)
class ModelSettings(Settings):
    """Base of the per-model settings: per-output values and the regressor's arguments.

    A subclass lists in ``per_output`` the fields that hold one value for every output
    or one value per output, and maps its fields to the regressor's keyword arguments
    in :meth:`for_output`. Units are those of the fields (see each subclass).

    Example
    -------
    >>> from bayesmpc import GPSettings, ModelSettings
    >>> s = GPSettings(noise_variance=(0.1, 0.01))
    >>> isinstance(s, ModelSettings), s.pick("noise_variance", 1)
    (True, 0.01)
    >>> s.for_output(0)["noise_variance"]
    0.1
    >>> s.check_outputs(3)
    Traceback (most recent call last):
    ...
    ValueError: noise_variance has 2 entries, but there are 3 outputs; give one entry per output, or one for all
    """

    per_output: ClassVar[tuple[str, ...]] = ()
    """Fields that hold one value for every output, or one value per output."""

    @staticmethod
    def _is_single(value: Any) -> bool:
        """Whether ``value`` of a per-output field is one entry (it serves every output)."""
        return False

    @classmethod
    def _entries(cls, value: Any) -> Any:
        """A per-output value as a sequence of entries (one entry wrapped)."""
        return [value] if cls._is_single(value) else value

    def __post_init__(self) -> None:
        for name in self.per_output:
            value = self._entries(getattr(self, name))
            if isinstance(value, list | tuple):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            object.__setattr__(self, name, value)
        super().__post_init__()

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None = None, where: str = "") -> Self:
        """As ``Settings.from_dict``; a per-output field may also be one entry."""
        if isinstance(data, dict):
            data = {k: cls._entries(v) if k in cls.per_output else v for k, v in data.items()}
        return super().from_dict(data, where)

    def pick(self, name: str, output: int) -> Any:
        """The value of per-output field ``name`` for output ``output`` (0-based)."""
        values = getattr(self, name)
        check_int("output", output)
        if len(values) == 1:
            return values[0]
        if output >= len(values):
            raise ValueError(
                f"{name} has {len(values)} entries (one per output), but output {output} "
                "was asked for; give one entry per output, or one for all"
            )
        return values[output]

    def check_outputs(self, n_outputs: int) -> None:
        """Raise ``ValueError`` unless every per-output field fits ``n_outputs`` outputs."""
        for name in self.per_output:
            n = len(getattr(self, name))
            if n > 1 and n != n_outputs:
                raise ValueError(
                    f"{name} has {n} entries, but there are {n_outputs} outputs; give one "
                    "entry per output, or one for all"
                )

    def for_output(self, output: int = 0) -> dict[str, Any]:
        """Keyword arguments of the regressor of output ``output`` (all but ``seed``)."""
        raise NotImplementedError


@dataclass(frozen=True)
class _GPCommonSettings(ModelSettings):
    """The settings both GP kinds share (standardized units: the labels have variance 1)."""

    per_output: ClassVar[tuple[str, ...]] = ("noise_variance",)

    noise_variance: tuple[float, ...] = setting(
        (),
        "fixed noise variance, standardized label units squared: [] learns it, one value "
        "serves every output, or one value per output",
    )
    n_restarts: int = setting(
        3, "hyperparameter optimizer restarts in addition to the first start (seeded draws)"
    )
    max_iter: int = setting(500, "L-BFGS-B iterations per start")
    lengthscale_bounds: tuple[float, float] = setting(
        (1e-2, 1e2), "optimizer box of the lengthscales, standardized feature units"
    )
    signal_variance_bounds: tuple[float, float] = setting(
        (1e-3, 1e4), "optimizer box of the signal variance, standardized label units squared"
    )
    noise_variance_bounds: tuple[float, float] = setting(
        (1e-6, 10.0),
        "optimizer box of a learned noise variance, standardized label units squared",
    )

    @staticmethod
    def _is_single(value: Any) -> bool:
        return _is_number(value)

    def validate(self) -> None:
        for i, value in enumerate(self.noise_variance):
            check_positive(f"noise_variance[{i}]", value)
        check_int("n_restarts", self.n_restarts, minimum=0)
        check_int("max_iter", self.max_iter, minimum=1)
        for name in ("lengthscale_bounds", "signal_variance_bounds", "noise_variance_bounds"):
            check_bounds(name, getattr(self, name))

    def for_output(self, output: int = 0) -> dict[str, Any]:
        return {
            "noise_variance": self.pick("noise_variance", output) if self.noise_variance else None,
            "n_restarts": self.n_restarts,
            "max_iter": self.max_iter,
            "lengthscale_bounds": self.lengthscale_bounds,
            "signal_variance_bounds": self.signal_variance_bounds,
            "noise_variance_bounds": self.noise_variance_bounds,
        }


@dataclass(frozen=True)
class GPSettings(_GPCommonSettings):
    """Settings of an exact GP (:class:`~bayesmpc.learning.gp.ExactGP`), one for every output.

    Units are standardized (features and labels scaled to mean 0 and variance 1 on the
    training data). ``noise_variance`` is ``()`` to learn the noise, one number for
    every output, or one per output.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import ExactGP, GPSettings
    >>> settings = GPSettings(noise_variance=(0.1, 0.01), n_restarts=0)
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> gp = ExactGP.from_settings(settings, output=1).fit(X, np.sin(2 * np.pi * X[:, 0]))
    >>> gp.noise_variance_standardized
    0.01
    >>> GPSettings(n_restarts=-1)
    Traceback (most recent call last):
    ...
    ValueError: n_restarts must be >= 0, got -1
    """

    subset_threshold: float = setting(
        0.0,
        "distance threshold of the training subset (distance_subset), standardized "
        "features; 0 fits on every training point",
    )

    def validate(self) -> None:
        super().validate()
        check_nonnegative("subset_threshold", self.subset_threshold)

    def for_output(self, output: int = 0) -> dict[str, Any]:
        return {
            **super().for_output(output),
            "subset_threshold": self.subset_threshold or None,
        }


@dataclass(frozen=True)
class SparseGPSettings(_GPCommonSettings):
    """Settings of a sparse VFE GP (:class:`~bayesmpc.learning.sparse_gp.SparseGP`).

    The fields of :class:`GPSettings` but the subset (a sparse GP uses every training
    point), plus the inducing inputs. Units are standardized.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import SparseGP, SparseGPSettings
    >>> settings = SparseGPSettings(n_inducing=8, n_restarts=0, max_iter=100)
    >>> X = np.linspace(0.0, 1.0, 40)[:, None]
    >>> sgp = SparseGP.from_settings(settings).fit(X, np.sin(2 * np.pi * X[:, 0]))
    >>> sgp.inducing_inputs.shape
    (8, 1)
    """

    n_inducing: int = setting(
        50, "inducing inputs m (k-means initialized; all training inputs if m >= n)"
    )
    optimize_inducing: bool = setting(
        True, "optimize the inducing inputs jointly with the hyperparameters"
    )

    def validate(self) -> None:
        super().validate()
        check_int("n_inducing", self.n_inducing, minimum=1)
        check_bool("optimize_inducing", self.optimize_inducing)

    def for_output(self, output: int = 0) -> dict[str, Any]:
        return {
            **super().for_output(output),
            "n_inducing": self.n_inducing,
            "optimize_inducing": self.optimize_inducing,
        }


@dataclass(frozen=True)
class PBPSettings(ModelSettings):
    """Settings of a PBP Bayesian neural network (:class:`~bayesmpc.learning.pbp.PBPNetwork`).

    Priors are Gamma (shape, rate) hyperpriors on precisions, in standardized units;
    ``noise_prior`` is one pair for every output, or one pair per output.

    Example
    -------
    >>> from bayesmpc import PBPNetwork, PBPSettings
    >>> settings = PBPSettings(n_epochs=10, noise_prior=((40.0, 40.0), (6.0, 6.0)))
    >>> bnn = PBPNetwork.from_settings(settings, output=0, seed=3)
    >>> bnn.prior_noise_shape, bnn.n_epochs, bnn.seed, bnn.jit
    (40.0, 10, 3, False)
    >>> PBPSettings.from_dict({"noise_prior": [[1.0, 1.0]]})
    Traceback (most recent call last):
    ...
    bayesmpc.errors.ConfigError: PBPSettings: noise_prior[0] (shape) must be > 1 (the prior variance b/(a-1) must be finite), got 1.0
    """

    per_output: ClassVar[tuple[str, ...]] = ("noise_prior",)

    hidden: tuple[int, ...] = setting((50,), "widths of the hidden ReLU layers")
    n_epochs: int = setting(
        40, "PBP epochs: ADF passes over the data, each followed by an EP prior sweep"
    )
    weight_prior: tuple[float, float] = setting(
        (6.0, 6.0), "Gamma (shape, rate) hyperprior on the precision of the weight prior"
    )
    noise_prior: tuple[tuple[float, float], ...] = setting(
        ((6.0, 6.0),),
        "Gamma (shape, rate) hyperprior on the noise precision, standardized units: one "
        "pair for every output, or one pair per output",
    )
    jit: bool = setting(
        False,
        "compile PBP's training update to C (seconds per architecture, then about 5x "
        "faster; identical results); recorded in the model file",
    )

    @staticmethod
    def _is_single(value: Any) -> bool:
        return isinstance(value, list | tuple) and len(value) == 2 and all(map(_is_number, value))

    def validate(self) -> None:
        check_hidden(self.hidden)
        check_int("n_epochs", self.n_epochs, minimum=1)
        check_bool("jit", self.jit)
        if not self.noise_prior:
            raise ValueError("noise_prior must hold at least one (shape, rate) pair")
        pairs = [("weight_prior", self.weight_prior)]
        pairs += [(f"noise_prior[{i}]", p) for i, p in enumerate(self.noise_prior)]
        for name, pair in pairs:
            if not isinstance(pair, tuple) or len(pair) != 2:
                raise ValueError(f"{name} must be a (shape, rate) pair, got {pair!r}")
            check_gamma_shape(f"{name} (shape)", pair[0])
            check_positive(f"{name} (rate)", pair[1])

    def for_output(self, output: int = 0) -> dict[str, Any]:
        shape, rate = self.pick("noise_prior", output)
        return {
            "hidden": self.hidden,
            "n_epochs": self.n_epochs,
            "prior_weight_shape": self.weight_prior[0],
            "prior_weight_rate": self.weight_prior[1],
            "prior_noise_shape": shape,
            "prior_noise_rate": rate,
            "jit": self.jit,
        }
