"""Export a campaign for the docs: its summary JSON and a compact per-run table.

Writes ``OUT.json`` (the campaign summary without the configuration echo) and
``OUT.csv`` (one row per controller and run: violations by kind, costs, step times,
failures) from ``RUN/NAME.json`` and ``RUN/NAME/runs.jsonl``; prints a Markdown table
of the per-controller results for the write-up. Run:

    python benchmarks/export_campaign.py --run RUN --name campaign --out docs/campaign/data/final
    python benchmarks/export_campaign.py --run RUN --calibration --out docs/campaign/data/calibration
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path
from typing import Any

from bayesmpc import finished_runs, read_runs
from bayesmpc.io import atomic_write_text, read_json, write_json

COLUMNS = (
    "controller",
    "run",
    "violations",
    "n_band_steps",
    "planned_lower",
    "planned_upper",
    "unplanned_lower",
    "unplanned_upper",
    "planned_steps",
    "max_violation",
    "cost",
    "band_cost",
    "median_step_ms",
    "p90_step_ms",
    "failures",
    "backoff_multiplier",
)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f}"


def markdown(summary: dict[str, Any]) -> str:
    """The per-controller results as a Markdown table (rates in %)."""
    head = (
        "| controller | runs | step violations [%] | run-level 95 % [%] | planned [% of steps] "
        "| unplanned [%] (Clopper–Pearson 95 %) | runs with a violation [%] | band-phase cost "
        "| median step [ms] | failed solves |\n|---|---|---|---|---|---|---|---|---|---|"
    )
    rows = [head]
    for name, r in summary["results"].items():
        s = r["step_violation_rate"]
        boot = s.get("run_bootstrap") or [None, None]
        d = r.get("diagnosis") or {}
        u = d.get("unplanned_rate") or {}
        cp = u.get("clopper_pearson") or [None, None]
        rows.append(
            f"| {name} | {r['n_runs']} | {_pct(s['estimate'])} | [{_pct(boot[0])}, {_pct(boot[1])}] "
            f"| {_pct(d.get('planned_step_fraction'))} | {_pct(u.get('estimate'))} "
            f"[{_pct(cp[0])}, {_pct(cp[1])}] | {_pct(r['run_violation_rate']['estimate'])} "
            f"| {r['band_cost']['mean']:.3g} | {r['step_time_ms']['median_of_medians']:.2f} "
            f"| {r['failures']} |"
        )
    return "\n".join(rows)


def calibration_markdown(record: dict[str, Any]) -> str:
    """The evaluated gammas of a calibration record as a Markdown table (rates in %)."""
    rows = [
        "| controller | γ | step violations [%] | unplanned [%] | bound compared [%] | meets "
        "| band-phase cost |\n|---|---|---|---|---|---|---|"
    ]
    for name, c in record["controllers"].items():
        for e in c["evaluations"]:
            chosen = " (chosen)" if e["gamma"] == c["gamma"] else ""
            rows.append(
                f"| {name} | {e['gamma']:g}{chosen} | {_pct(e['step_violation_rate'])} "
                f"| {_pct(e['unplanned_rate'])} | {_pct(e['bound_value'])} "
                f"| {'yes' if e['meets_target'] else 'no'} | {e['band_cost_mean']:.3g} |"
            )
    for name, r in record.get("references", {}).items():
        rows.append(
            f"| {name} (reference) | – | {_pct(r['step_violation_rate'])} | – | – | – "
            f"| {r['band_cost_mean']:.3g} |"
        )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="run directory")
    parser.add_argument("--name", default="campaign", help="campaign name (RUN/NAME.json)")
    parser.add_argument("--out", type=Path, required=True, help="output stem (no suffix)")
    parser.add_argument(
        "--calibration", action="store_true", help="export RUN/calibration.json instead"
    )
    args = parser.parse_args()
    if args.calibration:
        record = read_json(args.run / "calibration.json")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.out.with_suffix(".json"), record)
        print(calibration_markdown(record))
        print(f"wrote {args.out.with_suffix('.json')}")
        return
    summary = read_json(args.run / f"{args.name}.json")
    records = read_runs(args.run / summary["runs_file"])
    done = finished_runs(records, summary["seed"], summary["fingerprint"])
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(COLUMNS)
    for name in summary["controllers"]:
        for i in range(summary["runs"]):
            result = done[f"{name}/{i}"]["result"]
            writer.writerow([name, i, *(result.get(c) for c in COLUMNS[2:])])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out.with_suffix(".csv"), buf.getvalue())
    compact = {k: v for k, v in summary.items() if k != "config"}
    compact["config_closed_loop"] = summary["config"]["closed_loop"]
    if "mpc" in summary["config"]:  # campaigns before the [mpc] section have it in closed_loop
        compact["config_mpc"] = summary["config"]["mpc"]
    compact["config_influent"] = summary["config"]["wwtp"]["influent"]
    compact["config_noise_std"] = summary["config"]["wwtp"]["noise_std"]
    write_json(args.out.with_suffix(".json"), compact)
    print(markdown(summary))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
