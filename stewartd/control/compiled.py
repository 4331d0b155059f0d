"""Compiled kernels of the cycle's control stages (numba): the optional accelerator.

On six-element arrays a numpy call costs about a microsecond, whatever it computes; the
controllers, the velocity estimator and the channel map are a dozen or two such calls each.
Compiled, each stage is one call of about a microsecond. The numpy code in the stage's own
module stays the reference: a stage runs these kernels only when numba is installed (the
``fast`` extra, which ``sil`` and ``dev`` include) and it is told to (``use_compiled()``, which
:meth:`stewartd.runtime.loop.ControlLoop.use_compiled` calls for every stage), and
``tests/stewartd/control/test_compiled_control.py`` holds each kernel to its numpy stage.

Every kernel has one explicit signature (float64 arrays of any layout, read-only accepted), so
it is compiled when this module is imported (or loaded from numba's cache), never inside a
cycle, and a row of a read-only trajectory array is a valid argument. The formulas are written
in the numpy code's order of operations, so that the two agree to the last bit where numpy
does not use BLAS (the dot products and matrix products may sum in another order: a few
ulp).

Importing this module imports numba; nothing in stewartd imports it unless asked for.
"""

from __future__ import annotations

import math
from typing import Any

from numba import njit
from numba import types as nt

#: what a controller kernel returns (the base class counts them)
OK, SATURATED, NONFINITE = 0, 1, 2

_IN = nt.Array(nt.float64, 1, "A", readonly=True)  # an input vector (any layout, read-only ok)
_IN2 = nt.Array(nt.float64, 2, "A", readonly=True)
_IDX = nt.Array(nt.int64, 1, "A", readonly=True)
_OUT = nt.Array(nt.float64, 1, "A")
_OUT2 = nt.Array(nt.float64, 2, "A")
_F = nt.float64
_STATUS = nt.int64

_opts: dict[str, Any] = {"cache": True, "nogil": True}  # Any: numba's njit types each keyword


@njit(_STATUS(_OUT, _F, _F, _F, _OUT, _OUT), **_opts)
def finish(u, scale, lo, hi, force, volts):
    """The base class's output stage: refuse a non-finite force (both outputs nulled), else
    keep the force, divide by the force scale and clip to the DA range [lo, hi]; SATURATED when
    a valve is at or beyond a rail (before the clip), as ``Controller.update`` decides."""
    for i in range(6):
        if not math.isfinite(u[i]):
            for j in range(6):
                force[j] = 0.0
                volts[j] = 0.0
            return NONFINITE
    saturated = False
    for i in range(6):
        force[i] = u[i]
        v = u[i] / scale
        if v >= hi:
            saturated = True
            v = hi
        elif v <= lo:
            saturated = True
            v = lo
        volts[i] = v
    return SATURATED if saturated else OK


@njit(inline="always")
def _boundary_layer(mu, eps, rho, u):
    """u += the paper's switching term (``base.boundary_layer``)."""
    s = 0.0
    for i in range(6):
        s += mu[i] * mu[i]
    norm = math.sqrt(s)
    k = -(rho / norm) if norm > eps else -(rho / eps)
    for i in range(6):
        u[i] += k * mu[i]


@njit(_STATUS(_IN, _IN, _IN, _IN, _F, _F, _F, _F, _F, _OUT, _OUT, _OUT), **_opts)
def pd(y, y_dot, y_d, y_dot_d, kp, kv, scale, lo, hi, u, force, volts):
    """``PDController``: u = -Kp (y - y_d) - Kv (y_dot - y_dot_d), then :func:`finish`."""
    nkp = -kp
    for i in range(6):
        u[i] = nkp * (y[i] - y_d[i]) - kv * (y_dot[i] - y_dot_d[i])
    return finish(u, scale, lo, hi, force, volts)


@njit(inline="always")
def _law2(y, y_dot, y_d, y_dot_d, kp, kv, s1, eps1, sigma_hi, a_max, design_s1, kappa1,
          v_max, v_phys, g1_max, e, ed, mu, u):
    """Law 2's force into ``u`` (e, ed, mu: its buffers), with ``Design.rho1`` and the
    boundary layer: ``RobustGeometricController._force`` (and the hydraulic-aware law's)."""
    ee = 0.0
    dd = 0.0
    for i in range(6):
        e[i] = y[i] - y_d[i]
        ed[i] = y_dot[i] - y_dot_d[i]
        ee += e[i] * e[i]
        dd += ed[i] * ed[i]
    e_norm = math.sqrt(ee)
    e_dot_norm = min(math.sqrt(dd), v_phys + v_max)
    speed = min(e_dot_norm + v_max, v_phys)  # Design.leg_speed_bound
    rho1 = (sigma_hi * (a_max + design_s1 * e_dot_norm)
            + kappa1 * speed * (v_max + design_s1 * e_norm) + g1_max)
    nkp = -kp
    for i in range(6):
        m = s1 * e[i]
        m += ed[i]
        mu[i] = m * rho1
        u[i] = nkp * e[i] - kv * ed[i]
    _boundary_layer(mu, eps1, rho1, u)


