"""The open-loop step figures of the trust study: predictive bands and coverage per step target.

Drawn from the tables of :func:`bayesmpc.case_studies.wwtp.evaluate.step_band_study`: the
true plant (Contois), the nominal model (Monod) and each hybrid model, for steps of the
flow rate F from the steady state, inside and outside the training data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from bayesmpc import styled_figure

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def step_bands_figure(
    table,
    state: str,
    models: Sequence[str],
    model_labels: Mapping[str, str],
    targets: Mapping[str, Mapping],
    level: float,
    ylabel: str,
    time_unit: str = "d",
    F_unit: str = "L/d",
) -> Figure:
    """Open-loop predictive bands of each hybrid model (columns) for each step target (rows).

    ``table`` is the long table of :func:`bayesmpc.case_studies.wwtp.evaluate.step_band_study`
    (columns ``target_F, t, system, caution, <state>_mean, <state>_std``); ``targets``
    its ``metrics["targets"]`` (for the titles: outside the data, coverage). The band
    is ``mean ± z std`` with ``z`` the central-``level`` Gaussian quantile, without
    (dark) and with (light) the data-support caution.
    """
    import numpy as np
    from scipy.stats import norm

    q = float(norm.ppf(0.5 + level / 2))
    keys = list(targets)
    fig, axes = styled_figure(
        len(keys),
        len(models),
        figsize=(3.0 * len(models) + 0.6, 1.0 + 2.1 * len(keys)),
        squeeze=False,
        sharex=True,
    )
    for r, key in enumerate(keys):
        entry = targets[key]
        F = entry["F"]
        part = table[table["target_F"] == F]
        plant = part[part["system"] == "plant"]
        nominal = part[part["system"] == "nominal"]
        lows, highs = [], []
        for c, kind in enumerate(models):
            ax = axes[r][c]
            name = f"nominal+{kind}"
            color = f"C{c}"
            for caution, alpha, lab in (
                (True, 0.15, f"{level:.0%} band, with caution"),
                (False, 0.4, f"{level:.0%} band, without caution"),
            ):
                rows = part[(part["system"] == name) & (part["caution"] == caution)]
                m, s = rows[f"{state}_mean"].to_numpy(), rows[f"{state}_std"].to_numpy()
                ax.fill_between(
                    rows["t"], m - q * s, m + q * s, color=color, alpha=alpha, lw=0, label=lab
                )
                lows.append(np.nanmin(m - q * s))
                highs.append(np.nanmax(m + q * s))
            ax.plot(rows["t"], m, color=color, lw=1.4, label="hybrid mean")
            ax.plot(
                nominal["t"],
                nominal[f"{state}_mean"],
                color="0.45",
                ls="--",
                lw=1.1,
                label="nominal (Monod)",
            )
            ax.plot(
                plant["t"], plant[f"{state}_mean"], color="k", lw=1.8, label="true plant (Contois)"
            )
            cov = entry["systems"][name][state]
            where = "outside the data" if entry["outside_data"] else "inside the data"
            ax.set_title(
                f"{model_labels.get(kind, kind)}, F = {F:g} {F_unit} ({where})\n"
                f"coverage {cov['coverage']:.0%} → {cov['coverage_caution']:.0%} with caution",
                fontsize=8,
            )
            if r == len(keys) - 1:
                ax.set_xlabel(f"time [{time_unit}]")
            if c == 0:
                ax.set_ylabel(ylabel)
        for c in range(len(models)):
            axes[r][c].set_ylim(min(lows), max(highs))
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(
        f"Open-loop predictive distributions of {state} (stochastic-MPC propagation), "
        f"steps from the steady state",
        fontsize=10,
    )
    return fig


def step_targets_figure(
    targets: Mapping[str, Mapping],
    models: Sequence[str],
    model_labels: Mapping[str, str],
    F_range: Sequence[float],
    state: str,
    units: str,
    level: float,
    F_unit: str = "L/d",
) -> Figure:
    """Open-loop RMSE and band coverage of ``state`` against the step target F."""
    import numpy as np

    fig, (ax_e, ax_c) = styled_figure(1, 2, figsize=(9.0, 3.6))
    keys = list(targets)
    F = np.array([targets[k]["F"] for k in keys])
    ax_e.plot(
        F,
        [targets[k]["systems"]["nominal"][state]["rmse"] for k in keys],
        "o--",
        color="0.45",
        label="nominal (Monod)",
    )
    for c, kind in enumerate(models):
        name = f"nominal+{kind}"
        label = model_labels.get(kind, kind)
        ax_e.plot(
            F,
            [targets[k]["systems"][name][state]["rmse"] for k in keys],
            "o-",
            color=f"C{c}",
            label=f"nominal + {label}",
        )
        ax_c.plot(
            F,
            [targets[k]["systems"][name][state]["coverage"] for k in keys],
            "o-",
            color=f"C{c}",
            label=f"{label}, without caution",
        )
        ax_c.plot(
            F,
            [targets[k]["systems"][name][state]["coverage_caution"] for k in keys],
            "s--",
            color=f"C{c}",
            label=f"{label}, with caution",
        )
    for ax in (ax_e, ax_c):
        ax.axvspan(
            F_range[0],
            F_range[1],
            color="0.85",
            zorder=0,
            label="steady-state F of the training data",
        )
        ax.set_xlabel(f"step target F [{F_unit}]")
        ax.set_xlim(min(F.min(), F_range[0]) - 0.05, max(F.max(), F_range[1]) + 0.05)
    ax_e.set_ylabel(f"open-loop RMSE of {state} [{units}]")
    ax_c.set_ylabel(f"coverage of the plant's {state} by the {level:.0%} band")
    ax_c.axhline(0.9, color="k", ls=":", lw=1)
    ax_c.set_ylim(-0.03, 1.05)
    ax_e.legend(fontsize=7)
    ax_c.legend(fontsize=7, loc="lower left")
    fig.suptitle("Open-loop steps inside and outside the training data", fontsize=10)
    return fig
