"""The Moog 6DOF2000E Ethernet protocol (Moog's interface definition CDS7237, as open-source
host software implements it), so that hosts written for that motion base drive stewartd:
the codec, the mappings of stewartd's states and faults onto the base's, the base's rules for
its command words, and the envelope that maps the base's DOF onto this rig's pose.

``docs/moog-mode.md`` documents it all, with what MCIS (the open-source host, the reference
this mode is checked against) does at each step and what this mode answers.

Wire (UDP, **big-endian**)::

    command (host -> base, 32 bytes)  u32 motion command word, 6 x f32 roll, pitch, heave,
                                      surge, yaw, lateral (rad, m), u32 spare
    reply (base -> host, 40 bytes)    u32 latched fault word, u32 discrete I/O word,
                                      u32 machine state word, 6 x f32 feedback (same order),
                                      u32 spare

Machine state word: bit 0x80 feedback type (set: the feedback words are DOF), bits 0x60 the
command mode (length 0x00, DOF 0x20, MDA 0x40), bits 0x0F the encoded state
(:class:`MoogState`).

Pure: nothing of the loop; stewartd's states, reactions and fault codes are the strings the
caller gives (``State`` values, ``Reaction`` names in lower case, ``FAULT_CODES`` keys).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from enum import Enum, IntEnum, IntFlag

from stewartd.errors import StewartdError
from stewartd.interfaces.host_protocol import FAULT_ORDER, Reason
from stewartd.schema import MCIS_HEAVE_NEUTRAL_M, MoogAxis, MoogEnvelope  # noqa: F401 - the API

COMMAND = struct.Struct(">I6fI")
REPLY = struct.Struct(">III6fI")
#: a datagram longer than this is refused before it is read
MAX_DATAGRAM_BYTES = 64
#: the six DOF in the base's order, as errors and the envelope name them
DOF_ORDER = ("roll", "pitch", "heave", "surge", "yaw", "lateral")
#: the base's sample rate (the host streams at it)
SAMPLE_RATE_HZ = 60


class Word(IntEnum):
    """Motion command words."""

    DISABLE = 220
    PARK = 210
    LOW_LIMIT_ENABLE = 200
    LOW_LIMIT_DISABLE = 190
    ENGAGE = 180
    START = 175
    LENGTH_MODE = 172
    DOF_MODE = 170
    RESET = 160
    INHIBIT = 150
    MDA_MODE = 140
    NEW_POSITION = 130


class MoogState(IntEnum):
    """Encoded machine states (bits 0x0F of the machine state word)."""

    POWER_UP = 0
    IDLE = 1
    STANDBY = 2
    ENGAGED = 3
    PARKING = 7
    FAULT1 = 8
    FAULT2 = 9
    FAULT3 = 10
    DISABLED = 11
    INHIBITED = 12


class CommandMode(IntEnum):
    """Command mode (bits 0x60 of the machine state word)."""

    LENGTH = 0x00
    DOF = 0x20
    MDA = 0x40


FEEDBACK_DOF = 0x80
MODE_MASK = 0x60
STATE_MASK = 0x0F


class FaultBit(IntFlag):
    """The latched fault word (asserted on 1)."""

    ESTOP = 0x8000
    SNUBBER = 0x4000
    ACTUATOR_RUNAWAY = 0x2000
    BATTERY = 0x1000
    LOW_IDLE_RATE = 0x0800
    MOTOR_THERMAL = 0x0400
    COMMAND_RANGE = 0x0200
    INVALID_FRAME = 0x0100
    WATCHDOG = 0x0080
    LIMIT_SWITCH = 0x0040
    DRIVE_BUS = 0x0020
    AMPLIFIER = 0x0010
    COMM = 0x0008
    HOMING = 0x0004
    ENVELOPE = 0x0002
    TORQUE_MONITOR = 0x0001


class IOBit(IntFlag):
    """The discrete I/O word (asserted on 1)."""

    ESTOP_SENSE = 0x80
    AMP_ENABLE_CMD = 0x40
    DRIVE_BUS_SENSE = 0x20
    LIMIT_SHUNT_CMD = 0x10
    LIMIT_SWITCH_SENSE = 0x08
    AMP_FAULT_SENSE = 0x04
    THERMAL_FAULT_SENSE = 0x02
    BASE_AT_HOME = 0x01


class MoogProtocolError(StewartdError, ValueError):
    """Raised by the decoders for a datagram they refuse (and by the envelope for a command
    outside its limits when it refuses rather than clamps): ``reason`` is a host protocol
    :class:`~stewartd.interfaces.host_protocol.Reason` (so one set of counters serves both
    modes), ``field`` the part at fault (``length``, ``heave``, ...)."""

    def __init__(self, reason: Reason, field: str, message: str):
        self.reason = reason
        self.field = field
        self.message = message
        super().__init__(f"{reason.name.lower()}: {field}: {message}")


# ---------------------------------------------------------------------------------------------
# Codec


@dataclass(frozen=True, slots=True)
class MoogCommand:
    """A host's command datagram: the word (any u32: the rules judge it) and the six DOF in
    the base's order and units (rad, m; z down)."""

    word: int
    roll: float = 0.0
    pitch: float = 0.0
    heave: float = 0.0
    surge: float = 0.0
    yaw: float = 0.0
    lateral: float = 0.0
    spare: int = 0

    @property
    def dof(self) -> tuple[float, float, float, float, float, float]:
        return (self.roll, self.pitch, self.heave, self.surge, self.yaw, self.lateral)


