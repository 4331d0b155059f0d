"""The UDP host interface: the daemon's second endpoint (stewartd's own protocol,
docs/host-protocol.md; the Moog-compatible mode is :mod:`stewartd.interfaces.moog_endpoint`).

A simulator host streams poses (or leg lengths, or cueing inputs) at its own rate and sends
state commands; every datagram it sends that decodes is answered with one reply: the daemon's
state, the latched faults, the measured pose and leg lengths, and what became of that datagram
(accepted, or refused with a reason code). What a host can do to the daemon is bounded here:

- **who**: a datagram from an address (or source port) outside the allowlist (``[host]
  allow``, ``allow_ports``) is dropped by the kernel's socket filter before it is queued
  (:func:`udp_guard.attach_allowlist`), and by this endpoint again if it gets through
  (counted ``foreign``, never answered). With a host key (``[host] key_file``) every datagram
  must carry its tag (version 2): one that does not is counted ``unauthenticated`` and dropped
  unanswered. Without a key, on a loopback bind, the socket a datagram came from must belong
  to a user the daemon's permission model lets move the platform (the kernel's UDP table:
  :func:`udp_guard.socket_owners`, asked once a second per host at most, once a poll at
  most); a datagram from anyone else is counted ``not_permitted`` and dropped unanswered;
- **how much**: at most ``max_datagrams_per_cycle`` datagrams of admitted hosts are handled in
  one poll (a foreign or refused sender's do not count against them, up to ``MAX_READS``
  reads), and each one only while what is left of the poll's budget holds what a datagram
  has cost (a maximum that decays by datagram and by poll, within 5-500 us), the first of the
  poll included: the rest wait in the kernel's buffer for a later cycle;
- **what**: every datagram is decoded in full before anything acts on it
  (:func:`host_protocol.decode`: size, magic, version, checksum or tag, kind, finite values);
  a malformed one is counted and not answered (no reply to a datagram whose sender may be
  forged, and nothing bigger sent back than came in); a duplicate, reordered, late or
  far-ahead one is counted and answered with the reason
  (:class:`host_protocol.SequenceTracker`, ``LatenessMonitor``, both per host);
- **state**: per source address and port, at most ``max_hosts`` (the least recently heard
  from evicted), created only for a datagram that decoded, freed after ``forget_after_s`` of
  silence;
- what passes goes to the daemon's one dispatcher as the same command models the Unix socket
  hands it (``setpoint`` with ``interpolate``: a host stream is reached in straight lines over
  one host period), so a command means the same whichever way it arrives; a refusal becomes
  the reply's reason code. The dispatcher knows the peer is a host (``Peer.host``): which
  host owns the stream, and that no host clears an ESTOP or a stop fault, are its rules.

A host that goes quiet is the supervisor's: its ``host_timeout`` fades the platform to neutral
and latches (the dispatcher's ``setpoint`` keeps the host watched).

The endpoint knows nothing of the loop: what a reply reports comes from ``status_source``, a
callable the daemon gives (:class:`HostView`).
"""

from __future__ import annotations

import errno
import math
import socket
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from stewartd.interfaces import host_protocol as hp
from stewartd.interfaces import udp_guard
from stewartd.interfaces.endpoint import (
    Deferred,
    Endpoint,
    Handler,
    Peer,
    PollStats,
    new_client_id,
    uid_permission,
)
from stewartd.interfaces.messages import CommandRefused

#: the receive buffer: a second of a 500 Hz host's datagrams, so a stalled cycle loses none
RECEIVE_BUFFER_BYTES = 64 * 1024


@dataclass(frozen=True)
class HostView:
    """What every reply reports, from the daemon: the state's name (the loop's ``State``
    values), the latched fault codes (most severe first), the measured pose (m, rad) and leg
    lengths (m; NaN where not known)."""

    state: str
    faults: tuple[str, ...]
    pose: tuple[float, ...]
    leg_lengths_m: tuple[float, ...]
    reaction: str | None = None  #: the latched fault's reaction (``hold``, ..., ``estop``)


