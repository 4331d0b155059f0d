"""Framing: length-prefixed msgpack frames, decoded with bounded parsing.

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
the edge, as operators give them (SI inside, degrees only at the edges); the daemon converts
once.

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

"""


from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

from stewartd.errors import StewartdError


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



# ---------------------------------------------------------------------------------------------
# Framing

#: The length prefix of every frame, on the sockets and in telemetry files.
PREFIX = struct.Struct(">I")
MAX_PAYLOAD_BYTES = 0xFFFFFFFF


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
    return frame_bytes(msgpack.packb(dict(obj), use_bin_type=True, default=_to_msgpack))


def frame_bytes(payload: bytes) -> bytes:
    """The frame of an encoded payload: its length prefix, then the payload."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise FrameTooLarge(len(payload), MAX_PAYLOAD_BYTES)
    return PREFIX.pack(len(payload)) + payload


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

    def __init__(self, max_frame_bytes: int, limits: Limits | None = None):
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
        (length,) = PREFIX.unpack_from(buf, 0)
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


