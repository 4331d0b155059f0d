"""stewartd's UDP host protocol, versions 1 and 2: packet codecs, authentication, validation,
sequencing, counters.

``docs/host-protocol.md`` is the protocol for a host author; this module is its one
implementation (the tables below are the ones that document quotes, and a test holds the
document's size budget to :func:`budget_table`).

Every packet is one UDP datagram, little-endian, ``struct`` layouts without padding::

    header (20 bytes)  magic b"STWD" | version u8 | kind u8 | reserved u16 (0) |
                       sequence u32 (wraps) | timestamp u64 (ns, the sender's clock)
    body               by kind (below)
    checksum (4 bytes) CRC-32 (zlib.crc32, the IEEE 802.3 polynomial) of every byte before it
                       (version 1: unauthenticated, taken only with ``[host] require_key =
                       false`` on a loopback bind)
    tag (16 bytes)     version 2, in place of the checksum: HMAC-SHA256 of every byte before
                       it with the host key (``[host] key_file``), its first 16 bytes

| kind | code | body | datagram |
|---|---|---|---|
| ``pose`` | 1 | surge_m, sway_m, heave_m, roll_rad, pitch_rad, yaw_rad (6 x f32) | 48 |
| ``length`` | 2 | leg1_m ... leg6_m (6 x f32) | 48 |
| ``cueing`` | 3 | fx, fy, fz (m/s^2), p, q, r (rad/s) (6 x f32), vehicle body axes | 48 |
| ``engage``, ``park``, ``reset``, ``estop``, ``stop`` | 4-8 | none | 24 |
| ``status`` | 9 | none (asks for a reply, commands nothing) | 24 |
| ``reply`` | 129 | daemon -> host: :data:`REPLY_BODY` | 96 |

(the datagram sizes are version 1's; version 2's are 12 bytes longer: :data:`SIZES_V2`)

:func:`decode` takes a host's datagram and returns a :class:`Packet`, or raises
:class:`HostProtocolError` (and nothing else) with a :class:`Reason` and the field at fault;
a datagram above :data:`MAX_DATAGRAM_BYTES` is refused before any of it is read.
:class:`SequenceTracker` classifies arriving sequence numbers, :class:`LatenessMonitor` flags
packets that spent too long on the way, :class:`HostCounters` counts everything an endpoint
drops. Pure: no sockets, no clock, nothing of the loop; states and faults are the strings the
caller gives (the loop's ``State`` values, the supervisor's ``FAULT_CODES`` keys).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

from stewartd.errors import StewartdError

PROTOCOL_VERSION = 1  #: the unauthenticated version (CRC-32)
AUTH_VERSION = 2  #: the authenticated version (HMAC-SHA256 tag)
VERSIONS = (PROTOCOL_VERSION, AUTH_VERSION)
#: bytes of the HMAC-SHA256 tag a version 2 datagram ends with (128 bits)
TAG_BYTES = 16
#: the shortest host key accepted (bytes): 128 bits
MIN_KEY_BYTES = 16
MAGIC = b"STWD"
#: magic, version, kind, reserved (0), sequence, timestamp (ns)
HEADER = struct.Struct("<4sBBHIQ")
CHECKSUM = struct.Struct("<I")
SIX = struct.Struct("<6f")
#: answered sequence, answered kind, status, reason, flags, echoed host timestamp (ns), state,
#: most severe fault (index, 255 none), reserved (0), fault bits, measured pose (6 x f32),
#: measured leg lengths (6 x f32)
REPLY_BODY = struct.Struct("<IBBBBQBBHI6f6f")
#: the largest datagram read at all: anything longer is refused before parsing
MAX_DATAGRAM_BYTES = 128
SEQUENCE_MODULUS = 1 << 32
NO_FAULT = 255
#: reply flag: the answered sequence (and kind, echoed timestamp) are those of a packet whose
#: header could be trusted (clear: the refused datagram's header was not readable)
FLAG_ANSWERED = 0x01

_F32_MAX = 3.4028234663852886e38


class Kind(IntEnum):
    """Packet kinds (the header's ``kind`` byte)."""

    POSE = 1
    LENGTH = 2
    CUEING = 3
    ENGAGE = 4
    PARK = 5
    RESET = 6
    ESTOP = 7
    STOP = 8
    STATUS = 9
    REPLY = 129


#: the six values of each streaming kind, as errors name them (``pose.heave_m``)
FIELDS: dict[Kind, tuple[str, ...]] = {
    Kind.POSE: ("surge_m", "sway_m", "heave_m", "roll_rad", "pitch_rad", "yaw_rad"),
    Kind.LENGTH: ("leg1_m", "leg2_m", "leg3_m", "leg4_m", "leg5_m", "leg6_m"),
    Kind.CUEING: ("fx_m_s2", "fy_m_s2", "fz_m_s2", "p_rad_s", "q_rad_s", "r_rad_s"),
}
STATE_KINDS = (Kind.ENGAGE, Kind.PARK, Kind.RESET, Kind.ESTOP, Kind.STOP, Kind.STATUS)
#: the datagram size of each kind
SIZES: dict[Kind, int] = {
    **{k: HEADER.size + SIX.size + CHECKSUM.size for k in FIELDS},
    **{k: HEADER.size + CHECKSUM.size for k in STATE_KINDS},
    Kind.REPLY: HEADER.size + REPLY_BODY.size + CHECKSUM.size,
}
#: the datagram size of each kind in version 2 (the tag in place of the checksum)
SIZES_V2: dict[Kind, int] = {k: n - CHECKSUM.size + TAG_BYTES for k, n in SIZES.items()}
_SIZES = {PROTOCOL_VERSION: SIZES, AUTH_VERSION: SIZES_V2}


class Reason(IntEnum):
    """Why a packet was refused (the reply's ``reason`` byte; 0 with status accepted)."""

    NONE = 0
    OVERSIZED = 1  #: longer than MAX_DATAGRAM_BYTES: not read
    MALFORMED_LENGTH = 2  #: truncated, or not the size its kind has
    BAD_MAGIC = 3  #: not b"STWD": not this protocol
    WRONG_VERSION = 4  #: a protocol version this daemon does not speak
    BAD_CHECKSUM = 5  #: CRC-32 mismatch
    UNKNOWN_KIND = 6  #: a kind byte not in the table (or a reply sent to the daemon)
    RESERVED_NONZERO = 7  #: the reserved header field is not 0
    NON_FINITE = 8  #: NaN or infinity in a value
    DUPLICATE = 9  #: the newest sequence number again
    REORDERED = 10  #: older than the newest sequence number
    LATE = 11  #: spent longer on the way than the configured bound
    NOT_PERMITTED = 12  #: this host may not move the platform
    OUT_OF_WORKSPACE = 13  #: the supervisor refused the pose or lengths
    WRONG_STATE = 14  #: the daemon's state does not take this command
    RATE_LIMITED = 15  #: more commands than the endpoint takes in the time
    NOT_SUPPORTED = 16  #: a mode this daemon does not (yet) serve
    REFUSED = 17  #: refused by the daemon for another reason (its message is in the log)
    INTERNAL_ERROR = 18  #: the daemon failed (its log has it)
    UNAUTHENTICATED = 19  #: no valid tag (version 1 where a key is required, a wrong key): dropped unanswered
    NOT_OWNER = 20  #: another host holds the stream (the reply says so; nothing moved)
    AHEAD = 21  #: a timestamp far ahead of the host's others: refused, the baseline kept


class Status(IntEnum):
    """The reply's ``status`` byte: what became of the answered packet."""

    ACCEPTED = 0
    REFUSED = 1


#: the daemon's state codes (the reply's ``state`` byte): the loop's ``State`` in its order
STATES: tuple[str, ...] = ("OFF", "STANDBY", "ENGAGING", "ENGAGED", "PARKING", "FAULT", "ESTOP")
STATE_CODES = {s: i for i, s in enumerate(STATES)}
#: the fault bit field's order: bit i is FAULT_ORDER[i]. Fixed for version 1: the supervisor's
#: FAULT_CODES in their order (a test holds them equal); a new fault takes the next bit.
FAULT_ORDER: tuple[str, ...] = (
    "leg_near_cushion", "angle_limit", "leg_speed", "chamber_pressure", "supply_low",
    "sensor_rail", "sensor_frozen", "sensor_rate", "fk_failed", "saturated", "deadline_streak",
    "divergence", "host_timeout", "controller_nonfinite", "board_io",
)
FAULT_INDEX = {code: i for i, code in enumerate(FAULT_ORDER)}


class HostProtocolError(StewartdError, ValueError):
    """Raised by :func:`decode` (and :func:`decode_reply`) for a datagram it refuses, and by the
    encoders for values that cannot go on the wire. ``reason`` is a :class:`Reason`, ``field``
    the part at fault (``length``, ``magic``, ``version``, ``checksum``, ``kind``,
    ``reserved``, ``pose.heave_m``, ...); ``sequence``, ``kind`` and ``timestamp_ns`` are the
    packet's when its header could be trusted (its checksum held), else ``None``: a reply
    can answer that sequence number."""

    def __init__(self, reason: Reason, field: str, message: str, *, sequence: int | None = None,
                 kind: int | None = None, timestamp_ns: int | None = None):
        self.reason = reason
        self.field = field
        self.message = message
        self.sequence = sequence
        self.kind = kind
        self.timestamp_ns = timestamp_ns
        super().__init__(f"{reason.name.lower()}: {field}: {message}")


@dataclass(frozen=True, slots=True)
class Packet:
    """A host's packet, decoded. ``values`` holds the six values of a pose, length or cueing
    packet (as float32 went on the wire, widened), ``()`` for the others."""

    kind: Kind
    sequence: int
    timestamp_ns: int
    values: tuple[float, ...] = ()


@dataclass(frozen=True, slots=True)
class Reply:
    """The daemon's reply. ``answered_sequence`` is ``None`` when the refused datagram's header
    could not be trusted. ``pose`` (m, rad, the pose mode's order) and ``leg_lengths_m`` may
    hold NaN: not known (forward kinematics has not converged)."""

    sequence: int
    timestamp_ns: int
    answered_sequence: int | None
    answered_kind: int
    status: Status
    reason: Reason
    host_timestamp_ns: int
    state: str
    faults: tuple[str, ...] = ()
    most_severe: str | None = None
    pose: tuple[float, ...] = (math.nan,) * 6
    leg_lengths_m: tuple[float, ...] = (math.nan,) * 6


# ---------------------------------------------------------------------------------------------
# Encoding


def _six(values: Sequence[float], kind: Kind, allow_nan: bool = False) -> tuple[float, ...]:
    names = FIELDS.get(kind) or ("0", "1", "2", "3", "4", "5")
    if len(values) != 6:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, kind.name.lower(),
                                f"six values, got {len(values)}")
    out = []
    for name, v in zip(names, values):
        v = float(v)
        if not math.isfinite(v) and not (allow_nan and v != v):
            raise HostProtocolError(Reason.NON_FINITE, f"{kind.name.lower()}.{name}",
                                    f"{v!r} is not a finite number")
        if abs(v) > _F32_MAX:
            raise HostProtocolError(Reason.NON_FINITE, f"{kind.name.lower()}.{name}",
                                    f"{v!r} is beyond float32's range")
        out.append(v)
    return tuple(out)


