"""The Unix-socket endpoint: the daemon's command server, polled in the loop's slack.

The server in the control loop
------------------------------
The daemon's 1 kHz loop calls :meth:`CommandServer.poll` once per cycle in its slack. Nothing in
it blocks: the sockets are non-blocking, readiness comes from a zero-timeout ``select``, and the
work of one poll is bounded:

- accepting: at most ``_ACCEPTS_PER_POLL`` connections;
- reading: one ``recv`` of at most ``io_chunk_bytes`` per client, at most 256 KiB in all
  (starting with a different client each poll), and none for a client that
  already holds a full frame's worth of undispatched bytes (so a client that floods requests
  is held back by the kernel's socket buffer, not by our memory);
- dispatching: at most ``max_requests_per_poll`` requests in all, taken round-robin over the
  clients (a flooder cannot starve the others; each client's requests keep their order), and
  none once ``budget_s`` is used (``time.perf_counter``). Frames are decoded only when they
  are dispatched, so the undispatched ones cost nothing per poll. Dispatching overruns the
  budget by at most the cost of one request, which ``max_frame_bytes`` bounds (plus the
  handler's own);
- writing: one ``send`` of at most ``io_chunk_bytes`` per client. A client whose unsent
  output would exceed ``max_outbuf_bytes`` is dropped: one that never reads cannot grow memory.

Reading and writing are bounded by bytes rather than by the clock (a few tens of microseconds
for 16 clients). A connection the server closes (after a bad frame) and one whose peer shut
down its sending side get their remaining replies first, for at most ``_LINGER_S``.

A client's mistake never propagates out of :meth:`~CommandServer.poll`: a bad frame is refused
and that connection closed, a bad request is refused, a handler's exception becomes an
``internal_error`` reply; :meth:`CommandServer._serve` is the request boundary, where any
exception at all ends as such a reply (and the connection closed) and the daemon goes on. The
server is not thread-safe: call it from the loop's thread only.


Connections
-----------
At most ``max_clients`` connections are served (16), of which the last quarter (at most 4)
only for peers permitted to move the platform, and at most ``max_clients_per_uid`` (8) for one
uid. A connection with no request for ``idle_timeout_s`` (and no subscription or answer
pending) is closed (``idle_timeout``), and one whose frame does not arrive whole within
``frame_timeout_s`` of its first byte (``slow_client``). A connection over these limits is not
refused at once: it goes to the *safety lane*, where one ``stop`` or ``estop`` is served (in the
poll that accepts it, outside the request budget: its frame usually comes with the connect) and
anything else is refused with ``too_many_clients``; it is closed after its one reply, or after
``lane_timeout_s`` (an id-less ``too_many_clients`` says so, after the reply), and the lane
holds at most ``max_lane_clients``, the oldest making room for
a new one. So no number of idle, slow or flooding clients can keep a ``stop`` or ``estop`` from
any user of the socket from being served.


Permission
----------
Anyone who can open the socket (its mode and group, 0660 by default) may ask for status, faults
and telemetry, and may always ``stop`` and ``estop``: a safety command is never refused for
permission. A command that moves the platform (its model's ``moves`` is true) is refused with
``permission_denied`` unless the peer is root, the daemon's own uid, in ``permitted_uids``, or
has a group in ``permitted_gids``. The peer's uid, gid and pid come from ``SO_PEERCRED`` at
accept, its supplementary groups from ``SO_PEERGROUPS`` (Linux >= 4.13; without it, only the
primary gid counts).
"""


from __future__ import annotations

import errno
import grp
import math
import os
import select
import selectors
import socket
import stat
import struct
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from stewartd.errors import StewartdError
from stewartd.interfaces.endpoint import (
    Deferred,
    Endpoint,
    Handler,
    Peer,
    PollStats,
    new_client_id,
)
from stewartd.interfaces.framing import (
    BadFrame,
    FrameDecoder,
    FrameTooLarge,
    Limits,
    encode_frame,
    frame_bytes,
)
from stewartd.interfaces.messages import (
    COMMANDS,
    CommandRefused,
    Encoded,
    RequestError,
    _encoded_reply,
    error_reply,
    ok_reply,
    parse_request,
)


class ServerSetupError(StewartdError, ValueError):
    """Raised by :class:`CommandServer` for arguments it cannot work with: a socket path too long
    for ``AF_UNIX``, an unknown group, a limit that is not positive."""


