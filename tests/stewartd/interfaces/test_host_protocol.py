"""The UDP host protocol, version 1 (stewartd/interfaces/host_protocol.py, docs/host-protocol.md).

What is held here: byte-exact layouts against datagrams built by hand with ``struct`` and
``zlib``; round trips of every kind (hypothesis); every malformed datagram refused with its
reason and the field at fault, and nothing but ``HostProtocolError`` raised whatever the
bytes; the sequence tracker against a model on unwrapped integers, across the wrap; the
tables against the loop's states and the supervisor's fault codes; the size budget against
the document.

Tolerances: none. Values go on the wire as float32; a float32-representable value comes back
exactly (the codec does no arithmetic on it), and any other comes back as its float32
rounding, which ``struct`` itself computes in the expected value.
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.errors import StewartdError
from stewartd.interfaces import host_protocol as hp
from stewartd.interfaces import messages
from stewartd.interfaces.host_protocol import (
    Arrival,
    HostCounters,
    HostProtocolError,
    Kind,
    LatenessMonitor,
    Packet,
    Reason,
    Reply,
    SequenceTracker,
    Status,
    decode,
    decode_reply,
    encode,
    encode_reply,
)

DOC = Path(__file__).resolve().parents[3] / "docs" / "host-protocol.md"
U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
STREAMING = (Kind.POSE, Kind.LENGTH, Kind.CUEING)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def by_hand(kind: int, seq: int, ts: int, body: bytes = b"", *, magic=b"STWD", version=1,
            reserved=0, crc: int | None = None) -> bytes:
    """A datagram laid out from the document's table, not from the module's structs."""
    head = magic + bytes([version, kind]) + struct.pack("<H", reserved) + struct.pack("<I", seq) \
        + struct.pack("<Q", ts) + body
    return head + struct.pack("<I", zlib.crc32(head) if crc is None else crc)


def refused(data) -> HostProtocolError:
    with pytest.raises(HostProtocolError) as info:
        decode(data)
    return info.value


# ---------------------------------------------------------------------------------------------
# Layouts


def test_crc_is_crc32_ieee():
    # the standard check value of CRC-32 (IEEE 802.3, reflected, init and final xor 0xFFFFFFFF)
    assert zlib.crc32(b"123456789") == 0xCBF43926


def test_pose_packet_is_byte_exact():
    values = (0.125, -0.25, 0.0625, 0.01, -0.02, 0.03)
    expected = by_hand(1, 0x01020304, 0x1122334455667788, struct.pack("<6f", *values))
    assert len(expected) == 48
    assert encode(Kind.POSE, 0x01020304, 0x1122334455667788, values) == expected
    assert expected[:4] == b"STWD" and expected[4] == 1 and expected[5] == 1
    assert expected[8:12] == b"\x04\x03\x02\x01"  # little-endian sequence
    packet = decode(expected)
    assert packet == Packet(Kind.POSE, 0x01020304, 0x1122334455667788,
                            tuple(f32(v) for v in values))


@pytest.mark.parametrize("kind", hp.STATE_KINDS)
def test_state_packets_are_header_and_checksum(kind):
    expected = by_hand(int(kind), 7, 9)
    assert len(expected) == 24
    assert encode(kind, 7, 9) == expected
    assert decode(expected) == Packet(kind, 7, 9, ())


def test_reply_is_byte_exact():
    pose = (0.01, 0.0, -0.02, 0.001, 0.002, math.nan)
    legs = (1.5, 1.51, 1.52, 1.53, 1.54, 1.55)
    faults = ("leg_speed", "host_timeout")
    bits = (1 << 2) | (1 << 12)
    body = struct.pack("<I", 41) + bytes([1, 1, 14, 1]) + struct.pack("<Q", 123456789) \
        + bytes([5, 2]) + b"\0\0" + struct.pack("<I", bits) + struct.pack("<12f", *pose, *legs)
    expected = by_hand(129, 1000, 2000, body)
    assert len(expected) == 96
    reply = Reply(1000, 2000, 41, int(Kind.POSE), Status.REFUSED, Reason.WRONG_STATE, 123456789,
                  "FAULT", faults, "leg_speed", pose, legs)
    assert encode_reply(reply) == expected
    back = decode_reply(expected)
    assert back.faults == faults and back.most_severe == "leg_speed" and back.state == "FAULT"
    assert back.reason is Reason.WRONG_STATE and back.status is Status.REFUSED
    assert math.isnan(back.pose[5]) and back.pose[:5] == tuple(f32(v) for v in pose[:5])
    assert back.leg_lengths_m == tuple(f32(v) for v in legs)


def test_reply_to_an_unreadable_header_has_no_answered_sequence():
    reply = Reply(3, 4, None, 0, Status.REFUSED, Reason.BAD_CHECKSUM, 0, "STANDBY")
    data = encode_reply(reply)
    assert data[20 + 7] == 0  # flags: answered sequence not valid
    assert decode_reply(data).answered_sequence is None


def test_sizes_match_the_layouts():
    assert hp.HEADER.size == 20 and hp.REPLY_BODY.size == 72
    assert {k: hp.SIZES[k] for k in Kind} == {
        **{k: 48 for k in STREAMING}, **{k: 24 for k in hp.STATE_KINDS}, Kind.REPLY: 96}
    assert max(hp.SIZES.values()) <= hp.MAX_DATAGRAM_BYTES


# ---------------------------------------------------------------------------------------------
# Round trips


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(STREAMING), U32, U64, st.lists(F32, min_size=6, max_size=6))
def test_streaming_round_trip(kind, seq, ts, values):
    assert decode(encode(kind, seq, ts, values)) == Packet(kind, seq, ts, tuple(values))


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(STREAMING), st.lists(st.floats(-1e30, 1e30), min_size=6, max_size=6))
def test_doubles_come_back_as_their_float32_rounding(kind, values):
    assert decode(encode(kind, 1, 1, values)).values == tuple(f32(v) for v in values)


@settings(max_examples=50, deadline=None)
@given(st.sampled_from(hp.STATE_KINDS), U32, U64)
def test_state_round_trip(kind, seq, ts):
    assert decode(encode(kind, seq, ts)) == Packet(kind, seq, ts)


def _same(a, b) -> bool:
    return all((x != x and y != y) or x == y for x, y in zip(a, b))


@settings(max_examples=300, deadline=None)
@given(U32, U64, st.one_of(st.none(), U32), st.integers(0, 255), st.sampled_from(Status),
       st.sampled_from(Reason), U64, st.sampled_from(hp.STATES),
       st.sets(st.sampled_from(hp.FAULT_ORDER)), st.data(),
       st.lists(st.one_of(F32, st.just(math.nan)), min_size=12, max_size=12))
def test_reply_round_trip(seq, ts, answered, kind, status, reason, host_ts, state, faults, data,
                          values):
    severe = data.draw(st.one_of(st.none(), st.sampled_from(sorted(faults)))) if faults else None
    ordered = tuple(c for c in hp.FAULT_ORDER if c in faults)
    reply = Reply(seq, ts, answered, kind, status, reason, host_ts, state, ordered, severe,
                  tuple(values[:6]), tuple(values[6:]))
    back = decode_reply(encode_reply(reply))
    assert (back.sequence, back.timestamp_ns, back.answered_sequence, back.answered_kind,
            back.status, back.reason, back.host_timestamp_ns, back.state, back.faults,
            back.most_severe) == (seq, ts, answered, kind, status, reason, host_ts, state,
                                  ordered, severe)
    assert _same(back.pose, values[:6]) and _same(back.leg_lengths_m, values[6:])


# ---------------------------------------------------------------------------------------------
# Malformed datagrams: each refused with its reason and field


GOOD = encode(Kind.POSE, 5, 6, (0.0, 0.0, 0.01, 0.0, 0.0, 0.0))


def test_the_error_is_a_stewartd_value_error():
    assert issubclass(HostProtocolError, StewartdError) and issubclass(HostProtocolError, ValueError)


def test_oversized_is_refused_before_anything_is_read():
    class Huge:
        """Says it is large; any attempt to read it fails the test."""

        def __len__(self):
            return hp.MAX_DATAGRAM_BYTES + 1

        def __getitem__(self, item):
            raise AssertionError("read an oversized datagram")

        def __buffer__(self, flags):
            raise AssertionError("read an oversized datagram")

    err = refused(Huge())
    assert (err.reason, err.field) == (Reason.OVERSIZED, "length")
    err = refused(GOOD + bytes(hp.MAX_DATAGRAM_BYTES))
    assert (err.reason, err.field) == (Reason.OVERSIZED, "length")


@pytest.mark.parametrize("n", range(24))
def test_shorter_than_a_header_is_malformed_length(n):
    err = refused(GOOD[:n])
    assert (err.reason, err.field) == (Reason.MALFORMED_LENGTH, "length")
    assert err.sequence is None


@pytest.mark.parametrize("kind, extra", [(k, e) for k in STREAMING for e in (-24, -4, 4)]
                         + [(k, e) for k in hp.STATE_KINDS for e in (4, 24)])
def test_wrong_size_for_the_kind_is_malformed_length(kind, extra):
    err = refused(by_hand(int(kind), 11, 12, bytes(hp.SIZES[kind] - 24 + extra)))
    assert (err.reason, err.field) == (Reason.MALFORMED_LENGTH, "length")
    assert err.sequence == 11  # the checksum held: the header can be answered


def test_a_truncated_datagram_of_header_size_fails_its_checksum():
    # documented order: the checksum is checked before the size for the kind
    for n in range(24, len(GOOD)):
        assert refused(GOOD[:n]).reason is Reason.BAD_CHECKSUM


def test_bad_magic():
    err = refused(by_hand(1, 1, 1, bytes(24), magic=b"MOOG"))
    assert (err.reason, err.field) == (Reason.BAD_MAGIC, "magic")


@pytest.mark.parametrize("version", [0, 3, 255])
def test_wrong_version(version):
    err = refused(by_hand(1, 1, 1, bytes(24), version=version))
    assert (err.reason, err.field) == (Reason.WRONG_VERSION, "version")
    assert "speaks 1" in err.message


def test_every_single_bit_error_is_caught():
    for i in range(len(GOOD) * 8):
        bad = bytearray(GOOD)
        bad[i // 8] ^= 1 << (i % 8)
        err = refused(bytes(bad))
        expected = (Reason.BAD_MAGIC if i < 32 else Reason.WRONG_VERSION if i < 40
                    else Reason.BAD_CHECKSUM)
        assert err.reason is expected, i
    assert refused(by_hand(1, 1, 1, bytes(24), crc=0)).field == "checksum"


@pytest.mark.parametrize("kind", [0, 10, 128, 130, 255])
def test_unknown_kind(kind):
    err = refused(by_hand(kind, 77, 1))
    assert (err.reason, err.field, err.sequence) == (Reason.UNKNOWN_KIND, "kind", 77)


def test_a_reply_sent_to_the_daemon_is_an_unknown_kind():
    data = encode_reply(Reply(1, 1, 1, 1, Status.ACCEPTED, Reason.NONE, 1, "OFF"))
    err = refused(data)
    assert (err.reason, err.field) == (Reason.UNKNOWN_KIND, "kind")
    with pytest.raises(HostProtocolError) as info:
        decode_reply(GOOD)
    assert info.value.reason is Reason.UNKNOWN_KIND


def test_reserved_must_be_zero():
    err = refused(by_hand(4, 1, 1, reserved=1))
    assert (err.reason, err.field) == (Reason.RESERVED_NONZERO, "reserved")


@pytest.mark.parametrize("kind", STREAMING)
@pytest.mark.parametrize("index", range(6))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused_naming_the_field(kind, index, bad):
    values = [0.0] * 6
    values[index] = bad
    err = refused(by_hand(int(kind), 3, 4, struct.pack("<6f", *values)))
    name = hp.FIELDS[kind][index]
    assert (err.reason, err.field) == (Reason.NON_FINITE, f"{kind.name.lower()}.{name}")
    assert err.sequence == 3
    with pytest.raises(HostProtocolError) as info:
        encode(kind, 1, 1, values)
    assert info.value.field == f"{kind.name.lower()}.{name}"


def test_encode_refuses_what_float32_cannot_carry():
    with pytest.raises(HostProtocolError) as info:
        encode(Kind.POSE, 1, 1, [0, 0, 1e39, 0, 0, 0])
    assert info.value.field == "pose.heave_m"
    with pytest.raises(HostProtocolError):
        encode(Kind.POSE, 1, 1, [0] * 5)
    with pytest.raises(HostProtocolError):
        encode(Kind.ENGAGE, 1, 1, [0] * 6)
    with pytest.raises(HostProtocolError):
        encode(Kind.ENGAGE, 2**32, 1)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200))
def test_decode_raises_only_its_error_on_any_bytes(data):
    try:
        decode(data)
    except HostProtocolError as err:
        assert isinstance(err.reason, Reason) and err.field
    try:
        decode_reply(memoryview(data))
    except HostProtocolError:
        pass


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(list(Kind)), st.binary(min_size=0, max_size=100),
       st.integers(0, 255), st.integers(0, 3))
def test_decode_raises_only_its_error_on_checksummed_junk(kind, body, version, reserved):
    # past the checksum: the kind, size, reserved and value checks see junk with a good CRC
    data = by_hand(int(kind), 1, 1, body, version=1 if version < 200 else version,
                   reserved=reserved)
    for fn in (decode, decode_reply):
        try:
            fn(bytearray(data))
        except HostProtocolError as err:
            assert isinstance(err.reason, Reason)


# ---------------------------------------------------------------------------------------------
# Sequencing


def test_sequence_wraps():
    t = SequenceTracker()
    assert t.classify(0xFFFFFFFE) is Arrival.NEW
    assert t.classify(0xFFFFFFFF) is Arrival.NEW
    assert t.classify(0) is Arrival.NEW
    assert t.classify(0) is Arrival.DUPLICATE
    assert t.classify(0xFFFFFFFF) is Arrival.REORDERED
    assert t.classify(3) is Arrival.GAP and t.lost == 2
    t2 = SequenceTracker()
    t2.classify(0xFFFFFFFD)
    assert t2.classify(1) is Arrival.GAP and t2.lost == 3
    assert (t.new, t.duplicates, t.reordered, t.gaps, t.lost_total) == (3, 1, 1, 1, 2)


@st.composite
def _streams(draw):
    """A start and arrivals as offsets from the newest: never beyond the tracker's window and
    gap, so that every arrival has one right class."""
    start = draw(U32)
    steps = draw(st.lists(st.one_of(st.integers(-40, 0), st.integers(1, 3),
                                    st.integers(4, 600)), min_size=1, max_size=200))
    return start, steps


@settings(max_examples=300, deadline=None)
@given(_streams())
def test_sequence_tracker_matches_a_model_on_unwrapped_integers(stream):
    start, steps = stream
    tracker = SequenceTracker(max_gap=1000, reorder_window=64)
    newest = None
    counts = dict.fromkeys(Arrival, 0)
    for step in steps:
        true = 0 if newest is None else newest + step
        if newest is None:
            expected, lost = Arrival.NEW, 0
        elif true == newest:
            expected, lost = Arrival.DUPLICATE, 0
        elif true < newest:
            expected, lost = Arrival.REORDERED, 0
        elif true == newest + 1:
            expected, lost = Arrival.NEW, 0
        else:
            expected, lost = Arrival.GAP, true - newest - 1
        got = tracker.classify((start + true) % 2**32)
        assert (got, tracker.lost) == (expected, lost)
        counts[got] += 1
        if got in hp.ACCEPTED_ARRIVALS:
            newest = true
    assert (tracker.new, tracker.gaps, tracker.duplicates, tracker.reordered, tracker.restarts) \
        == (counts[Arrival.NEW], counts[Arrival.GAP], counts[Arrival.DUPLICATE],
            counts[Arrival.REORDERED], 0)


def test_a_restarted_host_is_followed_after_confirmation():
    t = SequenceTracker(reorder_window=64, restart_confirm=3)
    t.classify(1_000_000)
    assert [t.classify(s) for s in (0, 1, 2, 3)] == [
        Arrival.REORDERED, Arrival.REORDERED, Arrival.RESTART, Arrival.NEW]
    assert t.newest == 3 and t.restarts == 1


def test_stray_old_packets_never_move_the_newest_back():
    t = SequenceTracker(reorder_window=64, restart_confirm=3)
    t.classify(5000)
    # old packets, consecutive in pairs only, interleaved with the live stream
    for k in range(50):
        assert t.classify(100 + 3 * k) is Arrival.REORDERED
        assert t.classify(101 + 3 * k) is Arrival.REORDERED
        assert t.classify(5001 + k) is Arrival.NEW
    assert t.restarts == 0 and t.newest == 5050


def test_far_ahead_is_a_restart_without_losses():
    t = SequenceTracker(max_gap=100)
    t.classify(10)
    assert t.classify(110) is Arrival.GAP and t.lost == 99  # d = 100 = max_gap
    assert t.classify(211) is Arrival.RESTART and t.lost == 0 and t.lost_total == 99


def test_reset_starts_a_new_count():
    t = SequenceTracker()
    t.classify(500)
    t.reset()
    assert t.classify(0) is Arrival.NEW


def test_lateness_without_a_shared_clock():
    m = LatenessMonitor(max_delay_s=0.010)
    host0, offset = 10**12, 5 * 10**9  # the clocks differ by 5 s: irrelevant
    period = 10**7  # 100 Hz
    lates = []
    for k in range(200):
        delay = 1_000_000 if k != 100 else 30_000_000  # 1 ms, one packet 30 ms
        lates.append(m.late(host0 + k * period, host0 + offset + k * period + delay))
    assert [k for k, x in enumerate(lates) if x] == [100]
    assert m.excess_ns == 0


def test_a_drifting_host_clock_is_not_lateness():
    period = 10**7
    for rate in (1 + 50e-6, 1 - 50e-6):
        # the host clock runs 50 ppm fast or slow for 1000 s: its stamps gain or lose 50 ms
        # on the arrivals, ten times the bound
        m = LatenessMonitor(max_delay_s=0.005, drift=1e-4)
        late = [m.late(int(k * period * rate), k * period) for k in range(100_000)]
        assert not any(late)
    # without the drift allowance the slow clock's stamps would read as a growing delay
    m = LatenessMonitor(max_delay_s=0.005, drift=0.0)
    assert any(m.late(int(k * period * (1 - 50e-6)), k * period) for k in range(100_000))


# ---------------------------------------------------------------------------------------------
# Counters and tables


def test_counters():
    c = HostCounters()
    assert c.count_arrival(Arrival.NEW) and c.count_arrival(Arrival.GAP, 3)
    assert not c.count_arrival(Arrival.DUPLICATE) and not c.count_arrival(Arrival.REORDERED)
    assert c.count_arrival(Arrival.RESTART)
    c.count_malformed(Reason.BAD_CHECKSUM)
    c.count_refused(Reason.WRONG_STATE)
    d = c.as_dict()
    assert (d["gaps"], d["lost"], d["duplicate"], d["reordered"], d["restarts"]) == (1, 3, 1, 1, 1)
    assert d["malformed"] == {"bad_checksum": 1} and d["refused"] == {"wrong_state": 1}


def test_state_codes_are_the_loops():
    from stewartd.runtime.loop import STATE_CODES, State

    assert hp.STATES == tuple(s.value for s in State)
    assert hp.STATE_CODES == {s.value: c for s, c in STATE_CODES.items()}


def test_fault_order_is_the_supervisors():
    """Fails when the supervisor gains (or reorders) a fault code: the bit field is part of
    version 1, so a new code is appended here (the next bit) and in the document."""
    from stewartd.runtime.supervisor import FAULT_CODES

    assert hp.FAULT_ORDER == tuple(FAULT_CODES)
    assert len(hp.FAULT_ORDER) <= 32 and len(hp.FAULT_ORDER) < hp.NO_FAULT


def test_fault_bits():
    assert hp.fault_bits(["leg_near_cushion", "board_io"]) == 1 | 1 << 14
    assert hp.fault_codes(1 | 1 << 14 | 1 << 20) == ("leg_near_cushion", "board_io", "fault_20")
    with pytest.raises(HostProtocolError):
        hp.fault_bits(["no_such_fault"])


def test_packets_map_onto_the_command_models():
    name, cmd = hp.to_command(decode(encode(Kind.POSE, 1, 1, (0.01, 0.02, 0.03, 0.1, -0.2, 0.3))))
    assert name == "setpoint" and isinstance(cmd, messages.Setpoint)
    assert cmd.pose[:3] == tuple(f32(v) for v in (0.01, 0.02, 0.03))
    # the setpoint model's angles are degrees: converted once, here
    assert cmd.pose[3:] == tuple(math.degrees(f32(v)) for v in (0.1, -0.2, 0.3))
    for kind, expected in [(Kind.ENGAGE, messages.Engage), (Kind.PARK, messages.Park),
                           (Kind.RESET, messages.Reset), (Kind.ESTOP, messages.Estop),
                           (Kind.STOP, messages.Stop)]:
        name, cmd = hp.to_command(Packet(kind, 1, 1))
        assert messages.COMMANDS[name] is expected and isinstance(cmd, expected)
    name, cmd = hp.to_command(Packet(Kind.LENGTH, 1, 1, (1.5, 1.51, 1.52, 1.53, 1.54, 1.55)))
    assert name == "setpoint_lengths" and cmd.lengths_m == (1.5, 1.51, 1.52, 1.53, 1.54, 1.55)
    name, cmd = hp.to_command(Packet(Kind.CUEING, 1, 1, (0.5, -0.25, -9.75, 0.01, 0.02, -0.03)))
    assert name == "cue" and cmd.specific_force_m_s2 == (0.5, -0.25, -9.75)
    assert cmd.angular_rate_rad_s == (0.01, 0.02, -0.03)
    assert hp.to_command(Packet(Kind.STATUS, 1, 1)) is None


def test_encode_reply_refuses_unknown_names():
    for kwargs in ({"state": "FLYING"}, {"faults": ("bogus",)}, {"most_severe": "bogus"}):
        base = dict(sequence=1, timestamp_ns=1, answered_sequence=1, answered_kind=1,
                    status=Status.ACCEPTED, reason=Reason.NONE, host_timestamp_ns=1, state="OFF")
        with pytest.raises(HostProtocolError):
            encode_reply(Reply(**{**base, **kwargs}))


# ---------------------------------------------------------------------------------------------
# The document


def test_wire_bytes_by_hand():
    # 48-byte payload + UDP 8 + IPv4 20 + Ethernet header 14 + FCS 4 + preamble 8 + gap 12
    assert hp.wire_bytes(48) == 114
    # a 10-byte payload makes a 38-byte IP packet, padded to Ethernet's 46
    assert hp.wire_bytes(10) == 46 + 38


def test_document_holds_the_budget_and_the_tables():
    text = DOC.read_text()
    assert hp.budget_table() in text
    for reason in Reason:
        assert f"| {reason.value} | `{reason.name.lower()}` |" in text, reason
    for kind in Kind:
        assert f"`{kind.name.lower()}` | {kind.value} |" in text, kind
    for i, code in enumerate(hp.FAULT_ORDER):
        assert f"| {i} | `{code}` |" in text, code
    for i, state in enumerate(hp.STATES):
        assert f"| {i} | `{state}` |" in text, state


# ---------------------------------------------------------------------------------------------
# Version 2: the host key's tag (issue 19)

KEY = bytes.fromhex("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff")


def test_a_tagged_datagram_by_hand():
    """The tag is HMAC-SHA256 (RFC 2104) of every byte before it, its first 16 bytes: built
    here with hashlib alone, not the module's helper."""
    import hashlib

    data = hp.encode(Kind.POSE, 5, 6, (0.1, 0, 0, 0, 0, 0), key=KEY)
    assert len(data) == hp.SIZES_V2[Kind.POSE] == 60 and data[4] == hp.AUTH_VERSION
    body = data[:-16]
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in KEY.ljust(64, b"\0")) + body).digest()
    outer = hashlib.sha256(bytes(b ^ 0x5C for b in KEY.ljust(64, b"\0")) + inner).digest()
    assert data[-16:] == outer[:16]
    p = hp.decode(data, KEY, require_key=True)
    assert (p.kind, p.sequence, p.timestamp_ns) == (Kind.POSE, 5, 6)


