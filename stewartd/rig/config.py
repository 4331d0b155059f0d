"""Rig configuration: TOML files validated into pydantic models.

Every number that describes a rig lives in ``config/*.toml`` and arrives here; code never carries
rig values. Field names carry their unit (``_m``, ``_kg``, ``_pa``, ``_m3_s`` ...). Everything is SI
except angles, which operators give in degrees in fields whose names end in ``_deg``; the models
convert them once (``PoseLimits.as_array()`` is in m and rad).

Validation is strict: an unknown key, a missing key, a wrong type (a string for a number, a
boolean for a number), a non-finite or non-positive physical quantity, a range whose ends are
swapped, a neutral leg length outside the stroke, and joints that make the neutral pose singular
are all rejected. :func:`stewartd.rig.loader.load_rig` (which also runs the checks that need
the mathematics) collects every problem and raises one :class:`ConfigError`
naming the file, the key path and the reason of each. A file that cannot be a rig file (larger
than :data:`MAX_RIG_FILE_BYTES`, not UTF-8, not TOML, nested deeper than the parser follows) is
one file-level problem saying where, never a traceback.

Whether ``[daemon]``'s users and groups exist is a property of the machine, not of the file:
:func:`system_problems` checks it (``stewartctl config check`` unless ``--no-system``) and
:func:`permitted_ids` resolves them for the daemon. ``load_rig`` stays free of it, so that a rig
file can be checked where the rig's users do not exist (CI).

Pressures are gauge (Pa above atmosphere), as a rig's gauges read.
"""

from __future__ import annotations

import math
import os
import re
import reprlib
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from stewartd.errors import ConfigError
from stewartd.rig.geometry import neutral_heights_m
from stewartd.rig.layout import PRESSURES as PRESSURE_NAMES
from stewartd.rig.layout import STANDARD as STANDARD_CHANNELS
from stewartd.rig.layout import ChannelLayout, layout_problems
from stewartd.schema import (  # noqa: F401 - the field types, importable from here too
    _F,
    MCIS_HEAVE_NEUTRAL_M,
    Angle3,
    Fraction,
    MoogAxis,
    MoogEnvelope,
    NonNegative,
    Positive,
    PositiveInt,
    Real,
    Vec3,
    _Section,
)


def _raise_all(problems: list[str]) -> None:
    """Raise every problem a validator found at once, one ``field: reason`` a line (the loader
    splits them again and puts each under its own key path)."""
    if problems:
        raise ValueError("\n".join(problems))


# ---------------------------------------------------------------------------------------------
# Geometry


