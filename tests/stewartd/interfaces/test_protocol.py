"""The command protocol (stewartd.interfaces: framing, messages, unix_socket, client): framing, request validation, and the server and client
over real Unix sockets in tmp_path.

Most server tests poll it from a thread every ~1 ms, as the loop would in its slack, and talk to
it with the real client. The timing tests poll from the test's own thread instead: a second
Python thread holding the GIL would put its own pauses into the measured poll times.
"""

from __future__ import annotations

import errno
import grp
import json
import math
import os
import resource
import signal
import socket
import stat
import struct
import tempfile
import threading
import time

import msgpack
import numpy as np
import pytest

from stewartd.errors import StewartdError
from stewartd.interfaces.client import (
    Connection,
    DaemonNotRunning,
    DaemonPermissionDenied,
    DaemonRefused,
    DaemonTimeout,
    call,
)
from stewartd.interfaces.endpoint import Peer
from stewartd.interfaces.framing import BadFrame, FrameDecoder, FrameTooLarge, encode_frame
from stewartd.interfaces.messages import COMMANDS, CommandRefused, RequestError, parse_request
from stewartd.interfaces.unix_socket import CommandServer, ServerSetupError, SocketInUse

MOVES = {"engage", "park", "move", "run", "reset", "setpoint", "setpoint_lengths", "cue", "effect",
         "upload"}
POSE = [0.01, -0.02, 0.05, 1.0, -2.0, 3.0]


def move(pose=POSE, duration_s=1.0):
    """A move request with one of its arguments replaced."""
    return {"id": 1, "cmd": "move", "args": {"pose": pose, "duration_s": duration_s}}


def echo(cmd, args, peer):
    return {"cmd": cmd, "args": args.model_dump(), "uid": peer.uid}


def raw_frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


def request(rid, cmd, args=None, **extra) -> bytes:
    obj = {"id": rid, "cmd": cmd, **extra}
    if args is not None:
        obj["args"] = args
    return encode_frame(obj)


def connect(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(2.0)
    sock.connect(str(path))
    return sock


def read_frames(sock, count=None, timeout_s=2.0):
    """Frames from ``sock`` until ``count`` have come, or until the server closes it. Returns
    (frames, closed)."""
    decoder = FrameDecoder(1 << 24)
    frames = []
    deadline = time.monotonic() + timeout_s
    while count is None or len(frames) < count:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"only {len(frames)} frames within {timeout_s} s: {frames}")
        sock.settimeout(remaining)
        try:
            data = sock.recv(65536)
        except ConnectionResetError:
            return frames, True
        except TimeoutError:
            continue
        if not data:
            return frames, True
        frames.extend(decoder.feed(data))
    return frames, False


class Serving:
    """Polls ``server`` every ~1 ms in a thread until exit, then closes it; an exception out of
    poll() fails the test."""

    def __init__(self, server, budget_s=0.002):
        self.server = server
        self.budget_s = budget_s
        self.stats = []
        self.error = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            while not self._stop.is_set():
                self.stats.append(self.server.poll(self.budget_s))
                time.sleep(0.001)
        except BaseException as exc:  # reported on exit
            self.error = exc

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self.stop()
        self.server.close()

    def stop(self):
        """Stop polling (the totals are final after it)."""
        self._stop.set()
        self._thread.join(5.0)
        if self.error is not None:
            error, self.error = self.error, None
            raise AssertionError(f"poll() raised {error!r}") from error

    def total(self, name):
        return sum(getattr(s, name) for s in list(self.stats))


@pytest.fixture
def path(tmp_path):
    return str(tmp_path / "s.sock")


@pytest.fixture
def serve(path):
    """``serve(handler=echo, **server_kwargs)`` starts a polled server at ``path``."""
    running = []

    def start(handler=echo, **kwargs):
        serving = Serving(CommandServer(path, handler, **kwargs))
        running.append(serving.__enter__())
        return serving

    yield start
    for serving in running:
        serving.__exit__(None, None, None)


def poll_until(server, done, timeout_s=2.0, budget_s=0.005):
    """Poll from this thread until ``done(stats so far)``; returns the polls' stats."""
    stats = []
    deadline = time.monotonic() + timeout_s
    while not done(stats):
        assert time.monotonic() < deadline, "condition not reached while polling"
        stats.append(server.poll(budget_s))
        time.sleep(0.0005)
    return stats


# ---------------------------------------------------------------------------------------------
# Framing


def test_frames_round_trip_whatever_the_chunking():
    messages = [dict(move(), id=i) for i in range(3)]
    stream = b"".join(encode_frame(m) for m in messages)
    assert stream[:4] == struct.pack(">I", len(msgpack.packb(messages[0])))
    assert FrameDecoder(1024).feed(stream) == messages
    decoder = FrameDecoder(1024)
    one_byte_at_a_time = [f for i in range(len(stream)) for f in decoder.feed(stream[i:i + 1])]
    assert one_byte_at_a_time == messages
    assert decoder.buffered == 0


