"""Binomial proportions with 95 % Wilson score and Clopper–Pearson (exact) intervals,
and a run-level (cluster) bootstrap interval for rates pooled over correlated steps."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats

from bayesmpc.validation import check_int

CONFIDENCE = 0.95
"""The confidence level of every interval unless told otherwise (a probability).

Example
-------
>>> from bayesmpc import CONFIDENCE, proportion, wilson_interval
>>> proportion(3, 10)["wilson"] == list(wilson_interval(3, 10, CONFIDENCE))
True
"""


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k/n`` (no continuity correction).

    ``k`` successes of ``n`` trials; ``confidence`` in (0, 1). Returns ``(low, high)``
    as proportions (not per cent).

    Example
    -------
    >>> from bayesmpc import wilson_interval
    >>> [round(b, 4) for b in wilson_interval(100, 200)]
    [0.4314, 0.5686]
    """
    _check_counts(k, n)
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    p = k / n
    denom = 1 + z**2 / n
    center = (p + z**2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    lo = 0.0 if k == 0 else max(0.0, center - half)  # exact ends, no rounding residue
    hi = 1.0 if k == n else min(1.0, center + half)
    return lo, hi


def clopper_pearson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Clopper–Pearson (exact, conservative) interval of ``k/n`` from Beta quantiles.

    ``k`` successes of ``n`` trials; ``confidence`` in (0, 1). Returns ``(low, high)``
    as proportions; the interval covers the true proportion with at least
    ``confidence`` whatever it is.

    Example
    -------
    >>> from bayesmpc import clopper_pearson_interval
    >>> low, high = clopper_pearson_interval(2000, 2000)
    >>> round(low, 5), high
    (0.99816, 1.0)
    """
    _check_counts(k, n)
    alpha = 1 - confidence
    lo = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def _check_counts(k: int, n: int) -> None:
    check_int("n", n, minimum=1)
    check_int("k", k, minimum=0)
    if k > n:
        raise ValueError(f"k must be <= n, got k={k}, n={n}")


def proportion(k: int, n: int, confidence: float = CONFIDENCE) -> dict[str, Any]:
    """Estimate ``k/n`` with its Wilson and Clopper–Pearson intervals (``None`` if n = 0).

    ``k`` successes of ``n`` trials; ``confidence`` in (0, 1). A JSON-ready dict:
    ``k``, ``n``, ``estimate``, ``wilson`` and ``clopper_pearson`` (``[low, high]``),
    all proportions (not per cent).

    Example
    -------
    >>> from bayesmpc import proportion
    >>> p = proportion(100, 200)
    >>> p["estimate"], [round(b, 4) for b in p["wilson"]]
    (0.5, [0.4314, 0.5686])
    >>> proportion(0, 0)["estimate"] is None
    True
    """
    if n == 0:
        return {"k": int(k), "n": 0, "estimate": None, "wilson": None, "clopper_pearson": None}
    return {
        "k": int(k),
        "n": int(n),
        "estimate": k / n,
        "wilson": list(wilson_interval(k, n, confidence)),
        "clopper_pearson": list(clopper_pearson_interval(k, n, confidence)),
    }


BOOTSTRAP_SAMPLES = 10_000
BOOTSTRAP_SEED = 20_240_101


def run_bootstrap_interval(
    counts: Sequence[int],
    totals: Sequence[int],
    confidence: float = CONFIDENCE,
    samples: int = BOOTSTRAP_SAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float] | None:
    """Percentile bootstrap over runs of the pooled rate ``Σ counts / Σ totals``.

    Steps within one closed loop are correlated (a violation tends to last several
    steps), so intervals that treat steps as independent are too narrow. Resampling
    whole runs (a cluster bootstrap) keeps each run's correlation intact. Seeded, so
    the same counts give the same interval; ``None`` if no run has steps.

    Example
    -------
    >>> from bayesmpc import run_bootstrap_interval
    >>> low, high = run_bootstrap_interval([0, 0, 12, 0], [161, 161, 161, 161])
    >>> low == 0.0 and high > 12 / 644  # one bad run: wider than the pooled binomial
    True
    """
    k = np.asarray(counts, dtype=float)
    n = np.asarray(totals, dtype=float)
    if k.shape != n.shape or k.ndim != 1:
        raise ValueError(f"counts and totals must be 1-D of one length, got {k.shape}, {n.shape}")
    if np.any(k < 0) or np.any(k > n):
        raise ValueError("counts must satisfy 0 <= counts <= totals")
    if n.sum() == 0:
        return None
    check_int("samples", samples, minimum=1)
    idx = np.random.default_rng(seed).integers(0, k.size, size=(samples, k.size))
    num, den = k[idx].sum(axis=1), n[idx].sum(axis=1)
    rates = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    alpha = 1 - confidence
    lo, hi = np.quantile(rates, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)
