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

Error codes: ``bad_frame``, ``frame_too_large`` (the connection is then closed),
``bad_request`` (the envelope), ``unknown_command``, ``bad_args``, ``permission_denied``,
``too_many_clients``, ``internal_error``, and whatever a handler refuses with
(:class:`CommandRefused`).

The server in the control loop
------------------------------
The daemon's 1 kHz loop calls :meth:`CommandServer.poll` once per cycle in its slack. Nothing in
it blocks: the sockets are non-blocking, readiness comes from a zero-timeout ``select``, and the
work of one poll is bounded:

- accepting: at most ``_ACCEPTS_PER_POLL`` connections;
- reading: one ``recv`` of at most ``io_chunk_bytes`` per client, and none for a client that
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
``internal_error`` reply. The server is not thread-safe: call it from the loop's thread only.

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
    "Deferred",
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
    a map, raises :class:`BadFrame`. After either, the stream is out of step and the decoder
    raises the same error again on every call.
    """

    def __init__(self, max_frame_bytes: int):
        if max_frame_bytes <= 0:
            raise ValueError(f"max_frame_bytes must be positive, got {max_frame_bytes}")
        self.max_frame_bytes = max_frame_bytes
        self._buf = bytearray()
        self._error: ProtocolError | None = None

    @property
    def buffered(self) -> int:
        """Bytes held that are not yet decoded."""
        return len(self._buf)

    def append(self, data: bytes) -> None:
        """Buffer bytes from the stream without decoding them."""
        self._buf += data

    def next_frame(self) -> dict | None:
        """The next complete frame, or ``None`` when no complete frame is buffered."""
        if self._error is not None:
            raise self._error
        buf = self._buf
        if len(buf) < 4:
            return None
        (length,) = _PREFIX.unpack_from(buf, 0)
        if length > self.max_frame_bytes:
            self._error = FrameTooLarge(length, self.max_frame_bytes)
            raise self._error
        end = 4 + length
        if len(buf) < end:
            return None
        payload = bytes(buf[4:end])
        del buf[:end]
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several types for bad input; all mean the same
            self._error = BadFrame(f"payload of {length} bytes is not valid msgpack "
                                   f"({type(exc).__name__}: {exc})")
            raise self._error from None
        if not isinstance(obj, dict):
            self._error = BadFrame(f"payload is a msgpack {type(obj).__name__}, not a map")
            raise self._error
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


class Estop(Command):
    """Emergency stop (a safety command: never refused for permission)."""

    moves: ClassVar[bool] = False


class Reset(Command):
    """Clear latched faults (moves: the platform may resume from a safe state)."""


class Move(Command):
    """Move to ``pose`` ([surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg]) in
    ``duration_s`` (0 < duration_s <= 600)."""

    pose: Pose
    duration_s: MoveSeconds


class Run(Command):
    """Run a scenario: a built-in name or the text of a scenario TOML; ``duration_s`` overrides
    the scenario's."""

    scenario: Annotated[str, Field(strict=True, min_length=1)]
    duration_s: MoveSeconds | None = None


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
    """The loop statistics; ``reset`` starts them again (for a measurement window)."""

    moves: ClassVar[bool] = False
    reset: Annotated[bool, Field(strict=True)] = False


#: Command name -> its argument model.
COMMANDS: dict[str, type[Command]] = {
    "status": Status, "engage": Engage, "park": Park, "stop": Stop, "estop": Estop,
    "reset": Reset, "move": Move, "run": Run, "faults": Faults, "subscribe": Subscribe,
    "setpoint": Setpoint, "stats": Stats,
}