def test_encode_frame_takes_numpy_values_and_refuses_a_non_map():
    frame = encode_frame({"legs_m": np.array([1.5, 2.5]), "n": np.int64(3), "ok": np.bool_(True)})
    assert FrameDecoder(1024).feed(frame) == [{"legs_m": [1.5, 2.5], "n": 3, "ok": True}]
    with pytest.raises(BadFrame):
        encode_frame([1, 2, 3])
    with pytest.raises(TypeError):
        encode_frame({"s": {1, 2}})


def test_an_oversized_length_prefix_is_refused_before_its_payload_arrives():
    decoder = FrameDecoder(max_frame_bytes=100)
    assert decoder.feed(encode_frame({"a": 1})) == [{"a": 1}]
    with pytest.raises(FrameTooLarge, match="101 bytes exceeds the limit of 100") as info:
        decoder.feed(struct.pack(">I", 101))
    assert isinstance(info.value, ValueError) and isinstance(info.value, StewartdError)
    with pytest.raises(FrameTooLarge):  # the stream is out of step for good
        decoder.feed(encode_frame({"a": 1}))


@pytest.mark.parametrize("payload", [b"\xc1", b"", b"\x93\x01\x02", b"\x81\x01\x02", b"\x80\x80",
                                     msgpack.packb("a string"), b"\x81\xa1a\xc4"])
def test_undecodable_or_non_map_payloads_are_bad_frames(payload):
    good = encode_frame({"a": 1})
    decoder = FrameDecoder(1024)
    with pytest.raises(BadFrame) as info:
        decoder.feed(good + raw_frame(payload) + good)
    assert info.value.frames == [{"a": 1}]  # what came before the bad frame is not lost
    with pytest.raises(BadFrame):
        decoder.feed(good)


# ---------------------------------------------------------------------------------------------
# Requests


def test_the_registry_and_which_commands_move():
    assert set(COMMANDS) >= {"status", "engage", "park", "stop", "estop", "reset", "move", "run",
                             "faults", "subscribe"}
    assert {name for name, model in COMMANDS.items() if model.moves} == MOVES
    assert not COMMANDS["stop"].moves and not COMMANDS["estop"].moves


@pytest.mark.parametrize("obj, code, field", [
    ({"id": 1, "cmd": "fly"}, "unknown_command", "cmd"),
    (move(duration_s="x"), "bad_args", "args.duration_s"),
    (move(duration_s=True), "bad_args", "args.duration_s"),
    (move(duration_s=0.0), "bad_args", "args.duration_s"),
    (move(duration_s=600.5), "bad_args", "args.duration_s"),
    (move(duration_s=math.inf), "bad_args", "args.duration_s"),
    (move(pose=[0, 0, math.nan, 0, 0, 0]), "bad_args", "args.pose.2"),
    (move(pose=[0, 0, 0, 0, 0]), "bad_args", "args.pose"),
    (move(pose=[0, 0, 0, 0, 0, 0, 0]), "bad_args", "args.pose"),
    (move(pose=[0, 0, 0, 0, 0, "1"]), "bad_args", "args.pose.5"),
    (move(pose=1.0), "bad_args", "args.pose"),
    ({"id": 1, "cmd": "move", "args": {"duration_s": 1.0}}, "bad_args", "args.pose"),
    ({"id": 1, "cmd": "status", "args": {"verbose": True}}, "bad_args", "args.verbose"),
    ({"id": 1, "cmd": "status", "args": {"detail": 1}}, "bad_args", "args.detail"),
    ({"id": 1, "cmd": "stop", "args": {"now": True}}, "bad_args", "args.now"),
    ({"id": 1, "cmd": "run", "args": {"scenario": 5}}, "bad_args", "args.scenario"),
    ({"id": 1, "cmd": "run", "args": {"scenario": "paper-angular", "duration_s": -1.0}},
     "bad_args", "args.duration_s"),
    ({"id": 1, "cmd": "subscribe", "args": {"decimation": 0, "duration_s": 1.0}},
     "bad_args", "args.decimation"),
    ({"id": 1, "cmd": "subscribe", "args": {"decimation": 2.0, "duration_s": 1.0}},
     "bad_args", "args.decimation"),
    ({"id": 1, "cmd": "subscribe", "args": {"decimation": 2, "duration_s": 0}}, "bad_args",
     "args.duration_s"),
    ({"id": 1, "cmd": "setpoint", "args": {"pose": [0, 0, 0, 0, 0]}}, "bad_args", "args.pose"),
    ({"id": 1, "cmd": "setpoint", "args": {"pose": [0, 0, 0, 0, 0, math.inf]}}, "bad_args",
     "args.pose.5"),
    ({"id": 1, "cmd": "stats", "args": {"reset": 1}}, "bad_args", "args.reset"),
    ({"id": 1, "cmd": "stop", "extra": 1}, "bad_request", "extra"),
    ({"id": 1, "cmd": 3}, "bad_request", "cmd"),
    ({"id": 1}, "bad_request", "cmd"),
    ({"id": 1, "cmd": "status", "args": [1]}, "bad_request", "args"),
    ({"cmd": "status"}, "bad_request", "id"),
    ({"id": -1, "cmd": "status"}, "bad_request", "id"),
    ({"id": "1", "cmd": "status"}, "bad_request", "id"),
    ({"id": True, "cmd": "status"}, "bad_request", "id"),
])
def test_bad_requests_are_refused_naming_the_field(obj, code, field):
    with pytest.raises(RequestError) as info:
        parse_request(obj)
    err = info.value
    assert (err.code, err.field) == (code, field), err
    assert err.message and isinstance(err, ValueError)
    usable_id = type(obj.get("id")) is int and obj["id"] >= 0
    assert err.request_id == (obj["id"] if usable_id else None)


