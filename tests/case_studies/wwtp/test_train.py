"""The case study's training settings: one section per model, the old flat keys refused."""

from __future__ import annotations

import pytest

from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.evaluate import model_training_settings
from bayesmpc.case_studies.wwtp.train import MOVED_KEYS, TrainingSettings, make_regressor
from bayesmpc.errors import ArtifactError, ConfigError
from bayesmpc.io import write_json
from bayesmpc.learning.gp import ExactGP
from bayesmpc.learning.pbp import PBPNetwork
from bayesmpc.learning.sparse_gp import SparseGP


def test_defaults_build_the_models_of_the_flat_settings():
    """The regressors of the old flat defaults, argument for argument (same seed, same fit)."""
    s = TrainingSettings()
    old = {
        ("gp", 0): ExactGP(noise_variance=0.1, n_restarts=3, seed=0, subset_threshold=0.2),
        ("gp", 1): ExactGP(noise_variance=0.01, n_restarts=3, seed=0, subset_threshold=0.2),
        ("sparse-gp", 1): SparseGP(
            noise_variance=0.01, n_restarts=0, max_iter=100, seed=0, n_inducing=50
        ),
        ("bnn", 0): PBPNetwork(
            hidden=(50,),
            n_epochs=10,
            prior_weight_shape=6.0,
            prior_weight_rate=6.0,
            prior_noise_shape=40.0,
            prior_noise_rate=40.0,
            seed=0,
        ),
        ("bnn", 1): PBPNetwork(n_epochs=10, seed=0),
    }
    for (kind, j), model in old.items():
        assert make_regressor(kind, j, s)._settings() == model._settings(), (kind, j)


@pytest.mark.parametrize("key", sorted(MOVED_KEYS))
def test_an_old_flat_key_says_where_it_moved(key):
    with pytest.raises(ConfigError, match=rf"training: .*{key} is now \[training\.") as info:
        CaseStudyConfig.from_dict({"training": {key: 1}})
    assert MOVED_KEYS[key] in str(info.value)


def test_an_old_config_file_is_refused(tmp_path):
    path = tmp_path / "old.toml"
    path.write_text("[training]\nbnn_epochs = 5\nsparse_n_inducing = 10\n")
    with pytest.raises(ConfigError, match=r"bnn_epochs is now \[training\.bnn\] n_epochs"):
        CaseStudyConfig.from_toml(path)


def test_sections_read_from_toml(tmp_path):
    path = tmp_path / "new.toml"
    path.write_text(
        "[training]\nseed = 4\n[training.bnn]\nn_epochs = 5\njit = true\n"
        "[training.gp]\nnoise_variance = 0.2\n"
    )
    cfg = CaseStudyConfig.from_toml(path)
    assert cfg.training.bnn.n_epochs == 5 and cfg.training.bnn.jit is True
    assert cfg.training.bnn.noise_prior == TrainingSettings().bnn.noise_prior  # the rest stays
    assert make_regressor("gp", 1, cfg.training)._noise_setting == 0.2
    assert make_regressor("bnn", 0, cfg.training).seed == 4
    assert CaseStudyConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("training", "match"),
    [
        ({"gp": {"noise_variance": [0.1, 0.1, 0.1]}}, "gp.noise_variance has 3 entries"),
        ({"bnn": {"noise_prior": [[6, 6], [6, 6], [6, 6]]}}, "bnn.noise_prior has 3 entries"),
        ({"sparse_gp": {"n_inducing": 0}}, r"training\.sparse_gp: n_inducing must be >= 1"),
        ({"bnn": {"epochs": 3}}, r"training\.bnn: unknown setting\(s\) epochs"),
        ({"support_lengthscale": 0.0}, "support_lengthscale must be a finite number > 0"),
    ],
)
def test_bad_training_sections(training, match):
    with pytest.raises(ConfigError, match=match):
        CaseStudyConfig.from_dict({"training": training})


def test_a_summary_of_the_flat_settings_asks_for_retraining(tmp_path):
    write_json(tmp_path / "bnn" / "summary.json", {"settings": {"bnn_epochs": 10, "seed": 0}})
    with pytest.raises(ArtifactError, match="retrain the model"):
        model_training_settings(tmp_path, "bnn")
    write_json(tmp_path / "gp" / "summary.json", {"settings": TrainingSettings().for_kind("gp")})
    assert model_training_settings(tmp_path, "gp") == TrainingSettings()
