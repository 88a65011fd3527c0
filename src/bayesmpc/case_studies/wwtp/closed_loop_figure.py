"""The closed-loop figure: biomass over time with the band, and a zoom on the lower edge."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bayesmpc import styled_figure
from bayesmpc.case_studies.wwtp.plant import WWTPSettings, funnel_bounds


def closed_loop_figure(wwtp: WWTPSettings, trajectories: Mapping[str, object]):
    """X(t) of every controller with the band shaded, an inset near the lower edge, and F(t)."""
    fig, (ax, ax_u) = styled_figure(
        2, 1, figsize=(8.0, 6.0), sharex=True, gridspec_kw={"height_ratios": [2.2, 1]}
    )
    first = next(iter(trajectories.values()))
    t = first.t
    start = wwtp.funnel.start_time
    tb = t[t >= start]
    if tb.size == 0:  # the loop ends before the band starts: no band, no zoom
        return _without_band(fig, ax, ax_u, trajectories, wwtp)
    lo, hi = funnel_bounds(wwtp, tb)
    ax.fill_between(tb, lo, hi, color="0.85", label="biomass band", zorder=0)
    ax.axhline(wwtp.x_ref[0], color="0.4", ls=":", lw=1, label="$X_{ref}$")
    inset = ax.inset_axes([0.45, 0.08, 0.52, 0.45])
    inset.fill_between(tb, lo, hi, color="0.85", zorder=0)
    inset.plot(tb, lo, color="k", lw=1.2, label="lower edge")
    for name, traj in trajectories.items():
        (line,) = ax.plot(traj.t, traj.x[:, 0], lw=1.3, label=name)
        inset.plot(traj.t, traj.x[:, 0], lw=1.1, color=line.get_color())
        ax_u.step(traj.t[:-1], traj.u[:, 0], where="post", lw=1.1, color=line.get_color())
    ax.set_ylim(max(0.0, float(np.min(lo)) - 150), float(np.max(hi)) + 40)
    inset.set_xlim(start, t[-1])
    inset.set_ylim(float(np.min(lo)) - 12, float(np.min(lo)) + 25)
    inset.set_title("zoom: lower band edge", fontsize=8)
    inset.tick_params(labelsize=7)
    ax.indicate_inset_zoom(inset, edgecolor="0.3")
    ax.set_ylabel("biomass X [mg/L]")
    ax.legend(loc="upper left", ncol=2, fontsize=8)
    ax_u.set_ylabel("flow F [L/d]")
    ax_u.set_xlabel("time [d]")
    ax.set_title("Closed loop: biomass and the chance-constrained band (same noise for all)")
    return fig


def _without_band(fig, ax, ax_u, trajectories: Mapping[str, object], wwtp: WWTPSettings):
    ax.axhline(wwtp.x_ref[0], color="0.4", ls=":", lw=1, label="$X_{ref}$")
    for name, traj in trajectories.items():
        (line,) = ax.plot(traj.t, traj.x[:, 0], lw=1.3, label=name)
        ax_u.step(traj.t[:-1], traj.u[:, 0], where="post", lw=1.1, color=line.get_color())
    ax.set_ylabel("biomass X [mg/L]")
    ax.legend(loc="upper left", ncol=2, fontsize=8)
    ax_u.set_ylabel("flow F [L/d]")
    ax_u.set_xlabel("time [d]")
    ax.set_title(
        f"Closed loop: biomass (ends before the band starts at {wwtp.funnel.start_time:g} d)"
    )
    return fig