def test_good_requests_parse_to_their_models():
    rid, cmd, args = parse_request({"id": 0, "cmd": "move", "args": {"pose": [0, 0, 1, 0, 0, 0],
                                                                     "duration_s": 600}})
    assert (rid, cmd, args.duration_s) == (0, "move", 600.0)
    assert args.pose == (0.0, 0.0, 1.0, 0.0, 0.0, 0.0) and type(args.pose[0]) is float
    assert parse_request({"id": 5, "cmd": "status"})[2].detail is False
    assert parse_request({"id": 5, "cmd": "run", "args": {"scenario": "x"}})[2].duration_s is None
    with pytest.raises(RequestError) as info:
        parse_request([1, 2])
    assert info.value.code == "bad_request"


# ---------------------------------------------------------------------------------------------
# Server and client


def test_every_command_round_trips(path, serve):
    serve()
    cases = {
        "status": ({"detail": True}, {"detail": True}),
        "engage": (None, {}), "park": (None, {}), "stop": (None, {}), "estop": (None, {}),
        "reset": (None, {}), "faults": (None, {}),
        "move": ({"pose": POSE, "duration_s": 2.0}, {"pose": POSE, "duration_s": 2.0}),
        "run": ({"scenario": "paper-angular", "duration_s": 10},
                {"scenario": "paper-angular", "duration_s": 10.0}),
        "subscribe": ({"decimation": 10, "duration_s": 1.0}, {"decimation": 10, "duration_s": 1.0}),
        "setpoint": ({"pose": POSE}, {"pose": POSE, "interpolate": False}),
        "setpoint_lengths": ({"lengths_m": [1.5] * 6, "interpolate": True},
                             {"lengths_m": [1.5] * 6, "interpolate": True}),
        "cue": ({"specific_force_m_s2": [0.5, 0, -9.8], "angular_rate_rad_s": [0, 0.1, 0]},
                {"specific_force_m_s2": [0.5, 0.0, -9.8], "angular_rate_rad_s": [0.0, 0.1, 0.0]}),
        "effect": ({"name": "rumble", "enabled": True}, {"name": "rumble", "enabled": True}),
        "stats": ({"reset": True}, {"reset": True}),
        "upload": ({"name": "poses.csv", "offset": 0, "data": b"time_s\n"},
                   {"name": "poses.csv", "offset": 0, "data": b"time_s\n", "final": False}),
    }
    assert set(cases) == set(COMMANDS)
    for cmd, (args, expected) in cases.items():
        assert call(path, cmd, args) == {"cmd": cmd, "args": expected, "uid": os.getuid()}
    with Connection(path) as conn:  # several requests on one connection
        assert conn.request("status")["args"] == {"detail": False}
        assert conn.request("run", {"scenario": "duration_s = 5\n"})["args"]["duration_s"] is None