@dataclass(frozen=True, slots=True)
class MoogReply:
    """The base's reply datagram."""

    faults: int
    io: int
    machine_state: int
    roll: float = 0.0
    pitch: float = 0.0
    heave: float = 0.0
    surge: float = 0.0
    yaw: float = 0.0
    lateral: float = 0.0
    spare: int = 0

    @property
    def state(self) -> int:
        """The encoded state (a :class:`MoogState` value when the base is one)."""
        return self.machine_state & STATE_MASK

    @property
    def mode(self) -> int:
        return self.machine_state & MODE_MASK

    @property
    def dof(self) -> tuple[float, float, float, float, float, float]:
        return (self.roll, self.pitch, self.heave, self.surge, self.yaw, self.lateral)


def _check_size(data, size: int) -> None:
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise MoogProtocolError(Reason.OVERSIZED, "length",
                                f"{n} bytes, above the largest datagram ({MAX_DATAGRAM_BYTES})")
    if n != size:
        raise MoogProtocolError(Reason.MALFORMED_LENGTH, "length", f"{n} bytes, not {size}")


def _check_finite(values, allow_nan: bool = False) -> None:
    for name, v in zip(DOF_ORDER, values):
        if v - v != 0.0 and not (allow_nan and v != v):
            raise MoogProtocolError(Reason.NON_FINITE, name, f"{v!r} is not a finite number")


def decode_command(data: bytes | bytearray | memoryview) -> MoogCommand:
    """A host's 32-byte command; raises only :class:`MoogProtocolError` (oversized before
    anything is read, then the size, then each float finite)."""
    _check_size(data, COMMAND.size)
    word, roll, pitch, heave, surge, yaw, lateral, spare = COMMAND.unpack(data)
    _check_finite((roll, pitch, heave, surge, yaw, lateral))
    return MoogCommand(word, roll, pitch, heave, surge, yaw, lateral, spare)


def encode_command(cmd: MoogCommand) -> bytes:
    """A host's command datagram (what a host sends; for tests and the host model)."""
    _check_finite(cmd.dof)
    return COMMAND.pack(cmd.word, *cmd.dof, cmd.spare)


def encode_reply(reply: MoogReply) -> bytes:
    """The base's 40-byte reply (NaN feedback allowed: not known)."""
    _check_finite(reply.dof, allow_nan=True)
    return REPLY.pack(reply.faults, reply.io, reply.machine_state, *reply.dof, reply.spare)


def decode_reply(data: bytes | bytearray | memoryview) -> MoogReply:
    """The base's reply (what a host reads)."""
    _check_size(data, REPLY.size)
    return MoogReply(*REPLY.unpack(data))


def machine_state_word(state: MoogState, mode: CommandMode, dof_feedback: bool = True) -> int:
    """The machine state word: feedback type, command mode and encoded state."""
    return (FEEDBACK_DOF if dof_feedback else 0) | int(mode) | int(state)


