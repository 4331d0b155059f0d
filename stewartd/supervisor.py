"""The safety supervisor: independent of the controller, it checks what goes in and what
comes out of every cycle, and says what to do when something is wrong.

Command side (before anything moves): every pose and profile is checked in leg space with the
workspace margin, against leg speed and acceleration limits (:func:`check_move`,
:func:`stewartd.trajectory.check_trajectory`), and setpoints are rate-limited each cycle
(:meth:`Supervisor.limit_setpoint`), so even a jump that slipped through cannot reach the
valves as a step.

Measured side (:meth:`Supervisor.check_cycle`, once per cycle; a handful of small numpy
temporaries, no Python objects in the healthy path): leg within a margin of a cushion; pose angles beyond their limits (FK of the
measured legs); leg speed; chamber and supply pressure limits; sensor plausibility (LVDT at an
AD rail, a frozen channel, an impossible rate of change); FK failing to converge; controller
saturated too long; a streak of missed deadlines; commanded and measured pose diverging; host
command timeout.

Each fault has a code, a message an operator understands, the values that tripped it and a
reaction: ``hold`` (stop following commands, keep regulating where the platform is), ``park``
(smooth return to the settled position), ``stop`` (valves at null, supply kept: the oil locks
the legs), ``estop`` (valves at null and the dump valve open). A sensor that cannot be trusted
means the controller cannot be either: sensor faults stop rather than park.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING

import numpy as np

from stewartd.errors import StewartdError
from stewartd.workspace import check_pose

if TYPE_CHECKING:
    from stewartd.config import RigConfig


class Reaction(IntEnum):
    """Ordered by severity: a more severe reaction always wins."""

    NONE = 0
    HOLD = 1
    PARK = 2
    STOP = 3
    ESTOP = 4


FAULT_CODES: dict[str, tuple[Reaction, str]] = {
    "leg_near_cushion": (Reaction.HOLD, "leg {leg} is {margin_mm:.1f} mm from its cushion (limit {limit_mm:.1f} mm)"),
    "angle_limit": (Reaction.PARK, "{axis} is {value_deg:.2f} deg, beyond its limit {limit_deg:.2f} deg"),
    "leg_speed": (Reaction.STOP, "leg {leg} moves at {speed:.3f} m/s, above the limit {limit:.3f} m/s"),
    "chamber_pressure": (Reaction.PARK, "chamber {chamber} at {bar:.1f} bar, above the limit {limit_bar:.1f} bar"),
    "supply_low": (Reaction.STOP, "supply pressure {bar:.1f} bar, below the minimum {limit_bar:.1f} bar"),
    "sensor_rail": (Reaction.STOP, "LVDT of leg {leg} reads {volts:.3f} V, at the AD rail (wire break?)"),
    "sensor_frozen": (Reaction.STOP, "LVDT of leg {leg} has not changed for {seconds:.2f} s while its leg was commanded to move"),
    "sensor_rate": (Reaction.STOP, "LVDT of leg {leg} jumped {jump_mm:.1f} mm in one cycle (a leg can move at most {limit_mm:.2f} mm)"),
    "fk_failed": (Reaction.STOP, "forward kinematics of the measured legs did not converge: {reason}"),
    "saturated": (Reaction.PARK, "valves saturated for {seconds:.2f} s (limit {limit_s:.2f} s)"),
    "deadline_streak": (Reaction.PARK, "{streak} control cycles missed their deadline in a row (limit {limit})"),
    "divergence": (Reaction.PARK, "measured pose is {error_mm:.1f} mm / {error_deg:.2f} deg from the command (limit {limit_mm:.1f} mm / {limit_deg:.2f} deg)"),
    "host_timeout": (Reaction.HOLD, "no command from the host for {seconds:.2f} s: fading to neutral"),
    "controller_nonfinite": (Reaction.STOP, "the controller produced a non-finite output"),
}


class CommandRejected(StewartdError, ValueError):
    """Raised for a command the supervisor refuses before anything moves; says why."""


@dataclass(frozen=True)
class Fault:
    code: str
    message: str
    reaction: Reaction
    time_s: float
    values: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"code": self.code, "message": self.message, "reaction": self.reaction.name.lower(),
                "time_s": self.time_s, "values": self.values}


def make_fault(code: str, time_s: float, **values) -> Fault:
    reaction, template = FAULT_CODES[code]
    return Fault(code, template.format(**values), reaction, time_s, values)


@dataclass(frozen=True)
class Limits:
    """Supervisor thresholds (SI), from the rig configuration."""

    cushion_margin_m: float
    max_leg_speed_m_s: float
    max_leg_accel_m_s2: float
    chamber_max_pa: float
    supply_min_pa: float
    frozen_s: float
    saturated_s: float
    deadline_streak: int
    divergence_m: float
    divergence_rad: float
    host_timeout_s: float

    @classmethod
    def from_rig(cls, rig: "RigConfig") -> "Limits":
        s = rig.supervisor
        return cls(s.cushion_margin_m, s.max_leg_speed_m_s, rig.workspace.max_leg_accel_m_s2,
                   s.chamber_max_pa, s.supply_min_pa, s.frozen_s, s.saturated_s,
                   s.deadline_streak, s.divergence_m, math.radians(s.divergence_deg),
                   s.host_timeout_s)


def check_move(rig: "RigConfig", pose) -> None:
    """Refuse a target pose that leaves the workspace (legs with margin, axes, singularity)."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        raise CommandRejected(f"a pose is six finite numbers, got {pose.tolist()}")
    result = check_pose(rig, pose)
    if not result.ok:
        raise CommandRejected(f"pose refused: {result.describe()}")


