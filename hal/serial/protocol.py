"""The serial board protocol, version 1: frames, their encoding and a resynchronising reader.

Every frame is ``body + CRC-16`` (CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, over
the body, big-endian), COBS-encoded and followed by one 0x00 byte. COBS leaves no 0x00 inside a
frame, so a reader that loses its place (noise, a dropped byte, a reconnect) finds the next
frame at the next 0x00: resynchronisation is unambiguous, and a corrupted frame fails its CRC
instead of being misread. All integers are big-endian.

| frame | direction | body |
|---|---|---|
| hello request ``?`` | host -> board | type |
| hello ``H`` | board -> host | type, protocol version (1 byte), channel count (1), identity (UTF-8, up to 32 bytes) |
| sample ``S`` | board -> host | type, sequence (2), flags (1), board time in us (4), AD codes (12 bits each, two in three bytes) |
| command ``C`` | host -> board | type, sequence (2), flags (1: bit 0 dump valve open, bit 1 enable), six DA codes (12 bits, nine bytes) |

Sample flags: bit 0 the board's watchdog has nulled the valves, bit 1 an AD overrun, bit 2 a
command frame failed its CRC on the board. The sizes here are the ones ``hal.links`` budgets
(a test holds them equal).
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

PROTOCOL_VERSION = 1
HELLO_REQUEST, HELLO, SAMPLE, COMMAND = b"?", b"H", b"S", b"C"
MAX_FRAME_BYTES = 512  #: a COBS frame longer than this is noise, not a frame
MAX_IDENTITY_BYTES = 32
FLAG_DUMP, FLAG_ENABLE = 0x01, 0x02
FLAG_WATCHDOG, FLAG_AD_OVERRUN, FLAG_COMMAND_CRC = 0x01, 0x02, 0x04
#: a sample frame's body before its codes: type, sequence, flags, board time (us)
SAMPLE_HEAD = struct.Struct(">cHBI")
#: a command frame's body before its codes: type, sequence, flags
COMMAND_HEAD = struct.Struct(">cHB")
CRC_BYTES = 2


class ProtocolError(ValueError):
    """A frame that decodes but says something impossible (wrong length, unknown type)."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (``binascii.crc_hqx`` with initial value 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any 0x00 (the delimiter not added)."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """The inverse of :func:`cobs_encode`; ``ValueError`` for a malformed encoding."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError("a zero byte inside a COBS frame")
        end = i + code
        block = data[i + 1:end]
        if len(block) != code - 1:
            raise ValueError("a COBS block runs past the frame's end")
        if 0 in block:
            raise ValueError("a zero byte inside a COBS frame")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def frame(body: bytes) -> bytes:
    """A frame on the wire: COBS of ``body + CRC``, then 0x00."""
    return cobs_encode(body + crc16(body).to_bytes(CRC_BYTES, "big")) + b"\x00"


def pack_codes(codes: Sequence[int] | np.ndarray) -> bytes:
    """12-bit codes, two in three bytes (the first code in the high bits); an odd count ends
    in two bytes."""
    out = bytearray()
    it = [int(c) for c in codes]
    for k in range(0, len(it) - 1, 2):
        a, b = it[k], it[k + 1]
        out += bytes((a >> 4, (a & 0xF) << 4 | b >> 8, b & 0xFF))
    if len(it) % 2:
        a = it[-1]
        out += bytes((a >> 4, (a & 0xF) << 4))
    return bytes(out)


def unpack_codes(data: bytes, count: int) -> list[int]:
    codes = []
    for k in range(0, count - 1, 2):
        i = 3 * (k // 2)
        a, b, c = data[i], data[i + 1], data[i + 2]
        codes += [a << 4 | b >> 4, (b & 0xF) << 8 | c]
    if count % 2:
        i = 3 * (count // 2)
        codes.append(data[i] << 4 | data[i + 1] >> 4)
    return codes


def codes_bytes(count: int) -> int:
    return (count * 12 + 7) // 8


@dataclass(frozen=True)
class Hello:
    version: int
    channels: int
    identity: str


@dataclass(frozen=True)
class Sample:
    sequence: int
    flags: int
    board_time_us: int
    codes: tuple[int, ...]


@dataclass(frozen=True)
class Command:
    sequence: int
    flags: int
    codes: tuple[int, ...]


def encode_hello(identity: str, channels: int, version: int = PROTOCOL_VERSION) -> bytes:
    ident = identity.encode()[:MAX_IDENTITY_BYTES]
    return frame(HELLO + bytes((version, channels)) + ident)


def encode_sample(sequence: int, flags: int, board_time_us: int,
                  codes: Sequence[int] | np.ndarray) -> bytes:
    return frame(SAMPLE_HEAD.pack(SAMPLE, sequence & 0xFFFF, flags, board_time_us & 0xFFFFFFFF)
                 + pack_codes(codes))


def encode_command(sequence: int, flags: int, codes: Sequence[int] | np.ndarray) -> bytes:
    if len(codes) != 6:
        raise ValueError(f"a command carries six valve codes, not {len(codes)}")
    return frame(COMMAND_HEAD.pack(COMMAND, sequence & 0xFFFF, flags) + pack_codes(codes))


def decode_body(body: bytes, channels: int | None = None) -> Hello | Sample | Command | bytes:
    """A checked body (CRC removed) as :class:`Hello`, :class:`Sample` or :class:`Command`
    (or :data:`HELLO_REQUEST` itself)."""
    kind = body[:1]
    if kind == SAMPLE:
        if channels is None or len(body) != SAMPLE_HEAD.size + codes_bytes(channels):
            raise ProtocolError(f"sample frame of {len(body)} bytes; {channels} channels take "
                                f"{SAMPLE_HEAD.size + codes_bytes(channels or 0)}")
        _, seq, flags, t_us = SAMPLE_HEAD.unpack_from(body)
        return Sample(seq, flags, t_us, tuple(unpack_codes(body[SAMPLE_HEAD.size:], channels)))
    if kind == COMMAND:
        if len(body) != COMMAND_HEAD.size + codes_bytes(6):
            raise ProtocolError(f"command frame of {len(body)} bytes; it takes {COMMAND_HEAD.size + 9}")
        _, seq, flags = COMMAND_HEAD.unpack_from(body)
        return Command(seq, flags, tuple(unpack_codes(body[COMMAND_HEAD.size:], 6)))
    if kind == HELLO:
        if len(body) < 3:
            raise ProtocolError("hello frame too short")
        try:
            ident = body[3:].decode()
        except UnicodeDecodeError:
            raise ProtocolError("hello identity is not UTF-8") from None
        return Hello(body[1], body[2], ident)
    if kind == HELLO_REQUEST and len(body) == 1:
        return HELLO_REQUEST
    raise ProtocolError(f"unknown frame type {body[:1]!r}")


class FrameReader:
    """Frames from a byte stream, resynchronising at every 0x00: ``feed`` returns the checked
    bodies of the complete frames, and counts what it threw away (``crc_errors``,
    ``cobs_errors``, ``oversize``) instead of raising; a partial frame waits for more bytes."""

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES):
        self.max_frame_bytes = max_frame_bytes
        self._buf = bytearray()
        self._skipping = False  # inside an oversize frame: drop until its delimiter
        self.crc_errors = self.cobs_errors = self.oversize = 0

    def feed(self, data: bytes) -> list[bytes]:
        bodies: list[bytes] = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._take(data[start:])
                return bodies
            self._take(data[start:end])
            if self._skipping:
                self._skipping = False
            elif self._buf:
                body = self._check(bytes(self._buf))
                if body is not None:
                    bodies.append(body)
            self._buf.clear()
            start = end + 1

    def _take(self, piece: bytes) -> None:
        if self._skipping or not piece:
            return
        if len(self._buf) + len(piece) > self.max_frame_bytes:
            self.oversize += 1
            self._buf.clear()
            self._skipping = True
            return
        self._buf += piece

    def _check(self, raw: bytes) -> bytes | None:
        try:
            decoded = cobs_decode(raw)
        except ValueError:
            self.cobs_errors += 1
            return None
        if len(decoded) < 3 or crc16(decoded[:-2]) != int.from_bytes(decoded[-2:], "big"):
            self.crc_errors += 1
            return None
        return decoded[:-2]
