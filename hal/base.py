"""The HAL interface: one small contract that every board backend (SIL plant, serial DAQ, CAN
DAQ) fulfils.

A board has AD inputs (six LVDT channels, then the pressure channels) and outputs (six servo
valve voltages and the dump valve). The public :meth:`Board.read` and :meth:`Board.write` own
every shared check; a backend fills only the narrow hooks ``_open``, ``_read``, ``_write`` and
``_close``, so it cannot forget a check it never has to write (the python-can ``BusABC``
pattern).

Lifecycle (ros2_control's): ``UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE``,
``deactivate()`` back to INACTIVE (valves nulled first), ``close()`` to FINALIZED from anywhere.
``read()`` works when INACTIVE or ACTIVE; ``write()`` only when ACTIVE. A write with a wrong
shape or a non-finite value is refused with :class:`BoardValueError` *after* the valves have
been nulled, so a caller's mistake can never leave the platform moving on its last command.

``reopen()`` is the way back after a board error (the loop's ``reset``): it brings the link up
again (close, open with its handshake, a first fresh sample) within a timeout of its own,
``board.reopen_timeout_s`` (seconds, not the cycle's half period), trying again until then, and
returns that sample. A reopen that cannot open the device leaves the board in one defined
state: UNCONFIGURED, its device released, :attr:`Board.gone` saying why; ``read()`` and
``write()`` then raise :class:`BoardGone` (a :class:`BoardIOError`, what the loop's error path
takes), ``reopen()`` tries again, ``close()`` finalizes.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from stewartd.errors import LINK_ERROR_KINDS, StewartdError  # noqa: F401 - the kinds a board counts

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class HALError(StewartdError):
    """Base of the errors a board raises."""


class BoardStateError(HALError, RuntimeError):
    """Raised when a call does not fit the board's lifecycle state (e.g. write before activate)."""


class BoardValueError(HALError, ValueError):
    """Raised when a command is malformed (shape, NaN, infinity). The valves are nulled first."""


class BoardIOError(HALError, OSError):
    """Raised when the board cannot be reached or answers garbage (drivers)."""


class BoardTimeout(BoardIOError, TimeoutError):
    """Raised by :meth:`Board.read` when the board does not answer within
    :attr:`Board.read_timeout_s`."""


class BoardGone(BoardIOError):
    """Raised by :meth:`Board.reopen` when the device could not be opened again within the
    reopen's timeout, and then by :meth:`Board.read` and :meth:`Board.write` until a reopen
    succeeds: the board is gone (unplugged, powered off, not answering its hello)."""


#: between two tries of a reopen: a USB adapter that is re-enumerating, a board booting
REOPEN_RETRY_S = 0.05
#: a reopened board's first sample: the wait of one try (a board that opened answers a
#: sample request within a few frame times; one that does not is opened again)
FIRST_SAMPLE_S = 0.1