# ---------------------------------------------------------------------------------------------
# States and faults

#: stewartd's states outside a fault
STATE_MAP: dict[str, MoogState] = {
    "OFF": MoogState.POWER_UP,  # valves at null, coming up: engage is not taken yet
    "STANDBY": MoogState.IDLE,  # settled, ready to engage (what a host waits for after park)
    "ENGAGING": MoogState.STANDBY,  # on its way up: a host waits for ENGAGED
    "ENGAGED": MoogState.ENGAGED,
    "PARKING": MoogState.PARKING,
    "ESTOP": MoogState.FAULT3,
}
#: FAULT by the latched fault's reaction: under control (recoverable by reset, the platform
#: held, faded to neutral or parked) fault 1; valves at null with supply kept fault 2; dumped
#: fault 3
FAULT_STATE_BY_REACTION: dict[str, MoogState] = {
    "hold": MoogState.FAULT1, "fade": MoogState.FAULT1, "park": MoogState.FAULT1,
    "stop": MoogState.FAULT2, "estop": MoogState.FAULT3,
}
REACTIONS = ("none", "hold", "fade", "park", "stop", "estop")

#: each stewartd fault code's bit in the latched fault word (several codes may share one)
FAULT_BITS: dict[str, FaultBit] = {
    "leg_near_cushion": FaultBit.SNUBBER,  # the cushions are the snubbers
    "angle_limit": FaultBit.ENVELOPE,
    "leg_speed": FaultBit.ACTUATOR_RUNAWAY,
    "chamber_pressure": FaultBit.TORQUE_MONITOR,  # an actuator's force, measured as pressure
    "supply_low": FaultBit.DRIVE_BUS,  # the hydraulic supply is the actuators' power bus
    "sensor_rail": FaultBit.HOMING,  # the actuator's position reference is lost
    "sensor_frozen": FaultBit.HOMING,
    "sensor_rate": FaultBit.HOMING,
    "fk_failed": FaultBit.HOMING,  # the measured pose is not known
    "saturated": FaultBit.TORQUE_MONITOR,  # the force asked for is beyond what the valves give
    "deadline_streak": FaultBit.WATCHDOG,  # the control computer missed its deadlines
    "divergence": FaultBit.ACTUATOR_RUNAWAY,  # a following error
    "host_timeout": FaultBit.COMM,
    "controller_nonfinite": FaultBit.WATCHDOG,  # the control computation failed
    "board_io": FaultBit.AMPLIFIER,  # the valve drivers' board is not reachable
}


def moog_state(state: str, reaction: str | None = None,
               session: MoogSession | None = None) -> MoogState:
    """The encoded state for stewartd's ``state`` (a ``State`` value), the latched fault's
    ``reaction`` (lower-case ``Reaction`` name; needed in FAULT) and the session (a DISABLE
    shows as DISABLED while its estop lasts, an INHIBIT as INHIBITED while settled).
    Raises ``ValueError`` for a state or reaction it does not know."""
    if state == "FAULT":
        if reaction not in FAULT_STATE_BY_REACTION:
            if reaction not in REACTIONS:
                raise ValueError(f"unknown reaction {reaction!r} (known: {', '.join(REACTIONS)})")
            return MoogState.FAULT2  # a fault without a known reaction: the valves' side
        return FAULT_STATE_BY_REACTION[reaction]
    try:
        out = STATE_MAP[state]
    except KeyError:
        raise ValueError(f"unknown state {state!r} (known: {', '.join(STATE_MAP)}, FAULT)") from None
    if session is not None:
        if session.disabled and state == "ESTOP":
            return MoogState.DISABLED
        if session.inhibited and state in ("OFF", "STANDBY"):
            return MoogState.INHIBITED
    return out


def fault_word(codes: Iterable[str], state: str = "") -> int:
    """The latched fault word of stewartd's latched fault ``codes``; the ESTOP bit when
    ``state`` is ESTOP. Raises ``ValueError`` for a code without a bit."""
    word = FaultBit.ESTOP if state == "ESTOP" else 0
    for code in codes:
        try:
            word |= FAULT_BITS[code]
        except KeyError:
            raise ValueError(f"fault code {code!r} has no Moog fault bit") from None
    return int(word)


