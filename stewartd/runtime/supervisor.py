"""The safety supervisor: independent of the controller, it checks what goes in and what
comes out of every cycle, and says what to do when something is wrong.

Command side (before anything moves): every pose and profile is checked in leg space with the
workspace margin, against leg speed and acceleration limits (:func:`check_move`,
:func:`stewartd.control.trajectory.check_trajectory`), a move's duration against the shortest its legs
can follow (:func:`check_move_duration`), and setpoints are rate-limited each cycle
(:meth:`Supervisor.limit_setpoint`), so even a jump that slipped through cannot reach the
valves as a step.

Measured side (:meth:`Supervisor.check_cycle`, once per cycle, on one :class:`CycleMeasurement`
the loop fills in place; in the healthy path one minimum or maximum per quantity on Python
floats, no numpy temporaries, no fault objects): leg within a
margin of a cushion; pose angles beyond their limits (FK of the measured legs); leg speed;
chamber and supply pressure limits; sensor plausibility (LVDT at an AD rail, a frozen channel,
an impossible rate of change); FK failing to converge; controller saturated too long; a streak
of missed deadlines; commanded and measured pose diverging; host command timeout.

Each fault has a code, a message an operator understands, the values that tripped it and a
reaction: ``hold`` (stop following commands, keep regulating where the platform is), ``fade``
(a smooth move to neutral under control, then hold there: the host that was streaming has gone
quiet), ``park`` (smooth return to the settled position), ``stop`` (valves at null, supply kept: the oil locks
the legs), ``estop`` (valves at null and the dump valve open). A sensor that cannot be trusted
means the controller cannot be either: sensor faults stop rather than park.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.trajectory import MIN_MOVE_PERIODS, quintic_move_limits
from stewartd.errors import StewartdError
from stewartd.rig.workspace import check_pose

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class Reaction(IntEnum):
    """Ordered by severity: a more severe reaction always wins."""

    NONE = 0
    HOLD = 1
    FADE = 2
    PARK = 3
    STOP = 4
    ESTOP = 5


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
    "host_timeout": (Reaction.FADE, "no command from the host for {seconds:.2f} s: fading to neutral"),
    "controller_nonfinite": (Reaction.STOP, "the controller produced a non-finite output"),
    "board_io": (Reaction.STOP, "board {op} failed: {error} ({count} board errors so far); "
                                "valves nulled where the board takes writes, else its watchdog"),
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
    def from_rig(cls, rig: RigConfig) -> Limits:
        s = rig.supervisor
        return cls(s.cushion_margin_m, s.max_leg_speed_m_s, rig.workspace.max_leg_accel_m_s2,
                   s.chamber_max_pa, s.supply_min_pa, s.frozen_s, s.saturated_s,
                   s.deadline_streak, s.divergence_m, math.radians(s.divergence_deg),
                   s.host_timeout_s)


def check_move(rig: RigConfig, pose) -> None:
    """Refuse a target pose that leaves the workspace (legs with margin, axes, singularity)."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        raise CommandRejected(f"a pose is six finite numbers, got {pose.tolist()}")
    result = check_pose(rig, pose)
    if not result.ok:
        raise CommandRejected(f"pose refused: {result.describe()}")


