"""MPCSettings and SolverSettings: validation, sizes, and the OCP and MPC they build."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from bayesmpc import (
    MPC,
    HybridModel,
    MPCSettings,
    SolverSettings,
    TrackingOCP,
    state_features,
)
from bayesmpc.errors import ConfigError


def _step() -> ca.Function:
    """x⁺ = A x + B u + p with two states and one input."""
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p")
    nxt = ca.vertcat(0.9 * x[0] + 0.1 * x[1] + 0.5 * u, 0.8 * x[1] + p)
    return ca.Function("f", [x, u, p], [nxt])


def _hybrid() -> HybridModel:
    z = ca.SX.sym("z", 2)
    learned = ca.Function("d", [z], [0.01 * z, 0 * z + 0.04], ["z"], ["mean", "var"])
    return HybridModel(_step(), learned, np.eye(2), np.array([0.01, 0.02]), state_features(2, 1))


SETTINGS = MPCSettings(
    horizon=6,
    coarse_stages=2,
    coarse_factor=3,
    Q=(1.0, 2.0),
    Qt=(5.0, 6.0),
    R=(0.1,),
    Rc=(0.5,),
    x_lb=(-10.0, -20.0),
    x_ub=(10.0, math.inf),
    u_lb=(-1.0,),
    u_ub=(1.0,),
    x_scale=(2.0, 3.0),
    u_scale=(0.5,),
    probability=0.9,
    edge_allocation="per-edge",
    backoff_multiplier=1.5,
    soft_penalty=1.0e3,
    soft_quadratic=7.0,
    cost_trace=True,
)


def _explicit(step, hybrid=None, propagation=None, chance=()) -> TrackingOCP:
    """The OCP of SETTINGS written out field by field."""
    s = SETTINGS
    return TrackingOCP(
        step=step,
        horizon=6,
        Q=np.array(s.Q),
        Qt=np.array(s.Qt),
        R=np.array(s.R),
        Rc=np.array(s.Rc),
        x_lb=np.array(s.x_lb),
        x_ub=np.array(s.x_ub),
        u_lb=np.array(s.u_lb),
        u_ub=np.array(s.u_ub),
        x_scale=np.array(s.x_scale),
        u_scale=np.array(s.u_scale),
        soft_states=(0,),
        soft_penalty=1.0e3,
        soft_quadratic=7.0,
        propagation=propagation,
        chance_probability=np.array(chance),
        edge_allocation="per-edge",
        backoff_multiplier=1.5,
        cost_trace=True,
        linearized=hybrid,
        stage_steps=(1, 1, 1, 1, 3, 3),
    )


def _same(a: TrackingOCP, b: TrackingOCP) -> None:
    for f in dataclasses.fields(TrackingOCP):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va is vb or va == vb, f.name


def test_from_settings_builds_the_explicit_hybrid_ocp():
    step = _step()
    ocp = TrackingOCP.from_settings(step, SETTINGS, soft_states=(0,))
    _same(ocp, _explicit(step))


def test_from_settings_builds_the_explicit_stochastic_ocp():
    hm = _hybrid()
    step, prop = hm.mean_step(), hm.propagation()
    ocp = TrackingOCP.from_settings(step, SETTINGS, hybrid=hm, propagation=prop, soft_states=(0,))
    _same(ocp, _explicit(step, hybrid=hm, propagation=prop, chance=(0.9,)))
    exact = TrackingOCP.from_settings(
        step, SETTINGS.replace(learned_mean="exact"), hybrid=hm, propagation=prop, soft_states=(0,)
    )
    assert exact.linearized is None


def test_mpc_from_settings_solves_as_the_explicit_mpc():
    hm = _hybrid()
    s = SETTINGS.replace(solver=SolverSettings(name="ipopt", max_iter=50, tol=1e-8, passes=2))
    ocp = TrackingOCP.from_settings(
        hm.mean_step(), s, hybrid=hm, propagation=hm.propagation(), soft_states=(0,)
    )
    band = lambda t: (np.full((7, 1), -2.0), np.full((7, 1), 2.0))  # noqa: E731
    a = MPC.from_settings(ocp, s, 0.5, [1.0, 0.0], [0.0], soft_bounds=band)
    b = MPC(ocp, 0.5, [1.0, 0.0], [0.0], soft_bounds=band, max_iter=50, tol=1e-8, passes=2)
    assert (a.solver_name, a.passes, a.jit) == ("ipopt", 2, False)
    x, p = np.array([0.5, 0.2]), np.array([0.1])
    for _ in range(3):
        ua, ub = a.make_step(x, p), b.make_step(x, p)
        np.testing.assert_array_equal(ua, ub)
        np.testing.assert_array_equal(a.stats.predicted_x, b.stats.predicted_x)
        x = 0.9 * x


def test_mpc_from_settings_refuses_a_solver_option_twice():
    ocp = TrackingOCP.from_settings(_step(), SETTINGS)
    with pytest.raises(TypeError, match=r"max_iter comes from settings\.solver"):
        MPC.from_settings(ocp, SETTINGS, 1.0, [0.0, 0.0], [0.0], max_iter=3)


def test_empty_fields_take_their_documented_defaults():
    s = MPCSettings(Q=(1.0, 2.0), R=(3.0,))
    x, u = s.state_vectors(2), s.input_vectors(1)
    assert x["Qt"].tolist() == [1.0, 2.0] and x["x_scale"].tolist() == [1.0, 1.0]
    assert np.all(np.isneginf(x["x_lb"])) and np.all(np.isposinf(x["x_ub"]))
    assert u["Rc"].tolist() == [0.0] and u["u_scale"].tolist() == [1.0]
    assert np.isneginf(u["u_lb"][0]) and np.isposinf(u["u_ub"][0])


@pytest.mark.parametrize(
    ("changes", "nx", "nu", "match"),
    [
        ({}, 2, 1, r"MPCSettings\.Q must have nx = 2 entries .* got 0"),
        ({"Q": (1.0,), "R": (1.0,)}, 2, 1, r"MPCSettings\.Q must have nx = 2"),
        ({"Q": (1.0, 1.0), "Qt": (1.0,), "R": (1.0,)}, 2, 1, r"MPCSettings\.Qt must have nx = 2"),
        ({"Q": (1.0, 1.0), "R": (1.0, 1.0)}, 2, 1, r"MPCSettings\.R must have nu = 1"),
        ({"Q": (1.0, 1.0), "R": (1.0,), "u_scale": (1.0, 2.0)}, 2, 1, r"MPCSettings\.u_scale"),
        ({"Q": (1.0, 1.0), "R": (1.0,), "x_ub": (1.0,)}, 2, 1, r"MPCSettings\.x_ub"),
    ],
)
def test_sizes_are_checked_against_the_system(changes, nx, nu, match):
    s = MPCSettings(**changes)
    with pytest.raises(ValueError, match=match):
        s.state_vectors(nx)
        s.input_vectors(nu)
    with pytest.raises(ValueError, match=match):
        TrackingOCP.from_settings(_step(), s)


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        ({"horizon": 0}, ValueError, "horizon must be >= 1"),
        ({"horizon": 2.5}, TypeError, "horizon must be an integer"),
        ({"coarse_stages": -1}, ValueError, "coarse_stages must be >= 0"),
        ({"coarse_stages": 20}, ValueError, r"coarse_stages must be < horizon \(20\)"),
        ({"coarse_factor": 0}, ValueError, "coarse_factor must be >= 1"),
        ({"Q": (1.0, -1.0)}, ValueError, r"Q\[1\] must be a finite number >= 0"),
        ({"Rc": (math.inf,)}, ValueError, r"Rc\[0\] must be a finite number >= 0"),
        ({"x_scale": (0.0,)}, ValueError, r"x_scale\[0\] must be a finite number > 0"),
        ({"u_scale": (-1.0,)}, ValueError, r"u_scale\[0\] must be a finite number > 0"),
        ({"x_lb": (1.0,), "x_ub": (0.0,)}, ValueError, "x_lb must be <= x_ub"),
        ({"u_lb": (0.0, 0.0), "u_ub": (1.0,)}, ValueError, "u_lb and u_ub must have the same"),
        ({"x_lb": (math.nan,)}, ValueError, "x_lb and x_ub must not contain nan"),
        ({"probability": 1.0}, ValueError, r"probability must lie in \(0, 1\)"),
        ({"probability": 0.0}, ValueError, r"probability must lie in \(0, 1\)"),
        ({"edge_allocation": "both"}, ValueError, "unknown edge_allocation 'both'"),
        ({"backoff_multiplier": -1.0}, ValueError, "backoff_multiplier must be"),
        ({"tightening": "second-order"}, ValueError, "unknown tightening"),
        ({"soft_penalty": -1.0}, ValueError, "soft_penalty must be"),
        ({"soft_quadratic": -1.0}, ValueError, "soft_quadratic must be"),
        ({"cost_trace": 1}, TypeError, "cost_trace must be True or False"),
        ({"learned_mean": "gp"}, ValueError, "unknown learned_mean 'gp'"),
        ({"solver": "ipopt"}, TypeError, "solver must be a SolverSettings"),
    ],
)
def test_bad_mpc_settings_are_named(changes, error, match):
    with pytest.raises(error, match=match):
        MPCSettings(**changes)


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        ({"name": "snopt"}, ValueError, "unknown solver name 'snopt'"),
        ({"max_iter": 0}, ValueError, "max_iter must be >= 1"),
        ({"tol": 0.0}, ValueError, "tol must be a finite number > 0"),
        ({"hessian": "bfgs"}, ValueError, "unknown hessian 'bfgs'"),
        ({"jit": "yes"}, TypeError, "jit must be True or False"),
        ({"passes": 0}, ValueError, "passes must be >= 1"),
    ],
)
def test_bad_solver_settings_are_named(changes, error, match):
    with pytest.raises(error, match=match):
        SolverSettings(**changes)


def test_toml_round_trip_and_nested_errors(tmp_path):
    path = tmp_path / "mpc.toml"
    path.write_text(SETTINGS.replace(solver=SolverSettings(name="rti", jit=True)).to_toml())
    back = MPCSettings.from_toml(path)
    assert back == SETTINGS.replace(solver=SolverSettings(name="rti", jit=True))
    with pytest.raises(ConfigError, match=r"mpc\.solver\.max_iter: expected an integer"):
        MPCSettings.from_dict({"solver": {"max_iter": "many"}}, where="mpc")
    with pytest.raises(ConfigError, match=r"unknown setting\(s\) iterations for SolverSettings"):
        MPCSettings.from_dict({"solver": {"iterations": 3}}, where="mpc")


def test_stage_grid_and_target():
    assert SETTINGS.stage_steps == (1, 1, 1, 1, 3, 3)
    assert MPCSettings(horizon=3).stage_steps == (1, 1, 1)
    assert SETTINGS.target_rate == pytest.approx(0.1)
