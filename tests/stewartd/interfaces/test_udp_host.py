"""The UDP host endpoints in process, over real UDP sockets on loopback (issue 19): a malformed
or unauthenticated datagram is counted and not answered, absurd but finite values are
refusals, foreign datagrams never reach the endpoint (the kernel's filter) nor use up its
budget, every datagram waits for budget (the first of a poll too), per-host state is bounded
and freed, on loopback without a key a socket whose owner may not move the platform is
dropped, a timestamp far ahead is refused without moving the baseline, and a host that
restarts its count resumes within a few packets. The handler stands in for the daemon's
dispatcher (the dispatcher's own rules: tests/stewartd/runtime/test_host_rules.py)."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from stewartd.interfaces import host_protocol as hp
from stewartd.interfaces import moog
from stewartd.interfaces.moog_endpoint import MoogEndpoint
from stewartd.interfaces.udp_host import HostView, UdpHostEndpoint

KEY = bytes(range(32))
VIEW = HostView("ENGAGED", (), (0.0,) * 6, (0.6,) * 6)


class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, name, model, peer):
        self.calls.append((name, model, peer))
        return {"state": "ENGAGED"}


def _endpoint(cls=UdpHostEndpoint, **options):
    ep = cls("127.0.0.1", 0, status_source=lambda: VIEW, **options)
    rec = Recorder()
    ep.set_handler(rec)
    return ep, rec


def _host(bind="127.0.0.1"):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((bind, 0))
    s.settimeout(0.3)
    return s


def _poll(ep, budget_s=0.01, times=3):
    for _ in range(times):  # loopback delivers at once; a few polls for a loaded machine
        ep.poll(budget_s)
        time.sleep(0.005)


def _reply(s, key=None):
    try:
        return hp.decode_reply(s.recvfrom(512)[0], key)
    except TimeoutError:
        return None


def test_malformed_datagrams_are_counted_and_not_answered():
    ep, rec = _endpoint()
    s = _host()
    try:
        good = hp.encode(hp.Kind.POSE, 1, time.monotonic_ns(), (0,) * 6)
        for data in (b"\x00", good[:10], good[:-1] + bytes([good[-1] ^ 1]), bytes(300),
                     b"GET / HTTP/1.0\r\n\r\n" + bytes(20)):
            s.sendto(data, ep.address)
        _poll(ep)
        assert _reply(s) is None  # no 96-byte reply to a 1-byte datagram, or to any of them
        assert sum(ep.counters.malformed) == 5 and ep.counters.replies == 0
        assert rec.calls == [] and ep.hosts == 0  # no state for a sender that never decoded
        s.sendto(hp.encode(hp.Kind.STATUS, 2, time.monotonic_ns()), ep.address)
        _poll(ep)
        r = _reply(s)
        assert r is not None and r.status is hp.Status.ACCEPTED and ep.hosts == 1
    finally:
        s.close()
        ep.close()


def test_with_a_key_only_tagged_datagrams_are_read_and_replies_are_tagged():
    ep, rec = _endpoint(key=KEY)
    s = _host()
    try:
        t = time.monotonic_ns()
        s.sendto(hp.encode(hp.Kind.ESTOP, 1, t), ep.address)  # version 1: no tag
        s.sendto(hp.encode(hp.Kind.ESTOP, 2, t, key=bytes(32)), ep.address)  # another key
        _poll(ep)
        assert _reply(s) is None and rec.calls == []
        assert ep.counters.malformed[hp.Reason.UNAUTHENTICATED] == 2
        s.sendto(hp.encode(hp.Kind.ESTOP, 3, t, key=KEY), ep.address)
        _poll(ep)
        data = s.recvfrom(512)[0]
        with pytest.raises(hp.HostProtocolError) as err:
            hp.decode_reply(data, bytes(32))  # a host believes only the key's replies
        assert err.value.reason is hp.Reason.UNAUTHENTICATED
        r = hp.decode_reply(data, KEY)
        assert r.status is hp.Status.ACCEPTED and [c[0] for c in rec.calls] == ["estop"]
    finally:
        s.close()
        ep.close()


@pytest.mark.parametrize("kind, values, field", [
    (hp.Kind.LENGTH, (0.0, 0.6, 0.6, 0.6, 0.6, 0.6), "length.leg1_m"),
    (hp.Kind.LENGTH, (0.6, 0.6, 0.6, 0.6, 0.6, 200.0), "length.leg6_m"),
    (hp.Kind.LENGTH, (0.6, 0.6, -3.0, 0.6, 0.6, 0.6), "length.leg3_m"),
    (hp.Kind.CUEING, (0.0, 5e3, -9.8, 0.0, 0.0, 0.0), "cueing.fy_m_s2"),
    (hp.Kind.CUEING, (0.0, 0.0, -9.8, 0.0, 0.0, 1e6), "cueing.r_rad_s"),
])
def test_absurd_but_finite_values_are_refused_out_of_workspace(kind, values, field):
    packet = hp.Packet(kind, 7, 8, tuple(float(v) for v in values))
    with pytest.raises(hp.HostProtocolError) as err:
        hp.to_command(packet)
    assert err.value.reason is hp.Reason.OUT_OF_WORKSPACE and err.value.field == field
    ep, rec = _endpoint()
    s = _host()
    try:
        s.sendto(hp.encode(kind, 1, time.monotonic_ns(), values), ep.address)
        _poll(ep)
        r = _reply(s)
        assert r.status is hp.Status.REFUSED and r.reason is hp.Reason.OUT_OF_WORKSPACE
        assert rec.calls == [] and ep.counters.refused[hp.Reason.INTERNAL_ERROR] == 0
    finally:
        s.close()
        ep.close()


def test_every_datagram_waits_for_budget_the_first_of_a_poll_too():
    ep, rec = _endpoint()
    s = _host()
    try:
        s.sendto(hp.encode(hp.Kind.STATUS, 1, time.monotonic_ns()), ep.address)
        time.sleep(0.02)
        ep.poll(0.0)  # no budget: nothing is read, not even one
        assert ep.counters.received == 0
        _poll(ep)
        assert ep.counters.received == 1 and _reply(s) is not None
    finally:
        s.close()
        ep.close()


def test_foreign_datagrams_neither_reach_the_endpoint_nor_take_the_hosts_turn():
    ep, rec = _endpoint(max_datagrams_per_cycle=4)
    try:
        stranger = _host("127.0.0.2")  # loopback, not allowlisted
    except OSError as err:  # pragma: no cover - a loopback without 127.0.0.0/8
        pytest.skip(f"cannot bind 127.0.0.2: {err}")
    s = _host()
    try:
        assert ep.kernel_filter
        flood = hp.encode(hp.Kind.ESTOP, 1, time.monotonic_ns())
        for _ in range(2000):
            stranger.sendto(flood, ep.address)
        s.sendto(hp.encode(hp.Kind.STOP, 1, time.monotonic_ns()), ep.address)
        time.sleep(0.02)
        ep.poll(0.01)  # one poll: the host's stop is the first datagram there is
        assert [c[0] for c in rec.calls] == ["stop"] and ep.counters.received == 1
    finally:
        stranger.close()
        s.close()
        ep.close()


def test_foreign_datagrams_past_the_filter_do_not_count_against_the_hosts_budget():
    ep, rec = _endpoint(max_datagrams_per_cycle=2)
    ep.allow = frozenset(("127.0.0.1",))  # as if the filter had let these through:
    ep.check_owner = False
    s, others = _host(), []
    try:
        ep.allow_ports = frozenset((s.getsockname()[1],))  # the host's port alone is allowed
        for _ in range(40):
            o = _host()
            o.sendto(hp.encode(hp.Kind.ESTOP, 1, time.monotonic_ns()), ep.address)
            others.append(o)
        s.sendto(hp.encode(hp.Kind.STOP, 1, time.monotonic_ns()), ep.address)
        time.sleep(0.02)
        ep.poll(0.05)
        # (the kernel filter was attached for any port: these 40 reached the endpoint)
        assert ep.counters.foreign == 40 and [c[0] for c in rec.calls] == ["stop"]
    finally:
        for o in others:
            o.close()
        s.close()
        ep.close()


def test_host_state_is_bounded_and_freed_after_silence():
    ep, rec = _endpoint(max_hosts=3, forget_after_s=1.0)
    socks = [_host() for _ in range(7)]
    try:
        for s in socks:
            s.sendto(hp.encode(hp.Kind.STATUS, 1, time.monotonic_ns()), ep.address)
            _poll(ep, times=2)
        assert ep.hosts == 3 and ep.counters.evicted == 4
        ep._forget_silent(time.monotonic_ns() + 2_000_000_000)  # 2 s on: all silent
        assert ep.hosts == 0 and ep.counters.forgotten == 3
    finally:
        for s in socks:
            s.close()
        ep.close()


def test_a_timestamp_far_ahead_is_refused_and_leaves_the_baseline():
    ep, rec = _endpoint()
    s = _host()
    try:
        t = time.monotonic_ns()
        s.sendto(hp.encode(hp.Kind.STATUS, 1, t), ep.address)
        s.sendto(hp.encode(hp.Kind.STATUS, 2, t + 3_600 * 10**9), ep.address)  # an hour ahead
        s.sendto(hp.encode(hp.Kind.STATUS, 3, time.monotonic_ns()), ep.address)
        _poll(ep)
        replies = [_reply(s) for _ in range(3)]
        assert [r.reason for r in replies] == [hp.Reason.NONE, hp.Reason.AHEAD, hp.Reason.NONE]
        assert ep.counters.ahead == 1
    finally:
        s.close()
        ep.close()


def test_a_host_that_restarts_its_count_and_clock_resumes_within_three_packets():
    ep, rec = _endpoint()
    s = _host()
    try:
        t = time.monotonic_ns()
        for seq in range(1000, 1010):
            s.sendto(hp.encode(hp.Kind.STATUS, seq, t + seq), ep.address)
        _poll(ep)
        # restarted on the same port: its count from 0 and its clock 10 s behind
        t2 = time.monotonic_ns() - 10 * 10**9
        for seq in range(0, 6):
            s.sendto(hp.encode(hp.Kind.STATUS, seq, t2 + seq * 1000), ep.address)
            _poll(ep, times=1)
        reasons = []
        while (r := _reply(s)) is not None:
            reasons.append(r.reason)
        tail = reasons[10:]
        assert tail[:2] == [hp.Reason.REORDERED] * 2  # two dropped, the third resumes
        assert tail[2:] == [hp.Reason.NONE] * 4, tail
    finally:
        s.close()
        ep.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to own a socket as another user")
def test_on_loopback_without_a_key_a_socket_of_an_unpermitted_user_is_dropped():
    ep, rec = _endpoint()  # the default rule: root and the endpoint's own user
    read_end, write_end = os.pipe()
    go_r, go_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: nobody, a socket of its own, kept open until told
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            s = _host()
            got = []
            for seq, kind in enumerate((hp.Kind.ESTOP, hp.Kind.RESET, hp.Kind.POSE), 1):
                s.sendto(hp.encode(kind, seq, time.monotonic_ns(), (0,) * 6 if kind is hp.Kind.POSE else ()),
                         ep.address)
            os.write(write_end, b"sent")
            os.read(go_r, 1)
            try:
                got.append(len(s.recvfrom(512)[0]))
            except OSError:  # the socket's timeout: nothing came
                pass
            os.write(write_end, json.dumps(got).encode())
        finally:
            os._exit(0)
    os.close(write_end)  # the child's end: a child that dies gives EOF, not a hang
    os.close(go_r)
    try:
        assert os.read(read_end, 4) == b"sent"
        _poll(ep, times=5)
        os.write(go_w, b"x")
        assert json.loads(os.read(read_end, 1024)) == []  # nothing answered
        assert rec.calls == [] and ep.hosts == 0
        assert ep.counters.not_permitted == 3
    finally:
        os.waitpid(pid, 0)
        for fd in (read_end, go_w):
            os.close(fd)
    s = _host()  # root's own socket is permitted
    try:
        s.sendto(hp.encode(hp.Kind.STOP, 1, time.monotonic_ns()), ep.address)
        _poll(ep)
        assert [c[0] for c in rec.calls] == ["stop"]
        assert rec.calls[0][2].uid == 0  # the host's peer carries its socket's owner
    finally:
        s.close()
        ep.close()


def test_moog_malformed_and_nan_datagrams_are_not_answered():
    ep, rec = _endpoint(MoogEndpoint)
    s = _host()
    try:
        nan = moog.COMMAND.pack(int(moog.Word.NEW_POSITION), 0.0, float("nan"), 0.0, 0.0, 0.0,
                                0.0, 0)
        for data in (b"\x00", bytes(31), nan, bytes(300)):
            s.sendto(data, ep.address)
        _poll(ep)
        assert _reply_moog(s) is None and ep.counters.replies == 0
        s.sendto(moog.encode_command(moog.MoogCommand(int(moog.Word.DOF_MODE))), ep.address)
        _poll(ep)
        assert _reply_moog(s) is not None
    finally:
        s.close()
        ep.close()


def _reply_moog(s):
    try:
        return moog.decode_reply(s.recvfrom(512)[0])
    except TimeoutError:
        return None


def test_moog_inhibit_holds_for_every_port():
    ep, rec = _endpoint(MoogEndpoint)
    ep.status_source = lambda: HostView("STANDBY", (), (0.0,) * 6, (0.6,) * 6)  # settled
    a, b = _host(), _host()
    try:
        a.sendto(moog.encode_command(moog.MoogCommand(int(moog.Word.INHIBIT))), ep.address)
        _poll(ep)
        assert ep.session.inhibited
        b.sendto(moog.encode_command(moog.MoogCommand(int(moog.Word.DOF_MODE))), ep.address)
        _poll(ep)
        assert ep.session.inhibited  # b sees the base a inhibited: one base, one session
    finally:
        a.close()
        b.close()
        ep.close()


def test_an_mcis_restarted_on_a_new_port_finds_the_mode_it_left():
    """The base's session is the endpoint's: a host that selected DOF mode and streams, then
    restarts on another port, is followed at once (new positions need DOF mode), without
    selecting the mode again; who owns the stream is the dispatcher's rule."""
    ep, rec = _endpoint(MoogEndpoint)
    ep.status_source = lambda: HostView("STANDBY", (), (0.0,) * 6, (0.6,) * 6)
    a, b = _host(), _host()
    try:
        a.sendto(moog.encode_command(moog.MoogCommand(int(moog.Word.DOF_MODE))), ep.address)
        _poll(ep)
        ep.status_source = lambda: HostView("ENGAGED", (), (0.0,) * 6, (0.6,) * 6)
        pos = moog.encode_command(moog.MoogCommand(int(moog.Word.NEW_POSITION),
                                                   heave=moog.MCIS_HEAVE_NEUTRAL_M))
        a.sendto(pos, ep.address)
        _poll(ep)
        a.close()  # MCIS restarted: its new socket, another port
        b.sendto(pos, ep.address)
        _poll(ep)
        setpoints = [c for c in rec.calls if c[0] == "setpoint"]
        assert len(setpoints) == 2 and setpoints[0][2].address != setpoints[1][2].address
        assert ep.counters.refused[hp.Reason.REFUSED] == 0  # no wrong_mode for the new port
    finally:
        b.close()
        ep.close()


def test_host_test_fails_status_is_answered_when_the_status_is_refused():
    """host-test's first check passed on any reply; a refused status (a duplicate) is not an
    answered one. A fake daemon refuses everything it gets."""
    import threading

    from stewartd.interfaces.host_test import run

    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(0.2)
    done = threading.Event()

    def refuse_all():
        while not done.is_set():
            try:
                data, addr = srv.recvfrom(512)
            except OSError:
                continue
            p = hp.decode(data)
            srv.sendto(hp.encode_reply(hp.Reply(1, 1, p.sequence, p.kind, hp.Status.REFUSED,
                                                hp.Reason.DUPLICATE, p.timestamp_ns, "STANDBY")),
                       addr)

    t = threading.Thread(target=refuse_all, daemon=True)
    t.start()
    try:
        report = run(srv.getsockname(), bind="127.0.0.1", engage_wait_s=0.1)
    finally:
        done.set()
        t.join(5)
        srv.close()
    first = report.checks[0]
    assert first.name == "status is answered" and not first.passed and "duplicate" in first.got
