"""Coarse stages: one OCP stage spanning ``m`` sampling intervals, its input held.

A horizon that must see far ahead (a slow plant, a disturbance that builds up over days)
costs decision variables, learned-model evaluations and solver time in proportion to its
stage count. With *stage multiplicities* ``m_k`` the stages near the present stay one
sampling interval long, where the applied input and the chance constraints are decided,
and later stages cover ``m_k`` intervals each: the prediction reaches
``dt · Σ m_k`` for ``N`` stages.

A coarse stage of a hybrid model ``x⁺ = f(x, u, p) + B (d(z) + w)`` is

    x_{k+1} = f^m(x_k, u_k, p_k) + B (m d(z_k) + w_1 + … + w_m),

``f^m`` the nominal step applied ``m`` times with ``u_k`` and ``p_k`` held. The learned
mismatch is taken at the stage's node for all ``m`` intervals, so its error is counted
``m`` times, fully correlated (variance ``m² Σ_d``), and the independent process noise
adds up (``m Σ_w``). That is exact for a constant mismatch and is first-order
accurate in how far the state moves within the stage; it is meant for the far part of
the horizon, whose only job is to keep the near plan from running into what lies
beyond a short horizon.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import TypeVar

import casadi as ca
import numpy as np

from bayesmpc.learning.base import symbol_type
from bayesmpc.validation import check_int

M = TypeVar("M")


def coarse_grid(fine: int, coarse: int = 0, factor: int = 1) -> tuple[int, ...]:
    """Stage multiplicities: ``fine`` stages of one interval, then ``coarse`` of ``factor``.

    Example
    -------
    >>> from bayesmpc import coarse_grid
    >>> coarse_grid(3, coarse=2, factor=4)
    (1, 1, 1, 4, 4)
    """
    check_int("fine", fine, minimum=1)
    check_int("coarse", coarse, minimum=0)
    check_int("factor", factor, minimum=1)
    return (1,) * fine + (factor,) * coarse


def check_stage_steps(stage_steps: tuple[int, ...] | list[int], horizon: int) -> np.ndarray:
    """Validated multiplicities (horizon,) of ints ≥ 1, the first 1; ``()`` means all 1."""
    if len(stage_steps) == 0:
        return np.ones(horizon, dtype=int)
    steps = np.asarray(stage_steps)
    if steps.shape != (horizon,) or not np.issubdtype(steps.dtype, np.integer):
        raise ValueError(
            f"stage_steps must be {horizon} integers (one per stage), got {list(stage_steps)}"
        )
    if np.any(steps < 1):
        raise ValueError(f"stage_steps entries must be >= 1, got {list(stage_steps)}")
    if steps[0] != 1:
        raise ValueError(
            "stage_steps[0] must be 1: the first stage's input is the one applied for one "
            f"sampling interval, got {int(steps[0])}"
        )
    return steps.astype(int)


def segments(steps: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs ``(m, start, stop)`` of equal multiplicity in ``steps``, in order."""
    out: list[tuple[int, int, int]] = []
    start = 0
    for k in range(1, len(steps) + 1):
        if k == len(steps) or steps[k] != steps[start]:
            out.append((int(steps[start]), start, k))
            start = k
    return out


def repeat_step(step: ca.Function, m: int) -> ca.Function:
    """``(x, u, p) -> step^m(x, u, p)``: ``step`` applied ``m`` times, ``u`` and ``p`` held.

    Example
    -------
    >>> import casadi as ca
    >>> from bayesmpc import repeat_step
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
    >>> step = ca.Function("f", [x, u, p], [0.5 * x + u])
    >>> float(repeat_step(step, 2)(4.0, 1.0, 0.0))  # 0.5 (0.5·4 + 1) + 1
    2.5
    """
    check_int("m", m, minimum=1)
    if m == 1:
        return step
    sizes = [step.sparsity_in(i).shape for i in range(3)]
    x, u, p = (ca.SX.sym(n, *s) for n, s in zip(("x", "u", "p"), sizes, strict=True))
    xk = x
    for _ in range(m):
        xk = step(xk, u, p)
    return ca.Function(f"{step.name()}_x{m}", [x, u, p], [xk], ["x", "u", "p"], ["x_next"])


