"""Optimal-control problem description and its multiple-shooting transcription.

The *description* (:class:`TrackingOCP`) is plain data: dynamics, weights, bounds,
scaling, and optionally an uncertainty propagation with chance constraints. The
*transcription* (:func:`transcribe`) turns it into one CasADi NLP, built once. A
controller re-solves that NLP with new parameters and bounds at every step.

Decision variables are scaled (``x = x_scale * x_s``, ``u = u_scale * u_s``) and
ordered stage-wise ``[x_0, Σ_0, u_0, s_0, x_1, Σ_1, u_1, s_1, …, x_N, Σ_N, s_N]`` so that
structure-exploiting solvers (fatrop) can detect the stages.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from scipy.special import ndtri

from bayesmpc.control.coarse import check_stage_steps, coarsened, repeat_step
from bayesmpc.control.hybrid import HybridModel
from bayesmpc.control.propagation import CovariancePropagation, sym_from_vech
from bayesmpc.validation import check_int, check_nonnegative

if TYPE_CHECKING:
    from bayesmpc.control.settings import MPCSettings


@functools.lru_cache(maxsize=64)
def _quantiles(p: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``(Φ⁻¹(p), Φ⁻¹(1 − (1 − p)/2))``, computed once per probability vector."""
    arr = np.array(p)
    return ndtri(arr), ndtri(1 - (1 - arr) / 2)


EDGE_ALLOCATIONS = ("split", "per-edge")
"""How a two-sided chance constraint ``P(lo ≤ x ≤ hi) ≥ p`` shares its risk ``1 − p``
between its edges (see :meth:`TrackingOCP.quantile`)."""

TIGHTENINGS = ("zero-order", "full")
"""How chance constraints are tightened in the stochastic MPC:

- ``"full"``: Σ_k are NLP variables constrained by the covariance recursion, so the
  optimizer sees how its inputs change the back-offs (exact, expensive Hessians);
- ``"zero-order"``: Σ_k is propagated along the shifted previous plan before each
  solve and the back-offs enter as constant bound shifts (zero-order robust
  optimization, Zanelli et al. 2021; Feng et al. 2020). The NLP then costs what the
  hybrid MPC costs; the covariance is exactly the same recursion, evaluated one step
  late.
"""


