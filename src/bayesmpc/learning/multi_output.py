"""Several independent single-output regressors acting as one vector-valued model."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bayesmpc.io import ArtifactError, read_json, write_json
from bayesmpc.learning.base import Regressor, symbol_type
from bayesmpc.learning.registry import regressor_class
from bayesmpc.learning.support import DataSupport
from bayesmpc.validation import as_finite_array

MANIFEST_VERSION = 2


class IndependentOutputs:
    """One fitted :class:`~bayesmpc.learning.base.Regressor` per output, same inputs.

    ``predict`` returns arrays of shape (n, n_outputs); ``to_casadi`` maps a (d,1)
    input to a (n_outputs,1) mean and a (n_outputs,1) latent variance. Means are in
    each output's units, variances in those units squared.

    Attributes
    ----------
    support : ~bayesmpc.learning.support.DataSupport or None
        The data support of the training inputs, if given; it is saved as
        ``support.json`` + ``support.npz`` next to the models and used by
        :meth:`to_casadi` only when asked (``caution=True``).

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import ExactGP, IndependentOutputs
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> fit = lambda y: ExactGP(n_restarts=0).fit(X, y)
    >>> model = IndependentOutputs([fit(X[:, 0] ** 2), fit(-X[:, 0])], ["a", "b"])
    >>> mean, var = model.predict(np.array([[0.5]]))
    >>> mean.round(3).tolist(), var.shape
    ([[0.25, -0.5]], (1, 2))
    >>> mean_fn = model.to_casadi()  # CasADi: x (1,1) -> mean (2,1), var (2,1)
    >>> np.array(mean_fn(0.5)[0]).round(3).ravel().tolist()
    [0.25, -0.5]
    """

    def __init__(
        self,
        models: Sequence[Regressor],
        output_names: Sequence[str],
        support: DataSupport | None = None,
        feature_names: Sequence[str] | None = None,
        label_names: Sequence[str | None] | None = None,
    ) -> None:
        if len(models) != len(output_names) or not models:
            raise ValueError(
                f"models and output_names must be non-empty and of equal length, got "
                f"{len(models)} and {len(output_names)}"
            )
        for m in models:
            if not m.is_fitted:
                raise ValueError("every model in IndependentOutputs must be fitted")
        dims = {m.n_features for m in models}
        if len(dims) != 1:
            raise ValueError(f"all output models must take the same inputs, got sizes {dims}")
        self.models = tuple(models)
        self.output_names = tuple(output_names)
        n = self.models[0].n_features
        self.feature_names = tuple(feature_names or (f"x{i}" for i in range(n)))
        if len(self.feature_names) != n:
            raise ValueError(f"{len(self.feature_names)} feature names for {n} features")
        self.label_names = tuple(label_names or (None,) * len(self.models))
        if len(self.label_names) != len(self.models):
            raise ValueError(f"{len(self.label_names)} label names for {len(self.models)} outputs")
        if support is not None and (
            support.n_features != self.n_features or support.n_outputs != len(self.models)
        ):
            raise ValueError("support must have the models' inputs and outputs")
        self.support = support
        self._casadi: dict[tuple[Any, ...], ca.Function] = {}

    @property
    def n_features(self) -> int:
        """Number of inputs."""
        return self.models[0].n_features

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return len(self.models)

    @property
    def kind(self) -> str:
        """The common kind of the output models (``"mixed"`` if they differ)."""
        kinds = {m.kind for m in self.models}
        return kinds.pop() if len(kinds) == 1 else "mixed"

    @property
    def noise_variance(self) -> np.ndarray:
        """Noise variance per output, original units squared."""
        return np.array([m.noise_variance for m in self.models])

    def predict(self, X: Any, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance, each (n, n_outputs)."""
        X = as_finite_array("X", X, ndim=2, shape=(None, self.n_features))
        preds = [m.predict(X, include_noise=include_noise) for m in self.models]
        return np.column_stack([p[0] for p in preds]), np.column_stack([p[1] for p in preds])

    def to_casadi(self, include_noise: bool = False, caution: bool = False) -> ca.Function:
        """CasADi function ``x -> (mean, var)``, both (n_outputs, 1).

        ``caution=True`` adds the data-support inflation ``c δ(x)`` of :attr:`support`
        to the variance (``ValueError`` if there is none).
        """
        key = (bool(include_noise), bool(caution))
        if key not in self._casadi:
            if caution:
                if self.support is None:
                    raise ValueError(
                        "caution needs the model's data support (support.json); "
                        "run `bayesmpc train` or `bayesmpc evaluate` to write it"
                    )
                self._casadi[key] = self.support.wrap(self.to_casadi(include_noise))
                return self._casadi[key]
            fns = [m.to_casadi(include_noise) for m in self.models]
            mx = any(symbol_type(fn) is ca.MX for fn in fns)
            x = (ca.MX if mx else ca.SX).sym("x", self.n_features)
            outs = [fn(x) for fn in fns]
            self._casadi[key] = ca.Function(
                "mismatch",
                [x],
                [ca.vertcat(*[o[0] for o in outs]), ca.vertcat(*[o[1] for o in outs])],
                ["x"],
                ["mean", "var"],
            )
        return self._casadi[key]

    def to_casadi_mean(self) -> ca.Function:
        """CasADi function ``x -> mean`` (n_outputs, 1): the mean of :meth:`to_casadi`
        alone, from each output's :meth:`~bayesmpc.Regressor.to_casadi_mean` (for a GP
        O(n) to build where the variance is O(n²)). This is
        :class:`~bayesmpc.HybridModel`'s ``mismatch_mean``."""
        key = ("mean",)
        if key not in self._casadi:
            x = ca.SX.sym("x", self.n_features)
            mean = ca.vertcat(*[m.to_casadi_mean()(x) for m in self.models])
            self._casadi[key] = ca.Function("mismatch_mean", [x], [mean], ["x"], ["mean"])
        return self._casadi[key]

    def to_casadi_with_gradient(
        self, include_noise: bool = False, caution: bool = False
    ) -> ca.Function:
        """CasADi function ``x -> (mean, var, jac)``: :meth:`to_casadi` (same options)
        and the Jacobian (n_outputs × n_features) of its mean, from each output's
        :meth:`~bayesmpc.Regressor.to_casadi_with_gradient` (the data-support inflation
        changes the variance only). This is :class:`~bayesmpc.HybridModel`'s
        ``mismatch_gradient``."""
        key = ("gradient", bool(include_noise), bool(caution))
        if key not in self._casadi:
            x = ca.SX.sym("x", self.n_features)
            outs = [m.to_casadi_with_gradient(include_noise)(x) for m in self.models]
            var = ca.vertcat(*[o[1] for o in outs])
            if caution:
                var = self.to_casadi(include_noise, caution=True)(x)[1]
            self._casadi[key] = ca.Function(
                "mismatch_gradient",
                [x],
                [ca.vertcat(*[o[0] for o in outs]), var, ca.horzcat(*[o[2] for o in outs]).T],
                ["x"],
                ["mean", "var", "jac"],
            )
        return self._casadi[key]

    @property
    def fast_batch(self) -> bool:
        """Whether every output's model has a fast batched form
        (:attr:`~bayesmpc.Regressor.fast_batch`): then pass :meth:`batch_terms` as a
        :class:`~bayesmpc.HybridModel`'s ``mismatch_batch``."""
        return all(m.fast_batch for m in self.models)

    def batch_terms(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latent means, their Jacobian and latent variances at the N columns of ``Z``.

        ``Z`` is (n_features, N) in original units; returns the means (n_outputs, N), the
        Jacobians (n_outputs·n_features, N: column k is the column-major
        (n_outputs × n_features) Jacobian at ``Z[:, k]``) and the latent variances
        (n_outputs, N), from each output's
        :meth:`~bayesmpc.Regressor.predict_with_gradient`. No data-support inflation.
        ``ValueError`` if ``Z`` is not (n_features, N).
        This is the form :class:`~bayesmpc.HybridModel`'s ``mismatch_batch`` takes.
        """
        Z = np.asarray(Z, dtype=float)
        if Z.ndim != 2 or Z.shape[0] != self.n_features:
            raise ValueError(f"Z must have shape ({self.n_features}, N), got {Z.shape}")
        # not checked for finiteness: like the SX terms, a non-finite plan gives non-finite
        # terms, and the solver then fails the step (the MPC falls back) instead of raising
        X = Z.T
        parts = [m._predict_with_gradient(X) for m in self.models]
        means = np.vstack([part[0] for part in parts])
        jac = np.vstack([part[1][:, j] for j in range(X.shape[1]) for part in parts])
        return means, jac, np.vstack([part[2] for part in parts])

    def save(self, directory: str | os.PathLike) -> None:
        """Write one artifact per output plus ``model.json`` (the manifest) into ``directory``.

        The manifest records the kind, the feature names and, per output, its name,
        label, file and the SHA-256 of the file's header; each output's header records
        the same description and the hash of its arrays. :meth:`load` checks them all.
        """
        from bayesmpc.io import sha256_file

        directory = Path(directory)
        if directory.exists() and not directory.is_dir():
            raise NotADirectoryError(f"model directory {directory} exists and is not a directory")
        directory.mkdir(parents=True, exist_ok=True)
        entries = []
        for name, label, model in zip(
            self.output_names, self.label_names, self.models, strict=True
        ):
            file = f"output_{name}"
            model.save(
                directory / file,
                describes={"output": name, "features": list(self.feature_names), "label": label},
            )
            entries.append(
                {
                    "name": name,
                    "kind": model.kind,
                    "label": label,
                    "file": file,
                    "sha256": sha256_file(directory / f"{file}.json"),
                }
            )
        if self.support is not None:
            self.support.save(directory / "support")
        write_json(
            directory / "model.json",
            {
                "manifest_version": MANIFEST_VERSION,
                "kind": self.kind,
                "features": list(self.feature_names),
                "outputs": entries,
            },
        )

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        kind: str | None = None,
        features: Sequence[str] | None = None,
    ) -> IndependentOutputs:
        """Load a directory written by :meth:`save`, checking what every file says it is.

        ``kind``: the expected model kind; by default the directory's name when it is a
        known kind (``run/gp/`` must hold a GP). Raises ``ArtifactError`` naming the file
        for a malformed manifest, a file of another kind, output or feature set, a hash
        mismatch or non-finite parameters. ``features``: the feature names the caller
        feeds the model (checked against format 2 files).
        """
        from bayesmpc.io import sha256_file
        from bayesmpc.learning.registry import known_kinds

        features_expected = features
        directory = Path(directory)
        path = directory / "model.json"
        if kind is None and directory.name in known_kinds():
            kind = directory.name
        manifest = read_json(path)
        if not isinstance(manifest, dict):
            raise ArtifactError(f"{path} is not a model manifest (expected a JSON object)")
        version = manifest.get("manifest_version")
        if version not in (1, MANIFEST_VERSION):
            raise ArtifactError(
                f"{path} has manifest_version {version!r}, expected 1 or {MANIFEST_VERSION}"
            )
        outputs = manifest.get("outputs")
        if not isinstance(outputs, list) or not outputs:
            raise ArtifactError(f"{path}: 'outputs' must be a non-empty list")
        features = manifest.get("features")
        if version >= 2:
            if kind is not None and manifest.get("kind") != kind:
                raise ArtifactError(
                    f"{path} holds a {manifest.get('kind')!r} model, but {directory} must hold "
                    f"a {kind!r} model (folders swapped or copied?)"
                )
            if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
                raise ArtifactError(f"{path}: 'features' must be a list of names")
            if features_expected is not None and features != list(features_expected):
                raise ArtifactError(
                    f"{path}: the model takes features {features}, but it is used with "
                    f"features {list(features_expected)}"
                )
        models, names, labels = [], [], []
        for i, entry in enumerate(outputs):
            if not isinstance(entry, dict) or not {"name", "kind", "file"} <= set(entry):
                raise ArtifactError(f"{path}: outputs[{i}] needs 'name', 'kind' and 'file'")
            file = str(entry["file"])
            if "/" in file or "\\" in file or file.startswith(".") or not file:
                raise ArtifactError(f"{path}: model file name {file!r} must be a plain name")
            if kind is not None and entry["kind"] != kind:
                raise ArtifactError(
                    f"{path}: output {entry['name']!r} is a {entry['kind']!r} model, but "
                    f"{directory} must hold a {kind!r} model"
                )
            try:
                klass = regressor_class(str(entry["kind"]))
            except ValueError as exc:
                raise ArtifactError(f"{path}: {exc}") from exc
            expect = None
            if version >= 2:
                header = directory / f"{file}.json"
                if header.is_file() and sha256_file(header) != entry.get("sha256"):
                    raise ArtifactError(
                        f"{header} does not match its manifest {path} (SHA-256 differs): "
                        "the file was replaced or edited"
                    )
                expect = {
                    "kind": entry["kind"],
                    "output": entry["name"],
                    "features": features,
                    "label": entry.get("label"),
                }
            models.append(klass.load(directory / file, expect=expect))
            names.append(str(entry["name"]))
            labels.append(entry.get("label"))
        support = None
        if (directory / "support.json").is_file():
            support = DataSupport.load(directory / "support")
        try:
            return cls(models, names, support, feature_names=features, label_names=labels)
        except ValueError as exc:
            raise ArtifactError(f"{path}: {exc}") from exc
