"""The command protocol of stewartd: framing, requests, replies, the daemon's socket server and
the client that ``stewartctl`` uses.

Wire format
-----------
Every message is one frame: a 4-byte big-endian unsigned length, then that many bytes of
msgpack holding a map. A client sends requests and reads replies on an ``AF_UNIX``
``SOCK_STREAM`` socket::

    request   {"id": 7, "cmd": "move", "args": {"pose": [0, 0, 0.05, 1.0, 0, 0], "duration_s": 2.0}}
    reply     {"id": 7, "ok": True, "result": {...}}
    refusal   {"id": 7, "ok": False, "error": {"code": "bad_args", "message": "...",
                                               "field": "args.duration_s"}}

``id`` is the client's (an integer >= 0, echoed in the reply); ``args`` may be left out for a
command without arguments. A refusal of something that had no usable id (a frame that could not
be decoded, an envelope without an integer id, a connection over the client limit) carries
``"id": None``. A message the daemon sends on its own (telemetry of a subscription) is a map
without an ``"id"`` key, so a client tells it from a reply by that alone.

A pose is ``[surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg]``: metres and degrees at
the edge, as operators give them (STYLE.md, Naming); the daemon converts once.

Error codes: ``bad_frame``, ``frame_too_large``, ``slow_client``, ``idle_timeout`` (the
connection is then closed), ``bad_request`` (the envelope, or a request larger than its
command takes), ``unknown_command``, ``bad_args``, ``permission_denied``, ``too_many_clients``,
``internal_error`` (never with internal text: the daemon's log has it, under the incident
number the message gives), and whatever a handler refuses with (:class:`CommandRefused`).

Bounded parsing
---------------
Nothing a client sends is trusted before it is bounded. The length prefix is checked first
(64 KiB from a peer permitted to move the platform, 4 KiB from the others: they have nothing
bigger to send); then :func:`check_structure` walks the payload's bytes (iteratively, looking at
no more than ``Limits.max_items`` values whatever the frame's size) and refuses depth over 4,
a map or array of more than 16 entries, more than 64 values, keys that are not strings, and
extension types, before msgpack builds a single object; msgpack's own length limits stand
behind it; then the command's own size (``Command.max_bytes``: 1 KiB for most, the scenario
text of a ``run`` and the piece of an ``upload`` 49 KiB) and its model. An error message shows
a field's value only as a short description (:func:`_short`: a scalar cut to 60 characters, a
container by its size), so that formatting cannot recurse and echoes no more than the field.

The server in the control loop
------------------------------
The daemon's 1 kHz loop calls :meth:`CommandServer.poll` once per cycle in its slack. Nothing in
it blocks: the sockets are non-blocking, readiness comes from a zero-timeout ``select``, and the
work of one poll is bounded:

- accepting: at most ``_ACCEPTS_PER_POLL`` connections;
- reading: one ``recv`` of at most ``io_chunk_bytes`` per client, at most 256 KiB in all
  (starting with a different client each poll), and none for a client that
  already holds a full frame's worth of undispatched bytes (so a client that floods requests
  is held back by the kernel's socket buffer, not by our memory);
- dispatching: at most ``max_requests_per_poll`` requests in all, taken round-robin over the
  clients (a flooder cannot starve the others; each client's requests keep their order), and
  none once ``budget_s`` is used (``time.perf_counter``). Frames are decoded only when they
  are dispatched, so the undispatched ones cost nothing per poll. Dispatching overruns the
  budget by at most the cost of one request, which ``max_frame_bytes`` bounds (plus the
  handler's own);
- writing: one ``send`` of at most ``io_chunk_bytes`` per client. A client whose unsent
  output would exceed ``max_outbuf_bytes`` is dropped: one that never reads cannot grow memory.

Reading and writing are bounded by bytes rather than by the clock (a few tens of microseconds
for 16 clients). A connection the server closes (after a bad frame) and one whose peer shut
down its sending side get their remaining replies first, for at most ``_LINGER_S``.

A client's mistake never propagates out of :meth:`~CommandServer.poll`: a bad frame is refused
and that connection closed, a bad request is refused, a handler's exception becomes an
``internal_error`` reply; :meth:`CommandServer._serve` is the request boundary, where any
exception at all ends as such a reply (and the connection closed) and the daemon goes on. The
server is not thread-safe: call it from the loop's thread only.

Connections
-----------
At most ``max_clients`` connections are served (16), of which the last quarter (at most 4)
only for peers permitted to move the platform, and at most ``max_clients_per_uid`` (8) for one
uid. A connection with no request for ``idle_timeout_s`` (and no subscription or answer
pending) is closed (``idle_timeout``), and one whose frame does not arrive whole within
``frame_timeout_s`` of its first byte (``slow_client``). A connection over these limits is not
refused at once: it goes to the *safety lane*, where one ``stop`` or ``estop`` is served (in the
poll that accepts it, outside the request budget: its frame usually comes with the connect) and
anything else is refused with ``too_many_clients``; it is closed after its one reply, or after
``lane_timeout_s`` (an id-less ``too_many_clients`` says so, after the reply), and the lane
holds at most ``max_lane_clients``, the oldest making room for
a new one. So no number of idle, slow or flooding clients can keep a ``stop`` or ``estop`` from
any user of the socket from being served.

Permission
----------
Anyone who can open the socket (its mode and group, 0660 by default) may ask for status, faults
and telemetry, and may always ``stop`` and ``estop``: a safety command is never refused for
permission. A command that moves the platform (its model's ``moves`` is true) is refused with
``permission_denied`` unless the peer is root, the daemon's own uid, in ``permitted_uids``, or
has a group in ``permitted_gids``. The peer's uid, gid and pid come from ``SO_PEERCRED`` at
accept, its supplementary groups from ``SO_PEERGROUPS`` (Linux >= 4.13; without it, only the
primary gid counts).
"""

from __future__ import annotations

import errno
import grp
import math
import os
import select
import selectors
import socket
import stat
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from stewartd.errors import StewartdError

__all__ = [
    "COMMANDS", "BadFrame", "CommandRefused", "CommandServer", "Connection", "DaemonDisconnected",
    "Deferred", "Encoded",
    "DaemonNotRunning", "DaemonPermissionDenied", "DaemonRefused", "DaemonTimeout", "FrameDecoder",
    "FrameTooLarge", "Peer", "PollStats", "ProtocolError", "RequestError", "ServerClosedError",
    "ServerSetupError", "SocketInUse", "call", "encode_frame", "error_reply", "ok_reply",
    "parse_request",
]

# ---------------------------------------------------------------------------------------------
# Errors


class ProtocolError(StewartdError, ValueError):
    """Base of the errors in a message's framing or content."""


class FrameTooLarge(ProtocolError):
    """Raised by :class:`FrameDecoder` as soon as a length prefix announces more than the limit
    (before the payload arrives), and by :func:`encode_frame` for a payload the prefix cannot
    carry. ``length_bytes`` and ``limit_bytes`` say by how much."""

    def __init__(self, length_bytes: int, limit_bytes: int, frames: list | None = None):
        self.length_bytes = length_bytes
        self.limit_bytes = limit_bytes
        self.frames = list(frames or [])
        super().__init__(f"frame of {length_bytes} bytes exceeds the limit of {limit_bytes} bytes")


class BadFrame(ProtocolError):
    """Raised for a payload that is not valid msgpack, or whose value is not a map.

    ``frames`` holds the frames that :meth:`FrameDecoder.feed` decoded before the bad one."""

    def __init__(self, message: str, frames: list | None = None):
        self.frames = list(frames or [])
        super().__init__(message)


class RequestError(ProtocolError):
    """Raised by :func:`parse_request` for a request that is refused before any handler sees it.

    ``code`` is ``bad_request`` (the envelope), ``unknown_command`` or ``bad_args``; ``field`` is
    the dotted path of the offending value (``cmd``, ``args.duration_s``, ``args.pose.2``), or
    ``None`` when the request as a whole is wrong; ``request_id`` is the request's id when it had
    a usable one (so that the refusal can still be matched to it), else ``None``."""

    def __init__(self, code: str, message: str, field: str | None = None,
                 request_id: int | None = None):
        self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id
        super().__init__(f"{code}: {field}: {message}" if field else f"{code}: {message}")


