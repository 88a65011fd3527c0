"""Time per QP of every available QP solver, on the QPs of one real closed loop.

Runs one closed loop of ``--controller`` (default ``smpc-gp``, the case study's MPC:
real-time iteration with its default QP) and captures the real-time iteration's input buffer and
call arguments at every step. Every ``--every``-th call (from the second on) is the
sample; each is rebuilt as the first QP of its RTI step (at ``D = 0``, cold start, as
the RTI solves it) and solved by:

- every CasADi conic plugin of ``QP_SOLVERS`` but HPIPM, on the QP its own
  ``RTISolver`` would pass it (its bound clipping): once through a Python call (the
  NumPy vectors and the Jacobian converted to DMs per call: the conversion is in the
  time) and once through CasADi's zero-copy buffers (the solver alone, as the compiled
  RTI step calls it; ``stats()`` do not see such calls, so status and iterations
  are the Python call's on the same QP);
- HPIPM, which needs the stage-wise reordering that ``RTISolver(..., qp_solver="hpipm")``
  builds: timed as a whole RTI call (one iteration) on the replayed arguments, next to
  the same whole call with PIQP (whole-call times, not QP times);
- native PIQP (``piqp`` package, optional): the sparse solver set up for each QP, and
  set up once then ``update``d; the dense solver likewise;
- native DAQP (``daqp`` package, optional) on the dense QP condensed in NumPy (the
  states eliminated through the dynamics rows, ``x_0`` fixed by its bounds; bounds at
  RTISolver's clipping limit passed as none): cold, and warm-started from the active
  set of the previous closed-loop step's QP. The condensing is timed separately.

BLAS is limited to one thread. Each QP is solved ``--repeat`` times, the median of
those is its time; rows give the median, p90 and max over the sample in ms, the median
iteration count where the solver reports one, the max-norm deviation of the primal
step from the reference (CasADi's PIQP conic, Python call, on the QP with the bounds
clipped as ``RTISolver`` clips them for PIQP), the failures the solver reports, and
the "solved" steps that violate the QP's constraints by more than 1e-6. Writes
``benchmarks/results/qp_solvers.json`` (``--out``). Run (the native packages are
optional; missing ones give rows marked unavailable):

    PYTHONPATH=/path/to/piqp_and_daqp python benchmarks/bench_qp.py --run DIR
    python benchmarks/bench_qp.py --run DIR --quick      # every 10th call
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from bayesmpc import load_models
from bayesmpc.case_studies.wwtp.closed_loop import build_controller, run_episode
from bayesmpc.case_studies.wwtp.config import load_config
from bayesmpc.control import rti
from bayesmpc.control.ocp import transcribe
from bayesmpc.control.rti import QP_SOLVERS, RTISolver
from bayesmpc.io import write_json

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
REFERENCE = "piqp"
DAQP_INF = 1e30  # DAQP's "no bound"
DAQP_EPS_PROX = -1e-6  # negative: DAQP regularizes a singular Hessian itself
INFEASIBLE_TOL = 1e-6  # a "solved" step violating the QP's constraints by more is wrong


# -- capturing the closed loop ---------------------------------------------------------
@dataclass
class Captured:
    """One RTI call of the closed loop: its input buffers and its keyword arguments."""

    buffers: list[np.ndarray]  # C, D, LX, LA after the call (C is the call's input)
    kwargs: dict[str, np.ndarray | None]


def capture_closed_loop(controller, name: str, cfg, seed: int) -> tuple[list[Captured], dict]:
    """Every RTI call of one closed loop (``RTISolver.__call__`` patched for the episode)."""
    calls: list[Captured] = []
    original = RTISolver.__call__

    def hook(self: RTISolver, **kwargs: Any) -> dict[str, Any]:
        kw = {k: None if v is None else np.array(v, dtype=float) for k, v in kwargs.items()}
        out = original(self, **kwargs)
        calls.append(Captured([a.copy() for a in self._in], kw))
        return out

    rti.RTISolver.__call__ = hook  # type: ignore[method-assign]
    try:
        _, summary = run_episode(controller, name, cfg.wwtp, cfg.closed_loop, seed, 0)
    finally:
        rti.RTISolver.__call__ = original  # type: ignore[method-assign]
    return calls, summary


# -- the QPs as NumPy / SciPy data -----------------------------------------------------
class RawBuffer:
    """A CasADi function called on nonzero vectors through its zero-copy buffers."""

    def __init__(self, fn: ca.Function) -> None:
        self.function = fn
        self._buf, self._eval = fn.buffer()
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res):
            self._buf.set_res(i, memoryview(a))

    def eval(self) -> None:
        self._eval()

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for buf, a in zip(self.args, args, strict=True):
            buf[:] = a
        self._eval()
        return [r.copy() for r in self.res]


@dataclass
class QP:
    """``min ½ΔᵀHΔ + gᵀΔ  s.t.  lba ≤ AΔ ≤ uba, lbx ≤ Δ ≤ ubx`` (H shared, A by nonzeros)."""

    g: np.ndarray
    a_nz: np.ndarray  # nonzeros of A in CasADi's (column-major) order
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray


@dataclass
class QPStructure:
    """What the QPs of one RTISolver share: the Hessian and the Jacobian's sparsity."""

    h_dm: ca.DM
    h_nz: np.ndarray
    h_csc: sp.csc_matrix
    a_sp: ca.Sparsity
    a_rows: np.ndarray  # row of each nonzero of A
    a_cols: np.ndarray
    a_indptr: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def of(cls, solver: RTISolver) -> QPStructure:
        h = ca.project(ca.DM(solver._H), solver._qp_sp["h"])
        a_sp = solver._qp_sp["a"]
        rows, cols = (np.asarray(v, dtype=int) for v in a_sp.get_triplet())
        n_h = h.size1()
        hr, hc = (np.asarray(v, dtype=int) for v in h.sparsity().get_triplet())
        h_csc = sp.csc_matrix((np.asarray(h.nonzeros()), (hr, hc)), shape=(n_h, n_h))
        return cls(
            h_dm=h,
            h_nz=np.asarray(h.nonzeros(), dtype=float),
            h_csc=h_csc,
            a_sp=a_sp,
            a_rows=rows,
            a_cols=cols,
            a_indptr=np.asarray(a_sp.colind(), dtype=int),
            shape=(a_sp.size1(), a_sp.size2()),
        )

    def a_dense(self, qp: QP) -> np.ndarray:
        A = np.zeros(self.shape)
        A[self.a_rows, self.a_cols] = qp.a_nz
        return A

    def a_csc(self, qp: QP) -> sp.csc_matrix:
        return sp.csc_matrix((qp.a_nz, self.a_rows, self.a_indptr), shape=self.shape)

    def a_block(self, qp: QP, rows: np.ndarray) -> sp.csc_matrix:
        """Rows ``rows`` of A, with every structural nonzero kept (a fixed pattern)."""
        new = np.full(self.shape[0], -1)
        new[rows] = np.arange(rows.size)
        keep = new[self.a_rows] >= 0
        counts = np.bincount(self.a_cols[keep], minlength=self.shape[1])
        indptr = np.concatenate([[0], np.cumsum(counts)])
        return sp.csc_matrix(
            (qp.a_nz[keep], new[self.a_rows[keep]], indptr), shape=(rows.size, self.shape[1])
        )