@pytest.mark.parametrize("what", ["v1 where a key is required", "another key", "a bit flipped",
                                  "v2 without a key"])
def test_what_is_not_tagged_with_the_key_is_unauthenticated(what):
    v2 = hp.encode(Kind.ESTOP, 1, 2, key=KEY)
    data, key = {
        "v1 where a key is required": (hp.encode(Kind.ESTOP, 1, 2), KEY),
        "another key": (hp.encode(Kind.ESTOP, 1, 2, key=bytes(32)), KEY),
        "a bit flipped": (v2[:9] + bytes([v2[9] ^ 1]) + v2[10:], KEY),
        "v2 without a key": (v2, None),
    }[what]
    with pytest.raises(HostProtocolError) as err:
        hp.decode(data, key, require_key=key is not None)
    assert err.value.reason is Reason.UNAUTHENTICATED
    assert err.value.sequence is None  # nothing of an unauthenticated header is trusted


def test_tagged_replies_are_believed_only_with_the_key():
    r = Reply(sequence=1, timestamp_ns=2, answered_sequence=3, answered_kind=1,
              status=Status.ACCEPTED, reason=Reason.NONE, host_timestamp_ns=4, state="ENGAGED")
    data = encode_reply(r, KEY)
    assert len(data) == hp.SIZES_V2[Kind.REPLY] == 108
    assert decode_reply(data, KEY).state == "ENGAGED"
    with pytest.raises(HostProtocolError):
        decode_reply(encode_reply(r), KEY)  # an untagged (forged) reply


