"""Link budgets from the frame layouts (hal.links), by hand: bytes and bits per frame, time
per cycle, load, and what each link carries."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.links import (
    can_budget,
    can_cycle_frames,
    can_frame_bits,
    cobs_bytes,
    serial_budget,
    serial_command_frame_bytes,
    serial_sample_frame_bytes,
)
from stewartd.rig.loader import parse_rig
from tests.conftest import REPO_ROOT


def test_serial_frames_by_hand():
    # sample: type 1 + sequence 2 + flags 1 + timestamp 4 + 20 x 12 bits (30) + CRC 2 = 40;
    # COBS adds 1 (fewer than 254 bytes) and the delimiter 1
    assert cobs_bytes(40) == 42 and serial_sample_frame_bytes(20) == 42
    # command: 1 + 2 + 1 + 6 x 12 bits (9) + 2 = 15, + 2
    assert serial_command_frame_bytes() == 17
    assert cobs_bytes(254) == 254 + 2 + 1  # a second overhead byte past 254


def test_serial_at_921600_baud_carries_1_khz_and_115200_does_not():
    b = serial_budget(20, 921_600, 1000.0)
    assert b.detail["sample_frame_s"] == pytest.approx(420 / 921_600)  # 0.456 ms
    assert 0.4e-3 < b.detail["sample_frame_s"] < 0.5e-3 and b.fits and b.sample_delay_cycles == 1
    slow = serial_budget(20, 115_200, 1000.0)
    assert not slow.fits and slow.load == pytest.approx(420 / 115_200 * 1000)
    assert "carries at most 219 Hz" in slow.problem


def test_a_usb_adapters_default_latency_timer_is_refused():
    assert serial_budget(20, 921_600, 1000.0, usb_latency_s=0.001).sample_delay_cycles == 2
    b = serial_budget(20, 921_600, 1000.0, usb_latency_s=0.016)
    assert not b.fits and "17 cycles old" in b.problem and "latency timer" in b.problem


def test_can_frames_by_hand():
    # worst-case stuffing: the textbook 135 bits of an 8-byte frame (IFS included), 55 of an empty one
    assert can_frame_bits(8) == 135 and can_frame_bits(0) == 55 and can_frame_bits(1) == 65
    # trigger, four sample frames of five channels, two command frames
    assert can_cycle_frames(20) == [1, 8, 8, 8, 8, 8, 3]
    # 14 channels: two full frames, then four channels (48 bits) and the sequence in 7 bytes
    assert can_cycle_frames(14) == [1, 8, 8, 7, 8, 3]
    with pytest.raises(ValueError):
        can_frame_bits(9)


def test_classical_can_at_1_mbit_is_near_85_percent_at_1_khz():
    b = can_budget(20, 1_000_000, 1000.0)
    # trigger (1 byte) 65, four sample frames 4 x 135, commands 135 and 85 (3 bytes)
    assert b.detail["bits_per_cycle"] == 65 + 4 * 135 + 135 + 85 == 825
    assert b.load == pytest.approx(0.825) and not b.fits
    assert can_budget(20, 1_000_000, 500.0).fits
    assert b.max_rate_hz == pytest.approx(0.7 / 825e-6)


@given(st.integers(6, 64), st.sampled_from([115_200, 460_800, 921_600, 2_000_000]),
       st.floats(50, 4000))
def test_a_budget_fits_exactly_up_to_its_max_rate(channels, baud, rate):
    b = serial_budget(channels, baud, rate)
    assert (b.load <= b.limit) == (rate <= b.max_rate_hz * (1 + 1e-12))
    assert serial_budget(channels, baud * 2, rate).load == pytest.approx(b.load / 2)


def test_config_check_prints_the_budget_and_refuses_a_rate_the_link_cannot_carry(tmp_path):
    from tests.stewartd.rig.test_config import motion_bed_data, to_toml

    data = motion_bed_data()
    data["board"] = {"backend": "serial", "serial": {"baud_rate": 115_200}}
    path = tmp_path / "slow.toml"
    path.write_text(to_toml(data))
    parse_rig(data, "slow")  # the file itself is valid
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "config", "check",
                        str(path), "--no-system"], cwd=REPO_ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1
    assert "board.serial.baud_rate: serial 115200 baud" in p.stderr and "219 Hz" in p.stderr
    q = subprocess.run([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(path),
                        "--socket", str(tmp_path / "s.sock")], cwd=REPO_ROOT,
                       capture_output=True, text=True, timeout=60)
    assert q.returncode == 1 and "board.serial.baud_rate" in q.stderr  # before any board opens
    ok = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "config", "check",
                         "config/motion-bed.toml", "--no-system"], cwd=REPO_ROOT,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "link budget" in ok.stdout and "CAN 1000 kbit/s" in ok.stdout
