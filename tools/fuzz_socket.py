#!/usr/bin/env python3
"""Fuzz the daemon's command socket: a seeded, reproducible run against a live stewartd.

Usage: .venv/bin/python tools/fuzz_socket.py [--config FILE] [--clock realtime|lockstep]
           [--seed N] [--messages N] [--connections M] [--concurrency C] [--idle-s S]
           [--bad-frame-connections K] [--idle-clients I] [--slow-clients S]
           [--held-user USER] [--frame-limit BYTES] [--json OUT] [--daemon-socket PATH]
           [--workdir DIR] [--keep-temp]

Sequence
--------
1. Start ``python -m stewartd.cli.daemon --config FILE --socket TMP/stewartd.sock --clock
   CLOCK`` (TMP a new directory under ``--workdir``, removed at the end unless ``--keep-temp``;
   the daemon's log goes to a file there, not a pipe; ``--daemon-socket PATH`` fuzzes
   a daemon that is already running instead), wait for STANDBY, ``engage``, wait until ENGAGED
   and not busy. A daemon that is already ENGAGED and at rest is not engaged again.
2. Idle baseline: ``stats`` (cycles, missed deadlines) at the start and the end of an
   ``--idle-s`` window with nothing else on the socket.
3. Fuzz phase: ``--idle-clients`` connections that connect and send nothing and
   ``--slow-clients`` that send valid read-only requests one byte every 0.3 s (slowloris) are
   opened first (interleaved) and held for the whole phase: one the daemon closes connects
   again (after 1 s when it was refused with ``too_many_clients``, else 0.1 s). They connect
   as ``--held-user`` (default ``nobody`` when run as root, with the socket's group so that it
   may open the socket; through a forked helper that hands the connected sockets back), so
   that a per-user connection limit sees an unprivileged user's attack rather than counting
   them against the fuzzing connections; ``--held-user self`` keeps this process's user.
   Then ``--messages`` messages go out over ``--connections`` connections, ``--concurrency``
   at a time, all driven by one thread with non-blocking sockets and ``selectors``. An
   observer thread calls ``status`` on a fresh
   connection every second (its latency is recorded; an error, a timeout or a
   ``too_many_clients`` is an observer failure). At the end of the phase the loop statistics
   are read again (the fuzz window of missed deadlines), and then, with the held clients still
   open and ``--concurrency`` connections pipelining ``status``, one ``stop`` is sent on a
   fresh connection: whether it was answered (an ok or a refusal carrying its id) and how long
   it took.
4. Bad-frame phase: ``--bad-frame-connections`` connections, ``--concurrency`` at a time, each
   sends one frame that cannot be decoded (not msgpack, not a map, a 4 GiB or just-too-large
   length prefix, a zero-length payload, nesting past msgpack's stack, extension types, a
   non-string key, trailing bytes), reads the refusal and closes. The daemon's RSS (VmRSS of
   /proc/PID/status) is read before and after.
5. ``stats``, ``status`` (state, latched faults, fault history) once more. A daemon this tool
   started is then stopped (``estop``, then SIGTERM; killed after 30 s).

The statistics are read on one connection opened before the fuzz phase and kept (it asks
for ``stats`` every second to stay active), so that they can be read while the socket is
saturated; the observer, the stop and everything else use fresh connections.

Messages (each picks one shape with the connection's own generator, itself seeded from
``--seed``): valid read-only requests (``status`` with and without ``detail``, ``faults``,
``stats`` without reset), nesting 100..5000 deep (written as raw msgpack bytes, so this tool
never recurses), maps with thousands of unknown keys, huge arrays, long strings up to the frame
limit and beyond, a payload of exactly the limit, wrong types for every field, NaN, infinities
and -0.0, huge integers (uint64 max, int64 min, bigger as extension types), extension types and
timestamps (valid and malformed), bin where a str is expected, non-string and duplicate map
keys, truncated frames, length prefixes announcing 4 GiB, random bytes, top-level values that
are not maps, request ids that are negative, floats, strings or huge, unknown commands (also
``upload``-shaped ones), invalid ``move``, ``setpoint``, ``engage``, ``park``, ``reset``,
``stop``, ``estop``, ``subscribe`` (NaN pose, short and long poses, durations 0, negative,
1e308...), ``run`` with a scenario TOML nested 1000..5000 deep, one of ~56 KB, one whose
``[profile] csv`` names /etc/shadow or a canary file of this run (the reply is checked for the
canary's text: a daemon that echoes a file it was pointed at is reported), ``upload`` with
hostile names and offsets (its data is never a readable CSV), several requests pipelined in one
send, and connections that send requests and never read the replies. A connection paces its
requests one at a time or pipelines them; it closes after its last reply, or shuts down its
sending side and reads to the end, or (never reading) just closes. Frames that break the
stream (the server then closes the connection) come mostly as a connection's last message; the
messages left when the server closed a connection go on a new connection (a continuation),
so that the whole budget is sent.

Nothing sent may move or stop the platform, nor reset the statistics: every frame is decoded
here as the daemon decodes it and validated with ``stewartd.interfaces.messages.parse_request``, and one
that would pass as anything but ``status``, ``faults``, ``stats`` without reset, a ``run`` that
is refused for its scenario (not a built-in name, and either not a valid scenario or a CSV
profile of a file this tool knows to be unreadable as one) or an ``upload`` of garbage is drawn
again. The only exception is the single ``stop`` of step 3, sent after the fuzz window's
statistics were read (it holds an engaged platform where it is).

Accounting
----------
A frame is owed a reply when the daemon's own ``FrameDecoder`` (stream rules: length prefix,
``--frame-limit``, msgpack, a map) decodes it from what this connection sent, it was sent
whole, and no frame before it on the connection broke the stream. Replies are matched by id
(a deferred reply may overtake others); a reply with id None and code ``bad_request`` answers
a request that had no usable id; any other id-None error concerns the connection (bad_frame,
frame_too_large, too_many_clients, timeouts) and the server closes it: the requests of that
connection still waiting are then not owed ("forgiven", counted by code). A ``too_many_clients``
refusal that carries a request's id (what a daemon's safety lane sends to a connection over the
limits before it closes it) answers that request and concerns the connection as well; such
replies are counted (``too_many_clients_with_an_id``). A fuzzing connection refused with
``too_many_clients`` is tried again (after 50-200 ms) for up to 10 s; after that its messages
are "never sent". "Unanswered" is an owed request that got no reply before the server closed
the connection without such an error, or within 10 s of being sent, on a connection that reads
its replies; the JSON describes the first 40 connections that left some (``incidents``: how
the connection ended, its pacing and closing, what was owed and what was answered). A daemon
stricter than the stream rules above (structure limits, per-command frame sizes) shows as
id-None refusals and forgiven requests, never as unanswered ones.

Report (a table on stdout; ``--json OUT`` writes it as JSON, ``-`` for stdout with the table
on stderr): messages and requests sent, connections, daemon deaths (the process exited or the
socket is gone), unanswered requests (by shape), the histogram of reply codes, reply latency,
the observer's slowest ``status`` and its failures, the daemon's RSS at the start, after the
idle window, after the fuzz phase, before and after the bad-frame phase and at the end (and the
largest seen by the observer), missed deadlines and cycles in the idle window and in the fuzz
phase (missed per cycle, and the ratio of the two rates), the longest overrun streak, faults
latched (and new entries of the fault history), the stop under saturation, the bad-frame
phase's refusals, what the daemon's log said at warning level and above, the wall time and
this tool's own CPU time.

Exit status: 0 when the daemon did not die, no request went unanswered, no fault latched and
the stop was answered; 1 otherwise; 2 when the run could not start (no daemon, no STANDBY,
the engage refused).

The observer's latency is measured in this process, whose main thread drives the fuzzing
clients: it includes the switch to the observer's thread (up to the interpreter's 5 ms switch
interval when the main thread is busy building a large message). Keep the tool's own CPU use in
mind on a 2-core machine: it sleeps in ``select`` whenever it waits for the daemon.
"""

from __future__ import annotations

import argparse
import errno
import inspect
import json
import math
import os
import random
import resource
import selectors
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections import Counter, deque
from pathlib import Path

import msgpack

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from stewartd.interfaces.client import (  # noqa: E402
    Connection,
    DaemonDisconnected,
    DaemonNotRunning,
    DaemonRefused,
    DaemonTimeout,
    call,
)
from stewartd.interfaces.framing import FrameDecoder, FrameTooLarge, ProtocolError, encode_frame  # noqa: E402
from stewartd.interfaces.messages import COMMANDS, RequestError, parse_request  # noqa: E402
from stewartd.interfaces.unix_socket import CommandServer  # noqa: E402

REPLY_TIMEOUT_S = 10.0  # an owed reply not in by then is unanswered
STOP_TIMEOUT_S = 5.0  # the stop under saturation
OBSERVER_TIMEOUT_S = 5.0
OBSERVER_PERIOD_S = 1.0
SLOW_BYTE_S = 0.3  # a slow client's pace (jittered +-20 %)
CONNECT_RETRY_S = 10.0  # a connect refused for a full backlog is retried this long
REFUSED_RETRY_S = 10.0  # a fuzzing connection refused with too_many_clients is retried this long
HELD_REFUSED_BACKOFF_S = 1.0  # a held client refused with too_many_clients tries again after this
FLOOD_IN_FLIGHT = 16
TERMINAL_LAST_P = 0.6  # the chance that a connection's last message may break the stream
TERMINAL_ANY_P = 0.05  # ... and any other message
READ_ONLY = ("status", "faults", "stats")
_SO_PEERCRED_LEN = struct.calcsize("3i")


def default_frame_limit() -> int:
    """The daemon's frame limit as the command server declares it (its ``max_frame_bytes``
    default), 65536 when that cannot be read."""
    try:
        value = inspect.signature(CommandServer.__init__).parameters["max_frame_bytes"].default
        if type(value) is int and value > 0:
            return value
    except (KeyError, ValueError, TypeError):
        pass
    return 65536


# ---------------------------------------------------------------------------------------------
# msgpack by hand: raw bytes spliced where a value goes, so that no shape needs recursion here


class Raw(bytes):
    """Bytes of msgpack to put where a value goes, as they are."""


def enc(value) -> bytes:
    if isinstance(value, Raw):
        return bytes(value)
    return msgpack.packb(value, use_bin_type=True)


def _header(n: int, fix: int, b16: int, b32: int) -> bytes:
    if n < 16:
        return bytes([fix | n])
    if n < 1 << 16:
        return bytes([b16]) + struct.pack(">H", n)
    return bytes([b32]) + struct.pack(">I", n)


def map_header(n: int) -> bytes:
    return _header(n, 0x80, 0xDE, 0xDF)


def array_header(n: int) -> bytes:
    return _header(n, 0x90, 0xDC, 0xDD)


def rmap(pairs) -> Raw:
    """A msgpack map of ``(key, value)`` pairs (each a Python value or :class:`Raw`), keys in
    the given order, duplicates kept."""
    return Raw(map_header(len(pairs)) + b"".join(enc(k) + enc(v) for k, v in pairs))


def rarray(items) -> Raw:
    return Raw(array_header(len(items)) + b"".join(enc(v) for v in items))


def frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


MISSING = object()


def envelope(rid=MISSING, cmd=MISSING, args=MISSING, extra=()) -> Raw:
    """A request map: ``id``, ``cmd``, ``args`` (each left out when MISSING), then ``extra``
    pairs."""
    pairs = [(k, v) for k, v in (("id", rid), ("cmd", cmd), ("args", args)) if v is not MISSING]
    return rmap(pairs + list(extra))


def f32(x: float) -> Raw:
    return Raw(b"\xca" + struct.pack(">f", x))


def f64(x: float) -> Raw:
    return Raw(b"\xcb" + struct.pack(">d", x))


UINT64_MAX = Raw(b"\xcf" + b"\xff" * 8)
INT64_MIN = Raw(b"\xd3\x80" + b"\x00" * 7)
NAN, INF = float("nan"), float("inf")


