"""What every board emulator shares: the SIL plant on the board's own clock, the board's
watchdog, injected link faults and a queue of timed events (``hal.serial.emulator``,
``hal.can.emulator``).

The plant (:class:`hal.sil.HydraulicPlant`) runs in real time, one control period a step, with
the valve volts of the last command from the moment it was taken. The watchdog nulls the valves
when no command has come for ``io.watchdog_s``; each trip is kept (``watchdog_events``) and
reported (``on_watchdog``). Faults are ``(kind, at_s, duration_s)`` on the board's clock; what
each kind does is the transport's. An ``unplug`` with a duration is a cable pulled and put back:
the plant goes on (its watchdog nulls the valves), the device goes away and comes back, a new
one at the same ``link`` (a symlink, as a udev rule gives a USB adapter a stable name).
"""

from __future__ import annotations

import heapq
import os
import time
import tty
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.codes import Codes

FAULT_KINDS = ("corrupt", "drop", "repeat", "stall", "unplug")


@dataclass(frozen=True)
class LinkFault:
    kind: str
    at_s: float
    duration_s: float = 0.0

    def active(self, t_s: float) -> bool:
        """In force at board time ``t_s``. An ``unplug`` without a duration is for good; with
        one, the board is plugged in again at its end (the device comes back at the same
        ``link``)."""
        return self.at_s <= t_s < self.at_s + max(self.duration_s, 1e-9) or (
            self.kind == "unplug" and self.duration_s <= 0 and t_s >= self.at_s)


def parse_fault(text: str) -> LinkFault:
    """``KIND:AT_S[+DURATION_S]`` (``corrupt:5+0.5``, ``unplug:12`` for good, ``unplug:12+3``
    plugged in again after 3 s)."""
    kind, _, when = text.partition(":")
    at, _, dur = when.partition("+")
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {text!r}: kind must be one of {', '.join(FAULT_KINDS)}")
    try:
        return LinkFault(kind, float(at), float(dur) if dur else 0.0)
    except ValueError:
        raise ValueError(f"fault {text!r}: expected KIND:AT_S[+DURATION_S]") from None


class EmulatedBoard:
    """The plant, the watchdog, the faults and the event queue of one emulated board."""

    def __init__(self, rig, *, seed: int = 0, faults=(), plant_overrides=None, initial_pose=None):
        from hal.sil.plant import HydraulicPlant

        self.rig = rig
        self.faults = tuple(faults)
        self.channels = rig.channel_layout.count
        self._conv = Codes(rig.io)
        io = rig.io
        self.period_s = 1.0 / rig.loop.rate_hz
        self.watchdog_s = io.watchdog_s
        self.plant = HydraulicPlant(rig, seed=seed, overrides=plant_overrides, initial_pose=initial_pose)
        self.master = self._slave = -1  # a pseudo-terminal's fds, if the transport has one
        self.link: str | None = None
        self._events: list[tuple[float, int, str, object]] = []  # (due, order, kind, data)
        self._order = 0
        self._valves = self.plant.null_bias_v()
        self._dump = False
        self._last_command_t: float | None = None
        self._watchdog = False
        self._plant_t = 0.0
        self.commands = self.samples = 0
        self.unplugged = False
        self.unplugs = 0
        #: (last command, valves nulled) board times of each watchdog trip
        self.watchdog_events: list[tuple[float, float]] = []
        self.on_watchdog = None  # called with the same two times

    def _open_pty(self, link: str | None) -> None:
        """The board's side of a pseudo-terminal (``master``), raw; ``device`` is the path the
        host opens, ``link`` (optional) a symlink made to it."""
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # the host's pyserial sets raw mode too; no echo before it does
        self.device = os.ttyname(self._slave)
        if link:
            try:
                os.unlink(link)
            except FileNotFoundError:
                pass
            os.symlink(self.device, link)

    def _close_pty(self) -> None:
        """Close the pseudo-terminal (the host reads EIO: the device is gone) and remove the
        link."""
        for fd in (self.master, self._slave):
            if fd >= 0:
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

    def _unplugged(self) -> None:
        """The device has gone away: what was on its way to or from the host is lost."""
        self.unplugged = True
        self.unplugs += 1
        self._events = [e for e in self._events if e[2] not in ("deliver", "take")]
        heapq.heapify(self._events)

    def _replugged(self) -> None:
        """A transport's hook: the device is back (after an unplug with a duration)."""
        self.unplugged = False

    def _at(self, due: float, kind: str, data=None) -> None:
        self._order += 1
        heapq.heappush(self._events, (due, self._order, kind, data))

    def _due(self, now: float) -> list[tuple[str, Any]]:
        """The events due by ``now``, in order (data: what the transport scheduled with it)."""
        out = []
        while self._events and self._events[0][0] <= now:
            _, _, kind, data = heapq.heappop(self._events)
            out.append((kind, data))
        return out

    def _next_due(self) -> float:
        """When the next step of the plant or the next event is due (board time)."""
        due = self._plant_t + self.period_s
        return min(due, self._events[0][0]) if self._events else due

    def _fault(self, kind: str, t: float) -> bool:
        return any(f.kind == kind and f.active(t) for f in self.faults)

    def _unplugged_for_good(self, t: float) -> bool:
        return any(f.kind == "unplug" and f.duration_s <= 0 and f.active(t) for f in self.faults)

    def _link_step(self, now: float, t0: float, disconnect) -> bool | None:
        """The unplug fault's part of a transport's serving loop at board time ``now``: None
        when the link is up (a device that was unplugged is put back first: ``_replugged``);
        True when it is unplugged (``disconnect`` called once, the plant stepped, the next step
        waited for: the loop goes round again); False when the unplug is for good (the
        emulator ends)."""
        if not self._fault("unplug", now):
            if self.unplugged:
                self._replugged()
            return None
        if not self.unplugged:
            disconnect()
        if not self._while_unplugged(now):
            return False
        time.sleep(max(0.0, self._next_due() - (time.monotonic() - t0)))
        return True

    def _while_unplugged(self, now: float) -> bool:
        """One step of an unplug at board time ``now``: the device goes (the first step), the
        plant goes on. False when the unplug is for good (the emulator ends)."""
        if not self.unplugged:
            self._unplugged()
        if self._unplugged_for_good(now):
            return False
        self._step_plant(now)
        return True

    def _codes(self) -> list[int]:
        return self._conv.ad_codes(self.plant.read())

    def _command(self, t: float, codes, dump: bool) -> None:
        """A command taken at board time ``t``: the valves from now, the watchdog re-armed."""
        self.commands += 1
        self._last_command_t = t
        self._watchdog = False
        self._valves = self._conv.da_volts(codes)
        self._dump = bool(dump)

    def _watchdog_tripped(self, last_command_t: float, t: float) -> None:
        """A transport's hook: the watchdog has just nulled the valves."""

    def _step_plant(self, now: float) -> None:
        """The plant up to board time ``now``, a period a step; the watchdog checked each."""
        while self._plant_t + self.period_s <= now:
            t = self._plant_t
            if (self._last_command_t is not None and not self._watchdog
                    and t - self._last_command_t > self.watchdog_s):
                self._watchdog = True
                self._valves = np.zeros(6)
                self.watchdog_events.append((self._last_command_t, t))
                if self.on_watchdog is not None:
                    self.on_watchdog(self._last_command_t, t)
                self._watchdog_tripped(self._last_command_t, t)
            self.plant.step(self._valves, self.period_s, dump_open=self._dump)
            self._plant_t += self.period_s