def check_move_duration(rig: RigConfig, a, b, duration_s: float) -> None:
    """Refuse a quintic move (the loop's ``MoveProfile``) from pose ``a`` to pose ``b`` (m and
    rad) over ``duration_s`` that is shorter than
    :func:`~stewartd.control.trajectory.quintic_min_duration_s`: at that duration some leg would
    exceed ``workspace.max_leg_speed_m_s`` or ``max_leg_accel_m_s2`` (or the move would last
    fewer than ten control periods). The message names the leg that sets the minimum, its
    travel, the limits and the minimum, rounded up to the millisecond so that a retry with the
    printed value passes. Takes about 3 ms (the leg path is sampled densely): call it where the
    move is planned, not in a control cycle."""
    duration = float(duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise CommandRejected(f"move refused: the duration must be a positive time, got "
                              f"{duration_s!r}")
    try:
        limits = quintic_move_limits(rig, a, b)
    except ValueError as err:
        raise CommandRejected(f"move refused: {err}") from None
    if duration >= limits.duration_s:
        return None
    ws = rig.workspace
    # the minimum in whole milliseconds, rounded up: the printed value passes on a retry
    ms = math.ceil(limits.duration_s * 1e3)
    while ms > 1 and (ms - 1) / 1e3 >= limits.duration_s:
        ms -= 1
    while ms / 1e3 < limits.duration_s:
        ms += 1
    need = f"{ms / 1e3:.3f} s"
    if limits.limited_by == "periods":
        why = (f"a move lasts at least {MIN_MOVE_PERIODS} control periods, {need} at "
               f"{rig.loop.rate_hz:g} Hz (the minimum for this move)")
    else:
        leg = limits.leg
        why = (f"leg {leg} travels {limits.travel_m[leg - 1] * 1e3:.1f} mm and needs at least "
               f"{need} to stay within {ws.max_leg_speed_m_s:.3f} m/s and "
               f"{ws.max_leg_accel_m_s2:.2f} m/s^2 (the minimum for this move; the "
               f"{limits.limited_by} limit sets it)")
    shown = f"{duration:.3f} s" if duration >= 1e-3 else f"{duration:g} s"
    raise CommandRejected(f"move refused: {shown} is too short for this move: {why}")


@dataclass(slots=True, eq=False)
class CycleMeasurement:
    """What one cycle measured and commanded, for :meth:`Supervisor.check_cycle`.

    The loop builds one record in its ``__init__`` and fills it in place each cycle, so a
    cycle allocates nothing for it: ``y_m``, ``y_dot``, ``pressures_pa``, ``pose_meas`` and
    ``pose_cmd`` are the loop's own buffers (bound once, rewritten in place by the loop);
    ``volts`` (the board's sample) and ``y_cmd`` (this cycle's rate-limited setpoint) and the
    scalars are assigned each cycle (a reference, not a copy). The supervisor only reads it,
    never the loop.

    ``pose_meas`` is read only when ``fk_ok`` (None: no pose), ``pose_cmd`` only when
    ``moving`` (None: no command to compare with); ``y_cmd`` is None when the loop is not
    controlling (no setpoint: the frozen-channel check does not run)."""

    t_s: float  #: the sample's time (s)
    volts: np.ndarray  #: the AD channels (V): the six LVDTs, then the pressure channels
    y_m: np.ndarray  #: measured leg lengths (6,) (m)
    y_dot: np.ndarray  #: estimated leg velocities (6,) (m/s)
    pressures_pa: np.ndarray  #: A1, B1, ..., A6, B6, supply, return (14,) (Pa; NaN: not measured)
    pose_meas: np.ndarray | None  #: FK of the measured legs (6,) (m, rad), read when fk_ok
    fk_ok: bool  #: FK converged
    fk_reason: str  #: why FK failed ("" when it converged)
    pose_cmd: np.ndarray | None  #: the commanded pose (6,), read when moving
    saturated: bool  #: the controller's output saturated this cycle
    missed_streak: int  #: control cycles in a row that missed their deadline
    moving: bool  #: the loop controls the platform (not OFF, STANDBY, ESTOP nor a stopped fault)
    watch_host: bool  #: a host streams setpoints and is watched for a timeout
    y_cmd: np.ndarray | None = None  #: this cycle's rate-limited setpoint (6,) (m), or None


class Supervisor:
    """Per-cycle checks. Holds only the state the checks need (last lengths, timers)."""

    HISTORY_LEN = 200

    def __init__(self, rig: RigConfig, dt_s: float | None = None):
        self.rig = rig
        self.limits = Limits.from_rig(rig)
        layout = rig.channel_layout
        self._lvdt = layout.lvdt
        present = layout.chambers_present
        #: the chamber pressures the rig measures (indices into the 14), all twelve on the paper's
        self._chambers = None if present.all() else [int(i) for i in np.flatnonzero(present)]
        #: checks this rig's transducers cannot make (no supply transducer: no supply_low)
        self.unavailable: tuple[str, ...] = tuple(
            ([] if present.any() else ["chamber_pressure"])
            + ([] if layout.index("supply") is not None else ["supply_low"]))
        self.dt_s = 1.0 / rig.loop.rate_hz if dt_s is None else dt_s
        self.lo_m = rig.legs.min_length_m
        self.hi_m = rig.legs.max_length_m
        self.angle_limits = rig.pose_limits.as_array()[3:]
        io = rig.io
        self.rail_lo_v = io.ad_range_v[0]
        self.rail_hi_v = io.ad_range_v[0] + (2**io.ad_bits - 1) * io.ad_step_v
        self.rail_tol_v = 0.5 * io.ad_step_v
        self._prev_y: list | None = None  # last lengths (floats)
        self._unchanged_s = [0.0] * 6  # per leg: time asked for travel without a change
        self._saturated_s = 0.0
        self._since_host_s = 0.0
        self._max_jump_m = rig.supervisor.max_jump_m
        self._setpoint_step_m = rig.workspace.max_leg_speed_m_s * self.dt_s
        self._frozen_travel_m = 3 * rig.legs.stroke_m / 2**io.ad_bits * (
            (io.ad_range_v[1] - io.ad_range_v[0]) / (io.lvdt_range_v[1] - io.lvdt_range_v[0]))
        self._y_cmd_at_change = [0.0] * 6  # per leg: the command when its channel last changed
        self._was_moving = False
        self.history: list[Fault] = []
        self._last_code: str | None = None

    def railed(self, volts: np.ndarray) -> np.ndarray:
        """Which LVDT channels (6,) sit at an AD rail (a broken wire, an unplugged sensor)."""
        lv = volts[self._lvdt]
        return (lv <= self.rail_lo_v + self.rail_tol_v) | (lv >= self.rail_hi_v - self.rail_tol_v)

    def host_seen(self) -> None:
        self._since_host_s = 0.0

    def reset_timers(self) -> None:
        self._was_moving = False
        self._prev_y = None
        self._unchanged_s = [0.0] * 6
        self._saturated_s = 0.0
        self._since_host_s = 0.0

    def limit_setpoint(self, y_new: np.ndarray, y_prev: np.ndarray) -> np.ndarray:
        """The desired leg lengths of this cycle, moved at most ``workspace.max_leg_speed_m_s *
        dt`` from the previous setpoint on each leg (a jump in the command becomes a ramp). The
        ramp's speed is what profiles may ask for, below the supervisor's own ``leg_speed``
        threshold (0.15 against 0.20 m/s on both rigs): a host's jump is followed at a speed
        the law can hold without overshooting into a fault."""
        step = self._setpoint_step_m
        d = y_new - y_prev
        _maximum(d, -step, out=d)  # np.clip(d, -step, step), without np.clip's overhead
        _minimum(d, step, out=d)
        return y_prev + d

    def check_cycle(self, m: CycleMeasurement) -> Fault | None:
        """All measured-side checks of one cycle's record ``m``. Returns the most severe fault,
        or None.

        Each check compares one aggregate (a minimum or a maximum) with its threshold and goes
        into the detail (which leg, the fault and its message, with numpy as before) only when
        the threshold is crossed. The six or fourteen numbers of a check are Python floats here
        (one ``tolist`` per input): on so few, ``min``/``max`` and a loop over the legs cost
        less than numpy reductions (about 0.7 us each). Every aggregate decides exactly as the
        elementwise numpy test it stands for: rounding is monotone, so ``min(y) - lo`` is the
        least of ``y - lo``, and NaN is treated as numpy treats it (see the comments)."""
        t_s, volts, y_m, y_dot = m.t_s, m.volts, m.y_m, m.y_dot
        pose_meas, pose_cmd, y_cmd, moving = m.pose_meas, m.pose_cmd, m.y_cmd, m.moving
        lim = self.limits
        worst: Fault | None = None
        lv = volts[self._lvdt]
        lvl = lv.tolist()
        # any channel at a rail <=> the lowest at the low rail or the highest at the high one.
        # Python's min and max skip NaN unless it comes first (then numpy's NaN-skipping
        # reductions decide), as railed()'s elementwise comparisons skip NaN.
        lo_rail, hi_rail = self.rail_lo_v + self.rail_tol_v, self.rail_hi_v - self.rail_tol_v
        if lvl[0] == lvl[0]:
            rail_any = min(lvl) <= lo_rail or max(lvl) >= hi_rail
        else:
            rail_any = bool(np.fmin.reduce(lv) <= lo_rail or np.fmax.reduce(lv) >= hi_rail)
        if rail_any:
            i = int(np.argmax(self.railed(volts)))
            worst = _worse(worst, make_fault("sensor_rail", t_s, leg=i + 1, volts=float(lv[i])))
        # Below, "max(x) > limit and not _has_nan(x)" is numpy's "x.max() > limit" (NaN in x:
        # False): Python's max is NaN or the largest number, and the NaN test runs only when
        # the limit is crossed.
        yl = _floats(y_m)
        prev_y = self._prev_y
        tracking = moving and y_cmd is not None
        if prev_y is not None:
            jump = [abs(a - b) for a, b in zip(yl, prev_y)]
            if max(jump) > self._max_jump_m and not _has_nan(jump):
                i = int(np.argmax(jump))
                worst = _worse(worst, make_fault("sensor_rate", t_s, leg=i + 1, jump_mm=float(jump[i] * 1e3),
                                                 limit_mm=self._max_jump_m * 1e3))
            if tracking:
                # frozen: the channel has not changed while the command has asked its leg for
                # more than three LVDT steps of travel since the channel last changed; the
                # clock runs only while it is so asked (a leg held still for minutes and then
                # commanded a small step has not been "frozen" for minutes)
                yc = _floats(y_cmd)
                if not self._was_moving:
                    self._y_cmd_at_change = yc.copy()
                    self._unchanged_s = [0.0] * 6
                at_change = self._y_cmd_at_change
                unchanged = self._unchanged_s
                dt = self.dt_s
                travel = self._frozen_travel_m
                for i in range(6):
                    if jump[i] != 0.0:  # NaN counts as a change, as in numpy
                        at_change[i] = yc[i]
                        unchanged[i] = 0.0
                    elif abs(yc[i] - at_change[i]) > travel:
                        unchanged[i] += dt
                    # else: paused, not reset (a command oscillating about a frozen reading
                    # still adds up; only a change of the channel starts the clock again)
                frozen_s = lim.frozen_s
                if max(unchanged) > frozen_s:  # no leg can be stuck before that
                    for i in range(6):
                        if unchanged[i] > frozen_s:
                            worst = _worse(worst, make_fault("sensor_frozen", t_s, leg=i + 1,
                                                             seconds=float(unchanged[i])))
                            break
            else:
                self._unchanged_s = [0.0] * 6
                if y_cmd is not None:
                    self._y_cmd_at_change = _floats(y_cmd)
        elif y_cmd is not None:
            self._y_cmd_at_change = _floats(y_cmd)
        self._prev_y = yl
        self._was_moving = tracking
        # min over legs of min(y - lo, hi - y) < margin <=> min(y) - lo < margin or
        # hi - max(y) < margin (rounding is monotone; NaN: no fault)
        c = lim.cushion_margin_m
        if (moving and not rail_any and (min(yl) - self.lo_m < c or self.hi_m - max(yl) < c)
                and not _has_nan(yl)):
            margin = np.minimum(y_m - self.lo_m, self.hi_m - y_m)
            i = int(np.argmin(margin))
            worst = _worse(worst, make_fault("leg_near_cushion", t_s, leg=i + 1, margin_mm=float(margin[i] * 1e3),
                                             limit_mm=lim.cushion_margin_m * 1e3))
        ydl = _floats(y_dot)
        v_lim = lim.max_leg_speed_m_s
        # max |y_dot| > limit <=> max y_dot > limit or -min y_dot > limit
        if (max(ydl) > v_lim or -min(ydl) > v_lim) and not rail_any and not _has_nan(ydl):
            speed = np.abs(y_dot)
            i = int(np.argmax(speed))
            worst = _worse(worst, make_fault("leg_speed", t_s, leg=i + 1, speed=float(speed[i]),
                                             limit=lim.max_leg_speed_m_s))
        pressures_pa = m.pressures_pa
        pl = _floats(pressures_pa)
        chamber_l = pl[:12] if self._chambers is None else [pl[i] for i in self._chambers]
        if chamber_l and max(chamber_l) > lim.chamber_max_pa and not _has_nan(chamber_l):
            chambers = np.where(np.isnan(pressures_pa[:12]), -np.inf, pressures_pa[:12])
            i = int(np.argmax(chambers))
            worst = _worse(worst, make_fault("chamber_pressure", t_s, chamber=f"{'AB'[i % 2]}{i // 2 + 1}",
                                             bar=float(chambers[i] / 1e5), limit_bar=lim.chamber_max_pa / 1e5))
        if moving and pl[12] < lim.supply_min_pa:
            worst = _worse(worst, make_fault("supply_low", t_s, bar=float(pl[12] / 1e5),
                                             limit_bar=lim.supply_min_pa / 1e5))
        if not m.fk_ok:
            worst = _worse(worst, make_fault("fk_failed", t_s, reason=m.fk_reason or "no solution"))
        elif pose_meas is not None:
            pm = _floats(pose_meas)
            a, b, g = abs(pm[3]), abs(pm[4]), abs(pm[5])
            la, lb, lg = self.angle_limits.tolist()
            # |angle| - limit > 0 <=> |angle| > limit; a NaN angle makes the max NaN: no fault
            if (a > la or b > lb or g > lg) and a + b + g == a + b + g:
                over = np.abs(pose_meas[3:]) - self.angle_limits
                k = int(np.argmax(over))
                worst = _worse(worst, make_fault("angle_limit", t_s, axis=("roll", "pitch", "yaw")[k],
                                                 value_deg=math.degrees(float(pose_meas[3 + k])),
                                                 limit_deg=math.degrees(float(self.angle_limits[k]))))
            if pose_cmd is not None and moving:
                pc = _floats(pose_cmd)
                e = [abs(x - y) for x, y in zip(pm, pc)]
                d_t, d_r = max(e[:3]), max(e[3:])
                if d_t > lim.divergence_m or d_r > lim.divergence_rad:
                    d_t, d_r = _nanmax(e[:3]), _nanmax(e[3:])  # numpy's max: NaN if any is
                    if d_t > lim.divergence_m or d_r > lim.divergence_rad:
                        worst = _worse(worst, make_fault("divergence", t_s, error_mm=d_t * 1e3,
                                                         error_deg=math.degrees(d_r),
                                                         limit_mm=lim.divergence_m * 1e3,
                                                         limit_deg=math.degrees(lim.divergence_rad)))
        self._saturated_s = self._saturated_s + self.dt_s if m.saturated else 0.0
        if self._saturated_s > lim.saturated_s:
            worst = _worse(worst, make_fault("saturated", t_s, seconds=self._saturated_s, limit_s=lim.saturated_s))
        missed_streak = m.missed_streak
        if missed_streak > lim.deadline_streak:
            worst = _worse(worst, make_fault("deadline_streak", t_s, streak=missed_streak, limit=lim.deadline_streak))
        if m.watch_host:
            self._since_host_s += self.dt_s
            if self._since_host_s > lim.host_timeout_s:
                worst = _worse(worst, make_fault("host_timeout", t_s, seconds=self._since_host_s))
        # the history keeps each episode once, not every cycle it persists (bounded memory)
        if worst is None:
            self._last_code = None
            return None
        self.record(worst)
        return worst

    def record(self, fault: Fault) -> None:
        """Keep a fault in the history, once per episode (not every cycle it persists): the
        checks' own, and those the loop raises (board errors, a non-finite controller)."""
        if fault.code != self._last_code:
            self.history.append(fault)
            del self.history[:-self.HISTORY_LEN]
        self._last_code = fault.code


_minimum = np.minimum
_maximum = np.maximum
_NAN = math.nan


def _worse(worst: Fault | None, fault: Fault) -> Fault:
    """The more severe of two faults (the first one on a tie)."""
    if worst is None or fault.reaction > worst.reaction:
        return fault
    return worst


_NDARRAY = np.ndarray
_F64 = np.dtype(np.float64)


def _floats(x) -> list:
    """The Python floats of a float64 array (anything else is converted first, as numpy's
    arithmetic on it would)."""
    if x.__class__ is _NDARRAY and x.dtype is _F64:
        return x.tolist()
    return np.asarray(x, dtype=float).tolist()


def _has_nan(v: list) -> bool:
    return any(map(math.isnan, v))


def _nanmax(v: list) -> float:
    """numpy's max of a list: NaN if any entry is."""
    return _NAN if _has_nan(v) else max(v)