class ParametricGeometry(_Section):
    """Joints on two circles, in three pairs a chord ``d`` apart (docs/rigs.md, Geometry)."""

    kind: Literal["parametric"]
    base_radius_m: Positive
    platform_radius_m: Positive
    base_pair_spacing_m: Positive
    platform_pair_spacing_m: Positive
    base_pair_centres_deg: Angle3 = (0.0, 120.0, 240.0)
    platform_pair_centres_deg: Angle3 = (60.0, 180.0, 300.0)

    @model_validator(mode="after")
    def _chords_fit(self) -> ParametricGeometry:
        problems = []
        for side in ("base", "platform"):
            spacing = getattr(self, f"{side}_pair_spacing_m")
            radius = getattr(self, f"{side}_radius_m")
            if spacing >= 2 * radius:
                problems.append(f"{side}_pair_spacing_m: {spacing:g} m does not fit on a circle "
                                f"of radius {radius:g} m (must be below the diameter)")
        _raise_all(problems)
        return self

    def joints_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Base joints B (3, 6) in the base frame and platform joints P (3, 6) in the platform frame.

        Leg i joins base joint ``cb_k -/+ tb`` to platform joint ``cp_k -/+ tp`` as in the table
        of docs/rigs.md: base pair k carries legs 2k+1, 2k+2; the platform pair *before* the base
        pair (counter-clockwise) and the one after carry them, so that neighbouring legs cross.
        """
        tb = math.asin(self.base_pair_spacing_m / 2 / self.base_radius_m)
        tp = math.asin(self.platform_pair_spacing_m / 2 / self.platform_radius_m)
        cb = [math.radians(a) for a in self.base_pair_centres_deg]
        cp = [math.radians(a) for a in self.platform_pair_centres_deg]
        base_angles = [cb[0] - tb, cb[0] + tb, cb[1] - tb, cb[1] + tb, cb[2] - tb, cb[2] + tb]
        # Platform pairs are centred between base pairs: leg 1 uses the pair at cp[2] (300 deg,
        # i.e. -60 deg), leg 2 the pair at cp[0] (60 deg), and so on round the circle.
        plat_angles = [cp[2] + tp, cp[0] - tp, cp[0] + tp, cp[1] - tp, cp[1] + tp, cp[2] - tp]
        base = np.array(
            [[self.base_radius_m * math.cos(a) for a in base_angles],
             [self.base_radius_m * math.sin(a) for a in base_angles],
             [0.0] * 6]
        )
        plat = np.array(
            [[self.platform_radius_m * math.cos(a) for a in plat_angles],
             [self.platform_radius_m * math.sin(a) for a in plat_angles],
             [0.0] * 6]
        )
        return base, plat


Joint = tuple[Real, Real, Real]
SixJoints = tuple[Joint, Joint, Joint, Joint, Joint, Joint]


class ExplicitGeometry(_Section):
    """Twelve surveyed joint coordinates: base joints in the base frame, platform joints in the
    platform frame, legs in order 1..6."""

    kind: Literal["explicit"]
    base_joints_m: SixJoints
    platform_joints_m: SixJoints

    def joints_m(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array(self.base_joints_m, dtype=float).T.copy(),
                np.array(self.platform_joints_m, dtype=float).T.copy())


Geometry = Annotated[ParametricGeometry | ExplicitGeometry, Field(discriminator="kind")]


# ---------------------------------------------------------------------------------------------
# Legs, limits, body


class Legs(_Section):
    """Leg length range: ``min_length_m`` fully retracted, ``max_length_m`` fully extended (the
    cushions start beyond these), ``neutral_length_m`` at the neutral pose."""

    neutral_length_m: Positive
    min_length_m: Positive
    max_length_m: Positive

    @model_validator(mode="after")
    def _neutral_inside(self) -> Legs:
        if self.min_length_m >= self.max_length_m:
            _raise_all([f"min_length_m: {self.min_length_m:g} m is not below max_length_m "
                        f"{self.max_length_m:g} m"])
        if not self.min_length_m < self.neutral_length_m < self.max_length_m:
            _raise_all([f"neutral_length_m: {self.neutral_length_m:g} m is outside the stroke "
                        f"[{self.min_length_m:g}, {self.max_length_m:g}] m"])
        return self

    @property
    def stroke_m(self) -> float:
        return self.max_length_m - self.min_length_m


class PoseLimits(_Section):
    """Symmetric single-axis limits of the pose relative to neutral."""

    surge_m: Positive
    sway_m: Positive
    heave_m: Positive
    roll_deg: Annotated[float, Field(gt=0, lt=90, **_F)]
    pitch_deg: Annotated[float, Field(gt=0, lt=90, **_F)]
    yaw_deg: Annotated[float, Field(gt=0, lt=180, **_F)]

    def as_array(self) -> np.ndarray:
        """Limits in SI: [m, m, m, rad, rad, rad]."""
        return np.array([self.surge_m, self.sway_m, self.heave_m,
                         math.radians(self.roll_deg), math.radians(self.pitch_deg),
                         math.radians(self.yaw_deg)])


class Workspace(_Section):
    """How a pose is judged reachable."""

    leg_margin_m: NonNegative = Field(description="distance kept from each stroke end")
    max_condition_number: Annotated[float, Field(gt=1, **_F)]
    max_leg_speed_m_s: Positive = Field(description="fastest leg speed a profile may ask for")
    max_leg_accel_m_s2: Positive = Field(description="largest leg acceleration a profile may ask for")
    bound_samples: PositiveInt = 4000
    bound_seed: Annotated[int, Field(ge=0, strict=True)] = 0


class Payload(_Section):
    """The moving mass: platform with its nominal payload."""

    mass_kg: Positive
    inertia_kg_m2: tuple[Positive, Positive, Positive] = Field(
        description="principal moments Ix, Iy, Iz about the centre of mass")
    com_offset_m: Vec3 = Field(description="centre of mass in the platform frame")
    gravity_m_s2: Positive = 9.80665


Range = tuple[Real, Real]
PositiveRange = tuple[Positive, Positive]


class Uncertainty(_Section):
    """The uncertainty set Sigma of the paper's Assumption 1: a box of payload parameters, plus
    the hydraulic ranges for robustness runs. Scales multiply the nominal payload."""

    mass_scale: PositiveRange
    inertia_scale: PositiveRange
    com_offset_x_m: Range
    com_offset_y_m: Range
    com_offset_z_m: Range
    bulk_modulus_pa: PositiveRange
    dead_volume_m3: PositiveRange

    @model_validator(mode="after")
    def _ordered(self) -> Uncertainty:
        problems = []
        for name in type(self).model_fields:
            lo, hi = getattr(self, name)
            if lo > hi:  # equal ends are allowed: that parameter is then known exactly
                problems.append(f"{name}: lower end {lo:g} is above upper end {hi:g}")
        _raise_all(problems)
        return self


# ---------------------------------------------------------------------------------------------
# Hydraulics, I/O, controller, solver settings


class Hydraulics(_Section):
    """Cylinders, valves and power pack (the same for every leg). Pressures are gauge."""

    piston_area_m2: Positive
    annulus_area_m2: Positive
    rod_piston_mass_kg: Positive
    valve_rated_flow_m3_s: Positive
    valve_rated_drop_pa: Positive = Field(description="total drop at rated flow (both lands)")
    valve_time_constant_s: Positive
    valve_underlap_fraction: Fraction
    supply_pa: Positive
    pump_flow_m3_s: Positive
    pump_cutoff_band_pa: Positive
    accumulator_gas_volume_m3: Positive
    accumulator_precharge_pa: Positive
    accumulator_polytropic_index: Annotated[float, Field(ge=1, le=1.67, **_F)]
    relief_pa: Positive
    tank_pa: NonNegative
    bulk_modulus_pa: Positive
    dead_volume_m3: Positive
    leakage_m3_s_pa: NonNegative
    friction_static_n: NonNegative
    friction_coulomb_n: NonNegative
    friction_stribeck_speed_m_s: Positive
    friction_viscous_n_s_m: NonNegative
    cushion_stiffness_n_m: Positive
    cushion_damping_n_s_m: NonNegative

    @model_validator(mode="after")
    def _consistent(self) -> Hydraulics:
        problems = []
        if self.annulus_area_m2 >= self.piston_area_m2:
            problems.append(f"annulus_area_m2: {self.annulus_area_m2:g} m^2 is not below "
                            f"piston_area_m2 {self.piston_area_m2:g} m^2 (single-rod cylinder)")
        if self.relief_pa <= self.supply_pa:
            problems.append(f"relief_pa: {self.relief_pa:g} Pa is not above supply_pa "
                            f"{self.supply_pa:g} Pa")
        if self.tank_pa >= self.supply_pa:
            problems.append(f"tank_pa: {self.tank_pa:g} Pa is not below supply_pa "
                            f"{self.supply_pa:g} Pa")
        if self.accumulator_precharge_pa >= self.supply_pa:
            problems.append(f"accumulator_precharge_pa: {self.accumulator_precharge_pa:g} Pa is "
                            f"not below supply_pa {self.supply_pa:g} Pa: the accumulator would "
                            f"hold no oil")
        if self.friction_coulomb_n > self.friction_static_n:
            problems.append(f"friction_coulomb_n: {self.friction_coulomb_n:g} N is above "
                            f"friction_static_n {self.friction_static_n:g} N")
        _raise_all(problems)
        return self

    @property
    def valve_flow_coefficient_m3_s_pa05(self) -> float:
        """Flow coefficient of one land: rated flow at half the rated drop across it."""
        return self.valve_rated_flow_m3_s / math.sqrt(self.valve_rated_drop_pa / 2)


class IO(_Section):
    """Converter channels and their ranges."""

    ad_bits: Annotated[int, Field(ge=8, le=24, strict=True)]
    da_bits: Annotated[int, Field(ge=8, le=24, strict=True)]
    ad_range_v: Range
    da_range_v: Range
    lvdt_range_v: Range = Field(description="voltage at min_length_m and at max_length_m")
    ad_channels: tuple[str, ...] = Field(
        default=STANDARD_CHANNELS, description="what each AD channel carries, in order "
        "(stewartd.rig.layout): lvdt1-6, a1-6, b1-6, supply, return, aux_<name>")
    pressure_channels: PositiveInt | None = Field(
        default=None, description="optional cross-check: the pressures among ad_channels")
    pressure_range_pa: Range
    pressure_range_v: Range
    watchdog_s: Positive = Field(
        default=0.05, description="board watchdog: valve outputs go to null without a DA update")
    late_samples_allowed: Annotated[int, Field(ge=0, le=10, strict=True)] = Field(
        default=10, description="consecutive cycles a sample may be late (the cycle repeats its "
                               "last command) before the fault board_io")

    @model_validator(mode="after")
    def _ranges(self) -> IO:
        problems = []
        for name in ("ad_range_v", "da_range_v", "lvdt_range_v", "pressure_range_pa",
                     "pressure_range_v"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                problems.append(f"{name}: lower end {lo:g} is not below upper end {hi:g}")
        for name in ("lvdt_range_v", "pressure_range_v"):
            lo, hi = getattr(self, name)
            if lo < self.ad_range_v[0] or hi > self.ad_range_v[1]:
                problems.append(f"{name}: [{lo:g}, {hi:g}] V does not fit in ad_range_v "
                                f"[{self.ad_range_v[0]:g}, {self.ad_range_v[1]:g}] V")
        problems += [f"ad_channels: {p}" for p in layout_problems(self.ad_channels)]
        n_pressures = sum(1 for n in self.ad_channels if n in PRESSURE_NAMES)
        if self.pressure_channels is not None and self.pressure_channels != n_pressures:
            problems.append(f"pressure_channels: {self.pressure_channels}, but ad_channels has "
                            f"{n_pressures} pressures")
        _raise_all(problems)
        return self

    @property
    def ad_step_v(self) -> float:
        return (self.ad_range_v[1] - self.ad_range_v[0]) / 2**self.ad_bits

    @property
    def da_step_v(self) -> float:
        return (self.da_range_v[1] - self.da_range_v[0]) / 2**self.da_bits


class Sil(_Section):
    """The software-in-the-loop plant: what the simulation needs beyond the rig's own numbers
    (sensor noise, numerics, the parts of the power pack that docs/rigs.md leaves open)."""

    max_substep_s: Annotated[float, Field(gt=0, le=1e-3, **_F)]
    lvdt_noise_m: NonNegative = Field(description="RMS noise of each LVDT, before the AD")
    pressure_noise_pa: NonNegative = Field(description="RMS noise of each pressure transducer")
    ad_delay_samples: Annotated[int, Field(ge=0, le=100, strict=True)] = 0
    orifice_transition_pa: Positive = Field(
        description="below this drop the square-root law turns linear (keeps the flow smooth)")
    friction_smoothing_m_s: Positive = Field(
        description="speed over which friction changes sign (tanh); smaller is stiffer")
    supply_line_volume_m3: Positive = Field(description="oil between pump, accumulator and valves")
    relief_gain_m3_s_pa: Positive = Field(description="relief flow per Pa above its setting")
    dump_flow_coefficient_m3_s_pa05: Positive = Field(description="dump valve, fully open")
    vapour_pressure_pa: Annotated[float, Field(lt=0, **_F)] = Field(
        description="gauge floor of a chamber pressure (absolute pressure cannot go below zero)")


class SupervisorLimits(_Section):
    """Thresholds of the safety supervisor (stewartd.runtime.supervisor). The deadline streak and the
    host timeout are generous by default: CI machines are noisy."""

    cushion_margin_m: Positive = Field(description="a moving leg closer than this to a stroke end holds")
    max_leg_speed_m_s: Positive = Field(description="measured leg speed above this holds")
    chamber_max_pa: Positive
    supply_min_pa: Positive = Field(description="while moving; below it the valves cannot steer")
    frozen_s: Positive = Field(description="an LVDT unchanged this long while its leg moves")
    max_jump_m: Positive = Field(description="largest one-cycle change an LVDT can show")
    saturated_s: Positive
    deadline_streak: PositiveInt
    divergence_m: Positive
    divergence_deg: Positive
    host_timeout_s: Positive = Field(description="streaming host silent this long while engaged: fade to neutral")
    max_setpoint_jump_m: Positive = Field(
        default=0.02, description="a streamed setpoint moving a leg more than this from the last one is refused")
    engage_s: Positive = Field(description="time of the smooth rise to neutral and of parking")


_Switch = Annotated[bool, Field(strict=True)]


class HydraulicAware(_Section):
    """``[controller.hydraulic]``: the parts the hydraulic-aware law adds to law 2
    (``stewartd.control.controllers.hydraulic``), each switchable for ablation. Optional: a
    rig file without the table gets these defaults. The valve and cylinder model it inverts
    comes from ``[hydraulics]`` (areas, rated flow and drop, supply, tank, spool time constant,
    friction), never from the simulated plant."""

    kp_n_m: Positive | None = Field(
        default=None, description="position gain Kp1 of this law (N/m); absent: controller.kp_n_m")
    kv_n_s_m: Positive | None = Field(
        default=None, description="velocity gain Kv1 of this law (N s/m); absent: controller.kv_n_s_m")
    flow_feedforward: _Switch = Field(
        default=True, description="valve volts from the desired leg velocity through the inverse "
        "of the valve's square-root law")
    load_pressure_compensation: _Switch = Field(
        default=True, description="the feedforward's pressure drop from the measured load and "
        "supply pressures (the nominal static load and the rated supply where not measured); off: "
        "no load, rated supply")
    valve_lag_compensation: _Switch = Field(
        default=True, description="lead the feedforward velocity by valve_lead_s times the desired "
        "acceleration (the spool's first-order lag)")
    valve_lead_s: NonNegative | None = Field(
        default=None, description="lead of the valve-lag compensation (s); absent: "
        "hydraulics.valve_time_constant_s plus half a loop period (the output's hold)")
    pressure_feedback: _Switch = Field(
        default=True, description="inner loop on the high-passed measured load pressure (dynamic "
        "pressure feedback: damping of the hydraulic-mechanical modes)")
    pressure_feedback_v_per_bar: NonNegative = Field(
        default=0.2, description="valve volts per bar of high-passed load pressure p_A - (A_B/A_A) p_B, "
        "at a loop rate of pressure_feedback_rate_hz or faster")
    pressure_feedback_rate_hz: Positive = Field(
        default=1000.0, description="the loop rate the pressure feedback gain is set for (Hz): a "
        "slower loop uses the gain times loop.rate_hz / this. The pressure loop is delay-limited "
        "(its crossover must stay below about a quarter of the sampling rate), so its gain goes "
        "with the rate: the full 0.2 V/bar at 250 Hz with one sample of AD latency oscillates")
    pressure_highpass_hz: Positive = Field(
        default=6.0, description="corner of the pressure feedback's first-order high-pass (Hz): "
        "below it the static load is left to the position loop")
    friction_compensation: _Switch = Field(
        default=True, description="add the configured Stribeck friction of the desired leg velocity "
        "to the leg force")
    friction_smoothing_m_s: Positive = Field(
        default=2.0e-3, description="friction compensation's sign is tanh(v / this) (m/s): smooth "
        "through zero velocity")
    stream_derivatives: _Switch = Field(
        default=True, description="for a command given without derivatives (a host's stream, a "
        "hold): the desired velocity and acceleration from backward differences of the stream")
    stream_filter_hz: Positive = Field(
        default=30.0, description="first-order low-pass of the stream's differences (Hz)")
    min_land_drop_pa: Positive = Field(
        default=5.0e5, description="floor of the pressure drop the feedforward divides by (Pa)")
    require_pressures: _Switch = Field(
        default=False, description="refuse to build when a chamber transducer is missing (default: "
        "the pressure parts are switched off and the controller says so in its 'disabled')")


class Controller(_Section):
    """Controller selection and gains (docs/paper-notes.md sections 6-8)."""

    name: Literal["pd", "robust-lyapunov", "robust-geometric", "hydraulic-aware"]
    kp_n_m: Positive = Field(description="position gain Kp (law 1, PD) and Kp1 (law 2)")
    kv_n_s_m: Positive = Field(description="velocity gain Kv (law 1, PD) and Kv1 (law 2)")
    eps: Positive = Field(description="boundary layer of law 1 (epsilon)")
    s1_per_s: Positive = Field(description="S1 of law 2 (diagonal, the same on every leg)")
    eps1: Positive = Field(description="boundary layer of law 2 (epsilon_1)")
    q_lyap_position: Positive = Field(default=1.0, description="Q of the Lyapunov equation: weight of e")
    q_lyap_velocity: Positive = Field(default=1.0, description="Q of the Lyapunov equation: weight of e_dot")
    force_scale_n_per_v: Positive | None = Field(
        default=None,
        description="leg force per valve volt; default: supply_pa * piston_area_m2 / da full scale")
    hydraulic: HydraulicAware = Field(
        default_factory=HydraulicAware,
        description="the hydraulic-aware law's added parts ([controller.hydraulic], optional)")


class Estimator(_Section):
    """Leg velocity from the quantised LVDT signal (the rig has no velocity sensor)."""

    kind: Literal["filtered-derivative", "raw-difference"]
    cutoff_hz: Positive = Field(description="bandwidth of the filtered derivative")
    damping: Annotated[float, Field(gt=0, le=2, **_F)] = 0.7071


class Trajectory(_Section):
    """How profiles start and end."""

    ramp_s: Positive = Field(description="ramp-in and ramp-out time of a profile")


class Kinematics(_Section):
    """Forward-kinematics solver settings."""

    fk_tolerance_m: Annotated[float, Field(gt=0, lt=1e-3, **_F)]
    fk_max_iterations: Annotated[int, Field(ge=1, le=100, strict=True)]


class Loop(_Section):
    rate_hz: Annotated[float, Field(gt=0, le=20000, **_F)]
    rt_priority: Annotated[int, Field(ge=1, le=99, strict=True)] = Field(
        default=80, description="SCHED_FIFO priority of the realtime loop (when permitted)")
    cpu: Annotated[int, Field(ge=0, strict=True)] | None = Field(
        default=None, description="pin the loop to this CPU (when permitted); absent: no pinning")


_OCTAL_MODE = r"^0?[0-7]{3}$"


class DaemonSettings(_Section):
    """The daemon's socket, permissions, logging and telemetry (stewartd.runtime.daemon)."""

    socket_mode: Annotated[str, Field(pattern=_OCTAL_MODE, strict=True)] = Field(
        default="0660", description="permission bits of the command socket, octal")
    socket_group: Annotated[str, Field(min_length=1, strict=True)] | None = Field(
        default=None, description="group of the command socket (name or number); absent: the daemon's")
    permitted_users: tuple[Annotated[str, Field(min_length=1, strict=True)], ...] = Field(
        default=(), description="users (names or uids) who may move the platform, beside root and the daemon's own")
    permitted_groups: tuple[Annotated[str, Field(min_length=1, strict=True)], ...] = Field(
        default=(), description="groups (names or gids) whose members may move the platform")
    summary_interval_s: Positive = Field(default=60.0, description="period of the loop summary in the log")
    telemetry_block_cycles: Annotated[int, Field(ge=1, le=1000, strict=True)] = Field(
        default=50, description="cycles per telemetry message (and per recording frame)")
    max_subscribers: Annotated[int, Field(ge=1, le=16, strict=True)] = Field(
        default=4, description="telemetry subscriptions at once (a quarter, at least one, kept for "
                               "users permitted to move: the others never hold them all)")
    max_clients: Annotated[int, Field(ge=2, le=256, strict=True)] = Field(
        default=16, description="connections served at once (a quarter, at most 4, kept for users "
                                "permitted to move); over it a connection may only stop or estop")
    max_clients_per_uid: Annotated[int, Field(ge=1, le=256, strict=True)] = Field(
        default=8, description="connections one uid may hold at once")
    idle_timeout_s: Positive = Field(
        default=300.0, description="a connection with no request (and no subscription or "
                                   "answer pending) for this long is closed")
    frame_timeout_s: Positive = Field(
        default=2.0, description="a frame must arrive whole within this long of its first byte")
    lane_timeout_s: Positive = Field(
        default=1.0, description="a connection over the limits must send its stop or estop "
                                 "within this long")
    max_upload_bytes: Annotated[int, Field(ge=1024, le=1 << 30, strict=True)] = Field(
        default=16 << 20, description="bytes of profile uploads one connection may hold")

    @model_validator(mode="after")
    def _per_uid_within_total(self):
        if self.max_clients_per_uid > self.max_clients:
            _raise_all([f"max_clients_per_uid: {self.max_clients_per_uid} is above max_clients "
                        f"({self.max_clients})"])
        return self

    @property
    def socket_mode_bits(self) -> int:
        return int(self.socket_mode, 8)


