"""``stewartctl host-test``: a conformance test of a daemon's UDP host interface
(docs/host-protocol.md). It plays a host against ``--target``: brings the platform to ENGAGED
(reset, engage), streams a pose, then sends what a real network and a careless host send —
duplicated, reordered and lost datagrams, every kind of malformed one, a pause and a resume of
the stream, optionally a silence past the host timeout — and checks each reply against the
protocol document: the status and reason code it must carry, that the state did not change,
that the measured pose did not move for anything refused. One row per check, PASS or FAIL.

It moves the platform (small motions about neutral): run it against a SIL daemon, or a rig
cleared for motion.
"""

from __future__ import annotations

import math
import socket
import time
import zlib
from dataclasses import dataclass, field

from stewartd.interfaces import host_protocol as hp


@dataclass
class Check:
    name: str
    expected: str
    got: str
    passed: bool


@dataclass
class HostTestReport:
    target: str
    checks: list[Check] = field(default_factory=list)
    version: int = hp.PROTOCOL_VERSION  #: the protocol version the test spoke

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def add(self, name: str, expected: str, got: str, passed: bool) -> None:
        self.checks.append(Check(name, expected, got, bool(passed)))

    def format(self) -> str:
        w = max(len(c.name) for c in self.checks) if self.checks else 10
        lines = [f"host-test against {self.target} (docs/host-protocol.md, version "
                 f"{self.version})"]
        for c in self.checks:
            lines.append(f"  {'PASS' if c.passed else 'FAIL'}  {c.name:{w}s}  expected {c.expected}; got {c.got}")
        n = sum(c.passed for c in self.checks)
        lines.append(f"{n}/{len(self.checks)} checks pass")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {"target": self.target, "passed": self.passed,
                "checks": [c.__dict__ for c in self.checks]}


class HostClient:
    """A host on one UDP socket: numbered datagrams (``packet``, ``ask``) and their replies
    (``answer_to``: the reply to one sequence number, others and late ones skipped)."""

    def __init__(self, target: tuple[str, int], bind: str = "0.0.0.0", key: bytes | None = None):
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind, 0))
        self.seq = 0
        self.key = key  #: the host key: version 2 datagrams, and only tagged replies believed

    def close(self) -> None:
        self.sock.close()

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def packet(self, kind, values=(), seq=None) -> tuple[bytes, int]:
        if seq is None:
            self.seq = (self.seq + 1) & 0xFFFFFFFF
            seq = self.seq
        return hp.encode(kind, seq, time.monotonic_ns(), values, self.key), seq

    def reply(self, timeout: float) -> hp.Reply | None:
        self.sock.settimeout(timeout)
        end = time.monotonic() + timeout
        while True:
            try:
                data, _ = self.sock.recvfrom(512)
            except TimeoutError:
                return None
            try:
                return hp.decode_reply(data, self.key)
            except hp.HostProtocolError:
                if time.monotonic() > end:
                    return None

    def ask(self, kind, values=(), seq=None, timeout: float = 1.0) -> hp.Reply | None:
        """Send one datagram; its reply (others, late ones, skipped)."""
        data, sent = self.packet(kind, values, seq)
        self.send_raw(data)
        return self.answer_to(sent, timeout)

    def answer_to(self, sent: int | None, timeout: float) -> hp.Reply | None:
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            r = self.reply(left)
            if r is None:
                return None
            if sent is None or r.answered_sequence == sent:
                return r


def _describe(r: hp.Reply | None) -> str:
    if r is None:
        return "no reply"
    if r.status is hp.Status.ACCEPTED:
        return f"accepted ({r.state})"
    return f"refused {r.reason.name.lower()} ({r.state})"


def _wait_state(host: HostClient, state: str, timeout_s: float) -> hp.Reply | None:
    end = time.monotonic() + timeout_s
    r = None
    while time.monotonic() < end:
        r = host.ask(hp.Kind.STATUS, timeout=0.5) or r
        if r is not None and r.state == state:
            return r
        time.sleep(0.1)
    return r


