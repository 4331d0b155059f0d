"""The whole CAN chain as on a rig with a USB adapter: stewartd --backend can --can-interface
slcan (python-can's own slcan interface) on the realtime clock, its board tools/board-emulator
--transport slcan (another real process: the SIL plant behind an SLCAN adapter on a real
pseudo-terminal, the bus paced at 1 Mbit/s).

The rig runs at 250 Hz: python-can's slcan interface reads the adapter's ASCII a byte at a
time, 1.5 ms a cycle's frames on this machine, so 1 kHz (or the 500 Hz the bus itself carries
for 20 channels) is beyond that adapter path; socketcan is what a rig PC uses (docs/benchmarks.md)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO_ROOT as REPO
from tests.hal.daemon_on_board import engage_and_move, wait_standby

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime


def _rig_file(tmp_path, text_change=None):
    text = (REPO / "config/prototype.toml").read_text()
    text, n = re.subn(r"(?m)^rate_hz = 1000\.0", "rate_hz = 250.0", text)
    assert n == 1
    text = re.sub(r"(?m)^ad_delay_samples = \d+", "ad_delay_samples = 1", text)
    if text_change:
        text = text_change(text)
    path = tmp_path / "rig250.toml"
    path.write_text(text)
    return str(path)


def _emulator(rig_file, link, *extra):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    emu = subprocess.Popen([sys.executable, str(REPO / "tools/board-emulator"), "--config", rig_file,
                            "--transport", "slcan", "--link", link, *extra], cwd=REPO, env=env,
                           stdout=subprocess.PIPE, text=True)
    first = emu.stdout.readline()
    assert first.startswith("device: /dev/pts/"), first
    assert "CAN 1000 kbit/s (SLCAN)" in emu.stdout.readline()
    return emu


def test_stewartd_drives_the_can_board_through_an_slcan_adapter_and_its_watchdog_acts(tmp_path):
    rig_file = _rig_file(tmp_path)
    link = str(tmp_path / "ttyCAN")
    sock = str(tmp_path / "s.sock")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    emu = _emulator(rig_file, link)
    daemon = None
    try:
        t_start = time.monotonic()
        daemon = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", rig_file,
                                   "--backend", "can", "--can-interface", "slcan", "--device", link,
                                   "--socket", sock, "--clock", "realtime"], cwd=REPO, env=env,
                                  stderr=subprocess.PIPE, text=True)
        wait_standby(daemon, sock)
        st = engage_and_move(sock)
        links = st["board_errors"]["link"]
        assert set(links) >= {"framing", "sequence", "repeated", "stale", "timeouts", "watchdog", "bus"}
        assert links["framing"] == links["sequence"] == links["repeated"] == links["bus"] == 0, links
        assert time.monotonic() - t_start < 100  # python-can's 2 s sleep after open was not taken
        # the daemon dies engaged: the board's own watchdog nulls the valves within
        # io.watchdog_s (50 ms) and one of the board's 4 ms periods
        daemon.kill()
        daemon.wait(10)
        line = emu.stdout.readline()
        assert "watchdog: valves nulled" in line, line
        took_ms = float(line.split("(")[1].split(" ms")[0])
        assert 50.0 <= took_ms <= 54.5, line
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait(10)
        emu.terminate()
        emu.wait(10)


def test_stewartd_refuses_a_can_board_of_another_layout_in_one_line(tmp_path):
    """The board says 20 AD channels; the rig file says 16 (no B5, B6, supply or return: still
    four sample frames, so only the hello tells them apart): stewartd does not start and names
    both, in one line."""
    board_rig = _rig_file(tmp_path)
    (tmp_path / "host").mkdir()
    host_rig = _rig_file(tmp_path / "host", lambda t: t.replace(
        '"a5", "b5", "a6", "b6",\n               "supply", "return"]', '"a5", "a6"]', 1).replace(
        "pressure_channels = 14", "pressure_channels = 10", 1))
    link = str(tmp_path / "ttyCAN")
    emu = _emulator(board_rig, link)
    try:
        p = subprocess.run([sys.executable, "-m", "stewartd.cli.daemon", "--config", host_rig,
                            "--backend", "can", "--can-interface", "slcan", "--device", link,
                            "--socket", str(tmp_path / "s.sock")], cwd=REPO,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
                           text=True, timeout=120)
    finally:
        emu.terminate()
        emu.wait(10)
    assert p.returncode == 1
    last = p.stderr.strip().splitlines()[-1]
    assert "speaks protocol 1 with 20 AD channels; expected protocol 1 with 16 AD channels" in last, p.stderr
    assert "Traceback" not in p.stderr