def tag(key: bytes, data) -> bytes:
    """The version 2 tag of ``data``: the first :data:`TAG_BYTES` of HMAC-SHA256 with ``key``."""
    return hmac.digest(key, data, hashlib.sha256)[:TAG_BYTES]


def _frame(kind: int, sequence: int, timestamp_ns: int, body: bytes,
           key: bytes | None = None) -> bytes:
    if not 0 <= sequence < SEQUENCE_MODULUS:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, "sequence", f"{sequence} is not a u32")
    if not 0 <= timestamp_ns < 1 << 64:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, "timestamp", f"{timestamp_ns} is not a u64")
    if key is None:
        head = HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, 0, sequence, timestamp_ns) + body
        return head + CHECKSUM.pack(zlib.crc32(head))
    head = HEADER.pack(MAGIC, AUTH_VERSION, kind, 0, sequence, timestamp_ns) + body
    return head + tag(key, head)


def encode(kind: Kind, sequence: int, timestamp_ns: int, values: Sequence[float] = (),
           key: bytes | None = None) -> bytes:
    """A host's datagram: ``values`` are the six values of a pose, length or cueing packet
    (finite, within float32's range; the error names the field), none for the others. With
    ``key`` (the host key's bytes) a version 2 datagram with its tag, else version 1."""
    kind = Kind(kind)
    if kind is Kind.REPLY:
        raise HostProtocolError(Reason.UNKNOWN_KIND, "kind", "a reply is made by encode_reply")
    if kind in FIELDS:
        body = SIX.pack(*_six(values, kind))
    elif values:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, kind.name.lower(),
                                f"{kind.name.lower()} carries no values")
    else:
        body = b""
    return _frame(kind, sequence, timestamp_ns, body, key)


