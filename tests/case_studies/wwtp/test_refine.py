"""Closed-loop data aggregation (``bayesmpc refine``): rounds, labels, seeds, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from bayesmpc.case_studies.wwtp.campaign import run_campaign
from bayesmpc.case_studies.wwtp.case_study import nominal_step
from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.refine import (
    RefineSettings,
    check_not_learning_seed,
    learning_seeds,
    refine_models,
)
from bayesmpc.case_studies.wwtp.train import load_models, training_arrays


def _config(rounds: int = 2, runs: int = 2) -> CaseStudyConfig:
    """Loops of 3 d (24 steps) of a horizon-8 stochastic MPC; the band is not reached."""
    config = CaseStudyConfig()
    return config.replace(
        closed_loop=config.closed_loop.replace(days=3.0),
        mpc=config.mpc.replace(horizon=8),
        refine=RefineSettings(rounds=rounds, runs=runs, seed=70),
    )


def _files(directory) -> set[str]:
    return {p.relative_to(directory).as_posix() for p in directory.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_refine_gathers_closed_loop_data_and_refits(trained_run, tmp_path, cluster):
    """Two rounds of two loops of smpc-gp: the labels are the nominal model's residuals,
    the refit sees base + both rounds, the base run is untouched, and a rerun resumes."""
    before = _files(trained_run)
    out = tmp_path / "refined"
    config = _config()
    record = refine_models(
        trained_run, out, ("gp",), config, scheduler=cluster.scheduler_address, progress=False
    )
    assert _files(trained_run) == before  # only read
    assert record["seeds"] == [70, 71] and learning_seeds(out) == (70, 71)
    rounds = record["models"]["gp"]["rounds"]
    assert [r["seed"] for r in rounds] == [70, 71]
    assert all(r["transitions"] == 2 * 24 for r in rounds)

    X0, _ = training_arrays(trained_run)
    summary = json.loads((out / "gp" / "summary.json").read_text())
    assert summary["n_train_points"] == X0.shape[0] + 2 * 2 * 24
    assert {k: summary["refine"][k] for k in ("rounds", "seeds")} == {
        "rounds": 2,
        "seeds": [70, 71],
    }
    assert rounds[-1]["n_train_points_after"] == summary["n_train_points"]
    assert set(load_models(out)) == {"gp"}
    # round 1 ran the base models (a copy); round 2 the refit after round 1
    base = (trained_run / "gp" / "model.json").read_text()
    assert (out / "refine" / "gp" / "round-1" / "gp" / "model.json").read_text() == base
    assert (out / "refine" / "gp" / "round-2" / "gp" / "model.json").read_text() != base

    table = pd.read_csv(out / "refine" / "gp" / "round-2" / "transitions.csv")
    f = nominal_step(config.wwtp)
    x, u, p = table[["X", "S"]].to_numpy(), table[["F"]].to_numpy(), table[["Sf"]].to_numpy()
    predicted = np.array(f.map(len(table))(x.T, u.T, p.T)).T
    residual = table[["X_next", "S_next"]].to_numpy() - predicted
    np.testing.assert_allclose(table[["d_X", "d_S"]].to_numpy(), residual, atol=1e-9)
    assert sorted(table["run"].unique()) == [0, 1]

    # a campaign (or calibration) on a learning seed is refused; another seed is not
    with pytest.raises(ValueError, match="seed 71 is a learning seed"):
        run_campaign(out, 1, ["nominal"], seed=71, config=config, progress=False)

    # rerun: every loop resumes from the run logs and the refit is the same
    again = refine_models(
        trained_run, out, ("gp",), config, scheduler=cluster.scheduler_address, progress=False
    )
    assert again["models"] == record["models"]
    for r in (1, 2):
        episodes = json.loads((out / "refine" / "gp" / f"round-{r}" / "episodes.json").read_text())
        assert episodes["computed_runs"] == 0 and episodes["resumed_runs"] == 2


def test_refine_errors(trained_run, tmp_path):
    with pytest.raises(ValueError, match="out_dir must differ from run_dir"):
        refine_models(trained_run, trained_run, ("gp",), _config(), progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no trained 'gp' model"):
        refine_models(empty, tmp_path / "out", ("gp",), _config(), progress=False)
    with pytest.raises(NotADirectoryError, match="run_dir"):
        refine_models(tmp_path / "missing", tmp_path / "out", ("gp",), _config(), progress=False)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("rounds", 0, "rounds"), ("runs", 0, "runs"), ("seed", -1, "seed"), ("runs", 1.5, "runs")],
)
def test_refine_settings_validation(field, value, message):
    with pytest.raises((ValueError, TypeError), match=message):
        RefineSettings(**{field: value})


def test_learning_seeds_of_an_unrefined_run_are_none(tmp_path):
    assert learning_seeds(tmp_path) == ()
    check_not_learning_seed(tmp_path, 3, "--seed")  # nothing recorded: no error
    (tmp_path / "refine.json").write_text(json.dumps({"seeds": [5, 6]}))
    with pytest.raises(ValueError, match="--seed 6 is a learning seed"):
        check_not_learning_seed(tmp_path, 6, "--seed")


def test_refine_cli_help_and_bad_model(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["refine", "--help"])
    assert exc.value.code == 0
    assert "data aggregation" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["refine", "--run", ".", "--out", "x", "--model", "svm"])
    assert exc.value.code == 2
    assert "svm" in capsys.readouterr().err
