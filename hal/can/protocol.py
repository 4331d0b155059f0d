"""The CAN board protocol, version 1: classical CAN, 11-bit identifiers, one board per
``base_id`` (``board.can.base_id``); every signal little-endian (Intel), bit 0 the first.

Per control cycle (the budget is ``hal.links.can_budget``):

| frame | identifier | from | bytes | signals (bit: width) |
|---|---|---|---:|---|
| trigger | base | host | 1 | cycle counter (0: 8) |
| sample k (k = 0, 1, ...) | base + 1 + k | board | 8 (the last: fewer) | sequence (0: 4), then AD channels 5k ... 5k + 4 (4 + 12 j: 12) |
| command 1 | base + 1 + S | host | 8 | sequence (0: 4), valves 1-5 (4 + 12 j: 12) |
| command 2 | base + 2 + S | host | 3 | sequence (0: 4), flags (4: 4; bit 0 dump valve open, bit 1 enable), valve 6 (8: 12) |
| hello request | base + 3 + S | host | 0 | (none: the host asks who is there, at open) |
| hello | base + 4 + S | board | 8 | protocol version (0: 8), AD channels (8: 8), status (16: 8), identity (24: 40, five ASCII bytes) |
| status | base + 5 + S | board | 1 | status (0: 8; bit 0 watchdog tripped, bit 1 board fault) |

S is the number of sample frames, ``ceil(channels / 5)``. The 4-bit sequence of every frame of
a cycle is the trigger's counter mod 16, so a receiver knows which frames belong together. The
board takes its sample on the trigger and sends its sample frames at once; it applies a
command when both its frames have come with the same sequence; without a command for
``io.watchdog_s`` it nulls the valves and opens the dump valve, and sends a status frame with
the watchdog bit set; it sends one whenever its status changes (not every cycle: the budget
counts the per-cycle frames only), and its status is in every hello. A tripped watchdog stays
tripped until the next hello request (the host's reopen). Hello and status frames carry no
sequence.

:func:`dbc_text` writes this layout as a DBC file (``docs/stewartd-board.dbc`` for the
reference rigs' 20 channels at base 0x100); a test decodes frames recorded from a python-can bus
with cantools against that file, so the document and the wire cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PROTOCOL_VERSION = 1
CHANNELS_PER_FRAME = 5
CODE_BITS = 12
SEQ_BITS = 4
FLAG_DUMP, FLAG_ENABLE = 0x1, 0x2
STATUS_WATCHDOG, STATUS_FAULT = 0x1, 0x2
IDENTITY_BYTES = 5
VALVES = 6


def sample_frames(channels: int) -> int:
    return math.ceil(channels / CHANNELS_PER_FRAME)


@dataclass(frozen=True)
class Ids:
    """The identifiers of one board."""

    trigger: int
    samples: tuple[int, ...]
    command1: int
    command2: int
    hello_request: int
    hello: int
    status: int

    @classmethod
    def of(cls, base_id: int, channels: int) -> Ids:
        s = sample_frames(channels)
        ids = cls(base_id, tuple(base_id + 1 + k for k in range(s)), base_id + 1 + s,
                  base_id + 2 + s, base_id + 3 + s, base_id + 4 + s, base_id + 5 + s)
        if ids.status > 0x7FF:
            raise ValueError(f"base_id {base_id:#x} leaves no room for {s + 6} 11-bit identifiers")
        return ids

    def from_board(self) -> tuple[int, ...]:
        """The identifiers the board sends (the host's receive filter)."""
        return (*self.samples, self.hello, self.status)


@dataclass(frozen=True)
class Hello:
    version: int
    channels: int
    status: int
    identity: str


def encode_hello(channels: int, identity: str, status: int = 0,
                 version: int = PROTOCOL_VERSION) -> bytes:
    ident = identity.encode("ascii", "replace")[:IDENTITY_BYTES].ljust(IDENTITY_BYTES, b" ")
    return bytes((version & 0xFF, channels & 0xFF, status & 0xFF)) + ident


def decode_hello(data: bytes) -> Hello:
    if len(data) != 3 + IDENTITY_BYTES:
        raise ValueError(f"a hello frame has {3 + IDENTITY_BYTES} bytes, not {len(data)}")
    return Hello(data[0], data[1], data[2], data[3:].decode("ascii", "replace").rstrip())


def _pack(fields: list[tuple[int, int]], nbytes: int) -> bytes:
    """(value, width) fields from bit 0 up, little-endian."""
    value, shift = 0, 0
    for v, width in fields:
        if not 0 <= v < 1 << width:
            raise ValueError(f"{v} does not fit in {width} bits")
        value |= v << shift
        shift += width
    return value.to_bytes(nbytes, "little")


def _unpack(data: bytes, widths: list[int]) -> list[int]:
    value = int.from_bytes(data, "little")
    out = []
    for width in widths:
        out.append(value & ((1 << width) - 1))
        value >>= width
    return out


def sample_bytes(n_codes: int) -> int:
    """Data bytes of a sample frame of ``n_codes`` channels (a 4-bit sequence, 12 bits each)."""
    return math.ceil((SEQ_BITS + CODE_BITS * n_codes) / 8)


def encode_trigger(counter: int) -> bytes:
    return bytes((counter & 0xFF,))


def encode_samples(sequence: int, codes) -> list[bytes]:
    """The sample frames' data for all AD codes, in order."""
    codes = [int(c) for c in codes]
    out = []
    for k in range(0, len(codes), CHANNELS_PER_FRAME):
        part = codes[k:k + CHANNELS_PER_FRAME]
        out.append(_pack([(sequence & 0xF, SEQ_BITS)] + [(c, CODE_BITS) for c in part],
                         sample_bytes(len(part))))
    return out


def decode_sample(data: bytes, n_codes: int) -> tuple[int, list[int]]:
    """(sequence, codes) of one sample frame carrying ``n_codes`` channels."""
    if len(data) != sample_bytes(n_codes):
        raise ValueError(f"a sample frame of {n_codes} channels has {sample_bytes(n_codes)} "
                         f"bytes, not {len(data)}")
    seq, *codes = _unpack(data, [SEQ_BITS] + [CODE_BITS] * n_codes)
    return seq, codes


def encode_command(sequence: int, flags: int, codes) -> tuple[bytes, bytes]:
    codes = [int(c) for c in codes]
    if len(codes) != VALVES:
        raise ValueError(f"a command carries six valve codes, not {len(codes)}")
    seq = sequence & 0xF
    first = _pack([(seq, SEQ_BITS)] + [(c, CODE_BITS) for c in codes[:5]], 8)
    second = _pack([(seq, SEQ_BITS), (flags & 0xF, 4), (codes[5], CODE_BITS)], 3)
    return first, second


def decode_command(first: bytes, second: bytes) -> tuple[int, int, list[int]]:
    """(sequence, flags, six codes); raises ValueError for frames of two cycles."""
    s1, *codes = _unpack(first, [SEQ_BITS] + [CODE_BITS] * 5)
    s2, flags, last = _unpack(second, [SEQ_BITS, 4, CODE_BITS])
    if s1 != s2:
        raise ValueError(f"command frames of two cycles (sequence {s1} and {s2})")
    return s1, flags, [*codes, last]


def dbc_text(channels: int, base_id: int, channel_names=None) -> str:
    """The layout as a DBC file (board node ``BOARD``, host node ``HOST``)."""
    ids = Ids.of(base_id, channels)
    names = list(channel_names) if channel_names is not None else [f"ad{k}" for k in range(channels)]
    lines = ['VERSION "stewartd CAN board protocol 1"', "", "NS_ :", "", "BS_:", "",
             "BU_: HOST BOARD", ""]

    def message(can_id, name, size, sender, signals):
        lines.append(f"BO_ {can_id} {name}: {size} {sender}")
        for sig, start, width, receiver in signals:
            lines.append(f" SG_ {sig} : {start}|{width}@1+ (1,0) [0|{(1 << width) - 1}] \"\" {receiver}")
        lines.append("")

    message(ids.trigger, "trigger", 1, "HOST", [("cycle_counter", 0, 8, "BOARD")])
    for k, can_id in enumerate(ids.samples):
        part = names[k * CHANNELS_PER_FRAME:(k + 1) * CHANNELS_PER_FRAME]
        sigs = [("sequence", 0, SEQ_BITS, "HOST")]
        sigs += [(f"{n}_code", SEQ_BITS + CODE_BITS * j, CODE_BITS, "HOST") for j, n in enumerate(part)]
        message(can_id, f"sample_{k}", sample_bytes(len(part)), "BOARD", sigs)
    message(ids.command1, "command_1", 8, "HOST",
            [("sequence", 0, SEQ_BITS, "BOARD")]
            + [(f"valve{j + 1}_code", SEQ_BITS + CODE_BITS * j, CODE_BITS, "BOARD") for j in range(5)])
    message(ids.command2, "command_2", 3, "HOST",
            [("sequence", 0, SEQ_BITS, "BOARD"), ("flags", 4, 4, "BOARD"),
             ("valve6_code", 8, CODE_BITS, "BOARD")])
    message(ids.hello_request, "hello_request", 0, "HOST", [])
    message(ids.hello, "hello", 8, "BOARD",
            [("protocol_version", 0, 8, "HOST"), ("channels", 8, 8, "HOST"),
             ("status", 16, 8, "HOST"), ("identity", 24, 8 * IDENTITY_BYTES, "HOST")])
    message(ids.status, "status", 1, "BOARD", [("status", 0, 8, "HOST")])
    lines.append('CM_ "The stewartd CAN DAQ board (hal/can/protocol.py): a trigger a cycle, the '
                 'board\'s samples, the host\'s commands; 12-bit codes, a 4-bit sequence; hello and status '
                 'frames at open and on a change of the board\'s status.";')
    return "\n".join(lines) + "\n"
