"""Reusable figures: consistent style, labelled axes with units, legends.

Importing this module leaves matplotlib's backend alone (a notebook keeps its inline
backend; without a display matplotlib falls back to Agg by itself). The ``bayesmpc``
command selects Agg for the figures it writes, unless ``MPLBACKEND`` says otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib.pyplot as plt

# imported at run time (pyplot has loaded both) so that the API reference can resolve
# the annotations of the exported figures
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

STYLE = {
    "figure.dpi": 110,
    "savefig.dpi": 150,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "font.size": 10,
    "legend.frameon": False,
}


def styled_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """A figure and its axes in the house style: :func:`matplotlib.pyplot.subplots` with
    constrained layout, a light grid, no top or right spines.

    ``nrows``, ``ncols`` and ``kwargs`` (``figsize`` in inches, ``sharex``, ...) are
    those of ``plt.subplots``; :func:`save_figure` saves in the same style.

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> from bayesmpc import styled_figure
    >>> fig, (top, bottom) = styled_figure(2, 1, figsize=(6.0, 4.0), sharex=True)
    >>> _ = top.plot([0.0, 1.0, 2.0], [1.0, 0.5, 0.2])
    >>> top.get_ylabel(), len(fig.axes)
    ('', 2)
    >>> plt.close(fig)
    """
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(nrows, ncols, constrained_layout=True, **kwargs)
    return fig, axes


def _label(name: str, units: dict[str, str]) -> str:
    return f"{name} [{units[name]}]" if name in units else name


def trajectory_figure(
    trajectories: Sequence,
    units: dict[str, str],
    time_unit: str = "d",
    labels: Sequence[str] | None = None,
):
    """States, inputs and parameters of one or more trajectories over time."""
    first = trajectories[0]
    names = [*first.state_names, *first.input_names, *first.param_names]
    fig, axes = styled_figure(len(names), 1, sharex=True, figsize=(7.5, 1.9 * len(names)))
    axes = list(axes) if len(names) > 1 else [axes]
    labels = list(labels) if labels is not None else [f"run {i}" for i in range(len(trajectories))]
    for traj, label in zip(trajectories, labels, strict=True):
        series = [*traj.x.T, *traj.u.T, *traj.p.T]
        for i, (ax, y) in enumerate(zip(axes, series, strict=True)):
            t = traj.t if i < len(traj.state_names) else traj.t[:-1]
            drawstyle = "default" if i < len(traj.state_names) else "steps-post"
            ax.plot(t, y, label=label, drawstyle=drawstyle, lw=1.2)
    for ax, name in zip(axes, names, strict=True):
        ax.set_ylabel(_label(name, units))
    axes[-1].set_xlabel(f"time [{time_unit}]")
    if len(trajectories) > 1:
        axes[0].legend(loc="best")
    return fig


def campaign_figure(
    rates: dict[str, tuple[float, float, float]],
    trajectories: dict,
    t,
    lower_edge=None,
    *,
    target: float,
    ylabel: str,
    time_unit: str = "d",
    percentiles: tuple[float, float] = (5.0, 95.0),
):
    """Monte Carlo campaign: violation rates against the target, the output's spread.

    ``rates[name] = (estimate, low, high)`` are step violation rates (fractions) with
    their interval; ``trajectories[name]`` is an array (runs, len(t)) of the constrained
    output at times ``t`` (in ``time_unit``); ``lower_edge`` (len(t),) is its lower
    bound, in the same unit; ``ylabel`` names the output and its unit. Left: rate and
    interval per controller against the ``target`` line (in %). Right: median and
    ``percentiles`` band of the output per controller over time.

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> import numpy as np
    >>> from bayesmpc import campaign_figure, wilson_interval
    >>> rates = {"smpc": (8 / 200, *wilson_interval(8, 200))}
    >>> runs = 1.0 + 0.1 * np.random.default_rng(0).standard_normal((20, 6))
    >>> fig = campaign_figure(rates, {"smpc": runs}, np.arange(6.0), np.full(6, 0.8),
    ...                       target=0.05, ylabel="x [m]", time_unit="s")
    >>> [ax.get_ylabel() for ax in fig.axes]
    ['step violation rate [%] (95 % interval)', 'x [m]']
    >>> plt.close(fig)
    """
    import numpy as np

    fig, (ax_rate, ax_x) = styled_figure(1, 2, figsize=(11.0, 4.2))
    names = list(rates)
    est = np.array([rates[n][0] for n in names]) * 100
    low = np.array([rates[n][1] for n in names]) * 100
    high = np.array([rates[n][2] for n in names]) * 100
    colors = {n: f"C{i}" for i, n in enumerate(dict.fromkeys([*names, *trajectories]))}
    for i, n in enumerate(names):
        ax_rate.errorbar(
            i,
            est[i],
            yerr=[[max(est[i] - low[i], 0.0)], [max(high[i] - est[i], 0.0)]],
            fmt="o",
            capsize=4,
            color=colors[n],
            label=n,
        )
    ax_rate.axhline(100 * target, color="k", ls="--", lw=1, label=f"target {100 * target:g} %")
    ax_rate.set_xticks(range(len(names)), names, rotation=20, ha="right")
    ax_rate.set_xlabel("controller")
    ax_rate.set_ylabel("step violation rate [%] (95 % interval)")
    ax_rate.set_ylim(bottom=0)
    ax_rate.legend(loc="best", fontsize=8)
    t = np.asarray(t, dtype=float)
    lo_p, hi_p = percentiles
    for n, y in trajectories.items():
        y = np.atleast_2d(np.asarray(y, dtype=float))
        lo, mid, hi = np.percentile(y, [lo_p, 50.0, hi_p], axis=0)
        ax_x.fill_between(
            t, lo, hi, color=colors[n], alpha=0.25, lw=0, label=f"{n} {lo_p:g}–{hi_p:g} %"
        )
        ax_x.plot(t, mid, color=colors[n], lw=1.2, label=f"{n} median")
    if lower_edge is not None:
        ax_x.plot(
            t,
            np.asarray(lower_edge, dtype=float),
            color="k",
            ls="--",
            lw=1,
            label="lower band edge",
        )
    ax_x.set_xlabel(f"time [{time_unit}]")
    ax_x.set_ylabel(ylabel)
    ax_x.legend(loc="best", fontsize=7, ncol=2)
    return fig


def save_figure(fig: Figure, stem: str | os.PathLike) -> list[Path]:
    """Save ``fig`` as ``<stem>.png`` and ``<stem>.svg`` (atomic writes) and close it.

    Returns the two paths. The layout is solved once, for the PNG, and reused for the SVG.

    Example
    -------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from bayesmpc import save_figure, styled_figure
    >>> fig, ax = styled_figure()
    >>> _ = ax.plot([0.0, 1.0], [0.0, 1.0])
    >>> [p.name for p in save_figure(fig, Path(tempfile.mkdtemp()) / "line")]
    ['line.png', 'line.svg']
    """
    import io

    from bayesmpc.io import atomic_write_bytes

    stem = Path(stem)
    paths = []
    for fmt in ("png", "svg"):
        buf = io.BytesIO()
        with plt.rc_context(STYLE):
            fig.savefig(buf, format=fmt)
        # the layout (in points, so the same at any dpi) is solved once, for the PNG
        fig.set_layout_engine("none")
        path = stem.with_suffix(f".{fmt}")
        atomic_write_bytes(path, buf.getvalue())
        paths.append(path)
    plt.close(fig)
    return paths


def calibration_figure(
    panels: Mapping[str, Mapping[str, tuple[ArrayLike, ArrayLike, float | None]]],
    titles: Mapping[str, str] | None = None,
    title: str = "Calibration on the test set",
) -> Figure:
    """Calibration curves (Kuleshov et al. 2018), one panel per output.

    ``panels[output][model] = (expected, observed, area)``: confidence levels, observed
    frequencies of F(y) <= level and the miscalibration area (or None). Each panel
    shows every model's curve and the ideal diagonal; the legend gives the areas.
    ``titles`` optionally maps an output to its panel title.

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> import numpy as np
    >>> from bayesmpc import calibration_curve, calibration_figure, miscalibration_area
    >>> y = np.random.default_rng(0).standard_normal(200)
    >>> expected, observed = calibration_curve(y, np.zeros(200), np.ones(200))
    >>> area = miscalibration_area(expected, observed)
    >>> fig = calibration_figure({"y": {"GP": (expected, observed, area)}}, {"y": "output y"})
    >>> [ax.get_title() for ax in fig.axes]
    ['output y']
    >>> plt.close(fig)
    """
    names = list(panels)
    fig, axes = styled_figure(1, len(names), figsize=(7.0, 4.0), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        ax.plot([0, 1], [0, 1], color="k", ls="--", lw=1, label="ideal")
        for i, (model, (expected, observed, area)) in enumerate(panels[name].items()):
            label = model if area is None else f"{model} (area {area:.3f})"
            ax.plot(expected, observed, color=f"C{i}", lw=1.6, label=label)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_title((titles or {}).get(name, f"output {name}"))
        ax.set_xlabel("expected confidence level p")
        ax.legend(loc="upper left", fontsize=8)
    axes[0][0].set_ylabel("observed fraction with F(y) ≤ p")
    fig.suptitle(title, fontsize=11)
    return fig


def _log_ticks(vmin: float, vmax: float) -> list[float]:
    """1-3-10 ticks within [vmin, vmax]."""
    ticks = [m * 10.0**e for e in range(-12, 13) for m in (1, 3)]
    return [v for v in ticks if vmin <= v <= vmax]


def std_heatmaps_figure(
    gx: ArrayLike,
    gy: ArrayLike,
    maps: Mapping[str, Mapping[str, ArrayLike]],
    points: ArrayLike | Mapping[str, tuple[ArrayLike, str]],
    xlabel: str,
    ylabel: str,
    units: str,
    point_label: str = "training points",
    log: bool = True,
    title: str = "Predictive standard deviation (latent, without noise)",
    markers: Mapping[str, tuple[ArrayLike, str]] | None = None,
    contour: Mapping[str, tuple[ArrayLike, float, str]] | None = None,
) -> Figure:
    """Heat maps of predictive standard deviations: one row per output, one column per model.

    ``maps[output][model]`` is an array (len(gy), len(gx)) in ``units`` over the grid
    ``gx`` x ``gy``. ``points`` (n, 2) are drawn on top of every panel, or, as a mapping
    ``{model: (points, label)}``, each model's own training points. ``markers``
    ``{model: (points, label)}`` adds highlighted points (e.g. inducing inputs);
    ``contour`` ``{model: (field, level, label)}`` a contour line of ``field`` (same
    grid) at ``level``. Every row shares one colour scale and one colour bar, so models
    are comparable per output; the scale is logarithmic if ``log`` (standard
    deviations often span orders of magnitude).

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> import numpy as np
    >>> from bayesmpc import std_heatmaps_figure
    >>> gx, gy = np.linspace(0.0, 1.0, 5), np.linspace(0.0, 2.0, 4)
    >>> std = 0.01 * np.outer(1.0 + gy, 1.0 + gx)  # (len(gy), len(gx)), in m
    >>> maps = {"d": {"GP": std, "BNN": 2.0 * std}}
    >>> fig = std_heatmaps_figure(gx, gy, maps, [[0.5, 1.0]], "x [m]", "v [m/s]", "m")
    >>> [ax.get_title() for ax in fig.axes[:2]]
    ['GP: std of d', 'BNN: std of d']
    >>> plt.close(fig)
    """
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize

    outputs = list(maps)
    models = list(maps[outputs[0]])
    fig, axes = styled_figure(
        len(outputs),
        len(models),
        figsize=(7.0, 1.0 + 2.5 * len(outputs)),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    if isinstance(points, Mapping):
        per_model = {m: (np.asarray(p, dtype=float), lab) for m, (p, lab) in points.items()}
    else:
        per_model = {m: (np.asarray(points, dtype=float), point_label) for m in models}
    seen: set[str] = set()
    for r, output in enumerate(outputs):
        values = [np.asarray(maps[output][m], dtype=float) for m in models]
        lo = min(float(v.min()) for v in values)
        hi = max(float(v.max()) for v in values)
        norm = LogNorm(max(lo, 1e-12 * hi), hi) if log and hi > 0 else Normalize(lo, hi)
        for c, (model, value) in enumerate(zip(models, values, strict=True)):
            ax = axes[r][c]
            ax.grid(False)
            mesh = ax.pcolormesh(
                gx, gy, value, norm=norm, cmap="viridis", shading="nearest", rasterized=True
            )
            pts, lab = per_model[model]
            ax.scatter(
                pts[:, 0],
                pts[:, 1],
                s=1.0 if len(pts) > 300 else 4.0,
                c="w",
                edgecolors="none",
                alpha=0.5 if len(pts) > 300 else 0.9,
                label=lab if r == 0 and lab not in seen else None,
                rasterized=True,
            )
            seen.add(lab)
            if markers and model in markers:
                mp, mlab = markers[model]
                mp = np.asarray(mp, dtype=float)
                ax.scatter(
                    mp[:, 0],
                    mp[:, 1],
                    s=14,
                    marker="x",
                    c="tab:red",
                    lw=0.8,
                    label=mlab if r == 0 and mlab not in seen else None,
                )
                seen.add(mlab)
            if contour and model in contour:
                field, level, clab = contour[model]
                ax.contour(
                    gx,
                    gy,
                    np.asarray(field),
                    levels=[level],
                    colors="tab:orange",
                    linewidths=0.9,
                    linestyles="--",
                )
                if r == 0 and clab not in seen:
                    ax.plot([], [], color="tab:orange", ls="--", lw=0.9, label=clab)
                    seen.add(clab)
            ax.set_xlim(float(np.min(gx)), float(np.max(gx)))
            ax.set_ylim(float(np.min(gy)), float(np.max(gy)))
            ax.set_title(f"{model}: std of {output}", fontsize=9)
            if r == len(outputs) - 1:
                ax.set_xlabel(xlabel)
            if c == 0:
                ax.set_ylabel(ylabel)
        scale = " (log scale)" if isinstance(norm, LogNorm) else ""
        bar = fig.colorbar(mesh, ax=list(axes[r]), label=f"std of {output} [{units}]{scale}")
        if scale:
            ticks = _log_ticks(norm.vmin, norm.vmax)
            if len(ticks) >= 2:
                bar.set_ticks(ticks, labels=[f"{v:g}" for v in ticks])
                bar.minorticks_off()
    handles, labels = [], []
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    legend = fig.legend(
        handles,
        labels,
        loc="outside lower center",
        markerscale=3,
        fontsize=8,
        frameon=False,
        ncol=min(len(labels), 2),
    )
    for handle, lab in zip(legend.legend_handles, labels, strict=True):
        if "inducing" in lab or "support" in lab or "steady state" in lab or handle is None:
            continue
        if hasattr(handle, "set_facecolor"):
            handle.set_facecolor("w")
            handle.set_edgecolor("k")
            handle.set_linewidth(0.5)
            handle.set_alpha(1.0)
    fig.suptitle(title, fontsize=11)
    return fig


def step_response_figure(
    t: ArrayLike,
    trajectories: Mapping[str, ArrayLike],
    state_labels: Sequence[str],
    u_before: float,
    u_after: float,
    u_label: str,
    note: str | None = None,
    step_time: float = 0.0,
    time_unit: str = "d",
    title: str = "Open-loop step response",
    clip: float = 2.0,
) -> Figure:
    """Open-loop step responses of several systems, states over time, and the input.

    ``trajectories[label]`` is an array (len(t), n_states) of states at times ``t``;
    the first is the reference (drawn thick black), the second dashed grey, the rest
    in colour. The input steps from ``u_before`` to ``u_after`` at ``step_time``
    (dotted line); ``note`` replaces the default description of the step in the
    input panel. Each state axis spans at most the range of the first two
    trajectories widened by ``clip`` times that range on each side, so one diverging
    model does not flatten the others; such a curve is marked "leaves the axes".
    ``state_labels`` and ``u_label`` name the states and the input with their units;
    times are in ``time_unit``.

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> import numpy as np
    >>> from bayesmpc import step_response_figure
    >>> t = np.linspace(0.0, 5.0, 51)
    >>> responses = {"plant": 1.0 - np.exp(-t)[:, None], "model": 1.0 - np.exp(-1.2 * t)[:, None]}
    >>> fig = step_response_figure(t, responses, ["x [m]"], u_before=0.0, u_after=1.0,
    ...                            u_label="u [N]", time_unit="s")
    >>> [ax.get_ylabel() for ax in fig.axes]
    ['x [m]', 'u [N]']
    >>> plt.close(fig)
    """
    import numpy as np

    t = np.asarray(t, dtype=float)
    n_states = len(state_labels)
    fig, axes = styled_figure(
        n_states + 1,
        1,
        sharex=True,
        figsize=(7.0, 2.0 + 2.2 * n_states),
        gridspec_kw={"height_ratios": [3] * n_states + [1.4]},
    )
    span = t[-1] - step_time
    t0 = step_time - 0.05 * span
    data = {label: np.asarray(xs, dtype=float) for label, xs in trajectories.items()}
    ref = np.concatenate([xs for xs in list(data.values())[:2]])
    ref_lo, ref_hi = np.nanmin(ref, axis=0), np.nanmax(ref, axis=0)
    width = np.maximum(ref_hi - ref_lo, 1e-6 * np.maximum(np.abs(ref_hi), 1.0))
    lim_lo, lim_hi = ref_lo - clip * width, ref_hi + clip * width
    for i, (label, xs) in enumerate(data.items()):
        inside = np.isfinite(xs).all() and (xs >= lim_lo).all() and (xs <= lim_hi).all()
        if not inside:
            label = f"{label} (leaves the axes)"
        if i == 0:
            style = {"color": "k", "lw": 2.6, "zorder": 1}
        elif i == 1:
            style = {"color": "0.45", "ls": "--", "lw": 1.6, "zorder": 2}
        else:
            style = {"color": f"C{i - 2}", "lw": 1.5, "zorder": 3}
        for j in range(n_states):
            axes[j].plot(t, xs[:, j], label=label, **style)
    ax_u = axes[-1]
    ax_u.step([t0, step_time, t[-1]], [u_before, u_after, u_after], where="post", color="k", lw=1.4)
    ax_u.set_ylabel(u_label)
    low, high = sorted((u_before, u_after))
    pad = high - low if high > low else max(abs(high), 1.0) * 0.1
    ax_u.set_ylim(low - 0.3 * pad, high + 0.5 * pad)
    text = note or f"input step at t = {step_time:g} {time_unit}: {u_before:.3g} → {u_after:.3g}"
    ax_u.annotate(
        text,
        xy=(step_time, u_after),
        xytext=(6, 4),
        textcoords="offset points",
        ha="left",
        va="bottom",
        fontsize=8,
    )
    for ax in axes:
        ax.axvline(step_time, color="0.3", ls=":", lw=1)
    for j, (ax, label) in enumerate(zip(axes, state_labels, strict=False)):
        ax.set_ylabel(label)
        lo, hi = ax.get_ylim()
        ax.set_ylim(max(lo, lim_lo[j]), min(hi, lim_hi[j]))
    ax_u.set_xlabel(f"time [{time_unit}]")
    ax_u.set_xlim(t0, t[-1])
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=11)
    return fig


def tradeoff_figure(
    curves: Mapping[str, Sequence[tuple[float, float, float, float | None]]],
    chosen: Mapping[str, float],
    references: Mapping[str, tuple[float, float]],
    target: float,
):
    """The price of safety, and what the back-off multiplier controls.

    ``curves[name]`` holds ``(gamma, step_rate, cost, unplanned_rate)`` per evaluated
    back-off multiplier (rates as fractions; cost the mean realized band-phase stage
    cost); ``chosen[name]`` marks the calibrated gamma; ``references[name] = (rate,
    cost)`` adds single points (e.g. the hybrid MPC); ``target`` is 1 - p. Left: step
    violation rate against band-phase cost. Right: step and unplanned violation rates
    against gamma.

    Example
    -------
    >>> import matplotlib.pyplot as plt
    >>> from bayesmpc import tradeoff_figure
    >>> curves = {"smpc": [(0.5, 0.12, 1.0, 0.08), (1.0, 0.05, 1.3, 0.02), (1.5, 0.02, 1.7, None)]}
    >>> fig = tradeoff_figure(curves, {"smpc": 1.0}, {"mpc": (0.3, 0.9)}, target=0.05)
    >>> [ax.get_xlabel() for ax in fig.axes]
    ['mean band-phase cost (t ≥ band start) [-]', 'back-off multiplier γ [-]']
    >>> plt.close(fig)
    """
    fig, (ax, ax_g) = styled_figure(1, 2, figsize=(11.5, 4.4))
    for i, (name, points) in enumerate(curves.items()):
        pts = sorted(points, key=lambda p: p[0])
        g = [p[0] for p in pts]
        rate = [100 * p[1] for p in pts]
        cost = [p[2] for p in pts]
        unplanned = [float("nan") if p[3] is None else 100 * p[3] for p in pts]
        ax.plot(cost, rate, "o-", color=f"C{i}", label=name)
        for gi, ci, ri in zip(g, cost, rate, strict=True):
            ax.annotate(
                f"γ={gi:g}", (ci, ri), textcoords="offset points", xytext=(4, 4), fontsize=7
            )
        ax_g.plot(g, rate, "o-", color=f"C{i}", label=f"{name}: all violations")
        ax_g.plot(
            g,
            unplanned,
            "o--",
            color=f"C{i}",
            label=f"{name}: unplanned (steps with a feasible plan)",
        )
        sel = [p for p in pts if p[0] == chosen.get(name)]
        if sel:
            ax.plot(
                sel[0][2], 100 * sel[0][1], "*", ms=14, color=f"C{i}", label=f"{name} calibrated"
            )
            ax_g.axvline(sel[0][0], color=f"C{i}", lw=0.8, ls=":")
    for j, (name, (rate, cost)) in enumerate(references.items()):
        ax.plot(cost, 100 * rate, "s", color=f"C{len(curves) + j}", label=name)
    for a in (ax, ax_g):
        a.axhline(100 * target, color="k", ls="--", lw=1, label=f"target {100 * target:g} %")
        a.set_ylim(bottom=0)
        a.legend(loc="best", fontsize=7)
    ax.set_xlabel("mean band-phase cost (t ≥ band start) [-]")
    ax.set_ylabel("step violation rate [%]")
    ax_g.set_xlabel("back-off multiplier γ [-]")
    ax_g.set_ylabel("violation rate [%]")
    return fig
