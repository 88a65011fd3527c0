"""Overhead crane under wind: a stochastic-MPC benchmark from the literature.

The benchmark of docs/spec/crane-benchmark.md (L. Hewing and M. N. Zeilinger, IEEE
Control Systems Letters 4(2), 2020, Section V), built with the public API of bayesmpc
only. The design and the results are in docs/crane.md.

    python examples/crane.py --runs 2000 --workers 2 --seed 0 --out runs/crane

Design, in short: the plant and the controller's model are the zero-order-hold
discretization of the crane linearized at the origin. The measured states reveal the
past wind exactly (x⁺ − A x − B u = E w), so the wind of the horizon is forecast by its
exact Gaussian conditional given its past (a Gaussian process in time with the spec's
kernel). The MPC is re-solved from the measured state every step, with an LQR feedback
assumed over the horizon for the covariance, and tightens every constraint edge by its
Gaussian quantile. The applied input is the first planned input, whose back-off is
zero, so |u| ≤ 4 holds exactly; on every step whose tightened first stage is feasible,
each edge holds with at least its probability given the past, hence in closed loop.

Units: position p in m, velocity v in m/s, angle θ in rad, angular velocity r in rad/s,
input u and wind w in N, time in s.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import bayesmpc as bm

TS = 0.1
"""Sampling time, s."""
STATES = ("p", "v", "theta", "r")
BOUNDS = {"p": 1.0, "v": 0.4, "theta": 0.08}
"""|p| ≤ 1 m, |v| ≤ 0.4 m/s, |θ| ≤ 0.08 rad (the last as two one-sided chance constraints)."""
U_MAX = 4.0
"""Hard input bound |u| ≤ 4 N."""
CONSTRAINTS = {
    # name: (state index, sign (+1 upper edge, -1 lower edge, 0 both), bound, spec guarantee)
    "|p| <= 1": (0, 0, BOUNDS["p"], 0.996),
    "|v| <= 0.4": (1, 0, BOUNDS["v"], 0.996),
    "theta >= -0.08": (2, -1, BOUNDS["theta"], 0.90),
    "theta <= 0.08": (2, +1, BOUNDS["theta"], 0.90),
}

DEFAULTS: dict[str, Any] = {
    "steps": 200,  # closed-loop length N̄
    "switch": 100,  # x_ref = (1, 0, 0, 0) for k <= switch, (-1, 0, 0, 0) after
    "horizon": 30,
    "probability": 0.999999,  # per step, two-sided, for |p| <= 1 and |v| <= 0.4
    "theta_probability": 0.9,  # per step, each one-sided constraint on θ
    "feedback_R": 1e-4,  # input weight of the LQR feedback assumed over the horizon
    "jitter": 1e-8,  # white wind variance, N²: K + jitter I is drawn and forecast
    "keep_trajectories": 5,  # runs whose trajectories go into the result (figure)
}


# ----------------------------------------------------------------------------- plant


def crane_system() -> bm.System:
    """The damped cart-pole of the spec: x = (p, v, θ, r), input u, wind w on the load."""
    m, d_p, M, d_M, length, g = 1.0, 10.0, 1.0, 1.0, 1.0, 9.81
    x, u, w = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("w")
    v, th, r = x[1], x[2], x[3]
    c, s = ca.cos(th), ca.sin(th)
    # [[c, l], [m + M, M l c]] [p̈, θ̈]ᵀ = [f1, f2]ᵀ, solved in closed form
    f1 = -g * s - d_M * r / M + w / M * c
    f2 = u - d_p * v - d_M * (v + length * r * c) + M * length * r**2 * s + w
    det = c * M * length * c - length * (m + M)
    p_acc = (M * length * c * f1 - length * f2) / det
    th_acc = (c * f2 - (m + M) * f1) / det
    return bm.System.from_expressions(
        "crane", x, u, w, ca.vertcat(v, p_acc, r, th_acc), STATES, ("u",), ("w",)
    )


@functools.lru_cache(maxsize=1)
def linear_crane() -> tuple[ca.Function, np.ndarray, np.ndarray, np.ndarray]:
    """The plant and model: ``step(x, u, w)`` (ZOH of the linearization at 0) and A, B, E."""
    step = bm.discretize_linear(crane_system(), TS)
    A, B = bm.linearize(step, np.zeros(4), np.zeros(1), np.zeros(1))
    E = np.array(step(np.zeros(4), 0.0, 1.0)).reshape(4, 1)  # the step is linear
    return step, A, B, E


# ------------------------------------------------------------------------------ wind


def wind_covariance(steps: int) -> np.ndarray:
    """The spec's K_ij = 0.02² + 0.2² exp(−½ (i − j)² / 10²) over ``steps`` steps, N²."""
    d = np.subtract.outer(np.arange(steps), np.arange(steps))
    return 0.02**2 + 0.2**2 * np.exp(-0.5 * (d / 10.0) ** 2)


