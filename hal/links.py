"""Link budgets of the board protocols: what a serial line or a CAN bus must carry each control
cycle, computed from the frame layouts (the wire format is the plant here: a link has a
bit rate, frames have a size, and a loop rate the link cannot carry is refused before anything
moves).

Serial (protocol version 1, COBS-framed, one sample frame from the board and one command frame
to it per cycle; 10 bits a byte on the wire: start, 8 data, stop):

- sample frame: type (1 byte), sequence (2), flags (1: watchdog, board faults), the board's
  timestamp in microseconds (4), the AD channels packed two 12-bit codes in three bytes, CRC-16
  (2); COBS adds one byte per 254 and the 0x00 delimiter one more;
- command frame: type (1), sequence (2), flags (1: dump valve, enable), six 12-bit valve codes
  (9), CRC-16 (2), COBS and delimiter.

The exchange is pipelined: the board takes its sample when a command arrives and sends it at
once; the host reads it at the start of its next cycle. The two frames travel on the two wires
of the line at once, so each direction needs its frame time within the period, and the
sample the controller uses is ``sample_delay_cycles`` old (one, or more where the frame and a
USB-serial adapter's latency timer take longer than a period: an FTDI holds what it receives
for its latency timer, 16 ms by default; set it to 1 ms, see the board docs). The SIL plant's
``sil.ad_delay_samples`` models the same delay, so tracking is compared at equal delay.

CAN (classical, 11-bit identifiers; per cycle one trigger frame from the host, the board's
sample frames, the host's command frames): worst-case bits of a frame with ``n`` data bytes,
bit stuffing included, and the 3-bit interframe space::

    bits(n) = 44 + 8 n + floor((34 + 8 n - 1) / 4) + 3

(Davis, Burns, Bril, Lukkien 2007, eq. 2, plus the interframe space). The host sends the
trigger of the next cycle with its commands; the board's samples follow the trigger. Layout
(``hal.can.protocol``, and its DBC file ``docs/stewartd-board.dbc``): trigger 1 byte (the
8-bit cycle counter); samples five 12-bit channels and a 4-bit sequence in 8 bytes (a last
partial frame in as many bytes as its bits need); commands valves 1-5 with a 4-bit sequence in
8 bytes, valve 6 with its sequence and 4 flag bits in 3.
CAN FD is not supported in this version (one FD frame would carry all 20 channels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hal.can import protocol as can_protocol
from hal.serial import protocol as serial_protocol
from hal.serial.protocol import codes_bytes

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

#: serial protocol version 1 (hal.serial.protocol): fixed bytes of a frame around its codes
SERIAL_SAMPLE_HEADER_BYTES = serial_protocol.SAMPLE_HEAD.size  # type, sequence, flags, time_us
SERIAL_COMMAND_HEADER_BYTES = serial_protocol.COMMAND_HEAD.size  # type, sequence, flags
SERIAL_CRC_BYTES = serial_protocol.CRC_BYTES
SERIAL_BITS_PER_BYTE = 10  # start, eight data bits, stop
VALVES = 6
CODE_BITS = 12
CAN_CHANNELS_PER_FRAME = can_protocol.CHANNELS_PER_FRAME  # 5 x 12 bits + a 4-bit sequence = 8 bytes
#: above this bus load, lower-priority traffic and retransmissions have no room left
CAN_LOAD_LIMIT = 0.7
#: the oldest sample a controller may use: one cycle of the pipelined exchange, one of an adapter
MAX_SAMPLE_DELAY_CYCLES = 2


#: bytes of so many 12-bit codes packed end to end (the serial protocol's, and CAN's)
packed_bytes = codes_bytes


def cobs_bytes(n: int) -> int:
    """Bytes on the wire of an ``n``-byte frame after COBS, with its 0x00 delimiter."""
    return n + math.ceil((n + 1) / 254) + 1


def serial_sample_frame_bytes(channels: int) -> int:
    return cobs_bytes(SERIAL_SAMPLE_HEADER_BYTES + packed_bytes(channels) + SERIAL_CRC_BYTES)


def serial_command_frame_bytes() -> int:
    return cobs_bytes(SERIAL_COMMAND_HEADER_BYTES + packed_bytes(VALVES) + SERIAL_CRC_BYTES)


def can_frame_bits(data_bytes: int) -> int:
    """Worst-case bits of a classical CAN frame (11-bit identifier) with its stuffing and the
    interframe space."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classical CAN frame carries 0 to 8 data bytes, not {data_bytes}")
    return 44 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4 + 3


def can_cycle_frames(channels: int) -> list[int]:
    """Data bytes of each frame of one cycle: trigger, samples, commands."""
    full, rest = divmod(channels, CAN_CHANNELS_PER_FRAME)
    samples = [8] * full + ([can_protocol.sample_bytes(rest)] if rest else [])
    return [1, *samples, 8, 3]