class SocketInUse(StewartdError, FileExistsError):
    """Raised by :class:`CommandServer` when its path exists and is not a socket (nothing is
    removed), or when another process is listening on the socket there."""


class ServerClosedError(StewartdError, RuntimeError):
    """Raised by :meth:`CommandServer.poll` and :meth:`CommandServer.push` after
    :meth:`CommandServer.close`."""



# ---------------------------------------------------------------------------------------------
# Server

_ACCEPTS_PER_POLL = 8
_BACKLOG = 64
_LINGER_S = 1.0  # a connection being closed gets this long to take its last replies
_EXPIRY_EVERY_S = 0.05  # how often the connection timeouts are looked at
_READ_BYTES_PER_POLL = 256 * 1024  # bytes received in one poll, over all clients
_WRITE_BYTES_PER_POLL = 256 * 1024  # bytes sent in one poll, over all clients
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59 if sys.platform.startswith("linux") else None)
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux
#: what a connection in the safety lane may send: one small stop or estop
_LANE_LIMITS = Limits(max_frame_bytes=512)


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: Peer
    decoder: FrameDecoder
    lane: bool = False  # over the limits: one stop or estop, within the lane timeout, then closed
    outbuf: bytearray = field(default_factory=bytearray)
    eof: bool = False  # the peer shut down its sending side: dispatch what is buffered, then close
    closing: str = ""  # "dropped" or "disconnected": no more reading or dispatching; close (and
    #                    count it so) once the output is sent
    close_by: float = math.inf  # perf_counter deadline of a closing client
    dead: bool = False
    last_active: float = 0.0  # perf_counter of the last request dispatched or message sent
    partial_since: float = math.inf  # when the frame at the head of the buffer began
    deadline: float = math.inf  # a lane client's last moment
    deferred: int = 0  # requests whose answers are still to come
    busy: bool = False  # the daemon keeps it (a subscription): never idle
    why: str = ""  # a lane client: why it is over the limits


