"""The front-end process (stewartd.runtime.frontend): a real child process serving a real Unix
socket, the test playing the loop's side of the link (its handler stands in for the daemon's
dispatcher, so that what reaches the loop can be counted). The daemon with the front-end is
tested end to end in test_daemon_e2e.py and test_daemon_hardening_e2e.py."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from stewartd.interfaces.client import Connection, DaemonRefused, call
from stewartd.interfaces.endpoint import Deferred
from stewartd.interfaces.messages import CommandRefused, Encoded
from stewartd.interfaces.unix_socket import SocketInUse
from stewartd.runtime import frontend
from stewartd.runtime.frontend import FrontendLink


class FakeLoop:
    """The loop's side: counts what it is handed and answers like the daemon's dispatcher."""

    def __init__(self, link: FrontendLink):
        self.link = link
        self.calls: list[tuple[str, int | None]] = []
        self.gone: list[int] = []
        self.deferred: list[Deferred] = []
        self.defer = False
        link.set_handler(self.handle, on_disconnect=self.gone.append)

    def handle(self, cmd, args, peer):
        self.calls.append((cmd, peer.uid if peer is not None else None))
        if cmd == "status":
            return Encoded({"state": "STANDBY", "n": len(self.calls)})
        if cmd == "move" and args.duration_s > 100:
            raise CommandRefused("rejected", "too long for this test", "args.duration_s")
        if self.defer and cmd == "engage":
            d = Deferred()
            self.deferred.append(d)
            return d
        return {"state": "ENGAGING", "cmd": cmd}

    def count(self, cmd: str) -> int:
        return sum(1 for c, _ in self.calls if c == cmd)


def _serving(link: FrontendLink, until):
    """Poll the link as the loop does, once a millisecond, until ``until()`` or 20 s."""
    deadline = time.monotonic() + 20
    while not until() and time.monotonic() < deadline:
        link.poll(0.0005)
        time.sleep(0.001)
    assert until(), "the condition did not come within 20 s"


def _client(fn):
    """Run ``fn`` in a thread; returns (thread, box) where box gets its result or error."""
    box: dict = {}

    def run():
        try:
            box["result"] = fn()
        except Exception as err:  # noqa: BLE001 (the test checks it)
            box["error"] = err

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


@pytest.fixture
def link(tmp_path):
    path = str(tmp_path / "fe.sock")
    lk = FrontendLink(path, {}, max_upload_bytes=1 << 20)
    yield lk
    lk.close()


def test_starting_until_the_loop_takes_it_then_commands_reach_the_handler(link):
    with pytest.raises(DaemonRefused) as info:  # no handler yet: the loop is being built
        call(link.path, "status")
    assert info.value.code == "starting"
    loop = FakeLoop(link)
    t, box = _client(lambda: call(link.path, "engage", timeout_s=20))
    _serving(link, lambda: "result" in box or "error" in box)
    assert box.get("result") == {"state": "ENGAGING", "cmd": "engage"}, box
    assert loop.calls == [("engage", os.getuid())]
    # a refusal comes back with its code and field, as from the in-process server
    t, box = _client(lambda: call(link.path, "move", {"pose": [0] * 6, "duration_s": 200},
                                  timeout_s=20))
    _serving(link, lambda: "result" in box or "error" in box)
    err = box["error"]
    assert (err.code, err.field) == ("rejected", "args.duration_s")


def test_a_second_front_end_on_a_socket_in_use_is_refused_naming_it(link, tmp_path):
    with pytest.raises(SocketInUse, match="listening"):
        FrontendLink(link.path, {}, max_upload_bytes=1 << 20)


def test_a_flood_of_status_costs_the_loop_one_snapshot_per_window(link):
    """200 status requests from 4 clients: the loop builds a snapshot only when the newest is
    older than SNAPSHOT_MAX_AGE_S (or a command was answered since), however many ask."""
    loop = FakeLoop(link)

    def flood():
        with Connection(link.path, timeout_s=20) as conn:
            for _ in range(50):
                assert conn.request("status")["state"] == "STANDBY"
        return True

    t0 = time.monotonic()
    clients = [_client(flood) for _ in range(4)]
    _serving(link, lambda: all("result" in b or "error" in b for _, b in clients))
    elapsed = time.monotonic() - t0
    assert all(b.get("result") is True for _, b in clients), [b for _, b in clients]
    windows = elapsed / frontend.SNAPSHOT_MAX_AGE_S
    # one build per window at most (each window's first asker waits for it), plus one
    assert loop.count("status") <= windows + 1, (loop.count("status"), windows)
    assert loop.count("status") < 200


def _waiting(link: FrontendLink) -> list:
    """The messages waiting on the link, taken as the loop's poll would, not yet handled."""
    out = []
    while (message := link._link.recv()) is not None:
        out.append(message)
    return out


def _handle(link: FrontendLink, messages) -> None:
    from stewartd.interfaces.endpoint import PollStats

    for message in messages:
        link._handle(message, PollStats())


