"""Real-time iteration: exact on LQ problems, convergent on nonlinear ones, safe fallback."""

import casadi as ca
import numpy as np
import pytest

from bayesmpc.control.mpc import MPC
from bayesmpc.control.ocp import TrackingOCP, transcribe
from bayesmpc.control.qp_space import stage_structure
from bayesmpc.control.rti import QP_SOLVERS, RTISolver
from bayesmpc.control.solvers import SOLVERS, FallbackSolver, build_solver

FAST_QPS = ("hpipm", "osqp", "piqp", "qpoases", "daqp", "qrqp")


def _step(nonlinear: bool) -> ca.Function:
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    if nonlinear:
        xn = ca.vertcat(
            x[0] + 0.1 * x[1],
            x[1] + 0.1 * (-p[0] * ca.sin(x[0]) - 0.2 * x[1] ** 3 + u[0]),
        )
    else:
        xn = ca.vertcat(x[0] + 0.1 * x[1], 0.95 * x[1] + 0.1 * u[0] + 0.01 * p[0])
    return ca.Function("toy", [x, u, p], [xn], ["x", "u", "p"], ["x_next"])


def _ocp(nonlinear: bool, horizon: int = 12) -> TrackingOCP:
    return TrackingOCP(
        step=_step(nonlinear),
        horizon=horizon,
        Q=np.array([10.0, 1.0]),
        Qt=np.array([20.0, 2.0]),
        R=np.array([0.5]),
        Rc=np.array([2.0]),
        x_lb=np.array([-5.0, -4.0]),
        x_ub=np.array([5.0, 4.0]),
        u_lb=np.array([-1.5]),
        u_ub=np.array([1.5]),
        x_scale=np.array([2.0, 1.0]),
        u_scale=np.array([1.0]),
        soft_states=(0,),
        soft_penalty=50.0,
        soft_quadratic=5.0,
    )


def _problem(nonlinear: bool, horizon: int = 12):
    """NLP, layout and solver arguments with an active band and active input bounds."""
    ocp = _ocp(nonlinear, horizon)
    nlp, lay = transcribe(ocp)
    x0 = np.array([2.0, -0.5])
    p = np.zeros(lay.n_p)
    p[lay.p_x0] = x0
    p[lay.p_model] = 1.0
    p[lay.p_xref] = [-1.0, 0.0]
    p[lay.p_uref] = 0.0
    p[lay.p_uprev] = 0.3
    lbx = np.full(lay.n_w, -np.inf)
    ubx = np.full(lay.n_w, np.inf)
    for k in range(horizon + 1):
        lbx[lay.x[k]], ubx[lay.x[k]] = ocp.x_lb / ocp.x_scale, ocp.x_ub / ocp.x_scale
    for k in range(horizon):
        lbx[lay.u[k]], ubx[lay.u[k]] = ocp.u_lb, ocp.u_ub
    lbx[lay.s.ravel()] = 0.0
    lbx[lay.x[0]] = ubx[lay.x[0]] = x0 / ocp.x_scale
    lbg, ubg = np.zeros(lay.n_g), np.zeros(lay.n_g)
    # band on x_0 (scaled): [-0.2, 1.2] from stage 3 on; inactive before
    lo = np.where(np.arange(horizon + 1) >= 3, -0.2 / 2.0, -np.inf)
    hi = np.where(np.arange(horizon + 1) >= 3, 1.2 / 2.0, np.inf)
    lbg[lay.g_soft_lo.ravel()], ubg[lay.g_soft_lo.ravel()] = lo, np.inf
    lbg[lay.g_soft_hi.ravel()], ubg[lay.g_soft_hi.ravel()] = -np.inf, hi
    args = dict(x0=np.zeros(lay.n_w), p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    return ocp, nlp, lay, args


def _oracle(nlp, args):
    opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12}}
    ipopt = ca.nlpsol("oracle", "ipopt", nlp, opts)
    sol = ipopt(**args)
    assert ipopt.stats()["success"]
    return {k: np.array(v).ravel() for k, v in sol.items()}