def fault_bits(codes: Iterable[str]) -> int:
    """The bit field of latched fault ``codes`` (bit i: ``FAULT_ORDER[i]``)."""
    bits = 0
    for code in codes:
        try:
            bits |= 1 << FAULT_INDEX[code]
        except KeyError:
            raise HostProtocolError(Reason.REFUSED, "faults",
                                    f"unknown fault code {code!r}") from None
    return bits


def fault_codes(bits: int) -> tuple[str, ...]:
    """The codes of a bit field, in table order; a bit past the table (a newer daemon's
    fault) reads as ``fault_<bit>``."""
    return tuple(FAULT_ORDER[i] if i < len(FAULT_ORDER) else f"fault_{i}"
                 for i in range(32) if bits >> i & 1)


def encode_reply(reply: Reply, key: bytes | None = None) -> bytes:
    """The daemon's reply datagram (NaN allowed in the measured pose and lengths); with
    ``key``, version 2 (tagged: the host can tell the daemon's replies from anyone's)."""
    state = STATE_CODES.get(reply.state)
    if state is None:
        raise HostProtocolError(Reason.REFUSED, "state", f"unknown state {reply.state!r} "
                                f"(known: {', '.join(STATES)})")
    if reply.most_severe is None:
        severe = NO_FAULT
    elif reply.most_severe in FAULT_INDEX:
        severe = FAULT_INDEX[reply.most_severe]
    else:
        raise HostProtocolError(Reason.REFUSED, "most_severe",
                                f"unknown fault code {reply.most_severe!r}")
    answered = reply.answered_sequence
    flags = FLAG_ANSWERED if answered is not None else 0
    body = REPLY_BODY.pack(
        answered or 0, reply.answered_kind, int(reply.status), int(reply.reason), flags,
        reply.host_timestamp_ns, state, severe, 0, fault_bits(reply.faults),
        *_six(reply.pose, Kind.POSE, allow_nan=True),
        *_six(reply.leg_lengths_m, Kind.LENGTH, allow_nan=True))
    return _frame(Kind.REPLY, reply.sequence, reply.timestamp_ns, body, key)