class RigInfo(_Section):
    name: Annotated[str, Field(min_length=1, strict=True)]
    description: str = ""


# ---------------------------------------------------------------------------------------------
# The whole rig


class SerialLink(_Section):
    """A board on a serial line (``backend = "serial"``; hal.links has its budget)."""

    device: str = Field(default="/dev/ttyUSB0", min_length=1, max_length=256)
    baud_rate: Annotated[int, Field(ge=1200, le=12_000_000, strict=True)] = 921_600
    usb_latency_s: Annotated[float, Field(ge=0, le=0.1, **_F)] = Field(
        default=0.001, description="a USB-serial adapter's latency timer (FTDI: 16 ms unless set)")


class CanLink(_Section):
    """A board on a CAN bus (``backend = "can"``), through any interface python-can supports."""

    interface: str = Field(default="socketcan", min_length=1, max_length=64)
    channel: str = Field(default="can0", min_length=1, max_length=256)
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000, strict=True)] = 1_000_000
    base_id: Annotated[int, Field(ge=0, le=0x7F0, strict=True)] = Field(
        default=0x100, description="the board's first 11-bit identifier (trigger; then samples, commands)")
    sleep_after_open_s: Annotated[float, Field(ge=0, le=5, **_F)] = Field(
        default=0.0, description="slcan only: python-can's wait after opening the serial port (its default 2 s)")