def test_a_timestamp_far_ahead_leaves_the_baseline_and_a_jumped_clock_is_rebased():
    m = LatenessMonitor(max_delay_s=0.010)
    period = 10**7
    t = [m.classify(k * period, k * period + 1000) for k in range(10)]
    assert set(t) == {hp.Timing.ON_TIME}
    assert m.classify(10 * period + 3600 * 10**9, 10 * period) is hp.Timing.AHEAD
    assert m.classify(11 * period, 11 * period + 1000) is hp.Timing.ON_TIME  # not locked out
    # the host's clock jumps 10 s back and stays there: two refused, the third rebased
    back = 10 * 10**9
    got = [m.classify(k * period - back, k * period + 1000) for k in range(12, 16)]
    assert got == [hp.Timing.LATE, hp.Timing.LATE, hp.Timing.REBASED, hp.Timing.ON_TIME]


def test_a_count_restarted_near_its_old_one_is_recognised():
    """A host that sent 500 packets and restarts at 0 on the same port: 500 behind, inside the
    reorder window, but a run from below RESTART_FROM is a new count's start."""
    t = SequenceTracker()
    for seq in range(500):
        t.classify(seq)
    assert [t.classify(s) for s in (0, 1, 2, 3)] == [
        Arrival.REORDERED, Arrival.REORDERED, Arrival.RESTART, Arrival.NEW]
    t2 = SequenceTracker()
    for seq in range(500):
        t2.classify(seq)
    # three consecutive old packets from the middle of the count are reordering, not a restart
    assert [t2.classify(s) for s in (400, 401, 402)] == [Arrival.REORDERED] * 3