# ---------------------------------------------------------------------------------------------
# Decoding


def _header(data, kinds: frozenset[int], key: bytes | None,
            require_key: bool) -> tuple[int, int, int, int]:
    """Checks common to both directions, in the documented order; (kind, sequence, timestamp,
    version). ``kinds``: the kinds this direction takes; ``key``: the host key (version 2
    datagrams are verified with it); ``require_key``: a version 1 datagram is refused."""
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise HostProtocolError(Reason.OVERSIZED, "length",
                                f"{n} bytes, above the largest datagram ({MAX_DATAGRAM_BYTES})")
    if n < HEADER.size + CHECKSUM.size:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, "length", f"{n} bytes, shorter than "
                                f"a header and checksum ({HEADER.size + CHECKSUM.size})")
    magic, version, kind, reserved, sequence, stamp = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise HostProtocolError(Reason.BAD_MAGIC, "magic", f"{bytes(magic)!r}, not {MAGIC!r}")
    if version not in VERSIONS:
        raise HostProtocolError(Reason.WRONG_VERSION, "version",
                                f"{version}, this daemon speaks {PROTOCOL_VERSION} and {AUTH_VERSION}")
    if version == PROTOCOL_VERSION:
        if require_key:
            raise HostProtocolError(Reason.UNAUTHENTICATED, "version", "an unauthenticated "
                                    "version 1 datagram; this end takes version 2, tagged with "
                                    "the host key")
        (crc,) = CHECKSUM.unpack_from(data, n - CHECKSUM.size)
        actual = zlib.crc32(memoryview(data)[: n - CHECKSUM.size])
        if crc != actual:
            raise HostProtocolError(Reason.BAD_CHECKSUM, "checksum",
                                    f"0x{crc:08x} in the datagram, 0x{actual:08x} computed")
    else:
        if key is None:
            raise HostProtocolError(Reason.UNAUTHENTICATED, "version", "a version 2 (tagged) "
                                    "datagram, but this end has no host key ([host] key_file)")
        if n < HEADER.size + TAG_BYTES:
            raise HostProtocolError(Reason.MALFORMED_LENGTH, "length", f"{n} bytes, shorter "
                                    f"than a header and tag ({HEADER.size + TAG_BYTES})")
        body = memoryview(data)[: n - TAG_BYTES]
        if not hmac.compare_digest(tag(key, body), bytes(memoryview(data)[n - TAG_BYTES:])):
            raise HostProtocolError(Reason.UNAUTHENTICATED, "tag",
                                    "the tag does not match this datagram with the host key")
    where = dict(sequence=sequence, kind=kind, timestamp_ns=stamp)
    if kind not in kinds:
        known = ", ".join(f"{k} {Kind(k).name.lower()}" for k in sorted(kinds))
        what = "a reply sent to the daemon" if kind == Kind.REPLY else (
            f"a {Kind(kind).name.lower()} packet, not a reply" if kind in _KINDS else str(kind))
        raise HostProtocolError(Reason.UNKNOWN_KIND, "kind", f"{what} (this end takes: {known})",
                                **where)
    sizes = _SIZES[version]
    if n != sizes[kind]:
        raise HostProtocolError(Reason.MALFORMED_LENGTH, "length", f"{n} bytes; a version "
                                f"{version} {Kind(kind).name.lower()} packet has {sizes[kind]}",
                                **where)
    if reserved:
        raise HostProtocolError(Reason.RESERVED_NONZERO, "reserved", f"{reserved}, not 0", **where)
    return kind, sequence, stamp, version


