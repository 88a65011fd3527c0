"""Per-model settings objects: defaults, per-output values, validation, the kinds table."""

from __future__ import annotations

import pytest

from bayesmpc.errors import ConfigError
from bayesmpc.learning.gp import ExactGP
from bayesmpc.learning.pbp import PBPNetwork
from bayesmpc.learning.registry import (
    build_regressor,
    known_kinds,
    regressor_class,
    settings_class,
)
from bayesmpc.learning.settings import GPSettings, PBPSettings, SparseGPSettings
from bayesmpc.learning.sparse_gp import SparseGP


@pytest.mark.parametrize("kind", known_kinds())
def test_default_settings_build_the_default_regressor(kind):
    cls = regressor_class(kind)
    assert build_regressor(kind)._settings() == cls()._settings()


def test_kinds_table():
    assert settings_class("gp") is GPSettings
    assert settings_class("sparse-gp") is SparseGPSettings
    assert settings_class("bnn") is PBPSettings
    with pytest.raises(ValueError, match="unknown model kind 'svm'"):
        settings_class("svm")


@pytest.mark.parametrize("cls", [GPSettings, SparseGPSettings, PBPSettings])
def test_round_trip_through_toml(cls, tmp_path):
    path = tmp_path / "model.toml"
    path.write_text(cls().to_toml())
    assert cls.from_toml(path) == cls()


def test_per_output_values():
    gp = GPSettings(noise_variance=(0.1, 0.01), subset_threshold=0.2)
    assert ExactGP.from_settings(gp, output=1).learns_noise is False
    assert gp.for_output(0)["noise_variance"] == 0.1
    assert gp.for_output(1)["noise_variance"] == 0.01
    assert gp.for_output(1)["subset_threshold"] == 0.2
    assert GPSettings().for_output(5)["noise_variance"] is None  # learned
    assert GPSettings().for_output()["subset_threshold"] is None  # every point
    assert GPSettings(noise_variance=0.1).noise_variance == (0.1,)  # one for all
    assert GPSettings(noise_variance=[0.1]).for_output(3)["noise_variance"] == 0.1
    bnn = PBPSettings(noise_prior=((40.0, 40.0), (6.0, 6.0)))
    assert PBPNetwork.from_settings(bnn, output=0, seed=4).prior_noise_rate == 40.0
    assert PBPNetwork.from_settings(bnn, output=1).prior_noise_rate == 6.0
    assert PBPSettings(noise_prior=(2.0, 3.0)).noise_prior == ((2.0, 3.0),)
    assert PBPSettings(noise_prior=[[2.0, 3.0]]).noise_prior == ((2.0, 3.0),)


def test_seed_and_sparse_fields_reach_the_regressor():
    sgp = SparseGP.from_settings(SparseGPSettings(n_inducing=7, n_restarts=0), seed=5)
    assert (sgp.n_inducing, sgp.n_restarts, sgp.seed) == (7, 0, 5)
    assert PBPNetwork.from_settings(PBPSettings(jit=True)).jit is True


def test_per_output_entries_must_fit_the_outputs():
    gp = GPSettings(noise_variance=(0.1, 0.01))
    with pytest.raises(ValueError, match=r"noise_variance has 2 entries .* output 2"):
        gp.for_output(2)
    with pytest.raises(ValueError, match="noise_variance has 2 entries, but there are 3"):
        gp.check_outputs(3)
    gp.check_outputs(2)
    GPSettings(noise_variance=0.1).check_outputs(3)
    with pytest.raises(ValueError, match="noise_prior has 2 entries, but there are 1"):
        PBPSettings(noise_prior=((6.0, 6.0), (7.0, 7.0))).check_outputs(1)


def test_settings_of_another_kind_are_refused():
    with pytest.raises(TypeError, match="settings must be a GPSettings for a ExactGP"):
        ExactGP.from_settings(SparseGPSettings())
    with pytest.raises(TypeError, match="settings must be a SparseGPSettings"):
        build_regressor("sparse-gp", GPSettings())


@pytest.mark.parametrize(
    ("cls", "kwargs", "error", "match"),
    [
        (GPSettings, {"noise_variance": (0.1, -1.0)}, ValueError, r"noise_variance\[1\]"),
        (GPSettings, {"n_restarts": -1}, ValueError, "n_restarts must be >= 0"),
        (GPSettings, {"n_restarts": 1.5}, TypeError, "n_restarts must be an integer"),
        (GPSettings, {"max_iter": 0}, ValueError, "max_iter must be >= 1"),
        (GPSettings, {"lengthscale_bounds": (2.0, 1.0)}, ValueError, "lengthscale_bounds"),
        (GPSettings, {"noise_variance_bounds": (0.0, 1.0)}, ValueError, "noise_variance_bounds"),
        (GPSettings, {"subset_threshold": -0.1}, ValueError, "subset_threshold"),
        (SparseGPSettings, {"n_inducing": 0}, ValueError, "n_inducing must be >= 1"),
        (SparseGPSettings, {"optimize_inducing": 1}, TypeError, "optimize_inducing"),
        (SparseGPSettings, {"signal_variance_bounds": (1.0,)}, ValueError, "signal_variance"),
        (PBPSettings, {"hidden": ()}, ValueError, "hidden must contain at least one"),
        (PBPSettings, {"hidden": (50, 0)}, ValueError, r"hidden\[1\]"),
        (PBPSettings, {"n_epochs": 0}, ValueError, "n_epochs must be >= 1"),
        (PBPSettings, {"weight_prior": (1.0, 6.0)}, ValueError, r"weight_prior \(shape\)"),
        (PBPSettings, {"weight_prior": (6.0, 0.0)}, ValueError, r"weight_prior \(rate\)"),
        (PBPSettings, {"weight_prior": (6.0,)}, ValueError, "weight_prior must be a"),
        (PBPSettings, {"noise_prior": ()}, ValueError, "at least one"),
        (PBPSettings, {"noise_prior": ((6.0, 6.0), (0.5, 1.0))}, ValueError, r"noise_prior\[1\]"),
        (PBPSettings, {"jit": "yes"}, TypeError, "jit must be True or False"),
    ],
)
def test_bad_settings_name_the_field(cls, kwargs, error, match):
    with pytest.raises(error, match=match):
        cls(**kwargs)


def test_one_entry_serves_every_output_in_a_table_too():
    assert GPSettings.from_dict({"noise_variance": 0.1}).noise_variance == (0.1,)
    assert PBPSettings.from_dict({"noise_prior": [2.0, 3.0]}).noise_prior == ((2.0, 3.0),)


@pytest.mark.parametrize(
    ("cls", "data", "match"),
    [
        (GPSettings, {"noise_variance": "0.1"}, "noise_variance: expected a list"),
        (GPSettings, {"noise_variance": [0.1, "x"]}, r"noise_variance\[1\]: expected a number"),
        (GPSettings, {"n_restart": 3}, "unknown setting.*n_restart"),
        (GPSettings, {"n_restarts": True}, "n_restarts: expected an integer"),
        (SparseGPSettings, {"subset_threshold": 0.2}, "unknown setting.*subset_threshold"),
        (PBPSettings, {"noise_prior": [[6.0]]}, r"noise_prior\[0\]: expected 2 elements"),
        (PBPSettings, {"jit": 1}, "jit: expected a boolean"),
        (PBPSettings, {"n_epochs": 0}, "PBPSettings: n_epochs must be >= 1"),
    ],
)
def test_bad_tables_are_config_errors(cls, data, match):
    with pytest.raises(ConfigError, match=match):
        cls.from_dict(data)