@pytest.mark.parametrize("qp", FAST_QPS)
def test_one_iteration_solves_a_linear_quadratic_ocp_exactly(qp):
    """LQ OCP: the QP is the problem, so one RTI step from zeros is IPOPT's optimum."""
    _, nlp, lay, args = _problem(nonlinear=False)
    ref = _oracle(nlp, args)
    rti = RTISolver(nlp, lay, qp_solver=qp, iterations=1, max_iterations=1)
    sol = rti(**args)
    st = rti.stats()
    assert st["success"], st
    assert st["iter_count"] == 1
    w = np.array(sol["x"]).ravel()
    tol = 1e-3 if qp == "osqp" else 1e-6  # OSQP is first order
    np.testing.assert_allclose(w, ref["x"], atol=tol)
    assert float(sol["f"]) == pytest.approx(float(ref["f"][0]), rel=tol)
    # the band and the input bounds are active, and the multipliers agree
    assert np.abs(ref["lam_g"][lay.g_soft_hi.ravel()]).max() > 1e-3
    scale = max(1.0, np.abs(ref["lam_g"]).max())
    np.testing.assert_allclose(np.array(sol["lam_g"]).ravel(), ref["lam_g"], atol=100 * tol * scale)
    np.testing.assert_allclose(
        np.array(sol["lam_x"]).ravel()[lay.u.ravel()], ref["lam_x"][lay.u.ravel()], atol=100 * tol
    )


@pytest.mark.parametrize("qp", ("hpipm", "osqp", "qpoases"))
def test_a_few_iterations_converge_to_ipopt_on_a_nonlinear_ocp(qp):
    _, nlp, lay, args = _problem(nonlinear=True)
    ref = _oracle(nlp, args)
    one = RTISolver(nlp, lay, qp_solver=qp, iterations=1, max_iterations=1, max_violation=1e3)
    many = RTISolver(nlp, lay, qp_solver=qp, iterations=30, max_iterations=30)
    w1 = np.array(one(**args)["x"]).ravel()
    sol = many(**args)
    w8 = np.array(sol["x"]).ravel()
    assert many.stats()["success"]
    assert np.abs(w1 - ref["x"]).max() > 1e-3  # one step from zeros is not the solution
    np.testing.assert_allclose(w8, ref["x"], atol=1e-5 if qp == "hpipm" else 1e-6)
    assert many.stats()["constraint_violation"] < 1e-8


def test_adaptive_iterations_stop_at_the_tolerance():
    _, nlp, lay, args = _problem(nonlinear=True)
    rti = RTISolver(nlp, lay, iterations=1, max_iterations=10, tol=1e-9)
    rti(**args)
    st = rti.stats()
    assert st["success"] and 1 < st["iter_count"] < 10
    assert st["constraint_violation"] <= 1e-9


def test_step_tol_keeps_iterating_after_a_feasible_but_long_step():
    """With the violation tests met (tol = max_violation = 1e3), only ``step_tol`` asks
    for more iterations: a tiny one iterates until the steps are that short, a huge one
    stops after the first; it is reachable as an MPC solver option."""
    _, nlp, lay, args = _problem(nonlinear=True)
    iters = {}
    for step_tol in (1e-8, 1e8):
        rti = build_solver(
            nlp,
            "rti",
            layout=lay,
            options={"tol": 1e3, "max_violation": 1e3, "max_iterations": 30, "step_tol": step_tol},
        )
        rti(**args)
        assert rti.primary.step_tol == step_tol and not rti.stats()["fallback"]
        iters[step_tol] = rti.stats()["iter_count"]
    assert iters[1e8] == 1 < iters[1e-8] < 30
    with pytest.raises(ValueError, match="step_tol must be > 0"):
        build_solver(nlp, "rti", layout=lay, options={"step_tol": 0.0})


def test_hpipm_stage_structure_of_the_transcription():
    _, nlp, lay, _ = _problem(nonlinear=False, horizon=5)
    st = stage_structure(lay, ca.hessian(nlp["f"], nlp["x"])[0].sparsity())
    # states: x_k plus the copy of u_{k-1} (rate penalty); x_N and s_N at the end
    assert st.nx == [2, 3, 3, 3, 3, 3]
    # controls: u_k, s_k, and the terminal slack's feed at stage N - 1
    assert st.nu == [2, 2, 2, 2, 3, 0]
    assert st.ng == [2] * 6
    assert sorted(st.var_order) == list(range(lay.n_w + st.copy_of.size))
    assert sorted(st.con_order) == list(range(lay.n_g + st.copy_of.size))