_KINDS = frozenset(int(k) for k in Kind)
_HOST_KINDS = _KINDS - {int(Kind.REPLY)}
_REPLY_KINDS = frozenset((int(Kind.REPLY),))


def decode(data: bytes | bytearray | memoryview, key: bytes | None = None,
           require_key: bool = False) -> Packet:
    """A host's datagram as a :class:`Packet`; raises only :class:`HostProtocolError`.

    Checked in this order, the first failure reported: size (oversized before anything is
    read, then truncated), magic, version, checksum (version 1; refused ``unauthenticated``
    when ``require_key``) or tag (version 2, with ``key``), kind (a reply is not a host's
    packet), size for the kind, reserved field, values finite."""
    kind, sequence, stamp, _ = _header(data, _HOST_KINDS, key, require_key)
    kind = Kind(kind)
    if kind not in FIELDS:
        return Packet(kind, sequence, stamp)
    values = SIX.unpack_from(data, HEADER.size)
    for name, v in zip(FIELDS[kind], values):
        if v - v != 0.0:  # NaN or infinity (float32 has no other non-finite values)
            raise HostProtocolError(Reason.NON_FINITE, f"{kind.name.lower()}.{name}",
                                    f"{v!r} is not a finite number", sequence=sequence,
                                    kind=kind, timestamp_ns=stamp)
    return Packet(kind, sequence, stamp, values)


def decode_reply(data: bytes | bytearray | memoryview, key: bytes | None = None) -> Reply:
    """The daemon's reply datagram (what a host reads); raises only :class:`HostProtocolError`.
    With ``key`` only a tagged (version 2) reply is taken: a host that authenticates its
    packets believes only replies the key made."""
    _, sequence, stamp, _ = _header(data, _REPLY_KINDS, key, key is not None)
    (answered, answered_kind, status, reason, flags, host_stamp, state, severe, reserved,
     bits, *rest) = REPLY_BODY.unpack_from(data, HEADER.size)
    try:
        status, reason = Status(status), Reason(reason)
    except ValueError:
        raise HostProtocolError(Reason.REFUSED, "status", f"status {status}, reason {reason}: "
                                "not in the tables") from None
    if state >= len(STATES):
        raise HostProtocolError(Reason.REFUSED, "state", f"state code {state} is not in the table")
    if severe != NO_FAULT and severe >= len(FAULT_ORDER):
        raise HostProtocolError(Reason.REFUSED, "most_severe", f"fault index {severe} is not in "
                                "the table")
    if reserved:
        raise HostProtocolError(Reason.RESERVED_NONZERO, "reply.reserved", f"{reserved}, not 0")
    for name, v in zip(FIELDS[Kind.POSE] + FIELDS[Kind.LENGTH], rest):
        if v != v:
            continue
        if v - v != 0.0:
            raise HostProtocolError(Reason.NON_FINITE, f"reply.{name}", f"{v!r}: infinite")
    return Reply(sequence, stamp, answered if flags & FLAG_ANSWERED else None, answered_kind,
                 status, reason, host_stamp, STATES[state], fault_codes(bits),
                 None if severe == NO_FAULT else FAULT_ORDER[severe], tuple(rest[:6]),
                 tuple(rest[6:]))


# ---------------------------------------------------------------------------------------------
# The existing command models


def to_command(packet: Packet, interpolate: bool = False):
    """The command a packet stands for, as ``(name, model)`` for the daemon's dispatcher
    (:data:`stewartd.interfaces.messages.COMMANDS`), or ``None`` for a packet that commands
    nothing the dispatcher takes: ``status`` (a reply only). A pose becomes a ``setpoint``,
    whose pose is in degrees at the edge: the angles are converted here; six lengths a
    ``setpoint_lengths``; a cueing packet a ``cue`` (the daemon's washout). ``interpolate``
    goes to the two setpoints (a host at its own rate).

    Finite values the command models refuse (a leg length at or below 0 or above 100 m, a
    specific force above 1000 m/s^2, an angle too large for the edge) raise
    :class:`HostProtocolError` ``out_of_workspace`` naming the field: a refusal, never an
    internal error."""
    from pydantic import ValidationError

    from stewartd.interfaces import messages

    kind = packet.kind
    try:
        if kind is Kind.POSE:
            s, w, h, r, p, y = packet.values
            return "setpoint", messages.Setpoint(
                pose=(s, w, h, math.degrees(r), math.degrees(p), math.degrees(y)),
                interpolate=interpolate)
        if kind is Kind.LENGTH:
            return "setpoint_lengths", messages.SetpointLengths(lengths_m=tuple(packet.values),
                                                                 interpolate=interpolate)
        if kind is Kind.CUEING:
            fx, fy, fz, p, q, r = packet.values
            return "cue", messages.Cue(specific_force_m_s2=(fx, fy, fz),
                                       angular_rate_rad_s=(p, q, r))
    except ValidationError as err:
        raise _out_of_range(packet, err) from None
    name = _STATE_COMMANDS.get(kind)
    if name is None:
        return None
    return name, messages.COMMANDS[name]()


