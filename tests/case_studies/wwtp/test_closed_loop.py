import numpy as np
import pytest

from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
from bayesmpc.case_studies.wwtp.closed_loop import (
    CONTROLLERS,
    ClosedLoopSettings,
    band_violations,
    compare_controllers,
)
from bayesmpc.case_studies.wwtp.plant import FunnelSettings, WWTPSettings
from bayesmpc.errors import ConfigError
from bayesmpc.io import read_json


def short_mpc(horizon: int = 8, jit: bool = False, **changes):
    """The case study's MPC with a short horizon (and without JIT by default)."""
    solver = MPC_SETTINGS.solver.replace(jit=jit)
    return MPC_SETTINGS.replace(horizon=horizon, solver=solver, **changes)


KEYS = (
    "violations",
    "max_violation",
    "cost",
    "total_time_s",
    "median_step_ms",
    "p90_step_ms",
    "failures",
    "soft_slack_max",
)


def test_every_controller_runs_a_short_closed_loop(trained_run):
    wwtp = WWTPSettings(funnel=FunnelSettings(start_time=1.0))
    cl = ClosedLoopSettings(days=2.0, controllers=CONTROLLERS)
    results = compare_controllers(trained_run, wwtp, short_mpc(), cl, progress=False)
    assert set(results) == set(CONTROLLERS)
    on_disk = read_json(trained_run / "closed_loop.json")
    for name in CONTROLLERS:
        for key in KEYS:
            assert key in on_disk[name]
        # models trained on 6 days of data are poor at start-up: a few failed solves are
        # allowed (each falls back to the shifted plan), but not most of them
        assert on_disk[name]["failures"] <= on_disk[name]["n_steps"] // 4, name
        assert (trained_run / "closed_loop" / f"{name}.csv").is_file()
    assert (trained_run / "figures" / "closed_loop.png").stat().st_size > 10_000


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="needs a trained 'gp' model"):
        compare_controllers(
            tmp_path,
            WWTPSettings(),
            MPC_SETTINGS,
            ClosedLoopSettings(days=1.0),
            controllers=("smpc-gp",),
            progress=False,
        )


def test_unknown_controller():
    with pytest.raises(ValueError, match="unknown controller"):
        ClosedLoopSettings(controllers=("mpc-xyz",))


@pytest.mark.parametrize(
    ("key", "where"),
    [
        ("horizon", r"\[mpc\] horizon"),
        ("coarse_stages", r"\[mpc\] coarse_stages"),
        ("probability", r"\[mpc\] probability"),
        ("backoff_multiplier", r"\[mpc\] backoff_multiplier"),
        ("soft_penalty", r"\[mpc\] soft_penalty"),
        ("tightening", r"\[mpc\] tightening"),
        ("learned_mean", r"\[mpc\] learned_mean"),
        ("max_iter", r"\[mpc\.solver\] max_iter"),
        ("jit", r"\[mpc\.solver\] jit"),
        ("hessian", r"\[mpc\.solver\] hessian"),
        ("passes", r"\[mpc\.solver\] passes"),
        ("solver", r"\[mpc\.solver\] name"),
    ],
)
def test_moved_closed_loop_keys_name_their_new_place(key, where):
    with pytest.raises(ConfigError, match=rf"closed_loop: .*{key} is now {where}"):
        ClosedLoopSettings.from_dict({key: 1}, where="closed_loop")


def test_coarse_stages_make_the_stage_grid():
    """horizon counts stages: 40 with the last 8 coarse see 32 + 8 x 4 intervals."""
    mpc = MPC_SETTINGS.replace(horizon=40, coarse_stages=8, coarse_factor=4)
    assert mpc.stage_steps == (1,) * 32 + (4,) * 8
    assert MPC_SETTINGS.stage_steps == (1,) * 32


def test_band_violation_distance():
    w = WWTPSettings()
    t = np.array([10.0, 40.0, 40.0, 40.0])
    lo = (w.x_ref[0] - 20) * np.tanh(0.1 * 40 + 0.01)
    X = np.array([5.0, lo - 3.0, lo + 1.0, 2000.0])
    v = band_violations(w, t, X)
    assert v[0] == 0 and v[1] == pytest.approx(3.0) and v[2] == 0 and v[3] > 900


def test_known_forecast_gives_the_stochastic_mpc_the_true_influent(trained_run):
    from bayesmpc.case_studies.wwtp.closed_loop import (
        InfluentForecastSettings,
        build_controller,
        load_models,
        realization,
        run_episode,
    )
    from bayesmpc.disturbances.base import KnownFuture

    wwtp = WWTPSettings(funnel=FunnelSettings(start_time=1.0))
    cl = ClosedLoopSettings(days=1.0, forecast=InfluentForecastSettings(model="known"))
    ctrl = build_controller("smpc-gp", load_models(trained_run), wwtp, short_mpc(), cl)
    assert isinstance(ctrl.disturbance, KnownFuture)
    run_episode(ctrl, "smpc-gp", wwtp, cl, seed=5, run=1)
    influent, _ = realization(wwtp, 5, 1, 8)
    times = np.array([0.5, 1.0, 2.0])
    fc = ctrl.disturbance.forecast(times)
    np.testing.assert_allclose(np.ravel(fc.mean), influent(times))
    assert np.all(np.asarray(fc.cov) == 0.0)


def test_bad_forecast_model():
    from bayesmpc.case_studies.wwtp.closed_loop import InfluentForecastSettings

    with pytest.raises(ValueError, match="model must be one of"):
        InfluentForecastSettings(model="arima")


@pytest.mark.parametrize("name", ["smpc-gp", "smpc-bnn"])
def test_coarse_stages_run_a_real_episode(trained_run, name):
    """The learned stochastic MPCs with coarse stages (JIT on, the default RTI) keep solving."""
    from bayesmpc.case_studies.wwtp.closed_loop import build_controller, load_models, run_episode

    wwtp = WWTPSettings(funnel=FunnelSettings(start_time=0.5))
    cl = ClosedLoopSettings(days=1.0)
    mpc = short_mpc(jit=True, coarse_stages=3, coarse_factor=4)
    ctrl = build_controller(name, load_models(trained_run), wwtp, mpc, cl)
    assert ctrl.ocp.node_offsets[-1] == 5 + 3 * 4
    _, summary = run_episode(ctrl, name, wwtp, cl, seed=5, run=1)
    assert summary["failures"] <= summary["n_steps"] // 4
    assert ctrl.stats.predicted_x.shape == (9, 2)
