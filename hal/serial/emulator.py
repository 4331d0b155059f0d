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
the plant goes on and its watchdog acts), ``unplug`` (the device goes away: the pty is closed,
the host reads EIO, and ``link`` is removed; with a duration, a new pty comes back at its end,
``link`` pointing to it, while the plant has gone on all along).

Run it as a process with ``tools/board-emulator`` (it prints the device path to give
``stewartd --device``), or in a thread for tests (:meth:`BoardEmulator.run` with a stop event).
"""

from __future__ import annotations

import os
import select
import threading
import time

from hal.emulation import FAULT_KINDS, EmulatedBoard, LinkFault, parse_fault
from hal.serial import protocol as p

__all__ = ["FAULT_KINDS", "BITS_PER_BYTE", "BoardEmulator", "LinkFault", "parse_fault"]

BITS_PER_BYTE = 10  # a start bit, eight data bits, a stop bit


class BoardEmulator(EmulatedBoard):
    """The board's side of a pseudo-terminal (see the module docstring). ``device`` is the
    path the host opens; ``link`` (optional) a symlink made to it."""

    def __init__(self, rig, *, seed: int = 0, baud_rate: int | None = None,
                 usb_latency_s: float = 0.0, faults=(), identity: str = "stewartd board emulator",
                 link: str | None = None, plant_overrides=None, initial_pose=None):
        super().__init__(rig, seed=seed, faults=faults, plant_overrides=plant_overrides,
                         initial_pose=initial_pose)
        self.baud_rate = baud_rate or rig.board.serial.baud_rate
        self.usb_latency_s = float(usb_latency_s)
        self.identity = identity
        self.link = link
        self._open_pty(link)
        self._reader = p.FrameReader()
        self._seq = 0
        self._line_free_t = 0.0  # when the board-to-host line has sent what it was given
        self.hellos = 0

    # -- timing of the wire ----------------------------------------------------------------

    def wire_s(self, nbytes: int) -> float:
        return nbytes * BITS_PER_BYTE / self.baud_rate

    # -- the board -----------------------------------------------------------------------------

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
        self._command(t, msg.codes, bool(msg.flags & p.FLAG_DUMP))
        if self._fault("drop", t):
            return
        self._seq = (self._seq + 1) & 0xFFFF
        seq = (self._seq - 1) & 0xFFFF if self._fault("repeat", t) else self._seq
        flags = p.FLAG_WATCHDOG if self._watchdog else 0
        frame = p.encode_sample(seq, flags, int(t * 1e6) & 0xFFFFFFFF, self._codes())  # its clock, in us
        if self._fault("corrupt", t):
            frame = frame[:3] + bytes([frame[3] ^ 0x5A or 0x01]) + frame[4:]
        self.samples += 1
        self._send_to_host(t, frame)

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Serve until ``stop`` is set, ``duration_s`` has passed, or the host-side fault
        ``unplug`` (then the device is gone)."""
        stop = stop or threading.Event()
        t0 = time.monotonic()
        fd = self.master
        while not stop.is_set():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                break
            link = self._link_step(now, t0, self._close_pty)
            if link is False:
                break
            if link:
                continue
            fd = self.master  # (a new pty after a replug)
            self._step_plant(now)  # the plant on the board's clock, the last command's valves
            for kind, data in self._due(now):
                if kind == "deliver":
                    try:
                        os.write(fd, data)
                    except OSError:
                        break
                elif kind == "take":
                    self._take(now, data)
            ready, _, _ = select.select([fd], [], [], max(0.0, self._next_due() - (time.monotonic() - t0)))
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

    def _replugged(self) -> None:
        """Plugged in again: a new pty at ``link``, a line with nothing on it."""
        super()._replugged()
        self._open_pty(self.link)
        self._reader = p.FrameReader()
        self._line_free_t = 0.0

    def close(self) -> None:
        self._close_pty()
