"""The computation-time study's figure: median step time against training points.

It draws the study's record (``run_dir/timing.json``, written by
:func:`~bayesmpc.case_studies.wwtp.timing.timing_study`): the exact and sparse GPs
against the BNN, times in ms, the window's start in days.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc import save_figure, styled_figure

FORMULATION_TITLES = {
    "exact": "exact learned mean (inlined in the NLP)",
    "linearized": "linearized learned mean (once per step)",
}
CLOCK_LABELS = {"cpu": "CPU time", "wall": "wall time"}


def _errorbars(entries: list[Mapping[str, Any]], formulation: str) -> tuple[np.ndarray, ...]:
    """x, median and (below, above) distances to the interval ends."""
    runs = [e["formulations"][formulation] for e in entries]
    x = np.array([e["n_points"] for e in entries], dtype=float)
    med = np.array([r["median_step_ms"] for r in runs])
    lo = np.array([r["interval_ms"][0] for r in runs])
    hi = np.array([r["interval_ms"][1] for r in runs])
    return x, med, np.vstack([med - lo, hi - med])


def crossover_label(c: Mapping[str, Any] | None) -> str | None:
    """'n ≈ 230 [190, 280]' (interval ends: '<' or '>' the sizes), or None without one."""
    if not c or c.get("size") is None:
        return None
    lo, hi = c["interval"]
    lo_s = f"{lo:.0f}" if lo is not None else "below the sizes"
    hi_s = f"{hi:.0f}" if hi is not None else "beyond the sizes"
    return f"n ≈ {c['size']:.0f} [{lo_s}, {hi_s}]"


def timing_figure(result: Mapping[str, Any]):
    """One panel per formulation: the exact GP's median step time (bootstrap interval)
    against its training points, the sparse GP, the BNN's level and the crossover."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

    formulations = list(result["formulations"])
    fig, axes = styled_figure(
        1, len(formulations), figsize=(5.2 * len(formulations), 4.6), sharey=True, squeeze=False
    )
    gp = sorted(result["gp"], key=lambda e: e["n_points"])
    sparse = sorted(result["sparse_gp"], key=lambda e: e["n_points"])
    bnn = result.get("bnn")
    sizes = sorted({e["n_points"] for e in [*gp, *sparse]})
    span = (min(sizes) / 1.3, max(sizes) * 1.3) if sizes else (1.0, 10.0)
    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    for ax, formulation in zip(axes[0], formulations, strict=True):
        if gp:
            x, med, err = _errorbars(gp, formulation)
            ax.errorbar(
                x,
                med,
                yerr=err,
                marker="o",
                ms=4,
                lw=1.5,
                capsize=3,
                color="C0",
                label="exact GP (random nested subsets)",
            )
        if sparse:
            x, med, err = _errorbars(sparse, formulation)
            ax.errorbar(
                x,
                med,
                yerr=err,
                marker="s",
                ms=5,
                lw=1.0,
                ls=":",
                capsize=3,
                color="C2",
                label=f"sparse GP ({result['sparse_n_inducing']} inducing points)",
            )
        if bnn:
            r = bnn["formulations"][formulation]
            ax.axhspan(*r["interval_ms"], color="C3", alpha=0.15, lw=0)
            ax.axhline(
                r["median_step_ms"],
                color="C3",
                ls="--",
                lw=1.5,
                label=f"BNN (trained on {bnn['n_points']} points; independent of n)",
            )
        c = (result.get("crossover") or {}).get(formulation)
        label = crossover_label(c)
        if label is not None:
            lo, hi = c["interval"]
            ax.axvspan(
                lo if lo is not None else span[0],
                hi if hi is not None else span[1],
                color="C1",
                alpha=0.12,
                lw=0,
            )
            ax.axvline(
                c["size"], color="C1", ls="-.", lw=1.2, label=f"crossover with the BNN: {label}"
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(*span)
        if sizes:
            ax.xaxis.set_major_locator(FixedLocator(_spread(sizes)))
            ax.xaxis.set_minor_locator(FixedLocator(sizes))
            ax.xaxis.set_major_formatter(plain)
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_major_formatter(plain)
        ax.set_xlabel("training points n of the learned model (log scale)")
        ax.set_title(FORMULATION_TITLES.get(formulation, formulation), fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
    clock = CLOCK_LABELS.get(result.get("clock", "cpu"), "time")
    axes[0][0].set_ylabel(f"median {clock} per step [ms] (log scale)")
    w = result["window"]
    fig.suptitle(
        f"Stochastic MPC ({result['solver']}, N = {result['horizon']}): {w['timed_steps']} steps "
        f"from t = {w['start_d']:g} d; bars: {result['settings']['confidence']:.0%} bootstrap "
        "interval of the median",
        fontsize=10,
    )
    return fig


def save_timing_figure(result: Mapping[str, Any], stem: str | os.PathLike) -> list[Path]:
    """:func:`timing_figure` as PNG and SVG at ``stem``."""
    return save_figure(timing_figure(result), stem)


def _spread(values: list[int], min_decades: float = 0.2) -> list[int]:
    """The values to label on a log axis: each at least ``min_decades`` from its larger
    neighbour, the largest always (the study's largest size matters most)."""
    kept: list[int] = []
    for v in sorted((v for v in values if v > 0), reverse=True):
        if not kept or np.log10(kept[-1]) - np.log10(v) >= min_decades:
            kept.append(v)
    return kept[::-1]
