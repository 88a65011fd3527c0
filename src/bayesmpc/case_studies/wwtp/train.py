"""Training stage: one mismatch model per output on the training split of a data set."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.case_studies.wwtp.data import load_dataset
from bayesmpc.io import write_json
from bayesmpc.learning.base import Regressor
from bayesmpc.learning.multi_output import IndependentOutputs
from bayesmpc.learning.registry import known_kinds, regressor_class
from bayesmpc.learning.support import support_from_training
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_choice

FEATURES = ("X", "S")
OUTPUTS = ("X", "S")


@dataclass(frozen=True)
class TrainingSettings(Settings):
    """Settings of the learned mismatch models (spec sections 5 and 6)."""

    gp_subset_threshold: float = setting(
        0.2, "distance threshold of the GP's training subset, standardized features"
    )
    gp_noise_variance: tuple[float, ...] = setting(
        (0.1, 0.01), "fixed GP noise variance per output (X, S), standardized units"
    )
    gp_restarts: int = setting(3, "seeded restarts of the GP hyperparameter optimization")
    sparse_n_inducing: int = setting(50, "inducing points of the sparse GP (VFE)")
    sparse_max_iter: int = setting(
        100, "L-BFGS iterations of the sparse GP (measured: the bound is converged by 100)"
    )
    sparse_restarts: int = setting(
        0, "extra restarts of the sparse GP's joint inducing-point/hyperparameter optimization"
    )
    bnn_hidden: tuple[int, ...] = setting((50,), "hidden ReLU layer widths of the BNN")
    bnn_epochs: int = setting(10, "PBP training epochs")
    bnn_weight_prior: tuple[float, ...] = setting(
        (6.0, 6.0), "Gamma (shape, rate) hyperprior on the weight prior precision"
    )
    bnn_noise_prior_X: tuple[float, ...] = setting(
        (40.0, 40.0), "Gamma (shape, rate) hyperprior on the noise precision of BNN_X"
    )
    bnn_noise_prior_S: tuple[float, ...] = setting(
        (6.0, 6.0), "Gamma (shape, rate) hyperprior on the noise precision of BNN_S"
    )
    seed: int = setting(0, "seed of restarts, inducing-point initialization and PBP")
    support_lengthscale: float = setting(
        0.05,
        "length scale of the data-support deficit (caution), standardized features; "
        "see bayesmpc.learning.support",
    )

    def validate(self) -> None:
        if not self.support_lengthscale > 0:
            raise ValueError(f"support_lengthscale must be > 0, got {self.support_lengthscale}")
        if len(self.gp_noise_variance) != len(OUTPUTS):
            raise ValueError(f"gp_noise_variance needs {len(OUTPUTS)} entries")
        for name in ("bnn_weight_prior", "bnn_noise_prior_X", "bnn_noise_prior_S"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} must be (shape, rate)")


def make_regressor(kind: str, output_index: int, settings: TrainingSettings) -> Regressor:
    """An unfitted regressor of ``kind`` for output ``output_index`` with the case-study settings."""
    check_choice("model", kind, known_kinds())
    cls = regressor_class(kind)
    s = settings
    if kind == "gp":
        return cls(
            noise_variance=s.gp_noise_variance[output_index],
            n_restarts=s.gp_restarts,
            seed=s.seed,
            subset_threshold=s.gp_subset_threshold,
        )
    if kind == "sparse-gp":
        return cls(
            noise_variance=s.gp_noise_variance[output_index],
            n_restarts=s.sparse_restarts,
            max_iter=s.sparse_max_iter,
            seed=s.seed,
            n_inducing=s.sparse_n_inducing,
        )
    noise = s.bnn_noise_prior_X if OUTPUTS[output_index] == "X" else s.bnn_noise_prior_S
    return cls(
        hidden=tuple(s.bnn_hidden),
        n_epochs=s.bnn_epochs,
        prior_weight_shape=s.bnn_weight_prior[0],
        prior_weight_rate=s.bnn_weight_prior[1],
        prior_noise_shape=noise[0],
        prior_noise_rate=noise[1],
        seed=s.seed,
    )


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
        "settings": settings.to_dict(),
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
