"""Each injected link fault of both boards, with the platform engaged: the control loop (the
daemon's, built by ``assemble``) drives the CAN board driver against the CAN board emulator on
python-can's virtual bus, and the serial driver against the serial emulator on a real
pseudo-terminal, on the realtime clock (the emulator's plant runs in real time: nothing else can
run here). Each fault leads to the board error path's reaction (``board_io``, reaction stop:
the valves nulled), ``status`` counts it, and the plant's truth shows the platform safe: no leg
near its cushions, at rest at the end. Then the boards recover (issue 19): once a short fault
is over, one ``reset`` reopens the board (waiting for its first sample with a timeout of its
own, ``board.reopen_timeout_s``) and ``engage`` works again; after an unplug ``reset`` says
the board is gone, the loop cycles on, and after the replug a ``reset`` works.

The serial emulator holds each frame to the host for a USB adapter's latency timer of 3 ms,
longer than half the 4 ms period, as a 1 ms adapter is at 1 kHz: a reset that read once within
the cycle's half period could never see a sample (the tester's "no new sample ... within
0.50 ms", 6 of 6), while the pipelined cycles get theirs a period after their command.

The prototype rig at 250 Hz (the bus carries it with room; the emulator shares this
interpreter)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hal.base import BoardGone, BoardIOError, BoardState
from hal.can.board import CanBoard
from hal.can.emulator import CanBoardEmulator
from hal.emulation import LinkFault
from hal.serial.board import SerialBoard
from hal.serial.emulator import BoardEmulator
from stewartd.rig.loader import load_rig
from stewartd.runtime.assembly import assemble
from stewartd.runtime.loop import CommandRefused, State
from tests.conftest import RIG_FILES

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime

FAULT_AT_S = 6.0  # board time: the loop is up (0.3-0.8 s) and engaged (a 4.2 s engage) by then
USB_LATENCY_S = 0.003  # the serial emulator's adapter: longer than half the period (above)
UNPLUG_S = 3.0  # an unplug's length: a refused reset (reopen_timeout_s 1 s) fits inside it


@pytest.fixture(scope="module")
def rig250():
    rig = load_rig(RIG_FILES["prototype"], ["loop.rate_hz=250", "sil.ad_delay_samples=1"])
    # a loop built once before any emulator's clock starts: with a cold numba cache the first
    # build compiles for seconds, and the fault's board time would come before the engage
    assemble(rig, "sil").close()
    return rig


def _run(loop, until, seconds, period_s):
    """Cycle the loop in real time for up to ``seconds`` or until ``until(loop)``. A cycle
    that overran skips the periods it missed, keeping the phase, as the daemon does: a burst
    of cycles to catch up would send the CAN board a burst of triggers, and a sample frame
    more than STALE_TRIGGERS behind is a board error (under another process's load this
    test's thread is held for tens of milliseconds)."""
    next_t = time.monotonic()
    end = next_t + seconds
    while time.monotonic() < end:
        loop.cycle()
        if until(loop):
            return True
        next_t += period_s
        now = time.monotonic()
        if now > next_t:
            next_t += ((now - next_t) // period_s + 1) * period_s
        time.sleep(max(0.0, next_t - now))
    return False


def _board(transport, rig, kind, duration_s, link=None):
    """The emulator (a thread) and the backend options that reach it (the serial board through
    ``link``, a symlink, when given: an unplugged board comes back there)."""
    faults = [LinkFault(kind, FAULT_AT_S, duration_s)]
    if transport == "can":
        channel = f"faults-{kind}"
        emu = CanBoardEmulator(rig, transport="virtual", channel=channel, faults=faults,
                               initial_pose=np.zeros(6))
        return emu, {"can_interface": "virtual", "device": channel}
    emu = BoardEmulator(rig, faults=faults, initial_pose=np.zeros(6), link=link,
                        usb_latency_s=USB_LATENCY_S)
    return emu, {"device": link or emu.device}


def _engaged(loop, period):
    assert _run(loop, lambda lp: lp.state is State.STANDBY, 5.0, period), loop.fault
    loop.engage()
    assert _run(loop, lambda lp: lp.state is State.ENGAGED and not lp.busy, 12.0, period), loop.fault


def _reset_then_engage(loop, period):
    """One reset (no second try), back to STANDBY, and an engage that arrives."""
    loop.reset()
    assert _run(loop, lambda lp: lp.state is State.STANDBY, 5.0, period), (loop.state, loop.fault)
    _engaged(loop, period)


@pytest.mark.parametrize("transport, kind, duration_s, expect, counted", [
    ("can", "corrupt", 0.05, "bytes", "framing"),
    ("can", "drop", 0.05, "not in within", "timeouts"),
    ("can", "repeat", 0.05, "came twice", "repeated"),
    ("can", "stall", 0.3, "not in within", "timeouts"),
    ("serial", "corrupt", 0.05, "failed its CRC", "crc"),
    ("serial", "drop", 0.05, "no new sample", "timeouts"),
    ("serial", "repeat", 0.05, "repeated", "sequence"),
    ("serial", "stall", 0.3, "no new sample", "timeouts"),
])
def test_a_link_fault_while_engaged_stops_safely_is_counted_and_one_reset_recovers(
        rig250, transport, kind, duration_s, expect, counted):
    emu, options = _board(transport, rig250, kind, duration_s)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    asm = assemble(rig250, transport, **options)
    loop = asm.loop
    period = asm.period_s
    try:
        _engaged(loop, period)
        assert emu.plant.time_s < FAULT_AT_S, "engaged too late for the fault's time"
        lo, hi = rig250.legs.min_length_m, rig250.legs.max_length_m
        margin = rig250.supervisor.cushion_margin_m
        legs = []

        def faulted(lp):
            legs.append(emu.plant.truth.leg_lengths_m)
            return lp.state is State.FAULT

        assert _run(loop, faulted, FAULT_AT_S + 3.0, period), "no fault"
        assert loop.fault.code == "board_io" and expect in loop.fault.message, loop.fault.message
        status = loop.status()
        link = status["board_errors"]["link"]
        assert link[counted] >= 1, link
        # the platform safe: the valves nulled, nothing moved towards the cushions, at rest
        _run(loop, lambda lp: False, 0.5, period)
        truth = emu.plant.truth
        np.testing.assert_array_equal(truth.valve_v, 0.0)
        legs = np.array(legs + [truth.leg_lengths_m])
        assert legs.min() > lo + margin and legs.max() < hi - margin, (legs.min(), legs.max())
        assert np.abs(truth.leg_velocities_m_s).max() < 0.01, truth.leg_velocities_m_s
        # the fault is over: one reset reopens the board (its first sample waited for), the
        # loop comes back to STANDBY, and an engage arrives
        assert _run(loop, lambda lp: emu.plant.time_s > FAULT_AT_S + duration_s + 0.1, 5.0, period)
        _reset_then_engage(loop, period)
        assert loop.fault is None, loop.fault
    finally:
        asm.close()
        stop.set()
        thread.join(5)


@pytest.mark.parametrize("transport", ["can", "serial"])
def test_after_an_unplug_reset_says_the_board_is_gone_the_loop_cycles_on_and_a_replug_recovers(
        rig250, transport, tmp_path):
    """Unplugged while engaged (for UNPLUG_S, then plugged in again: the serial board's device
    at the same path, a symlink as a udev rule makes one; the CAN adapter on the same
    channel): board_io; a reset within the unplug is refused saying the board is gone, after
    trying for board.reopen_timeout_s; the loop cycles on (no AttributeError, ever), the board
    errors counted; after the replug one reset works and the platform engages again."""
    rig = load_rig(RIG_FILES["prototype"], ["loop.rate_hz=250", "sil.ad_delay_samples=1",
                                            "board.reopen_timeout_s=1.0"])
    emu, options = _board(transport, rig, "unplug", UNPLUG_S, link=str(tmp_path / "ttyUSB0"))
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    asm = assemble(rig, transport, **options)
    loop = asm.loop
    period = asm.period_s
    try:
        _engaged(loop, period)
        assert emu.plant.time_s < FAULT_AT_S, "engaged too late for the fault's time"
        assert _run(loop, lambda lp: lp.state is State.FAULT, FAULT_AT_S + 3.0, period), "no fault"
        assert loop.fault.code == "board_io", loop.fault
        assert emu.unplugged
        with pytest.raises(CommandRefused, match="the board is gone") as refused:
            loop.reset()
        assert "connect it, then reset again" in str(refused.value), refused.value
        assert emu.unplugged, "the reset outlasted the unplug: the test proves nothing"
        assert isinstance(asm.board.gone, str) and asm.board.state is BoardState.UNCONFIGURED
        # the loop cycles on in the fault, the valves at null, the board's errors counted
        reads = loop.board_errors["read"]
        assert not _run(loop, lambda lp: lp.state is not State.FAULT, 0.2, period)
        assert loop.board_errors["read"] > reads, loop.board_errors
        assert "gone" in loop.status()["board_errors"]["last"], loop.board_errors
        np.testing.assert_array_equal(loop.volts, 0.0)
        # plugged in again: one reset, STANDBY, engaged
        assert _run(loop, lambda lp: not emu.unplugged, UNPLUG_S + 2.0, period), "never replugged"
        _reset_then_engage(loop, period)
        assert emu.unplugs == 1 and loop.fault is None, loop.fault
    finally:
        asm.close()
        stop.set()
        thread.join(5)


@pytest.mark.parametrize("transport", ["can", "serial"])
def test_a_failed_reopen_leaves_the_board_gone_where_read_and_write_raise_board_io_errors(
        rig250, transport, tmp_path):
    """The driver alone: unplugged for good, the reopen fails within its timeout and leaves
    the board UNCONFIGURED and gone, its device released; read and write raise BoardGone (a
    BoardIOError, what the loop's error path takes) naming why, a reopen tries again and says
    the same, close finalizes."""
    faults = [LinkFault("unplug", 0.3)]
    if transport == "can":
        emu = CanBoardEmulator(rig250, transport="virtual", channel="gone", faults=faults)
        board = CanBoard(rig250, interface="virtual", device="gone")
    else:
        link = str(tmp_path / "ttyUSB0")
        emu = BoardEmulator(rig250, faults=faults, link=link)
        board = SerialBoard(rig250, device=link)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    try:
        board.configure()
        board.activate()
        board.read_timeout_s = 0.05  # not about the link's timing: an emulator thread's answer
        board.read()
        thread.join(5)  # unplugged for good: the emulator has ended
        assert emu.unplugged and not thread.is_alive()
        for _ in range(2):
            with pytest.raises(BoardGone, match="the board is gone") as gone:
                board.reopen(timeout_s=0.2)
            assert "tried for" in str(gone.value), gone.value
            assert board.state is BoardState.UNCONFIGURED and board.gone
            for call in (board.read, lambda: board.write(np.zeros(6))):
                with pytest.raises(BoardIOError, match="gone"):
                    call()
        board.close()
        assert board.state is BoardState.FINALIZED
    finally:
        board.close()
        stop.set()
        thread.join(5)