@functools.lru_cache(maxsize=2)
def _wind_factor(steps: int, jitter: float) -> np.ndarray:
    return np.linalg.cholesky(wind_covariance(steps) + jitter * np.eye(steps))


def draw_wind(seed: int, run: int, steps: int, jitter: float) -> np.ndarray:
    """Wind w(k), k = 0..steps-1 (N), of run ``run``: a draw of N(0, K + jitter I)."""
    return _wind_factor(steps, jitter) @ np.random.default_rng([seed, run]).standard_normal(steps)


def wind_forecast(steps: int, jitter: float) -> bm.GaussianProcessForecast:
    """The exact conditional of the future wind given its whole past (same kernel)."""
    kernel = bm.TimeKernel(variance=0.2**2, lengthscale=10 * TS, offset=0.02**2, noise=jitter)
    # gains depend only on the step: all of them are kept for the next closed loop
    return bm.GaussianProcessForecast([kernel], window=steps, stride=1, cache=steps + 1)


class RecoveredWind:
    """A disturbance model fed the wind of the last interval, recovered from the states.

    At time t the controller knows w(t − Ts) (from x(t) − A x(t − Ts) − B u(t − Ts)), not
    w(t): :meth:`observe` files the value under t − Ts, and nothing at t = 0.
    """

    def __init__(self, model: bm.GaussianProcessForecast) -> None:
        self.model = model

    def reset(self) -> None:
        """Forget the past wind (a new closed loop)."""
        self.model.reset()

    def observe(self, t: float, p: np.ndarray) -> None:
        """Record the wind of the interval that ended at ``t`` (s)."""
        if t >= TS - 1e-9:
            self.model.observe(t - TS, p)

    def forecast(self, times: np.ndarray) -> bm.Forecast:
        """The Gaussian forecast of the wind at ``times`` (s)."""
        return self.model.forecast(times)


# ------------------------------------------------------------------------ controller


def reference(k: int, switch: int) -> np.ndarray:
    """x_ref(k): (1, 0, 0, 0) for k ≤ switch, (−1, 0, 0, 0) after."""
    return np.array([1.0 if k <= switch else -1.0, 0.0, 0.0, 0.0])


