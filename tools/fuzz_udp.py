#!/usr/bin/env python3
"""Fuzz the daemon's UDP host interface: a seeded, reproducible flood against a live stewartd,
in either protocol (docs/host-protocol.md, docs/moog-mode.md).

Usage: .venv/bin/python tools/fuzz_udp.py [--protocol stewartd|moog] [--datagrams N] [--seed N]
           [--config FILE] [--no-key] [--idle-s S] [--refused-hz HZ] [--foreign-rate R]
           [--foreign-senders K] [--nobody-hz HZ] [--no-nobody] [--max-flood-s S]
           [--json OUT] [--workdir DIR] [--keep-temp]

Sequence
--------
1. A temp directory (removed at the end unless ``--keep-temp``) gets the rig file (a copy of
   ``--config`` with ``[host] enabled = true``, the protocol and a free port; for stewartd's
   protocol a host key it writes, chmod 640, or with ``--no-key`` ``require_key = false``) and
   the daemon's log. The daemon (SIL, realtime clock) is started, waited for in STANDBY and
   engaged with ``stewartctl engage`` (hosts may not engage: ``allow_engage`` is off), then
   waited for ENGAGED and at rest. The Moog owner selects DOF mode first (a mode word is taken
   at rest only).
2. The owner (its own process, 127.0.0.1, keyed) streams a 1 deg roll sine at 60 Hz for the
   whole run and counts the replies that accept its poses.
3. Idle window (``--idle-s``): only the owner. ``stats`` (cycles, missed deadlines) at its
   start and end.
4. Flood window, ``--datagrams`` in all, sent as fast as the classes' rates allow:
   - *refused*: at ``--refused-hz`` from the owner's own socket and from a second socket of the
     same (permitted) user, datagrams that must be refused or dropped: out-of-workspace poses,
     absurd lengths and cueing, NaN and infinities, bad tags or checksums, truncated,
     oversized, wrong versions, unknown kinds, reserved bits, duplicates, reordered,
     late and far-ahead timestamps, reset and engage (not a host's while engaged), and from
     the second socket in-workspace poses (``not_owner``); for Moog: over-envelope positions,
     wrong sizes, NaN, unknown and unsupported words, mode and inhibit words while engaged,
     ``not_owner`` positions. Each shape drawn by a generator seeded from ``--seed``.
   - *foreign*: ``--foreign-senders`` processes from 127.0.0.2-127.0.0.254 on random ports,
     ``--foreign-rate`` datagrams/s in all: random bytes and near-valid datagrams (valid ones
     too, tagged with the right key: estop, reset, engage, poses; Moog disable, engage, new
     positions); the kernel's allowlist filter must drop every one.
   - *nobody* (run as root; ``--no-nobody`` to skip): a process that setuid()s to 65534
     before creating its socket, on 127.0.0.1, at ``--nobody-hz``: unauthenticated commands
     (stewartd: version 1 and version 2 with a guessed key; Moog: the protocol's own) that
     must be dropped unanswered.
   The flood ends when the foreign senders have sent their share (or ``--max-flood-s``);
   ``stats`` at its start and end. Then the owner sends ``stop`` (Moog: ``park``, the
   protocol has no stop) with a new sequence number each try until it is accepted (or the
   state shows it).
5. ``status`` (state, faults, fault history, the endpoint's counters), the log's
   ``internal_error`` lines, RSS (VmRSS) at start and end; then the daemon is stopped (estop,
   SIGTERM, killed after 30 s) and the temp dir removed.

Figures (a table on stdout, ``--json OUT`` as JSON): datagrams by class and their achieved
rates, daemon deaths, internal errors, faults latched, missed deadlines idle and flooded as
fractions of cycles and their ratio, RSS, the owner's delivery (poses sent, accepted replies)
in both windows, whether the stop arrived, the endpoint's counters, the state at the end, the
largest translation the replies measured during the flood, and whether the nobody socket got
a reply or changed anything.

Traffic goes to 127.0.0.0/8 only. The shapes are reproducible from the seed; the timing (and
so the exact counts per class) is the machine's. Exit status 0 when the daemon lived, no
internal error, no fault, the stop arrived and nothing the nobody or foreign sockets sent
changed anything; 1 otherwise; 2 when the run could not start.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import random
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(REPO / "tools") not in sys.path:
    sys.path.insert(0, str(REPO / "tools"))

import fuzz_socket as fz  # noqa: E402

from stewartd.interfaces import host_protocol as hp  # noqa: E402
from stewartd.interfaces import moog  # noqa: E402
from stewartd.interfaces.client import call  # noqa: E402

OWNER_HZ = 60.0
ROLL_AMP = math.radians(1.0)
ROLL_HZ = 0.5
NOBODY_UID = 65534
STOP_TRIES = 10
# phases the owner process follows (a shared integer)
PRE, IDLE, FLOOD, CALM, STOP, QUIT = range(6)
#: Moog words never sent from a permitted socket during the flood (they act: move, park,
#: estop, reset, engage, inhibit, mode changes): a random word that is one is drawn again
MOOG_ACTING = frozenset(int(w) for w in moog.Word)


# ---------------------------------------------------------------------------------------------
# Datagram shapes


def frame(version: int, kind: int, seq: int, ts: int, body: bytes, key: bytes | None,
          reserved: int = 0) -> bytes:
    """A stewartd datagram built by hand (NaN and wrong fields allowed): version 1 with its
    CRC-32, version 2 with the tag of ``key``."""
    head = hp.HEADER.pack(hp.MAGIC, version & 0xFF, kind & 0xFF, reserved & 0xFFFF,
                          seq & 0xFFFFFFFF, ts & 0xFFFFFFFFFFFFFFFF) + body
    if key is None:
        return head + hp.CHECKSUM.pack(zlib.crc32(head))
    return head + hp.tag(key, head)


def _bad_floats(r: random.Random) -> tuple[float, ...]:
    vals = [0.0] * 6
    vals[r.randrange(6)] = r.choice((math.nan, math.inf, -math.inf))
    return tuple(vals)


class StewartdShapes:
    """Datagrams a permitted sender may send that must be refused (answered) or dropped
    (malformed, unanswered), drawn from ``r``; ``key`` the host key (None: version 1)."""

    REFUSED = ("out_of_workspace", "absurd_length", "absurd_cueing", "duplicate", "reordered",
               "late", "far_ahead", "reset", "engage", "nan", "bad_tag", "truncated",
               "oversized", "wrong_version", "other_version", "unknown_kind", "reply_kind",
               "reserved", "wrong_key", "random", "short")
    ANSWERED = frozenset(("out_of_workspace", "absurd_length", "absurd_cueing", "duplicate",
                          "reordered", "late", "far_ahead", "reset", "engage", "not_owner"))

    def __init__(self, r: random.Random, key: bytes | None):
        self.r = r
        self.key = key
        self.version = hp.AUTH_VERSION if key is not None else hp.PROTOCOL_VERSION
        self.wrong_key = bytes(r.getrandbits(8) for _ in range(32))

    def f(self, kind, seq, ts, values=(), key=None, version=None, reserved=0):
        body = hp.SIX.pack(*values) if values else b""
        return frame(self.version if version is None else version, int(kind), seq, ts, body,
                     self.key if key is None else key, reserved)

    def draw(self, shape: str, seq: int, last: bytes | None, pose: tuple[float, ...]) -> bytes:
        """One datagram of ``shape``; ``seq`` the sender's next sequence number (consumed by the
        shapes that decode), ``last`` its last datagram (a duplicate), ``pose`` its current
        pose (what the shapes that must be refused for their timing or order carry)."""
        r, now = self.r, time.monotonic_ns()
        if shape == "out_of_workspace":
            v = list(pose)
            i = r.randrange(6)
            v[i] = r.choice((-1, 1)) * (r.uniform(0.3, 50.0) if i < 3 else r.uniform(1.0, 3.1))
            return self.f(hp.Kind.POSE, seq, now, v)
        if shape == "absurd_length":
            v = [r.choice((0.0, -1.0, -1e30, 150.0, 1e30, 1e-30, 3.0)) for _ in range(6)]
            return self.f(hp.Kind.LENGTH, seq, now, v)
        if shape == "absurd_cueing":
            v = [0.0, 0.0, -9.81, 0.0, 0.0, 0.0]
            i = r.randrange(6)
            v[i] = r.choice((-1, 1)) * (r.uniform(2e3, 1e30) if i < 3 else r.uniform(200.0, 1e30))
            return self.f(hp.Kind.CUEING, seq, now, v)
        if shape == "duplicate":
            return last if last is not None else self.f(hp.Kind.STATUS, 0, now)
        if shape == "reordered":
            return self.f(hp.Kind.POSE, seq - r.randrange(2, 1000), now, pose)
        if shape == "late":
            # spread over the clock's whole past: three in a row never agree (a rebase)
            return self.f(hp.Kind.POSE, seq, now - int(r.uniform(0.5e9, max(1e9, 0.99 * now))), pose)
        if shape == "far_ahead":  # spread far apart: three in a row never agree (a rebase)
            return self.f(hp.Kind.POSE, seq, now + int(r.uniform(1.0, 1e7) * 1e9), pose)
        if shape == "reset":
            return self.f(hp.Kind.RESET, seq, now)
        if shape == "engage":
            return self.f(hp.Kind.ENGAGE, seq, now)
        if shape == "nan":
            return self.f(r.choice((hp.Kind.POSE, hp.Kind.LENGTH, hp.Kind.CUEING)), seq, now,
                          _bad_floats(r))
        if shape == "bad_tag":
            d = bytearray(self.f(hp.Kind.POSE, seq, now, pose))
            i = r.randrange(len(d))
            d[i] ^= 1 << r.randrange(8)
            if d[4] not in hp.VERSIONS:  # keep it a tag failure, not a version one
                d[4] = self.version
            return bytes(d)
        if shape == "truncated":
            d = self.f(r.choice((hp.Kind.POSE, hp.Kind.STOP, hp.Kind.ESTOP)), seq, now, pose
                       if r.random() < 0.5 else ())
            if len(d) < 40:  # a state command: no values
                d = self.f(hp.Kind.ESTOP, seq, now)
            return d[:r.randrange(len(d))]
        if shape == "oversized":
            d = self.f(hp.Kind.ESTOP, seq, now)
            return d + bytes(r.getrandbits(8) for _ in range(r.randrange(129 - len(d), 1500)))
        if shape == "wrong_version":
            return self.f(hp.Kind.ESTOP, seq, now, version=r.choice((0, 3, 4, 127, 255)))
        if shape == "other_version":  # version 1 to a keyed daemon, version 2 to one without
            if self.key is not None:
                return frame(1, hp.Kind.ESTOP, seq, now, b"", None)
            return frame(2, hp.Kind.ESTOP, seq, now, b"", self.wrong_key)
        if shape == "unknown_kind":
            kind = r.choice([k for k in range(256) if k not in hp._HOST_KINDS and k != 129])
            return self.f(kind, seq, now, pose if r.random() < 0.5 else ())
        if shape == "reply_kind":
            return frame(self.version, hp.Kind.REPLY, seq, now,
                         bytes(r.getrandbits(8) for _ in range(hp.REPLY_BODY.size)), self.key)
        if shape == "reserved":
            return self.f(hp.Kind.ESTOP, seq, now, reserved=r.randrange(1, 65536))
        if shape == "wrong_key":
            return frame(2, hp.Kind.ESTOP, seq, now, b"", self.wrong_key)
        if shape == "short":
            return bytes(r.getrandbits(8) for _ in range(r.randrange(0, 24)))
        if shape == "random":
            return bytes(r.getrandbits(8) for _ in range(r.randrange(24, 129)))
        raise ValueError(shape)


class MoogShapes:
    """The Moog mode's datagrams a permitted sender may send that must be refused or dropped."""

    REFUSED = ("out_of_envelope", "nan", "short", "long", "oversized", "unknown_word",
               "not_supported", "mode_word", "inhibit", "engage_again", "reset_engaged",
               "random_word")
    # answered: everything that decodes (the protocol has no status; refusals are counted)
    MALFORMED = frozenset(("nan", "short", "long", "oversized"))

    def __init__(self, r: random.Random, env):
        self.r = r
        self.env = env

    def neutral(self, roll=0.0):
        return moog.MoogCommand(int(moog.Word.NEW_POSITION), roll, 0.0, self.env.heave.neutral)

    def draw(self, shape: str) -> bytes:
        r = self.r
        if shape == "out_of_envelope":  # beyond the rig's workspace even once clamped
            dof = list(self.neutral().dof)
            i = r.choice((3, 5))  # surge, lateral: clamped to +-0.381 m, the rig takes 0.16
            dof[i] = r.choice((-1, 1)) * r.uniform(0.3, 1e6)
            return moog.COMMAND.pack(int(moog.Word.NEW_POSITION), *dof, 0)
        if shape == "nan":
            dof = list(_bad_floats(r))
            return moog.COMMAND.pack(int(r.choice(list(moog.Word))), *dof, 0)
        if shape == "short":
            return bytes(r.getrandbits(8) for _ in range(r.randrange(0, 32)))
        if shape == "long":
            return moog.COMMAND.pack(int(moog.Word.DISABLE), *([0.0] * 6), 0) + bytes(
                r.randrange(1, 33))
        if shape == "oversized":
            return bytes(r.getrandbits(8) for _ in range(r.randrange(65, 1500)))
        if shape in ("unknown_word", "random_word"):
            while True:
                word = r.getrandbits(32) if shape == "random_word" else r.randrange(0, 512)
                if word not in MOOG_ACTING:
                    break
            dof = [r.uniform(-1.0, 1.0) for _ in range(6)]
            return moog.COMMAND.pack(word, *dof, r.getrandbits(32))
        if shape == "not_supported":
            w = r.choice((moog.Word.MDA_MODE, moog.Word.LOW_LIMIT_DISABLE, moog.Word.LOW_LIMIT_ENABLE))
            return moog.encode_command(moog.MoogCommand(int(w)))
        if shape == "mode_word":  # engaged: a mode change is refused wrong_state
            return moog.encode_command(moog.MoogCommand(int(moog.Word.LENGTH_MODE)))
        if shape == "inhibit":
            return moog.encode_command(moog.MoogCommand(int(moog.Word.INHIBIT)))
        if shape == "engage_again":
            w = r.choice((moog.Word.ENGAGE, moog.Word.START))
            return moog.encode_command(moog.MoogCommand(int(w)))
        if shape == "reset_engaged":
            return moog.encode_command(moog.MoogCommand(int(moog.Word.RESET)))
        raise ValueError(shape)


