"""Fixtures of the case-study stage tests."""

import pytest

from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.case_studies.wwtp.train import TrainingSettings, train_models


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny run directory: 2 closed-loop runs of 6 d and every model kind trained on it."""
    run = tmp_path_factory.mktemp("run")
    assert main(["generate-data", "--out", str(run), "--runs", "2", "--days", "6", "--quiet"]) == 0
    d = TrainingSettings()
    settings = TrainingSettings(
        gp=d.gp.replace(n_restarts=1),
        sparse_gp=d.sparse_gp.replace(n_inducing=10),
        bnn=d.bnn.replace(n_epochs=2),
    )
    for kind in ("gp", "sparse-gp", "bnn"):
        train_models(run, kind, run, settings)
    return run
