"""Covariance propagation of a hybrid model by linearization (Hewing et al. 2018, 2020).

For ``x⁺ = f(x, u, p) + B (d(x, u) + w)`` with ``d ~ N(μ_d, Σ_d)`` from a learned
model and ``w ~ N(0, Σ_w)``, the joint Gaussian of ``(x, d)`` is pushed through the
linearization ``[∇_x f + B ∇_x μ_d … ]``: with the cross-covariance
``Σ^{xd} = Σ^x ∇_x μ_dᵀ`` the recursion

    Σ^x⁺ = [∇f  B] [[Σ^x, Σ^x ∇μ_dᵀ], [∇μ_d Σ^x, ∇μ_d Σ^x ∇μ_dᵀ + Σ_d + Σ_w]] [∇f  B]ᵀ
         = A Σ^x Aᵀ + B (Σ_d + Σ_w) Bᵀ,   A = ∇_x f + B ∇_x μ_d

(plus ``∇_u`` terms with a feedback gain ``u = ū + K (x − μ)``) is what is computed.
Covariances are stored as their lower-triangular entries (``vech``), without duplicates.

Uncertain parameters (a disturbance forecast ``p_k ~ N(p̄_k, Σ_P)``, correlated over the
stages) add, with ``E_k = ∂(f + B μ_d)/∂p`` at stage ``k``, the sensitivity recursion

    G_0 = 0,   G_{k+1} = A_k G_k + E_k S_k,   Σ^x_k += G_k Σ_P G_kᵀ,

where ``S_k`` picks stage ``k``'s parameters out of the stacked vector: the parameter
error is independent of the noise and of the learned model's error, so the two parts
add (:meth:`CovariancePropagation.rollout_from_terms`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from bayesmpc.control.compile import BufferedFunction

MismatchBatch = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Learned terms at feature columns ``Z`` (nz, N): means (nd, N), Jacobians (nd·nz, N,
column-major nd × nz per column) and latent variances (nd, N), e.g.
:meth:`~bayesmpc.IndependentOutputs.batch_terms`."""

PlanTerms = Callable[..., tuple[np.ndarray, ...]]
"""``(X, U, P) -> (mean_d, jac_d, z, var_d, A, E)``, see
:meth:`CovariancePropagation.plan_terms`."""


class BatchedPlanTerms:
    """Plan terms whose learned part is a batched NumPy evaluation (``mismatch_batch``):
    compiled features, the batch at all stages, compiled nominal Jacobians."""

    def __init__(
        self, features: BufferedFunction, batch: MismatchBatch, jacobians: BufferedFunction
    ) -> None:
        self.features, self.batch, self.jacobians = features, batch, jacobians

    def __call__(self, X: np.ndarray, U: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, ...]:
        (Z,) = self.features(X, U)
        mean_d, jac_d, var_d = (np.asarray(a, dtype=float) for a in self.batch(Z))
        A, E = self.jacobians(X, U, P, jac_d)
        return mean_d, jac_d, Z, var_d, A, E


def vech_indices(n: int) -> list[tuple[int, int]]:
    """(row, col) pairs of the lower triangle of an ``n`` × ``n`` matrix, column by column.

    The order of a covariance's ``vech`` in :class:`CovariancePropagation` and the
    MPC's predicted covariances: entry ``k`` of the vector is the matrix entry
    ``vech_indices(n)[k]``.

    Example
    -------
    >>> from bayesmpc import vech_indices
    >>> vech_indices(2)
    [(0, 0), (1, 0), (1, 1)]
    >>> [vech_indices(2).index((i, i)) for i in range(2)]  # where the variances are
    [0, 2]
    """
    return [(i, j) for j in range(n) for i in range(j, n)]


def vech(M: ca.SX | np.ndarray) -> ca.SX:
    """Lower-triangular entries of a symmetric matrix, as a column."""
    n = M.shape[0]
    return ca.vertcat(*[M[i, j] for i, j in vech_indices(n)])