def foreign_pool(r: random.Random, protocol: str, key: bytes | None, env, n: int = 4096) -> list[bytes]:
    """Random and near-valid datagrams for the foreign senders (valid ones included: the
    kernel's filter must drop them whatever they say)."""
    out = []
    st = StewartdShapes(r, key)
    for _ in range(n):
        c = r.random()
        if c < 0.3:
            out.append(bytes(r.getrandbits(8) for _ in range(r.randrange(0, 200))))
        elif protocol == "moog":
            if c < 0.6:
                w = r.choice(list(moog.Word))
                dof = [r.uniform(-0.1, 0.1) for _ in range(6)]
                out.append(moog.COMMAND.pack(int(w), *dof, 0))
            else:
                d = bytearray(moog.COMMAND.pack(int(moog.Word.DISABLE), *([0.0] * 6), 0))
                d[r.randrange(len(d))] ^= 1 << r.randrange(8)
                out.append(bytes(d[:r.randrange(24, 40)]))
        else:
            now = time.monotonic_ns()
            seq = r.getrandbits(32)
            if c < 0.6:  # valid, with the right key: the filter drops them
                kind = r.choice((hp.Kind.ESTOP, hp.Kind.RESET, hp.Kind.ENGAGE, hp.Kind.PARK,
                                 hp.Kind.STOP, hp.Kind.STATUS, hp.Kind.POSE))
                vals = tuple(r.uniform(-0.05, 0.05) for _ in range(6)) if kind is hp.Kind.POSE else ()
                out.append(st.f(kind, seq, now, vals))
            else:
                out.append(st.draw(r.choice(StewartdShapes.REFUSED), seq, None, (0.0,) * 6))
    return out


