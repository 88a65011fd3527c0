import numpy as np
import pytest

from bayesmpc.case_studies.wwtp.case_study import NAMES, nominal_mpc, plant_step
from bayesmpc.case_studies.wwtp.plant import WWTPSettings
from bayesmpc.io import ArtifactError
from bayesmpc.simulation.closed_loop import simulate
from bayesmpc.simulation.noise import gaussian_noise
from bayesmpc.simulation.trajectory import Trajectory


@pytest.fixture(scope="module")
def traj():
    s = WWTPSettings()
    noise = gaussian_noise(3, 40, np.array(s.noise_std))
    return simulate(
        plant_step(s),
        nominal_mpc(s, 10),
        np.array(s.x0),
        40,
        s.dt,
        disturbance=lambda t: np.array([5500.0]),
        noise=noise,
        state_min=np.zeros(2),
        names=NAMES,
        metadata={"case": "test"},
    )


def test_trajectory_shapes_and_pandas(traj):
    assert traj.x.shape == (41, 2) and traj.u.shape == (40, 1)
    df = traj.to_pandas()
    assert list(df.columns[:5]) == ["t", "X", "S", "F", "Sf"]
    assert len(df) == 41 and np.isnan(df["F"].iloc[-1])
    assert np.all(traj.x >= 0)


def test_trajectory_save_load(traj, tmp_path):
    traj.save(tmp_path / "tr")
    back = Trajectory.load(tmp_path / "tr")
    assert np.array_equal(back.x, traj.x) and back.metadata == {"case": "test"}
    with pytest.raises(ArtifactError, match="trajectory"):
        from bayesmpc.io import load_artifact

        load_artifact(tmp_path / "tr", "gp")


def test_plot(traj, tmp_path):
    fig = traj.plot(units={"X": "mg/L"})
    fig.savefig(tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_noise_is_seeded():
    a = gaussian_noise(1, 5, np.ones(2))
    assert np.array_equal(a, gaussian_noise(1, 5, np.ones(2)))
    with pytest.raises(ValueError, match="std"):
        gaussian_noise(1, 5, np.array([-1.0]))


def test_bad_simulation_args():
    s = WWTPSettings()
    with pytest.raises(ValueError, match="x0"):
        simulate(plant_step(s), nominal_mpc(s, 5), np.array([np.nan, 0.0]), 3, s.dt)
    with pytest.raises(ValueError, match="noise"):
        simulate(plant_step(s), nominal_mpc(s, 5), np.zeros(2), 3, s.dt, noise=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="dt"):
        simulate(plant_step(s), nominal_mpc(s, 5), np.zeros(2), 3, 0.0)


def test_plan_diagnostics_are_recorded_and_round_trip(traj, tmp_path):
    # the nominal MPC reports its planned next state and slack, but no propagated std
    assert np.all(np.isfinite(traj.predicted_next)) and np.all(np.isnan(traj.predicted_next_std))
    assert np.all(np.isfinite(traj.slack_next[np.isfinite(traj.slack_next)]))
    traj.save(tmp_path / "t")
    back = Trajectory.load(tmp_path / "t")
    np.testing.assert_array_equal(back.predicted_next, traj.predicted_next)
    np.testing.assert_array_equal(back.slack_next, traj.slack_next)
    with pytest.raises(ValueError, match="predicted_next must have shape"):
        Trajectory(
            **{k: getattr(traj, k) for k in ("t", "x", "u", "p", "solve_time_s", "success")},
            iterations=traj.iterations,
            slack_max=traj.slack_max,
            state_names=traj.state_names,
            input_names=traj.input_names,
            param_names=traj.param_names,
            predicted_next=np.zeros((3, 2)),
        )