def qp_of(data: RawBuffer, C: np.ndarray, n_v: int) -> QP:
    """The QP of an RTISolver at its input buffer ``C`` and ``D = 0``."""
    lba, uba, lbd, ubd, g, a_nz, *_ = data(C, np.zeros(n_v))
    return QP(g=g, a_nz=a_nz, lba=lba, uba=uba, lbx=lbd, ubx=ubd)


# -- timing and rows -------------------------------------------------------------------
def timed(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Median seconds of ``repeat`` calls of ``fn`` and the last call's result."""
    times, out = [], None
    for _ in range(repeat):
        tic = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - tic)
    return float(np.median(times)), out


def _stats_ms(seconds: Sequence[float]) -> dict[str, float | None]:
    if not seconds:
        return {"median_ms": None, "p90_ms": None, "max_ms": None}
    ms = np.asarray(seconds) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "max_ms": float(np.max(ms)),
    }


@dataclass
class Reference:
    """The sample's QPs (PIQP's RTISolver data) and the reference solutions."""

    st: QPStructure
    qps: list[QP]
    x: list[np.ndarray | None]

    def deviation(self, k: int, x: np.ndarray) -> float:
        ref = self.x[k]
        return float("nan") if ref is None else float(np.max(np.abs(x - ref), initial=0.0))

    def infeasibility(self, k: int, x: np.ndarray) -> float:
        """Max violation of the QP's constraints and bounds by the step ``x``."""
        q = self.qps[k]
        Ax = self.st.a_csc(q) @ x
        parts = (q.lba - Ax, Ax - q.uba, q.lbx - x, x - q.ubx)
        return float(max(np.max(v, initial=0.0) for v in parts))


