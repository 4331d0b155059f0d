"""The serial DAQ board behind ``hal.base.Board`` (backend name ``serial``), over pyserial.

Open: the port at ``board.serial.baud_rate``, non-blocking; a hello request, and the board's
hello within ``HELLO_TIMEOUT_S``: its protocol version must be this driver's and its channel
count the rig's layout, else the board is refused naming what was expected and what came.

The exchange is pipelined (``hal.links``): each :meth:`write` sends a command frame, on which
the board takes a sample and sends it; :meth:`read` returns the newest sample that has arrived,
waiting at most ``read_timeout_s`` (half a period) for one newer than the last it returned.
With no command out, while INACTIVE or before the first command since the board was opened
(``reset``'s reopen), a read asks for a sample with a command at null whose enable bit is clear
(the valves are at null then anyway); once a command is in force a read never sends one.
Never an old sample twice: a read with nothing new by then raises ``BoardTimeout``. A CRC or
framing error, a sequence number that skips, repeats or goes back, a frame that makes no sense,
the board's own watchdog flag and a vanished device raise ``BoardIOError`` with what happened;
the loop latches ``board_io`` and nulls the valves. ``link_errors`` counts each kind.
An open that fails (no device, no hello, the wrong board) leaves no port behind: ``reset``'s
reopen (``Board.reopen``) tries again within ``board.reopen_timeout_s`` and then leaves the
board gone, where read and write raise ``BoardGone``.

AD codes to volts and volts to DA codes by the rig's converter ranges (``io``); calibration
per channel is the channel map's.
"""

from __future__ import annotations

import os
import select
import time
from typing import Any

import numpy as np

from hal.base import Board, BoardIOError, BoardState, BoardTimeout
from hal.codes import Codes
from hal.serial import protocol as p

HELLO_TIMEOUT_S = 0.5
SYSFS = "/sys"


def usb_latency_timer_s(device: str, sysfs: str = SYSFS) -> float | None:
    """The latency timer of the USB-serial adapter behind ``device`` (an FTDI's
    ``/sys/bus/usb-serial/devices/ttyUSB0/latency_timer``, in ms), or None when the device is
    not such an adapter (a native UART, a pseudo-terminal, another OS)."""
    name = os.path.basename(os.path.realpath(device))
    try:
        with open(os.path.join(sysfs, "bus/usb-serial/devices", name, "latency_timer")) as f:
            return int(f.read().strip()) / 1000.0
    except (OSError, ValueError):
        return None


