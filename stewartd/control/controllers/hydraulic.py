r"""The hydraulic-aware law: robust law 2 (docs/paper-notes.md section 7) plus what the paper
says is missing, the hydraulics (issue 12). Each added part is switched in
``[controller.hydraulic]`` (:class:`stewartd.rig.config.HydraulicAware`) for ablation.

The valve command is the sum of three terms, in volts (the base class maps the law's force
through the force scale ``f_s`` to volts, so the law returns ``f_s`` times this sum):

.. math::

    V = \underbrace{(-K_{p1} e - K_{v1} \dot e + p_1) / f_s}_{\text{law 2}}
        + \underbrace{V_{full}\, \frac{A_A v_{ff}}{k_v \sqrt{\Delta p(v_{ff}, p_L + F_f / A_A,
        p_S)}}}_{\text{flow feedforward, underlap taken out}}
        - \underbrace{k_p\, \mathrm{HP}(p_L)}_{\text{pressure feedback}}

1. **Law 2** unchanged (``mu1 = (e_dot + S1 e) rho1``, its boundary layer and the design's
   ``rho1``), with gains of its own (``kp_n_m``, ``kv_n_s_m`` of the sub-table, else
   ``controller.*``).
2. **Flow feedforward**: a servo valve meters flow, so volts set velocity. With the spool at
   fraction ``u`` (``V / V_full``, full opening at the DA's full scale), a critically lapped
   4-way valve and a single-rod cylinder (``alpha = A_B / A_A``) moving steadily at ``v``:
   extending, ``k_v u sqrt(p_S - p_A) = A_A v`` and ``k_v u sqrt(p_B - p_T) = A_B v``;
   retracting, ``k_v |u| sqrt(p_A - p_T) = A_A |v|`` and ``k_v |u| sqrt(p_S - p_B) = A_B |v|``.
   With the load pressure ``p_L = p_A - alpha p_B`` (leg force over ``A_A``) these give the
   drop across the metering land of chamber A:

   - extending: ``Delta p = (p_S - alpha p_T - p_L) / (1 + alpha^3)``,
   - retracting: ``Delta p = (alpha p_S - p_T + p_L) / (1 + alpha^3)``,

   and ``u = A_A v / (k_v sqrt(Delta p))``: zero at ``v = 0`` from both sides (the sign
   changes with ``v``, the drop switches between the two expressions at the reversal).
   ``k_v`` is the rig file's land coefficient (rated flow at half the rated drop). The valve's
   underlap ``d`` (``hydraulics.valve_underlap_fraction``) opens the metering land ``d`` further
   in the flow's direction, and inside ``|u| < d`` both lands (about twice the gain): the
   command is ``u - d sign(u)`` for ``|u| >= 2 d`` and ``u / 2`` inside (continuous). **Load-
   pressure compensation** takes ``p_L`` and ``p_S`` from the transducers (``p_L`` from the
   nominal static load ``G1`` at neutral where they are missing; ``p_S`` from
   ``hydraulics.supply_pa`` without a supply transducer); switched off, ``p_L = 0`` and the
   rated supply (and no friction compensation, which acts through ``p_L``). ``Delta p`` is floored at ``min_land_drop_pa``.
3. **Valve-lag compensation**: ``v_ff = y_dot_d + T_lead y_ddot_d``, ``T_lead`` the spool's time
   constant plus half a period (the output is held over the period after the sample): the
   first-order spool lag inverted to first order. A known trajectory (profile, move) gives
   ``y_dot_d`` and ``y_ddot_d``; a command without them (a host's stream, a hold: the loop
   passes zeros) gets them from backward differences of the commanded leg lengths, each
   low-passed (``stream_filter_hz``): only what the stream has already given, no preview.
4. **Pressure feedback** (dynamic pressure feedback): ``-k_p HP(p_L)`` per leg, ``HP`` a
   first-order high-pass at ``pressure_highpass_hz``. It acts like extra leakage across the
   piston at the frequencies of the hydraulic-mechanical modes (damping them) and like nothing
   at the static load (the stiffness stays the position loop's). The loop it closes (valve to
   chamber pressure) is fast and limited by its delay: the sample's age, the hold, any AD
   latency, all whole periods. Its gain ``k_p`` is therefore set for a loop rate
   (``pressure_feedback_rate_hz``, 1 kHz) and scaled by ``rate / pressure_feedback_rate_hz``
   below it, which keeps ``k_p T`` (the loop's phase lag at its crossover) as tuned. Measured in
   SIL on the prototype, engage and a 2 s hold with one or two samples of AD latency: the full
   0.2 V/bar rings to the valves' rails at 500 Hz and trips the chamber-pressure limit at
   250 Hz; 0.1 V/bar at 500 Hz and 0.05 V/bar at 250 Hz hold still (0.025-0.037 V rms).
5. **Friction compensation** (through the feedforward's load): the rig file's Stribeck
   friction ``F_f(v) = (F_C + (F_S - F_C) exp(-(v/v_S)^2)) tanh(v/v_eps) + F_v v``
   (``v_eps`` = ``friction_smoothing_m_s``: smooth through zero) of the desired leg velocity
   enters ``p_L`` in place of the friction of the measured speed that a measured load pressure
   already holds: ``p_L += (F_f(v_d) - F_f(y_dot)) / A_A`` with transducers, ``F_f(v_d) / A_A``
   without. A first version added ``F_f(v_d)`` to law 2's force, as the paper's force model
   would have it: in SIL it overshot by about 1 % at 0.6 Hz (through a flow valve a force term
   is a velocity term, and the measured load pressure already carries the friction).

**Measured pressures.** The law reads the loop's (14,) pressure buffer (A1, B1, ..., A6, B6,
supply, return; Pa gauge, NaN where the rig has no transducer) through ``bind_pressures``
(``uses_pressures``). A rig missing any chamber transducer gets the pressure feedback
switched off and the nominal load in the feedforward, said in ``disabled`` (part -> reason;
the daemon logs it); ``require_pressures = true`` refuses to build instead. A cycle whose
chamber pressures are not finite (none bound, a broken channel) runs that cycle without them
(nominal load, no pressure feedback; counted in ``pressure_fallback_cycles``); a supply or
return pressure that is not finite is replaced by the rated one. A cycle
whose inputs are not finite leaves every filter state as it was (the base class nulls it).

**Stability: what is assumed, proved and only simulated.**

- *Assumed*: the plant is the paper's rigid body (Assumptions 1-3) driven through six
  valve-controlled cylinders: spool first order, square-root orifices, compressible chambers,
  Stribeck friction; the valve and cylinder parameters near the rig file's.
- *Proved* (by hand, and by the tests of the algebra): the feedforward is the exact inverse of
  the steady flow balance above, so under steady motion with the rig file's valve and the
  measured pressures it commands exactly the flow ``A_A v_ff``; the lead inverts the spool lag
  to first order in ``T_lead s``. Every added term is bounded (the feedforward by the DA range
  after clipping, the high-pass of a bounded pressure), so in
  the paper's force model (volts proportional to force) they enter law 2's error dynamics as a
  bounded disturbance; law 2's uniform ultimate boundedness (Theorem 2) then holds **if**
  ``rho1`` covers that disturbance as well as ``phi1``. The design's ``rho1`` does not include
  it, so no certificate is claimed for this law.
- *Proved for the linearised single leg only*: the pressure feedback adds ``K_q k_p`` to the
  valve's flow-pressure coefficient and therefore damping to the hydraulic mode; it does not
  change the static stiffness (the high-pass) and for the ideal valve (no spool lag) it cannot
  destabilise the leg for any ``k_p >= 0``. With the 13 ms spool, too large a gain does.
- *Only simulated*: the coupled six-leg behaviour with the spool lag, the supply sag, the
  quantised sensors and the gains of the rig files (SIL runs, ``stewartctl sim`` and
  ``stewartctl characterise``; the figures are in docs/benchmarks.md). The supervisor's authority is
  unchanged: it re-checks every cycle whatever this law commands.

Cost: preallocated buffers, numpy ``out=`` operations on the six legs, no allocation a cycle but
numpy's scalar temporaries (``tools/bench_controllers.py``). Compiled (``use_compiled``: the
kernel :func:`stewartd.control.compiled.hydraulic_aware`, the same operations leg by leg) the
step is one call; it reads the bound pressure buffer at each call (``bind_pressures`` may come
before or after ``use_compiled``) and updates the committed filter states and the fallback
counter in place, so either form can take over from the other.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.controllers.base import Controller, boundary_layer

if TYPE_CHECKING:
    from stewartd.control.design import Design

_BAR_PA = 1.0e5


class HydraulicAwareController(Controller):
    name = "hydraulic-aware"
    needs_design = True
    design: Design  # needs_design: Controller refuses None
    uses_pressures = True

    def __init__(self, rig, design=None):
        super().__init__(rig, design)
        c = rig.controller
        h = c.hydraulic
        hy = rig.hydraulics
        self.settings = h
        self.kp = c.kp_n_m if h.kp_n_m is None else h.kp_n_m
        self.kv = c.kv_n_s_m if h.kv_n_s_m is None else h.kv_n_s_m
        self.s1, self.eps1 = c.s1_per_s, c.eps1
        # the valve and cylinder the feedforward inverts: rig-file quantities only
        self.area_a_m2 = hy.piston_area_m2
        self.area_b_m2 = hy.annulus_area_m2
        self.alpha = hy.annulus_area_m2 / hy.piston_area_m2
        self._inv_1a3 = 1.0 / (1.0 + self.alpha**3)
        self.k_land = hy.valve_flow_coefficient_m3_s_pa05
        self.full_v = max(abs(v) for v in rig.io.da_range_v)
        self.rated_supply_pa = hy.supply_pa
        self.rated_tank_pa = hy.tank_pa
        self.min_drop_pa = h.min_land_drop_pa
        self.underlap_v = hy.valve_underlap_fraction * self.full_v
        # volts per (m/s) of leg velocity per 1/sqrt(Pa) of land drop: V = ff_gain v / sqrt(dp)
        self._ff_gain = self.full_v * self.area_a_m2 / self.k_land
        self.lead_s = (h.valve_lead_s if h.valve_lead_s is not None
                       else hy.valve_time_constant_s + 0.5 * self.dt_s)
        self.friction = (hy.friction_static_n, hy.friction_coulomb_n,
                         hy.friction_stribeck_speed_m_s, hy.friction_viscous_n_s_m)
        self.friction_eps_m_s = h.friction_smoothing_m_s
        # pressure feedback: volts per N of leg force (p_L = F / A_A), first-order high-pass;
        # the gain scaled with the loop rate below the rate it is set for (a delay-limited loop)
        rate_scale = min(1.0, rig.loop.rate_hz / h.pressure_feedback_rate_hz)
        #: the pressure feedback gain in use (V/bar): the configured one, times the rate scale
        self.pressure_feedback_v_per_bar = h.pressure_feedback_v_per_bar * rate_scale
        self.kpf_v_per_n = self.pressure_feedback_v_per_bar / _BAR_PA / self.area_a_m2
        self._hp_a = 1.0 / (1.0 + 2.0 * math.pi * h.pressure_highpass_hz * self.dt_s)
        self._stream_a = 1.0 - math.exp(-2.0 * math.pi * h.stream_filter_hz * self.dt_s)
        # the parts, as configured, then as the rig's transducers allow
        self.flow_feedforward = h.flow_feedforward
        self.load_pressure_compensation = h.load_pressure_compensation
        self.valve_lag_compensation = h.valve_lag_compensation
        self.pressure_feedback = h.pressure_feedback and self.kpf_v_per_n > 0
        self.friction_compensation = h.friction_compensation
        self.stream_derivatives = h.stream_derivatives
        #: parts switched off (or degraded) because the rig lacks a transducer: part -> reason
        self.disabled: dict[str, str] = {}
        if self.pressure_feedback and rate_scale < 1.0:
            self.disabled["pressure_feedback_gain"] = (
                f"{self.pressure_feedback_v_per_bar:.3g} V/bar at {rig.loop.rate_hz:g} Hz: the "
                f"configured {h.pressure_feedback_v_per_bar:g} V/bar is for "
                f"{h.pressure_feedback_rate_hz:g} Hz (controller.hydraulic.pressure_feedback_rate_hz)")
        layout = rig.channel_layout
        present = layout.pressure_present
        missing = [n for n in layout.missing if n not in ("supply", "return")]
        self.chambers_measured = not missing
        self.supply_measured = bool(present[12])
        self.tank_measured = bool(present[13])
        if missing:
            why = f"no transducer for {', '.join(missing)}"
            if h.require_pressures:
                raise ValueError(f"controller {self.name}: {why} (controller.hydraulic."
                                 "require_pressures is set)")
            if self.pressure_feedback:
                self.pressure_feedback = False
                self.disabled["pressure_feedback"] = f"{why}: switched off"
            if self.flow_feedforward and self.load_pressure_compensation:
                self.disabled["measured_load_pressure"] = (
                    f"{why}: the feedforward uses the nominal static load instead")
        if (self.flow_feedforward and self.load_pressure_compensation and not self.supply_measured):
            self.disabled["measured_supply"] = "no supply transducer: the rated supply is used"
        # nominal static load pressure of each leg at neutral (G1 / A_A), where not measured
        from stewartd.rig.dynamics import linkspace

        g1 = linkspace(rig, np.zeros(6), np.zeros(6)).G1
        self.nominal_load_pa = np.asarray(g1, dtype=float) / self.area_a_m2
        # stream primed, pressure high-pass primed, pressure fallback cycles: one int64 array
        # that the compiled kernel updates in place (the three are properties over it)
        self._flags = np.zeros(3, dtype=np.int64)
        self.pressures_pa = np.full(14, np.nan)  # until the loop binds its buffer
        self._bind_views()
        # buffers (committed state and this cycle's candidates)
        self._e = np.zeros(6)
        self._ed = np.zeros(6)
        self._u = np.zeros(6)
        self._v = np.zeros(6)
        self._t = np.zeros(6)
        self._t2 = np.zeros(6)
        self._neg = np.zeros(6, dtype=bool)
        self._small = np.zeros(6, dtype=bool)
        self._ft = np.zeros(6)
        self._ft2 = np.zeros(6)
        self._fm = np.zeros(6)
        #: the friction compensation's part of the feedforward's load pressure (Pa), last cycle
        self.friction_load_pa = np.zeros(6)
        self._pl = np.zeros(6)
        self._ffv = np.zeros(6)
        self._force_meas = np.zeros(6)
        self._hp = np.zeros(6)  # high-passed leg force (N), committed
        self._hp_new = np.zeros(6)
        self._f_prev = np.zeros(6)  # last leg force from the pressures (N), committed
        self._yd_prev = np.zeros(6)  # stream: last commanded leg lengths, committed
        self._vs = np.zeros(6)  # stream: filtered velocity, committed
        self._as = np.zeros(6)  # stream: filtered acceleration, committed
        self._vs_new = np.zeros(6)
        self._as_new = np.zeros(6)
        #: the last cycle's terms (volts each), for tests and studies
        self.terms_v = {"feedback": np.zeros(6), "feedforward": np.zeros(6),
                        "pressure": np.zeros(6)}

    # -- counters and filter flags (over the int64 array the compiled kernel updates) --------

    @property
    def pressure_fallback_cycles(self) -> int:
        """Cycles run without the chamber pressures (none bound, or not finite)."""
        return int(self._flags[2])

    @pressure_fallback_cycles.setter
    def pressure_fallback_cycles(self, n: int) -> None:
        self._flags[2] = n

    @property
    def _stream_primed(self) -> bool:
        return bool(self._flags[0])

    @_stream_primed.setter
    def _stream_primed(self, primed: bool) -> None:
        self._flags[0] = primed

    @property
    def _hp_primed(self) -> bool:
        return bool(self._flags[1])

    @_hp_primed.setter
    def _hp_primed(self, primed: bool) -> None:
        self._flags[1] = primed

    # -- the loop's pressures --------------------------------------------------------------

    def bind_pressures(self, pressures_pa: np.ndarray) -> None:
        super().bind_pressures(pressures_pa)
        self._bind_views()

    def _bind_views(self) -> None:
        """Views of the bound buffer (made once: the loop rewrites it in place)."""
        p = self.pressures_pa
        assert p is not None  # bound
        self._p_a, self._p_b, self._p_used = p[0:12:2], p[1:12:2], p[0:12]

    # -- the law ------------------------------------------------------------------------------

    def _stream(self, y_d):
        """Backward differences of the commanded leg lengths, low-passed: the desired velocity
        and acceleration a stream has given so far (candidates, committed after the cycle)."""
        vs, acc = self._vs_new, self._as_new
        if not self._stream_primed:
            vs[:] = 0.0
            acc[:] = 0.0
            return vs, acc
        a, inv_dt = self._stream_a, 1.0 / self.dt_s
        t = np.subtract(y_d, self._yd_prev, out=self._t)
        t *= inv_dt
        t -= self._vs
        t *= a
        np.add(self._vs, t, out=vs)  # vs = vs_prev + a (raw - vs_prev)
        t2 = np.subtract(vs, self._vs, out=self._t2)
        t2 *= inv_dt
        t2 -= self._as
        t2 *= a
        np.add(self._as, t2, out=acc)
        return vs, acc

    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d):
        fs = self.force_scale_n_per_v
        terms = self.terms_v
        # law 2, in buffers (robust_geometric.py)
        e = np.subtract(y, y_d, out=self._e)
        ed = np.subtract(y_dot, y_dot_d, out=self._ed)
        rho1 = self.design.rho1(math.sqrt(float(e @ e)), math.sqrt(float(ed @ ed)))
        mu1 = np.multiply(e, self.s1, out=self._t)
        mu1 += ed
        mu1 *= rho1
        u = np.multiply(e, -self.kp, out=self._u)
        u -= self.kv * ed
        u += boundary_layer(mu1, self.eps1, rho1)
        np.divide(u, fs, out=terms["feedback"])
        # the desired motion: the trajectory's, or what the stream has given
        streamed = self.stream_derivatives and not (y_dot_d.any() or y_ddot_d.any())
        vd, ad = self._stream(y_d) if self.stream_derivatives else (y_dot_d, y_ddot_d)
        if not streamed:
            vd, ad = y_dot_d, y_ddot_d
        # pressures of this cycle (or none)
        p_ok = bool(self.chambers_measured and math.isfinite(float(self._p_used.sum())))
        if not p_ok and self.chambers_measured:
            self.pressure_fallback_cycles += 1
        # flow feedforward (volts)
        ff = terms["feedforward"]
        if self.flow_feedforward:
            v = self._ffv
            if self.valve_lag_compensation:
                np.multiply(ad, self.lead_s, out=v)
                v += vd
            else:
                v[:] = vd
            pl = self._pl
            if not self.load_pressure_compensation:
                pl[:] = 0.0
                ps, pt = self.rated_supply_pa, self.rated_tank_pa
            else:
                if p_ok:
                    np.multiply(self._p_b, -self.alpha, out=pl)
                    pl += self._p_a
                else:
                    pl[:] = self.nominal_load_pa
                fl = self.friction_load_pa
                if self.friction_compensation:
                    # the desired motion's friction in the load; the measured load already
                    # holds the friction of the measured speed: that is taken out
                    self._friction_n(vd, fl)
                    if p_ok:
                        self._friction_n(y_dot, self._fm)
                        fl -= self._fm
                    fl *= 1.0 / self.area_a_m2
                    pl += fl
                else:
                    fl[:] = 0.0
                p = self.pressures_pa
                # NaN where not measured; p is bound (uses_pressures: before the first update)
                ps, pt = float(p[12]), float(p[13])  # type: ignore[index]
                if not (self.supply_measured and math.isfinite(ps)):
                    ps = self.rated_supply_pa
                if not (self.tank_measured and math.isfinite(pt)):
                    pt = self.rated_tank_pa
            k = self._inv_1a3
            alpha = self.alpha
            d_ext = np.multiply(pl, -k, out=self._t)  # (p_S - alpha p_T - p_L) / (1 + alpha^3)
            d_ext += (ps - alpha * pt) * k
            d_ret = np.multiply(pl, k, out=self._t2)  # (alpha p_S - p_T + p_L) / (1 + alpha^3)
            d_ret += (alpha * ps - pt) * k
            np.less(v, 0.0, out=self._neg)
            np.copyto(d_ext, d_ret, where=self._neg)
            np.maximum(d_ext, self.min_drop_pa, out=d_ext)
            np.sqrt(d_ext, out=d_ext)
            np.divide(v, d_ext, out=ff)
            ff *= self._ff_gain
            dl = self.underlap_v
            if dl > 0.0:
                # the underlap opens the land an extra dl in the flow's direction (both lands,
                # twice the gain, inside 2 dl): take it out so the flow is the one asked for
                half = np.multiply(ff, 0.5, out=self._t2)
                np.abs(ff, out=self._t)
                np.less(self._t, 2.0 * dl, out=self._small)
                np.sign(ff, out=self._t)
                self._t *= dl
                ff -= self._t
                np.copyto(ff, half, where=self._small)
        else:
            ff[:] = 0.0
        # pressure feedback (volts): high-passed leg force from the chambers
        pv = terms["pressure"]
        hp = self._hp_new
        if self.pressure_feedback and p_ok:
            f = np.multiply(self._p_a, self.area_a_m2, out=self._force_meas)
            f -= self.area_b_m2 * self._p_b
            if self._hp_primed:
                np.subtract(f, self._f_prev, out=hp)  # a (hp + f - f_prev)
                hp += self._hp
                hp *= self._hp_a
            else:
                hp[:] = 0.0
            np.multiply(hp, -self.kpf_v_per_n, out=pv)
        else:
            pv[:] = 0.0
        # the sum, as the force the base class maps back to volts
        out = self._v
        np.add(ff, pv, out=out)
        out *= fs
        out += u
        if math.isfinite(float(out.sum())):
            self._commit(y_d, p_ok)
        return out

    def _friction_n(self, v, out):
        """The rig file's Stribeck friction at leg speeds ``v`` (N), ``tanh``-smoothed."""
        f_s, f_c, v_s, f_v = self.friction
        t = np.divide(v, v_s, out=self._ft)
        np.square(t, out=t)
        np.negative(t, out=t)
        np.exp(t, out=t)
        t *= f_s - f_c
        t += f_c
        t2 = np.divide(v, self.friction_eps_m_s, out=self._ft2)
        np.tanh(t2, out=t2)
        t *= t2
        np.multiply(v, f_v, out=out)
        out += t
        return out

    def _commit(self, y_d, p_ok: bool) -> None:
        """This cycle's filter states become the committed ones (only a finite cycle's)."""
        if self.stream_derivatives:
            self._vs, self._vs_new = self._vs_new, self._vs
            self._as, self._as_new = self._as_new, self._as
            self._yd_prev[:] = y_d
            self._stream_primed = True
        if self.pressure_feedback and p_ok:
            self._hp, self._hp_new = self._hp_new, self._hp
            self._f_prev[:] = self._force_meas
            self._hp_primed = True

    def reset_filters(self) -> None:
        """Forget the stream and pressure histories (the next cycle starts them again)."""
        self._stream_primed = self._hp_primed = False
        self._vs[:] = self._as[:] = self._hp[:] = 0.0

    # -- the compiled form ----------------------------------------------------------------------

    def _kernel(self, compiled):
        """The step as one :func:`~stewartd.control.compiled.hydraulic_aware` call. The gains,
        the design and the switches are taken now; the pressure buffer is read at each call
        (``self.pressures_pa``: bound before or after this, rebound by the loop for a new
        law); the committed filter states are this law's arrays, updated in place."""
        d = self.design
        f_s, f_c, v_s, f_v = self.friction
        values = {
            "kp": self.kp, "kv": self.kv, "s1": self.s1, "eps1": self.eps1,
            "sigma_hi": d.sigma_hi, "a_max": d.a_max, "design_s1": d.s1, "kappa1": d.kappa1,
            "v_max": d.v_max, "v_phys": d.v_phys, "g1_max": d.g1_max,
            "scale": self.force_scale_n_per_v, "lo": self._lo, "hi": self._hi,
            "inv_dt": 1.0 / self.dt_s, "stream_a": self._stream_a, "lead_s": self.lead_s,
            "alpha": self.alpha, "inv_1a3": self._inv_1a3,
            "rated_supply_pa": self.rated_supply_pa, "rated_tank_pa": self.rated_tank_pa,
            "min_drop_pa": self.min_drop_pa, "underlap_v": self.underlap_v,
            "ff_gain": self._ff_gain,
            "friction_static_n": f_s, "friction_coulomb_n": f_c, "friction_stribeck_m_s": v_s,
            "friction_viscous_n_s_m": f_v, "friction_eps_m_s": self.friction_eps_m_s,
            "inv_area_a": 1.0 / self.area_a_m2,
            "area_a_m2": self.area_a_m2, "area_b_m2": self.area_b_m2,
            "kpf_v_per_n": self.kpf_v_per_n, "hp_a": self._hp_a,
        }
        prm = np.array([float(values[n]) for n in compiled.HYDRAULIC_PARAMS])
        sw = np.array([int(bool(getattr(self, n))) for n in compiled.HYDRAULIC_SWITCHES],
                      dtype=np.int64)
        nominal = np.array(self.nominal_load_pa, dtype=float)
        for a in (prm, sw, nominal):
            a.flags.writeable = False
        kernel = compiled.hydraulic_aware
        vs, acc, yd_prev, hp, f_prev = self._vs, self._as, self._yd_prev, self._hp, self._f_prev
        flags, work = self._flags, np.zeros((compiled.HYDRAULIC_WORK_ROWS, 6))
        t = self.terms_v
        fb, ff, pv = t["feedback"], t["feedforward"], t["pressure"]
        fl, force, volts = self.friction_load_pa, self.force_n, self.volts

        def step(y, y_dot, y_d, y_dot_d, y_ddot_d):
            return kernel(y, y_dot, y_d, y_dot_d, y_ddot_d, self.pressures_pa, nominal, prm, sw,
                          vs, acc, yd_prev, hp, f_prev, flags, work, fb, ff, pv, fl, force,
                          volts)

        return step
