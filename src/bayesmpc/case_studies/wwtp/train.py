"""Training stage: one mismatch model per output on the training split of a data set."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from bayesmpc import (
    GPSettings,
    IndependentOutputs,
    ModelFiles,
    ModelSettings,
    PBPSettings,
    Regressor,
    SparseGPSettings,
    build_regressor,
    known_kinds,
    support_from_training,
    write_json,
)
from bayesmpc import load_models as load_bundles
from bayesmpc.case_studies.wwtp.data import load_dataset
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_choice, check_int, check_positive

FEATURES = ("X", "S")
OUTPUTS = ("X", "S")


#: Where each flat training key of earlier versions went (configs with them are refused).
MOVED_KEYS: dict[str, str] = {
    "gp_subset_threshold": "[training.gp] subset_threshold",
    "gp_noise_variance": "[training.gp] noise_variance and [training.sparse_gp] noise_variance",
    "gp_restarts": "[training.gp] n_restarts",
    "sparse_n_inducing": "[training.sparse_gp] n_inducing",
    "sparse_max_iter": "[training.sparse_gp] max_iter",
    "sparse_restarts": "[training.sparse_gp] n_restarts",
    "bnn_hidden": "[training.bnn] hidden",
    "bnn_epochs": "[training.bnn] n_epochs",
    "bnn_weight_prior": "[training.bnn] weight_prior",
    "bnn_noise_prior_X": "[training.bnn] noise_prior (its first pair: X)",
    "bnn_noise_prior_S": "[training.bnn] noise_prior (its second pair: S)",
}

#: The section of each model kind in :class:`TrainingSettings`.
SECTIONS: dict[str, str] = {kind: kind.replace("-", "_") for kind in known_kinds()}


@dataclass(frozen=True)
class TrainingSettings(Settings):
    """Settings of the learned mismatch models (spec sections 5 and 6): one section per
    model kind, and the seed and data support they share."""

    moved_keys: ClassVar[Mapping[str, str]] = MOVED_KEYS

    gp: GPSettings = setting(
        GPSettings(noise_variance=(0.1, 0.01), subset_threshold=0.2),
        "exact GP per output (X, S) on the distance-thinned training subset",
    )
    sparse_gp: SparseGPSettings = setting(
        # 100 L-BFGS iterations: measured, the bound is converged by then
        SparseGPSettings(noise_variance=(0.1, 0.01), n_restarts=0, max_iter=100),
        "sparse VFE GP per output (X, S) on the whole training split",
    )
    bnn: PBPSettings = setting(
        PBPSettings(n_epochs=10, noise_prior=((40.0, 40.0), (6.0, 6.0))),
        "PBP Bayesian neural network per output (X, S)",
    )
    seed: int = setting(0, "seed of restarts, inducing-point initialization and PBP")
    support_lengthscale: float = setting(
        0.05,
        "length scale of the data-support deficit (caution), standardized features; "
        "see bayesmpc.learning.support",
    )

    def validate(self) -> None:
        check_int("seed", self.seed)
        check_positive("support_lengthscale", self.support_lengthscale)
        for kind, section in SECTIONS.items():
            try:
                self.model(kind).check_outputs(len(OUTPUTS))
            except ValueError as exc:
                raise ValueError(f"{section}.{exc}") from exc

    def model(self, kind: str) -> ModelSettings:
        """The settings section of model ``kind`` (``"gp"``, ``"sparse-gp"``, ``"bnn"``)."""
        check_choice("model", kind, tuple(SECTIONS))
        return getattr(self, SECTIONS[kind])

    def for_kind(self, kind: str) -> dict[str, Any]:
        """The settings a ``kind`` model depends on, as a dict: its own section and the
        shared fields (the stage cache key of its training)."""
        check_choice("model", kind, tuple(SECTIONS))
        own = SECTIONS[kind]
        return {k: v for k, v in self.to_dict().items() if k == own or k not in SECTIONS.values()}


def make_regressor(kind: str, output_index: int, settings: TrainingSettings) -> Regressor:
    """An unfitted regressor of ``kind`` for output ``output_index`` with the case-study settings."""
    return build_regressor(kind, settings.model(kind), output_index, settings.seed)


def load_models(
    source: str | os.PathLike | ModelFiles, kinds: Sequence[str] | None = None
) -> dict[str, IndependentOutputs]:
    """The case study's trained models (features and outputs ``X``, ``S``) by kind.

    ``source``: a run directory (``DIR/<kind>/``) or the same files by value; ``kinds``:
    which (default: every kind present). See :func:`bayesmpc.learning.bundles.load_models`.
    """
    return load_bundles(source, kinds, features=FEATURES, outputs=OUTPUTS)


def training_arrays(
    data_dir: str | os.PathLike, split: str = "train"
) -> tuple[np.ndarray, np.ndarray]:
    """Features (n, 2) and labels (n, 2) of one split of a data set directory."""
    table, _ = load_dataset(data_dir)
    part = table[table["split"] == split]
    return part[list(FEATURES)].to_numpy(float), part[[f"d_{o}" for o in OUTPUTS]].to_numpy(float)


def fit_models(
    data_dir: str | os.PathLike,
    kind: str,
    settings: TrainingSettings | None = None,
    X: np.ndarray | None = None,
    Y: np.ndarray | None = None,
) -> tuple[IndependentOutputs, dict[str, Any]]:
    """Fit one ``kind`` model per output (nothing is written); returns (bundle, summary)."""
    settings = settings or TrainingSettings()
    check_choice("model", kind, known_kinds())
    if X is None or Y is None:
        X, Y = training_arrays(data_dir)
    models, per_output = [], {}
    for j, name in enumerate(OUTPUTS):
        tic = time.perf_counter()
        model = make_regressor(kind, j, settings).fit(X, Y[:, j])
        per_output[name] = {**model.summary(), "fit_seconds": time.perf_counter() - tic}
        models.append(model)
    support = support_from_training(X, Y, lengthscale=settings.support_lengthscale)
    bundle = IndependentOutputs(
        models,
        OUTPUTS,
        support,
        feature_names=FEATURES,
        label_names=[f"d_{o}" for o in OUTPUTS],
    )
    summary = {
        "model": kind,
        "n_train_points": int(X.shape[0]),
        "settings": settings.for_kind(kind),
        "outputs": per_output,
        "support": support.to_dict(),
    }
    return bundle, summary


def save_models(
    bundle: IndependentOutputs, summary: dict[str, Any], out_dir: str | os.PathLike
) -> Path:
    """Write ``out_dir/<kind>/`` (model files and ``summary.json``) as one unit.

    The folder is written under a hidden temporary name and then renamed into place,
    so ``<kind>/`` holds either the old model or the complete new one.
    """
    import shutil
    import tempfile

    out_dir = Path(out_dir)
    kind = summary["model"]
    target = out_dir / kind
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"model directory {target} exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    for leftover in out_dir.glob(f".{kind}.new-*"):  # of a killed earlier save
        shutil.rmtree(leftover, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir, prefix=f".{kind}.new-"))
    try:
        tmp.chmod(0o777 & ~_umask())
        bundle.save(tmp)
        write_json(tmp / "summary.json", summary)
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=out_dir, prefix=f".{kind}.old-"))
            os.replace(target, old / kind)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def train_models(
    data_dir: str | os.PathLike,
    kind: str,
    out_dir: str | os.PathLike,
    settings: TrainingSettings | None = None,
    X: np.ndarray | None = None,
    Y: np.ndarray | None = None,
) -> tuple[IndependentOutputs, dict[str, Any]]:
    """Fit one ``kind`` model per output and write ``out_dir/<kind>/`` with ``summary.json``."""
    bundle, summary = fit_models(data_dir, kind, settings, X, Y)
    save_models(bundle, summary, out_dir)
    return bundle, summary


def ensure_support(
    bundle: IndependentOutputs,
    model_dir: str | os.PathLike,
    data_dir: str | os.PathLike,
    lengthscale: float | None = None,
) -> IndependentOutputs:
    """Give ``bundle`` the data support of the training split of ``data_dir`` if it has none.

    Models trained before the support existed get it computed from the same training
    inputs and labels and written to ``model_dir/support.{json,npz}``. A support of a
    different ``lengthscale`` (if given) is rebuilt.
    """
    if bundle.support is not None and (
        lengthscale is None or bundle.support.lengthscale == lengthscale
    ):
        return bundle
    X, Y = training_arrays(data_dir)
    support = support_from_training(
        X, Y, lengthscale=lengthscale or TrainingSettings().support_lengthscale
    )
    support.save(Path(model_dir) / "support")
    bundle.support = support
    bundle._casadi.clear()
    return bundle
