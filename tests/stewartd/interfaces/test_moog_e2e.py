"""The Moog-compatible mode end to end: stewartd as a subprocess on the realtime clock (the
motion bed, SIL), driven over real UDP by a host that behaves as MCIS does
(tests/stewartd/interfaces/moog_host.py): establish comms, engage (MCIS gives the base 20 s;
the motion bed must be engaged within 12 s), the rate-limited start, streaming at 60 Hz, park.
MCIS's rate-limited phase (20 s) is shortened to 2 s here: it is the host's own ramp."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import pytest

from stewartd.interfaces import moog
from tests.conftest import REPO_ROOT
from tests.stewartd.interfaces import moog_host
from tests.stewartd.interfaces.moog_host import MoogHostModel
from tests.stewartd.interfaces.udp_support import daemon_status, free_udp_port, stop_daemon

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime


class Link:
    """The model's ``answer`` over UDP, paced at the host's 60 Hz."""

    def __init__(self, target):
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.next_t = time.monotonic()

    def __call__(self, datagram: bytes) -> bytes | None:
        now = time.monotonic()
        # 60 Hz from the last send; a host that fell behind (no reply while the daemon
        # started) carries on from now rather than sending a burst to catch up
        self.next_t = max(self.next_t + moog_host.TOCK_S, now)
        time.sleep(max(0.0, self.next_t - now))
        self.sock.sendto(datagram, self.target)
        self.sock.settimeout(0.1)
        try:
            return self.sock.recvfrom(128)[0]
        except TimeoutError:
            return None


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = tmp_path_factory.mktemp("moog")
    rig = d / "motion-bed-moog.toml"
    rig.write_text((REPO_ROOT / "config/motion-bed.toml").read_text()
                   + '\n[host]\nenabled = true\nprotocol = "moog"\nallow_engage = true\n')
    port = free_udp_port()
    sock = d / "s.sock"
    proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(rig),
                             "--socket", str(sock), "--clock", "realtime",
                             "--host-udp", f"127.0.0.1:{port}"],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc, sock, ("127.0.0.1", port)
    finally:
        stop_daemon(proc)


def test_an_mcis_like_host_engages_streams_and_parks(daemon, monkeypatch):
    proc, sock, target = daemon
    monkeypatch.setattr(moog_host, "RATE_LIMIT_S", 2.0)
    amp, f = math.radians(1.0), 0.5
    ready_at = {"t": math.inf}  # the cueing output starts from neutral when the host is ready

    def motion(t):
        return (0.0, 0.0, 0.0), (amp * math.sin(2 * math.pi * f * max(0.0, t - ready_at["t"])), 0.0, 0.0)

    host = MoogHostModel(Link(target), motion=motion)
    # comms: the daemon answers once it is up (the loop built, STANDBY: the base's idle)
    assert host.run(90, until=lambda h: h.status == "WAIT_FOR_ENGAGE"), proc.poll()
    assert host.run(30, until=lambda h: h.state_reply == moog.MoogState.IDLE)
    host.engage()
    host.tock()
    assert host.status == "ENGAGING"
    w0 = time.monotonic()
    assert host.run(20, until=lambda h: h.status == "WAIT_FOR_READY"), (host.status, host.error)
    engage_s = time.monotonic() - w0
    assert engage_s <= 12.0, engage_s  # 10.7 s planned, and the 60 Hz of the replies
    assert host.raw_state & moog.MODE_MASK == moog.CommandMode.DOF
    host.ready()
    ready_at["t"] = host.t_s
    host.run(2.5)  # the rate-limited ramp, then ENGAGED
    assert host.status == "ENGAGED", daemon_status(sock)["faults"]
    feedback = []
    start = host.t_s
    while host.t_s - start < 4.0:
        host.tock()
        data = host._pending[-1] if host._pending else None
        if data is not None:
            feedback.append((host.t_s, moog.decode_reply(data).roll))
    # the platform follows the host's roll: the base's own feedback swings with it
    rolls = [r for t, r in feedback if t - start > 1.0]
    assert max(rolls) > 0.6 * amp and min(rolls) < -0.6 * amp
    assert host.state_reply == moog.MoogState.ENGAGED and not host.fault_asserted
    host.park()
    w1 = time.monotonic()
    assert host.run(15, until=lambda h: h.status == "WAIT_FOR_ENGAGE" and h.state_reply == moog.MoogState.IDLE)
    assert time.monotonic() - w1 <= 12.0
    st = daemon_status(sock)
    assert st["state"] == "STANDBY" and st["faults"] == []
    counters = next(iter(st["hosts"].values()))
    # every datagram answered; none refused (MCIS sends only what the base takes)
    assert counters["replies"] >= host.replies and counters["refused"] == {} and counters["malformed"] == {}


def test_stewartctl_host_test_finds_the_moog_mode_conformant(daemon):
    """The conformance tool's Moog mode against the same daemon, parked by the test above:
    DOF mode, engage within 12 s, a 60 Hz stream, a malformed datagram and an unknown word
    that change nothing, park to idle."""
    proc, sock, target = daemon
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "host-test", "--mode",
                        "moog", "--target", f"{target[0]}:{target[1]}"],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "7/7 checks pass" in p.stdout and "FAIL" not in p.stdout
