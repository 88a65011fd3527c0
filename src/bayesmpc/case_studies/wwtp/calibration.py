"""Calibrating the back-off multiplier γ by campaigns on calibration seeds.

The Gaussian theory (γ = 1) is only as good as the propagated uncertainty. ``bayesmpc
calibrate`` finds, per stochastic controller, the smallest γ whose closed-loop
violation rate meets the target ``1 − p`` on *calibration* seeds, in the spirit of
Bradford et al. (2020): a campaign per candidate γ, the rate's upper confidence bound
compared with the target, a grid and then bisection (the rate falls as γ grows).

- The metric is ``unplanned`` by default: violations over the band steps whose plan
  kept the tightened band. It is what the back-off controls; planned violations are
  where the tightened band was infeasible, and a larger γ makes those more frequent,
  not less. ``step`` (all violations over all band steps) is the alternative.
- The bound is the Clopper–Pearson upper end by default (``run-bootstrap``: the
  run-level bootstrap upper end, which respects the correlation of steps; ``estimate``:
  the point estimate).

The result, ``RUN/calibration.json``, records the seed, the runs, every evaluated γ and
the chosen γ per controller. ``bayesmpc closed-loop`` and ``bayesmpc campaign`` read it
(the chosen γ become ``closed_loop.calibrated``, overriding ``mpc.backoff_multiplier``),
and a campaign refuses the calibration seed, so evaluation never reuses calibration data. Each candidate's
campaign lives in ``RUN/calibration/<controller>/gamma-<γ>/`` and resumes like any
campaign; ``RUN/calibration/tradeoff.{png,svg}`` plots violation rate against the cost
of the band phase for every evaluated γ (the price of safety).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bayesmpc import read_json, write_json
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_choice, check_int

if TYPE_CHECKING:
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

CALIBRATION_FILE = "calibration.json"
CALIBRATION_DIR = "calibration"
METRICS = ("unplanned", "step")
BOUNDS = ("clopper-pearson", "run-bootstrap", "estimate")

CLI_HELP = (
    "Find the smallest back-off multiplier gamma per stochastic MPC whose campaign "
    "violation rate meets 1 - probability on calibration seeds (grid, then bisection); "
    "writes RUN/calibration.json, which closed-loop and campaign then use."
)


@dataclass(frozen=True)
class CalibrationSettings(Settings):
    """How ``bayesmpc calibrate`` searches the back-off multiplier γ."""

    seed: int = setting(1000, "campaign seed of the calibration runs (evaluation must differ)")
    runs: int = setting(30, "closed loops per candidate gamma and controller")
    grid: tuple[float, ...] = setting(
        (0.0, 0.5, 1.0, 1.5, 2.0), "candidate gammas evaluated first (also the trade-off figure)"
    )
    refine: int = setting(2, "bisection steps between the two grid points that bracket the target")
    metric: str = setting(
        "unplanned", "rate to meet: unplanned (over steps with a feasible plan) or step (all)"
    )
    bound: str = setting(
        "clopper-pearson", "what must be <= the target: clopper-pearson, run-bootstrap or estimate"
    )
    reference: tuple[str, ...] = setting(
        ("hybrid-gp",), "controllers run once on the same seeds for the trade-off figure"
    )

    def validate(self) -> None:
        check_int("seed", self.seed, minimum=0)
        check_int("runs", self.runs, minimum=1)
        check_int("refine", self.refine, minimum=0)
        if not self.grid or any(g < 0 for g in self.grid) or list(self.grid) != sorted(self.grid):
            raise ValueError(f"grid must be increasing gammas >= 0, got {self.grid}")
        check_choice("metric", self.metric, METRICS)
        check_choice("bound", self.bound, BOUNDS)


def rate_bound(result: dict[str, Any], metric: str, bound: str) -> float | None:
    """The value compared with the target: ``bound`` of the ``metric`` rate of one result."""
    check_choice("metric", metric, METRICS)
    check_choice("bound", bound, BOUNDS)
    if metric == "step":
        rate = result["step_violation_rate"]
    else:
        diagnosis = result.get("diagnosis") or {}
        rate = diagnosis.get("unplanned_rate")
    if not rate or rate.get("n", 0) == 0:
        return None
    if bound == "estimate":
        return float(rate["estimate"])
    key = "clopper_pearson" if bound == "clopper-pearson" else "run_bootstrap"
    return float(rate[key][1])


def _campaign_name(controller: str, gamma: float) -> str:
    return f"{CALIBRATION_DIR}/{controller}/gamma-{gamma:.4f}"


def closest_gamma(evaluations: list[dict[str, Any]]) -> float:
    """The γ kept when none meets the target: the smallest bound (ties: the smaller γ).

    The step rate need not fall with γ (larger back-offs plan more violations where the
    band is out of reach), so the largest γ is not necessarily the closest to the target.
    """
    scored = [e for e in evaluations if e["bound_value"] is not None]
    if not scored:
        return float(max(e["gamma"] for e in evaluations))
    return float(min(scored, key=lambda e: (e["bound_value"], e["gamma"]))["gamma"])


def calibrate(
    run_dir: str | os.PathLike,
    controllers: tuple[str, ...],
    config: CaseStudyConfig | None = None,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
    episode_fn: Any = None,
) -> dict[str, Any]:
    """Calibrate γ for each controller in ``controllers``; write ``RUN/calibration.json``."""
    from bayesmpc.case_studies.wwtp.campaign.runner import run_campaign
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

    config = config if config is not None else CaseStudyConfig()
    cal: CalibrationSettings = config.calibration
    cl, mpc = config.closed_loop, config.mpc
    controllers = tuple(dict.fromkeys(controllers))
    for name in controllers:
        if not name.startswith("smpc-"):
            raise ValueError(
                f"controllers must be stochastic MPCs (smpc-*): only they have back-offs, "
                f"got {name!r}"
            )
    target = mpc.target_rate
    run_dir = Path(run_dir)

    def campaign(name: str, cfg: CaseStudyConfig, out_name: str) -> dict[str, Any]:
        """One controller's campaign on the calibration seeds; its per-controller result."""
        summary = run_campaign(
            run_dir,
            cal.runs,
            [name],
            cal.seed,
            workers=workers,
            scheduler=scheduler,
            config=cfg,
            progress=progress,
            episode_fn=episode_fn,
            name=out_name,
        )
        return summary["results"][name]

    def evaluate(name: str, gamma: float) -> dict[str, Any]:
        cfg = config.replace(
            mpc=mpc.replace(backoff_multiplier=gamma), closed_loop=cl.replace(calibrated=())
        )
        result = campaign(name, cfg, _campaign_name(name, gamma))
        value = rate_bound(result, cal.metric, cal.bound)
        return {
            "gamma": gamma,
            "bound_value": value,
            "meets_target": value is not None and value <= target,
            "step_violation_rate": result["step_violation_rate"]["estimate"],
            "unplanned_rate": ((result.get("diagnosis") or {}).get("unplanned_rate") or {}).get(
                "estimate"
            ),
            "band_cost_mean": result["band_cost"]["mean"],
            "campaign": f"{_campaign_name(name, gamma)}.json",
        }

    out: dict[str, Any] = {}
    for name in controllers:
        evals = [evaluate(name, g) for g in cal.grid]
        ok = [e for e in evals if e["meets_target"]]
        if not ok:
            out[name] = {"gamma": closest_gamma(evals), "achieved": False, "evaluations": evals}
            continue
        first = evals.index(ok[0])
        lo, hi = (cal.grid[first - 1], cal.grid[first]) if first > 0 else (None, cal.grid[0])
        if lo is not None:
            for _ in range(cal.refine):
                mid = 0.5 * (lo + hi)
                e = evaluate(name, mid)
                evals.append(e)
                lo, hi = (lo, mid) if e["meets_target"] else (mid, hi)
        out[name] = {
            "gamma": hi,
            "achieved": True,
            "evaluations": sorted(evals, key=lambda e: e["gamma"]),
        }
    references = {}
    for name in cal.reference:
        r = campaign(name, config, f"{CALIBRATION_DIR}/{name}")
        references[name] = {
            "step_violation_rate": r["step_violation_rate"]["estimate"],
            "band_cost_mean": r["band_cost"]["mean"],
        }
    record = {
        "kind": "calibration",
        "seed": cal.seed,
        "runs": cal.runs,
        "metric": cal.metric,
        "bound": cal.bound,
        "probability": mpc.probability,
        "target": target,
        "controllers": out,
        "references": references,
        "settings": cal.to_dict(),
    }
    record["figures"] = _tradeoff_figure(run_dir, record)
    write_json(run_dir / CALIBRATION_FILE, record)
    return record