def scaled_outputs(fn: ca.Function | None, m: int, powers: Sequence[int]) -> ca.Function | None:
    """``fn`` (one input) with output ``i`` multiplied by ``m**powers[i]``; None stays None.

    A learned mismatch counted ``m`` times, correlated, has mean ``m μ_d``, variance
    ``m² σ_d²`` and Jacobian ``m ∇μ_d``: powers ``(1, 2)`` for ``mismatch``, ``(1, 2, 1)``
    for ``mismatch_gradient``, ``(1,)`` for ``mismatch_mean``.
    """
    if fn is None:
        return None
    if len(powers) != fn.n_out():
        raise ValueError(f"powers must give one exponent per output ({fn.n_out()}), got {powers}")
    z = symbol_type(fn).sym("z", fn.sparsity_in(0))
    outs = fn(z)
    outs = [outs] if fn.n_out() == 1 else outs
    return ca.Function(
        f"{fn.name()}_x{m}",
        [z],
        [m**k * out for k, out in zip(powers, outs, strict=True)],
        fn.name_in(),
        fn.name_out(),
    )


def scaled_batch(batch, m: int):
    """A batched mismatch (``mismatch_batch``: mean, Jacobian, variance) counted ``m``
    times, as :func:`scaled_outputs`; None stays None."""
    if batch is None:
        return None

    def scaled(Z):
        terms = batch(Z)
        if terms is None:
            return None
        mean, jac, var = terms
        return m * mean, m * jac, m**2 * var

    return scaled


LEARNED_OUTPUT_POWERS: dict[str, tuple[int, ...]] = {
    "mismatch": (1, 2),
    "mismatch_gradient": (1, 2, 1),
    "mismatch_mean": (1,),
}
"""The learned-function fields of a model or propagation and the power of ``m`` that each
output takes over a coarse stage (:func:`scaled_outputs`); absent fields are skipped."""


def coarsened(model: M, m: int) -> M:
    """A hybrid model or its propagation over one coarse stage of ``m`` intervals.

    ``model`` is a :class:`~bayesmpc.HybridModel` or a
    :class:`~bayesmpc.control.propagation.CovariancePropagation` (both hold ``nominal``,
    ``mismatch`` and ``sigma_w``); the copy has ``f^m``, ``m μ_d`` with variance
    ``m² σ_d²`` and ``m σ_w`` (see the module docstring). ``m = 1`` returns ``model``.
    """
    check_int("m", m, minimum=1)
    if m == 1:
        return model
    fields = {f.name for f in dataclasses.fields(model)}  # type: ignore[arg-type]
    changes: dict = dict(
        nominal=repeat_step(model.nominal, m),  # type: ignore[attr-defined]
        sigma_w=m * np.asarray(model.sigma_w, dtype=float),  # type: ignore[attr-defined]
        mismatch_batch=scaled_batch(model.mismatch_batch, m),  # type: ignore[attr-defined]
    )
    for name, powers in LEARNED_OUTPUT_POWERS.items():
        if name in fields:
            changes[name] = scaled_outputs(getattr(model, name), m, powers)
    return dataclasses.replace(model, **changes)  # type: ignore[type-var]


class StagewiseTerms:
    """One callable of whole-horizon columns from per-segment plan-terms callables.

    ``parts`` are ``(start, stop, fn)`` covering stages ``0 … N−1`` in order, each ``fn``
    mapping the columns ``start:stop`` of every input to the same columns of every
    output (e.g. :meth:`CovariancePropagation.plan_terms` of each multiplicity).
    Inputs of one column (the same at every stage) are passed to every part as they are.
    """

    def __init__(self, parts: list[tuple[int, int, Callable[..., tuple[np.ndarray, ...]]]]):
        self.parts = parts

    def __call__(self, *args: np.ndarray) -> tuple[np.ndarray, ...]:
        outs = [
            fn(*[a if a.ndim < 2 or a.shape[1] == 1 else a[:, start:stop] for a in args])
            for start, stop, fn in self.parts
        ]
        return tuple(np.hstack(cols) for cols in zip(*outs, strict=True))