def test_mpc_takes_the_ipopt_fallback_on_a_failed_rti_step():
    ocp = _ocp(nonlinear=True)
    ref = MPC(ocp, 0.1, np.array([-1.0, 0.0]), np.array([0.0]), solver="ipopt", tol=1e-10)
    # a violation tolerance no single step can meet forces the fallback
    forced = MPC(
        ocp,
        0.1,
        np.array([-1.0, 0.0]),
        np.array([0.0]),
        solver="rti",
        tol=1e-10,
        solver_options={"max_iterations": 1, "max_violation": 1e-300},
    )
    x, p = np.array([2.0, -0.5]), np.array([1.0])
    u_ref = ref.make_step(x, p)
    u = forced.make_step(x, p)
    assert forced.stats.solver_fallback and forced.stats.success
    assert not ref.stats.solver_fallback
    assert forced._solver.fallback_built
    np.testing.assert_allclose(u, u_ref, atol=1e-6)
    assert "constraint violation" in forced._solver.stats()["primary_status"]


def test_rti_mpc_tracks_like_ipopt_without_fallback_after_the_first_step():
    ocp = _ocp(nonlinear=True)
    kw = dict(x_ref=np.array([-1.0, 0.0]), u_ref=np.array([0.0]))
    ipopt = MPC(ocp, 0.1, solver="ipopt", **kw)
    rti = MPC(ocp, 0.1, solver="rti", **kw)
    f = _step(True)
    xs = {}
    for name, mpc in (("ipopt", ipopt), ("rti", rti)):
        x, fallbacks = np.array([2.0, -0.5]), []
        for _ in range(40):
            u = mpc.make_step(x, np.array([1.0]))
            fallbacks.append(mpc.stats.solver_fallback)
            assert mpc.stats.success
            x = np.array(f(x, u, 1.0)).ravel()
        xs[name] = x
        if name == "rti":
            assert sum(fallbacks[1:]) == 0
    np.testing.assert_allclose(xs["rti"], xs["ipopt"], atol=1e-3)


class _Broken:
    """A primary solver that returns NaN and reports failure."""

    def __init__(self, n):
        self.n = n

    def __call__(self, **args):
        return {"x": ca.DM.nan(self.n), "lam_x": ca.DM.nan(self.n)}

    def stats(self):
        return {"success": False, "return_status": "broken", "iter_count": 1}


def test_fallback_solver_builds_ipopt_once_and_only_when_needed():
    _, nlp, lay, args = _problem(nonlinear=True)
    built = []

    def make():
        built.append(1)
        return build_solver(nlp, "ipopt")

    fb = FallbackSolver(_Broken(lay.n_w), make)
    assert not fb.fallback_built
    for _ in range(2):
        sol = fb(**args)
        assert np.all(np.isfinite(np.array(sol["x"])))
        st = fb.stats()
        assert st["fallback"] and st["success"] and st["primary_status"] == "broken"
    assert built == [1]


def test_every_qp_plugin_is_offered_as_a_solver_name():
    assert "rti" in SOLVERS
    assert all(f"rti-{q}" in SOLVERS for q in QP_SOLVERS)


def test_bad_solver_names_and_options_raise_clear_errors():
    _, nlp, lay, _ = _problem(nonlinear=False, horizon=3)
    with pytest.raises(ValueError, match="unknown solver 'rti-nope'"):
        build_solver(nlp, "rti-nope", layout=lay)
    with pytest.raises(ValueError, match="unknown solver 'sqp'"):
        build_solver(nlp, "sqp")
    with pytest.raises(ValueError, match="unknown options"):
        build_solver(nlp, "rti", layout=lay, options={"iteration": 2})
    with pytest.raises(ValueError, match="unknown options"):
        build_solver(nlp, "ipopt", options={"iterations": 2})
    with pytest.raises(ValueError, match="unknown QP solver 'gurobi'"):
        RTISolver(nlp, lay, qp_solver="gurobi")
    with pytest.raises(ValueError, match="iterations must be an integer >= 1"):
        RTISolver(nlp, lay, iterations=0)
    with pytest.raises(ValueError, match="max_violation must be > 0"):
        RTISolver(nlp, lay, max_violation=0.0)
    with pytest.raises(ValueError, match="needs the OCP layout"):
        RTISolver(nlp, None, qp_solver="hpipm")
    with pytest.raises(ValueError, match="unknown backup QP solver 'hpipm'"):
        RTISolver(nlp, lay, backup_qp="hpipm")
    with pytest.raises(ValueError, match="unknown backup QP solver 'gurobi'"):
        RTISolver(nlp, lay, backup_qp="gurobi")
    assert RTISolver(nlp, lay, qp_solver="piqp").backup_qp is None  # not itself
    for bad in (-1.0, np.inf, "10"):
        with pytest.raises(ValueError, match="proximal_weight must be a finite number >= 0"):
            RTISolver(nlp, lay, proximal_weight=bad)
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="damped_calls must be an integer >= 0"):
            RTISolver(nlp, lay, damped_calls=bad)
    with pytest.raises(TypeError, match="SX NLP"):
        w = ca.MX.sym("w", 2)
        RTISolver(
            {"x": w, "p": ca.MX.sym("p", 0), "f": ca.sumsqr(w), "g": w[0]}, None, qp_solver="osqp"
        )