def run(target: tuple[str, int], *, stream_hz: float = 60.0, timeout_test: bool = False,
        host_timeout_s: float = 2.0, bind: str = "0.0.0.0", key: bytes | None = None,
        engage_wait_s: float = 60.0) -> HostTestReport:
    """``key``: the daemon's host key (``[host] key_file``; None for a daemon with
    ``require_key = false``). Where hosts may not engage (``[host] allow_engage = false``) or
    reset, the test waits ``engage_wait_s`` for an operator to engage with stewartctl."""
    report = HostTestReport(f"{target[0]}:{target[1]}",
                            version=hp.AUTH_VERSION if key is not None else hp.PROTOCOL_VERSION)
    host = HostClient(target, bind, key)
    try:
        _run(host, report, stream_hz, timeout_test, host_timeout_s, engage_wait_s)
    finally:
        host.close()
    return report


def _run(host: HostClient, report: HostTestReport, hz: float, timeout_test: bool,
         timeout_s: float, engage_wait_s: float):
    r = host.ask(hp.Kind.STATUS)
    report.add("status is answered", "accepted, answering its sequence number", _describe(r),
               r is not None and r.status is hp.Status.ACCEPTED)
    if r is None:
        return
    # to ENGAGED: a latched fault reset (after its fade or park), then engage; a host may not
    # clear an ESTOP or a stop fault, nor engage where the rig file says so: an operator does
    end = time.monotonic() + engage_wait_s
    refused: set[str] = set()
    while r.state != "ENGAGED" and time.monotonic() < end:
        kind = hp.Kind.RESET if r.state in ("FAULT", "ESTOP") else (
            hp.Kind.ENGAGE if r.state == "STANDBY" else hp.Kind.STATUS)
        answer = host.ask(kind)
        if answer is not None and answer.reason is hp.Reason.NOT_PERMITTED:
            refused.add(kind.name.lower())
        r = answer or r
        time.sleep(0.2)
        r = host.ask(hp.Kind.STATUS) or r
    waited = (f" (a host may not {' or '.join(sorted(refused))} here: engage with stewartctl)"
              if refused and r.state != "ENGAGED" else "")
    report.add("the platform engages", f"ENGAGED within {engage_wait_s:g} s", r.state + waited,
               r.state == "ENGAGED")
    if r.state != "ENGAGED":
        return
    period = 1.0 / hz
    amp = math.radians(0.5)

    def stream(seconds: float) -> tuple[int, int, hp.Reply | None]:
        ok = bad = 0
        last = None
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            t = time.monotonic() - t0
            last = host.ask(hp.Kind.POSE, (0, 0, 0, amp * math.sin(2 * math.pi * 0.5 * t), 0, 0),
                            timeout=0.2)
            if last is not None and last.status is hp.Status.ACCEPTED:
                ok += 1
            else:
                bad += 1
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        return ok, bad, last

    ok, bad, last = stream(2.0)
    report.add(f"a pose stream at {hz:g} Hz is followed", "every datagram accepted",
               f"{ok} accepted, {bad} not", bad == 0 and ok > 0)
    # rest at neutral before the checks that must change nothing
    host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
    time.sleep(0.3)
    before = host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
    seq = host.seq
    r = host.ask(hp.Kind.POSE, (0, 0, 0.005, 0, 0, 0), seq=seq)
    report.add("a duplicated datagram is dropped", "refused duplicate", _describe(r),
               r is not None and r.reason is hp.Reason.DUPLICATE)
    r = host.ask(hp.Kind.POSE, (0, 0, 0.005, 0, 0, 0), seq=(seq - 3) & 0xFFFFFFFF)
    report.add("a reordered (older) datagram is dropped", "refused reordered", _describe(r),
               r is not None and r.reason is hp.Reason.REORDERED)
    good, gseq = host.packet(hp.Kind.POSE, (0, 0, 0.005, 0, 0, 0))
    check = hp.TAG_BYTES if host.key is not None else hp.CHECKSUM.size

    def seal(body: bytes) -> bytes:  # a datagram whose checksum (or tag) holds
        if host.key is not None:
            return body + hp.tag(host.key, body)
        return body + zlib.crc32(body).to_bytes(4, "little")

    nan_body = bytearray(good[:-check])
    nan_body[hp.HEADER.size + 8: hp.HEADER.size + 12] = b"\x00\x00\xc0\x7f"
    malformed = [
        ("a corrupted datagram (one bit)", good[:-1] + bytes([good[-1] ^ 0x01])),
        ("a datagram shorter than a header", good[:10]),
        ("a pose a value short", seal(good[:-check - 4])),
        ("another protocol version", good[:4] + bytes([hp.AUTH_VERSION + 1]) + good[5:]),
        ("another protocol's bytes", b"GET / HTTP/1.0\r\n\r\n" + bytes(20)),
        ("a NaN in the pose", seal(bytes(nan_body))),
        ("an oversized datagram", bytes(hp.MAX_DATAGRAM_BYTES + 50)),
        ("a 1-byte datagram", b"\x00"),
    ]
    if host.key is not None:
        v1 = hp.encode(hp.Kind.ESTOP, (host.seq + 1) & 0xFFFFFFFF, time.monotonic_ns())
        malformed += [("an unauthenticated (version 1) estop", v1),
                      ("an estop tagged with another key",
                       hp.encode(hp.Kind.ESTOP, (host.seq + 1) & 0xFFFFFFFF,
                                 time.monotonic_ns(), key=bytes(32)))]
    for name, data in malformed:
        host.send_raw(data)
        r = host.answer_to(None, 0.3)
        report.add(f"{name} is dropped", "not answered", _describe(r), r is None)
        # the stream goes on between them (a dropped datagram is not the host's presence:
        # ten silent waits would add up to the host timeout)
        host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0), timeout=0.3)
    after = host.ask(hp.Kind.STATUS)
    moved = (abs(after.pose[2] - before.pose[2]) if after is not None and before is not None
             else math.inf)
    report.add("nothing refused moved the platform", "heave within 1 mm, still ENGAGED",
               f"{moved * 1e3:.2f} mm, {after.state if after else 'no reply'}",
               after is not None and after.state == "ENGAGED" and moved < 1e-3)
    # a gap: five sequence numbers skipped (lost on the way) and the stream goes on
    host.seq = (host.seq + 5) & 0xFFFFFFFF
    r = host.ask(hp.Kind.POSE, (0, 0, 0, 0, 0, 0))
    report.add("after 5 lost datagrams the next is taken", "accepted", _describe(r),
               r is not None and r.status is hp.Status.ACCEPTED)
    # a pause shorter than the host timeout, then the stream resumes
    time.sleep(0.5 * timeout_s)
    ok, bad, last = stream(1.0)
    report.add(f"a {0.5 * timeout_s:g} s pause then a resumed stream", "accepted, still ENGAGED",
               f"{ok} accepted, {bad} not, {last.state if last else 'no reply'}",
               bad == 0 and last is not None and last.state == "ENGAGED")
    if timeout_test:
        time.sleep(timeout_s + 0.5)
        r = host.ask(hp.Kind.STATUS)
        report.add(f"silence past the host timeout ({timeout_s:g} s)",
                   "FAULT with host_timeout latched", f"{r.state if r else 'no reply'} "
                   f"{list(r.faults) if r else ''}",
                   r is not None and r.state == "FAULT" and "host_timeout" in r.faults)