def sym_from_vech(v: ca.SX | ca.MX, n: int) -> ca.SX | ca.MX:
    """Symmetric n×n matrix from its ``vech``."""
    rows = [[None] * n for _ in range(n)]
    for k, (i, j) in enumerate(vech_indices(n)):
        rows[i][j] = v[k]
        rows[j][i] = v[k]
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


@dataclass(frozen=True)
class CovariancePropagation:
    """One step of the linearized mean/covariance recursion of a hybrid model.

    ``mismatch(z) -> (mean, var)`` is the learned model (latent variance) on the
    features ``z = features(x, u)``; ``B`` maps its outputs to the states;
    ``sigma_w`` is the process-noise covariance diagonal in the mismatch space
    (units squared); ``K`` an optional linear feedback gain (nu × nx, input units per
    state unit), zero by default. Covariances are stored as ``vech`` (the lower
    triangle, column by column) in the states' units squared. ``mismatch_batch`` and
    ``mismatch_gradient`` are faster forms of the learned terms along a plan (see
    :class:`~bayesmpc.HybridModel` and :meth:`plan_terms`).

    Example
    -------
    For ``x⁺ = 0.9 x + 0.5 u + d + w`` with a learned variance 0.01 and ``Σ^w = 0.01``,
    ``Σ⁺ = 0.9² Σ + 0.01 + 0.01``:

    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import CovariancePropagation, state_features
    >>> x, u, p, z = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p"), ca.SX.sym("z")
    >>> nominal = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
    >>> learned = ca.Function("d", [z], [0 * z, 0.01 + 0 * z], ["x"], ["mean", "var"])
    >>> prop = CovariancePropagation(nominal, learned, np.eye(1), np.array([0.01]),
    ...                              state_features(1, 1))
    >>> round(float(prop.function()(0.0, 0.0, 0.0, 0.04)), 6)  # 0.81 * 0.04 + 0.02
    0.0524
    """

    nominal: ca.Function
    mismatch: ca.Function
    B: np.ndarray
    sigma_w: np.ndarray
    feature_map: ca.Function
    K: np.ndarray | None = None
    variance_floor: float = 1e-9
    mismatch_batch: MismatchBatch | None = None
    mismatch_gradient: ca.Function | None = None

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.nominal.size1_in(0)

    @property
    def n_vech(self) -> int:
        """Number of stored covariance entries."""
        return self.nx * (self.nx + 1) // 2

    def vech_scale(self, x_scale: np.ndarray) -> np.ndarray:
        """Scale of each stored entry: x_scale_i * x_scale_j."""
        return np.array([x_scale[i] * x_scale[j] for i, j in vech_indices(self.nx)])

    def std_of(self, sigma_vech: ca.SX, i: int) -> ca.SX:
        """Standard deviation of state ``i`` (smoothly floored, so differentiable at 0)."""
        k = vech_indices(self.nx).index((i, i))
        return ca.sqrt(sigma_vech[k] + self.variance_floor)

    def step(self, x: ca.SX, u: ca.SX, p: ca.SX, sigma_vech: ca.SX) -> ca.SX:
        """``vech`` of Σ^x at the next step, from mean ``(x, u)`` and ``vech`` Σ^x."""
        return self.function()(x, u, p, sigma_vech)

    def function(self) -> ca.Function:
        """The recursion as a CasADi function ``(x, u, p, vech Σ) -> vech Σ⁺`` (built once)."""
        cached = self.__dict__.get("_function")
        if cached is not None:
            return cached
        n, nu, npar = self.nx, self.nominal.size1_in(1), self.nominal.size1_in(2)
        x, u, p = ca.SX.sym("x", n), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        sv = ca.SX.sym("sigma", self.n_vech)
        S = sym_from_vech(sv, n)
        z = self.feature_map(x, u)
        mean_d, var_d = self.mismatch(z)
        B = ca.DM(self.B)
        f = self.nominal(x, u, p)
        g = f + B @ mean_d  # the hybrid mean; its Jacobians are A = ∇f + B ∇μ_d ∇z
        A = ca.jacobian(g, x)
        if self.K is not None:
            A = A + ca.jacobian(g, u) @ ca.DM(self.K)
        noise = ca.diag(var_d + ca.DM(self.sigma_w))
        S_next = A @ S @ A.T + B @ noise @ B.T
        fn = ca.Function(
            "sigma_step", [x, u, p, sv], [vech(S_next)], ["x", "u", "p", "sigma"], ["sigma_next"]
        )
        object.__setattr__(self, "_function", fn)
        return fn

    def plan_terms(self, horizon: int, jit: bool = False) -> PlanTerms:
        """Per-stage terms along a plan, one batched call (optionally JIT-compiled).

        ``(X (nx,N), U (nu,N), P (np,N)) -> (mean_d (nd,N), jac_d (nd·nz,N), z (nz,N),
        var_d (nd,N), A (nx·nx,N), E (nx·np,N))``: the learned mean, its Jacobian with
        respect to the features, the features, the learned (latent) variance, the
        closed-loop state Jacobian ``A = ∇_x (f + B μ_d)`` (+ ``∇_u (…) K``) and the
        parameter Jacobian ``E = ∂f/∂p``, column-major. ``P`` may also be one column,
        the same parameters at every stage.

        With ``mismatch_batch`` the learned terms are its NumPy evaluation at all
        stages at once (matrix products), between two compiled calls (the features;
        the nominal Jacobians); otherwise one SX stage with the learned model inlined is
        mapped, so that a compiled version loops over the stages in C, with the Jacobian
        from ``mismatch_gradient`` if given, else by differentiating the mismatch.
        """
        key = f"_plan_terms_{horizon}_{jit}"
        cached = self.__dict__.get(key)
        if cached is not None:
            return cached
        from bayesmpc.control.compile import maybe_jit

        n, nu, npar = self.nx, self.nominal.size1_in(1), self.nominal.size1_in(2)
        x, u, p = ca.SX.sym("x", n), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        z = self.feature_map(x, u)
        nd, nz = self.B.shape[1], z.numel()
        fn: PlanTerms
        if self.mismatch_batch is not None:
            jac = ca.SX.sym("jac", nd * nz)
            features = ca.Function("plan_features", [x, u], [z]).map(horizon)
            jacobians = ca.Function(
                "plan_jacobians",
                [x, u, p, jac],
                self._stage_jacobians(x, u, p, ca.reshape(jac, nd, nz)),
            ).map(horizon)
            fn = BatchedPlanTerms(
                BufferedFunction(maybe_jit(features, jit)),
                self.mismatch_batch,
                BufferedFunction(maybe_jit(jacobians, jit)),
            )
        else:
            if self.mismatch_gradient is not None:
                mean_d, var_d, jac_d = self.mismatch_gradient(z)
            else:
                zs = ca.SX.sym("z", nz)
                mean_s, var_s = self.mismatch(zs)
                jac_s = ca.jacobian(mean_s, zs)
                mean_d, jac_d, var_d = ca.Function("learned", [zs], [mean_s, jac_s, var_s])(z)
            stage = ca.Function(
                "plan_stage",
                [x, u, p],
                [mean_d, ca.vec(jac_d), z, var_d, *self._stage_jacobians(x, u, p, jac_d)],
            )
            fn = BufferedFunction(maybe_jit(stage.map(horizon), jit))  # NumPy I/O
        object.__setattr__(self, key, fn)
        return fn

    def _stage_jacobians(self, x: ca.SX, u: ca.SX, p: ca.SX, J: ca.SX) -> tuple[ca.SX, ca.SX]:
        """``vec A`` (closed-loop state Jacobian, with ``K``) and ``vec ∂f/∂p`` of one
        stage, for a learned-mean Jacobian ``J`` (nd × nz) with respect to the features."""
        z, f, B = self.feature_map(x, u), self.nominal(x, u, p), ca.DM(self.B)
        A = ca.jacobian(f, x) + B @ J @ ca.jacobian(z, x)
        if self.K is not None:
            A = A + (ca.jacobian(f, u) + B @ J @ ca.jacobian(z, u)) @ ca.DM(self.K)
        return ca.vec(A), ca.vec(ca.jacobian(f, p))

    def rollout_function(
        self, horizon: int, n_params: int = 0, jit: bool = False
    ) -> BufferedFunction:
        """The covariance recursion along a plan from its per-stage terms, built once.

        ``(A (nx·nx, N), var_d (nd, N), vech Σ_0) -> vech Σ_0..N (n_vech, N+1)``; with
        ``n_params > 0`` also ``E (nx·np, N)`` and ``Σ_P (N·np, N·np)`` as inputs and the
        parameters' share added: with ``C_k = Cov(x_k, p)`` (nx × N·np, zero at k = 0),

            C_{k+1} = A_k C_k + E_k Σ_P[k, :],
            P_{k+1} = A_k P_k A_kᵀ + A_k c_k E_kᵀ + E_k c_kᵀ A_kᵀ + E_k Σ_P[k, k] E_kᵀ,

        ``c_k = C_k[:, k]`` (the state's covariance with the stage's own parameter), which
        is ``G_k Σ_P G_kᵀ`` for ``x_k = … + G_k p`` at O(N²) instead of O(N³) operations.
        One expanded SX function (no per-stage Python loop at run time), compiled with
        ``jit``.
        """
        key = f"_rollout_{horizon}_{n_params}_{jit}"
        cached = self.__dict__.get(key)
        if cached is not None:
            return cached
        n, nd, N, q = self.nx, self.B.shape[1], horizon, n_params
        A = ca.SX.sym("A", n * n, N)
        var = ca.SX.sym("var_d", nd, N)
        s0 = ca.SX.sym("sigma0", self.n_vech)
        E = ca.SX.sym("E", n * q, N)
        SP = ca.SX.sym("param_cov", N * q, N * q)
        B = ca.DM(self.B)
        S = sym_from_vech(s0, n)
        C = ca.SX.zeros(n, N * q)  # Cov(x_k, p)
        P = ca.SX.zeros(n, n)  # the parameters' share of Σ_k
        out = [s0]
        for k in range(N):
            Ak = ca.reshape(A[:, k], n, n)
            S = Ak @ S @ Ak.T + B @ ca.diag(var[:, k] + ca.DM(self.sigma_w)) @ B.T
            if q:
                blk = slice(k * q, (k + 1) * q)
                Ek = ca.reshape(E[:, k], n, q)
                cross = Ak @ C[:, blk] @ Ek.T
                P = Ak @ P @ Ak.T + cross + cross.T + Ek @ SP[blk, blk] @ Ek.T
                C = Ak @ C + Ek @ SP[blk, :]
                out.append(vech(S + P))
            else:
                out.append(vech(S))
        inputs = [A, var, s0, E, SP] if q else [A, var, s0]
        from bayesmpc.control.compile import maybe_jit

        fn = ca.Function("sigma_rollout", inputs, [ca.horzcat(*out)]).expand()
        fn = BufferedFunction(maybe_jit(fn, jit))
        object.__setattr__(self, key, fn)
        return fn

    def rollout_from_terms(
        self,
        A: np.ndarray,
        var_d: np.ndarray,
        sigma0_vech: np.ndarray,
        E: np.ndarray | None = None,
        param_cov: np.ndarray | None = None,
        jit: bool = False,
    ) -> np.ndarray:
        """Σ_0..N (N+1, n_vech) from per-stage ``A`` (nx·nx, N) and ``var_d`` (nd, N).

        With ``E`` (nx·np, N) and ``param_cov`` (N·np, N·np, stage-major) the
        covariance of uncertain, correlated stage parameters is added. ``jit`` compiles
        the recursion (:meth:`rollout_function`).
        """
        N = A.shape[1]
        if E is None or param_cov is None or not np.asarray(param_cov).any():
            return self.rollout_function(N, jit=jit)(A, var_d, sigma0_vech)[0].T
        fn = self.rollout_function(N, E.shape[0] // self.nx, jit)
        return fn(A, var_d, sigma0_vech, E, param_cov)[0].T