class Supervisor:
    """Per-cycle checks. Holds only the state the checks need (last lengths, timers)."""

    HISTORY_LEN = 200

    def __init__(self, rig: "RigConfig", dt_s: float | None = None):
        self.rig = rig
        self.limits = Limits.from_rig(rig)
        self.dt_s = 1.0 / rig.loop.rate_hz if dt_s is None else dt_s
        self.lo_m = rig.legs.min_length_m
        self.hi_m = rig.legs.max_length_m
        self.angle_limits = rig.pose_limits.as_array()[3:]
        io = rig.io
        self.rail_lo_v = io.ad_range_v[0]
        self.rail_hi_v = io.ad_range_v[0] + (2**io.ad_bits - 1) * io.ad_step_v
        self.rail_tol_v = 0.5 * io.ad_step_v
        self._prev_y = None
        self._unchanged_s = np.zeros(6)
        self._saturated_s = 0.0
        self._since_host_s = 0.0
        self._max_jump_m = rig.supervisor.max_jump_m
        self._frozen_travel_m = 3 * rig.legs.stroke_m / 2**io.ad_bits * (
            (io.ad_range_v[1] - io.ad_range_v[0]) / (io.lvdt_range_v[1] - io.lvdt_range_v[0]))
        self._y_cmd_at_change = np.zeros(6)
        self._was_moving = False
        self.history: list[Fault] = []
        self._last_code: str | None = None

    def railed(self, volts: np.ndarray) -> np.ndarray:
        """Which LVDT channels (6,) sit at an AD rail (a broken wire, an unplugged sensor)."""
        lv = volts[:6]
        return (lv <= self.rail_lo_v + self.rail_tol_v) | (lv >= self.rail_hi_v - self.rail_tol_v)

    def host_seen(self) -> None:
        self._since_host_s = 0.0

    def reset_timers(self) -> None:
        self._was_moving = False
        self._prev_y = None
        self._unchanged_s[:] = 0.0
        self._saturated_s = 0.0
        self._since_host_s = 0.0

    def limit_setpoint(self, y_new: np.ndarray, y_prev: np.ndarray) -> np.ndarray:
        """The desired leg lengths of this cycle, moved at most ``max_leg_speed * dt`` from the
        previous setpoint on each leg (a jump in the command becomes a ramp)."""
        step = self.limits.max_leg_speed_m_s * self.dt_s
        return y_prev + np.clip(y_new - y_prev, -step, step)

    def check_cycle(self, t_s: float, volts: np.ndarray, y_m: np.ndarray, y_dot: np.ndarray,
                    pressures_pa: np.ndarray, pose_meas: np.ndarray | None, fk_ok: bool,
                    fk_reason: str, pose_cmd: np.ndarray | None, saturated: bool,
                    missed_streak: int, moving: bool, watch_host: bool,
                    y_cmd: np.ndarray | None = None) -> Fault | None:
        """All measured-side checks of one cycle. Returns the most severe fault, or None."""
        lim = self.limits
        worst: Fault | None = None

        def consider(f: Fault):
            nonlocal worst
            if worst is None or f.reaction > worst.reaction:
                worst = f

        lv = volts[:6]
        rail = self.railed(volts)
        if rail.any():
            i = int(np.argmax(rail))
            consider(make_fault("sensor_rail", t_s, leg=i + 1, volts=float(lv[i])))
        if self._prev_y is not None:
            jump = np.abs(y_m - self._prev_y)
            if jump.max() > self._max_jump_m:
                i = int(np.argmax(jump))
                consider(make_fault("sensor_rate", t_s, leg=i + 1, jump_mm=float(jump[i] * 1e3),
                                    limit_mm=self._max_jump_m * 1e3))
            if moving and y_cmd is not None and not self._was_moving:
                self._y_cmd_at_change = np.array(y_cmd, dtype=float)
                self._unchanged_s[:] = 0.0
            if moving and y_cmd is not None:
                # frozen: the channel has not changed while the command moved its leg by more
                # than three LVDT steps since the channel last changed
                changed = jump != 0.0
                self._y_cmd_at_change = np.where(changed, y_cmd, self._y_cmd_at_change)
                self._unchanged_s = np.where(changed, 0.0, self._unchanged_s + self.dt_s)
                asked = np.abs(y_cmd - self._y_cmd_at_change) > self._frozen_travel_m
                stuck = asked & (self._unchanged_s > lim.frozen_s)
                if stuck.any():
                    i = int(np.argmax(stuck))
                    consider(make_fault("sensor_frozen", t_s, leg=i + 1, seconds=float(self._unchanged_s[i])))
            else:
                self._unchanged_s[:] = 0.0
                if y_cmd is not None:
                    self._y_cmd_at_change = np.array(y_cmd, dtype=float)
            self._prev_y[:] = y_m
        else:
            self._prev_y = np.array(y_m, dtype=float)
            if y_cmd is not None:
                self._y_cmd_at_change = np.array(y_cmd, dtype=float)
        self._was_moving = moving and y_cmd is not None
        margin = np.minimum(y_m - self.lo_m, self.hi_m - y_m)
        if moving and margin.min() < lim.cushion_margin_m and not rail.any():
            i = int(np.argmin(margin))
            consider(make_fault("leg_near_cushion", t_s, leg=i + 1, margin_mm=float(margin[i] * 1e3),
                                limit_mm=lim.cushion_margin_m * 1e3))
        speed = np.abs(y_dot)
        if speed.max() > lim.max_leg_speed_m_s and not rail.any():
            i = int(np.argmax(speed))
            consider(make_fault("leg_speed", t_s, leg=i + 1, speed=float(speed[i]), limit=lim.max_leg_speed_m_s))
        chambers = pressures_pa[:12]
        if chambers.max() > lim.chamber_max_pa:
            i = int(np.argmax(chambers))
            consider(make_fault("chamber_pressure", t_s, chamber=f"{'AB'[i % 2]}{i // 2 + 1}",
                                bar=float(chambers[i] / 1e5), limit_bar=lim.chamber_max_pa / 1e5))
        if moving and pressures_pa[12] < lim.supply_min_pa:
            consider(make_fault("supply_low", t_s, bar=float(pressures_pa[12] / 1e5),
                                limit_bar=lim.supply_min_pa / 1e5))
        if not fk_ok:
            consider(make_fault("fk_failed", t_s, reason=fk_reason or "no solution"))
        elif pose_meas is not None:
            ang = np.abs(pose_meas[3:])
            over = ang - self.angle_limits
            if over.max() > 0:
                k = int(np.argmax(over))
                consider(make_fault("angle_limit", t_s, axis=("roll", "pitch", "yaw")[k],
                                    value_deg=math.degrees(float(pose_meas[3 + k])),
                                    limit_deg=math.degrees(float(self.angle_limits[k]))))
            if pose_cmd is not None and moving:
                d_t = float(np.abs(pose_meas[:3] - pose_cmd[:3]).max())
                d_r = float(np.abs(pose_meas[3:] - pose_cmd[3:]).max())
                if d_t > lim.divergence_m or d_r > lim.divergence_rad:
                    consider(make_fault("divergence", t_s, error_mm=d_t * 1e3, error_deg=math.degrees(d_r),
                                        limit_mm=lim.divergence_m * 1e3,
                                        limit_deg=math.degrees(lim.divergence_rad)))
        self._saturated_s = self._saturated_s + self.dt_s if saturated else 0.0
        if self._saturated_s > lim.saturated_s:
            consider(make_fault("saturated", t_s, seconds=self._saturated_s, limit_s=lim.saturated_s))
        if missed_streak > lim.deadline_streak:
            consider(make_fault("deadline_streak", t_s, streak=missed_streak, limit=lim.deadline_streak))
        if watch_host:
            self._since_host_s += self.dt_s
            if self._since_host_s > lim.host_timeout_s:
                consider(make_fault("host_timeout", t_s, seconds=self._since_host_s))
        # the history keeps each episode once, not every cycle it persists (bounded memory)
        if worst is not None and worst.code != self._last_code:
            self.history.append(worst)
            del self.history[:-self.HISTORY_LEN]
        self._last_code = worst.code if worst is not None else None
        return worst