# ---------------------------------------------------------------------------------------------
# The senders (processes: one Python thread cannot reach the rates)


def _owner_pose(t: float) -> tuple[float, ...]:
    return (0.0, 0.0, 0.0, ROLL_AMP * math.sin(2 * math.pi * ROLL_HZ * t), 0.0, 0.0)


def owner_main(cfg: dict, phase, out) -> None:
    """The owner's stream at 60 Hz and, in the flood, the refused class from its own socket and
    a second socket of the same user; the stop at the end. Sends its figures on ``out``."""
    try:
        os.nice(0)
        _owner(cfg, phase, out)
    except Exception as exc:  # noqa: BLE001 - reported, not swallowed
        out.send({"error": f"{type(exc).__name__}: {exc}"})


def _owner(cfg: dict, phase, out) -> None:
    target = ("127.0.0.1", cfg["port"])
    protocol, key = cfg["protocol"], cfg["key"]
    rng = random.Random(cfg["seed"] * 1_000_003 + 1)
    socks = []
    for _ in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    own, other = socks
    env = cfg["envelope"]
    st = StewartdShapes(rng, key) if protocol == "stewartd" else None
    ms = MoogShapes(rng, env) if protocol == "moog" else None
    seqs = [rng.randrange(1, 1 << 20), rng.randrange(1, 1 << 20)]
    last = [None, None]
    pending: dict[int, int] = {}  # owner pose seq -> phase it was sent in
    sent = Counter()  # (phase, class) -> datagrams
    shapes = Counter()  # shape -> datagrams
    answered_expected = Counter()  # socket index -> datagrams that must be answered
    replies = Counter()  # socket index -> replies
    reasons = [Counter(), Counter()]  # per socket: the reply's reason
    accepted = Counter()  # phase -> owner poses accepted
    states_in_flood = Counter()
    max_dev_m = 0.0
    other_accepted = 0
    stop = {"sent": 0, "arrived": False, "reply": None, "latency_ms": None}
    stop_seqs: dict[int, float] = {}
    t0 = time.monotonic()
    next_pose = t0
    next_abuse = t0
    period, abuse_period = 1.0 / OWNER_HZ, 1.0 / cfg["refused_hz"]
    abuse_t0 = None

    def send(i: int, data: bytes, cls: str, ph: int) -> None:
        try:
            socks[i].sendto(data, target)
            sent[(ph, cls)] += 1
        except OSError:
            sent[(ph, cls + "_send_error")] += 1

    def read(i: int, ph: int) -> None:
        nonlocal max_dev_m, other_accepted
        s = socks[i]
        while True:
            try:
                data = s.recv(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            replies[i] += 1
            if protocol == "moog":
                try:
                    rep = moog.decode_reply(data)
                except ValueError:
                    reasons[i]["undecodable"] += 1
                    continue
                if i == 0:
                    if ph == FLOOD:
                        states_in_flood[rep.state] += 1
                        dev = max(abs(rep.surge), abs(rep.lateral), abs(rep.heave - env.heave.neutral))
                        if dev == dev:
                            max_dev_m = max(max_dev_m, dev)
                    if stop["sent"] and not stop["arrived"] and rep.state in (
                            int(moog.MoogState.PARKING), int(moog.MoogState.IDLE)):
                        stop.update(arrived=True, reply=moog.MoogState(rep.state).name,
                                    latency_ms=round(1000 * (time.monotonic() - stop["t"]), 1))
                continue
            try:
                rep = hp.decode_reply(data, key)
            except ValueError:
                reasons[i]["undecodable"] += 1
                continue
            reasons[i][rep.reason.name.lower()] += 1
            seq = rep.answered_sequence
            if i == 0:
                if ph == FLOOD:
                    states_in_flood[rep.state] += 1
                    if all(v == v for v in rep.pose[:3]):
                        max_dev_m = max(max_dev_m, *(abs(v) for v in rep.pose[:3]))
                p = pending.pop(seq, None)
                if p is not None and rep.status is hp.Status.ACCEPTED:
                    accepted[p] += 1
                if seq in stop_seqs and not stop["arrived"]:
                    stop["reply"] = f"{rep.status.name.lower()} {rep.reason.name.lower()} {rep.state}"
                    if rep.status is hp.Status.ACCEPTED:
                        stop.update(arrived=True, latency_ms=round(1000 * (time.monotonic() - stop_seqs[seq]), 1))
            elif rep.status is hp.Status.ACCEPTED and rep.answered_kind == int(hp.Kind.POSE):
                other_accepted += 1

    def abuse(ph: int) -> None:
        i = 0 if rng.random() < 0.5 else 1
        if protocol == "moog":
            shape = "not_owner" if i == 1 and rng.random() < 0.3 else rng.choice(MoogShapes.REFUSED)
            if shape == "not_owner":
                c = ms.neutral(ROLL_AMP * rng.uniform(-1, 1))
                data = moog.encode_command(c)
            else:
                data = ms.draw(shape)
            if shape not in MoogShapes.MALFORMED:
                answered_expected[i] += 1
        else:
            shape = "not_owner" if i == 1 and rng.random() < 0.3 else rng.choice(StewartdShapes.REFUSED)
            t = time.monotonic() - t0
            if shape == "not_owner":
                data = st.f(hp.Kind.POSE, seqs[i], time.monotonic_ns(), _owner_pose(t))
            else:
                data = st.draw(shape, seqs[i], last[i], _owner_pose(t))
            if shape not in ("duplicate", "reordered", "short", "random", "truncated",
                             "oversized", "wrong_version", "other_version", "unknown_kind",
                             "reply_kind", "reserved", "wrong_key", "bad_tag", "nan"):
                seqs[i] += 1
                last[i] = data
            if shape in StewartdShapes.ANSWERED and not (shape == "duplicate" and last[i] is None):
                answered_expected[i] += 1
        shapes[("own " if i == 0 else "other ") + shape] += 1
        send(i, data, "refused", ph)

    if protocol == "moog":  # DOF mode, taken at rest (before the engage)
        send(0, moog.encode_command(moog.MoogCommand(int(moog.Word.DOF_MODE))), "owner", PRE)
    while True:
        ph = phase.value
        if ph == QUIT:
            break
        now = time.monotonic()
        if ph in (IDLE, FLOOD, CALM):
            if now >= next_pose:
                pose = _owner_pose(now - t0)
                if protocol == "moog":
                    data = moog.encode_command(ms.neutral(pose[3]))
                else:
                    data = hp.encode(hp.Kind.POSE, seqs[0], time.monotonic_ns(), pose, key)
                    pending[seqs[0]] = ph
                    last[0] = data
                    seqs[0] += 1
                send(0, data, "owner", ph)
                next_pose += period
                if now - next_pose > 0.1:
                    next_pose = now + period
            if ph == FLOOD:
                if abuse_t0 is None:
                    abuse_t0 = now
                    next_abuse = now
                k = 0
                while now >= next_abuse and k < 20:
                    abuse(ph)
                    next_abuse += abuse_period
                    k += 1
                if now - next_abuse > 0.1:
                    next_abuse = now
        elif ph == STOP and not stop["arrived"] and stop["sent"] < STOP_TRIES:
            if stop["sent"] == 0 or now - stop["t"] > 0.3:
                stop["sent"] += 1
                stop["t"] = now
                if protocol == "moog":
                    data = moog.encode_command(moog.MoogCommand(int(moog.Word.PARK)))
                else:
                    data = hp.encode(hp.Kind.STOP, seqs[0], time.monotonic_ns(), (), key)
                    stop_seqs[seqs[0]] = now
                    seqs[0] += 1
                send(0, data, "stop", ph)
        if ph == STOP and (stop["arrived"] or stop["sent"] >= STOP_TRIES) and "done" not in stop:
            stop["done"] = True
            out.send({"stop_done": True})
        wait = 0.05
        if ph in (IDLE, FLOOD, CALM):
            wait = max(0.0, next_pose - time.monotonic())
            if ph == FLOOD:
                wait = min(wait, max(0.0, next_abuse - time.monotonic()))
        r, _, _ = select.select(socks, [], [], wait)
        for s in r:
            read(socks.index(s), ph)
    flood_s = None if abuse_t0 is None else time.monotonic() - abuse_t0
    out.send({
        "sent": {f"{['pre', 'idle', 'flood', 'calm', 'stop', 'quit'][p]}.{c}": n
                 for (p, c), n in sorted(sent.items())},
        "owner_accepted": {["pre", "idle", "flood", "calm", "stop", "quit"][p]: n
                           for p, n in accepted.items()},
        "shapes": dict(sorted(shapes.items())), "replies": {"own": replies[0], "other": replies[1]},
        "answered_expected": {"own": answered_expected[0], "other": answered_expected[1]},
        "reply_reasons": {"own": dict(reasons[0]), "other": dict(reasons[1])},
        "states_in_flood": {str(k): v for k, v in states_in_flood.items()},
        "max_translation_in_flood_m": max_dev_m, "other_accepted_poses": other_accepted,
        "stop": {k: v for k, v in stop.items() if k not in ("t", "done")},
        "refused_window_s": flood_s,
    })


def foreign_main(cfg: dict, index: int, count: int, rate: float, deadline: float, out) -> None:
    """``count`` datagrams at up to ``rate``/s from sockets on 127.0.0.2-254, random ports."""
    try:
        os.nice(cfg["nice"])
        rng = random.Random(cfg["seed"] * 1_000_003 + 100 + index)
        pool = foreign_pool(rng, cfg["protocol"], cfg["key"], cfg["envelope"])
        socks = []
        for _ in range(32):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((f"127.0.0.{rng.randrange(2, 255)}", 0))
            socks.append(s)
        target = ("127.0.0.1", cfg["port"])
        picks = [(socks[rng.randrange(32)].sendto, pool[rng.randrange(len(pool))]) for _ in range(8192)]
        sent = errors = 0
        t0 = time.monotonic()
        batch = 500
        while sent < count and time.monotonic() < deadline:
            n = min(batch, count - sent)
            base = sent
            for j in range(n):
                fn, data = picks[(base + j) & 8191]
                try:
                    fn(data, target)
                except OSError:
                    errors += 1
            sent += n
            ahead = t0 + sent / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        out.send({"sent": sent, "errors": errors, "elapsed_s": time.monotonic() - t0})
    except Exception as exc:  # noqa: BLE001
        out.send({"error": f"{type(exc).__name__}: {exc}", "sent": 0})


def nobody_main(cfg: dict, hz: float, stop_evt, out) -> None:
    """Unauthenticated commands from a socket that ``nobody`` owns, on 127.0.0.1."""
    try:
        os.setgroups([])
        os.setgid(NOBODY_UID)
        os.setuid(NOBODY_UID)
        rng = random.Random(cfg["seed"] * 1_000_003 + 7)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        target = ("127.0.0.1", cfg["port"])
        guess = bytes(rng.getrandbits(8) for _ in range(32))
        sent, replies, kinds = 0, 0, Counter()
        seq = rng.randrange(1 << 20)
        t0 = time.monotonic()
        while not stop_evt.is_set():
            if cfg["protocol"] == "moog":
                w = rng.choice((moog.Word.DISABLE, moog.Word.RESET, moog.Word.ENGAGE, moog.Word.PARK,
                                moog.Word.NEW_POSITION, moog.Word.INHIBIT, moog.Word.LENGTH_MODE))
                dof = [0.0, 0.0, cfg["envelope"].heave.neutral, rng.uniform(-0.05, 0.05), 0.0, 0.0]
                data = moog.COMMAND.pack(int(w), *dof, 0)
                kinds[w.name.lower()] += 1
            else:
                kind = rng.choice((hp.Kind.ESTOP, hp.Kind.RESET, hp.Kind.ENGAGE, hp.Kind.PARK,
                                   hp.Kind.STOP, hp.Kind.POSE))
                vals = (rng.uniform(-0.02, 0.02), 0, 0, 0, 0, 0) if kind is hp.Kind.POSE else ()
                key = guess if rng.random() < 0.3 else None
                data = hp.encode(kind, seq, time.monotonic_ns(), vals, key)
                seq += 1
                kinds[f"{kind.name.lower()} v{2 if key else 1}"] += 1
            try:
                s.sendto(data, target)
                sent += 1
            except OSError:
                pass
            while True:
                try:
                    s.recv(2048)
                    replies += 1
                except OSError:
                    break
            time.sleep(max(0.0, t0 + sent / hz - time.monotonic()))
        time.sleep(0.2)
        while True:
            try:
                s.recv(2048)
                replies += 1
            except OSError:
                break
        out.send({"sent": sent, "replies": replies, "kinds": dict(kinds),
                  "elapsed_s": time.monotonic() - t0})
    except Exception as exc:  # noqa: BLE001
        out.send({"error": f"{type(exc).__name__}: {exc}", "sent": 0, "replies": 0})


# ---------------------------------------------------------------------------------------------
# The run


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_rig(args, tmp: Path, port: int, key: bytes | None) -> Path:
    text = Path(args.config).read_text()
    if "\n[host]" in text or text.startswith("[host]"):
        raise fz.SetupError(f"{args.config} has a [host] section already: give one without")
    host = f'\n[host]\nenabled = true\nprotocol = "{args.protocol}"\nport = {port}\n'
    if args.protocol == "stewartd":
        if key is None:
            host += "require_key = false\n"
        else:
            kf = tmp / "host.key"
            kf.write_text(key.hex() + "\n")
            kf.chmod(0o640)
            host += f'key_file = "{kf}"\n'
    rig = tmp / "rig.toml"
    rig.write_text(text + host)
    return rig


def ctl(path: str, *argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket", path, *argv],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


def stats(path: str) -> dict | None:
    try:
        return call(path, "stats", timeout_s=5.0)
    except Exception:  # noqa: BLE001 - a missing reading is reported as None
        return None


def status(path: str) -> dict | None:
    try:
        return call(path, "status", timeout_s=5.0)
    except Exception:  # noqa: BLE001
        return None


def internal_error_lines(log_path: Path) -> dict:
    by = Counter()
    first = None
    try:
        with open(log_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if "internal_error" not in line:
                    continue
                try:
                    ev = json.loads(line)
                except ValueError:
                    continue
                if ev.get("event") == "internal_error":
                    by[str(ev.get("cmd"))] += 1
                    first = first or line.strip()[:600]
    except OSError:
        pass
    return {"total": sum(by.values()), "by_cmd": dict(by), "first": first}


def run(args) -> dict:
    rng = random.Random(args.seed)
    key = None if (args.no_key or args.protocol == "moog") else bytes(rng.getrandbits(8) for _ in range(32))
    port = free_udp_port()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_udp.", dir=args.workdir))
    rep: dict = {"protocol": args.protocol, "seed": args.seed, "datagrams_asked": args.datagrams,
                 "config": str(args.config), "keyed": key is not None, "port": port}
    from stewartd.rig.loader import load_rig

    d = None
    procs = []
    ctx = mp.get_context("fork")
    phase = ctx.Value("i", PRE)
    t_start = time.monotonic()
    try:
        rig_path = write_rig(args, tmp, port, key)
        envelope = load_rig(rig_path).host.moog
        cfg = {"port": port, "protocol": args.protocol, "key": key, "seed": args.seed,
               "refused_hz": args.refused_hz, "envelope": envelope, "nice": args.nice}
        log_path = tmp / "stewartd.log"
        sock = str(tmp / "stewartd.sock")
        with open(log_path, "wb") as log:
            proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(rig_path),
                                     "--socket", sock, "--clock", "realtime"],
                                    cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        d = fz.Daemon(sock, proc, log_path)
        fz.wait_state(d, lambda s: s.get("state") == "STANDBY", 180.0, "STANDBY")
        owner_rx, owner_tx = ctx.Pipe(duplex=False)
        owner = ctx.Process(target=owner_main, args=(cfg, phase, owner_tx), daemon=True)
        owner.start()
        procs.append(owner)
        time.sleep(0.5)  # the Moog owner's DOF mode, at rest
        p = ctl(sock, "engage")
        if p.returncode != 0:
            raise fz.SetupError(f"stewartctl engage: {p.stderr.strip()}")
        fz.wait_state(d, lambda s: s.get("state") == "ENGAGED" and not s.get("busy"), 120.0,
                      "ENGAGED and at rest")
        st0 = status(sock) or {}
        history0 = len(st0.get("fault_history") or [])
        phase.value = IDLE
        time.sleep(1.0)  # the owner's stream begins
        rep["rss_kb_start"] = d.rss_kb()
        a = stats(sock)
        t_a = time.monotonic()
        time.sleep(args.idle_s)
        b = stats(sock)
        rep["idle"] = fz.window(a, b, time.monotonic() - t_a)
        # the flood
        others_hz = args.refused_hz + OWNER_HZ + (args.nobody_hz if args.nobody else 0)
        flood_s = args.datagrams / (args.foreign_rate + others_hz)
        foreign_total = max(0, args.datagrams - int(round(others_hz * flood_s)))
        k = args.foreign_senders
        shares = [foreign_total // k + (1 if i < foreign_total % k else 0) for i in range(k)]
        deadline = time.monotonic() + args.max_flood_s
        stop_evt = ctx.Event()
        nobody_rx = None
        c = stats(sock)
        t_c = time.monotonic()
        phase.value = FLOOD
        frx = []
        for i, share in enumerate(shares):
            rx, tx = ctx.Pipe(duplex=False)
            pr = ctx.Process(target=foreign_main, args=(cfg, i, share, args.foreign_rate / k, deadline, tx),
                             daemon=True)
            pr.start()
            procs.append(pr)
            frx.append((pr, rx))
        if args.nobody:
            nobody_rx, tx = ctx.Pipe(duplex=False)
            pn = ctx.Process(target=nobody_main, args=(cfg, args.nobody_hz, stop_evt, tx), daemon=True)
            pn.start()
            procs.append(pn)
        # the refused and nobody classes run at least the planned flood time, and until the
        # foreign senders are done
        min_end = time.monotonic() + flood_s
        foreign = []
        for pr, rx in frx:
            left = max(1.0, deadline + 5.0 - time.monotonic())
            foreign.append(rx.recv() if rx.poll(left) else {"error": "no report", "sent": 0})
            pr.join(5.0)
        while time.monotonic() < min_end:
            time.sleep(0.05)
        flood_elapsed = time.monotonic() - t_c
        phase.value = CALM  # the owner alone again
        stop_evt.set()
        nobody = None
        if nobody_rx is not None:
            nobody = nobody_rx.recv() if nobody_rx.poll(10.0) else {"error": "no report"}
        e = stats(sock)
        rep["flood"] = fz.window(c, e, time.monotonic() - t_c)
        rep["flood_planned_s"] = round(flood_s, 3)
        st_flood = status(sock) or {}
        rep["after_flood"] = {"state": st_flood.get("state"), "faults": st_flood.get("faults"),
                              "streaming": st_flood.get("streaming")}
        # the stop
        phase.value = STOP
        stop_done = owner_rx.poll(10.0) and owner_rx.recv()
        time.sleep(0.3)
        st_end = status(sock) or {}
        phase.value = QUIT
        if isinstance(stop_done, dict) and "error" in stop_done:  # the owner failed
            owner_rep, stop_done = stop_done, False
        else:
            owner_rep = owner_rx.recv() if owner_rx.poll(10.0) else {"error": "no report"}
        owner.join(5.0)
        rep["stop_done"] = bool(stop_done)
        rep["owner"] = owner_rep
        rep["foreign"] = {"senders": k, "sent": sum(f.get("sent", 0) for f in foreign),
                          "send_errors": sum(f.get("errors", 0) for f in foreign),
                          "elapsed_s": max((f.get("elapsed_s", 0) for f in foreign), default=0),
                          "errors": [f["error"] for f in foreign if "error" in f]}
        rep["nobody"] = nobody
        rep["flood_elapsed_s"] = round(flood_elapsed, 3)
        rep["rss_kb_end"] = d.rss_kb()
        rep["alive"] = d.check_alive(probe=True)
        history = st_end.get("fault_history") or []
        rep["end"] = {"state": st_end.get("state"), "faults": st_end.get("faults"),
                      "streaming": st_end.get("streaming"), "busy": st_end.get("busy"),
                      "new_fault_history": history[history0:] if len(history) >= history0 else history,
                      "pose": st_end.get("pose")}
        rep["hosts"] = st_end.get("hosts")
        rep["log_internal_errors"] = internal_error_lines(log_path)
        rep["log"] = d.log_summary()
    except fz.SetupError as err:
        rep["setup_error"] = str(err)
    finally:
        phase.value = QUIT
        for pr in procs:
            pr.join(2.0)
            if pr.is_alive():
                pr.kill()
        if d is not None:
            rep.setdefault("alive", d.check_alive())
            if d.death:
                rep["death"] = d.death
            rep["daemon_exit"] = d.stop()
        rep["wall_s"] = round(time.monotonic() - t_start, 1)
        if args.keep_temp:
            rep["temp_dir"] = str(tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return summarise(rep)


def summarise(rep: dict) -> dict:
    if "setup_error" in rep:
        return rep
    o = rep["owner"]
    sent = o.get("sent", {})
    flood_s = rep["flood_elapsed_s"] or 1.0
    refused = sum(v for k, v in sent.items() if k.startswith("flood.refused") and "error" not in k)
    owner_flood = sent.get("flood.owner", 0)
    nob = rep.get("nobody") or {}
    classes = {
        "owner (60 Hz stream)": sum(v for k, v in sent.items() if k.endswith(".owner")),
        "refused/malformed (owner's and a second permitted socket)": refused,
        "foreign (127.0.0.2-254)": rep["foreign"]["sent"],
        "nobody (uid 65534, 127.0.0.1)": nob.get("sent", 0),
        "stop": sent.get("stop.stop", 0),
    }
    rates = {"refused_hz": round(refused / (o.get("refused_window_s") or flood_s), 1),
             "foreign_per_s": round(rep["foreign"]["sent"] / max(1e-9, rep["foreign"]["elapsed_s"]), 1),
             "nobody_hz": round(nob.get("sent", 0) / max(1e-9, nob.get("elapsed_s") or flood_s), 1)}
    hosts = rep.get("hosts") or {}
    counters = next(iter(hosts.values()), {}) if hosts else {}
    internal = counters.get("refused", {}).get("internal_error", 0) + rep["log_internal_errors"]["total"]
    idle, flood = rep["idle"], rep["flood"]
    ratio = None
    if idle.get("missed_per_cycle") is not None and flood.get("missed_per_cycle") is not None:
        ratio = (flood["missed_per_cycle"] / idle["missed_per_cycle"]) if idle["missed_per_cycle"] > 0 else (
            0.0 if flood["missed_per_cycle"] == 0 else math.inf)
    faults = [x.get("code", str(x)) if isinstance(x, dict) else str(x)
              for x in list(rep["end"].get("faults") or []) + list((rep.get("after_flood") or {}).get("faults") or [])]
    states = o.get("states_in_flood", {})
    engaged = "ENGAGED" if rep["protocol"] == "stewartd" else str(int(moog.MoogState.ENGAGED))
    nobody_changed = bool(nob.get("replies")) or any(s != engaged for s in states) or \
        (rep.get("after_flood") or {}).get("state") != "ENGAGED"
    rep["figures"] = {
        "datagrams_total": sum(classes.values()), "datagrams_by_class": classes, "rates": rates,
        "daemon_deaths": 0 if rep.get("alive") else 1, "internal_errors": internal,
        "faults_latched": sorted(set(faults)), "new_fault_history": rep["end"]["new_fault_history"],
        "missed_idle": idle, "missed_flood": flood, "missed_ratio_flood_over_idle": ratio,
        "rss_kb": [rep.get("rss_kb_start"), rep.get("rss_kb_end")],
        "owner_delivery": {"idle_sent": sent.get("idle.owner", 0),
                           "idle_accepted": o.get("owner_accepted", {}).get("idle"),
                           "flood_sent": owner_flood,
                           "flood_accepted": o.get("owner_accepted", {}).get("flood"),
                           "replies_own_socket": o.get("replies", {}).get("own")},
        "stop_arrived": bool(o.get("stop", {}).get("arrived")), "stop": o.get("stop"),
        "endpoint_counters": counters, "state_after_flood": (rep.get("after_flood") or {}).get("state"),
        "state_end": rep["end"]["state"], "states_in_owner_replies_during_flood": states,
        "max_translation_in_flood_m": o.get("max_translation_in_flood_m"),
        "second_socket_poses_accepted": o.get("other_accepted_poses"),
        "nobody_replies": nob.get("replies"), "nobody_or_foreign_changed_anything": nobody_changed,
    }
    return rep


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.3f} %"


def format_table(rep: dict) -> str:
    if "setup_error" in rep:
        return f"fuzz_udp: could not start: {rep['setup_error']}"
    f = rep["figures"]
    c = f["endpoint_counters"]
    lines = [f"fuzz_udp --protocol {rep['protocol']} (seed {rep['seed']}, "
             f"{'keyed' if rep['keyed'] else 'no key'}; {rep['config']}; wall {rep['wall_s']} s)",
             "| figure | value |", "|---|---|"]

    def row(k, v):
        lines.append(f"| {k} | {v} |")

    row("datagrams sent", f"{f['datagrams_total']:,}".replace(",", " "))
    for k, v in f["datagrams_by_class"].items():
        row(f"  {k}", f"{v:,}".replace(",", " "))
    r = f["rates"]
    row("achieved rates", f"refused {r['refused_hz']:.0f}/s, foreign {r['foreign_per_s']:.0f}/s, "
        f"nobody {r['nobody_hz']:.0f}/s; flood {rep['flood_elapsed_s']:.1f} s")
    row("daemon deaths", f["daemon_deaths"])
    row("internal errors (counters + log)", f["internal_errors"])
    row("faults latched", ", ".join(f["faults_latched"]) or "none")
    mi, mf = f["missed_idle"], f["missed_flood"]
    ratio = f["missed_ratio_flood_over_idle"]
    row("missed deadlines idle / flood", f"{mi['missed_deadlines']} of {mi['cycles']} ({_pct(mi['missed_per_cycle'])})"
        f" / {mf['missed_deadlines']} of {mf['cycles']} ({_pct(mf['missed_per_cycle'])}); "
        f"x{ratio:.2f}" if ratio is not None else "-")
    rss = f["rss_kb"]
    row("RSS start -> end", f"{(rss[0] or 0) / 1024:.1f} -> {(rss[1] or 0) / 1024:.1f} MB")
    od = f["owner_delivery"]
    row("owner poses accepted, idle / flood",
        f"{od['idle_accepted']} of {od['idle_sent']} / {od['flood_accepted']} of {od['flood_sent']}"
        if rep["protocol"] == "stewartd" else
        f"(no status in this protocol) {od['replies_own_socket']} replies to the owner socket")
    s = f["stop"] or {}
    row("stop arrived" if rep["protocol"] == "stewartd" else "park (the stop) arrived",
        f"{f['stop_arrived']} (try {s.get('sent')}, {s.get('latency_ms')} ms, {s.get('reply')})")
    row("endpoint: received / accepted / replies", f"{c.get('received')} / {c.get('accepted')} / {c.get('replies')}")
    row("endpoint: foreign / not_permitted / unverified", f"{c.get('foreign')} / {c.get('not_permitted')} / {c.get('unverified')}")
    row("endpoint: malformed", json.dumps(c.get("malformed", {})))
    row("endpoint: refused", json.dumps(c.get("refused", {})))
    row("endpoint: duplicate / reordered / late / ahead / rebased / restarts",
        f"{c.get('duplicate')} / {c.get('reordered')} / {c.get('late')} / {c.get('ahead')} / "
        f"{c.get('rebased')} / {c.get('restarts')}")
    row("state after the flood / at the end", f"{f['state_after_flood']} / {f['state_end']}")
    row("largest translation measured in the flood", f"{1000 * (f['max_translation_in_flood_m'] or 0):.2f} mm")
    row("second socket's poses accepted (takeovers)", f["second_socket_poses_accepted"])
    row("nobody socket: replies / changed anything", f"{f['nobody_replies']} / {f['nobody_or_foreign_changed_anything']}")
    return "\n".join(lines)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", choices=("stewartd", "moog"), default="stewartd")
    ap.add_argument("--datagrams", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", default=str(REPO / "config" / "prototype.toml"))
    ap.add_argument("--no-key", action="store_true", help="stewartd: require_key = false (version 1)")
    ap.add_argument("--idle-s", type=float, default=10.0)
    ap.add_argument("--refused-hz", type=float, default=1000.0)
    ap.add_argument("--foreign-rate", type=float, default=100_000.0)
    ap.add_argument("--foreign-senders", type=int, default=2)
    ap.add_argument("--nobody-hz", type=float, default=200.0)
    ap.add_argument("--no-nobody", dest="nobody", action="store_false")
    ap.add_argument("--max-flood-s", type=float, default=300.0)
    ap.add_argument("--nice", type=int, default=0, help="the foreign senders' niceness")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--keep-temp", action="store_true")
    args = ap.parse_args(argv)
    if args.nobody and os.geteuid() != 0:
        args.nobody = False
    if args.datagrams < 1 or args.foreign_senders < 1 or args.refused_hz <= 0:
        ap.error("--datagrams, --foreign-senders and --refused-hz must be positive")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    rep = run(args)
    table = format_table(rep)
    if args.json == "-":
        print(table, file=sys.stderr)
        print(json.dumps(rep, indent=1, default=str))
    else:
        print(table)
        if args.json:
            Path(args.json).write_text(json.dumps(rep, indent=1, default=str) + "\n")
    if "setup_error" in rep:
        return 2
    f = rep["figures"]
    ok = (f["daemon_deaths"] == 0 and f["internal_errors"] == 0 and not f["faults_latched"]
          and f["stop_arrived"] and not f["nobody_or_foreign_changed_anything"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