class BoardSettings(_Section):
    """Which board the daemon drives (``--backend`` overrides it) and its link."""

    backend: str = Field(default="sil", min_length=1, max_length=64)
    reopen_timeout_s: Annotated[float, Field(gt=0, le=60, **_F)] = Field(
        default=2.0, description="reset after a board error: how long the reopen tries to bring "
        "the link up again (open, hello, a first fresh sample); the loop waits that long at most")
    serial: SerialLink = SerialLink()
    can: CanLink = CanLink()


def _ipv4(value: str) -> str:
    import ipaddress

    try:
        return str(ipaddress.IPv4Address(value))
    except ValueError:
        raise ValueError(f"{value!r} is not an IPv4 address (for example 127.0.0.1)") from None


IPv4 = Annotated[str, Field(strict=True, min_length=7, max_length=15), AfterValidator(_ipv4)]


# The classical washout (stewartd.control.cueing): [host.cueing]

STANDARD_GRAVITY_M_S2 = 9.80665
Knee = Annotated[float, Field(gt=0, le=1, strict=True, allow_inf_nan=False)]
TiltDeg = Annotated[float, Field(gt=0, lt=90, strict=True, allow_inf_nan=False)]
Flag = Annotated[bool, Field(strict=True)]


#: the cueing and effects models' base: a section's (unknown keys are errors, immutable,
#: numbers strict through the field types)
StrictModel = _Section


