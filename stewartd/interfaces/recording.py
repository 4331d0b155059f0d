"""Per-cycle telemetry: the file format; record every control cycle to it, read it back, and
write a recording from the daemon's stream (:class:`StreamWriter`).

File format (version 2; version 1, without ``link_errors``, still reads)
-----------------------
A recording is a sequence of *frames*. Each frame is a 4-byte big-endian unsigned length
followed by that many bytes of one msgpack map. Frame 0 is the header::

    {"format": "stewartd-telemetry", "version": 2,
     "config_toml": <the rig configuration text>, "config_sha256": <sha256 hex of its UTF-8>,
     "meta": {...}, "fields": [[name, width, dtype], ...], "frame_cycles": n}

Frames 1, 2, ... each hold up to ``frame_cycles`` control cycles::

    {"n": cycles, "data": {name: <raw little-endian bytes of an (n, width) array>, ...}}

with every field of the header present in every frame, rows in C order (cycle-major). All but
the last frame hold ``frame_cycles`` cycles (the recorder writes a partial frame only on
close). There is no end marker: a file cut between two frames reads as a complete, shorter
recording; a file cut *inside* a frame (a crash mid-write) reads back its complete frames with
``truncated = True``.

The schema is fixed (:data:`FIELDS`); a recorder may store any subset of it. Units are SI:
poses in m and rad (surge, sway, heave, roll, pitch, yaw), leg lengths in m, leg speeds in m/s,
valve commands in V, pressures in Pa (gauge; chamber A and B of leg 1, ..., leg 6, supply,
return: the AD channel order), times in s. ``faults`` is a bit mask, ``state`` the loop's
state code.

Cost
----
:meth:`Recorder.record` writes into preallocated numpy buffers and touches the disk only when a
frame is full (every ``frame_cycles`` cycles, one ``write`` of about 85 kB for all fields at
250 cycles). That cycle also packs the frame and resets the buffers, so it costs more than the
others.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import msgpack
import numpy as np

from stewartd.errors import LINK_ERROR_KINDS, StewartdError
from stewartd.files import open_regular
from stewartd.interfaces.framing import MAX_PAYLOAD_BYTES, PREFIX, frame_bytes

FORMAT = "stewartd-telemetry"
VERSION = 2
#: versions this reader reads (1 had no ``link_errors``: a file of it simply lacks the field)
READABLE_VERSIONS = (1, 2)

#: The per-cycle schema: field name -> (width, dtype). Order is the file's and the CSV's order.
FIELDS: Mapping[str, tuple[int, str]] = MappingProxyType({
    "t_s": (1, "float64"),            # cycle time stamp (s)
    "state": (1, "uint8"),            # loop state code
    "pose_cmd": (6, "float64"),       # commanded pose (m, rad)
    "y_d": (6, "float64"),            # desired leg lengths (m)
    "y_m": (6, "float64"),            # measured leg lengths (m)
    "y_dot_est": (6, "float64"),      # estimated leg speeds (m/s)
    "pose_est": (6, "float64"),       # forward kinematics of the measured legs (m, rad)
    "valve_v": (6, "float32"),        # servo-valve commands (V)
    "pressures_pa": (14, "float32"),  # A1, B1, ..., A6, B6, supply, return (Pa, gauge)
    "compute_s": (1, "float32"),      # compute time of the cycle (s)
    "lateness_s": (1, "float32"),     # wake-up lateness of the cycle (s)
    "faults": (1, "uint32"),          # fault bit mask
    "link_errors": (8, "uint32"),     # the board link's error counts (LINK_ERROR_KINDS), since start
})

_POSE_COMPONENTS = ("surge_m", "sway_m", "heave_m", "roll_rad", "pitch_rad", "yaw_rad")
_PRESSURE_COMPONENTS = tuple(f"p_{c}{leg}_pa" for leg in range(1, 7) for c in "ab") + (
    "p_supply_pa", "p_return_pa")

# Bound on a data frame's msgpack overhead beyond the raw arrays: the map headers, "n" and
# its value, and per field its key and a bin header (5 bytes). Generous on purpose; it only
# serves to tell a corrupt length prefix from a truncated frame.
_FRAME_OVERHEAD = 64
_FIELD_OVERHEAD = 16


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class TelemetryError(StewartdError):
    """Base of telemetry errors."""


class TelemetryFormatError(TelemetryError, ValueError):
    """Raised when a recording cannot be read: not a telemetry file, an unknown version, a
    frame that is not valid msgpack or does not fit the header. ``path`` is the file,
    ``frame`` the frame index (0 is the header, data frames count from 1) and ``reason`` what
    was wrong."""

    def __init__(self, path, frame: int, reason: str):
        self.path = str(path)
        self.frame = frame
        self.reason = reason
        where = "frame 0 (header)" if frame == 0 else f"frame {frame}"
        super().__init__(f"{self.path}: {where}: {reason}")


class TelemetryValueError(TelemetryError, ValueError):
    """Raised for a bad argument: an unknown field, a value of the wrong shape or type."""


class TelemetryStateError(TelemetryError, RuntimeError):
    """Raised when a closed recorder is asked to record."""


# --------------------------------------------------------------------------------------------
# Schema helpers
# --------------------------------------------------------------------------------------------


def _dtype(name: str) -> np.dtype:
    """The little-endian numpy dtype of a schema dtype name."""
    return np.dtype(name).newbyteorder("<")


def column_names(field: str) -> tuple[str, ...]:
    """CSV column names of one field: ``t_s``; ``pose_cmd_surge_m`` ... ``pose_cmd_yaw_rad``
    (and ``pose_est_*``); ``y_m_1`` ... ``y_m_6`` for the per-leg fields; ``p_a1_pa``,
    ``p_b1_pa``, ..., ``p_supply_pa``, ``p_return_pa`` for the pressures; ``link_crc`` ...
    ``link_bus`` for the link's error counts."""
    if field not in FIELDS:
        raise TelemetryValueError(f"unknown telemetry field {field!r}: expected one of "
                                  f"{', '.join(FIELDS)}")
    width = FIELDS[field][0]
    if width == 1:
        return (field,)
    if field in ("pose_cmd", "pose_est"):
        return tuple(f"{field}_{c}" for c in _POSE_COMPONENTS)
    if field == "pressures_pa":
        return _PRESSURE_COMPONENTS
    if field == "link_errors":
        return tuple(f"link_{k}" for k in LINK_ERROR_KINDS)
    return tuple(f"{field}_{k}" for k in range(1, width + 1))


