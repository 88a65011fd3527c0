"""The variables and constraints of the RTI's quadratic program.

Every QP plugin but HPIPM takes the QP in the NLP's own order: ``v = w`` and nothing is
substituted. HPIPM needs an OCP-structured QP: variables ``[x_0 u_0 x_1 u_1 … x_N]``,
constraints ``[gap_0 con_0 gap_1 con_1 … con_N]`` and a Hessian that is block diagonal
by stage. :func:`stage_structure` derives that from the transcription's layout (see
:mod:`bayesmpc.control.rti`), and :func:`qp_space` writes the NLP's constraints,
gradient and Hessian in those variables.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class StageStructure:
    """A stage-wise reordering of an OCP's QP, as HPIPM needs it.

    The QP variables are ``v = [w; extra]`` permuted by ``var_order``; ``extra`` are
    copies of entries ``copy_of`` of ``w`` (the terminal slacks and the earlier
    stage's variables of cross-stage Hessian couplings), tied by the equality rows
    ``w[copy_of] − extra = 0`` appended after the NLP's constraints. ``con_order``
    permutes ``[g; those rows]``. ``nx, nu, ng`` are HPIPM's per-stage dimensions.
    """

    var_order: np.ndarray
    con_order: np.ndarray
    copy_of: np.ndarray
    coupling: dict[int, int]  # w index (earlier stage) -> extra index of its copy
    N: int
    nx: list[int]
    nu: list[int]
    ng: list[int]


def _stage_blocks(layout) -> tuple[np.ndarray, np.ndarray]:
    """Stage and role (0 = state, 1 = control) of every NLP variable."""
    N = layout.u.shape[0]
    stage = np.full(layout.n_w, -1)
    role = np.full(layout.n_w, -1)
    for k in range(N + 1):
        for idx in (layout.x[k], layout.sigma[k]):
            stage[idx], role[idx] = k, 0
        if k < N:
            stage[layout.u[k]], role[layout.u[k]] = k, 1
            stage[layout.s[k]], role[layout.s[k]] = k, 1
        else:
            stage[layout.s[k]], role[layout.s[k]] = k, 0
    if np.any(stage < 0):
        raise ValueError("the layout does not assign every NLP variable to a stage")
    return stage, role


def stage_structure(layout, hessian_sparsity: ca.Sparsity) -> StageStructure:
    """HPIPM's stage-wise ordering of the QP of a transcribed OCP (see the module doc)."""
    N = layout.u.shape[0]
    n_w, n_g = layout.n_w, layout.n_g
    stage, role = _stage_blocks(layout)
    ns = layout.s.shape[1]
    # Hessian couplings across stages: i in stage k, j in stage k - 1
    rows, cols = hessian_sparsity.get_triplet()
    coupled = set()
    for i, j in zip(rows, cols, strict=True):
        si, sj = stage[i], stage[j]
        if si == sj:
            continue
        if abs(si - sj) != 1:
            raise ValueError(
                f"the Hessian couples stages {sj} and {si}: HPIPM needs consecutive stages"
            )
        coupled.add(j if sj < si else i)
    coupled_sorted = sorted(coupled, key=lambda j: (stage[j], j))
    # extras: terminal-slack copies (controls of stage N-1), coupling copies (states)
    copy_of = [int(i) for i in layout.s[N]] + coupled_sorted
    n_extra = len(copy_of)
    coupling = {j: ns + m for m, j in enumerate(coupled_sorted)}
    # the terminal slack is the state; its copy the control that feeds it
    term_copy = {int(i): m for m, i in enumerate(layout.s[N])}
    var_order, con_order = [], []
    nx, nu, ng = [], [], []
    n_rows_extra = n_g + np.arange(n_extra)
    for k in range(N + 1):
        states = [i for i in range(n_w) if stage[i] == k and role[i] == 0]
        states += [n_w + coupling[j] for j in coupled_sorted if stage[j] == k - 1]
        controls = [i for i in range(n_w) if stage[i] == k and role[i] == 1]
        if k == N - 1:
            controls += [n_w + m for m in term_copy.values()]
        var_order += states + controls
        nx.append(len(states))
        nu.append(len(controls))  # HPIPM's interface wants N + 1 entries, the last 0
        if k < N:
            gap = list(layout.g_dyn[k])
            if k == N - 1:
                gap += [int(n_rows_extra[m]) for m in term_copy.values()]
            gap += [int(n_rows_extra[coupling[j]]) for j in coupled_sorted if stage[j] == k]
            con_order += gap
        con = [*layout.g_soft_lo[k], *layout.g_soft_hi[k]]
        con_order += [int(r) for r in con]
        ng.append(len(con))
    # a terminal-slack row reads w[s_N] - extra = 0: the state is w[s_N] (stage N),
    # the control is the extra (stage N-1). Rows for copies read w[j] - extra = 0 with
    # w[j] in stage k and the extra a state of stage k + 1.
    return StageStructure(
        var_order=np.array(var_order, dtype=int),
        con_order=np.array(con_order, dtype=int),
        copy_of=np.array(copy_of, dtype=int),
        coupling=coupling,
        N=N,
        nx=nx,
        nu=nu,
        ng=ng,
    )


@dataclass(frozen=True)
class QPSpace:
    """The NLP in the QP's variables ``v`` and parameters ``P``, as SX expressions.

    ``g``, ``J = ∂g/∂v``, ``grad``, ``H`` (Gauss–Newton: the objective's Hessian) and
    ``f`` are functions of ``(V, P)``; with ``identity`` (no reordering) ``V`` and ``P``
    are the NLP's own symbols. The index arrays translate between the two orders:
    ``pos_w[i]`` is the position of ``w_i`` in ``v``, ``src[j]`` the NLP variable that
    ``v_j`` copies, ``is_copy`` marks the extras, ``g_pos_g[i]`` the QP row of ``g_i``.
    """

    V: ca.SX
    P: ca.SX
    g: ca.SX
    J: ca.SX
    grad: ca.SX
    H: ca.SX
    f: ca.SX
    hessian_constant: bool  # H depends on neither w nor p
    structure: StageStructure | None
    identity: bool
    pos_w: np.ndarray
    src: np.ndarray
    is_copy: np.ndarray
    g_pos_g: np.ndarray

    @property
    def n_v(self) -> int:
        """Number of QP variables (the NLP's and the copies)."""
        return int(self.V.numel())

    @property
    def n_a(self) -> int:
        """Number of QP constraint rows (the NLP's and those tying the copies)."""
        return int(self.g.numel())


def qp_space(nlp: dict, layout=None, structured: bool = False) -> QPSpace:
    """The NLP ``{'x', 'p', 'f', 'g'}`` (SX) in the QP's variables: its own order, or
    HPIPM's stage-wise one (``structured``, which needs the transcription's ``layout``).

    Without a reordering nothing is substituted, which saves most of the build time of
    a large NLP (an exact GP inlined in every stage).
    """
    w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
    n_w, n_g = w.numel(), g.numel()
    H = ca.hessian(f, w)[0]  # Gauss–Newton: objective only
    constant = not (ca.depends_on(H, w) or ca.depends_on(H, p))
    if structured:
        st = stage_structure(layout, H.sparsity())
        copy_of, var_order, con_order = st.copy_of, st.var_order, st.con_order
        n_term = layout.s.shape[1]
    else:
        st, n_term = None, 0
        copy_of = np.zeros(0, dtype=int)
        var_order, con_order = np.arange(n_w), np.arange(n_g)
    n_e = copy_of.size
    n_v = n_w + n_e
    # v = [w; extra][var_order]; pos[i] = position of [w; extra]_i in v
    pos = np.empty(n_v, dtype=int)
    pos[var_order] = np.arange(n_v)
    pos_w = pos[:n_w]
    g_pos = np.empty(n_g + n_e, dtype=int)  # rows of the extras: w[copy_of] - extra = 0
    g_pos[con_order] = np.arange(n_g + n_e)
    reordered = bool(n_e) or not np.array_equal(var_order, np.arange(n_w))
    reordered = reordered or not np.array_equal(con_order, np.arange(n_g))
    indices = dict(
        structure=st,
        identity=not reordered,
        pos_w=pos_w,
        src=np.concatenate([np.arange(n_w), copy_of])[var_order],
        is_copy=var_order >= n_w,
        g_pos_g=g_pos[:n_g],
        hessian_constant=constant,
    )
    if not reordered:
        g_v, grad_v, H_v, f_v = g, ca.gradient(f, w), H, f
        return QPSpace(V=w, P=p, g=g_v, J=ca.jacobian(g_v, w), grad=grad_v, H=H_v, f=f_v, **indices)
    V, P = ca.SX.sym("v", n_v), ca.SX.sym("p", p.numel())
    wv = V[pos_w.tolist()]
    extra_v = V[pos[n_w:].tolist()] if n_e else ca.SX(0, 1)
    # w[j] - copy for coupling copies (the copy is the next stage's state), and
    # copy - w[s_N] for the terminal slack (w[s_N] is the next stage's state)
    sign = ca.DM(np.where(np.arange(n_e) < n_term, -1.0, 1.0))
    rows_extra = sign * (wv[copy_of.tolist()] - extra_v) if n_e else ca.SX(0, 1)
    g_v = ca.vertcat(ca.substitute(g, w, wv), rows_extra)[con_order.tolist()]
    grad_v = ca.SX.zeros(n_v)
    grad_v[pos_w.tolist()] = ca.substitute(ca.gradient(f, w), w, wv)
    # Hessian in v-space: couplings moved onto the copies of the earlier stage
    H_v = ca.SX(n_v, n_v)
    Hs = ca.substitute(H, w, wv)
    stage = _stage_blocks(layout)[0] if structured else None
    coupling = st.coupling if st is not None else {}
    for nz, (i, j) in enumerate(zip(*H.sparsity().get_triplet(), strict=True)):
        a, b = int(i), int(j)
        if stage is not None and stage[a] != stage[b]:
            if stage[a] < stage[b]:
                a = n_w + coupling[a]
            else:
                b = n_w + coupling[b]
        H_v[int(pos[a]), int(pos[b])] = Hs.nz[nz]
    J_v = ca.jacobian(g_v, V)
    f_v = ca.substitute(f, w, wv)
    g_v, J_v, grad_v, H_v, f_v = ca.substitute([g_v, J_v, grad_v, H_v, f_v], [p], [P])
    return QPSpace(V=V, P=P, g=g_v, J=J_v, grad=grad_v, H=H_v, f=f_v, **indices)
