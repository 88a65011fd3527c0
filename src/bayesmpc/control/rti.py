"""Real-time iteration (RTI): one (or a few) Gauss–Newton SQP steps per MPC step.

:class:`RTISolver` is a drop-in for the CasADi ``nlpsol`` function that
:class:`~bayesmpc.control.mpc.MPC` re-solves every step: it is built once from the NLP
``{'x','p','f','g'}`` of :func:`~bayesmpc.control.ocp.transcribe` and called as
``solver(x0=, p=, lbx=, ubx=, lbg=, ubg=, lam_x0=, lam_g0=)``; it returns ``x``,
``lam_x``, ``lam_g`` (NumPy vectors: a DM costs ~50 µs to build at this size, more
than the QP's linear algebra) and ``f`` and reports ``stats()``.

Each SQP iteration solves, from the warm start ``w̄``, the quadratic program

    min_Δ  ½ Δᵀ H Δ + ∇f(w̄)ᵀ Δ
    s.t.   lbg − g(w̄) ≤ ∇g(w̄) Δ ≤ ubg − g(w̄),   lbx − w̄ ≤ Δ ≤ ubx − w̄

with the Gauss–Newton Hessian ``H = ∇²f`` (no constraint curvature; a full step that
makes the constraint violation worse is redone with a proximal term ``ρ I`` added to
``H``, and the next calls start with it, see ``proximal_weight`` and
``damped_calls``). The tracking cost of :class:`~bayesmpc.control.ocp.TrackingOCP` is
quadratic, so ``H`` is constant and positive semi-definite: it is evaluated once,
never convexified. The QP goes to a
solver that CasADi ships (``ca.conic``): HPIPM (Riccati-based interior point on the
stage-wise structure), or a general sparse/dense solver (qrqp, OSQP, DAQP, PIQP,
qpOASES, ProxQP, HiGHS).

HPIPM needs an OCP-structured QP: variables ``[x_0 u_0 x_1 u_1 … x_N]``, constraints
``[gap_0 con_0 gap_1 con_1 … con_N]`` and a Hessian that is block diagonal by stage.
:func:`~bayesmpc.control.qp_space.stage_structure` derives that from the transcription's
:class:`Layout`: slacks of stage k < N are controls of stage k; the terminal slack
becomes a terminal state fed by an extra control of stage N−1; Hessian couplings between consecutive stages
(the input-rate penalty ‖u_k − u_{k−1}‖²) are moved onto copies of the earlier stage's
variables carried as states (``ū_k = u_{k−1}``). The QP is equivalent to the one above,
and its multipliers of the original constraints are those of the NLP.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from bayesmpc.control.qp_space import qp_space

QP_SOLVERS = ("hpipm", "qrqp", "osqp", "daqp", "piqp", "qpoases", "proxqp", "highs")
"""QP plugins the real-time iteration can use (all shipped with CasADi)."""

DEFAULT_QP_SOLVER = "qrqp"
"""The real-time iteration's default QP plugin: qrqp (CasADi's active-set QP), warm-started
from the last plan's active set, backed by :data:`DEFAULT_BACKUP_QP`. On the case study's
QPs (131 variables) it takes about 0.2 ms where PIQP takes about 0.9 ms; alone it fails
on a few QPs per loop, which the backup re-solves (README, ``rti_runs.json``)."""

QRQP_BACKED_MAX_ITER = 12
"""qrqp's active-set iteration limit when a backup plugin re-solves its failures (its own
default is 1000). An iteration costs about 0.05 ms on the case study's QPs, and a few
warm-started QPs need hundreds, so a QP that needs more than the cap is cheaper to hand
to the backup; the cap bounds the time of a QP, which the step's worst case depends on.
On the RTI iterations of 5 loops per controller, replayed with each cap
(``benchmarks/results/qrqp_cap.json``), 12 against 25 cuts the p99 of an iteration by
0.4–0.5 ms and its maximum by 0.55–0.6 ms, at a mean within 1 %. A ``max_iter`` in
``qp_options`` overrides it."""

DEFAULT_BACKUP_QP = "piqp"
"""The backup QP plugin of the RTI (``backup_qp="auto"``): PIQP, a sparse proximal
interior point, the most reliable plugin on the case study (``rti.json``)."""

_QUIET: dict[str, dict[str, Any]] = {
    # HPIPM's CasADi interface turns infinite bounds into finite ones (``inf``); 1e8
    # stalls its interior point, 1e3 is no restriction in the NLP's scaled units
    "hpipm": {
        "inf": 1e3,
        "hpipm": {
            "mode": "robust",
            "iter_max": 50,
            "res_g_max": 1e-8,
            "res_b_max": 1e-8,
            "res_d_max": 1e-8,
            "res_m_max": 1e-8,
        },
    },
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "osqp": {
        "osqp": {
            "verbose": False,
            "eps_abs": 1e-7,
            "eps_rel": 1e-7,
            "max_iter": 10000,
            "polish": True,
        },
        "warm_start_primal": True,
        "warm_start_dual": True,
    },
    "daqp": {},
    "piqp": {"piqp": {"verbose": False}},
    "qpoases": {"printLevel": "none", "sparse": False},
    "proxqp": {"proxqp": {"eps_abs": 1e-8}},
    "highs": {"highs": {"output_flag": False}},
}


_BOUND_LIMIT: dict[str, float] = {"piqp": 1e3, "daqp": 1e3}
"""Plugins whose QP gets finite bounds: PIQP prints a warning per call for a constraint
with both bounds infinite (the band before it starts). HPIPM gets the same through
its own ``inf`` option."""


ACTIVE_SET_SOLVERS = ("qrqp", "qpoases", "daqp")
"""QP plugins that read the warm-start multipliers as a guess of the active set."""

ACTIVE_MULTIPLIER = 1e-6
"""Warm-start multipliers below this (relative to the largest, or absolute below 1) are
set to 0 for an active-set plugin: an interior-point solution (the backup's, or the
caller's from IPOPT) has every multiplier nonzero, which an active-set plugin reads as
every constraint active (qrqp then took ~80 ms per QP instead of ~0.2 ms)."""


def _active_part(lam: ca.MX) -> ca.MX:
    """``lam`` with its entries below :data:`ACTIVE_MULTIPLIER` (relative) set to 0."""
    small = ca.fabs(lam) <= ACTIVE_MULTIPLIER * ca.fmax(1.0, ca.mmax(ca.fabs(lam)))
    return ca.if_else(small, 0.0, lam)


def _conic(
    name: str,
    plugin: str,
    sparsity: dict[str, ca.Sparsity],
    options: dict[str, Any] | None,
    structure: dict[str, Any],
) -> ca.Function:
    """CasADi QP solver ``plugin`` with bayesmpc's quiet defaults, ``options`` merged in
    (nested dicts key by key) and HPIPM's ``structure`` (stage dimensions)."""
    opts: dict[str, Any] = {"print_time": False, "error_on_fail": False}
    quiet = _QUIET.get(plugin, {})
    opts.update({k: (dict(v) if isinstance(v, dict) else v) for k, v in quiet.items()})
    for k, v in (options or {}).items():
        if isinstance(v, dict) and isinstance(opts.get(k), dict):
            opts[k] = {**opts[k], **v}
        else:
            opts[k] = v
    opts.update(structure)
    try:
        return ca.conic(name, plugin, sparsity, opts)
    except RuntimeError as exc:
        raise ValueError(f"QP solver {plugin!r} rejected the problem: {exc}") from exc


def _qp_kkt_residual(sparsity: dict[str, ca.Sparsity]) -> ca.Function:
    """The QP's own optimality residual, the RTI's plugin-independent success test:
    ``(Δ, λ_x, λ_a, g, A, H, lba, uba, lbx, ubx) -> max`` of the scaled stationarity,
    primal infeasibility and complementarity of ``(Δ, λ)`` for the QP
    ``min ½ Δᵀ H Δ + gᵀ Δ`` s.t. ``lba ≤ A Δ ≤ uba``, ``lbx ≤ Δ ≤ ubx``."""
    n_a, n_v = sparsity["a"].shape
    dv, lx, la = ca.SX.sym("dv", n_v), ca.SX.sym("lx", n_v), ca.SX.sym("la", n_a)
    gr, Jm = ca.SX.sym("grad", n_v), ca.SX.sym("J", sparsity["a"])
    Hm = ca.SX.sym("H", sparsity["h"])
    bl, bu = ca.SX.sym("lba", n_a), ca.SX.sym("uba", n_a)
    xl, xu = ca.SX.sym("lbd", n_v), ca.SX.sym("ubd", n_v)
    Jdv = Jm @ dv
    stat = ca.mmax(ca.fabs(Hm @ dv + gr + Jm.T @ la + lx)) / (1 + ca.mmax(ca.fabs(gr)))
    prim = ca.mmax(ca.vertcat(ca.fmax(bl - Jdv, Jdv - bu), ca.fmax(xl - dv, dv - xu), 0))
    big = 1e8  # inactive infinite bounds: a multiplier there is an error, not NaN

    def comp(lam, r, lo, hi):
        return ca.fmax(
            ca.fmax(lam, 0) * ca.fmin(hi - r, big), -ca.fmin(lam, 0) * ca.fmin(r - lo, big)
        )

    cmp = ca.mmax(ca.vertcat(comp(la, Jdv, bl, bu), comp(lx, dv, xl, xu), 0))
    cmp = cmp / (1 + ca.mmax(ca.fabs(ca.vertcat(la, lx, 0))))
    return ca.Function(
        "qp_kkt",
        [dv, lx, la, gr, Jm, Hm, bl, bu, xl, xu],
        [ca.fmax(ca.fmax(stat, prim), cmp)],
    ).expand()


class RTISolver:
    """Gauss–Newton SQP, one (or a few) iterations per call (see the module doc).

    Parameters
    ----------
    nlp:
        ``{'x', 'p', 'f', 'g'}`` in SX (from :func:`~bayesmpc.control.ocp.transcribe`).
    layout:
        The transcription's layout; needed by HPIPM (stage structure), optional otherwise.
    qp_solver:
        One of :data:`QP_SOLVERS`.
    iterations:
        SQP iterations always done per call (1 = real-time iteration).
    max_iterations:
        More iterations, up to this many, are done while the constraint violation of
        the iterate (max over ``g`` and ``x`` bounds, in the NLP's scaled units)
        exceeds ``tol`` (strongly nonlinear transients); ``= iterations`` for a fixed
        count.
    tol, step_tol:
        No further iteration is done once the constraint violation is below ``tol``
        and the last step (max norm, scaled units) below ``step_tol``.
    max_violation:
        A step whose final constraint violation exceeds this is reported as
        unsuccessful (the caller falls back).
    qp_tol:
        A QP solution counts as solved if its own KKT residual (stationarity relative
        to the gradient, primal infeasibility, complementarity, on the QP scaled to a
        unit Hessian) is below this; checked in the same compiled call, for every QP
        plugin alike (their status flags are not reachable from a compiled call).
    bound_limit:
        Clip the QP's bounds (in the NLP's scaled units) to ±this, for plugins that
        handle infinite bounds badly (``"auto"``: :data:`_BOUND_LIMIT`; ``None``: never).
    qp_options:
        Extra options of the QP plugin (merged into bayesmpc's quiet defaults).
    jit:
        Compile the QP-data and evaluation functions with the C compiler.
    proximal_weight:
        ρ of the damped retry (``0`` never retries): a full step that increases the
        constraint violation above ``tol``, from the second iteration of a call on, is
        discarded and
        redone with the proximal term ``½ ρ ‖Δ‖²`` added to the QP (in the units of
        the QP scaled to a unit Hessian), which shortens it; the call's remaining
        iterations keep it. Without it the Gauss–Newton iterates can cycle between two
        plans (the Hessian omits the constraints' curvature) until the call falls back.
    damped_calls:
        After a call that needed a damped retry, this many following calls start with
        the proximal term on (``0``: never): the plans of a hard transient (soft
        constraints active, strongly nonlinear) stay hard for several steps, and each
        would otherwise spend its first iterations cycling before the retry. Kept short:
        damped plans are less converged (``docs/architecture.md``, "Damping memory").
    backup_qp:
        A second QP plugin (not ``hpipm``) that re-solves a QP whose solution fails the
        KKT test before the call gives up: a fast active-set plugin (qrqp) backed by a
        robust interior point (PIQP) costs one extra QP where a failure would cost an
        IPOPT solve. ``"auto"``: :data:`DEFAULT_BACKUP_QP` (none if it is ``qp_solver``);
        ``None``: no backup.
    """

    def __init__(
        self,
        nlp: dict,
        layout=None,
        *,
        qp_solver: str = DEFAULT_QP_SOLVER,
        iterations: int = 1,
        max_iterations: int = 6,
        tol: float = 1e-3,
        max_violation: float = 1e-2,
        qp_tol: float = 1e-6,
        step_tol: float = 0.3,
        bound_limit: float | str | None = "auto",
        qp_options: dict[str, Any] | None = None,
        jit: bool = False,
        name: str = "rti",
        proximal_weight: float = 10.0,
        damped_calls: int = 3,
        backup_qp: str | None = "auto",
    ) -> None:
        if qp_solver not in QP_SOLVERS:
            raise ValueError(
                f"unknown QP solver {qp_solver!r}; expected one of {', '.join(QP_SOLVERS)}"
            )
        for label, value, low in (
            ("iterations", iterations, 1),
            ("max_iterations", max_iterations, 1),
            ("damped_calls", damped_calls, 0),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{label} must be an integer >= {low}, got {value!r}")
        max_iterations = max(max_iterations, iterations)
        positive = (("tol", tol), ("max_violation", max_violation), ("qp_tol", qp_tol))
        for label, value in (*positive, ("step_tol", step_tol)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"{label} must be > 0, got {value!r}")
        if not (isinstance(proximal_weight, (int, float)) and 0 <= proximal_weight < np.inf):
            raise ValueError(
                f"proximal_weight must be a finite number >= 0, got {proximal_weight!r}"
            )
        if backup_qp == "auto":
            backup_qp = DEFAULT_BACKUP_QP
        if backup_qp is not None and (backup_qp not in QP_SOLVERS or backup_qp == "hpipm"):
            others = ", ".join(q for q in QP_SOLVERS if q != "hpipm")
            raise ValueError(f"unknown backup QP solver {backup_qp!r}; expected one of {others}")
        if backup_qp == qp_solver:
            backup_qp = None
        if qp_solver == "hpipm" and layout is None:
            raise ValueError("the hpipm QP solver needs the OCP layout (stage structure)")
        w, p, g = nlp["x"], nlp["p"], nlp["g"]
        if not isinstance(w, ca.SX):
            raise TypeError("RTISolver needs an SX NLP (as built by transcribe)")
        self.qp_solver, self.iterations = qp_solver, iterations
        self.max_iterations = max_iterations
        self.tol, self.max_violation = float(tol), float(max_violation)
        self.qp_tol, self.step_tol = float(qp_tol), float(step_tol)
        self.proximal_weight = float(proximal_weight)
        self.damped_calls = damped_calls
        self._damped_calls_left = 0  # calls that still start damped
        if bound_limit == "auto":
            limits = [_BOUND_LIMIT[q] for q in (qp_solver, backup_qp) if q in _BOUND_LIMIT]
            bound_limit = min(limits) if limits else None
        self.bound_limit = bound_limit
        self.backup_qp = backup_qp
        self.n_w, self.n_g, self.n_p = w.numel(), g.numel(), p.numel()
        from bayesmpc.control.compile import maybe_jit

        space = qp_space(nlp, layout, structured=qp_solver == "hpipm")
        self.structure, self.hessian_constant = space.structure, space.hessian_constant
        self._identity = space.identity  # QP and NLP orders agree: slices, no index arrays
        self._pos_w, self._src, self._g_pos_g = space.pos_w, space.src, space.g_pos_g
        self._is_copy = space.is_copy
        self._has_copies = bool(np.any(space.is_copy))
        V, P, n_v, n_a = space.V, space.P, space.n_v, space.n_a
        # the Hessian's pattern includes the diagonal for the proximal term ρ I
        self._qp_sp = {"h": space.H.sparsity() + ca.Sparsity.diag(n_v), "a": space.J.sparsity()}
        st = space.structure
        structure_opts = {"N": st.N, "nx": st.nx, "nu": st.nu, "ng": st.ng} if st else {}
        if qp_solver == "qrqp" and backup_qp is not None:
            qp_options = {"max_iter": QRQP_BACKED_MAX_ITER, **(qp_options or {})}
        self.qp_options = dict(qp_options or {})  # the caller's, with the defaults above
        self._qp = _conic(f"{name}_qp", qp_solver, self._qp_sp, qp_options, structure_opts)
        self._qp_backup = (
            None
            if backup_qp is None
            else _conic(f"{name}_qp_backup", backup_qp, self._qp_sp, None, {})
        )
        if self.hessian_constant:
            H0 = ca.DM(ca.Function("H", [V, P], [space.H])(0, 0))
            # the QP's objective is scaled to a unit Hessian, so that the QP solvers'
            # absolute tolerances mean the same whatever the cost's units
            hmax = float(np.max(np.abs(H0.nonzeros()), initial=0.0))
            self.objective_scale = 1.0 / hmax if hmax > 0 else 1.0
            self._H = H0 * self.objective_scale
        else:
            self.objective_scale = 1.0
            self._H = None
        # one call gives the QP at v̄ (bounds shifted by v̄, scaled gradient, Jacobian),
        # the objective and the constraint violation of v̄ itself
        LBA, UBA = ca.SX.sym("lbg", n_a), ca.SX.sym("ubg", n_a)
        LBV, UBV = ca.SX.sym("lbx", n_v), ca.SX.sym("ubx", n_v)
        lba, uba, lbd, ubd = LBA - space.g, UBA - space.g, LBV - V, UBV - V
        viol = ca.mmax(ca.vertcat(ca.fmax(lba, -uba), ca.fmax(lbd, -ubd), 0))
        if self.bound_limit is not None:  # infinite bounds made finite for this plugin
            lim = self.bound_limit
            lba, uba, lbd, ubd = (ca.fmin(ca.fmax(b, -lim), lim) for b in (lba, uba, lbd, ubd))
        outs = [lba, uba, lbd, ubd, space.grad * self.objective_scale, space.J, viol, space.f]
        if self._H is None:
            outs.append(space.H)
        inner = ca.Function("qp_data", [V, P, LBA, UBA, LBV, UBV], outs)
        # The numeric inputs of a call are packed into one vector C = [v̄, p, lbg, ubg,
        # lbx, ubx] (QP order); the iterate is v = v̄ + D, D the sum of the QP steps.
        sizes = [n_v, self.n_p, n_a, n_a, n_v, n_v]
        self._offsets = np.cumsum([0, *sizes])
        C, D = ca.SX.sym("C", int(self._offsets[-1])), ca.SX.sym("D", n_v)
        parts = [C[int(o) : int(o) + n] for o, n in zip(self._offsets[:-1], sizes, strict=True)]
        parts[0] = parts[0] + D
        self._qp_data = maybe_jit(
            ca.Function(f"{name}_qp_data", [C, D], inner(*parts)).expand(), jit
        )
        # the new iterate needs only its violation and objective: no Jacobian
        merit = ca.Function("merit", [V, P, LBA, UBA, LBV, UBV], [viol, space.f])
        self._merit = maybe_jit(ca.Function(f"{name}_merit", [C, D], merit(*parts)).expand(), jit)
        kkt = _qp_kkt_residual(self._qp_sp)
        # One RTI iteration as one function: QP data at v̄ + D, the QP, its residual,
        # and the violation and objective of the new iterate (from the merit function,
        # without the Jacobian; a buffer call: no NumPy/DM conversion per call)
        Cm, Dm = ca.MX.sym("C", C.numel()), ca.MX.sym("D", n_v)
        LX, LA = ca.MX.sym("lam_x", n_v), ca.MX.sym("lam_a", n_a)
        RHO = ca.MX.sym("rho")
        d = self._qp_data(Cm, Dm)
        Hq = (ca.MX(self._H) if self._H is not None else d[8]) + RHO * ca.MX.eye(n_v)
        Hq = ca.project(Hq, self._qp_sp["h"])

        def iteration(qp: ca.Function, plugin: str, label: str) -> ca.Function:
            lam_x0, lam_a0 = LX, LA
            if plugin in ACTIVE_SET_SOLVERS:  # warm start: the active set, not IP residue
                lam_x0, lam_a0 = _active_part(LX), _active_part(LA)
            sol = qp(
                h=Hq,
                g=d[4],
                a=d[5],
                lba=d[0],
                uba=d[1],
                lbx=d[2],
                ubx=d[3],
                lam_x0=lam_x0,
                lam_a0=lam_a0,
            )
            res = kkt(sol["x"], sol["lam_x"], sol["lam_a"], d[4], d[5], Hq, *d[:4])
            D1 = Dm + sol["x"]
            viol1, f1 = self._merit(Cm, D1)
            return ca.Function(
                label,
                [Cm, Dm, LX, LA, RHO],
                [D1, sol["lam_x"], sol["lam_a"], viol1, f1, res],
            )

        self._in = [np.zeros(C.numel()), np.zeros(n_v), np.zeros(n_v), np.zeros(n_a), np.zeros(1)]
        self._out = [np.zeros(n_v), np.zeros(n_v), np.zeros(n_a), *(np.zeros(1) for _ in range(3))]
        self._step = iteration(self._qp, qp_solver, f"{name}_step")
        self._buf, self._eval = self._bind(self._step)
        self._step_backup = self._buf_backup = self._eval_backup = None
        if self._qp_backup is not None:
            self._step_backup = iteration(self._qp_backup, backup_qp, f"{name}_step_backup")
            self._buf_backup, self._eval_backup = self._bind(self._step_backup)
        self._n_v, self._n_a = n_v, n_a
        self._stats: dict[str, Any] = {}

    def _bind(self, fn: ca.Function) -> tuple[Any, Any]:
        """``fn``'s buffer on the shared input and output arrays, and its evaluation."""
        buf, evaluate = fn.buffer()
        for i, arr in enumerate(self._in):
            buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self._out):
            buf.set_res(i, memoryview(arr))
        return buf, evaluate

    # -- solving ----------------------------------------------------------------------
    def __call__(
        self,
        x0: Any = None,
        p: Any = None,
        lbx: Any = None,
        ubx: Any = None,
        lbg: Any = None,
        ubg: Any = None,
        lam_x0: Any = None,
        lam_g0: Any = None,
    ) -> dict[str, Any]:
        tic = time.perf_counter()
        o, n_w = self._offsets, self.n_w
        C, D, LX, LA, RHO = self._in
        damped_start = self._damped_calls_left > 0 and self.proximal_weight > 0
        RHO[0] = self.proximal_weight if damped_start else 0.0
        self._damped_calls_left = max(0, self._damped_calls_left - 1)
        C[o[0] : o[1]] = 0.0 if x0 is None else self._to_v(np.asarray(x0, float).ravel())
        C[o[1] : o[2]] = 0.0 if p is None else np.asarray(p, float).ravel()
        self._to_a(C[o[2] : o[3]], -np.inf if lbg is None else np.asarray(lbg, float).ravel())
        self._to_a(C[o[3] : o[4]], np.inf if ubg is None else np.asarray(ubg, float).ravel())
        for k, bound, default in ((4, lbx, -np.inf), (5, ubx, np.inf)):
            if bound is None:
                C[o[k] : o[k + 1]] = default
                continue
            b = np.ravel(bound)
            C[o[k] : o[k + 1]] = self._to_v(np.broadcast_to(b, (n_w,)) if b.size != n_w else b)
            if self._has_copies:  # the copies are free (tied by their equality rows)
                C[o[k] : o[k + 1]][self._is_copy] = default
        D[:] = 0.0
        scale = self.objective_scale
        LX[:] = 0.0 if lam_x0 is None else self._to_v(np.asarray(lam_x0, float).ravel() * scale)
        if self._has_copies:  # the copies' bound multipliers start at 0
            LX[self._is_copy] = 0.0
        self._to_a(LA, 0.0 if lam_g0 is None else np.asarray(lam_g0, float).ravel() * scale)
        D1, lx, la, viol1, f1, _ = self._out  # the KKT residual: _iteration
        success, status, n_iter, viol, worst = True, "", 0, np.inf, 0.0
        retries = backups = 0
        # without multipliers to start from (a loop's first call), the first QP goes to
        # the backup: an interior point needs no active set, which an active-set
        # plugin would otherwise build up from nothing (4 ms against 1 on the case study)
        cold = lam_x0 is None and lam_g0 is None and self._eval_backup is not None
        evaluate = self._eval_backup if cold else self._eval
        while n_iter < self.max_iterations:
            kkt, step, backed_up = self._iteration(evaluate)
            evaluate = self._eval
            n_iter += 1
            backups += backed_up
            worst = max(worst, kkt)
            if not self._qp_solved(kkt, step):
                success = False
                status = f"QP not solved (KKT residual {kkt:.3g})"
                break
            worse = viol1[0] > max(viol, self.tol)  # above tol and above the last iterate's
            if n_iter > 1 and worse and RHO[0] == 0.0 and self.proximal_weight > 0:
                RHO[0] = self.proximal_weight  # the full step made it worse: retry, damped
                retries += 1
                self._damped_calls_left = self.damped_calls
                continue
            D[:], LX[:], LA[:] = D1, lx, la
            viol = float(viol1[0])
            if n_iter >= self.iterations and viol <= self.tol and step <= self.step_tol:
                break
        v = C[o[0] : o[1]] + D
        w = v if self._identity else v[self._pos_w]
        f = float(f1[0])
        finite = bool(np.isfinite(v).all() and math.isfinite(f) and math.isfinite(viol))
        ok = success and finite and viol <= self.max_violation
        if success:
            status = (
                "solved"
                if ok
                else ("non-finite iterate" if not finite else f"constraint violation {viol:.3g}")
            )
        self._stats = {
            "success": ok,
            "iter_count": n_iter,
            "return_status": status,
            "constraint_violation": viol,
            "qp_kkt_residual": worst,
            "proximal_retries": retries,
            "damped_start": damped_start,
            "backup_qp_solves": backups,
            "cold_start_on_backup": cold,
            "t_wall_total": time.perf_counter() - tic,
        }
        if self._identity:
            return {"x": w, "f": f, "lam_x": LX / scale, "lam_g": LA / scale}
        return {
            "x": w,
            "f": f,
            "lam_x": LX[self._pos_w] / scale,
            "lam_g": LA[self._g_pos_g] / scale,
        }

    def reset(self) -> None:
        """Forget the damping memory (``damped_calls``): the next call starts undamped,
        as the first call of a new closed loop should."""
        self._damped_calls_left = 0

    def _iteration(self, evaluate: Any) -> tuple[float, float, bool]:
        """One compiled iteration on the bound inputs (``evaluate``: the primary's or the
        backup's); a QP that fails the KKT test is re-solved by the backup plugin.
        Returns the QP's KKT residual, its step length and whether the backup ran."""
        evaluate()
        res, D1, D = self._out[5], self._out[0], self._in[1]
        kkt, step = float(res[0]), self._step_length(D1, D)
        if self._eval_backup is None or self._qp_solved(kkt, step):
            return kkt, step, False
        self._eval_backup()  # the same QP, by the backup plugin
        return float(res[0]), self._step_length(D1, D), True

    @staticmethod
    def _step_length(D1: np.ndarray, D: np.ndarray) -> float:
        """Max norm of the QP's step (NaN or inf if the step is not finite)."""
        return float(np.abs(D1 - D).max()) if D.size else 0.0

    def _qp_solved(self, kkt: float, step: float) -> bool:
        """Whether a QP's solution passes the KKT test and its step (length) is finite."""
        return math.isfinite(kkt) and kkt <= self.qp_tol and math.isfinite(step)

    def _to_v(self, w: np.ndarray) -> np.ndarray:
        """A vector of the NLP's variables in the QP's order (a copy takes its original's
        value)."""
        return w if self._identity else w[self._src]

    def _to_a(self, out: np.ndarray, g: np.ndarray | float) -> None:
        """Write a vector (or scalar) of the NLP's constraints into ``out``, in the QP's
        row order; the rows tying copies get 0 (equalities)."""
        if self._identity:
            out[:] = g
        else:
            out[:] = 0.0
            out[self._g_pos_g] = g

    def stats(self) -> dict[str, Any]:
        """What happened in the last call: success, iter_count, return_status, …"""
        return dict(self._stats)