class CommandRefused(StewartdError, RuntimeError):
    """Raised by a command handler to refuse a request (wrong state, unknown scenario, a latched
    fault); the server turns it into an error reply with this ``code``, ``message`` and
    ``field``."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{code}: {message}")


class ServerSetupError(StewartdError, ValueError):
    """Raised by :class:`CommandServer` for arguments it cannot work with: a socket path too long
    for ``AF_UNIX``, an unknown group, a limit that is not positive."""


class SocketInUse(StewartdError, FileExistsError):
    """Raised by :class:`CommandServer` when its path exists and is not a socket (nothing is
    removed), or when another process is listening on the socket there."""


class ServerClosedError(StewartdError, RuntimeError):
    """Raised by :meth:`CommandServer.poll` and :meth:`CommandServer.push` after
    :meth:`CommandServer.close`."""


class DaemonNotRunning(StewartdError, ConnectionError):
    """Raised by the client when there is no socket at the path, or nothing listens on it."""


class DaemonRefused(StewartdError, RuntimeError):
    """Raised by the client for an error reply; carries the reply's ``code``, ``message`` and
    ``field``."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{code}: {field}: {message}" if field else f"{code}: {message}")


class DaemonPermissionDenied(StewartdError, PermissionError):
    """Raised by the client when the socket may not be opened (its mode and group), or when the
    daemon refuses a command with ``permission_denied``. Carries ``code`` (always
    ``permission_denied``), ``message`` and ``field`` like :class:`DaemonRefused`."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(message)


class DaemonTimeout(StewartdError, TimeoutError):
    """Raised by the client when the daemon does not answer within the timeout."""


class DaemonDisconnected(StewartdError, ConnectionError):
    """Raised by the client when the daemon closes the connection, or sends a frame that cannot
    be decoded."""


# ---------------------------------------------------------------------------------------------
# Framing

_PREFIX = struct.Struct(">I")
_MAX_PREFIX = 0xFFFFFFFF


def _to_msgpack(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy scalars and arrays (``tolist()``) go as plain numbers and
    lists, so that a handler can return what the loop computed."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"cannot encode a {type(obj).__name__} in a frame")


def encode_frame(obj: Mapping) -> bytes:
    """One frame: the 4-byte big-endian length of the msgpack payload, then the payload.

    Raises :class:`BadFrame` when ``obj`` is not a map, :class:`FrameTooLarge` when the payload
    is longer than the prefix can say, ``TypeError`` for a value msgpack cannot carry."""
    if not isinstance(obj, Mapping):
        raise BadFrame(f"a frame carries a map, not a {type(obj).__name__}")
    payload = msgpack.packb(dict(obj), use_bin_type=True, default=_to_msgpack)
    if len(payload) > _MAX_PREFIX:
        raise FrameTooLarge(len(payload), _MAX_PREFIX)
    return _PREFIX.pack(len(payload)) + payload


class FrameDecoder:
    """Incremental decoder of a byte stream into frames (maps).

    :meth:`feed` takes whatever arrived and returns the complete frames; :meth:`append` and
    :meth:`next_frame` do the same one frame at a time, so that a caller can decode only as
    many frames as it will handle. A length prefix above ``max_frame_bytes`` raises
    :class:`FrameTooLarge` as soon as the 4 bytes are in; a payload that is not msgpack, or not
    a map, raises :class:`BadFrame`. With ``limits`` (the daemon's side: untrusted input) a
    payload is first walked by :func:`check_structure` and refused before msgpack builds
    anything; msgpack's own length limits back that up. After an error the stream is out of
    step and the decoder raises the same error again on every call.

    The decoder keeps the error's kind and words, not the exception: a stored exception holds
    its traceback, whose frames hold the decoder, a reference cycle that only the garbage
    collector frees (and the daemon's loop runs with the collector frozen).
    """

    def __init__(self, max_frame_bytes: int, limits: "Limits | None" = None):
        if max_frame_bytes <= 0:
            raise ValueError(f"max_frame_bytes must be positive, got {max_frame_bytes}")
        self.max_frame_bytes = max_frame_bytes
        self.limits = limits
        self._buf = bytearray()
        self._error: tuple | None = None  # (exception class, args)
        self.last_length = 0  #: payload bytes of the frame :meth:`next_frame` returned last
        if limits is not None:
            self._unpack_limits = dict(max_str_len=max_frame_bytes, max_bin_len=max_frame_bytes,
                                       max_array_len=limits.max_length,
                                       max_map_len=limits.max_length, max_ext_len=0)
        else:
            self._unpack_limits = {}

    @property
    def buffered(self) -> int:
        """Bytes held that are not yet decoded."""
        return len(self._buf)

    def append(self, data: bytes) -> None:
        """Buffer bytes from the stream without decoding them (none after an error)."""
        if self._error is None:
            self._buf += data

    def _fail(self, cls, *args):
        self._error = (cls, args)
        self._buf = bytearray()  # nothing after a bad frame is ever decoded
        return cls(*args)

    def next_frame(self) -> dict | None:
        """The next complete frame, or ``None`` when no complete frame is buffered."""
        if self._error is not None:
            cls, args = self._error
            raise cls(*args)
        buf = self._buf
        if len(buf) < 4:
            return None
        (length,) = _PREFIX.unpack_from(buf, 0)
        if length > self.max_frame_bytes:
            raise self._fail(FrameTooLarge, length, self.max_frame_bytes)
        end = 4 + length
        if len(buf) < end:
            return None
        payload = bytes(buf[4:end])
        del buf[:end]
        if self.limits is not None:
            problem = check_structure(payload, self.limits)
            if problem is not None:
                raise self._fail(BadFrame, f"payload of {length} bytes refused: {problem}")
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, **self._unpack_limits)
        except Exception as exc:  # msgpack raises several types for bad input; all mean the same
            message = f"payload of {length} bytes is not valid msgpack ({type(exc).__name__})"
            del exc
            raise self._fail(BadFrame, message) from None
        if not isinstance(obj, dict):
            raise self._fail(BadFrame, f"payload is a msgpack {type(obj).__name__}, not a map")
        self.last_length = length
        return obj

    def feed(self, data: bytes) -> list[dict]:
        """Buffer ``data`` and return every frame now complete, in order. On an error, the frames
        decoded before the bad one are in the exception's ``frames``."""
        self.append(data)
        frames: list[dict] = []
        while True:
            try:
                obj = self.next_frame()
            except (BadFrame, FrameTooLarge) as err:
                err.frames = frames
                raise
            if obj is None:
                return frames
            frames.append(obj)


# ---------------------------------------------------------------------------------------------
# Bounded decoding


@dataclass(frozen=True)
class Limits:
    """What a frame may hold, checked on its bytes before msgpack builds a single object
    (:func:`check_structure`): the walk stops at the first excess, so its cost is bounded by
    ``max_items`` whatever the frame's size.

    The defaults fit every request (the deepest is ``{"args": {"pose": [...]}}``, depth 3; the
    widest a six-element pose) with room to spare; ``max_frame_bytes`` is the length prefix's
    limit and bounds every string and byte string."""

    max_frame_bytes: int = 4096
    max_depth: int = 4
    max_items: int = 64  #: scalars and containers, map keys included
    max_length: int = 16  #: entries of one map, elements of one array


_SCALAR_WIDTH = {0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4,
                 0xcf: 8, 0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8}
_STR8, _STR16, _STR32 = 0xd9, 0xda, 0xdb
_BIN8, _BIN16, _BIN32 = 0xc4, 0xc5, 0xc6
_ARRAY16, _ARRAY32, _MAP16, _MAP32 = 0xdc, 0xdd, 0xde, 0xdf
_EXT = frozenset((0xc7, 0xc8, 0xc9, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8))


def check_structure(payload: bytes, limits: Limits) -> str | None:
    """Walk the msgpack ``payload`` without decoding it; return None when it is one value
    within ``limits`` (a map at the top, string keys, no extension types, nothing after it),
    else what is wrong with it, in words (never an echo of the content).

    Iterative, with an explicit stack: no input can make it recurse, and it looks at most
    ``limits.max_items`` values."""
    n = len(payload)
    if n == 0:
        return "the payload is empty"
    pos = 0
    items = 0
    # stack of [values left in the container, is_map, next value is a key]
    stack: list[list] = []
    top = True
    while True:
        if stack:
            frame = stack[-1]
            if frame[0] == 0:
                stack.pop()
                continue
            frame[0] -= 1
            want_key = frame[1] and frame[2]
            if frame[1]:
                frame[2] = not frame[2]
        elif not top:
            break
        else:
            want_key = False
        if pos >= n:
            return f"the payload ends inside a value (at byte {pos})"
        items += 1
        if items > limits.max_items:
            return f"more than {limits.max_items} values"
        b = payload[pos]
        pos += 1
        length = -1  # for a container
        is_map = False
        is_str = False
        skip = 0
        if b <= 0x7f or b >= 0xe0:
            pass
        elif b <= 0x8f:
            length, is_map = b & 0x0f, True
        elif b <= 0x9f:
            length = b & 0x0f
        elif b <= 0xbf:
            skip, is_str = b & 0x1f, True
        elif b in _SCALAR_WIDTH:
            skip = _SCALAR_WIDTH[b]
        elif b in (_STR8, _STR16, _STR32, _BIN8, _BIN16, _BIN32):
            width = 1 << ((b - _STR8) if b >= _STR8 else (b - _BIN8))
            if pos + width > n:
                return f"the payload ends inside a length (at byte {pos})"
            skip = int.from_bytes(payload[pos:pos + width], "big")
            pos += width
            is_str = b >= _STR8
        elif b in (_ARRAY16, _ARRAY32, _MAP16, _MAP32):
            width = 2 if b in (_ARRAY16, _MAP16) else 4
            if pos + width > n:
                return f"the payload ends inside a length (at byte {pos})"
            length = int.from_bytes(payload[pos:pos + width], "big")
            pos += width
            is_map = b >= _MAP16
        elif b in _EXT:
            return "msgpack extension types are not accepted"
        else:  # 0xc1: never used
            return f"byte 0x{b:02x} at {pos - 1} is not msgpack"
        if top:
            if not is_map:
                return "a request is a map"
            top = False
        if want_key and not is_str:
            return "map keys must be strings"
        if length >= 0:
            if length > limits.max_length:
                return (f"a {'map' if is_map else 'array'} of {length} entries "
                        f"(at most {limits.max_length})")
            if len(stack) >= limits.max_depth:
                return f"nested deeper than {limits.max_depth} levels"
            stack.append([2 * length if is_map else length, is_map, True])
            continue
        pos += skip
        if pos > n:
            return f"the payload ends inside a value (at byte {n})"
    if pos != n:
        return f"{n - pos} bytes after the value"
    return None


# ---------------------------------------------------------------------------------------------
# Requests

_F = dict(strict=True, allow_inf_nan=False)
Real = Annotated[float, Field(**_F)]
PositiveSeconds = Annotated[float, Field(gt=0, **_F)]
MoveSeconds = Annotated[float, Field(gt=0, le=600, **_F)]
#: A pose at the edge: [surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg] (a msgpack array).
#: Variadic with a length of 6 rather than a 6-tuple, so that a short pose is refused as
#: ``args.pose`` with its length rather than as a missing ``args.pose.5``.
Pose = Annotated[tuple[Real, ...], Field(min_length=6, max_length=6)]
POSE_FIELDS = ("surge_m", "sway_m", "heave_m", "roll_deg", "pitch_deg", "yaw_deg")


class Command(BaseModel):
    """Base of the argument models of the commands.

    ``moves`` says that the command moves the platform and so needs permission (see the module
    docstring). It is true unless a command says otherwise, so that a new command that forgets
    to say is refused to strangers rather than allowed."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    moves: ClassVar[bool] = True
    #: a safety command: served even on a connection over the limits (the safety lane)
    safety: ClassVar[bool] = False
    #: the largest frame (payload bytes) this command's request may take
    max_bytes: ClassVar[int] = 1024

    def needs_permission(self) -> bool:
        """Whether this request needs the permission to move the platform (the class's
        ``moves``, unless a command's arguments decide)."""
        return type(self).moves


class Status(Command):
    """The state of the daemon and the rig; ``detail`` adds per-leg values."""

    moves: ClassVar[bool] = False
    detail: Annotated[bool, Field(strict=True)] = False


class Engage(Command):
    """Pressurise and rise from the parked pose to neutral."""


class Park(Command):
    """Return to the parked pose and depressurise."""


class Stop(Command):
    """Stop the running motion and hold (a safety command: never refused for permission)."""

    moves: ClassVar[bool] = False
    safety: ClassVar[bool] = True


class Estop(Command):
    """Emergency stop (a safety command: never refused for permission)."""

    moves: ClassVar[bool] = False
    safety: ClassVar[bool] = True


class Reset(Command):
    """Clear latched faults (moves: the platform may resume from a safe state)."""


class Move(Command):
    """Move to ``pose`` ([surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg]) in
    ``duration_s`` (0 < duration_s <= 600)."""

    pose: Pose
    duration_s: MoveSeconds


#: the largest scenario TOML a ``run`` request carries (a CSV profile goes by ``upload``)
MAX_SCENARIO_BYTES = 48 * 1024
#: the largest piece of a file one ``upload`` request carries
MAX_UPLOAD_CHUNK_BYTES = 48 * 1024


class Run(Command):
    """Run a scenario: a built-in name or the text of a scenario TOML; ``duration_s`` overrides
    the scenario's. A scenario whose profile is a CSV file (``profile.csv = "NAME"``) takes it
    from this connection's ``upload`` of that NAME: the daemon never opens a path a client
    names (``stewartctl run`` reads the file as its user and uploads it)."""

    max_bytes: ClassVar[int] = MAX_SCENARIO_BYTES + 1024
    scenario: Annotated[str, Field(strict=True, min_length=1, max_length=MAX_SCENARIO_BYTES)]
    duration_s: MoveSeconds | None = None


class Upload(Command):
    """A piece of a file for a later ``run`` on the same connection: ``data`` (bytes) is
    written at ``offset`` (the pieces come in order) of the upload ``name``; ``final`` closes
    it. The daemon keeps it (in its own spool file) until the connection closes or a ``run``
    takes it; ``daemon.max_upload_bytes`` bounds a connection's uploads."""

    max_bytes: ClassVar[int] = MAX_UPLOAD_CHUNK_BYTES + 1024
    name: Annotated[str, Field(strict=True, min_length=1, max_length=255)]
    offset: Annotated[int, Field(strict=True, ge=0)]
    data: Annotated[bytes, Field(strict=True, max_length=MAX_UPLOAD_CHUNK_BYTES)]
    final: Annotated[bool, Field(strict=True)] = False


class Faults(Command):
    """The latched and recent faults."""

    moves: ClassVar[bool] = False


class Subscribe(Command):
    """Telemetry pushed to this connection: every ``decimation``-th loop cycle, for
    ``duration_s`` (absent: until the connection closes). The reply is the recording header
    (config text and hash, fields, rows per frame); then come pushes ``{"telemetry": frame}``
    (a recording's data frame) and, when the subscription ends, ``{"telemetry_end": {"reason"}}``.
    """

    moves: ClassVar[bool] = False
    decimation: Annotated[int, Field(strict=True, ge=1, le=1_000_000)] = 1
    duration_s: PositiveSeconds | None = None


class Setpoint(Command):
    """A host's streamed setpoint ``pose`` ([surge_m, sway_m, heave_m, roll_deg, pitch_deg,
    yaw_deg]): followed at once, rate limited in leg space. A host that streams is watched:
    silent for the supervisor's host timeout, the platform fades to neutral."""

    pose: Pose


class Stats(Command):
    """The loop statistics; ``reset`` starts them again (for a measurement window). Reading is
    open to every user of the socket; a reset wipes the record of missed deadlines, so it
    needs the permission to move the platform."""

    moves: ClassVar[bool] = False
    reset: Annotated[bool, Field(strict=True)] = False

    def needs_permission(self) -> bool:
        return self.reset


#: Command name -> its argument model.
COMMANDS: dict[str, type[Command]] = {
    "status": Status, "engage": Engage, "park": Park, "stop": Stop, "estop": Estop,
    "reset": Reset, "move": Move, "run": Run, "faults": Faults, "subscribe": Subscribe,
    "setpoint": Setpoint, "stats": Stats, "upload": Upload,
}


class _Envelope(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: Annotated[int, Field(strict=True, ge=0)]
    cmd: Annotated[str, Field(strict=True, min_length=1)]
    args: Annotated[dict[str, Any], Field(strict=True)] | None = None


def _short(value: Any, limit: int = 60) -> str:
    """A short description of an untrusted value for an error message: scalars shown (cut to
    ``limit`` characters), containers by their type and size only, so that nothing a client
    sends can make formatting recurse or echo more than a field."""
    if value is None or isinstance(value, (bool, int, float)):
        text = repr(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer"
    elif isinstance(value, str):
        text = repr(value[:limit])
    elif isinstance(value, (bytes, bytearray)):
        text = f"{len(value)} bytes"
    elif isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    elif isinstance(value, dict):
        return f"a map of {len(value)}"
    else:
        return f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_problem(err: ValidationError, prefix: str, allowed: Any = ()) -> tuple[str | None, str]:
    """The dotted field path and an operator's message for the first problem of ``err``."""
    problems = err.errors(include_url=False)
    first = problems[0]
    loc = [str(part) for part in first["loc"]]
    path = ".".join([prefix, *loc] if prefix else loc) or None
    kind = first["type"]
    if kind == "missing":
        message = "missing"
    elif kind == "extra_forbidden":
        message = "unknown key" + (f" (allowed: {', '.join(allowed)})" if allowed else
                                   " (this command takes no arguments)")
    else:
        message = f"{first['msg']} (got {_short(first.get('input'))})"
    if len(problems) > 1:
        message += f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})"
    return path, message


def parse_request(obj: Any) -> tuple[int, str, Command]:
    """Validate a decoded request and return ``(id, cmd, args)``, ``args`` an instance of
    ``COMMANDS[cmd]``. Raises :class:`RequestError` naming the first offending field."""
    raw_id = obj.get("id") if isinstance(obj, dict) else None
    request_id = raw_id if type(raw_id) is int and raw_id >= 0 else None
    if not isinstance(obj, dict):
        raise RequestError("bad_request", f"a request is a map, not a {type(obj).__name__}")
    try:
        envelope = _Envelope.model_validate(obj)
    except ValidationError as err:
        path, message = _first_problem(err, "", _Envelope.model_fields)
        raise RequestError("bad_request", message, path, request_id) from None
    model = COMMANDS.get(envelope.cmd)
    if model is None:
        raise RequestError("unknown_command", f"unknown command {_short(envelope.cmd)} "
                           f"(known: {', '.join(sorted(COMMANDS))})", "cmd", request_id)
    try:
        args = model.model_validate(envelope.args or {})
    except ValidationError as err:
        path, message = _first_problem(err, "args", model.model_fields)
        raise RequestError("bad_args", message, path, request_id) from None
    return envelope.id, envelope.cmd, args


# ---------------------------------------------------------------------------------------------
# Replies


class Encoded:
    """A result a handler has already encoded (msgpack of a map): the server splices it into
    the reply without encoding it again, so that a snapshot many clients ask for in one cycle
    (``status`` under a flood) is encoded once."""

    __slots__ = ("payload",)

    def __init__(self, result: Mapping):
        self.payload = msgpack.packb(dict(result), use_bin_type=True, default=_to_msgpack)


_OK_HEAD = b"\x83\xa2id"
_OK_MID = b"\xa2ok\xc3\xa6result"


def _encoded_reply(request_id: int, result: Encoded) -> bytes:
    """The frame of ``{"id": id, "ok": True, "result": <result>}`` from the encoded result."""
    body = _OK_HEAD + msgpack.packb(request_id) + _OK_MID + result.payload
    return _PREFIX.pack(len(body)) + body


def ok_reply(request_id: int, result: Mapping) -> dict:
    """``{"id": id, "ok": True, "result": result}``."""
    return {"id": request_id, "ok": True, "result": dict(result)}


def error_reply(request_id: int | None, code: str, message: str, field: str | None = None) -> dict:
    """``{"id": id or None, "ok": False, "error": {"code", "message", "field"}}``."""
    return {"id": request_id, "ok": False,
            "error": {"code": code, "message": message, "field": field}}


# ---------------------------------------------------------------------------------------------
# Server

_ACCEPTS_PER_POLL = 8
_BACKLOG = 64
_LINGER_S = 1.0  # a connection being closed gets this long to take its last replies
_EXPIRY_EVERY_S = 0.05  # how often the connection timeouts are looked at
_READ_BYTES_PER_POLL = 256 * 1024  # bytes received in one poll, over all clients
_WRITE_BYTES_PER_POLL = 256 * 1024  # bytes sent in one poll, over all clients
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59 if sys.platform.startswith("linux") else None)
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux
#: what a connection in the safety lane may send: one small stop or estop
_LANE_LIMITS = Limits(max_frame_bytes=512)


@dataclass(frozen=True)
class Peer:
    """Who is at the other end of a connection, from the kernel at accept."""

    client_id: int
    pid: int
    uid: int
    gid: int
    groups: frozenset[int] = frozenset()


@dataclass
class PollStats:
    """What one :meth:`CommandServer.poll` did."""

    accepted: int = 0  #: connections accepted into a regular slot
    rejected: int = 0  #: connections refused (over the limits, and not a stop or an estop)
    laned: int = 0  #: connections over the limits taken into the safety lane
    requests: int = 0  #: frames dispatched (replied to, well-formed or not)
    errors: int = 0  #: error replies queued (refusals included)
    dropped: int = 0  #: connections the server closed (bad frame, output overflow, timeouts)
    disconnected: int = 0  #: connections the peer closed (or reset)
    timeouts: int = 0  #: connections closed for idling or for a frame that did not arrive whole
    internal_errors: int = 0  #: exceptions caught at the request boundary
    bytes_in: int = 0
    bytes_out: int = 0
    elapsed_s: float = 0.0


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: Peer
    decoder: FrameDecoder
    lane: bool = False  # over the limits: one stop or estop, within the lane timeout, then closed
    outbuf: bytearray = field(default_factory=bytearray)
    eof: bool = False  # the peer shut down its sending side: dispatch what is buffered, then close
    closing: str = ""  # "dropped" or "disconnected": no more reading or dispatching; close (and
    #                    count it so) once the output is sent
    close_by: float = math.inf  # perf_counter deadline of a closing client
    dead: bool = False
    last_active: float = 0.0  # perf_counter of the last request dispatched or message sent
    partial_since: float = math.inf  # when the frame at the head of the buffer began
    deadline: float = math.inf  # a lane client's last moment
    deferred: int = 0  # requests whose answers are still to come
    busy: bool = False  # the daemon keeps it (a subscription): never idle
    why: str = ""  # a lane client: why it is over the limits


def _peer_credentials(sock: socket.socket, client_id: int) -> Peer:
    try:
        # struct ucred: pid_t pid; uid_t uid; gid_t gid (uid_t and gid_t are unsigned)
        pid, uid, gid = struct.unpack(
            "=iII", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    except (AttributeError, OSError):  # not Linux: nobody is known, so nobody is permitted
        return Peer(client_id, pid=-1, uid=-1, gid=-1)
    groups: frozenset[int] = frozenset()
    if _SO_PEERGROUPS is not None:
        for buflen in (4 * 256, 4 * 65536):
            try:
                raw = sock.getsockopt(socket.SOL_SOCKET, _SO_PEERGROUPS, buflen)
            except OSError as err:
                if err.errno == errno.ERANGE:
                    continue
                break
            groups = frozenset(struct.unpack(f"={len(raw) // 4}I", raw[: len(raw) // 4 * 4]))
            break
    return Peer(client_id, pid=pid, uid=uid, gid=gid, groups=groups)


def _peer_gone(sock: socket.socket) -> bool:
    """Whether the peer closed the connection (POLLHUP), rather than only shutting down its
    sending side (then it still reads: POLLIN at EOF, no POLLHUP)."""
    p = select.poll()
    p.register(sock, select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _fd, ev in p.poll(0))


def _listening(path: str) -> bool:
    """Whether a process accepts connections on the socket at ``path`` (a short, blocking
    connect: only at construction, never in the loop)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        return False
    except FileNotFoundError:
        return False
    except OSError:
        return True  # cannot tell (backlog full, no permission): do not take it over
    finally:
        probe.close()
    return True


class Deferred:
    """What a handler returns when its answer comes later (a motion being planned off the
    loop's thread): the server sends nothing now and fills in who asked; the daemon answers
    with :meth:`CommandServer.complete` or :meth:`CommandServer.fail`. The client just waits
    for its reply, as for any other request."""

    __slots__ = ("key", "client_id", "request_id", "cmd")

    def __init__(self, key=None):
        self.key = key
        self.client_id: int | None = None
        self.request_id: int | None = None
        self.cmd: str | None = None


class CommandServer:
    """The daemon's command socket, served one bounded, non-blocking :meth:`poll` at a time.

    ``handler(cmd, args, peer) -> dict`` runs a validated request and returns its result (a map;
    ``None`` counts as an empty one); it may raise :class:`CommandRefused`. Any other exception
    becomes an ``internal_error`` reply that says nothing of the exception (it is passed to
    ``on_internal_error(cmd, exc, peer)`` when given, for the daemon's log).
    ``on_disconnect(client_id)`` is called when a connection is gone (the daemon drops what it
    kept for it). See the module docstring for the bounds of a poll, the connection limits and
    the permission rule; ``allow_own_uid`` and ``allow_root`` exist so that tests can take the
    daemon's own uid and root out of that rule.
    """

    def __init__(self, path: str | os.PathLike,
                 handler: Callable[[str, Command, Peer], Mapping | None], *,
                 mode: int = 0o660, group: str | None = None, max_frame_bytes: int = 65536,
                 max_frame_bytes_readonly: int = 4096,
                 max_clients: int = 16, max_clients_per_uid: int = 8, reserved_clients: int | None = None,
                 max_lane_clients: int = 32, lane_timeout_s: float = 1.0,
                 idle_timeout_s: float = 300.0, frame_timeout_s: float = 2.0,
                 max_requests_per_poll: int = 8,
                 max_outbuf_bytes: int = 1 << 20, permitted_uids: set[int] | None = None,
                 permitted_gids: set[int] | None = None, allow_own_uid: bool = True,
                 allow_root: bool = True, io_chunk_bytes: int = 65536,
                 on_internal_error: Callable[[str, BaseException, Peer | None], None] | None = None,
                 on_disconnect: Callable[[int], None] | None = None):
        self.path = os.fspath(path)
        for name, value in (("max_frame_bytes", max_frame_bytes),
                            ("max_frame_bytes_readonly", max_frame_bytes_readonly),
                            ("max_clients", max_clients),
                            ("max_clients_per_uid", max_clients_per_uid),
                            ("max_lane_clients", max_lane_clients),
                            ("max_requests_per_poll", max_requests_per_poll),
                            ("max_outbuf_bytes", max_outbuf_bytes),
                            ("io_chunk_bytes", io_chunk_bytes)):
            if type(value) is not int or value <= 0:
                raise ServerSetupError(f"{name} must be a positive integer, got {value!r}")
        if reserved_clients is None:  # a quarter of the slots, at most 4
            reserved_clients = min(4, max_clients // 4)
        if type(reserved_clients) is not int or not 0 <= reserved_clients < max_clients:
            raise ServerSetupError(f"reserved_clients must be an integer in [0, max_clients), "
                                   f"got {reserved_clients!r}")
        for name, value in (("lane_timeout_s", lane_timeout_s), ("idle_timeout_s", idle_timeout_s),
                            ("frame_timeout_s", frame_timeout_s)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ServerSetupError(f"{name} must be a positive time, got {value!r}")
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise ServerSetupError(f"socket path {self.path} is longer than the {_SUN_PATH_MAX} "
                                   "bytes an AF_UNIX address holds")
        gid = self._group_id(group) if group is not None else None
        self._handler = handler
        self._on_internal_error = on_internal_error
        self._on_disconnect = on_disconnect
        self.max_frame_bytes = max_frame_bytes
        self.max_frame_bytes_readonly = min(max_frame_bytes_readonly, max_frame_bytes)
        self.max_clients = max_clients
        self.max_clients_per_uid = max_clients_per_uid
        self.reserved_clients = reserved_clients
        self.max_lane_clients = max_lane_clients
        self.lane_timeout_s = float(lane_timeout_s)
        self.idle_timeout_s = float(idle_timeout_s)
        self.frame_timeout_s = float(frame_timeout_s)
        self.max_requests_per_poll = max_requests_per_poll
        self.max_outbuf_bytes = max_outbuf_bytes
        self.io_chunk_bytes = io_chunk_bytes
        self.permitted_uids = frozenset(permitted_uids or ())
        self.permitted_gids = frozenset(permitted_gids or ())
        self.allow_own_uid = allow_own_uid
        self.allow_root = allow_root
        self._limits = Limits(max_frame_bytes=max_frame_bytes)
        self._limits_readonly = Limits(max_frame_bytes=self.max_frame_bytes_readonly)
        self._own_uid = os.getuid()
        self._clients: dict[int, _Client] = {}
        self._next_client_id = 1
        self._rotation = 0
        self._carry = PollStats()  # what push() did between polls, reported by the next poll
        self._next_expiry = 0.0
        self._incidents = 0
        self._closed = False

        self._remove_stale(self.path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(self.path)
            try:
                # Mode and group before listen(): until then a connect is refused, so nobody
                # slips in under the umask's mode.
                os.chmod(self.path, mode)
                if gid is not None:
                    os.chown(self.path, -1, gid)
                st = os.lstat(self.path)
                self._inode = (st.st_dev, st.st_ino)
                listener.listen(_BACKLOG)
                listener.setblocking(False)
            except BaseException:
                os.unlink(self.path)
                raise
        except BaseException:
            listener.close()
            raise
        self._listener = listener
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, None)

    # -- setup ---------------------------------------------------------------------------------

    @staticmethod
    def _group_id(group: str) -> int:
        try:
            return grp.getgrnam(group).gr_gid
        except KeyError:
            if group.isdigit():
                return int(group)
            raise ServerSetupError(f"unknown group {group!r} for the command socket") from None

    @staticmethod
    def _remove_stale(path: str) -> None:
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SocketInUse(f"{path} exists and is not a socket; refusing to replace it")
        if _listening(path):
            raise SocketInUse(f"another process is listening on {path} "
                              "(is stewartd already running?)")
        os.unlink(path)

    def set_handler(self, handler: Callable[[str, Command, Peer], Mapping | None], *,
                    on_internal_error=None, on_disconnect=None) -> None:
        """Replace the handler and its callbacks (the daemon takes its socket before it builds
        the loop, and answers ``starting`` until then)."""
        self._handler = handler
        self._on_internal_error = on_internal_error
        self._on_disconnect = on_disconnect

    # -- public --------------------------------------------------------------------------------

    @property
    def peers(self) -> list[Peer]:
        """The connected peers (those being closed and those in the safety lane included)."""
        return [client.peer for client in self._clients.values()]

    def is_connected(self, client_id: int) -> bool:
        """Whether ``client_id`` is connected and may still receive messages."""
        client = self._clients.get(client_id)
        return client is not None and not client.closing

    def is_permitted(self, peer: Peer) -> bool:
        """Whether ``peer`` may run a command that moves the platform."""
        if self.allow_root and peer.uid == 0:
            return True
        if self.allow_own_uid and peer.uid == self._own_uid:
            return True
        if peer.uid in self.permitted_uids:
            return True
        return bool(({peer.gid} | peer.groups) & self.permitted_gids)

    def mark_busy(self, client_id: int, busy: bool) -> None:
        """A connection the daemon serves on its own (a telemetry subscription) is never closed
        for idling while ``busy``."""
        client = self._clients.get(client_id)
        if client is not None:
            client.busy = busy

    def push(self, client_id: int, obj: Mapping) -> bool:
        """Queue an unsolicited message (a map without ``"id"``) for a client; it goes out with
        the next poll's writes. Returns False when the client is gone (a subscription can then be
        dropped); a client whose output overflows is dropped here too. A value msgpack cannot
        carry raises ``TypeError`` (the caller's bug, not the client's)."""
        if self._closed:
            raise ServerClosedError("the command server is closed")
        if "id" in obj:
            raise ValueError("a pushed message must not carry 'id' (that marks a reply)")
        client = self._clients.get(client_id)
        if client is None or client.closing:
            return False
        self._enqueue(client, encode_frame(obj), self._carry)
        return not client.dead

    def complete(self, deferred: "Deferred", result: Mapping) -> bool:
        """Send the reply a handler deferred; False when its client has gone."""
        return self._send_deferred(deferred, ok_reply(deferred.request_id, result))

    def fail(self, deferred: "Deferred", code: str, message: str, field: str | None = None) -> bool:
        """Send the refusal of a request whose handler deferred its answer."""
        return self._send_deferred(deferred, error_reply(deferred.request_id, code, message, field))

    def _send_deferred(self, deferred: "Deferred", reply: dict) -> bool:
        if self._closed:
            raise ServerClosedError("the command server is closed")
        client = self._clients.get(deferred.client_id)
        if client is None or client.closing or deferred.request_id is None:
            return False
        client.deferred = max(0, client.deferred - 1)
        client.last_active = time.perf_counter()
        self._enqueue(client, encode_frame(reply), self._carry)
        return not client.dead

    def poll(self, budget_s: float) -> PollStats:
        """Accept, read, dispatch and write, never blocking, within ``budget_s`` (each phase
        stops when the budget is used, after at least one accept, one read, one request and
        one write, so that the socket always moves on; the overrun is at most one of each).
        Returns what it did. Nothing a client sends makes it raise (a failure inside is logged
        through ``on_internal_error``)."""
        if self._closed:
            raise ServerClosedError("the command server is closed")
        clock = time.perf_counter
        start = clock()
        deadline = start + budget_s
        stats, self._carry = self._carry, PollStats()
        try:
            events = self._selector.select(0)
            readable = []
            listener_ready = False
            for key, _mask in events:
                if key.data is None:
                    listener_ready = True
                else:
                    readable.append(key.data)
            if listener_ready:  # a new client may have sent already: its stop is read now
                readable.extend(self._accept(stats, start, deadline))
            if len(readable) > 1:  # the read budget goes round the clients
                k = self._rotation % len(readable)
                readable = readable[k:] + readable[:k]
            first = True
            for client in readable:
                if not first and (stats.bytes_in >= _READ_BYTES_PER_POLL or clock() >= deadline):
                    break  # the rest stays readable for the next poll
                if not client.dead:
                    self._read(client, stats, start)
                    first = False
            self._dispatch(deadline, stats)
            if start >= self._next_expiry:
                self._next_expiry = start + _EXPIRY_EVERY_S
                self._expire(start, stats)
            clients = list(self._clients.values())
            if len(clients) > 1:
                k = self._rotation % len(clients)
                clients = clients[k:] + clients[:k]
            sent_before = stats.bytes_out
            for i, client in enumerate(clients):
                if i and (stats.bytes_out - sent_before >= _WRITE_BYTES_PER_POLL or clock() >= deadline):
                    # the rest waits for the next poll; only closing clients still get closed
                    for other in clients[i:]:
                        if other.closing and not other.outbuf and not other.dead:
                            self._forget(other, stats, other.closing)
                    break
                self._write(client, stats)
        except Exception as exc:  # a bug of ours: logged, and serving goes on next poll
            stats.internal_errors += 1
            self._report(None, exc, None)
        stats.elapsed_s = clock() - start
        return stats

    def close(self) -> None:
        """Close every connection and the listening socket, and remove the socket file (when it
        is still the one this server made)."""
        if self._closed:
            return
        self._closed = True
        for client in list(self._clients.values()):
            self._forget(client, self._carry, "disconnected")
        self._selector.close()
        self._listener.close()
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    def __enter__(self) -> "CommandServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- phases --------------------------------------------------------------------------------

    def _admission(self, peer: Peer) -> str | None:
        """None when ``peer`` gets a regular slot, else why not (it goes to the safety lane)."""
        regular = [c for c in self._clients.values() if not c.lane and not c.dead]
        permitted = self.is_permitted(peer)
        room = self.max_clients if permitted else self.max_clients - self.reserved_clients
        if len(regular) >= room:
            return (f"stewartd serves at most {self.max_clients} connections"
                    + ("" if permitted else f" ({self.reserved_clients} of them kept for users "
                       "permitted to move the platform)"))
        if sum(1 for c in regular if c.peer.uid == peer.uid) >= self.max_clients_per_uid:
            return f"uid {peer.uid} already has {self.max_clients_per_uid} connections"
        return None

    def _accept(self, stats: PollStats, now: float, deadline: float = math.inf) -> list[_Client]:
        accepted: list[_Client] = []
        for _ in range(_ACCEPTS_PER_POLL):
            if time.perf_counter() >= deadline:
                break  # the rest wait in the backlog for the next poll
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNABORTED, EMFILE...: nothing to do for it this poll
                break
            sock.setblocking(False)
            client_id = self._next_client_id
            self._next_client_id += 1
            peer = _peer_credentials(sock, client_id)
            why = self._admission(peer)
            if why is None:
                limits = self._limits if self.is_permitted(peer) else self._limits_readonly
                client = _Client(sock, peer, FrameDecoder(limits.max_frame_bytes, limits),
                                 last_active=now)
                stats.accepted += 1
            else:
                # Over the limits: this connection may still stop or estop, once, at once
                # (its frame usually comes with the connect). The lane holds a bounded number;
                # the oldest makes room for a new one.
                lane = [c for c in self._clients.values() if c.lane and not c.closing]
                if len(lane) >= self.max_lane_clients:
                    oldest = min(lane, key=lambda c: c.deadline)
                    self._refuse_lane(oldest, "too_many_clients", oldest.why, stats)
                client = _Client(sock, peer, FrameDecoder(_LANE_LIMITS.max_frame_bytes, _LANE_LIMITS),
                                 lane=True, last_active=now, deadline=now + self.lane_timeout_s)
                client.why = why
                stats.laned += 1
            self._clients[client_id] = client
            self._selector.register(sock, selectors.EVENT_READ, client)
            accepted.append(client)
        return accepted

    def _read(self, client: _Client, stats: PollStats, now: float) -> None:
        # Hold back a client that has a full frame's worth of undispatched bytes: the rest waits
        # in the kernel, and the client's own send blocks.
        decoder = client.decoder
        if client.eof or client.closing or decoder.buffered >= decoder.max_frame_bytes + 4:
            return
        try:
            data = client.sock.recv(self.io_chunk_bytes)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # ECONNRESET: the peer is gone, and so is whatever it would have read
            self._forget(client, stats, "disconnected")
            return
        if not data:
            client.eof = True
            return
        stats.bytes_in += len(data)
        if not decoder.buffered:
            client.partial_since = now
        decoder.append(data)

    def _dispatch(self, deadline: float, stats: PollStats) -> None:
        clients = list(self._clients.values())
        if not clients:
            return
        # the safety lane first (stop and estop are cheap), at least one a poll
        served = 0
        for client in clients:
            if client.lane and not client.dead and not client.closing:
                if served and time.perf_counter() >= deadline:
                    break
                if client.decoder.buffered:
                    served += 1
                self._serve(client, stats)
        self._rotation = (self._rotation + 1) % len(clients)
        ready = [c for c in clients[self._rotation:] + clients[:self._rotation] if not c.lane]
        regular = 0  # at least one request a poll, whatever accepting and reading took
        while ready:
            still_ready = []
            for client in ready:
                if stats.requests >= self.max_requests_per_poll or (
                        regular and time.perf_counter() >= deadline):
                    return
                if client.dead or client.closing:
                    continue
                if self._serve(client, stats):
                    regular += 1
                    still_ready.append(client)
            ready = still_ready

    def _serve(self, client: _Client, stats: PollStats) -> bool:
        """Decode and answer the client's next frame; whether it had one. The request boundary:
        nothing raised here reaches the poll."""
        try:
            try:
                obj = client.decoder.next_frame()
            except FrameTooLarge as err:
                self._refuse_stream(client, "frame_too_large", str(err), stats)
                return False
            except BadFrame as err:
                self._refuse_stream(client, "bad_frame", str(err), stats)
                return False
            if obj is None:
                # all it sent is answered (a partial frame is discarded); a client that only
                # shut down its sending side still gets the answers to come, one that closed
                # the connection does not (a planned move is then not started for nobody)
                if client.eof and (not client.deferred or _peer_gone(client.sock)):
                    self._start_closing(client, "disconnected")
                return False
            now = time.perf_counter()
            client.last_active = now
            client.partial_since = now if client.decoder.buffered else math.inf
            stats.requests += 1
            if client.lane:
                self._enqueue(client, self._answer_lane(client, obj, stats), stats)
                # and why nothing more is read: the connection was over the limits
                self._enqueue(client, encode_frame(error_reply(
                    None, "too_many_clients", f"{client.why}: this connection was served one "
                    "stop or estop and is closed")), stats)
                self._start_closing(client, "dropped")
                return False
            self._enqueue(client, self._answer(client, obj, stats), stats)
            return True
        except Exception as exc:  # noqa: BLE001 (the last resort: the loop must not die of a request)
            stats.internal_errors += 1
            stats.errors += 1
            incident = self._report(None, exc, client.peer)
            if not client.dead:
                self._enqueue(client, encode_frame(error_reply(
                    None, "internal_error", f"stewartd could not handle this connection's "
                    f"request (incident {incident}; the daemon's log has the details)")), stats)
                self._start_closing(client, "dropped")
            return False

    def _answer_lane(self, client: _Client, obj: dict, stats: PollStats) -> bytes:
        """A connection over the limits: a stop or an estop is served, anything else refused."""
        cmd = obj.get("cmd")
        model = COMMANDS.get(cmd) if isinstance(cmd, str) else None
        if model is not None and model.safety:
            return self._answer(client, obj, stats)
        stats.rejected += 1
        stats.errors += 1
        rid = obj.get("id")
        return encode_frame(error_reply(
            rid if type(rid) is int and rid >= 0 else None, "too_many_clients",
            f"{client.why}; try again later (over the limits a connection may still send one "
            "stop or estop)"))

    def _report(self, cmd: str | None, exc: BaseException, peer: Peer | None) -> int:
        """Pass an exception to ``on_internal_error``; returns an incident number for the reply."""
        self._incidents += 1
        if self._on_internal_error is not None:
            try:
                self._on_internal_error(cmd or "-", exc, peer)
            except Exception:  # noqa: BLE001 (a broken logger must not take the server down)
                pass
        return self._incidents

    def _answer(self, client: _Client, obj: dict, stats: PollStats) -> bytes:
        """The encoded reply to one decoded request; never raises for the client's sake."""
        try:
            request_id, cmd, args = parse_request(obj)
        except RequestError as err:
            stats.errors += 1
            return encode_frame(error_reply(err.request_id, err.code, err.message, err.field))
        model = type(args)
        if client.decoder.last_length > model.max_bytes:
            stats.errors += 1
            return encode_frame(error_reply(
                request_id, "bad_request", f"a {cmd} request is at most {model.max_bytes} bytes; "
                f"this one is {client.decoder.last_length}"))
        peer = client.peer
        if args.needs_permission() and not self.is_permitted(peer):
            stats.errors += 1
            open_to_all = ", ".join(name for name, m in COMMANDS.items() if not m.moves)
            what = "stats --reset wipes the loop's record" if cmd == "stats" else f"{cmd} moves the platform"
            return encode_frame(error_reply(
                request_id, "permission_denied",
                f"{what}, and uid {peer.uid} (gid {peer.gid}) is not permitted "
                f"to move it ({open_to_all} are open to every user of the socket)"))
        try:
            result = self._handler(cmd, args, peer)
            if isinstance(result, Deferred):  # answered later by complete() or fail()
                result.client_id, result.request_id, result.cmd = peer.client_id, request_id, cmd
                client.deferred += 1
                return b""
            if isinstance(result, Encoded):
                frame = _encoded_reply(request_id, result)
                if len(frame) > self.max_outbuf_bytes:
                    raise ValueError(f"the reply to {cmd} is {len(frame)} bytes, over the "
                                     f"{self.max_outbuf_bytes}-byte output limit")
                return frame
            if result is None:
                result = {}
            if not isinstance(result, Mapping):
                raise TypeError(f"the {cmd} handler returned a {type(result).__name__}, not a map")
            frame = encode_frame(ok_reply(request_id, result))
            if len(frame) > self.max_outbuf_bytes:
                raise ValueError(f"the reply to {cmd} is {len(frame)} bytes, over the "
                                 f"{self.max_outbuf_bytes}-byte output limit")
            return frame
        except CommandRefused as err:
            stats.errors += 1
            return encode_frame(error_reply(request_id, str(err.code), str(err.message),
                                            err.field))
        except Exception as exc:  # noqa: BLE001 (the loop must not die of a request)
            stats.errors += 1
            stats.internal_errors += 1
            incident = self._report(cmd, exc, peer)
            return encode_frame(error_reply(
                request_id, "internal_error",
                f"stewartd failed on {cmd} (incident {incident}; the daemon's log has the "
                "details); nothing was changed by this request"))

    def _expire(self, now: float, stats: PollStats) -> None:
        """Close connections that idle, dribble a frame, or wait in the lane too long."""
        for client in list(self._clients.values()):
            if client.dead or client.closing:
                continue
            if client.lane:
                if now >= client.deadline:
                    self._refuse_lane(client, "too_many_clients", client.why, stats)
                continue
            if client.eof and client.deferred and _peer_gone(client.sock):
                self._start_closing(client, "disconnected")  # it left while it waited
            elif now - client.partial_since > self.frame_timeout_s:
                stats.timeouts += 1
                self._refuse_stream(client, "slow_client", f"a frame must arrive whole within "
                                    f"{self.frame_timeout_s:g} s", stats)
            elif (not client.busy and not client.deferred and not client.outbuf
                  and now - client.last_active > self.idle_timeout_s):
                stats.timeouts += 1
                self._refuse_stream(client, "idle_timeout", f"no request for "
                                    f"{self.idle_timeout_s:g} s: connection closed", stats)

    def _refuse_lane(self, client: _Client, code: str, why: str, stats: PollStats) -> None:
        stats.rejected += 1
        stats.errors += 1
        self._enqueue(client, encode_frame(error_reply(
            None, code, f"{why}; try again later (over the limits a connection may still send "
            "one stop or estop, at once)")), stats)
        self._start_closing(client, "dropped")

    def _write(self, client: _Client, stats: PollStats) -> None:
        if client.outbuf and not client.dead:
            self._flush(client, stats)
        if client.dead or not client.closing:
            return
        if not client.outbuf:
            self._forget(client, stats, client.closing)
        elif time.perf_counter() >= client.close_by:  # it does not take its last replies
            self._forget(client, stats, "dropped")

    # -- helpers -------------------------------------------------------------------------------

    def _refuse_stream(self, client: _Client, code: str, message: str, stats: PollStats) -> None:
        """A frame that cannot be decoded (or a connection timed out): say so, then close the
        connection (its stream is out of step)."""
        stats.requests += 1
        stats.errors += 1
        self._enqueue(client, encode_frame(error_reply(None, code, message)), stats)
        self._start_closing(client, "dropped")

    def _start_closing(self, client: _Client, how: str) -> None:
        if not client.closing:
            client.closing = how
            client.close_by = time.perf_counter() + _LINGER_S

    def _enqueue(self, client: _Client, frame: bytes, stats: PollStats) -> None:
        if client.dead:
            return
        client.outbuf += frame
        if len(client.outbuf) > self.max_outbuf_bytes:
            self._flush(client, stats)
            if not client.dead and len(client.outbuf) > self.max_outbuf_bytes:
                self._forget(client, stats, "dropped")

    def _flush(self, client: _Client, stats: PollStats) -> None:
        try:
            sent = client.sock.send(client.outbuf[: self.io_chunk_bytes], socket.MSG_NOSIGNAL)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EPIPE, ECONNRESET: the peer is gone
            self._forget(client, stats, "disconnected")
            return
        del client.outbuf[:sent]
        stats.bytes_out += sent

    def _forget(self, client: _Client, stats: PollStats, how: str) -> None:
        """Close a connection and count it as ``how`` (``dropped`` or ``disconnected``)."""
        if client.dead:
            return
        if how == "dropped":
            stats.dropped += 1
        else:
            stats.disconnected += 1
        client.dead = True
        self._clients.pop(client.peer.client_id, None)
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        client.outbuf = bytearray()
        if self._on_disconnect is not None and not client.lane:
            try:
                self._on_disconnect(client.peer.client_id)
            except Exception as exc:  # noqa: BLE001
                self._report("disconnect", exc, client.peer)


# ---------------------------------------------------------------------------------------------
# Client


def _raise_for(error: Mapping) -> None:
    code = str(error.get("code", "unknown"))
    message = str(error.get("message", ""))
    field_path = error.get("field")
    if code == "permission_denied":
        raise DaemonPermissionDenied(code, message, field_path)
    raise DaemonRefused(code, message, field_path)


class Connection:
    """A connection to the daemon for several requests and for pushed messages::

        with Connection("/run/stewartd/stewartd.sock") as conn:
            conn.request("subscribe", {"decimation": 10, "duration_s": 5.0})
            sample = conn.next_push(timeout_s=1.0)

    :meth:`request` sends one request and waits for its reply (pushed messages that arrive
    meanwhile are kept for :meth:`next_push`); :meth:`send` and :meth:`wait` do the two halves
    for pipelining. Errors as for :func:`call`.
    """

    def __init__(self, path: str | os.PathLike, timeout_s: float = 5.0, *,
                 max_frame_bytes: int = 1 << 24):
        self.path = os.fspath(path)
        self.timeout_s = timeout_s
        self._decoder = FrameDecoder(max_frame_bytes)
        self._replies: dict[int, dict] = {}
        self._outstanding: set[int] = set()
        self._pushes: deque[dict] = deque()
        self._connection_error: Mapping | None = None  # an id-less error: the daemon closes
        self._next_id = 1
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout_s)
        try:
            self._sock.connect(self.path)
        except FileNotFoundError:
            self._sock.close()
            raise DaemonNotRunning(f"stewartd is not running (no socket at {self.path})") from None
        except ConnectionRefusedError:
            self._sock.close()
            raise DaemonNotRunning(
                f"stewartd is not running (nothing listening on the socket at {self.path})"
            ) from None
        except PermissionError:
            self._sock.close()
            raise DaemonPermissionDenied(
                "permission_denied",
                f"no permission to open {self.path} (is this user in the socket's group?)"
            ) from None
        except (TimeoutError, BlockingIOError):
            self._sock.close()
            raise DaemonTimeout(f"stewartd did not accept a connection on {self.path} "
                                f"within {timeout_s} s") from None
        except BaseException:
            self._sock.close()
            raise

    def send(self, cmd: str, args: Mapping | BaseModel | None = None) -> int:
        """Send one request; returns its id."""
        if isinstance(args, BaseModel):
            args = args.model_dump()
        request_id = self._next_id
        self._next_id += 1
        message: dict[str, Any] = {"id": request_id, "cmd": cmd}
        if args is not None:
            message["args"] = dict(args)
        try:
            self._sock.sendall(encode_frame(message))
        except TimeoutError:
            raise DaemonTimeout(f"stewartd did not take the {cmd} request "
                                f"within {self.timeout_s} s") from None
        except OSError as err:
            self._raise_parting_error()  # e.g. too_many_clients, sent before it closed
            raise DaemonDisconnected(f"stewartd closed the connection ({err})") from None
        self._outstanding.add(request_id)
        return request_id

    def wait(self, request_id: int, timeout_s: float | None = None) -> dict:
        """The result of request ``request_id``; raises for an error reply."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        try:
            while request_id not in self._replies:
                if self._connection_error is not None:
                    _raise_for(self._connection_error)
                self._receive(deadline, f"a reply to request {request_id}")
        finally:
            self._outstanding.discard(request_id)
        reply = self._replies.pop(request_id)
        if reply.get("ok") is True:
            result = reply.get("result")
            return dict(result) if isinstance(result, Mapping) else {}
        error = reply.get("error")
        _raise_for(error if isinstance(error, Mapping) else {"code": "bad_reply"})
        raise AssertionError("unreachable")  # pragma: no cover

    def request(self, cmd: str, args: Mapping | BaseModel | None = None,
                timeout_s: float | None = None) -> dict:
        """Send a request and return its result."""
        return self.wait(self.send(cmd, args), timeout_s)

    def next_push(self, timeout_s: float | None = None) -> dict:
        """The next message the daemon pushed (telemetry); raises :class:`DaemonTimeout` when none
        comes within the timeout."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while not self._pushes:
            if self._connection_error is not None:
                _raise_for(self._connection_error)
            self._receive(deadline, "a pushed message")
        return self._pushes.popleft()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "Connection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _receive(self, deadline: float, waiting_for: str) -> None:
        """Read once (until ``deadline``) and sort what arrived into replies and pushes."""
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise DaemonTimeout(f"stewartd sent no {waiting_for} within the timeout")
        self._sock.settimeout(remaining)
        try:
            data = self._sock.recv(65536)
        except TimeoutError:
            raise DaemonTimeout(f"stewartd sent no {waiting_for} within the timeout") from None
        except OSError as err:
            raise DaemonDisconnected(f"stewartd closed the connection ({err})") from None
        if not data:
            if self._connection_error is not None:  # and it said why
                _raise_for(self._connection_error)
            raise DaemonDisconnected("stewartd closed the connection")
        self._sort(data)

    def _sort(self, data: bytes) -> None:
        try:
            messages = self._decoder.feed(data)
        except ProtocolError as err:
            raise DaemonDisconnected(f"stewartd sent a bad frame ({err})") from None
        for message in messages:
            if "id" not in message:
                self._pushes.append(message)
                continue
            request_id = message["id"]
            if request_id is None:
                # about the connection, not a request: raised by wait() unless the reply it
                # waits for came first (the safety lane answers a stop, then says it closes)
                error = message.get("error")
                self._connection_error = error if isinstance(error, Mapping) else {"code": "bad_reply"}
            elif type(request_id) is int and request_id in self._outstanding:
                self._replies[request_id] = message
            # else: the late reply to a request whose wait timed out

    def _raise_parting_error(self) -> None:
        """After a failed send: raise the error the daemon sent before it closed, if it did."""
        try:
            self._sock.setblocking(False)
            while data := self._sock.recv(65536):
                self._sort(data)
        except OSError:
            pass
        if self._connection_error is not None:
            _raise_for(self._connection_error)


def call(path: str | os.PathLike, cmd: str, args: Mapping | BaseModel | None = None,
         timeout_s: float = 5.0) -> dict:
    """Send one request to the daemon at ``path`` and return its result.

    Raises :class:`DaemonNotRunning` (no socket, nothing listening), :class:`DaemonPermissionDenied`
    (the socket may not be opened, or a ``permission_denied`` reply), :class:`DaemonRefused` (any
    other error reply), :class:`DaemonTimeout` (no reply within ``timeout_s``, connecting
    included) and :class:`DaemonDisconnected` (the daemon closed the connection)."""
    deadline = time.monotonic() + timeout_s
    with Connection(path, timeout_s) as conn:
        return conn.request(cmd, args, max(0.0, deadline - time.monotonic()))