def discrete_io(state: str, reaction: str | None = None) -> int:
    """The discrete I/O word: estop sensed in ESTOP, amplifiers enabled while the platform is
    under control (engaging, engaged, parking, a fault that holds, fades or parks), the base
    at home while settled (OFF, STANDBY). The other bits are not reported (0)."""
    word = 0
    if state == "ESTOP":
        word |= IOBit.ESTOP_SENSE
    if state in ("ENGAGING", "ENGAGED", "PARKING") or (
            state == "FAULT" and reaction in ("hold", "fade", "park")):
        word |= IOBit.AMP_ENABLE_CMD
    if state in ("OFF", "STANDBY"):
        word |= IOBit.BASE_AT_HOME
    return int(word)


# ---------------------------------------------------------------------------------------------
# The command words' rules


@dataclass(frozen=True, slots=True)
class MoogSession:
    """What the Moog endpoint remembers of one host beside stewartd's state: the command mode
    (the base starts in length mode: a host selects DOF mode before it streams poses), and
    whether the host inhibited or disabled the base."""

    mode: CommandMode = CommandMode.LENGTH
    inhibited: bool = False
    disabled: bool = False

    def observe(self, state: str) -> MoogSession:
        """Forget what stewartd's state has left behind: a disable once out of ESTOP (an
        operator's reset), an inhibit once no longer settled."""
        disabled = self.disabled and state == "ESTOP"
        inhibited = self.inhibited and state in ("OFF", "STANDBY")
        if disabled == self.disabled and inhibited == self.inhibited:
            return self
        return replace(self, disabled=disabled, inhibited=inhibited)


class Action(str, Enum):
    """What the endpoint does with a command word. The first five are the dispatcher's
    commands of those names; NONE dispatches nothing (the word has nothing to do in this
    state, or changes only the session); REFUSED dispatches nothing and is counted."""

    ENGAGE = "engage"
    PARK = "park"
    RESET = "reset"
    ESTOP = "estop"
    SETPOINT = "setpoint"
    NONE = "none"
    REFUSED = "refused"


@dataclass(frozen=True, slots=True)
class Decision:
    action: Action
    reason: str | None  #: a code of :data:`REASONS`
    session: MoogSession  #: the session after the word


#: why a word did nothing, or was refused (``docs/moog-mode.md`` has the table)
REASONS: dict[str, str] = {
    "already_engaging": "the base is engaging already",
    "already_engaged": "the base is engaged already",
    "already_parking": "the base is parking already",
    "already_parked": "the base is settled already",
    "fault_reaction": "a fault is latched: its reaction moves the platform; reset to recover",
    "nothing_to_reset": "no fault is latched",
    "not_engaged": "positions are followed only while engaged",
    "mode_set": "the command mode is changed",
    "already_in_mode": "the base is in this command mode already",
    "inhibit_cleared": "the inhibit is cleared",
    "inhibit_set": "the base is inhibited: engage is refused until a reset",
    "already_inhibited": "the base is inhibited already",
    "already_disabled": "the base is disabled already",
    "wrong_state": "the base's state does not take this word",
    "inhibited": "the base is inhibited: reset first",
    "wrong_mode": "new positions are followed only in DOF mode (length and MDA modes are not served)",
    "not_supported": "stewartd does not serve this word",
    "unknown_word": "not a motion command word",
}
#: a refusal's reason for the endpoint's counters (``HostCounters.refused``)
REFUSAL_COUNTER: dict[str, Reason] = {
    "wrong_state": Reason.WRONG_STATE, "inhibited": Reason.WRONG_STATE,
    "wrong_mode": Reason.NOT_SUPPORTED, "not_supported": Reason.NOT_SUPPORTED,
    "unknown_word": Reason.UNKNOWN_KIND,
}

_S = MoogState
_FAULTED = (_S.FAULT1, _S.FAULT2, _S.FAULT3, _S.DISABLED)
_AT_REST = (_S.POWER_UP, _S.IDLE, _S.INHIBITED, *_FAULTED)  # a mode change is taken here


