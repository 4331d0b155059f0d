"""The front-end process: the Unix socket served beside the loop, not in its cycle.

Serving the socket inside the cycle's slack costs the loop what a client chooses to send: an
accept, a ``status`` built for the asker or an ``upload`` each take a sizeable share of the
cycle's slack (measured under ``tools/fuzz_socket.py``: docs/benchmarks.md, "Robustness of the
command surface"). So on a daemon process (both clocks) the socket lives in a child process, :func:`frontend_main`, which runs the
:class:`~stewartd.interfaces.unix_socket.CommandServer` with every bound it has (frames,
parsing, connections per uid, idle and frame timeouts, the safety lane, permissions from
``SO_PEERCRED``) and:

- answers ``status``, ``faults`` and ``stats`` from the loop's latest snapshot of each (at most
  ``SNAPSHOT_MAX_AGE_S`` old, and never older than the last command the loop answered); when
  it has none fresh it asks the loop once and answers everyone waiting with it (a snapshot
  costs the loop a request's worth of work: at most one of each kind every 50 ms);
- writes the loop's log events (``configure_logging(ship=FrontendLink.ship_log)``: rendering
  and writing one would cost the loop as much as a request);
- keeps the clients' ``upload``\\s (:class:`~stewartd.runtime.uploads.UploadSpool`), handing the
  finished ones over with the ``run`` that names them;
- hands the loop only validated, permitted commands, a bounded number at a time
  (``MAX_IN_FLIGHT``; ``stop`` and ``estop`` go at once, ahead of any queue), and refuses with
  ``busy`` past ``MAX_QUEUED`` waiting;
- answers ``starting`` until the loop runs.

The loop sees :class:`FrontendLink`, an :class:`~stewartd.interfaces.endpoint.Endpoint` like any
other: a ``poll`` of it is one ``recv`` when nothing is waiting. The link is a ``SOCK_SEQPACKET``
socket pair; a message is a msgpack array, split into datagrams of at most ``LINK_CHUNK_BYTES``
(the first byte of each says whether more follow). Front-end to loop: ``("req", key, cmd, args,
peer, permitted, uploads, scenario_file)``, ``("want", name)``, ``("gone", client)``, and at start ``("bound",)``
or ``("setup_error", kind, message)``. Loop to front-end: ``("ready",)``, ``("ok", key,
result)``, ``("enc", key, payload)``, ``("err", key, code, message, field)``, ``("deferred",
key)`` (taken, answered later), ``("snap", name, payload)``, ``("push", client, payload)``,
``("busy", client, flag)``, ``("log", event)`` (one of the loop's log events, written here).

If the front-end process dies, the loop goes on (whatever it was doing: a host that streamed
setpoints times out as it would on a lost connection), logs ``frontend_lost`` and starts another
(at most one every ``RESTART_EVERY_S``). The child ignores SIGINT, SIGTERM, SIGQUIT, SIGHUP,
SIGUSR1 and SIGUSR2 (the unit's ``KillMode=mixed`` signals the daemon only, but a terminal's
SIGHUP or a Ctrl-C reaches the whole process group) and ends when its link closes: the daemon's
exit, however it ends.
"""

from __future__ import annotations

import itertools
import os
import select
import signal
import socket
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import msgpack
import structlog

from stewartd.errors import StewartdError
from stewartd.interfaces.endpoint import (
    Deferred,
    Endpoint,
    Handler,
    Peer,
    PollStats,
    new_client_id,
)
from stewartd.interfaces.framing import _to_msgpack
from stewartd.interfaces.messages import COMMANDS, CommandRefused, Encoded

if TYPE_CHECKING:
    from multiprocessing.process import BaseProcess

    from stewartd.interfaces.unix_socket import CommandServer

log = structlog.get_logger("stewartd")

