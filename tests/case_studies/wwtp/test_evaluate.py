"""The evaluation stage end to end on a small data set with all three model kinds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bayesmpc.case_studies.wwtp.case_study import plant_step
from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.case_studies.wwtp.evaluate import (
    METRIC_KEYS,
    MODEL_KINDS,
    evaluate_run,
    plant_steady_state,
)
from bayesmpc.case_studies.wwtp.plant import WWTPSettings
from bayesmpc.case_studies.wwtp.train import OUTPUTS

FIGURES = ("calibration", "std_heatmaps", "step_response")


@pytest.fixture(scope="module")
def run(trained_run) -> Path:
    """The tiny trained run (all three models), evaluated by the CLI."""
    assert main(["evaluate", "--run", str(trained_run)]) == 0
    return trained_run


@pytest.fixture(scope="module")
def metrics(run) -> dict:
    return json.loads((run / "metrics.json").read_text())


def test_metrics_have_every_key(metrics) -> None:
    for section in (metrics, metrics["standardized"], metrics["original"]):
        for kind in MODEL_KINDS:
            for output in OUTPUTS:
                entry = section[kind][output]
                assert set(METRIC_KEYS) <= set(entry)
                assert all(math.isfinite(entry[k]) for k in METRIC_KEYS)
                assert entry["n_test"] > 0
                assert 0 <= entry["miscalibration_area"] <= 0.5
                assert 0 <= entry["coverage_90"] <= 1
    assert metrics["gp"] == metrics["standardized"]["gp"]


def test_standardized_and_original_units_agree(metrics) -> None:
    scale = dict(zip(OUTPUTS, metrics["meta"]["label_standardizer"]["scale"], strict=True))
    for kind in MODEL_KINDS:
        for output in OUTPUTS:
            z, o = metrics["standardized"][kind][output], metrics["original"][kind][output]
            assert z["rmse"] == pytest.approx(o["rmse"] / scale[output], rel=1e-9)
            # -log density of z = (d - m) / s is that of d plus log s.
            assert z["nll"] == pytest.approx(o["nll"] - math.log(scale[output]), rel=1e-9)
            assert z["miscalibration_area"] == pytest.approx(o["miscalibration_area"], abs=1e-9)
            assert z["coverage_90"] == pytest.approx(o["coverage_90"], abs=1e-9)


def test_open_loop_metrics_and_csv(run, metrics) -> None:
    systems = metrics["open_loop"]["systems"]
    assert set(systems) == {"plant", "nominal", *(f"nominal+{k}" for k in MODEL_KINDS)}
    for name, per_state in systems.items():
        for state in OUTPUTS:
            assert {"final", "final_error", "rmse"} <= set(per_state[state])
            if name == "plant":
                assert per_state[state]["final_error"] == 0.0
    table = pd.read_csv(run / "open_loop.csv")
    setup = metrics["open_loop"]["setup"]
    assert len(table) == setup["n_steps"] + 1
    assert table["t"].iloc[-1] == pytest.approx(setup["days"])
    for name in systems:
        for state in OUTPUTS:
            column = table[f"{state}_{name}"]
            assert column.iloc[0] == pytest.approx(setup["initial_state"][state])
            assert column.iloc[-1] == pytest.approx(systems[name][state]["final"], rel=1e-8)


def test_figures_and_calibration_csv_exist(run) -> None:
    for name in FIGURES:
        for ext in ("png", "svg"):
            path = run / "figures" / f"{name}.{ext}"
            assert path.is_file() and path.stat().st_size > 1000, path
    curves = pd.read_csv(run / "calibration.csv")
    assert set(curves["model"]) == set(MODEL_KINDS)
    assert set(curves["output"]) == set(OUTPUTS)


def test_initial_state_is_the_plant_steady_state() -> None:
    wwtp = WWTPSettings()
    x0 = plant_steady_state(wwtp, 0.714286, 5500.0)
    np.testing.assert_allclose(x0, [1046.3, 101.6], atol=0.1)
    x1 = np.asarray(plant_step(wwtp)(x0, 0.714286, 5500.0)).ravel()
    np.testing.assert_allclose(x1, x0, atol=1e-6)


def test_missing_models_are_clear_errors(run, tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no trained model"):
        evaluate_run(tmp_path)
    with pytest.raises(ValueError, match="unknown model"):
        evaluate_run(run, models=["svm"])
    (tmp_path / "gp").mkdir()
    with pytest.raises(FileNotFoundError, match="no trained bnn model"):
        evaluate_run(tmp_path, models=["bnn"])
    with pytest.raises(NotADirectoryError):
        evaluate_run(tmp_path / "absent")


def test_cli_reports_errors(tmp_path, capsys) -> None:
    assert main(["evaluate", "--run", str(tmp_path)]) == 2
    assert "no trained model" in capsys.readouterr().err


def test_open_loop_steps_bands(metrics, run) -> None:
    steps = metrics["open_loop_steps"]
    lo, hi = steps["setup"]["steady_state_F_range"]
    assert lo <= hi
    assert set(steps["targets"]) == {"0.6", "0.8", "0.9", "1"}
    for entry in steps["targets"].values():
        assert entry["outside_data"] == (not lo <= entry["F"] <= hi)
        for kind in MODEL_KINDS:
            assert 0 <= entry["support_deficit"][kind] <= 1
            for state in OUTPUTS:
                e = entry["systems"][f"nominal+{kind}"][state]
                for key in ("coverage", "coverage_caution", "coverage_latent"):
                    assert 0 <= e[key] <= 1
                # caution only adds variance
                assert e["mean_std_caution"] >= e["mean_std"] - 1e-9
                assert e["coverage_caution"] >= e["coverage"]
    table = pd.read_csv(run / "open_loop_steps.csv")
    assert {"target_F", "t", "system", "caution", "X_mean", "X_std"} <= set(table.columns)
    for name in ("step_bands_X", "step_bands_S", "step_targets"):
        assert (run / "figures" / f"{name}.png").is_file()
    for kind in MODEL_KINDS:
        assert (run / kind / "support.json").is_file()


def test_predictive_rollout_is_the_linear_recursion() -> None:
    import casadi as ca

    from bayesmpc.case_studies.wwtp.evaluate import band_coverage, predictive_rollout, state_std
    from bayesmpc.control.hybrid import HybridModel, state_features

    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    nominal = ca.Function("f", [x, u, p], [ca.DM(A) @ x + ca.vertcat(u, p)])
    z = ca.SX.sym("z", 2)
    mismatch = ca.Function("d", [z], [ca.vertcat(0.5, 0.0), ca.vertcat(0.04, 0.01)])
    hm = HybridModel(nominal, mismatch, np.eye(2), np.array([0.01, 0.0]), state_features(2, 1))
    mean, sig = predictive_rollout(hm, np.array([1.0, 2.0]), 0.3, 0.1, 5)
    S, m = np.zeros((2, 2)), np.array([1.0, 2.0])
    for k in range(5):
        m = A @ m + np.array([0.3 + 0.5, 0.1])
        S = A @ S @ A.T + np.diag([0.05, 0.01])
        np.testing.assert_allclose(mean[k + 1], m)
        np.testing.assert_allclose(sig[k + 1], [S[0, 0], S[1, 0], S[1, 1]], atol=1e-14)
    std = state_std(sig, 2)
    np.testing.assert_allclose(std[-1], np.sqrt(np.diag(S)))
    plant = mean[:, 0] + 1.96 * std[:, 0] * np.array([0, 0.5, 0.9, 1.1, 2.0, 0.1])
    assert band_coverage(plant, mean[:, 0], std[:, 0], 0.95) == pytest.approx(3 / 5)


def test_leave_one_run_out_refits_the_exact_gp_by_default(metrics) -> None:
    loro = metrics["leave_one_run_out"]
    assert loro["setup"]["models"] == ["gp"]
    assert set(loro["standardized"]) == set(loro["original"]) == {"gp"}
    assert set(loro["per_run_rmse"]["gp"]["X"]) == {"0", "1"}


def test_full_leave_one_run_out_refits_every_model(run, tmp_path) -> None:
    import shutil

    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    cfg = CaseStudyConfig()
    cfg = cfg.replace(evaluation=cfg.evaluation.replace(leave_one_run_out_models=MODEL_KINDS))
    loro = evaluate_run(copy, cfg, figures=False)["leave_one_run_out"]
    assert loro["setup"]["models"] == list(MODEL_KINDS)
    assert set(loro["standardized"]) == set(MODEL_KINDS)


@pytest.mark.parametrize(
    ("models", "match"),
    [((), "at least one model"), (("gp", "gp"), "twice"), (("svm",), "unknown")],
)
def test_bad_leave_one_run_out_models(models, match) -> None:
    from bayesmpc.case_studies.wwtp.evaluate import EvaluationSettings

    with pytest.raises(ValueError, match=match):
        EvaluationSettings(leave_one_run_out_models=models)
    if not models:  # no models is fine when the check is off
        EvaluationSettings(leave_one_run_out=False, leave_one_run_out_models=())