def _table(default, **by_state) -> dict[MoogState, tuple[Action, str | None]]:
    table = dict.fromkeys(MoogState, default)
    for name, outcome in by_state.items():
        for state in (_FAULTED if name == "FAULTED" else (MoogState[name],)):
            table[state] = outcome
    return table


_ENGAGE_RULE = _table((Action.REFUSED, "wrong_state"), IDLE=(Action.ENGAGE, None),
                      STANDBY=(Action.NONE, "already_engaging"),
                      ENGAGED=(Action.NONE, "already_engaged"),
                      INHIBITED=(Action.REFUSED, "inhibited"))
#: word -> the base's state -> (action, reason); the mode words and NEW_POSITION in ENGAGED
#: also depend on the session's mode (see :func:`decide`)
RULES: dict[Word, dict[MoogState, tuple[Action, str | None]]] = {
    Word.START: _ENGAGE_RULE,
    Word.ENGAGE: _ENGAGE_RULE,
    Word.PARK: _table((Action.NONE, "already_parked"), ENGAGED=(Action.PARK, None),
                      STANDBY=(Action.PARK, None), PARKING=(Action.NONE, "already_parking"),
                      FAULTED=(Action.NONE, "fault_reaction")),
    Word.RESET: _table((Action.NONE, "nothing_to_reset"), FAULTED=(Action.RESET, None),
                       INHIBITED=(Action.NONE, "inhibit_cleared")),
    Word.NEW_POSITION: _table((Action.NONE, "not_engaged"), ENGAGED=(Action.SETPOINT, None)),
    Word.DOF_MODE: _table((Action.REFUSED, "wrong_state"),
                          **{s.name: (Action.NONE, "mode_set") for s in _AT_REST
                             if s not in _FAULTED}, FAULTED=(Action.NONE, "mode_set")),
    Word.INHIBIT: _table((Action.REFUSED, "wrong_state"), IDLE=(Action.NONE, "inhibit_set"),
                         POWER_UP=(Action.NONE, "inhibit_set"),
                         INHIBITED=(Action.NONE, "already_inhibited")),
    Word.DISABLE: _table((Action.ESTOP, None), DISABLED=(Action.NONE, "already_disabled")),
    Word.MDA_MODE: _table((Action.REFUSED, "not_supported")),
    Word.LOW_LIMIT_ENABLE: _table((Action.REFUSED, "not_supported")),
    Word.LOW_LIMIT_DISABLE: _table((Action.REFUSED, "not_supported")),
}
RULES[Word.LENGTH_MODE] = RULES[Word.DOF_MODE]
_MODE_WORDS = {Word.DOF_MODE: CommandMode.DOF, Word.LENGTH_MODE: CommandMode.LENGTH}


def decide(word: int, state: MoogState, session: MoogSession) -> Decision:
    """What the endpoint does with command ``word`` when the base is in ``state`` (the
    :func:`moog_state` of stewartd's) and the session is ``session``. The rules are the real
    base's: engage only from idle, park while engaged or engaging, reset in a fault, new
    positions only when engaged in DOF mode, a mode change only at rest, disable always."""
    try:
        word = Word(word)
    except ValueError:
        return Decision(Action.REFUSED, "unknown_word", session)
    action, reason = RULES[word][state]
    if word in _MODE_WORDS and action is Action.NONE:
        target = _MODE_WORDS[word]
        if session.mode is target:
            return Decision(Action.NONE, "already_in_mode", session)
        return Decision(Action.NONE, "mode_set", replace(session, mode=target))
    if word in _MODE_WORDS and session.mode is _MODE_WORDS[word]:
        return Decision(Action.NONE, "already_in_mode", session)
    if action is Action.SETPOINT and session.mode is not CommandMode.DOF:
        return Decision(Action.REFUSED, "wrong_mode", session)
    if reason == "inhibit_set":
        session = replace(session, inhibited=True)
    elif reason == "inhibit_cleared":
        session = replace(session, inhibited=False)
    elif word is Word.DISABLE and action is Action.ESTOP:
        session = replace(session, disabled=True)
    elif action is Action.RESET:
        session = replace(session, disabled=False, inhibited=False)
    return Decision(action, reason, session)


# ---------------------------------------------------------------------------------------------
# The envelope



