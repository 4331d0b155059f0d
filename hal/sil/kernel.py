"""Compiled inner loop of the SIL hydraulic plant (numba).

Only :mod:`hal.sil` imports this module, so numba loads only when the SIL backend is chosen.

State vector ``s`` (float64):

=========  ==========================================================
0-5        pose q = [u, v, w, alpha, beta, gamma] (m, rad)
6-11       pose rate q_dot (m/s, Euler-angle rates rad/s)
12-17      spool positions, fraction of full opening (-1..1)
18-23      chamber A (cap side, extends the leg) gauge pressures (Pa)
24-29      chamber B (annulus side) gauge pressures (Pa)
30         supply gauge pressure (Pa)
31         time (s)
=========  ==========================================================

Numerics (one substep of length dt, at most ``sil.max_substep_s``):

1. Spool: exact solution of the first-order lag over dt (unconditionally stable).
2. Mechanics: semi-implicit (symplectic) Euler. Leg forces from the current pressures, friction
   and cushions; ``M_tot q_ddot = J^T F - C q_dot - G`` solved by Cholesky; then ``q_dot``, then
   ``q`` with the new ``q_dot``. Symplectic Euler keeps the lightly damped hydraulic-mechanical
   modes (15-100 Hz, the stiffest about 730 rad/s with the light payload at a stroke end)
   neither growing nor decaying artificially while ``omega dt < 2``; at 0.1 ms that is 0.07.
3. Chamber pressures: linearly implicit Euler on each chamber's own pressure,
   ``p+ = p + dt f / (1 - dt df/dp)``, with the piston velocity taken from step 2. The orifice
   law's slope is large near zero pressure drop and the chamber volume is small near the stroke
   ends (``beta / V`` up to 6e12 Pa/m^3), which makes the pressure states stiff (eigenvalues
   above 1e4 1/s); the implicit treatment of exactly that term keeps them stable at any dt,
   while the mechanical coupling stays explicit and mild.
4. Supply pressure: the same linearly implicit step, after the chambers. With the accumulator
   empty the supply node is only the hose volume and is very stiff (about 1e5-1e6 1/s); the
   implicit step covers it.

Sub-stepping inside the control period (rather than one large implicit step) keeps the friction
and the valve flows resolved at 10 kHz, which is what the hover creep and the natural-frequency
tests need. Oil mass is bookkept per chamber (``flow_integral``) so that tests can check
conservation against pressure and volume.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# -- parameter vector indices -----------------------------------------------------------------
P_MASS, P_IX, P_IY, P_IZ, P_CX, P_CY, P_CZ, P_G, P_Z0, P_ROD = range(10)
P_AA, P_AB, P_LMIN, P_LMAX, P_VDEAD, P_BETA, P_LEAK, P_KV, P_UNDERLAP, P_TAU = range(10, 20)
P_PT, P_PSET, P_PUMPQ, P_PUMPBAND, P_RELIEF, P_RELIEFK, P_ACCV0, P_ACCPRE, P_ACCN, P_LINEV = range(20, 30)
P_DUMPK, P_DPT, P_PMIN, P_FS, P_FC, P_VS, P_FV, P_VEPS, P_KCUSH, P_CCUSH = range(30, 40)
P_PATM, P_PUMPON, P_DUMP = range(40, 43)
N_PAR = 43

S_Q, S_QD, S_SPOOL, S_PA, S_PB, S_PS, S_T = 0, 6, 12, 18, 24, 30, 31
N_STATE = 32

# flow bookkeeping (oil mass / rho0, m^3, integrated): 0-5 chambers A, 6-11 chambers B,
# 12 supply node, 13 pump, 14 relief and dump, 15 cavitation fill (added where clamped)
N_FLOW = 16


@njit(cache=True, inline="always")
def _sqrt_law(dp, dpt):
    """Signed square-root orifice law, turned linear below ``dpt`` (C1-smooth):
    ``dp / (dp^2 + dpt^2)^(1/4)``, and its derivative."""
    d = dp * dp + dpt * dpt
    r = d ** 0.25
    val = dp / r
    der = (d - 0.5 * dp * dp) / (r * d)
    return val, der


@njit(cache=True)
def rotation(a, b, g, R, dR):
    """R = Rx Ry Rz (3, 3) and dR (3, 3, 3) = dR/dalpha, dR/dbeta, dR/dgamma."""
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    R[0, 0] = cb * cg; R[0, 1] = -cb * sg; R[0, 2] = sb
    R[1, 0] = ca * sg + sa * sb * cg; R[1, 1] = ca * cg - sa * sb * sg; R[1, 2] = -sa * cb
    R[2, 0] = sa * sg - ca * sb * cg; R[2, 1] = sa * cg + ca * sb * sg; R[2, 2] = ca * cb
    # dR/dalpha = S(ex) R
    for j in range(3):
        dR[0, 0, j] = 0.0
        dR[0, 1, j] = -R[2, j]
        dR[0, 2, j] = R[1, j]
    dR[1, 0, 0] = -sb * cg; dR[1, 0, 1] = sb * sg; dR[1, 0, 2] = cb
    dR[1, 1, 0] = sa * cb * cg; dR[1, 1, 1] = -sa * cb * sg; dR[1, 1, 2] = sa * sb
    dR[1, 2, 0] = -ca * cb * cg; dR[1, 2, 1] = ca * cb * sg; dR[1, 2, 2] = -ca * sb
    dR[2, 0, 0] = -cb * sg; dR[2, 0, 1] = -cb * cg; dR[2, 0, 2] = 0.0
    dR[2, 1, 0] = ca * cg - sa * sb * sg; dR[2, 1, 1] = -ca * sg - sa * sb * cg; dR[2, 1, 2] = 0.0
    dR[2, 2, 0] = sa * cg + ca * sb * sg; dR[2, 2, 1] = -sa * sg + ca * sb * cg; dR[2, 2, 2] = 0.0


@njit(cache=True)
def legs(q, B, P, z0, R, dR, y, n, J):
    """Leg lengths y (6,), unit vectors n (3, 6) and Jacobian J (6, 6) at pose q."""
    rotation(q[3], q[4], q[5], R, dR)
    for i in range(6):
        px, py, pz = P[0, i], P[1, i], P[2, i]
        lx = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + q[0] - B[0, i]
        ly = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + q[1] - B[1, i]
        lz = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + q[2] + z0 - B[2, i]
        yi = math.sqrt(lx * lx + ly * ly + lz * lz)
        y[i] = yi
        nx, ny, nz = lx / yi, ly / yi, lz / yi
        n[0, i], n[1, i], n[2, i] = nx, ny, nz
        J[i, 0], J[i, 1], J[i, 2] = nx, ny, nz
        for k in range(3):
            wx = dR[k, 0, 0] * px + dR[k, 0, 1] * py + dR[k, 0, 2] * pz
            wy = dR[k, 1, 0] * px + dR[k, 1, 1] * py + dR[k, 1, 2] * pz
            wz = dR[k, 2, 0] * px + dR[k, 2, 1] * py + dR[k, 2, 2] * pz
            J[i, 3 + k] = nx * wx + ny * wy + nz * wz


@njit(cache=True)
def rigid_body(q, qd, par, R, M, h):
    """Workspace M (6, 6) and h = C q_dot + G (6,) with a centre-of-mass offset c
    (stewartd.rig.dynamics, written out for the compiled loop; tests compare the two)."""
    m = par[P_MASS]
    ix, iy, iz = par[P_IX], par[P_IY], par[P_IZ]
    c0, c1, c2 = par[P_CX], par[P_CY], par[P_CZ]
    g = par[P_G]
    b, gm = q[4], q[5]
    ad, bd, gd = qd[3], qd[4], qd[5]
    cb, sb, cg, sg = math.cos(b), math.sin(b), math.cos(gm), math.sin(gm)
    Q = np.empty((3, 3))
    Qd = np.empty((3, 3))
    Q[0, 0] = cb * cg; Q[0, 1] = sg; Q[0, 2] = 0.0
    Q[1, 0] = -cb * sg; Q[1, 1] = cg; Q[1, 2] = 0.0
    Q[2, 0] = sb; Q[2, 1] = 0.0; Q[2, 2] = 1.0
    Qd[0, 0] = -sb * cg * bd - cb * sg * gd; Qd[0, 1] = cg * gd; Qd[0, 2] = 0.0
    Qd[1, 0] = sb * sg * bd - cb * cg * gd; Qd[1, 1] = -sg * gd; Qd[1, 2] = 0.0
    Qd[2, 0] = cb * bd; Qd[2, 1] = 0.0; Qd[2, 2] = 0.0
    th = np.array([ad, bd, gd])
    w = Q @ th
    wd0 = Qd @ th  # Q_dot theta_dot (the velocity-product part of omega_dot)
    Ic = np.array([ix, iy, iz])
    Iw = Ic * w
    # rotational: Q^T (Ic Qd th + w x Ic w)
    t0 = Ic[0] * wd0[0] + (w[1] * Iw[2] - w[2] * Iw[1])
    t1 = Ic[1] * wd0[1] + (w[2] * Iw[0] - w[0] * Iw[2])
    t2 = Ic[2] * wd0[2] + (w[0] * Iw[1] - w[1] * Iw[0])
    for i in range(6):
        for j in range(6):
            M[i, j] = 0.0
    M[0, 0] = m; M[1, 1] = m; M[2, 2] = m
    for i in range(3):
        for j in range(3):
            M[3 + i, 3 + j] = Q[0, i] * Ic[0] * Q[0, j] + Q[1, i] * Ic[1] * Q[1, j] + Q[2, i] * Ic[2] * Q[2, j]
    h[0] = 0.0; h[1] = 0.0; h[2] = m * g
    h[3] = Q[0, 0] * t0 + Q[1, 0] * t1 + Q[2, 0] * t2
    h[4] = Q[0, 1] * t0 + Q[1, 1] * t1 + Q[2, 1] * t2
    h[5] = Q[0, 2] * t0 + Q[1, 2] * t1 + Q[2, 2] * t2
    if c0 != 0.0 or c1 != 0.0 or c2 != 0.0:
        Sc = np.array([[0.0, -c2, c1], [c2, 0.0, -c0], [-c1, c0, 0.0]])
        Sw = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        ScQ = Sc @ Q
        A = R @ ScQ
        Ad = R @ (Sw @ ScQ + Sc @ Qd)
        AtA = ScQ.T @ ScQ
        Adth = Ad @ th
        AtAdth = A.T @ Adth
        for i in range(3):
            for j in range(3):
                M[i, 3 + j] = -m * A[i, j]
                M[3 + j, i] = -m * A[i, j]
                M[3 + i, 3 + j] += m * AtA[i, j]
        for i in range(3):
            h[i] += -m * Adth[i]
            h[3 + i] += m * AtAdth[i] - m * g * A[2, i]


@njit(cache=True)
def cholesky_solve(A, b, x):
    """Solve A x = b for symmetric positive definite A (6, 6); A is overwritten."""
    n = 6
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        d = math.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= A[i, k] * x[k]
        x[i] = s / A[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= A[k, i] * x[k]
        x[i] = s / A[i, i]


@njit(cache=True)
def friction(v, par):
    """Stribeck friction force opposing leg speed v (smooth: tanh over ``friction_smoothing``)."""
    fs, fc, vs, fv, veps = par[P_FS], par[P_FC], par[P_VS], par[P_FV], par[P_VEPS]
    return (fc + (fs - fc) * math.exp(-(v / vs) ** 2)) * math.tanh(v / veps) + fv * v


@njit(cache=True)
def cushion(y, v, par):
    """End-stop cushion force on the leg (positive extends): a spring-damper beyond the stroke
    that only ever pushes back."""
    k, c = par[P_KCUSH], par[P_CCUSH]
    over = y - par[P_LMAX]
    if over > 0.0:
        f = -k * over - c * v
        return f if f < 0.0 else 0.0
    under = par[P_LMIN] - y
    if under > 0.0:
        f = k * under - c * v
        return f if f > 0.0 else 0.0
    return 0.0


@njit(cache=True)
def gas_capacitance(ps, par):
    """dV/dp of the supply node: hose oil compressibility plus the accumulator gas while the
    pressure is above the precharge (polytropic ``p V^n = const``, absolute pressures)."""
    c = par[P_LINEV] / par[P_BETA]
    pabs = ps + par[P_PATM]
    if pabs > par[P_ACCPRE]:
        n = par[P_ACCN]
        vgas = par[P_ACCV0] * (par[P_ACCPRE] / pabs) ** (1.0 / n)
        c += vgas / (n * pabs)
    return c


@njit(cache=True)
def accumulator_oil(ps, par):
    """Oil volume stored in the accumulator at supply pressure ps (m^3)."""
    pabs = ps + par[P_PATM]
    if pabs <= par[P_ACCPRE]:
        return 0.0
    return par[P_ACCV0] * (1.0 - (par[P_ACCPRE] / pabs) ** (1.0 / par[P_ACCN]))


@njit(cache=True)
def leg_hydraulics(pa, pb, ps, u, x, v, par, dt, flow, i):
    """One leg's two chambers over dt, linearly implicit on each chamber's own pressure.

    ``x`` is the piston position from full retraction (m), ``v`` the leg speed (m/s, after the
    mechanical update), ``u`` the spool fraction. Returns the new pressures, the flow drawn from
    the supply and its derivative with respect to the supply pressure. Oil bookkeeping goes to
    ``flow[i]`` (chamber A) and ``flow[6 + i]`` (chamber B), weighted by ``exp(p / beta)`` so
    that it is the change of ``V exp(p / beta)``, the chamber's oil mass over the reference
    density.
    """
    AA, AB = par[P_AA], par[P_AB]
    beta, vdead, leak = par[P_BETA], par[P_VDEAD], par[P_LEAK]
    kv, dl = par[P_KV], par[P_UNDERLAP]
    pt, dpt, pmin, relief, reliefk = par[P_PT], par[P_DPT], par[P_PMIN], par[P_RELIEF], par[P_RELIEFK]
    stroke = par[P_LMAX] - par[P_LMIN]
    va = vdead + AA * min(max(x, 0.0), stroke)
    vb = vdead + AB * min(max(stroke - x, 0.0), stroke)
    # underlapped 4-way spool: P->A and B->T open with u, P->B and A->T against it
    o_pa = min(max(u + dl, 0.0), 1.0)
    o_at = min(max(-u + dl, 0.0), 1.0)
    f_pa, d_pa = _sqrt_law(ps - pa, dpt)
    f_at, d_at = _sqrt_law(pa - pt, dpt)
    f_pb, d_pb = _sqrt_law(ps - pb, dpt)
    f_bt, d_bt = _sqrt_law(pb - pt, dpt)
    q_pa, q_at = kv * o_pa * f_pa, kv * o_at * f_at
    q_pb, q_bt = kv * o_at * f_pb, kv * o_pa * f_bt
    q_l = leak * (pa - pb)
    rel_a = reliefk * (pa - relief) if pa > relief else 0.0
    rel_b = reliefk * (pb - relief) if pb > relief else 0.0
    qa = q_pa - q_at - q_l - rel_a
    qb = q_pb - q_bt + q_l - rel_b
    dqa = -kv * o_pa * d_pa - kv * o_at * d_at - leak - (reliefk if pa > relief else 0.0)
    dqb = -kv * o_at * d_pb - kv * o_pa * d_bt - leak - (reliefk if pb > relief else 0.0)
    fa = beta / va * (qa - AA * v)
    fb = beta / vb * (qb + AB * v)
    dfa = beta / va * dqa
    dfb = beta / vb * dqb
    pa_new = pa + dt * fa / (1.0 - dt * dfa)
    pb_new = pb + dt * fb / (1.0 - dt * dfb)
    # the flow that the implicit step actually applied (linearised at p)
    qa_eff = qa + dqa * (pa_new - pa)
    qb_eff = qb + dqb * (pb_new - pb)
    if pa_new < pmin:
        flow[15] += va * (pmin - pa_new) / beta
        pa_new = pmin
    if pb_new < pmin:
        flow[15] += vb * (pmin - pb_new) / beta
        pb_new = pmin
    flow[i] += dt * qa_eff * math.exp(pa / beta)
    flow[6 + i] += dt * qb_eff * math.exp(pb / beta)
    return pa_new, pb_new, q_pa + q_pb, kv * (o_pa * d_pa + o_at * d_pb)


@njit(cache=True)
def supply_step(ps, q_supply, dq_supply, par, dt, flow):
    """The supply node over dt (pump with its compensator band, relief, dump valve, accumulator
    and hose compressibility), linearly implicit. ``q_supply`` is the valves' draw."""
    pt, dpt, pmin, relief, reliefk = par[P_PT], par[P_DPT], par[P_PMIN], par[P_RELIEF], par[P_RELIEFK]
    band = par[P_PUMPBAND]
    frac = (par[P_PSET] - ps) / band
    pump_on = par[P_PUMPON]
    if frac >= 1.0:
        q_pump, dq_pump = pump_on * par[P_PUMPQ], 0.0
    elif frac > 0.0:
        q_pump, dq_pump = pump_on * par[P_PUMPQ] * frac, -pump_on * par[P_PUMPQ] / band
    else:
        q_pump, dq_pump = 0.0, 0.0
    q_rel = reliefk * (ps - relief) if ps > relief else 0.0
    dq_rel = reliefk if ps > relief else 0.0
    q_dump, dq_dump = 0.0, 0.0
    if par[P_DUMP] > 0.0:
        fd, dd = _sqrt_law(ps - pt, dpt)
        q_dump, dq_dump = par[P_DUMPK] * fd, par[P_DUMPK] * dd
    cap = gas_capacitance(ps, par)
    f = (q_pump - q_supply - q_rel - q_dump) / cap
    df = (dq_pump - dq_supply - dq_rel - dq_dump) / cap
    ps_new = ps + dt * f / (1.0 - dt * df)
    if ps_new < pmin:
        ps_new = pmin
    flow[12] += dt * (q_pump - q_supply - q_rel - q_dump + df * cap * (ps_new - ps))
    flow[13] += dt * q_pump
    flow[14] += dt * (q_rel + q_dump)
    return ps_new


