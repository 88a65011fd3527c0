"""The warm start of the next MPC step: the last plan moved one sampling interval in time.

On a uniform grid this is the plain shift by one stage (the last stage repeated). With
coarse stages (:mod:`bayesmpc.control.coarse`) a stage can span several intervals, and the
plain shift would move each coarse stage's values one whole coarse stage earlier; instead
node values (states, slacks, covariances and their multipliers) are interpolated linearly
at the nodes' new times and stage values (inputs, dynamics multipliers) held from the
stage the new one starts in. Where the grid changes resolution the plan's input is shaped
by the grid, not by time (the last fine stage's input differs from the coarse one after
it), so that stage keeps its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Shift:
    """A precomputed shift of a vector of length n: ``(1 − w) v[i0] + w v[i1]``."""

    i0: np.ndarray
    i1: np.ndarray
    w: np.ndarray

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return (1.0 - self.w) * v[self.i0] + self.w * v[self.i1]


def interval_later(stage_steps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each node and stage of the grid is one sampling interval later.

    ``stage_steps`` (N,) are the intervals each stage spans. Returns ``(j, w, j_stage)``:
    node k's new value is ``(1 − w_k) old[j_k] + w_k old[j_k + 1]`` (N+1 nodes, the last
    held) and stage k's is ``old[j_stage_k]``.

    Example
    -------
    >>> from bayesmpc.control.warm_start import interval_later
    >>> j, w, j_stage = interval_later([1, 1, 3, 3])  # nodes at 0, 1, 2, 5, 8
    >>> j.tolist(), w.round(3).tolist(), j_stage.tolist()
    ([1, 2, 2, 3, 3], [0.0, 0.0, 0.333, 0.333, 1.0], [1, 1, 2, 3])
    """
    steps = np.asarray(stage_steps, dtype=int)
    N = steps.size
    t = np.concatenate([[0.0], np.cumsum(steps, dtype=float)])  # node times, intervals
    target = np.minimum(t + 1.0, t[-1])
    j = np.clip(np.searchsorted(t, target, side="right") - 1, 0, N - 1)
    w = (target - t[j]) / (t[j + 1] - t[j])
    j_stage = np.clip(np.searchsorted(t[:-1], target[:-1], side="right") - 1, 0, N - 1)
    j_stage = np.where(steps[j_stage] != steps, np.arange(N), j_stage)
    return j, w, j_stage


def shift_of(stage_steps: np.ndarray, blocks: tuple[np.ndarray, ...], n: int) -> Shift:
    """The shift of a vector of length ``n`` whose per-stage index ``blocks`` (N+1 rows:
    node blocks; N rows: stage blocks) move one interval later; other entries stay."""
    j, w_node, j_stage = interval_later(stage_steps)
    N = j_stage.size
    i0, i1, w = np.arange(n), np.arange(n), np.zeros(n)
    for idx in blocks:
        if not idx.size or len(idx) < 2:
            continue
        rows = idx.reshape(len(idx), -1)
        if len(idx) == N + 1:
            i0[rows] = rows[j]
            i1[rows] = rows[j + 1]
            w[rows] = w_node[:, None]
        else:
            i0[rows] = i1[rows] = rows[j_stage]
    return Shift(i0, i1, w)


def plain_shift_of(blocks: tuple[np.ndarray, ...], n: int) -> Shift:
    """Every per-stage block one stage forward, the last held, whatever the grid (the
    shift :func:`shift_of` replaced; ``benchmarks/warm_start_check.py`` compares them)."""
    i0 = np.arange(n)
    for idx in blocks:
        if idx.size and len(idx) > 1:
            rows = idx.reshape(len(idx), -1)
            i0[rows[:-1]] = rows[1:]
    return Shift(i0, i0.copy(), np.zeros(n))