def _stewartd_angles(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """stewartd's (roll, pitch, yaw) for the base's Euler angles (z down, R = Rz Ry Rx).

    The same rotation in stewartd's frame (x forward, y left, z up) is ``T R T`` with
    ``T = diag(1, -1, -1)``; stewartd's angles are those of ``Rx Ry Rz`` of it."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                              math.cos(psi), math.sin(psi))
    r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    r12, r22 = cf * st * sp - sf * cp, cf * ct
    # S = T R T: S00 = r00, S01 = -r01, S02 = -r02, S12 = r12, S22 = r22
    beta = math.asin(max(-1.0, min(1.0, -r02)))
    alpha = math.atan2(-r12, r22)
    gamma = math.atan2(r01, r00)
    return alpha, beta, gamma


def _moog_angles(alpha: float, beta: float, gamma: float) -> tuple[float, float, float]:
    """The inverse of :func:`_stewartd_angles`."""
    ca, sa, cb, sb, cg, sg = (math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta),
                              math.cos(gamma), math.sin(gamma))
    # S = Rx Ry Rz (stewartd/rig/geometry.py), R = T S T: R00 = S00, R10 = -S10, R20 = -S20,
    # R21 = S21, R22 = S22
    s00, s10 = cb * cg, ca * sg + sa * sb * cg
    s20, s21, s22 = sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb
    theta = math.asin(max(-1.0, min(1.0, s20)))
    phi = math.atan2(s21, s22)
    psi = math.atan2(-s10, s00)
    return phi, theta, psi


def to_pose(dof: Sequence[float], envelope: MoogEnvelope) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """stewartd's pose ``[surge_m, sway_m, heave_m, roll_rad, pitch_rad, yaw_rad]`` (relative
    to neutral; x forward, y left, z up; ``R = Rx Ry Rz``) for the base's ``dof`` (its order:
    roll, pitch, heave, surge, yaw, lateral; z down, Euler ``Rz Ry Rx``), and the axes that
    were clamped to their limits. With ``limits = "refuse"``, an axis beyond its limits raises
    :class:`MoogProtocolError` (``out_of_workspace``) naming it. The values must be finite
    (:func:`decode_command` made sure)."""
    axes = envelope.axes
    clamped = []
    d = []
    for name, axis, v in zip(DOF_ORDER, axes, dof):
        if v < axis.low or v > axis.high:
            if envelope.limits == "refuse":
                raise MoogProtocolError(Reason.OUT_OF_WORKSPACE, name, f"{v:g} is outside the "
                                        f"envelope [{axis.low:g}, {axis.high:g}]")
            clamped.append(name)
            v = axis.low if v < axis.low else axis.high
        d.append(axis.scale * (v - axis.neutral))
    roll, pitch, heave, surge, yaw, lateral = d
    a, b, g = _stewartd_angles(roll, pitch, yaw)
    e = envelope
    pose = (surge + e.surge.offset, -lateral + e.lateral.offset, -heave + e.heave.offset,
            a + e.roll.offset, b + e.pitch.offset, g + e.yaw.offset)
    return pose, tuple(clamped)


def to_dof(pose: Sequence[float], envelope: MoogEnvelope) -> tuple[float, ...]:
    """The base's DOF (its order, frame and units) for stewartd's ``pose``: the feedback of a
    reply; the inverse of :func:`to_pose` inside the limits. Not clamped (the feedback says
    where the platform is); NaN stays NaN (not known)."""
    e = envelope
    surge, sway, heave, a, b, g = pose
    if any(v != v for v in pose):
        return (math.nan,) * 6
    phi, theta, psi = _moog_angles(a - e.roll.offset, b - e.pitch.offset, g - e.yaw.offset)
    d = (phi, theta, -(heave - e.heave.offset), surge - e.surge.offset, psi,
         -(sway - e.lateral.offset))
    return tuple(v / axis.scale + axis.neutral for v, axis in zip(d, e.axes))


def unmapped_faults(codes: Iterable[str] = FAULT_ORDER) -> list[str]:
    """Fault codes without a Moog bit (none, unless the supervisor gained one)."""
    return [c for c in codes if c not in FAULT_BITS]
