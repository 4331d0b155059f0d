"""A CAN DAQ board emulator: the SIL plant behind the CAN protocol, paced at the bus bitrate.

A python-can ``virtual`` bus and a pseudo-terminal move frames instantly; a CAN bus does not.
The emulator keeps one timeline of the bus: every frame, the host's and the board's, holds it
for its worst-case bits (``hal.links.can_frame_bits``: stuffing and interframe space) at
``bitrate``, one after another, and is seen by its receiver when its last bit is on the wire.
So the host sees the timing of the real bus: its commands and trigger arrive their bus time
after it sent them, the board samples on the trigger, and the sample frames follow.

Transports (the board's side):

- ``virtual``: a python-can ``virtual`` bus channel in this process (tests:
  ``interface="virtual"`` on the host's side, the same channel name);
- ``slcan``: an SLCAN (Lawicel) adapter on a pseudo-terminal, as a CANable or a USBtin is: it
  answers ``C``, ``O``, ``L``, ``S0``-``S8``, ``V``, ``N`` with ``\\r``, takes ``tIIIL...``
  frames (answering ``z\\r``) and sends ``tIIIL...\\r`` frames; python-can's own ``slcan``
  interface is the client (``stewartd --backend can --can-interface slcan --device PTY``).

The board: a hello request is answered with a hello (protocol version, channel count, status,
identity) and re-arms a tripped watchdog; a trigger takes a sample and sends its frames with
the trigger's counter as their sequence; a command is applied when both of its frames have
come with one sequence. The watchdog (:mod:`hal.emulation`) nulls the valves when commands stop
and sends a status frame saying so.

Faults (``KIND:AT_S[+DURATION_S]`` on the board's clock): ``corrupt`` (a sample frame one byte
short: what a CAN controller would never pass, so the host's framing check must catch it),
``drop`` (no sample for a trigger), ``repeat`` (a sample frame sent twice), ``stall`` (the board
takes and sends nothing; its watchdog acts), ``unplug`` (the adapter goes away: the pty is
closed, or the board leaves the virtual bus; with a duration it comes back at its end, a new pty
at ``link`` or the same virtual channel, while the plant has gone on all along).
"""

from __future__ import annotations

import os
import select
import threading
import time
from typing import TYPE_CHECKING

from hal.can import protocol as p
from hal.emulation import EmulatedBoard
from hal.links import can_frame_bits

if TYPE_CHECKING:
    import can

SLCAN_BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
                  "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000}