def test_bad_requests_on_the_socket_get_errors_naming_the_field(path, serve):
    calls = []
    serving = serve(handler=lambda cmd, args, peer: calls.append(cmd) or {"cmd": cmd})
    sent = [
        (request(1, "fly"), 1, "unknown_command", "cmd"),
        (request(2, "move", {"pose": POSE, "duration_s": "x"}), 2, "bad_args", "args.duration_s"),
        (request(3, "move", {"pose": [0, math.nan, 0, 0, 0, 0], "duration_s": 1.0}), 3, "bad_args",
         "args.pose.1"),
        (request(4, "stop", extra=True), 4, "bad_request", "extra"),
        (request(5, "status", {"bogus": 1}), 5, "bad_args", "args.bogus"),
        (encode_frame({"cmd": "status"}), None, "bad_request", "id"),
    ]
    with connect(path) as sock:
        sock.sendall(b"".join(frame for frame, *_ in sent) + request(6, "status"))
        replies, closed = read_frames(sock, len(sent) + 1)
    for reply, (_, rid, code, field) in zip(replies, sent):
        assert reply["id"] == rid and reply["ok"] is False
        assert (reply["error"]["code"], reply["error"]["field"]) == (code, field), reply
        assert reply["error"]["message"]
    assert replies[-1] == {"id": 6, "ok": True, "result": {"cmd": "status"}}
    assert calls == ["status"]  # the handler never saw a refused request
    with pytest.raises(DaemonRefused) as info:
        call(path, "move", {"pose": POSE, "duration_s": "x"})
    assert (info.value.code, info.value.field) == ("bad_args", "args.duration_s")
    assert isinstance(info.value, StewartdError)
    serving.stop()
    assert serving.total("errors") == len(sent) + 1


