"""Coarse stages: one stage spanning m sampling intervals, its input held."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from bayesmpc import MPC, HybridModel, TrackingOCP, coarse_grid, repeat_step, state_features
from bayesmpc.control.coarse import check_stage_steps, coarsened, scaled_outputs, segments
from bayesmpc.disturbances.base import DisturbanceModel, Forecast

WEIGHTS = dict(
    Q=[1.0], Qt=[1.0], R=[0.01], Rc=[0.0], x_lb=[-50.0], x_ub=[50.0], u_lb=[-1.0], u_ub=[1.0],
    x_scale=[1.0], u_scale=[1.0],
)  # fmt: skip


def _linear(a: float = 0.8, b: float = 0.5) -> ca.Function:
    x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
    return ca.Function("lin", [x, u, p], [a * x + b * u + p], ["x", "u", "p"], ["x_next"])


def test_coarse_grid_and_segments() -> None:
    steps = np.array(coarse_grid(3, coarse=2, factor=4))
    assert steps.tolist() == [1, 1, 1, 4, 4]
    assert segments(steps) == [(1, 0, 3), (4, 3, 5)]
    assert segments(np.ones(4, dtype=int)) == [(1, 0, 4)]


@pytest.mark.parametrize(
    ("steps", "message"),
    [
        ((1, 1), "3 integers"),
        ((1.0, 2.0, 2.0), "3 integers"),
        ((1, 0, 2), ">= 1"),
        ((2, 1, 1), r"stage_steps\[0\] must be 1"),
    ],
)
def test_stage_steps_errors(steps: tuple, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_stage_steps(steps, 3)
    with pytest.raises(ValueError, match=message):
        TrackingOCP(step=_linear(), horizon=3, stage_steps=steps, **WEIGHTS)


def test_coarse_grid_errors() -> None:
    with pytest.raises(ValueError, match="fine"):
        coarse_grid(0)
    with pytest.raises(ValueError, match="factor"):
        coarse_grid(2, 1, 0)


def test_repeat_step_is_the_closed_form_power() -> None:
    """x⁺ = a x + b u + p applied m times: a^m x + (b u + p) Σ_{i<m} a^i."""
    a, b, m = 0.8, 0.5, 5
    F = repeat_step(_linear(a, b), m)
    x0, u, p = 2.0, 0.3, 0.1
    expected = a**m * x0 + (b * u + p) * sum(a**i for i in range(m))
    assert float(F(x0, u, p)) == pytest.approx(expected, rel=1e-12)
    assert repeat_step(F, 1) is F


def test_coarsened_propagation_is_exact_for_an_integrator() -> None:
    """x⁺ = x + u + w: m intervals add m σ_w² of variance and nothing else."""
    model = HybridModel.known(_linear(1.0, 1.0), B=np.eye(1), sigma_w=np.array([0.04]))
    prop = coarsened(model.propagation(), 4)
    assert float(prop.function()(0.0, 0.0, 0.0, 0.1)) == pytest.approx(0.1 + 4 * 0.04)
    coarse_model = coarsened(model, 4)
    assert float(coarse_model.mean_step()(1.0, 0.5, 0.0)) == pytest.approx(3.0)
    assert coarsened(model, 1) is model


def test_coarsened_learned_mismatch_counts_m_times_correlated() -> None:
    z = ca.SX.sym("z")
    learned = ca.Function("d", [z], [0.1 * z, 0.02 + 0 * z], ["x"], ["mean", "var"])
    model = HybridModel(
        _linear(1.0, 0.0), learned, np.eye(1), np.array([0.01]), state_features(1, 1)
    )
    mean, var = coarsened(model, 3).mismatch(2.0)
    assert float(mean) == pytest.approx(3 * 0.2)
    assert float(var) == pytest.approx(9 * 0.02)
    with_mean = dataclasses.replace(model, mismatch_mean=ca.Function("m", [z], [0.1 * z]))
    assert float(coarsened(with_mean, 3).mismatch_mean(2.0)) == pytest.approx(3 * 0.2)
    assert coarsened(model, 3).mismatch_mean is None
    with pytest.raises(ValueError, match="one exponent per output"):
        scaled_outputs(learned, 3, (1,))
    # Σ⁺ = A² Σ + (m² σ_d² + m σ_w²) with A = 1 + 3 · 0.1
    sigma = float(coarsened(model.propagation(), 3).function()(2.0, 0.0, 0.0, 0.5))
    assert sigma == pytest.approx(1.3**2 * 0.5 + 9 * 0.02 + 3 * 0.01)


class _Recorder(DisturbanceModel):
    """A constant forecast that records the times it was asked for."""

    def __init__(self) -> None:
        self.times: list[np.ndarray] = []

    def reset(self) -> None:
        self.times.clear()

    def observe(self, t: float, p: np.ndarray) -> None:
        pass

    def forecast(self, times: np.ndarray) -> Forecast:
        self.times.append(np.asarray(times))
        return Forecast(mean=np.zeros((len(times), 1)), cov=np.zeros((len(times), len(times))))


def test_stage_times_follow_the_multiplicities() -> None:
    """Forecast at the stage starts and bounds at the nodes, both dt · Σ m."""
    steps = coarse_grid(2, coarse=2, factor=3)
    seen: list[np.ndarray] = []

    def band(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(np.asarray(t))
        return np.full((len(t), 1), -10.0), np.full((len(t), 1), 10.0)

    recorder = _Recorder()
    ocp = TrackingOCP(step=_linear(), horizon=4, stage_steps=steps, soft_states=(0,), **WEIGHTS)
    mpc = MPC(ocp, dt=0.5, x_ref=[0.0], u_ref=[0.0], soft_bounds=band, disturbance=recorder)
    mpc.make_step(np.array([1.0]), np.array([0.0]), t=2.0)
    assert recorder.times[-1].tolist() == [2.0, 2.5, 3.0, 4.5]
    assert seen[-1].tolist() == [2.0, 2.5, 3.0, 4.5, 6.0]
    assert ocp.node_offsets.tolist() == [0, 1, 2, 5, 8]


def _band_ahead(start: float) -> MPC:
    """Lower bound x ≥ 5 from time ``start`` on, reference 0: the MPC must climb early."""

    def band(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo = np.where(np.asarray(t) >= start, 5.0, -np.inf)
        return lo[:, None], np.full((len(t), 1), np.inf)

    return band


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_coarse_stages_see_a_constraint_beyond_the_fine_horizon(solver: str) -> None:
    """A band 12 intervals ahead: 6 fine stages miss it, 6 fine + 3 × 4 coarse ones act now.

    With the slow x⁺ = 0.95 x + 0.1 u (|u| ≤ 1), reaching 5 takes most of the inputs'
    authority for about 10 intervals, so only a horizon that sees the band starts
    pushing at once; its first input is the same as that of a fine horizon of 18 stages.
    """
    step = _linear(0.95, 0.1)
    kw = dict(**WEIGHTS, soft_states=(0,), soft_penalty=1e3)
    band = _band_ahead(12.0)
    first = {}
    for name, N, steps in (
        ("short", 6, ()),
        ("coarse", 9, coarse_grid(6, coarse=3, factor=4)),
        ("long", 18, ()),
    ):
        ocp = TrackingOCP(step=step, horizon=N, stage_steps=steps, **kw)
        mpc = MPC(ocp, dt=1.0, x_ref=[0.0], u_ref=[0.0], soft_bounds=band, solver=solver)
        first[name] = float(mpc.make_step(np.array([0.0]), np.array([0.0]))[0])
        assert mpc.stats.success
    assert first["short"] == pytest.approx(0.0, abs=1e-6)
    assert first["long"] == pytest.approx(1.0, abs=1e-3)
    assert first["coarse"] == pytest.approx(first["long"], abs=1e-3)


def test_first_guess_is_the_models_rollout_over_the_stages() -> None:
    """Without a plan, the initial guess holds u_prev and rolls the (coarse) model out."""
    ocp = TrackingOCP(step=_linear(0.5, 1.0), horizon=3, stage_steps=(1, 2, 2), **WEIGHTS)
    mpc = MPC(ocp, dt=1.0, x_ref=[0.0], u_ref=[0.0], u_init=[0.5])
    mpc._first_x = np.array([4.0])
    w0 = mpc._initial_guess(np.zeros((3, 1)))
    # x⁺ = 0.5 x + 0.5: 4 → 2.5 → (1.75 → 1.375) → (1.1875 → 1.09375)
    assert w0[mpc.layout.x.ravel()].tolist() == pytest.approx([4.0, 2.5, 1.375, 1.09375])
    assert w0[mpc.layout.u.ravel()].tolist() == pytest.approx([0.5] * 3)


def test_joined_plan_terms_equal_each_segments_terms() -> None:
    """One call per step gives what each multiplicity's mapped terms give, also for
    parameters given as one column (the same at every stage)."""
    z = ca.SX.sym("z")
    learned = ca.Function("d", [z], [0.01 * z**2, 1e-3 + 1e-3 * z**2], ["x"], ["mean", "var"])
    model = HybridModel(_linear(0.9), learned, np.eye(1), np.array([0.01]), state_features(1, 1))
    steps = coarse_grid(5, coarse=3, factor=4)
    ocp = TrackingOCP(
        step=model.mean_step(), horizon=8, stage_steps=steps, soft_states=(0,),
        propagation=model.propagation(), chance_probability=[0.9], **WEIGHTS,
    )  # fmt: skip
    mpc = MPC(ocp, dt=1.0, x_ref=[1.0], u_ref=[0.2])
    rng = np.random.default_rng(0)
    X, U, P = (rng.random((1, 8)) for _ in range(3))
    joined = mpc._terms_fn(X, U, P)
    per_segment = [
        ocp.stage_models(m)[1].plan_terms(b - a)(X[:, a:b], U[:, a:b], P[:, a:b])
        for m, a, b in segments(np.array(steps))
    ]
    for i, out in enumerate(joined):
        np.testing.assert_allclose(out, np.hstack([seg[i] for seg in per_segment]), rtol=1e-12)
    one_column = mpc._terms_fn(X, U, P[:, :1])
    np.testing.assert_allclose(one_column[-2], mpc._terms_fn(X, U, np.tile(P[:, :1], 8))[-2])


def test_the_warm_start_moves_one_interval_in_time() -> None:
    """Uniform grid: the plain shift by one stage. Coarse grid (1, 1, 3, 3): states are
    interpolated at their times one interval later, inputs held from the stage the new
    one starts in, except where the resolution changes; the end is held."""
    kw = dict(WEIGHTS, x_lb=[-10.0], x_ub=[10.0])
    uniform = MPC(TrackingOCP(step=_linear(0.5), horizon=3, **kw), 1.0, [0.0], [0.0])
    w = np.arange(uniform.layout.n_w, dtype=float)
    lay = uniform.layout
    shifted = uniform._shift(w)
    assert shifted[lay.x.ravel()].tolist() == [*w[lay.x.ravel()][1:], w[lay.x.ravel()][-1]]
    assert shifted[lay.u.ravel()].tolist() == [*w[lay.u.ravel()][1:], w[lay.u.ravel()][-1]]
    coarse = MPC(
        TrackingOCP(step=_linear(0.5), horizon=4, stage_steps=(1, 1, 3, 3), **kw),
        1.0, [0.0], [0.0],
    )  # fmt: skip
    lay = coarse.layout
    w = np.zeros(lay.n_w)
    w[lay.x.ravel()] = [0.0, 1.0, 2.0, 5.0, 8.0]  # x = t at the node times 0, 1, 2, 5, 8
    w[lay.u.ravel()] = [10.0, 11.0, 12.0, 13.0]
    shifted = coarse._shift(w)
    # nodes at 1, 2, 3, 6, 8 (held): x = t there
    assert shifted[lay.x.ravel()].tolist() == pytest.approx([1.0, 2.0, 3.0, 6.0, 8.0])
    # stage 0 starts at 1 (in stage 1), stage 1 ends the fine part (kept), 2 starts at 3
    # (in stage 2), 3 at 6 (in stage 3)
    assert shifted[lay.u.ravel()].tolist() == [11.0, 11.0, 12.0, 13.0]


def test_on_a_uniform_grid_the_shift_is_the_plain_one() -> None:
    """shift_of and the plain shift it replaced agree on a uniform grid, not on a coarse one."""
    from bayesmpc.control.warm_start import plain_shift_of, shift_of

    blocks = (np.arange(12).reshape(6, 2), 12 + np.arange(5), 17 + np.arange(6))
    for steps, same in (((1,) * 5, True), ((1, 1, 4, 4, 4), False)):
        new, old = shift_of(np.array(steps), blocks, 24), plain_shift_of(blocks, 24)
        v = np.random.default_rng(1).normal(size=24)
        assert np.array_equal(new(v), old(v)) is same
        assert new(v)[23] == v[23]  # outside every block: kept


def test_the_warm_start_module_examples_run() -> None:
    import doctest

    from bayesmpc.control import warm_start

    result = doctest.testmod(warm_start)
    assert result.attempted > 0 and result.failed == 0
