"""The CAN board driver (hal/can/board.py) against the CAN board emulator (hal/can/emulator.py)
on python-can's own ``virtual`` interface (no CAN hardware or vcan module can run here), the
bus paced at its bitrate by the emulator; and over python-can's ``slcan`` interface against the
emulator's SLCAN adapter on a real pseudo-terminal."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from hal.base import BoardIOError, BoardTimeout
from hal.can import protocol as p
from hal.can.board import CanBoard
from hal.can.emulator import CanBoardEmulator
from hal.emulation import LinkFault
from hal.links import can_frame_bits
from stewartd.rig.loader import load_rig
from tests.conftest import RIG_FILES

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime

_names = (f"can-test-{k}" for k in itertools.count())


@pytest.fixture(scope="module")
def rig500():
    """The motion bed at 500 Hz: what a 1 Mbit/s bus carries for its 20 channels (hal.links:
    1 kHz would load it 83 %)."""
    return load_rig(RIG_FILES["motion-bed"], ["loop.rate_hz=500"])


@pytest.fixture(scope="module")
def rig200():
    """The motion bed at 200 Hz, for python-can's slcan interface: it reads the adapter's
    ASCII a byte at a time, 1.5 ms for a cycle's frames on this machine (docs/benchmarks.md)."""
    return load_rig(RIG_FILES["motion-bed"], ["loop.rate_hz=200"])


@pytest.fixture()
def emulated(rig500):
    running = []

    def make(rig=rig500, host_rig=None, transport="virtual", activate=True, **kw):
        channel = next(_names)
        emu = CanBoardEmulator(rig, transport=transport, channel=channel, **kw)
        stop = threading.Event()
        t = threading.Thread(target=emu.run, args=(stop,), daemon=True)
        t.start()
        running.append((emu, stop, t))
        options = ({"interface": "virtual", "device": channel} if transport == "virtual"
                   else {"interface": "slcan", "device": emu.device})
        board = CanBoard(host_rig or rig, **options)
        running.append(board)
        board.configure()
        if activate:
            board.activate()
        return emu, board

    yield make
    for item in running:
        if isinstance(item, CanBoard):
            item.close()
        else:
            item[1].set()
            item[2].join(5)


def _late_only(out, at_least=0.8):
    """The samples of an exchange, checked: nothing went wrong but late samples (this machine's
    scheduling, with the emulator a thread of this interpreter: the loop tolerates
    io.late_samples_allowed of them in a row), and most reads had their sample."""
    wrong = [s for s in out if isinstance(s, BoardIOError) and not isinstance(s, BoardTimeout)]
    assert not wrong, wrong
    good = [s for s in out if not isinstance(s, BoardIOError)]
    assert len(good) >= at_least * len(out), out
    return good


def _exchange(board, volts, n, period_s=0.002):
    """n cycles of the loop's pattern: read, then write, within the period. The first read
    sends the first trigger itself and waits for its answer; every later one finds the sample
    its last write triggered (the pipeline), so only the first may come late on a busy
    machine: it is left out."""
    out = []
    for _ in range(n):
        t0 = time.monotonic()
        try:
            out.append(board.read())
        except BoardIOError as err:
            out.append(err)
        try:
            board.write(volts)
        except BoardIOError as err:
            out.append(err)
        time.sleep(max(0.0, period_s - (time.monotonic() - t0)))
    return out[1:]


def test_open_checks_the_boards_hello(emulated):
    emu, board = emulated()
    assert board.identity == emu.identity and emu.hellos == 1


def test_a_board_of_another_layout_is_refused_naming_both(emulated, rig500):
    """16 channels take four sample frames as 20 do, so the identifiers agree and only the
    hello tells them apart."""
    names = [f"lvdt{k}" for k in range(1, 7)] + [f"a{k}" for k in range(1, 7)] + ["b1", "b2", "b3", "b4"]
    fewer = load_rig(RIG_FILES["motion-bed"], [f"io.ad_channels={names!r}".replace("'", '"'),
                                               "io.pressure_channels=10", "loop.rate_hz=500"])
    assert p.Ids.of(0x100, 16) == p.Ids.of(0x100, 20)
    with pytest.raises(BoardIOError) as err:
        emulated(rig=fewer, host_rig=rig500)
    text = str(err.value)
    assert "speaks protocol 1 with 16 AD channels; expected protocol 1 with 20 AD channels" in text, text


def test_a_board_that_speaks_another_version_is_refused(emulated, monkeypatch):
    real = p.encode_hello
    monkeypatch.setattr(p, "encode_hello", lambda *a, **k: real(*a, **{**k, "version": 7}))
    with pytest.raises(BoardIOError, match="speaks protocol 7 with 20 AD channels; expected protocol 1"):
        emulated()


def test_no_board_on_the_bus_is_named(rig500):
    board = CanBoard(rig500, interface="virtual", device=next(_names))
    with pytest.raises(BoardIOError, match=r"no hello from a board at 0x100 .* within 0.5 s"):
        board.configure()


