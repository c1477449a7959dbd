"""Chapter 5: task-space synchronization of redundant arms (n joints > m task axes), law (5.16).

    e = x_d - f(q), filter as chapter 4 in R^m,
    J+ = J' (J J')^-1,  N = I - J+ J,
    vartheta = J+ (e_f + e + x_d') + N g(q)                                   (5.9)
    tau = Y th^ + J' (-gamma (k1+1) e_f + gamma k2 e + Gamma ||Y||^2 (e_f + e) + sync terms)

with ``th^`` constant best-guess parameters and, by (5.15),

    Y th = C(q, vartheta) vartheta + F_d vartheta + G + M (J+ a_ref + w)
    a_ref = -(alpha+1) e_f + (k2-1) e - r_f + x_d''
    w = (D_v J+)(e_f + e + x_d') + (D_v N) g + N (D_v g),  v = vartheta

(``W(q) vartheta = M w``, our repair of the garbled (5.13), docs/thesis.md). That is the model's
regressor evaluated at ``(q, vartheta, J+ a_ref + w)``, so ``Y`` comes from
``models.regressor`` and ``||Y||`` is its Frobenius norm.

Sub-task (5.29) generalised: ``g(q) = -(w_g . q) v_g`` with
``subtask[0] = w_g`` and ``subtask[1] = v_g`` (the thesis: w_g = [0.5, -1, 1],
v_g = 2 [1, -1, 1]); zeros switch it off.

The kernels follow ``control.law``: ``y = q`` (n,) in rad; state ``xf, e0``;
outputs ``x, e, ef, rf`` (m,), ``force`` (m,, N) the bracket applied
through ``J'``, ``theta_hat`` (the constant best guess) and the command ``tau``.
"""
from __future__ import annotations

from .. import models
from ..jit import kernel
from ..models.smallmat import inv_small_into, matmul_into, matvec_into, tmatvec_into
from ..models.signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import GAMMA, GAMMA_Y, K1, K2
from .law import TASK, TORQUE, Equation, LawSpec


# the scratch rows of ``LawState.mat`` and ``LawState.vec`` this law uses (views cut to their shapes)
_JAC, _A_INV, _JP, _NULL, _DJAC, _DJP, _DNULL, _T1, _T2, _T3 = range(10)
_V0, _A_REF, _G, _VTH, _TMP, _DG, _W, _TMP2, _QDD_REF, _XM, _SYNC, _YTH = range(12)


@kernel(inline=True)
def init(t, y, h, p, s):
    """First tick from ``y = q`` (rad): ``e(0) = x_d(0) - f(q(0))`` and the filter.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        Unused (no quadrature in this law).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Set in place.
    """
    des = s.des
    eval_signal(t, p.des_offset, p.des_terms, des)
    m = s.e0.shape[0]
    x = s.vec[_XM, :m]
    models.fk_into(p.kind, y, p.geometry, x)
    for a in range(m):
        s.e0[a] = des[0, a] - x[a]
    filter_init(s.e0, p.gains[K1], s.xf)


@kernel(inline=True)
def redundant_regressor(q, kind, geo, des, e, ef, rf, gains, alpha, subtask, s):
    """``Y`` of (5.15)-(5.16) at the current state into ``s.reg[0]``, with vartheta of (5.9) and the sub-task
    (5.29), and ``J`` into ``s.mat[_JAC, :m, :n]``.

    ``g(q) = -(w_g . q) v_g`` is the sub-task (5.29) with ``subtask = [w_g, v_g]``. The products are
    those of ``J+ = J' (J J')^-1`` and its derivative along vartheta, in the same order as with
    allocated matrices (``models.smallmat``).
    """
    m = e.shape[0]
    n = q.shape[0]
    M, V = s.mat, s.vec
    jac, a_inv, jp, null = M[_JAC, :m, :n], M[_A_INV, :m, :m], M[_JP, :n, :m], M[_NULL, :n, :n]
    djac, djp, dnull = M[_DJAC, :m, :n], M[_DJP, :n, :m], M[_DNULL, :n, :n]
    models.jacobian_into(kind, q, geo, jac)
    aat = M[_T1, :m, :m]
    matmul_into(jac, jac.T, aat)
    inv_small_into(aat, a_inv, M[_T2, :m, :m])
    matmul_into(jac.T, a_inv, jp)
    jpj = M[_T1, :n, :n]
    matmul_into(jp, jac, jpj)
    for i in range(n):
        for j in range(n):
            null[i, j] = (1.0 if i == j else 0.0) - jpj[i, j]
    wq = 0.0
    for j in range(n):
        wq += subtask[0, j] * q[j]
    g = V[_G, :n]
    for j in range(n):
        g[j] = -wq * subtask[1, j]
    v0, a_ref = V[_V0, :m], V[_A_REF, :m]
    for a in range(m):
        v0[a] = ef[a] + e[a] + des[1, a]
        a_ref[a] = -(alpha + 1.0) * ef[a] + (gains[K2, a] - 1.0) * e[a] - rf[a] + des[2, a]
    vth, tmp = V[_VTH, :n], V[_TMP, :n]
    matvec_into(jp, v0, vth)
    matvec_into(null, g, tmp)
    for j in range(n):
        vth[j] += tmp[j]
    models.jacobian_dir_into(kind, q, vth, geo, djac)
    # djp = dJ' A^-1 - J+ (dJ J' + J dJ') A^-1
    matmul_into(djac.T, a_inv, djp)
    s1, s2 = M[_T1, :m, :m], M[_T2, :m, :m]
    matmul_into(djac, jac.T, s1)
    matmul_into(jac, djac.T, s2)
    for i in range(m):
        for j in range(m):
            s1[i, j] += s2[i, j]
    t2, t3 = M[_T2, :n, :m], M[_T3, :n, :m]
    matmul_into(jp, s1, t2)
    matmul_into(t2, a_inv, t3)
    for i in range(n):
        for j in range(m):
            djp[i, j] -= t3[i, j]
    # dnull = -(djp J + J+ dJ)
    u1, u2 = M[_T1, :n, :n], M[_T2, :n, :n]
    matmul_into(djp, jac, u1)
    matmul_into(jp, djac, u2)
    for i in range(n):
        for j in range(n):
            dnull[i, j] = -(u1[i, j] + u2[i, j])
    wv = 0.0
    for j in range(n):
        wv += subtask[0, j] * vth[j]
    dg = V[_DG, :n]
    for j in range(n):
        dg[j] = -wv * subtask[1, j]
    w, tmp2 = V[_W, :n], V[_TMP2, :n]
    matvec_into(djp, v0, w)
    matvec_into(dnull, g, tmp)
    matvec_into(null, dg, tmp2)
    for j in range(n):
        w[j] = w[j] + tmp[j] + tmp2[j]
    qdd = V[_QDD_REF, :n]
    matvec_into(jp, a_ref, qdd)
    for j in range(n):
        qdd[j] += w[j]
    models.regressor_into(kind, q, vth, qdd, s.reg[0])


