"""The timed window of the computation-time study: closed loops advanced in lockstep.

Every controller of the study runs the same window of the closed loop of realization 0
of ``seed``: from the band start (``wwtp.funnel.start_time``) with the plant at the
reference steady state (``wwtp.x_ref``), the influent forecast fed with the measured
history it would hold there, ``timing.warmup`` untimed steps and ``timing.steps``
timed ones. :func:`run_lockstep` advances all controllers one step at a time, in an
order that rotates every round, so that a change of load on the machine during the
study falls on every controller alike instead of on the sizes measured at that moment.
The garbage collector is paused while a step is timed.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from bayesmpc import MPC
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig


def window_start(config: CaseStudyConfig) -> int:
    """Index of the first closed-loop step of the window (the band start)."""
    return round(config.wwtp.funnel.start_time / config.wwtp.dt)


class Realization:
    """Plant, influent and noise of the window, shared by every controller."""

    def __init__(self, config: CaseStudyConfig, seed: int) -> None:
        from bayesmpc.case_studies.wwtp.case_study import plant_step
        from bayesmpc.case_studies.wwtp.closed_loop import realization

        t = config.timing
        self.config = config
        self.start = window_start(config)
        self.length = t.warmup + t.steps
        self.influent, self.noise = realization(config.wwtp, seed, 0, self.start + self.length)
        self.plant = plant_step(config.wwtp)

    def p(self, k: int) -> np.ndarray:
        """Measured parameters (S_f) at step ``k``."""
        return np.array([self.influent(k * self.config.wwtp.dt)])


class WindowRun:
    """One controller's closed loop over the window, advanced by :meth:`advance`."""

    def __init__(self, controller: MPC, realization: Realization) -> None:
        cfg = realization.config
        self.controller, self.r = controller, realization
        self.k = realization.start
        self.x = np.array(cfg.wwtp.x_ref, dtype=float)
        n = realization.length
        self.cpu, self.wall, self.iterations = np.zeros(n), np.zeros(n), np.zeros(n)
        self.fallback, self.failed = np.zeros(n, bool), np.zeros(n, bool)
        controller.reset()
        if controller.disturbance is not None:  # the measured history it would hold at k0
            first = max(self.k - cfg.closed_loop.forecast.window, 0)
            for k in range(first, self.k):
                controller.disturbance.observe(k * cfg.wwtp.dt, realization.p(k))

    @property
    def done(self) -> bool:
        """Whether every step of the window has run."""
        return self.k >= self.r.start + self.r.length

    def advance(self) -> None:
        """Run the next step: time the controller, then step the plant."""
        i, dt = self.k - self.r.start, self.r.config.wwtp.dt
        p, t = self.r.p(self.k), self.k * dt
        c0, w0 = time.process_time(), time.perf_counter()
        u = self.controller.make_step(self.x, p, t)
        self.cpu[i], self.wall[i] = time.process_time() - c0, time.perf_counter() - w0
        st = self.controller.stats
        self.iterations[i], self.fallback[i], self.failed[i] = (
            st.iterations,
            st.solver_fallback,
            not st.success,
        )
        x = np.array(self.r.plant(self.x, u, p)).ravel() + self.r.noise[self.k]
        self.x = np.maximum(x, 0.0)
        self.k += 1

    def result(self) -> dict[str, Any]:
        """Over the timed steps: ``cpu_ms``, ``wall_ms`` (per step), ``iterations`` (mean
        solver iterations), ``fallbacks`` (steps re-solved by IPOPT), ``failures``."""
        timed = slice(self.r.config.timing.warmup, None)
        return {
            "cpu_ms": (self.cpu[timed] * 1e3).tolist(),
            "wall_ms": (self.wall[timed] * 1e3).tolist(),
            "iterations": float(np.mean(self.iterations[timed])),
            "fallbacks": int(np.sum(self.fallback[timed])),
            "failures": int(np.sum(self.failed[timed])),
        }


def run_lockstep(runs: Sequence[WindowRun], progress: bool = False) -> None:
    """Advance every run one step per round, the order rotating by one each round."""
    from tqdm.auto import tqdm

    from bayesmpc import interrupt

    rounds = runs[0].r.length if runs else 0
    enabled = gc.isenabled()
    gc.disable()
    try:
        for i in tqdm(range(rounds), desc="timed steps", unit="round", disable=not progress):
            shift = i % len(runs)
            for run in [*runs[shift:], *runs[:shift]]:
                run.advance()
            interrupt.check()
    finally:
        if enabled:
            gc.enable()
