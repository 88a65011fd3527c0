"""Several independent single-output regressors acting as one vector-valued model."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bayesmpc.io import ArtifactError, read_json, write_json
from bayesmpc.learning.base import Regressor
from bayesmpc.learning.registry import regressor_class
from bayesmpc.learning.support import DataSupport
from bayesmpc.validation import as_finite_array

MANIFEST_VERSION = 1


class IndependentOutputs:
    """One fitted :class:`Regressor` per output, sharing the same inputs.

    ``predict`` returns arrays of shape (n, n_outputs); ``to_casadi`` maps a (d,1)
    input to a (n_outputs,1) mean and a (n_outputs,1) latent variance.

    ``support`` is an optional :class:`~bayesmpc.learning.support.DataSupport` of the
    training inputs; it is saved as ``support.json`` + ``support.npz`` next to the
    models and used by :meth:`to_casadi` only when asked (``caution=True``).
    """

    def __init__(
        self,
        models: Sequence[Regressor],
        output_names: Sequence[str],
        support: DataSupport | None = None,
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
        if support is not None and (
            support.n_features != self.n_features or support.n_outputs != len(self.models)
        ):
            raise ValueError("support must have the models' inputs and outputs")
        self.support = support
        self._casadi: dict[tuple[bool, bool], ca.Function] = {}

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
            x = ca.SX.sym("x", self.n_features)
            outs = [m.to_casadi(include_noise)(x) for m in self.models]
            self._casadi[key] = ca.Function(
                "mismatch",
                [x],
                [ca.vertcat(*[o[0] for o in outs]), ca.vertcat(*[o[1] for o in outs])],
                ["x"],
                ["mean", "var"],
            )
        return self._casadi[key]

    def save(self, directory: str | os.PathLike) -> None:
        """Write one artifact per output plus ``model.json`` (the manifest) into ``directory``."""
        directory = Path(directory)
        if directory.exists() and not directory.is_dir():
            raise NotADirectoryError(f"model directory {directory} exists and is not a directory")
        directory.mkdir(parents=True, exist_ok=True)
        for name, model in zip(self.output_names, self.models, strict=True):
            model.save(directory / f"output_{name}")
        if self.support is not None:
            self.support.save(directory / "support")
        write_json(
            directory / "model.json",
            {
                "manifest_version": MANIFEST_VERSION,
                "outputs": [
                    {"name": n, "kind": m.kind, "file": f"output_{n}"}
                    for n, m in zip(self.output_names, self.models, strict=True)
                ],
            },
        )

    @classmethod
    def load(cls, directory: str | os.PathLike) -> IndependentOutputs:
        """Load a directory written by :meth:`save`."""
        directory = Path(directory)
        manifest = read_json(directory / "model.json")
        if manifest.get("manifest_version") != MANIFEST_VERSION:
            raise ArtifactError(
                f"{directory}/model.json has manifest_version "
                f"{manifest.get('manifest_version')!r}, expected {MANIFEST_VERSION}"
            )
        models, names = [], []
        for entry in manifest["outputs"]:
            file = str(entry["file"])
            if "/" in file or "\\" in file or file.startswith("."):
                raise ArtifactError(f"model file name {file!r} must be a plain name")
            models.append(regressor_class(entry["kind"]).load(directory / file))
            names.append(str(entry["name"]))
        support = None
        if (directory / "support.json").is_file():
            support = DataSupport.load(directory / "support")
        return cls(models, names, support)
