"""The simulated hydraulic motion base: platform, six valve-controlled cylinders, power pack,
sensors and converters, board watchdog and fault injection.

The state lives in a compiled kernel (:mod:`hal.sil.kernel`, where the numerical scheme is
described); this class holds the parameters, converts between volts and physics at the I/O
boundary, and schedules faults. Everything comes from the rig configuration (docs/rigs.md values in
``config/*.toml``); the plant-side overrides of the uncertainty set change only the plant, never
the controller's nominal model.

AD channels returned by :meth:`HydraulicPlant.read`, in volts: the six LVDTs (leg 1..6; the
stroke ``min_length_m .. max_length_m`` spans ``io.lvdt_range_v``), then the pressure channels:
chamber A and B of leg 1, ..., of leg 6, supply, return (``io.pressure_range_pa`` over
``io.pressure_range_v``). Every channel is quantised to the AD's resolution and clipped to its
range; LVDTs and transducers carry Gaussian noise (``sil.*_noise_*``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hal.sil import kernel as K
from stewartd.errors import StewartdError

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

ATMOSPHERE_PA = 101325.0
FAULT_KINDS = ("lvdt_break", "lvdt_stuck", "valve_stuck", "supply_loss", "noise_burst",
               "board_read_error", "board_timeout")
#: faults of the board's link, not of the physics: the SIL board acts on them (hal.sil.board)
BOARD_FAULTS = ("board_read_error", "board_timeout")
_LEG_FAULTS = ("lvdt_break", "lvdt_stuck", "valve_stuck")


class PlantError(StewartdError, ValueError):
    """Raised for a plant set-up or command that cannot be carried out (bad fault, bad step)."""


@dataclass(frozen=True)
class PlantOverrides:
    """Plant-side parameters that differ from the rig's nominal ones (a point of the
    uncertainty set, or beyond it for robustness runs). The controller never sees these."""

    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    com_offset_m: tuple[float, float, float] | None = None
    bulk_modulus_pa: float | None = None
    dead_volume_m3: float | None = None
    #: the static, Coulomb and viscous friction of every leg, times this
    friction_scale: float = 1.0
    #: the servo valves' spool time constant, times this
    valve_time_constant_scale: float = 1.0
    #: the pump's set (supply) pressure, in place of the rig's (a sagging supply)
    supply_pa: float | None = None
    #: the LVDT and pressure transducer noise, times this
    sensor_noise_scale: float = 1.0
    #: samples of AD delay on top of the rig's ``sil.ad_delay_samples`` (a cycle each)
    extra_delay_samples: int = 0

    def __post_init__(self):
        for name in ("mass_scale", "inertia_scale", "bulk_modulus_pa", "dead_volume_m3",
                     "friction_scale", "valve_time_constant_scale", "supply_pa"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise PlantError(f"plant override {name} must be a positive number, got {v!r}")
        v = self.sensor_noise_scale
        if not (math.isfinite(v) and v >= 0):
            raise PlantError(f"plant override sensor_noise_scale must be a number >= 0, got {v!r}")
        d = self.extra_delay_samples
        if not (isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 100):
            raise PlantError(f"plant override extra_delay_samples must be a whole number 0..100, "
                             f"got {d!r}")
        if self.com_offset_m is not None:
            c = tuple(float(v) for v in self.com_offset_m)
            if len(c) != 3 or not all(math.isfinite(v) for v in c):
                raise PlantError(f"plant override com_offset_m must be three numbers, got {c!r}")
            object.__setattr__(self, "com_offset_m", c)


@dataclass(frozen=True)
class Fault:
    """A fault switched on at ``at_s`` of simulated time.

    kinds: ``lvdt_break`` (leg's channel at the upper rail), ``lvdt_stuck`` (leg's channel
    frozen at its value when the fault starts), ``valve_stuck`` (leg's spool stuck at
    ``offset_v`` of command, whatever is written), ``supply_loss`` (pump stops; the accumulator
    and the supply pressure then drain), ``noise_burst`` (extra Gaussian noise of ``rms_v`` on
    every AD channel for ``duration_s``), ``board_read_error`` and ``board_timeout`` (the
    board's link: every read fails, or times out, for ``duration_s``; the physics goes on).
    """

    kind: str
    at_s: float
    leg: int | None = None
    offset_v: float = 0.0
    duration_s: float = 0.0
    rms_v: float = 0.0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise PlantError(f"unknown fault kind {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise PlantError(f"fault {self.kind}: at_s must be a time >= 0, got {self.at_s!r}")
        if self.kind in _LEG_FAULTS:
            if not isinstance(self.leg, int) or not 1 <= self.leg <= 6:
                raise PlantError(f"fault {self.kind}: leg must be 1..6, got {self.leg!r}")
        if self.kind == "noise_burst" and not (self.duration_s > 0 and self.rms_v > 0):
            raise PlantError("fault noise_burst needs duration_s > 0 and rms_v > 0")
        if self.kind in BOARD_FAULTS and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise PlantError(f"fault {self.kind} needs duration_s > 0, got {self.duration_s!r}")
        if not math.isfinite(self.offset_v):
            raise PlantError(f"fault {self.kind}: offset_v must be finite")


@dataclass(frozen=True)
class PlantTruth:
    """The simulator's true state (for tests and reports only; controllers see AD volts)."""

    time_s: float
    pose: np.ndarray
    pose_rate: np.ndarray
    leg_lengths_m: np.ndarray
    leg_velocities_m_s: np.ndarray
    pressure_a_pa: np.ndarray
    pressure_b_pa: np.ndarray
    supply_pa: float
    spool: np.ndarray  # fraction of full opening, -1..1
    valve_v: np.ndarray  # the DA output the valves were driven with (after watchdog and faults)
    accumulator_oil_m3: float
    dump_open: bool


@dataclass
class _FaultState:
    pending: list[Fault] = field(default_factory=list)
    active: list[Fault] = field(default_factory=list)


class HydraulicPlant:
    """The SIL motion base. ``step`` advances it with the valve voltages held; ``read`` gives the
    AD channel voltages; ``truth`` the true state (tests only)."""

    def __init__(self, rig: RigConfig, seed: int = 0, overrides: PlantOverrides | None = None,
                 initial_pose=None, faults=()):
        # the plant senses all 20 of the paper's board (6 LVDTs, 12 chambers, supply, return)
        # and its board carries the rig's layout of them (an aux channel reads 0 V)
        from stewartd.rig.layout import STANDARD

        layout = rig.channel_layout
        self._select = (None if layout.names == STANDARD else
                        np.array([STANDARD.index(n) if n in STANDARD else 20 for n in layout.names]))
        self._sensed = np.zeros(21)
        self.rig = rig
        self.overrides = overrides or PlantOverrides()
        self._rng = np.random.default_rng(seed)
        base, plat = rig.joints_m
        self._B = np.ascontiguousarray(base)
        self._P = np.ascontiguousarray(plat)
        self._par = self._parameters(rig, self.overrides)
        self._state = np.zeros(K.N_STATE)
        self._flow = np.zeros(K.N_FLOW)
        self._wrench = np.zeros(6)
        io = rig.io
        self._da_lo, self._da_hi = io.da_range_v
        self._da_step = io.da_step_v
        self._da_codes = 2**io.da_bits - 1
        self._ad_lo = io.ad_range_v[0]
        self._ad_step = io.ad_step_v
        self._ad_codes = 2**io.ad_bits - 1
        self._valve_full_v = max(abs(v) for v in io.da_range_v)
        self._max_sub = rig.sil.max_substep_s
        self._watchdog_s = io.watchdog_s
        self._since_update_s = 0.0
        self._valve_v = np.zeros(6)  # DA output currently held
        self._valve_frac = np.zeros(6)
        self._stuck = np.full(6, np.nan)
        self._dump = False
        self._lvdt_break = np.zeros(6, dtype=bool)
        self._lvdt_frozen = np.full(6, np.nan)
        self._noise_until_s = -1.0
        #: the board-link fault in force (``BOARD_FAULTS``) and until when; the SIL board
        #: looks at these on every read
        self.link_fault: Fault | None = None
        self.link_fault_until_s = -1.0
        self._noise_rms_v = 0.0
        self._faults = _FaultState()
        for f in faults:
            self.schedule(f)
        self._delay: list[np.ndarray | None] = [None] * (rig.sil.ad_delay_samples + self.overrides.extra_delay_samples)
        self._y = np.empty(6)
        self._yd = np.empty(6)
        # sensor scalings
        lmin, lmax = rig.legs.min_length_m, rig.legs.max_length_m
        vlo, vhi = io.lvdt_range_v
        self._lvdt_gain = (vhi - vlo) / (lmax - lmin)
        self._lvdt_offset = vlo - lmin * self._lvdt_gain
        plo, phi = io.pressure_range_pa
        pvlo, pvhi = io.pressure_range_v
        self._p_gain = (pvhi - pvlo) / (phi - plo)
        self._p_offset = pvlo - plo * self._p_gain
        self._io = np.zeros(K.N_IO)
        self._io[[K.IO_DA_LO, K.IO_DA_HI, K.IO_DA_STEP, K.IO_DA_CODES, K.IO_DA_FULL]] = (
            self._da_lo, self._da_hi, self._da_step, self._da_codes, self._valve_full_v)
        self._io[[K.IO_AD_LO, K.IO_AD_STEP, K.IO_AD_CODES]] = self._ad_lo, self._ad_step, self._ad_codes
        self._io[[K.IO_LV_OFF, K.IO_LV_GAIN, K.IO_P_OFF, K.IO_P_GAIN]] = (
            self._lvdt_offset, self._lvdt_gain, self._p_offset, self._p_gain)
        noise = self.overrides.sensor_noise_scale
        self._io[K.IO_LV_NOISE] = rig.sil.lvdt_noise_m * noise * self._lvdt_gain
        self._io[K.IO_P_NOISE] = rig.sil.pressure_noise_pa * noise * self._p_gain
        self._normal = np.empty((0, 40))
        self._normal_i = 0
        self._init_state(np.zeros(6) if initial_pose is None else np.asarray(initial_pose, float))
        self._warm_kernels()

    def _warm_kernels(self) -> None:
        """Compile (or load from numba's cache) every kernel the control cycle meets, on
        scratch copies, now: left to the first read and step they cost 0.5-3 s on a cold cache
        and 5-15 ms on a warm one, inside the daemon's first cycles."""
        st = self._state.copy()
        out = np.empty(20)
        K.da_quantise(np.zeros(6), self._io.copy(), self._valve_v.copy(), self._valve_frac.copy())
        K.advance(st, self._par.copy(), self._B, self._P, self._valve_frac.copy(), self._stuck.copy(),
                  1, 1e-6, self._flow.copy(), self._wrench.copy())
        K.sense(st, self._par, self._B, self._P, self._io, np.zeros(40), 0.0,
                self._lvdt_break.copy(), self._lvdt_frozen.copy(), out)
        K.measure(st, self._par, self._B, self._P, self._y.copy(), self._yd.copy())

    # -- set-up --------------------------------------------------------------------------------

    @staticmethod
    def _parameters(rig: RigConfig, ov: PlantOverrides) -> np.ndarray:
        h, pay, sil = rig.hydraulics, rig.payload, rig.sil
        par = np.zeros(K.N_PAR)
        com = pay.com_offset_m if ov.com_offset_m is None else ov.com_offset_m
        par[K.P_MASS] = pay.mass_kg * ov.mass_scale
        par[[K.P_IX, K.P_IY, K.P_IZ]] = np.array(pay.inertia_kg_m2) * ov.inertia_scale
        par[[K.P_CX, K.P_CY, K.P_CZ]] = com
        par[K.P_G] = pay.gravity_m_s2
        par[K.P_Z0] = rig.neutral_height_m
        par[K.P_ROD] = h.rod_piston_mass_kg
        par[K.P_AA], par[K.P_AB] = h.piston_area_m2, h.annulus_area_m2
        par[K.P_LMIN], par[K.P_LMAX] = rig.legs.min_length_m, rig.legs.max_length_m
        par[K.P_VDEAD] = h.dead_volume_m3 if ov.dead_volume_m3 is None else ov.dead_volume_m3
        par[K.P_BETA] = h.bulk_modulus_pa if ov.bulk_modulus_pa is None else ov.bulk_modulus_pa
        par[K.P_LEAK] = h.leakage_m3_s_pa
        par[K.P_KV] = h.valve_flow_coefficient_m3_s_pa05
        par[K.P_UNDERLAP] = h.valve_underlap_fraction
        par[K.P_TAU] = h.valve_time_constant_s * ov.valve_time_constant_scale
        par[K.P_PT] = h.tank_pa
        par[K.P_PSET] = h.supply_pa if ov.supply_pa is None else ov.supply_pa
        par[K.P_PUMPQ] = h.pump_flow_m3_s
        par[K.P_PUMPBAND] = h.pump_cutoff_band_pa
        par[K.P_RELIEF] = h.relief_pa
        par[K.P_RELIEFK] = sil.relief_gain_m3_s_pa
        par[K.P_ACCV0] = h.accumulator_gas_volume_m3
        par[K.P_ACCPRE] = h.accumulator_precharge_pa + ATMOSPHERE_PA
        par[K.P_ACCN] = h.accumulator_polytropic_index
        par[K.P_LINEV] = sil.supply_line_volume_m3
        par[K.P_DUMPK] = sil.dump_flow_coefficient_m3_s_pa05
        par[K.P_DPT] = sil.orifice_transition_pa
        par[K.P_PMIN] = sil.vapour_pressure_pa
        f = ov.friction_scale
        par[K.P_FS], par[K.P_FC] = h.friction_static_n * f, h.friction_coulomb_n * f
        par[K.P_VS], par[K.P_FV] = h.friction_stribeck_speed_m_s, h.friction_viscous_n_s_m * f
        par[K.P_VEPS] = sil.friction_smoothing_m_s
        par[K.P_KCUSH], par[K.P_CCUSH] = h.cushion_stiffness_n_m, h.cushion_damping_n_s_m
        par[K.P_PATM] = ATMOSPHERE_PA
        par[K.P_PUMPON] = 1.0
        par[K.P_DUMP] = 0.0
        return par

    def static_leg_loads_n(self, pose=None) -> np.ndarray:
        """Leg forces (N, positive extends) that hold the true body still at ``pose``
        (default: the current pose): ``J^T u = G``, plus each rod's own weight along its leg."""
        q = self._state[K.S_Q:K.S_Q + 6].copy() if pose is None else np.asarray(pose, float)
        R, dR = np.empty((3, 3)), np.empty((3, 3, 3))
        y, n, J = np.empty(6), np.empty((3, 6)), np.empty((6, 6))
        K.legs(q, self._B, self._P, self._par[K.P_Z0], R, dR, y, n, J)
        M, h = np.empty((6, 6)), np.empty(6)
        K.rigid_body(q, np.zeros(6), self._par, R, M, h)
        return np.linalg.solve(J.T, h) + self._par[K.P_ROD] * self._par[K.P_G] * n[2]

    def _null_flows(self, pa, pb, u, ps):
        """Net oil flow into chambers A and B at rest for spool fraction u (m^3/s)."""
        par = self._par
        kv, dl, pt, dpt, leak = par[K.P_KV], par[K.P_UNDERLAP], par[K.P_PT], par[K.P_DPT], par[K.P_LEAK]
        o_pa = min(max(u + dl, 0.0), 1.0)
        o_at = min(max(-u + dl, 0.0), 1.0)
        law = lambda dp: dp / (dp * dp + dpt * dpt) ** 0.25  # noqa: E731 (kernel's law)
        qa = kv * o_pa * law(ps - pa) - kv * o_at * law(pa - pt) - leak * (pa - pb)
        qb = kv * o_at * law(ps - pb) - kv * o_pa * law(pb - pt) + leak * (pa - pb)
        return qa, qb

    def _rest_pressures(self, u, ps):
        """Chamber pressures at which no oil flows with the spool at u and the piston at rest."""
        from scipy.optimize import fsolve

        pt = self._par[K.P_PT]
        mid = 0.5 * (ps + pt)
        sol = fsolve(lambda p: np.array(self._null_flows(p[0], p[1], u, ps)) * 1e6, [mid, mid],
                     xtol=1e-12)
        return float(sol[0]), float(sol[1])

    def null_bias_v(self, pose=None, supply_pa=None) -> np.ndarray:
        """Valve voltage per leg that holds the platform still at ``pose`` (default: current):
        the small spool offset at which the rest pressures of the asymmetric cylinder carry the
        static leg load exactly (about one DA step here). At 0 V they do not, and the platform
        creeps: that is the physics of a critically lapped valve on a single-rod cylinder."""
        from scipy.optimize import brentq

        loads = self.static_leg_loads_n(pose)
        ps = self._state[K.S_PS] if supply_pa is None else supply_pa
        AA, AB = self._par[K.P_AA], self._par[K.P_AB]
        dl = self._par[K.P_UNDERLAP]
        bias = np.empty(6)
        for i in range(6):
            def imbalance(u, load=loads[i]):
                pa, pb = self._rest_pressures(u, ps)
                return pa * AA - pb * AB - load
            bias[i] = brentq(imbalance, -dl * 0.99, dl * 0.99, xtol=1e-12) * self._valve_full_v
        return bias

    def _supply_rest_pa(self) -> float:
        """Supply pressure at which the pump delivers the valves' null draw (compensator band)."""
        par = self._par
        ps = par[K.P_PSET]
        for _ in range(50):
            draw = 0.0
            for i in range(6):
                u = self._valve_frac[i]
                pa, pb = self._state[K.S_PA + i], self._state[K.S_PB + i]
                o = min(max(u + par[K.P_UNDERLAP], 0.0), 1.0), min(max(-u + par[K.P_UNDERLAP], 0.0), 1.0)
                law = lambda dp: dp / (dp * dp + par[K.P_DPT] ** 2) ** 0.25  # noqa: E731
                draw += par[K.P_KV] * (o[0] * law(ps - pa) + o[1] * law(ps - pb))
            ps_new = par[K.P_PSET] - par[K.P_PUMPBAND] * draw / par[K.P_PUMPQ]
            if abs(ps_new - ps) < 1e-3:
                break
            ps = ps_new
        return float(ps)

    def _init_state(self, pose: np.ndarray) -> None:
        """Start at rest at ``pose``, hydraulics on, valves driven with the balancing null bias
        (DA-quantised), chambers at the pressures that carry the load: a platform that a real
        rig would show hovering after it settled."""
        s = self._state
        s[:] = 0.0
        s[K.S_Q:K.S_Q + 6] = pose
        s[K.S_PS] = self._par[K.P_PSET]
        pt = self._par[K.P_PT]
        s[K.S_PA:K.S_PA + 6] = s[K.S_PB:K.S_PB + 6] = 0.5 * (s[K.S_PS] + pt)
        for _ in range(3):  # supply pressure and chamber pressures depend on each other
            s[K.S_PS] = self._supply_rest_pa()
            bias = self.null_bias_v(pose, s[K.S_PS])
            self._valve_v = self._quantise_da(bias)
            self._valve_frac = self._valve_v / self._valve_full_v
            for i in range(6):  # pressures that carry the load exactly (at the unquantised bias)
                s[K.S_PA + i], s[K.S_PB + i] = self._rest_pressures(bias[i] / self._valve_full_v,
                                                                    s[K.S_PS])
        s[K.S_SPOOL:K.S_SPOOL + 6] = self._valve_frac
        self._initial_bias_v = bias

    # -- I/O -----------------------------------------------------------------------------------

    def _quantise_da(self, valve_v: np.ndarray) -> np.ndarray:
        out, frac = np.empty(6), np.empty(6)
        K.da_quantise(np.asarray(valve_v, dtype=float), self._io, out, frac)
        return out

    def schedule(self, fault: Fault) -> None:
        """Switch ``fault`` on when simulated time reaches ``fault.at_s``."""
        if not isinstance(fault, Fault):
            raise PlantError(f"expected a Fault, got {fault!r}")
        self._faults.pending.append(fault)
        self._faults.pending.sort(key=lambda f: f.at_s)

    def _activate_faults(self) -> None:
        t = self._state[K.S_T]
        pending = self._faults.pending
        while pending and pending[0].at_s <= t + 1e-12:
            f = pending.pop(0)
            self._faults.active.append(f)
            i = -1 if f.leg is None else f.leg - 1  # a leg fault has its leg (Fault checks)
            if f.kind == "lvdt_break":
                self._lvdt_break[i] = True
            elif f.kind == "lvdt_stuck":
                self._lvdt_frozen[i] = self._lvdt_volts()[i]
            elif f.kind == "valve_stuck":
                self._stuck[i] = float(np.clip(f.offset_v, self._da_lo, self._da_hi)) / self._valve_full_v
            elif f.kind == "supply_loss":
                self._par[K.P_PUMPON] = 0.0
            elif f.kind == "noise_burst":
                self._noise_until_s = f.at_s + f.duration_s
                self._noise_rms_v = f.rms_v
            elif f.kind in BOARD_FAULTS:
                # overlapping link faults: the link fails until the last of them ends
                self.link_fault = f
                self.link_fault_until_s = max(self.link_fault_until_s, f.at_s + f.duration_s)

    def step(self, valve_v, dt_s: float, dump_open: bool | None = None) -> None:
        """Advance by ``dt_s`` with ``valve_v`` (six volts) written to the DA at the start and
        held. ``valve_v=None`` means no DA update this period: the outputs hold until the board
        watchdog (``io.watchdog_s``) nulls them. ``dump_open`` switches the dump valve (None:
        unchanged)."""
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise PlantError(f"dt_s must be a positive time, got {dt_s!r}")
        if valve_v is not None:
            v = valve_v if isinstance(valve_v, np.ndarray) and valve_v.dtype == np.float64 \
                else np.asarray(valve_v, dtype=float)
            if v.shape != (6,) or not K.da_quantise(v, self._io, self._valve_v, self._valve_frac):
                raise PlantError(f"valve_v must be six finite volts, got {valve_v!r}")
            self._since_update_s = 0.0
        elif self._since_update_s >= self._watchdog_s and self._valve_v.any():
            K.da_quantise(np.zeros(6), self._io, self._valve_v, self._valve_frac)
        if dump_open is not None:
            self._dump = bool(dump_open)
            self._par[K.P_DUMP] = 1.0 if self._dump else 0.0
        if self._faults.pending:
            self._activate_faults()
        n_sub = max(1, math.ceil(dt_s / self._max_sub - 1e-9))
        K.advance(self._state, self._par, self._B, self._P, self._valve_frac, self._stuck, n_sub,
                  dt_s / n_sub, self._flow, self._wrench)
        if valve_v is None:
            self._since_update_s += dt_s
        if self._normal_i >= len(self._normal):
            self._refill_noise()  # the same draws, in the same order, outside a read

    def set_external_wrench(self, wrench) -> None:
        """A constant external load on the platform from now on (a payload shifting, a person
        stepping on): generalized forces ``[F_u, F_v, F_w, T_alpha, T_beta, T_gamma]`` in N and
        N m per rad of the Euler angles, z up. For tests and rehearsals."""
        w = np.asarray(wrench, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise PlantError(f"the external wrench must be six finite numbers, got {wrench!r}")
        self._wrench[:] = w

    @property
    def time_s(self) -> float:
        return float(self._state[K.S_T])

    def _lvdt_volts(self) -> np.ndarray:
        K.measure(self._state, self._par, self._B, self._P, self._y, self._yd)
        return self._lvdt_offset + self._lvdt_gain * self._y

    def _refill_noise(self) -> None:
        """The next 1000 reads' noise (40 000 draws: ~0.5 ms, so not inside a read)."""
        self._normal = self._rng.standard_normal((1000, 40))
        self._normal_i = 0

    def read(self) -> np.ndarray:
        """AD channel voltages in the rig's layout (``io.ad_channels``; the paper's board: six
        LVDTs, then A1, B1, ..., A6, B6, supply, return)."""
        if self._normal_i >= len(self._normal):
            self._refill_noise()  # normally done by step(), outside the reader's cycle
        normal = self._normal[self._normal_i]
        self._normal_i += 1
        burst = self._noise_rms_v if self._noise_until_s > self._state[K.S_T] - 1e-12 else 0.0
        out = np.empty(20)
        K.sense(self._state, self._par, self._B, self._P, self._io, normal, burst,
                self._lvdt_break, self._lvdt_frozen, out)
        if self._select is not None:
            self._sensed[:20] = out
            out = self._sensed[self._select]
        if self._delay:
            self._delay.append(out)
            delayed = self._delay.pop(0)
            if delayed is not None:  # else the line is still filling: the sample just taken
                out = delayed
        return out

    @property
    def truth(self) -> PlantTruth:
        s = self._state
        K.measure(s, self._par, self._B, self._P, self._y, self._yd)
        from hal.sil.kernel import accumulator_oil

        return PlantTruth(
            time_s=float(s[K.S_T]), pose=s[K.S_Q:K.S_Q + 6].copy(), pose_rate=s[K.S_QD:K.S_QD + 6].copy(),
            leg_lengths_m=self._y.copy(), leg_velocities_m_s=self._yd.copy(),
            pressure_a_pa=s[K.S_PA:K.S_PA + 6].copy(), pressure_b_pa=s[K.S_PB:K.S_PB + 6].copy(),
            supply_pa=float(s[K.S_PS]), spool=s[K.S_SPOOL:K.S_SPOOL + 6].copy(),
            valve_v=self._valve_v.copy(), accumulator_oil_m3=float(accumulator_oil(s[K.S_PS], self._par)),
            dump_open=self._dump)

    @property
    def active_faults(self) -> tuple[Fault, ...]:
        return tuple(self._faults.active)

    @property
    def flow_integrals(self) -> np.ndarray:
        """Oil bookkeeping (m^3 at the reference density): net inflow of chambers A1..A6,
        B1..B6, supply node, pump delivery, relief and dump, cavitation fill. For tests."""
        return self._flow.copy()