@njit(_STATUS(_IN, _IN, _IN, _IN, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F,
              _F, _F, _OUT, _OUT, _OUT, _OUT, _OUT), **_opts)
def robust_geometric(y, y_dot, y_d, y_dot_d, kp, kv, s1, eps1,
                     sigma_hi, a_max, design_s1, kappa1, v_max, v_phys, g1_max,
                     scale, lo, hi, e, ed, u, force, volts):
    """``RobustGeometricController`` (law 2) with ``Design.rho1``, then :func:`finish`."""
    _law2(y, y_dot, y_d, y_dot_d, kp, kv, s1, eps1, sigma_hi, a_max, design_s1, kappa1,
          v_max, v_phys, g1_max, e, ed, volts, u)  # volts: scratch until finish() writes them
    return finish(u, scale, lo, hi, force, volts)


@njit(_STATUS(_IN, _IN, _IN, _IN, _IN2, _IN2, _F, _F, _F, _F, _F, _F, _F, _F,
              _F, _F, _F, _OUT, _OUT, _OUT, _OUT), **_opts)
def robust_lyapunov(y, y_dot, y_d, y_dot_d, K, BtP, eps, m1_norm, a_max, g_max, kappa,
                    v_max, v_phys, one_minus_lambda, scale, lo, hi, z, u, force, volts):
    """``RobustLyapunovController`` (law 1) with ``Design.rho_bar``, then :func:`finish`."""
    dd = 0.0
    for i in range(6):
        z[i] = y[i] - y_d[i]
        d = y_dot[i] - y_dot_d[i]
        z[6 + i] = d
        dd += d * d
    speed = min(math.sqrt(dd) + v_max, v_phys)
    rho_bar = m1_norm * (a_max + g_max + kappa * speed**2) / one_minus_lambda
    mu = volts  # scratch until finish() writes the volts
    for i in range(6):
        m = 0.0
        k = 0.0
        for j in range(12):
            m += BtP[i, j] * z[j]
            k += K[i, j] * z[j]
        mu[i] = m * rho_bar
        u[i] = -k
    _boundary_layer(mu, eps, rho_bar, u)
    return finish(u, scale, lo, hi, force, volts)


@njit(nt.void(_IN2, _IN, _OUT2, _IN, _OUT), **_opts)
def estimator_step(phi, gamma, x, y, velocity):
    """``VelocityEstimator``'s filtered derivative: x <- phi x + gamma y^T (in place), the
    velocity estimate is x[1]."""
    p00, p01, p10, p11 = phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1]
    g0, g1 = gamma[0], gamma[1]
    for i in range(6):
        a, b = x[0, i], x[1, i]
        x0 = p00 * a + p01 * b
        x1 = p10 * a + p11 * b
        x0 += g0 * y[i]
        x1 += g1 * y[i]
        x[0, i] = x0
        x[1, i] = x1
        velocity[i] = x1


@njit(nt.void(_IN, _IDX, _F, _F, _OUT, _IDX, _IDX, _F, _F, _OUT), **_opts)
def channels(volts, lvdt, m_at_0v, m_per_v, y, present, present_ch, pa_at_0v, pa_per_v,
             pressures):
    """``ChannelMap.read_into``: leg lengths from the LVDT channels, and the pressures the rig
    measures (``pressures[present[k]]`` from channel ``present_ch[k]``; the rest untouched)."""
    for i in range(6):
        y[i] = m_at_0v + m_per_v * volts[lvdt[i]]
    for k in range(present.shape[0]):
        pressures[present[k]] = pa_at_0v + pa_per_v * volts[present_ch[k]]