class TranslationalChannel(StrictModel):
    """One translational axis: ``gain`` (dimensionless) on the specific force (gravity
    removed), soft limit ``input_limit_m_s2`` after the gain, then the high-pass of ``order``
    2 or 3 (``omega_n_rad_s``, ``zeta``; ``omega_b_rad_s`` the third order's first-order
    break) and the double integration to position."""

    gain: NonNegative
    input_limit_m_s2: Positive
    order: Literal[2, 3] = 3
    omega_n_rad_s: Positive
    zeta: Positive = 1.0
    omega_b_rad_s: Positive = 0.5


class TiltChannel(StrictModel):
    """Tilt coordination from one specific-force axis (x: pitch, y: roll): ``gain``, soft
    limit ``input_limit_m_s2``, second-order low-pass (``omega_n_rad_s``, ``zeta``), the tilt
    clipped to ``max_tilt_deg`` and rate limited to ``rate_limit_deg_s``."""

    gain: NonNegative
    input_limit_m_s2: Positive
    omega_n_rad_s: Positive
    zeta: Positive = 1.0
    max_tilt_deg: TiltDeg = 15.0
    rate_limit_deg_s: Positive = 3.0


class RotationalChannel(StrictModel):
    """One rotational axis: ``gain`` on the body rate, soft limit ``input_limit_deg_s``, the
    high-pass of ``order`` 2 or 1 (``omega_n_rad_s``, ``zeta``; order 1 uses ``omega_n`` as
    its break) and the integration to attitude."""

    gain: NonNegative
    input_limit_deg_s: Positive
    order: Literal[1, 2] = 2
    omega_n_rad_s: Positive
    zeta: Positive = 1.0


class CueingConfig(StrictModel):
    """Classical washout's parameters (see the module docstring for the equations).

    ``input_axes``: the host's body axes (``"frd"``: x forward, y right, z down, at rest
    ``f = (0, 0, -g)``; ``"flu"``: stewartd's, z up). ``gravity_m_s2``: the host's g.
    ``soft_knee``: where every limiter starts to bend, as a fraction of its limit (1: hard
    clip). ``attitude_rates``: the Euler-rate transform (``"euler"``) or small angles.
    ``inertial_transform``: rotate the specific force by the platform's attitude into the base
    frame before the translational high-pass (Reid and Nahon's ``L_IS``); off by default, which
    keeps the translational channels linear and independent of the tilt.
    """

    input_axes: Literal["frd", "flu"] = "frd"
    gravity_m_s2: Positive = STANDARD_GRAVITY_M_S2
    soft_knee: Knee = 0.8
    attitude_rates: Literal["euler", "small-angle"] = "euler"
    inertial_transform: Flag = False
    surge: TranslationalChannel
    sway: TranslationalChannel
    heave: TranslationalChannel
    pitch_tilt: TiltChannel
    roll_tilt: TiltChannel
    roll: RotationalChannel
    pitch: RotationalChannel
    yaw: RotationalChannel


# The special-effect overlays (stewartd.control.effects): [host.effects]

MAX_SINES = 10
MAX_NOISES = 4

EffectName = Annotated[str, Field(min_length=1, max_length=64, strict=True)]
Seed = Annotated[int, Field(ge=0, strict=True)]
Limit3 = tuple[Positive, Positive, Positive]
Amplitude3 = tuple[NonNegative, NonNegative, NonNegative]


class _Effect(_Section):
    """What every effect has: a ``name`` (to enable and disable it), its amplitude limits per
    axis (``limit_m``: surge, sway, heave; ``limit_deg``: roll, pitch, yaw), its fade time
    ``fade_s`` and whether it starts ``enabled`` (faded in from zero)."""

    name: EffectName
    limit_m: Limit3 = (0.05, 0.05, 0.05)
    limit_deg: Limit3 = (3.0, 3.0, 3.0)
    fade_s: Positive = 1.0
    enabled: Annotated[bool, Field(strict=True)] = True


