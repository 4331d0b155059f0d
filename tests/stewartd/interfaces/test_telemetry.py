"""Per-cycle telemetry: the binary recording, reading it back, CSV export and the plot."""

from __future__ import annotations

import csv
import hashlib
import struct

import msgpack
import numpy as np
import pytest

from stewartd.errors import StewartdError
from stewartd.interfaces.export import export_csv, plot_recording
from stewartd.interfaces.recording import (
    FIELDS,
    Recorder,
    Recording,
    TelemetryFormatError,
    TelemetryStateError,
    TelemetryValueError,
    column_names,
    read_recording,
)

N_CYCLES = 1234
FRAME = 250
# Non-ASCII on purpose: the digest is of the UTF-8 bytes, and the text must come back verbatim.
CONFIG = '# rig "motion-bed", Zürich lab\n[loop]\nrate_hz = 1000   # ±0 jitter\n'
META = {"run": "sil-0042", "scenario": "paper-roll", "seed": 7, "gains": [2e5, 100.0]}


def make_values(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random (n, width) values of every field: full-mantissa float64, every uint8 and a
    spread of uint32 bit masks (including the top bit)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (width, dtype) in FIELDS.items():
        if dtype == "uint8":
            out[name] = rng.integers(0, 256, size=(n, width)).astype(np.uint8)
        elif dtype == "uint32":
            out[name] = rng.integers(0, 2**32, size=(n, width), dtype=np.uint64).astype(np.uint32)
        else:
            # float32 fields get float64 input too: the recorder rounds them
            out[name] = rng.standard_normal((n, width)) * 10.0 ** rng.integers(-6, 7, (n, width))
    out["t_s"] = (np.arange(n) / 1000.0)[:, None]
    out["pressures_pa"] = rng.uniform(0, 21e6, size=(n, 14))
    return out


def record_all(path, values, n, fields=None, frame_cycles=FRAME, config=CONFIG, meta=META):
    names = list(FIELDS) if fields is None else list(fields)
    with Recorder(path, config, meta, fields=fields, frame_cycles=frame_cycles) as rec:
        for i in range(n):
            cycle = {}
            for name in names:
                v = values[name][i]
                cycle[name] = v[0].item() if FIELDS[name][0] == 1 else v
            rec.record(**cycle)
    return path


def split_frames(data: bytes) -> list[bytes]:
    frames, pos = [], 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        frames.append(data[pos + 4:pos + 4 + length])
        pos += 4 + length
    assert pos == len(data)
    return frames


def join_frames(payloads) -> bytes:
    return b"".join(struct.pack(">I", len(p)) + p for p in payloads)


def expected(name: str, values: np.ndarray) -> np.ndarray:
    return values.astype(np.dtype(FIELDS[name][1]))


@pytest.fixture(scope="module")
def values():
    return make_values(N_CYCLES)


@pytest.fixture(scope="module")
def recording_path(tmp_path_factory, values):
    return record_all(tmp_path_factory.mktemp("tel") / "run.stl", values, N_CYCLES)


# --- round trip ----------------------------------------------------------------------------


def test_round_trip_is_exact_including_partial_last_frame(recording_path, values):
    rec = read_recording(recording_path)
    assert isinstance(rec, Recording)
    assert len(rec) == N_CYCLES
    assert rec.frames == 5 and not rec.truncated  # 4 x 250 + 234
    assert rec.fields == tuple(FIELDS)
    for name, (width, dtype) in FIELDS.items():
        a = rec.arrays[name]
        assert a.shape == (N_CYCLES, width), name
        assert a.dtype == np.dtype(dtype), name
        want = expected(name, values[name])
        if dtype == "float64":
            # bit-exact: compare the bit patterns, not the values
            np.testing.assert_array_equal(a.view(np.uint64), want.view(np.uint64), err_msg=name)
        elif dtype == "float32":
            # stored as float32: exactly the float32 rounding of the input, and so within half
            # an ulp (relative 2**-24) of the float64 that was passed in
            np.testing.assert_array_equal(a.view(np.uint32), want.view(np.uint32), err_msg=name)
            np.testing.assert_allclose(a, values[name], rtol=2.0**-24, atol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(a, want, err_msg=name)


def test_file_layout_matches_the_format(recording_path):
    frames = split_frames(recording_path.read_bytes())
    header = msgpack.unpackb(frames[0], raw=False)
    assert list(header) == ["format", "version", "config_toml", "config_sha256", "meta",
                            "fields", "frame_cycles"]
    assert header["format"] == "stewartd-telemetry" and header["version"] == 2
    assert header["fields"] == [[n, w, d] for n, (w, d) in FIELDS.items()]
    assert header["frame_cycles"] == FRAME
    bodies = [msgpack.unpackb(f, raw=False) for f in frames[1:]]
    assert [b["n"] for b in bodies] == [250, 250, 250, 250, 234]
    for b in bodies:
        assert set(b) == {"n", "data"}
        for name, (width, dtype) in FIELDS.items():
            assert isinstance(b["data"][name], bytes)
            assert len(b["data"][name]) == b["n"] * width * np.dtype(dtype).itemsize
    # little-endian on disk, whatever the machine: the first time stamps read with '<f8'
    t = np.frombuffer(bodies[1]["data"]["t_s"], dtype="<f8")
    np.testing.assert_array_equal(t, np.arange(250, 500) / 1000.0)


def test_header_holds_config_text_and_its_sha256(recording_path):
    rec = read_recording(recording_path)
    assert rec.config_toml == CONFIG
    assert rec.config_sha256 == hashlib.sha256(CONFIG.encode("utf-8")).hexdigest()
    assert rec.header["config_sha256"] == rec.config_sha256
    assert rec.meta == META
    assert rec.frame_cycles == FRAME


def test_nothing_is_written_until_a_frame_is_full(tmp_path):
    path = tmp_path / "r.stl"
    rec = Recorder(path, CONFIG, {}, frame_cycles=10)
    header_size = path.stat().st_size
    assert header_size > 0  # the header is on disk at once
    for i in range(9):
        rec.record(t_s=i * 1e-3)
        assert path.stat().st_size == header_size
    rec.record(t_s=9e-3)
    assert path.stat().st_size > header_size
    full = path.stat().st_size
    rec.record(t_s=10e-3)
    assert path.stat().st_size == full
    rec.close()
    assert path.stat().st_size > full  # the partial frame
    assert len(read_recording(path)) == 11


def test_empty_recording_reads_back_with_zero_cycles(tmp_path):
    path = tmp_path / "empty.stl"
    Recorder(path, CONFIG, META).close()
    rec = read_recording(path)
    assert len(rec) == 0 and rec.frames == 0 and not rec.truncated
    assert rec.arrays["y_m"].shape == (0, 6)
    assert rec.arrays["y_m"].dtype == np.float64


# --- truncation ----------------------------------------------------------------------------


def _frame_offsets(data: bytes) -> list[int]:
    """Byte offset of the start of each frame (and of the end of the file)."""
    offsets, pos = [], 0
    while pos < len(data):
        offsets.append(pos)
        pos += 4 + struct.unpack(">I", data[pos:pos + 4])[0]
    return offsets + [pos]


@pytest.mark.parametrize("cut", ["in_prefix_1", "in_prefix_3", "after_prefix", "mid_payload",
                                 "last_byte"])
def test_file_cut_inside_last_frame_gives_complete_frames(tmp_path, recording_path, values, cut):
    data = recording_path.read_bytes()
    offsets = _frame_offsets(data)
    start, end = offsets[-2], offsets[-1]  # the last (partial, 234-cycle) frame
    length = {"in_prefix_1": start + 1, "in_prefix_3": start + 3, "after_prefix": start + 4,
              "mid_payload": (start + end) // 2, "last_byte": end - 1}[cut]
    path = tmp_path / "cut.stl"
    path.write_bytes(data[:length])
    rec = read_recording(path)
    assert rec.truncated
    assert rec.frames == 4 and len(rec) == 1000
    for name in FIELDS:
        np.testing.assert_array_equal(rec.arrays[name], expected(name, values[name][:1000]))


def test_file_cut_inside_a_middle_frame_keeps_the_frames_before(tmp_path, recording_path):
    data = recording_path.read_bytes()
    offsets = _frame_offsets(data)
    path = tmp_path / "cut.stl"
    path.write_bytes(data[:offsets[3] + 100])  # inside data frame 3
    rec = read_recording(path)
    assert rec.truncated and rec.frames == 2 and len(rec) == 500


def test_file_cut_between_frames_is_a_shorter_complete_recording(tmp_path, recording_path):
    data = recording_path.read_bytes()
    path = tmp_path / "cut.stl"
    path.write_bytes(data[:_frame_offsets(data)[3]])  # header + 2 data frames
    rec = read_recording(path)
    assert not rec.truncated and len(rec) == 500


def test_file_cut_inside_header_is_refused(tmp_path, recording_path):
    path = tmp_path / "cut.stl"
    path.write_bytes(recording_path.read_bytes()[:20])
    with pytest.raises(TelemetryFormatError, match="frame 0") as info:
        read_recording(path)
    assert info.value.frame == 0 and str(path) in str(info.value)


# --- corruption ----------------------------------------------------------------------------


def _rewrite(src, dst, frame: int, change):
    """Copy src to dst with frame ``frame``'s decoded map passed through ``change``."""
    frames = split_frames(src.read_bytes())
    body = msgpack.unpackb(frames[frame], raw=False)
    change(body)
    frames[frame] = msgpack.packb(body, use_bin_type=True)
    dst.write_bytes(join_frames(frames))
    return dst


def _refused(path, frame: int, *words):
    with pytest.raises(TelemetryFormatError) as info:
        read_recording(path)
    err = info.value
    assert isinstance(err, StewartdError) and isinstance(err, ValueError)
    assert err.frame == frame and err.path == str(path)
    msg = str(err)
    assert str(path) in msg and f"frame {frame}" in msg
    for w in words:
        assert w in msg, msg
    return err


def test_flipped_byte_in_format_string_is_refused(tmp_path, recording_path):
    data = bytearray(recording_path.read_bytes())
    i = data.index(b"stewartd-telemetry")
    data[i + 3] ^= 0x01  # 'w' -> 'v': still valid msgpack and UTF-8, just the wrong format
    path = tmp_path / "flip.stl"
    path.write_bytes(bytes(data))
    _refused(path, 0, "not a stewartd-telemetry file")


def test_unknown_version_is_refused(tmp_path, recording_path):
    path = _rewrite(recording_path, tmp_path / "v3.stl", 0, lambda h: h.update(version=3))
    _refused(path, 0, "version 3", "knows versions 1, 2")


def test_a_version_1_recording_without_link_errors_still_reads(tmp_path, recording_path, values):
    """Version 2 added the board link's error counts; a version 1 file is the same format
    without that field."""
    def to_v1(frame_map):
        if "version" in frame_map:
            frame_map["version"] = 1
            frame_map["fields"] = [f for f in frame_map["fields"] if f[0] != "link_errors"]
        else:
            frame_map["data"].pop("link_errors")

    frames = split_frames(recording_path.read_bytes())
    for k in range(len(frames)):
        body = msgpack.unpackb(frames[k], raw=False)
        to_v1(body)
        frames[k] = msgpack.packb(body, use_bin_type=True)
    path = tmp_path / "v1.stl"
    path.write_bytes(join_frames(frames))
    rec = read_recording(path)
    assert "link_errors" not in rec.fields and len(rec) == N_CYCLES
    np.testing.assert_array_equal(rec.arrays["y_m"], read_recording(recording_path).arrays["y_m"])


def test_field_with_wrong_byte_count_is_refused(tmp_path, recording_path):
    def shorten(body):
        body["data"]["y_m"] = body["data"]["y_m"][:-8]

    path = _rewrite(recording_path, tmp_path / "short.stl", 3, shorten)
    err = _refused(path, 3, "'y_m'", str(250 * 6 * 8 - 8), str(250 * 6 * 8))
    assert "truncated" not in str(err)


def test_frame_with_missing_field_is_refused(tmp_path, recording_path):
    path = _rewrite(recording_path, tmp_path / "missing.stl", 2,
                    lambda b: b["data"].pop("faults"))
    _refused(path, 2, "do not match")


def test_complete_frame_of_bad_msgpack_is_refused(tmp_path, recording_path):
    frames = split_frames(recording_path.read_bytes())
    frames[4] = b"\xc1" * len(frames[4])  # 0xc1 is never used in msgpack
    path = tmp_path / "garbage.stl"
    path.write_bytes(join_frames(frames))
    _refused(path, 4, "msgpack")


def test_config_that_does_not_match_its_sha256_is_refused(tmp_path, recording_path):
    path = _rewrite(recording_path, tmp_path / "sha.stl", 0,
                    lambda h: h.update(config_toml=h["config_toml"].replace("1000", "1001")))
    _refused(path, 0, "config_sha256")


def test_absurd_length_prefix_is_corruption_not_truncation(tmp_path, recording_path):
    data = bytearray(recording_path.read_bytes())
    at = _frame_offsets(bytes(data))[5]  # the last data frame
    data[at:at + 4] = struct.pack(">I", 2**31)
    path = tmp_path / "len.stl"
    path.write_bytes(bytes(data))
    _refused(path, 5, "length prefix")


def test_not_a_recording_is_refused(tmp_path):
    path = tmp_path / "other.bin"
    path.write_bytes(b"PK\x03\x04" + b"\x00" * 64)
    _refused(path, 0)


# --- subsets and missing values ------------------------------------------------------------


def test_subset_of_fields(tmp_path, values):
    fields = ["y_m", "faults", "t_s"]  # any order in; the schema's order on disk
    path = record_all(tmp_path / "sub.stl", values, 600, fields=fields)
    rec = read_recording(path)
    assert rec.fields == ("t_s", "y_m", "faults")
    assert [f[0] for f in rec.header["fields"]] == ["t_s", "y_m", "faults"]
    assert len(rec) == 600
    for name in rec.fields:
        np.testing.assert_array_equal(rec.arrays[name], expected(name, values[name][:600]))
    full = record_all(tmp_path / "full.stl", values, 600)
    assert path.stat().st_size < full.stat().st_size / 5  # 60 of 341 bytes per cycle


def test_subset_recorder_ignores_known_fields_it_does_not_store(tmp_path):
    path = tmp_path / "sub.stl"
    with Recorder(path, CONFIG, {}, fields=["t_s"]) as rec:
        rec.record(t_s=0.5, y_m=np.zeros(6), state=3)
    r = read_recording(path)
    assert r.fields == ("t_s",) and r.arrays["t_s"][0, 0] == 0.5


def test_missing_values_are_nan_or_zero_also_after_a_frame_is_reused(tmp_path):
    path = tmp_path / "missing.stl"
    with Recorder(path, CONFIG, {}, frame_cycles=4) as rec:
        for i in range(4):  # frame 1: everything set
            rec.record(t_s=i, state=5, y_m=np.full(6, 0.7), valve_v=np.ones(6), faults=9)
        for i in range(4, 10):  # frames 2 and 3: only t_s; the buffers must not keep frame 1
            rec.record(t_s=i)
    r = read_recording(path)
    assert len(r) == 10
    np.testing.assert_array_equal(r.arrays["t_s"][:, 0], np.arange(10.0))
    assert np.all(r.arrays["y_m"][:4] == 0.7) and np.all(np.isnan(r.arrays["y_m"][4:]))
    assert np.all(np.isnan(r.arrays["valve_v"][4:]))
    assert np.all(np.isnan(r.arrays["pose_cmd"]))  # never recorded
    assert np.all(np.isnan(r.arrays["compute_s"]))
    np.testing.assert_array_equal(r.arrays["state"][:, 0], [5] * 4 + [0] * 6)
    np.testing.assert_array_equal(r.arrays["faults"][:, 0], [9] * 4 + [0] * 6)


# --- misuse --------------------------------------------------------------------------------


def test_unknown_field_and_bad_value_are_refused_and_the_cycle_not_recorded(tmp_path):
    path = tmp_path / "bad.stl"
    with Recorder(path, CONFIG, {}) as rec:
        rec.record(t_s=0.0, y_m=np.zeros(6))
        with pytest.raises(TelemetryValueError, match="y_mm"):
            rec.record(t_s=1.0, y_mm=np.zeros(6))
        with pytest.raises(TelemetryValueError, match="'y_d'") as info:
            rec.record(t_s=1.0, y_m=np.ones(6), y_d=np.zeros(5))
        assert isinstance(info.value, ValueError) and isinstance(info.value, StewartdError)
        with pytest.raises(TelemetryValueError, match="'faults'"):
            rec.record(faults=-1)
        rec.record(t_s=2.0)
    r = read_recording(path)
    # the refused calls neither advanced the cycle nor left their partial values behind
    np.testing.assert_array_equal(r.arrays["t_s"][:, 0], [0.0, 2.0])
    assert np.all(np.isnan(r.arrays["y_m"][1]))
    assert r.arrays["faults"][1, 0] == 0


def test_record_after_close_is_refused_and_close_is_idempotent(tmp_path):
    rec = Recorder(tmp_path / "c.stl", CONFIG, {})
    rec.record(t_s=0.0)
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(TelemetryStateError):
        rec.record(t_s=1.0)
    assert len(read_recording(tmp_path / "c.stl")) == 1


def test_context_manager_writes_partial_frame_when_the_loop_raises(tmp_path):
    path = tmp_path / "exc.stl"
    with pytest.raises(ZeroDivisionError):
        with Recorder(path, CONFIG, {}) as rec:
            for i in range(7):
                rec.record(t_s=i)
            raise ZeroDivisionError("a crash in the middle of a recording")
    assert len(read_recording(path)) == 7


@pytest.mark.parametrize("kwargs, words", [
    ({"fields": ["t_s", "bogus"]}, "bogus"),
    ({"fields": "t_s"}, "sequence"),
    ({"fields": []}, "at least one"),
    ({"frame_cycles": 0}, "frame_cycles"),
    ({"meta": {"x": object()}}, "meta"),
])
def test_bad_recorder_arguments_are_refused_before_creating_the_file(tmp_path, kwargs, words):
    path = tmp_path / "never.stl"
    args = {"config_text": CONFIG, "meta": {}, **kwargs}
    with pytest.raises(TelemetryValueError, match=words):
        Recorder(path, **args)
    assert not path.exists()


# --- CSV -----------------------------------------------------------------------------------


def test_column_names():
    assert column_names("t_s") == ("t_s",)
    assert column_names("pose_cmd") == ("pose_cmd_surge_m", "pose_cmd_sway_m", "pose_cmd_heave_m",
                                        "pose_cmd_roll_rad", "pose_cmd_pitch_rad",
                                        "pose_cmd_yaw_rad")
    assert column_names("y_m") == tuple(f"y_m_{k}" for k in range(1, 7))
    p = column_names("pressures_pa")
    assert len(p) == 14
    assert p[:4] == ("p_a1_pa", "p_b1_pa", "p_a2_pa", "p_b2_pa")
    assert p[10:] == ("p_a6_pa", "p_b6_pa", "p_supply_pa", "p_return_pa")
    with pytest.raises(TelemetryValueError):
        column_names("nope")


def test_export_csv_header_rows_and_values(tmp_path, recording_path, values):
    out = export_csv(recording_path, tmp_path / "run.csv")
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    want_header = [c for name in FIELDS for c in column_names(name)]
    assert header == want_header
    assert len(header) == sum(w for w, _ in FIELDS.values()) == 63
    assert header[:3] == ["t_s", "state", "pose_cmd_surge_m"]
    assert header[-11:-7] == ["compute_s", "lateness_s", "faults", "link_crc"]
    assert header[-1] == "link_bus"
    assert len(body) == N_CYCLES
    assert all(len(r) == len(header) for r in body)
    col = 0
    for name, (width, dtype) in FIELDS.items():
        cells = np.array([r[col:col + width] for r in body])
        col += width
        want = expected(name, values[name])
        if dtype.startswith("float"):
            # written in the shortest form that parses back to the same value of the dtype
            got = cells.astype(np.float64).astype(dtype)
            np.testing.assert_array_equal(got.view(f"u{got.itemsize}"),
                                          want.view(f"u{want.itemsize}"), err_msg=name)
        else:
            np.testing.assert_array_equal(cells.astype(np.int64), want.astype(np.int64),
                                          err_msg=name)


def test_export_csv_of_a_subset_with_missing_values(tmp_path):
    path = tmp_path / "sub.stl"
    with Recorder(path, CONFIG, {}, fields=["t_s", "state", "valve_v"]) as rec:
        rec.record(t_s=0.0, valve_v=[1.5, -2.0, 0.0, 0.25, 10.0, -10.0])
        rec.record(t_s=0.001)
    out = export_csv(read_recording(path), tmp_path / "sub.csv")
    lines = out.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "t_s,state," + ",".join(f"valve_v_{k}" for k in range(1, 7))
    assert lines[1] == "0.0,0,1.5,-2.0,0.0,0.25,10.0,-10.0"
    assert lines[2] == "0.001,0," + ",".join(["nan"] * 6)
    assert len(lines) == 3


# --- plot ----------------------------------------------------------------------------------


def test_plot_recording_writes_a_png(tmp_path, recording_path):
    out = plot_recording(recording_path, tmp_path / "run.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000


def test_plot_recording_of_a_subset_without_time(tmp_path, values):
    path = record_all(tmp_path / "sub.stl", values, 300, fields=["y_m", "valve_v"])
    out = plot_recording(read_recording(path), tmp_path / "sub.png", title="legs and valves")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plot_recording_needs_something_to_plot(tmp_path):
    path = tmp_path / "t.stl"
    with Recorder(path, CONFIG, {}, fields=["t_s", "faults"]) as rec:
        rec.record(t_s=0.0)
    with pytest.raises(TelemetryValueError, match="nothing to plot"):
        plot_recording(path, tmp_path / "t.png")
    Recorder(tmp_path / "e.stl", CONFIG, {}).close()
    with pytest.raises(TelemetryValueError, match="no cycles"):
        plot_recording(tmp_path / "e.stl", tmp_path / "e.png")


def test_the_daemon_tap_streams_frames_a_recording_reads_back(tmp_path):
    """TelemetryTap blocks, decimated, through StreamWriter, read back by read_recording:
    the same rows, in order (what `stewartctl record` does with the daemon's pushes)."""
    from stewartd.interfaces.recording import FIELDS, StreamWriter, make_header
    from stewartd.interfaces.tap import TelemetryTap, stream_rows

    block = 10
    tap = TelemetryTap(block)
    for decimation, rows in ((1, 10), (2, 5), (5, 2), (10, 1), (30, 1)):
        assert stream_rows(block, decimation) == rows
    with pytest.raises(TelemetryValueError, match="decimation 3"):
        stream_rows(block, 3)
    with pytest.raises(TelemetryValueError, match="decimation 15"):
        stream_rows(block, 15)
    header2 = make_header("rate = 1\n", {"rig": "t"}, tuple(FIELDS), stream_rows(block, 2))
    header30 = make_header("rate = 1\n", {"rig": "t"}, tuple(FIELDS), stream_rows(block, 30))
    w2, w30 = StreamWriter(tmp_path / "d2.tlm", header2), StreamWriter(tmp_path / "d30.tlm", header30)
    z6 = np.zeros(6)
    for k in range(95):
        links = None if k < 50 else np.array([0, 0, k, 0, 0, 1, 0, 0], dtype=np.uint32)
        full = tap.store(k * 1e-3, 3, 1e-4, 2e-5, 0, z6 + k, z6, z6, z6, z6, np.zeros(6), np.zeros(14),
                         links)
        assert full == ((k + 1) % block == 0)
        if full:
            w2.write(tap.frame(2))
            f = tap.frame(30)
            if f is not None:
                w30.write(f)
    w2.close()
    w30.close()
    r2, r30 = read_recording(tmp_path / "d2.tlm"), read_recording(tmp_path / "d30.tlm")
    np.testing.assert_allclose(r2.arrays["t_s"][:, 0], np.arange(0, 90, 2) * 1e-3)
    np.testing.assert_allclose(r2.arrays["pose_cmd"][:, 0], np.arange(0, 90, 2))
    np.testing.assert_allclose(r30.arrays["t_s"][:, 0], [0.0, 0.03, 0.06])
    # the link's counts from the cycle a board had them; zeros for a board without a link
    np.testing.assert_array_equal(r2.arrays["link_errors"][:25], 0)
    np.testing.assert_array_equal(r2.arrays["link_errors"][25:, 2], np.arange(50, 90, 2))
    np.testing.assert_array_equal(r2.arrays["link_errors"][25:, 5], 1)
    assert r2.config_toml == "rate = 1\n"
    with pytest.raises(TelemetryValueError, match="cycle count"):
        StreamWriter(tmp_path / "bad.tlm", header30).write({"n": 2, "data": {}})
