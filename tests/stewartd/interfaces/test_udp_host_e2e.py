"""The UDP host interface end to end: stewartd as a subprocess on the realtime clock (the
prototype rig, SIL), a host on 127.0.0.1 speaking docs/host-protocol.md over real UDP.

One daemon for the module (start-up and engage take seconds); the tests run in order: the
host engages and streams a pose (tracked), malformed, duplicated and reordered datagrams are
counted and change nothing, a host outside the allowlist is ignored, and the host falling
silent fades the platform and latches host_timeout."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from stewartd.interfaces import host_protocol as hp
from stewartd.rig.kinematics import solver_of
from tests.conftest import REPO_ROOT
from tests.stewartd.interfaces.udp_support import daemon_status, free_udp_port, stop_daemon

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime

CONFIG = "config/prototype.toml"






#: the host key of this module's daemon ([host] key_file)
KEY = bytes.fromhex("5f1e" * 16)


class Host:
    """A host on one UDP socket: numbered datagrams tagged with the key, their replies."""

    def __init__(self, target, bind="127.0.0.1", key=KEY):
        self.target = target
        self.key = key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind, 0))
        self.sock.settimeout(0.5)
        self.seq = 0

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def send(self, kind, values=(), seq=None) -> int:
        if seq is None:
            self.seq += 1
            seq = self.seq
        self.send_raw(hp.encode(kind, seq, time.monotonic_ns(), values, self.key))
        return seq

    def reply(self, timeout=0.5) -> hp.Reply | None:
        self.sock.settimeout(timeout)
        try:
            data, _ = self.sock.recvfrom(512)
        except TimeoutError:
            return None
        return hp.decode_reply(data, self.key)

    def ask(self, kind, values=(), seq=None) -> hp.Reply:
        sent = self.send(kind, values, seq)
        while True:
            r = self.reply(2.0)
            assert r is not None, "no reply"
            if r.answered_sequence == sent:
                return r

    def wait_state(self, state, timeout_s=60.0, proc=None) -> hp.Reply:
        """Ask for the status until the state is ``state`` (no reply while the daemon starts)."""
        t_end = time.monotonic() + timeout_s
        r = None
        while time.monotonic() < t_end:
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"stewartd ended: {proc.stderr.read()[-2000:]}")
            sent = self.send(hp.Kind.STATUS)
            got = self.reply(0.5)
            while got is not None and got.answered_sequence != sent:
                got = self.reply(0.5)
            if got is not None:
                r = got
                if r.state == state:
                    return r
            time.sleep(0.1)
        raise AssertionError(f"not {state} within {timeout_s} s (last {r})")

    def close(self):
        self.sock.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("udp")
    sock = d / "s.sock"
    port = free_udp_port()
    key_file = d / "host.key"
    key_file.write_text(KEY.hex() + "\n")
    key_file.chmod(0o640)
    config = d / "prototype-host.toml"
    config.write_text((REPO_ROOT / CONFIG).read_text() + f'\n[host]\nenabled = true\nport = {port}\n'
                      f'key_file = "{key_file}"\nallow_engage = true\n')
    proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(config),
                             "--socket", str(sock), "--clock", "realtime"],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host = Host(("127.0.0.1", port))
    try:
        host.wait_state("STANDBY", 90, proc)
        yield proc, sock, host
    finally:
        host.close()
        stop_daemon(proc)


def test_1_the_host_engages_and_its_pose_stream_is_tracked(rig):
    proc, sock, host = rig
    r = host.ask(hp.Kind.ENGAGE)
    assert r.status is hp.Status.ACCEPTED and r.state == "ENGAGING", (r.reason, r.state)
    host.wait_state("ENGAGED", 30)
    time.sleep(0.5)  # the end of the engage's settle
    amp, f, rate = math.radians(1.0), 0.5, 60.0
    t0 = time.monotonic()
    sent, measured = [], []
    k = 0
    while time.monotonic() - t0 < 4.0:
        t = time.monotonic() - t0
        roll = amp * math.sin(2 * math.pi * f * t)
        seq = host.send(hp.Kind.POSE, (0.0, 0.0, 0.0, roll, 0.0, 0.0))
        r = host.reply(0.2)
        assert r is not None and r.answered_sequence == seq
        assert r.status is hp.Status.ACCEPTED, r
        sent.append((t, roll))
        measured.append((time.monotonic() - t0, r.pose[3]))
        k += 1
        time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
    t_m, roll_m = np.array(measured).T
    steady = t_m > 1.5
    # the measured roll follows the host's sine: fitted amplitude within 30 % and the lag
    # under 250 ms: the prototype's configured law lags 25-35 deg at 0.5 Hz streamed
    # (140-195 ms, stewartctl characterise), the interpolation one host period (17 ms), the
    # reply's trip and the FK of the measured legs under a millisecond
    X = np.column_stack([np.sin(2 * np.pi * f * t_m), np.cos(2 * np.pi * f * t_m)])[steady]
    (a, b), *_ = np.linalg.lstsq(X, roll_m[steady], rcond=None)
    gain, lag_s = math.hypot(a, b) / amp, -math.atan2(b, a) / (2 * math.pi * f)
    assert 0.7 < gain < 1.3 and 0.0 <= lag_s < 0.25, (gain, lag_s)
    st = daemon_status(sock)
    assert st["state"] == "ENGAGED" and st["streaming"]
    counters = next(iter(st["hosts"].values()))
    assert counters["accepted"] >= len(sent) and counters["foreign"] == 0


def test_1b_cueing_packets_go_through_the_washout_to_a_tilt(rig):
    """A sustained forward specific force (1 m/s^2, body axes z down) is cued as a nose-up
    tilt: stewartd's pitch goes negative (its z is up), no faster than the tilt rate limit
    (3 deg/s in the default preset), while surge washes out."""
    proc, sock, host = rig
    g = 9.80665
    pitch = []
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < 3.0:
        seq = host.send(hp.Kind.CUEING, (1.0, 0.0, -g, 0.0, 0.0, 0.0))
        r = host.reply(0.2)
        assert r is not None and r.answered_sequence == seq and r.status is hp.Status.ACCEPTED, r
        pitch.append((time.monotonic() - t0, r.pose[4]))
        k += 1
        time.sleep(max(0.0, t0 + k / 60.0 - time.monotonic()))
    t, p = np.array(pitch).T
    assert p[-1] < -math.radians(1.0), math.degrees(p[-1])  # tilted nose-up by over a degree
    # the platform follows a rate-limited tilt: its pitch rate (smoothed over 0.25 s) stays
    # near the 3 deg/s limit (the law's lag and the measured pose's noise: 50 %)
    w = t > 0.25
    rate = np.abs(np.diff(p[w])) / np.diff(t[w])
    smooth = np.convolve(rate, np.ones(15) / 15, mode="valid")
    assert smooth.max() < math.radians(3.0) * 1.5, math.degrees(smooth.max())
    t_end = time.monotonic() + 10.0
    while True:  # rest cues: the tilt comes back (rate limited), the next tests start level
        r = host.ask(hp.Kind.CUEING, (0.0, 0.0, -g, 0.0, 0.0, 0.0))
        if max(abs(v) for v in r.pose) < math.radians(0.1):
            break
        assert time.monotonic() < t_end, r.pose
        time.sleep(1 / 60)
    assert r.state == "ENGAGED" and not r.faults


def test_1c_length_packets_are_followed_as_the_pose_they_give(rig):
    """Six leg lengths a packet (a host with its own kinematics): the daemon's FK turns them
    into the pose that is followed; lengths beyond the stroke are refused out_of_workspace."""
    from stewartd.rig.loader import load_rig

    proc, sock, host = rig
    r_cfg = load_rig(REPO_ROOT / CONFIG)
    target = np.array([0.0, 0.0, 0.0, math.radians(0.5), 0.0, 0.0])
    for k in range(60):  # ramp to the target over a second at 60 Hz, then hold it
        pose = target * min(1.0, (k + 1) / 50)
        r = host.ask(hp.Kind.LENGTH, tuple(solver_of(r_cfg).inverse(pose)))
        assert r.status is hp.Status.ACCEPTED, r
        time.sleep(1 / 60)
    time.sleep(0.3)
    r = host.ask(hp.Kind.LENGTH, tuple(solver_of(r_cfg).inverse(target)))
    assert abs(r.pose[3] - target[3]) < math.radians(0.1), math.degrees(r.pose[3])
    long = list(solver_of(r_cfg).inverse(target))
    long[0] = r_cfg.legs.max_length_m + 0.01
    r = host.ask(hp.Kind.LENGTH, tuple(long))
    assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.OUT_OF_WORKSPACE, r
    for k in range(50):  # back to neutral for the next tests
        host.ask(hp.Kind.LENGTH, tuple(solver_of(r_cfg).inverse(target * (1 - (k + 1) / 50))))
        time.sleep(1 / 60)
    time.sleep(0.3)


def test_2_malformed_duplicate_and_reordered_datagrams_are_counted_and_change_nothing(rig):
    proc, sock, host = rig
    before = host.ask(hp.Kind.STATUS)
    good = hp.encode(hp.Kind.POSE, host.seq + 1, time.monotonic_ns(), (0, 0, 0.01, 0, 0, 0), KEY)

    def tagged(body: bytes) -> bytes:  # a datagram whose tag holds
        return body + hp.tag(KEY, body)

    bad_tag = good[:-1] + bytes([good[-1] ^ 0xFF])
    short = good[:10]  # not even a header
    wrong_size = tagged(good[:-20])  # a pose packet one float short, its tag right
    wrong_version = good[:4] + bytes([9]) + good[5:]
    v1 = hp.encode(hp.Kind.ESTOP, host.seq + 1, time.monotonic_ns())  # unauthenticated
    body = bytearray(good[:-16])
    body[hp.HEADER.size + 8: hp.HEADER.size + 12] = b"\x00\x00\xc0\x7f"  # heave: float32 NaN
    for data in (bad_tag, short, wrong_size, wrong_version, tagged(bytes(body)), b"\x00" * 300,
                 b"\x00", v1):
        host.send_raw(data)
        assert host.reply(0.15) is None  # none of them is answered
        # (the stream goes on between them: a malformed datagram is not the host's presence)
        assert host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0)).status is hp.Status.ACCEPTED
    seq = host.send(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
    r = host.reply(1.0)
    assert r.status is hp.Status.ACCEPTED, (r.reason, r.state)
    r = host.ask(hp.Kind.POSE, (0, 0, 0.01, 0, 0, 0), seq=seq)  # the same number again
    assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.DUPLICATE
    r = host.ask(hp.Kind.POSE, (0, 0, 0.01, 0, 0, 0), seq=seq - 5)  # an old one
    assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.REORDERED
    r = host.ask(hp.Kind.LENGTH, (0.0, 1.0, 1.0, 1.0, 1.0, 1.0))  # absurd, finite: a refusal
    assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.OUT_OF_WORKSPACE
    after = host.ask(hp.Kind.STATUS)
    assert after.state == "ENGAGED" and not after.faults
    # nothing of the refused 10 mm heave (nor the unauthenticated estop) reached the platform
    assert abs(after.pose[2] - before.pose[2]) < 1e-3
    counters = next(iter(daemon_status(sock)["hosts"].values()))
    assert counters["malformed"] == {"oversized": 1, "malformed_length": 3, "wrong_version": 1,
                                     "non_finite": 1, "unauthenticated": 2}
    assert counters["duplicate"] >= 1 and counters["reordered"] >= 1
    assert counters["refused"].get("internal_error", 0) == 0


def test_2b_a_second_host_is_not_the_streams_owner(rig):
    """Another host with the key, on another port, streaming while the first holds the stream:
    refused not_owner, nothing of it followed."""
    proc, sock, host = rig
    r = host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
    assert r.status is hp.Status.ACCEPTED
    other = Host(host.target)
    try:
        r = other.ask(hp.Kind.POSE, (0, 0, 0.005, 0, 0, 0))
        assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.NOT_OWNER, r
        r = host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
        assert r.status is hp.Status.ACCEPTED
    finally:
        other.close()
    time.sleep(0.3)
    assert abs(host.ask(hp.Kind.STATUS).pose[2]) < 1e-3


def test_3_a_host_outside_the_allowlist_is_ignored(rig):
    proc, sock, host = rig
    try:
        stranger = Host(host.target, bind="127.0.0.2")  # loopback, but not allowlisted
    except OSError as err:  # pragma: no cover - a loopback without 127.0.0.0/8
        pytest.skip(f"cannot bind 127.0.0.2 here: {err}")
    try:
        stranger.send(hp.Kind.ESTOP)
        assert stranger.reply(0.5) is None  # not answered
    finally:
        stranger.close()
    st = daemon_status(sock)
    # its estop did nothing (the allowed host's silence may have faded the platform by now:
    # host_timeout, the next test's subject; never an estop); the kernel's filter dropped it
    # before the endpoint saw it
    assert st["state"] != "ESTOP" and not st["dump_open"]
    assert all(f["code"] == "host_timeout" for f in st["faults"])


def test_4_a_silent_host_fades_the_platform_and_latches_host_timeout(rig):
    proc, sock, host = rig
    t_end = time.monotonic() + 30
    while host.ask(hp.Kind.STATUS).state != "ENGAGED":  # a fade from before: reset when done
        assert time.monotonic() < t_end, "did not come back to ENGAGED"
        host.ask(hp.Kind.RESET)
        time.sleep(0.2)
    r = host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))  # streaming again
    assert r.status is hp.Status.ACCEPTED, r
    t0 = time.monotonic()
    time.sleep(2.5)  # the prototype's host_timeout_s is 2 s
    st = daemon_status(sock)
    assert st["state"] == "FAULT" and st["faults"][0]["code"] == "host_timeout", st["faults"]
    assert st["faults"][0]["reaction"] == "fade"
    r = host.ask(hp.Kind.STATUS)
    assert r.state == "FAULT" and r.faults == ("host_timeout",) and r.most_severe == "host_timeout"
    assert time.monotonic() - t0 < 10


def test_5_stewartctl_host_test_finds_the_daemon_conformant(rig):
    """The conformance tool against the same daemon (it resets the last test's fault, engages,
    and runs every check, the silence past the host timeout last)."""
    proc, sock, host = rig
    key_file = sock.parent / "host.key"
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "host-test", "--target",
                        f"{host.target[0]}:{host.target[1]}", "--timeout-test",
                        "--key-file", str(key_file)],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "19/19 checks pass" in p.stdout and "FAIL" not in p.stdout


def test_6_after_an_estop_from_the_socket_no_datagram_leaves_estop(rig):
    proc, sock, host = rig
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket", str(sock),
                        "estop"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    host.wait_state("ESTOP", 10)
    for kind in (hp.Kind.RESET, hp.Kind.ENGAGE, hp.Kind.PARK, hp.Kind.STOP, hp.Kind.POSE,
                 hp.Kind.RESET):
        r = host.ask(kind, (0,) * 6 if kind is hp.Kind.POSE else ())
        assert r.state == "ESTOP" and r.status is hp.Status.REFUSED, (kind, r)
    assert host.ask(hp.Kind.RESET).reason is hp.Reason.NOT_PERMITTED
    time.sleep(0.3)
    assert daemon_status(sock)["state"] == "ESTOP"


def test_host_test_against_nothing_fails_its_first_check():
    port = free_udp_port()  # nothing listens there
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "host-test", "--target",
                        f"127.0.0.1:{port}"], cwd=REPO_ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 3
    assert "FAIL  status is answered" in p.stdout and "0/1 checks pass" in p.stdout
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "host-test", "--target",
                        "nowhere"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "expected HOST:PORT" in p.stderr
