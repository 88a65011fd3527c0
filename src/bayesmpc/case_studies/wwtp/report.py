"""The reproduction report: ``report.html`` (self-contained) and ``report.md``.

Built from the ``results.json`` dict of :mod:`bayesmpc.case_studies.wwtp.reproduce`, the
``timing.json`` of the computation-time study and the PNG figures under
``DIR/figures/``. The HTML embeds every figure as a base64 PNG, so the single file can
be mailed or archived; the Markdown refers to ``figures/<name>.png``. Every sentence
of the plain-language reading is computed from the numbers.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bayesmpc import Block, Figure, Table, fmt, read_json, write_document

MODEL_LABELS = {"gp": "GP", "sparse-gp": "sparse GP", "bnn": "BNN"}
FIGURE_CAPTIONS = {
    "calibration": (
        "Calibration on the test set: observed against expected frequency of the predictive "
        "distribution (the diagonal is perfect calibration; the legend gives the "
        "miscalibration area)."
    ),
    "std_heatmaps": (
        "Predictive (latent) standard deviation of each learned model over the (X, S) plane, "
        "with the training points on top: uncertainty is low where data were seen."
    ),
    "step_response": (
        "Open-loop step response without noise from the plant's steady state: the true "
        "plant, the nominal model, and the nominal model plus each learned mean."
    ),
    "std_heatmaps_zoom": (
        "The same heat maps zoomed on the steady states: each model's own training points "
        "(the exact GP's subset), the plant's steady states of the step targets (crosses) "
        "and the edge of the data support (δ = 0.5, dashed), beyond which caution inflates "
        "the variance."
    ),
    "step_bands_X": (
        "Multi-step predictive distributions of the biomass X for each step target (rows) and "
        "hybrid model (columns), propagated as the stochastic MPC does: the hybrid mean and "
        "the 95 % band without caution (dark) and with caution (light), against the true plant."
    ),
    "step_targets": (
        "Open-loop biomass RMSE (left) and coverage of the plant's X by the 95 % band (right) "
        "against the step target; the grey span is the F range of the training data at steady "
        "state, the dotted line the 90 % coverage the caution must reach."
    ),
    "closed_loop": (
        "Closed loop of every controller on the same influent and noise realization: biomass "
        "X with the band (grey), a zoom on the lower edge, and the flow rate F."
    ),
    "timing": (
        "Computation-time study: median step time of the stochastic MPC (bars: bootstrap "
        "interval of the median) against the training points of the exact GP (log-log), in "
        "each formulation of the learned mean, with the sparse GP and the BNN (dashed, its "
        "interval shaded) as references, and the crossover with the BNN (dash-dotted, its "
        "bootstrap interval shaded)."
    ),
}
SECTION_FIGURES = {
    "models": ("calibration", "std_heatmaps", "std_heatmaps_zoom", "step_response"),
    "trust": ("step_targets", "step_bands_X"),
    "closed_loop": ("closed_loop",),
    "timing": ("timing",),
}


def _fixed(value: float | None, decimals: int = 1) -> str:
    return "–" if value is None else f"{value:.{decimals}f}"


# -- sections -----------------------------------------------------------------------------------
def _setup(results: Mapping[str, Any], quick: bool) -> list[Block]:
    cfg = results["config"]
    d, tr, cl, tm = cfg["data"], cfg["training"], cfg["closed_loop"], cfg.get("timing", {})
    mpc = cfg["mpc"]
    band = cfg["wwtp"]["funnel"]["start_time"]
    n = results["data"]
    items = [
        f"Training data: {d['runs']} closed-loop runs of {d['days']:g} d of the nominal MPC "
        f"(horizon {d['horizon']}) on the noisy Contois plant: {n['n_points']} transitions, "
        f"{n['n_train']} for training and {n['n_test']} for testing.",
        f"Models of the mismatch d (one per output X, S): exact GP on the training subset thinned "
        f"at distance {tr['gp']['subset_threshold']:g} (standardized), sparse GP with "
        f"{tr['sparse_gp']['n_inducing']} inducing points on the whole training split, and a BNN "
        f"({', '.join(str(h) for h in tr['bnn']['hidden'])} ReLU units) trained by PBP for "
        f"{tr['bnn']['n_epochs']} epochs.",
        f"Closed loop: {cl['days']:g} d, horizon N = {mpc['horizon']}, biomass band from "
        f"t = {band:g} d, chance-constraint probability {mpc['probability']:g} "
        f"({mpc['tightening']} tightening); controllers {', '.join(cl['controllers'])}.",
    ]
    if tm:
        items.append(
            f"Computation-time study: exact GPs on {', '.join(map(str, tm['gp_sizes']))} points, "
            f"sparse GPs on {', '.join(str(s) if s else 'all' for s in tm['sparse_sizes'])} "
            f"points and the BNN, each with the learned mean {' and '.join(tm['formulations'])}; "
            f"{tm['steps']} timed steps each (after {tm['warmup']} untimed) from the band start, "
            f"{tm['clock']} time, {'with' if tm['jit'] else 'without'} JIT."
        )
    blocks: list[Block] = [("h2", "Setup"), ("ul", items)]
    if quick:
        blocks.insert(
            1,
            (
                "note",
                "Quick mode: a shrunken problem for checking the pipeline end to end (fewer runs, "
                "days, epochs and GP sizes; the plant starts near its steady state and the band "
                f"starts at {band:g} d with settled edges). Its numbers are not the case study's "
                "results.",
            ),
        )
    return blocks


def _gp_table(results: Mapping[str, Any]) -> Table:
    rows = []
    for out, g in results["gp"].items():
        rows.append(
            [
                f"GP_{out}",
                fmt(g["n_subset"]),
                fmt(list(g["lengthscales"])),
                fmt(g["signal_variance"]),
                fmt(g["noise_variance"]),
            ]
        )
    return Table(
        "Exact GP hyperparameters (standardized units; noise variance fixed)",
        ["model", "subset points", "length scales (X, S)", "signal variance", "noise variance"],
        rows,
        [False, True, True, True, True],
    )


def _metric_table(metrics: Mapping[str, Any]) -> Table:
    rows = []
    for kind in _models_in(metrics):
        for out, m in metrics[kind].items():
            rows.append(
                [
                    MODEL_LABELS.get(kind, kind),
                    f"d_{out}",
                    fmt(m.get("rmse")),
                    fmt(m.get("nll")),
                    fmt(m.get("miscalibration_area")),
                    fmt(m.get("coverage_90")),
                    fmt(m.get("n_test")),
                ]
            )
    return Table(
        "Test-set metrics (standardized units; NLL and calibration include the noise)",
        ["model", "output", "RMSE", "NLL", "miscalibration area", "90 % coverage", "test points"],
        rows,
        [False, False, True, True, True, True, True],
    )


def _models_in(metrics: Mapping[str, Any]) -> list[str]:
    listed = metrics.get("meta", {}).get("models")
    if listed:
        return [k for k in listed if k in metrics]
    return [k for k in MODEL_LABELS if k in metrics]


def _open_loop_table(open_loop: Mapping[str, Any]) -> Table | None:
    systems = open_loop.get("systems") if open_loop else None
    if not systems:
        return None
    setup = open_loop.get("setup", {})
    rows = []
    for name, states in systems.items():
        rows.append(
            [
                _system_label(name),
                *(
                    v
                    for s in ("X", "S")
                    for v in (_fixed(states[s]["final"]), _fixed(states[s]["rmse"]))
                ),
            ]
        )
    caption = (
        f"Open-loop step F {fmt(setup.get('F_before'))} → {fmt(setup.get('F_after'))} L/d over "
        f"{fmt(setup.get('days'))} d: final value and RMSE against the plant, mg/L"
    )
    return Table(
        caption,
        ["system", "X final", "X RMSE", "S final", "S RMSE"],
        rows,
        [False, True, True, True, True],
    )


def _steps_table(steps: Mapping[str, Any]) -> Table | None:
    targets = steps.get("targets") if steps else None
    if not targets:
        return None
    setup = steps.get("setup", {})
    level = setup.get("band_level", 0.95)
    rows = []
    for entry in targets.values():
        where = "outside" if entry.get("outside_data") else "inside"
        nominal = entry["systems"]["nominal"]["X"]["rmse"]
        for name, sysm in entry["systems"].items():
            if name == "nominal":
                continue
            x = sysm["X"]
            kind = name.split("+", 1)[1]
            rows.append(
                [
                    f"{entry['F']:g}",
                    where,
                    fmt(entry.get("support_deficit", {}).get(kind), 2),
                    MODEL_LABELS.get(kind, kind),
                    _fixed(nominal),
                    _fixed(x["rmse"]),
                    f"{x['coverage']:.0%}",
                    f"{x['coverage_caution']:.0%}",
                    f"{x.get('coverage_latent', float('nan')):.0%}",
                    _fixed(x["mean_std"]),
                    _fixed(x["mean_std_caution"]),
                ]
            )
    lo, hi = setup.get("steady_state_F_range", (None, None))
    caption = (
        f"Open-loop steps from F = {fmt(setup.get('F_before'))} L/d over {fmt(setup.get('days'))} "
        f"d to each target; 'inside' means within the training data's steady-state F range "
        f"[{fmt(lo)}, {fmt(hi)}] L/d. RMSE of X (mg/L) of the nominal and the hybrid mean; "
        f"coverage of the plant's X by the {level:.0%} band of the stochastic MPC's propagation "
        "without and with caution, and of the model-only band (without process noise); mean "
        "band standard deviation (mg/L); δ: data-support deficit of the target's steady state."
    )
    return Table(
        caption,
        [
            "F [L/d]",
            "data",
            "δ",
            "model",
            "nominal RMSE",
            "hybrid RMSE",
            "coverage",
            "with caution",
            "model-only",
            "std",
            "std, caution",
        ],
        rows,
        [True, False, True, False, True, True, True, True, True, True, True],
    )


def _loro_table(metrics: Mapping[str, Any]) -> Table | None:
    loro = metrics.get("leave_one_run_out")
    if not loro:
        return None
    rows = []
    for kind, per_output in loro["standardized"].items():
        for out, m in per_output.items():
            r = metrics.get(kind, {}).get(out, {})
            c = loro.get("caution", {}).get("standardized", {}).get(kind, {}).get(out, {})
            rows.append(
                [
                    MODEL_LABELS.get(kind, kind),
                    f"d_{out}",
                    fmt(r.get("rmse")),
                    fmt(m.get("rmse")),
                    fmt(r.get("nll")),
                    fmt(m.get("nll")),
                    fmt(r.get("miscalibration_area")),
                    fmt(m.get("miscalibration_area")),
                    fmt(m.get("coverage_90")),
                    fmt(c.get("nll")),
                    fmt(c.get("miscalibration_area")),
                    fmt(c.get("coverage_90")),
                ]
            )
    return Table(
        "Random split (the paper's protocol) against leave-one-run-out (each closed-loop run "
        "held out in turn, models refitted on the others' training samples): standardized "
        "RMSE, NLL, miscalibration area and 90 % coverage; the last three columns with the "
        "caution's inflated variance.",
        [
            "model",
            "output",
            "RMSE random",
            "RMSE LORO",
            "NLL random",
            "NLL LORO",
            "miscal. random",
            "miscal. LORO",
            "cov. 90 % LORO",
            "NLL LORO, caution",
            "miscal. LORO, caution",
            "cov. 90 % LORO, caution",
        ],
        rows,
        [False, False, *[True] * 10],
    )


def _reading_trust(metrics: Mapping[str, Any]) -> list[str]:
    steps = metrics.get("open_loop_steps", {})
    targets = steps.get("targets", {})
    lines = []
    for entry in targets.values():
        where = "outside" if entry.get("outside_data") else "inside"
        nominal = entry["systems"]["nominal"]["X"]["rmse"]
        models = {k.split("+", 1)[1]: v["X"] for k, v in entry["systems"].items() if "+" in k}
        worse = [MODEL_LABELS.get(k, k) for k, x in models.items() if x["rmse"] > nominal]
        low = [
            f"{MODEL_LABELS.get(k, k)} ({x['coverage_caution']:.0%})"
            for k, x in models.items()
            if x["coverage_caution"] < 0.9
        ]
        text = (
            f"F = {entry['F']:g} L/d ({where} the data): "
            + (
                f"the {_names(worse)} hybrid mean is farther from the plant than the nominal model"
                if worse
                else "every hybrid mean is closer to the plant than the nominal model"
            )
            + f" (nominal X RMSE {nominal:.1f} mg/L); "
            + (
                f"with caution the 95 % band covers the plant's X on less than 90 % of the "
                f"samples for {', '.join(low)}."
                if low
                else "with caution every band covers the plant's X on at least 90 % of the samples."
            )
        )
        lines.append(text)
    loro = metrics.get("leave_one_run_out", {}).get("standardized", {})
    if loro:
        parts = []
        for kind, per_output in loro.items():
            r = metrics.get(kind, {}).get("X", {}).get("rmse")
            m = per_output.get("X", {}).get("rmse")
            if r and m:
                parts.append(f"{MODEL_LABELS.get(kind, kind)} {m / r:.2f}×")
        if parts:
            lines.append(
                "Leave-one-run-out against the random split, ratio of the d_X test RMSE: "
                + ", ".join(parts)
                + " (above 1: the random split was optimistic)."
            )
    return lines


def _system_label(name: str) -> str:
    if name.startswith("nominal+"):
        return f"nominal + {MODEL_LABELS.get(name[8:], name[8:])} mean"
    return {"plant": "true plant", "nominal": "nominal model"}.get(name, name)


def _planned_split(r: Mapping[str, Any]) -> str:
    """``planned / unplanned`` violations, or ``?`` for results without the diagnosis."""
    if "planned_lower" not in r:
        return "?"
    planned = r["planned_lower"] + r["planned_upper"]
    return f"{planned} / {r['unplanned_lower'] + r['unplanned_upper']}"


def _z_coverage(r: Mapping[str, Any]) -> str:
    z = r.get("z_calibration") or {}
    return _fixed(z["inside_90"] / z["n"], 2) if z.get("n") else "–"


def _closed_loop_table(cl: Mapping[str, Any]) -> Table:
    rows = []
    for name, r in cl.items():
        rows.append(
            [
                name,
                f"{r['violations']} / {r.get('n_band_steps', '?')}",
                _planned_split(r),
                _fixed(r["max_violation"], 2),
                _z_coverage(r),
                fmt(r["cost"]),
                fmt(r.get("band_cost")),
                _fixed(r["median_step_ms"]),
                _fixed(r["p90_step_ms"]),
                _fixed(r["total_time_s"]),
                str(r["failures"]),
            ]
        )
    return Table(
        "Closed loop: band violations (steps outside the band / steps with the band active; "
        "planned: the plan already used slack at its first stage, unplanned: it did not), "
        "coverage of X by the one-step 90 % prediction interval, realized cost (whole run "
        "and band phase) and solver time",
        [
            "controller",
            "violations",
            "planned / unplanned",
            "max violation [mg/L]",
            "90 % coverage of X",
            "cost",
            "band-phase cost",
            "median step [ms]",
            "p90 step [ms]",
            "total solver [s]",
            "failed solves",
        ],
        rows,
        [False, True, True, True, True, True, True, True, True, True, True],
    )


def _formulation_cells(run: Mapping[str, Any]) -> list[str]:
    lo, hi = run["interval_ms"]
    slow = run.get("fallbacks", 0) + run.get("failures", 0)
    return [
        _fixed(run.get("build_s"), 1),
        f"{run['median_step_ms']:.1f} [{lo:.1f}, {hi:.1f}]",
        f"{run['q25_ms']:.1f}–{run['q75_ms']:.1f}",
        str(slow),
    ]


def _timing_table(timing: Mapping[str, Any]) -> Table:
    forms = list(timing.get("formulations", []))
    rows = []
    entries = [
        *(("exact GP", e) for e in sorted(timing.get("gp", []), key=lambda e: e["n_points"])),
        *(("sparse GP", e) for e in timing.get("sparse_gp", [])),
        *([("BNN", timing["bnn"])] if timing.get("bnn") else []),
    ]
    for label, e in entries:
        cells = [label, str(e["n_points"]), _fixed(e.get("fit_s"), 1)]
        for f in forms:
            cells += _formulation_cells(e["formulations"][f])
        rows.append(cells)
    header = ["model", "points", "fit [s]"]
    for f in forms:
        header += [
            f"{f}: build [s]",
            f"{f}: median [ms] [interval]",
            f"{f}: quartiles [ms]",
            f"{f}: fallbacks + failures",
        ]
    w = timing.get("window", {})
    conf = timing.get("settings", {}).get("confidence", 0.95)
    return Table(
        f"Stochastic MPC per formulation of the learned mean: {timing.get('clock', 'cpu')} time "
        f"of the controller's step over {w.get('timed_steps')} steps from t = "
        f"{w.get('start_d', 0):g} d (median, its {conf:.0%} bootstrap interval, quartiles); "
        "fit time (both outputs; for the trained sparse GP and BNN their training time), "
        "build time (constructing the controller, once, wall) and the timed steps "
        "re-solved by IPOPT or failed",
        header,
        rows,
        [False, True, True, *([True, True, True, True] * len(forms))],
    )


def _crossover_cells(c: Mapping[str, Any] | None, sizes: Sequence[int]) -> list[str]:
    if not c:
        return ["–", "–", "–"]
    lo, hi = c["interval"]
    first, last = (min(sizes), max(sizes)) if sizes else (0, 0)
    lo_s = f"{lo:.0f}" if lo is not None else f"< {first}"
    hi_s = f"{hi:.0f}" if hi is not None else f"> {last}"
    size = {
        "crossed": f"{c['size']:.0f}" if c.get("size") is not None else "–",
        "above-at-every-size": f"< {first}",
        "not-within-sizes": f"> {last}",
    }[c["status"]]
    return [size, f"[{lo_s}, {hi_s}]", f"{c['fraction']['crossed']:.0%}"]


def _crossover_table(timing: Mapping[str, Any]) -> Table | None:
    crossover = timing.get("crossover") or {}
    if not any(crossover.values()):
        return None
    sizes = [e["n_points"] for e in timing.get("gp", [])]
    conf = timing.get("settings", {}).get("confidence", 0.95)
    rows = [[f, *_crossover_cells(c, sizes)] for f, c in crossover.items()]
    return Table(
        "Crossover with the BNN: the number of exact-GP training points from which on the "
        "GP's median step costs more than the BNN's (interpolated in log-log scale), its "
        f"{conf:.0%} bootstrap interval over the step times, and the share of bootstrap "
        "replicates that cross within the sizes measured",
        ["learned mean", "crossover n", "interval", "replicates crossing"],
        rows,
        [False, True, True, True],
    )


def _stage_table(stages: Mapping[str, Any]) -> Table:
    rows = [
        [name, _fixed(s["seconds"]), "reused" if s["cached"] else "computed"]
        for name, s in stages.items()
    ]
    return Table(
        "Stages: computation time when computed, and whether this run reused it",
        ["stage", "seconds", "this run"],
        rows,
        [False, True, False],
    )


# -- plain-language reading ---------------------------------------------------------------------
def _best(items: Mapping[str, float], lowest: bool = True) -> str:
    return (min if lowest else max)(items, key=items.__getitem__)


def _reading_models(metrics: Mapping[str, Any]) -> list[str]:
    kinds = _models_in(metrics)
    lines = []
    for out in ("X", "S"):
        rmse = {k: metrics[k][out]["rmse"] for k in kinds if out in metrics[k]}
        area = {k: metrics[k][out]["miscalibration_area"] for k in kinds if out in metrics[k]}
        if not rmse:
            continue
        br, ba = _best(rmse), _best(area)
        lines.append(
            f"For d_{out}, the lowest test RMSE is the {MODEL_LABELS.get(br, br)}'s "
            f"({rmse[br]:.3g}, standardized) and the best calibrated is the "
            f"{MODEL_LABELS.get(ba, ba)} (miscalibration area {area[ba]:.3g}; 0 is perfect)."
        )
    systems = metrics.get("open_loop", {}).get("systems", {})
    nominal = systems.get("nominal", {}).get("X", {}).get("rmse")
    learned = {
        k[8:]: v["X"]["rmse"]
        for k, v in systems.items()
        if k.startswith("nominal+") and v["X"]["rmse"] is not None
    }
    if nominal is not None and learned:
        parts = ", ".join(f"{MODEL_LABELS.get(k, k)} mean {v:.1f}" for k, v in learned.items())
        better = [k for k, v in learned.items() if v < nominal]
        better = [MODEL_LABELS.get(k, k) for k in better]
        verdict = (
            f"so adding the {_names(better)} mean brings the model closer to the plant"
            if better
            else "so no learned mean improves on the nominal model here"
        )
        lines.append(
            f"In the open-loop step, the nominal model's biomass is off the plant's by "
            f"{nominal:.1f} mg/L (RMSE); with a learned mismatch: {parts} mg/L, {verdict}."
        )
    return lines


def _reading_closed_loop(cl: Mapping[str, Any]) -> list[str]:
    if not cl:
        return []
    n_band = max(int(r.get("n_band_steps", 0)) for r in cl.values())
    counts = ", ".join(f"{name} {r['violations']}" for name, r in cl.items())
    lines = [f"Steps outside the biomass band (of {n_band} steps with the band active): {counts}."]
    clean = [n for n, r in cl.items() if r["violations"] == 0]
    most = max(r["violations"] for r in cl.values())
    worst = [n for n, r in cl.items() if r["violations"] == most]
    if most == 0:
        lines.append("No controller left the band.")
    elif len(worst) == len(cl):
        lines.append(
            f"Every controller left the band on the same {most} steps "
            f"({100 * most / max(n_band, 1):.0f} % of the band steps): here the band, not the "
            "model, decides."
        )
    else:
        peak = max(cl[n]["max_violation"] for n in worst)
        lines.append(
            f"Most violations: {_names(worst)} ({most} steps, "
            f"{100 * most / max(n_band, 1):.1f} % of the band steps, by up to {peak:.2f} mg/L)"
            + (f"; {_names(clean)} never left the band." if clean else ".")
        )
    failed = {n: r["failures"] for n, r in cl.items() if r.get("failures")}
    if failed:
        lines.append(
            "Steps where the solver did not converge (iteration limit or failure): "
            + ", ".join(f"{n} {k}" for n, k in failed.items())
            + "; those steps also take the longest."
        )
    for kind in MODEL_LABELS:
        h, s = cl.get(f"hybrid-{kind}"), cl.get(f"smpc-{kind}")
        if h and s:
            word = (
                "fewer"
                if s["violations"] < h["violations"]
                else "more"
                if s["violations"] > h["violations"]
                else "as many"
            )
            lines.append(
                f"With the {MODEL_LABELS[kind]}, the stochastic MPC had {word} violations than the "
                f"hybrid MPC ({s['violations']} vs {h['violations']}) at a realized cost "
                f"{_ratio_words(s['cost'], h['cost'])} and a median step time of "
                f"{s['median_step_ms']:.1f} ms vs {h['median_step_ms']:.1f} ms."
            )
    return lines


def _names(names: Sequence[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def _ratio_words(a: float, b: float) -> str:
    if b == 0:
        return f"of {a:.3g}"
    r = a / b
    if abs(r - 1) < 0.005:
        return "about equal"
    return f"{abs(r - 1) * 100:.0f} % {'higher' if r > 1 else 'lower'}"


def _crossover_words(c: Mapping[str, Any] | None, gp: Sequence[Mapping[str, Any]]) -> str:
    """How the exact GP compares with the BNN, with the crossover and its interval."""
    if not c:
        return ""
    first, last = gp[0]["n_points"], gp[-1]["n_points"]
    if c["status"] == "above-at-every-size":
        return f"the exact GP costs more than the BNN at every size measured (from {first} points)"
    if c["status"] == "not-within-sizes":
        return f"the exact GP stays cheaper than the BNN up to {last} points: no crossover within the sizes measured"
    lo, hi = c["interval"]
    lo_s = f"{lo:.0f}" if lo is not None else f"below {first}"
    hi_s = f"{hi:.0f}" if hi is not None else f"beyond {last}"
    conf = c.get("confidence", 0.95)
    return (
        f"the exact GP costs more than the BNN from n ≈ {c['size']:.0f} training points on "
        f"({conf:.0%} bootstrap interval {lo_s}–{hi_s})"
    )


def _monotone_words(gp: Sequence[Mapping[str, Any]], f: str) -> str | None:
    """A note where the GP's median step does not grow with n (None when it does)."""
    med = [e["formulations"][f]["median_step_ms"] for e in gp]
    drops = [
        f"{a['n_points']} → {b['n_points']}"
        for a, b, ma, mb in zip(gp, gp[1:], med, med[1:], strict=False)
        if mb < ma
    ]
    if not drops:
        return None
    return f"not monotone in n ({_names(drops)} points: the median falls)"


