"""Violation classification and calibration counts on constructed trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from bayesmpc.simulation.diagnosis import (
    calibration_counts,
    calibration_summary,
    classify_violations,
    merge_counts,
    standardized_errors,
)


def test_violations_are_classified_by_edge_and_plan():
    x_next = np.array([5.0, -1.0, 11.0, 12.0, 0.5, -2.0])
    lo, hi = np.zeros(6), np.full(6, 10.0)
    slack = np.array([0.0, 0.3, 0.0, 2.0, 1.0, np.nan])  # NaN: the controller did not say
    c = classify_violations(x_next, lo, hi, slack)
    assert c == {
        "violations_lower": 2,
        "violations_upper": 2,
        "planned_lower": 1,  # step 1: the plan already used slack
        "planned_upper": 1,  # step 3
        "unplanned_lower": 1,  # step 5 (no plan information)
        "unplanned_upper": 1,  # step 2: the plan was inside, the state was not
        "planned_steps": 3,  # steps 1, 3 and 4 (4 stayed inside despite its slack)
    }
    with pytest.raises(ValueError, match="one shape"):
        classify_violations(x_next, lo[:3], hi, slack)


def test_standardized_errors_drop_missing_predictions():
    z = standardized_errors(
        np.array([1.0, 2.0, 3.0, 4.0]),
        np.array([0.0, np.nan, 3.0, 2.0]),
        np.array([2.0, 1.0, 0.0, 1.0]),
    )
    np.testing.assert_allclose(z, [0.5, 2.0])


def test_calibration_of_standard_normal_errors():
    z = np.random.default_rng(0).standard_normal(40_000)
    half = len(z) // 2
    s = calibration_summary(
        merge_counts([calibration_counts(z[:half]), calibration_counts(z[half:])])
    )
    assert s["n"] == 40_000
    assert s["mean"] == pytest.approx(0.0, abs=0.02) and s["std"] == pytest.approx(1.0, abs=0.02)
    # binomial standard errors: sqrt(0.9 * 0.1 / 4e4) = 0.0015, sqrt(0.99 * 0.01 / 4e4) = 0.0005
    assert s["coverage_90"] == pytest.approx(0.90, abs=0.006)
    assert s["coverage_99"] == pytest.approx(0.99, abs=0.002)
    np.testing.assert_allclose(s["pit_frequencies"], 0.1, atol=0.006)
    wide = calibration_summary(calibration_counts(2.0 * z))  # σ underestimated twice over
    assert wide["coverage_90"] == pytest.approx(2 * norm.cdf(norm.ppf(0.95) / 2) - 1, abs=0.01)
    assert calibration_summary({"n": 0}) == {"n": 0}