#: the scalars of :func:`hydraulic_aware`, in the order of its ``prm`` array
#: (``HydraulicAwareController._kernel`` packs them by these names)
HYDRAULIC_PARAMS = (
    "kp", "kv", "s1", "eps1",  # law 2's gains
    "sigma_hi", "a_max", "design_s1", "kappa1", "v_max", "v_phys", "g1_max",  # Design.rho1
    "scale", "lo", "hi",  # the output stage
    "inv_dt", "stream_a", "lead_s",  # the stream's differences and filter, the valve-lag lead
    "alpha", "inv_1a3", "rated_supply_pa", "rated_tank_pa", "min_drop_pa", "underlap_v",
    "ff_gain",  # the feedforward's valve and cylinder
    "friction_static_n", "friction_coulomb_n", "friction_stribeck_m_s", "friction_viscous_n_s_m",
    "friction_eps_m_s", "inv_area_a",  # the friction compensation
    "area_a_m2", "area_b_m2", "kpf_v_per_n", "hp_a",  # the pressure feedback
)
#: the switches of :func:`hydraulic_aware` (0 or 1), in the order of its ``sw`` array
HYDRAULIC_SWITCHES = (
    "flow_feedforward", "load_pressure_compensation", "valve_lag_compensation",
    "pressure_feedback", "friction_compensation", "stream_derivatives",
    "chambers_measured", "supply_measured", "tank_measured",
)
#: the rows of :func:`hydraulic_aware`'s scratch ``work`` array (9, 6)
HYDRAULIC_WORK_ROWS = 9

_CNT = nt.Array(nt.int64, 1, "A")


@njit(inline="always")
def _stribeck(v, f_s, f_c, v_s, f_v, v_eps):
    """``HydraulicAwareController._friction_n`` at one leg speed (N), in its order."""
    t = v / v_s
    t = t * t
    t = -t
    t = math.exp(t)
    t *= f_s - f_c
    t += f_c
    t *= math.tanh(v / v_eps)
    return v * f_v + t


@njit(_STATUS(_IN, _IN, _IN, _IN, _IN, _IN, _IN, _IN, _IDX, _OUT, _OUT, _OUT, _OUT, _OUT,
              _CNT, _OUT2, _OUT, _OUT, _OUT, _OUT, _OUT, _OUT), **_opts)