@kernel(inline=True)
def desired(t, p, s):
    """The part of a tick that depends on ``t`` and the trajectory only: ``x_d`` and its derivatives into
    ``s.des`` (``LawSpec.desired``; ``s.reg`` is the regressor at ``q``, the step's own)."""
    eval_signal(t, p.des_offset, p.des_terms, s.des)


@kernel(inline=True)
def step(t, y, h, peers, p, s, o):
    """One tick of law (5.16) from ``y = q``: ``tau = Y th^ + J' force``. Advances the filter.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        Unused (no quadrature in this law).
    peers : PeerInputs
        The in-neighbours' delayed ``e_j``, ``e_fj`` (n_in, m), ``delta`` (n_in,), ``k3``, ``k4`` (n_in, m).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Advanced in place (filter, accumulators).
    o : LawOutput
        Written: ``x, e, ef, rf`` (m,), ``force`` (m,, N) the bracket, ``theta_hat`` (P,) the constant guess and ``tau`` (n,, N m).
    """
    desired(t, p, s)
    step_given_desired(t, y, h, peers, p, s, o)


@kernel(inline=True)
def step_given_desired(t, y, h, peers, p, s, o):
    """``step`` after ``desired(t, p, s)``: reads ``s.des``, writes it not."""
    des = s.des
    q, gains = y, p.gains
    m = s.e0.shape[0]
    n = q.shape[0]
    xm = s.vec[_XM, :m]
    models.fk_into(p.kind, q, p.geometry, xm)
    e, ef, rf, force = o.e, o.ef, o.rf, o.force
    for a in range(m):
        o.x[a] = xm[a]
        e[a] = des[0, a] - xm[a]
    filter_output(e, gains[K1], s.xf, ef, rf)
    redundant_regressor(q, p.kind, p.geometry, des, e, ef, rf, gains, p.alpha, p.subtask, s)
    yr, jac = s.reg[0], s.mat[_JAC, :m, :n]
    norm2 = 0.0
    for i in range(yr.shape[0]):
        for k in range(yr.shape[1]):
            norm2 += yr[i, k] * yr[i, k]
    sync = s.vec[_SYNC, :m]
    sync_terms(e, ef, peers.e, peers.ef, peers.delta, peers.k3, peers.k4, gains[K1], sync)
    for a in range(m):
        k = gains[K1, a] + 1.0
        force[a] = (-gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                    + gains[GAMMA_Y, a] * norm2 * (ef[a] + e[a]) + sync[a])
    ytheta, jtf = s.vec[_YTH, :n], s.vec[_TMP, :n]
    matvec_into(yr, p.theta_hat0, ytheta)
    tmatvec_into(jac, force, jtf)
    for j in range(n):
        o.tau[j] = ytheta[j] + jtf[j]
    for j in range(p.theta_hat0.shape[0]):
        o.theta_hat[j] = p.theta_hat0[j]  # constant: logged as the estimate it is
    filter_advance(e, p.phi, p.gam, s.xf)


_ME = "elsync_rt.control.ch5_redundant"
SPEC = LawSpec(
    name="redundant", law_id=4, chapter="5", space=TASK, measures="q", command=TORQUE, init=init, step=step,
    desired=desired, step_given_desired=step_given_desired, desired_writes=("des",),
    summary="task-space synchronization of redundant arms: law (5.16), constant best-guess parameters",
    gains=("k1", "k2", "kf", "gamma", "gamma_y", "k3", "k4"), estimates=("theta_hat",),
    theta_hat_source="best_guess", subtask=True, needs_redundancy=True, theorem="Theorem 5.1",
    unchecked_conditions=("k1 lower bound", "gamma equality", "k2 equality", "k_f equality",
                          "k6, k7, k8 inequalities"),
    equations=(Equation("(5.9)", "reference velocity vartheta = J+ (e_f + e + x_d') + N g(q)",
                        f"{_ME}:redundant_regressor"),
               Equation("(5.15)", "regressor Y th = C vartheta + F vartheta + G + M (J+ a_ref + w)",
                        f"{_ME}:redundant_regressor"),
               Equation("(5.16)", "control law tau = Y th^ + J' (... + Gamma ||Y||^2 (e_f + e) + sync terms)",
                        f"{_ME}:step"),
               Equation("(5.29)", "sub-task g(q) = -(w_g . q) v_g in the null space", f"{_ME}:redundant_regressor")),
)
