"""Issue 19's acceptance, end to end: an unprivileged local user can neither engage, move,
park nor reset the rig over UDP, in either protocol, and after an ESTOP from the socket no
datagram of any kind leaves ESTOP. stewartd as a process (lockstep clock: the UDP endpoint is
served in each simulated cycle; no wall-clock timing is asserted), its host interface on
loopback without a key (``require_key = false``: the sending socket's owner is the rule, as in
the Moog mode), engage from a host allowed (so that only the owner rule stands between nobody
and the platform). The unprivileged sender is a forked child that became ``nobody`` (an exec
would need the interpreter under /root)."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from stewartd.interfaces import host_protocol as hp
from stewartd.interfaces import moog
from tests.conftest import REPO_ROOT
from tests.stewartd.interfaces.udp_support import free_udp_port
from tests.stewartd.runtime.test_daemon_e2e import ctl, start, status, wait_for

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to send as another user")


def _stewartd_datagrams():
    t = time.monotonic_ns()
    kinds = [(hp.Kind.ENGAGE, ()), (hp.Kind.POSE, (0, 0, 0.01, 0, 0, 0)), (hp.Kind.PARK, ()),
             (hp.Kind.RESET, ()), (hp.Kind.ESTOP, ()), (hp.Kind.STOP, ()),
             (hp.Kind.LENGTH, (0.8,) * 6), (hp.Kind.CUEING, (1.0, 0, -9.8, 0, 0, 0))]
    return [hp.encode(k, seq, t + seq, v) for seq, (k, v) in enumerate(kinds * 3, 1)]


def _moog_datagrams():
    words = (moog.Word.DOF_MODE, moog.Word.START, moog.Word.ENGAGE, moog.Word.NEW_POSITION,
             moog.Word.PARK, moog.Word.RESET, moog.Word.DISABLE, moog.Word.INHIBIT)
    return [moog.encode_command(moog.MoogCommand(int(w), heave=moog.MCIS_HEAVE_NEUTRAL_M - 0.01))
            for w in words * 3]


def as_nobody(target, datagrams) -> int:
    """Send ``datagrams`` to ``target`` from a socket nobody owns; the replies it got."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        got = 0
        try:
            os.close(read_end)
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.2)
            for d in datagrams:
                s.sendto(d, target)
                time.sleep(0.02)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                try:
                    s.recvfrom(512)
                    got += 1
                except OSError:
                    pass
            os.write(write_end, json.dumps(got).encode())
        finally:
            os._exit(0)
    os.close(write_end)
    try:
        out = os.read(read_end, 64)
    finally:
        os.close(read_end)
        os.waitpid(pid, 0)
    assert out, "the nobody sender died"
    return json.loads(out)


@pytest.fixture(params=["stewartd", "moog"])
def daemon(request, tmp_path):
    protocol = request.param
    port = free_udp_port()
    config = tmp_path / "rig.toml"
    extra = 'require_key = false\n' if protocol == "stewartd" else ""
    config.write_text((REPO_ROOT / "config/motion-bed.toml").read_text()
                      + f'\n[host]\nenabled = true\nprotocol = "{protocol}"\nport = {port}\n'
                      f'allow_engage = true\n{extra}')
    sock = tmp_path / "s.sock"
    proc = start(sock, "--clock", "lockstep", config=config)
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        yield protocol, sock, ("127.0.0.1", port)
    finally:
        proc.kill()
        proc.wait(10)


def test_an_unprivileged_user_cannot_engage_move_park_or_reset(daemon):
    protocol, sock, target = daemon
    datagrams = _stewartd_datagrams() if protocol == "stewartd" else _moog_datagrams()
    assert as_nobody(target, datagrams) == 0  # nothing answered
    st = status(sock)
    assert st["state"] == "STANDBY" and not st["faults"]  # its engage did nothing
    counters = next(iter(st["hosts"].values()))
    assert counters["not_permitted"] >= 1 and counters["accepted"] == 0
    assert ctl(sock, "engage").returncode == 0  # the operator engages
    wait_for(sock, lambda s: s["state"] == "ENGAGED" and not s["busy"], 120)
    before = status(sock)["pose_cmd"]
    assert as_nobody(target, datagrams) == 0
    st = status(sock)
    assert st["state"] == "ENGAGED" and not st["faults"] and not st["streaming"]
    # the command is where the engage left it: nothing of nobody's 10 mm reached the loop
    assert st["pose_cmd"] == before, (st["pose_cmd"], before)
    # the operator's estop: a permitted host (root's socket) cannot clear it either
    assert ctl(sock, "estop").returncode == 0
    wait_for(sock, lambda s: s["state"] == "ESTOP", 30)
    assert as_nobody(target, datagrams) == 0
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    try:
        if protocol == "stewartd":
            for seq, kind in enumerate((hp.Kind.RESET, hp.Kind.ENGAGE, hp.Kind.RESET), 1):
                s.sendto(hp.encode(kind, seq, time.monotonic_ns()), target)
                r = hp.decode_reply(s.recvfrom(512)[0])
                assert r.status is hp.Status.REFUSED and r.state == "ESTOP", r
                if kind is hp.Kind.RESET:
                    assert r.reason is hp.Reason.NOT_PERMITTED
        else:
            for word in (moog.Word.RESET, moog.Word.DOF_MODE, moog.Word.START, moog.Word.RESET):
                s.sendto(moog.encode_command(moog.MoogCommand(int(word))), target)
                r = moog.decode_reply(s.recvfrom(512)[0])
                assert r.state not in (moog.MoogState.IDLE, moog.MoogState.STANDBY,
                                       moog.MoogState.ENGAGED), r
    finally:
        s.close()
    time.sleep(0.5)
    assert status(sock)["state"] == "ESTOP"