class SineEffect(_Effect):
    """``amplitude sin(2 pi frequency_hz t + phase)`` on each axis."""

    frequency_hz: Positive
    amplitude_m: Amplitude3 = (0.0, 0.0, 0.0)
    amplitude_deg: Amplitude3 = (0.0, 0.0, 0.0)
    phase_deg: Real = 0.0


class NoiseEffect(_Effect):
    """Gaussian noise band-limited to ``[low_hz, high_hz]`` (the -3 dB points), of RMS
    ``rms_m`` / ``rms_deg`` per axis, from generator ``seed``."""

    low_hz: Positive
    high_hz: Positive
    rms_m: Amplitude3 = (0.0, 0.0, 0.0)
    rms_deg: Amplitude3 = (0.0, 0.0, 0.0)
    seed: Seed = 0

    @model_validator(mode="after")
    def _band(self) -> NoiseEffect:
        if not self.high_hz > self.low_hz:
            raise ValueError(f"high_hz: {self.high_hz:g} Hz must be above low_hz "
                             f"({self.low_hz:g} Hz)")
        return self


class EffectsConfig(_Section):
    """The overlays: at most :data:`MAX_SINES` ``sines`` and :data:`MAX_NOISES` ``noises``,
    names unique; ``soft_knee`` as in the cueing (where each limiter starts to bend)."""

    soft_knee: Annotated[float, Field(gt=0, le=1, **_F)] = 0.8
    sines: tuple[SineEffect, ...] = ()
    noises: tuple[NoiseEffect, ...] = ()

    @field_validator("sines", "noises", mode="before")
    @classmethod
    def _at_most(cls, value, info):
        limit = MAX_SINES if info.field_name == "sines" else MAX_NOISES
        if isinstance(value, (list, tuple)) and len(value) > limit:
            raise ValueError(f"at most {limit} {info.field_name}, got {len(value)}")
        return value

    @model_validator(mode="after")
    def _unique_names(self) -> EffectsConfig:
        seen = set()
        for kind, effects in (("sines", self.sines), ("noises", self.noises)):
            for i, effect in enumerate(effects):
                if effect.name in seen:
                    raise ValueError(f"{kind}[{i}].name: {effect.name!r} is used twice")
                seen.add(effect.name)
        return self


class HostInterface(_Section):
    """The UDP host interface (``stewartd.interfaces.udp_host``): a simulator host streams
    poses, leg lengths or cueing inputs, and state commands. Off unless ``enabled``; bound to
    loopback by default; packets from an address (or source port) not in ``allow``
    (``allow_ports``) are dropped by the kernel's filter. stewartd's protocol authenticates
    every datagram with the host key (``key_file``); ``require_key = false`` (loopback only,
    for tests: ``config check`` warns) takes unauthenticated version 1 datagrams instead, from
    sockets whose owner the daemon's permission model allows, as the Moog mode does on
    loopback. No host clears an ESTOP or a stop fault; engage from a host is ``allow_engage``."""

    enabled: Annotated[bool, Field(strict=True)] = False
    protocol: Literal["stewartd", "moog"] = Field(
        default="stewartd", description="stewartd's own protocol (docs/host-protocol.md) or the "
        "Moog 6DOF2000E-compatible one (docs/moog-mode.md)")
    bind_address: IPv4 = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535, strict=True)] = 7800
    allow: tuple[IPv4, ...] = Field(default=("127.0.0.1",),
                                    description="host addresses whose packets are read")
    allow_ports: tuple[Annotated[int, Field(ge=1, le=65535, strict=True)], ...] = Field(
        default=(), max_length=64, description="host source ports whose packets are read "
        "(empty: any); with allow, the Moog mode's allowlist of address and port")
    key_file: str | None = Field(
        default=None, description="the host key (stewartd protocol): a file of at least 32 "
        "hex digits (openssl rand -hex 32), readable only by the service's user and group")
    require_key: Annotated[bool, Field(strict=True)] = Field(
        default=True, description="stewartd protocol: refuse datagrams without the key's tag; "
        "false only on a loopback bind (tests), where the sending socket's owner must be a "
        "permitted user instead")
    allow_engage: Annotated[bool, Field(strict=True)] = Field(
        default=False, description="whether a host may engage the platform (else only an "
        "operator, with stewartctl engage)")
    max_hosts: Annotated[int, Field(ge=1, le=64, strict=True)] = Field(
        default=8, description="hosts whose state (sequence, lateness) is kept; the least "
        "recently heard from is dropped for a new one")
    forget_after_s: Annotated[float, Field(ge=1, le=3600, **_F)] = Field(
        default=10.0, description="a host silent this long is forgotten (its state freed)")
    max_datagrams_per_cycle: Annotated[int, Field(ge=1, le=1000, strict=True)] = Field(
        default=16, description="datagrams read in one cycle's slack at most (the rest wait)")
    max_delay_s: Positive = Field(
        default=0.1, description="a packet older than this by its host timestamp is late: dropped")
    moog: MoogEnvelope = Field(default=MoogEnvelope(), description="the Moog-compatible mode's "
                               "envelope onto this rig's workspace (docs/moog-mode.md)")
    effects: EffectsConfig = Field(default=EffectsConfig(), description="special-effect "
                                   "overlays added to the cueing's poses (up to 10 sines, 4 noises)")
    cueing: CueingConfig | None = Field(default=None, description="the washout's parameters "
                                        "in full, in place of cueing_preset's")
    cueing_preset: Literal["conservative", "default", "aggressive"] = Field(
        default="default", description="the classical washout's parameters for cueing packets "
        "(stewartd.control.cueing.PRESETS)")
    cueing_rate_hz: Annotated[float, Field(ge=20, le=1000, **_F)] = Field(
        default=60.0, description="the rate the host sends cueing packets at: the washout's "
        "sample period")

    @model_validator(mode="after")
    def _keyed(self) -> HostInterface:
        problems = []
        if not self.require_key and not self.bind_address.startswith("127."):
            problems.append(f"require_key: false is for a loopback bind only (bind_address is "
                            f"{self.bind_address}): give the hosts a key_file")
        if (self.enabled and self.protocol == "stewartd" and self.require_key
                and self.key_file is None):
            problems.append("key_file: the stewartd protocol authenticates every datagram with "
                            "a host key: set key_file (openssl rand -hex 32 > FILE; chmod 640), "
                            "or, for a loopback test rig only, require_key = false")
        _raise_all(problems)
        return self