#: the dispatcher's refusal codes (CommandRefused.code) as the protocol's reasons
_REFUSAL_REASONS = {"refused": hp.Reason.WRONG_STATE, "rejected": hp.Reason.OUT_OF_WORKSPACE,
                    "not_permitted": hp.Reason.NOT_PERMITTED, "unsupported": hp.Reason.NOT_SUPPORTED,
                    "busy": hp.Reason.RATE_LIMITED, "not_owner": hp.Reason.NOT_OWNER}

#: reads in one poll at most, whoever sent them (a foreign or refused sender's included)
MAX_READS = 256
#: what a datagram is assumed to cost before one has been measured (s)
INITIAL_COST_S = 60e-6
#: how fast the measured cost's maximum decays, per datagram and per poll (a slow one is not
#: held for ever: a datagram waits at most some 50 polls for a budget that holds it)
COST_DECAY = 0.999
POLL_DECAY = 0.99
#: the cost estimate's bounds (s): a command that cost more (an engage's plan) is not held
#: against every datagram after it
MIN_COST_S, MAX_COST_S = 5e-6, 500e-6
#: a sender's owner, once looked up, is not asked about again for this long (ns), and so
#: many senders' verdicts are remembered at most
VERDICT_NS = 1_000_000_000
MAX_VERDICTS = 256


def is_loopback(address: str) -> bool:
    return address.startswith("127.")


@dataclass
class _Host:
    peer: Peer
    address: tuple[str, int]
    tracker: hp.SequenceTracker
    lateness: hp.LatenessMonitor
    last_ns: int = 0  #: when its last datagram arrived (monotonic ns)
    verified_ns: int = 0  #: when its socket's owner was last checked (loopback, no key)