class Tally:
    """One row's per-QP times, iterations, failures and the check of its solutions."""

    def __init__(self, ref: Reference) -> None:
        self.ref = ref
        self.seconds: list[float] = []
        self.iterations: list[float] = []
        self.deviations: list[float] = []
        self.infeasibilities: list[float] = []
        self.failures = 0

    def add(self, k: int, seconds: float, x: Any, ok: bool, iterations: float | None) -> None:
        """QP ``k`` took ``seconds``; ``ok``: the solver reported success."""
        self.seconds.append(seconds)
        if iterations is not None:
            self.iterations.append(float(iterations))
        x = None if x is None else np.asarray(x, dtype=float).ravel()
        ok = ok and x is not None and bool(np.all(np.isfinite(x)))
        if not ok:
            self.failures += 1
            return
        self.deviations.append(self.ref.deviation(k, x))
        self.infeasibilities.append(self.ref.infeasibility(k, x))

    def row(self, solver: str, interface: str, timed_part: str, note: str, **extra: Any) -> dict:
        """The result row (statistics over the sample)."""
        devs = np.asarray([d for d in self.deviations if np.isfinite(d)])
        inf = np.asarray(self.infeasibilities)
        return {
            "solver": solver,
            "interface": interface,
            "timed": timed_part,
            "available": True,
            "n_qps": len(self.seconds),
            **_stats_ms(self.seconds),
            "median_iterations": float(np.median(self.iterations)) if self.iterations else None,
            "max_deviation": float(np.max(devs)) if devs.size else None,
            "median_deviation": float(np.median(devs)) if devs.size else None,
            "failures": self.failures,
            "max_infeasibility": float(np.max(inf)) if inf.size else None,
            "infeasible": int(np.sum(inf > INFEASIBLE_TOL)),
            "note": note,
            **extra,
        }


def unavailable_row(solver: str, interface: str, reason: str) -> dict[str, Any]:
    print(f"note: {solver} ({interface}) not timed: {reason}", flush=True)
    return {"solver": solver, "interface": interface, "available": False, "note": reason}


def _optional(module: str) -> tuple[ModuleType | None, str]:
    try:
        return importlib.import_module(module), ""
    except ImportError as exc:
        return None, f"package {module!r} not importable ({exc})"


# -- CasADi conic plugins --------------------------------------------------------------
def _conic_iterations(stats: dict[str, Any]) -> float | None:
    for key in ("iter_count", "qp_iteration_count"):
        value = stats.get(key)
        if isinstance(value, (int, float)) and value >= 0:
            return float(value)
    return None


def reference_solutions(solver: RTISolver, qps: Sequence[QP]) -> list[np.ndarray | None]:
    """Steps of the reference (``solver``'s own conic, Python call); None where it failed."""
    st, out = QPStructure.of(solver), []
    for q in qps:
        x = _conic_dm_call(solver._qp, st, q)
        ok = bool(solver._qp.stats().get("success", False)) and bool(np.all(np.isfinite(x)))
        out.append(x if ok else None)
    return out


def _conic_dm_call(qp: ca.Function, st: QPStructure, q: QP) -> np.ndarray:
    r = qp(
        h=st.h_dm,
        g=ca.DM(q.g),
        a=ca.DM(st.a_sp, q.a_nz),
        lba=ca.DM(q.lba),
        uba=ca.DM(q.uba),
        lbx=ca.DM(q.lbx),
        ubx=ca.DM(q.ubx),
    )
    return r["x"].full().ravel()