# Leg test stand state: x (piston position from full retraction, m), v (m/s), spool, pa, pb,
# ps, t. One cylinder pushing a mass against a constant external force, with the plant's own
# valve, chamber, friction, cushion and supply code: for tests of one leg in isolation.
L_X, L_V, L_SPOOL, L_PA, L_PB, L_PS, L_T = range(7)


@njit(cache=True)
def advance_leg_stand(s, par, mass_kg, load_n, valve_frac, n_sub, dt, flow):
    lag = 1.0 - math.exp(-dt / par[P_TAU])
    AA, AB = par[P_AA], par[P_AB]
    for _ in range(n_sub):
        s[L_SPOOL] += (valve_frac - s[L_SPOOL]) * lag
        v = s[L_V]
        y = s[L_X] + par[P_LMIN]
        force = (s[L_PA] * AA - s[L_PB] * AB - friction(v, par) + cushion(y, v, par) - load_n)
        s[L_V] += dt * force / mass_kg
        s[L_X] += dt * s[L_V]
        pa, pb, qs, dqs = leg_hydraulics(s[L_PA], s[L_PB], s[L_PS], s[L_SPOOL], s[L_X] - dt * s[L_V],
                                         s[L_V], par, dt, flow, 0)
        s[L_PA], s[L_PB] = pa, pb
        s[L_PS] = supply_step(s[L_PS], qs, dqs, par, dt, flow)
        s[L_T] += dt


