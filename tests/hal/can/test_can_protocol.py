"""The CAN board protocol (hal/can/protocol.py) and its DBC file: frames sent on a real
python-can bus (the ``virtual`` interface: nothing else can run here), recorded by python-can's
own Logger, read back by its LogReader and decoded by cantools against docs/stewartd-board.dbc,
so the document and the wire cannot drift apart."""

from __future__ import annotations

import time
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.can import protocol as p
from hal.links import can_cycle_frames

REPO = Path(__file__).resolve().parents[3]
DBC = REPO / "docs" / "stewartd-board.dbc"


def test_the_committed_dbc_is_the_protocols_for_the_reference_rigs(motion_bed):
    names = list(motion_bed.io.ad_channels)
    assert DBC.read_text() == p.dbc_text(len(names), motion_bed.board.can.base_id, names)


def test_frame_sizes_are_the_ones_the_link_budget_counts(motion_bed):
    n = motion_bed.channel_layout.count
    sizes = [1] + [len(d) for d in p.encode_samples(0, [0] * n)] + [len(d) for d in p.encode_command(0, 0, [0] * 6)]
    assert sizes == can_cycle_frames(n)
    for channels in (1, 4, 5, 6, 14, 21):  # a partial last sample frame too
        sizes = [1] + [len(d) for d in p.encode_samples(0, [0] * channels)] + [8, 3]
        assert sizes == can_cycle_frames(channels)


codes12 = st.integers(0, 4095)


@given(st.integers(0, 255), st.lists(codes12, min_size=1, max_size=24), st.lists(codes12, min_size=6, max_size=6),
       st.integers(0, 3))
def test_encode_decode_round_trip(seq, ad, valves, flags):
    frames = p.encode_samples(seq, ad)
    got = []
    for k, data in enumerate(frames):
        n = min(p.CHANNELS_PER_FRAME, len(ad) - k * p.CHANNELS_PER_FRAME)
        s, codes = p.decode_sample(data, n)
        assert s == seq & 0xF
        got += codes
    assert got == ad
    assert p.decode_command(*p.encode_command(seq, flags, valves)) == (seq & 0xF, flags, valves)


def test_command_frames_of_two_cycles_are_refused():
    a, _ = p.encode_command(1, 0, [0] * 6)
    _, b = p.encode_command(2, 0, [0] * 6)
    with pytest.raises(ValueError, match="two cycles"):
        p.decode_command(a, b)


def test_frames_recorded_from_the_bus_decode_against_the_dbc(motion_bed, tmp_path):
    db = cantools.database.load_file(str(DBC))
    names = list(motion_bed.io.ad_channels)
    ids = p.Ids.of(motion_bed.board.can.base_id, len(names))
    log = tmp_path / "bus.asc"
    channel = f"stewartd-test-{time.monotonic_ns()}"
    sent_codes = [[(97 * k + 31 * c) % 4096 for k in range(len(names))] for c in range(3)]
    valves = [[(13 * c + 700 * j) % 4096 for j in range(6)] for c in range(3)]
    with can.Bus(interface="virtual", channel=channel) as host, \
            can.Bus(interface="virtual", channel=channel) as tap:
        logger = can.Logger(str(log))
        notifier = can.Notifier(tap, [logger])
        try:
            for c in range(3):  # three cycles: trigger, samples (as the board), commands
                host.send(can.Message(arbitration_id=ids.trigger, data=p.encode_trigger(c),
                                      is_extended_id=False))
                for can_id, data in zip(ids.samples, p.encode_samples(c, sent_codes[c])):
                    host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
                for can_id, data in zip((ids.command1, ids.command2),
                                        p.encode_command(c, p.FLAG_ENABLE, valves[c])):
                    host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            deadline = time.monotonic() + 5
            while log.stat().st_size == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.2)
        finally:
            notifier.stop()
            logger.stop()
    recorded = [m for m in can.LogReader(str(log))]
    assert len(recorded) == 3 * (1 + len(ids.samples) + 2)
    cycle = -1
    for m in recorded:
        decoded = db.decode_message(m.arbitration_id, m.data)
        name = db.get_message_by_frame_id(m.arbitration_id).name
        if name == "trigger":
            cycle = decoded["cycle_counter"]
        elif name.startswith("sample_"):
            assert decoded["sequence"] == cycle & 0xF
            for ch, code in zip(names, sent_codes[cycle]):
                if f"{ch}_code" in decoded:
                    assert decoded[f"{ch}_code"] == code, ch
        elif name == "command_1":
            assert [decoded[f"valve{j}_code"] for j in range(1, 6)] == valves[cycle][:5]
        else:
            assert (decoded["valve6_code"], decoded["flags"]) == (valves[cycle][5], p.FLAG_ENABLE)
    assert cycle == 2