class CanBoardEmulator(EmulatedBoard):
    """The board's side of a CAN bus (see the module docstring). ``device`` is the path the
    host opens (slcan) or the virtual channel's name."""

    def __init__(self, rig, *, transport: str = "virtual", channel: str = "stewartd-emulator",
                 seed: int = 0, bitrate: int | None = None, faults=(),
                 identity: str = "emul", link: str | None = None, plant_overrides=None,
                 initial_pose=None):
        super().__init__(rig, seed=seed, faults=faults, plant_overrides=plant_overrides,
                         initial_pose=initial_pose)
        c = rig.board.can
        self.bitrate = bitrate or c.bitrate
        self.ids = p.Ids.of(c.base_id, self.channels)
        self.identity = identity
        self.transport = transport
        self.link = link
        self._bus_free_t = 0.0
        self._command_part: dict[int, bytes] = {}  # the frames of a command waiting for its pair
        self.hellos = self.triggers = 0
        self._t0 = time.monotonic()
        self._bus: can.BusABC | None
        if transport == "virtual":
            import can

            self.device = channel
            self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            self.open = True
        elif transport == "slcan":
            self._bus = None
            self._open_pty(link)
            self._line = bytearray()
            self.open = False
        else:
            raise ValueError(f"transport {transport!r}: virtual or slcan")

    # -- the bus's timeline ----------------------------------------------------------------

    def bus_s(self, data_bytes: int) -> float:
        return can_frame_bits(data_bytes) / self.bitrate

    def _on_bus(self, t: float, data_bytes: int) -> float:
        """A frame queued at ``t``: when its last bit is on the bus."""
        start = max(t, self._bus_free_t)
        self._bus_free_t = start + self.bus_s(data_bytes)
        return self._bus_free_t

    def _to_host(self, t: float, can_id: int, data: bytes) -> None:
        self._at(self._on_bus(t, len(data)), "deliver", (can_id, data))

    # -- the board -------------------------------------------------------------------------

    def _status(self) -> int:
        return p.STATUS_WATCHDOG if self._watchdog else 0

    def _watchdog_tripped(self, last_command_t: float, t: float) -> None:
        self._to_host(t, self.ids.status, bytes((self._status(),)))

    def _take(self, t: float, can_id: int, data: bytes) -> None:
        """A frame from the host, whole on the bus at board time ``t``."""
        ids = self.ids
        if can_id == ids.hello_request:
            self.hellos += 1
            status = self._status()
            self._watchdog = False
            self._last_command_t = None  # re-armed by the next command
            self._to_host(t, ids.hello, p.encode_hello(self.channels, self.identity, status))
        elif can_id == ids.trigger and len(data) == 1:
            self.triggers += 1
            if self._fault("drop", t):
                return
            frames = p.encode_samples(data[0], self._codes())
            if self._fault("corrupt", t):
                frames[-1] = frames[-1][:-1]
            if self._fault("repeat", t):
                frames.insert(1, frames[0])
            sample_ids = list(ids.samples)
            if len(frames) > len(sample_ids):
                sample_ids.insert(1, sample_ids[0])
            for can_id_k, frame in zip(sample_ids, frames, strict=True):
                self._to_host(t, can_id_k, frame)
            self.samples += 1
        elif can_id in (ids.command1, ids.command2):
            self._command_part[can_id] = data
            first, second = self._command_part.get(ids.command1), self._command_part.get(ids.command2)
            if first is not None and second is not None:
                self._command_part.clear()
                try:
                    _, flags, codes = p.decode_command(first, second)
                except ValueError:
                    return  # frames of two cycles: not applied
                self._command(t, codes, bool(flags & p.FLAG_DUMP))

    # -- transports ------------------------------------------------------------------------

    def _deliver(self, can_id: int, data: bytes) -> None:
        if self._bus is not None:
            import can

            self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        elif self.open:
            try:
                os.write(self.master, f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode())
            except OSError:
                pass

    def _received(self, wait_s: float) -> list[tuple[int, bytes]]:
        """Frames from the host within ``wait_s``."""
        if self._bus is not None:
            msg = self._bus.recv(wait_s)
            out = []
            while msg is not None:
                if not msg.is_extended_id and not msg.is_remote_frame:
                    out.append((msg.arbitration_id, bytes(msg.data)))
                msg = self._bus.recv(0.0)
            return out
        ready, _, _ = select.select([self.master], [], [], wait_s)
        if not ready:
            return []
        try:
            chunk = os.read(self.master, 4096)
        except OSError:  # the host closed the device: wait for it to come back
            time.sleep(0.001)
            return []
        self._line += chunk
        out = []
        while b"\r" in self._line:
            line, _, rest = bytes(self._line).partition(b"\r")
            self._line = bytearray(rest)
            frame = self._slcan_command(line.decode("ascii", "replace"))
            if frame is not None:
                out.append(frame)
        return out

    def _slcan_command(self, line: str) -> tuple[int, bytes] | None:
        """One SLCAN command from the host: answered, and a frame if it sends one."""
        reply, frame = b"\r", None
        if line in ("O", "L"):
            self.open = True
        elif line == "C":
            self.open = False
        elif line in SLCAN_BITRATES:
            if SLCAN_BITRATES[line] != self.bitrate:
                reply = b"\a"  # this bus runs at one bitrate
        elif line == "V":
            reply = b"V1013\r"
        elif line == "N":
            reply = b"NEMU1\r"
        elif line.startswith("t") and len(line) >= 5 and self.open:
            try:
                can_id, n = int(line[1:4], 16), int(line[4])
                data = bytes.fromhex(line[5:5 + 2 * n])
                if len(data) != n:
                    raise ValueError
                frame, reply = (can_id, data), b"z\r"
            except ValueError:
                reply = b"\a"
        elif line:
            reply = b"\a"
        try:
            os.write(self.master, reply)
        except OSError:
            pass
        return frame

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Serve until ``stop`` is set, ``duration_s`` has passed, or the fault ``unplug``."""
        stop = stop or threading.Event()
        t0 = self._t0 = time.monotonic()
        while not stop.is_set():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                break
            link = self._link_step(now, t0, self._disconnect)
            if link is False:
                break
            if link:
                continue
            self._step_plant(now)
            for kind, data in self._due(now):
                if kind == "deliver":
                    self._deliver(*data)
                elif kind == "take":
                    self._take(now, *data)
            wait = max(0.0, self._next_due() - (time.monotonic() - t0))
            frames = self._received(wait)
            if frames and not self._fault("stall", now):
                arrived = time.monotonic() - t0
                for can_id, data in frames:
                    self._at(self._on_bus(arrived, len(data)), "take", (can_id, data))
        self.close()

    def _disconnect(self) -> None:
        """The adapter goes away: off the virtual bus, or its pty closed."""
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        self._close_pty()
        self.open = False

    def _replugged(self) -> None:
        """Plugged in again: on the same virtual channel, or a new pty at ``link``."""
        super()._replugged()
        self._command_part.clear()
        self._bus_free_t = 0.0
        if self.transport == "virtual":
            import can

            self._bus = can.Bus(interface="virtual", channel=self.device, receive_own_messages=False)
            self.open = True
        else:
            self._open_pty(self.link)
            self._line = bytearray()

    def close(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        self._close_pty()
