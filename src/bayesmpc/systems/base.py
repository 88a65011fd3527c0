"""Dynamical systems described by CasADi expressions, and their discretization.

A :class:`System` is a continuous-time ODE ``dx/dt = rhs(x, u, p)`` with named
states, inputs and parameters. Time is in the system's own unit (days, seconds, ...).
Nothing here knows any particular system.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from bayesmpc.validation import as_finite_array, check_choice, check_int, check_positive

DISCRETIZATION_METHODS = ("rk4", "euler")
REFERENCE_INTEGRATORS = ("cvodes", "idas", "rk", "collocation")


@dataclass(frozen=True)
class System:
    """A continuous-time ODE with named states, inputs and parameters.

    ``rhs`` is a CasADi function ``(x, u, p) -> dx/dt`` with column-vector arguments;
    ``dx/dt`` is in state units per time unit of the system (bayesmpc attaches no unit
    to time: pick one and use it for every ``dt``).

    Example
    -------
    A tank with level ``h`` (m), inflow ``q`` and an unmeasured extra inflow ``d``
    (both m/min) and an outflow of 0.5 h per minute:

    >>> import casadi as ca
    >>> from bayesmpc import System
    >>> h, q, d = ca.SX.sym("h"), ca.SX.sym("q"), ca.SX.sym("d")
    >>> tank = System.from_expressions(
    ...     "tank", h, q, d, q + d - 0.5 * h, states=["h"], inputs=["q"], params=["d"]
    ... )
    >>> tank.nx, tank.nu, tank.np
    (1, 1, 1)
    >>> float(tank.rhs(1.0, 0.2, 0.0))  # dh/dt in m/min at h = 1 m, q = 0.2 m/min
    -0.3
    """

    name: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    params: tuple[str, ...]
    rhs: ca.Function

    @classmethod
    def from_expressions(
        cls,
        name: str,
        x: ca.SX,
        u: ca.SX,
        p: ca.SX,
        dxdt: ca.SX,
        states: Sequence[str],
        inputs: Sequence[str],
        params: Sequence[str] = (),
    ) -> System:
        """Build a system from SX symbols and the right-hand-side expression."""
        for label, sym, names in (
            ("states", x, states),
            ("inputs", u, inputs),
            ("params", p, params),
        ):
            if sym.numel() != len(names):
                raise ValueError(
                    f"{label} names {tuple(names)} do not match a symbol of size {sym.numel()}"
                )
        if dxdt.numel() != x.numel():
            raise ValueError(
                f"dxdt has {dxdt.numel()} entries, expected one per state ({x.numel()})"
            )
        rhs = ca.Function(f"{name}_rhs", [x, u, p], [dxdt], ["x", "u", "p"], ["dxdt"])
        return cls(name, tuple(states), tuple(inputs), tuple(params), rhs)

    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.states)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.inputs)

    @property
    def np(self) -> int:
        """Number of parameters."""
        return len(self.params)

    def symbols(self) -> tuple[ca.SX, ca.SX, ca.SX]:
        """Fresh SX symbols ``(x, u, p)`` of the right sizes."""
        return ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("p", self.np)


def discretize(system: System, dt: float, method: str = "rk4", substeps: int = 1) -> ca.Function:
    """Fixed-step discretization ``F(x, u, p) -> x_next`` over ``dt`` (system time units).

    The default is classical fourth-order Runge-Kutta with ``substeps`` equal
    substeps and the input and parameters held constant over the interval. The
    result is an expanded SX function, cheap to embed in an NLP.

    Example
    -------
    The decay ``dx/dt = -0.5 x`` over ``dt = 0.1``: the exact answer is
    ``exp(-0.05) = 0.9512294...``.

    >>> import casadi as ca
    >>> from bayesmpc import System, discretize
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    >>> decay = System.from_expressions("decay", x, u, p, -0.5 * x + u, ["x"], ["u"])
    >>> F = discretize(decay, dt=0.1)
    >>> round(float(F(1.0, 0.0, [])), 7)
    0.9512294
    """
    dt = check_positive("dt", dt)
    check_choice("method", method, DISCRETIZATION_METHODS)
    substeps = check_int("substeps", substeps, minimum=1)
    x, u, p = system.symbols()
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        if method == "euler":
            xk = xk + h * system.rhs(xk, u, p)
        else:
            k1 = system.rhs(xk, u, p)
            k2 = system.rhs(xk + h / 2 * k1, u, p)
            k3 = system.rhs(xk + h / 2 * k2, u, p)
            k4 = system.rhs(xk + h * k3, u, p)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(
        f"{system.name}_{method}", [x, u, p], [xk], ["x", "u", "p"], ["x_next"]
    ).expand()


def discretize_linear(
    system: System,
    dt: float,
    x: np.ndarray | None = None,
    u: np.ndarray | None = None,
    p: np.ndarray | None = None,
) -> ca.Function:
    """Exact zero-order-hold discretization of the linearization of ``system`` at a point.

    With ``A, B, E = ∂rhs/∂(x, u, p)`` and the drift ``c = rhs(x̄, ū, p̄)`` at the point
    ``(x̄, ū, p̄)`` (zeros by default), the linearization with ``u`` and ``p`` held over
    each interval of ``dt`` (system time units) is integrated exactly (one matrix
    exponential of ``[[A, B, E, c], [0, 0, 0, 0]] dt``):

        x⁺ = x̄ + A_d (x − x̄) + B_d (u − ū) + E_d (p − p̄) + c_d.

    Returns the affine step ``F(x, u, p) -> x_next`` (an expanded SX function); its
    Jacobians are ``A_d, B_d`` (:func:`bayesmpc.linearize`) and ``E_d``.

    Example
    -------
    >>> import casadi as ca
    >>> from bayesmpc import System, discretize_linear
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    >>> lag = System.from_expressions("lag", x, u, p, -x + u, ["x"], ["u"])
    >>> step = discretize_linear(lag, 0.5)
    >>> round(float(step(1.0, 0.0, [])), 6)  # exp(-0.5)
    0.606531
    """
    from scipy.linalg import expm

    dt = check_positive("dt", dt)
    nx, nu, npar = system.nx, system.nu, system.np
    point = [
        np.zeros(n) if v is None else as_finite_array(name, v, shape=(n,))
        for name, v, n in (("x", x, nx), ("u", u, nu), ("p", p, npar))
    ]
    xs, us, ps = system.symbols()
    f = system.rhs(xs, us, ps)
    jac = ca.Function(
        "linearization", [xs, us, ps], [ca.jacobian(f, v) for v in (xs, us, ps)] + [f]
    )
    A, B, E, c = (np.array(m, dtype=float).reshape(nx, -1) for m in jac(*point))
    n = nx + nu + npar + 1
    M = np.zeros((n, n))
    M[:nx] = np.hstack([A, B, E, c])
    Phi = expm(M * dt)
    Ad, Bd = Phi[:nx, :nx], Phi[:nx, nx : nx + nu]
    Ed, cd = Phi[:nx, nx + nu : nx + nu + npar], Phi[:nx, -1]
    x0, u0, p0 = (ca.DM(v) for v in point)
    x_next = x0 + ca.DM(Ad) @ (xs - x0) + ca.DM(cd)
    if nu:
        x_next += ca.DM(Bd) @ (us - u0)
    if npar:
        x_next += ca.DM(Ed) @ (ps - p0)
    return ca.Function(
        f"{system.name}_zoh", [xs, us, ps], [x_next], ["x", "u", "p"], ["x_next"]
    ).expand()


def reference_integrator(
    system: System,
    dt: float,
    method: str = "cvodes",
    abstol: float = 1e-10,
    reltol: float = 1e-10,
) -> ca.Function:
    """Accurate variable-step integration ``F(x, u, p) -> x_next`` over ``dt``.

    Uses CasADi's ``integrator`` (SUNDIALS CVODES by default) with the input and
    parameters held constant over the interval; ``abstol`` is in state units.
    Intended for simulating plants.

    Example
    -------
    >>> import casadi as ca
    >>> from bayesmpc import System, reference_integrator
    >>> x, u, p = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("p", 0)
    >>> decay = System.from_expressions("decay", x, u, p, -0.5 * x + u, ["x"], ["u"])
    >>> plant = reference_integrator(decay, dt=0.1)
    >>> round(float(plant(1.0, 0.0, [])), 9)  # exp(-0.05)
    0.951229425
    """
    dt = check_positive("dt", dt)
    check_choice("method", method, REFERENCE_INTEGRATORS)
    x, u, p = system.symbols()
    up = ca.vertcat(u, p)
    dae = {"x": x, "p": up, "ode": system.rhs(x, u, p)}
    opts: dict = {}
    if method in ("cvodes", "idas"):
        opts = {"abstol": abstol, "reltol": reltol}
    integ = ca.integrator(f"{system.name}_{method}", method, dae, 0.0, dt, opts)
    xs, us, ps = system.symbols()
    x_next = integ(x0=xs, p=ca.vertcat(us, ps))["xf"]
    return ca.Function(f"{system.name}_ref", [xs, us, ps], [x_next], ["x", "u", "p"], ["x_next"])