class BoardState(Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


@dataclass(frozen=True, slots=True)
class ADSample:
    """One read of every AD channel: ``volts`` (6 LVDTs, then the pressure channels) taken at
    ``time_s`` on the board's clock (the simulation clock for SIL)."""

    time_s: float
    volts: np.ndarray


class Board(ABC):
    """A DAQ board behind the HAL. Subclasses set ``name`` and fill the hooks."""

    name: ClassVar[str] = "abstract"
    #: True for a board on the simulated clock: time moves only when :meth:`advance` is called
    #: (the lockstep clock); a hardware board runs on its own clock and leaves it False
    lockstep: ClassVar[bool] = False

    def __init__(self, rig: RigConfig):
        self.rig = rig
        self.state = BoardState.UNCONFIGURED
        self.channels = rig.channel_layout.count
        self._da_lo, self._da_hi = rig.io.da_range_v
        self._null = np.zeros(6)
        self.writes = 0
        self.refused_writes = 0
        #: the longest a read may take: half a control period. A backend that cannot answer
        #: in it raises :class:`BoardTimeout` rather than wait (the loop's cycle must end)
        self.read_timeout_s = 0.5 / rig.loop.rate_hz
        #: how long :meth:`reopen` tries to bring the link up again (``board.reopen_timeout_s``)
        self.reopen_timeout_s = rig.board.reopen_timeout_s
        #: why the last reopen failed to open the device (None: not gone); see :meth:`reopen`
        self.gone: str | None = None

    # -- lifecycle -------------------------------------------------------------------------

    def configure(self) -> None:
        if self.state is not BoardState.UNCONFIGURED:
            raise BoardStateError(f"{self.name}: configure() needs UNCONFIGURED, board is {self.state.name}")
        self._open()
        self.gone = None
        self.state = BoardState.INACTIVE

    def activate(self) -> None:
        if self.state is not BoardState.INACTIVE:
            raise BoardStateError(f"{self.name}: activate() needs INACTIVE, board is {self.state.name}")
        self.state = BoardState.ACTIVE

    def deactivate(self) -> None:
        if self.state is BoardState.ACTIVE:
            self._write(self._null, False)
            self.state = BoardState.INACTIVE

    def close(self) -> None:
        """Null the valves (if ACTIVE) and release the device. Never raises for a board that
        is gone: its watchdog nulls the valves, and the device is released all the same."""
        try:
            if self.state is BoardState.ACTIVE:
                try:
                    self._write(self._null, False)
                except BoardIOError:
                    pass  # unreachable board: its own watchdog acts
            if self.state in (BoardState.ACTIVE, BoardState.INACTIVE):
                self._close()
        finally:
            self.state = BoardState.FINALIZED

    def reopen(self, timeout_s: float | None = None) -> ADSample:
        """Bring the link up again and return its first fresh sample, back to ACTIVE: the
        loop's ``reset`` after a board error, only from a safe state (valves at null, nothing
        under control). Needs INACTIVE or ACTIVE, or a board a reopen left gone.

        One try: close and open the device (``_reopen``: the backend's handshake), then one
        read that may wait :data:`FIRST_SAMPLE_S` (not the cycle's ``read_timeout_s``). Tries
        again every :data:`REOPEN_RETRY_S` until ``timeout_s`` (default
        :attr:`reopen_timeout_s`) has passed; a try begun in time is finished (a backend's
        hello wait may add to it). A board on the simulated clock tries once: its time does
        not pass while a reopen waits.

        When the last try could not open the device, the device is released and the board
        left UNCONFIGURED with :attr:`gone` set (read and write raise :class:`BoardGone`) and
        :class:`BoardGone` is raised; when it opened but gave no good sample, the board stays
        ACTIVE and that error is raised (a :class:`BoardIOError`)."""
        state = self.state
        if not (state is _ACTIVE or state is _INACTIVE
                or (state is BoardState.UNCONFIGURED and self.gone is not None)):
            raise BoardStateError(f"{self.name}: reopen() needs INACTIVE or ACTIVE, board is {self.state.name}")
        wait_s = self.reopen_timeout_s if timeout_s is None else float(timeout_s)
        start = time.monotonic()
        deadline = start + wait_s
        while True:
            opened = False
            try:
                try:
                    if self.state is BoardState.UNCONFIGURED:
                        self._open()  # gone: its device was released when the reopen failed
                    else:
                        self._reopen()
                except BoardIOError:
                    raise
                except Exception as err:  # noqa: BLE001 (a device library's own error)
                    raise BoardIOError(f"{self.name}: {type(err).__name__}: {err}") from None
                opened = True
                self.gone = None
                self.state = BoardState.ACTIVE
                return self._first_sample(deadline)
            except BoardIOError as err:
                last = err
                if not opened:
                    self._release()
            if self.lockstep or time.monotonic() + REOPEN_RETRY_S >= deadline:
                break
            time.sleep(REOPEN_RETRY_S)
        if self.lockstep:
            tried = ""
        else:
            tried = f" (tried for {time.monotonic() - start:.1f} s"
        if opened:
            if not tried:
                raise last
            raise BoardIOError(f"{last}{tried}: it opens but gives no good sample)") from None
        reason = str(last).removeprefix(f"{self.name}: ")
        self.gone = reason
        raise BoardGone(f"{self.name}: the board is gone: {reason}{tried}" + (
            "; connect it, then reset again)" if tried else "")) from None

    def _first_sample(self, deadline: float) -> ADSample:
        """The reopened link's first sample: one read that may wait :data:`FIRST_SAMPLE_S`
        (what is left of the reopen's time if that is less; never less than a cycle's read)."""
        cycle_timeout = self.read_timeout_s
        self.read_timeout_s = max(cycle_timeout, min(FIRST_SAMPLE_S, deadline - time.monotonic()))
        try:
            return self.read()
        finally:
            self.read_timeout_s = cycle_timeout

    def _release(self) -> None:
        """A reopen could not open the device: release what it holds (never raising), and
        the board is UNCONFIGURED until a reopen or a configure opens it again."""
        try:
            self._close()
        except Exception:  # noqa: BLE001 (a device half open or gone: released all the same)
            pass
        self.state = BoardState.UNCONFIGURED

    def _reopen(self) -> None:
        """Hook of :meth:`reopen`. Default: ``_close`` then ``_open``."""
        self._close()
        self._open()

    def advance(self, dt_s: float) -> None:
        """The lockstep clock's tick (simulated boards only)."""
        raise BoardStateError(f"{self.name}: this board runs on its own clock, not in lockstep")

    def __enter__(self) -> Board:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- I/O -------------------------------------------------------------------------------

    def read(self) -> ADSample:
        """Read every AD channel. Raises :class:`BoardStateError` unless INACTIVE or ACTIVE, and
        :class:`BoardIOError` if the backend returns the wrong number of channels or NaN."""
        state = self.state
        if state is not _ACTIVE and state is not _INACTIVE:
            self._not_open("read")
        time_s, volts = self._read()
        if volts.shape != (self.channels,) or not _all_finite(volts):
            raise BoardIOError(f"{self.name}: the board returned {volts.shape} channels or "
                               f"non-finite values; {self.channels} finite volts expected")
        return ADSample(float(time_s), volts)

    def write(self, valve_v: object, dump_open: bool = False) -> np.ndarray:
        """Write six valve voltages (clipped to the DA range) and the dump valve. Returns the
        volts written. A malformed command nulls the valves, then raises BoardValueError."""
        if self.state is not _ACTIVE:
            self._not_open("write", "ACTIVE")
        v = self._as_volts(valve_v)
        if v is None:
            self.refused_writes += 1
            self._write(self._null, bool(dump_open))
            raise BoardValueError(f"{self.name}: valve command must be six finite volts, got "
                                  f"{valve_v!r}; valves nulled")
        v = _maximum(v, self._da_lo)  # np.clip(v, lo, hi) without np.clip's overhead
        _minimum(v, self._da_hi, out=v)
        self._write(v, bool(dump_open))
        self.writes += 1
        return v

    def _not_open(self, op: str, needs: str = "INACTIVE or ACTIVE") -> None:
        """A read or write in a state that does not take it: :class:`BoardGone` after a
        failed reopen (the loop's error path takes it), else :class:`BoardStateError`."""
        if self.state is BoardState.UNCONFIGURED and self.gone is not None:
            raise BoardGone(f"{self.name}: {op}() on a board that is gone ({self.gone}); "
                            "reset reopens it")
        raise BoardStateError(f"{self.name}: {op}() needs {needs}, board is {self.state.name}")

    @staticmethod
    def _as_volts(valve_v: object) -> np.ndarray | None:
        """Six finite float volts, or None for anything else (strings, ragged or complex input,
        objects, NaN, infinity, the wrong shape)."""
        if isinstance(valve_v, np.ndarray) and valve_v.dtype == np.float64:
            v = valve_v
        else:
            try:
                raw = np.asarray(valve_v)
                if raw.dtype.kind == "c":  # complex: dropping the imaginary part is no answer
                    return None
                v = raw.astype(np.float64)
            except (TypeError, ValueError):
                return None
        if v.shape != (6,) or not all(map(math.isfinite, v.tolist())):
            return None
        return v

    # -- hooks -----------------------------------------------------------------------------

    def _open(self) -> None:  # noqa: B027 (optional hook)
        """Open the device (port, bus, plant). Default: nothing."""

    @abstractmethod
    def _read(self) -> tuple[float, np.ndarray]:
        """Return (time_s, volts) for every AD channel."""

    @abstractmethod
    def _write(self, valve_v: np.ndarray, dump_open: bool) -> None:
        """Drive the DA outputs with checked, clipped volts."""

    def _close(self) -> None:  # noqa: B027 (optional hook)
        """Release the device. Default: nothing."""


def _all_finite(a: np.ndarray) -> bool:
    """Every entry finite. For float64 (every backend's case) the Python floats are checked:
    cheaper than ``np.isfinite(a).all()`` on a few channels, and raises no floating-point flag."""
    if a.dtype == np.float64:
        return all(map(math.isfinite, a.tolist()))
    return bool(np.isfinite(a).all())


# (typed: numpy's ufuncs return Any)
_maximum: Callable[..., np.ndarray] = np.maximum
_minimum: Callable[..., np.ndarray] = np.minimum
# the I/O paths test the state by identity against these (an Enum attribute lookup is slower)
_ACTIVE = BoardState.ACTIVE
_INACTIVE = BoardState.INACTIVE
