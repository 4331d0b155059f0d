"""A serial DAQ board emulator: the SIL plant behind the serial protocol, paced like the wire.

A pseudo-terminal moves bytes instantly; a UART at ``baud_rate`` does not. The emulator holds
every frame for the time its bytes take on the line (10 bits a byte, the frame sizes of
:mod:`hal.serial.protocol`), and a frame to the host also for a USB adapter's latency timer
(``usb_latency_s``), so the host sees the timing of the real link: a command frame arrives
its wire time after the host wrote it, the board samples then, and the sample arrives its own
wire time (plus the adapter's latency) later. The plant (:class:`hal.sil.HydraulicPlant`) runs
on the board's clock, in real time, one control period a step; a command sets the valve volts
from the moment it is taken. The board's watchdog nulls the valves when no command has come
for ``io.watchdog_s`` and says so in the sample flags until the next command.

Fault injection (``faults``, each ``(kind, at_s, duration_s)`` on the board's clock): ``corrupt``
(sample frames fail their CRC), ``drop`` (no sample for a command), ``repeat`` (the sample
repeats the previous sequence number), ``stall`` (the board takes nothing and sends nothing;
the plant goes on and its watchdog acts), ``unplug`` (the device goes away: the pty's master
is closed, the host reads EIO).

Run it as a process with ``tools/board-emulator`` (it prints the device path to give
``stewartd --device``), or in a thread for tests (:meth:`BoardEmulator.run` with a stop event).
"""

from __future__ import annotations

import heapq
import os
import select
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

from hal.serial import protocol as p

FAULT_KINDS = ("corrupt", "drop", "repeat", "stall", "unplug")
BITS_PER_BYTE = 10  # a start bit, eight data bits, a stop bit


@dataclass(frozen=True)
class LinkFault:
    kind: str
    at_s: float
    duration_s: float = 0.0

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + max(self.duration_s, 1e-9) or (
            self.kind == "unplug" and t_s >= self.at_s)


def parse_fault(text: str) -> LinkFault:
    """``KIND:AT_S[+DURATION_S]`` (``corrupt:5+0.5``, ``unplug:12``)."""
    kind, _, when = text.partition(":")
    at, _, dur = when.partition("+")
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {text!r}: kind must be one of {', '.join(FAULT_KINDS)}")
    try:
        return LinkFault(kind, float(at), float(dur) if dur else 0.0)
    except ValueError:
        raise ValueError(f"fault {text!r}: expected KIND:AT_S[+DURATION_S]") from None


