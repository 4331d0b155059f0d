"""The serial board protocol's encoding (hal.serial.protocol): COBS and CRC against hand
calculations and published check values, round trips, resynchronisation after corruption, and
frame sizes equal to what hal.links budgets."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import links
from hal.serial import protocol as p


def test_crc16_ccitt_false_check_value():
    # the catalogue's check value of CRC-16/CCITT-FALSE for the ASCII digits 1-9
    assert p.crc16(b"123456789") == 0x29B1


def test_cobs_by_hand():
    # the examples of Cheshire and Baker's paper (and Wikipedia's table)
    assert p.cobs_encode(b"\x00") == b"\x01\x01"
    assert p.cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert p.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert p.cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"
    assert p.cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255)) + b"\x01"


@given(st.binary(max_size=700))
def test_cobs_round_trips_and_leaves_no_zero(data):
    enc = p.cobs_encode(data)
    assert 0 not in enc and p.cobs_decode(enc) == data
    assert len(enc) <= len(data) + len(data) // 254 + 1


@given(st.lists(st.integers(0, 4095), max_size=40))
def test_twelve_bit_codes_round_trip(codes):
    packed = p.pack_codes(codes)
    assert len(packed) == p.codes_bytes(len(codes)) == links.packed_bytes(len(codes))
    assert p.unpack_codes(packed, len(codes)) == codes


def test_pack_by_hand():
    assert p.pack_codes([0xABC, 0x123]) == b"\xab\xc1\x23"
    assert p.pack_codes([0xFFF]) == b"\xff\xf0"


@pytest.mark.parametrize("channels", [6, 14, 20, 33])
def test_frame_sizes_are_what_the_link_budget_counts(channels):
    sample = p.encode_sample(7, 0, 123456, [2048] * channels)
    assert len(sample) == links.serial_sample_frame_bytes(channels)
    assert len(p.encode_command(7, 0, [2048] * 6)) == links.serial_command_frame_bytes()


def test_frames_decode_to_what_was_sent():
    reader = p.FrameReader()
    wire = (p.encode_hello("stewart-daq rev B", 20) + p.encode_sample(65535, p.FLAG_WATCHDOG, 2**32 - 1,
                                                                   list(range(0, 4000, 200)))
            + p.encode_command(3, p.FLAG_DUMP | p.FLAG_ENABLE, [0, 4095, 1, 2, 3, 2048]))
    bodies = reader.feed(wire)
    hello, sample, command = (p.decode_body(b, 20) for b in bodies)
    assert hello == p.Hello(1, 20, "stewart-daq rev B")
    assert sample == p.Sample(65535, p.FLAG_WATCHDOG, 2**32 - 1, tuple(range(0, 4000, 200)))
    assert command == p.Command(3, 3, (0, 4095, 1, 2, 3, 2048))


@settings(derandomize=True)  # a CRC-16 lets 1 in 65 536 random corruptions through: fixed examples
@given(st.data())
def test_a_corrupted_byte_costs_one_frame_and_the_reader_resynchronises(data):
    frames = [p.encode_sample(k, 0, k * 1000, [k % 4096] * 20) for k in range(5)]
    victim = data.draw(st.integers(0, 4), label="frame")
    pos = data.draw(st.integers(0, len(frames[victim]) - 2), label="byte")  # not the delimiter
    flip = data.draw(st.integers(1, 255), label="xor")
    bad = bytearray(frames[victim])
    bad[pos] ^= flip
    wire = b"".join(frames[:victim]) + bytes(bad) + b"".join(frames[victim + 1:])
    reader = p.FrameReader()
    # fed in arbitrary pieces, as a serial port hands them over
    cut = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=6), label="cuts"))
    bodies = []
    for a, b in zip([0, *cut], [*cut, len(wire)]):
        bodies += reader.feed(wire[a:b])
    seqs = [p.decode_body(b, 20).sequence for b in bodies]
    # a flipped byte that became 0x00 splits the frame: both halves are refused, never misread
    assert seqs == [k for k in range(5) if k != victim]
    assert reader.crc_errors + reader.cobs_errors >= 1


def test_noise_longer_than_a_frame_is_dropped_to_the_next_delimiter():
    reader = p.FrameReader(max_frame_bytes=64)
    good = p.encode_sample(1, 0, 0, [1] * 20)
    assert [p.decode_body(b, 20).sequence for b in reader.feed(b"\x55" * 300 + b"\x00" + good)] == [1]
    assert reader.oversize == 1


def test_impossible_frames_are_protocol_errors():
    with pytest.raises(p.ProtocolError, match="20 channels take"):
        p.decode_body(p.cobs_decode(p.encode_sample(1, 0, 0, [1] * 14)[:-1])[:-2], 20)
    with pytest.raises(p.ProtocolError, match="unknown frame type"):
        p.decode_body(b"Z123", 20)
    with pytest.raises(ValueError, match="six valve codes"):
        p.encode_command(1, 0, [0] * 5)