class _Envelope(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: Annotated[int, Field(strict=True, ge=0)]
    cmd: Annotated[str, Field(strict=True, min_length=1)]
    args: Annotated[dict[str, Any], Field(strict=True)] | None = None


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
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


def ok_reply(request_id: int, result: Mapping) -> dict:
    """``{"id": id, "ok": True, "result": result}``."""
    return {"id": request_id, "ok": True, "result": dict(result)}


def error_reply(request_id: int | None, code: str, message: str, field: str | None = None) -> dict:
    """``{"id": id or None, "ok": False, "error": {"code", "message", "field"}}``."""
    return {"id": request_id, "ok": False,
            "error": {"code": code, "message": message, "field": field}}


# ---------------------------------------------------------------------------------------------
# Server

_ACCEPTS_PER_POLL = 4
_BACKLOG = 16
_LINGER_S = 1.0  # a connection being closed gets this long to take its last replies
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59 if sys.platform.startswith("linux") else None)
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux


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

    accepted: int = 0  #: connections accepted and kept
    rejected: int = 0  #: connections refused over ``max_clients``
    requests: int = 0  #: frames dispatched (replied to, well-formed or not)
    errors: int = 0  #: error replies queued (refusals included)
    dropped: int = 0  #: connections the server closed (bad frame, output overflow)
    disconnected: int = 0  #: connections the peer closed (or reset)
    bytes_in: int = 0
    bytes_out: int = 0
    elapsed_s: float = 0.0


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: Peer
    decoder: FrameDecoder
    outbuf: bytearray = field(default_factory=bytearray)
    eof: bool = False  # the peer shut down its sending side: dispatch what is buffered, then close
    closing: str = ""  # "dropped" or "disconnected": no more reading or dispatching; close (and
    #                    count it so) once the output is sent
    close_by: float = math.inf  # perf_counter deadline of a closing client
    dead: bool = False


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
    becomes an ``internal_error`` reply (and is passed to ``on_internal_error(cmd, exc, peer)``
    when given, for the daemon's log). See the module docstring for the bounds of a poll and the
    permission rule; ``allow_own_uid`` and ``allow_root`` exist so that tests can take the
    daemon's own uid and root out of that rule.
    """

    def __init__(self, path: str | os.PathLike,
                 handler: Callable[[str, Command, Peer], Mapping | None], *,
                 mode: int = 0o660, group: str | None = None, max_frame_bytes: int = 65536,
                 max_clients: int = 16, max_requests_per_poll: int = 8,
                 max_outbuf_bytes: int = 1 << 20, permitted_uids: set[int] | None = None,
                 permitted_gids: set[int] | None = None, allow_own_uid: bool = True,
                 allow_root: bool = True, io_chunk_bytes: int = 65536,
                 on_internal_error: Callable[[str, BaseException, Peer], None] | None = None):
        self.path = os.fspath(path)
        for name, value in (("max_frame_bytes", max_frame_bytes), ("max_clients", max_clients),
                            ("max_requests_per_poll", max_requests_per_poll),
                            ("max_outbuf_bytes", max_outbuf_bytes),
                            ("io_chunk_bytes", io_chunk_bytes)):
            if type(value) is not int or value <= 0:
                raise ServerSetupError(f"{name} must be a positive integer, got {value!r}")
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise ServerSetupError(f"socket path {self.path} is longer than the {_SUN_PATH_MAX} "
                                   "bytes an AF_UNIX address holds")
        gid = self._group_id(group) if group is not None else None
        self._handler = handler
        self._on_internal_error = on_internal_error
        self.max_frame_bytes = max_frame_bytes
        self.max_clients = max_clients
        self.max_requests_per_poll = max_requests_per_poll
        self.max_outbuf_bytes = max_outbuf_bytes
        self.io_chunk_bytes = io_chunk_bytes
        self.permitted_uids = frozenset(permitted_uids or ())
        self.permitted_gids = frozenset(permitted_gids or ())
        self.allow_own_uid = allow_own_uid
        self.allow_root = allow_root
        self._own_uid = os.getuid()
        self._clients: dict[int, _Client] = {}
        self._next_client_id = 1
        self._rotation = 0
        self._carry = PollStats()  # what push() did between polls, reported by the next poll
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

    # -- public --------------------------------------------------------------------------------

    @property
    def peers(self) -> list[Peer]:
        """The connected peers (those being closed included)."""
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
        self._enqueue(client, encode_frame(reply), self._carry)
        return not client.dead

    def poll(self, budget_s: float) -> PollStats:
        """Accept, read, dispatch and write, never blocking, and dispatch nothing once
        ``budget_s`` has passed since the call. Returns what it did."""
        if self._closed:
            raise ServerClosedError("the command server is closed")
        start = time.perf_counter()
        deadline = start + budget_s
        stats, self._carry = self._carry, PollStats()
        events = self._selector.select(0)
        readable = []
        for key, _mask in events:
            if key.data is None:
                readable.extend(self._accept(stats))  # a new client may have sent already
            else:
                readable.append(key.data)
        for client in readable:
            if not client.dead:
                self._read(client, stats)
        self._dispatch(deadline, stats)
        for client in list(self._clients.values()):
            self._write(client, stats)
        stats.elapsed_s = time.perf_counter() - start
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

    def _accept(self, stats: PollStats) -> list[_Client]:
        accepted: list[_Client] = []
        for _ in range(_ACCEPTS_PER_POLL):
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNABORTED, EMFILE...: nothing to do for it this poll
                break
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients:
                frame = encode_frame(error_reply(
                    None, "too_many_clients",
                    f"stewartd serves at most {self.max_clients} connections; try again later"))
                try:
                    stats.bytes_out += sock.send(frame, socket.MSG_NOSIGNAL)
                except OSError:
                    pass
                sock.close()
                stats.rejected += 1
                stats.errors += 1
                continue
            client_id = self._next_client_id
            self._next_client_id += 1
            client = _Client(sock, _peer_credentials(sock, client_id),
                             FrameDecoder(self.max_frame_bytes))
            self._clients[client_id] = client
            self._selector.register(sock, selectors.EVENT_READ, client)
            stats.accepted += 1
            accepted.append(client)
        return accepted

    def _read(self, client: _Client, stats: PollStats) -> None:
        # Hold back a client that has a full frame's worth of undispatched bytes: the rest waits
        # in the kernel, and the client's own send blocks.
        if client.eof or client.closing or client.decoder.buffered >= self.max_frame_bytes + 4:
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
        client.decoder.append(data)

    def _dispatch(self, deadline: float, stats: PollStats) -> None:
        clients = list(self._clients.values())
        if not clients:
            return
        self._rotation = (self._rotation + 1) % len(clients)
        ready = clients[self._rotation:] + clients[:self._rotation]
        while ready:
            still_ready = []
            for client in ready:
                if stats.requests >= self.max_requests_per_poll or time.perf_counter() >= deadline:
                    return
                if client.dead or client.closing:
                    continue
                try:
                    obj = client.decoder.next_frame()
                except FrameTooLarge as err:
                    self._refuse_stream(client, "frame_too_large", str(err), stats)
                    continue
                except BadFrame as err:
                    self._refuse_stream(client, "bad_frame", str(err), stats)
                    continue
                if obj is None:
                    if client.eof:  # all it sent is answered (a partial frame is discarded)
                        self._start_closing(client, "disconnected")
                    continue
                stats.requests += 1
                self._enqueue(client, self._answer(client, obj, stats), stats)
                still_ready.append(client)
            ready = still_ready

    def _answer(self, client: _Client, obj: dict, stats: PollStats) -> bytes:
        """The encoded reply to one decoded request; never raises for the client's sake."""
        try:
            request_id, cmd, args = parse_request(obj)
        except RequestError as err:
            stats.errors += 1
            return encode_frame(error_reply(err.request_id, err.code, err.message, err.field))
        peer = client.peer
        if type(args).moves and not self.is_permitted(peer):
            stats.errors += 1
            open_to_all = ", ".join(name for name, model in COMMANDS.items() if not model.moves)
            return encode_frame(error_reply(
                request_id, "permission_denied",
                f"{cmd} moves the platform, and uid {peer.uid} (gid {peer.gid}) is not permitted "
                f"to move it ({open_to_all} are open to every user of the socket)"))
        try:
            result = self._handler(cmd, args, peer)
            if isinstance(result, Deferred):  # answered later by complete() or fail()
                result.client_id, result.request_id, result.cmd = peer.client_id, request_id, cmd
                return b""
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
        except Exception as exc:  # the loop must not die of a request
            stats.errors += 1
            if self._on_internal_error is not None:
                try:
                    self._on_internal_error(cmd, exc, peer)
                except Exception:
                    pass
            return encode_frame(error_reply(
                request_id, "internal_error",
                f"stewartd failed on {cmd}: {type(exc).__name__}: {_short(str(exc), 200)}"))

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
        """A frame that cannot be decoded: say so, then close the connection (its stream is out
        of step)."""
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
                # about the connection, not a request
                error = message.get("error")
                _raise_for(error if isinstance(error, Mapping) else {"code": "bad_reply"})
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