@dataclass(frozen=True)
class LinkBudget:
    """What one control cycle asks of a link, and whether it fits."""

    link: str  #: "serial 921600 baud" or "CAN 1000 kbit/s"
    rate_hz: float
    period_s: float
    #: the busiest direction's (serial) or the bus's (CAN) share of each period
    load: float
    limit: float  #: the share the link may take (margin for gaps, jitter, retransmission)
    max_rate_hz: float  #: the fastest loop the link carries within ``limit``
    #: how old the sample the controller uses is (cycles): 1 for a pipelined exchange whose
    #: sample arrives within the period, more where frame time and adapter latency exceed it
    sample_delay_cycles: int
    detail: dict[str, Any]

    @property
    def fits(self) -> bool:
        return self.load <= self.limit and self.sample_delay_cycles <= MAX_SAMPLE_DELAY_CYCLES

    @property
    def problem(self) -> str | None:
        """Why it does not fit, in an operator's words (None when it fits)."""
        if self.load > self.limit:
            return (f"{self.link} carries at most {self.max_rate_hz:.0f} Hz (load "
                    f"{self.load * 100:.0f} % of the {self.limit * 100:.0f} % it may take at "
                    f"{self.rate_hz:g} Hz)")
        if self.sample_delay_cycles > MAX_SAMPLE_DELAY_CYCLES:
            return (f"{self.link}: each sample would be {self.sample_delay_cycles} cycles old at "
                    f"{self.rate_hz:g} Hz (at most {MAX_SAMPLE_DELAY_CYCLES}); a USB adapter's "
                    "latency timer must be 1 ms")
        return None

    def describe(self) -> str:
        verdict = "fits" if self.fits else "DOES NOT FIT"
        return (f"{self.link} at {self.rate_hz:g} Hz: load {self.load * 100:.1f} % (limit "
                f"{self.limit * 100:.0f} %), carries up to {self.max_rate_hz:.0f} Hz, sample "
                f"{self.sample_delay_cycles} cycle(s) old: {verdict}")


def serial_budget(channels: int, baud: int, rate_hz: float, usb_latency_s: float = 0.0,
                  limit: float = 0.8) -> LinkBudget:
    """The serial line at ``baud`` for a board of ``channels`` AD channels: each direction's
    frame within ``limit`` of the period (80 %: the UART's gaps and the board's jitter)."""
    sample_b, command_b = serial_sample_frame_bytes(channels), serial_command_frame_bytes()
    t_sample = sample_b * SERIAL_BITS_PER_BYTE / baud
    t_command = command_b * SERIAL_BITS_PER_BYTE / baud
    period = 1.0 / rate_hz
    busiest = max(t_sample, t_command)
    name = f"serial {baud} baud" + (f", USB latency {usb_latency_s * 1e3:g} ms" if usb_latency_s else "")
    return LinkBudget(name, rate_hz, period, busiest * rate_hz, limit, limit / busiest,
                      max(1, math.ceil((t_sample + usb_latency_s) / period - 1e-9)),
                      {"sample_frame_bytes": sample_b, "command_frame_bytes": command_b,
                       "sample_frame_s": t_sample, "command_frame_s": t_command,
                       "usb_latency_s": usb_latency_s})


def can_budget(channels: int, bitrate: int, rate_hz: float, limit: float = CAN_LOAD_LIMIT) -> LinkBudget:
    """A classical CAN bus at ``bitrate`` for a board of ``channels`` AD channels: the bus load
    within ``limit`` (70 %)."""
    frames = can_cycle_frames(channels)
    bits = [can_frame_bits(n) for n in frames]
    cycle = sum(bits) / bitrate
    period = 1.0 / rate_hz
    # the host's commands and the next trigger go out together; the samples follow the trigger
    sample_path = cycle
    return LinkBudget(f"CAN {bitrate // 1000} kbit/s", rate_hz, period, cycle * rate_hz, limit,
                      limit / cycle, max(1, math.ceil(sample_path / period - 1e-9)),
                      {"frames_per_cycle": len(frames), "data_bytes": frames,
                       "bits_per_cycle": sum(bits), "bus_time_s": cycle})


def budget_for(rig: RigConfig, backend: str | None = None) -> tuple[LinkBudget, str] | None:
    """The link budget of the rig's board (``board.backend``, or ``backend``) at the loop rate,
    with the config key a refusal names; None for a board without a link (sil)."""
    name = backend or rig.board.backend
    channels, rate = rig.channel_layout.count, rig.loop.rate_hz
    if name == "serial":
        s = rig.board.serial
        return serial_budget(channels, s.baud_rate, rate, s.usb_latency_s), "board.serial.baud_rate"
    if name == "can":
        return can_budget(channels, rig.board.can.bitrate, rate), "board.can.bitrate"
    return None