#: a read-only reply is answered from a snapshot at most this old
SNAPSHOT_MAX_AGE_S = 0.050
#: commands handed to the loop and not yet taken by it (stop and estop do not count)
MAX_IN_FLIGHT = 2
#: commands waiting in the front-end for the loop; past it a command is refused with ``busy``
MAX_QUEUED = 64
#: the largest datagram on the link (a larger message goes in several)
LINK_CHUNK_BYTES = 64 * 1024
#: the largest message the link carries (a telemetry block of 1000 cycles is about 500 KB)
LINK_MAX_BYTES = 4 * 1024 * 1024
#: a command waits at most this long for a cycle with room for what it costs
HOLD_LIMIT_S = 0.050
#: messages taken off the link in one poll (the front-end sends at most MAX_IN_FLIGHT
#: commands, the safety commands and its clients' departures)
_RECV_PER_POLL = 32
#: at most one restart of a lost front-end this often
RESTART_EVERY_S = 5.0
#: how long start-up waits for the front-end to take the socket (a cold start imports numpy,
#: pydantic and msgpack: a second or two on a slow machine)
START_TIMEOUT_S = 60.0
_READ_ONLY = frozenset(("status", "faults", "stats"))
_READ_ONLY_ARGS = {name: COMMANDS[name]() for name in _READ_ONLY}  # what a snapshot is built for
#: commands of a client that has gone that still run: they bring the platform to rest
_TO_REST = frozenset(("park", "stop", "estop"))
_MORE, _LAST = b"\x01", b"\x00"


class FrontendError(StewartdError, RuntimeError):
    """The front-end process could not take the socket (its message says why: another daemon
    listens there, a path that is not a socket, an unknown group), or did not start."""


def _pack(message) -> bytes:
    return msgpack.packb(message, use_bin_type=True, default=_to_msgpack)