@njit(cache=True)
def advance(s, par, B, P, valve_frac, stuck, n_sub, dt, flow, wrench):
    """Advance the state by ``n_sub`` substeps of ``dt`` with the spool targets ``valve_frac``
    (fraction of full opening, already DA-quantised and clipped); ``stuck[i]`` not NaN pins
    spool i's target. ``flow`` accumulates the oil bookkeeping; ``wrench`` (6,) is an external
    generalized force on the platform (N along u, v, w; N m per rad of alpha, beta, gamma)."""
    R = np.empty((3, 3))
    dR = np.empty((3, 3, 3))
    y = np.empty(6)
    n = np.empty((3, 6))
    J = np.empty((6, 6))
    M = np.empty((6, 6))
    h = np.empty(6)
    F = np.empty(6)
    rhs = np.empty(6)
    qdd = np.empty(6)
    yd = np.empty(6)
    z0 = par[P_Z0]
    AA, AB = par[P_AA], par[P_AB]
    mrod = par[P_ROD]
    lag = 1.0 - math.exp(-dt / par[P_TAU])
    q = s[S_Q:S_Q + 6]
    qd = s[S_QD:S_QD + 6]
    for _ in range(n_sub):
        # 1. spool
        for i in range(6):
            target = stuck[i] if stuck[i] == stuck[i] else valve_frac[i]
            s[S_SPOOL + i] += (target - s[S_SPOOL + i]) * lag
        # 2. mechanics
        legs(q, B, P, z0, R, dR, y, n, J)
        for i in range(6):
            v = 0.0
            for k in range(6):
                v += J[i, k] * qd[k]
            yd[i] = v
            F[i] = (s[S_PA + i] * AA - s[S_PB + i] * AB - friction(v, par) + cushion(y[i], v, par)
                    - mrod * par[P_G] * n[2, i])
        rigid_body(q, qd, par, R, M, h)
        for a in range(6):
            acc = wrench[a] - h[a]
            for i in range(6):
                acc += J[i, a] * F[i]
            rhs[a] = acc
            for b in range(6):
                mm = 0.0
                for i in range(6):
                    mm += J[i, a] * J[i, b]
                M[a, b] += mrod * mm  # rods moving along the legs: m_rod J^T J
        cholesky_solve(M, rhs, qdd)
        for k in range(6):
            qd[k] += dt * qdd[k]
        for k in range(6):
            q[k] += dt * qd[k]
        for i in range(6):
            v = 0.0
            for k in range(6):
                v += J[i, k] * qd[k]
            yd[i] = v
        # 3. chambers (linearly implicit on each chamber's own pressure)
        ps = s[S_PS]
        q_supply = 0.0
        dq_supply = 0.0
        for i in range(6):
            pa_new, pb_new, qs, dqs = leg_hydraulics(
                s[S_PA + i], s[S_PB + i], ps, s[S_SPOOL + i], y[i] - par[P_LMIN], yd[i], par, dt,
                flow, i)
            s[S_PA + i] = pa_new
            s[S_PB + i] = pb_new
            q_supply += qs
            dq_supply += dqs
        # 4. supply node
        s[S_PS] = supply_step(ps, q_supply, dq_supply, par, dt, flow)
        s[S_T] += dt