class RigConfig(_Section):
    """A validated rig configuration. Build it with :func:`stewartd.rig.loader.load_rig` (or ``parse_rig``)."""

    rig: RigInfo
    geometry: Geometry
    legs: Legs
    pose_limits: PoseLimits
    workspace: Workspace
    payload: Payload
    uncertainty: Uncertainty
    hydraulics: Hydraulics
    io: IO
    controller: Controller
    kinematics: Kinematics
    loop: Loop
    sil: Sil
    estimator: Estimator
    trajectory: Trajectory
    supervisor: SupervisorLimits
    daemon: DaemonSettings = DaemonSettings()
    board: BoardSettings = BoardSettings()
    host: HostInterface = HostInterface()

    # Derived data: computed once, on first use (the model is frozen, so it cannot go stale).

    @cached_property
    def joints_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(B, P): base joints (3, 6) in the base frame, platform joints (3, 6) in the platform frame."""
        return self.geometry.joints_m()

    @cached_property
    def neutral_height_m(self) -> float:
        """z0: height of the platform frame above the base frame at the neutral pose, the height
        at which leg 1 has its neutral length (all six agree: checked by :func:`stewartd.rig.loader.validate_rig`)."""
        return float(neutral_heights_m(*self.joints_m, self.legs.neutral_length_m)[0])

    @cached_property
    def channel_layout(self):
        """The rig's :class:`stewartd.rig.layout.ChannelLayout` (which AD channel is which)."""
        return ChannelLayout(self.io.ad_channels)

    def derived(self, name: str, make):
        """``make(self)``, computed on the first call for ``name`` and kept on this rig (the
        model is frozen, so it cannot go stale). The objects the mathematics derives from a rig
        are cached here by the module that owns them (:func:`stewartd.rig.kinematics.solver_of`,
        :func:`stewartd.rig.dynamics.nominal_body`): the schema knows nothing of them."""
        cache = self.__dict__
        key = "derived." + name
        try:
            return cache[key]
        except KeyError:
            value = cache[key] = make(self)
            return value

    @property
    def force_scale_n_per_v(self) -> float:
        """Leg force per valve volt: configured, or the force the supply pressure gives on the
        piston area at the DA's full scale (docs/paper-notes.md section 8)."""
        if self.controller.force_scale_n_per_v is not None:
            return self.controller.force_scale_n_per_v
        full_scale_v = max(abs(v) for v in self.io.da_range_v)
        return self.hydraulics.supply_pa * self.hydraulics.piston_area_m2 / full_scale_v


# ---------------------------------------------------------------------------------------------
# Loading and error reporting

_FIELD_PREFIX = re.compile(r"^([a-z_][a-z0-9_]*): (.*)$", re.S)
_UNION_TAGS = {"parametric", "explicit"}

#: the largest file :func:`load_rig` reads (a rig file is about 10 kB)
MAX_RIG_FILE_BYTES = 1 << 20
TOO_DEEP = ("nests too deeply: arrays or inline tables nested deeper than the parser can "
             "follow (a rig file nests two or three levels)")

# A bad value is shown in its error bounded in length and depth: a value nested thousands of
# levels deep (possible in a dict from elsewhere than TOML) would exhaust the recursion of repr().
_shown = reprlib.Repr()
_shown.maxlevel, _shown.maxstring, _shown.maxother = 4, 60, 60
_shown.maxlist = _shown.maxtuple = 8