def big_int_ext(r: random.Random) -> msgpack.ExtType:
    """An integer too big for msgpack, the way a client might smuggle it: an extension type
    holding its big-endian bytes."""
    n = r.randint(65, 4096)
    value = r.getrandbits(n) | (1 << (n - 1))
    return msgpack.ExtType(r.choice([1, 2, 42, 127]), value.to_bytes((n + 7) // 8, "big"))


def deep_value(r: random.Random, depth: int) -> Raw:
    """``depth`` nested containers around a nil, as raw bytes (lists, maps or both)."""
    kind = r.choice(("list", "map", "mixed"))
    if kind == "list":
        return Raw(b"\x91" * depth + b"\xc0")
    if kind == "map":
        return Raw(b"\x81\xa1k" * depth + b"\xc0")
    a, b = b"\x91", b"\x81\xa1k"
    return Raw(b"".join(a if r.random() < 0.5 else b for _ in range(depth)) + b"\xc0")


_KEYS = [b"\xa6k%05d" % i for i in range(20000)]  # msgpack fixstr "k00000".."k19999"


def wrong_values(r: random.Random) -> list:
    """Values of every msgpack type, for a field that wants another."""
    return [None, True, False, -1, 0, 1, 7, 1.5, -0.0, "", "x", "status", b"", b"\x00\xff",
            [], {}, [1, 2], {"a": 1}, [None] * 6, ["0"] * 6, NAN, INF, -INF,
            msgpack.ExtType(5, b"\x01"), msgpack.Timestamp(0, 0), UINT64_MAX, INT64_MIN,
            big_int_ext(r), f32(NAN), Raw(b"\x91\x91\x91\xc0")]


def _set_payload_size(build, target: int) -> bytes:
    """``build(n)`` with ``n`` chosen so that the payload is ``target`` bytes (or as near as the
    string headers allow)."""
    n = max(0, target - len(build(0)))
    for _ in range(4):
        payload = build(n)
        if len(payload) == target:
            break
        n = max(0, n + target - len(payload))
    return build(n)


# ---------------------------------------------------------------------------------------------
# The shapes


class Shapes:
    """The messages of one connection, from its own generator. Each method returns a list of
    parts ``(tag, bytes)`` (several for a pipelined message); the tag is ``family/variant``."""

    def __init__(self, rng: random.Random, limit: int, canary: str):
        self.r = rng
        self.limit = limit
        self.canary = canary
        self.next_id = rng.randrange(0, 1 << 20)

    def nid(self) -> int:
        self.next_id += 1
        return self.next_id

    def one(self, tag: str, payload: bytes) -> list[tuple[str, bytes]]:
        return [(tag, frame(payload))]

    def _size(self) -> int:
        """A length from tiny to four times the frame limit, log-uniform, with the boundary
        itself now and then."""
        r, lim = self.r, self.limit
        u = r.random()
        if u < 0.1:
            return lim - r.randint(0, 8)
        if u < 0.15:
            return lim + r.randint(1, 8)
        return int(math.exp(r.uniform(math.log(16), math.log(4 * lim))))

    # -- valid, read-only ---------------------------------------------------------------------

    def valid(self):
        r, rid = self.r, self.nid()
        v = r.randrange(8)
        variants = [
            ("status", {"id": rid, "cmd": "status"}),
            ("status_detail", {"id": rid, "cmd": "status", "args": {"detail": True}}),
            ("status_no_detail", {"id": rid, "cmd": "status", "args": {"detail": False}}),
            ("status_nil_args", {"id": rid, "cmd": "status", "args": None}),
            ("faults", {"id": rid, "cmd": "faults"}),
            ("faults_empty_args", {"id": rid, "cmd": "faults", "args": {}}),
            ("stats", {"id": rid, "cmd": "stats"}),
            ("stats_no_reset", {"id": rid, "cmd": "stats", "args": {"reset": False}}),
        ]
        name, obj = variants[v]
        return self.one(f"valid/{name}", enc(obj))

    # -- structure ------------------------------------------------------------------------------

    def deep(self):
        r = self.r
        depth = r.choice([r.randint(100, 1000), r.randint(1000, 1100), r.randint(1000, 5000)])
        value = deep_value(r, depth)
        where = r.choice(("args_value", "args", "id", "cmd", "top", "pose_elem", "extra_key"))
        rid = self.nid()
        if where == "args_value":
            p = envelope(rid, "status", rmap([("detail", value)]))
        elif where == "args":
            p = envelope(rid, r.choice(READ_ONLY), value)
        elif where == "id":
            p = envelope(value, "status")
        elif where == "cmd":
            p = envelope(rid, value)
        elif where == "top":
            p = value
        elif where == "pose_elem":
            p = envelope(rid, r.choice(("move", "setpoint")),
                         rmap([("pose", rarray([0.0] * 5 + [value])), ("duration_s", 2.0)]))
        else:
            p = envelope(rid, "status", extra=[("nest", value)])
        return self.one(f"deep/{where}", p)

    def many_keys(self):
        r = self.r
        n = r.choice([r.randint(1000, 3000), r.randint(3000, 7000), r.randint(7000, 20000)])
        cmd = r.choice(list(COMMANDS) + ["upload", "levitate"])
        value = enc(r.choice([None, 0, True, 1.5, "v"]))
        body = value.join(_KEYS[:n]) + value  # k00000 v k00001 v ... v
        where = r.choice(("args", "envelope"))
        if where == "args":
            p = envelope(self.nid(), cmd, Raw(map_header(n) + body))
        else:
            head = enc("id") + enc(self.nid()) + enc("cmd") + enc(cmd)
            p = Raw(map_header(n + 2) + head + body)
        return self.one(f"many_keys/{where}", p)

    def huge_array(self):
        r = self.r
        n = max(1, self._size() // r.choice([1, 1, 3, 9]))
        elem = r.choice([b"\xc0", b"\x00", b"\xcb" + struct.pack(">d", 1.5), b"\xa1x"])
        arr = Raw(array_header(n) + elem * n)
        where = r.choice(("pose", "args_value", "args", "id", "top", "cmd"))
        rid = self.nid()
        if where == "pose":
            p = envelope(rid, r.choice(("move", "setpoint")), rmap([("pose", arr), ("duration_s", 2.0)]))
        elif where == "args_value":
            p = envelope(rid, "status", rmap([("detail", arr)]))
        elif where == "args":
            p = envelope(rid, "faults", arr)
        elif where == "id":
            p = envelope(arr, "status")
        elif where == "top":
            p = arr
        else:
            p = envelope(rid, arr)
        return self.one(f"huge_array/{where}", p)

    def long_string(self):
        r = self.r
        target = self._size()
        char = r.choice(("a", "\u00e9", "\x00", "\U0001F600", "#"))
        where = r.choice(("cmd", "scenario", "id", "key", "detail", "unknown_cmd_args"))
        rid = self.nid()

        def build(n: int) -> bytes:
            s = (char * n).encode("utf-8")[: n]
            s = s.decode("utf-8", "ignore")
            if where == "cmd":
                return envelope(rid, s)
            if where == "scenario":
                return envelope(rid, "run", rmap([("scenario", "#" + s)]))
            if where == "id":
                return envelope(s, "status")
            if where == "key":
                return envelope(rid, "status", rmap([(s, 1)]))
            if where == "detail":
                return envelope(rid, "status", rmap([("detail", s)]))
            return envelope(rid, "upload", rmap([("name", "x"), ("offset", 0), ("data", s)]))

        return self.one(f"long_string/{where}", _set_payload_size(build, target))

    def exact_limit(self):
        """A request of exactly the frame limit, and one byte over."""
        r = self.r
        over = r.random() < 0.3
        target = self.limit + (1 if over else 0)
        rid = self.nid()
        pad = r.choice(("envelope", "args"))

        def build(n: int) -> bytes:
            if pad == "envelope":
                return envelope(rid, "status", extra=[("pad", "p" * n)])
            return envelope(rid, "status", rmap([("pad", "p" * n)]))

        return self.one(f"exact_limit/{'over' if over else 'at'}_{pad}", _set_payload_size(build, target))

    # -- types ----------------------------------------------------------------------------------

    def wrong_types(self):
        r = self.r
        value = r.choice(wrong_values(r))
        rid = self.nid()
        field = r.choice(("id", "cmd", "args", "status.detail", "stats.reset", "subscribe.decimation",
                          "subscribe.duration_s", "move.pose", "move.duration_s", "move.pose_elem",
                          "setpoint.pose", "setpoint.pose_elem", "run.scenario", "run.duration_s",
                          "upload.name", "upload.offset", "upload.data", "upload.final"))
        if field == "id":
            p = envelope(value, "status")
        elif field == "cmd":
            p = envelope(rid, value)
        elif field == "args":
            p = envelope(rid, r.choice(READ_ONLY + ("move", "engage", "stop")), value)
        else:
            cmd, name = field.split(".")
            base = {"status": {}, "stats": {}, "subscribe": {"decimation": 10},
                    "move": {"pose": [0.0] * 6, "duration_s": 2.0},
                    "setpoint": {"pose": [0.0] * 6}, "run": {"scenario": "x = ["},
                    "upload": {"name": "fz.bin", "offset": 0, "data": b"\xff\xfe"}}[cmd]
            args = dict(base)
            if name == "pose_elem":
                pose = [0.0] * 6
                pose[r.randrange(6)] = value
                args["pose"] = rarray(pose)
            else:
                args[name] = value
            p = envelope(rid, cmd, rmap(list(args.items())))
        return self.one(f"wrong_types/{field}", p)

    def special_floats(self):
        r = self.r
        x = r.choice([NAN, INF, -INF, -0.0, 5e-324, 1e308, -1e308, 1e-300])
        value = r.choice([f64(x), f32(x) if math.isfinite(x) is False or abs(x) < 1e38 else f64(x)])
        rid = self.nid()
        field = r.choice(("id", "detail", "move.duration_s", "move.pose", "setpoint.pose",
                          "subscribe.duration_s", "subscribe.decimation", "run.duration_s"))
        if field == "id":
            p = envelope(value, "status")
        elif field == "detail":
            p = envelope(rid, "status", rmap([("detail", value)]))
        elif field == "move.duration_s":
            p = envelope(rid, "move", rmap([("pose", [0.0] * 6), ("duration_s", value)]))
        elif field in ("move.pose", "setpoint.pose"):
            pose = [0.0] * 6
            for i in r.sample(range(6), r.randint(1, 6)):
                pose[i] = value
            args = [("pose", rarray(pose))] + ([("duration_s", 2.0)] if field == "move.pose" else [])
            p = envelope(rid, field.split(".")[0], rmap(args))
        elif field == "subscribe.duration_s":
            p = envelope(rid, "subscribe", rmap([("duration_s", value)]))
        elif field == "subscribe.decimation":
            p = envelope(rid, "subscribe", rmap([("decimation", value)]))
        else:
            p = envelope(rid, "run", rmap([("scenario", "paper-angular"), ("duration_s", value)]))
        return self.one(f"special_floats/{field}", p)

    def huge_ints(self):
        r = self.r
        value = r.choice([UINT64_MAX, INT64_MIN, 2**63, 2**63 - 1, -(2**31), 2**32, big_int_ext(r)])
        rid = self.nid()
        field = r.choice(("id", "decimation", "detail", "pose", "duration_s", "offset", "key"))
        if field == "id":
            p = envelope(value, "status")
        elif field == "decimation":
            p = envelope(rid, "subscribe", rmap([("decimation", value)]))
        elif field == "detail":
            p = envelope(rid, "status", rmap([("detail", value)]))
        elif field == "pose":
            p = envelope(rid, "setpoint", rmap([("pose", rarray([value] * 6))]))
        elif field == "duration_s":
            p = envelope(rid, "move", rmap([("pose", [0.0] * 6), ("duration_s", value)]))
        elif field == "offset":
            p = envelope(rid, "upload", rmap([("name", "fz.bin"), ("offset", value), ("data", b"\xff")]))
        else:  # an integer as a map key: strict_map_key refuses it
            p = envelope(rid, "status", Raw(b"\x81" + enc(value) + b"\xc3"))
        return self.one(f"huge_ints/{field}", p)

    def ext_types(self):
        r = self.r
        v = r.randrange(6)
        if v == 0:
            value, name = msgpack.ExtType(r.randint(0, 127), r.randbytes(r.randint(0, 300))), "ext"
        elif v == 1:
            data = r.randbytes(r.randint(0, 40))  # codes below 0 are msgpack's own: raw bytes
            value, name = Raw(b"\xc7" + bytes([len(data), r.randint(128, 254)]) + data), "ext_reserved"
        elif v == 2:
            value, name = msgpack.Timestamp(r.randint(0, 2**33), r.randint(0, 999_999_999)), "timestamp"
        elif v == 3:  # a timestamp whose length is none of 4, 8, 12
            n = r.choice([0, 1, 3, 5, 7, 9, 16])
            value, name = Raw(b"\xc7" + bytes([n]) + b"\xff" + r.randbytes(n)), "timestamp_bad_length"
        elif v == 4:  # a 64-bit timestamp whose nanoseconds exceed a second
            value = Raw(b"\xd7\xff" + struct.pack(">Q", (0x3FFFFFFF << 34) | 5))
            name = "timestamp_bad_ns"
        else:
            value, name = big_int_ext(r), "big_int"
        rid = self.nid()
        where = r.choice(("id", "cmd", "args", "detail", "pose_elem", "top", "key"))
        if where == "id":
            p = envelope(value, "status")
        elif where == "cmd":
            p = envelope(rid, value)
        elif where == "args":
            p = envelope(rid, "status", value)
        elif where == "detail":
            p = envelope(rid, "status", rmap([("detail", value)]))
        elif where == "pose_elem":
            p = envelope(rid, "setpoint", rmap([("pose", rarray([0.0] * 5 + [value]))]))
        elif where == "top":
            p = Raw(enc(value))
        else:
            p = envelope(rid, "status", Raw(b"\x81" + enc(value) + b"\xc3"))
        return self.one(f"ext_types/{name}_{where}", p)

    def bin_for_str(self):
        r = self.r
        rid = self.nid()
        v = r.randrange(5)
        if v == 0:
            return self.one("bin_for_str/cmd", envelope(rid, b"status"))
        if v == 1:
            return self.one("bin_for_str/keys", rmap([(b"id", rid), (b"cmd", b"status")]))
        if v == 2:
            return self.one("bin_for_str/arg_key", envelope(rid, "status", rmap([(b"detail", True)])))
        if v == 3:
            return self.one("bin_for_str/scenario", envelope(rid, "run", rmap([("scenario", b"duration_s = 5")])))
        return self.one("bin_for_str/upload_name", envelope(rid, "upload", rmap(
            [("name", b"fz.csv"), ("offset", 0), ("data", b"\xff")])))

    def odd_keys(self):
        r = self.r
        rid = self.nid()
        key = r.choice([Raw(b"\x01"), Raw(b"\xc0"), f64(1.5), Raw(b"\xc3"), Raw(b"\x91\x01"),
                        Raw(b"\x81\xa1a\x01"), Raw(b"\xd6\xff\x00\x00\x00\x00"), UINT64_MAX])
        v = r.randrange(5)
        if v == 0:
            p = Raw(b"\x83" + enc("id") + enc(rid) + enc("cmd") + enc("status") + bytes(key) + b"\x01")
            return self.one("odd_keys/envelope", p)
        if v == 1:
            return self.one("odd_keys/args", envelope(rid, "status", Raw(b"\x81" + bytes(key) + b"\xc3")))
        if v == 2:  # duplicate keys: msgpack keeps the last
            return self.one("odd_keys/duplicate_id", rmap([("id", rid), ("id", -1), ("cmd", "status")]))
        if v == 3:
            return self.one("odd_keys/duplicate_cmd", rmap([("id", rid), ("cmd", "status"), ("cmd", "faults")]))
        return self.one("odd_keys/duplicate_arg", envelope(rid, "stats", rmap([("reset", False), ("reset", False)])))

    # -- framing ------------------------------------------------------------------------------

    def truncated(self):
        r = self.r
        whole = self.valid()[0][1]
        cut = r.randint(1, len(whole) - 1)
        where = "prefix" if cut < 4 else "payload"
        return [(f"truncated/{where}", whole[:cut])]

    def big_prefix(self):
        r = self.r
        v = r.randrange(5)
        tail = r.randbytes(r.randint(0, 64))
        if v == 0:
            return [("big_prefix/4GiB", b"\xff\xff\xff\xff" + tail)]
        if v == 1:
            return [("big_prefix/2GiB", b"\x80\x00\x00\x00" + tail)]
        if v == 2:
            return [("big_prefix/limit+1", struct.pack(">I", self.limit + 1) + tail)]
        if v == 3:
            return [("big_prefix/16MiB", struct.pack(">I", 1 << 24) + tail)]
        return [("big_prefix/zero_length", b"\x00\x00\x00\x00")]

    def random_bytes(self):
        r = self.r
        n = int(math.exp(r.uniform(0, math.log(4096))))
        if r.random() < 0.5:
            return [("random_bytes/raw", r.randbytes(n))]
        return self.one("random_bytes/framed", r.randbytes(n))

    def not_a_map(self):
        r = self.r
        value, name = r.choice([
            ([1, 2, 3], "array"), ("status", "str"), (42, "int"), (None, "nil"), (True, "bool"),
            (1.5, "float"), (b"\x81\xa2id\x01", "bin"), (msgpack.ExtType(1, b"x"), "ext"),
            ([{"id": 1, "cmd": "status"}], "array_of_requests"), (msgpack.Timestamp(1, 0), "timestamp")])
        payload = enc(value)
        if r.random() < 0.2:  # a map followed by more bytes: msgpack's ExtraData
            payload, name = enc({"id": self.nid(), "cmd": "status"}) + b"\xc0", "map_then_extra"
        return self.one(f"not_a_map/{name}", payload)

    def bad_id(self):
        r = self.r
        value, name = r.choice([
            (-1, "negative"), (INT64_MIN, "int64_min"), (1.0, "float"), (NAN, "nan"), (-0.0, "minus_zero"),
            ("1", "str"), (b"1", "bin"), (True, "bool"), (None, "nil"), ([1], "array"),
            ({"a": 1}, "map"), (UINT64_MAX, "uint64_max"), (2**63, "2^63"), (0, "zero"),
            (msgpack.Timestamp(1, 0), "timestamp"), (big_int_ext(r), "big_ext"), (MISSING, "missing")])
        cmd = r.choice(READ_ONLY)
        return self.one(f"bad_id/{name}", envelope(value, cmd))

    def unknown_cmd(self):
        r = self.r
        cmd = r.choice(["STATUS", "status ", " status", "", "levitate", "__init__", "status\x00",
                        "st\u00e5tus", "s" * 300, "stop;estop", "../status", "\U0001F600", "Status",
                        "faults\n", "upload2", "help", "shutdown", "reboot",
                        "".join(r.choice("abcdefghijklmnopqrstuvwxyz_") for _ in range(r.randint(1, 20)))])
        args = r.choice([MISSING, {}, None, {"height_m": 1.0}, {"pose": [0.0] * 6, "duration_s": 1.0}])
        return self.one("unknown_cmd/" + ("empty" if cmd == "" else "name"), envelope(self.nid(), cmd, args))

    def envelope_edge(self):
        r = self.r
        rid = self.nid()
        p, name = r.choice([
            (envelope(cmd="status"), "no_id"), (envelope(rid), "no_cmd"), (rmap([]), "empty_map"),
            (envelope(rid, "status", [1, 2]), "args_array"), (envelope(rid, "status", "detail"), "args_str"),
            (envelope(rid, "status", extra=[("extra", 1)]), "extra_key"),
            (envelope(rid, None), "cmd_nil"), (envelope(rid, "status", extra=[("ID", 1)]), "key_case"),
            (rmap([("args", {}), ("cmd", "faults"), ("id", rid)]), "reordered")])
        return self.one(f"envelope/{name}", p)

    # -- commands that move (only invalid variants) -------------------------------------------

    def bad_motion(self):
        r = self.r
        rid = self.nid()
        cmd = r.choice(("move", "move", "setpoint", "setpoint", "engage", "park", "reset", "estop",
                        "stop", "subscribe"))
        if cmd in ("move", "setpoint"):
            v = r.choice(("nan_pose", "inf_pose", "short_pose", "long_pose", "str_pose", "map_pose",
                          "bool_pose", "nested_pose", "missing_pose", "extra_key")
                         + (("duration_0", "duration_negative", "duration_1e308", "duration_nan",
                             "duration_over", "duration_missing", "duration_str") if cmd == "move" else ()))
            pose = [0.0] * 6
            duration = 2.0
            args: dict = {}
            if v == "nan_pose":
                pose[r.randrange(6)] = NAN
            elif v == "inf_pose":
                pose[r.randrange(6)] = r.choice((INF, -INF))
            elif v == "short_pose":
                pose = pose[: r.randint(0, 5)]
            elif v == "long_pose":
                pose = pose + [0.0] * r.randint(1, 20)
            elif v == "str_pose":
                pose = "0 0 0.05 0 0 0"
            elif v == "map_pose":
                pose = {"surge_m": 0.0}
            elif v == "bool_pose":
                pose = [False] * 6
            elif v == "nested_pose":
                pose = [[0.0]] * 6
            elif v == "extra_key":
                args["speed"] = 1.0
            elif v == "duration_0":
                duration = 0.0
            elif v == "duration_negative":
                duration = -r.uniform(0, 100)
            elif v == "duration_1e308":
                duration = 1e308
            elif v == "duration_nan":
                duration = NAN
            elif v == "duration_over":
                duration = 600.000001
            elif v == "duration_str":
                duration = "2"
            if v != "missing_pose":
                args["pose"] = pose
            if cmd == "move" and v != "duration_missing":
                args["duration_s"] = duration
            return self.one(f"bad_motion/{cmd}_{v}", envelope(rid, cmd, args))
        if cmd == "subscribe":
            key, value = r.choice([("decimation", 0), ("decimation", -1), ("decimation", 10**7),
                                   ("decimation", 1.0), ("decimation", True), ("duration_s", 0.0),
                                   ("duration_s", -1.0), ("duration_s", NAN), ("duration_s", INF),
                                   ("rate", 10)])
            return self.one(f"bad_motion/subscribe_{key}", envelope(rid, "subscribe", {key: value}))
        args, v = r.choice([({"x": 1}, "extra_key"), ([], "args_array"), ("now", "args_str"),
                            ({"force": True}, "force"), ({"duration_s": NAN}, "nan"), (7, "args_int")])
        return self.one(f"bad_motion/{cmd}_{v}", envelope(rid, cmd, args))

    def bad_run(self):
        r = self.r
        rid = self.nid()
        v = r.choice(("deep_toml", "deep_toml", "toml_56k", "csv_shadow", "csv_canary", "csv_upload",
                      "garbage_toml", "empty", "not_a_str", "builtin_bad_duration", "builtin_near_name",
                      "toml_nan_duration", "toml_huge_duration", "toml_unknown_keys", "toml_deep_table"))
        args: dict = {}
        if v == "deep_toml":
            d = r.choice([3000, r.randint(1000, 5000)])
            args["scenario"] = "a=" + "[" * d + "]" * d
        elif v == "toml_deep_table":
            d = r.randint(200, 3000)
            args["scenario"] = "a = " + "{b = " * d + "1" + "}" * d
        elif v == "toml_56k":
            lines, size = ["duration_s = 10.0", 'description = "fuzz"'], 40
            i = 0
            while size < 56 * 1024:
                line = f"unknown_key_{i:05d} = {r.randint(0, 10**6)}"
                lines.append(line)
                size += len(line) + 1
                i += 1
            lines += ["[profile.roll]", "amplitudes_deg = [1.0]", "frequencies_hz = [0.2]"]
            args["scenario"] = "\n".join(lines) + "\n"
        elif v in ("csv_shadow", "csv_canary", "csv_upload"):
            target = {"csv_shadow": "/etc/shadow", "csv_canary": self.canary, "csv_upload": "fz.csv"}[v]
            args["scenario"] = f'duration_s = 10.0\n[profile]\ncsv = "{target}"\n'
            if v == "csv_upload":  # the upload comes first, its data unreadable as a CSV
                up = envelope(self.nid(), "upload", {"name": "fz.csv", "offset": 0,
                                                     "data": b"\xff\xfe" + r.randbytes(r.randint(0, 200)),
                                                     "final": True})
                return [("upload/for_run", frame(up)),
                        (f"bad_run/{v}", frame(envelope(rid, "run", args)))]
        elif v == "garbage_toml":
            args["scenario"] = r.choice(["[[[[", "a = ", "=\n", "duration_s = \n[profile", "\x00\x01",
                                         r.randbytes(r.randint(1, 400)).decode("latin-1")])
        elif v == "empty":
            args["scenario"] = ""
        elif v == "not_a_str":
            args["scenario"] = r.choice([5, None, [], {"duration_s": 10}, b"paper-angular"])
        elif v == "builtin_bad_duration":
            args = {"scenario": "paper-angular", "duration_s": r.choice([0.0, -1.0, 1e308, NAN, INF, 601.0, "10"])}
        elif v == "builtin_near_name":
            args["scenario"] = r.choice(["paper-angular ", "PAPER-ANGULAR", "paper_angular", "paper-angular\n",
                                         "../paper-angular", "paper-angular.toml"])
        elif v == "toml_nan_duration":
            args["scenario"] = "duration_s = nan\n[profile.roll]\namplitudes_deg = [1.0]\nfrequencies_hz = [0.2]\n"
        elif v == "toml_huge_duration":
            args["scenario"] = "duration_s = 1e308\n[profile.roll]\namplitudes_deg = [1.0]\nfrequencies_hz = [0.2]\n"
        else:
            args["scenario"] = "duration_s = 10.0\nlevitate = true\n[profile.roll]\namplitudes_deg = [1.0]\nfrequencies_hz = [0.2]\n"
        return self.one(f"bad_run/{v}", envelope(rid, "run", args))

    def upload(self):
        r = self.r
        rid = self.nid()
        v = r.choice(("traversal", "absolute", "nul_name", "long_name", "huge_offset", "negative_offset",
                      "gap", "data_str", "data_too_long", "final_str", "many_names", "empty_data"))
        name, offset, data, final = "fz.bin", 0, b"\xff" + r.randbytes(r.randint(0, 64)), r.random() < 0.5
        if v == "traversal":
            name = r.choice(["../../etc/passwd", "a/../../b", "..", ".", "../" * 40 + "x"])
        elif v == "absolute":
            name = r.choice(["/etc/passwd", "/tmp/fz", "/dev/null", "/proc/self/mem"])
        elif v == "nul_name":
            name = "fz\x00.csv"
        elif v == "long_name":
            name = "n" * r.choice([255, 256, 4096])
        elif v == "huge_offset":
            offset = r.choice([2**40, 2**62, 2**63 - 1, UINT64_MAX])
        elif v == "negative_offset":
            offset = -r.randint(1, 2**40)
        elif v == "gap":
            offset = r.randint(1, 10**6)
        elif v == "data_str":
            data = "\xff data as a string"
        elif v == "data_too_long":
            data = b"\xff" * r.choice([48 * 1024 + 1, 60 * 1024])
        elif v == "final_str":
            final = "yes"
        elif v == "many_names":
            name = f"fz{r.randrange(10**6)}.bin"
        elif v == "empty_data":
            data = b""
        return self.one(f"upload/{v}", envelope(rid, "upload", rmap(
            [("name", name), ("offset", offset), ("data", data), ("final", final)])))

    # -- composites ---------------------------------------------------------------------------

    SMALL = ("valid", "valid", "valid", "wrong_types", "special_floats", "huge_ints", "bad_id",
             "unknown_cmd", "bad_motion", "envelope_edge", "bin_for_str", "odd_keys")

    def pipelined(self):
        parts = []
        for _ in range(self.r.randint(2, 20)):
            for tag, data in getattr(self, self.r.choice(self.SMALL))():
                parts.append(("pipelined>" + tag, data))
        return parts

    FAMILIES = (("valid", 20), ("deep", 5), ("many_keys", 4), ("huge_array", 4), ("long_string", 4),
                ("exact_limit", 2), ("wrong_types", 8), ("special_floats", 4), ("huge_ints", 4),
                ("ext_types", 4), ("bin_for_str", 3), ("odd_keys", 3), ("truncated", 3),
                ("big_prefix", 2), ("random_bytes", 3), ("not_a_map", 3), ("bad_id", 4),
                ("unknown_cmd", 4), ("envelope_edge", 3), ("bad_motion", 7), ("bad_run", 4),
                ("upload", 3), ("pipelined", 6))

    def draw(self) -> list[tuple[str, bytes]]:
        names = [n for n, _ in self.FAMILIES]
        weights = [w for _, w in self.FAMILIES]
        return getattr(self, self.r.choices(names, weights)[0])()

    # -- the bad-frame phase ------------------------------------------------------------------

    def bad_frame(self) -> list[tuple[str, bytes]]:
        """One frame the stream cannot survive."""
        r = self.r
        v = r.choice(("not_msgpack", "random_payload", "not_a_map", "prefix_4GiB", "prefix_limit+1",
                      "zero_length", "deep_2000", "timestamp_bad_length", "odd_key", "extra_data"))
        if v == "not_msgpack":
            data = frame(b"\xc1" * r.randint(1, 64))
        elif v == "random_payload":
            data = frame(b"\xc1" + r.randbytes(r.randint(0, 512)))
        elif v == "not_a_map":
            data = frame(enc(r.choice([[1, 2, 3], "status", 7, None])))
        elif v == "prefix_4GiB":
            data = b"\xff\xff\xff\xff" + r.randbytes(r.randint(0, 32))
        elif v == "prefix_limit+1":
            data = struct.pack(">I", self.limit + 1) + r.randbytes(r.randint(0, 32))
        elif v == "zero_length":
            data = b"\x00\x00\x00\x00"
        elif v == "deep_2000":
            data = frame(b"\x81\xa1k" * 2000 + b"\xc0")
        elif v == "timestamp_bad_length":
            data = frame(b"\x81\xa2id\xc7\x05\xff" + r.randbytes(5))
        elif v == "odd_key":
            data = frame(b"\x81\x01\x01")
        else:
            data = frame(enc({"id": 1, "cmd": "status"}) + b"\xc0")
        return [(f"bad_frame/{v}", data)]


# ---------------------------------------------------------------------------------------------
# What the daemon will make of a stream, and the safety filter


class Forbidden(Exception):
    """A frame that would pass as a command this tool must not send."""


class Entry:
    """One frame owed a reply."""

    __slots__ = ("tag", "rid", "end", "sent_at", "done", "msg")

    def __init__(self, tag: str, rid, end: int, msg: int):
        self.tag, self.rid, self.end, self.msg = tag, rid, end, msg
        self.sent_at = 0.0
        self.done = False


class Verdicts:
    """Decides whether a decoded frame may be sent; shared by the connections of a run."""

    def __init__(self, canary: str):
        self.known_bad_csv = {"/etc/shadow", canary, "fz.csv"}
        self.local_exceptions: Counter = Counter()  # (exception, family) -> frames

    def scenario_refused(self, text: str) -> bool:
        """Whether the daemon must refuse ``text`` as a run's scenario: not a built-in name and
        either not a valid scenario, or a CSV profile of a file known not to be one."""
        from stewartd.studies.scenario import BUILT_IN, parse_scenario

        if text.strip() in BUILT_IN:
            return False
        try:
            sc = parse_scenario(tomllib.loads(text), "<fuzz>", "fuzz")
        except Exception:  # not TOML, too deep, not a scenario: refused
            return True
        profile = sc.profile
        axes = [a for a in ("surge", "sway", "heave", "roll", "pitch", "yaw") if getattr(profile, a, None)]
        return bool(getattr(profile, "csv", None) in self.known_bad_csv and not axes)

    def check(self, obj, tag: str) -> None:
        """Raise :class:`Forbidden` for a frame that would be accepted as something else than
        a read-only request or a refused run or upload."""
        obj = _reduced(obj)
        try:
            _rid, cmd, args = parse_request(obj)
        except RequestError:
            return
        except Exception as exc:  # what the daemon's parse_request might raise as well
            self.local_exceptions[(type(exc).__name__, tag.split("/")[0])] += 1
            return
        if cmd in ("status", "faults"):
            return
        if cmd == "stats" and not getattr(args, "reset", False):
            return
        if cmd == "run" and "bad_run/" in tag and self.scenario_refused(args.scenario):
            return
        if cmd == "upload" and "upload/" in tag and bytes(getattr(args, "data", b""))[:1] in (b"\xff", b""):
            return
        raise Forbidden(f"{tag}: {cmd}")


def _reduced(obj: dict) -> dict:
    """``obj`` without the unknown keys of a map of many (the envelope's, or the args' of a known
    command), for a cheaper check that decides the same: extra keys never make a refused
    request valid, so the reduced request is refused whenever the whole one is, and what the
    reduced one would do is what the whole one would do if the daemon ignored them."""
    if len(obj) > 64:
        obj = {k: obj[k] for k in ("id", "cmd", "args") if k in obj}
    args = obj.get("args")
    model = COMMANDS.get(obj.get("cmd")) if isinstance(obj.get("cmd"), str) else None
    if isinstance(args, dict) and len(args) > 64 and model is not None:
        fields = _FIELDS.setdefault(model, frozenset(model.model_fields))
        obj = {**obj, "args": {k: v for k, v in args.items() if k in fields}}
    return obj


_FIELDS: dict = {}


def expected_id(obj):
    rid = obj.get("id") if isinstance(obj, dict) else None
    return rid if type(rid) is int and rid >= 0 else None


class StreamModel:
    """The daemon's view of one connection's byte stream: which frames it will decode (so owe
    a reply), and where a bad frame ends the stream."""

    def __init__(self, limit: int, verdicts: Verdicts):
        self.limit = limit
        self.verdicts = verdicts
        self.dec = FrameDecoder(limit)
        self.tail = b""  # bytes not yet decoded (a partial frame)
        self.offset = 0  # bytes of the stream so far
        self.broken: str | None = None  # "bad_frame" or "frame_too_large"

    def snapshot(self):
        return self.tail, self.offset, self.broken

    def restore(self, snap) -> None:
        self.tail, self.offset, self.broken = snap
        self.dec = FrameDecoder(self.limit)
        if self.broken is None and self.tail:
            self.dec.append(self.tail)

    @property
    def partial(self) -> bool:
        return bool(self.tail)

    def add(self, tag: str, data: bytes, msg: int) -> list[Entry]:
        """The frames ``data`` completes; raises :class:`Forbidden` (the model is then out of
        step: restore a snapshot)."""
        self.offset += len(data)
        if self.broken is not None:
            return []
        dec = self.dec
        dec.append(data)
        out: list[Entry] = []
        whole = self.tail + data
        while True:
            try:
                obj = dec.next_frame()
            except ProtocolError as err:
                self.broken = "frame_too_large" if isinstance(err, FrameTooLarge) else "bad_frame"
                self.tail = b""
                return out
            if obj is None:
                break
            self.verdicts.check(obj, tag)
            out.append(Entry(tag, expected_id(obj), self.offset - dec.buffered, msg))
        self.tail = whole[len(whole) - dec.buffered:] if dec.buffered else b""
        return out


# ---------------------------------------------------------------------------------------------
# Plans: what a connection (and its continuations) sends


class Plan:
    """The messages of one planned connection: ``count`` of them (None: until ``stop``), drawn
    from ``shapes`` by ``draw`` and checked against the stream model of the connection they go
    on."""

    def __init__(self, kind: str, shapes: Shapes, count: int | None, *, pacing="pipeline",
                 close="wait", read=True, draw=None, terminal_last=TERMINAL_LAST_P,
                 terminal_any=TERMINAL_ANY_P, in_flight=None):
        self.kind = kind
        self.shapes = shapes
        self.count = count
        self.taken = 0
        self.pacing, self.close, self.read = pacing, close, read
        self.draw = draw or shapes.draw
        self.terminal_last, self.terminal_any = terminal_last, terminal_any
        self.in_flight = in_flight
        self.connector: Connector | None = None  # None: the engine's (this process's user)
        self.reconnect = False  # a held client: connect again when the server drops it
        self.stopped = False
        self.refusals = 0
        self.first_refusal = 0.0
        self.sessions = 0
        self.regenerated = 0

    @property
    def exhausted(self) -> bool:
        return self.stopped or (self.count is not None and self.taken >= self.count)

    def take(self, model: StreamModel):
        """The next message for ``model``'s stream: ``(tag, bytes, entries)``, or None."""
        if self.exhausted:
            return None
        last = self.count is not None and self.taken == self.count - 1
        r = self.shapes.r
        may_break = r.random() < (self.terminal_last if last else self.terminal_any)
        msg = self.taken
        for _attempt in range(16):
            parts = self.draw()
            snap = model.snapshot()
            entries: list[Entry] = []
            try:
                for tag, data in parts:
                    entries += model.add(tag, data, msg)
            except Forbidden:
                model.restore(snap)
                self.regenerated += 1
                continue
            if not may_break and snap[2] is None and (model.broken or model.partial):
                model.restore(snap)
                self.regenerated += 1
                continue
            break
        else:
            parts = self.shapes.valid()
            snap = model.snapshot()
            entries = []
            try:
                for tag, data in parts:
                    entries += model.add(tag, data, msg)
            except Forbidden:  # merged with a partial frame before it into something forbidden
                model.restore(snap)
                parts, entries = [("empty/fallback", b"")], []
        self.taken += 1
        return parts[0][0] if len(parts) == 1 else "pipelined", b"".join(d for _, d in parts), entries


# ---------------------------------------------------------------------------------------------
# Tally


class Tally:
    """What one phase's connections did."""

    def __init__(self):
        self.c: Counter = Counter()  # plain counts
        self.codes: Counter = Counter()  # reply codes ("ok" for ok replies)
        self.conn_errors: Counter = Counter()  # id-None errors about the connection
        self.forgiven: Counter = Counter()  # owed requests waived by such an error, by its code
        self.unanswered: Counter = Counter()  # by shape tag
        self.unanswered_how: Counter = Counter()  # closed_by_server, timeout, ...
        self.ends: Counter = Counter()  # how sessions ended
        self.sent_by_family: Counter = Counter()
        self.codes_by_family: dict[str, Counter] = {}
        self.latencies: list[float] = []
        self.findings: list[str] = []
        self.incidents: list[dict] = []  # the first sessions that left requests unanswered
        self.disclosures = 0

    def as_dict(self) -> dict:
        lat = sorted(self.latencies)
        return {**{k: v for k, v in sorted(self.c.items())},
                "reply_codes": dict(self.codes.most_common()),
                "connection_errors": dict(self.conn_errors.most_common()),
                "forgiven": dict(self.forgiven.most_common()),
                "unanswered": sum(self.unanswered.values()),
                "unanswered_by_shape": dict(self.unanswered.most_common()),
                "unanswered_how": dict(self.unanswered_how),
                "unanswered_incidents": self.incidents,
                "session_ends": dict(self.ends.most_common()),
                "messages_by_family": dict(self.sent_by_family.most_common()),
                "reply_codes_by_family": {f: dict(c.most_common()) for f, c in sorted(self.codes_by_family.items())},
                "reply_latency_ms": _percentiles_ms(lat)}


def _percentiles_ms(sorted_s: list[float]) -> dict:
    if not sorted_s:
        return {"n": 0, "p50": None, "p99": None, "max": None}

    def q(p):
        return round(1000 * sorted_s[min(len(sorted_s) - 1, int(p / 100 * len(sorted_s)))], 3)

    return {"n": len(sorted_s), "p50": q(50), "p99": q(99), "max": round(1000 * sorted_s[-1], 3)}


# ---------------------------------------------------------------------------------------------
# One connection (a session of a plan), non-blocking


class Session:
    def __init__(self, engine: Engine, plan: Plan, tally: Tally, *, slow_s: float | None = None):
        self.e = engine
        self.plan = plan
        self.t = tally
        self.slow_s = slow_s
        self.sock: socket.socket | None = None
        self.state = "connecting"
        self.out = bytearray()
        self.written = 0
        self.model = StreamModel(engine.limit, engine.verdicts)
        self.pending: deque[Entry] = deque()  # owed, not yet written whole
        self.msg_ends: deque[tuple[int, str]] = deque()
        self.by_id: dict[int, deque[Entry]] = {}
        self.anon: deque[Entry] = deque()
        self.order: deque[Entry] = deque()  # written, in order (for the timeout)
        self.outstanding = 0
        self.conn_error: str | None = None
        self.sending_done = False
        self.shut = False
        self.events = 0  # registered selector events (0: not registered)
        self.connect_started = time.monotonic()
        self.wake_at = 0.0
        self.last_progress = time.monotonic()
        self.done_sending_at = math.inf
        self.rdec = FrameDecoder(1 << 26)
        self.got_reply = False
        self.answered_here = 0
        self.first_answers: list[str] = []  # "tag: code" of the first few answers
        self.last_code: str | None = None
        self.last_reply_at = 0.0
        self.popped = 0  # answered entries dropped from the front of ``order``
        plan.sessions += 1

    # -- setup ----------------------------------------------------------------------------------

    def connect(self) -> None:
        now = time.monotonic()
        s, err = (self.plan.connector or self.e.connector).open()
        if s is not None:
            self.sock = s
            self.state = "open"
            self.last_progress = now
            self.t.c["sockets_opened"] += 1
            self._pump()
            return
        if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINPROGRESS) and \
                now - self.connect_started < CONNECT_RETRY_S:
            self.t.c["connect_retries"] += 1
            self.wake_at = now + 0.01
            return
        self.t.c["connect_failed"] += 1
        self.t.ends[f"connect_failed:{errno.errorcode.get(err, err)}"] += 1
        if err in (errno.ECONNREFUSED, errno.ENOENT):
            self.e.suspect = True
        self.finish("connect_failed")

    def _interest(self) -> None:
        if self.state != "open":
            return
        want = 0
        if self.plan.read or self.plan.close == "eof":
            want |= selectors.EVENT_READ
        if self.out and self.slow_s is None:
            want |= selectors.EVENT_WRITE
        if want == self.events:
            return
        if not want:
            self.e.sel.unregister(self.sock)
        elif not self.events:
            self.e.sel.register(self.sock, want, self)
        else:
            self.e.sel.modify(self.sock, want, self)
        self.events = want

    def _pump(self) -> None:
        """Take the next message when the pacing allows, send what can go, and close when
        everything is done."""
        if self.state != "open":
            return
        if self.slow_s is None:
            if not self.out:
                self._refill()
            if self.out:
                self.on_write()
                if self.state != "open":
                    return
        elif not self.out and not self.sending_done:
            self._refill()
        self._interest()
        self._maybe_done()

    # -- sending ------------------------------------------------------------------------------

    def _refill(self) -> None:
        if self.sending_done or self.out or self.state != "open":
            return
        plan = self.plan
        if plan.pacing == "lockstep" and (self.outstanding or self.pending):
            return
        if plan.in_flight is not None and self.outstanding + len(self.pending) >= plan.in_flight:
            return
        got = plan.take(self.model)
        if got is None:
            self._sending_finished()
            return
        tag, data, entries = got
        self.out += data
        self.pending.extend(entries)
        self.msg_ends.append((self.model.offset, tag))
        self.t.c["messages_taken"] += 1

    def on_write(self) -> None:
        if self.state != "open" or not self.out:
            return
        chunk = 1 if self.slow_s is not None else 65536
        try:
            n = self.sock.send(self.out[:chunk], socket.MSG_NOSIGNAL)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._peer_closed("send_failed")
            return
        del self.out[:n]
        self.written += n
        now = time.monotonic()
        self.last_progress = now
        self.t.c["bytes_sent"] += n
        while self.msg_ends and self.msg_ends[0][0] <= self.written:
            _end, tag = self.msg_ends.popleft()
            self.t.c["messages_sent"] += 1
            self.t.sent_by_family[tag.split("/")[0]] += 1
        while self.pending and self.pending[0].end <= self.written:
            e = self.pending.popleft()
            e.sent_at = now
            self.order.append(e)
            self.outstanding += 1
            self.t.c["requests_sent"] += 1
            if e.rid is None:
                self.anon.append(e)
            else:
                self.by_id.setdefault(e.rid, deque()).append(e)
        if not self.out and self.slow_s is None:
            self._refill()
        self._interest()
        self._maybe_done()

    def _sending_finished(self) -> None:
        self.sending_done = True
        self.done_sending_at = time.monotonic()
        if self.plan.close == "shutdown" and self.state == "open" and not self.shut:
            try:
                self.sock.shutdown(socket.SHUT_WR)
            except OSError:
                pass
            self.shut = True

    # -- receiving ----------------------------------------------------------------------------

    def on_read(self) -> None:
        if self.state != "open":
            return
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._peer_closed("reset")
            return
        if not data:
            self._peer_closed("eof")
            return
        self._take(data)
        self._pump()

    def _take(self, data: bytes) -> None:
        self.last_progress = time.monotonic()
        self.t.c["bytes_received"] += len(data)
        try:
            messages = self.rdec.feed(data)
        except ProtocolError as err:
            self.t.c["bad_replies"] += 1
            self.t.findings.append(f"undecodable reply from the daemon: {err}")
            self.finish("bad_reply")
            return
        for m in messages:
            self._reply(m)

    def _reply(self, m: dict) -> None:
        if "id" not in m:
            self.t.c["pushes"] += 1
            return
        rid = m.get("id")
        error = m.get("error") if isinstance(m.get("error"), dict) else {}
        code = "ok" if m.get("ok") is True else str(error.get("code", "?"))
        self.t.codes[code] += 1
        self.t.c["replies"] += 1
        self.last_code, self.last_reply_at = code, time.monotonic()
        if rid is None:
            if code == "bad_request" and self.anon:
                self._answered(self.anon.popleft(), m, error)
                return
            self._connection_error(code)
            return
        queue = self.by_id.get(rid) if type(rid) is int else None
        if queue:
            e = queue.popleft()
            if not queue:
                del self.by_id[rid]
            self._answered(e, m, error)
            if code == "too_many_clients":  # refused over the limits, then closed
                self.t.c["too_many_clients_with_an_id"] += 1
                self._connection_error(code)
            return
        self.t.c["unexpected_replies"] += 1
        if len(self.t.findings) < 50:
            self.t.findings.append(f"a reply with id {str(rid)[:40]} ({code}) matches no request "
                                   f"owed on its connection ({self.plan.kind})")

    def _connection_error(self, code: str) -> None:
        if self.conn_error is None:
            self.conn_error = code
            self.t.conn_errors[code] += 1

    def _answered(self, e: Entry, m: dict, error: dict) -> None:
        if e.done:
            return
        self.got_reply = True
        self.answered_here += 1
        e.done = True
        self.outstanding -= 1
        self.t.c["answered"] += 1
        family = e.tag.split("/")[0]
        code = "ok" if m.get("ok") is True else str(error.get("code", "?"))
        self.t.codes_by_family.setdefault(family, Counter())[code] += 1
        if len(self.first_answers) < 3:
            self.first_answers.append(f"{e.tag}: {code}")
        self.t.latencies.append(time.monotonic() - e.sent_at)
        if "csv_" in e.tag:
            text = str(error.get("message", "")) + json.dumps(m.get("result"), default=str)
            if self.e.canary_text in text or (e.tag.endswith("csv_shadow") and "root:" in text):
                self.t.disclosures += 1
                self.t.findings.append(f"{e.tag}: the reply carries the content of the file the "
                                       "scenario named")

    # -- ending -------------------------------------------------------------------------------

    def _maybe_done(self) -> None:
        if self.state != "open" or not self.sending_done or self.out:
            return
        close = self.plan.close
        if close in ("eof", "hold") or self.shut:
            return  # until the daemon closes (or the phase ends)
        if not self.plan.read:
            self.finish("done")
        elif not self.outstanding and not self.pending:
            self.finish("done")

    def _peer_closed(self, how: str) -> None:
        if self.state != "open":
            return
        try:  # whatever it sent before it closed (an id-None error, the last replies)
            while True:
                data = self.sock.recv(65536)
                if not data:
                    break
                self._take(data)
                if self.state != "open":
                    return
        except OSError:
            pass
        self.finish("closed_by_server" if how != "eof" or not (self.shut or self.plan.close == "eof")
                    else "eof")

    def tick(self, now: float) -> None:
        if self.state == "connecting":
            if now >= self.wake_at:
                self.connect()
            return
        if self.state != "open":
            return
        if self.slow_s is not None:
            self._pump()
            if self.state == "open" and self.out and now >= self.wake_at:
                self.on_write()
                self.wake_at = now + self.slow_s * self.plan.shapes.r.uniform(0.8, 1.2)
        elif not self.out and not self.sending_done:
            self._pump()
        if self.state != "open":
            return
        while self.order and self.order[0].done:
            self.order.popleft()
            self.popped += 1
        if self.order and now - self.order[0].sent_at > REPLY_TIMEOUT_S:
            self.finish("timeout")
        elif self.out and self.slow_s is None and now - self.last_progress > REPLY_TIMEOUT_S:
            self.t.c["stalled_sends"] += 1
            self.finish("stalled")
        elif self.sending_done and (self.shut or self.plan.close == "eof") and \
                now - max(self.done_sending_at, self.last_progress) > REPLY_TIMEOUT_S:
            self.t.c["no_close_after_send"] += 1
            self.finish("timeout")

    def finish(self, reason: str) -> None:
        if self.state == "done":
            return
        was_open = self.state == "open"
        self.state = "done"
        if self.sock is not None:
            if was_open and self.events:
                try:
                    self.e.sel.unregister(self.sock)
                except (KeyError, ValueError):
                    pass
            self.sock.close()
        left = [e for e in self.order if not e.done]
        if left:
            if self.conn_error is not None:
                self.t.forgiven[self.conn_error] += len(left)
            elif not self.plan.read:
                self.t.c["not_read"] += len(left)
            elif reason == "phase_end":
                self.t.c["abandoned_at_phase_end"] += len(left)
            else:
                for e in left:
                    self.t.unanswered[e.tag] += 1
                self.t.unanswered_how[reason] += len(left)
                if len(self.t.incidents) < 40:
                    now = time.monotonic()
                    self.t.incidents.append({
                        "how": reason, "kind": self.plan.kind, "pacing": self.plan.pacing,
                        "close": self.plan.close, "shut_down_sending": self.shut,
                        "owed": [e.tag for e in left][:8], "owed_count": len(left),
                        "waited_ms": round(1000 * (now - left[0].sent_at), 1),
                        "answered_on_connection": self.answered_here,
                        "first_answers": self.first_answers,
                        "last_reply_code": self.last_code,
                        "ms_since_last_reply": (round(1000 * (now - self.last_reply_at), 1)
                                                if self.last_reply_at else None),
                        "requests_written": len(self.order) + self.popped})
        lost = len(self.msg_ends)
        if lost:
            self.t.c["messages_lost_in_closed_connections"] += lost
        if self.conn_error == "too_many_clients":
            self.t.c["refused_too_many_clients"] += 1
        self.t.ends[reason if self.conn_error is None else f"{reason}:{self.conn_error}"] += 1
        self.e.ended(self, reason)


# ---------------------------------------------------------------------------------------------
# The loop that drives every session


class Engine:
    def __init__(self, path: str, limit: int, verdicts: Verdicts, daemon: Daemon, canary_text: str):
        self.path = path
        self.limit = limit
        self.verdicts = verdicts
        self.daemon = daemon
        self.canary_text = canary_text
        self.sel = selectors.DefaultSelector()
        self.sessions: set[Session] = set()
        self.connector = Connector(path)
        self.hold = False  # held clients reconnect while this is set
        self.suspect = False  # a connect was refused: probe the daemon's socket
        self.on_end = None  # callback(session, reason)
        self._last_tick = 0.0
        self._last_alive = 0.0

    def start(self, plan: Plan, tally: Tally, *, slow_s=None, delay_s: float = 0.0) -> Session:
        s = Session(self, plan, tally, slow_s=slow_s)
        self.sessions.add(s)
        s.wake_at = time.monotonic() + delay_s
        if delay_s <= 0:
            s.connect()
        return s

    def ended(self, session: Session, reason: str) -> None:
        self.sessions.discard(session)
        plan = session.plan
        if plan.reconnect:
            if self.hold and reason != "daemon_dead" and self.daemon.death is None:
                session.t.c["reconnects"] += 1
                if session.conn_error:
                    session.t.c[f"reconnects_after_{session.conn_error}"] += 1
                plan.stopped = False
                delay = HELD_REFUSED_BACKOFF_S if session.conn_error == "too_many_clients" else 0.1
                self.start(plan, session.t, slow_s=session.slow_s, delay_s=delay)
            return
        if self.on_end is not None:
            self.on_end(session, reason)

    def run(self, until, max_s: float | None = None) -> bool:
        """Serve every session until ``until()`` (True) or the daemon died (False)."""
        t_end = math.inf if max_s is None else time.monotonic() + max_s
        while True:
            now = time.monotonic()
            if now - self._last_alive > 0.5 or self.suspect:
                self._last_alive = now
                probe, self.suspect = self.suspect, False
                if not self.daemon.check_alive(probe):
                    for s in list(self.sessions):
                        s.finish("daemon_dead")
                    return False
            if now - self._last_tick > 0.02:
                self._last_tick = now
                for s in list(self.sessions):
                    s.tick(now)
            if until() or now > t_end:
                return True
            if not self.sel.get_map():
                time.sleep(0.01)
                continue
            for key, mask in self.sel.select(0.02):
                s = key.data
                if mask & selectors.EVENT_READ:
                    s.on_read()
                if mask & selectors.EVENT_WRITE and s.state == "open":
                    s.on_write()

    def close_all(self, reason: str = "phase_end") -> None:
        for s in list(self.sessions):
            s.finish(reason)


# ---------------------------------------------------------------------------------------------
# Connecting as someone else


class Connector:
    """Opens non-blocking connections to the daemon's socket: as this process's user, or (with
    ``user``, when run as root) through a forked helper that dropped to that user and the
    socket's group, and hands each connected socket back over a socket pair. The daemon takes
    a peer's credentials at connect, so its per-user limits see that user."""

    def __init__(self, path: str, user: str | None = None):
        self.path = path
        self.user = user
        self.uid = os.getuid()
        self._ctl: socket.socket | None = None
        self._pid: int | None = None
        if user is None:
            return
        import pwd

        pw = pwd.getpwuid(int(user)) if user.isdigit() else pwd.getpwnam(user)
        gid = os.stat(path).st_gid
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        pid = os.fork()
        if pid == 0:  # the helper: nothing of the parent's but the socket pair
            code = 1
            try:
                ours.close()
                keep = theirs.fileno()
                os.closerange(3, keep)
                os.closerange(keep + 1, 65536)
                # in the socket's directory while still root, and by its name from there: the
                # directories above it (a 0700 temporary directory) are not crossed as the user
                os.chdir(os.path.dirname(os.path.abspath(path)))
                os.setgroups([])
                os.setgid(gid)
                os.setuid(pw.pw_uid)
                code = _connector_child(theirs, os.path.basename(path))
            finally:
                os._exit(code)
        theirs.close()
        self._ctl, self._pid, self.uid = ours, pid, pw.pw_uid
        self._ctl.settimeout(5.0)

    def open(self) -> tuple[socket.socket | None, int]:
        """A connected non-blocking socket, or None and the connect's errno."""
        if self._ctl is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            err = s.connect_ex(self.path)
            if err:
                s.close()
                return None, err
            return s, 0
        try:
            self._ctl.sendall(b"c")
            msg, fds, _flags, _addr = socket.recv_fds(self._ctl, 4, 1)
        except OSError:
            return None, errno.EPIPE
        if fds:
            s = socket.socket(fileno=fds[0])
            s.setblocking(False)
            return s, 0
        return None, struct.unpack("=i", msg)[0] if len(msg) == 4 else errno.EPIPE

    def close(self) -> None:
        if self._ctl is not None:
            self._ctl.close()
            self._ctl = None
            try:
                os.waitpid(self._pid, 0)
            except ChildProcessError:
                pass


def _connector_child(ctl: socket.socket, path: str) -> int:
    while ctl.recv(1):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        err = s.connect_ex(path)
        if err == 0:
            socket.send_fds(ctl, [struct.pack("=i", 0)], [s.fileno()])
        else:
            ctl.sendall(struct.pack("=i", err))
        s.close()
    return 0


def held_user_default() -> str | None:
    """``nobody`` when run as root (so that the held clients are an unprivileged user's, and
    a per-user connection limit counts them apart from the fuzzing connections), else None."""
    if os.geteuid() != 0:
        return None
    import pwd

    try:
        pwd.getpwnam("nobody")
    except KeyError:
        return None
    return "nobody"


# ---------------------------------------------------------------------------------------------
# The daemon


def _process_state(pid: int) -> str | None:
    """The state letter of /proc/PID/stat (Z: a zombie), None when there is no such process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def peer_pid(path: str) -> int | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(2.0)
    try:
        s.connect(path)
        pid, _uid, _gid = struct.unpack("=iII", s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                             _SO_PEERCRED_LEN))
        return pid if pid > 0 else None
    except OSError:
        return None
    finally:
        s.close()


class Daemon:
    """The daemon under test: started here (``proc``) or found by its socket."""

    def __init__(self, path: str, proc: subprocess.Popen | None = None, log_path: Path | None = None):
        self.path = path
        self.proc = proc
        self.log_path = log_path
        self.pid = proc.pid if proc is not None else None
        self.death: dict | None = None
        self.phase = "startup"

    def find_pid(self) -> None:
        if self.pid is None:
            self.pid = peer_pid(self.path)

    def check_alive(self, probe: bool = False) -> bool:
        """Whether the daemon still runs and serves its socket; ``probe`` also connects once
        (after a connect was refused: a socket file nobody listens on is a dead daemon's)."""
        if self.death is not None:
            return False
        how = None
        if self.proc is not None and self.proc.poll() is not None:
            rc = self.proc.returncode
            how = f"process exited ({'signal ' + signal.Signals(-rc).name if rc < 0 else 'status ' + str(rc)})"
        elif self.proc is None and self.pid is not None and _process_state(self.pid) in (None, "Z", "X"):
            how = f"process {self.pid} is gone"
        else:
            try:
                if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                    how = "the socket path is no longer a socket"
            except FileNotFoundError:
                how = "the socket is gone"
        if how is None and probe:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(1.0)
            try:
                s.connect(self.path)
            except (ConnectionRefusedError, FileNotFoundError):
                how = "nothing listens on the socket"
            except OSError:
                pass  # a full backlog, a timeout: not a death
            finally:
                s.close()
        if how is None:
            return True
        self.death = {"phase": self.phase, "how": how, "at": time.strftime("%H:%M:%S"),
                      "log_tail": self.log_tail(20)}
        print(f"fuzz_socket: the daemon died in the {self.phase} phase: {how}", file=sys.stderr)
        return False

    def rss_kb(self) -> int | None:
        if self.pid is None:
            return None
        try:
            with open(f"/proc/{self.pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1])
        except OSError:
            return None
        return None

    def log_tail(self, n: int) -> list[str]:
        if self.log_path is None:
            return []
        try:
            with open(self.log_path, "rb") as f:
                f.seek(0, 2)
                f.seek(max(0, f.tell() - 64 * 1024))
                lines = f.read().decode("utf-8", "replace").splitlines()
        except OSError:
            return []
        return [ln[:400] for ln in lines[-n:]]

    def log_summary(self) -> dict | None:
        """The daemon's log events at warning level and above, by event name."""
        if self.log_path is None:
            return None
        levels: dict[str, Counter] = {"error": Counter(), "warning": Counter(), "critical": Counter()}
        first: dict[str, str] = {}
        other = 0
        try:
            with open(self.log_path, encoding="utf-8", errors="replace") as f:
                for line in f:
                    try:
                        ev = json.loads(line)
                    except ValueError:
                        other += 1
                        continue
                    level = str(ev.get("level", ""))
                    if level in levels:
                        name = str(ev.get("event", "?"))
                        levels[level][name] += 1
                        first.setdefault(name, line.strip()[:300])
        except OSError:
            return None
        return {**{k: dict(v) for k, v in levels.items()}, "non_json_lines": other, "first": first}

    def stop(self) -> int | None:
        """Stop a daemon started here: estop (nothing moves on the way out), SIGTERM, kill."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                call(self.path, "estop", timeout_s=5.0)
            except Exception:
                pass
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


def start_daemon(args, tmp: Path) -> Daemon:
    path = str(tmp / "stewartd.sock")
    log_path = tmp / "stewartd.log"
    log = open(log_path, "wb")  # a file, not a pipe: a pipe nobody reads would stall the daemon
    proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(args.config),
                             "--socket", path, "--clock", args.clock],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return Daemon(path, proc, log_path)


class SetupError(RuntimeError):
    pass


def wait_state(d: Daemon, pred, timeout_s: float, what: str) -> dict:
    t_end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < t_end:
        if d.proc is not None and d.proc.poll() is not None:
            raise SetupError(f"the daemon exited (status {d.proc.returncode}) before {what}:\n"
                             + "\n".join(d.log_tail(15)))
        try:
            st = call(d.path, "status", timeout_s=2.0)
            last = st.get("state")
            if pred(st):
                return st
        except (DaemonNotRunning, DaemonTimeout, DaemonDisconnected, DaemonRefused, OSError):
            pass
        time.sleep(0.1)
    raise SetupError(f"no {what} within {timeout_s:.0f} s (last state {last})")


def bring_up(d: Daemon, engage_timeout_s: float = 180.0) -> dict:
    st = wait_state(d, lambda s: s.get("state") in ("STANDBY", "ENGAGED"), 180.0, "STANDBY")
    if not (st["state"] == "ENGAGED" and not st.get("busy")):
        if st["state"] != "STANDBY":
            raise SetupError(f"the daemon is {st['state']}, not STANDBY")
        try:
            call(d.path, "engage", timeout_s=60.0)
        except DaemonRefused as err:
            raise SetupError(f"engage refused: {err}") from None
        st = wait_state(d, lambda s: s.get("state") == "ENGAGED" and not s.get("busy"),
                        engage_timeout_s, "ENGAGED and at rest")
    return st


# ---------------------------------------------------------------------------------------------
# The statistics link and the observer


class Monitor:
    """One connection kept open for the loop statistics (so that they can be read while the
    socket is saturated); reconnects when it is lost."""

    def __init__(self, path: str):
        self.path = path
        self.lock = threading.Lock()
        self.conn: Connection | None = None
        self.failures: Counter = Counter()

    def request(self, cmd: str, args=None, timeout_s: float = 5.0) -> dict | None:
        with self.lock:
            for _attempt in range(2):
                try:
                    if self.conn is None:
                        self.conn = Connection(self.path, timeout_s)
                    return self.conn.request(cmd, args, timeout_s)
                except DaemonRefused as err:
                    self.failures[err.code] += 1
                    self._drop()
                except (DaemonDisconnected, DaemonTimeout, DaemonNotRunning, OSError) as err:
                    self.failures[type(err).__name__] += 1
                    self._drop()
            return None

    def _drop(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def close(self) -> None:
        with self.lock:
            self._drop()


class Observer(threading.Thread):
    """``status`` on a fresh connection every second; keeps the monitor's connection busy and
    samples the daemon's RSS on the way."""

    def __init__(self, d: Daemon, monitor: Monitor):
        super().__init__(name="observer", daemon=True)
        self.d = d
        self.monitor = monitor
        self.stop_event = threading.Event()
        self.latencies: list[float] = []
        self.failures: Counter = Counter()
        self.polls = 0
        self.rss_max = 0
        self.timeline: list[dict] = []

    def run(self) -> None:
        t0 = time.monotonic()
        next_t = t0
        while not self.stop_event.is_set():
            next_t += OBSERVER_PERIOD_S
            self.polls += 1
            start = time.perf_counter()
            try:
                call(self.d.path, "status", timeout_s=OBSERVER_TIMEOUT_S)
                self.latencies.append(time.perf_counter() - start)
            except DaemonRefused as err:
                self.failures[err.code] += 1
            except DaemonTimeout:
                self.failures["timeout"] += 1
            except DaemonNotRunning:
                self.failures["not_running"] += 1
            except DaemonDisconnected:
                self.failures["disconnected"] += 1
            except Exception as exc:  # noqa: BLE001 - whatever it is, it is a failure
                self.failures[type(exc).__name__] += 1
            st = self.monitor.request("stats")
            if st is not None:
                self.timeline.append({"t_s": round(time.monotonic() - t0, 2), "cycles": st.get("cycles"),
                                      "missed_deadlines": st.get("missed_deadlines")})
            rss = self.d.rss_kb()
            if rss:
                self.rss_max = max(self.rss_max, rss)
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))

    def result(self) -> dict:
        lat = sorted(self.latencies)
        return {"polls": self.polls, "answered": len(lat), "failures": sum(self.failures.values()),
                "failure_kinds": dict(self.failures), "latency_ms": _percentiles_ms(lat),
                "slowest_ms": round(1000 * lat[-1], 3) if lat else None}


def stop_under_saturation(path: str) -> dict:
    """One ``stop`` on a fresh connection, its frame sent with the connect: answered (a reply
    carrying its id, ok or refused), and how long from the connect to the reply."""
    start = time.perf_counter()
    t_end = start + STOP_TIMEOUT_S
    out = {"answered": False, "ok": None, "latency_ms": None, "code": None, "state": None}
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(STOP_TIMEOUT_S)
    try:
        s.connect(path)
        s.sendall(encode_frame({"id": 1, "cmd": "stop"}))
        dec = FrameDecoder(1 << 24)
        while not out["answered"] and out["code"] is None:
            s.settimeout(max(0.001, t_end - time.perf_counter()))
            data = s.recv(65536)
            if not data:
                out["code"] = "closed without a reply"
                break
            for m in dec.feed(data):
                err = m.get("error") if isinstance(m.get("error"), dict) else {}
                if m.get("id") == 1:
                    out.update(answered=True, ok=m.get("ok") is True,
                               latency_ms=round(1000 * (time.perf_counter() - start), 3))
                    if m.get("ok") is True and isinstance(m.get("result"), dict):
                        out["state"] = m["result"].get("state")
                    else:
                        out.update(code=str(err.get("code")), message=str(err.get("message", ""))[:200])
                    break
                if "id" in m and m.get("id") is None:
                    out["code"] = str(err.get("code"))
                    out["message"] = str(err.get("message", ""))[:200]
                    break
    except TimeoutError:
        out["code"] = "timeout"
    except (OSError, ProtocolError) as err:
        out["code"] = f"{type(err).__name__}: {err}"[:120]
    finally:
        s.close()
    if not out["answered"]:
        out["waited_ms"] = round(1000 * (time.perf_counter() - start), 3)
    return out


# ---------------------------------------------------------------------------------------------
# The run


def split_messages(rng: random.Random, n: int, m: int) -> list[int]:
    """``n`` messages over ``m`` connections: random cut points, every connection at least one
    (when n >= m)."""
    if m <= 0:
        return []
    if n <= m:
        return [1] * n + [0] * (m - n)
    cuts = sorted(rng.sample(range(1, n), m - 1))
    bounds = [0, *cuts, n]
    return [b - a for a, b in zip(bounds, bounds[1:])]


def window(a: dict | None, b: dict | None, seconds: float | None) -> dict:
    if not a or not b:
        return {"cycles": None, "missed_deadlines": None, "missed_per_cycle": None, "seconds": seconds}
    cycles = b["cycles"] - a["cycles"]
    missed = b["missed_deadlines"] - a["missed_deadlines"]
    out = {"cycles": cycles, "missed_deadlines": missed,
           "missed_per_cycle": (missed / cycles) if cycles > 0 else None,
           "seconds": None if seconds is None else round(seconds, 3),
           "longest_overrun_streak_at_end": b.get("longest_overrun_streak")}
    if cycles < 0 or missed < 0:
        out["note"] = "the statistics were reset in the window"
    return out


class Run:
    def __init__(self, args):
        self.args = args
        self.rng = random.Random(args.seed)
        self.report: dict = {"tool": "tools/fuzz_socket.py", "seed": args.seed, "clock": args.clock,
                             "config": str(args.config), "options": {
                                 k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
        self.phases: dict[str, float] = {}
        self.rss: dict[str, int | None] = {}

    def phase(self, name: str) -> None:
        self.d.phase = name
        self.phases[name] = time.monotonic()
        print(f"fuzz_socket: {name}", file=sys.stderr, flush=True)

    def execute(self) -> int:
        args = self.args
        t_wall = time.monotonic()
        self.tmp = Path(tempfile.mkdtemp(prefix="fuzz_socket.", dir=args.workdir))
        # a file of ours for a `run` to name: the reply must never carry its text
        self.canary_text = f"FUZZ-CANARY-{self.rng.getrandbits(64):016x}"
        self.canary = self.tmp / "canary.csv"
        self.canary.write_text(f"{self.canary_text},surge_m\n0,{self.canary_text}\n")
        self.canary.chmod(0o644)
        self.tmp.chmod(0o755)
        if args.daemon_socket:
            self.d = Daemon(str(args.daemon_socket))
        else:
            self.d = start_daemon(args, self.tmp)
        self.report["socket"] = self.d.path
        try:
            try:
                self.phase("startup")
                st0 = bring_up(self.d)
                self.d.find_pid()
            except SetupError as err:
                print(f"fuzz_socket: cannot run: {err}", file=sys.stderr)
                self.report["setup_error"] = str(err)
                self.report["exit_status"] = 2
                self._write_json()
                return 2
            self.report["daemon_pid"] = self.d.pid
            self.history0 = [(f.get("code"), f.get("time_s")) for f in st0.get("fault_history", [])]
            self._phases()
        finally:
            self.report["daemon_exit_status"] = self.d.stop()
            if self.d.proc is not None:
                self.report["daemon_log"] = self.d.log_summary()
            if not args.keep_temp:
                shutil.rmtree(self.tmp, ignore_errors=True)
            else:
                self.report["temp_dir"] = str(self.tmp)
        self.report["wall_s"] = round(time.monotonic() - t_wall, 2)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self.report["tool_cpu_s"] = round(ru.ru_utime + ru.ru_stime, 2)
        self.report["phase_s"] = self._phase_durations()
        status = self._verdict()
        print(format_table(self.report), file=sys.stderr if args.json == "-" else sys.stdout)
        self._write_json()
        return status

    def _phase_durations(self) -> dict:
        names = [n for n in self.phases if n != "_end"]
        out = {}
        for a, b in zip(names, names[1:] + ["_end"]):
            t1 = self.phases.get(b, self.phases.get("_end", time.monotonic()))
            out[a] = round(t1 - self.phases[a], 2)
        return out

    def _write_json(self) -> None:
        if not self.args.json:
            return
        text = json.dumps(_finite(self.report), indent=2, default=str)
        if self.args.json == "-":
            print(text)
        else:
            Path(self.args.json).write_text(text + "\n")

    # -- the phases -----------------------------------------------------------------------------

    def _phases(self) -> None:
        args, d, rep = self.args, self.d, self.report
        limit = args.frame_limit or default_frame_limit()
        rep["frame_limit"] = limit
        self.rss["start"] = d.rss_kb()
        monitor = Monitor(d.path)
        self.monitor = monitor
        verdicts = Verdicts(str(self.canary))
        engine = Engine(d.path, limit, verdicts, d, self.canary_text)
        stats = {}
        try:
            # -- idle baseline
            self.phase("idle")
            stats["idle_start"] = monitor.request("stats")
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.idle_s and d.check_alive():
                time.sleep(min(0.25, args.idle_s))
            stats["idle_end"] = monitor.request("stats")
            idle_s = time.monotonic() - t0
            self.rss["after_idle"] = d.rss_kb()
            if not d.check_alive(probe=stats["idle_end"] is None):
                return
            # -- fuzz phase
            self.phase("fuzz")
            fuzz = Tally()
            held = Tally()
            stats["fuzz_start"] = monitor.request("stats")
            t_fuzz = time.monotonic()
            # the held clients first (the helper that connects as another user is forked
            # before the observer's thread exists), then the observer
            held_connector = Connector(d.path, args.held_user) if args.held_user is not None else None
            self.held_connector = held_connector
            rep["held_uid"] = held_connector.uid if held_connector else os.getuid()
            engine.hold = True
            # interleaved, so that both kinds are among the first to get places
            kinds = [k for _, k in sorted([(i / args.idle_clients, "idle") for i in range(args.idle_clients)]
                                          + [(i / args.slow_clients, "slow") for i in range(args.slow_clients)])]
            for kind in kinds:
                shapes = Shapes(random.Random(self.rng.getrandbits(64)), limit, str(self.canary))
                if kind == "idle":  # sends nothing, closes at the end of the phase
                    plan = Plan("idle", shapes, 0, close="hold")
                else:
                    plan = Plan("slow", shapes, None, draw=shapes.valid, pacing="lockstep")
                plan.connector, plan.reconnect = held_connector, True
                engine.start(plan, held, slow_s=SLOW_BYTE_S if kind == "slow" else None)
            engine.run(lambda: False, max_s=0.5)  # the held clients take their places first
            observer = Observer(d, monitor)
            observer.start()
            sizes = split_messages(self.rng, args.messages, args.connections)
            plans = deque()
            all_plans = []
            for n in sizes:
                crng = random.Random(self.rng.getrandbits(64))
                shapes = Shapes(crng, limit, str(self.canary))
                read = crng.random() >= 0.12
                close = "wait" if not read else crng.choice(("wait", "wait", "wait", "shutdown"))
                pacing = "pipeline" if not read or crng.random() < 0.55 else "lockstep"
                plans.append(Plan("fuzz", shapes, n, pacing=pacing, close=close, read=read))
                all_plans.append(plans[-1])
            active = {"n": 0}

            def on_end(session: Session, reason: str) -> None:
                plan = session.plan
                if plan.kind != "fuzz":
                    return
                if not plan.exhausted and d.death is None:
                    refused = session.conn_error == "too_many_clients"
                    now = time.monotonic()
                    if refused and plan.refusals == 0:
                        plan.first_refusal = now
                    plan.refusals += refused
                    consumed = session.written > 0 or session.got_reply
                    if (refused and now - plan.first_refusal < REFUSED_RETRY_S) or (not refused and consumed):
                        fuzz.c["continuations" if not refused else "retries_after_refusal"] += 1
                        engine.start(plan, fuzz, delay_s=plan.shapes.r.uniform(0.05, 0.2) if refused else 0.0)
                        return
                    fuzz.c["messages_never_sent"] += plan.count - plan.taken
                active["n"] -= 1

            engine.on_end = on_end

            def fuzz_until() -> bool:
                while plans and active["n"] < args.concurrency:
                    active["n"] += 1
                    fuzz.c["connections"] += 1
                    engine.start(plans.popleft(), fuzz)
                return not plans and active["n"] == 0

            alive = engine.run(fuzz_until)
            engine.on_end = None
            stats["fuzz_end"] = monitor.request("stats")
            fuzz_s = time.monotonic() - t_fuzz
            alive = alive and d.check_alive(probe=stats["fuzz_end"] is None)
            self.rss["after_fuzz"] = d.rss_kb()
            observer.stop_event.set()
            observer.join(OBSERVER_TIMEOUT_S * 3)
            rep["observer"] = observer.result()
            rep["observer"]["rss_max_kb"] = observer.rss_max or None
            rep["stats_timeline"] = observer.timeline
            # -- stop while saturated: held clients still open, and floods of status
            stop_res = None
            flood = Tally()
            if alive:
                self.phase("stop_check")
                floods = []
                for _ in range(args.concurrency):
                    shapes = Shapes(random.Random(self.rng.getrandbits(64)), limit, str(self.canary))
                    plan = Plan("flood", shapes, None, draw=shapes.valid, in_flight=FLOOD_IN_FLIGHT)
                    floods.append(plan)
                    engine.start(plan, flood)
                engine.run(lambda: False, max_s=0.3)
                result: dict = {}
                th = threading.Thread(target=lambda: result.update(stop_under_saturation(d.path)),
                                      daemon=True)
                th.start()
                alive = engine.run(lambda: not th.is_alive(), max_s=STOP_TIMEOUT_S + 5)
                th.join(1.0)
                stop_res = result or {"answered": False, "code": "no result"}
                for plan in floods:
                    plan.stopped = True
                for s in list(engine.sessions):
                    if s.plan.kind == "flood" and not s.sending_done:
                        s._sending_finished()
                        s._maybe_done()
                alive = engine.run(lambda: not any(s.plan.kind == "flood" for s in engine.sessions),
                                   max_s=REPLY_TIMEOUT_S + 2) and alive
                # the held clients: stop sending, give the slow ones their last replies
                engine.hold = False
                for s in list(engine.sessions):
                    if s.plan.kind == "idle":
                        s.finish("phase_end")
                    elif s.plan.kind == "slow" and not s.sending_done:
                        s.plan.stopped = True
                        s.out.clear()
                        s.msg_ends.clear()
                        s.pending.clear()
                        s._sending_finished()
                        s._maybe_done()
                alive = engine.run(lambda: not engine.sessions, max_s=REPLY_TIMEOUT_S + 2) and alive
            engine.hold = False
            engine.close_all("phase_end")
            if held_connector is not None:
                held_connector.close()
            rep["stop_under_saturation"] = stop_res
            rep["fuzz"] = fuzz.as_dict()
            rep["fuzz"]["seconds"] = round(fuzz_s, 2)
            rep["fuzz"]["findings"] = fuzz.findings[:50]
            rep["fuzz"]["file_disclosures"] = fuzz.disclosures
            rep["fuzz"]["regenerated_draws"] = sum(p.regenerated for p in all_plans)
            rep["held"] = held.as_dict()
            rep["held"]["idle_clients"] = args.idle_clients
            rep["held"]["slow_clients"] = args.slow_clients
            rep["flood_during_stop"] = flood.as_dict()
            rep["local_parse_exceptions"] = {f"{exc} ({fam})": n for (exc, fam), n in
                                             verdicts.local_exceptions.most_common()}
            if not alive:
                return
            # -- bad frames
            self.phase("bad_frames")
            time.sleep(1.2)  # the connections being closed linger at most a second
            self.rss["before_bad_frames"] = d.rss_kb()
            bad = Tally()
            bplans = deque()
            for _ in range(args.bad_frame_connections):
                shapes = Shapes(random.Random(self.rng.getrandbits(64)), limit, str(self.canary))
                bplans.append(Plan("bad_frame", shapes, 1, draw=shapes.bad_frame, close="eof",
                                   terminal_last=1.0))
            bactive = {"n": 0}

            def bad_end(session: Session, reason: str) -> None:
                bactive["n"] -= 1
                if session.conn_error is None:
                    bad.c["no_refusal"] += 1

            engine.on_end = bad_end

            def bad_until() -> bool:
                while bplans and bactive["n"] < args.concurrency:
                    bactive["n"] += 1
                    bad.c["connections"] += 1
                    engine.start(bplans.popleft(), bad)
                return not bplans and bactive["n"] == 0

            alive = engine.run(bad_until)
            engine.on_end = None
            time.sleep(1.2)
            self.rss["after_bad_frames"] = d.rss_kb()
            rep["bad_frames"] = bad.as_dict()
            if not alive:
                return
            # -- the end
            if not d.check_alive(probe=True):
                return
            self.phase("final")
            stats["final"] = monitor.request("stats")
            try:
                st = call(d.path, "status", timeout_s=10.0)
                faults = call(d.path, "faults", timeout_s=10.0)
            except Exception as exc:  # noqa: BLE001
                rep["final_status_error"] = f"{type(exc).__name__}: {exc}"
                st, faults = None, None
            if st is not None:
                history = st.get("fault_history", [])
                new = [f for f in history if (f.get("code"), f.get("time_s")) not in set(self.history0)]
                rep["final"] = {"state": st.get("state"), "busy": st.get("busy"),
                                "latched": st.get("faults", []),
                                "new_fault_history": new,
                                "faults_latched": (faults or {}).get("latched")}
            self.rss["end"] = d.rss_kb()
        finally:
            engine.close_all("phase_end")
            monitor.close()
            self.phases["_end"] = time.monotonic()
            rep["stats"] = stats
            rep["deadlines"] = self._deadlines(stats, locals().get("idle_s"), locals().get("fuzz_s"))
            rep["rss_kb"] = self.rss
            rep["monitor_failures"] = dict(monitor.failures)
            rep["death"] = d.death
            rep["daemon_deaths"] = 0 if d.death is None else 1

    def _deadlines(self, stats: dict, idle_s, fuzz_s) -> dict:
        idle = window(stats.get("idle_start"), stats.get("idle_end"), idle_s)
        fuzz = window(stats.get("fuzz_start"), stats.get("fuzz_end"), fuzz_s)
        ri, rf = idle["missed_per_cycle"], fuzz["missed_per_cycle"]
        if ri is None or rf is None:
            ratio = None
        elif ri > 0:
            ratio = rf / ri
        else:
            ratio = 1.0 if rf == 0 else math.inf
        last = stats.get("final") or stats.get("fuzz_end") or {}
        return {"idle": idle, "fuzz": fuzz, "ratio_fuzz_to_idle": ratio,
                "longest_overrun_streak": last.get("longest_overrun_streak"),
                "clock": self.args.clock,
                "note": ("the lockstep clock has no deadlines: missed is 0 by construction"
                         if self.args.clock == "lockstep" else None)}

    def _verdict(self) -> int:
        rep = self.report
        final = rep.get("final") or {}
        latched = len({(f.get("code"), f.get("time_s")) for f in
                       (final.get("latched") or []) + (final.get("new_fault_history") or [])})
        rep["faults_latched"] = latched if rep.get("final") is not None else None
        stop = rep.get("stop_under_saturation") or {}
        unanswered = (rep.get("fuzz", {}).get("unanswered", 0) + rep.get("held", {}).get("unanswered", 0)
                      + rep.get("flood_during_stop", {}).get("unanswered", 0))
        rep["unanswered"] = unanswered
        checks = {"no_death": rep.get("daemon_deaths", 1) == 0,
                  "no_unanswered": unanswered == 0,
                  "no_fault_latched": rep.get("faults_latched") == 0,
                  "stop_answered": bool(stop.get("answered"))}
        rep["checks"] = checks
        rep["ok"] = all(checks.values())
        rep["exit_status"] = 0 if rep["ok"] else 1
        return rep["exit_status"]


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


# ---------------------------------------------------------------------------------------------
# The table


def _fmt(x, unit: str = "") -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "inf"
        return f"{x:.3g}{unit}"
    return f"{x}{unit}"


def _mb(kb) -> str:
    return "n/a" if kb is None else f"{kb / 1024:.1f}"


def format_table(rep: dict) -> str:
    fz = rep.get("fuzz", {})
    held = rep.get("held", {})
    obs = rep.get("observer", {})
    dl = rep.get("deadlines", {})
    rss = rep.get("rss_kb", {})
    stop = rep.get("stop_under_saturation") or {}
    bad = rep.get("bad_frames", {})
    final = rep.get("final") or {}
    rows = []

    def row(name, value):
        rows.append((name, value))

    clock = rep.get("clock") if not rep["options"].get("daemon_socket") else \
        f"{rep.get('clock')} (as given: not started here)"
    row("daemon", f"{rep.get('socket')} pid {rep.get('daemon_pid')}, {clock} clock, "
                  f"seed {rep.get('seed')}, frame limit {rep.get('frame_limit')}")
    row("messages sent", f"{fz.get('messages_sent', 0)} of {rep['options'].get('messages')} "
                         f"({fz.get('requests_sent', 0)} well-framed requests, "
                         f"{fz.get('bytes_sent', 0) / 1e6:.1f} MB); "
                         f"lost in closed connections {fz.get('messages_lost_in_closed_connections', 0)}, "
                         f"never sent {fz.get('messages_never_sent', 0)}")
    row("connections", f"{fz.get('connections', 0)} planned, {fz.get('sockets_opened', 0)} opened "
                       f"({fz.get('continuations', 0)} continuations, "
                       f"{fz.get('refused_too_many_clients', 0)} refused too_many_clients, "
                       f"{fz.get('connect_failed', 0)} connect failures)")
    death = rep.get("death")
    row("daemon deaths", f"{rep.get('daemon_deaths')}" + (f" ({death['how']}, {death['phase']} phase)" if death else ""))
    row("unanswered requests", f"{rep.get('unanswered')}" + (
        f" by shape {dict(list(fz.get('unanswered_by_shape', {}).items())[:6])} how {fz.get('unanswered_how')}"
        if fz.get("unanswered") else ""))
    row("forgiven (connection error)", f"{sum(fz.get('forgiven', {}).values())} {fz.get('forgiven', {})}")
    row("answered", f"{fz.get('answered', 0)}; latency ms p50/p99/max "
                    f"{_lat(fz.get('reply_latency_ms'))}")
    codes = fz.get("reply_codes", {})
    row("reply codes", ", ".join(f"{k} {v}" for k, v in codes.items()) or "none")
    row("connection errors", ", ".join(f"{k} {v}" for k, v in fz.get("connection_errors", {}).items()) or "none")
    row("held clients", f"{held.get('idle_clients', 0)} idle + {held.get('slow_clients', 0)} slow as uid "
                        f"{rep.get('held_uid')}: {held.get('sockets_opened', 0)} connections, "
                        f"{held.get('refused_too_many_clients', 0)} refused; ends {held.get('session_ends', {})}; "
                        f"slow requests answered {held.get('answered', 0)} of {held.get('requests_sent', 0)}")
    row("observer status", f"{obs.get('answered', 0)} of {obs.get('polls', 0)} answered, slowest "
                           f"{_fmt(obs.get('slowest_ms'), ' ms')}, failures {obs.get('failures', 0)} "
                           f"{obs.get('failure_kinds') or ''}".rstrip())
    row("RSS MB", f"start {_mb(rss.get('start'))}, after idle {_mb(rss.get('after_idle'))}, after fuzz "
                  f"{_mb(rss.get('after_fuzz'))}, bad frames {_mb(rss.get('before_bad_frames'))} -> "
                  f"{_mb(rss.get('after_bad_frames'))}, end {_mb(rss.get('end'))} "
                  f"(max seen {_mb(obs.get('rss_max_kb'))})")
    for name in ("idle", "fuzz"):
        w = dl.get(name, {})
        row(f"deadlines, {name}", f"{_fmt(w.get('missed_deadlines'))} missed in {_fmt(w.get('cycles'))} cycles "
                                  f"({_fmt(w.get('missed_per_cycle'))} per cycle) over {_fmt(w.get('seconds'), ' s')}")
    row("missed-rate ratio fuzz/idle", _fmt(dl.get("ratio_fuzz_to_idle")) + (
        f" ({dl['note']})" if dl.get("note") else ""))
    row("longest overrun streak", _fmt(dl.get("longest_overrun_streak")))
    row("faults latched", f"{_fmt(rep.get('faults_latched'))}; state {final.get('state')}; latched "
                          f"{[f.get('code') for f in final.get('latched') or []]}, new in history "
                          f"{[f.get('code') for f in final.get('new_fault_history') or []]}")
    if stop:
        row("stop under saturation", ("answered in " + _fmt(stop.get("latency_ms"), " ms")
                                      + ("" if stop.get("ok") else f" (refused: {stop.get('code')})"))
            if stop.get("answered") else f"NOT answered ({stop.get('code')}, waited {_fmt(stop.get('waited_ms'), ' ms')})")
    else:
        row("stop under saturation", "not tried")
    if bad:
        row("bad-frame phase", f"{bad.get('connections', 0)} connections: refusals "
                               f"{bad.get('connection_errors', {})}, without a refusal {bad.get('no_refusal', 0)}")
    lpe = rep.get("local_parse_exceptions") or {}
    if lpe:
        row("parse_request raised", ", ".join(f"{k} x{v}" for k, v in lpe.items()))
    if fz.get("file_disclosures"):
        row("file disclosures", str(fz["file_disclosures"]))
    if fz.get("unexpected_replies"):
        row("unexpected replies", str(fz["unexpected_replies"]))
    log = rep.get("daemon_log") or {}
    errs = {**log.get("critical", {}), **log.get("error", {})}
    if log:
        row("daemon log", f"errors {errs or 'none'}, warnings {log.get('warning') or 'none'}")
    row("wall time", f"{rep.get('wall_s')} s {rep.get('phase_s')}; this tool's CPU {rep.get('tool_cpu_s')} s")
    checks = rep.get("checks", {})
    row("verdict", ("PASS" if rep.get("ok") else "FAIL") + " " + ", ".join(
        f"{k} {'yes' if v else 'NO'}" for k, v in checks.items()))
    width = max(len(n) for n, _ in rows)
    return "\n".join(f"{n:<{width}}  {v}" for n, v in rows)


def _lat(d) -> str:
    if not d or not d.get("n"):
        return "n/a"
    return f"{d['p50']} / {d['p99']} / {d['max']}"


# ---------------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=Path("config/motion-bed.toml"),
                   help="rig file the daemon is started with (default config/motion-bed.toml)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="the daemon's clock (default realtime)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--messages", type=int, default=100_000, metavar="N",
                   help="messages of the fuzz phase (default 100000)")
    p.add_argument("--connections", type=int, default=2000, metavar="M",
                   help="connections the messages are spread over (default 2000)")
    p.add_argument("--concurrency", type=int, default=10, metavar="C",
                   help="fuzzing connections open at a time, also in the bad-frame phase and the "
                        "floods of the stop check (default 10)")
    p.add_argument("--idle-s", type=float, default=20.0, metavar="S",
                   help="length of the idle baseline window (default 20)")
    p.add_argument("--bad-frame-connections", type=int, default=10_000, metavar="K",
                   help="connections of the bad-frame phase, one bad frame each (default 10000)")
    p.add_argument("--idle-clients", type=int, default=16, metavar="I",
                   help="connections held open sending nothing during the fuzz phase (default 16)")
    p.add_argument("--slow-clients", type=int, default=50, metavar="S",
                   help="connections held open sending a valid request a byte every ~0.3 s "
                        "during the fuzz phase (default 50)")
    p.add_argument("--held-user", default=held_user_default(), metavar="USER",
                   help="user the idle and slow clients connect as ('self': this process's); "
                        "default nobody when run as root (with the socket's group, so that it "
                        "may open it), else this process's user")
    p.add_argument("--frame-limit", type=int, default=None, metavar="BYTES",
                   help="the daemon's frame limit, for the shapes at and beyond it and for "
                        "telling which frames are owed a reply (default: CommandServer's "
                        "max_frame_bytes default)")
    p.add_argument("--json", metavar="OUT", help="write the report as JSON to OUT ('-': stdout)")
    p.add_argument("--daemon-socket", metavar="PATH",
                   help="fuzz the daemon already listening at PATH instead of starting one")
    p.add_argument("--workdir", metavar="DIR",
                   help="where the temporary directory (socket, daemon log, canary file) is made "
                        "(default: the system's temporary directory)")
    p.add_argument("--keep-temp", action="store_true",
                   help="keep the temporary directory (the daemon's log, the socket)")
    args = p.parse_args(argv)
    for name in ("messages", "connections", "bad_frame_connections", "idle_clients", "slow_clients"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must not be negative")
    if args.concurrency < 1:
        p.error("--concurrency must be at least 1")
    if args.idle_s < 0:
        p.error("--idle-s must not be negative")
    if args.held_user in ("self", ""):
        args.held_user = None
    if args.held_user is not None:
        import pwd

        try:
            pwd.getpwuid(int(args.held_user)) if args.held_user.isdigit() else pwd.getpwnam(args.held_user)
        except (KeyError, ValueError):
            p.error(f"--held-user {args.held_user}: no such user")
        if os.geteuid() != 0:
            p.error("--held-user needs root (the helper drops to that user); use --held-user self")
    if not args.config.is_absolute():
        args.config = (Path.cwd() / args.config) if (Path.cwd() / args.config).exists() else REPO / args.config
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    return Run(args).execute()


if __name__ == "__main__":
    sys.exit(main())