@pytest.mark.parametrize("garbage, code", [
    (raw_frame(b"\xc1\xc1\xc1"), "bad_frame"),  # 0xc1 is never valid msgpack
    (raw_frame(msgpack.packb([1, 2, 3])), "bad_frame"),  # not a map
    (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", "frame_too_large"),  # prefix 'GET ' = 1.2 GB
    (struct.pack(">I", 65537) + b"x" * 100, "frame_too_large"),
])
def test_a_broken_stream_gets_an_error_and_is_closed_while_others_are_served(path, serve, garbage,
                                                                           code):
    serving = serve()
    with Connection(path) as other, connect(path) as bad:
        assert other.request("status")["cmd"] == "status"
        bad.sendall(garbage)
        replies, closed = read_frames(bad)
        assert closed
        assert len(replies) == 1 and replies[0]["id"] is None and replies[0]["ok"] is False
        assert replies[0]["error"]["code"] == code
        assert other.request("faults")["cmd"] == "faults"
        assert call(path, "stop")["cmd"] == "stop"
    serving.stop()
    assert serving.total("dropped") == 1


def test_requests_before_a_bad_frame_are_answered_in_order(path, serve):
    serve()
    with connect(path) as sock:
        sock.sendall(request(1, "status") + request(2, "stop") + raw_frame(b"\xc1"))
        replies, closed = read_frames(sock)
    assert [r["id"] for r in replies] == [1, 2, None] and closed
    assert replies[2]["error"]["code"] == "bad_frame"


def test_max_clients_is_enforced(path, serve):
    serve(max_clients=2)
    first, second = Connection(path), Connection(path)
    try:
        first.request("status"), second.request("status")
        with pytest.raises(DaemonRefused) as info:
            call(path, "status")
        assert info.value.code == "too_many_clients"
        assert "at most 2 connections" in info.value.message
        assert second.request("faults")["cmd"] == "faults"
        first.close()
        deadline = time.monotonic() + 2.0
        while True:  # the server notices the close on a later poll
            try:
                assert call(path, "status")["cmd"] == "status"
                break
            except DaemonRefused:
                assert time.monotonic() < deadline
                time.sleep(0.005)
    finally:
        first.close(), second.close()


def test_a_rejected_client_learns_why_even_if_its_send_fails(path):
    with CommandServer(path, echo, max_clients=1) as server:
        first = connect(path)
        server.poll(0.005)
        second = Connection(path)  # connected in the backlog; not yet accepted
        poll_until(server, lambda st: sum(s.rejected for s in st) == 1)
        with pytest.raises(DaemonRefused) as info:  # its request goes to a closed socket
            second.request("status")
        assert info.value.code == "too_many_clients"
        second.close(), first.close()


def test_a_half_closed_client_still_gets_its_replies(path, serve):
    serving = serve()
    with connect(path) as sock:
        sock.sendall(request(1, "status") + request(2, "faults") + b"\x00\x00")  # + half a prefix
        sock.shutdown(socket.SHUT_WR)
        replies, closed = read_frames(sock)
    assert [r["id"] for r in replies] == [1, 2] and closed
    serving.stop()
    assert serving.total("dropped") == 0 and serving.total("disconnected") == 1


def timed_poll(server, budget_s):
    """(stats, cpu_s, preempted) of one poll: the thread's CPU time, and whether the kernel took
    the CPU away during it (an involuntary context switch; a poll that blocked would show a
    voluntary one instead, and is not excused)."""
    switches = resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw
    cpu = time.thread_time()
    stats = server.poll(budget_s)
    cpu = time.thread_time() - cpu
    return stats, cpu, resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw != switches


def test_stalled_clients_cannot_stretch_a_poll(path):
    """A client that sends half a frame and stops, and one that floods requests and never reads,
    while a third behaves. Every poll must end within its budget plus 5 ms: a generous bound (one
    request costs ~50 us here), because the machine is shared. For the same reason, a poll during
    which the kernel preempted this thread is held only to the bound on its CPU time: on a busy
    machine a preemption alone takes ~8 ms. The flooder must be dropped once its unsent replies
    pass max_outbuf_bytes."""
    budget_s = 0.001
    bound_s = budget_s + 0.005
    blob = b"x" * 8192

    def handler(cmd, args, peer):
        return {"blob": blob}

    server = CommandServer(path, handler, max_outbuf_bytes=64 * 1024)
    try:
        stalled, flooder, good = connect(path), connect(path), connect(path)
        # accepted first, before anything is sent (on a loaded machine one 1 ms poll did not
        # always accept all three: the accept is not what this test is about)
        accepted = sum(server.poll(0.05).accepted for _ in range(20) if len(server.peers) < 3)
        assert accepted == 3 and len(server.peers) == 3
        stalled.sendall(struct.pack(">I", 200) + b"\x81\xa1")  # half a frame, and nothing more
        flooder.sendall(b"".join(request(i, "status") for i in range(2000)))
        polls = [timed_poll(server, budget_s)]
        good.sendall(request(1, "faults"))
        polls += [timed_poll(server, budget_s) for _ in range(500)]
        worst_cpu = max(cpu for _, cpu, _ in polls)
        assert worst_cpu < bound_s, f"a poll worked {worst_cpu * 1e3:.2f} ms"
        clean = [s.elapsed_s for s, _, preempted in polls if not preempted]
        assert len(clean) > 0.8 * len(polls), "the machine is too busy to time polls"
        assert max(clean) < bound_s, f"a poll took {max(clean) * 1e3:.2f} ms"
        stats = [s for s, _, _ in polls]
        assert sum(s.dropped for s in stats) == 1
        assert max(s.requests for s in stats) <= 8
        assert len(server.peers) == 2  # the stalled one is still connected: half a frame is allowed
        replies, _ = read_frames(good, 1)
        assert replies[0]["id"] == 1 and replies[0]["ok"]
        frames, closed = read_frames(flooder)
        assert closed and 0 < len(frames) < 2000
        assert timed_poll(server, budget_s)[1] < bound_s
    finally:
        server.close()
        for sock in (stalled, flooder, good):
            sock.close()


def test_at_most_max_requests_per_poll_are_dispatched_round_robin(path):
    server = CommandServer(path, echo)
    try:
        flooder, other = connect(path), connect(path)
        flooder.sendall(b"".join(request(i, "status") for i in range(100)))
        other.sendall(request(1000, "faults"))
        first = server.poll(1.0)
        assert first.accepted == 2 and first.requests == 8
        other_reply, _ = read_frames(other, 1)  # not queued behind the flood
        assert other_reply[0]["id"] == 1000
        stats = [first] + poll_until(server, lambda st: sum(s.requests for s in st) >= 93)
        assert max(s.requests for s in stats) <= 8
        replies, _ = read_frames(flooder, 100)
        assert [r["id"] for r in replies] == list(range(100))  # in order
    finally:
        server.close()
        flooder.close(), other.close()


def test_dispatch_stops_when_the_budget_is_used(path):
    def slow(cmd, args, peer):
        time.sleep(0.002)
        return {}

    server = CommandServer(path, slow, max_requests_per_poll=100)
    try:
        sock = connect(path)
        sock.sendall(b"".join(request(i, "status") for i in range(20)))
        stats = poll_until(server, lambda st: sum(s.requests for s in st) >= 20, budget_s=0.005)
        assert 1 <= max(s.requests for s in stats) <= 4  # 5 ms of 2 ms requests, plus one over
    finally:
        server.close()
        sock.close()


def test_a_handler_exception_becomes_internal_error_and_serving_goes_on(path, serve):
    logged = []

    def handler(cmd, args, peer):
        if cmd == "faults":
            raise ZeroDivisionError("division by zero in the fault table")
        if cmd == "park":
            return [1, 2]  # not a map
        if cmd == "engage":
            return {"oops": object()}  # cannot be encoded
        if cmd == "reset":
            raise CommandRefused("bad_state", "reset needs a latched fault")
        return {"cmd": cmd}

    serve(handler=handler, on_internal_error=lambda cmd, exc, peer: logged.append((cmd, exc)))
    for cmd in ("faults", "park", "engage"):
        with pytest.raises(DaemonRefused) as info:
            call(path, cmd)
        assert info.value.code == "internal_error"
        assert call(path, "status") == {"cmd": "status"}
    with pytest.raises(DaemonRefused) as info:
        call(path, "reset")
    assert (info.value.code, info.value.message) == ("bad_state", "reset needs a latched fault")
    assert [cmd for cmd, _ in logged] == ["faults", "park", "engage"]
    assert isinstance(logged[0][1], ZeroDivisionError)


def test_internal_error_says_nothing_of_the_exception_and_the_log_gets_it(path, serve):
    logged = []
    serve(handler=lambda cmd, args, peer: 1 / 0,
          on_internal_error=lambda cmd, exc, peer: logged.append((cmd, exc)))
    with pytest.raises(DaemonRefused) as info:
        call(path, "status")
    assert info.value.code == "internal_error"
    assert "ZeroDivision" not in info.value.message and "division" not in info.value.message
    assert "incident 1" in info.value.message and "log" in info.value.message
    assert len(logged) == 1 and logged[0][0] == "status" and isinstance(logged[0][1], ZeroDivisionError)


def test_moving_commands_need_permission_and_safety_commands_never_do(path, serve):
    calls = []
    serve(handler=lambda cmd, args, peer: calls.append(cmd) or {}, permitted_uids=set(),
          allow_own_uid=False, allow_root=False)
    args = {"move": {"pose": POSE, "duration_s": 1.0}, "run": {"scenario": "paper-angular"},
            "subscribe": {"decimation": 1, "duration_s": 1.0}, "setpoint": {"pose": POSE},
            "setpoint_lengths": {"lengths_m": [1.5] * 6},
            "cue": {"specific_force_m_s2": [0, 0, -9.8], "angular_rate_rad_s": [0, 0, 0]},
            "effect": {"name": "rumble", "enabled": False},
            "upload": {"name": "p.csv", "offset": 0, "data": b"x"}}
    for cmd in sorted(COMMANDS):
        if cmd in MOVES:
            with pytest.raises(DaemonPermissionDenied) as info:
                call(path, cmd, args.get(cmd))
            assert info.value.code == "permission_denied"
            assert f"uid {os.getuid()}" in info.value.message
        else:
            assert call(path, cmd, args.get(cmd)) == {}
    assert sorted(calls) == sorted(set(COMMANDS) - MOVES)  # includes stop and estop
    # reading the statistics is open to all; wiping them (the missed-deadline record) is not
    with pytest.raises(DaemonPermissionDenied) as info:
        call(path, "stats", {"reset": True})
    assert "stats --reset" in info.value.message
    assert calls.count("stats") == 1


@pytest.mark.parametrize("grant", [{"permitted_uids": {os.getuid()}},
                                   {"permitted_gids": {os.getgid()}}])
def test_permission_by_uid_or_gid(path, serve, grant):
    serve(allow_own_uid=False, allow_root=False, **grant)
    assert call(path, "move", {"pose": POSE, "duration_s": 1.0})["cmd"] == "move"


def test_the_permission_rule(path):
    with CommandServer(path, echo) as default:
        own = os.getuid()
        stranger = 4242 if own != 4242 else 4243
        assert default.is_permitted(Peer(1, pid=1, uid=0, gid=0))
        assert default.is_permitted(Peer(1, pid=1, uid=own, gid=own))
        assert not default.is_permitted(Peer(1, pid=1, uid=stranger, gid=stranger))
    with CommandServer(path, echo, permitted_uids={1001}, permitted_gids={2000}) as server:
        assert server.is_permitted(Peer(1, pid=1, uid=1001, gid=5))
        assert server.is_permitted(Peer(1, pid=1, uid=7, gid=2000))
        assert server.is_permitted(Peer(1, pid=1, uid=7, gid=5, groups=frozenset({9, 2000})))
        assert not server.is_permitted(Peer(1, pid=1, uid=7, gid=5, groups=frozenset({9})))


def test_peer_credentials_are_recorded_at_accept(path, serve):
    seen = []
    serve(handler=lambda cmd, args, peer: seen.append(peer) or {})
    call(path, "status")
    assert (seen[0].pid, seen[0].uid, seen[0].gid) == (os.getpid(), os.getuid(), os.getgid())
    assert set(os.getgroups()) <= seen[0].groups | {os.getgid()}


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to become another user")
def test_a_real_foreign_user(tmp_path):
    """A forked child becomes nobody: the 0660 socket refuses it at connect, and on a 0666 socket
    it may ask for status and stop but not move. tmp_path's parents are 0700, so these sockets
    live in a directory of their own that nobody can traverse."""
    nobody = 65534
    directory = tempfile.mkdtemp(prefix="stewartd-test-")
    os.chmod(directory, 0o711)
    closed_path = os.path.join(directory, "closed.sock")
    open_path = os.path.join(directory, "open.sock")
    try:
        with CommandServer(closed_path, echo) as closed, \
                CommandServer(open_path, echo, mode=0o666) as opened:
            read_end, write_end = os.pipe()
            pid = os.fork()
            if pid == 0:  # the child: no pytest, no exceptions out of here
                out = {}
                try:
                    os.close(read_end)
                    os.setgroups([])
                    os.setgid(nobody)
                    os.setuid(nobody)
                    for name, where, cmd, args in [
                            ("closed", closed_path, "status", None),
                            ("status", open_path, "status", None),
                            ("stop", open_path, "stop", None),
                            ("move", open_path, "move", {"pose": POSE, "duration_s": 1.0})]:
                        try:
                            out[name] = call(where, cmd, args, timeout_s=5.0)
                        except Exception as exc:
                            out[name] = f"{type(exc).__name__}: {getattr(exc, 'code', '')}"
                    os.write(write_end, json.dumps(out).encode())
                finally:
                    os._exit(0)
            os.close(write_end)
            deadline = time.monotonic() + 10.0
            while os.waitpid(pid, os.WNOHANG) == (0, 0):
                if time.monotonic() > deadline:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    pytest.fail("the child did not finish")
                closed.poll(0.002), opened.poll(0.002)
                time.sleep(0.001)
            out = json.loads(os.read(read_end, 1 << 16))
            os.close(read_end)
        assert out["closed"] == "DaemonPermissionDenied: permission_denied"
        assert out["status"] == {"cmd": "status", "args": {"detail": False}, "uid": nobody}
        assert out["stop"]["uid"] == nobody
        assert out["move"] == "DaemonPermissionDenied: permission_denied"
    finally:
        for leftover in (closed_path, open_path):
            if os.path.exists(leftover):
                os.unlink(leftover)
        os.rmdir(directory)


def test_push_reaches_a_subscriber(path):
    subscribers = []

    def handler(cmd, args, peer):
        subscribers.append(peer.client_id)
        return {"subscribed": True}

    server = CommandServer(path, handler)
    try:
        conn = Connection(path)
        rid = conn.send("subscribe", {"decimation": 10, "duration_s": 1.0})
        poll_until(server, lambda st: subscribers)
        (client_id,) = subscribers
        assert server.is_connected(client_id)
        for i in range(3):
            assert server.push(client_id, {"telemetry": {"t_s": i * 0.01}})
        with pytest.raises(ValueError):
            server.push(client_id, {"id": 3})
        server.poll(0.005)
        assert conn.wait(rid) == {"subscribed": True}
        assert [conn.next_push(1.0)["telemetry"]["t_s"] for _ in range(3)] == [0.0, 0.01, 0.02]
        with pytest.raises(DaemonTimeout):
            conn.next_push(0.05)
        conn.close()
        poll_until(server, lambda st: not server.is_connected(client_id))
        assert server.push(client_id, {"telemetry": {}}) is False
    finally:
        server.close()


def test_poll_stats_count_bytes(path):
    server = CommandServer(path, echo)
    try:
        sock = connect(path)
        frame = request(1, "status")
        sock.sendall(frame)
        stats = poll_until(server, lambda st: sum(s.requests for s in st) >= 1)
        reply, _ = read_frames(sock, 1)
        assert sum(s.accepted for s in stats) == 1
        assert sum(s.bytes_in for s in stats) == len(frame)
        assert sum(s.bytes_out for s in stats) == len(encode_frame(reply[0]))
        assert all(s.elapsed_s >= 0 for s in stats)
        sock.close()
        poll_until(server, lambda st: sum(s.disconnected for s in st) >= 1)
        assert not server.peers
    finally:
        server.close()


# ---------------------------------------------------------------------------------------------
# The socket file


def test_socket_file_mode_and_group(path, tmp_path):
    with CommandServer(path, echo) as server:
        st = os.stat(path)
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
    assert not os.path.exists(path)  # close() removed it
    group = grp.getgrgid(os.getgid()).gr_name
    with CommandServer(path, echo, mode=0o600, group=group):
        st = os.stat(path)
        assert stat.S_IMODE(st.st_mode) == 0o600 and st.st_gid == os.getgid()
    with pytest.raises(ServerSetupError, match="unknown group"):
        CommandServer(path, echo, group="no-such-group-here")
    assert not os.path.exists(path)
    with pytest.raises(ServerSetupError, match="longer than"):
        CommandServer(str(tmp_path / ("x" * 120)), echo)
    assert server.path == path


def test_a_stale_socket_is_replaced(path, serve):
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)
    stale.close()  # the file stays, nothing listens: what a crashed daemon leaves
    with pytest.raises(DaemonNotRunning, match="not running"):
        call(path, "status")
    serve()
    assert call(path, "status")["cmd"] == "status"


