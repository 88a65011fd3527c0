"""The NLP solvers bayesmpc can use, all shipped with CasADi, and their tuned options."""

from __future__ import annotations

from typing import Any

import casadi as ca

from bayesmpc.control.rti import DEFAULT_QP_SOLVER, QP_SOLVERS, RTISolver

SOLVERS = ("ipopt", "rti", *(f"rti-{q}" for q in QP_SOLVERS))
"""Solvers offered. ``ipopt``: the NLP solved to convergence (interior point, warm-started
primal and dual variables). ``rti``: the real-time iteration of
``bayesmpc.control.rti`` (one Gauss–Newton SQP step per call) with its default QP
solver (qrqp, each QP it fails re-solved by PIQP), ``rti-<qp>`` with QP solver ``<qp>``
(backed by PIQP too, unless it is PIQP); a failed or poor RTI step is re-solved by
IPOPT (built on first need; ``FallbackSolver`` of this module). fatrop (structure
detection) raised inside the solver on this transcription, and CasADi's sqpmethod with
qrqp or OSQP did not converge within 100 iterations, so they are not offered.

Example
-------
>>> from bayesmpc import SOLVERS, SolverSettings
>>> SOLVERS[:3]
('ipopt', 'rti', 'rti-hpipm')
>>> SolverSettings(name="rti-piqp").name in SOLVERS
True
"""

RTI_OPTIONS = (
    "iterations",
    "max_iterations",
    "tol",
    "max_violation",
    "qp_tol",
    "step_tol",
    "bound_limit",
    "qp_options",
    "proximal_weight",
    "damped_calls",
    "backup_qp",
)
"""Options of the ``rti`` solvers (see :class:`~bayesmpc.control.rti.RTISolver`)."""


HESSIANS = ("exact", "limited-memory")


def check_solver(name: str) -> str:
    """``name`` if it is one of :data:`SOLVERS`, else a ValueError listing them."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; expected one of {', '.join(SOLVERS)}")
    return name


def solver_options(
    name: str, max_iter: int = 100, tol: float = 1e-6, hessian: str = "exact"
) -> tuple[str, dict[str, Any]]:
    """CasADi plugin name and quiet, tuned options for the NLP solver ``name`` (IPOPT)."""
    check_solver(name)
    if name != "ipopt":
        raise ValueError(f"solver {name!r} is not a CasADi nlpsol plugin; use build_solver")
    common: dict[str, Any] = {"print_time": False, "error_on_fail": False}
    if name == "ipopt":
        return "ipopt", {
            **common,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": max_iter,
                "tol": tol,
                "acceptable_tol": 1e-4,
                "acceptable_iter": 5,
                "mu_strategy": "adaptive",
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "mu_init": 1e-3,
                "hessian_approximation": hessian,
            },
        }
    raise AssertionError("unreachable")  # pragma: no cover


class FallbackSolver:
    """A primary solver (the RTI) and IPOPT, built on first need, for its failed steps.

    Called and queried like a CasADi ``nlpsol`` function. A step on which the primary
    reports no success (QP failure, non-finite iterate or a constraint violation above
    its tolerance) is re-solved by IPOPT from the same warm start and bounds;
    ``stats()['fallback']`` says which solver produced the returned solution and
    ``stats()['primary_status']`` why the primary was not used.
    """

    def __init__(self, primary: Any, make_fallback: Any) -> None:
        self.primary = primary
        self._make_fallback = make_fallback
        self._fallback: Any = None
        self._stats: dict[str, Any] = {}

    @property
    def fallback_built(self) -> bool:
        """Whether IPOPT has been built (it is, on the first failed primary step)."""
        return self._fallback is not None

    def reset(self) -> None:
        """Forget what the primary carries from call to call (see ``RTISolver.reset``)."""
        self.primary.reset()

    def __call__(self, **args: Any) -> dict[str, Any]:
        sol = self.primary(**args)
        st = self.primary.stats()
        if st.get("success", False):
            self._stats = {**st, "fallback": False, "primary_status": st.get("return_status")}
            return sol
        if self._fallback is None:
            self._fallback = self._make_fallback()
        sol = self._fallback(**args)
        fst = self._fallback.stats()
        self._stats = {
            "success": bool(fst.get("success", False)),
            "iter_count": int(st.get("iter_count", 0)) + int(fst.get("iter_count", 0)),
            "return_status": str(fst.get("return_status", "")),
            "fallback": True,
            "primary_status": str(st.get("return_status", "")),
        }
        return sol

    def stats(self) -> dict[str, Any]:
        """The last call's statistics (see the class doc)."""
        return dict(self._stats)


def build_solver(
    nlp: dict,
    name: str,
    max_iter: int = 100,
    tol: float = 1e-6,
    hessian: str = "exact",
    *,
    layout: Any = None,
    jit: bool = False,
    options: dict[str, Any] | None = None,
) -> Any:
    """Create the solver ``name`` once: a CasADi nlpsol, or an RTI with IPOPT fallback.

    ``layout`` (the transcription's :class:`~bayesmpc.control.ocp.Layout`) gives the RTI
    the OCP's stage structure; ``jit`` compiles its functions; ``options`` are RTI
    options (:data:`RTI_OPTIONS`). ``max_iter``, ``tol`` and ``hessian`` are IPOPT's
    (also for the fallback).
    """
    check_solver(name)
    if hessian not in HESSIANS:
        raise ValueError(f"unknown hessian {hessian!r}; expected one of {', '.join(HESSIANS)}")
    options = dict(options or {})
    bad = sorted(set(options) - set(RTI_OPTIONS))
    if bad or (options and name == "ipopt"):
        allowed = ", ".join(RTI_OPTIONS) if name != "ipopt" else "none"
        raise ValueError(
            f"unknown options {bad or sorted(options)} for solver {name!r}; allowed: {allowed}"
        )

    def ipopt() -> ca.Function:
        plugin, opts = solver_options("ipopt", max_iter=max_iter, tol=tol, hessian=hessian)
        return ca.nlpsol("mpc_ipopt", plugin, nlp, opts)

    if name == "ipopt":
        return ipopt()
    qp = name.split("-", 1)[1] if "-" in name else DEFAULT_QP_SOLVER
    rti = RTISolver(nlp, layout, qp_solver=qp, jit=jit, name=f"mpc_rti_{qp}", **options)
    return FallbackSolver(rti, ipopt)