@dataclass(frozen=True)
class TrackingOCP:
    """Quadratic tracking OCP over ``horizon`` steps of a discrete model.

    Cost: sum_k ||x_k - x_ref||²_Q + ||u_k - u_ref||²_R + ||u_k - u_{k-1}||²_Rc
    (k = 0..N-1) + ||x_N - x_ref||²_Qt, plus the exact penalty on slacks of the soft
    (chance) constraints, plus optionally the trace terms of the expected cost.

    ``step(x, u, p) -> x_next`` is the (mean) prediction model; ``p`` may differ from
    stage to stage (a disturbance forecast). Soft constraints apply to the states in
    ``soft_states``, with time-varying bounds supplied per solve. With ``propagation``
    set, those bounds are chance constraints ``P(lo ≤ x_i ≤ hi) ≥ chance_probability[i]``,
    tightened by ``γ q sqrt(Σ_ii)`` with ``γ = backoff_multiplier`` and the Gaussian
    quantile ``q`` of :meth:`quantile` (the stochastic MPC).

    ``stage_steps`` (one int per stage, the first 1; default all 1) lets a stage span
    ``m`` sampling intervals with its input held (module ``bayesmpc.control.coarse``
    and :func:`~bayesmpc.coarse_grid`): the horizon then reaches ``Σ m_k`` intervals,
    the stage's running cost is weighted by ``m`` and its model is the step applied
    ``m`` times (the coarsened propagation and linearized model likewise).

    Units: ``Q``, ``Qt`` (diagonals, nx) weigh squared state errors and ``R``, ``Rc``
    (diagonals, nu) squared input errors and changes, so each is cost per unit squared;
    the hard bounds ``x_lb`` … ``u_ub`` are in state and input units; ``x_scale`` and
    ``u_scale`` are typical magnitudes in the same units (the NLP is solved in
    ``x / x_scale``); slacks, and so ``soft_penalty`` and ``soft_quadratic``, are in
    the soft state's ``x_scale``.

    Example
    -------
    A stochastic OCP over 10 steps of ``x⁺ = 0.9 x + 0.5 u + p`` with the chance
    constraint ``P(lo ≤ x ≤ hi) ≥ 0.9`` on the state:

    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import HybridModel, TrackingOCP, state_features
    >>> x, u, p, z = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p"), ca.SX.sym("z")
    >>> nominal = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
    >>> learned = ca.Function("d", [z], [0 * z, 0 * z], ["x"], ["mean", "var"])
    >>> model = HybridModel(nominal, learned, np.eye(1), np.array([0.01]), state_features(1, 1))
    >>> ocp = TrackingOCP(
    ...     step=model.mean_step(), horizon=10, Q=[1.0], Qt=[10.0], R=[0.1], Rc=[0.0],
    ...     x_lb=[-5.0], x_ub=[5.0], u_lb=[-1.0], u_ub=[1.0], x_scale=[1.0], u_scale=[1.0],
    ...     soft_states=(0,), propagation=model.propagation(), chance_probability=[0.9],
    ... )
    >>> ocp.nx, ocp.nu, ocp.horizon
    (1, 1, 10)
    >>> ocp.quantile(True).round(4).tolist(), ocp.quantile(False).round(4).tolist()
    ([1.6449], [1.2816])
    """

    step: ca.Function
    horizon: int
    Q: np.ndarray
    Qt: np.ndarray
    R: np.ndarray
    Rc: np.ndarray
    x_lb: np.ndarray
    x_ub: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    x_scale: np.ndarray
    u_scale: np.ndarray
    soft_states: tuple[int, ...] = ()
    soft_penalty: float = 1.0e4
    soft_quadratic: float = 1.0e2
    propagation: CovariancePropagation | None = None
    chance_probability: np.ndarray = field(default_factory=lambda: np.zeros(0))
    edge_allocation: str = "split"
    backoff_multiplier: float = 1.0
    cost_trace: bool = False
    tightening: str = "zero-order"
    linearized: HybridModel | None = None
    stage_steps: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        check_int("horizon", self.horizon, minimum=1)
        steps = check_stage_steps(self.stage_steps, self.horizon)
        object.__setattr__(self, "stage_steps", tuple(int(m) for m in steps))
        nx, nu = self.nx, self.nu
        for name, size in (
            ("Q", nx),
            ("Qt", nx),
            ("x_lb", nx),
            ("x_ub", nx),
            ("x_scale", nx),
            ("R", nu),
            ("Rc", nu),
            ("u_lb", nu),
            ("u_ub", nu),
            ("u_scale", nu),
        ):
            arr = np.asarray(getattr(self, name), dtype=float).ravel()
            if arr.size != size:
                raise ValueError(f"{name} must have {size} entries, got {arr.size}")
            object.__setattr__(self, name, arr)
        if np.any(self.x_scale <= 0) or np.any(self.u_scale <= 0):
            raise ValueError("x_scale and u_scale must be > 0")
        if any(not 0 <= i < nx for i in self.soft_states):
            raise ValueError(
                f"soft_states must be state indices in [0, {nx}), got {self.soft_states}"
            )
        check_nonnegative("soft_penalty", self.soft_penalty)
        check_nonnegative("soft_quadratic", self.soft_quadratic)
        q = np.asarray(self.chance_probability, dtype=float).ravel()
        if self.propagation is not None and q.size != len(self.soft_states):
            raise ValueError(
                f"chance_probability needs one entry per soft state ({len(self.soft_states)}), "
                f"got {q.size}"
            )
        if np.any((q <= 0) | (q >= 1)):
            raise ValueError(f"chance_probability must lie in (0, 1), got {q}")
        object.__setattr__(self, "chance_probability", q)
        if self.edge_allocation not in EDGE_ALLOCATIONS:
            raise ValueError(
                f"unknown edge_allocation {self.edge_allocation!r}; expected one of "
                f"{', '.join(EDGE_ALLOCATIONS)}"
            )
        check_nonnegative("backoff_multiplier", self.backoff_multiplier)
        if self.tightening not in TIGHTENINGS:
            raise ValueError(
                f"unknown tightening {self.tightening!r}; expected one of {', '.join(TIGHTENINGS)}"
            )

    @classmethod
    def from_settings(
        cls,
        step: ca.Function,
        settings: MPCSettings,
        *,
        hybrid: HybridModel | None = None,
        propagation: CovariancePropagation | None = None,
        soft_states: tuple[int, ...] = (),
    ) -> TrackingOCP:
        """The OCP of :class:`~bayesmpc.MPCSettings` ``settings`` for the model ``step``.

        ``hybrid`` is the hybrid model behind ``step``: with ``settings.learned_mean ==
        "linearized"`` the NLP linearizes its learned mean along the last plan (with
        ``"exact"``, ``step`` inlines it). ``propagation`` makes the soft states'
        bounds chance constraints of probability ``settings.probability`` each (the
        stochastic MPC). The per-state and per-input fields must have the sizes of
        ``step`` (``ValueError`` naming the field otherwise).

        Example
        -------
        >>> import casadi as ca
        >>> from bayesmpc import MPCSettings, TrackingOCP
        >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
        >>> step = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
        >>> s = MPCSettings(horizon=10, Q=(1.0,), Qt=(10.0,), R=(0.1,), u_lb=(-1.0,), u_ub=(1.0,))
        >>> ocp = TrackingOCP.from_settings(step, s, soft_states=(0,))
        >>> ocp.horizon, ocp.Qt.tolist(), ocp.Rc.tolist(), ocp.x_ub.tolist()
        (10, [10.0], [0.0], [inf])
        """
        linear = settings.learned_mean == "linearized"
        chance = [settings.probability] * len(soft_states) if propagation is not None else []
        return cls(
            step=step,
            horizon=settings.horizon,
            **settings.state_vectors(step.size1_in(0)),
            **settings.input_vectors(step.size1_in(1)),
            soft_states=tuple(soft_states),
            soft_penalty=settings.soft_penalty,
            soft_quadratic=settings.soft_quadratic,
            propagation=propagation,
            chance_probability=np.array(chance, dtype=float),
            edge_allocation=settings.edge_allocation,
            backoff_multiplier=settings.backoff_multiplier,
            cost_trace=settings.cost_trace,
            tightening=settings.tightening,
            linearized=hybrid if linear else None,
            stage_steps=settings.stage_steps,
        )

    def quantile(
        self, two_sided: np.ndarray | bool, probability: np.ndarray | None = None
    ) -> np.ndarray:
        """Back-off factors ``γ q`` per soft state (broadcast over ``two_sided``).

        ``probability`` overrides ``chance_probability`` (e.g. for the inputs).
        ``two_sided`` says, per stage and soft state, whether both edges are finite.
        With ``edge_allocation == "split"`` a two-sided constraint gives each edge the
        risk ``(1 − p)/2`` (``q = Φ⁻¹(1 − (1 − p)/2)``), so that by the union bound
        ``P(lo ≤ x ≤ hi) ≥ p``; a one-sided one gives its edge ``1 − p``. With
        ``"per-edge"`` every edge gets ``1 − p`` (``P(inside) ≥ 2p − 1`` if both bind).
        """
        p = self.chance_probability if probability is None else np.asarray(probability, float)
        one, two = _quantiles(tuple(np.atleast_1d(p).tolist()))
        if np.ndim(p) == 0:
            one, two = one[0], two[0]
        if self.edge_allocation == "per-edge":
            return self.backoff_multiplier * np.broadcast_to(
                one, np.shape(two_sided) or np.shape(p)
            )
        return self.backoff_multiplier * np.where(two_sided, two, one)

    @property
    def steps(self) -> np.ndarray:
        """Sampling intervals per stage (horizon,); 1 everywhere without coarse stages."""
        return np.array(self.stage_steps, dtype=int)

    @property
    def node_offsets(self) -> np.ndarray:
        """Sampling intervals from now to each node ``x_0 … x_N`` (N+1,)."""
        return np.concatenate([[0], np.cumsum(self.steps)])

    def stage_models(
        self, m: int
    ) -> tuple[ca.Function, CovariancePropagation | None, HybridModel | None]:
        """``(step, propagation, linearized)`` of a stage spanning ``m`` intervals.

        For ``m > 1`` the step is ``step`` applied ``m`` times and the propagation and
        linearized model are coarsened (``bayesmpc.control.coarse.coarsened``, built once).
        """
        cache = self.__dict__.setdefault("_stage_models", {})
        if m not in cache:
            cache[m] = (
                repeat_step(self.step, m),
                coarsened(self.propagation, m) if self.propagation is not None else None,
                coarsened(self.linearized, m) if self.linearized is not None else None,
            )
        return cache[m]

    @property
    def n_lin(self) -> int:
        """Parameters per stage of the linearized learned mean (0 if not linearized)."""
        if self.linearized is None:
            return 0
        nd, nz = self.linearized.n_mismatch, self.linearized.n_features
        return nd + nd * nz + nz

    @property
    def covariance_in_nlp(self) -> bool:
        """Whether Σ is a decision variable of the NLP (``tightening == "full"``)."""
        return self.propagation is not None and self.tightening == "full"

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.step.size1_in(0)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.step.size1_in(1)

    @property
    def np(self) -> int:
        """Number of model parameters per stage (they may differ from stage to stage)."""
        return self.step.size1_in(2)

    @property
    def ns(self) -> int:
        """Number of slack variables per stage."""
        return len(self.soft_states)