def bench_conic(
    plugin: str, solver: RTISolver, calls: Sequence[Captured], ref: Reference, repeat: int
) -> list[dict[str, Any]]:
    """Rows of ``plugin``'s conic: Python call (DM inputs) and zero-copy buffered call."""
    st = QPStructure.of(solver)
    data = RawBuffer(solver._qp_data)
    qps = [qp_of(data, c.buffers[0], solver._n_v) for c in calls]
    qp = solver._qp
    dm, status, xs = Tally(ref), [], []
    for k, q in enumerate(qps):
        t, x = timed(lambda q=q: _conic_dm_call(qp, st, q), repeat)
        stats = qp.stats()
        status.append((bool(stats.get("success", False)), _conic_iterations(stats)))
        dm.add(k, t, x, *status[-1])
        xs.append(x)
    buf = RawBuffer(qp)
    names, i_x = qp.name_in(), qp.name_out().index("x")
    bf, diff = Tally(ref), 0.0
    for k, q in enumerate(qps):
        values = {"h": st.h_nz, "g": q.g, "a": q.a_nz, "lba": q.lba, "uba": q.uba}
        values.update(lbx=q.lbx, ubx=q.ubx)
        for i, n in enumerate(names):
            buf.args[i][:] = values.get(n, 0.0)
        t, _ = timed(buf.eval, repeat)
        x = buf.res[i_x].copy()
        bf.add(k, t, x, *status[k])  # stats() do not see buffered calls
        diff = max(diff, float(np.max(np.abs(x - xs[k]), initial=0.0)))
    clip = f"bounds clipped to ±{solver.bound_limit:g}" if solver.bound_limit else "bounds as is"
    ref_note = "; the reference" if plugin == REFERENCE else ""
    return [
        dm.row(
            plugin,
            "casadi conic, Python call",
            "QP incl. DM conversions",
            f"its RTISolver's QP ({clip}); DMs built from NumPy per call (H prebuilt){ref_note}",
        ),
        bf.row(
            plugin,
            "casadi conic, buffered",
            "QP (zero-copy buffers)",
            f"its RTISolver's QP ({clip}), called as the compiled RTI step calls it; "
            "status and iterations from the Python call on the same QP",
            max_difference_to_python_call=diff,
        ),
    ]


# -- HPIPM: whole RTI calls ------------------------------------------------------------
def bench_whole_calls(
    nlp: dict,
    layout,
    primary: RTISolver,
    calls: Sequence[Captured],
    ref: Reference,
    repeat: int,
    jit: bool,
) -> list[dict[str, Any]]:
    """Whole one-iteration RTI calls with HPIPM and with PIQP on the replayed arguments."""
    rows = []
    common = {
        "iterations": 1,
        "max_iterations": 1,
        "tol": primary.tol,
        "max_violation": primary.max_violation,
        "qp_tol": primary.qp_tol,
        "step_tol": primary.step_tol,
        "jit": jit,
        "backup_qp": None,  # each plugin alone
    }
    for plugin in ("hpipm", "piqp"):
        if not ca.has_conic(plugin):
            rows.append(unavailable_row(plugin, "RTISolver call", "CasADi lacks the plugin"))
            continue
        solver = RTISolver(nlp, layout, qp_solver=plugin, name=f"mpc_rti_{plugin}", **common)
        tally = Tally(ref)
        for k, c in enumerate(calls):
            t, out = timed(lambda c=c, s=solver: s(**c.kwargs), repeat)
            step = np.asarray(out["x"]) - np.ravel(c.kwargs["x0"])
            # RTISolver's own test: its QP's KKT residual (a constraint violation of
            # the new iterate above max_violation also counts as a failure there)
            ok = float(solver.stats()["qp_kkt_residual"]) <= solver.qp_tol
            tally.add(k, t, step, ok, None)
        what = "stage-wise reordered QP" if plugin == "hpipm" else "for comparison with hpipm"
        rows.append(
            tally.row(
                plugin,
                "RTISolver call (1 iteration)",
                "whole RTI call: QP data, QP, KKT check, Python",
                f"whole-call time, not QP time; {what}; jit={jit}; failure: QP KKT "
                f"residual > qp_tol={solver.qp_tol:g}",
            )
        )
    return rows