class _Link:
    """One end of the socket pair: whole messages in and out, non-blocking."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        sock.setblocking(False)
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 22)
            except OSError:
                pass
        self._buf = bytearray(LINK_CHUNK_BYTES + 1)
        self._view = memoryview(self._buf)
        self._parts: list[bytes] = []
        self._size = 0
        self._out: deque[bytes] = deque()  # the rest of a message the socket took only part of
        self.closed = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, message) -> bool:
        """Send one message; False when none of it could go (the link full or gone: a full
        link is one whose reader is wedged). A message split in datagrams is never left half
        sent: what the socket does not take now goes first with the next send or flush."""
        data = _pack(message)
        if len(data) > LINK_MAX_BYTES or not self.flush():
            return False
        n = len(data)
        for i in range(0, n, LINK_CHUNK_BYTES):
            piece = (_MORE if i + LINK_CHUNK_BYTES < n else _LAST) + data[i:i + LINK_CHUNK_BYTES]
            try:
                self.sock.send(piece)
            except (BlockingIOError, InterruptedError):
                if i == 0:
                    return False
                self._out.append(piece)
                self._out.extend((_MORE if j + LINK_CHUNK_BYTES < n else _LAST)
                                 + data[j:j + LINK_CHUNK_BYTES]
                                 for j in range(i + LINK_CHUNK_BYTES, n, LINK_CHUNK_BYTES))
                return True
            except OSError:
                self.closed = True
                return False
        return True

    @property
    def has_output(self) -> bool:
        """Part of a split message is still to go (a waiter should come back soon)."""
        return bool(self._out)

    def flush(self) -> bool:
        """Send what is left of a split message; whether nothing is left."""
        out = self._out
        while out:
            try:
                self.sock.send(out[0])
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                self.closed = True
                out.clear()
                return False
            out.popleft()
        return True

    def recv(self):
        """The next whole message, or None when none is waiting; raises EOFError when the other
        end has gone."""
        view = self._view
        while True:
            try:
                n = self.sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError as err:
                self.closed = True
                raise EOFError(str(err)) from None
            if n == 0:
                self.closed = True
                raise EOFError("the other end closed the link")
            if self._buf[0] == 1:  # more to come
                self._size += n - 1
                if self._size > LINK_MAX_BYTES:
                    self.closed = True
                    raise EOFError("a message on the link is over its limit")
                self._parts.append(bytes(view[1:n]))
                continue
            data: bytes | memoryview
            if self._parts:
                data = b"".join(self._parts) + bytes(view[1:n])
                self._parts.clear()
                self._size = 0
            else:
                data = view[1:n]  # (a memoryview: unpackb takes it)
            return msgpack.unpackb(data, raw=False, strict_map_key=False)

    def close(self) -> None:
        self.closed = True
        self.sock.close()


# ---------------------------------------------------------------------------------------------
# The loop's side


class FrontendLink(Endpoint):
    """The front-end process as the loop's endpoint (see the module docstring). Construct it
    before the board is opened: it raises :class:`FrontendError` when the socket cannot be
    taken (``SocketInUse`` and the like, named), and answers ``starting`` until
    :meth:`set_handler` (the daemon's) is called."""

    kind = "frontend"

    def __init__(self, socket_path: str, server_options: Mapping, max_upload_bytes: int,
                 avoid_cpu: int | None = None, start_timeout_s: float = START_TIMEOUT_S):
        self.path = os.fspath(socket_path)
        self.name = f"unix:{self.path}"  # what it serves, as the in-process server names it
        self._options = dict(server_options)
        self._max_upload_bytes = max_upload_bytes
        self._avoid_cpu = avoid_cpu
        self._handler: Handler | None = None
        self._on_internal_error = None
        self._on_disconnect = None
        self._peers: dict[int, Peer] = {}  # loop client id -> peer
        self._to_loop: dict[int, int] = {}  # front-end client id -> loop client id
        self._to_front: dict[int, int] = {}
        self._permitted: dict[int, bool] = {}
        self._spooled: tuple[int, tuple, str | None] | None = None
        self._inbox: deque = deque()  # (time received, message) waiting for room in a cycle
        self._cost: dict[str, float] = {}  # what each command cost the loop (decaying max)
        #: what the loop has run, by command (and ``want``: snapshots built)
        self.counts: dict[str, int] = {}
        self._incidents = 0
        self._closed = False
        self._next_restart = 0.0
        self.restarts = 0
        self._proc: BaseProcess | None = None
        self._link: _Link | None = None
        self._spawn()
        self._wait_bound(start_timeout_s)

    # -- the child ---------------------------------------------------------------------------

    def _spawn(self) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._proc = ctx.Process(target=frontend_main, name="stewartd-frontend", daemon=True,
                                 args=(theirs, self.path, self._options, self._max_upload_bytes,
                                       self._avoid_cpu))
        assert self._proc is not None  # (mypy: the attribute was just set)
        self._proc.start()
        theirs.close()
        self._link = _Link(mine)
        self.serving = False  #: the front-end has the socket (its "bound" came)
        if self._handler is not None:
            self._link.send(("ready",))

    def _wait_bound(self, timeout_s: float) -> None:
        assert self._link is not None and self._proc is not None  # spawned
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self._kill()
                raise FrontendError(f"the front-end process did not take {self.path} within "
                                    f"{timeout_s:g} s")
            select.select([self._link], [], [], min(left, 0.5))
            try:
                message = self._link.recv()
            except EOFError:
                self._kill()
                raise FrontendError(f"the front-end process for {self.path} died at start "
                                    f"(exit code {self._proc.exitcode})") from None
            if message is None:
                if not self._proc.is_alive():
                    self._kill()
                    raise FrontendError(f"the front-end process for {self.path} died at start "
                                        f"(exit code {self._proc.exitcode})")
                continue
            if message[0] == "bound":
                self.serving = True
                return
            if message[0] == "setup_error":
                self._kill()
                from stewartd.interfaces.unix_socket import ServerSetupError, SocketInUse

                kind = {"SocketInUse": SocketInUse, "ServerSetupError": ServerSetupError}.get(
                    message[1], FrontendError)
                raise kind(message[2])

    def _kill(self) -> None:
        if self._link is not None:
            self._link.close()
        if self._proc is not None:
            self._proc.join(5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(1)

    def _lose(self, reason: str) -> None:
        """The front-end process is gone: its clients are gone for the loop too."""
        log.error("frontend_lost", reason=reason, clients=len(self._peers),
                  effect="the socket is down until the front-end is restarted")
        for cid in list(self._peers):
            self._forget(cid)
        self._kill()
        self._link = None

    def _restart(self) -> None:
        now = time.monotonic()
        if now < self._next_restart:
            return
        self._next_restart = now + RESTART_EVERY_S
        self.restarts += 1
        try:
            self._spawn()
        except OSError as err:
            log.error("frontend_restart_failed", error=str(err), retry_s=RESTART_EVERY_S)
            self._link = None

    # -- the Endpoint interface ----------------------------------------------------------------

    def set_handler(self, handler, *, on_internal_error=None, on_disconnect=None) -> None:
        self._handler = handler
        self._on_internal_error = on_internal_error
        self._on_disconnect = on_disconnect
        if self._link is not None:
            self._link.send(("ready",))

    @property
    def peers(self) -> list[Peer]:
        return list(self._peers.values())

    def is_connected(self, client_id: int) -> bool:
        return client_id in self._peers

    def is_permitted(self, peer: Peer) -> bool:
        return self._permitted.get(peer.client_id, False)

    def spooled_run(self, client_id: int) -> tuple[tuple[tuple[str, str], ...], str | None]:
        s = self._spooled  # (client, uploads, scenario file) of the request being dispatched
        return (s[1], s[2]) if s is not None and s[0] == client_id else ((), None)

    def _send(self, message) -> bool:
        return self._link is not None and self._link.send(message)

    def mark_busy(self, client_id: int, busy: bool) -> None:
        front = self._to_front.get(client_id)
        if front is not None:
            self._send(("busy", front, bool(busy)))

    def push(self, client_id: int, obj: Mapping) -> bool:
        front = self._to_front.get(client_id)
        if front is None:
            return False
        return self._send(("push", front, _pack(dict(obj))))

    def complete(self, deferred: Deferred, result) -> bool:
        if deferred.client_id not in self._peers:
            return False
        if isinstance(result, Encoded):
            return self._send(("enc", deferred.request_id, result.payload))
        return self._send(("ok", deferred.request_id, dict(result)))

    def fail(self, deferred: Deferred, code: str, message: str, field: str | None = None) -> bool:
        if deferred.client_id not in self._peers:
            return False
        return self._send(("err", deferred.request_id, code, message, field))

    def poll(self, budget_s: float) -> PollStats:
        """What the front-end sent, within ``budget_s``: a stop or an estop at once (and the
        motion commands still waiting here before it cancelled), a client gone at once; the
        others in order, each when what is left of the budget holds what it cost the last time
        (a decaying maximum per command), or once it has waited ``HOLD_LIMIT_S``."""
        clock = time.perf_counter
        start = clock()
        stats = PollStats()
        if self._closed:
            return stats
        if self._link is None:
            self._restart()
            stats.elapsed_s = clock() - start
            return stats
        self._link.flush()
        inbox = self._inbox
        for _ in range(_RECV_PER_POLL):
            try:
                message = self._link.recv()
            except EOFError as err:
                code = self._proc.exitcode if self._proc is not None else None
                self._lose(f"{err} (exit code {code})")
                break
            if message is None:
                break
            kind = message[0]
            if kind == "req" and COMMANDS[message[2]].safety:
                self._cancel_moves(message[2], stats)
                self._guarded(message, stats)
                self.counts[message[2]] = self.counts.get(message[2], 0) + 1
            elif kind in ("bound", "setup_error"):
                self._guarded(message, stats)
            elif kind == "gone":  # its commands still here go (but a park), then the client
                if self._drop_client(message[1], stats):
                    inbox.append((start, message))  # after its parks
                else:
                    self._guarded(message, stats)
            else:
                inbox.append((start, message))
        deadline = start + budget_s
        while inbox:
            arrived, message = inbox[0]
            name = message[2] if message[0] == "req" else message[0]
            now = clock()
            if now + self._cost.get(name, 0.0) > deadline and now - arrived < HOLD_LIMIT_S:
                break  # a later cycle with more room
            inbox.popleft()
            self._guarded(message, stats)
            took = clock() - now
            self._cost[name] = max(took, 0.9 * self._cost.get(name, 0.0) + 0.1 * took)
            self.counts[name] = self.counts.get(name, 0) + 1
        stats.elapsed_s = clock() - start
        return stats

    def _guarded(self, message, stats: PollStats) -> None:
        try:
            self._handle(message, stats)
        except Exception as exc:  # noqa: BLE001 (a bug of ours: logged, serving goes on)
            stats.internal_errors += 1
            incident = self._report(str(message[0]) if message else "-", exc, None)
            if message and message[0] == "req":  # answered, so that the front-end's count holds
                self._send(("err", message[1], "internal_error", f"stewartd failed on this "
                            f"request (incident {incident}; the daemon's log has the details)", None))

    def _withdraw(self, drop, why) -> None:
        """Refuse (``cancelled``, ``why(message)``) the waiting requests ``drop(message)``
        picks: answered all the same, so that the front-end's count of them holds."""
        kept = []
        for arrived, m in self._inbox:
            if m[0] == "req" and drop(m):
                self._send(("err", m[1], "cancelled", why(m), None))
            else:
                kept.append((arrived, m))
        self._inbox.clear()  # in place: poll holds it
        self._inbox.extend(kept)

    def _drop_client(self, front: int, stats: PollStats) -> bool:
        """A client has gone: what it sent that has not run here does not run for nobody
        (a park, which brings the platform to rest, still does: whether one is left)."""
        def mine(m):
            return m[4][0] == front

        def dropped(m):
            log.info("command_abandoned", cmd=m[2], reason="the client left before the loop ran it")
            return "the client has gone"

        self._withdraw(lambda m: mine(m) and m[2] not in _TO_REST, dropped)
        return any(m[0] == "req" and mine(m) for _a, m in self._inbox)

    def _cancel_moves(self, safety_cmd: str, stats: PollStats) -> None:
        """A stop or an estop came: the motion commands sent before it and not yet run here
        are refused, never run after it."""
        def why(m):
            stats.errors += 1
            return f"cancelled: a {safety_cmd} came before the loop could run this {m[2]}"

        self._withdraw(lambda m: COMMANDS[m[2]].moves, why)

    def ship_log(self, event_dict: dict) -> bool:
        """A log event of the loop's, written by the front-end (``configure_logging(ship=)``);
        False when it cannot take it (gone, full, a value msgpack cannot carry)."""
        if self._link is None or not self.serving:
            return False
        try:
            return self._link.send(("log", event_dict))
        except (TypeError, ValueError):
            return False

    @property
    def costs_us(self) -> dict[str, float]:
        """What each command last cost the loop (the decaying maximum the admission uses), us."""
        return {name: round(c * 1e6, 1) for name, c in sorted(self._cost.items())}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        log.info("frontend_closed", restarts=self.restarts, costs_us=self.costs_us,
                 counts=dict(sorted(self.counts.items())))
        self._kill()

    # -- messages ------------------------------------------------------------------------------

    def _peer(self, t, permitted: bool) -> Peer:
        front = t[0]
        cid = self._to_loop.get(front)
        if cid is None:
            cid = self._to_loop[front] = new_client_id()
            self._to_front[cid] = front
            self._peers[cid] = Peer(cid, t[1], t[2], t[3], frozenset(t[4]), self.name)
        self._permitted[cid] = bool(permitted)
        return self._peers[cid]

    def _forget(self, cid: int) -> None:
        self._peers.pop(cid, None)
        self._permitted.pop(cid, None)
        front = self._to_front.pop(cid, None)
        if front is not None:
            self._to_loop.pop(front, None)
        if self._on_disconnect is not None:
            try:
                self._on_disconnect(cid)
            except Exception as exc:  # noqa: BLE001
                self._report("disconnect", exc, None)

    def _report(self, cmd: str, exc: BaseException, peer: Peer | None) -> int:
        self._incidents += 1
        if self._on_internal_error is not None:
            try:
                self._on_internal_error(cmd, exc, peer)
            except Exception:  # noqa: BLE001
                pass
        return self._incidents

    def _handle(self, message, stats: PollStats) -> None:
        kind = message[0]
        if kind == "req":
            self._request(message, stats)
        elif kind == "want":
            name = message[1]
            if name in _READ_ONLY and self._handler is not None:
                # no peer: the daemon's dispatch takes None for these snapshots, which no client
                # asked for (Handler's peer is a Peer for every request that has one)
                result = self._handler(name, _READ_ONLY_ARGS[name], None)  # type: ignore[arg-type]
                payload = (result.payload if isinstance(result, Encoded)
                           else _pack(dict(cast(Mapping, result))))  # a read-only answer: a map
                self._send(("snap", name, payload))
        elif kind == "bound":  # a restarted front-end has the socket
            self.serving = True
            assert self._proc is not None  # its child sent this
            log.warning("frontend_restarted", restarts=self.restarts, pid=self._proc.pid)
        elif kind == "setup_error":
            log.error("frontend_restart_failed", error=message[2], retry_s=RESTART_EVERY_S)
        elif kind == "gone":
            cid = self._to_loop.get(message[1])
            if cid is not None:
                stats.disconnected += 1
                self._forget(cid)

    def _request(self, message, stats: PollStats) -> None:
        _, key, cmd, args, peer_t, permitted, uploads, scenario_file = message
        stats.requests += 1
        peer = self._peer(peer_t, permitted)  # (requests come only once the handler is set:
        model = COMMANDS[cmd]                    # the front-end answers `starting` before)
        args = model.model_construct(**args)  # validated by the front-end
        self._spooled = (peer.client_id, tuple(tuple(u) for u in uploads or ()), scenario_file)
        assert self._handler is not None  # (see _peer above)
        try:
            result = self._handler(cmd, args, peer)
        except CommandRefused as err:
            stats.errors += 1
            self._send(("err", key, str(err.code), str(err.message), err.field))
            return
        except Exception as exc:  # noqa: BLE001 (the loop must not die of a request)
            stats.errors += 1
            stats.internal_errors += 1
            incident = self._report(cmd, exc, peer)
            self._send(("err", key, "internal_error", f"stewartd failed on {cmd} (incident "
                        f"{incident}; the daemon's log has the details); nothing was changed by "
                        "this request", None))
            return
        finally:
            self._spooled = None
        if isinstance(result, Deferred):
            result.client_id, result.request_id, result.cmd = peer.client_id, key, cmd
            result.endpoint = self.name
            self._send(("deferred", key))
        elif isinstance(result, Encoded):
            self._send(("enc", key, result.payload))
        else:
            self._send(("ok", key, dict(result or {})))


# ---------------------------------------------------------------------------------------------
# The front-end's side


#: a run's scenario longer than this (a TOML's text, not a built-in's name) goes as a file
_SPOOL_SCENARIO_BYTES = 256


def _spool_text(text: str) -> str:
    from stewartd.runtime import shm

    path = shm.new_path("upload", suffix=".bin")
    fd = os.open(path, os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        os.write(fd, text.encode())
    finally:
        os.close(fd)
    return path


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


@dataclass
class _Pending:
    """A command handed to the loop (or queued for it) whose answer has not come."""

    deferred: Deferred
    cmd: str
    client: int
    uploads: tuple | None  # a run's finished uploads, until the loop takes them
    scenario_file: str | None  # a run's spooled text, until the loop answers
    in_flight: bool  # counted in MAX_IN_FLIGHT until the loop takes it

    def discard_files(self) -> None:
        """The loop will never see it: the spooled text goes (the uploads stay the client's)."""
        if self.scenario_file is not None:
            _unlink(self.scenario_file)
            self.scenario_file = None


class Relay:
    """The front-end's handler for the ``CommandServer`` and its half of the link."""

    def __init__(self, link: _Link, max_upload_bytes: int):
        from stewartd.runtime.uploads import UploadSpool

        self.link = link
        self.server: CommandServer | None = None  # set once it is bound (frontend_main)
        self.spool = UploadSpool(max_upload_bytes)
        self.ready = False
        self._keys = itertools.count(1)
        self._pending: dict[int, _Pending] = {}
        self._queue: deque = deque()  # (key, message) waiting for the loop
        self._in_flight = 0
        self._snaps: dict[str, tuple[Encoded, float, int]] = {}
        self._waiting: dict[str, list[Deferred]] = {}
        self._epoch = 0  # the loop's answers to commands so far: a snapshot before is stale
        self._known: set[int] = set()  # clients the loop has heard of

    # -- from clients (the server's handler) -----------------------------------------------------

    def handle(self, cmd: str, args, peer: Peer):
        assert self.server is not None  # the server calls this
        if not self.ready:
            raise CommandRefused("starting", "stewartd is starting; try again in a moment")
        if cmd == "upload":
            return self.spool.add(peer.client_id, args)
        if cmd in _READ_ONLY and not args.needs_permission():
            snap = self._snaps.get(cmd)
            if (snap is not None and snap[2] == self._epoch
                    and time.monotonic() - snap[1] < SNAPSHOT_MAX_AGE_S):
                return snap[0]
            d = Deferred()
            waiting = self._waiting.setdefault(cmd, [])
            if not waiting:
                self.link.send(("want", cmd))
            waiting.append(d)
            return d
        model = type(args)
        if not model.safety and len(self._queue) >= MAX_QUEUED:
            raise CommandRefused("busy", f"{len(self._queue)} commands are waiting for the loop; "
                                 "try again in a moment")
        key = next(self._keys)
        uploads = self.spool.finished(peer.client_id) if cmd == "run" else None
        dumped = args.model_dump()
        scenario_file = None
        if cmd == "run" and len(args.scenario) > _SPOOL_SCENARIO_BYTES:
            # the text goes to the planner as a file: the loop hands over a path, not 48 KB
            scenario_file = _spool_text(args.scenario)
            dumped["scenario"] = ""
        message = ("req", key, cmd, dumped, (peer.client_id, peer.pid, peer.uid,
                   peer.gid, sorted(peer.groups)), self.server.is_permitted(peer),
                   None if uploads is None else [list(u) for u in uploads], scenario_file)
        d = Deferred(key)
        self._known.add(peer.client_id)
        self._pending[key] = _Pending(d, cmd, peer.client_id, uploads, scenario_file,
                                      in_flight=not model.safety)
        if model.safety:  # at once, ahead of anything queued, which it cancels if it moves
            for _key, m, p in self._withdraw_queued(lambda m: COMMANDS[m[2]].moves):
                self.server.fail(p.deferred, "cancelled", f"cancelled: a {cmd} came before the "
                                 f"loop could run this {m[2]}")
            if not self.link.send(message):
                self._pending.pop(key).discard_files()
                raise CommandRefused("internal_error", "the loop did not take the command; "
                                     "stewartd's log has the details")
        else:
            self._queue.append((key, message))
            self.flush()
        return d

    def _withdraw_queued(self, drop) -> list[tuple[int, tuple, _Pending]]:
        """Take the queued commands ``drop(message)`` picks out of the queue (never sent: their
        spooled text goes); returns them for the caller to answer or forget."""
        kept: deque[tuple[int, tuple]] = deque()
        taken = []
        for key, message in self._queue:
            if key is not None and drop(message):
                p = self._pending.pop(key)
                p.discard_files()
                taken.append((key, message, p))
            else:
                kept.append((key, message))
        self._queue = kept
        return taken

    def gone(self, client_id: int) -> None:
        """A connection has closed: its uploads go, its queued commands too, and the loop is
        told if it knows it."""
        for path in self.spool.drop(client_id):
            _unlink(path)
        # (not run for nobody; a park, which brings it to rest, is)
        for _key, m, _p in self._withdraw_queued(lambda m: m[4][0] == client_id and m[2] not in _TO_REST):
            structlog.get_logger("stewartd.frontend").info(
                "command_abandoned", cmd=m[2], reason="the client left before the loop took it")
        if client_id in self._known:
            self._known.discard(client_id)
            if any(m[4][0] == client_id for _k, m in self._queue if m[0] == "req"):
                self._queue.append((None, ("gone", client_id)))  # after its parks
                self.flush()
            else:
                self.link.send(("gone", client_id))

    def flush(self) -> None:
        """Hand the loop what it may take now."""
        while self._queue:
            key, message = self._queue[0]
            if key is not None and self._in_flight >= MAX_IN_FLIGHT:
                return
            if not self.link.send(message):
                return  # the link is full: try again on the next round
            self._queue.popleft()
            if key is not None:  # (a departure, after its client's parks, takes no slot)
                self._in_flight += 1

    # -- from the loop -----------------------------------------------------------------------

    def on_message(self, message) -> None:
        kind = message[0]
        server = self.server
        assert server is not None  # the loop's answers come once it is bound
        if kind in ("ok", "enc", "err", "deferred"):
            key = message[1]
            p = self._pending.get(key)
            if p is None:
                return
            if p.in_flight:  # taken by the loop: the next may go
                self._in_flight = max(0, self._in_flight - 1)
                p.in_flight = False
            if p.cmd not in _READ_ONLY:
                self._epoch += 1  # a command was answered: what status says may have changed
            if kind == "err":  # refused: the planner never saw the text; the uploads stay
                p.discard_files()
            else:  # the run took them: the planner removes them
                if p.uploads:
                    self.spool.take(p.client, [name for name, _ in p.uploads])
                p.uploads = p.scenario_file = None
            if kind == "deferred":
                return
            del self._pending[key]
            if kind == "ok":
                server.complete(p.deferred, message[2])
            elif kind == "enc":
                server.complete(p.deferred, Encoded.from_payload(message[2]))
            else:
                server.fail(p.deferred, message[2], message[3], message[4])
        elif kind == "snap":
            enc = Encoded.from_payload(message[2])
            self._snaps[message[1]] = (enc, time.monotonic(), self._epoch)
            for d in self._waiting.pop(message[1], ()):
                server.complete(d, enc)
        elif kind == "push":
            server.push_payload(message[1], message[2])
        elif kind == "busy":
            server.mark_busy(message[1], message[2])
        elif kind == "ready":
            self.ready = True
        elif kind == "log":
            from stewartd.runtime.logs import write_shipped

            write_shipped(message[1])


def frontend_main(sock: socket.socket, socket_path: str, options: dict, max_upload_bytes: int,
                  avoid_cpu: int | None) -> None:  # pragma: no cover (runs in the child)
    """The front-end process: take the socket, then serve it and the link until the link
    closes."""
    # a Ctrl-C or a terminal's SIGHUP goes to the whole process group, and a signal to this
    # process is no one's business but the daemon's: it parks, then closes the link (the
    # daemon's module docstring, "Signals")
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGQUIT, signal.SIGHUP,
                   signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(signum, signal.SIG_IGN)
    from stewartd.runtime.logs import configure_logging

    configure_logging()
    flog = structlog.get_logger("stewartd.frontend")
    if avoid_cpu is not None:
        try:
            others = os.sched_getaffinity(0) - {avoid_cpu}
            if others:
                os.sched_setaffinity(0, others)
        except OSError:
            pass
    link = _Link(sock)
    relay = Relay(link, max_upload_bytes)
    from stewartd.interfaces.unix_socket import CommandServer

    def internal_error(cmd, exc, peer):
        flog.error("internal_error", cmd=cmd, error=f"{type(exc).__name__}: {str(exc)[:500]}",
                   uid=peer.uid if peer else None, exc_info=exc)

    try:
        server = CommandServer(socket_path, relay.handle, on_internal_error=internal_error,
                               on_disconnect=relay.gone, **options)
    except Exception as err:  # noqa: BLE001 (said to the parent, which refuses to start)
        link.send(("setup_error", type(err).__name__, str(err)))
        link.close()
        return
    relay.server = server
    link.send(("bound",))
    watched: list[_Link | CommandServer] = [link, server]
    try:
        while True:
            # (a queue waits for the loop's answers, which wake this up: no need to spin)
            busy = server.has_output or link.has_output
            ready, _, _ = select.select(watched, [], [], 0.001 if busy else 0.02)
            if link in ready:
                try:
                    while (message := link.recv()) is not None:
                        relay.on_message(message)
                except EOFError:
                    break
            server.poll(0.005)
            link.flush()
            relay.flush()
    finally:
        server.close()
        relay.spool.close()
        link.close()