@dataclass(frozen=True)
class Layout:
    """Where each quantity sits in the NLP's variable, constraint and parameter vectors."""

    n_w: int
    x: np.ndarray  # (N+1, nx) indices into w
    u: np.ndarray  # (N, nu)
    s: np.ndarray  # (N+1, ns)
    sigma: np.ndarray  # (N+1, n_vech) or empty
    g_dyn: np.ndarray  # (N, nx [+ n_vech])
    g_soft_lo: np.ndarray  # (N+1, ns)
    g_soft_hi: np.ndarray  # (N+1, ns)
    n_g: int
    p_x0: slice
    p_model: slice  # (N, np) stage-major
    p_xref: slice
    p_uref: slice
    p_uprev: slice
    p_sigma0: slice
    p_lin: slice
    n_p: int


def transcribe(ocp: TrackingOCP) -> tuple[dict, Layout]:
    """Build the NLP ``{'x','p','f','g'}`` once, and the index layout."""
    nx, nu, ns, N = ocp.nx, ocp.nu, ocp.ns, ocp.horizon
    prop = ocp.propagation if ocp.covariance_in_nlp else None
    nv = prop.n_vech if prop is not None else 0

    # parameters
    sizes = {
        "x0": nx,
        "model": N * ocp.np,  # the parameters of each stage k = 0..N-1 (stage-major)
        "xref": nx,
        "uref": nu,
        "uprev": nu,
        "sigma0": nv,
        "lin": N * ocp.n_lin,
    }
    offsets, off = {}, 0
    for name, size in sizes.items():
        offsets[name] = slice(off, off + size)
        off += size
    P = ca.SX.sym("P", off)
    pmodel = P[offsets["model"]]  # x0 is imposed through the bounds of x_0

    def pm(k: int) -> ca.SX:
        return pmodel[k * ocp.np : (k + 1) * ocp.np]

    xref, uref, uprev = P[offsets["xref"]], P[offsets["uref"]], P[offsets["uprev"]]

    xs_ = ca.DM(ocp.x_scale)
    us_ = ca.DM(ocp.u_scale)
    w, g = [], []
    idx_x, idx_u, idx_s, idx_sig = [], [], [], []
    idx_gdyn, idx_glo, idx_ghi = [], [], []
    n_w = 0
    n_g = 0

    def new_var(name: str, size: int, store: list) -> ca.SX:
        nonlocal n_w
        v = ca.SX.sym(name, size)
        w.append(v)
        store.append(np.arange(n_w, n_w + size))
        n_w += size
        return v

    def add_g(expr: ca.SX, store: list) -> None:
        nonlocal n_g
        g.append(expr)
        store.append(np.arange(n_g, n_g + expr.numel()))
        n_g += expr.numel()

    Qd, Qtd, Rd, Rcd = (ca.DM(a) for a in (ocp.Q, ocp.Qt, ocp.R, ocp.Rc))
    # Σ inside the NLP: the bounds' finiteness is known only per solve, so a two-sided
    # allocation is assumed (conservative where only one edge is finite).
    q = ca.DM(ocp.quantile(np.ones(ns, dtype=bool))) if prop is not None else None
    soft = list(ocp.soft_states)
    soft_scale = ca.DM(ocp.x_scale[soft]) if ns else None
    sig_scale = ca.DM(prop.vech_scale(ocp.x_scale)) if prop is not None else None
    steps = ocp.steps
    if ocp.linearized is not None:
        nd, nz = ocp.linearized.n_mismatch, ocp.linearized.n_features
        lin = P[offsets["lin"]]

        def _lin_params(k: int) -> tuple[ca.SX, ca.SX, ca.SX]:
            o = k * ocp.n_lin
            return (
                lin[o : o + nd],
                lin[o + nd : o + nd + nd * nz],
                lin[o + nd + nd * nz : o + ocp.n_lin],
            )

    cost = 0
    u_last = uprev
    xk = new_var("x_0", nx, idx_x) * xs_
    sigk = new_var("sigma_0", nv, idx_sig) * sig_scale if prop is not None else None
    for k in range(N + 1):
        terminal = k == N
        if not terminal:
            uk = new_var(f"u_{k}", nu, idx_u) * us_
        if ns:
            sk = new_var(f"s_{k}", ns, idx_s)
            cost += ocp.soft_penalty * ca.sum1(sk) + ocp.soft_quadratic * ca.sumsqr(sk)
        ek = xk - xref
        m = 1 if terminal else int(steps[k])  # a stage of m intervals costs m of them
        Wx = Qtd if terminal else m * Qd
        cost += ca.dot(Wx * ek, ek)
        if ocp.cost_trace and sigk is not None:
            cost += ca.dot(Wx, ca.diag(sym_from_vech(sigk, nx)))
        if not terminal:
            du, dr = uk - uref, uk - u_last
            cost += m * ca.dot(Rd * du, du) + ca.dot(Rcd * dr, dr)
        if ns:  # soft (chance) constraints on this stage's mean state
            mean = ca.vertcat(*[xk[i] for i in soft])
            if prop is not None:
                back = q * ca.vertcat(*[prop.std_of(sigk, i) for i in soft])
            else:
                back = ca.DM.zeros(ns)
            add_g((mean - back) / soft_scale + sk, idx_glo)
            add_g((mean + back) / soft_scale - sk, idx_ghi)
        if terminal:
            break
        # dynamics (multiple shooting); next stage's state variables come next in w
        step_k, prop_k, lin_k = ocp.stage_models(m)
        if lin_k is not None:
            x_next = lin_k.affine_step()(xk, uk, pm(k), *_lin_params(k))
        else:
            x_next = step_k(xk, uk, pm(k))
        xn = new_var(f"x_{k + 1}", nx, idx_x) * xs_
        defect = [(x_next - xn) / xs_]
        if prop is not None:
            sig_next = prop_k.step(xk, uk, pm(k), sigk)
            sn = new_var(f"sigma_{k + 1}", nv, idx_sig) * sig_scale
            defect.append((sig_next - sn) / sig_scale)
            sigk = sn
        add_g(ca.vertcat(*defect), idx_gdyn)
        u_last = uk
        xk = xn
    nlp = {"x": ca.vertcat(*w), "p": P, "f": cost, "g": ca.vertcat(*g)}
    layout = Layout(
        n_w=n_w,
        x=np.array(idx_x),
        u=np.array(idx_u),
        s=np.array(idx_s) if idx_s else np.zeros((N + 1, 0), dtype=int),
        sigma=np.array(idx_sig) if idx_sig else np.zeros((N + 1, 0), dtype=int),
        g_dyn=np.array(idx_gdyn),
        g_soft_lo=np.array(idx_glo) if idx_glo else np.zeros((N + 1, 0), dtype=int),
        g_soft_hi=np.array(idx_ghi) if idx_ghi else np.zeros((N + 1, 0), dtype=int),
        n_g=n_g,
        p_x0=offsets["x0"],
        p_model=offsets["model"],
        p_xref=offsets["xref"],
        p_uref=offsets["uref"],
        p_uprev=offsets["uprev"],
        p_sigma0=offsets["sigma0"],
        p_lin=offsets["lin"],
        n_p=off,
    )
    return nlp, layout