def test_the_loop_is_handed_at_most_max_in_flight_commands_before_it_polls(link):
    """Pipelined commands wait in the front-end: what the loop finds on its link (what a poll
    costs it) is at most MAX_IN_FLIGHT commands, however many were sent."""
    loop = FakeLoop(link)
    with Connection(link.path, timeout_s=20) as conn:
        ids = [conn.send("park") for _ in range(12)]
        time.sleep(0.5)  # the front-end has read them all; the loop has not polled
        waiting = _waiting(link)
        assert [m[0] for m in waiting] == ["req"] * frontend.MAX_IN_FLIGHT
        _handle(link, waiting)
        _serving(link, lambda: loop.count("park") == 12)
        results = [conn.wait(i) for i in ids]
    assert [r["cmd"] for r in results] == ["park"] * 12  # in order, every one answered


def test_stop_goes_ahead_of_queued_commands(link):
    loop = FakeLoop(link)
    with Connection(link.path, timeout_s=20) as conn:
        for _ in range(10):
            conn.send("park")
        time.sleep(0.3)
        stop = conn.send("stop")
        time.sleep(0.3)
        waiting = _waiting(link)
        # the two in flight, then the stop, before the eight still queued
        assert [m[2] for m in waiting] == ["park"] * frontend.MAX_IN_FLIGHT + ["stop"]
        _handle(link, waiting)
        assert conn.wait(stop)["cmd"] == "stop"
        assert loop.count("stop") == 1


def test_deferred_answers_and_a_client_that_leaves(link):
    loop = FakeLoop(link)
    loop.defer = True
    conn = Connection(link.path, timeout_s=20)
    rid = conn.send("engage")
    _serving(link, lambda: loop.deferred)
    d = loop.deferred[0]
    assert link.is_connected(d.client_id)
    assert link.complete(d, {"state": "ENGAGED"})
    _serving(link, lambda: True)
    deadline = time.monotonic() + 10
    while True:
        link.poll(0.001)
        try:
            assert conn.wait(rid, timeout_s=0.05) == {"state": "ENGAGED"}
            break
        except Exception:  # noqa: BLE001 (not yet)
            assert time.monotonic() < deadline
    conn.close()
    _serving(link, lambda: loop.gone == [d.client_id])
    assert not link.is_connected(d.client_id)
    assert not link.complete(d, {"state": "late"})  # nobody to answer


@pytest.mark.parametrize("cmd, runs", [("engage", 0), ("park", 10)])
def test_commands_queued_for_a_client_that_left_never_run_for_nobody(link, cmd, runs):
    """Neither those waiting in the front-end nor those the loop has not run yet: a client
    that leaves takes its commands with it, but for a park (it brings the platform to rest)."""
    loop = FakeLoop(link)
    conn = Connection(link.path, timeout_s=20)
    for _ in range(10):
        conn.send(cmd)
    time.sleep(0.3)
    conn.close()
    time.sleep(0.3)
    for _ in range(40):
        link.poll(0.05)
        time.sleep(0.02)
    assert loop.count(cmd) == runs
    assert link.peers == []
    # and the commands it took with it gave back their places: the next client is served
    t, box = _client(lambda: call(link.path, "reset", timeout_s=20))
    _serving(link, lambda: "result" in box or "error" in box)
    assert box.get("result", {}).get("cmd") == "reset", box


def test_a_killed_front_end_is_restarted_and_its_clients_forgotten(link):
    loop = FakeLoop(link)
    conn = Connection(link.path, timeout_s=20)
    rid = conn.send("engage")
    _serving(link, lambda: loop.calls)
    conn.wait(rid)
    assert len(link.peers) == 1
    os.kill(link._proc.pid, signal.SIGKILL)
    _serving(link, lambda: loop.gone)  # the loop hears its client is gone
    assert link.peers == []
    _serving(link, lambda: link.restarts == 1 and link.serving)  # the next poll starts another
    t, box = _client(lambda: call(link.path, "engage", timeout_s=20))
    _serving(link, lambda: "result" in box or "error" in box)
    assert box.get("result", {}).get("cmd") == "engage", box


def test_a_message_the_link_takes_only_part_of_is_never_left_half_sent():
    """A telemetry block larger than what the socket pair holds: the rest waits and goes first,
    so the reader never sees two messages' datagrams mixed."""
    import socket

    from stewartd.runtime.frontend import _Link

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sender, reader = _Link(a), _Link(b)
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 150_000)  # a couple of 64 KiB datagrams
    big = ("push", 1, b"\x01" * 600_000)
    assert sender.send(big)  # some of it went
    assert sender.has_output  # the rest waits
    assert not sender.send(("small",))  # nothing of the next goes before the rest of the first
    got = []
    for _ in range(1000):
        while (m := reader.recv()) is not None:
            got.append(m)
        if not sender.flush():
            continue
        if len(got) == 1 and sender.send(("small",)):
            continue
        if len(got) == 2:
            break
    assert got == [list(big), ["small"]]
    sender.close()
    reader.close()