class UdpHostEndpoint(Endpoint):
    """stewartd's UDP host protocol on ``(bind_address, port)``.

    ``key``: the host key's bytes (version 2, tagged datagrams only); without one, version 1 is
    taken and, on a loopback bind, each sender's socket owner must pass ``permits_uid`` (the
    daemon's permission model; root and the daemon's own user by default). ``allow_ports``:
    source ports allowed besides the addresses (empty: any)."""

    kind = "udp-host"

    def __init__(self, bind_address: str = "127.0.0.1", port: int = 7800,
                 allow: tuple[str, ...] = ("127.0.0.1",),
                 status_source: Callable[[], HostView] | None = None,
                 max_datagrams_per_cycle: int = 16, max_delay_s: float = 0.1,
                 interpolate: bool = True, *, key: bytes | None = None,
                 allow_ports: tuple[int, ...] = (),
                 permits_uid: Callable[[int], bool] | None = None, max_hosts: int = 8,
                 forget_after_s: float = 10.0):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            #: foreign datagrams dropped in the kernel, before they take the queue's room
            self.kernel_filter = udp_guard.attach_allowlist(self._sock, allow, allow_ports)
            self._sock.bind((bind_address, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.address = self._sock.getsockname()
        self.name = f"udp:{self.address[0]}:{self.address[1]}"
        self.allow = frozenset(allow)
        self.allow_ports = frozenset(allow_ports)
        self.max_datagrams = max_datagrams_per_cycle
        self.max_delay_s = max_delay_s
        self.interpolate = interpolate
        self.status_source = status_source
        self.key = key
        #: who may send, without a key: the owner of the sending socket, on loopback
        self.check_owner = key is None and is_loopback(self.address[0])
        self.permits_uid = permits_uid or uid_permission()  # root and the daemon's own user
        self.max_hosts = max_hosts
        self.forget_after_ns = int(forget_after_s * 1e9)
        self.counters = hp.HostCounters()
        self._hosts: OrderedDict[tuple[str, int], _Host] = OrderedDict()
        #: the owner look-ups: address -> (when, permitted, the owner's uid or -1)
        self._verdicts: OrderedDict[tuple[str, int], tuple[int, bool, int]] = OrderedDict()
        self._lookup_s = 0.0  # time spent in owner look-ups for the datagram being handled
        self._buf = bytearray(hp.MAX_DATAGRAM_BYTES + 1)  # one byte more: an oversized one shows
        self._handler: Handler | None = None
        self._on_internal_error = None
        self._reply_seq = 0
        self._cost_s = INITIAL_COST_S  # what a datagram costs, a decaying maximum
        self._lookup_done = False  # one owner look-up a poll at most
        self._next_sweep_ns = 0
        #: when the datagram being handled was read (the daemon's host-latency histogram)
        self.last_arrival_ns: int | None = None

    # -- Endpoint ------------------------------------------------------------------------------

    def set_handler(self, handler: Handler, *, on_internal_error=None, on_disconnect=None) -> None:
        self._handler = handler
        self._on_internal_error = on_internal_error

    @property
    def peers(self) -> list[Peer]:
        return [h.peer for h in self._hosts.values()]

    def is_connected(self, client_id: int) -> bool:
        return any(h.peer.client_id == client_id for h in self._hosts.values())

    def is_permitted(self, peer: Peer) -> bool:
        return True  # only admitted hosts become peers (allowlist, key or socket owner)

    def mark_busy(self, client_id: int, busy: bool) -> None:
        pass  # a datagram transport keeps no connection to time out

    def push(self, client_id: int, obj: Mapping) -> bool:
        return False  # no subscriptions over this transport (telemetry is the Unix socket's)

    def complete(self, deferred: Deferred, result: Mapping) -> bool:
        return self.is_connected(deferred.client_id or -1)  # the next reply shows the state

    def fail(self, deferred: Deferred, code: str, message: str, field: str | None = None) -> bool:
        return self.is_connected(deferred.client_id or -1)

    def close(self) -> None:
        self._sock.close()

    def discard_queued(self, limit: int = 100_000) -> int:
        """Drop what waits in the receive queue, unread (the daemon, as its loop starts: a
        host's datagrams queued while stewartd started are stale, and the first of them would
        set its lateness baseline seconds late). How many were dropped (``stale``)."""
        n = 0
        while n < limit:
            try:
                self._sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error from an earlier reply
                pass
            n += 1
        self.counters.stale += n
        return n

    @property
    def hosts(self) -> int:
        """How many hosts the endpoint keeps state for."""
        return len(self._hosts)

    # -- the work of one cycle -------------------------------------------------------------------

    def poll(self, budget_s: float) -> PollStats:
        stats = PollStats()
        perf = time.perf_counter
        t0 = perf()
        deadline = t0 + budget_s
        sock, buf = self._sock, self._buf
        handled = reads = 0
        self._lookup_done = False
        self._cost_s = max(MIN_COST_S, self._cost_s * POLL_DECAY)
        now_ns = time.monotonic_ns()
        if now_ns >= self._next_sweep_ns:
            self._forget_silent(now_ns)
        while handled < self.max_datagrams and reads < MAX_READS:
            start = perf()
            if start + self._cost_s > deadline:  # every datagram inside the budget, the first too
                break
            try:
                n, addr = sock.recvfrom_into(buf)
            except BlockingIOError:
                break
            except OSError as err:  # an ICMP error from an earlier reply: not this datagram's
                if err.errno in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    reads += 1
                    continue
                raise
            reads += 1
            self._lookup_s = 0.0
            stats.bytes_in += n
            self.counters.received += 1
            arrival = self.last_arrival_ns = time.monotonic_ns()
            host = self._hosts.get(addr)
            if host is None and not self._admissible(addr, arrival):
                continue  # counted: foreign or not permitted (never answered, costs a read)
            handled += 1
            try:
                self._datagram(memoryview(buf)[:n], addr, host, arrival, stats)
            except Exception as err:  # noqa: BLE001 - the request boundary: the loop never dies of it
                stats.internal_errors += 1
                self.counters.count_refused(hp.Reason.INTERNAL_ERROR)
                if self._on_internal_error is not None:
                    host = self._hosts.get(addr)
                    self._on_internal_error(self.name, err, host.peer if host else None)
            cost = min(perf() - start - self._lookup_s, MAX_COST_S)
            decayed = self._cost_s * COST_DECAY
            self._cost_s = cost if cost > decayed else decayed
        stats.elapsed_s = perf() - t0
        return stats

    def _admissible(self, addr, now_ns: int) -> bool:
        """A sender with no state yet: on the allowlist, and (loopback, no key) its socket's
        owner permitted. Counted where it is not."""
        if addr[0] not in self.allow or (self.allow_ports and addr[1] not in self.allow_ports):
            self.counters.foreign += 1
            return False
        if not self.check_owner:
            return True
        return self._owner_permitted(addr, now_ns)

    def _owner_permitted(self, addr, now_ns: int) -> bool:
        """Whether the socket behind ``addr`` belongs to permitted users only (every socket
        bound there: a shared port is refused if any of its owners is not permitted). The
        verdict is kept for a second; one look-up a poll at most (its time is not a
        datagram's cost: ``_lookup_s``)."""
        verdict = self._verdicts.get(addr)
        if verdict is not None and now_ns - verdict[0] < VERDICT_NS:
            ok = verdict[1]
        elif self._lookup_done:  # one look-up a poll: the rest wait (their datagrams dropped)
            self.counters.unverified += 1
            return False
        else:
            self._lookup_done = True
            t = time.perf_counter()
            uids = udp_guard.socket_owners(addr[0], addr[1])
            self._lookup_s += time.perf_counter() - t
            ok = bool(uids) and all(self.permits_uid(u) for u in uids)
            self._verdicts[addr] = (now_ns, ok, uids[0] if len(set(uids)) == 1 else -1)
            self._verdicts.move_to_end(addr)
            while len(self._verdicts) > MAX_VERDICTS:
                self._verdicts.popitem(last=False)
        if not ok:
            self.counters.not_permitted += 1
        return ok

    def _forget_silent(self, now_ns: int) -> None:
        """Free the state of hosts silent for ``forget_after_s`` (about once a second)."""
        self._next_sweep_ns = now_ns + 1_000_000_000
        limit = now_ns - self.forget_after_ns
        for addr in [a for a, h in self._hosts.items() if h.last_ns < limit]:
            del self._hosts[addr]
            self.counters.forgotten += 1

    def _new_host(self, addr, now_ns: int) -> _Host:
        while len(self._hosts) >= self.max_hosts:
            self._hosts.popitem(last=False)  # the least recently heard from
            self.counters.evicted += 1
        verdict = self._verdicts.get(addr)  # the socket's owner, where it was looked up
        peer = Peer(new_client_id(), pid=0, uid=verdict[2] if verdict else -1, gid=-1,
                    endpoint=self.name, host=True, address=f"{addr[0]}:{addr[1]}")
        host = self._hosts[addr] = _Host(peer, addr, hp.SequenceTracker(),
                                         hp.LatenessMonitor(self.max_delay_s), now_ns, now_ns)
        return host

    def _seen(self, addr, host: _Host | None, now_ns: int) -> _Host | None:
        """The host of a datagram that decoded: created, or marked as heard from (and, loopback
        without a key, its owner checked again once a second). None: refused (counted)."""
        if host is None:
            return self._new_host(addr, now_ns)
        if self.check_owner and now_ns - host.verified_ns > VERDICT_NS and not self._lookup_done:
            if not self._owner_permitted(addr, now_ns):
                del self._hosts[addr]  # its socket changed hands: forgotten
                return None
            host.verified_ns = now_ns
        host.last_ns = now_ns
        self._hosts.move_to_end(addr)
        return host

    def _datagram(self, data, addr, host: _Host | None, arrival_ns: int, stats: PollStats) -> None:
        stats.requests += 1
        try:
            packet = hp.decode(data, self.key, self.key is not None)
        except hp.HostProtocolError as err:  # not answered: its sender may be forged
            self.counters.count_malformed(err.reason)
            stats.errors += 1
            return
        host = self._seen(addr, host, arrival_ns)
        if host is None:
            return
        arrival = host.tracker.classify(packet.sequence)
        if not self.counters.count_arrival(arrival, host.tracker.lost):
            reason = hp.Reason.DUPLICATE if arrival is hp.Arrival.DUPLICATE else hp.Reason.REORDERED
            self._refuse(host, packet, reason, stats)
            return
        if arrival is hp.Arrival.RESTART:
            host.lateness.reset()  # a new count: its clock may have begun again too
        timing = host.lateness.classify(packet.timestamp_ns, arrival_ns)
        if timing is hp.Timing.LATE:
            self.counters.late += 1
            self._refuse(host, packet, hp.Reason.LATE, stats)
            return
        if timing is hp.Timing.AHEAD:
            self.counters.ahead += 1
            self._refuse(host, packet, hp.Reason.AHEAD, stats)
            return
        if timing is hp.Timing.REBASED:
            self.counters.rebased += 1
        if packet.kind is hp.Kind.STATUS:
            self.counters.accepted += 1
            self._reply(host, packet.sequence, packet.kind, hp.Status.ACCEPTED, hp.Reason.NONE,
                        packet.timestamp_ns, stats)
            return
        try:
            command = hp.to_command(packet, interpolate=self.interpolate)
        except hp.HostProtocolError as err:  # a finite value no command takes: a refusal
            self._refuse(host, packet, err.reason, stats)
            return
        if command is None:
            self._refuse(host, packet, hp.Reason.NOT_SUPPORTED, stats)
            return
        name, model = command
        assert self._handler is not None  # set_handler comes before serving
        try:
            self._handler(name, model, host.peer)
        except CommandRefused as err:
            self._refuse(host, packet, _REFUSAL_REASONS.get(err.code, hp.Reason.REFUSED), stats)
            return
        self.counters.accepted += 1
        self._reply(host, packet.sequence, packet.kind, hp.Status.ACCEPTED, hp.Reason.NONE,
                    packet.timestamp_ns, stats)

    def _refuse(self, host: _Host, packet: hp.Packet, reason: hp.Reason, stats: PollStats) -> None:
        self.counters.count_refused(reason)
        stats.errors += 1
        self._reply(host, packet.sequence, packet.kind, hp.Status.REFUSED, reason,
                    packet.timestamp_ns, stats)

    def _reply(self, host: _Host, answered: int | None, kind: int, status: hp.Status,
               reason: hp.Reason, host_ts: int, stats: PollStats) -> None:
        view = self.status_source() if self.status_source is not None else None
        self._reply_seq = (self._reply_seq + 1) & 0xFFFFFFFF
        nan6 = (math.nan,) * 6
        reply = hp.Reply(
            sequence=self._reply_seq, timestamp_ns=time.monotonic_ns(), answered_sequence=answered,
            answered_kind=int(kind), status=status, reason=reason, host_timestamp_ns=host_ts,
            state=view.state if view else "OFF", faults=view.faults if view else (),
            most_severe=(view.faults[0] if view and view.faults else None),
            pose=view.pose if view else nan6, leg_lengths_m=view.leg_lengths_m if view else nan6)
        data = hp.encode_reply(reply, self.key)
        try:
            self._sock.sendto(data, host.address)
        except OSError:
            return  # a full buffer or a gone host: the next datagram is answered again
        self.counters.replies += 1
        stats.bytes_out += len(data)
