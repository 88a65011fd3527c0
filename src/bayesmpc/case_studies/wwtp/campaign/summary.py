"""Aggregation of a campaign's runs: per-controller summaries, the text table, the figure.

``run_dir/campaign.json`` holds, per controller, the step violation rate (violated
time steps over the steps on which the band applies, pooled over runs) and the run
violation rate (runs with any violation), each with a 95 % Wilson score interval and
a 95 % Clopper–Pearson (exact) interval, violation magnitudes, cost, step times and
failures; plus the configuration, seed, wall time, number of workers and the
scheduler address (or ``"local"``). The pooled step interval treats time steps as
independent, which they are not within a run: read it as optimistic and prefer the
run-level interval for claims. A figure goes to ``run_dir/campaign/``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc import calibration_summary, merge_counts, proportion, run_bootstrap_interval
from bayesmpc.case_studies.wwtp.campaign.constants import CAMPAIGN_DIR
from bayesmpc.case_studies.wwtp.campaign.engine import run_key
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

DIAGNOSIS_KEYS = (
    "violations_lower",
    "violations_upper",
    "planned_lower",
    "planned_upper",
    "unplanned_lower",
    "unplanned_upper",
    "planned_steps",
)


def _values(results: Sequence[Mapping[str, Any]], field: str) -> np.ndarray:
    vals = [r.get(field) for r in results]
    return np.array([v for v in vals if isinstance(v, int | float)], dtype=float)


def _stat(fn: Callable[[np.ndarray], Any], values: np.ndarray) -> float | None:
    return float(fn(values)) if values.size else None


def summarize_controller(results: Sequence[Mapping[str, Any]], target: float) -> dict[str, Any]:
    """Aggregate the episode results of one controller (units: mg/L, ms, s).

    ``target`` is the promised step violation rate ``1 − p``.
    """
    n_runs = len(results)
    violations = [int(r["violations"]) for r in results]
    counted = [int(r.get("n_band_steps", r["n_steps"])) for r in results]
    total_steps = sum(counted)
    step = proportion(min(sum(violations), total_steps), total_steps)
    step["run_bootstrap"] = (
        None
        if total_steps == 0
        else list(
            run_bootstrap_interval(
                [min(v, c) for v, c in zip(violations, counted, strict=True)], counted
            )
        )
    )
    runs_violated = sum(v > 0 for v in violations)
    max_violation = _values(results, "max_violation")
    median_ms, p90_ms = _values(results, "median_step_ms"), _values(results, "p90_step_ms")
    cost, total_s = _values(results, "cost"), _values(results, "total_time_s")
    failures = [int(r.get("failures", 0)) for r in results]
    return {
        "n_runs": n_runs,
        "n_steps": int(sum(int(r["n_steps"]) for r in results)),
        "step_violation_rate": step,
        "run_violation_rate": proportion(runs_violated, n_runs),
        "target": target,
        "target_met": None if step["n"] == 0 else bool(step["estimate"] <= target),
        "run_level_upper_within_target": (
            None if step["n"] == 0 else bool(step["run_bootstrap"][1] <= target)
        ),
        "max_violation_mg_L": {
            "mean": _stat(np.mean, max_violation),
            "worst": _stat(np.max, max_violation),
        },
        "cost": {"mean": _stat(np.mean, cost), "std": _stat(np.std, cost)},
        "band_cost": {
            "mean": _stat(np.mean, _values(results, "band_cost")),
            "std": _stat(np.std, _values(results, "band_cost")),
        },
        "step_time_ms": {
            "median_of_medians": _stat(np.median, median_ms),
            "p90_median": _stat(np.median, p90_ms),
            "p90_worst": _stat(np.max, p90_ms),
        },
        "total_time_s_mean": _stat(np.mean, total_s),
        "failures": int(sum(failures)),
        "runs_with_failures": int(sum(f > 0 for f in failures)),
        "relaxed_steps": int(sum(int(r.get("relaxed_steps", 0)) for r in results)),
        "soft_slack_max": _stat(np.max, _values(results, "soft_slack_max")),
        "diagnosis": _diagnosis(results, counted),
    }


def _diagnosis(
    results: Sequence[Mapping[str, Any]], counted: Sequence[int]
) -> dict[str, Any] | None:
    """Violations by edge and planned/unplanned, and the z calibration, over all runs.

    ``unplanned_rate`` is the chance constraint's own test: unplanned violations over the
    band steps whose plan kept the tightened band (no slack at the first stage).
    """
    if not results or not all(k in r for r in results for k in DIAGNOSIS_KEYS):
        return None
    out: dict[str, Any] = {k: int(sum(int(r[k]) for r in results)) for k in DIAGNOSIS_KEYS}
    unplanned = [int(r["unplanned_lower"]) + int(r["unplanned_upper"]) for r in results]
    feasible = [max(c - int(r["planned_steps"]), 0) for r, c in zip(results, counted, strict=True)]
    rate = proportion(min(sum(unplanned), sum(feasible)), sum(feasible))
    rate["run_bootstrap"] = (
        None
        if sum(feasible) == 0
        else list(
            run_bootstrap_interval(
                [min(u, f) for u, f in zip(unplanned, feasible, strict=True)], feasible
            )
        )
    )
    out["unplanned_rate"] = rate
    out["planned_step_fraction"] = out["planned_steps"] / max(sum(counted), 1)
    parts = [r["z_calibration"] for r in results if r.get("z_calibration")]
    out["z_calibration"] = calibration_summary(merge_counts(parts)) if parts else {"n": 0}
    return out


INTERVALS_DOC = (
    "95 % intervals of binomial proportions: 'wilson' is the Wilson score interval "
    "(closed form, no continuity correction); 'clopper_pearson' is the exact interval "
    "from Beta quantiles (conservative). step_violation_rate pools the steps on which "
    "the band applies (n_band_steps if the episode reports it, else n_steps) over all "
    "runs and treats them as independent (optimistic: steps within a run are correlated);"
    " run_violation_rate counts runs with any violation. "
    "run_bootstrap: 95 % percentile bootstrap over runs (resampling whole closed loops) of "
    "the pooled step rate, which respects the correlation of steps within a run. "
    "target_met: the step rate's estimate <= target (1 - probability); "
    "run_level_upper_within_target: the run_bootstrap upper bound <= target."
)


def format_summary(summary: Mapping[str, Any]) -> str:
    """A plain-text table of the per-controller results (rates in %)."""
    head = (
        f"{'controller':<16}{'runs':>5}  {'step viol. [%] (run-level 95 %)':<32}"
        f"{'planned [%]':>12}{'unplanned [%] (CP 95 %)':>26}{'runs viol. [%]':>15}"
        f"{'band cost':>11}{'med. step [ms]':>16}"
    )
    lines = [
        f"campaign: {summary['runs']} runs x {len(summary['controllers'])} controllers, "
        f"seed {summary['seed']}, {summary['n_workers']} workers ({summary['scheduler']}), "
        f"{summary['computed_runs']} computed, {summary['resumed_runs']} resumed, "
        f"{summary['wall_time_s']:.1f} s; target {100 * summary['target_violation_rate']:g} %",
        head,
    ]
    if summary.get("stale_records"):
        lines.insert(
            1,
            f"note: {summary['stale_records']} earlier records in {summary['runs_file']} with "
            "this seed but another configuration, models or episode were not reused",
        )
    for name, r in summary["results"].items():
        s = r["step_violation_rate"]
        boot = s.get("run_bootstrap")
        step = (
            "no band steps"
            if s["estimate"] is None
            else f"{100 * s['estimate']:.2f}"
            + (f" [{100 * boot[0]:.2f}, {100 * boot[1]:.2f}]" if boot else "")
        )
        d = r.get("diagnosis") or {}
        u = d.get("unplanned_rate") or {}
        planned = d.get("planned_step_fraction")
        unplanned = (
            f"{100 * u['estimate']:.2f} [{100 * u['clopper_pearson'][0]:.2f}, "
            f"{100 * u['clopper_pearson'][1]:.2f}]"
            if u.get("estimate") is not None
            else "-"
        )
        lines.append(
            f"{name:<16}{r['n_runs']:>5}  {step:<32}"
            f"{_fmt(None if planned is None else 100 * planned, '.2f'):>12}{unplanned:>26}"
            f"{100 * r['run_violation_rate']['estimate']:>15.1f}"
            f"{_fmt(r.get('band_cost', {}).get('mean'), '.3g'):>11}"
            f"{_fmt(r['step_time_ms']['median_of_medians'], '.2f'):>16}"
        )
    return "\n".join(lines)


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


# ------------------------------------------------------------------------- figure


def _trajectories(
    done: Mapping[str, Mapping[str, Any]], controllers: Sequence[str], runs: int
) -> dict[str, np.ndarray]:
    out = {}
    for c in controllers:
        series = [done[run_key(c, i)]["result"].get("X_near_edge") for i in range(runs)]
        series = [np.asarray(s, dtype=float) for s in series if s]
        if series:
            n = min(len(s) for s in series)
            out[c] = np.vstack([s[:n] for s in series])
    return out


def _write_figure(
    run_dir: Path,
    summary: Mapping[str, Any],
    done: Mapping[str, Mapping[str, Any]],
    config: CaseStudyConfig,
    name: str = CAMPAIGN_DIR,
) -> list[str]:
    """Violation rates and X spread near the lower band edge: PNG + SVG in ``<name>/``."""

    from bayesmpc import campaign_figure, save_figure
    from bayesmpc.case_studies.wwtp.plant import funnel_bounds

    controllers = summary["controllers"]
    first = done[run_key(controllers[0], 0)]["result"]
    dt = float(first.get("dt_d", config.wwtp.dt))
    X = _trajectories(done, controllers, summary["runs"])
    n = min((a.shape[1] for a in X.values()), default=0)
    t = np.arange(n) * dt
    window = t >= config.wwtp.funnel.start_time
    if not window.any():
        window = np.ones_like(t, dtype=bool)
    rates = {
        c: (r["step_violation_rate"]["estimate"], *r["step_violation_rate"]["wilson"])
        for c, r in summary["results"].items()
        if r["step_violation_rate"]["n"] > 0  # no band steps: no rate to plot
    }
    fig = campaign_figure(
        rates,
        {c: a[:, :n][:, window] for c, a in X.items()},
        t[window],
        funnel_bounds(config.wwtp, t[window])[0],
        target=summary["target_violation_rate"],
        ylabel="biomass X [mg/L]",
    )
    (run_dir / name).mkdir(parents=True, exist_ok=True)
    paths = save_figure(fig, run_dir / name / "campaign")
    return [p.relative_to(run_dir).as_posix() for p in paths]