def _reading_timing(timing: Mapping[str, Any]) -> list[str]:
    gp = sorted(timing.get("gp", []), key=lambda e: e["n_points"])
    bnn = timing.get("bnn")
    sparse = sorted(timing.get("sparse_gp", []), key=lambda e: e["n_points"])
    forms = list(timing.get("formulations", []))
    crossover = timing.get("crossover") or {}
    lines = []
    for f in forms:
        parts = []
        if len(gp) >= 2:
            a, b = gp[0]["formulations"][f], gp[-1]["formulations"][f]
            r = b["median_step_ms"] / max(a["median_step_ms"], 1e-12)
            parts.append(
                f"from {gp[0]['n_points']} to {gp[-1]['n_points']} training points the exact "
                f"GP's median step goes from {a['median_step_ms']:.1f} to "
                f"{b['median_step_ms']:.1f} ms ({r:.1f}×)"
            )
            note = _monotone_words(gp, f)
            if note:
                parts.append(f"the curve is {note}")
        if bnn:
            rb = bnn["formulations"][f]
            lo, hi = rb["interval_ms"]
            parts.append(
                f"the BNN's step takes {rb['median_step_ms']:.1f} ms [{lo:.1f}, {hi:.1f}] "
                "whatever the data size"
            )
        if gp and bnn:
            parts.append(_crossover_words(crossover.get(f), gp))
        if parts:
            lines.append(f"Learned mean {f}: " + "; ".join(parts) + ".")
    if len(forms) == 2 and bnn and gp:
        a, b = forms
        ratio = {
            label: e["formulations"][a]["median_step_ms"] / e["formulations"][b]["median_step_ms"]
            for label, e in (
                ("the BNN", bnn),
                (f"the exact GP with {gp[-1]['n_points']} points", gp[-1]),
            )
        }
        lines.append(
            f"The {a} formulation takes "
            + " and ".join(f"{r:.1f}× the {b} one's time for {label}" for label, r in ratio.items())
            + "."
        )
    for e in sparse:
        meds = ", ".join(f"{e['formulations'][f]['median_step_ms']:.1f} ms ({f})" for f in forms)
        lines.append(
            f"The sparse GP's cost is set by its {timing.get('sparse_n_inducing')} inducing points, "
            f"not the data: {meds} with {e['n_points']} training points."
        )
    slow = [
        f"{label} with {e['n_points']} points ({f}): {r['fallbacks']} re-solved by IPOPT, "
        f"{r['failures']} failed"
        for label, group in (("exact GP", gp), ("sparse GP", sparse), ("BNN", [bnn] if bnn else []))
        for e in group
        for f, r in e["formulations"].items()
        if r.get("fallbacks") or r.get("failures")
    ]
    if slow:
        lines.append(
            "Timed steps the real-time iteration did not solve itself: " + "; ".join(slow) + "."
        )
    if lines:
        clock = "CPU" if timing.get("clock") == "cpu" else "wall-clock"
        jit = "compiled with JIT" if timing.get("jit") else "in CasADi's virtual machine (no JIT)"
        lines.append(
            f"Times are {clock} times of the whole controller step, {jit}, on the machine that "
            "ran the stage; other load on it inflates them."
        )
    return lines


