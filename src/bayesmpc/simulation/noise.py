"""Seeded process-noise sequences."""

from __future__ import annotations

import numpy as np

from bayesmpc.validation import check_int


def gaussian_noise(seed: int, steps: int, std: np.ndarray) -> np.ndarray:
    """(steps, n) independent zero-mean Gaussian noise with per-column ``std``.

    The sequence is drawn from its own ``numpy.random.default_rng(seed)`` stream, so
    the same seed gives the same noise whatever else uses randomness. ``std`` (n,), in
    the units of the noise (e.g. the state it is added to), finite and >= 0.

    Example
    -------
    >>> import numpy as np
    >>> from bayesmpc import gaussian_noise
    >>> w = gaussian_noise(seed=7, steps=1000, std=[1.0, 0.0])
    >>> w.shape, bool(abs(w[:, 0].std() - 1.0) < 0.1), bool(np.all(w[:, 1] == 0.0))
    ((1000, 2), True, True)
    >>> bool(np.array_equal(w, gaussian_noise(7, 1000, [1.0, 0.0])))
    True
    """
    steps = check_int("steps", steps, minimum=0)
    std = np.asarray(std, dtype=float).ravel()
    if np.any(std < 0) or not np.all(np.isfinite(std)):
        raise ValueError(f"std must be finite and >= 0, got {std}")
    return np.random.default_rng(seed).standard_normal((steps, std.size)) * std