def build_mpc(settings: Mapping[str, Any]) -> bm.MPC:
    """The stochastic MPC: linear model, wind forecast, LQR feedback over the horizon."""
    step, A, B, E = linear_crane()
    K = bm.lqr_gain(A, B, np.ones(4), np.array([settings["feedback_R"]]))
    # the white part of the wind is the model's noise; the rest comes from the forecast
    model = bm.HybridModel.known(step, B=E, sigma_w=np.array([settings["jitter"]]))
    edge = 1.0 - (1.0 - settings["probability"]) / 2  # each edge of |p| and |v|
    ocp = bm.TrackingOCP(
        step=step,
        horizon=settings["horizon"],
        Q=np.ones(4),
        Qt=np.ones(4),
        R=np.array([1e-4]),
        Rc=np.zeros(1),
        x_lb=np.full(4, -np.inf),
        x_ub=np.full(4, np.inf),
        u_lb=np.array([-U_MAX]),
        u_ub=np.array([U_MAX]),
        x_scale=np.array([BOUNDS["p"], BOUNDS["v"], BOUNDS["theta"], 1.0]),
        u_scale=np.array([U_MAX]),
        soft_states=(0, 1, 2),
        propagation=model.propagation(K=K),
        chance_probability=np.array([edge, edge, settings["theta_probability"]]),
        edge_allocation="per-edge",
    )
    limits = np.array([BOUNDS["p"], BOUNDS["v"], BOUNDS["theta"]])

    def box(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.tile(-limits, (len(times), 1)), np.tile(limits, (len(times), 1))

    return bm.MPC(
        ocp,
        TS,
        reference(0, settings["switch"]),
        np.zeros(1),
        soft_bounds=box,
        solver="rti",
        solver_options={"max_iterations": 1},  # the OCP is a QP: one SQP step solves it
        disturbance=RecoveredWind(wind_forecast(settings["steps"], settings["jitter"])),
    )


class CraneController:
    """``make_step(x, w, t)`` for :func:`bayesmpc.simulate`: the current wind is ignored.

    Recovers the last interval's wind from the measured states, switches the reference
    and calls the MPC; counts the MPC's fallbacks.
    """

    def __init__(self, mpc: bm.MPC, switch: int) -> None:
        self.mpc, self.switch = mpc, switch
        self.reset()

    def reset(self) -> None:
        """A new closed loop from x(0)."""
        self.mpc.reset()
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.fallbacks = self.ipopt_steps = 0

    @property
    def stats(self) -> Any:
        """The MPC's statistics of the last step."""
        return self.mpc.stats

    def make_step(self, x: np.ndarray, p: np.ndarray, t: float) -> np.ndarray:
        """The input at time ``t`` (s) from the measured state ``x``; ``p`` is not used."""
        _, A, B, E = linear_crane()
        w_last = np.zeros(1)
        if self._last is not None:
            x_prev, u_prev = self._last
            w_last = np.linalg.lstsq(E, x - A @ x_prev - B @ u_prev, rcond=None)[0]
        self.mpc.set_reference(reference(round(t / TS), self.switch), np.zeros(1))
        u = self.mpc.make_step(x, w_last, t)
        self.fallbacks += bool(self.mpc.stats.fallback)
        self.ipopt_steps += bool(self.mpc.stats.solver_fallback)
        self._last = (np.array(x, dtype=float), np.array(u, dtype=float))
        return u


@functools.lru_cache(maxsize=2)
def _controller(key: str) -> CraneController:
    """One controller per worker process and settings (its NLP is built once)."""
    settings = json.loads(key)
    return CraneController(build_mpc(settings), settings["switch"])


# --------------------------------------------------------------------------- episode


def violated_steps(x: np.ndarray) -> dict[str, list[int]]:
    """Steps k = 1..n at which each constraint of :data:`CONSTRAINTS` is violated by x(k)."""
    out = {}
    for name, (i, sign, bound, _) in CONSTRAINTS.items():
        value = x[1:, i]
        bad = np.abs(value) > bound if sign == 0 else sign * value > bound
        out[name] = (np.flatnonzero(bad) + 1).tolist()
    return out


def closed_loop_cost(x: np.ndarray, u: np.ndarray, switch: int) -> float:
    """Σ_{k=0}^{n−1} (x(k) − x_ref(k))ᵀ Q (x(k) − x_ref(k)) + R u(k)², Q = I, R = 1e−4."""
    refs = np.array([reference(k, switch) for k in range(len(u))])
    return float(np.sum((x[:-1] - refs) ** 2) + 1e-4 * np.sum(u**2))


def episode(run: int, seed: int, params: Mapping[str, Any]) -> dict[str, Any]:
    """One closed loop of the benchmark under the wind of ``(seed, run)``."""
    settings = {**DEFAULTS, **params}
    controller = _controller(json.dumps(settings, sort_keys=True))
    controller.reset()
    steps = settings["steps"]
    wind = draw_wind(seed, run, steps, settings["jitter"])
    step = linear_crane()[0]
    traj = bm.simulate(
        step,
        controller,
        np.zeros(4),
        steps,
        TS,
        disturbance=lambda t: wind[round(t / TS) : round(t / TS) + 1],
        names=(STATES, ("u",), ("w",)),
    )
    ms = traj.solve_time_s * 1e3
    slack = np.nan_to_num(traj.slack_next, nan=0.0)
    out: dict[str, Any] = {
        "violations": violated_steps(traj.x),
        "max_abs_u": float(np.max(np.abs(traj.u))),
        "cost": closed_loop_cost(traj.x, traj.u[:, 0], settings["switch"]),
        "step_ms": {
            "median": float(np.median(ms)),
            "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(np.max(ms)),
        },
        "failures": traj.failures,
        "fallbacks": controller.fallbacks,
        "ipopt_steps": controller.ipopt_steps,
        "slack_steps": (np.flatnonzero(slack > 1e-6) + 1).tolist(),
        # p, v, θ at k = 0..steps (1e-6 resolution), for the quantiles of the summary
        "states": {n: np.round(traj.x[:, i], 6).tolist() for i, n in enumerate(STATES[:3])},
        "p_at_switch": float(traj.x[settings["switch"], 0]),
        "p_final": float(traj.x[-1, 0]),
    }
    if run < settings["keep_trajectories"]:
        out["trajectory"] = {
            "u": np.round(traj.u[:, 0], 6).tolist(),
            "w": np.round(wind, 6).tolist(),
        }
    return out


# --------------------------------------------------------------------------- summary


def margins(results: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """How far inside its bound each constraint's quantile stays, at every step k = 1..n.

    The quantile is the one a constraint of its guarantee allows at the bound: for
    ``theta <= 0.08`` (90 %) the 90 % quantile of θ(k) over the runs, for ``theta >=
    -0.08`` the 10 % quantile, for ``|p| <= 1`` (99.6 %) the 99.6 % quantile of |p(k)|.
    ``margin`` = bound − quantile (units of the state); 0 would be an exact design.
    """
    out = {}
    for name, (i, sign, bound, guarantee) in CONSTRAINTS.items():
        X = np.array([r["states"][STATES[i]] for r in results])[:, 1:]
        value = np.abs(X) if sign == 0 else sign * X
        q = np.quantile(value, guarantee, axis=0)
        margin = bound - q
        k = int(np.argmin(margin))
        out[name] = {
            "state": STATES[i],
            "quantile": guarantee,
            "margin": np.round(margin, 6).tolist(),
            "min_margin": float(margin[k]),
            "min_margin_k": k + 1,
            "worst_run_value": float(np.max(value)),
        }
    return out


def satisfaction(results: Sequence[Mapping[str, Any]], steps: int) -> dict[str, Any]:
    """Per constraint: the satisfied runs at every step k = 1..steps, with intervals."""
    n = len(results)
    out = {}
    for name, (_, _, _, guarantee) in CONSTRAINTS.items():
        bad = np.zeros(steps, dtype=int)
        for r in results:
            np.add.at(bad, np.asarray(r["violations"][name], dtype=int) - 1, 1)
        ok = n - bad
        cp = np.array([bm.clopper_pearson_interval(int(s), n) for s in ok])
        k = int(np.argmin(ok))
        out[name] = {
            "guarantee": guarantee,
            "satisfied": ok.tolist(),
            "clopper_pearson": cp.tolist(),
            "minimum": {
                "k": k + 1,
                "rate": float(ok[k] / n),
                "clopper_pearson": list(cp[k]),
                # the minimum is chosen among `steps` steps: a Bonferroni-adjusted interval
                "clopper_pearson_bonferroni": list(
                    bm.clopper_pearson_interval(int(ok[k]), n, confidence=1 - 0.05 / steps)
                ),
            },
            "runs_with_a_violation": int(sum(bool(r["violations"][name]) for r in results)),
            "every_step_at_or_above_guarantee": bool(np.all(ok / n >= guarantee)),
            "no_step_significantly_below": bool(np.all(cp[:, 1] >= guarantee)),
        }
    return out


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    return {
        "mean": float(np.mean(v)),
        "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
        "stderr": float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0,
        "median": float(np.median(v)),
        "min": float(np.min(v)),
        "max": float(np.max(v)),
    }


def design_numbers(settings: Mapping[str, Any]) -> dict[str, Any]:
    """Why condition on the measured past: the spreads the two feedback designs must cover.

    ``conditional``: the one-step standard deviations of the wind and of x(k+1) given the
    past at k = ``switch`` (what the first stage of this design is tightened by).
    ``indirect``: the largest standard deviation over the run of the error e = x − z of
    an indirect-feedback design (nominal z never reset, unsaturated tube u = v + K e),
    which is driven by the unconditional wind, and of the tube's input K e.
    """
    _, A, B, E = linear_crane()
    steps, jitter, k = settings["steps"], settings["jitter"], settings["switch"]
    K = bm.lqr_gain(A, B, np.ones(4), np.array([settings["feedback_R"]]))
    forecast = wind_forecast(steps, jitter)
    for i, w in enumerate(draw_wind(0, 0, k, jitter)):
        forecast.observe(i * TS, np.array([w]))
    var_w = float(forecast.forecast(np.array([k * TS])).cov[0, 0]) + jitter
    # e_k = Σ_j Φ^(k-1-j) E w_j with Φ = A + B K: Cov(e_k) = G_k (K_w + jitter I) G_kᵀ
    Phi, C = A + B @ K, wind_covariance(steps) + jitter * np.eye(steps)
    G = np.zeros((4, steps))
    std_e, std_u = np.zeros((steps, 4)), np.zeros(steps)
    for j in range(steps):
        G = Phi @ G
        G[:, j : j + 1] += E
        S = G @ C @ G.T
        std_e[j], std_u[j] = np.sqrt(np.diag(S)), float(np.sqrt(K @ S @ K.T)[0, 0])
    return {
        "feedback_gain": K.ravel().tolist(),
        "conditional": {
            "k": k,
            "wind_std_N": float(np.sqrt(var_w)),
            "next_state_std": dict(zip(STATES, np.sqrt(var_w) * np.abs(E[:, 0]), strict=True)),
        },
        "unconditional_wind_std_N": float(np.sqrt(C[0, 0])),
        "indirect": {
            "max_error_std": dict(zip(STATES, std_e.max(axis=0), strict=True)),
            "max_tube_input_std_N": float(std_u.max()),
        },
        "units": "p m, v m/s, theta rad, r rad/s, wind and input N",
    }


def summarize(mc: bm.MonteCarloRun, settings: Mapping[str, Any], command: str) -> dict[str, Any]:
    """The result file: satisfaction per constraint and step, inputs, cost, step times."""
    results = mc.results()
    steps = settings["steps"]
    slack = np.zeros(steps, dtype=int)
    for r in results:
        np.add.at(slack, np.asarray(r["slack_steps"], dtype=int) - 1, 1)
    return {
        "kind": "crane-benchmark",
        "spec": "docs/spec/crane-benchmark.md",
        "command": command,
        "created": datetime.now(UTC).isoformat(),
        "bayesmpc": bm.__version__,
        "seed": mc.seed,
        "runs": len(results),
        "settings": dict(settings),
        "design": design_numbers(settings),
        "constraints": satisfaction(results, steps),
        "margins": margins(results),
        "max_abs_u": float(max(r["max_abs_u"] for r in results)),
        "u_bound": U_MAX,
        "cost": _stats([r["cost"] for r in results]),
        "step_time_ms": {
            "median_of_run_medians": float(np.median([r["step_ms"]["median"] for r in results])),
            "median_of_run_p90": float(np.median([r["step_ms"]["p90"] for r in results])),
            "median_of_run_p99": float(np.median([r["step_ms"]["p99"] for r in results])),
            "max": float(max(r["step_ms"]["max"] for r in results)),
            "what": "wall time of MPC.make_step (forecast, back-offs, QP), ms",
        },
        "first_stage_slack": {
            "steps": int(slack.sum()),
            "fraction": float(slack.sum() / (steps * len(results))),
            "per_step": slack.tolist(),
            "what": "steps whose tightened first stage needed slack (no guarantee there)",
        },
        "solver": {
            "failures": int(sum(r["failures"] for r in results)),
            "fallbacks": int(sum(r["fallbacks"] for r in results)),
            "ipopt_steps": int(sum(r["ipopt_steps"] for r in results)),
        },
        "tracking": {
            "p_at_switch": _stats([r["p_at_switch"] for r in results]),
            "p_final": _stats([r["p_final"] for r in results]),
        },
        "engine": {
            "run_log": str(mc.path),
            "fingerprint": mc.fingerprint,
            "computed": mc.computed,
            "resumed": mc.resumed,
            "n_workers": mc.n_workers,
            "scheduler": mc.scheduler,
            "wall_time_s": mc.wall_time_s,
            # from the records: first task started to last finished, over every session
            "compute_span_s": float(
                max(r["finished_unix"] for r in mc.records.values())
                - min(r["started_unix"] for r in mc.records.values())
            ),
            "task_seconds_total": float(sum(r["task_seconds"] for r in mc.records.values())),
        },
        "machine": {"cpus": os.cpu_count(), "load_average_at_end": list(os.getloadavg())},
        "trajectories": {
            str(i): r["trajectory"] for i, r in enumerate(results) if "trajectory" in r
        },
    }


def satisfaction_figure(summary: Mapping[str, Any], path: Path) -> list[Path]:
    """Per-step satisfaction (95 % Clopper–Pearson bands) and quantile margins (PNG, SVG)."""
    import matplotlib.pyplot as plt

    cons, marg, n = summary["constraints"], summary["margins"], summary["runs"]
    k = np.arange(1, summary["settings"]["steps"] + 1)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True, constrained_layout=True)
    names = tuple(cons)
    for ax, group, guarantee in ((axes[0, 0], names[:2], 0.996), (axes[0, 1], names[2:], 0.9)):
        for name in group:
            cp = 100 * np.array(cons[name]["clopper_pearson"])
            rate = 100 * np.array(cons[name]["satisfied"]) / n
            (line,) = ax.step(k, rate, where="mid", label=name)
            ax.fill_between(k, cp[:, 0], cp[:, 1], step="mid", alpha=0.2, color=line.get_color())
        ax.axhline(100 * guarantee, color="k", ls="--", lw=1, label=f"spec: {100 * guarantee:g} %")
        ax.set_ylabel("runs satisfying it at step k [%]")
    axes[0, 0].set_ylim(99.0, 100.05)
    axes[0, 1].set_ylim(85.0, 100.5)
    axes[0, 0].set_title("|p| and |v|: satisfaction per step", fontsize=10)
    axes[0, 1].set_title("θ: satisfaction per step", fontsize=10)
    for name in names[:2]:
        bound = CONSTRAINTS[name][2]
        q = bound - np.array(marg[name]["margin"])
        axes[1, 0].plot(k, q / bound, label=f"99.6 % quantile of {name.split(' ')[0]} / bound")
    axes[1, 0].axhline(1.0, color="k", ls="--", lw=1, label="bound")
    axes[1, 0].set_ylabel("quantile over runs / bound [-]")
    axes[1, 0].set_title("how close |p| and |v| come to their bounds", fontsize=10)
    for name, label in ((names[2], "10 % quantile of θ"), (names[3], "90 % quantile of θ")):
        sign = CONSTRAINTS[name][1]
        q = sign * (CONSTRAINTS[name][2] - np.array(marg[name]["margin"]))
        axes[1, 1].plot(k, q, label=label)
    for sign in (-1, 1):
        axes[1, 1].axhline(sign * BOUNDS["theta"], color="k", ls="--", lw=1)
    axes[1, 1].plot([], [], color="k", ls="--", lw=1, label="bounds ±0.08 rad")
    axes[1, 1].set_ylabel("θ [rad]")
    axes[1, 1].set_title("how close θ comes to its bounds", fontsize=10)
    for ax in axes.ravel():
        ax.axvline(summary["settings"]["switch"], color="0.6", ls=":", lw=1)
        ax.legend(loc="lower left", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("time step k (Ts = 0.1 s); dotted: reference switch")
    fig.suptitle(
        f"Crane benchmark, {n} closed loops (shaded: 95 % Clopper–Pearson intervals)", fontsize=11
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    paths = [path.with_suffix(".png"), path.with_suffix(".svg")]
    for p in paths:
        fig.savefig(p, dpi=130)
    plt.close(fig)
    return paths


def format_summary(summary: Mapping[str, Any]) -> str:
    """A plain-text table of the result."""
    lines = [
        f"crane benchmark: {summary['runs']} closed loops, seed {summary['seed']}",
        f"{'constraint':<16}{'guarantee':>10}{'min over steps [%] (95 % CP)':>32}{'at k':>6}",
    ]
    for name, c in summary["constraints"].items():
        m = c["minimum"]
        lo, hi = (100 * b for b in m["clopper_pearson"])
        lines.append(
            f"{name:<16}{100 * c['guarantee']:>9g}%{100 * m['rate']:>14.2f} [{lo:.2f}, {hi:.2f}]"
            f"{m['k']:>14}"
        )
    t = summary["step_time_ms"]
    lines += [
        f"max |u| = {summary['max_abs_u']:.4f} N (bound {summary['u_bound']:g} N)",
        f"cost: mean {summary['cost']['mean']:.2f} ± {summary['cost']['stderr']:.2f} (s.e.)",
        f"time per step: median {t['median_of_run_medians']:.2f} ms, "
        f"p99 {t['median_of_run_p99']:.2f} ms (median over runs)",
        f"first-stage slack on {summary['first_stage_slack']['steps']} steps; "
        f"solver failures {summary['solver']['failures']}, "
        f"IPOPT re-solves {summary['solver']['ipopt_steps']}",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (``--help``)."""
    parser = argparse.ArgumentParser(
        prog="examples/crane.py",
        description=(
            "Overhead crane under wind (docs/crane.md): a Monte Carlo of closed loops of the "
            "stochastic MPC on Dask, resumable; writes OUT/crane.json (per-step constraint "
            "satisfaction with Clopper-Pearson intervals, max |u|, cost, time per step) and "
            "the figure OUT/satisfaction.png|svg."
        ),
    )
    parser.add_argument("--runs", type=int, default=2000, help="closed loops (default 2000)")
    parser.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    parser.add_argument(
        "--scheduler",
        default=None,
        help="address of an existing Dask scheduler (tcp://host:8786); its workers need "
        "examples/ on their PYTHONPATH",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/crane"), help="output folder")
    parser.add_argument(
        "--log", type=Path, default=None, help="run log (default OUT/runs.jsonl); reruns resume"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the wind draws (default 0)")
    parser.add_argument(
        "--probability",
        type=float,
        default=DEFAULTS["probability"],
        help="per-step probability of |p| <= 1 and of |v| <= 0.4 (two-sided; default 0.999999)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    if not 0.5 < args.probability < 1:
        parser.error("--probability must lie in (0.5, 1)")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run (or resume) the Monte Carlo and write the result file and the figure."""
    args = parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    settings = {**DEFAULTS, "probability": args.probability}
    log = args.log or args.out / "runs.jsonl"
    tic = time.perf_counter()
    mc = bm.run_monte_carlo(
        episode,
        range(args.runs),
        log,
        seed=args.seed,
        params=settings,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.quiet,
        desc="crane",
    )
    command = "python examples/crane.py " + " ".join(sys.argv[1:] if argv is None else argv)
    summary = summarize(mc, settings, command.strip())
    figures = satisfaction_figure(summary, args.out / "satisfaction")
    summary["figures"] = [p.name for p in figures]
    bm.write_json(args.out / "crane.json", summary)
    print(format_summary(summary))
    print(f"wrote {args.out / 'crane.json'} and {figures[0]} ({time.perf_counter() - tic:.0f} s)")
    return 0


if __name__ == "__main__":
    # Run under the module name ``crane`` so that the Dask workers can import the episode.
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import crane

    sys.exit(crane.main())