def _out_of_range(packet: Packet, err) -> HostProtocolError:
    """The first value a command model refused, as a refusal naming the packet's field."""
    first = err.errors(include_url=False)[0]
    loc = first.get("loc", ())
    index = next((i for i in loc if isinstance(i, int)), None)
    names = FIELDS[packet.kind]
    if packet.kind is Kind.CUEING and loc and loc[0] == "angular_rate_rad_s" and index is not None:
        index += 3
    name = names[index] if index is not None and index < len(names) else "values"
    value = packet.values[index] if index is not None and index < len(packet.values) else None
    return HostProtocolError(Reason.OUT_OF_WORKSPACE, f"{packet.kind.name.lower()}.{name}",
                             f"{value!r}: {first.get('msg', 'out of range')}",
                             sequence=packet.sequence, kind=packet.kind,
                             timestamp_ns=packet.timestamp_ns)


_STATE_COMMANDS = {Kind.ENGAGE: "engage", Kind.PARK: "park", Kind.RESET: "reset",
                   Kind.ESTOP: "estop", Kind.STOP: "stop"}


# ---------------------------------------------------------------------------------------------
# Sequencing and lateness


class Arrival(IntEnum):
    """How an arriving sequence number stands to the newest one seen."""

    NEW = 0  #: the next one
    GAP = 1  #: ahead by more than one: ``lost`` packets are missing (or still on the way)
    DUPLICATE = 2  #: the newest again
    REORDERED = 3  #: older than the newest (an older duplicate is one too)
    RESTART = 4  #: the host started a new count (see :class:`SequenceTracker`)


ACCEPTED_ARRIVALS = frozenset((Arrival.NEW, Arrival.GAP, Arrival.RESTART))
#: a run of packets behind the newest that begins below this is a new count's start (a
#: restarted host begins at 0), however near the old count it is
RESTART_FROM = 16


class SequenceTracker:
    """Classifies each arriving sequence number against the newest accepted one, modulo 2^32
    (serial-number arithmetic: ``d = (seq - newest) mod 2^32``; ``0 < d < 2^31`` is ahead).

    - the first, and any after :meth:`reset`: NEW;
    - ``d == 0``: DUPLICATE; ``d == 1``: NEW; ``1 < d <= max_gap``: GAP with ``d - 1`` lost;
    - ahead by more than ``max_gap``: RESTART (a host that restarted with another count; no
      loss counted);
    - behind (``d >= 2^31``): REORDERED, unless ``restart_confirm`` packets in a row, each the
      one after the other, the first of them more than ``reorder_window`` behind or below
      :data:`RESTART_FROM` (a restarted host begins at 0), say the host restarted its count:
      the last of them is a RESTART, the ones before it were dropped as REORDERED. One stray
      old packet can never move the newest back.

    ``classify`` returns the :class:`Arrival` and sets ``lost`` (for a GAP); the counts of
    each kind are attributes. Integers only, nothing allocated per packet."""

    __slots__ = ("max_gap", "reorder_window", "restart_confirm", "newest", "lost", "new",
                 "gaps", "lost_total", "duplicates", "reordered", "restarts", "_candidate",
                 "_run")

    def __init__(self, *, max_gap: int = 1 << 16, reorder_window: int = 1024,
                 restart_confirm: int = 3):
        if not (1 <= max_gap < 1 << 31 and 1 <= reorder_window < 1 << 31 and restart_confirm >= 1):
            raise ValueError("max_gap and reorder_window are in [1, 2^31), restart_confirm >= 1")
        self.max_gap = max_gap
        self.reorder_window = reorder_window
        self.restart_confirm = restart_confirm
        self.newest: int | None = None
        self.lost = 0
        self.new = self.gaps = self.lost_total = self.duplicates = self.reordered = 0
        self.restarts = 0
        self._candidate = -1
        self._run = 0

    def reset(self) -> None:
        """Forget the newest (the link timed out: whatever comes next starts a count). The
        counts are kept."""
        self.newest = None
        self._run = 0

    def classify(self, seq: int) -> Arrival:
        self.lost = 0
        newest = self.newest
        if newest is None:
            self.newest = seq
            self._run = 0
            self.new += 1
            return Arrival.NEW
        d = (seq - newest) & 0xFFFFFFFF
        if d == 0:
            self.duplicates += 1
            return Arrival.DUPLICATE
        if d < 1 << 31:
            self.newest = seq
            self._run = 0
            if d == 1:
                self.new += 1
                return Arrival.NEW
            if d <= self.max_gap:
                self.lost = d - 1
                self.lost_total += d - 1
                self.gaps += 1
                return Arrival.GAP
            self.restarts += 1
            return Arrival.RESTART
        behind = SEQUENCE_MODULUS - d
        if self._run and seq == (self._candidate + 1) & 0xFFFFFFFF:
            self._run += 1  # the next of a run behind
            self._candidate = seq
        elif behind > self.reorder_window or seq < RESTART_FROM:
            self._run = 1  # a run may begin far behind, or at a new count's start
            self._candidate = seq
        else:
            self._run = 0
        if self._run:
            if self._run >= self.restart_confirm:
                self.newest = seq
                self._run = 0
                self.restarts += 1
                return Arrival.RESTART
        self.reordered += 1
        return Arrival.REORDERED