# -- native PIQP -----------------------------------------------------------------------
def _piqp_parts(st: QPStructure, q: QP, dense: bool) -> tuple[dict[str, Any], tuple]:
    """PIQP's setup arguments (A: rows with lba = uba, G: the others) and those rows."""
    eq = np.flatnonzero(q.lba == q.uba)
    ineq = np.flatnonzero(q.lba != q.uba)
    A, G, P = st.a_block(q, eq), st.a_block(q, ineq), st.h_csc
    if dense:
        A, G, P = A.toarray(), G.toarray(), P.toarray()
    args = {"P": P, "c": q.g, "A": A, "b": q.uba[eq], "G": G}
    args.update(h_l=q.lba[ineq], h_u=q.uba[ineq], x_l=q.lbx, x_u=q.ubx)
    return args, tuple(eq)


def _piqp_solver(piqp: ModuleType, dense: bool) -> Any:
    s = piqp.DenseSolver() if dense else piqp.SparseSolver()
    s.settings.verbose = False
    s.settings.compute_timings = False
    return s


class _PIQPRunner:
    """Native PIQP on a sequence of QPs: a new setup per QP, or one setup then updates."""

    def __init__(self, piqp: ModuleType, dense: bool, update: bool) -> None:
        self.piqp, self.dense, self.update = piqp, dense, update
        self.solver: Any = None
        self.eq: tuple | None = None
        self.resetups = 0

    def prepare(self, args: dict[str, Any], eq: tuple) -> None:
        """Untimed: the one setup of the update variant (again if the equality rows change)."""
        if self.update and (self.solver is None or eq != self.eq):
            self.resetups += self.solver is not None
            self.solver = _piqp_solver(self.piqp, self.dense)
            self.solver.setup(**args)
            self.eq = eq

    def __call__(self, args: dict[str, Any]) -> Any:
        if self.update:
            self.solver.update(**{k: v for k, v in args.items() if k != "P"})
        else:
            self.solver = _piqp_solver(self.piqp, self.dense)
            self.solver.setup(**args)
        return self.solver.solve()


def bench_piqp(piqp: ModuleType, ref: Reference, repeat: int, dense: bool) -> list[dict[str, Any]]:
    """Native PIQP, set up per QP and set up once then updated."""
    kind = "DenseSolver" if dense else "SparseSolver"
    parts = [_piqp_parts(ref.st, q, dense) for q in ref.qps]
    rows = []
    for update in (False, True):
        variant = "update" if update else "setup"
        run, tally = _PIQPRunner(piqp, dense, update), Tally(ref)
        try:
            for k, (args, eq) in enumerate(parts):
                run.prepare(args, eq)
                t, status = timed(lambda a=args, r=run: r(a), repeat)
                x = np.array(run.solver.result.x)
                tally.add(k, t, x, status == piqp.PIQP_SOLVED, run.solver.result.info.iter)
        except (RuntimeError, ValueError, TypeError) as exc:
            rows.append(
                unavailable_row("piqp", f"native {kind}, {variant}", f"{variant} failed: {exc}")
            )
            continue
        timed_part = "update + solve" if update else "new solver + setup + solve"
        note = "A, b: rows with lba = uba, G: the others; default settings; "
        note += "SciPy/NumPy data built untimed"
        if update:
            note += f"; one untimed setup, repeated (untimed) on {run.resetups} QPs whose equality rows changed"
        rows.append(tally.row("piqp", f"native {kind}, {variant}", timed_part, note))
    return rows


# -- condensing and DAQP ---------------------------------------------------------------
@dataclass
class Condensed:
    """A dense QP in ``z`` with ``Δ = T z + t``; DAQP form (simple bounds first)."""

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    bl: np.ndarray
    bu: np.ndarray
    T: np.ndarray
    t: np.ndarray


