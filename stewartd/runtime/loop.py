"""The control loop's cycle and state machine, independent of the clock.

One cycle (:meth:`ControlLoop.cycle`): read the board -> leg lengths and pressures -> velocity
estimate -> forward kinematics for monitoring (warm-started) -> setpoint of the state (rate
limited by the supervisor) -> supervisor checks -> controller -> write the board. The clock
that calls it lives outside: ``lockstep`` advances the SIL board one period per cycle (tests,
``stewartctl sim``), ``realtime`` sleeps to absolute deadlines (the daemon).

States::

    OFF --(first good cycles)--> STANDBY --engage--> ENGAGING --(at neutral)--> ENGAGED
    ENGAGED --park--> PARKING --(settled)--> STANDBY
    any --fault--> FAULT (latched; hold, park or stop as the fault says)
    any --estop--> ESTOP (valves null, dump open at once)
    FAULT / ESTOP --reset (cause gone)--> STANDBY

Transitions happen only by command or by the supervisor; an illegal command raises
:class:`CommandRefused` with the state and the reason. In OFF, STANDBY, ESTOP and a stopped
FAULT the valves are at null.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from hal.base import BoardGone, BoardIOError, BoardStateError, BoardTimeout
from stewartd.control.channels import ChannelMap
from stewartd.control.estimator import VelocityEstimator
from stewartd.control.trajectory import (
    JumpProfile,
    LegTrajectory,
    MoveProfile,
    Profile,
    cruise_step,
    smoothstep,
)
from stewartd.errors import LINK_ERROR_KINDS, StewartdError
from stewartd.rig.kinematics import inverse, solver_of
from stewartd.rig.workspace import pose_accepted, pose_refusal
from stewartd.runtime.planner import InlinePlanner, PlanRefused, ProfileRecipe
from stewartd.runtime.supervisor import (
    FAULT_CODES,
    CommandRejected,
    CycleMeasurement,
    Fault,
    Reaction,
    Supervisor,
    check_move,
    make_fault,
)

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class State(str, Enum):
    OFF = "OFF"
    STANDBY = "STANDBY"
    ENGAGING = "ENGAGING"
    ENGAGED = "ENGAGED"
    PARKING = "PARKING"
    FAULT = "FAULT"
    ESTOP = "ESTOP"


STATE_CODES = {s: i for i, s in enumerate(State)}
#: a plan not back after this long is given up (a hung or starved planning process): the
#: command is refused and the platform holds
PLAN_TIMEOUT_S = 30.0
#: a host's sample this close to the target of the jump under way (m, every leg) is that target
_SAME_TARGET_M = 1e-4
# the cycle's state tests: identity against module constants (an Enum attribute lookup costs
# about 0.1 us, a membership test in a tuple of str-Enum members 0.3 us)
_OFF, _STANDBY, _ENGAGING, _ENGAGED = State.OFF, State.STANDBY, State.ENGAGING, State.ENGAGED
_PARKING, _FAULT, _ESTOP = State.PARKING, State.FAULT, State.ESTOP
_STOP = Reaction.STOP
_FAULT_BITS = {code: i for i, code in enumerate(FAULT_CODES)}


class CommandRefused(StewartdError, RuntimeError):
    """An operator command that does not fit the current state (or the supervisor)."""

    def __init__(self, state: State, reason: str):
        self.state = state
        super().__init__(f"refused in state {state.value}: {reason}")


class LiveMove:
    """The loop's own moves (engage, park, a fault's fade or park): from pose ``a`` to pose
    ``b`` over ``duration_s``, at a cruising speed between raised-cosine ramps of ``ramp_s``
    (:func:`stewartd.control.trajectory.cruise_step`; :func:`transfer_motion` times it to the
    pump), or a quintic smoothstep where ``ramp_s`` is None; evaluated in the cycle that follows it (one
    ``jacobian_and_derivative``, about 30 us) rather than sampled in advance. So these moves
    never wait for the planning process: the platform can be brought to rest whatever state
    the planner is in. Sample ``k`` is at ``k / rate_hz`` (the last at ``duration_s``), as
    :func:`stewartd.control.trajectory.sample` would sample the same :class:`MoveProfile`.

    :meth:`check` refuses a move that would bring a leg within the cushion margin or exceed the
    leg speed limit (the checks the planner made for these moves), on a coarse sampling of
    the path: the quintic's speed peaks smoothly mid-move, so 65 points see it within 0.1 %
    (the cruise's speed is flat between its ramps, and the ramps' ends are sampled).
    """

    __slots__ = ("a", "b", "d", "duration_s", "ramp_s", "rate_hz", "n", "y_end", "_solver")

    def __init__(self, rig: RigConfig, a, b, duration_s: float, ramp_s: float | None = None):
        from stewartd.control.trajectory import sample_times

        self.a = np.array(a, dtype=float)
        self.b = np.array(b, dtype=float)
        self.d = self.b - self.a
        self.duration_s = float(duration_s)
        self.ramp_s = None if ramp_s is None else float(ramp_s)
        self.rate_hz = float(rig.loop.rate_hz)
        self.n = len(sample_times(self.duration_s, self.rate_hz))
        self._solver = solver_of(rig)
        self.y_end = self._solver.inverse(self.b)

    def __len__(self) -> int:
        return self.n

    def check(self, rig: RigConfig) -> None:
        """Raise ``ValueError`` (saying which limit) when the move may not be made."""
        from stewartd.rig.kinematics import inverse_many, jacobian_many

        if not (np.all(np.isfinite(self.d)) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError("the move is not finite")
        T = self.duration_s
        if self.ramp_s is not None:
            if not (0 < self.ramp_s and 2 * self.ramp_s <= T):
                raise ValueError("the move's ramps do not fit its duration")
            r = self.ramp_s
            t = np.unique(np.concatenate([np.linspace(0.0, T, 65), [r, T - r]]))
            s, rate, _ = cruise_step(t, T, r)
        else:
            s, ds, _ = smoothstep(np.linspace(0.0, 1.0, 65))
            rate = ds / T
        poses = self.a + np.outer(s, self.d)
        y = inverse_many(rig, poses)
        m = rig.supervisor.cushion_margin_m
        lo, hi = rig.legs.min_length_m + m, rig.legs.max_length_m - m
        if not np.all(np.isfinite(y)) or y.min() < lo or y.max() > hi:
            raise ValueError("the move would bring a leg within the cushion margin")
        speed = np.abs(np.einsum("nij,nj->ni", jacobian_many(rig, poses), np.outer(rate, self.d)))
        if speed.max() > rig.workspace.max_leg_speed_m_s * 1.001:
            raise ValueError("the move would exceed the leg speed limit")

    def at(self, k: int):
        """(y_d, yd_d, ydd_d, pose) of sample ``k``."""
        T = self.duration_s
        t = k / self.rate_hz if k < self.n - 1 else T
        if t >= T:
            t = T
        r = self.ramp_s
        if r is not None:  # cruise_step, on one float
            vc = 1.0 / (T - r)
            w = math.pi / r
            if t < r or t > T - r:
                tu = t if t < r else T - t
                S = vc * (0.5 * tu - math.sin(w * tu) / (2.0 * w))
                dS = vc * 0.5 * (1.0 - math.cos(w * tu))
                ddS = vc * 0.5 * w * math.sin(w * tu)
                if t > T - r:
                    S, ddS = 1.0 - S, -ddS
            else:
                S, dS, ddS = vc * (t - 0.5 * r), vc, 0.0
            S = min(S, 1.0)
        else:
            x = t / T
            x2 = x * x
            S = min(x2 * x * (10.0 + x * (-15.0 + 6.0 * x)), 1.0)
            dS = 30.0 * x2 * (1.0 - x) ** 2 / T
            ddS = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        d = self.d
        pose = self.a + S * d
        rate = dS * d
        y, J, Jd = self._solver.jacobian_and_derivative(pose, rate)
        return y, J @ rate, J @ (ddS * d) + Jd @ rate, pose


#: the share of the pump's flow a transfer may draw while cruising: the rest covers the
#: valves' null flow and leakage, and keeps the pressure-compensated pump inside its band,
#: so that the supply stays near its setting (the accumulator then only smooths the ramps)
TRANSFER_PUMP_SHARE = 0.9
#: the shortest ramp of a transfer's speed (s): gentler than the quintic at its ends
TRANSFER_MIN_RAMP_S = 1.0


def transfer_motion(rig: RigConfig, a, b) -> tuple[float, float]:
    """Duration and ramp (s) of the loop's own move from pose a to pose b (engage, park, a
    fault's fade or park) at a cruising speed the hydraulics can follow:

    - the oil the six legs draw from the supply while cruising (piston area for a leg that
      extends, annulus area for one that retracts, times its speed) is at most
      ``TRANSFER_PUMP_SHARE`` of the pump's flow: ``D / (share Q) + ramp`` for ``D`` the oil of
      the whole move (a quintic would peak at 1.875x its mean: it needs 1.875x the time, or
      an accumulator several times this rig's);
    - no leg faster than the workspace's leg speed limit, nor accelerating faster than its
      acceleration limit on the raised-cosine ramps (peak ``pi v / (2 ramp)``);
    - at least ``supervisor.engage_s``.
    """
    h, ws = rig.hydraulics, rig.workspace
    delta = inverse(rig, b) - inverse(rig, a)
    dy = np.abs(delta)
    oil = float(np.where(delta > 0, h.piston_area_m2, h.annulus_area_m2) @ dy)
    q = TRANSFER_PUMP_SHARE * h.pump_flow_m3_s
    cruise = max(oil / q, float(dy.max()) / ws.max_leg_speed_m_s)  # the time at cruising speed
    ramp = TRANSFER_MIN_RAMP_S
    if cruise > 0:  # peak acceleration pi v / (2 ramp) with v = dy_max / cruise
        ramp = max(ramp, math.pi * float(dy.max()) / (2.0 * cruise * ws.max_leg_accel_m_s2))
    duration = max(rig.supervisor.engage_s, cruise + ramp, 2.0 * ramp)
    return duration, min(ramp, 0.5 * duration)


def transfer_time_s(rig: RigConfig, a, b) -> float:
    """The duration of :func:`transfer_motion`."""
    return transfer_motion(rig, a, b)[0]


def settled_pose(rig: RigConfig) -> np.ndarray:
    """The parked pose: level, centred, each leg 5 mm above the supervisor's cushion margin."""
    target = rig.legs.min_length_m + rig.supervisor.cushion_margin_m + 0.005
    lo, hi = -rig.neutral_height_m * 0.9, 0.0
    for _ in range(60):  # bisection on heave: leg length grows with heave
        mid = 0.5 * (lo + hi)
        if inverse(rig, [0, 0, mid, 0, 0, 0])[0] < target:
            lo = mid
        else:
            hi = mid
    return np.array([0.0, 0.0, 0.5 * (lo + hi), 0.0, 0.0, 0.0])


@dataclass
class CycleOutput:
    volts: np.ndarray
    dump_open: bool


class ControlLoop:
    """The cycle and the states; ``cycle(lateness_s, missed_streak)`` once per period (the
    time is the board sample's)."""

    def __init__(self, rig: RigConfig, board, controller, estimator: VelocityEstimator | None = None,
                 supervisor: Supervisor | None = None, good_cycles_to_standby: int = 20,
                 planner=None, transfer_controller=None):
        self.rig = rig
        self._fk = solver_of(rig)  #: the rig's solver, kept: the cycle's forward kinematics
        self.board = board
        self.controller = controller
        self._standing = controller  # the law with its standing design (a run may bring its own)
        self.planner_lost: str | None = None
        self._up = False  # reached neutral by an engage (a transfer law stays in charge until then)
        #: the law for ENGAGING, PARKING and a fault's fade or park, when the configured law
        #: cannot be designed over the path between the settled pose and neutral (None: the
        #: configured law does everything)
        self.transfer_controller = transfer_controller
        self._active = controller
        self.planner = planner or InlinePlanner(rig)
        #: the plan being waited for: (ticket, after, profile, design_for)
        self._pending: tuple[int, State, Profile | ProfileRecipe, str | None] | None = None
        self._pending_cycles = 0
        self._plan_timeout_cycles = int(PLAN_TIMEOUT_S * rig.loop.rate_hz)
        #: answers to plans (ticket, ok, message, samples, duration_s), for the daemon's replies
        #: (ticket, ok, message, samples, duration_s, info): info is a run's scenario (name,
        #: excited_axes, duration_s) or None
        self.plans_done: list[tuple[int, bool, str, int, float, dict | None]] = []
        self.last_plan_info: dict | None = None  #: info of the last plan taken
        self.dt_s = 1.0 / rig.loop.rate_hz
        self.estimator = estimator or VelocityEstimator(rig, self.dt_s)
        self.supervisor = supervisor or Supervisor(rig, self.dt_s)
        self.channels = ChannelMap(rig)
        self.state = State.OFF
        self.fault: Fault | None = None
        self.settled = settled_pose(rig)
        self.neutral = np.zeros(6)
        self._good_needed = good_cycles_to_standby
        self._good = 0
        self._traj: LegTrajectory | LiveMove | None = None
        self._k = 0
        self._after: State | None = None  # state to enter when the segment ends
        self._hold_y: np.ndarray | None = None
        self._y_sp: np.ndarray | None = None  # last setpoint (for rate limiting)
        self.pose_cmd = self.settled.copy()
        self.pose_meas = self.settled.copy()
        self.y_m = np.zeros(6)
        self.y_dot = np.zeros(6)
        self.pressures_pa = np.zeros(14)
        self.pressures_pa[~rig.channel_layout.pressure_present] = np.nan  # never measured
        # a law that reads pressures (Controller.uses_pressures) holds a reference to this
        # buffer, rewritten in place each cycle: bound here and where a law is built (_take_plan)
        self._bind_pressures(controller)
        self._bind_pressures(transfer_controller)
        #: what the supervisor checks each cycle: one record, its arrays the buffers above,
        #: its scalars (and the board's volts, the setpoint) assigned by cycle()
        self._measured = CycleMeasurement(
            t_s=0.0, volts=np.zeros(rig.channel_layout.count), y_m=self.y_m, y_dot=self.y_dot,
            pressures_pa=self.pressures_pa, pose_meas=self.pose_meas, fk_ok=False, fk_reason="",
            pose_cmd=self.pose_cmd, saturated=False, missed_streak=0, moving=False,
            watch_host=False, y_cmd=None)
        self._link_counts = np.zeros(len(LINK_ERROR_KINDS), dtype=np.uint32)
        self.volts = np.zeros(6)
        self.dump_open = False
        self.cycles = 0
        #: board errors since start: failed reads and writes (timeouts among them), late samples (within
        #: io.late_samples_allowed: no fault), the last message
        self.board_errors: dict = {"read": 0, "write": 0, "timeouts": 0, "late": 0, "last": None}
        self._late = 0  # consecutive cycles without a new sample
        self._late_allowed = rig.io.late_samples_allowed
        self._sampled = False  # a first sample has come
        #: after a reset that reopened the board: the missed streak its wait left (-1: the
        #: next cycle takes it), not counted against the cycles after it; None: nothing excused
        self._streak_excused: int | None = None
        self.t_s = 0.0
        self._zero = np.zeros(6)
        self._fk_guess = self.settled.copy()
        self.streaming = False  # a host streams setpoints: it is watched (fade when it goes quiet)
        self._parked_in_fault = False
        self._y_stream = np.zeros(6)
        # a host stream interpolated to the loop's rate (setpoint(..., interpolate=True)): from
        # where the command was when a sample came to the sample, over one host period
        self._interp_on = False
        self._interp_t0 = 0.0
        self._interp_period_s = 0.0
        self._y_from = np.zeros(6)
        self._y_to = np.zeros(6)
        self._yd_stream = np.zeros(6)
        self._ydd_stream = np.zeros(6)
        self._pose_from = np.zeros(6)
        self._pose_to = np.zeros(6)
        self._last_sample_t: float | None = None
        self._stream_speed_m_s = rig.workspace.max_leg_speed_m_s
        self._stream_accel_m_s2 = rig.workspace.max_leg_accel_m_s2
        # a jump (a line the leg speed cannot cover in one host period): its speed profile
        # along the line (JumpProfile), or None for a plain line
        self._jump: JumpProfile | None = None
        self._dy = np.zeros(6)
        self._dpose = np.zeros(6)
        #: the host period the interpolation spans (s): a running mean of the arrivals' spacing
        self.host_period_s = 1.0 / 60.0
        self._max_setpoint_jump_m = rig.supervisor.max_setpoint_jump_m

    # -- commands --------------------------------------------------------------------------

    def _move_to(self, a, b, after: State) -> None:
        """The loop's own moves (engage, park, a fault's fade or park): a :class:`LiveMove`
        from ``a`` to ``b`` timed so the hydraulics can follow it, checked now and followed from
        the next cycle, never planned (so it does not wait for the planning process)."""
        move = LiveMove(self.rig, a, b, *transfer_motion(self.rig, a, b))
        try:
            move.check(self.rig)
        except ValueError as err:
            raise CommandRefused(self.state, str(err)) from None
        self._cancel("replaced by a new motion")
        self._traj, self._k, self._after = move, 0, after

    def _segment(self, profile: Profile | ProfileRecipe, after: State, redesign: bool = False) -> int | None:
        """Follow an operator's motion, checked in full by
        :func:`stewartd.runtime.planner.plan_segment`. With the inline
        planner it is planned now (a refusal raises) and followed from the next cycle, and None
        is returned. With the planning process the request goes out and its ticket is returned:
        the loop holds where it is until the answer comes (:meth:`_take_plan`), and the answer
        lands in :attr:`plans_done`. ``redesign``: the robust law gets bounds for this profile."""
        design_for = self._standing.name if redesign and self._standing.needs_design else None
        try:
            ticket = self.planner.submit(profile, design_for)
        except PlanRefused as err:  # the planning process is gone: plan here from now on
            self._planner_lost(str(err))
            ticket = self.planner.submit(profile, design_for)
        self._cancel("replaced by a new motion")
        self._pending = (ticket, after, profile, design_for)
        self._pending_cycles = 0
        self._traj = None
        if self.planner.inline:
            result = self.planner.poll()
            assert result is not None  # the inline planner has answered the submit
            if result.error is not None:
                self._pending = None
                raise PlanRefused(result.error)
            self._take_plan(result)
            self.plans_done.clear()  # answered by the call itself
            return None
        return ticket

    def _cancel(self, reason: str) -> None:
        """Drop the plan being waited for; its command is answered as cancelled."""
        if self._pending is not None:
            self.plans_done.append((self._pending[0], False, f"cancelled: {reason}", 0, 0.0, None))
            self._pending = None
        self._end_segment()

    def _end_segment(self) -> None:
        """A segment ended or was cut short: the law goes back to its standing design."""
        self.controller = self._standing

    def _planner_lost(self, why: str) -> None:
        """The planning process died: plan inline from now on (a plan then stalls the loop for
        tens of milliseconds, which beats not being able to park), and say so."""
        self.planner = InlinePlanner(self.rig)
        self.planner_lost = why

    def _refused(self, ticket: int, error: str) -> None:
        self.plans_done.append((ticket, False, error, 0, 0.0, None))
        if self.state is State.ENGAGING:
            self.state = State.STANDBY
        elif self.state is State.PARKING:
            self.state = State.ENGAGED  # holding where it is
        # in FAULT: the fault's fade or park cannot be planned; it holds (the daemon logs it)

    def _take_plan(self, result) -> None:
        """Apply a planner's answer: follow the trajectory, or stay holding if it was refused
        (an engage that cannot be planned goes back to STANDBY; nothing moved)."""
        if self._pending is None or result.ticket != self._pending[0]:
            return  # an answer to a request that a stop, a fault or a reset cancelled
        ticket, after = self._pending[:2]
        self._pending = None
        if result.error is not None:
            self._refused(ticket, result.error)
            return
        if result.design is not None:
            self.controller = self._standing.with_design(result.design)
            self._bind_pressures(self.controller)
        self._traj, self._k, self._after = result.traj, 0, after
        self.last_plan_info = result.info
        self.plans_done.append((ticket, True, "", len(result.traj), float(result.traj.t_s[-1]),
                                result.info))

    def _bind_pressures(self, law) -> None:
        if law is not None and law.uses_pressures:
            law.bind_pressures(self.pressures_pa)

    def transfer_time_s(self, a, b) -> float:
        return transfer_time_s(self.rig, a, b)

    def _current_pose_cmd(self) -> np.ndarray:
        return self.pose_cmd.copy()

    def use_compiled(self, enable: bool = True) -> bool:
        """Run the cycle's stages compiled where numba is installed (the ``fast`` extra): the
        forward kinematics (:mod:`stewartd.rig.compiled`), the channel map, the velocity
        estimator and the control laws (:mod:`stewartd.control.compiled`; a run's redesigned
        law keeps it). The numpy code is the reference and serves where numba is missing or
        ``enable`` is False. Returns whether the forward kinematics, the costliest stage, is
        compiled."""
        fast = self._fk.use_compiled(enable)
        self.channels.use_compiled(enable)
        self.estimator.use_compiled(enable)
        for law in {id(c): c for c in (self._standing, self.controller,
                                       self.transfer_controller) if c is not None}.values():
            law.use_compiled(enable)
        return fast

    def engage(self) -> int | None:
        if self.state is not State.STANDBY:
            raise CommandRefused(self.state, "engage needs STANDBY")
        self._y_sp = self.y_m.copy()
        self._hold_here()  # while the rise is planned
        start = self.pose_meas.copy() if np.all(np.isfinite(self.pose_meas)) else self.settled
        self.pose_cmd[:] = start  # the command while the rise is planned: where it is
        self._move_to(start, self.neutral, State.ENGAGED)
        self.supervisor.reset_timers()
        self.supervisor.host_seen()
        self.state = State.ENGAGING
        return None

    def park(self) -> int | None:
        if self.state not in (State.ENGAGED, State.ENGAGING):
            raise CommandRefused(self.state, "park needs ENGAGED or ENGAGING")
        return self._start_park()

    def _start_park(self) -> int | None:
        self._hold_here()
        self._up = False
        self._move_to(self._current_pose_cmd(), self.settled, State.STANDBY)
        if self.state is not State.FAULT:
            self.state = State.PARKING
        self._end_stream()
        return None

    @property
    def regulating_fault(self) -> bool:
        """Latched in a fault whose reaction keeps the platform under control (hold, park, a
        fade), and not yet parked."""
        return (self.state is State.FAULT and self.fault is not None
                and self.fault.reaction < Reaction.STOP and not self._parked_in_fault)

    def park_from_fault(self) -> int | None:
        """Shutting down in a regulating fault: park (a fault's park already under way goes
        on). The fault stays latched; parked, the valves go to null."""
        if not self.regulating_fault:
            raise CommandRefused(self.state, "nothing under control to park")
        if self.busy and self._after is State.STANDBY:
            return None
        self._cancel("the daemon stops: parking")
        return self._start_park()

    def _hold_here(self) -> None:
        """Hold the present setpoint (a motion cut short stays where it had got to)."""
        self._hold_y = self._y_sp.copy() if self._y_sp is not None else self.y_m.copy()

    def stop(self) -> None:
        """Controlled stop: cancel the motion and hold the present setpoint."""
        if self.state not in (State.ENGAGED, State.ENGAGING, State.PARKING):
            raise CommandRefused(self.state, "nothing is moving")
        self._traj = None
        self._cancel("stopped")
        self._hold_here()
        self._end_stream()
        self.state = State.ENGAGED  # holding is engaged (a stopped park no longer waits forever)

    def estop(self) -> None:
        self._traj = None
        self._cancel("emergency stop")
        self._up = False
        self._end_stream()
        self.state = State.ESTOP
        self.dump_open = True

    def reset(self) -> None:
        if self.state not in (State.FAULT, State.ESTOP):
            raise CommandRefused(self.state, "reset clears FAULT or ESTOP")
        sample = None
        if self.fault is not None and self.fault.code == "board_io":
            # valves at null since the fault (its reaction stops), nothing under control: safe
            # to reopen the board, and to wait here for the link to come up (open, hello, a
            # first fresh sample) for up to board.reopen_timeout_s rather than the cycle's half
            # period; a board that does not come back is left gone (read and write raise
            # BoardGone, a BoardIOError: the cycles go on in the fault) and reset says so
            try:
                sample = self.board.reopen()
            except (BoardIOError, BoardStateError) as err:
                self.board_errors["last"] = f"reopen: {err}"
                what = "" if isinstance(err, BoardGone) else "the board still fails: "
                raise CommandRefused(self.state, f"{what}{err}") from None
            # the wait is the reset's, not an overrun: the missed streak it leaves behind is
            # not counted against the cycles after it (the supervisor's deadline_streak)
            self._streak_excused = -1
        if self.fault is not None and self.fault.reaction >= Reaction.STOP and self._cause_present(sample):
            raise CommandRefused(self.state, f"the cause is still there: {self.fault.message}")
        regulating = self.regulating_fault
        if regulating and self.busy:
            raise CommandRefused(self.state, "the platform is still on its way after the fault "
                                 "(fading or parking); reset when it has arrived")
        self.fault = None
        self.dump_open = False
        self._traj = None
        self._cancel("reset")
        self._parked_in_fault = False
        self._good = 0
        self._end_stream()
        self.supervisor.reset_timers()
        if regulating:
            # held (or faded to neutral) under control all along: keep holding, engaged
            self._hold_here()
            self.state = State.ENGAGED
        else:
            self._hold_y = None
            self._up = False
            self.state = State.OFF  # valves null; back to STANDBY after good cycles

    def move(self, pose, duration_s: float) -> int | None:
        if self.state is not State.ENGAGED or self.busy:
            raise CommandRefused(self.state, "move needs ENGAGED and at rest")
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise CommandRefused(self.state, f"duration must be a positive time, got {duration_s!r}")
        check_move(self.rig, pose)
        self._hold_here()
        ticket = self._segment(MoveProfile(self._current_pose_cmd(), pose, duration_s), State.ENGAGED)
        self._end_stream()
        self.supervisor.host_seen()
        return ticket

    def setpoint(self, pose, interpolate: bool = False) -> None:
        """A streamed host setpoint (motion cueing at the host's rate): the platform follows it,
        rate limited in leg space by the supervisor. From the first one the host is watched: if
        it falls silent for ``supervisor.host_timeout_s`` the platform fades to neutral (fault
        ``host_timeout``), it never holds the last command. A setpoint that leaves the
        workspace, moves a leg more than ``supervisor.max_setpoint_jump_m`` from the present
        (rate-limited) command, or steps the pose more than half the divergence limits from
        the measured pose, is refused and changes nothing.

        A refused setpoint from a host that is streaming still shows that the host is there:
        the host timeout measures silence, not refusals (the platform holds the last accepted
        command meanwhile, and each refusal is answered with its reason).

        ``interpolate``: a host at its own rate (30-500 Hz, jittery): the command goes in a
        straight line, in leg space and in pose, from where it is now to this sample over one
        host period (``host_period_s``, the running mean of the samples' spacing, 2-50 ms),
        with that line's rate as the desired leg velocity, and then holds until the next sample
        (no extrapolation). No step reaches the loop, and the added latency is one host period
        (a ramp is followed one period late). A jump that the workspace's leg speed cannot
        cover in one host period becomes a line within the workspace's leg speed and
        acceleration (:class:`~stewartd.control.trajectory.JumpProfile`, from the speed the
        command has along it, to rest on the target); the host's repeated samples of that
        target leave it under way. Without
        ``interpolate`` the command steps to the sample at once and the supervisor's rate limit
        alone smooths it."""
        if self.state is not State.ENGAGED or self.busy:
            raise CommandRefused(self.state, "setpoints need ENGAGED and no move or profile running")
        try:
            self._setpoint(pose, interpolate)
        except CommandRejected:
            if self.streaming:  # refused, but the host is there: its timeout is for silence
                self.supervisor.host_seen()
            raise

    def _setpoint(self, pose, interpolate: bool) -> None:
        pose = np.asarray(pose, dtype=float)
        y = pose_accepted(self.rig, pose)  # the cheap accept path (None: refused, and why)
        if y is None:  # the why on the single-pose path too: a refusal costs what a check does
            raise CommandRejected(f"pose refused: {pose_refusal(self.rig, pose)}")
        # measured from where the platform is commanded now (the rate-limited setpoint), not
        # from the last target: a burst of steps cannot run ahead of the platform
        ref = self._y_sp if self._y_sp is not None else self.y_m
        jump = float(np.abs(y - ref).max())
        if jump > self._max_setpoint_jump_m:
            raise CommandRejected(f"setpoint refused: it moves a leg {jump * 1e3:.1f} mm at once "
                                  f"(limit {self._max_setpoint_jump_m * 1e3:.1f} mm); stream "
                                  "smaller steps or use move")
        # and the pose itself may step at most half the divergence limits (else the supervisor
        # would see a fault in the distance between the target and the platform)
        lim = self.supervisor.limits
        d = np.abs(np.asarray(pose, dtype=float) - self.pose_meas)
        if float(d[:3].max()) > 0.5 * lim.divergence_m or float(d[3:].max()) > 0.5 * lim.divergence_rad:
            raise CommandRejected(
                f"setpoint refused: {float(d[:3].max()) * 1e3:.1f} mm / {math.degrees(float(d[3:].max())):.2f} deg "
                f"from the platform's pose (limit {0.5 * lim.divergence_m * 1e3:.1f} mm / "
                f"{0.5 * math.degrees(lim.divergence_rad):.2f} deg a step); stream smaller steps or use move")
        if interpolate:
            t = self.t_s
            if self._last_sample_t is not None:
                gap = t - self._last_sample_t
                if 0.0 < gap < 0.1:  # a stream, not its first sample after a pause
                    p = self.host_period_s + 0.125 * (gap - self.host_period_s)
                    self.host_period_s = min(max(p, 0.002), 0.05)
            self._last_sample_t = t
            if (self._jump is not None and self._interp_on and self.streaming
                    and float(np.abs(y - self._y_to).max()) < _SAME_TARGET_M):
                # the host holds the target of a jump still under way: the jump goes on
                self.supervisor.host_seen()
                return
            start_from_stream = self.streaming and self._interp_on
            self._advance_stream(t)  # where the command is now
            if start_from_stream:
                self._y_from[:] = self._y_stream
                self._pose_from[:] = self.pose_cmd
            else:  # from the present command, not from an old stream
                self._y_from[:] = ref
                self._pose_from[:] = self.pose_cmd if self.streaming else self.pose_meas
            self._y_to[:] = y
            self._pose_to[:] = pose
            self._interp_t0 = t
            dy = np.subtract(self._y_to, self._y_from, out=self._dy)
            np.subtract(self._pose_to, self._pose_from, out=self._dpose)
            distance = float(np.abs(dy).max())
            if distance > self._stream_speed_m_s * self.host_period_s:
                # a jump: no faster than the supervisor lets the setpoint move, and no harder
                # than the workspace's leg acceleration, from the speed the command has along
                # the new line (a 16.7 ms line with its velocity clipped, the rate limit then
                # dragging the command on, had the law overshoot into leg_speed; a line at
                # full speed from rest, by 35 % on a soft plant)
                along = float(self._yd_stream @ dy) / float(dy @ dy) * distance if (
                    start_from_stream) else 0.0
                self._jump = JumpProfile(distance, along, self._stream_speed_m_s,
                                         self._stream_accel_m_s2)
                self._interp_period_s = self._jump.duration_s
            else:
                self._jump = None
                self._interp_period_s = self.host_period_s
                np.divide(dy, self._interp_period_s, out=self._yd_stream)
            self._ydd_stream[:] = 0.0
            self._interp_on = True
            self._advance_stream(t)  # the line's start: its command, velocity and acceleration
        else:
            self._interp_on = False
            self._last_sample_t = None
            self._y_stream[:] = y
            self.pose_cmd[:] = pose
        self._hold_y = self._y_stream
        self.streaming = True
        self.supervisor.host_seen()

    def setpoint_lengths(self, lengths_m, interpolate: bool = False) -> None:
        """A streamed setpoint as six leg lengths (a host with its own kinematics): the pose
        they give, from the forward kinematics warm-started at the present command, is then
        checked and followed as :meth:`setpoint`'s. Lengths without a pose (FK does not
        converge) or outside the stroke are refused and change nothing."""
        if self.state is not State.ENGAGED or self.busy:
            raise CommandRefused(self.state, "setpoints need ENGAGED and no move or profile running")
        try:
            pose = self._pose_of_lengths(lengths_m)
        except CommandRejected:
            if self.streaming:  # refused, but the host is there (as setpoint's)
                self.supervisor.host_seen()
            raise
        self.setpoint(pose, interpolate=interpolate)

    def _pose_of_lengths(self, lengths_m) -> np.ndarray:
        y = np.asarray(lengths_m, dtype=float)
        legs = self.rig.legs
        if y.shape != (6,) or not np.all(np.isfinite(y)):
            raise CommandRejected(f"leg lengths are six finite numbers, got {y.tolist()}")
        if y.min() < legs.min_length_m or y.max() > legs.max_length_m:
            raise CommandRejected(f"setpoint refused: leg lengths {np.round(y, 4).tolist()} m leave "
                                  f"the stroke [{legs.min_length_m}, {legs.max_length_m}] m")
        fk = self._fk.solve_forward(y, self.pose_cmd.copy())
        if not fk.converged:
            raise CommandRejected(f"setpoint refused: no pose has these leg lengths "
                                  f"({fk.reason or 'the forward kinematics did not converge'})")
        return fk.pose.copy()

    def _end_stream(self) -> None:
        """No host streams from now on (a move, a run, a stop, a fault...): not watched, and no
        interpolation left running."""
        self.streaming = False
        self._interp_on = False
        self._jump = None

    def _advance_stream(self, t_s: float) -> None:
        """The interpolated host command at ``t_s``: ``_y_stream``, ``pose_cmd`` and the
        desired leg velocity ``_yd_stream`` (zero once the sample is reached)."""
        if not self._interp_on:
            return
        tau = t_s - self._interp_t0
        if tau >= self._interp_period_s:
            self._y_stream[:] = self._y_to
            self.pose_cmd[:] = self._pose_to
            self._yd_stream[:] = 0.0
            self._ydd_stream[:] = 0.0
            self._interp_on = False  # reached: hold there (no extrapolation)
            self._jump = None
            return
        if tau < 0.0:
            tau = 0.0
        if self._jump is None:
            frac = tau / self._interp_period_s
        else:  # along the line by the jump's speed profile
            frac, rate, accel = self._jump.at(tau)
            np.multiply(self._dy, rate, out=self._yd_stream)
            np.multiply(self._dy, accel, out=self._ydd_stream)
        np.multiply(self._dy, frac, out=self._y_stream)
        self._y_stream += self._y_from
        np.multiply(self._dpose, frac, out=self.pose_cmd)
        self.pose_cmd += self._pose_from

    def run(self, profile: Profile | ProfileRecipe, redesign: bool = False) -> int | None:
        """Follow a whole profile (it must start where the platform is commanded: neutral).
        ``redesign``: a robust law gets its bounds for this profile before it starts (what
        ``stewartctl sim`` does), else it keeps its design."""
        if self.state is not State.ENGAGED or self.busy:
            raise CommandRefused(self.state, "run needs ENGAGED and at rest")
        if isinstance(profile, Profile):  # (a ProfileRecipe is built and checked by the planner)
            start = profile.evaluate(np.array([0.0]))[0][0]
            if np.abs(start - self._current_pose_cmd()).max() > 1e-6:
                raise CommandRefused(self.state, "the profile must start at the commanded pose (neutral)")
        self._hold_here()
        ticket = self._segment(profile, State.ENGAGED, redesign=redesign)
        self._end_stream()
        self.supervisor.host_seen()
        return ticket

    @property
    def busy(self) -> bool:
        """Following a segment, or waiting for one to be planned."""
        return self._traj is not None or self._pending is not None

    @property
    def y_setpoint(self) -> np.ndarray:
        """The leg lengths the controller follows this cycle (the measured ones before the
        first setpoint). Read-only: a view the loop overwrites next cycle."""
        return self._y_sp if self._y_sp is not None else self.y_m

    @property
    def active_controller(self):
        """The law in charge this cycle: the configured one, a run's own, or the transfer law."""
        return self._active

    @property
    def parking(self) -> bool:
        """On its way to the settled pose: a park, or a fault's park."""
        return self.busy and (self.state is State.PARKING
                              or (self.state is State.FAULT and self._after is State.STANDBY))

    @property
    def trajectory(self) -> LegTrajectory | LiveMove | None:
        """The segment being followed (None when holding or while planning)."""
        return self._traj

    # -- the cycle ---------------------------------------------------------------------------

    def _cause_present(self, sample=None) -> bool:
        """An LVDT at a rail (the cause of a stop or estop fault) in ``sample`` (a reopen's
        first), or in a sample read now."""
        try:
            volts = (self.board.read() if sample is None else sample).volts
        except BoardIOError as err:
            raise CommandRefused(self.state, f"the board fails: {err}") from None
        return bool(self.supervisor.railed(volts).any())

    def _latch(self, fault: Fault) -> None:
        if self.state is State.ESTOP:
            return
        self._parked_in_fault = False
        if self.fault is None or fault.reaction > self.fault.reaction:
            self.fault = fault
        self.state = State.FAULT
        self._end_stream()
        if fault.reaction == Reaction.ESTOP:
            self.estop()
        elif fault.reaction == Reaction.STOP:
            self._traj = None
            self._cancel(f"fault {fault.code}")
        elif fault.reaction == Reaction.FADE:
            self._hold_here()
            self._fault_move(self.neutral, State.FAULT)
        elif fault.reaction == Reaction.PARK or fault.reaction == Reaction.HOLD:
            self._traj = None
            self._cancel(f"fault {fault.code}")
            self._hold_here()
            if fault.reaction == Reaction.PARK:
                self._fault_move(self.settled, State.STANDBY)

    def _fault_move(self, b, after):
        """A fault's fade or park from the commanded pose; one that cannot be made holds."""
        try:
            self._move_to(self._current_pose_cmd(), b, after)
        except (ValueError, CommandRefused) as err:
            self._traj = None  # cannot plan a way back: hold where we are
            self._pending = None
            self.plans_done.append((0, False, f"the fault's move cannot be planned: {err}", 0, 0.0, None))

    def _poll_plan(self) -> None:
        """A plan is pending with the planning process: take its answer if it has come, give
        it up after PLAN_TIMEOUT_S, plan it here if the process has died."""
        self._pending_cycles += 1
        try:
            result = self.planner.poll()
        except ValueError as err:  # the planning process died: plan the request here
            assert self._pending is not None  # cycle() polls only while a plan is pending
            ticket, after, profile, design_for = self._pending
            self._planner_lost(str(err))
            self.planner.submit(profile, design_for)
            r = self.planner.poll()
            assert r is not None  # now the inline planner: it has answered the submit
            result = type(r)(ticket, r.traj, r.design, r.error, r.info)
        if result is not None:
            self._take_plan(result)
        elif self._pending_cycles > self._plan_timeout_cycles:
            assert self._pending is not None  # cycle() polls only while a plan is pending
            ticket = self._pending[0]
            self._pending = None
            self._refused(ticket, f"planning took longer than {PLAN_TIMEOUT_S:g} s")
            self._end_segment()

    def cycle(self, lateness_s: float = 0.0, missed_streak: int = 0) -> CycleOutput:
        if self._pending is not None and not self.planner.inline:
            self._poll_plan()
        board = self.board
        try:
            sample_ad = board.read()
        except BoardTimeout as err:
            # a late sample (a real link's jitter, the pipeline filling at start): the cycle
            # repeats its last command, up to io.late_samples_allowed cycles in a row, and
            # for as long as the board has not sent a first sample while the loop is OFF
            if self._late < self._late_allowed or (self.state is _OFF and not self._sampled):
                return self._sample_late()
            return self._board_failed("read", err)
        except BoardIOError as err:
            return self._board_failed("read", err)
        self._late = 0
        self._sampled = True
        self.t_s = t_s = sample_ad.time_s
        v = sample_ad.volts
        channels = self.channels
        y = self.y_m  # the loop's buffers, rewritten in place each cycle
        pressures = self.pressures_pa
        channels.read_into(v, y, pressures)
        yd = self.estimator.update(y)
        self.y_dot[:] = yd
        fk = self._fk.solve_forward(y, self._fk_guess)
        fk_ok = fk.converged
        if fk_ok:
            self.pose_meas[:] = fk.pose
            self._fk_guess = fk.pose
        state = self.state
        fault_now = self.fault
        controlling = (state is _ENGAGED or state is _ENGAGING or state is _PARKING or (
            state is _FAULT and fault_now is not None and fault_now.reaction < _STOP))
        # setpoint of this cycle
        y_d = yd_d = ydd_d = None
        if controlling:
            traj = self._traj
            if traj is not None:
                n = len(traj)
                k = self._k
                if k >= n:
                    k = n - 1
                if traj.__class__ is LiveMove:
                    y_d, yd_d, ydd_d, pose_k = traj.at(k)
                    self.pose_cmd[:] = pose_k
                else:  # a LegTrajectory (mypy does not narrow on __class__ is)
                    y_d, yd_d, ydd_d = traj.y_d[k], traj.yd_d[k], traj.ydd_d[k]  # type: ignore[union-attr]
                    self.pose_cmd[:] = traj.pose[k]  # type: ignore[union-attr]
                self._k += 1
                if self._k >= n:
                    # (as above: the test picks the type, mypy does not see it)
                    self._hold_y = (traj.y_end if traj.__class__ is LiveMove else traj.y_d[-1]).copy()  # type: ignore[union-attr]
                    after = self._after
                    self._traj = None
                    self._end_segment()  # a run's own design ends with the run
                    if state is _ENGAGING and after is _ENGAGED:
                        self._up = True
                    if state is _FAULT:
                        # a fault's park (or fade) is done: stay latched; parked means null
                        self._parked_in_fault = after is _STANDBY or self._parked_in_fault
                    elif after is not None:
                        self.state = after
            elif self._interp_on and self._hold_y is self._y_stream:
                self._advance_stream(t_s)  # a host stream, interpolated to this cycle
                y_d = self._y_stream
                yd_d = self._yd_stream if self._interp_on else self._zero
                ydd_d = self._ydd_stream if self._interp_on else self._zero
            else:
                y_d = self._hold_y if self._hold_y is not None else y
                yd_d = ydd_d = self._zero
            if self._y_sp is None:
                self._y_sp = y.copy()
            self._y_sp = self.supervisor.limit_setpoint(y_d, self._y_sp)
        state = self.state
        moving = controlling and state is not _STANDBY
        if self._streak_excused is not None:
            missed_streak = self._excuse_streak(missed_streak)
        # the record's arrays are the loop's buffers, filled above: pose_meas is read only when
        # FK converged, pose_cmd only when moving
        m = self._measured
        m.t_s = t_s
        m.volts = v
        m.fk_ok = fk_ok
        m.fk_reason = fk.reason
        m.saturated = self._active.saturated
        m.missed_streak = missed_streak
        m.moving = moving
        m.watch_host = self.streaming and state is _ENGAGED and not self.busy
        m.y_cmd = self._y_sp if controlling else None
        fault = self.supervisor.check_cycle(m)
        if fault is not None:
            self._latch_unless_worse_held(fault)
            state = self.state
        # output
        null = state is _OFF or state is _STANDBY or state is _ESTOP or (
            state is _FAULT and (self._parked_in_fault or self.fault is None
                                 or self.fault.reaction >= _STOP))
        if controlling and not null:
            controller = self.controller
            if self.transfer_controller is not None and (state is not _ENGAGED or not self._up):
                # below neutral (engaging, parking, a fault's move, or held after a stop on
                # the way) the transfer law is in charge: the configured one has no design there
                controller = self.transfer_controller
            self._active = controller
            volts = controller.update(y, yd, self._y_sp, yd_d, ydd_d)
            if controller.nonfinite_cycles and not np.all(np.isfinite(volts)):
                self._raise_fault(make_fault("controller_nonfinite", t_s))
                volts = self._zero
        else:
            volts = self._zero
        if self.state is _OFF:
            self._good = self._good + 1 if fault is None else 0
            if self._good >= self._good_needed:
                self.state = _STANDBY
        out = self.volts
        out[:] = volts
        try:
            board.write(out, self.dump_open)
        except BoardIOError as err:
            self._board_failed("write", err)
            return CycleOutput(out, self.dump_open)
        self.cycles += 1
        return CycleOutput(out, self.dump_open)

    def _excuse_streak(self, missed_streak: int) -> int:
        """The missed streak less what a reset's wait for the board left behind (the first
        checked cycle after the reset takes it): later missed cycles count on from there, and
        once a cycle is on time again nothing is excused any more."""
        # the caller (cycle) calls this only when _streak_excused is not None
        excused: int = self._streak_excused  # type: ignore[assignment]
        if excused < 0:
            excused = self._streak_excused = missed_streak
        if excused == 0 or missed_streak < excused:
            self._streak_excused = None
            return missed_streak
        return missed_streak - excused

    def _latch_unless_worse_held(self, fault: Fault) -> None:
        """Latch ``fault`` unless the loop is in a fault at least as severe (or in ESTOP)."""
        if self.state is not _FAULT and self.state is not _ESTOP:
            self._latch(fault)
        elif self.fault is not None and fault.reaction > self.fault.reaction:
            self._latch(fault)

    def _raise_fault(self, fault: Fault) -> None:
        """A fault the loop itself finds (the supervisor's checks record theirs): recorded, and
        latched unless a worse one holds."""
        self.supervisor.record(fault)
        self._latch_unless_worse_held(fault)

    def _sample_late(self) -> CycleOutput:
        """No new sample this cycle, within the allowance: nothing is controlled with an old
        sample; the last command goes again (it keeps the board's watchdog fed and its
        pipeline going) and the cycle ends."""
        self._late += 1
        self.board_errors["late"] += 1
        try:
            self.board.write(self.volts, self.dump_open)
        except BoardIOError as err:
            self._board_failed("write", err)
        self.cycles += 1
        return CycleOutput(self.volts, self.dump_open)

    def _board_failed(self, op: str, err: BoardIOError) -> CycleOutput:
        """A board error or timeout (ros2_control's read/write error return): counted, the
        fault ``board_io`` latched (its reaction stops: valves at null), and the valves nulled
        now if the board still takes writes; what it does not take its own watchdog does.
        The cycle ends here: without a sample there is nothing to control with."""
        errors = self.board_errors
        errors[op] += 1
        if isinstance(err, BoardTimeout):
            errors["timeouts"] += 1
        errors["last"] = f"{op}: {err}"
        count = errors["read"] + errors["write"]
        if self.fault is None or self.fault.code != "board_io":
            self._raise_fault(make_fault("board_io", self.t_s + self.dt_s, op=op,
                                         error=str(err)[:200], count=count))
        self.volts[:] = 0.0
        if op == "read":
            try:
                self.board.write(self.volts, self.dump_open)
            except BoardIOError as werr:
                errors["write"] += 1
                errors["last"] = f"write: {werr}"
        self.cycles += 1
        return CycleOutput(self.volts, self.dump_open)

    @property
    def link_error_counts(self) -> np.ndarray | None:
        """The board link's error counts in telemetry's order (``LINK_ERROR_KINDS``), a buffer
        rewritten by each call; None for a board without a link (the SIL board)."""
        counts = getattr(self.board, "link_errors", None)
        if not counts:
            return None
        out = self._link_counts
        for k, kind in enumerate(LINK_ERROR_KINDS):
            out[k] = counts.get(kind, 0)
        return out

    @property
    def fault_mask(self) -> int:
        """The latched fault as a bit (its index in FAULT_CODES) for telemetry; 0 when none."""
        return 1 << _FAULT_BITS[self.fault.code] if self.fault is not None else 0

    def status(self) -> dict:
        return {"state": self.state.value, "time_s": self.t_s, "pose": self.pose_meas.tolist(),
                "pose_cmd": self.pose_cmd.tolist(), "leg_lengths_m": self.y_m.tolist(),
                # a pressure the rig does not measure is None (JSON has no NaN)
                "pressures_pa": [p if p == p else None for p in self.pressures_pa.tolist()], "valve_v": self.volts.tolist(),
                "dump_open": self.dump_open, "busy": self.busy, "streaming": self.streaming,
                "faults": [self.fault.as_dict()] if self.fault else [],
                "board_errors": dict(self.board_errors,
                                     link=dict(getattr(self.board, "link_errors", None) or {})),
                "fault_history": [f.as_dict() for f in self.supervisor.history[-20:]]}