def _select(fields) -> tuple[str, ...]:
    if fields is None:
        return tuple(FIELDS)
    if isinstance(fields, (str, bytes)):
        raise TelemetryValueError(f"fields must be a sequence of field names, not {fields!r}")
    names = list(fields)
    unknown = [n for n in names if n not in FIELDS]
    if unknown:
        raise TelemetryValueError(f"unknown telemetry field(s) {', '.join(map(repr, unknown))}: "
                                  f"expected some of {', '.join(FIELDS)}")
    if len(set(names)) != len(names):
        raise TelemetryValueError(f"fields named more than once: {names}")
    if not names:
        raise TelemetryValueError("a recorder needs at least one field")
    return tuple(n for n in FIELDS if n in names)  # the schema's order, whatever the caller's


def _row_bytes(names: Iterable[str]) -> int:
    return sum(FIELDS[n][0] * _dtype(FIELDS[n][1]).itemsize for n in names)


def _max_frame_bytes(names: tuple[str, ...], frame_cycles: int) -> int:
    return (frame_cycles * _row_bytes(names) + _FRAME_OVERHEAD
            + sum(len(n) + _FIELD_OVERHEAD for n in names))




def make_header(config_text: str, meta: Mapping, names: tuple[str, ...], frame_cycles: int) -> dict:
    """Frame 0 of a recording (and the reply to a telemetry subscription)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "config_toml": config_text,
        "config_sha256": hashlib.sha256(config_text.encode("utf-8")).hexdigest(),
        "meta": dict(meta),
        "fields": [[n, FIELDS[n][0], FIELDS[n][1]] for n in names],
        "frame_cycles": frame_cycles,
    }


# --------------------------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------------------------


class _Discard:
    """Sink for a known field that this recorder does not store."""

    __slots__ = ()

    def __setitem__(self, index, value) -> None:
        pass


_DISCARD = _Discard()


class Recorder:
    """Record control cycles to ``path`` (created or overwritten).

    ``config_text`` is the rig configuration as read (stored verbatim with its SHA-256),
    ``meta`` any msgpack-serialisable dict (run id, scenario, software version...), ``fields``
    a subset of :data:`FIELDS` (default all; stored in the schema's order) and
    ``frame_cycles`` the number of cycles per frame (250 = 4 writes a second at 1 kHz).

    The header is written and flushed at construction. :meth:`record` stores one cycle;
    :meth:`close` writes the partial last frame. Use as a context manager so the partial frame
    is written even when the loop raises.
    """

    def __init__(self, path, config_text: str, meta: dict, fields=None, frame_cycles: int = 250):
        if not isinstance(config_text, str):
            raise TelemetryValueError(f"config_text must be str, got {type(config_text).__name__}")
        if not isinstance(meta, Mapping):
            raise TelemetryValueError(f"meta must be a dict, got {type(meta).__name__}")
        if isinstance(frame_cycles, bool) or not isinstance(frame_cycles, int) or frame_cycles < 1:
            raise TelemetryValueError(f"frame_cycles must be an integer >= 1, got {frame_cycles!r}")
        names = _select(fields)
        if _max_frame_bytes(names, frame_cycles) > MAX_PAYLOAD_BYTES:
            raise TelemetryValueError(f"frame_cycles {frame_cycles} makes a frame larger than "
                                      f"the 4-byte length prefix allows")
        header = make_header(config_text, meta, names, frame_cycles)
        try:
            payload = msgpack.packb(header, use_bin_type=True)
        except (TypeError, ValueError, OverflowError) as exc:
            raise TelemetryValueError(f"meta cannot be stored as msgpack: {exc}") from exc

        self.path = Path(path)
        self.fields = names
        self.frame_cycles = frame_cycles
        self.header = header
        self.cycles = 0  # cycles recorded, including those not yet written
        self._n = frame_cycles
        self._i = 0
        self._buffers: dict[str, np.ndarray] = {}
        self._fill: dict[str, float | int] = {}
        # What record() assigns into: the (n, width) buffer, a 1-D view of it for width-1 fields
        # (so a scalar is a scalar store), or a sink for a known field that is not recorded.
        self._rows: dict[str, Any] = {n: _DISCARD for n in FIELDS}
        for n in names:
            width, dt = FIELDS[n]
            dtype = _dtype(dt)
            buf = np.empty((frame_cycles, width), dtype=dtype)
            fill = math.nan if dtype.kind == "f" else 0
            buf.fill(fill)
            self._buffers[n] = buf
            self._fill[n] = fill
            self._rows[n] = buf[:, 0] if width == 1 else buf
        self._fh = open_regular(self.path, "wb")
        self._closed = False
        try:
            self._fh.write(frame_bytes(payload))
            self._fh.flush()
        except BaseException:
            self._fh.close()
            self._closed = True
            raise

    # -- recording ------------------------------------------------------------------------

    def record(self, **values) -> None:
        """Store one cycle. Keywords are field names: a scalar for a width-1 field, a sequence
        or array of the field's width otherwise; values are cast to the field's dtype.

        A field left out keeps NaN (float fields) or 0 (integer fields) for this cycle. A known
        field that this recorder does not store is ignored, so the loop can always pass
        everything. An unknown name or a value that does not fit raises
        :class:`TelemetryValueError` and the cycle is not recorded. Writes to disk (and may
        raise ``OSError``) only on the call that fills a frame.
        """
        if self._closed:
            raise TelemetryStateError(f"{self.path}: record() on a closed recorder")
        i = self._i
        rows = self._rows
        try:
            for name, value in values.items():
                rows[name][i] = value
        except KeyError:
            self._clear_row(i)
            bad = [n for n in values if n not in FIELDS]
            raise TelemetryValueError(f"unknown telemetry field(s) {', '.join(map(repr, bad))}: "
                                      f"expected some of {', '.join(FIELDS)}") from None
        except (ValueError, TypeError, OverflowError) as exc:
            self._clear_row(i)
            raise TelemetryValueError(
                f"field {name!r}: cannot store {value!r} as {FIELDS[name][0]} x "
                f"{FIELDS[name][1]}: {exc}") from exc
        i += 1
        self.cycles += 1
        if i == self._n:
            self._write_frame(i)
            i = 0
        self._i = i

    def _clear_row(self, i: int) -> None:
        for n, buf in self._buffers.items():
            buf[i] = self._fill[n]

    def _write_frame(self, n: int) -> None:
        data = {name: buf[:n].tobytes() for name, buf in self._buffers.items()}
        payload = msgpack.packb({"n": n, "data": data}, use_bin_type=True)
        for name, buf in self._buffers.items():
            buf.fill(self._fill[name])
        self._fh.write(frame_bytes(payload))
        self._fh.flush()  # to the OS: a crash of this process then loses at most one frame

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Write the partial frame (if any) and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._i:
                self._write_frame(self._i)
                self._i = 0
        finally:
            self._fh.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"Recorder({str(self.path)!r}, fields={list(self.fields)}, "
                f"frame_cycles={self.frame_cycles}, cycles={self.cycles}, closed={self._closed})")


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    """A recording read back by :func:`read_recording`.

    ``arrays`` maps each recorded field to an ``(N, width)`` array (the field's dtype, native
    byte order) concatenated over the frames; ``truncated`` is True when the file ended inside
    a frame (that frame is dropped); ``frames`` is the number of complete data frames.
    """

    path: Path
    header: dict
    config_toml: str
    config_sha256: str
    arrays: dict
    truncated: bool
    frames: int

    @property
    def meta(self) -> dict:
        return self.header["meta"]

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.arrays)

    @property
    def frame_cycles(self) -> int:
        return self.header["frame_cycles"]

    def __len__(self) -> int:
        for a in self.arrays.values():
            return int(a.shape[0])
        return 0

    def __repr__(self) -> str:
        return (f"Recording({str(self.path)!r}, cycles={len(self)}, fields={list(self.fields)}, "
                f"frames={self.frames}, truncated={self.truncated})")


def _unpack(path, frame: int, payload: bytes):
    try:
        return msgpack.unpackb(payload, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise TelemetryFormatError(path, frame, f"not valid msgpack ({type(exc).__name__}: "
                                                f"{exc})") from None


def _check_header(path, h) -> tuple[tuple[str, ...], int]:
    def bad(reason):
        return TelemetryFormatError(path, 0, reason)

    if not isinstance(h, dict):
        raise bad(f"not a {FORMAT} file (header is a {type(h).__name__}, not a map)")
    if h.get("format") != FORMAT:
        raise bad(f"not a {FORMAT} file (format {h.get('format')!r})")
    version = h.get("version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise bad(f"unsupported version {version!r} (this reader knows versions "
                  f"{', '.join(map(str, READABLE_VERSIONS))})")
    missing = [k for k in ("config_toml", "config_sha256", "meta", "fields", "frame_cycles")
               if k not in h]
    if missing:
        raise bad(f"header lacks {', '.join(missing)}")
    text, digest = h["config_toml"], h["config_sha256"]
    if not isinstance(text, str) or not isinstance(digest, str):
        raise bad("config_toml and config_sha256 must be strings")
    actual = hashlib.sha256(text.encode("utf-8")).hexdigest()
    if actual != digest:
        raise bad(f"config_sha256 {digest} does not match the stored config text ({actual})")
    if not isinstance(h["meta"], dict):
        raise bad(f"meta is a {type(h['meta']).__name__}, not a map")
    n = h["frame_cycles"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise bad(f"frame_cycles must be an integer >= 1, got {n!r}")
    fields = h["fields"]
    if not isinstance(fields, list) or not fields:
        raise bad("fields must be a non-empty list of [name, width, dtype]")
    names = []
    for entry in fields:
        if not (isinstance(entry, list) and len(entry) == 3):
            raise bad(f"field entry {entry!r} is not [name, width, dtype]")
        name, width, dt = entry
        if name not in FIELDS:
            raise bad(f"unknown field {name!r}")
        if (width, dt) != FIELDS[name] or isinstance(width, bool):
            raise bad(f"field {name!r} is {width!r} x {dt!r}, the schema says "
                      f"{FIELDS[name][0]} x {FIELDS[name][1]}")
        if name in names:
            raise bad(f"field {name!r} listed twice")
        names.append(name)
    return tuple(names), n


def read_recording(path) -> Recording:
    """Read a recording written by :class:`Recorder`.

    A file cut inside its last frame (as after a crash mid-write) gives the complete frames and
    ``truncated = True``. Anything else that does not fit the format raises
    :class:`TelemetryFormatError` with the file and the frame index: a header that is not
    ``stewartd-telemetry`` version 1 or 2, a config text that does not match its SHA-256, a frame
    that is not msgpack, a frame whose fields or byte counts do not match the header, a length
    prefix larger than any frame of this header could be.
    """
    p = Path(path)
    with open_regular(p, "rb") as fh:
        prefix = fh.read(PREFIX.size)
        if len(prefix) < PREFIX.size:
            raise TelemetryFormatError(p, 0, f"file too short for a header ({len(prefix)} bytes)")
        (length,) = PREFIX.unpack(prefix)
        payload = fh.read(length)
        if len(payload) < length:
            raise TelemetryFormatError(p, 0, f"header truncated: {len(payload)} of {length} bytes")
        header = _unpack(p, 0, payload)
        names, frame_cycles = _check_header(p, header)
        dtypes = {n: np.dtype(FIELDS[n][1]).newbyteorder("<") for n in names}
        widths = {n: FIELDS[n][0] for n in names}
        max_len = _max_frame_bytes(names, frame_cycles)
        parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
        truncated = False
        frame = 0
        while True:
            prefix = fh.read(PREFIX.size)
            if not prefix:
                break
            frame += 1
            if len(prefix) < PREFIX.size:
                truncated = True
                break
            (length,) = PREFIX.unpack(prefix)
            if length > max_len:
                raise TelemetryFormatError(
                    p, frame, f"length prefix {length} bytes exceeds the largest possible frame "
                              f"({max_len} bytes for {frame_cycles} cycles)")
            payload = fh.read(length)
            if len(payload) < length:
                truncated = True
                break
            body = _unpack(p, frame, payload)
            if not isinstance(body, dict) or set(body) != {"n", "data"}:
                keys = sorted(body) if isinstance(body, dict) else type(body).__name__
                raise TelemetryFormatError(p, frame, f"expected a map with n and data, got {keys}")
            n, data = body["n"], body["data"]
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= frame_cycles:
                raise TelemetryFormatError(p, frame, f"cycle count n = {n!r} outside 1 .. "
                                                     f"{frame_cycles}")
            if not isinstance(data, dict) or set(data) != set(names):
                got = sorted(map(str, data)) if isinstance(data, dict) else type(data).__name__
                raise TelemetryFormatError(p, frame, f"fields {got} do not match the header's "
                                                     f"{list(names)}")
            for name in names:
                raw = data[name]
                expected = n * widths[name] * dtypes[name].itemsize
                if not isinstance(raw, bytes) or len(raw) != expected:
                    size = len(raw) if isinstance(raw, (bytes, str)) else type(raw).__name__
                    raise TelemetryFormatError(
                        p, frame, f"field {name!r}: {size} bytes, expected {expected} "
                                  f"({n} cycles x {widths[name]} x {dtypes[name].itemsize})")
                parts[name].append(np.frombuffer(raw, dtype=dtypes[name]).reshape(n, widths[name]))
    complete = frame - 1 if truncated else frame
    arrays = {}
    for name in names:
        native = np.dtype(FIELDS[name][1])
        if parts[name]:
            arrays[name] = np.concatenate(parts[name]).astype(native, copy=False)
        else:
            arrays[name] = np.empty((0, widths[name]), dtype=native)
    return Recording(path=p, header=header, config_toml=header["config_toml"],
                     config_sha256=header["config_sha256"], arrays=arrays, truncated=truncated,
                     frames=complete)


def _as_recording(recording_or_path) -> Recording:
    if isinstance(recording_or_path, Recording):
        return recording_or_path
    if isinstance(recording_or_path, (str, os.PathLike)):
        return read_recording(recording_or_path)
    raise TelemetryValueError(f"expected a Recording or a path, got "
                              f"{type(recording_or_path).__name__}")



class StreamWriter:
    """Write a recording from a telemetry stream: the subscription's header as frame 0, then
    each frame as it arrives (checked against the header, so a file written from a stream
    reads back with :func:`read_recording`)."""

    def __init__(self, path, header: Mapping):
        names, frame_cycles = _check_header(path, dict(header))
        self._row_bytes = {n: FIELDS[n][0] * _dtype(FIELDS[n][1]).itemsize for n in names}
        self._frame_cycles = frame_cycles
        self.path = Path(path)
        self.cycles = 0
        self.frames = 0
        self._fh = open_regular(self.path, "wb")
        self._fh.write(frame_bytes(msgpack.packb(dict(header), use_bin_type=True)))
        self._fh.flush()

    def write(self, frame: Mapping) -> None:
        n, data = frame.get("n"), frame.get("data")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self._frame_cycles:
            raise TelemetryValueError(f"stream frame {self.frames + 1}: cycle count {n!r} outside "
                                      f"1 .. {self._frame_cycles}")
        if not isinstance(data, Mapping) or set(data) != set(self._row_bytes):
            raise TelemetryValueError(f"stream frame {self.frames + 1}: fields do not match the header")
        for name, size in self._row_bytes.items():
            if not isinstance(data[name], bytes) or len(data[name]) != n * size:
                raise TelemetryValueError(f"stream frame {self.frames + 1}: field {name!r} has the "
                                          f"wrong size")
        self._fh.write(frame_bytes(msgpack.packb({"n": n, "data": dict(data)}, use_bin_type=True)))
        self.cycles += n
        self.frames += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