def _cycling_problem() -> dict:
    """min ½ (w_0² + (w_1 − 2)²) s.t. w_1 = sin(2 w_0): from (1, 0.5) full Gauss–Newton
    steps cycle (the Hessian omits the constraint's curvature)."""
    w = ca.SX.sym("w", 2)
    f = 0.5 * (w[0] ** 2 + (w[1] - 2.0) ** 2)
    return {"x": w, "p": ca.SX.sym("p", 0), "f": f, "g": w[1] - ca.sin(2.0 * w[0])}


def test_the_proximal_retry_stops_gauss_newton_cycling():
    """Full steps never get feasible; with the damped retry (one per call) the iterates
    converge to IPOPT's local solution from the same start."""
    nlp = _cycling_problem()
    args = dict(x0=[1.0, 0.5], lbg=0.0, ubg=0.0)
    opts = dict(max_iterations=40, tol=1e-10, step_tol=1e-10)
    full = RTISolver(nlp, proximal_weight=0.0, **opts)
    full(**args)
    assert not full.stats()["success"]
    assert full.stats()["return_status"].startswith("constraint violation")
    assert full.stats()["proximal_retries"] == 0
    damped = RTISolver(nlp, **opts)
    assert damped.proximal_weight == 10.0 and damped.max_iterations == 40
    sol = damped(**args)
    st = damped.stats()
    assert st["success"] and st["proximal_retries"] == 1
    assert st["constraint_violation"] < 1e-9
    ipopt = ca.nlpsol("ip", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0})
    np.testing.assert_allclose(sol["x"], np.array(ipopt(**args)["x"]).ravel(), atol=1e-6)


def test_a_retry_makes_the_next_calls_start_damped_until_reset():
    """After a call with a damped retry, the next ``damped_calls`` calls start with the
    proximal term; such a call converges from the cycling start without a retry, and
    ``reset`` (a new closed loop) forgets the memory."""
    nlp = _cycling_problem()
    args = dict(x0=[1.0, 0.5], lbg=0.0, ubg=0.0)
    rti = RTISolver(nlp, max_iterations=40, tol=1e-10, step_tol=1e-10, damped_calls=2)
    rti(**args)
    assert rti.stats()["proximal_retries"] == 1 and not rti.stats()["damped_start"]
    for _ in range(2):
        rti(**args)
        st = rti.stats()
        assert st["damped_start"] and st["proximal_retries"] == 0
        assert st["success"] and st["constraint_violation"] < 1e-9
    rti(**args)  # the memory is spent: undamped, retried again
    assert not rti.stats()["damped_start"] and rti.stats()["proximal_retries"] == 1
    rti.reset()
    rti(**args)
    assert not rti.stats()["damped_start"]
    never = RTISolver(nlp, max_iterations=40, tol=1e-10, step_tol=1e-10, damped_calls=0)
    for _ in range(2):
        never(**args)
        assert not never.stats()["damped_start"] and never.stats()["proximal_retries"] == 1


def test_a_cold_first_call_solves_its_first_qp_with_the_backup():
    """Without multipliers to start from, the first QP goes to the backup (PIQP), the
    next ones to qrqp warm-started from it; the solution is IPOPT's either way."""
    _, nlp, lay, args = _problem(nonlinear=True)
    rti = RTISolver(nlp, lay, max_iterations=20, tol=1e-10, step_tol=1e-10)
    sol = rti(**args)
    st = rti.stats()
    assert st["cold_start_on_backup"] and st["success"]
    np.testing.assert_allclose(sol["x"], _oracle(nlp, args)["x"], atol=1e-5)
    rti(**args, lam_x0=sol["lam_x"], lam_g0=sol["lam_g"])
    assert not rti.stats()["cold_start_on_backup"]
    alone = RTISolver(nlp, lay, backup_qp=None)
    alone(**args)
    assert not alone.stats()["cold_start_on_backup"]