def test_a_live_socket_or_a_regular_file_is_not_taken_over(path, serve):
    serve()
    with pytest.raises(SocketInUse, match="already running"):
        CommandServer(path, echo)
    assert call(path, "status")["cmd"] == "status"  # the first one is untouched
    other = path + ".txt"
    with open(other, "w") as f:
        f.write("precious")
    with pytest.raises(SocketInUse, match="not a socket") as info:
        CommandServer(other, echo)
    assert isinstance(info.value, FileExistsError)
    with open(other) as f:
        assert f.read() == "precious"


# ---------------------------------------------------------------------------------------------
# Client errors


def test_call_without_a_daemon(tmp_path):
    missing = str(tmp_path / "nothing.sock")
    with pytest.raises(DaemonNotRunning) as info:
        call(missing, "status")
    assert str(info.value) == f"stewartd is not running (no socket at {missing})"
    assert isinstance(info.value, ConnectionError) and isinstance(info.value, StewartdError)


def test_call_times_out_on_a_daemon_that_does_not_poll(path):
    with CommandServer(path, echo):
        start = time.monotonic()
        with pytest.raises(DaemonTimeout) as info:
            call(path, "status", timeout_s=0.2)
        assert time.monotonic() - start < 1.0
        assert isinstance(info.value, TimeoutError)