class BoardEmulator:
    """The board's side of a pseudo-terminal (see the module docstring). ``device`` is the
    path the host opens; ``link`` (optional) a symlink made to it."""

    def __init__(self, rig, *, seed: int = 0, baud_rate: int | None = None,
                 usb_latency_s: float = 0.0, faults=(), identity: str = "stewartd board emulator",
                 link: str | None = None, plant_overrides=None):
        from hal.sil.plant import HydraulicPlant

        self.rig = rig
        self.baud_rate = baud_rate or rig.board.serial.baud_rate
        self.usb_latency_s = float(usb_latency_s)
        self.faults = tuple(faults)
        self.identity = identity
        self.channels = rig.channel_layout.count
        io = rig.io
        self._ad_lo, self._ad_step, self._ad_max = io.ad_range_v[0], io.ad_step_v, 2**io.ad_bits - 1
        self._da_lo, self._da_step = io.da_range_v[0], io.da_step_v
        self.period_s = 1.0 / rig.loop.rate_hz
        self.watchdog_s = io.watchdog_s
        self.plant = HydraulicPlant(rig, seed=seed, overrides=plant_overrides)
        self.master, slave = os.openpty()
        tty.setraw(slave)  # the host's pyserial sets raw mode too; no echo before it does
        self._slave = slave
        self.device = os.ttyname(slave)
        self.link = link
        if link:
            try:
                os.unlink(link)
            except FileNotFoundError:
                pass
            os.symlink(self.device, link)
        self._reader = p.FrameReader()
        self._events: list[tuple[float, int, str, object]] = []  # (due, order, kind, data)
        self._order = 0
        self._valves = self.plant.null_bias_v()
        self._dump = False
        self._last_command_t = None
        self._watchdog = False
        self._seq = 0
        self._line_free_t = 0.0  # when the board-to-host line has sent what it was given
        self.samples = self.commands = self.hellos = 0
        self.unplugged = False
        #: (last command, valves nulled) board times of each watchdog trip
        self.watchdog_events: list[tuple[float, float]] = []
        self.on_watchdog = None  # called with the same two times

    # -- timing of the wire ----------------------------------------------------------------

    def wire_s(self, nbytes: int) -> float:
        return nbytes * BITS_PER_BYTE / self.baud_rate

    def _at(self, due: float, kind: str, data=None) -> None:
        self._order += 1
        heapq.heappush(self._events, (due, self._order, kind, data))

    def _fault(self, kind: str, t: float) -> bool:
        return any(f.kind == kind and f.active(t) for f in self.faults)

    # -- the board -----------------------------------------------------------------------------

    def _codes(self) -> list[int]:
        volts = self.plant.read()
        codes = np.clip(np.rint((volts - self._ad_lo) / self._ad_step), 0, self._ad_max)
        return codes.astype(int).tolist()

    def _send_to_host(self, t: float, frame: bytes) -> None:
        """Queue a frame on the board-to-host line: it starts when the line is free, and
        arrives its wire time (and the adapter's latency) later."""
        start = max(t, self._line_free_t)
        self._line_free_t = start + self.wire_s(len(frame))
        self._at(self._line_free_t + self.usb_latency_s, "deliver", frame)

    def _take(self, t: float, body: bytes) -> None:
        """A frame has arrived whole at the board (its wire time after the host sent it)."""
        try:
            msg = p.decode_body(body, self.channels)
        except p.ProtocolError:
            return
        if msg == p.HELLO_REQUEST:
            self.hellos += 1
            self._send_to_host(t, p.encode_hello(self.identity, self.channels))
            return
        if not isinstance(msg, p.Command):
            return
        self.commands += 1
        self._last_command_t = t
        self._watchdog = False
        self._valves = self._da_lo + self._da_step * np.asarray(msg.codes, dtype=float)
        self._dump = bool(msg.flags & p.FLAG_DUMP)
        if self._fault("drop", t):
            return
        self._seq = (self._seq + 1) & 0xFFFF
        seq = (self._seq - 1) & 0xFFFF if self._fault("repeat", t) else self._seq
        flags = p.FLAG_WATCHDOG if self._watchdog else 0
        frame = p.encode_sample(seq, flags, int(self.plant.time_s * 1e6), self._codes())
        if self._fault("corrupt", t):
            frame = frame[:3] + bytes([frame[3] ^ 0x5A or 0x01]) + frame[4:]
        self.samples += 1
        self._send_to_host(t, frame)

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Serve until ``stop`` is set, ``duration_s`` has passed, or the host-side fault
        ``unplug`` (then the device is gone)."""
        stop = stop or threading.Event()
        t0 = time.monotonic()
        plant_t = 0.0
        fd = self.master
        while not stop.is_set():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                break
            if self._fault("unplug", now):
                self.unplugged = True
                break
            # the plant on the board's clock, a period a step, the valves of the last command
            while plant_t + self.period_s <= now:
                if (self._last_command_t is not None and not self._watchdog
                        and plant_t - self._last_command_t > self.watchdog_s):
                    self._watchdog = True
                    self._valves = np.zeros(6)
                    self.watchdog_events.append((self._last_command_t, plant_t))
                    if self.on_watchdog is not None:
                        self.on_watchdog(self._last_command_t, plant_t)
                self.plant.step(self._valves, self.period_s, dump_open=self._dump)
                plant_t += self.period_s
            while self._events and self._events[0][0] <= now:
                _, _, kind, data = heapq.heappop(self._events)
                if kind == "deliver":
                    try:
                        os.write(fd, data)
                    except OSError:
                        break
                elif kind == "take":
                    self._take(now, data)
            due = min([plant_t + self.period_s] + ([self._events[0][0]] if self._events else []))
            ready, _, _ = select.select([fd], [], [], max(0.0, due - (time.monotonic() - t0)))
            if ready and not self._fault("stall", now):
                try:
                    data = os.read(fd, 4096)
                except OSError:  # the host closed the device: wait for it to come back
                    data = b""
                if data:
                    arrived = time.monotonic() - t0
                    for body in self._reader.feed(data):
                        # the frame's last byte would arrive its wire time after the first
                        self._at(arrived + self.wire_s(len(p.frame(body))),
                                 "take", body)
                else:
                    time.sleep(0.001)
            elif ready:  # stalled: the bytes are lost
                try:
                    os.read(fd, 4096)
                except OSError:
                    pass
        self.close()

    def close(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master = self._slave = -1
        if self.link:
            try:
                os.unlink(self.link)
            except OSError:
                pass