class SerialBoard(Board):
    name = "serial"

    def __init__(self, rig, device: str | None = None, baud_rate: int | None = None,
                 sysfs: str = SYSFS):
        super().__init__(rig)
        self._sysfs = sysfs
        #: the adapter's latency timer found at open (None: not a USB-serial adapter)
        self.usb_latency_s: float | None = None
        s = rig.board.serial
        self.device = device or s.device
        self.baud_rate = baud_rate or s.baud_rate
        self._conv = Codes(rig.io)
        self.identity: str | None = None
        self.link_errors = {"crc": 0, "framing": 0, "sequence": 0, "timeouts": 0, "watchdog": 0}
        self._port: Any = None  # a serial.Serial once open (pyserial has no type stubs)
        self._reader = p.FrameReader()
        self._seq_out = 0
        self._last_seq: int | None = None
        self._newest: p.Sample | None = None
        self._fresh = False
        self._outstanding = False  # a command is out whose sample has not been read
        self._commanded = False  # a command has been written since the board was opened
        self._null_codes = self._conv.da_codes(np.zeros(6))

    # -- hooks -----------------------------------------------------------------------------

    def _open(self) -> None:
        import serial  # pyserial

        from hal.links import serial_budget

        latency = usb_latency_timer_s(self.device, self._sysfs)
        if latency is not None:
            budget = serial_budget(self.channels, self.baud_rate, self.rig.loop.rate_hz, latency)
            if not budget.fits:
                raise BoardIOError(
                    f"serial: {self.device}'s USB adapter holds input for {latency * 1e3:g} ms "
                    f"(its latency timer): {budget.problem}. Set it to 1 ms: echo 1 > "
                    f"/sys/bus/usb-serial/devices/{os.path.basename(os.path.realpath(self.device))}"
                    "/latency_timer, or the udev rule in docs/serial-board.md")
        self.usb_latency_s = latency

        try:
            self._port = serial.Serial(self.device, self.baud_rate, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError) as err:
            raise BoardIOError(f"serial: cannot open {self.device}: {err}") from None
        self._reader = p.FrameReader()
        try:
            self._port.reset_input_buffer()
            self._send(p.frame(p.HELLO_REQUEST))
            hello = self._wait_hello()
        except BoardIOError:
            self._close()  # never a port left half open: the board is closed or open
            raise
        except (serial.SerialException, OSError) as err:
            self._close()
            raise BoardIOError(f"serial: cannot open {self.device}: {err}") from None
        expected = f"protocol {p.PROTOCOL_VERSION} with {self.channels} AD channels"
        if hello.version != p.PROTOCOL_VERSION or hello.channels != self.channels:
            self._close()
            raise BoardIOError(f"serial: the board on {self.device} ({hello.identity!r}) speaks "
                               f"protocol {hello.version} with {hello.channels} AD channels; "
                               f"expected {expected} (io.ad_channels)")
        self.identity = hello.identity
        self._last_seq = None
        self._newest = None
        self._outstanding = self._commanded = False

    def _wait_hello(self) -> p.Hello:
        deadline = time.monotonic() + HELLO_TIMEOUT_S
        while True:
            for body in self._receive(deadline - time.monotonic()):
                try:
                    msg = p.decode_body(body, self.channels)
                except p.ProtocolError:
                    continue
                if isinstance(msg, p.Hello):
                    return msg
            if time.monotonic() >= deadline:
                self._close()
                raise BoardIOError(f"serial: no hello from {self.device} within "
                                   f"{HELLO_TIMEOUT_S:g} s (is a stewartd DAQ board there, at "
                                   f"{self.baud_rate} baud?)")

    def _receive(self, wait_s: float) -> list[bytes]:
        """The frames that arrive within ``wait_s`` (at least one select); CRC and framing
        errors counted and raised."""
        port = self._port
        if port is None:
            raise BoardIOError(f"serial: {self.device} is not open")
        fd = port.fileno()
        try:
            ready, _, _ = select.select([fd], [], [], max(0.0, wait_s))
            data = os.read(fd, 4096) if ready else b""
        except OSError as err:
            raise BoardIOError(f"serial: {self.device} is gone: {err}") from None
        if ready and not data:
            raise BoardIOError(f"serial: {self.device} is gone (end of file)")
        crc, cobs = self._reader.crc_errors, self._reader.cobs_errors + self._reader.oversize
        bodies = self._reader.feed(data)
        if self._reader.crc_errors != crc:
            self.link_errors["crc"] += 1
            raise BoardIOError(f"serial: a frame from {self.device} failed its CRC")
        if self._reader.cobs_errors + self._reader.oversize != cobs:
            self.link_errors["framing"] += 1
            raise BoardIOError(f"serial: a frame from {self.device} is not valid COBS")
        return bodies

    def _take(self, body: bytes) -> None:
        try:
            msg = p.decode_body(body, self.channels)
        except p.ProtocolError as err:
            self.link_errors["framing"] += 1
            raise BoardIOError(f"serial: {err}") from None
        if not isinstance(msg, p.Sample):
            return  # a late hello: nothing for the loop
        last = self._last_seq
        if last is not None and msg.sequence != (last + 1) & 0xFFFF:
            self.link_errors["sequence"] += 1
            gap = (msg.sequence - last) & 0xFFFF
            what = "repeated" if gap == 0 else ("went back" if gap > 0x8000 else f"skipped {gap - 1}")
            self._last_seq = msg.sequence
            raise BoardIOError(f"serial: sample sequence {msg.sequence} after {last}: {what}")
        self._last_seq = msg.sequence
        if msg.flags & p.FLAG_WATCHDOG:
            self.link_errors["watchdog"] += 1
            raise BoardIOError("serial: the board's watchdog has nulled the valves (commands "
                               "came too late)")
        self._newest = msg
        self._fresh = True

    def _read(self):
        if not self._outstanding and (self.state is BoardState.INACTIVE or not self._commanded):
            # nothing asked for a sample: while INACTIVE, or before the first command since
            # the board was opened (the valves are at null then), a command at null with the
            # enable bit clear asks for one; never once a command is in force
            self._seq_out = (self._seq_out + 1) & 0xFFFF
            self._send(p.encode_command(self._seq_out, 0, self._null_codes))
            self._outstanding = True
        deadline = time.monotonic() + self.read_timeout_s
        while True:
            for body in self._receive(0.0 if self._fresh else deadline - time.monotonic()):
                self._take(body)
            if self._fresh:
                break
            if time.monotonic() >= deadline:
                self.link_errors["timeouts"] += 1
                raise BoardTimeout(f"serial: no new sample from {self.device} within "
                                   f"{self.read_timeout_s * 1e3:.2f} ms")
        self._fresh = False
        self._outstanding = False
        s = self._newest
        assert s is not None  # _fresh: a sample was taken
        return s.board_time_us * 1e-6, self._conv.ad_volts(s.codes)

    def _write(self, valve_v, dump_open):
        flags = p.FLAG_ENABLE | (p.FLAG_DUMP if dump_open else 0)
        self._seq_out = (self._seq_out + 1) & 0xFFFF
        self._send(p.encode_command(self._seq_out, flags, self._conv.da_codes(valve_v)))
        self._outstanding = self._commanded = True

    def _send(self, data: bytes) -> None:
        port = self._port
        if port is None:
            raise BoardIOError(f"serial: {self.device} is not open")
        try:
            n = os.write(port.fileno(), data)
        except OSError as err:
            raise BoardIOError(f"serial: cannot write to {self.device}: {err}") from None
        if n != len(data):
            raise BoardIOError(f"serial: {self.device} took {n} of {len(data)} bytes (the line "
                               "is slower than the loop)")

    def _close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except OSError:
                pass
            self._port = None