class Timing(IntEnum):
    """How an arriving packet's timestamp stands to the host's others
    (:meth:`LatenessMonitor.classify`)."""

    ON_TIME = 0
    LATE = 1  #: longer on the way than the bound: refused
    AHEAD = 2  #: stamped far ahead of the host's clock as seen so far: refused
    REBASED = 3  #: the host's clock jumped (restart): taken, the baseline re-taken


class LatenessMonitor:
    """Flags packets that spent longer on the way than ``max_delay_s``, without a shared
    clock: the one-way delay is known up to a constant (``offset = arrival - host timestamp``),
    so the packet's excess over the smallest offset seen is its delay beyond the fastest
    trip. The minimum is allowed to rise by ``drift`` (s/s: the two clocks' rate difference,
    100 ppm by default) so that a drifting host clock is not taken for a growing delay.

    A packet stamped far ahead (its offset more than ``max_delay_s`` below the minimum: it
    would have arrived before it was sent) is refused ``AHEAD`` and does *not* move the
    minimum, so one stray or hostile timestamp cannot lock the host out. A host whose clock
    really jumped (a restarted host, a stepped clock) is recognised by ``confirm`` refused
    packets in a row whose offsets agree with each other within ``max_delay_s``: the last of
    them is ``REBASED`` (taken) and the minimum re-taken from them. :meth:`reset` (the host
    forgotten) starts afresh.

    ``classify(host_ns, arrival_ns)`` returns the :class:`Timing`; ``late()`` is True for a
    refused packet (late or ahead; the first packet never is)."""

    __slots__ = ("max_delay_ns", "drift", "confirm", "_min_offset", "_last_arrival",
                 "excess_ns", "_run", "_run_low", "_run_high", "rebased")

    def __init__(self, max_delay_s: float, drift: float = 1e-4, confirm: int = 3):
        if not (max_delay_s > 0 and 0 <= drift < 0.01 and confirm >= 2):
            raise ValueError("max_delay_s > 0, 0 <= drift < 0.01, confirm >= 2")
        self.max_delay_ns = int(max_delay_s * 1e9)
        self.drift = drift
        self.confirm = confirm
        self._min_offset: int | None = None
        self._last_arrival = 0
        self.excess_ns = 0  #: the last packet's delay beyond the fastest trip
        self._run = 0  # refused packets in a row that agree with each other
        self._run_low = self._run_high = 0
        self.rebased = 0  #: how often the baseline was re-taken

    def reset(self) -> None:
        self._min_offset = None
        self._run = 0

    def classify(self, host_ns: int, arrival_ns: int) -> Timing:
        offset = arrival_ns - host_ns
        low = self._min_offset
        if low is None:
            self._min_offset = offset
            self._last_arrival = arrival_ns
            self.excess_ns = 0
            self._run = 0
            return Timing.ON_TIME
        low += int(self.drift * max(arrival_ns - self._last_arrival, 0))
        self._last_arrival = arrival_ns
        bound = self.max_delay_ns
        excess = offset - low
        if -bound <= excess <= bound:
            self._min_offset = min(low, offset)
            self.excess_ns = max(excess, 0)
            self._run = 0
            return Timing.ON_TIME
        self._min_offset = low  # refused: the baseline stays where it was
        self.excess_ns = excess
        if self._run and max(self._run_high, offset) - min(self._run_low, offset) <= bound:
            self._run += 1
            self._run_low = min(self._run_low, offset)
            self._run_high = max(self._run_high, offset)
        else:
            self._run, self._run_low, self._run_high = 1, offset, offset
        if self._run >= self.confirm:
            self._min_offset = self._run_low
            self.excess_ns = offset - self._run_low
            self._run = 0
            self.rebased += 1
            return Timing.REBASED
        return Timing.LATE if excess > 0 else Timing.AHEAD

    def late(self, host_ns: int, arrival_ns: int) -> bool:
        return self.classify(host_ns, arrival_ns) in (Timing.LATE, Timing.AHEAD)