def test_connect_permission_error_is_daemon_permission_denied(path, monkeypatch):
    def refuse(self, address):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    with pytest.raises(DaemonPermissionDenied) as info:
        call(path, "status")
    assert isinstance(info.value, PermissionError) and path in str(info.value)


def test_a_half_closed_client_gets_its_deferred_answer(path):
    """Fuzzing finding: a client that sent a planned command and shut down its sending side got
    EOF instead of the answer (the connection was closed before the plan came back)."""
    from stewartd.interfaces.endpoint import Deferred

    pending = []

    def handler(cmd, args, peer):
        d = Deferred()
        pending.append(d)
        return d

    with CommandServer(path, handler) as server, connect(path) as sock:
        sock.sendall(request(5, "engage"))
        sock.shutdown(socket.SHUT_WR)
        poll_until(server, lambda st: pending)
        for _ in range(20):  # the plan takes a while; the connection stays
            server.poll(0.002)
        assert server.is_connected(pending[0].client_id)
        server.complete(pending[0], {"state": "ENGAGING"})
        for _ in range(20):
            server.poll(0.002)
        replies, closed = read_frames(sock)  # and then closed: all it asked is answered
        assert replies == [{"id": 5, "ok": True, "result": {"state": "ENGAGING"}}] and closed


def test_the_safety_lane_serves_one_stop_and_says_why_it_closes(path):
    """Over the limits: a stop is served, a status refused, and each connection then gets an
    id-less too_many_clients saying why nothing more is read (fuzzing finding: pipelined
    requests after the lane's reply were dropped without a word)."""
    served = []
    with CommandServer(path, lambda cmd, args, peer: served.append(cmd) or {},
                       max_clients=2, max_clients_per_uid=2) as server:
        held = [connect(path), connect(path)]
        poll_until(server, lambda st: sum(s.accepted for s in st) == 2)
        with connect(path) as lane:
            lane.sendall(request(1, "stop") + request(2, "status"))
            poll_until(server, lambda st: served)
            for _ in range(5):
                server.poll(0.002)
            replies, closed = read_frames(lane)
        assert served == ["stop"] and closed
        assert replies[0] == {"id": 1, "ok": True, "result": {}}
        assert replies[1]["id"] is None and replies[1]["error"]["code"] == "too_many_clients"
        assert len(replies) == 2  # the status after it was not read
        with connect(path) as lane:
            lane.sendall(request(3, "status"))
            for _ in range(10):
                server.poll(0.002)
            replies, closed = read_frames(lane)
        assert closed and replies[0]["id"] == 3 and replies[0]["error"]["code"] == "too_many_clients"
        assert "at most 2 connections" in replies[0]["error"]["message"]
        for s in held:
            s.close()


def test_an_encoded_result_is_spliced_into_the_reply_unchanged(path):
    """A handler's pre-encoded snapshot (status under a flood: encoded once a cycle) reads back
    exactly as the same result encoded per request."""
    from stewartd.interfaces.messages import Encoded

    result = {"state": "ENGAGED", "pose": [0.0, 0.001, -0.5, 1e-9, 0, 0], "n": 2**40, "x": None}
    snapshot = Encoded(result)
    with CommandServer(path, lambda cmd, args, peer: snapshot) as server, connect(path) as sock:
        for rid in (0, 7, 2**31, 2**64 - 1):
            sock.sendall(request(rid, "status"))
        for _ in range(20):
            server.poll(0.005)
        replies, _ = read_frames(sock, 4)
    assert replies == [{"id": rid, "ok": True, "result": result} for rid in (0, 7, 2**31, 2**64 - 1)]