def test_mpc_reset_resets_the_rti_damping_memory():
    """A new closed loop (``MPC.reset``) starts undamped whatever the last one did, so
    that a realization's result does not depend on the loops run before it."""
    mpc = MPC(_ocp(nonlinear=True), 0.1, np.array([-1.0, 0.0]), np.array([0.0]), solver="rti")
    rti = mpc._solver.primary
    rti._damped_calls_left = 5  # as after a retry
    mpc.reset()
    assert rti._damped_calls_left == 0
    mpc.make_step(np.array([2.0, -0.5]), np.array([1.0]))
    assert not rti.stats()["damped_start"]


def test_qrqp_backed_by_a_plugin_is_capped_and_the_cap_can_be_overridden():
    """qrqp's iteration limit drops to QRQP_BACKED_MAX_ITER when a backup re-solves its
    failures; a caller's max_iter wins; alone, qrqp keeps its own limit."""
    from bayesmpc.control.rti import QRQP_BACKED_MAX_ITER

    _, nlp, lay, args = _problem(nonlinear=False)
    assert RTISolver(nlp, lay).qp_options["max_iter"] == QRQP_BACKED_MAX_ITER
    assert "max_iter" not in RTISolver(nlp, lay, backup_qp=None).qp_options
    one = RTISolver(nlp, lay, qp_options={"max_iter": 1})
    assert one.qp_options["max_iter"] == 1
    zeros = dict(lam_x0=np.zeros(lay.n_w), lam_g0=np.zeros(lay.n_g))  # not cold: qrqp first
    sol = one(**args, **zeros)  # one active-set iteration is too few: PIQP re-solves
    assert one.stats()["success"] and one.stats()["backup_qp_solves"] >= 1
    np.testing.assert_allclose(sol["x"], _oracle(nlp, args)["x"], atol=1e-6)


def test_solver_settings_validate_the_solver():
    from bayesmpc import SolverSettings

    assert SolverSettings(name="rti-osqp").name == "rti-osqp"
    with pytest.raises(ValueError, match="unknown solver name 'fast'"):
        SolverSettings(name="fast")


@pytest.mark.parametrize("qp", ("hpipm", "osqp"))
def test_an_unsolved_qp_is_reported_as_a_failure(qp):
    """The KKT test catches a QP stopped early, whatever the plugin says."""
    _, nlp, lay, args = _problem(nonlinear=False)
    opts = {"hpipm": {"hpipm": {"iter_max": 1}}, "osqp": {"osqp": {"max_iter": 2, "polish": False}}}
    rti = RTISolver(nlp, lay, qp_solver=qp, qp_options=opts[qp], backup_qp=None)
    rti(**args)
    st = rti.stats()
    assert not st["success"]
    assert "QP not solved" in st["return_status"]
    assert st["backup_qp_solves"] == 0
    # the default backup (PIQP) re-solves the same QPs: the call succeeds, as IPOPT does
    backed = RTISolver(nlp, lay, qp_solver=qp, qp_options=opts[qp])
    assert backed.backup_qp == "piqp"
    sol = backed(**args)
    st = backed.stats()
    assert st["success"] and st["backup_qp_solves"] >= 1
    np.testing.assert_allclose(sol["x"], _oracle(nlp, args)["x"], atol=1e-6)


def test_active_set_warm_start_drops_interior_point_residue():
    """Multipliers below ACTIVE_MULTIPLIER (relative to the largest, absolute below 1)
    reach an active-set plugin as 0; the others unchanged."""
    from bayesmpc.control.rti import ACTIVE_MULTIPLIER, _active_part

    lam = ca.MX.sym("lam", 4)
    fn = ca.Function("f", [lam], [_active_part(lam)])
    big = np.array([3e-6, -250.0, 1e-4, -2e-4])  # threshold 250e-6
    np.testing.assert_array_equal(np.array(fn(big)).ravel(), [0.0, -250.0, 0.0, 0.0])
    small = np.array([0.5 * ACTIVE_MULTIPLIER, -0.3, 2 * ACTIVE_MULTIPLIER, 0.0])
    np.testing.assert_array_equal(
        np.array(fn(small)).ravel(), [0.0, -0.3, 2 * ACTIVE_MULTIPLIER, 0.0]
    )
