"""Hybrid models ``x⁺ = f(x, u, p) + B (d(x, u) + w)`` with a learned mismatch ``d``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from bayesmpc.control.propagation import CovariancePropagation, MismatchBatch


def state_features(nx: int, nu: int) -> ca.Function:
    """Feature map ``(x, u) -> x``: the learned model sees the states only.

    Example
    -------
    >>> from bayesmpc import state_features
    >>> features = state_features(nx=2, nu=1)
    >>> features([1.0, 2.0], [3.0]).full().ravel().tolist()
    [1.0, 2.0]
    """
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    return ca.Function("features", [x, u], [x], ["x", "u"], ["z"])


def state_input_features(nx: int, nu: int) -> ca.Function:
    """Feature map ``(x, u) -> (x, u)``."""
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    return ca.Function("features", [x, u], [ca.vertcat(x, u)], ["x", "u"], ["z"])


@dataclass(frozen=True)
class HybridModel:
    """Nominal step ``f``, a learned mismatch ``x ↦ (mean, var)`` and the input map ``B``.

    ``mismatch`` is a CasADi function of the features (e.g. from
    :meth:`IndependentOutputs.to_casadi`) returning a mean (in the units of the state
    corrections) and a latent variance (those units squared); ``feature_map(x, u)``
    builds the features; ``sigma_w`` is the diagonal of Σ^w (process-noise variances in
    the mismatch space, units squared). ``B`` (nx × nd) maps the mismatch to the states.
    ``mismatch_batch`` (optional, e.g. :meth:`IndependentOutputs.batch_terms`) gives
    the same mean, its Jacobian and the variance at many feature columns at once, on
    NumPy arrays (``bayesmpc.control.propagation.MismatchBatch``): the MPC then
    evaluates the learned terms along its plan with it (much faster for an exact GP of
    hundreds of points, whose CasADi expression spells out every scalar product).
    ``mismatch_gradient`` (optional, e.g. :meth:`IndependentOutputs.to_casadi_with_gradient`)
    is ``z -> (mean, var, jac (nd × nz))``: the mismatch with the Jacobian of its mean,
    which the plan terms then take instead of differentiating ``mismatch`` (for the BNN
    about 3x cheaper). ``mismatch_mean`` (optional, e.g.
    :meth:`IndependentOutputs.to_casadi_mean`) is ``z -> mean`` alone: :meth:`mean_step`,
    the model an NLP inlines, takes it instead of ``mismatch`` (an exact GP's mean is
    O(n) to build, its variance O(n²)).

    Example
    -------
    A scalar model ``x⁺ = 0.9 x + 0.5 u + p`` corrected by a learned ``d(x) = 0.1 x``
    (here a fixed CasADi function in place of a fitted :class:`IndependentOutputs`):

    >>> import casadi as ca
    >>> import numpy as np
    >>> from bayesmpc import HybridModel, state_features
    >>> x, u, p, z = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p"), ca.SX.sym("z")
    >>> nominal = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u + p])
    >>> learned = ca.Function("d", [z], [0.1 * z, 0.01 + 0 * z], ["x"], ["mean", "var"])
    >>> model = HybridModel(nominal, learned, np.eye(1), np.array([1e-4]), state_features(1, 1))
    >>> float(model.mean_step()(1.0, 0.0, 0.0))  # 0.9 + 0.1
    1.0
    """

    nominal: ca.Function
    mismatch: ca.Function
    B: np.ndarray
    sigma_w: np.ndarray
    feature_map: ca.Function
    mismatch_batch: MismatchBatch | None = None
    mismatch_gradient: ca.Function | None = None
    mismatch_mean: ca.Function | None = None

    def __post_init__(self) -> None:
        nx, nu = self.nominal.size1_in(0), self.nominal.size1_in(1)
        B = np.atleast_2d(np.asarray(self.B, dtype=float))
        nd = self.mismatch.size1_out(0)
        if B.shape != (nx, nd):
            raise ValueError(f"B must have shape ({nx}, {nd}), got {B.shape}")
        object.__setattr__(self, "B", B)
        sw = np.asarray(self.sigma_w, dtype=float).ravel()
        if sw.size != nd or np.any(sw < 0):
            raise ValueError(f"sigma_w must be {nd} variances >= 0, got {sw}")
        object.__setattr__(self, "sigma_w", sw)
        if self.feature_map.size1_out(0) != self.mismatch.size1_in(0):
            raise ValueError("feature_map output size must match the mismatch model's input size")
        if self.feature_map.size1_in(0) != nx or self.feature_map.size1_in(1) != nu:
            raise ValueError("feature_map must take (x, u) of the nominal model's sizes")
        if self.mismatch_batch is not None and not callable(self.mismatch_batch):
            raise TypeError(
                "mismatch_batch must be a callable Z (ndarray) -> (mean, jac, var) or None, got "
                f"{type(self.mismatch_batch).__name__}"
            )
        grad = self.mismatch_gradient
        if grad is not None:
            nz = self.mismatch.size1_in(0)
            shapes = (
                [grad.size_out(i) for i in range(grad.n_out())]
                if isinstance(grad, ca.Function) and grad.n_in() == 1
                else None
            )
            if shapes != [(nd, 1), (nd, 1), (nd, nz)]:
                raise ValueError(
                    "mismatch_gradient must be a CasADi function z -> (mean, var, jac) with "
                    f"shapes ({nd}, 1), ({nd}, 1), ({nd}, {nz}), got "
                    f"{shapes if shapes is not None else type(grad).__name__}"
                )

        mean = self.mismatch_mean
        if mean is not None:
            nz = self.mismatch.size1_in(0)
            shapes = (
                (mean.size_in(0), mean.size_out(0))
                if isinstance(mean, ca.Function) and mean.n_in() == 1 and mean.n_out() == 1
                else None
            )
            if shapes != ((nz, 1), (nd, 1)):
                raise ValueError(
                    f"mismatch_mean must be a CasADi function z ({nz}, 1) -> mean ({nd}, 1), "
                    f"got {shapes if shapes is not None else type(mean).__name__}"
                )

    @classmethod
    def from_learned(
        cls,
        nominal: ca.Function,
        learned: Any,
        B: np.ndarray,
        sigma_w: np.ndarray,
        feature_map: ca.Function,
        caution: bool = False,
    ) -> HybridModel:
        """A hybrid model of a fitted :class:`~bayesmpc.IndependentOutputs` ``learned``,
        with its fast forms wired in.

        ``mismatch`` is ``learned.to_casadi(caution=caution)`` (latent variance),
        ``mismatch_mean`` its :meth:`~bayesmpc.IndependentOutputs.to_casadi_mean`,
        ``mismatch_batch`` its :meth:`~bayesmpc.IndependentOutputs.batch_terms` where that
        is the faster form (:attr:`~bayesmpc.IndependentOutputs.fast_batch`, and not with
        ``caution``), and otherwise ``mismatch_gradient`` its
        :meth:`~bayesmpc.IndependentOutputs.to_casadi_with_gradient` (the BNN's
        closed-form Jacobian). A GP of fewer points, as in the tutorial, gains nothing
        from it over ``to_casadi``.

        Example
        -------
        >>> import casadi as ca
        >>> import numpy as np
        >>> from bayesmpc import ExactGP, HybridModel, IndependentOutputs, state_features
        >>> X = np.linspace(0.0, 1.0, 20)[:, None]
        >>> gp = IndependentOutputs([ExactGP(n_restarts=0).fit(X, 0.1 * X[:, 0])], ("x",))
        >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p")
        >>> nominal = ca.Function("f", [x, u, p], [0.9 * x + 0.5 * u])
        >>> model = HybridModel.from_learned(nominal, gp, np.eye(1), [1e-4], state_features(1, 1))
        >>> round(float(model.mean_step()(1.0, 0.0, 0.0)), 3)  # 0.9 + 0.1
        1.0
        """
        batch = learned.fast_batch and not caution
        return cls(
            nominal=nominal,
            mismatch=learned.to_casadi(include_noise=False, caution=caution),
            B=B,
            sigma_w=sigma_w,
            feature_map=feature_map,
            mismatch_batch=learned.batch_terms if batch else None,
            mismatch_gradient=(
                None
                if batch
                else learned.to_casadi_with_gradient(include_noise=False, caution=caution)
            ),
            mismatch_mean=learned.to_casadi_mean(),
        )

    @classmethod
    def known(cls, nominal: ca.Function, B: np.ndarray, sigma_w: np.ndarray) -> HybridModel:
        """A model with nothing learned: ``x⁺ = f(x, u, p) + B w``, ``w ~ N(0, diag σ_w)``.

        For a known plant whose uncertainty is additive Gaussian noise (``B`` is nx × nw,
        ``sigma_w`` the nw variances in the squared units of ``w``), so that
        :meth:`propagation` gives the stochastic MPC its covariance recursion (exact for
        a linear ``f``). Uncertain parameters ``p`` enter through a disturbance model.

        Example
        -------
        >>> x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p", 0)
        >>> f = ca.Function("f", [x, u, p], [ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u)])
        >>> model = HybridModel.known(f, B=np.array([[0.0], [1.0]]), sigma_w=np.array([1e-4]))
        >>> model.n_mismatch
        1
        """
        nx, nu = nominal.size1_in(0), nominal.size1_in(1)
        B = np.atleast_2d(np.asarray(B, dtype=float))
        nd = B.shape[1]
        z = ca.SX.sym("z", nx)
        nothing = ca.Function(
            "nothing_learned", [z], [ca.SX.zeros(nd), ca.SX.zeros(nd)], ["z"], ["mean", "var"]
        )
        return cls(nominal, nothing, B, sigma_w, state_features(nx, nu))

    def mean_step(self) -> ca.Function:
        """``(x, u, p) -> f(x, u, p) + B μ_d(features(x, u))`` (the certainty-equivalent
        model), with ``mismatch_mean`` if given. Built once per model."""
        cached = self.__dict__.get("_mean_step")
        if cached is not None:
            return cached
        nx, nu, npar = (self.nominal.size1_in(i) for i in range(3))
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        z = self.feature_map(x, u)
        mean_d = self.mismatch_mean(z) if self.mismatch_mean is not None else self.mismatch(z)[0]
        x_next = self.nominal(x, u, p) + ca.DM(self.B) @ mean_d
        fn = ca.Function("hybrid_step", [x, u, p], [x_next], ["x", "u", "p"], ["x_next"])
        object.__setattr__(self, "_mean_step", fn)
        return fn

    @property
    def n_features(self) -> int:
        """Size of the learned model's input."""
        return self.mismatch.size1_in(0)

    @property
    def n_mismatch(self) -> int:
        """Number of learned outputs."""
        return self.mismatch.size1_out(0)

    def affine_step(self) -> ca.Function:
        """``(x, u, p, mean_bar, jac_bar, z_bar) -> f(x,u,p) + B (mean_bar + J (z - z_bar))``.

        The hybrid model with the learned mean replaced by its first-order Taylor
        expansion around the features ``z_bar`` (``jac_bar`` column-major, nd × nz).
        Built once per model.
        """
        cached = self.__dict__.get("_affine_step")
        if cached is not None:
            return cached
        nx, nu, npar = (self.nominal.size1_in(i) for i in range(3))
        nd, nz = self.n_mismatch, self.n_features
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        mb, jb, zb = ca.SX.sym("m", nd), ca.SX.sym("j", nd * nz), ca.SX.sym("z", nz)
        J = ca.reshape(jb, nd, nz)
        d = mb + J @ (self.feature_map(x, u) - zb)
        x_next = self.nominal(x, u, p) + ca.DM(self.B) @ d
        fn = ca.Function(
            "affine_hybrid_step",
            [x, u, p, mb, jb, zb],
            [x_next],
            ["x", "u", "p", "mean", "jac", "z"],
            ["x_next"],
        )
        object.__setattr__(self, "_affine_step", fn)
        return fn

    def propagation(self, K: np.ndarray | None = None) -> CovariancePropagation:
        """The linearized covariance recursion of this model (optional feedback gain ``K``)."""
        return CovariancePropagation(
            nominal=self.nominal,
            mismatch=self.mismatch,
            B=self.B,
            sigma_w=self.sigma_w,
            feature_map=self.feature_map,
            K=K,
            mismatch_batch=self.mismatch_batch,
            mismatch_gradient=self.mismatch_gradient,
        )