class Condenser:
    """Eliminates the states through the dynamics rows (see the module doc)."""

    def __init__(self, st: QPStructure, layout, first: QP, bound_limit: float | None) -> None:
        self.st = st
        self.eq = np.flatnonzero(first.lba == first.uba)
        self.ineq = np.flatnonzero(first.lba != first.uba)
        self.x0 = np.asarray(layout.x[0], dtype=int)
        states = np.sort(np.asarray(layout.x, dtype=int).ravel())
        self.xr = np.setdiff1d(states, self.x0)
        self.z = np.setdiff1d(np.arange(st.shape[1]), states)
        if self.eq.size != self.xr.size:
            raise ValueError(
                f"{self.eq.size} equality rows for {self.xr.size} states: cannot eliminate"
            )
        self.H = st.h_csc.toarray()
        self.limit = bound_limit if bound_limit is not None else np.inf

    def matches(self, q: QP) -> bool:
        """Whether ``q`` has the same equality rows and a fixed ``x_0``."""
        same = np.array_equal(np.flatnonzero(q.lba == q.uba), self.eq)
        return same and bool(np.all(q.lbx[self.x0] == q.ubx[self.x0]))

    def _shifted(
        self, lo: np.ndarray, hi: np.ndarray, shift: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # bounds at RTISolver's clipping limit mean "no bound": DAQP's own infinity
        lo = np.where(lo <= -self.limit, -DAQP_INF, np.maximum(lo - shift, -DAQP_INF))
        hi = np.where(hi >= self.limit, DAQP_INF, np.minimum(hi - shift, DAQP_INF))
        return lo, hi

    def __call__(self, q: QP) -> Condensed:
        J = self.st.a_dense(q)
        n_v, xr, z, x0 = J.shape[1], self.xr, self.z, self.x0
        fixed = q.lbx[x0]
        E, b = J[self.eq], q.uba[self.eq]
        rhs = np.hstack([-E[:, z], (b - E[:, x0] @ fixed)[:, None]])
        sol = np.linalg.solve(E[:, xr], rhs)
        M, m = sol[:, :-1], sol[:, -1]
        T = np.zeros((n_v, z.size))
        T[z, np.arange(z.size)] = 1.0
        T[xr] = M
        t = np.zeros(n_v)
        t[xr], t[x0] = m, fixed
        G = J[self.ineq]
        Gt = G @ t
        A = np.vstack([G @ T, M])
        lo = np.concatenate([q.lbx[z], q.lba[self.ineq], q.lbx[xr]])
        hi = np.concatenate([q.ubx[z], q.uba[self.ineq], q.ubx[xr]])
        lo, hi = self._shifted(lo, hi, np.concatenate([np.zeros(z.size), Gt, m]))
        Hc = T.T @ self.H @ T
        f = T.T @ (self.H @ t + q.g)
        return Condensed(H=Hc, f=f, A=np.ascontiguousarray(A), bl=lo, bu=hi, T=T, t=t)


def _daqp_solve(daqp: ModuleType, c: Condensed, sense: np.ndarray) -> tuple:
    return daqp.solve(c.H, c.f, c.A, c.bu, c.bl, sense, eps_prox=DAQP_EPS_PROX)


def _warm_sense(daqp: ModuleType, condenser: Condenser, prev: QP | None, n: int) -> np.ndarray:
    """DAQP's initial active set: that of the previous closed-loop step's QP (untimed)."""
    sense = np.zeros(n, dtype=np.int32)
    if prev is None or not condenser.matches(prev):
        return sense
    _, _, flag, info = _daqp_solve(daqp, condenser(prev), sense.copy())
    if flag >= 1:
        lam = np.asarray(info["lam"])
        sense[lam > 0] = 1  # active at the upper bound
        sense[lam < 0] = 3  # active at the lower bound
    return sense


def bench_condensing(
    condenser: Condenser, ref: Reference, repeat: int
) -> tuple[list[Condensed | None], dict[str, Any]]:
    """The condensed QPs (None where the structure differs) and the condensing row."""
    tally, out = Tally(ref), []
    for k, q in enumerate(ref.qps):
        if not condenser.matches(q):
            out.append(None)
            tally.failures += 1
            continue
        t, c = timed(lambda q=q: condenser(q), repeat)
        tally.seconds.append(t)
        out.append(c)
        # the condensed QP at its unconstrained optimum says nothing; check the map only
        x_ref = ref.x[k]
        if x_ref is not None:
            z = x_ref[condenser.z]
            tally.deviations.append(float(np.max(np.abs(c.T @ z + c.t - x_ref))))
    n_con = next((c.bu.size for c in out if c is not None), 0)
    row = tally.row(
        "numpy",
        "condensing",
        "condensing only",
        "dense elimination of the states through the dynamics rows; max dev: the "
        "reference's states rebuilt from its controls and slacks; failures: QPs whose "
        "equality rows differ from the first QP's or with x_0 not fixed",
        n_condensed_variables=int(condenser.z.size),
        n_condensed_constraints=int(n_con),
    )
    return out, row


def bench_daqp(
    daqp: ModuleType,
    condenser: Condenser,
    ref: Reference,
    previous: Sequence[QP | None],
    repeat: int,
) -> list[dict[str, Any]]:
    """Condensing (NumPy) and DAQP on the condensed QP, cold and warm-started."""
    condensed, cond_row = bench_condensing(condenser, ref, repeat)
    rows = [cond_row]
    for warm in (False, True):
        tally = Tally(ref)
        for k, c in enumerate(condensed):
            if c is None:
                tally.failures += 1
                continue
            n = c.bu.size
            sense = _warm_sense(daqp, condenser, previous[k] if warm else None, n)
            senses = [sense.copy() for _ in range(repeat)]  # DAQP may write into it
            t, out = timed(lambda c=c, s=senses: _daqp_solve(daqp, c, s.pop()), repeat)
            z, _, flag, info = out
            tally.add(k, t, c.T @ np.asarray(z) + c.t, flag >= 1, info["iterations"])
        mode = "warm" if warm else "cold"
        note = (
            "initial active set: the previous closed-loop step's QP's (solved untimed)"
            if warm
            else "empty initial active set"
        )
        note += f"; eps_prox={DAQP_EPS_PROX:g}; condensing not in the time (row above)"
        rows.append(tally.row("daqp", f"native, condensed, {mode}", "solve only", note))
    return rows


# -- reporting -------------------------------------------------------------------------
def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_table(rows: Sequence[dict[str, Any]]) -> None:
    head = f"{'solver':7s} {'interface':30s} {'median':>7s} {'p90':>7s} {'max':>7s} "
    print(head + f"{'iters':>5s} {'max dev':>8s} {'fails':>5s} {'infeas':>6s}  timed")
    for r in rows:
        if not r.get("available", True):
            print(f"{r['solver']:7s} {r['interface']:30s} unavailable: {r['note']}")
            continue
        print(
            f"{r['solver']:7s} {r['interface']:30s} {_fmt(r['median_ms'], '7.3f')} "
            f"{_fmt(r['p90_ms'], '7.3f')} {_fmt(r['max_ms'], '7.3f')} "
            f"{_fmt(r['median_iterations'], '5.0f')} {_fmt(r['max_deviation'], '8.1e')} "
            f"{r['failures']:5d} {r['infeasible']:6d}  {r['timed']}"
        )
    print(
        "ms per QP (per call for RTISolver rows); iters: median; max dev: max |Δ - Δ_ref|; "
        f"fails: reported failures; infeas: 'solved' but violating the QP by > {INFEASIBLE_TOL:g}"
    )


def _git_commit() -> str:
    out = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    return out.stdout.strip()


def machine_info() -> dict[str, Any]:
    """The machine and the versions of the solvers' packages."""
    import importlib.metadata as md

    def version(pkg: str) -> str | None:
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    piqp, _ = _optional("piqp")
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "casadi": ca.__version__,
        "numpy": np.__version__,
        "piqp": version("piqp"),
        "piqp_extension": piqp.SparseSolver.__module__ if piqp else None,
        "daqp": version("daqp"),
    }