# ---------------------------------------------------------------------------------------------
# The Moog 6DOF2000E-compatible mode (docs/moog-mode.md)


def run_moog(target: tuple[str, int], *, bind: str = "0.0.0.0",
             heave_neutral_m: float | None = None) -> HostTestReport:
    """The base's conformance as its hosts rely on it: every command answered with a 40-byte
    reply; DOF mode taken at rest; engage from idle within the 12 s a host gives it; new
    positions streamed at 60 Hz followed with no fault; a malformed datagram not answered and
    nothing moved; park back to idle. The host engages, as MCIS does: the daemon must allow it
    (``[host] allow_engage = true``). ``heave_neutral_m``: what the host sends as heave at
    neutral (the envelope's, default MCIS's -0.2286 m)."""
    from stewartd.interfaces import moog

    heave0 = moog.MCIS_HEAVE_NEUTRAL_M if heave_neutral_m is None else heave_neutral_m
    report = HostTestReport(f"{target[0]}:{target[1]} (Moog mode)")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((bind, 0))

    def send(word: int, roll: float = 0.0, heave: float = heave0, raw: bytes | None = None):
        data = raw if raw is not None else moog.encode_command(
            moog.MoogCommand(int(word), roll=roll, heave=heave))
        sock.sendto(data, target)
        sock.settimeout(0.5)
        try:
            return moog.decode_reply(sock.recvfrom(128)[0])
        except (TimeoutError, moog.MoogProtocolError):
            return None

    def state(r) -> str:
        if r is None:
            return "no reply"
        try:
            return moog.MoogState(r.state).name
        except ValueError:
            return f"state {r.state}"

    def until(word, want: moog.MoogState, seconds: float):
        end = time.monotonic() + seconds
        r = None
        while time.monotonic() < end:
            r = send(word) or r
            if r is not None and r.state == want:
                return r, True
            time.sleep(1.0 / moog.SAMPLE_RATE_HZ)
        return r, False

    try:
        r = send(moog.Word.DOF_MODE)
        report.add("a command is answered", "a 40-byte reply", state(r), r is not None)
        if r is None:
            return report
        if r.state != moog.MoogState.IDLE:  # a fault from before: reset to idle first
            until(moog.Word.RESET, moog.MoogState.IDLE, 30)
            send(moog.Word.DOF_MODE)
        r = send(moog.Word.NEW_POSITION)
        report.add("DOF mode at rest", "command-mode bits DOF",
                   f"0x{r.machine_state:02x}" if r else "no reply",
                   r is not None and r.mode == moog.CommandMode.DOF)
        t0 = time.monotonic()
        r, ok = until(moog.Word.START, moog.MoogState.ENGAGED, 20)
        took = time.monotonic() - t0
        report.add("START engages within the 12 s a host gives", "ENGAGED in <= 12 s",
                   f"{state(r)} after {took:.1f} s", ok and took <= 12.0)
        if not ok:
            return report
        faults = 0
        t0 = time.monotonic()
        k = 0
        peak = 0.0
        amp = math.radians(0.5)
        while time.monotonic() - t0 < 3.0:
            t = time.monotonic() - t0
            r = send(moog.Word.NEW_POSITION, roll=amp * math.sin(2 * math.pi * 0.5 * min(t, 3.0)) * min(1.0, t))
            if r is None or r.faults or r.state != moog.MoogState.ENGAGED:
                faults += 1
            else:
                peak = max(peak, abs(r.roll))
            k += 1
            time.sleep(max(0.0, t0 + k / moog.SAMPLE_RATE_HZ - time.monotonic()))
        report.add("new positions at 60 Hz are followed", "ENGAGED, no fault word, the roll moving",
                   f"{k - faults}/{k} replies engaged, peak roll feedback {math.degrees(peak):.2f} deg",
                   faults == 0 and peak > 0.5 * amp)
        before = send(moog.Word.NEW_POSITION)
        r = send(moog.Word.NEW_POSITION, raw=b"\x00\x00\x00\x82" + bytes(10))  # a short datagram
        after = send(moog.Word.NEW_POSITION)
        moved = abs(after.heave - before.heave) if (after and before) else math.inf
        report.add("a malformed datagram is not answered and moves nothing",
                   "no reply, still ENGAGED",
                   f"{state(r)}, then {state(after)}, heave {moved * 1e3:.2f} mm",
                   r is None and after is not None and after.state == moog.MoogState.ENGAGED
                   and moved < 1e-3)
        r = send(0xDEAD)
        report.add("an unknown command word changes nothing", "a reply, still ENGAGED", state(r),
                   r is not None and r.state == moog.MoogState.ENGAGED)
        t0 = time.monotonic()
        r, ok = until(moog.Word.PARK, moog.MoogState.IDLE, 20)
        took = time.monotonic() - t0
        report.add("PARK returns to idle", "IDLE in <= 12 s", f"{state(r)} after {took:.1f} s",
                   ok and took <= 12.0)
    finally:
        sock.close()
    return report