def hydraulic_aware(y, y_dot, y_d, y_dot_d, y_ddot_d, p, nominal_pl, prm, sw,
                    vs, acc, yd_prev, hp, f_prev, flags, work, fb, ff, pv, fl, force, volts):
    """``HydraulicAwareController._force`` (law 2, the flow feedforward with its lead, load
    pressure, friction and underlap, the pressure high-pass; the stream's filtered
    differences), then :func:`finish`.

    ``p`` is the bound (14,) pressures buffer, ``prm`` and ``sw`` the scalars and switches
    (:data:`HYDRAULIC_PARAMS`, :data:`HYDRAULIC_SWITCHES`). The committed filter states
    ``vs``, ``acc``, ``yd_prev`` (stream), ``hp``, ``f_prev`` (pressure high-pass) and
    ``flags`` (stream primed, high-pass primed, pressure fallback cycles) are updated in place,
    the filters only when the output is finite; ``work`` is scratch (candidates); ``fb``,
    ``ff``, ``pv`` are the three terms in volts, ``fl`` the friction's load pressure (Pa)."""
    kp, kv, s1, eps1 = prm[0], prm[1], prm[2], prm[3]
    sigma_hi, a_max, design_s1, kappa1 = prm[4], prm[5], prm[6], prm[7]
    v_max, v_phys, g1_max = prm[8], prm[9], prm[10]
    scale, lo, hi = prm[11], prm[12], prm[13]
    inv_dt, stream_a, lead_s = prm[14], prm[15], prm[16]
    alpha, k, rated_ps, rated_pt, min_drop, dl, ff_gain = (prm[17], prm[18], prm[19], prm[20],
                                                          prm[21], prm[22], prm[23])
    f_s, f_c, v_s, f_v, v_eps, inv_area_a = prm[24], prm[25], prm[26], prm[27], prm[28], prm[29]
    area_a, area_b, kpf, hp_a = prm[30], prm[31], prm[32], prm[33]
    flow_ff, lpc, lag = sw[0] != 0, sw[1] != 0, sw[2] != 0
    pfb, fric, stream = sw[3] != 0, sw[4] != 0, sw[5] != 0
    chambers, supply_measured, tank_measured = sw[6] != 0, sw[7] != 0, sw[8] != 0
    e, ed, u, mu = work[0], work[1], work[2], work[3]
    vs_new, acc_new, f_meas, hp_new, out = work[4], work[5], work[6], work[7], work[8]

    # law 2 (robust_geometric's)
    _law2(y, y_dot, y_d, y_dot_d, kp, kv, s1, eps1, sigma_hi, a_max, design_s1, kappa1,
          v_max, v_phys, g1_max, e, ed, mu, u)
    for i in range(6):
        fb[i] = u[i] / scale

    # the desired motion: the trajectory's, or what the stream has given
    streamed = stream
    if stream:
        for i in range(6):
            if y_dot_d[i] != 0.0 or y_ddot_d[i] != 0.0:  # .any(): NaN counts as given
                streamed = False
                break
        if flags[0] == 0:
            for i in range(6):
                vs_new[i] = 0.0
                acc_new[i] = 0.0
        else:
            for i in range(6):
                t = y_d[i] - yd_prev[i]
                t *= inv_dt
                t -= vs[i]
                t *= stream_a
                vs_new[i] = vs[i] + t
                t2 = vs_new[i] - vs[i]
                t2 *= inv_dt
                t2 -= acc[i]
                t2 *= stream_a
                acc_new[i] = acc[i] + t2

    # pressures of this cycle (or none)
    p_ok = False
    if chambers:
        s = 0.0
        for j in range(12):
            s += p[j]
        p_ok = math.isfinite(s)
        if not p_ok:
            flags[2] += 1

    # flow feedforward (volts)
    if flow_ff:
        if not lpc:
            ps, pt = rated_ps, rated_pt
        else:
            ps, pt = p[12], p[13]  # NaN where not measured
            if not (supply_measured and math.isfinite(ps)):
                ps = rated_ps
            if not (tank_measured and math.isfinite(pt)):
                pt = rated_pt
        nk = -k
        c_ext = (ps - alpha * pt) * k
        c_ret = (alpha * ps - pt) * k
        nalpha = -alpha
        two_dl = 2.0 * dl
        for i in range(6):
            vdi = vs_new[i] if streamed else y_dot_d[i]
            if lag:
                adi = acc_new[i] if streamed else y_ddot_d[i]
                v = adi * lead_s
                v += vdi
            else:
                v = vdi
            if not lpc:
                pl = 0.0
            else:
                if p_ok:
                    pl = p[2 * i + 1] * nalpha
                    pl += p[2 * i]
                else:
                    pl = nominal_pl[i]
                if fric:
                    f = _stribeck(vdi, f_s, f_c, v_s, f_v, v_eps)
                    if p_ok:
                        f -= _stribeck(y_dot[i], f_s, f_c, v_s, f_v, v_eps)
                    f *= inv_area_a
                    fl[i] = f
                    pl += f
                else:
                    fl[i] = 0.0
            if v < 0.0:
                drop = pl * k
                drop += c_ret
            else:
                drop = pl * nk
                drop += c_ext
            if drop < min_drop:  # np.maximum: a NaN stays NaN
                drop = min_drop
            q = v / math.sqrt(drop)
            q *= ff_gain
            if dl > 0.0:
                if abs(q) < two_dl:
                    q = q * 0.5
                else:  # q - dl sign(q); a NaN stays NaN
                    q -= (1.0 if q > 0.0 else -1.0) * dl
            ff[i] = q
    else:
        for i in range(6):
            ff[i] = 0.0

    # pressure feedback (volts): high-passed leg force from the chambers
    hp_on = pfb and p_ok
    if hp_on:
        primed = flags[1] != 0
        nkpf = -kpf
        for i in range(6):
            f = p[2 * i] * area_a
            f -= area_b * p[2 * i + 1]
            f_meas[i] = f
            if primed:
                h = f - f_prev[i]  # a (hp + f - f_prev)
                h += hp[i]
                h *= hp_a
            else:
                h = 0.0
            hp_new[i] = h
            pv[i] = h * nkpf
    else:
        for i in range(6):
            pv[i] = 0.0

    # the sum, as the force the output stage maps back to volts
    total = 0.0
    for i in range(6):
        o = ff[i] + pv[i]
        o *= scale
        o += u[i]
        out[i] = o
        total += o
    if math.isfinite(total):  # commit this cycle's filter states
        if stream:
            for i in range(6):
                vs[i] = vs_new[i]
                acc[i] = acc_new[i]
                yd_prev[i] = y_d[i]
            flags[0] = 1
        if hp_on:
            for i in range(6):
                hp[i] = hp_new[i]
                f_prev[i] = f_meas[i]
            flags[1] = 1
    return finish(out, scale, lo, hi, force, volts)
