"""Strict settings: fixed-length tuple fields (the calibrated gammas) round-trip."""

import pytest

from bayesmpc.case_studies.wwtp.closed_loop import ClosedLoopSettings
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.errors import ConfigError


def test_calibrated_pairs_round_trip_through_a_plain_dict():
    # (name, gamma) pairs are tuple[str, float]: each element has its own type
    cl = ClosedLoopSettings(calibrated=(("smpc-gp", 1.0), ("smpc-bnn", 2.0)))
    config = CaseStudyConfig(closed_loop=cl)
    again = CaseStudyConfig.from_dict(config.to_dict())
    assert again.closed_loop.calibrated == (("smpc-gp", 1.0), ("smpc-bnn", 2.0))
    assert again.closed_loop.multiplier("smpc-bnn", 1.0) == 2.0
    assert again.closed_loop.multiplier("smpc-true", 1.5) == 1.5


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        (["smpc-gp"], "expected 2 elements"),
        (["smpc-gp", "one"], r"calibrated\[0\]\[1\]: expected a number"),
        ([1.0, 1.0], r"calibrated\[0\]\[0\]: expected a string"),
    ],
)
def test_bad_calibrated_entry_names_the_element(entry, message):
    with pytest.raises(ConfigError, match=message):
        CaseStudyConfig.from_dict({"closed_loop": {"calibrated": [entry]}})


def test_a_partial_section_keeps_the_sections_own_defaults():
    """``[training.bnn] n_epochs = 5`` keeps the case study's BNN priors, not PBPSettings'."""
    default = CaseStudyConfig().training.bnn
    assert default != type(default)()  # the section's default is not the class's
    cfg = CaseStudyConfig.from_dict({"training": {"bnn": {"n_epochs": 5}}})
    assert cfg.training.bnn == default.replace(n_epochs=5)
    rows = {name: value for name, value, _ in CaseStudyConfig.describe()}
    assert rows["training.bnn.n_epochs"] == default.n_epochs
    assert rows["training.bnn.noise_prior"] == default.noise_prior
