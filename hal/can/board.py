"""The CAN DAQ board behind ``hal.base.Board`` (backend name ``can``), over python-can.

Any interface python-can supports carries it (``board.can.interface``: ``socketcan`` on a rig
PC, ``slcan`` for a USB adapter, ``virtual`` in tests), on ``board.can.channel`` at
``board.can.bitrate``; the board's identifiers follow from ``board.can.base_id``
(:mod:`hal.can.protocol`). The bus is given a receive filter of the board's identifiers, so
other traffic on a shared bus costs the loop nothing.

Open: a hello request, and the board's hello within ``HELLO_TIMEOUT_S``: its protocol version
must be this driver's and its channel count the rig's layout, else the board is refused naming
what was expected and what came; a board whose status already says its watchdog tripped is
taken (the hello request re-arms it). python-can's ``slcan`` interface sleeps 2 s after
opening its serial port unless told otherwise: the driver passes ``board.can.
sleep_after_open_s`` (default 0).

The exchange is pipelined (``hal.links.can_budget``): each :meth:`write` sends the two command
frames and then the trigger of the next sample; the board samples on the trigger and sends its
sample frames at once. :meth:`read` collects the sample frames of the last trigger within
``read_timeout_s`` (a read with no trigger outstanding, before the first write, sends one
itself). Never an old sample: a read that has not all of its frames by then raises
``BoardTimeout``, and the frames of a trigger given up on are dropped when they come (counted
``stale``; before each trigger the receive queue is emptied, so that an old frame cannot pass for
a new one when the 4-bit sequence comes round). A frame repeated within a cycle, a sequence that belongs to no recent trigger, a
frame of the wrong length, a status frame with the watchdog or fault bit set, and a bus error
(a vanished adapter) raise ``BoardIOError``; ``link_errors`` counts each kind. An open that
fails (no adapter, no hello, the wrong board) leaves no bus behind: ``reset``'s reopen
(``Board.reopen``) tries again within ``board.reopen_timeout_s`` and then leaves the board gone,
where read and write raise ``BoardGone``. The sample's
time is the host's clock when its trigger went out (protocol 1 carries no board time).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from hal.base import Board, BoardIOError, BoardTimeout
from hal.can import protocol as p
from hal.codes import Codes

if TYPE_CHECKING:
    import can

HELLO_TIMEOUT_S = 0.5
#: a frame whose sequence is one of this many triggers before the current one is late, not wrong
STALE_TRIGGERS = 3


class CanBoard(Board):
    name = "can"

    def __init__(self, rig, device: str | None = None, interface: str | None = None,
                 bitrate: int | None = None, bus_options: dict[str, Any] | None = None):
        super().__init__(rig)
        c = rig.board.can
        self.interface = interface or c.interface
        self.channel = device or c.channel
        self.bitrate = bitrate or c.bitrate
        self.ids = p.Ids.of(c.base_id, self.channels)
        self._bus_options = dict(bus_options or {})
        if self.interface == "slcan":
            self._bus_options.setdefault("sleep_after_open", c.sleep_after_open_s)
        self._conv = Codes(rig.io)
        self.identity: str | None = None
        self.link_errors = {"framing": 0, "sequence": 0, "repeated": 0, "stale": 0,
                            "timeouts": 0, "watchdog": 0, "bus": 0}
        self._bus: can.BusABC | None = None
        self._sample_index = {can_id: k for k, can_id in enumerate(self.ids.samples)}
        self._per_frame = [min(p.CHANNELS_PER_FRAME, self.channels - k * p.CHANNELS_PER_FRAME)
                           for k in range(len(self.ids.samples))]
        self._codes = np.zeros(self.channels)
        self._got = [False] * len(self.ids.samples)
        self._counter = 0  # the last trigger's cycle counter
        self._pending: float | None = None  # host time the outstanding trigger went out
        self._t0 = 0.0

    # -- hooks -----------------------------------------------------------------------------

    def _open(self) -> None:
        import can

        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel,
                                bitrate=self.bitrate, receive_own_messages=False,
                                can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                             for i in self.ids.from_board()],
                                **self._bus_options)
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise BoardIOError(f"can: cannot open {self.interface} channel {self.channel!r}: {err}") from None
        self._t0 = time.monotonic()
        self._pending = None
        try:
            self._send(self.ids.hello_request, b"")
            hello = self._wait_hello()
        except BoardIOError:
            self._close()  # never a bus left half open: the board is closed or open
            raise
        expected = f"protocol {p.PROTOCOL_VERSION} with {self.channels} AD channels"
        if hello.version != p.PROTOCOL_VERSION or hello.channels != self.channels:
            self._close()
            raise BoardIOError(
                f"can: the board at {self.ids.trigger:#05x} on {self.channel} ({hello.identity!r}) "
                f"speaks protocol {hello.version} with {hello.channels} AD channels; expected "
                f"{expected} (io.ad_channels, board.can.base_id)")
        self.identity = hello.identity

    def _wait_hello(self) -> p.Hello:
        deadline = time.monotonic() + HELLO_TIMEOUT_S
        while True:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            if msg is not None and msg.arbitration_id == self.ids.hello:
                try:
                    return p.decode_hello(bytes(msg.data))
                except ValueError:
                    self.link_errors["framing"] += 1
            if time.monotonic() >= deadline:
                self._close()
                raise BoardIOError(
                    f"can: no hello from a board at {self.ids.trigger:#05x} on {self.channel} "
                    f"within {HELLO_TIMEOUT_S:g} s (is a stewartd DAQ board there, at "
                    f"{self.bitrate // 1000} kbit/s, board.can.base_id {self.ids.trigger:#x}?)")

    def _recv(self, timeout_s: float):
        import can

        bus = self._bus
        if bus is None:
            raise BoardIOError(f"can: {self.interface} channel {self.channel!r} is not open")
        try:
            return bus.recv(timeout_s)
        except (can.CanError, OSError, ValueError) as err:
            self.link_errors["bus"] += 1
            raise BoardIOError(f"can: {self.interface} channel {self.channel!r} is gone: {err}") from None

    def _send(self, can_id: int, data: bytes) -> None:
        import can

        bus = self._bus
        if bus is None:
            raise BoardIOError(f"can: {self.interface} channel {self.channel!r} is not open")
        try:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                           timeout=0.0)
        except (can.CanError, OSError, ValueError) as err:
            self.link_errors["bus"] += 1
            raise BoardIOError(f"can: cannot send on {self.interface} channel {self.channel!r}: {err}") from None

    def _drain(self) -> None:
        """Before a trigger: what is still in the receive queue belongs to earlier triggers (a
        read given up on, triggers never read). Status frames are acted on; sample frames are
        dropped as stale, so that none of them can pass for the new trigger's when the 4-bit
        sequence comes round again."""
        msg = self._recv(0.0)
        while msg is not None:
            if msg.arbitration_id in self._sample_index:
                self.link_errors["stale"] += 1
            else:
                self._take(msg)
            msg = self._recv(0.0)

    def _trigger(self) -> None:
        self._drain()
        self._counter = (self._counter + 1) & 0xFF
        self._pending = time.monotonic() - self._t0
        self._got[:] = [False] * len(self._got)  # in place: a read holds it
        self._send(self.ids.trigger, p.encode_trigger(self._counter))

    def _take(self, msg) -> None:
        """One frame from the board."""
        can_id = msg.arbitration_id
        data = bytes(msg.data)
        if can_id == self.ids.status:
            status = data[0] if len(data) == 1 else None
            if status is None:
                self.link_errors["framing"] += 1
                raise BoardIOError(f"can: a status frame of {len(data)} bytes (expected 1)")
            if status & p.STATUS_WATCHDOG:
                self.link_errors["watchdog"] += 1
                raise BoardIOError("can: the board's watchdog has nulled the valves (commands "
                                   "came too late)")
            if status & p.STATUS_FAULT:
                raise BoardIOError(f"can: the board reports a fault (status {status:#04x})")
            return
        k = self._sample_index.get(can_id)
        if k is None:
            return  # a late hello: nothing for the loop
        n = self._per_frame[k]
        try:
            seq, codes = p.decode_sample(data, n)
        except ValueError as err:
            self.link_errors["framing"] += 1
            raise BoardIOError(f"can: sample frame {k}: {err}") from None
        behind = (self._counter - seq) & 0xF
        if behind:
            if behind <= STALE_TRIGGERS:
                self.link_errors["stale"] += 1  # a trigger given up on: its frames came late
                return
            self.link_errors["sequence"] += 1
            raise BoardIOError(f"can: sample frame {k} of sequence {seq} while waiting for "
                               f"{self._counter & 0xF}: out of order")
        if self._got[k]:
            self.link_errors["repeated"] += 1
            raise BoardIOError(f"can: sample frame {k} of sequence {seq} came twice")
        self._got[k] = True
        base = k * p.CHANNELS_PER_FRAME
        self._codes[base:base + n] = codes

    def _read(self):
        if self._pending is None:
            self._trigger()  # no write since the last read (INACTIVE, the first read)
        deadline = time.monotonic() + self.read_timeout_s
        got = self._got  # (the trigger's: _take fills it in)
        while not all(got):
            left = deadline - time.monotonic()
            msg = self._recv(max(0.0, left))
            if msg is not None:
                self._take(msg)
            if left <= 0.0 and not all(got):
                self.link_errors["timeouts"] += 1
                self._pending = None
                missing = [k for k, g in enumerate(got) if not g]
                raise BoardTimeout(f"can: sample frames {missing} of trigger {self._counter} not "
                                   f"in within {self.read_timeout_s * 1e3:.2f} ms")
        t = self._pending
        self._pending = None
        return t, self._conv.ad_volts(self._codes)

    def _write(self, valve_v, dump_open):
        flags = p.FLAG_ENABLE | (p.FLAG_DUMP if dump_open else 0)
        first, second = p.encode_command(self._counter, flags, self._conv.da_codes(valve_v))
        self._send(self.ids.command1, first)
        self._send(self.ids.command2, second)
        self._trigger()

    def _close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:  # noqa: BLE001 (an adapter already gone: nothing to close)
                pass
            self._bus = None
