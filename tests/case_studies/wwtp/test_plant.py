import casadi as ca
import numpy as np
import pytest
from scipy.optimize import fsolve

from bayesmpc.case_studies.wwtp.plant import (
    Influent,
    InfluentSettings,
    PlantParameters,
    WWTPSettings,
    contois_plant,
    funnel_bounds,
    monod_model,
)
from bayesmpc.systems.base import System, discretize, reference_integrator


def test_contois_steady_state_matches_spec():
    plant = contois_plant()
    rhs = lambda x: np.array(plant.rhs(x, [0.714286], [5500.0])).ravel()  # noqa: E731
    x = fsolve(rhs, [1000.0, 100.0], xtol=1e-12)
    assert x[0] == pytest.approx(1046.3, abs=0.1)
    assert x[1] == pytest.approx(101.6, abs=0.1)


@pytest.mark.parametrize("system_fn", [contois_plant, monod_model])
@pytest.mark.parametrize("x0", [[0.2, 0.0], [500.0, 300.0], [1046.0, 101.6], [1200.0, 20.0]])
def test_rk4_agrees_with_cvodes(system_fn, x0):
    """RK4 with the default 2 substeps (dt = 0.125 d) is within 0.2 % of (|x| + 1 mg/L)
    of CVODES at rtol 1e-10, for inputs over the whole range."""
    system = system_fn()
    rk4 = discretize(system, 0.125, substeps=WWTPSettings().rk4_substeps)
    ref = reference_integrator(system, 0.125)
    for u in (0.0, 0.7, 2.0):
        a = np.array(rk4(x0, u, 5500.0)).ravel()
        b = np.array(ref(x0, u, 5500.0)).ravel()
        assert np.all(np.abs(a - b) <= 2e-3 * (np.abs(b) + 1.0))
    rk4 = discretize(system, 0.125)
    # and converges at fourth order: 4 substeps shrink the error by more than 50x
    fine = discretize(system, 0.125, substeps=4)
    err1 = np.abs(
        np.array(rk4([500.0, 300.0], 0.7, 5500.0)) - np.array(ref([500.0, 300.0], 0.7, 5500.0))
    ).max()
    err4 = np.abs(
        np.array(fine([500.0, 300.0], 0.7, 5500.0)) - np.array(ref([500.0, 300.0], 0.7, 5500.0))
    ).max()
    assert err4 < err1 / 50


def test_influent_frequencies_follow_mixture():
    rng = np.random.default_rng(0)
    s = InfluentSettings()
    freqs = np.array([Influent.draw(s, rng).frequencies for _ in range(4000)])
    for j, m in enumerate(s.frequency_means):
        assert np.mean(freqs[:, j] > 0) == pytest.approx(0.5, abs=0.03)
        assert np.mean(np.abs(freqs[:, j])) == pytest.approx(
            # E|N(m, v)| for the folded normal
            np.sqrt(2 * s.frequency_variance / np.pi) * np.exp(-(m**2) / (2 * s.frequency_variance))
            + m
            * (
                1 - 2 * __import__("scipy.stats").stats.norm.cdf(-m / np.sqrt(s.frequency_variance))
            ),
            rel=0.05,
        )
    inf = Influent(s, np.array([0.3, 0.01, 0.08]))
    t = np.linspace(0, 70, 50)
    assert np.all(np.abs(inf(t) - 5500) <= 300)
    assert inf(0.0) == pytest.approx(5500.0)


def test_funnel_only_after_start():
    s = WWTPSettings()
    lo, hi = funnel_bounds(s, np.array([0.0, 29.9, 30.0, 50.0]))
    assert lo[0] == 0 and np.isinf(hi[0]) and lo[1] == 0
    assert lo[2] == pytest.approx((1046.28 - 20) * np.tanh(3.01))
    assert 1020 < lo[2] < lo[3] < 1027 and 1065 < hi[3] < 1067


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")])
def test_bad_dt(dt):
    with pytest.raises(ValueError, match="dt"):
        discretize(monod_model(), dt)


def test_bad_settings():
    with pytest.raises(ValueError, match="V"):
        PlantParameters(V=0.0)
    with pytest.raises(ValueError, match="dt"):
        WWTPSettings(dt=-1.0)
    with pytest.raises(ValueError, match="x0"):
        WWTPSettings(x0=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="unknown setting"):
        WWTPSettings.from_dict({"dtt": 0.1})
    with pytest.raises(ValueError, match="method"):
        discretize(monod_model(), 0.1, method="rk45")


@pytest.mark.parametrize("key", ["Q", "Qt", "R", "Rc", "x_lb", "x_ub", "u_lb", "u_ub", "x_scale"])
def test_mpc_keys_in_the_plant_section_name_their_new_place(key):
    from bayesmpc.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"wwtp: .*{key} is now \[mpc\] {key}"):
        WWTPSettings.from_dict({key: [1.0]}, where="wwtp")


def test_the_case_study_config_reads_the_mpc_section(tmp_path):
    from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

    path = tmp_path / "c.toml"
    path.write_text('[mpc]\nhorizon = 40\nQ = [1, 2]\n[mpc.solver]\nname = "ipopt"\n')
    cfg = CaseStudyConfig.from_toml(path)
    assert cfg.mpc.horizon == 40 and cfg.mpc.Q == (1.0, 2.0)
    assert cfg.mpc.solver.name == "ipopt" and cfg.mpc.solver.jit == MPC_SETTINGS.solver.jit
    assert cfg.mpc.R == MPC_SETTINGS.R and cfg.mpc.probability == 0.99


def test_settings_round_trip_toml(tmp_path):
    s = WWTPSettings(dt=0.25)
    (tmp_path / "c.toml").write_text(s.to_toml())
    assert WWTPSettings.from_toml(tmp_path / "c.toml") == s


def test_system_names_checked():
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p", 0)
    with pytest.raises(ValueError, match="states"):
        System.from_expressions("s", x, u, p, x, ["a"], ["u"])