# -- main ------------------------------------------------------------------------------
def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="trained run directory")
    parser.add_argument("--config", type=Path, default=None, help="case-study TOML")
    parser.add_argument("--controller", default="smpc-gp", help="controller of the loop")
    parser.add_argument("--seed", type=int, default=0, help="realization of the episode")
    parser.add_argument("--every", type=int, default=3, help="every k-th RTI call is sampled")
    parser.add_argument("--quick", action="store_true", help="every 10th call (development)")
    parser.add_argument("--repeat", type=int, default=5, help="solves per QP (median taken)")
    parser.add_argument("--out", type=Path, default=RESULTS / "qp_solvers.json")
    args = parser.parse_args()
    if args.quick:
        args.every = 10
    if args.every < 1 or args.repeat < 1:
        parser.error("--every and --repeat must be >= 1")
    return args


def bench_all(
    args: argparse.Namespace, controller, calls: list[Captured], idx: list[int]
) -> tuple[list[dict[str, Any]], Reference]:
    """Every row (single-threaded BLAS), and the reference of the sample."""
    piqp, piqp_why = _optional("piqp")
    daqp, daqp_why = _optional("daqp")
    primary: RTISolver = controller._solver.primary
    nlp, layout = transcribe(controller.ocp)
    # each plugin's own RTISolver alone (no backup QP, so its own bound clipping)
    own = {} if primary.backup_qp is not None else {primary.qp_solver: primary}

    def solver_of(plugin: str) -> RTISolver:
        if plugin not in own:
            own[plugin] = RTISolver(nlp, layout, qp_solver=plugin, backup_qp=None)
        return own[plugin]

    sample = [calls[i] for i in idx]
    ref_solver = solver_of(REFERENCE)
    st, data = QPStructure.of(ref_solver), RawBuffer(ref_solver._qp_data)
    qps = [qp_of(data, c.buffers[0], ref_solver._n_v) for c in sample]
    previous = [qp_of(data, calls[i - 1].buffers[0], ref_solver._n_v) for i in idx]
    rows: list[dict[str, Any]] = []
    with threadpool_limits(1):
        ref = Reference(st, qps, reference_solutions(ref_solver, qps))
        for plugin in (q for q in QP_SOLVERS if q != "hpipm"):
            if not ca.has_conic(plugin):
                rows.append(unavailable_row(plugin, "casadi conic", "CasADi lacks the plugin"))
                continue
            rows += bench_conic(plugin, solver_of(plugin), sample, ref, args.repeat)
            print(f"timed {plugin} conic", flush=True)
        rows += bench_whole_calls(nlp, layout, primary, sample, ref, args.repeat, controller.jit)
        print("timed whole RTI calls", flush=True)
        if piqp is None:
            rows.append(unavailable_row("piqp", "native", piqp_why))
        else:
            for dense in (False, True):
                rows += bench_piqp(piqp, ref, args.repeat, dense)
            print("timed native piqp", flush=True)
        if daqp is None:
            rows.append(unavailable_row("daqp", "native, condensed", daqp_why))
        else:
            condenser = Condenser(st, layout, qps[0], ref_solver.bound_limit)
            rows += bench_daqp(daqp, condenser, ref, previous, args.repeat)
    return rows, ref