def _key_path(loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for i, part in enumerate(loc):
        # Discriminated unions add the tag to the location (geometry.parametric.x): drop it.
        if i == 1 and loc[0] == "geometry" and part in _UNION_TAGS:
            continue
        if isinstance(part, int):
            parts[-1] = f"{parts[-1]}[{part}]" if parts else f"[{part}]"
        else:
            parts.append(str(part))
    return ".".join(parts)


def validation_problems(err: ValidationError) -> list[tuple[str, str]]:
    problems = []
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        kind = e["type"]
        msg = e["msg"]
        if kind == "extra_forbidden":
            reason = "unknown key"
        elif kind == "missing" and not (loc and isinstance(loc[-1], int)):
            reason = "missing key"
        elif kind == "missing" and loc and isinstance(loc[-1], int):
            reason = f"too few values: item {loc[-1]} is missing"
        elif kind == "value_error":
            for line in msg.removeprefix("Value error, ").splitlines():
                m = _FIELD_PREFIX.match(line)
                if m:
                    problems.append((_key_path(loc + (m.group(1),)), m.group(2)))
                else:
                    problems.append((_key_path(loc), line))
            continue
        else:
            got = e.get("input")
            shown = _shown.repr(got) if not isinstance(got, dict) else "a table"
            reason = f"{msg} (got {shown})"
        problems.append((_key_path(loc), reason))
    return problems


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``key.path=VALUE`` overrides (VALUE in TOML syntax: ``2e4``, ``"pd"``, ``[1, 2]``)
    to a parsed rig document. An override of a key that does not exist is refused, like an
    unknown key in the file."""
    problems = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append((key, f"an override is KEY=VALUE, got {item!r}"))
            continue
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            problems.append((key, f"{raw.strip()!r} is not a TOML value (quote strings)"))
            continue
        except RecursionError:
            problems.append((key, f"the value {TOO_DEEP}"))
            continue
        node: Any = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                break
        if not isinstance(node, dict):
            problems.append((key, "unknown section in override"))
            continue
        node[parts[-1]] = value
    if problems:
        raise ConfigError(source, problems)
    return data


def _size(n: int) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:.4g} {unit} ({n} bytes)"
    return f"{n} bytes"


def read_rig_text(path: str | Path) -> str:
    """The text of a rig file: at most :data:`MAX_RIG_FILE_BYTES`, UTF-8 without a byte-order
    mark. Raises :class:`ConfigError` with one file-level problem: unreadable, too large (refused
    from its size before it is read; a file whose size is not known, such as a pipe, is read with
    that bound), or not UTF-8 (the first bad byte, its line and column, and its byte offset)."""
    source = str(path)
    limit = MAX_RIG_FILE_BYTES
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > limit:
                raise ConfigError(source, [("", f"the file is {_size(size)}, above the "
                                                f"{_size(limit)} limit of a rig file")])
            data = fh.read(limit + 1)
    except OSError as err:
        raise ConfigError(source, [("", f"cannot read the file: {err.strerror or err}")]) from None
    if len(data) > limit:  # grew since fstat, or a device or pipe with no size
        raise ConfigError(source, [("", f"the file holds more than {_size(limit)}, the limit "
                                        f"of a rig file")])
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        at = err.start
        line_start = data.rfind(b"\n", 0, at) + 1
        line = data.count(b"\n", 0, at) + 1
        # the bytes before the first bad one are valid UTF-8: the column counts characters, as
        # the TOML parser's columns do
        column = len(data[line_start:at].decode("utf-8", errors="replace")) + 1
        raise ConfigError(source, [("", f"not UTF-8 text: byte 0x{data[at]:02x} at line {line}, "
                                        f"column {column} (offset {at})")]) from None
    if text.startswith("\ufeff"):
        raise ConfigError(source, [("", "not valid TOML: it starts with a byte-order mark "
                                        "(U+FEFF); save it as UTF-8 without one")])
    return text


# ---------------------------------------------------------------------------------------------
# Users and groups of [daemon] on this system (not part of loading: a file is valid anywhere)

#: the largest uid or gid; 2**32 - 1 is (uid_t) -1, which means "unchanged" to chown(2)
MAX_ID = 2**32 - 2
_NUMBER = re.compile(r"[0-9]+")


def _resolve(name: str, lookup, kind: str) -> tuple[int | None, str | None]:
    """(id, None) or (None, reason). A name is looked up first; failing that, a decimal number
    is taken as the id itself (it need not have an entry: the kernel checks numbers only). The
    same rule as the command socket's group (stewartd.interfaces.unix_socket)."""
    try:
        return lookup(name), None
    except (KeyError, ValueError):  # ValueError: an embedded NUL, which no name has
        pass
    if _NUMBER.fullmatch(name):
        number = int(name)
        if number <= MAX_ID:
            return number, None
        return None, f"{kind} id {name} is out of range (at most {MAX_ID})"
    return None, f"no {kind} {name!r} on this system"


def _resolve_daemon(rig: RigConfig) -> tuple[frozenset[int], frozenset[int], list[tuple[str, str]]]:
    import grp
    import pwd

    d = rig.daemon
    problems: list[tuple[str, str]] = []
    found: dict[str, set[int]] = {"user": set(), "group": set()}
    user = lambda n: pwd.getpwnam(n).pw_uid  # noqa: E731
    group = lambda n: grp.getgrnam(n).gr_gid  # noqa: E731
    for key, names, lookup, kind in (
            ("daemon.permitted_users", d.permitted_users, user, "user"),
            ("daemon.permitted_groups", d.permitted_groups, group, "group")):
        for i, name in enumerate(names):
            number, reason = _resolve(name, lookup, kind)
            if reason is None:
                assert number is not None  # _resolve gives an id or a reason
                found[kind].add(number)
            else:
                problems.append((f"{key}[{i}]", reason))
    if d.socket_group is not None:
        _, reason = _resolve(d.socket_group, group, "group")
        if reason is not None:
            problems.append(("daemon.socket_group", reason))
    return frozenset(found["user"]), frozenset(found["group"]), problems


def system_problems(rig: RigConfig) -> list[tuple[str, str]]:
    """What this system lacks for the rig's ``[daemon]`` section, as (key_path, reason): every
    ``permitted_users`` entry must be a user (or a uid), every ``permitted_groups`` entry and
    ``socket_group`` a group (or a gid). Empty when the daemon could start with these settings."""
    return _resolve_daemon(rig)[2]


def host_warnings(rig: RigConfig) -> list[tuple[str, str]]:
    """What ``[host]`` allows that a rig integrator should know, as (key_path, text):
    ``config check`` prints them and ``stewartd`` logs them at start."""
    h = rig.host
    out: list[tuple[str, str]] = []
    if not h.enabled:
        return out
    if h.protocol == "stewartd" and not h.require_key:
        out.append(("host.require_key", "false: datagrams are not authenticated; any process of "
                    "a permitted user on this machine may command the platform over UDP "
                    "(for loopback tests only)"))
    if h.bind_address == "0.0.0.0":
        out.append(("host.bind_address", "0.0.0.0 binds every interface: bind the host "
                    "network's own address"))
    if h.protocol == "moog" and not h.bind_address.startswith("127."):
        out.append(("host.protocol", "moog has no authentication: on this address its security "
                    "is the allowlist of address and port alone (a dedicated interface or cable "
                    "to the host)" + ("" if h.allow_ports else "; allow_ports is empty: any port")))
    if h.allow_engage:
        out.append(("host.allow_engage", "true: a host may engage the platform"))
    return out


def read_host_key(rig: RigConfig) -> bytes | None:
    """The host key's bytes from ``[host] key_file`` (None without one). Raises
    :class:`ConfigError` naming ``host.key_file`` when the file is missing, unreadable,
    readable by others than its user and group, or not at least 32 hex digits."""
    import os
    import stat

    path = rig.host.key_file
    if path is None:
        return None

    def refuse(reason: str):
        return ConfigError("host", [("host.key_file", f"{path}: {reason}")])

    try:
        st = os.stat(path)
        with open(path, "rb") as f:
            raw = f.read(4097)
    except OSError as err:
        raise refuse(err.strerror or str(err)) from None
    if not stat.S_ISREG(st.st_mode):
        raise refuse("not a regular file")
    if st.st_mode & 0o007:
        raise refuse(f"readable by others (mode {stat.S_IMODE(st.st_mode):04o}): chmod o= it "
                     "(the service's user and group only)")
    text = raw.decode("ascii", "replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise refuse("not hex digits (openssl rand -hex 32 > FILE)") from None
    if len(key) < 16:
        raise refuse(f"{len(key)} bytes of key; at least 16 (32 hex digits)")
    return key


def permitted_ids(rig: RigConfig,
                  source: str = "<config>") -> tuple[frozenset[int], frozenset[int]]:
    """(uids, gids) of ``daemon.permitted_users`` and ``daemon.permitted_groups`` on this system.
    Raises :class:`ConfigError` naming ``source`` with every problem :func:`system_problems`
    reports (``socket_group`` included), so that the daemon refuses to start with all of them."""
    uids, gids, problems = _resolve_daemon(rig)
    if problems:
        raise ConfigError(source, problems)
    return uids, gids
