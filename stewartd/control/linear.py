"""Linearised check of one leg's loop: the valve-controlled cylinder, the velocity filter, one
control period of delay, and a linkspace PD. A small-signal stability test of gains before
they meet the plant (quantisation and saturation are not in it: the SIL run shows those).

Model, linearised at rest with the spool at null (both lands of the underlapped spool open by
the underlap; flow gain ``kq = K (sqrt(ps - p) + sqrt(p - pT))`` per chamber, flow-pressure
coefficient ``kc = K d (1/(2 sqrt(ps - p)) + 1/(2 sqrt(p - pT)))``), around chamber pressures
``p_a``, ``p_b`` and supply ``ps``::

    x' = v
    m v' = A_A p_a - A_B p_b - b v
    p_a' = beta / V_A (kq_a s - kc_a p_a - A_A v - C_L (p_a - p_b))
    p_b' = beta / V_B (-kq_b s - kc_b p_b + A_B v + C_L (p_a - p_b))
    s' = (u / (scale V_full) - s) / tau                         spool, fraction of full opening
    xf'' = w^2 (x - xf) - 2 zeta w xf'                          the velocity filter
    u = -(Kp x_d + Kv xf'_d)                                    x_d, xf'_d: delayed one period

with the delay as a first-order Pade approximant ``(1 - sT/2) / (1 + sT/2)`` on the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LoopPoles:
    stable: bool
    max_real_per_s: float
    dominant_hz: float  # frequency of the least damped (or unstable) oscillatory pole
    poles: np.ndarray


def leg_loop_poles(rig, kp_n_m: float, kv_n_s_m: float, mass_kg: float,
                   pressures_pa: tuple[float, float, float] | None = None,
                   position_m: float | None = None, force_scale_n_per_v: float | None = None,
                   cutoff_hz: float | None = None, damping: float | None = None,
                   delay_s: float | None = None, viscous_n_s_m: float | None = None) -> LoopPoles:
    h = rig.hydraulics
    stroke = rig.legs.stroke_m
    x0 = 0.5 * stroke if position_m is None else position_m
    ps, pa, pb = pressures_pa if pressures_pa is not None else (
        h.supply_pa, 0.5 * (h.supply_pa + h.tank_pa), 0.5 * (h.supply_pa + h.tank_pa))
    pt = h.tank_pa
    K = h.valve_flow_coefficient_m3_s_pa05
    d = h.valve_underlap_fraction
    kq_a = K * (math.sqrt(ps - pa) + math.sqrt(pa - pt))
    kq_b = K * (math.sqrt(ps - pb) + math.sqrt(pb - pt))
    kc_a = K * d * (0.5 / math.sqrt(ps - pa) + 0.5 / math.sqrt(pa - pt))
    kc_b = K * d * (0.5 / math.sqrt(ps - pb) + 0.5 / math.sqrt(pb - pt))
    AA, AB, beta, CL = h.piston_area_m2, h.annulus_area_m2, h.bulk_modulus_pa, h.leakage_m3_s_pa
    VA = h.dead_volume_m3 + AA * x0
    VB = h.dead_volume_m3 + AB * (stroke - x0)
    b = h.friction_viscous_n_s_m if viscous_n_s_m is None else viscous_n_s_m
    tau = h.valve_time_constant_s
    scale = rig.force_scale_n_per_v if force_scale_n_per_v is None else force_scale_n_per_v
    vfull = max(abs(v) for v in rig.io.da_range_v)
    w = 2 * math.pi * (rig.estimator.cutoff_hz if cutoff_hz is None else cutoff_hz)
    z = rig.estimator.damping if damping is None else damping
    T = 1.0 / rig.loop.rate_hz if delay_s is None else delay_s
    # states: x, v, pa, pb, s, xf, xfd, c (Pade state of the delayed command)
    A = np.zeros((8, 8))
    X, V, PA, PB, S, XF, XFD, C = range(8)
    A[X, V] = 1.0
    A[V, PA], A[V, PB], A[V, V] = AA / mass_kg, -AB / mass_kg, -b / mass_kg
    ga, gb = beta / VA, beta / VB
    A[PA, S], A[PA, PA], A[PA, V], A[PA, PB] = ga * kq_a, ga * (-kc_a - CL), -ga * AA, ga * CL
    A[PB, S], A[PB, PB], A[PB, V], A[PB, PA] = -gb * kq_b, gb * (-kc_b - CL), gb * AB, gb * CL
    A[XF, XFD] = 1.0
    A[XFD, X], A[XFD, XF], A[XFD, XFD] = w * w, -w * w, -2 * z * w
    # command before the delay: u0 = -(Kp x + Kv xf'), in spool fraction g = 1 / (scale vfull)
    g = 1.0 / (scale * vfull)
    u0 = np.zeros(8)
    u0[X], u0[XFD] = -kp_n_m * g, -kv_n_s_m * g
    # Pade: c' = (2/T) (u0 - c), delayed command = 2 c - u0
    A[C] = (2.0 / T) * u0
    A[C, C] -= 2.0 / T
    A[S] += (2.0 * np.eye(8)[C] - u0) / tau
    A[S, S] -= 1.0 / tau
    poles = np.linalg.eigvals(A)
    osc = poles[np.abs(poles.imag) > 1e-6]
    dom = osc[np.argmax(osc.real)] if len(osc) else poles[np.argmax(poles.real)]
    return LoopPoles(bool(poles.real.max() < 0), float(poles.real.max()), float(abs(dom.imag) / (2 * math.pi)),
                     poles)