def _tradeoff_figure(run_dir: Path, record: dict[str, Any]) -> list[str]:
    """Step violation rate against band-phase cost for every evaluated γ."""
    from bayesmpc import save_figure, tradeoff_figure

    curves = {
        name: [
            (e["gamma"], e["step_violation_rate"], e["band_cost_mean"], e["unplanned_rate"])
            for e in c["evaluations"]
        ]
        for name, c in record["controllers"].items()
    }
    chosen = {name: c["gamma"] for name, c in record["controllers"].items()}
    refs = {
        n: (r["step_violation_rate"], r["band_cost_mean"]) for n, r in record["references"].items()
    }
    fig = tradeoff_figure(curves, chosen, refs, target=record["target"])
    (run_dir / CALIBRATION_DIR).mkdir(parents=True, exist_ok=True)
    paths = save_figure(fig, run_dir / CALIBRATION_DIR / "tradeoff")
    return [p.relative_to(run_dir).as_posix() for p in paths]


def read_calibration(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """``RUN/calibration.json``, or ``None`` if the run was not calibrated."""
    path = Path(run_dir) / CALIBRATION_FILE
    if not path.is_file():
        return None
    record = read_json(path)
    if not isinstance(record, dict) or record.get("kind") != "calibration":
        raise ValueError(f"{path} is not a calibration file (kind must be 'calibration')")
    return record


def apply_calibration(
    run_dir: str | os.PathLike, config: CaseStudyConfig
) -> tuple[CaseStudyConfig, dict[str, Any] | None]:
    """``config`` with the calibrated γ of ``RUN/calibration.json`` (if any) and its summary."""
    record = read_calibration(run_dir)
    if record is None:
        return config, None
    pairs = tuple((name, float(c["gamma"])) for name, c in sorted(record["controllers"].items()))
    cl = config.closed_loop.replace(calibrated=pairs)
    info = {
        "file": CALIBRATION_FILE,
        "seed": int(record["seed"]),
        "runs": int(record["runs"]),
        "metric": record["metric"],
        "bound": record["bound"],
        "gammas": dict(pairs),
    }
    return config.replace(closed_loop=cl), info


def cli_main(args: argparse.Namespace) -> int:
    """``bayesmpc calibrate``: calibrate and print the chosen γ per controller."""
    from bayesmpc.case_studies.wwtp.config import load_config

    record = calibrate(
        args.run,
        tuple(args.controllers)
        if not isinstance(args.controllers, str)
        else tuple(c.strip() for c in args.controllers.split(",") if c.strip()),
        config=load_config(args.config),
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.quiet,
    )
    for name, c in record["controllers"].items():
        state = (
            "meets" if c["achieved"] else "does NOT meet (the gamma with the smallest bound kept)"
        )
        print(f"{name}: gamma = {c['gamma']:.4f}, {state} the target {record['target']:g}")
    print(f"wrote {Path(args.run) / CALIBRATION_FILE}")
    return 0
