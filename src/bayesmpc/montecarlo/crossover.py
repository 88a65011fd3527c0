"""Medians of per-step times with bootstrap intervals, and the size where a curve crosses a level.

Used by computation-time studies (e.g. the case study's, in ``bayesmpc reproduce``): the step time
of the stochastic MPC with an exact GP grows with the GP's training points n, the
BNN's does not; the *crossover* is the size from which on the GP costs more.

- :func:`median_summary`: median, quartiles, 90th percentile and a percentile-
  bootstrap interval of the median of one sample of step times.
- :func:`crossover_size`: the crossover of a curve ``m(n)`` (medians at sizes ``n``)
  with a level ``b``, interpolated linearly in ``(log n, log m)`` between the two sizes
  that bracket it. With several crossings it is the last upward one: the smallest
  size from which on the curve stays above ``b``.
- :func:`bootstrap_crossover`: its spread, by resampling every size's step times and
  the reference's with replacement and reading the crossover off each replicate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bayesmpc.validation import check_int, check_probability

CROSSED = "crossed"
"""The curve rises above the level between two measured sizes."""
ALWAYS_ABOVE = "above-at-every-size"
"""The curve is above the level at every measured size: the crossover is below them."""
NEVER_ABOVE = "not-within-sizes"
"""The curve ends at or below the level: no crossover within the measured sizes."""


def _samples(name: str, values: Any, minimum: int = 1) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or arr.size < minimum:
        raise ValueError(f"{name} must be a 1-D sequence of at least {minimum} value(s)")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must hold finite, non-negative times")
    return arr


def bootstrap_medians(
    samples: Sequence[float], resamples: int, rng: np.random.Generator
) -> np.ndarray:
    """Medians of ``resamples`` bootstrap resamples (with replacement) of ``samples``."""
    x = _samples("samples", samples)
    check_int("resamples", resamples, minimum=1)
    return np.median(x[rng.integers(0, x.size, size=(resamples, x.size))], axis=1)


def median_summary(
    samples: Sequence[float],
    resamples: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """Median of ``samples`` with its percentile-bootstrap interval, quartiles and p90.

    Returns ``{"median", "interval": [lo, hi], "q25", "q75", "p90", "mean", "n"}`` in
    the units of ``samples`` (e.g. ms). ``resamples`` bootstrap medians give the
    ``confidence`` interval; ``rng`` defaults to seed 0, so the result is reproducible.

    Example
    -------
    >>> from bayesmpc import median_summary
    >>> s = median_summary([3.0, 1.0, 2.0, 4.0, 10.0], resamples=200)  # step times [ms]
    >>> s["median"], s["q25"], s["q75"], s["n"]
    (3.0, 2.0, 4.0, 5)
    >>> s["interval"][0] <= s["median"] <= s["interval"][1]
    True
    """
    x = _samples("samples", samples)
    check_probability("confidence", confidence)
    rng = rng if rng is not None else np.random.default_rng(0)
    boot = bootstrap_medians(x, resamples, rng)
    alpha = 1 - confidence
    lo, hi = np.quantile(boot, [alpha / 2, 1 - alpha / 2])
    q25, q50, q75, p90 = np.percentile(x, [25, 50, 75, 90])
    return {
        "median": float(q50),
        "interval": [float(lo), float(hi)],
        "q25": float(q25),
        "q75": float(q75),
        "p90": float(p90),
        "mean": float(np.mean(x)),
        "n": int(x.size),
    }


@dataclass(frozen=True)
class Crossover:
    """Where a curve rises above a level: ``size`` (interpolated) or ``None``, and why."""

    status: str
    size: float | None = None

    def ordinal(self) -> float:
        """The size on the extended line: −inf below the sizes, +inf beyond them."""
        if self.status == ALWAYS_ABOVE:
            return -np.inf
        if self.status == NEVER_ABOVE:
            return np.inf
        assert self.size is not None
        return self.size


def _check_curve(sizes: Sequence[float], values: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(sizes, dtype=float)
    m = np.asarray(values, dtype=float)
    if n.ndim != 1 or n.size < 1 or m.shape != n.shape:
        raise ValueError(
            f"sizes and values must be 1-D of one length >= 1, got {n.shape} and {m.shape}"
        )
    if not np.all(np.isfinite(n)) or np.any(n <= 0) or np.any(np.diff(n) <= 0):
        raise ValueError(f"sizes must be positive and strictly increasing, got {n.tolist()}")
    if not np.all(np.isfinite(m)) or np.any(m <= 0):
        raise ValueError("values must be finite and > 0 (they are interpolated in log scale)")
    return n, m


def crossover_size(sizes: Sequence[float], values: Sequence[float], level: float) -> Crossover:
    """Smallest size from which on ``values`` stays above ``level`` (see the module doc).

    Between the bracketing sizes ``n_a < n_b`` with ``m_a <= level < m_b`` the size is
    ``exp(log n_a + (log level − log m_a) (log n_b − log n_a) / (log m_b − log m_a))``:
    exact for a power law ``m = c n^k`` through both points.
    """
    n, m = _check_curve(sizes, values)
    if not np.isfinite(level) or level <= 0:
        raise ValueError(f"level must be a finite number > 0, got {level}")
    below = np.flatnonzero(m <= level)
    if below.size == 0:
        return Crossover(ALWAYS_ABOVE)
    a = int(below[-1])
    if a == n.size - 1:
        return Crossover(NEVER_ABOVE)
    ln, lm = np.log(n[a : a + 2]), np.log(m[a : a + 2])
    frac = (np.log(level) - lm[0]) / (lm[1] - lm[0])
    return Crossover(CROSSED, float(np.exp(ln[0] + frac * (ln[1] - ln[0]))))


def bootstrap_crossover(
    sizes: Sequence[float],
    samples: Sequence[Sequence[float]],
    reference: Sequence[float],
    resamples: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """The crossover of the medians of ``samples`` (one sample per size) with the
    median of ``reference``, and its percentile-bootstrap interval.

    The crossover is the smallest size from which on the medians stay above the
    reference's, interpolated linearly in (log size, log time) between the two sizes
    that bracket it (``crossover_size`` of this module). Every replicate resamples
    each size's sample and the reference with replacement and reads it off. Returns
    ``{"status", "size", "interval": [lo, hi], "fraction": {status: share of
    replicates}, "resamples", "confidence"}``; an interval end is ``None`` where that
    quantile of the replicates lies below the smallest size (lower end) or beyond the
    largest (upper end). The status is ``"crossed"`` (``size`` interpolated),
    ``"above-at-every-size"`` or ``"not-within-sizes"`` (``size`` is ``None``). Sizes
    are in the caller's unit (e.g. training points), samples in one unit of time.

    Example
    -------
    Step times that double with the size cross a reference of 5 ms at n = 250:

    >>> from bayesmpc import bootstrap_crossover
    >>> samples = [[2.0, 2.1, 1.9], [4.0, 4.2, 3.8], [8.0, 8.4, 7.6]]  # [ms]
    >>> c = bootstrap_crossover([100, 200, 400], samples, [5.0, 5.1, 4.9], resamples=500)
    >>> c["status"], round(c["size"])
    ('crossed', 250)
    >>> c["interval"][0] < 250 < c["interval"][1]
    True
    """
    if len(samples) != len(sizes):
        raise ValueError(f"need one sample per size: {len(sizes)} sizes, {len(samples)} samples")
    check_int("resamples", resamples, minimum=1)
    check_probability("confidence", confidence)
    rng = rng if rng is not None else np.random.default_rng(0)
    groups = [_samples(f"samples[{i}]", s) for i, s in enumerate(samples)]
    ref = _samples("reference", reference)
    point = crossover_size(sizes, [np.median(g) for g in groups], float(np.median(ref)))
    boot = np.column_stack([bootstrap_medians(g, resamples, rng) for g in groups])
    boot_ref = bootstrap_medians(ref, resamples, rng)
    found = [crossover_size(sizes, row, level) for row, level in zip(boot, boot_ref, strict=True)]
    ordinals = np.array([c.ordinal() for c in found])
    alpha = 1 - confidence
    lo, hi = np.quantile(ordinals, [alpha / 2, 1 - alpha / 2], method="inverted_cdf")
    statuses = [c.status for c in found]
    return {
        "status": point.status,
        "size": point.size,
        "interval": [
            float(lo) if np.isfinite(lo) else None,
            float(hi) if np.isfinite(hi) else None,
        ],
        "fraction": {
            s: statuses.count(s) / resamples for s in (CROSSED, ALWAYS_ABOVE, NEVER_ABOVE)
        },
        "resamples": resamples,
        "confidence": confidence,
    }