@njit(cache=True)
def measure(s, par, B, P, y, yd):
    """True leg lengths y and leg velocities yd (6,) of state s."""
    R = np.empty((3, 3))
    dR = np.empty((3, 3, 3))
    n = np.empty((3, 6))
    J = np.empty((6, 6))
    legs(s[S_Q:S_Q + 6], B, P, par[P_Z0], R, dR, y, n, J)
    for i in range(6):
        v = 0.0
        for k in range(6):
            v += J[i, k] * s[S_QD + k]
        yd[i] = v


# -- converters -------------------------------------------------------------------------------
# io vector indices: DA range and step, AD range start, step and top code, LVDT and pressure
# scalings (volts = offset + gain * value), noise RMS of LVDT and pressure channels (volts)
IO_DA_LO, IO_DA_HI, IO_DA_STEP, IO_DA_CODES, IO_DA_FULL = range(5)
IO_AD_LO, IO_AD_STEP, IO_AD_CODES, IO_LV_OFF, IO_LV_GAIN, IO_P_OFF, IO_P_GAIN = range(5, 12)
IO_LV_NOISE, IO_P_NOISE = 12, 13
N_IO = 14


@njit(cache=True)
def da_quantise(v, io, out_v, out_frac):
    """DA conversion of six valve volts: clip to the range, round to the nearest code.
    Returns False (and leaves the outputs alone) if any value is not finite."""
    for i in range(6):
        if not math.isfinite(v[i]):
            return False
    lo, hi, step, codes, full = io[IO_DA_LO], io[IO_DA_HI], io[IO_DA_STEP], io[IO_DA_CODES], io[IO_DA_FULL]
    for i in range(6):
        x = min(max(v[i], lo), hi)
        c = min(max(round((x - lo) / step), 0.0), codes)
        out_v[i] = lo + c * step
        out_frac[i] = out_v[i] / full
    return True


