"""The wastewater-treatment-plant case study: a continuous stirred bioreactor.

States ``x = (X, S)``: biomass and substrate, mg/L. Input ``u = F``: flow rate, L/d.
Parameter ``p = S_f``: influent substrate, mg/L. Time in days.

The true plant grows by Contois kinetics; the nominal control model by Monod
kinetics with deliberately mismatched parameters. Every number of the plant lives in
:class:`WWTPSettings` and its nested settings; those of its MPC in
``case_study.MPC_SETTINGS`` (the ``[mpc]`` section of the configuration).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from bayesmpc import System
from bayesmpc.settings import Settings, setting
from bayesmpc.validation import check_nonnegative, check_positive

STATES = ("X", "S")
INPUTS = ("F",)
PARAMS = ("Sf",)
MPC_KEYS = ("Q", "Qt", "R", "Rc", "x_lb", "x_ub", "u_lb", "u_ub", "x_scale", "u_scale")
"""Keys that earlier versions had in ``[wwtp]``; they are ``[mpc]`` settings now."""


@dataclass(frozen=True)
class PlantParameters(Settings):
    """Kinetic and reactor parameters (time unit: days)."""

    K_d: float = setting(0.0131, "biomass decay rate, 1/d")
    Y: float = setting(0.2116, "yield coefficient, mg biomass per mg substrate")
    V: float = setting(5.0, "reactor volume, L")
    mu_max_con: float = setting(0.9297, "Contois maximum growth rate of the true plant, 1/d")
    B_c: float = setting(0.4818, "Contois saturation coefficient, dimensionless")
    mu_max_mon: float = setting(0.6275, "Monod maximum growth rate of the nominal model, 1/d")
    K_S: float = setting(443.1, "Monod half-saturation constant of the nominal model, mg/L")

    def validate(self) -> None:
        for name in ("Y", "V", "mu_max_con", "B_c", "mu_max_mon", "K_S"):
            check_positive(name, getattr(self, name))
        check_nonnegative("K_d", self.K_d)


@dataclass(frozen=True)
class InfluentSettings(Settings):
    """Random smooth influent substrate S_f(t) = base + amplitude * sum sin(w_i c_i t)."""

    base: float = setting(5500.0, "mean influent substrate, mg/L")
    amplitude: float = setting(100.0, "amplitude of each sine, mg/L")
    frequency_means: tuple[float, ...] = setting(
        (0.3, 0.01, 0.08), "means of the two-component mixtures +-m for w_t, w_pi, w_e, rad/d"
    )
    frequency_variance: float = setting(
        0.01, "variance of each mixture component (interpretation: second argument is variance)"
    )
    multipliers: tuple[float, ...] = setting(
        (1.0, math.pi, math.e), "constants c_i multiplying t inside each sine (1, pi, e)"
    )

    def validate(self) -> None:
        if len(self.frequency_means) != len(self.multipliers):
            raise ValueError("frequency_means and multipliers must have the same length")
        check_nonnegative("frequency_variance", self.frequency_variance)
        check_nonnegative("amplitude", self.amplitude)


@dataclass(frozen=True)
class FunnelSettings(Settings):
    """Time-varying biomass band of the closed-loop experiment (t in days from start-up)."""

    half_width: float = setting(20.0, "band half width around X_ref before the tanh factors, mg/L")
    lower_rate: float = setting(0.1, "b_l(t) = tanh(lower_rate t + lower_offset), 1/d")
    lower_offset: float = setting(0.01, "offset in b_l, dimensionless")
    upper_rate: float = setting(0.1, "b_u(t) = tanh(upper_rate t + upper_offset), 1/d")
    upper_offset: float = setting(1.0, "offset in b_u, dimensionless")
    start_time: float = setting(
        30.0, "time from which the band applies (interpretation: plant at steady state), d"
    )

    def validate(self) -> None:
        check_nonnegative("half_width", self.half_width)
        check_nonnegative("start_time", self.start_time)


@dataclass(frozen=True)
class WWTPSettings(Settings):
    """The wastewater plant: kinetics, influent, band, sampling, noise and references.

    The controller's weights, bounds and scales are the case study's ``[mpc]`` section
    (a :class:`~bayesmpc.MPCSettings`, ``case_study.MPC_SETTINGS``).
    """

    moved_keys: ClassVar[Mapping[str, str]] = {k: f"[mpc] {k}" for k in MPC_KEYS}

    plant: PlantParameters = setting(PlantParameters(), "kinetic parameters")
    influent: InfluentSettings = setting(InfluentSettings(), "influent disturbance")
    funnel: FunnelSettings = setting(FunnelSettings(), "closed-loop biomass band")
    dt: float = setting(0.125, "sampling interval, d")
    rk4_substeps: int = setting(
        2, "RK4 substeps of the nominal model per interval (error < 0.2 % vs CVODES)"
    )
    noise_std: tuple[float, ...] = setting(
        (1.0, 1.0), "std of the discrete additive process noise on (X, S), mg/L"
    )
    x0: tuple[float, ...] = setting((0.2, 0.0), "initial state (X, S), mg/L")
    x_ref: tuple[float, ...] = setting((1046.28, 101.615), "state reference (X, S), mg/L")
    u_ref: tuple[float, ...] = setting((0.714286,), "input reference F, L/d (HRT 7 d)")
    ref_spread: float = setting(
        0.1, "training runs draw each reference from U((1-a) ref, (1+a) ref); this is a"
    )

    def validate(self) -> None:
        check_positive("dt", self.dt)
        if (
            isinstance(self.rk4_substeps, bool)
            or not isinstance(self.rk4_substeps, int)
            or self.rk4_substeps < 1
        ):
            raise ValueError(f"rk4_substeps must be an integer >= 1, got {self.rk4_substeps}")
        for name, size in (
            ("noise_std", 2),
            ("x0", 2),
            ("x_ref", 2),
            ("u_ref", 1),
        ):
            if len(getattr(self, name)) != size:
                raise ValueError(f"{name} must have {size} entries, got {getattr(self, name)}")
        if any(s < 0 for s in self.noise_std):
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        if not 0 <= self.ref_spread < 1:
            raise ValueError(f"ref_spread must lie in [0, 1), got {self.ref_spread}")


def _system(name: str, mu: ca.SX, x: ca.SX, u: ca.SX, p: ca.SX, pars: PlantParameters) -> System:
    X, S = x[0], x[1]
    dil = u[0] / pars.V
    dxdt = ca.vertcat(mu * X - dil * X - pars.K_d * X, dil * (p[0] - S) - mu * X / pars.Y)
    return System.from_expressions(name, x, u, p, dxdt, STATES, INPUTS, PARAMS)


def contois_plant(pars: PlantParameters | None = None) -> System:
    """The true plant: Contois growth mu = mu_max S / (B_c X + S)."""
    pars = pars or PlantParameters()
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    # Guard the 0/0 at X = S = 0 (start-up from a washed-out reactor): growth is zero there.
    denom = ca.fmax(pars.B_c * x[0] + x[1], 1e-12)
    mu = pars.mu_max_con * x[1] / denom
    return _system("contois", mu, x, u, p, pars)


def monod_model(pars: PlantParameters | None = None) -> System:
    """The nominal control model: Monod growth mu = mu_max S / (K_S + S)."""
    pars = pars or PlantParameters()
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    mu = pars.mu_max_mon * x[1] / (pars.K_S + x[1])
    return _system("monod", mu, x, u, p, pars)


class Influent:
    """One realization of S_f(t), with frequencies drawn once from the spec's mixtures."""

    def __init__(self, settings: InfluentSettings, frequencies: np.ndarray) -> None:
        self.settings = settings
        self.frequencies = np.asarray(frequencies, dtype=float)
        if self.frequencies.shape != (len(settings.multipliers),):
            raise ValueError(
                f"frequencies must have shape ({len(settings.multipliers)},), "
                f"got {self.frequencies.shape}"
            )

    @classmethod
    def draw(cls, settings: InfluentSettings, rng: np.random.Generator) -> Influent:
        """Draw each frequency from 1/2 N(m, var) + 1/2 N(-m, var)."""
        means = np.asarray(settings.frequency_means)
        signs = np.where(rng.random(means.size) < 0.5, -1.0, 1.0)
        freqs = signs * means + math.sqrt(settings.frequency_variance) * rng.standard_normal(
            means.size
        )
        return cls(settings, freqs)

    def __call__(self, t: float | np.ndarray) -> float | np.ndarray:
        """S_f at time(s) ``t`` in days, mg/L."""
        t = np.asarray(t, dtype=float)
        c = np.asarray(self.settings.multipliers)
        waves = np.sin(np.multiply.outer(t, self.frequencies * c)).sum(axis=-1)
        value = self.settings.base + self.settings.amplitude * waves
        return float(value) if value.ndim == 0 else value


def funnel_bounds(settings: WWTPSettings, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper biomass bounds (mg/L) at times ``t`` (days).

    Before ``funnel.start_time`` there is no band: the bounds are those of a
    concentration, ``(0, inf)``; the lower edge is never below 0.
    """
    f = settings.funnel
    t = np.asarray(t, dtype=float)
    x_ref = settings.x_ref[0]
    lower = (x_ref - f.half_width) * np.tanh(f.lower_rate * t + f.lower_offset)
    upper = (x_ref + f.half_width) * np.tanh(f.upper_rate * t + f.upper_offset)
    active = t >= f.start_time
    lower = np.where(active, np.maximum(lower, 0.0), 0.0)
    upper = np.where(active, upper, np.inf)
    return lower, upper
