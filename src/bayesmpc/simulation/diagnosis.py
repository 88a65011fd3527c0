"""Why a chance constraint was violated, and how well the one-step predictions were calibrated.

For a closed loop with a (soft) constraint ``lo ≤ x ≤ hi`` on one state and the
controller's own plan recorded at every step (``Trajectory.predicted_next``,
``predicted_next_std``, ``slack_next``):

- a violation of ``x_{k+1}`` is **planned** if the plan made at step ``k`` already
  used slack at its first predicted stage (the optimizer chose to leave the tightened
  band), and **unplanned** if the plan was inside and the realized state was not;
- the standardized one-step prediction error ``z = (x_{k+1} − μ_1) / σ_1`` is N(0, 1)
  if the propagated uncertainty is calibrated; its central-interval coverage and its
  probability integral transform (PIT, ``Φ(z)``) histogram say how far it is off.

Every count is additive over runs, so campaign summaries add them up.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

PIT_BINS = 10
COVERAGE_LEVELS = (0.9, 0.99)
SLACK_TOLERANCE = 1e-6
"""Slack (in the state's units) above which a plan counts as leaving the tightened band."""


def classify_violations(
    x_next: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    slack_next: np.ndarray,
    tolerance: float = SLACK_TOLERANCE,
) -> dict[str, int]:
    """Counts of violations of ``lo ≤ x_next ≤ hi`` by edge and by planned/unplanned.

    All arrays are (n,): the realized next state, the bounds at its time, and the slack
    the controller planned for that stage (NaN: the controller did not say; such a
    violation counts as unplanned). States and bounds share the state's units; the
    slack is in the units the controller reports (a slack above ``tolerance`` marks the
    violation as planned).

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import classify_violations
    >>> counts = classify_violations(
    ...     x_next=np.array([0.5, 1.5, 2.5, 0.2]), lo=np.ones(4), hi=np.full(4, 2.0),
    ...     slack_next=np.array([0.0, 0.0, 0.3, np.nan]),
    ... )
    >>> counts["violations_lower"], counts["violations_upper"], counts["planned_upper"]
    (2, 1, 1)
    """
    x_next, lo, hi, slack = (
        np.asarray(a, dtype=float).ravel() for a in (x_next, lo, hi, slack_next)
    )
    if not (x_next.shape == lo.shape == hi.shape == slack.shape):
        raise ValueError(
            f"x_next, lo, hi and slack_next must have one shape, got "
            f"{x_next.shape}, {lo.shape}, {hi.shape}, {slack.shape}"
        )
    below, above = x_next < lo, x_next > hi
    planned = np.nan_to_num(slack, nan=0.0) > tolerance
    return {
        "violations_lower": int(below.sum()),
        "violations_upper": int(above.sum()),
        "planned_lower": int((below & planned).sum()),
        "planned_upper": int((above & planned).sum()),
        "unplanned_lower": int((below & ~planned).sum()),
        "unplanned_upper": int((above & ~planned).sum()),
        "planned_steps": int(planned.sum()),
    }


def standardized_errors(
    x_next: np.ndarray, predicted: np.ndarray, predicted_std: np.ndarray
) -> np.ndarray:
    """``z = (x_next − μ) / σ`` where σ > 0 and everything is finite; others dropped.

    ``x_next`` (realized next states), ``predicted`` (μ, the one-step predicted means)
    and ``predicted_std`` (σ) share the state's units and are raveled; ``z`` is
    dimensionless, of length at most theirs.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import standardized_errors
    >>> standardized_errors([1.0, 2.0, 3.0, 4.0], [0.0, 2.0, 1.0, np.nan], [0.5, 0.0, 1.0, 1.0])
    array([2., 2.])
    """
    x, mu, sd = (np.asarray(a, dtype=float).ravel() for a in (x_next, predicted, predicted_std))
    keep = np.isfinite(x) & np.isfinite(mu) & np.isfinite(sd) & (sd > 0)
    return (x[keep] - mu[keep]) / sd[keep]


def calibration_counts(z: np.ndarray) -> dict[str, Any]:
    """Additive calibration statistics of standardized errors ``z``.

    ``n``, ``sum_z``, ``sum_z2``, ``pit_counts`` (histogram of Φ(z) in
    ``PIT_BINS`` equal bins) and, per level in ``COVERAGE_LEVELS``, how many ``z`` fell
    inside the central interval ``|z| ≤ Φ⁻¹((1 + level)/2)`` (``inside_90``,
    ``inside_99``) and beyond its lower and upper end (``below_90``, ``above_90``, …).
    Counts are integers; ``sum_z`` and ``sum_z2`` are dimensionless.

    Example
    -------
    >>> from bayesmpc import calibration_counts
    >>> c = calibration_counts([-3.0, 0.0, 0.1, 2.0])
    >>> c["n"], c["inside_90"], c["below_90"], c["above_90"], c["inside_99"]
    (4, 2, 1, 1, 3)
    >>> c["pit_counts"]
    [1, 0, 0, 0, 0, 2, 0, 0, 0, 1]
    """
    z = np.asarray(z, dtype=float).ravel()
    counts, _ = np.histogram(ndtr(z), bins=PIT_BINS, range=(0.0, 1.0))
    out: dict[str, Any] = {
        "n": int(z.size),
        "sum_z": float(z.sum()),
        "sum_z2": float((z**2).sum()),
        "pit_counts": counts.astype(int).tolist(),
    }
    for level in COVERAGE_LEVELS:
        q = ndtri(0.5 + level / 2)
        tag = f"{round(100 * level)}"
        out[f"inside_{tag}"] = int(np.sum(np.abs(z) <= q))
        out[f"below_{tag}"] = int(np.sum(z < -q))
        out[f"above_{tag}"] = int(np.sum(z > q))
    return out


def merge_counts(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Add up :func:`calibration_counts` (or :func:`classify_violations`) dicts.

    Numbers are added key by key and lists element by element (the lists of one key
    must have one length); a key missing from a part counts as 0.

    Example
    -------
    >>> from bayesmpc import calibration_counts, merge_counts
    >>> total = merge_counts([calibration_counts([0.0]), calibration_counts([5.0, -5.0])])
    >>> total["n"], total["inside_99"], total["pit_counts"]
    (3, 1, [1, 0, 0, 0, 0, 1, 0, 0, 0, 1])
    """
    out: dict[str, Any] = {}
    for part in parts:
        for key, value in part.items():
            if isinstance(value, list):
                prev = out.get(key, [0] * len(value))
                out[key] = [a + b for a, b in zip(prev, value, strict=True)]
            else:
                out[key] = out.get(key, 0) + value
    return out


def calibration_summary(counts: dict[str, Any]) -> dict[str, Any]:
    """Mean and std of z, coverage per level and the PIT histogram from merged counts.

    ``counts`` as :func:`calibration_counts` or :func:`merge_counts` return them;
    ``{"n": 0}`` if there are none. Mean and std are dimensionless (N(0, 1) if the
    predictions are calibrated); coverages and PIT frequencies are fractions.

    Example
    -------
    >>> from bayesmpc import calibration_counts, calibration_summary
    >>> s = calibration_summary(calibration_counts([-1.0, 1.0, 0.0, 3.0]))
    >>> s["mean"], round(s["std"], 3), s["coverage_90"], s["above_90"]
    (0.75, 1.479, 0.75, 0.25)
    >>> calibration_summary({})
    {'n': 0}
    """
    n = counts.get("n", 0)
    if not n:
        return {"n": 0}
    mean = counts["sum_z"] / n
    summary: dict[str, Any] = {
        "n": n,
        "mean": mean,
        "std": float(np.sqrt(max(counts["sum_z2"] / n - mean**2, 0.0))),
        "pit_frequencies": [c / n for c in counts["pit_counts"]],
    }
    for level in COVERAGE_LEVELS:
        tag = f"{round(100 * level)}"
        summary[f"coverage_{tag}"] = counts[f"inside_{tag}"] / n
        summary[f"below_{tag}"] = counts[f"below_{tag}"] / n
        summary[f"above_{tag}"] = counts[f"above_{tag}"] / n
    return summary