def _peer_credentials(sock: socket.socket, client_id: int, endpoint: str) -> Peer:
    try:
        # struct ucred: pid_t pid; uid_t uid; gid_t gid (uid_t and gid_t are unsigned)
        pid, uid, gid = struct.unpack(
            "=iII", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    except (AttributeError, OSError):  # not Linux: nobody is known, so nobody is permitted
        return Peer(client_id, pid=-1, uid=-1, gid=-1, endpoint=endpoint)
    groups: frozenset[int] = frozenset()
    if _SO_PEERGROUPS is not None:
        for buflen in (4 * 256, 4 * 65536):
            try:
                raw = sock.getsockopt(socket.SOL_SOCKET, _SO_PEERGROUPS, buflen)
            except OSError as err:
                if err.errno == errno.ERANGE:
                    continue
                break
            groups = frozenset(struct.unpack(f"={len(raw) // 4}I", raw[: len(raw) // 4 * 4]))
            break
    return Peer(client_id, pid=pid, uid=uid, gid=gid, groups=groups, endpoint=endpoint)


def _peer_gone(sock: socket.socket) -> bool:
    """Whether the peer closed the connection (POLLHUP), rather than only shutting down its
    sending side (then it still reads: POLLIN at EOF, no POLLHUP)."""
    p = select.poll()
    p.register(sock, select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _fd, ev in p.poll(0))


def _listening(path: str) -> bool:
    """Whether a process accepts connections on the socket at ``path`` (a short, blocking
    connect: only at construction, never in the loop)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        return False
    except FileNotFoundError:
        return False
    except OSError:
        return True  # cannot tell (backlog full, no permission): do not take it over
    finally:
        probe.close()
    return True


class CommandServer(Endpoint):
    """The daemon's command socket, served one bounded, non-blocking :meth:`poll` at a time.

    ``handler(cmd, args, peer) -> dict`` runs a validated request and returns its result (a map;
    ``None`` counts as an empty one); it may raise :class:`CommandRefused`. Any other exception
    becomes an ``internal_error`` reply that says nothing of the exception (it is passed to
    ``on_internal_error(cmd, exc, peer)`` when given, for the daemon's log).
    ``on_disconnect(client_id)`` is called when a connection is gone (the daemon drops what it
    kept for it). See the module docstring for the bounds of a poll, the connection limits and
    the permission rule; ``allow_own_uid`` and ``allow_root`` exist so that tests can take the
    daemon's own uid and root out of that rule.
    """

    kind = "unix"

    def __init__(self, path: str | os.PathLike,
                 handler: Handler, *,
                 mode: int = 0o660, group: str | None = None, max_frame_bytes: int = 65536,
                 max_frame_bytes_readonly: int = 4096,
                 max_clients: int = 16, max_clients_per_uid: int = 8, reserved_clients: int | None = None,
                 max_lane_clients: int = 32, lane_timeout_s: float = 1.0,
                 idle_timeout_s: float = 300.0, frame_timeout_s: float = 2.0,
                 max_requests_per_poll: int = 8,
                 max_outbuf_bytes: int = 1 << 20, permitted_uids: set[int] | None = None,
                 permitted_gids: set[int] | None = None, allow_own_uid: bool = True,
                 allow_root: bool = True, io_chunk_bytes: int = 65536,
                 on_internal_error: Callable[[str, BaseException, Peer | None], None] | None = None,
                 on_disconnect: Callable[[int], None] | None = None):
        self.path = os.fspath(path)
        self.name = f"unix:{self.path}"
        for name, value in (("max_frame_bytes", max_frame_bytes),
                            ("max_frame_bytes_readonly", max_frame_bytes_readonly),
                            ("max_clients", max_clients),
                            ("max_clients_per_uid", max_clients_per_uid),
                            ("max_lane_clients", max_lane_clients),
                            ("max_requests_per_poll", max_requests_per_poll),
                            ("max_outbuf_bytes", max_outbuf_bytes),
                            ("io_chunk_bytes", io_chunk_bytes)):
            if type(value) is not int or value <= 0:
                raise ServerSetupError(f"{name} must be a positive integer, got {value!r}")
        if reserved_clients is None:  # a quarter of the slots, at most 4
            reserved_clients = min(4, max_clients // 4)
        if type(reserved_clients) is not int or not 0 <= reserved_clients < max_clients:
            raise ServerSetupError(f"reserved_clients must be an integer in [0, max_clients), "
                                   f"got {reserved_clients!r}")
        for name, seconds in (("lane_timeout_s", lane_timeout_s),
                              ("idle_timeout_s", idle_timeout_s),
                              ("frame_timeout_s", frame_timeout_s)):
            if not (isinstance(seconds, (int, float)) and seconds > 0):
                raise ServerSetupError(f"{name} must be a positive time, got {seconds!r}")
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise ServerSetupError(f"socket path {self.path} is longer than the {_SUN_PATH_MAX} "
                                   "bytes an AF_UNIX address holds")
        gid = self._group_id(group) if group is not None else None
        self._handler = handler
        self._on_internal_error = on_internal_error
        self._on_disconnect = on_disconnect
        self.max_frame_bytes = max_frame_bytes
        self.max_frame_bytes_readonly = min(max_frame_bytes_readonly, max_frame_bytes)
        self.max_clients = max_clients
        self.max_clients_per_uid = max_clients_per_uid
        self.reserved_clients = reserved_clients
        self.max_lane_clients = max_lane_clients
        self.lane_timeout_s = float(lane_timeout_s)
        self.idle_timeout_s = float(idle_timeout_s)
        self.frame_timeout_s = float(frame_timeout_s)
        self.max_requests_per_poll = max_requests_per_poll
        self.max_outbuf_bytes = max_outbuf_bytes
        self.io_chunk_bytes = io_chunk_bytes
        self.permitted_uids = frozenset(permitted_uids or ())
        self.permitted_gids = frozenset(permitted_gids or ())
        self.allow_own_uid = allow_own_uid
        self.allow_root = allow_root
        self._limits = Limits(max_frame_bytes=max_frame_bytes)
        self._limits_readonly = Limits(max_frame_bytes=self.max_frame_bytes_readonly)
        self._own_uid = os.getuid()
        self._clients: dict[int, _Client] = {}
        self._rotation = 0
        self._turn = 0  # the phase whose first item may overrun the budget this poll
        self._carry = PollStats()  # what push() did between polls, reported by the next poll
        self._next_expiry = 0.0
        self._incidents = 0
        self._closed = False

        self._remove_stale(self.path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(self.path)
            try:
                # Mode and group before listen(): until then a connect is refused, so nobody
                # slips in under the umask's mode.
                os.chmod(self.path, mode)
                if gid is not None:
                    os.chown(self.path, -1, gid)
                st = os.lstat(self.path)
                self._inode = (st.st_dev, st.st_ino)
                listener.listen(_BACKLOG)
                listener.setblocking(False)
            except BaseException:
                os.unlink(self.path)
                raise
        except BaseException:
            listener.close()
            raise
        self._listener = listener
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, None)

    # -- setup ---------------------------------------------------------------------------------

    @staticmethod
    def _group_id(group: str) -> int:
        try:
            return grp.getgrnam(group).gr_gid
        except KeyError:
            if group.isdigit():
                return int(group)
            raise ServerSetupError(f"unknown group {group!r} for the command socket") from None

    @staticmethod
    def _remove_stale(path: str) -> None:
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SocketInUse(f"{path} exists and is not a socket; refusing to replace it")
        if _listening(path):
            raise SocketInUse(f"another process is listening on {path} "
                              "(is stewartd already running?)")
        os.unlink(path)

    def set_handler(self, handler: Handler, *,
                    on_internal_error=None, on_disconnect=None) -> None:
        """Replace the handler and its callbacks (the daemon takes its socket before it builds
        the loop, and answers ``starting`` until then)."""
        self._handler = handler
        self._on_internal_error = on_internal_error
        self._on_disconnect = on_disconnect

    # -- public --------------------------------------------------------------------------------

    @property
    def peers(self) -> list[Peer]:
        """The connected peers (those being closed and those in the safety lane included)."""
        return [client.peer for client in self._clients.values()]

    def is_connected(self, client_id: int) -> bool:
        """Whether ``client_id`` is connected and may still receive messages."""
        client = self._clients.get(client_id)
        return client is not None and not client.closing

    def is_permitted(self, peer: Peer) -> bool:
        """Whether ``peer`` may run a command that moves the platform."""
        if self.allow_root and peer.uid == 0:
            return True
        if self.allow_own_uid and peer.uid == self._own_uid:
            return True
        if peer.uid in self.permitted_uids:
            return True
        return bool(({peer.gid} | peer.groups) & self.permitted_gids)

    def mark_busy(self, client_id: int, busy: bool) -> None:
        """A connection the daemon serves on its own (a telemetry subscription) is never closed
        for idling while ``busy``."""
        client = self._clients.get(client_id)
        if client is not None:
            client.busy = busy

    def push(self, client_id: int, obj: Mapping) -> bool:
        """Queue an unsolicited message (a map without ``"id"``) for a client; it goes out with
        the next poll's writes. Returns False when the client is gone (a subscription can then be
        dropped); a client whose output overflows is dropped here too. A value msgpack cannot
        carry raises ``TypeError`` (the caller's bug, not the client's)."""
        if "id" in obj:
            raise ValueError("a pushed message must not carry 'id' (that marks a reply)")
        return self._push(client_id, lambda: encode_frame(obj))

    def push_payload(self, client_id: int, payload: bytes) -> bool:
        """:meth:`push` of a message encoded already (msgpack of a map without ``"id"``: the
        loop's telemetry, relayed by the front-end process)."""
        return self._push(client_id, lambda: frame_bytes(payload))

    def _push(self, client_id: int, make_frame) -> bool:
        if self._closed:
            raise ServerClosedError("the command server is closed")
        client = self._clients.get(client_id)
        if client is None or client.closing:
            return False
        self._enqueue(client, make_frame(), self._carry)
        return not client.dead

    def complete(self, deferred: Deferred, result: Mapping | Encoded) -> bool:
        """Send the reply a handler deferred (a map, or one already encoded); False when its
        client has gone."""
        if isinstance(result, Encoded):
            return self._send_deferred(deferred, lambda rid: _encoded_reply(rid, result))
        return self._send_deferred(deferred, lambda rid: encode_frame(ok_reply(rid, result)))

    def fail(self, deferred: Deferred, code: str, message: str, field: str | None = None) -> bool:
        """Send the refusal of a request whose handler deferred its answer."""
        return self._send_deferred(deferred, lambda rid: encode_frame(
            error_reply(rid, code, message, field)))

    def _send_deferred(self, deferred: Deferred, make_frame: Callable[[int], bytes]) -> bool:
        """Send make_frame(the request's id) to the client that deferred it."""
        if self._closed:
            raise ServerClosedError("the command server is closed")
        client = None if deferred.client_id is None else self._clients.get(deferred.client_id)
        if client is None or client.closing or deferred.request_id is None:
            return False
        client.deferred = max(0, client.deferred - 1)
        client.last_active = time.perf_counter()
        self._enqueue(client, make_frame(deferred.request_id), self._carry)
        if client.lane:  # its one stop or estop is answered
            self._close_lane(client, self._carry)
        return not client.dead

    def fileno(self) -> int:
        """A descriptor that is readable when the server has something to accept or read
        (its selector's), for a process that serves nothing else to block on."""
        return self._selector.fileno()

    @property
    def has_output(self) -> bool:
        """Whether some connection has replies still to send (a blocking waiter should come
        back soon to write them)."""
        return any(c.outbuf or c.closing for c in self._clients.values())

    def poll(self, budget_s: float) -> PollStats:
        """Accept, read, dispatch and write, never blocking, within ``budget_s``: each phase
        stops when the budget is used. So that the socket always moves on, one phase in turn
        (read, dispatch, write; a poll after another) does its first item even past the budget,
        and a stop or estop in the safety lane is always served: the overrun is at most one
        read, one request or one write, and the lane's one stop (each phase's guarantee comes
        every third poll at worst).
        Returns what it did. Nothing a client sends makes it raise (a failure inside is logged
        through ``on_internal_error``)."""
        if self._closed:
            raise ServerClosedError("the command server is closed")
        clock = time.perf_counter
        start = clock()
        deadline = start + budget_s
        stats, self._carry = self._carry, PollStats()
        turn = self._turn = (self._turn + 1) % 3  # the phase that may overrun: 0 read, 1 dispatch, 2 write
        try:
            events = self._selector.select(0)
            readable = []
            listener_ready = False
            for key, _mask in events:
                if key.data is None:
                    listener_ready = True
                else:
                    readable.append(key.data)
            if listener_ready:  # a new client may have sent already: its stop is read now
                readable.extend(self._accept(stats, start, deadline))
            if len(readable) > 1:  # the read budget goes round the clients
                k = self._rotation % len(readable)
                readable = readable[k:] + readable[:k]
            first = turn == 0
            for client in readable:
                if not first and (stats.bytes_in >= _READ_BYTES_PER_POLL or clock() >= deadline):
                    break  # the rest stays readable for the next poll
                if not client.dead:
                    self._read(client, stats, start)
                    first = False
            self._dispatch(deadline, stats, guaranteed=turn == 1)
            if start >= self._next_expiry:
                self._next_expiry = start + _EXPIRY_EVERY_S
                self._expire(start, stats)
            clients = list(self._clients.values())
            if len(clients) > 1:
                k = self._rotation % len(clients)
                clients = clients[k:] + clients[:k]
            sent_before = stats.bytes_out
            for i, client in enumerate(clients):
                if (i or turn != 2) and (stats.bytes_out - sent_before >= _WRITE_BYTES_PER_POLL
                                         or clock() >= deadline):
                    # the rest waits for the next poll; only closing clients still get closed
                    for other in clients[i:]:
                        if other.closing and not other.outbuf and not other.dead:
                            self._forget(other, stats, other.closing)
                    break
                self._write(client, stats)
        except Exception as exc:  # a bug of ours: logged, and serving goes on next poll
            stats.internal_errors += 1
            self._report(None, exc, None)
        stats.elapsed_s = clock() - start
        return stats

    def close(self) -> None:
        """Close every connection and the listening socket, and remove the socket file (when it
        is still the one this server made)."""
        if self._closed:
            return
        self._closed = True
        for client in list(self._clients.values()):
            self._forget(client, self._carry, "disconnected")
        self._selector.close()
        self._listener.close()
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    def __enter__(self) -> CommandServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- phases --------------------------------------------------------------------------------

    def _admission(self, peer: Peer) -> str | None:
        """None when ``peer`` gets a regular slot, else why not (it goes to the safety lane)."""
        regular = [c for c in self._clients.values() if not c.lane and not c.dead]
        permitted = self.is_permitted(peer)
        room = self.max_clients if permitted else self.max_clients - self.reserved_clients
        if len(regular) >= room:
            return (f"stewartd serves at most {self.max_clients} connections"
                    + ("" if permitted else f" ({self.reserved_clients} of them kept for users "
                       "permitted to move the platform)"))
        if sum(1 for c in regular if c.peer.uid == peer.uid) >= self.max_clients_per_uid:
            return f"uid {peer.uid} already has {self.max_clients_per_uid} connections"
        return None

    def _accept(self, stats: PollStats, now: float, deadline: float = math.inf) -> list[_Client]:
        accepted: list[_Client] = []
        for _ in range(_ACCEPTS_PER_POLL):
            if time.perf_counter() >= deadline:
                break  # the rest wait in the backlog for the next poll
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNABORTED, EMFILE...: nothing to do for it this poll
                break
            sock.setblocking(False)
            client_id = new_client_id()
            peer = _peer_credentials(sock, client_id, self.name)
            why = self._admission(peer)
            if why is None:
                limits = self._limits if self.is_permitted(peer) else self._limits_readonly
                client = _Client(sock, peer, FrameDecoder(limits.max_frame_bytes, limits),
                                 last_active=now)
                stats.accepted += 1
            else:
                # Over the limits: this connection may still stop or estop, once, at once
                # (its frame usually comes with the connect). The lane holds a bounded number;
                # the oldest makes room for a new one.
                lane = [c for c in self._clients.values() if c.lane and not c.closing]
                if len(lane) >= self.max_lane_clients:
                    oldest = min(lane, key=lambda c: c.deadline)
                    self._refuse_lane(oldest, "too_many_clients", oldest.why, stats)
                client = _Client(sock, peer, FrameDecoder(_LANE_LIMITS.max_frame_bytes, _LANE_LIMITS),
                                 lane=True, last_active=now, deadline=now + self.lane_timeout_s)
                client.why = why
                stats.laned += 1
            self._clients[client_id] = client
            self._selector.register(sock, selectors.EVENT_READ, client)
            accepted.append(client)
        return accepted

    def _read(self, client: _Client, stats: PollStats, now: float) -> None:
        # Hold back a client that has a full frame's worth of undispatched bytes: the rest waits
        # in the kernel, and the client's own send blocks.
        decoder = client.decoder
        if client.eof or client.closing or decoder.buffered >= decoder.max_frame_bytes + 4:
            return
        try:
            data = client.sock.recv(self.io_chunk_bytes)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # ECONNRESET: the peer is gone, and so is whatever it would have read
            self._forget(client, stats, "disconnected")
            return
        if not data:
            client.eof = True
            return
        stats.bytes_in += len(data)
        if not decoder.buffered:
            client.partial_since = now
        decoder.append(data)

    def _dispatch(self, deadline: float, stats: PollStats, guaranteed: bool = True) -> None:
        clients = list(self._clients.values())
        if not clients:
            return
        # the safety lane first (stop and estop are cheap), at least one a poll
        served = 0
        for client in clients:
            if client.lane and not client.dead and not client.closing and not client.deferred:
                if served and time.perf_counter() >= deadline:
                    break
                if client.decoder.buffered:
                    served += 1
                self._serve(client, stats)
        self._rotation = (self._rotation + 1) % len(clients)
        ready = [c for c in clients[self._rotation:] + clients[:self._rotation] if not c.lane]
        regular = 0 if guaranteed else 1  # one request even past the budget, on its turn
        while ready:
            still_ready = []
            for client in ready:
                if stats.requests >= self.max_requests_per_poll or (
                        regular and time.perf_counter() >= deadline):
                    return
                if client.dead or client.closing:
                    continue
                if self._serve(client, stats):
                    regular += 1
                    still_ready.append(client)
            ready = still_ready

    def _serve(self, client: _Client, stats: PollStats) -> bool:
        """Decode and answer the client's next frame; whether it had one. The request boundary:
        nothing raised here reaches the poll."""
        try:
            try:
                obj = client.decoder.next_frame()
            except FrameTooLarge as err:
                self._refuse_stream(client, "frame_too_large", str(err), stats)
                return False
            except BadFrame as err:
                self._refuse_stream(client, "bad_frame", str(err), stats)
                return False
            if obj is None:
                # all it sent is answered (a partial frame is discarded); a client that only
                # shut down its sending side still gets the answers to come, one that closed
                # the connection does not (a planned move is then not started for nobody)
                if client.eof and (not client.deferred or _peer_gone(client.sock)):
                    self._start_closing(client, "disconnected")
                return False
            now = time.perf_counter()
            client.last_active = now
            client.partial_since = now if client.decoder.buffered else math.inf
            stats.requests += 1
            if client.lane:
                frame = self._answer_lane(client, obj, stats)
                if client.deferred:  # answered later (relayed to the loop): closed after it
                    return False
                self._enqueue(client, frame, stats)
                self._close_lane(client, stats)
                return False
            self._enqueue(client, self._answer(client, obj, stats), stats)
            return True
        except Exception as exc:  # noqa: BLE001 (the last resort: the loop must not die of a request)
            stats.internal_errors += 1
            stats.errors += 1
            incident = self._report(None, exc, client.peer)
            if not client.dead:
                self._enqueue(client, encode_frame(error_reply(
                    None, "internal_error", f"stewartd could not handle this connection's "
                    f"request (incident {incident}; the daemon's log has the details)")), stats)
                self._start_closing(client, "dropped")
            return False

    def _close_lane(self, client: _Client, stats: PollStats) -> None:
        """A lane connection has its one answer: say why nothing more is read, and close it."""
        self._enqueue(client, encode_frame(error_reply(
            None, "too_many_clients", f"{client.why}: this connection was served one "
            "stop or estop and is closed")), stats)
        self._start_closing(client, "dropped")

    def _answer_lane(self, client: _Client, obj: dict, stats: PollStats) -> bytes:
        """A connection over the limits: a stop or an estop is served, anything else refused."""
        cmd = obj.get("cmd")
        model = COMMANDS.get(cmd) if isinstance(cmd, str) else None
        if model is not None and model.safety:
            return self._answer(client, obj, stats)
        stats.rejected += 1
        stats.errors += 1
        rid = obj.get("id")
        return encode_frame(error_reply(
            rid if type(rid) is int and rid >= 0 else None, "too_many_clients",
            f"{client.why}; try again later (over the limits a connection may still send one "
            "stop or estop)"))

    def _report(self, cmd: str | None, exc: BaseException, peer: Peer | None) -> int:
        """Pass an exception to ``on_internal_error``; returns an incident number for the reply."""
        self._incidents += 1
        if self._on_internal_error is not None:
            try:
                self._on_internal_error(cmd or "-", exc, peer)
            except Exception:  # noqa: BLE001 (a broken logger must not take the server down)
                pass
        return self._incidents

    def _answer(self, client: _Client, obj: dict, stats: PollStats) -> bytes:
        """The encoded reply to one decoded request; never raises for the client's sake."""
        try:
            request_id, cmd, args = parse_request(obj)
        except RequestError as err:
            stats.errors += 1
            return encode_frame(error_reply(err.request_id, err.code, err.message, err.field))
        model = type(args)
        if client.decoder.last_length > model.max_bytes:
            stats.errors += 1
            return encode_frame(error_reply(
                request_id, "bad_request", f"a {cmd} request is at most {model.max_bytes} bytes; "
                f"this one is {client.decoder.last_length}"))
        peer = client.peer
        if args.needs_permission() and not self.is_permitted(peer):
            stats.errors += 1
            open_to_all = ", ".join(name for name, m in COMMANDS.items() if not m.moves)
            what = "stats --reset wipes the loop's record" if cmd == "stats" else f"{cmd} moves the platform"
            return encode_frame(error_reply(
                request_id, "permission_denied",
                f"{what}, and uid {peer.uid} (gid {peer.gid}) is not permitted "
                f"to move it ({open_to_all} are open to every user of the socket)"))
        try:
            result = self._handler(cmd, args, peer)
            if isinstance(result, Deferred):  # answered later by complete() or fail()
                result.client_id, result.request_id, result.cmd = peer.client_id, request_id, cmd
                result.endpoint = self.name
                client.deferred += 1
                return b""
            if isinstance(result, Encoded):
                frame = _encoded_reply(request_id, result)
                if len(frame) > self.max_outbuf_bytes:
                    raise ValueError(f"the reply to {cmd} is {len(frame)} bytes, over the "
                                     f"{self.max_outbuf_bytes}-byte output limit")
                return frame
            if result is None:
                result = {}
            if not isinstance(result, Mapping):
                raise TypeError(f"the {cmd} handler returned a {type(result).__name__}, not a map")
            frame = encode_frame(ok_reply(request_id, result))
            if len(frame) > self.max_outbuf_bytes:
                raise ValueError(f"the reply to {cmd} is {len(frame)} bytes, over the "
                                 f"{self.max_outbuf_bytes}-byte output limit")
            return frame
        except CommandRefused as err:
            stats.errors += 1
            return encode_frame(error_reply(request_id, str(err.code), str(err.message),
                                            err.field))
        except Exception as exc:  # noqa: BLE001 (the loop must not die of a request)
            stats.errors += 1
            stats.internal_errors += 1
            incident = self._report(cmd, exc, peer)
            return encode_frame(error_reply(
                request_id, "internal_error",
                f"stewartd failed on {cmd} (incident {incident}; the daemon's log has the "
                "details); nothing was changed by this request"))

    def _expire(self, now: float, stats: PollStats) -> None:
        """Close connections that idle, dribble a frame, or wait in the lane too long."""
        for client in list(self._clients.values()):
            if client.dead or client.closing:
                continue
            if client.lane:
                if now >= client.deadline:
                    self._refuse_lane(client, "too_many_clients", client.why, stats)
                continue
            if client.eof and client.deferred and _peer_gone(client.sock):
                self._start_closing(client, "disconnected")  # it left while it waited
            elif now - client.partial_since > self.frame_timeout_s:
                stats.timeouts += 1
                self._refuse_stream(client, "slow_client", f"a frame must arrive whole within "
                                    f"{self.frame_timeout_s:g} s", stats)
            elif (not client.busy and not client.deferred and not client.outbuf
                  and now - client.last_active > self.idle_timeout_s):
                stats.timeouts += 1
                self._refuse_stream(client, "idle_timeout", f"no request for "
                                    f"{self.idle_timeout_s:g} s: connection closed", stats)

    def _refuse_lane(self, client: _Client, code: str, why: str, stats: PollStats) -> None:
        stats.rejected += 1
        stats.errors += 1
        self._enqueue(client, encode_frame(error_reply(
            None, code, f"{why}; try again later (over the limits a connection may still send "
            "one stop or estop, at once)")), stats)
        self._start_closing(client, "dropped")

    def _write(self, client: _Client, stats: PollStats) -> None:
        if client.outbuf and not client.dead:
            self._flush(client, stats)
        if client.dead or not client.closing:
            return
        if not client.outbuf:
            self._forget(client, stats, client.closing)
        elif time.perf_counter() >= client.close_by:  # it does not take its last replies
            self._forget(client, stats, "dropped")

    # -- helpers -------------------------------------------------------------------------------

    def _refuse_stream(self, client: _Client, code: str, message: str, stats: PollStats) -> None:
        """A frame that cannot be decoded (or a connection timed out): say so, then close the
        connection (its stream is out of step)."""
        stats.requests += 1
        stats.errors += 1
        self._enqueue(client, encode_frame(error_reply(None, code, message)), stats)
        self._start_closing(client, "dropped")

    def _start_closing(self, client: _Client, how: str) -> None:
        if not client.closing:
            client.closing = how
            client.close_by = time.perf_counter() + _LINGER_S

    def _enqueue(self, client: _Client, frame: bytes, stats: PollStats) -> None:
        if client.dead:
            return
        client.outbuf += frame
        if len(client.outbuf) > self.max_outbuf_bytes:
            self._flush(client, stats)
            if not client.dead and len(client.outbuf) > self.max_outbuf_bytes:
                self._forget(client, stats, "dropped")

    def _flush(self, client: _Client, stats: PollStats) -> None:
        try:
            sent = client.sock.send(client.outbuf[: self.io_chunk_bytes], socket.MSG_NOSIGNAL)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EPIPE, ECONNRESET: the peer is gone
            self._forget(client, stats, "disconnected")
            return
        del client.outbuf[:sent]
        stats.bytes_out += sent

    def _forget(self, client: _Client, stats: PollStats, how: str) -> None:
        """Close a connection and count it as ``how`` (``dropped`` or ``disconnected``)."""
        if client.dead:
            return
        if how == "dropped":
            stats.dropped += 1
        else:
            stats.disconnected += 1
        client.dead = True
        self._clients.pop(client.peer.client_id, None)
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        client.outbuf = bytearray()
        if self._on_disconnect is not None and not client.lane:
            try:
                self._on_disconnect(client.peer.client_id)
            except Exception as exc:  # noqa: BLE001
                self._report("disconnect", exc, client.peer)


