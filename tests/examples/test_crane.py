"""The crane benchmark (examples/crane.py): model, wind, forecast, summary, Monte Carlo."""

from __future__ import annotations

from pathlib import Path

import crane
import numpy as np
import pytest
from scipy import stats

import bayesmpc as bm
from tests.api_usage import public_api_violations

# The spec's continuous-time linearization at the origin, derived by hand from its
# equations with m = 1, d_p = 10, M = 1, d_M = 1, l = 1, g = 9.81.
A_C = np.array([[0, 1, 0, 0], [0, -11, 9.81, 0], [0, 0, 0, 1], [0, 11, -19.62, -1.0]])
B_C = np.array([0, 1, 0, -1.0])
E_C = np.array([0, 0, 0, 1.0])


def test_linearization_matches_the_spec_equations():
    system = crane.crane_system()
    step = bm.discretize_linear(system, 1e-6)  # dt → 0: A_d ≈ I + A_c dt
    A, B = bm.linearize(step, np.zeros(4), np.zeros(1), np.zeros(1))
    np.testing.assert_allclose((A - np.eye(4)) / 1e-6, A_C, atol=1e-4)
    np.testing.assert_allclose(B[:, 0] / 1e-6, B_C, atol=1e-4)


def test_discrete_eigenvalues_are_the_specs():
    _, A, _, _ = crane.linear_crane()
    eig = np.sort_complex(np.linalg.eigvals(A))
    want = np.sort_complex(np.array([1.0, 0.3672, 0.8617 + 0.2788j, 0.8617 - 0.2788j]))
    np.testing.assert_allclose(eig, want, atol=5e-5)  # the spec gives four decimals


def test_wind_has_the_specs_covariance():
    n, steps = 4000, 60
    W = np.array([crane.draw_wind(7, i, steps, 1e-8) for i in range(n)])
    K = crane.wind_covariance(steps)
    for lag in (0, 5, 10, 20, 40):
        emp = np.mean(W[:, 10] * W[:, 10 + lag])
        # sample covariance of n draws: standard error <= K_00 sqrt(2 / n); 5 of them
        assert abs(emp - K[10, 10 + lag]) < 5 * K[0, 0] * np.sqrt(2 / n), lag
    assert np.allclose(
        K[0, :3], [0.0404, 0.02**2 + 0.04 * np.exp(-0.005), 0.0004 + 0.04 * np.exp(-0.02)]
    )


def test_forecast_is_the_exact_conditional_of_the_drawn_wind():
    steps, jitter, k, N = 200, 1e-8, 80, 30
    wind = crane.draw_wind(0, 3, steps, jitter)
    model = crane.RecoveredWind(crane.wind_forecast(steps, jitter))
    for i in range(k + 1):  # at t = i Ts the wind of the interval before is known
        model.observe(i * crane.TS, wind[i - 1 : i] if i else np.zeros(1))
    f = model.forecast(crane.TS * np.arange(k, k + N))
    C = crane.wind_covariance(steps) + jitter * np.eye(steps)
    past, future = np.arange(k), np.arange(k, k + N)
    gain = np.linalg.solve(C[np.ix_(past, past)], C[np.ix_(past, future)]).T
    np.testing.assert_allclose(f.mean[:, 0], gain @ wind[past], atol=1e-7)
    cov = C[np.ix_(future, future)] - gain @ C[np.ix_(past, future)]
    # the white part of the future wind is the model's noise (HybridModel.known)
    np.testing.assert_allclose(f.cov + jitter * np.eye(N), cov, atol=1e-9)


def test_controller_recovers_the_past_wind_from_the_states():
    settings = crane.DEFAULTS | {"steps": 20}
    controller = crane.CraneController(crane.build_mpc(settings), settings["switch"])
    wind = crane.draw_wind(1, 0, 20, settings["jitter"])
    step = crane.linear_crane()[0]
    traj = bm.simulate(
        step, controller, np.zeros(4), 20, crane.TS, lambda t: wind[round(t / 0.1) :][:1]
    )
    t, y = controller.mpc.disturbance.model.history()
    np.testing.assert_allclose(t, crane.TS * np.arange(19), atol=1e-12)
    np.testing.assert_allclose(y[:, 0], wind[:19], atol=1e-9)
    assert np.max(np.abs(traj.u)) <= crane.U_MAX + 1e-9


def test_satisfaction_counts_and_intervals():
    results = [{"violations": {c: [] for c in crane.CONSTRAINTS}} for _ in range(10)]
    results[0]["violations"]["theta <= 0.08"] = [3, 4]
    results[5]["violations"]["theta <= 0.08"] = [3]
    sat = crane.satisfaction(results, steps=5)["theta <= 0.08"]
    assert sat["satisfied"] == [10, 10, 8, 9, 10]
    assert sat["minimum"]["k"] == 3 and sat["minimum"]["rate"] == 0.8
    assert sat["minimum"]["clopper_pearson"] == list(bm.clopper_pearson_interval(8, 10))
    lo, _ = sat["minimum"]["clopper_pearson_bonferroni"]
    assert lo < sat["minimum"]["clopper_pearson"][0]  # wider: the minimum of 5 steps
    assert sat["runs_with_a_violation"] == 2
    assert not sat["every_step_at_or_above_guarantee"] and sat["no_step_significantly_below"]


def test_cli_help_and_bad_flags(capsys):
    with pytest.raises(SystemExit) as info:
        crane.parse_args(["--help"])
    assert info.value.code == 0 and "--scheduler" in capsys.readouterr().out
    for argv in (["--runs", "0"], ["--probability", "1.5"]):
        with pytest.raises(SystemExit) as info:
            crane.parse_args(argv)
        assert info.value.code == 2


def test_the_example_uses_only_the_public_api():
    assert public_api_violations(Path(crane.__file__).read_text()) == []
    assert public_api_violations("import bayesmpc.io\nbm.transcribe") == [
        "bayesmpc.io",
        "bm.transcribe",
    ]


@pytest.mark.slow
def test_monte_carlo_meets_the_guarantees_within_binomial_error(tmp_path):
    runs = 20
    mc = bm.run_monte_carlo(
        crane.episode,
        range(runs),
        tmp_path / "runs.jsonl",
        seed=11,
        params={},
        workers=2,
        progress=False,
    )
    summary = crane.summarize(mc, crane.DEFAULTS, "test")
    assert summary["max_abs_u"] <= crane.U_MAX + 1e-9  # hard
    for name, c in summary["constraints"].items():
        # Under the guarantee, the violations at one step are Binomial(runs, <= 1 - g); a
        # count this large has probability <= 0.001 / steps at any step (Bonferroni)
        limit = stats.binom.isf(1e-3 / 200, runs, 1 - c["guarantee"])
        assert max(runs - s for s in c["satisfied"]) <= limit, name
    assert summary["solver"]["failures"] == 0
    assert summary["tracking"]["p_at_switch"]["mean"] > 0.9  # it does track the reference
    assert summary["tracking"]["p_final"]["mean"] < -0.9
    paths = crane.satisfaction_figure(summary, tmp_path / "satisfaction")
    assert all(p.stat().st_size > 0 for p in paths)