# -- assembly -----------------------------------------------------------------------------------
def _figures(out_dir: Path) -> dict[str, Path]:
    fig_dir = out_dir / "figures"
    found = sorted(fig_dir.rglob("*.png")) if fig_dir.is_dir() else []
    return {p.relative_to(fig_dir).with_suffix("").as_posix(): p for p in found}


def _figure_blocks(names: Sequence[str], figures: dict[str, Path]) -> list[Block]:
    blocks: list[Block] = []
    for name in names:
        if name in figures:
            caption = FIGURE_CAPTIONS.get(name, f"Figure {name}.")
            blocks.append(("figure", Figure(figures.pop(name), caption)))
    return blocks


def build_document(out_dir: Path, results: Mapping[str, Any], quick: bool) -> list[Block]:
    """The report as a list of blocks (rendered to HTML and Markdown)."""
    timing_path = out_dir / "timing.json"
    timing = read_json(timing_path) if timing_path.is_file() else {}
    metrics = results.get("metrics", {})
    cl = results.get("closed_loop", {})
    figures = _figures(out_dir)
    blocks: list[Block] = [
        ("h1", "Wastewater case study: reproduction report"),
        (
            "meta",
            f"bayesmpc {results.get('version')} · seed {results.get('seed')}"
            + (" · quick mode" if quick else ""),
        ),
        ("h2", "What the results show"),
    ]
    for title, lines in (
        ("Learned models", _reading_models(metrics)),
        ("Trust at new operating points", _reading_trust(metrics)),
        ("Closed loop", _reading_closed_loop(cl)),
        ("Computation time", _reading_timing(timing)),
    ):
        if lines:
            blocks += [("h3", title), ("ul", lines)]
    blocks += [
        *_setup(results, quick),
        ("h2", "Learned mismatch models"),
        ("table", _gp_table(results)),
        ("table", _metric_table(metrics)),
    ]
    open_loop = _open_loop_table(metrics.get("open_loop", {}))
    if open_loop is not None:
        blocks.append(("table", open_loop))
    loro = _loro_table(metrics)
    if loro is not None:
        blocks.append(("table", loro))
    blocks += _figure_blocks(SECTION_FIGURES["models"], figures)
    steps = _steps_table(metrics.get("open_loop_steps", {}))
    if steps is not None:
        blocks += [("h2", "Trust at new operating points: multi-step bands"), ("table", steps)]
        blocks += _figure_blocks(SECTION_FIGURES["trust"], figures)
    blocks += [("h2", "Closed-loop comparison"), ("table", _closed_loop_table(cl))]
    blocks += _figure_blocks(SECTION_FIGURES["closed_loop"], figures)
    if timing:
        blocks += [("h2", "Computation-time study"), ("table", _timing_table(timing))]
        crossover = _crossover_table(timing)
        if crossover is not None:
            blocks.append(("table", crossover))
    blocks += _figure_blocks(SECTION_FIGURES["timing"], figures)
    if figures:
        blocks += [("h2", "Other figures"), *_figure_blocks(list(figures), figures)]
    blocks += [("h2", "Stages"), ("table", _stage_table(results.get("stages", {})))]
    return blocks


def write_report(
    out_dir: str | os.PathLike, results: Mapping[str, Any], quick: bool = False
) -> tuple[Path, Path]:
    """Write ``out_dir/report.html`` and ``out_dir/report.md``; returns both paths."""
    return write_document(out_dir, build_document(Path(out_dir), results, quick))
