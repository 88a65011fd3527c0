"""The computation-time study on a tiny configuration (structure, not speed) and its settings."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.evaluate import model_training_settings
from bayesmpc.case_studies.wwtp.plant import FunnelSettings, WWTPSettings
from bayesmpc.case_studies.wwtp.timing import (
    FORMULATIONS,
    TimingSettings,
    case_study_hyperparameters,
    results_summary,
    timing_study,
)
from bayesmpc.errors import ConfigError
from bayesmpc.io import read_json
from bayesmpc.montecarlo.crossover import ALWAYS_ABOVE, CROSSED, NEVER_ABOVE

TINY = TimingSettings(gp_sizes=(5, 10, 20), steps=3, warmup=1, bootstrap=100)


def _tiny_config(run: Path, **timing) -> CaseStudyConfig:
    """Band from 1 d, horizon 6, the run's training settings (its sparse GP is reused);
    IPOPT fallbacks capped at 5 iterations (the tiny run's 2-epoch BNN is poor)."""
    cfg = CaseStudyConfig()
    return cfg.replace(
        wwtp=WWTPSettings(funnel=FunnelSettings(start_time=1.0)),
        training=model_training_settings(run, "sparse-gp"),
        mpc=cfg.mpc.replace(horizon=6, solver=cfg.mpc.solver.replace(jit=False, max_iter=5)),
        timing=TINY.replace(**timing),
    )


def test_study_times_every_model_in_both_formulations(trained_run: Path) -> None:
    cfg = _tiny_config(trained_run)
    result = timing_study(trained_run, cfg, seed=0, progress=False)
    assert result == read_json(trained_run / "timing.json")
    assert (trained_run / "figures" / "timing.png").is_file()
    assert result["formulations"] == list(FORMULATIONS)
    assert [e["n_points"] for e in result["gp"]] == [5, 10, 20]
    assert result["window"]["start_step"] == 8  # 1 d at dt = 0.125 d
    (sparse,) = result["sparse_gp"]
    assert sparse["reused_model"] and sparse["n_points"] == result["n_train"]
    entries = [*result["gp"], sparse, result["bnn"]]
    for e in entries:
        assert set(e["formulations"]) == set(FORMULATIONS)
        for r in e["formulations"].values():
            assert len(r["cpu_ms"]) == len(r["wall_ms"]) == 3
            assert r["median_step_ms"] == pytest.approx(np.median(r["cpu_ms"]))
            lo, hi = r["interval_ms"]
            assert min(r["cpu_ms"]) <= lo <= r["median_step_ms"] <= hi <= max(r["cpu_ms"])
            assert 0 <= r["failures"] <= r["fallbacks"] <= 3 and r["build_s"] > 0
    # the GPs solve every step; the 2-epoch BNN of the tiny run may not
    assert all(r["failures"] == 0 for e in result["gp"] for r in e["formulations"].values())
    assert all(e["fixed_hyperparameters"] for e in result["gp"])
    for c in result["crossover"].values():
        assert c["status"] in (CROSSED, ALWAYS_ABOVE, NEVER_ABOVE)
        assert set(c["fraction"]) == {CROSSED, ALWAYS_ABOVE, NEVER_ABOVE}
        assert (c["size"] is not None) == (c["status"] == CROSSED)
    short = results_summary(result)
    assert set(short) == {"formulations", "clock", "gp", "sparse_gp", "bnn", "crossover"}
    assert set(short["bnn"]["median_step_ms"]) == set(FORMULATIONS)
    assert set(short["crossover"]["exact"]) == {"status", "size", "interval"}


def test_the_study_gp_keeps_the_case_study_hyperparameters(trained_run: Path) -> None:
    from bayesmpc.case_studies.wwtp.timing import _fit_bundle
    from bayesmpc.case_studies.wwtp.train import training_arrays

    X, Y = training_arrays(trained_run, "train")
    hyper = case_study_hyperparameters(trained_run)
    bundle, _ = _fit_bundle("gp", X[:15], Y[:15], CaseStudyConfig(), hyper)
    for model, h in zip(bundle.models, hyper, strict=True):
        np.testing.assert_allclose(model.lengthscales, h["lengthscales"])
        assert model.signal_variance == pytest.approx(h["signal_variance"])
        assert model.n_train == 15


def test_one_formulation_and_wall_clock(trained_run: Path) -> None:
    cfg = _tiny_config(
        trained_run,
        gp_sizes=(5, 10),
        formulations=("linearized",),
        clock="wall",
        sparse_sizes=(),
        bnn=False,
    )
    result = timing_study(trained_run, cfg, seed=1, progress=False)
    assert result["formulations"] == ["linearized"] and result["crossover"] == {"linearized": None}
    r = result["gp"][0]["formulations"]["linearized"]
    assert r["median_step_ms"] == pytest.approx(np.median(r["wall_ms"]))


def test_sizes_above_the_training_split_are_skipped(trained_run: Path) -> None:
    cfg = _tiny_config(
        trained_run, gp_sizes=(5, 10_000), formulations=("linearized",), sparse_sizes=()
    )
    cfg = cfg.replace(timing=cfg.timing.replace(bnn=False))
    result = timing_study(trained_run, cfg, seed=0, progress=False)
    assert [e["n_points"] for e in result["gp"]] == [5]
    assert result["skipped_gp_sizes"] == [10_000]


def test_missing_models_are_named(trained_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    shutil.rmtree(run / "gp")
    with pytest.raises(FileNotFoundError, match='gp_hyperparameters = "fit"'):
        timing_study(run, _tiny_config(run), progress=False)
    shutil.rmtree(run / "bnn")
    cfg = _tiny_config(run, gp_hyperparameters="fit")
    with pytest.raises(FileNotFoundError, match=r"timing\.bnn = false"):
        timing_study(run, cfg, progress=False)
    with pytest.raises(NotADirectoryError, match="run_dir"):
        timing_study(tmp_path / "absent", cfg, progress=False)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"formulations": ()}, ValueError, "formulations"),
        ({"formulations": ("exact", "exact")}, ValueError, "formulations"),
        ({"formulations": ("inlined",)}, ValueError, "formulations entry"),
        ({"gp_sizes": (50, 10)}, ValueError, "strictly increasing"),
        ({"gp_sizes": (1, 10)}, ValueError, "gp_sizes entry"),
        ({"sparse_sizes": (1,)}, ValueError, "sparse_sizes"),
        ({"steps": 2}, ValueError, "steps"),
        ({"warmup": -1}, ValueError, "warmup"),
        ({"clock": "gpu"}, ValueError, "clock"),
        ({"gp_hyperparameters": "paper"}, ValueError, "gp_hyperparameters"),
        ({"bootstrap": 10}, ValueError, "bootstrap"),
        ({"confidence": 1.0}, ValueError, "confidence"),
        ({"gp_sizes": (), "sparse_sizes": (), "bnn": False}, ValueError, "needs gp_sizes"),
        ({"steps": 2.5}, ConfigError, "steps"),
    ],
)
def test_bad_settings_are_refused(change, error, match) -> None:
    with pytest.raises(error, match=match):
        TimingSettings.from_dict({**TimingSettings().to_dict(), **change})