# ---------------------------------------------------------------------------------------------
# Counters


def _per_reason() -> list[int]:
    return [0] * len(Reason)


@dataclass
class HostCounters:
    """What a host endpoint has received and what it dropped, for ``stats`` and the
    conformance test. ``malformed`` and ``refused`` are indexed by :class:`Reason`."""

    received: int = 0  #: datagrams read (from anyone)
    foreign: int = 0  #: from outside the allowlist (past the kernel's filter): not answered
    accepted: int = 0  #: handed to the dispatcher, or answered (status) and taken
    duplicate: int = 0
    reordered: int = 0
    late: int = 0
    gaps: int = 0  #: arrivals after a gap
    lost: int = 0  #: sequence numbers the gaps skipped
    restarts: int = 0  #: new counts the host started
    ahead: int = 0  #: stamped far ahead of the host's clock: refused, the baseline kept
    rebased: int = 0  #: a host's clock seen to jump (restart): its lateness baseline re-taken
    not_permitted: int = 0  #: from a socket whose owner may not move the platform (loopback)
    unverified: int = 0  #: dropped while the owner look-up of the poll was spent on another
    evicted: int = 0  #: hosts' state dropped for a newer host (``max_hosts``)
    forgotten: int = 0  #: hosts' state freed after their silence (``forget_after_s``)
    stale: int = 0  #: queued while the daemon started: dropped unread
    replies: int = 0
    malformed: list[int] = field(default_factory=_per_reason)  #: by reason, refused by decode
    refused: list[int] = field(default_factory=_per_reason)  #: by reason, refused afterwards

    def count_malformed(self, reason: Reason) -> None:
        self.malformed[reason] += 1

    def count_refused(self, reason: Reason) -> None:
        self.refused[reason] += 1

    def count_arrival(self, arrival: Arrival, lost: int = 0) -> bool:
        """Count one classified arrival; True when the packet goes on (NEW, GAP, RESTART)."""
        if arrival is Arrival.DUPLICATE:
            self.duplicate += 1
        elif arrival is Arrival.REORDERED:
            self.reordered += 1
        elif arrival is Arrival.GAP:
            self.gaps += 1
            self.lost += lost
        elif arrival is Arrival.RESTART:
            self.restarts += 1
        return arrival in ACCEPTED_ARRIVALS

    def as_dict(self) -> dict:
        out: dict[str, int | dict[str, int]] = {
            k: v for k, v in self.__dict__.items() if isinstance(v, int)}
        out["malformed"] = {r.name.lower(): self.malformed[r] for r in Reason if self.malformed[r]}
        out["refused"] = {r.name.lower(): self.refused[r] for r in Reason if self.refused[r]}
        return out


# ---------------------------------------------------------------------------------------------
# Size budget

#: bytes a datagram costs beyond its payload: UDP 8, IPv4 20 (no options)
UDP_IP_BYTES = 28
#: Ethernet II on the wire: preamble and SFD 8, header 14, FCS 4, inter-frame gap 12; a frame's
#: payload (the IP packet) is padded to 46 bytes
ETHERNET_BYTES = 38
ETHERNET_MIN_PAYLOAD = 46
BUDGET_RATES_HZ = (30, 60, 100, 500)


def wire_bytes(payload: int) -> int:
    """Bytes one UDP datagram of ``payload`` bytes occupies on an Ethernet link (IPv4, no
    options, no VLAN tag)."""
    return max(payload + UDP_IP_BYTES, ETHERNET_MIN_PAYLOAD) + ETHERNET_BYTES


def budget_table(sizes: dict[str, int] | None = None, rates=BUDGET_RATES_HZ) -> str:
    """The document's size budget: per packet, its datagram, IP and wire bytes and the bit
    rate on the wire at each rate (kbit/s, 1000 bits)."""
    sizes = sizes or {"pose / length / cueing": SIZES[Kind.POSE],
                      "state command, status": SIZES[Kind.ENGAGE],
                      "reply": SIZES[Kind.REPLY]}
    head = ("| packet | UDP payload | IP packet | on the wire | "
            + " | ".join(f"{r} Hz" for r in rates) + " |")
    rule = "|---|---:|---:|---:|" + "---:|" * len(rates)
    rows = [head, rule]
    for name, n in sizes.items():
        w = wire_bytes(n)
        rows.append(f"| {name} | {n} | {n + UDP_IP_BYTES} | {w} | "
                    + " | ".join(f"{w * 8 * r / 1000:.1f} kbit/s" for r in rates) + " |")
    return "\n".join(rows)