@njit(cache=True)
def sense(s, par, B, P, io, normal, burst_rms, lvdt_break, lvdt_frozen, out):
    """AD conversion of every channel into ``out`` (20,): six LVDTs, chambers A1, B1, ...,
    A6, B6, supply, return. ``normal`` holds 40 standard normal draws (20 for the sensors'
    own noise, 20 for a noise burst of ``burst_rms`` volts); a broken LVDT reads the top rail,
    a frozen one (not NaN) its frozen volts."""
    y = np.empty(6)
    yd = np.empty(6)
    measure(s, par, B, P, y, yd)
    for i in range(6):
        out[i] = io[IO_LV_OFF] + io[IO_LV_GAIN] * y[i] + io[IO_LV_NOISE] * normal[i]
        out[6 + 2 * i] = io[IO_P_OFF] + io[IO_P_GAIN] * s[S_PA + i] + io[IO_P_NOISE] * normal[6 + 2 * i]
        out[7 + 2 * i] = io[IO_P_OFF] + io[IO_P_GAIN] * s[S_PB + i] + io[IO_P_NOISE] * normal[7 + 2 * i]
    out[18] = io[IO_P_OFF] + io[IO_P_GAIN] * s[S_PS] + io[IO_P_NOISE] * normal[18]
    out[19] = io[IO_P_OFF] + io[IO_P_GAIN] * par[P_PT] + io[IO_P_NOISE] * normal[19]
    if burst_rms > 0.0:
        for k in range(20):
            out[k] += burst_rms * normal[20 + k]
    lo, step, codes = io[IO_AD_LO], io[IO_AD_STEP], io[IO_AD_CODES]
    for i in range(6):
        if lvdt_frozen[i] == lvdt_frozen[i]:
            out[i] = lvdt_frozen[i]
        if lvdt_break[i]:
            out[i] = lo + codes * step
    for k in range(20):
        c = min(max(round((out[k] - lo) / step), 0.0), codes)
        out[k] = lo + c * step
