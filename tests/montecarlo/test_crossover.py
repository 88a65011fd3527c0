"""Medians with bootstrap intervals, and the crossover read-off, on constructed numbers."""

from __future__ import annotations

import numpy as np
import pytest

from bayesmpc.montecarlo.crossover import (
    ALWAYS_ABOVE,
    CROSSED,
    NEVER_ABOVE,
    Crossover,
    bootstrap_crossover,
    crossover_size,
    median_summary,
)


def test_crossover_of_a_power_law_is_its_closed_form() -> None:
    # m = c n^2 through both bracketing sizes: log-log interpolation is exact,
    # n* = sqrt(level / c)
    c, level = 1e-3, 2.5
    sizes = [10, 25, 50, 100, 200]
    values = [c * n**2 for n in sizes]
    got = crossover_size(sizes, values, level)
    assert got.status == CROSSED
    assert got.size == pytest.approx(np.sqrt(level / c), rel=1e-12)  # 50 exactly
    # any exponent: m = 3 n^0.7 crosses 3 * 40^0.7 at n = 40
    got = crossover_size([10, 100], [3 * 10**0.7, 3 * 100**0.7], 3 * 40**0.7)
    assert got.size == pytest.approx(40.0, rel=1e-12)


def test_crossover_is_the_last_upward_crossing() -> None:
    # above at 20, below at 40, above from 80 on: the curve stays above from (40, 80)
    sizes, values = [10, 20, 40, 80, 160], [1.0, 3.0, 1.5, 4.0, 8.0]
    got = crossover_size(sizes, values, 2.0)
    expected = np.exp(np.log(40) + np.log(2.0 / 1.5) / np.log(4.0 / 1.5) * np.log(2))
    assert got.status == CROSSED and got.size == pytest.approx(expected, rel=1e-12)
    # touching the level counts as not above
    assert crossover_size([10, 20], [2.0, 3.0], 2.0).size == pytest.approx(10.0)


def test_no_crossover_within_the_sizes() -> None:
    assert crossover_size([10, 20, 40], [1.0, 2.0, 3.0], 5.0) == Crossover(NEVER_ABOVE)
    assert crossover_size([10, 20, 40], [6.0, 7.0, 8.0], 5.0) == Crossover(ALWAYS_ABOVE)
    assert Crossover(NEVER_ABOVE).ordinal() == np.inf
    assert Crossover(ALWAYS_ABOVE).ordinal() == -np.inf
    assert Crossover(CROSSED, 12.5).ordinal() == 12.5


def test_median_summary_of_known_samples() -> None:
    x = np.arange(1.0, 102.0)  # 1 .. 101: median 51, quartiles 26 and 76
    s = median_summary(x, resamples=4000, confidence=0.95, rng=np.random.default_rng(1))
    assert s["median"] == 51.0 and s["q25"] == 26.0 and s["q75"] == 76.0 and s["n"] == 101
    assert s["mean"] == 51.0 and s["p90"] == 91.0
    lo, hi = s["interval"]
    # the median of n uniform order statistics has sd ≈ range / (2 sqrt(n)) ≈ 5: a 95 %
    # interval of about ±10 around 51, generously bounded
    assert 35 < lo < 51 < hi < 67
    # a constant sample has a degenerate interval
    c = median_summary([4.0] * 10, resamples=200)
    assert c["interval"] == [4.0, 4.0] and c["median"] == 4.0


def test_bootstrap_crossover_brackets_the_point_estimate() -> None:
    rng = np.random.default_rng(0)
    sizes = [10, 25, 50, 100, 200, 400]
    samples = [1e-3 * n**2 * (1 + 0.05 * rng.standard_normal(25)) for n in sizes]
    reference = 2.5 * (1 + 0.05 * rng.standard_normal(25))
    out = bootstrap_crossover(sizes, samples, reference, 1000, 0.9, np.random.default_rng(2))
    assert out["status"] == CROSSED
    lo, hi = out["interval"]
    assert lo < out["size"] < hi
    assert lo > 40 and hi < 62  # true crossover 50; 5 % noise moves it by a few %
    assert out["fraction"][CROSSED] == 1.0
    # seeded: the same numbers give the same interval
    again = bootstrap_crossover(sizes, samples, reference, 1000, 0.9, np.random.default_rng(2))
    assert again == out


def test_bootstrap_crossover_without_one_has_open_ends() -> None:
    sizes = [10, 20, 40]
    flat = [np.full(10, 1.0), np.full(10, 1.1), np.full(10, 1.2)]
    out = bootstrap_crossover(sizes, flat, np.full(10, 5.0), 200)
    assert out["status"] == NEVER_ABOVE and out["size"] is None
    assert out["interval"] == [None, None] and out["fraction"][NEVER_ABOVE] == 1.0
    out = bootstrap_crossover(sizes, flat, np.full(10, 0.5), 200)
    assert out["status"] == ALWAYS_ABOVE and out["interval"] == [None, None]


@pytest.mark.parametrize(
    ("sizes", "values", "level", "match"),
    [
        ([10, 10], [1.0, 2.0], 1.5, "strictly increasing"),
        ([20, 10], [1.0, 2.0], 1.5, "strictly increasing"),
        ([0, 10], [1.0, 2.0], 1.5, "positive"),
        ([10, 20], [1.0], 1.5, "one length"),
        ([], [], 1.5, "one length"),
        ([10, 20], [0.0, 2.0], 1.5, "> 0"),
        ([10, 20], [1.0, np.nan], 1.5, "finite"),
        ([10, 20], [1.0, 2.0], 0.0, "level"),
        ([10, 20], [1.0, 2.0], np.inf, "level"),
    ],
)
def test_crossover_rejects_bad_curves(sizes, values, level, match) -> None:
    with pytest.raises(ValueError, match=match):
        crossover_size(sizes, values, level)


def test_statistics_reject_bad_samples() -> None:
    with pytest.raises(ValueError, match="samples must be a 1-D"):
        median_summary([])
    with pytest.raises(ValueError, match="non-negative"):
        median_summary([1.0, -1.0])
    with pytest.raises(ValueError, match="confidence"):
        median_summary([1.0, 2.0], confidence=1.0)
    with pytest.raises(ValueError, match="resamples"):
        median_summary([1.0, 2.0], resamples=0)
    with pytest.raises(ValueError, match="one sample per size"):
        bootstrap_crossover([10, 20], [[1.0]], [1.0])
    with pytest.raises(ValueError, match="reference must be"):
        bootstrap_crossover([10], [[1.0]], [])
