"""The HAL board contract (hal/base.py), written once and run against every backend.

Backends join the contract by adding one entry to :data:`BACKEND_FACTORIES` below: how to build
an unconfigured board for a rig, how to let one period of the board's clock pass, that period,
and (optionally) a probe of what the board really drives (the SIL plant's truth; a hardware
backend with no DA read-back leaves it ``None`` and the parts of a test that need it are
skipped). The CAN and serial boards join with their emulators (a python-can virtual bus, a
real pseudo-terminal) in a thread: ``lockstep`` False, their time is real, so the timing checks
become lower bounds.

Tests that only make sense for one backend (the SIL board's watchdog) live after the contract
class and say so in their names.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import pytest

from hal.base import ADSample, Board, BoardState, BoardStateError, BoardValueError
from hal.can.board import CanBoard
from hal.can.emulator import CanBoardEmulator
from hal.serial.board import SerialBoard
from hal.serial.emulator import BoardEmulator
from hal.sil.board import SilBoard
from stewartd.rig.loader import load_rig
from tests.conftest import RIG_FILES


class BackendFactory(NamedTuple):
    """How the contract drives one backend."""

    make_board: Callable[[Any], Board]  # rig -> a fresh, UNCONFIGURED board
    let_time_pass: Callable[[Board], None]  # one period of the board's clock
    period_s: float  # the time one let_time_pass() adds to read().time_s (at least, own clock)
    applied_valves: Callable[[Board], np.ndarray] | None = None  # volts really on the DA
    supply_pa: Callable[[Board], float] | None = None  # true supply pressure
    lockstep: bool = True  # the board's time moves only with let_time_pass (else: real time)


SIL_PERIOD_S = 0.001  # the lockstep control period the SIL board is stepped with
OWN_CLOCK_RATE_HZ = 100.0  # the rig rate of the boards on their own clock here: the contract
#                     reads without a write first (a request and its answer, not the pipeline),
#                     from an emulator thread that shares this interpreter: 1-4 ms on this
#                     machine for 0.6 ms of wire or bus time
_slow_rigs: dict[str, Any] = {}
_channels = itertools.count()


def _slow(rig):
    if rig.rig.name not in _slow_rigs:
        _slow_rigs[rig.rig.name] = load_rig(RIG_FILES[rig.rig.name], [f"loop.rate_hz={OWN_CLOCK_RATE_HZ}"])
    return _slow_rigs[rig.rig.name]


class _Emulated:
    """A hardware board's driver with its emulator behind it, a thread of this process (no
    hardware can run here); closing the board stops the emulator."""

    #: the contract is not about the link's timing (tests/hal/can, tests/hal/serial are): a
    #: read may wait 50 ms for an emulator thread that shares this interpreter, on a busy
    #: machine, instead of half a period
    READ_TIMEOUT_S = 0.05

    def _start(self, emulator):
        self.emulator = emulator
        self._stop = threading.Event()
        self._thread = threading.Thread(target=emulator.run, args=(self._stop,), daemon=True)
        self._thread.start()

    def close(self):
        super().close()
        self._stop.set()
        self._thread.join(5)


class _EmulatedCanBoard(_Emulated, CanBoard):
    """The CAN driver on a python-can virtual channel of its own, the bus paced at its bitrate."""

    def __init__(self, rig):
        rig = _slow(rig)
        channel = f"contract-{next(_channels)}"
        self._start(CanBoardEmulator(rig, transport="virtual", channel=channel))
        super().__init__(rig, interface="virtual", device=channel)
        self.read_timeout_s = self.READ_TIMEOUT_S


class _EmulatedSerialBoard(_Emulated, SerialBoard):
    """The serial driver on a real pseudo-terminal, the line paced at its baud rate."""

    def __init__(self, rig):
        rig = _slow(rig)
        self._start(BoardEmulator(rig))
        super().__init__(rig, device=self.emulator.device)
        self.read_timeout_s = self.READ_TIMEOUT_S


def _own_clock(cls) -> BackendFactory:
    """A board on its own clock: let_time_pass sleeps a period (a command reaches the
    emulator's DA within it: 0.3-0.5 ms on the bus or the line)."""
    return BackendFactory(
        make_board=cls,
        let_time_pass=lambda board: time.sleep(1.0 / OWN_CLOCK_RATE_HZ),
        period_s=1.0 / OWN_CLOCK_RATE_HZ,
        applied_valves=lambda board: board.emulator._valves.copy(),
        supply_pa=lambda board: board.emulator.plant.truth.supply_pa,
        lockstep=False,
    )


#: The backends the contract runs against. New backends (serial, CAN) join this table.
BACKEND_FACTORIES: dict[str, BackendFactory] = {
    "sil": BackendFactory(
        make_board=lambda rig: SilBoard(rig, seed=0),
        let_time_pass=lambda board: board.advance(SIL_PERIOD_S),
        period_s=SIL_PERIOD_S,
        applied_valves=lambda board: board.plant.truth.valve_v,
        supply_pa=lambda board: board.plant.truth.supply_pa,
    ),
    "can": _own_clock(_EmulatedCanBoard),
    "serial": _own_clock(_EmulatedSerialBoard),
}

# A non-zero command inside the DA range, away from the rails, different on every leg.
COMMAND_V = np.array([2.0, -2.0, 1.0, -1.0, 0.5, -0.5])


def da_step(rig) -> float:
    lo, hi = rig.io.da_range_v
    return (hi - lo) / 2**rig.io.da_bits  # 20 V / 4096 for the reference rigs


def ad_step(rig) -> float:
    lo, hi = rig.io.ad_range_v
    return (hi - lo) / 2**rig.io.ad_bits  # 20 V / 4096 for the reference rigs


def is_multiple_of_step(values, lo, step) -> bool:
    # 1e-9 of a code: the codes are < 2**24, so float64 rounding error is ~1e-12 of a code.
    codes = (np.asarray(values) - lo) / step
    return bool(np.all(np.abs(codes - np.rint(codes)) < 1e-9))


# -- fixtures -----------------------------------------------------------------------------------


@pytest.fixture(params=sorted(BACKEND_FACTORIES))
def board_factory(request) -> BackendFactory:
    """Each backend of :data:`BACKEND_FACTORIES` in turn."""
    return BACKEND_FACTORIES[request.param]


@pytest.fixture
def fresh_board(board_factory, rig):
    """A new UNCONFIGURED board for this test (closed afterwards)."""
    board = board_factory.make_board(rig)
    yield board
    board.close()


@pytest.fixture
def inactive_board(fresh_board):
    fresh_board.configure()
    return fresh_board


@pytest.fixture
def active_board(inactive_board):
    inactive_board.activate()
    return inactive_board


# -- the contract -------------------------------------------------------------------------------


class TestBoardContract:
    # lifecycle ---------------------------------------------------------------------------------

    def test_a_new_board_is_unconfigured_and_cannot_read_or_write(self, fresh_board):
        assert fresh_board.state is BoardState.UNCONFIGURED
        with pytest.raises(BoardStateError):
            fresh_board.read()
        with pytest.raises(BoardStateError):
            fresh_board.write(np.zeros(6))
        with pytest.raises(BoardStateError):
            fresh_board.activate()

    def test_configure_gives_inactive_and_configure_twice_raises(self, fresh_board):
        fresh_board.configure()
        assert fresh_board.state is BoardState.INACTIVE
        with pytest.raises(BoardStateError):
            fresh_board.configure()
        fresh_board.activate()
        with pytest.raises(BoardStateError):
            fresh_board.configure()
        assert fresh_board.state is BoardState.ACTIVE

    def test_activate_twice_raises(self, inactive_board):
        inactive_board.activate()
        assert inactive_board.state is BoardState.ACTIVE
        with pytest.raises(BoardStateError):
            inactive_board.activate()
        assert inactive_board.state is BoardState.ACTIVE

    def test_write_while_inactive_raises_and_leaves_the_valves_untouched(self, board_factory,
                                                                         inactive_board):
        probe = board_factory.applied_valves
        before = None if probe is None else probe(inactive_board).copy()
        with pytest.raises(BoardStateError):
            inactive_board.write(COMMAND_V)
        with pytest.raises(BoardStateError):
            inactive_board.write(COMMAND_V, dump_open=True)
        assert inactive_board.writes == 0 and inactive_board.refused_writes == 0
        board_factory.let_time_pass(inactive_board)
        if probe is not None:
            # Exact: nothing may have reached the DA, so the held output is bit-for-bit the same.
            np.testing.assert_array_equal(probe(inactive_board), before)

    @pytest.mark.parametrize("from_state", ["unconfigured", "inactive", "active"])
    def test_after_close_nothing_works(self, board_factory, rig, from_state):
        board = board_factory.make_board(rig)
        if from_state != "unconfigured":
            board.configure()
        if from_state == "active":
            board.activate()
        board.close()
        assert board.state is BoardState.FINALIZED
        for call in (board.read, lambda: board.write(np.zeros(6)), board.configure,
                     board.activate):
            with pytest.raises(BoardStateError):
                call()
        board.close()  # closing twice is harmless
        assert board.state is BoardState.FINALIZED

    @pytest.mark.parametrize("from_state", ["inactive", "active"])
    def test_reopen_returns_a_fresh_sample_and_leaves_the_board_active(self, board_factory,
                                                                       inactive_board, rig,
                                                                       from_state):
        """The loop's reset after a board error: the link up again, its first sample read
        (within the reopen's own timeout), ACTIVE; the cycle's exchange goes on from there."""
        if from_state == "active":
            inactive_board.activate()
        sample = inactive_board.reopen()
        assert isinstance(sample, ADSample)
        assert sample.volts.shape == (rig.channel_layout.count,) and np.all(np.isfinite(sample.volts))
        assert inactive_board.state is BoardState.ACTIVE and inactive_board.gone is None
        inactive_board.write(np.zeros(6))
        board_factory.let_time_pass(inactive_board)
        assert inactive_board.read().time_s > sample.time_s

    def test_reopen_needs_an_open_board(self, board_factory, rig):
        board = board_factory.make_board(rig)
        with pytest.raises(BoardStateError):
            board.reopen()
        assert board.state is BoardState.UNCONFIGURED
        board.close()
        with pytest.raises(BoardStateError):
            board.reopen()
        assert board.state is BoardState.FINALIZED

    def test_board_is_a_context_manager_that_closes(self, board_factory, rig):
        board = board_factory.make_board(rig)
        with board as b:
            assert b is board
            b.configure()
            b.activate()
            b.write(np.zeros(6))
        assert board.state is BoardState.FINALIZED
        with pytest.raises(BoardStateError):
            board.read()

    def test_context_manager_closes_on_an_exception(self, board_factory, rig):
        board = board_factory.make_board(rig)
        with pytest.raises(KeyError):
            with board:
                board.configure()
                board.activate()
                raise KeyError("caller failed")
        assert board.state is BoardState.FINALIZED

    # read --------------------------------------------------------------------------------------

    @pytest.mark.parametrize("state", ["inactive", "active"])
    def test_read_gives_every_channel_finite_and_in_range(self, board_factory, inactive_board,
                                                          rig, state):
        if state == "active":
            inactive_board.activate()
        lo, hi = rig.io.ad_range_v
        for _ in range(5):
            sample = inactive_board.read()
            assert isinstance(sample, ADSample)
            assert isinstance(sample.time_s, float)
            assert sample.volts.shape == (rig.channel_layout.count,)
            assert np.all(np.isfinite(sample.volts))
            assert np.all((sample.volts >= lo) & (sample.volts <= hi))
            if state == "active":
                inactive_board.write(np.zeros(6))
            board_factory.let_time_pass(inactive_board)

    def test_read_time_advances_by_exactly_one_period(self, board_factory, active_board):
        period = board_factory.period_s
        t_prev = active_board.read().time_s
        if board_factory.lockstep:
            # A second read without time passing is the same instant (lockstep clock).
            assert active_board.read().time_s == t_prev
        times = []
        for _ in range(20):
            active_board.write(np.zeros(6))
            board_factory.let_time_pass(active_board)
            t = active_board.read().time_s
            if board_factory.lockstep:
                # 1e-12 s: the clock is a sum of float64 substeps, rounding ~1e-16 s a period.
                assert abs((t - t_prev) - period) < 1e-12
            else:
                assert t > t_prev, (t, t_prev)
            times.append(t)
            t_prev = t
        if not board_factory.lockstep:
            # a board on its own clock samples on each write's request (a CAN trigger, a serial
            # command) within read_timeout_s of it, or the read would have timed out; a period
            # is slept between writes (a sleep never ends early): so 19 periods less that
            # window at least; how much more is this machine's scheduling, not the contract's
            assert times[-1] - times[0] >= 19 * period - active_board.read_timeout_s, times

    def test_ad_values_are_quantised_to_the_ad_step(self, board_factory, active_board, rig):
        lo = rig.io.ad_range_v[0]
        step = ad_step(rig)
        assert step == pytest.approx(20.0 / 4096, rel=1e-15)  # both reference rigs: 12 bit, +/-10 V
        for _ in range(10):
            volts = active_board.read().volts
            assert is_multiple_of_step(volts, lo, step), (volts - lo) / step
            active_board.write(COMMAND_V)
            board_factory.let_time_pass(active_board)

    # write -------------------------------------------------------------------------------------

    def test_write_clips_to_the_da_range(self, board_factory, active_board, rig):
        lo, hi = rig.io.da_range_v
        written = active_board.write([15.0, -15.0, 0.0, 0.0, 0.0, 0.0])
        np.testing.assert_array_equal(written, [hi, lo, 0.0, 0.0, 0.0, 0.0])
        assert (hi, lo) == (10.0, -10.0)
        assert active_board.writes == 1 and active_board.refused_writes == 0
        board_factory.let_time_pass(active_board)
        if board_factory.applied_valves is not None:
            applied = board_factory.applied_valves(active_board)
            step = da_step(rig)
            # One DA step: the top code of an n-bit DA is hi - step, so +10 V comes out 1 step low.
            assert np.all(np.abs(applied - written) <= step * (1 + 1e-12)), applied
            assert is_multiple_of_step(applied, lo, step), applied

    def test_write_returns_the_command_inside_the_range_unchanged(self, board_factory,
                                                                  active_board, rig):
        written = active_board.write(COMMAND_V)
        np.testing.assert_array_equal(written, COMMAND_V)
        board_factory.let_time_pass(active_board)
        if board_factory.applied_valves is not None:
            applied = board_factory.applied_valves(active_board)
            # Half a DA step: the DA rounds to the nearest code.
            assert np.all(np.abs(applied - COMMAND_V) <= 0.5 * da_step(rig) * (1 + 1e-12))

    @pytest.mark.parametrize("bad", [
        pytest.param([1.0, 2.0, 3.0, 4.0, 5.0], id="length-5"),
        pytest.param([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], id="length-7"),
        pytest.param([math.nan, 0.0, 0.0, 0.0, 0.0, 0.0], id="nan"),
        pytest.param([0.0, 0.0, math.inf, 0.0, 0.0, 0.0], id="+inf"),
        pytest.param([0.0, 0.0, 0.0, 0.0, 0.0, -math.inf], id="-inf"),
        pytest.param(np.array([0.0, 1.0, math.nan, 0.0, 0.0, 0.0]), id="nan-ndarray"),
        pytest.param([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], id="nested-2x3"),
        pytest.param(np.zeros((6, 1)), id="ndarray-6x1"),
        pytest.param(3.0, id="scalar"),
        pytest.param(None, id="none"),
        # not numbers at all: refused like any other malformed command
        pytest.param(["a", "b", "c", "d", "e", "f"], id="strings"),
        pytest.param([[1.0, 2.0], [3.0]], id="ragged-nested"),
        pytest.param([1j, 0, 0, 0, 0, 0], id="complex"),
        pytest.param(np.array(["a", "b", "c", "d", "e", "f"]), id="string-ndarray"),
        pytest.param(np.array([1.0, 0, 0, 0, 0, None], dtype=object), id="object-ndarray-none"),
        pytest.param(np.array([1j, 0, 0, 0, 0, 0]), id="complex-ndarray"),
    ])
    def test_malformed_command_is_refused_after_nulling_the_valves(self, board_factory,
                                                                   active_board, bad):
        active_board.write(COMMAND_V)
        board_factory.let_time_pass(active_board)
        probe = board_factory.applied_valves
        if probe is not None:
            assert np.all(probe(active_board) != 0.0)  # the platform is being driven
        with pytest.raises(BoardValueError):
            active_board.write(bad)
        assert active_board.refused_writes == 1
        assert active_board.writes == 1
        assert active_board.state is BoardState.ACTIVE
        board_factory.let_time_pass(active_board)
        if probe is not None:
            # Exact: 0 V is a DA code (mid-scale), so a null is exactly zero, not merely small.
            np.testing.assert_array_equal(probe(active_board), np.zeros(6))
        # The board stays usable: the next good command goes through.
        np.testing.assert_array_equal(active_board.write(COMMAND_V), COMMAND_V)

    @pytest.mark.parametrize("huge", [1e200, -1e300])
    def test_huge_finite_command_is_clipped_not_refused(self, active_board, rig, huge):
        # Finite, however large: clipped like any out-of-range command (a sum of squares
        # would overflow to inf here and wrongly refuse it).
        lo, hi = rig.io.da_range_v
        written = active_board.write([huge, 0.0, 0.0, 0.0, 0.0, 0.0])
        np.testing.assert_array_equal(written, [hi if huge > 0 else lo, 0, 0, 0, 0, 0])
        assert active_board.refused_writes == 0

    # deactivate --------------------------------------------------------------------------------

    def test_deactivate_nulls_the_valves_and_read_still_works(self, board_factory, active_board,
                                                              rig):
        active_board.write(COMMAND_V)
        board_factory.let_time_pass(active_board)
        active_board.deactivate()
        assert active_board.state is BoardState.INACTIVE
        board_factory.let_time_pass(active_board)
        if board_factory.applied_valves is not None:
            # Exact: 0 V is a DA code.
            np.testing.assert_array_equal(board_factory.applied_valves(active_board), np.zeros(6))
        sample = active_board.read()
        assert sample.volts.shape == (rig.channel_layout.count,)
        with pytest.raises(BoardStateError):
            active_board.write(COMMAND_V)
        active_board.deactivate()  # deactivating an INACTIVE board is a no-op
        assert active_board.state is BoardState.INACTIVE
        active_board.activate()  # and it can be activated again
        np.testing.assert_array_equal(active_board.write(COMMAND_V), COMMAND_V)

    # dump valve --------------------------------------------------------------------------------

    def test_dump_valve_drains_the_supply_and_the_supply_channel_shows_it(self, board_factory,
                                                                          active_board, rig):
        supply_ch = 6 + 12  # after 6 LVDTs and the 12 chamber channels (A1, B1, ..., A6, B6)
        plo, phi = rig.io.pressure_range_pa
        pvlo, pvhi = rig.io.pressure_range_v
        to_pa = lambda v: plo + (v - pvlo) * (phi - plo) / (pvhi - pvlo)  # noqa: E731
        p0_ch = to_pa(active_board.read().volts[supply_ch])
        p0 = None if board_factory.supply_pa is None else board_factory.supply_pa(active_board)
        for _ in range(int(round(0.5 / board_factory.period_s))):
            active_board.write(np.zeros(6), dump_open=True)
            board_factory.let_time_pass(active_board)
        p1_ch = to_pa(active_board.read().volts[supply_ch])
        if p0 is not None:
            assert board_factory.supply_pa(active_board) <= 0.5 * p0
        # 1 bar: 5x the SIL transducer noise RMS (0.2 bar) plus one AD step (0.12 bar).
        assert p1_ch <= 0.5 * p0_ch + 1e5, (p0_ch, p1_ch)


# -- SIL-only -----------------------------------------------------------------------------------


@pytest.fixture
def sil_board(rig):
    board = BACKEND_FACTORIES["sil"].make_board(rig)
    board.configure()
    board.activate()
    yield board
    board.close()


def test_sil_watchdog_nulls_the_valves_without_a_da_update(sil_board, rig):
    tick = BACKEND_FACTORIES["sil"].let_time_pass
    watchdog_s = rig.io.watchdog_s  # 50 ms on both reference rigs (the default)
    sil_board.write(COMMAND_V)
    tick(sil_board)
    held = sil_board.plant.truth.valve_v.copy()
    assert np.all(held != 0.0)
    # Before the watchdog (80 % of it, 40 ms at the default) without a write: the command is
    # still applied, exactly.
    n_before = int(0.8 * watchdog_s / SIL_PERIOD_S)
    for _ in range(n_before):
        tick(sil_board)
    np.testing.assert_array_equal(sil_board.plant.truth.valve_v, held)
    # After it (watchdog + 10 ms, 60 ms at the default) without a write: the board has nulled
    # the valves, exactly 0 V.
    for _ in range(int(round((watchdog_s + 0.010) / SIL_PERIOD_S)) - n_before):
        tick(sil_board)
    np.testing.assert_array_equal(sil_board.plant.truth.valve_v, np.zeros(6))
    # A new write revives the outputs.
    sil_board.write(COMMAND_V)
    tick(sil_board)
    np.testing.assert_array_equal(sil_board.plant.truth.valve_v, held)


def test_sil_watchdog_does_not_trip_while_writes_keep_coming(sil_board, rig):
    tick = BACKEND_FACTORIES["sil"].let_time_pass
    for _ in range(int(round(3 * rig.io.watchdog_s / SIL_PERIOD_S))):
        sil_board.write(COMMAND_V)
        tick(sil_board)
    assert np.all(sil_board.plant.truth.valve_v != 0.0)


class _Stub(Board):
    """A backend whose read returns whatever the test puts in ``volts``."""

    name = "stub"

    def __init__(self, rig, volts):
        super().__init__(rig)
        self.volts = volts

    def _read(self):
        return 0.0, self.volts

    def _write(self, valve_v, dump_open):
        pass


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", [0, 5, 19])
def test_read_refuses_a_non_finite_channel_anywhere(motion_bed, bad, where):
    from hal.base import BoardIOError

    volts = np.linspace(-1.0, 1.0, 20)
    volts[where] = bad
    board = _Stub(motion_bed, volts)
    board.configure()
    with pytest.raises(BoardIOError, match="non-finite"):
        board.read()
    for ok in (np.linspace(-1.0, 1.0, 20), np.arange(20), np.full(20, 1e308), np.zeros(20, np.float32)):
        board.volts = ok
        assert board.read().volts is ok
    board.volts = np.zeros(19)
    with pytest.raises(BoardIOError, match="channels"):
        board.read()