def test_samples_are_the_plants_and_commands_reach_its_valves(emulated, rig500):
    emu, board = emulated()
    volts = np.array([0.5, -0.5, 0.25, -0.25, 1.0, -1.0])
    samples = _late_only(_exchange(board, volts, 30))
    step = rig500.io.da_step_v
    np.testing.assert_allclose(emu._valves, volts, atol=step / 2 + 1e-12)  # one DA code
    # the LVDT volts are the plant's leg lengths, to one AD step (the emulator quantises)
    truth = emu.plant.read()
    np.testing.assert_allclose(samples[-1].volts[:6], truth[:6], atol=0.02)
    times = [s.time_s for s in samples]
    assert all(b > a for a, b in itertools.pairwise(times))
    errors = board.link_errors
    assert errors["framing"] == errors["sequence"] == errors["repeated"] == errors["bus"] == 0, errors
    # a late sample's frames come after its read gave up on them, and are dropped
    assert errors["stale"] <= 4 * errors["timeouts"], errors


def test_a_sample_takes_its_bus_time_after_the_commands_and_trigger(emulated):
    """Two command frames (8 and 3 bytes), the trigger (1) and four 8-byte sample frames at
    125 kbit/s: 135 + 85 + 65 + 4 x 135 worst-case bits, 6.6 ms on the bus; the sample cannot
    be read sooner (a physical floor: a sleep never ends early)."""
    emu, board = emulated(bitrate=125_000)
    board.read_timeout_s = 0.05
    board.read()
    floor = (can_frame_bits(8) + can_frame_bits(3) + can_frame_bits(1) + 4 * can_frame_bits(8)) / 125_000
    assert floor == pytest.approx(825 / 125_000)
    t1 = time.monotonic()
    board.write(np.zeros(6))
    board.read()
    assert time.monotonic() - t1 >= floor


def test_a_dropped_sample_is_a_timeout_and_its_late_frames_are_never_used(emulated):
    emu, board = emulated(faults=[LinkFault("drop", 0.0, 0.05)])
    out = _exchange(board, np.zeros(6), 60)
    timeouts = [s for s in out if isinstance(s, BoardTimeout)]
    assert timeouts and all("not in within" in str(t) for t in timeouts)
    # the link is back once the fault (the first 25 cycles) ends: the last 20 exchanges are
    # samples, or late ones (the emulator is a thread of this interpreter on a shared machine)
    _late_only(out[-20:], at_least=0.5)
    # every timeout is counted (and the first read's, left out of out, may be one)
    assert len(timeouts) <= board.link_errors["timeouts"] <= len(timeouts) + 1


def test_a_repeated_frame_is_an_error(emulated):
    emu, board = emulated(faults=[LinkFault("repeat", 0.02, 0.01)])
    out = _exchange(board, np.zeros(6), 40)
    errors = [s for s in out if isinstance(s, BoardIOError) and not isinstance(s, BoardTimeout)]
    assert errors and "came twice" in str(errors[0])
    assert board.link_errors["repeated"] >= 1


def test_a_short_frame_is_a_framing_error(emulated):
    emu, board = emulated(faults=[LinkFault("corrupt", 0.02, 0.01)])
    out = _exchange(board, np.zeros(6), 40)
    errors = [s for s in out if isinstance(s, BoardIOError) and not isinstance(s, BoardTimeout)]
    assert errors and "sample frame 3" in str(errors[0]) and "bytes" in str(errors[0])
    assert board.link_errors["framing"] >= 1


def test_the_watchdog_nulls_the_valves_says_so_and_a_reopen_rearms_it(emulated, rig500):
    emu, board = emulated()
    _exchange(board, np.full(6, 0.5), 10)
    time.sleep(rig500.io.watchdog_s + 0.05)  # the host stops commanding
    assert emu.watchdog_events
    np.testing.assert_array_equal(emu._valves, 0.0)
    with pytest.raises(BoardIOError, match="watchdog has nulled the valves"):
        for _ in range(5):
            try:
                board.read()
            except BoardTimeout:
                pass
            board.write(np.zeros(6))
    assert board.link_errors["watchdog"] == 1
    board.reopen()
    assert emu.hellos == 2
    out = _exchange(board, np.zeros(6), 20)
    _late_only(out, at_least=0.5)  # re-armed: samples again (late ones allowed: a shared machine)


def test_slcan_through_python_cans_own_interface(emulated, rig200):
    """The emulator as an SLCAN adapter on a real pseudo-terminal; python-can's slcan interface
    opens it (no 2 s sleep: board.can.sleep_after_open_s), sets the bitrate, and carries the
    exchange."""
    t0 = time.monotonic()
    emu, board = emulated(rig=rig200, transport="slcan")
    assert time.monotonic() - t0 < 1.5  # python-can's default sleep_after_open is 2 s
    assert emu.open and board.identity == emu.identity
    volts = np.array([0.5, -0.5, 0.25, -0.25, 1.0, -1.0])
    _late_only(_exchange(board, volts, 30, period_s=0.005))
    np.testing.assert_allclose(emu._valves, volts, atol=rig200.io.da_step_v / 2 + 1e-12)


def test_an_unplugged_slcan_adapter_is_a_board_error(emulated, rig200):
    emu, board = emulated(rig=rig200, transport="slcan", faults=[LinkFault("unplug", 0.05)])
    out = _exchange(board, np.zeros(6), 40, period_s=0.005)
    errors = [s for s in out if isinstance(s, BoardIOError) and not isinstance(s, BoardTimeout)]
    timeouts = [s for s in out if isinstance(s, BoardTimeout)]
    assert emu.unplugged and (errors or len(timeouts) >= 10), out[-3:]
