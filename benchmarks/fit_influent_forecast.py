"""Fit the S_f forecast (a GP in time) on the training data and check it on fresh influents.

Prints and records (benchmarks/results/influent_forecast.json):

- the maximum-marginal-likelihood kernel on the S_f series of ``RUN/dataset.csv``
  (the defaults of ``[closed_loop.forecast]`` come from this fit);
- on ``--check`` fresh influent realizations (seeded, as in the closed loops), the
  forecast error and the standardized error z at 1, 2 and 4 d ahead, against holding
  the current value (the spec's constant prediction).

Run:

    python benchmarks/fit_influent_forecast.py --data RUN
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np
import pandas as pd

from bayesmpc.case_studies.wwtp.closed_loop import InfluentForecastSettings
from bayesmpc.case_studies.wwtp.plant import Influent, WWTPSettings
from bayesmpc.disturbances import GaussianProcessForecast
from bayesmpc.io import write_json

RESULTS = Path(__file__).resolve().parent / "results"
AHEAD_D = (1.0, 2.0, 4.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="directory with dataset.csv")
    parser.add_argument("--check", type=int, default=200, help="fresh influents to check on")
    parser.add_argument("--thin", type=int, default=4, help="fit on every thin-th sample")
    args = parser.parse_args()
    wwtp = WWTPSettings()
    table = pd.read_csv(args.data / "dataset.csv")
    series = [
        (g.sort_values("k")["t"].to_numpy(), g.sort_values("k")["Sf"].to_numpy())
        for _, g in table.groupby("run")
    ]
    kernel = GaussianProcessForecast.fit(
        [(t[:: args.thin], y[:: args.thin]) for t, y in series], lengthscale=2.0, noise=1.0
    )
    defaults = InfluentForecastSettings()
    gp = GaussianProcessForecast([kernel], window=defaults.window, stride=defaults.stride)
    steps = [round(a / wwtp.dt) for a in AHEAD_D]
    z, err_gp, err_const = [], [], []
    for r in range(args.check):
        influent = Influent.draw(wwtp.influent, np.random.default_rng([777, r, 2]))
        t_now = 30.0 + 20.0 * (r / max(args.check - 1, 1))  # origins across the band phase
        gp.reset()
        for t in t_now - wwtp.dt * np.arange(defaults.window)[::-1]:
            gp.observe(t, np.array([influent(t)]))
        times = t_now + wwtp.dt * np.array(steps)
        f = gp.forecast(times)
        truth = influent(times)
        sd = np.sqrt(np.diag(f.cov))
        z.append((truth - f.mean[:, 0]) / sd)
        err_gp.append(np.abs(truth - f.mean[:, 0]))
        err_const.append(np.abs(truth - influent(t_now)))
    z, err_gp, err_const = np.array(z), np.array(err_gp), np.array(err_const)
    rows = []
    for j, a in enumerate(AHEAD_D):
        rows.append(
            {
                "ahead_d": a,
                "mean_abs_error_gp_mg_L": float(err_gp[:, j].mean()),
                "mean_abs_error_constant_mg_L": float(err_const[:, j].mean()),
                "z_std": float(z[:, j].std()),
                "coverage_95": float(np.mean(np.abs(z[:, j]) <= 1.959964)),
            }
        )
        print(
            f"{a:4.1f} d ahead: |error| GP {rows[-1]['mean_abs_error_gp_mg_L']:6.1f} mg/L, "
            f"constant {rows[-1]['mean_abs_error_constant_mg_L']:6.1f} mg/L; z std "
            f"{rows[-1]['z_std']:.2f}, 95 % coverage {rows[-1]['coverage_95']:.3f}"
        )
    print(f"kernel: {kernel.to_dict()}")
    write_json(
        RESULTS / "influent_forecast.json",
        {
            "command": "python benchmarks/fit_influent_forecast.py --data RUN",
            "machine": platform.platform(),
            "n_series": len(series),
            "kernel": kernel.to_dict(),
            "window": defaults.window,
            "stride": defaults.stride,
            "check_realizations": args.check,
            "check": rows,
        },
    )
    print(f"wrote {RESULTS / 'influent_forecast.json'}")


if __name__ == "__main__":
    main()