def main() -> None:
    args = _parse()
    load_start = list(os.getloadavg())
    cfg = load_config(str(args.config) if args.config else None)
    models = load_models(args.run)
    name = args.controller
    controller = build_controller(name, models, cfg.wwtp, cfg.mpc, cfg.closed_loop)
    primary = getattr(controller._solver, "primary", None)
    if not isinstance(primary, RTISolver) or primary.structure is not None:
        raise SystemExit(
            f"controller {name!r} must use the real-time iteration with an unstructured QP "
            "solver (not hpipm): its captured buffers are replayed on the other plugins"
        )
    calls, summary = capture_closed_loop(controller, name, cfg, args.seed)
    idx = list(range(1, len(calls), args.every))
    print(
        f"{len(calls)} RTI calls captured ({primary.qp_solver}); sample of {len(idx)} "
        f"(every {args.every}), {args.repeat} solves per QP",
        flush=True,
    )
    rows, ref = bench_all(args, controller, calls, idx)
    print_table(rows)
    q0 = ref.qps[0]
    write_json(
        args.out,
        {
            "description": __doc__.splitlines()[0],
            "settings": {
                "run": str(args.run),
                "config": str(args.config) if args.config else None,
                "controller": name,
                "seed": args.seed,
                "every": args.every,
                "quick": args.quick,
                "repeat": args.repeat,
                "blas_threads": 1,
                "rti_qp_solver": primary.qp_solver,
                "reference": f"{REFERENCE} casadi conic, Python call",
                "infeasible_tol": INFEASIBLE_TOL,
                "n_calls": len(calls),
                "n_sample": len(idx),
                "sample_calls": idx,
            },
            "closed_loop": {
                k: summary.get(k) for k in ("n_steps", "failures", "cost", "median_step_ms")
            },
            "machine": machine_info(),
            "git_commit": _git_commit(),
            "load_average_at_start": load_start,
            "load_average_at_end": list(os.getloadavg()),
            "n_variables": int(primary._n_v),
            "n_constraints": int(primary._n_a),
            "n_equality_constraints": int(np.sum(q0.lba == q0.uba)),
            "nnz_hessian": int(ref.st.h_nz.size),
            "nnz_jacobian": int(ref.st.a_sp.nnz()),
            "rows": rows,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
